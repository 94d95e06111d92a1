//! A simulated lab on the URDF hand and a stepped clock, for tests that step its world.

#![allow(dead_code)]

use std::sync::Arc;

use pptac_devices::LabClock;
use pptac_sim::{SimLab, SimLabConfig, UrdfHand};

/// The default simulated lab on the embedded URDF hand, its clock stepped by the test.
pub fn urdf_lab() -> SimLab {
    let hand = Arc::new(UrdfHand::pptac().expect("the embedded URDF loads"));
    SimLab::new(
        &SimLabConfig::default(),
        Arc::new(LabClock::stepped()),
        hand,
    )
}
