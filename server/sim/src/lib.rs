//! The simulated PP-Tac lab: the default backend of every device.
//!
//! One [`SimWorld`] holds the terrain, the sheet, the hand's motors, the arm and the four
//! fingertip domes; [`SimHand`], [`SimArm`] and [`SimCamera`] implement the same device traits
//! as the real drivers and read that world at the lab clock's time. The world advances in
//! fixed 2 ms physics steps, lazily, up to the time a device asks about, so it runs in real
//! time on a wall clock and faster than real time on a stepped one.
//!
//! What it models and leaves out is written down in `docs/simulation.md`.

mod devices;
mod hand_model;
mod lab;
mod material;
mod optics;
mod scene;
mod sheet;
pub mod slip;
pub mod slip_dataset;
mod stamps;
mod terrain;
#[cfg(any(test, feature = "test-support"))]
pub mod testing;
mod world;

pub use devices::{
    Exposure, MAX_FORCED_SLIP_MM_S, MAX_HAND_STALL_MS, SharedWorld, SimArm, SimCamera, SimFaults,
    SimHand, WorldHandle, render_sensor,
};
pub use hand_model::{FingertipKinematics, UrdfHand};
pub use lab::{JIG_PIN_RADIUS_MM, SimLab, SimLabConfig};
pub use material::{Material, MaterialProperties, SheetFootprint, SheetFriction, SheetSpec};
pub use optics::{
    DarkeningLaw, IndentationField, NoiseTable, OpticsParams, SensorOptics, rtac_intrinsics,
};
pub use scene::{HandStart, Scene, SceneSpread, mix_seed};
pub use sheet::{
    DOME_STIFFNESS_N_PER_MM, PINCH_COMPRESSION_M, SheetState, SheetStep, buckling_resistance_n,
};
pub use stamps::{HeightMap, Stamp};
pub use terrain::{BOOK_HEIGHT_M, Terrain, TerrainSpec};
pub use world::{
    ActuationErrors, ActuationSpread, ContactFrame, DomeContact, DomeSamples, HOME_CLEARANCE_M,
    Indenter, MAX_INDENTATION_MM, MotorModel, PERCEPTION_LAYER_MM, PHYSICS_STEP_NS, PointContact,
    READY_POSE_RAD, SimErrors, SimWorld, home_wrist_pose,
};
