//! Forward kinematics and Jacobian of the 7-joint Franka Research 3 (base -> flange).

use nalgebra::{Isometry3, SMatrix, Unit, UnitQuaternion, Vector3};
use urdf_rs::{JointType, Robot};

use crate::KinematicsError;
use crate::tree::{UrdfTree, origin};

/// Number of arm joints.
pub const ARM_JOINT_COUNT: usize = 7;

/// Geometric Jacobian of the flange, base frame: rows 0-2 the flange origin's linear velocity
/// (m/s per rad/s), rows 3-5 the flange's angular velocity (rad/s per rad/s).
pub type ArmJacobian = SMatrix<f64, 6, ARM_JOINT_COUNT>;

#[derive(Debug, Clone, Copy)]
struct ArmJoint {
    previous_from_joint_zero: Isometry3<f64>,
    axis: Unit<Vector3<f64>>,
}

/// Kinematic model of a 7-joint serial arm built from a URDF (the FR3 in
/// [`crate::FR3_PPTAC_URDF`]). Evaluating it does not allocate.
#[derive(Debug, Clone)]
pub struct ArmKinematics {
    joints: [ArmJoint; ARM_JOINT_COUNT],
    last_from_flange: Isometry3<f64>,
    names: [String; ARM_JOINT_COUNT],
    limits_rad: [(f64, f64); ARM_JOINT_COUNT],
    velocity_limits_rad_s: [f64; ARM_JOINT_COUNT],
}

impl ArmKinematics {
    /// The FR3 of [`crate::FR3_PPTAC_URDF`], from `fr3_link0` to `fr3_flange`.
    pub fn fr3() -> Result<Self, KinematicsError> {
        Self::from_urdf(
            &crate::parse_urdf(crate::FR3_PPTAC_URDF)?,
            crate::ARM_BASE_LINK,
            crate::WRIST_LINK,
        )
    }

    /// Builds the chain from `base_link` to `flange_link`, which must cross exactly 7
    /// revolute joints and otherwise only fixed ones.
    pub fn from_urdf(
        robot: &Robot,
        base_link: &str,
        flange_link: &str,
    ) -> Result<Self, KinematicsError> {
        let tree = UrdfTree::new(robot);
        let path = tree.path_down(base_link, flange_link)?;
        let mut joints = Vec::with_capacity(ARM_JOINT_COUNT);
        let mut names = Vec::with_capacity(ARM_JOINT_COUNT);
        let mut limits = Vec::with_capacity(ARM_JOINT_COUNT);
        let mut velocities = Vec::with_capacity(ARM_JOINT_COUNT);
        let mut pending = Isometry3::identity();
        for joint in path {
            match joint.joint_type {
                JointType::Fixed => pending *= origin(joint),
                JointType::Revolute => {
                    let (_, axis) = tree.revolute(&joint.name)?;
                    joints.push(ArmJoint {
                        previous_from_joint_zero: pending * origin(joint),
                        axis,
                    });
                    names.push(joint.name.clone());
                    limits.push((joint.limit.lower, joint.limit.upper));
                    velocities.push(joint.limit.velocity);
                    pending = Isometry3::identity();
                }
                _ => {
                    return Err(KinematicsError::UnexpectedMovableJoint {
                        joint: joint.name.clone(),
                        descendant: flange_link.to_owned(),
                    });
                }
            }
        }
        let wrong_count = |found| KinematicsError::WrongJointCount {
            base: base_link.to_owned(),
            flange: flange_link.to_owned(),
            expected: ARM_JOINT_COUNT,
            found,
        };
        let found = joints.len();
        Ok(Self {
            joints: joints.try_into().map_err(|_| wrong_count(found))?,
            last_from_flange: pending,
            names: names.try_into().map_err(|_| wrong_count(found))?,
            limits_rad: limits.try_into().map_err(|_| wrong_count(found))?,
            velocity_limits_rad_s: velocities.try_into().map_err(|_| wrong_count(found))?,
        })
    }

    /// Joint names, base first.
    pub fn joint_names(&self) -> &[String; ARM_JOINT_COUNT] {
        &self.names
    }

    /// Lower and upper position limits, radians, as written in the URDF.
    pub fn joint_limits_rad(&self) -> &[(f64, f64); ARM_JOINT_COUNT] {
        &self.limits_rad
    }

    /// Velocity limits, rad/s, as written in the URDF.
    pub fn velocity_limits_rad_s(&self) -> &[f64; ARM_JOINT_COUNT] {
        &self.velocity_limits_rad_s
    }

    /// `base_from_flange` for joint angles `q_rad` (radians, base first).
    pub fn forward(&self, q_rad: &[f64; ARM_JOINT_COUNT]) -> Isometry3<f64> {
        self.joints
            .iter()
            .zip(q_rad)
            .fold(Isometry3::identity(), |base_from_previous, (joint, &q)| {
                base_from_previous * joint_transform(joint, q)
            })
            * self.last_from_flange
    }

    /// `base_from_flange` and the flange's geometric Jacobian (see [`ArmJacobian`]).
    pub fn forward_with_jacobian(
        &self,
        q_rad: &[f64; ARM_JOINT_COUNT],
        jacobian: &mut ArmJacobian,
    ) -> Isometry3<f64> {
        let mut origins = [Vector3::zeros(); ARM_JOINT_COUNT];
        let mut axes = [Vector3::zeros(); ARM_JOINT_COUNT];
        let mut base_from_joint = Isometry3::identity();
        for (i, (joint, &q)) in self.joints.iter().zip(q_rad).enumerate() {
            base_from_joint *= joint_transform(joint, q);
            origins[i] = base_from_joint.translation.vector;
            axes[i] = base_from_joint.rotation * joint.axis.into_inner();
        }
        let base_from_flange = base_from_joint * self.last_from_flange;
        let flange_m = base_from_flange.translation.vector;
        for i in 0..ARM_JOINT_COUNT {
            jacobian
                .fixed_view_mut::<3, 1>(0, i)
                .copy_from(&axes[i].cross(&(flange_m - origins[i])));
            jacobian.fixed_view_mut::<3, 1>(3, i).copy_from(&axes[i]);
        }
        base_from_flange
    }
}

fn joint_transform(joint: &ArmJoint, q_rad: f64) -> Isometry3<f64> {
    Isometry3::from_parts(
        joint.previous_from_joint_zero.translation,
        joint.previous_from_joint_zero.rotation
            * UnitQuaternion::from_axis_angle(&joint.axis, q_rad),
    )
}
