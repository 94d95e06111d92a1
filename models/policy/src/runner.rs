//! [`PolicyRunner`]: a loaded policy model and the sampler, what the grasp controller calls.

use std::path::{Path, PathBuf};

use pptac_onnx::{CpuFeatures, OnnxRuntime};

use crate::error::PolicyError;
use crate::metadata::PolicyMetadata;
use crate::onnx::OnnxDenoiser;
use crate::sampler::{Conditioning, GaussianNoise, NoiseSource, sample};
use crate::schedule::NoiseSchedule;
use crate::window::{MAX_FRAME_INDEX, Prediction, StateWindow};

/// Largest target depth accepted, mm (the models were trained on 0..3 mm).
pub const MAX_TARGET_DEPTH_MM: f32 = 10.0;

/// How a policy is run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PolicyOptions {
    /// ONNX Runtime intra-op threads. 1 by default: the 10-call loop is matrix products
    /// that one AVX2 core runs near its peak, a second thread halves them only where a second
    /// core is free, and on a busy 2-core machine it mostly waits for one (docs/policy.md).
    pub intra_threads: usize,
    /// Whether ONNX Runtime's threads spin-wait between operators (off by default; with 2
    /// threads on: a wake-up per operator costs more than the small operators themselves).
    pub spinning: bool,
    /// Denoiser calls per prediction (the paper: 10).
    pub sampler_calls: u32,
}

impl PolicyOptions {
    /// `intra_threads` ONNX Runtime threads, spin-waiting when there are several (with spin-
    /// waiting off each parallel operator pays a thread wake-up and two threads lose to one).
    pub fn with_threads(intra_threads: usize) -> Self {
        Self {
            intra_threads,
            spinning: intra_threads > 1,
            ..Self::default()
        }
    }

    /// What the live lab's policy runs with on `cpu` unless the lab file says: one thread on
    /// a CPU with VNNI (one core runs the int8 10-call loop in about half the 11 ms target),
    /// two spin-waiting threads on one without it that has a second core (one AVX2 core takes
    /// 13-17 ms, two 7.8-11 ms; docs/policy.md).
    pub fn for_cpu(cpu: &CpuFeatures) -> Self {
        let two_threads = !cpu.has_vnni() && cpu.cpus >= 2;
        Self::with_threads(if two_threads { 2 } else { 1 })
    }
}

impl Default for PolicyOptions {
    fn default() -> Self {
        Self {
            intra_threads: 1,
            spinning: false,
            sampler_calls: 10,
        }
    }
}

/// A policy model (ONNX + JSON sidecar) ready to predict.
#[derive(Debug)]
pub struct PolicyRunner {
    denoiser: OnnxDenoiser,
    metadata: PolicyMetadata,
    schedule: NoiseSchedule,
    options: PolicyOptions,
    model_path: PathBuf,
}

impl PolicyRunner {
    /// Loads `model_path` (e.g. `models/policy/trained/default/policy_int8.onnx`) and its
    /// sidecar `<model>.json`, with ONNX Runtime from `ORT_DYLIB_PATH`.
    pub fn load(model_path: &Path, options: PolicyOptions) -> Result<Self, PolicyError> {
        let runtime = OnnxRuntime::from_env()?;
        Self::load_with(&runtime, model_path, options)
    }

    /// Loads with an already loaded runtime.
    pub fn load_with(
        runtime: &OnnxRuntime,
        model_path: &Path,
        options: PolicyOptions,
    ) -> Result<Self, PolicyError> {
        if !model_path.is_file() {
            return Err(pptac_onnx::OnnxError::ModelMissing {
                path: model_path.to_owned(),
            }
            .into());
        }
        let metadata = PolicyMetadata::load_for(model_path)?;
        let schedule = NoiseSchedule::pptac();
        if schedule.accelerated_steps(options.sampler_calls).is_none() {
            return Err(PolicyError::InvalidSettings(format!(
                "{} sampler calls",
                options.sampler_calls
            )));
        }
        let denoiser = OnnxDenoiser::load(
            runtime,
            model_path,
            pptac_onnx::SessionOptions {
                intra_threads: options.intra_threads,
                spinning: options.spinning,
            },
        )?;
        Ok(Self {
            denoiser,
            metadata,
            schedule,
            options,
            model_path: model_path.to_owned(),
        })
    }

