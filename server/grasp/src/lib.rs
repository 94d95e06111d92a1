//! The PP-Tac grasp controller (RSS 2025): pure control logic, no I/O, no threads.
//!
//! One [`GraspController`] runs one trial as a state machine, one [`GraspController::tick`]
//! per control-loop tick:
//!
//! 1. **approach**: the hand takes its pre-grasp pose above the sheet;
//! 2. **establish contact** (the paper's appendix): descend until one fingertip touches;
//!    rotate about that contact point (Rodrigues' formula, axis `R_z(90 deg)` applied to the
//!    direction from the contact to the centroid of the free fingertips) until a second
//!    touches; rotate about the axis through both contacts until a third does;
//! 3. **close**: a [`ClosingMotion`] (the PP-Tac policy, or a baseline) moves fingers and wrist
//!    while holding a target deformation depth; when a sensor reports slip the target is
//!    raised by `depth_step_mm` (bounded by `max_target_depth_mm`);
//! 4. **pinch**: thumb and a finger meet in contact; the hand squeezes;
//! 5. **lift** and **verdict**: the wrist rises; the grasp holds when the thumb and a finger
//!    still feel contact after the lift.
//!
//! Every phase change, contact, slip response and the verdict is a [`GraspEvent`]. The
//! controller aborts on an overall timeout, on lost contact while closing and when its
//! closing motion fails; the server aborts it on e-stop. On abort it holds the present
//! pose, the safe state of a hand that may be touching something.

mod closing;
mod contact;
mod controller;
mod live_state;
mod settings;
#[cfg(feature = "sim")]
mod sim_trial;
mod types;

pub use closing::{
    ClosingInput, ClosingMotion, ClosingStart, ForceTracking, ForceTrackingUnderWrist,
    MotionPredictor, OpenLoopReplay, PolicyClosing, PredictedMotion,
};
pub use contact::{contact_point_world_m, rotate_about_point, rotation_direction};
pub use controller::GraspController;
pub use live_state::{LIVE_STATE_PERIOD_S, LiveStateHistory, PREFIX_FRAMES};
pub use settings::{GraspMode, GraspSettings, SettingsError};
#[cfg(feature = "sim")]
pub use sim_trial::{OracleSensing, SimTrialOutcome, TactileReading, TrialSensing, run_sim_trial};
pub use types::{GraspCommand, GraspEvent, GraspObservation, Phase, Verdict};
