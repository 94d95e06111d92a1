//! Look-ups in a parsed URDF: joints by name, and fixed transforms between links.

use std::collections::{HashMap, HashSet};

use nalgebra::{Isometry3, Translation3, Unit, UnitQuaternion, Vector3};
use urdf_rs::{Joint, JointType, Robot};

use crate::KinematicsError;

/// A URDF's links and joints, indexed by name for building kinematic chains (allocates;
/// used at load time only).
pub(crate) struct UrdfTree<'a> {
    joints_by_name: HashMap<&'a str, &'a Joint>,
    joint_by_child_link: HashMap<&'a str, &'a Joint>,
    links: HashSet<&'a str>,
}

impl<'a> UrdfTree<'a> {
    pub(crate) fn new(robot: &'a Robot) -> Self {
        Self {
            joints_by_name: robot.joints.iter().map(|j| (j.name.as_str(), j)).collect(),
            joint_by_child_link: robot
                .joints
                .iter()
                .map(|j| (j.child.link.as_str(), j))
                .collect(),
            links: robot.links.iter().map(|l| l.name.as_str()).collect(),
        }
    }

    pub(crate) fn link(&self, name: &str) -> Result<(), KinematicsError> {
        if self.links.contains(name) {
            Ok(())
        } else {
            Err(KinematicsError::MissingLink(name.to_owned()))
        }
    }

    /// The revolute joint `name` and its unit axis (in the joint frame).
    pub(crate) fn revolute(
        &self,
        name: &str,
    ) -> Result<(&'a Joint, Unit<Vector3<f64>>), KinematicsError> {
        let joint = *self
            .joints_by_name
            .get(name)
            .ok_or_else(|| KinematicsError::MissingJoint(name.to_owned()))?;
        if joint.joint_type != JointType::Revolute {
            return Err(KinematicsError::NotRevolute {
                joint: name.to_owned(),
                found: format!("{:?}", joint.joint_type),
            });
        }
        let axis = Unit::try_new(Vector3::from(*joint.axis.xyz), 1e-9)
            .ok_or_else(|| KinematicsError::ZeroAxis(name.to_owned()))?;
        Ok((joint, axis))
    }

    /// Walks from `descendant` towards the root through fixed joints and stops at the first
    /// link for which `is_target` holds (possibly `descendant` itself). Returns that link and
    /// `target_from_descendant`.
    pub(crate) fn fixed_path_up(
        &self,
        descendant: &'a str,
        is_target: impl Fn(&str) -> bool,
    ) -> Result<(&'a str, Isometry3<f64>), KinematicsError> {
        self.link(descendant)?;
        let mut link = descendant;
        let mut link_from_descendant = Isometry3::identity();
        while !is_target(link) {
            let joint = self.joint_by_child_link.get(link).ok_or_else(|| {
                KinematicsError::NotConnected {
                    descendant: descendant.to_owned(),
                }
            })?;
            if joint.joint_type != JointType::Fixed {
                return Err(KinematicsError::UnexpectedMovableJoint {
                    joint: joint.name.clone(),
                    descendant: descendant.to_owned(),
                });
            }
            link_from_descendant = origin(joint) * link_from_descendant;
            link = joint.parent.link.as_str();
        }
        Ok((link, link_from_descendant))
    }

    /// The joints from `ancestor` down to `descendant`, ancestor side first.
    pub(crate) fn path_down(
        &self,
        ancestor: &str,
        descendant: &'a str,
    ) -> Result<Vec<&'a Joint>, KinematicsError> {
        self.link(ancestor)?;
        self.link(descendant)?;
        let mut path = Vec::new();
        let mut link = descendant;
        while link != ancestor {
            let joint = self.joint_by_child_link.get(link).ok_or_else(|| {
                KinematicsError::NotConnected {
                    descendant: descendant.to_owned(),
                }
            })?;
            path.push(*joint);
            link = joint.parent.link.as_str();
        }
        path.reverse();
        Ok(path)
    }
}

/// `parent_from_joint` of a joint at zero angle: URDF origin, rpy applied roll, pitch, yaw
/// about fixed axes (nalgebra's `from_euler_angles` has the same convention).
pub(crate) fn origin(joint: &Joint) -> Isometry3<f64> {
    let [x, y, z] = *joint.origin.xyz;
    let [roll, pitch, yaw] = *joint.origin.rpy;
    Isometry3::from_parts(
        Translation3::new(x, y, z),
        UnitQuaternion::from_euler_angles(roll, pitch, yaw),
    )
}
