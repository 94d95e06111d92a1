//! Where the fingertip sensors are, given the wrist pose and the joint angles.

use nalgebra::{Isometry3, Point3, UnitQuaternion, Vector3};
use pptac_devices::{Finger, JOINT_COUNT, JOINTS, JointVector};

/// A sphere of a link's or the palm's collision geometry, world, metres.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CollisionSphere {
    /// The finger whose link carries it; `None` for the palm.
    pub finger: Option<Finger>,
    /// Centre, world, m.
    pub centre_m: Point3<f64>,
    /// Radius, m.
    pub radius_m: f64,
}

/// Spheres along each collision cylinder of a link (its two ends and its middle).
const SPHERES_PER_LINK: usize = 3;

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

    /// The hand's links and palm as spheres that can meet the terrain (the domes aside), in
    /// `out` (cleared first). Default: none, for a hand without link geometry.
    fn collision_spheres(
        &self,
        _world_from_wrist: &Isometry3<f64>,
        _position_rad: &JointVector,
        out: &mut Vec<CollisionSphere>,
    ) {
        out.clear();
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

    /// The URDF's collision cylinders of the 16 links, each as spheres of its radius at its
    /// ends and middle, and its palm box as a 3 x 3 grid of spheres of half its thickness
    /// filling its face.
    fn collision_spheres(
        &self,
        world_from_wrist: &Isometry3<f64>,
        position_rad: &JointVector,
        out: &mut Vec<CollisionSphere>,
    ) {
        out.clear();
        let mut pose = pptac_kinematics::HandPose::default();
        self.hand.forward(world_from_wrist, position_rad, &mut pose);
        for (joint, world_from_joint) in pose.world_from_joint.iter().enumerate() {
            let Some(cylinder) = self.hand.link_cylinder(joint) else {
                continue;
            };
            let world_from_cylinder = world_from_joint * cylinder.link_from_cylinder;
            for k in 0..SPHERES_PER_LINK {
                let along = (k as f64 / (SPHERES_PER_LINK - 1) as f64 - 0.5) * cylinder.length_m;
                out.push(CollisionSphere {
                    finger: Some(JOINTS[joint].finger),
                    centre_m: world_from_cylinder * Point3::new(0.0, 0.0, along),
                    radius_m: cylinder.radius_m,
                });
            }
        }
        if let Some(palm) = self.hand.palm_box() {
            let world_from_box = pose.world_from_palm * palm.palm_from_box;
            let half = palm.half_size_m;
            // Spheres as thick as the box, their centres on its mid-plane, filling its face.
            let radius_m = half.z.min(half.x).min(half.y);
            for i in [-1.0, 0.0, 1.0] {
                for j in [-1.0, 0.0, 1.0] {
                    let centre = Point3::new(i * (half.x - radius_m), j * (half.y - radius_m), 0.0);
                    out.push(CollisionSphere {
                        finger: None,
                        centre_m: world_from_box * centre,
                        radius_m,
                    });
                }
            }
        }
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
