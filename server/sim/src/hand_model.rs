//! Where the fingertip sensors are, given the wrist pose and the joint angles.

use nalgebra::{Isometry3, Point3, UnitQuaternion, Vector3};
use pptac_devices::{Finger, JOINT_COUNT, JOINTS, JointVector};

/// Poses of the four R-Tac sensor frames (origin at the centre of the dome's base, z along
/// the dome axis, out of the fingertip), in the world, metres, in [`pptac_devices::Finger::ALL`] order.
pub trait FingertipKinematics: Send + Sync {
    /// World-from-sensor transforms of the four sensors.
    fn world_from_sensors(
        &self,
        world_from_wrist: &Isometry3<f64>,
        position_rad: &JointVector,
    ) -> [Isometry3<f64>; 4];

    /// Wrist orientation that holds the palm level, back up, fingers along world +x.
    fn level_wrist_rotation(&self) -> UnitQuaternion<f64> {
        UnitQuaternion::identity()
    }

    /// Torque about each joint's axis from forces on the four fingertips (world, N, each
    /// applied at `point_sensor_m` of its sensor's frame, `Finger::ALL` order), N m: what
    /// the motors hold against. By central differences of the point's position here; a
    /// kinematics with its joint axes at hand does better.
    fn joint_torques_nm(
        &self,
        world_from_wrist: &Isometry3<f64>,
        position_rad: &JointVector,
        point_sensor_m: &Point3<f64>,
        forces_world_n: &[Vector3<f64>; 4],
    ) -> JointVector {
        let step_rad = 1e-6;
        std::array::from_fn(|joint| {
            let finger = JOINTS[joint].finger.index();
            if forces_world_n[finger] == Vector3::zeros() {
                return 0.0;
            }
            let at = |delta: f64| {
                let mut q = *position_rad;
                q[joint] += delta;
                self.world_from_sensors(world_from_wrist, &q)[finger] * point_sensor_m
            };
            let moved = (at(step_rad) - at(-step_rad)) / (2.0 * step_rad);
            moved.dot(&forces_world_n[finger])
        })
    }
}

/// The hand's URDF kinematics (`urdf/fr3_pptac.urdf`, wrist = the FR3 flange).
pub struct UrdfHand {
    hand: pptac_kinematics::HandKinematics,
}

impl UrdfHand {
    /// Loads the URDF embedded in the kinematics crate.
    pub fn pptac() -> Result<Self, pptac_kinematics::KinematicsError> {
        Ok(Self {
            hand: pptac_kinematics::HandKinematics::pptac()?,
        })
    }
}

impl FingertipKinematics for UrdfHand {
    fn world_from_sensors(
        &self,
        world_from_wrist: &Isometry3<f64>,
        position_rad: &JointVector,
    ) -> [Isometry3<f64>; 4] {
        let mut pose = pptac_kinematics::HandPose::default();
        self.hand.forward(world_from_wrist, position_rad, &mut pose);
        pose.world_from_sensor
    }

    fn level_wrist_rotation(&self) -> UnitQuaternion<f64> {
        self.hand.wrist_from_palm().inverse().rotation
    }

    fn joint_torques_nm(
        &self,
        world_from_wrist: &Isometry3<f64>,
        position_rad: &JointVector,
        point_sensor_m: &Point3<f64>,
        forces_world_n: &[Vector3<f64>; 4],
    ) -> JointVector {
        let mut pose = pptac_kinematics::HandPose::default();
        self.hand.forward(world_from_wrist, position_rad, &mut pose);
        let mut torques = [0.0; JOINT_COUNT];
        for (joint, torque) in torques.iter_mut().enumerate() {
            let finger: Finger = JOINTS[joint].finger;
            let force = forces_world_n[finger.index()];
            let point = pose.world_from_sensor[finger.index()] * point_sensor_m;
            let lever = point - pose.joint_origin_world_m[joint];
            *torque = pose.joint_axis_world[joint].cross(&lever).dot(&force);
        }
        torques
    }
}
