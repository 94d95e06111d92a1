//! Helpers shared by the integration tests.
#![allow(dead_code)]

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use pptac_devices::{JOINT_COUNT, JOINTS};

/// A small deterministic generator (splitmix64), so that tests need no rand crate.
pub struct Sampler(u64);

impl Sampler {
    pub fn new(seed: u64) -> Self {
        Self(seed)
    }

    /// Uniform in [0, 1).
    pub fn unit(&mut self) -> f64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        (z ^ (z >> 31)) as f64 / (u64::MAX as f64 + 1.0)
    }

    pub fn uniform(&mut self, low: f64, high: f64) -> f64 {
        low + (high - low) * self.unit()
    }

    /// Joint angles inside the hand's limits.
    pub fn hand_q(&mut self) -> [f64; JOINT_COUNT] {
        std::array::from_fn(|k| self.uniform(JOINTS[k].lower_rad, JOINTS[k].upper_rad))
    }

    /// A wrist pose within a metre of the origin, any orientation.
    pub fn pose(&mut self) -> Isometry3<f64> {
        let t = Translation3::new(
            self.uniform(-1.0, 1.0),
            self.uniform(-1.0, 1.0),
            self.uniform(-1.0, 1.0),
        );
        let w = Vector3::new(
            self.uniform(-3.0, 3.0),
            self.uniform(-3.0, 3.0),
            self.uniform(-3.0, 3.0),
        );
        Isometry3::from_parts(t, UnitQuaternion::from_scaled_axis(w))
    }
}
