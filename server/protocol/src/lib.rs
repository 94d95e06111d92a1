//! PP-Tac Console's wire types: what the server sends and the browser console (and any
//! client written in Rust) reads, typed on both sides.
//!
//! * [`state`]: the lab's state at one tick (`GET /api/state`, `/ws`);
//! * [`event`]: lab events and the `/ws` messages;
//! * [`maps`]: the binary depth/normal map messages of `/ws/maps`;
//! * [`experiment`], [`trial`]: experiment records and the plain parts of trial records;
//! * [`shard`]: one worker's part `I/N` of a job split across machines;
//! * [`error`]: the body of every error response;
//! * `schema` (with `openapi`): schema pieces the derive cannot state.
//!
//! This crate depends on nothing of the project's, so that the WASM console builds it alone;
//! with the `openapi` feature every type also describes itself for the OpenAPI document.

pub mod error;
pub mod event;
pub mod experiment;
pub mod maps;
#[cfg(feature = "openapi")]
pub mod schema;
pub mod shard;
pub mod state;
pub mod trial;

pub use error::ErrorBody;
pub use event::{LabEvent, LabEventKind, WsMessage};
pub use experiment::{
    ExperimentCell, ExperimentProtocol, ExperimentRecord, ExperimentStatus, ExperimentTrial,
    PAPER_OVERALL_SUCCESS_RATE, SeedSet, Sensing,
};
pub use shard::{Shard, ShardError};
pub use state::{
    ArmReading, ControllerReading, DeviceReading, DeviceStatus, JointReading, LabSnapshot,
    LoopStatus, LoopTiming, SensorReading, SlipDetectionReading,
};
pub use trial::{PhaseTiming, SimOutcome, TrialStatus};
