//! Kinematics of the PP-Tac hand (16 joints, an R-Tac dome on each finger) on a Franka
//! Research 3, built from the URDF files in `urdf/` (see `docs/kinematics.md`).
//!
//! * [`HandKinematics`]: forward kinematics of the hand for a wrist pose and 16 joint angles
//!   (joint frames, the 17 policy keypoints, dome centres and axes, camera frames) and the
//!   analytic Jacobians of the dome centres, dome axes and keypoints with respect to the 16
//!   joints and the wrist's 6 degrees of freedom. No allocation after construction.
//! * [`ArmKinematics`]: forward kinematics and geometric Jacobian of the FR3 (7 joints ->
//!   flange).
//!
//! Units: metres and radians. Transforms are named `a_from_b` (they map b coordinates to a).
//! The wrist is the arm's flange (`fr3_flange`), as in `pptac_devices::WristPose`.

mod arm;
mod hand;
mod tree;

pub use arm::{ARM_JOINT_COUNT, ArmJacobian, ArmKinematics};
pub use hand::{
    HAND_DOF, HandJacobians, HandKinematics, HandPose, KEYPOINT_COUNT, LinkCylinder, PalmBox,
    PointJacobian, WRIST_ROTATION_COLUMN, WRIST_TRANSLATION_COLUMN,
};

/// The hand alone (root link `palm`), as written by `urdf/generate_urdf.py`.
pub const PPTAC_HAND_URDF: &str = include_str!("../../pptac_hand.urdf");

/// The FR3 arm (root link `fr3_link0`, flange `fr3_flange`) carrying the hand.
pub const FR3_PPTAC_URDF: &str = include_str!("../../fr3_pptac.urdf");

/// Name of the wrist link in [`FR3_PPTAC_URDF`]: the FR3 flange.
pub const WRIST_LINK: &str = "fr3_flange";

/// Name of the arm's base link in [`FR3_PPTAC_URDF`].
pub const ARM_BASE_LINK: &str = "fr3_link0";

/// Name of the hand's root link in both URDF files.
pub const PALM_LINK: &str = "palm";

/// Why a URDF could not be turned into a kinematic model.
#[derive(Debug, thiserror::Error)]
pub enum KinematicsError {
    /// The text is not a URDF urdf-rs can read.
    #[error("cannot parse URDF: {0}")]
    Parse(#[from] urdf_rs::UrdfError),
    /// A link the model needs is absent.
    #[error("URDF has no link `{0}`")]
    MissingLink(String),
    /// A joint the model needs is absent.
    #[error("URDF has no joint `{0}`")]
    MissingJoint(String),
    /// A joint that must be revolute is of another type.
    #[error("joint `{joint}` is {found}, expected revolute")]
    NotRevolute {
        /// The joint's name.
        joint: String,
        /// Its type as written in the URDF.
        found: String,
    },
    /// A revolute joint's axis has zero length.
    #[error("joint `{0}` has a zero axis")]
    ZeroAxis(String),
    /// Walking up from a link never reached the link it should hang from.
    #[error("link `{descendant}` is not connected to the expected ancestor")]
    NotConnected {
        /// The link walked up from.
        descendant: String,
    },
    /// A movable joint sits where only fixed joints are expected.
    #[error("movable joint `{joint}` above link `{descendant}` is not part of the model")]
    UnexpectedMovableJoint {
        /// The movable joint found.
        joint: String,
        /// The link walked up from.
        descendant: String,
    },
    /// A finger's four joints do not form one chain hanging from the wrist.
    #[error("the joints of finger `{0}` do not form one serial chain below the wrist")]
    NotASerialChain(&'static str),
    /// A chain of the arm has another number of revolute joints than 7.
    #[error("expected {expected} revolute joints from `{base}` to `{flange}`, found {found}")]
    WrongJointCount {
        /// Base link of the chain.
        base: String,
        /// Tip link of the chain.
        flange: String,
        /// Revolute joints expected.
        expected: usize,
        /// Revolute joints found.
        found: usize,
    },
    /// A dome link lacks the sphere collision whose radius defines the dome.
    #[error("dome link `{0}` has no sphere collision geometry (its radius is the dome's)")]
    MissingDomeSphere(String),
}

/// Parses URDF text (thin wrapper over urdf-rs, so that callers need not depend on it).
pub fn parse_urdf(xml: &str) -> Result<urdf_rs::Robot, KinematicsError> {
    Ok(urdf_rs::read_from_string(xml)?)
}
