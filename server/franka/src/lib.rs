//! The PP-Tac hand's arm: a Franka Research 3 over the Franka Control Interface (FCI
//! version 10), through the pure-Rust client `franka-rs` (library `franka`).
//!
//! - [`FrankaArm`] implements [`pptac_devices::Arm`]: wrist pose read from `O_T_EE`, targets
//!   followed by a 1 kHz Cartesian pose motion generator with speed and acceleration limits,
//!   reflexes and errors reported as [`pptac_devices::ArmFault`]s named by libfranka's error
//!   flags (`cartesian_reflex`, `communication_constraints_violation`, ...), a braking stop
//!   and an automatic error recovery on resume.
//! - [`motion`]: the motion generator and the frame conversions (pure).
//! - [`emulator`]: the robot's side of FCI (TCP commands, 1 kHz UDP states, reflex
//!   injection) for tests and demos.
//!
//! Units: metres, radians, seconds; poses are `a_from_b` isometries.

mod arm;
pub mod config;
pub mod emulator;
pub mod motion;

pub use arm::FrankaArm;
pub use config::{ControllerChoice, FrankaConfig, PoseConfig, RealtimePolicy, WorkspaceBox};
pub use emulator::{EmulatorConfig, EmulatorSnapshot, FrankaEmulator};

/// Errors of opening the arm.
#[derive(Debug, thiserror::Error)]
pub enum FrankaArmError {
    /// The config is out of range.
    #[error("franka config: {0}")]
    Config(String),
    /// The robot could not be reached, or refused the session.
    #[error("franka at {address}: cannot connect: {detail}")]
    Connect {
        /// The configured address.
        address: String,
        /// What failed (connection refused, incompatible version, ...).
        detail: String,
    },
    /// The control thread could not be started.
    #[error("franka at {address}: cannot start the control thread: {source}")]
    Thread {
        /// The configured address.
        address: String,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
}
