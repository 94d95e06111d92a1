//! PP-Tac diffusion policy inference (issue 8): the trained denoiser (an ONNX file written by
//! `models/policy/pptac_policy_train`) run with the paper's accelerated DDPM sampler.
//!
//! * [`schedule`]: the 1000-step cosine DDPM schedule and the paper's 10-call step list
//!   (t = 1000, 900, ..., 100).
//! * [`sampler`]: the [`Denoiser`] trait and [`sample`]: start from noise at t = 1000,
//!   denoise straight to x0, re-noise x0 to t = 1000 - 100 N_i and denoise again, 10 calls in
//!   all. Pure (no I/O); unit-tested with fake denoisers.
//! * [`window`]: 5-frame prefix history ([`StateHistory`]) and the 5 predicted frames
//!   ([`Prediction`]) with accessors for q, the wrist rotation (from the 6D slice) and the
//!   wrist height, through `pptac-state`'s slices.
//! * [`onnx`]: [`OnnxDenoiser`] on `pptac-onnx`; [`metadata`]: the model's JSON sidecar
//!   (normalisation, schedule, training summary).
//! * [`runner`]: [`PolicyRunner`], what the grasp controller calls.
//! * [`bench`](mod@bench): [`bench_policy`] for `pptac bench policy`.
//!
//! Units follow docs/state.md: metres, radians, millimetres for depths.

pub mod bench;
pub mod error;
pub mod metadata;
pub mod onnx;
pub mod runner;
pub mod sampler;
pub mod schedule;
pub mod window;

pub use bench::{PolicyBenchConfig, PolicyBenchReport, bench_policy, committed_model};
pub use error::PolicyError;
pub use metadata::PolicyMetadata;
pub use onnx::OnnxDenoiser;
pub use runner::{PolicyOptions, PolicyRunner};
pub use sampler::{
    Conditioning, Denoiser, DenoiserInput, DenoiserOutput, GaussianNoise, NoiseSource, ReplayNoise,
    SampleOutput, sample,
};
pub use schedule::NoiseSchedule;
pub use window::{FUTURE_FRAMES, PREFIX_FRAMES, Prediction, StateHistory, StateWindow};

/// The CPU [`PolicyOptions::for_cpu`] chooses for.
pub use pptac_onnx::CpuFeatures;

/// Numbers per state frame (docs/state.md).
pub use pptac_state::STATE_DIM;