    /// The model's sidecar (normalisation, training summary, example input).
    pub fn metadata(&self) -> &PolicyMetadata {
        &self.metadata
    }

    /// The model file.
    pub fn model_path(&self) -> &Path {
        &self.model_path
    }

    /// The options it runs with.
    pub fn options(&self) -> PolicyOptions {
        self.options
    }

    /// Predicts the next 5 states from the last 5 (`prefix`, oldest first, physical units),
    /// the index of the first future frame in the motion (`StateHistory::frame_index`;
    /// clamped to 1..=95) and the target depths (mm, thumb/index/middle/ring). `seed` fixes
    /// the sampler's noise.
    pub fn predict(
        &mut self,
        prefix: &StateWindow,
        frame_index: u32,
        target_depth_mm: [f32; 4],
        seed: u64,
    ) -> Result<Prediction, PolicyError> {
        self.predict_with_noise(
            prefix,
            frame_index,
            target_depth_mm,
            &mut GaussianNoise::new(seed),
        )
    }

    /// [`PolicyRunner::predict`] with the caller's noise (e.g. replayed draws).
    pub fn predict_with_noise(
        &mut self,
        prefix: &StateWindow,
        frame_index: u32,
        target_depth_mm: [f32; 4],
        noise: &mut dyn NoiseSource,
    ) -> Result<Prediction, PolicyError> {
        if let Some((k, i)) = (0..prefix.len())
            .flat_map(|k| (0..prefix[k].len()).map(move |i| (k, i)))
            .find(|&(k, i)| !prefix[k][i].is_finite())
        {
            return Err(PolicyError::InvalidInput(format!(
                "prefix frame {k}, number {i} is not finite"
            )));
        }
        if let Some(depth) = target_depth_mm
            .iter()
            .find(|d| !(0.0..=MAX_TARGET_DEPTH_MM).contains(*d))
        {
            return Err(PolicyError::InvalidInput(format!(
                "target depth {depth} mm outside 0..={MAX_TARGET_DEPTH_MM}"
            )));
        }
        let conditioning = Conditioning {
            frame_index: frame_index.clamp(1, MAX_FRAME_INDEX),
            target_depth_mm,
        };
        let output = sample(
            &mut self.denoiser,
            &self.schedule,
            prefix,
            conditioning,
            noise,
            self.options.sampler_calls,
        )?;
        Ok(Prediction {
            future_state: output.future_state,
        })
    }

    /// The noise schedule.
    pub fn schedule(&self) -> &NoiseSchedule {
        &self.schedule
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cpu(cpus: usize, extensions: &[&'static str]) -> CpuFeatures {
        CpuFeatures {
            model: "test".to_owned(),
            cpus,
            extensions: extensions.to_vec(),
        }
    }

    #[test]
    fn the_second_core_spins_only_without_vnni() {
        let avx2 = ["AVX2", "FMA", "F16C"];
        let one = PolicyOptions::for_cpu(&cpu(2, &["AVX2", "FMA", "AVX-512F", "AVX-512VNNI"]));
        assert_eq!((one.intra_threads, one.spinning), (1, false));
        let one = PolicyOptions::for_cpu(&cpu(8, &["AVX2", "FMA", "AVX-VNNI"]));
        assert_eq!((one.intra_threads, one.spinning), (1, false));
        let two = PolicyOptions::for_cpu(&cpu(2, &avx2));
        assert_eq!((two.intra_threads, two.spinning), (2, true));
        assert_eq!(two.sampler_calls, 10);
        let alone = PolicyOptions::for_cpu(&cpu(1, &avx2));
        assert_eq!((alone.intra_threads, alone.spinning), (1, false));
    }
}
