//! Forward kinematics and Jacobians of the 16-joint hand below a free wrist pose.

use nalgebra::{Isometry3, Matrix3, Point3, SMatrix, Unit, UnitQuaternion, Vector3};
use pptac_devices::{Finger, JOINT_COUNT, JOINTS};
use urdf_rs::{Geometry, Robot};

use crate::KinematicsError;
use crate::tree::{UrdfTree, origin};

const FINGER_COUNT: usize = 4;
const CHAIN_LENGTH: usize = 4;

/// Number of hand keypoints of the policy state (see [`HandPose::keypoint_world_m`]).
pub const KEYPOINT_COUNT: usize = 17;

/// Columns of a hand Jacobian: the 16 joints (order of `pptac_devices::JOINTS`), then the
/// wrist translation (x, y, z, metres) and the wrist rotation vector (world axes, radians).
pub const HAND_DOF: usize = JOINT_COUNT + 6;

/// First column of the wrist translation in a [`PointJacobian`].
pub const WRIST_TRANSLATION_COLUMN: usize = JOINT_COUNT;

/// First column of the wrist rotation in a [`PointJacobian`]. The rotation is a small
/// rotation vector `w` in world axes applied about the wrist origin:
/// `world_from_wrist(w) = (t, exp(w) * R)` for `world_from_wrist = (t, R)`.
pub const WRIST_ROTATION_COLUMN: usize = JOINT_COUNT + 3;

/// Derivative of a world point (metres) or unit vector with respect to the [`HAND_DOF`]
/// coordinates: metres per radian for joints and wrist rotation, 1 for wrist translation.
pub type PointJacobian = SMatrix<f64, 3, HAND_DOF>;

/// Name of each finger's tip keypoint, in [`Finger::ALL`] order.
const TIP_NAMES: [&str; FINGER_COUNT] = ["thumb_tip", "index_tip", "middle_tip", "ring_tip"];

/// One actuated joint: its frame at zero angle relative to its parent's frame (the previous
/// joint's frame, or the wrist for the first joint of a chain), fixed joints folded in.
#[derive(Debug, Clone, Copy)]
struct JointNode {
    parent_from_joint_zero: Isometry3<f64>,
    axis: Unit<Vector3<f64>>,
}

/// A link's collision cylinder from the URDF, in its joint's frame (the link frame).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LinkCylinder {
    /// The cylinder's frame in the link's: centred, its axis along z, metres.
    pub link_from_cylinder: Isometry3<f64>,
    /// Radius, m.
    pub radius_m: f64,
    /// Length along the axis, m.
    pub length_m: f64,
}

/// The palm's collision box from the URDF, in the palm frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PalmBox {
    /// The box's frame in the palm's: centred, its edges along the axes, metres.
    pub palm_from_box: Isometry3<f64>,
    /// Half of each side, m.
    pub half_size_m: Vector3<f64>,
}

/// Kinematic model of the hand, built once from a URDF; evaluating it does not allocate.
///
/// Per-finger arrays follow [`Finger::ALL`] (thumb, index, middle, ring: sensor order);
/// per-joint arrays and Jacobian columns follow `pptac_devices::JOINTS` (bus order).
#[derive(Debug, Clone)]
pub struct HandKinematics {
    joints: [JointNode; JOINT_COUNT],
    /// Joint indices of each finger from the wrist side to the distal link.
    chains: [[usize; CHAIN_LENGTH]; FINGER_COUNT],
    distal_from_sensor: [Isometry3<f64>; FINGER_COUNT],
    distal_from_dome: [Isometry3<f64>; FINGER_COUNT],
    distal_from_camera: [Isometry3<f64>; FINGER_COUNT],
    dome_radius_m: [f64; FINGER_COUNT],
    wrist_from_palm: Isometry3<f64>,
    /// First keypoint slot of each finger (bus order of fingers, four slots each).
    keypoint_base: [usize; FINGER_COUNT],
    keypoint_names: [&'static str; KEYPOINT_COUNT],
    limits_rad: [(f64, f64); JOINT_COUNT],
    /// Each joint's child link's collision cylinder, where the URDF gives one.
    link_cylinders: [Option<LinkCylinder>; JOINT_COUNT],
    palm_box: Option<PalmBox>,
}

/// Everything forward kinematics computes for one hand configuration, world frame, metres.
#[derive(Debug, Clone, PartialEq)]
pub struct HandPose {
    /// The wrist pose it was computed for.
    pub world_from_wrist: Isometry3<f64>,
    /// The palm frame (x towards the fingertips, y towards the thumb side, z out of the back).
    pub world_from_palm: Isometry3<f64>,
    /// Frame of each joint's child link (joint origin, rotated by the joint angle).
    pub world_from_joint: [Isometry3<f64>; JOINT_COUNT],
    /// Each joint's origin (a point on its axis), metres.
    pub joint_origin_world_m: [Point3<f64>; JOINT_COUNT],
    /// Each joint's unit axis in world coordinates (positive angle = right-hand rotation).
    pub joint_axis_world: [Unit<Vector3<f64>>; JOINT_COUNT],
    /// The 17 keypoints of the policy state, metres: per finger in bus order (index, middle,
    /// ring, thumb) the origins of its 2nd, 3rd and 4th joint then its fingertip (dome apex);
    /// the palm origin last. Names: [`HandKinematics::keypoint_names`].
    pub keypoint_world_m: [Point3<f64>; KEYPOINT_COUNT],
    /// R-Tac sensor frame of each finger, in metres (the calibration crate's sensor frame, which
    /// is in millimetres): origin on the dome axis at the sensor body's bottom face, z along the
    /// dome axis out of the elastomer, x towards the finger's palmar side. [`Finger::ALL`] order.
    pub world_from_sensor: [Isometry3<f64>; FINGER_COUNT],
    /// Contact frame of each dome: the sensor frame moved along z to the dome (hemisphere)
    /// centre. [`Finger::ALL`] order.
    pub world_from_dome: [Isometry3<f64>; FINGER_COUNT],
    /// Dome centres, metres ([`Finger::ALL`] order).
    pub dome_centre_world_m: [Point3<f64>; FINGER_COUNT],
    /// Dome axes (unit, outwards; [`Finger::ALL`] order).
    pub dome_axis_world: [Unit<Vector3<f64>>; FINGER_COUNT],
    /// Camera frames, OpenCV optical convention (z forward along the dome axis, x right,
    /// y down in the image; image down is the sensor's +x, the finger's palmar side).
    /// [`Finger::ALL`] order.
    pub world_from_camera: [Isometry3<f64>; FINGER_COUNT],
}

impl Default for HandPose {
    fn default() -> Self {
        Self {
            world_from_wrist: Isometry3::identity(),
            world_from_palm: Isometry3::identity(),
            world_from_joint: [Isometry3::identity(); JOINT_COUNT],
            joint_origin_world_m: [Point3::origin(); JOINT_COUNT],
            joint_axis_world: [Vector3::z_axis(); JOINT_COUNT],
            keypoint_world_m: [Point3::origin(); KEYPOINT_COUNT],
            world_from_sensor: [Isometry3::identity(); FINGER_COUNT],
            world_from_dome: [Isometry3::identity(); FINGER_COUNT],
            dome_centre_world_m: [Point3::origin(); FINGER_COUNT],
            dome_axis_world: [Vector3::z_axis(); FINGER_COUNT],
            world_from_camera: [Isometry3::identity(); FINGER_COUNT],
        }
    }
}

impl HandPose {
    /// The contact frame of one finger's dome (see [`HandPose::world_from_dome`]).
    pub fn dome(&self, finger: Finger) -> &Isometry3<f64> {
        &self.world_from_dome[finger.index()]
    }

    /// One finger's R-Tac sensor frame (see [`HandPose::world_from_sensor`]).
    pub fn sensor(&self, finger: Finger) -> &Isometry3<f64> {
        &self.world_from_sensor[finger.index()]
    }

    /// One finger's camera frame (see [`HandPose::world_from_camera`]).
    pub fn camera(&self, finger: Finger) -> &Isometry3<f64> {
        &self.world_from_camera[finger.index()]
    }
}

/// Jacobians of a [`HandPose`]'s points and axes with respect to the [`HAND_DOF`] coordinates.
#[derive(Debug, Clone, PartialEq)]
pub struct HandJacobians {
    /// d(dome centre)/d(coordinates), [`Finger::ALL`] order.
    pub dome_centre: [PointJacobian; FINGER_COUNT],
    /// d(dome axis)/d(coordinates) (per radian; zero for the wrist translation).
    pub dome_axis: [PointJacobian; FINGER_COUNT],
    /// d(keypoint)/d(coordinates), order of [`HandPose::keypoint_world_m`].
    pub keypoint: [PointJacobian; KEYPOINT_COUNT],
}

impl Default for HandJacobians {
    fn default() -> Self {
        Self {
            dome_centre: [PointJacobian::zeros(); FINGER_COUNT],
            dome_axis: [PointJacobian::zeros(); FINGER_COUNT],
            keypoint: [PointJacobian::zeros(); KEYPOINT_COUNT],
        }
    }
}

impl HandKinematics {
    /// The PP-Tac hand on its FR3 mount, from the embedded [`crate::FR3_PPTAC_URDF`]; the
    /// wrist is the flange ([`crate::WRIST_LINK`]).
    pub fn pptac() -> Result<Self, KinematicsError> {
        Self::from_urdf(
            &crate::parse_urdf(crate::FR3_PPTAC_URDF)?,
            crate::WRIST_LINK,
        )
    }

    /// Builds the model from a URDF holding the 16 joints of `pptac_devices::JOINTS`, a
    /// `palm` link, and per finger fixed links `<finger>_sensor`, `<finger>_dome` (with a
    /// sphere collision of the dome's radius) and `<finger>_camera` below its last joint.
    /// `wrist_link` is the frame whose pose [`HandKinematics::forward`] takes (`palm` for the
    /// hand alone, [`crate::WRIST_LINK`] for the hand on the arm).
    pub fn from_urdf(robot: &Robot, wrist_link: &str) -> Result<Self, KinematicsError> {
        let tree = UrdfTree::new(robot);
        tree.link(wrist_link)?;
        let (_, wrist_from_palm) = tree.fixed_path_up(crate::PALM_LINK, |l| l == wrist_link)?;

        let mut axes = [Vector3::z_axis(); JOINT_COUNT];
        let mut joint_urdf = Vec::with_capacity(JOINT_COUNT);
        let mut limits_rad = [(0.0, 0.0); JOINT_COUNT];
        for (k, spec) in JOINTS.iter().enumerate() {
            let (joint, axis) = tree.revolute(spec.name)?;
            axes[k] = axis;
            limits_rad[k] = (joint.limit.lower, joint.limit.upper);
            joint_urdf.push(joint);
        }
        let actuated_child = |link: &str| joint_urdf.iter().position(|j| j.child.link == link);

        // Parent of each joint: None = the wrist, Some(k) = joint k; fixed joints folded in.
        let mut parents = [None; JOINT_COUNT];
        let mut joints = [JointNode {
            parent_from_joint_zero: Isometry3::identity(),
            axis: Vector3::z_axis(),
        }; JOINT_COUNT];
        for (k, joint) in joint_urdf.iter().enumerate() {
            let (parent_link, parent_from_link) = tree.fixed_path_up(&joint.parent.link, |l| {
                l == wrist_link || actuated_child(l).is_some()
            })?;
            parents[k] = if parent_link == wrist_link {
                None
            } else {
                actuated_child(parent_link)
            };
            joints[k] = JointNode {
                parent_from_joint_zero: parent_from_link * origin(joint),
                axis: axes[k],
            };
        }

        let mut chains = [[0; CHAIN_LENGTH]; FINGER_COUNT];
        let mut distal_from_sensor = [Isometry3::identity(); FINGER_COUNT];
        let mut distal_from_dome = [Isometry3::identity(); FINGER_COUNT];
        let mut distal_from_camera = [Isometry3::identity(); FINGER_COUNT];
        let mut dome_radius_m = [0.0; FINGER_COUNT];
        for finger in Finger::ALL {
            let f = finger.index();
            chains[f] = serial_chain(finger, &parents)?;
            let distal_link = joint_urdf[chains[f][CHAIN_LENGTH - 1]].child.link.as_str();
            let frame = |suffix: &str| format!("{}_{suffix}", finger.name());
            let dome_link = frame("dome");
            let camera_link = frame("camera");
            distal_from_sensor[f] = below_distal(&tree, robot, &frame("sensor"), distal_link)?;
            distal_from_dome[f] = below_distal(&tree, robot, &dome_link, distal_link)?;
            distal_from_camera[f] = below_distal(&tree, robot, &camera_link, distal_link)?;
            dome_radius_m[f] = dome_sphere_radius(robot, &dome_link)?;
        }

        let mut keypoint_base = [0; FINGER_COUNT];
        let mut keypoint_names = ["palm"; KEYPOINT_COUNT];
        for bus_finger in 0..FINGER_COUNT {
            let finger = JOINTS[bus_finger * CHAIN_LENGTH].finger;
            let f = finger.index();
            let base = bus_finger * CHAIN_LENGTH;
            keypoint_base[f] = base;
            for i in 1..CHAIN_LENGTH {
                keypoint_names[base + i - 1] = JOINTS[chains[f][i]].name;
            }
            keypoint_names[base + CHAIN_LENGTH - 1] = TIP_NAMES[f];
        }

        let link_cylinders = std::array::from_fn(|k| {
            collision_of(robot, &joint_urdf[k].child.link).and_then(|(pose, geometry)| {
                match *geometry {
                    Geometry::Cylinder { radius, length } => Some(LinkCylinder {
                        link_from_cylinder: pose,
                        radius_m: radius,
                        length_m: length,
                    }),
                    _ => None,
                }
            })
        });
        let palm_box =
            collision_of(robot, crate::PALM_LINK).and_then(|(pose, geometry)| match geometry {
                Geometry::Box { size } => Some(PalmBox {
                    palm_from_box: pose,
                    half_size_m: Vector3::new(size[0], size[1], size[2]) * 0.5,
                }),
                _ => None,
            });

        Ok(Self {
            link_cylinders,
            palm_box,
            joints,
            chains,
            distal_from_sensor,
            distal_from_dome,
            distal_from_camera,
            dome_radius_m,
            wrist_from_palm,
            keypoint_base,
            keypoint_names,
            limits_rad,
        })
    }

    /// Lower and upper limit of each joint as written in the URDF, radians, JOINTS order.
    pub fn joint_limits_rad(&self) -> &[(f64, f64); JOINT_COUNT] {
        &self.limits_rad
    }

    /// Names of the keypoints of [`HandPose::keypoint_world_m`], in its order (joint names
    /// for joint origins, `<finger>_tip` for the dome apexes, `palm` for the palm origin).
    pub fn keypoint_names(&self) -> &[&'static str; KEYPOINT_COUNT] {
        &self.keypoint_names
    }

    /// Dome radius of a finger, metres (from the dome link's sphere in the URDF).
    pub fn dome_radius_m(&self, finger: Finger) -> f64 {
        self.dome_radius_m[finger.index()]
    }

    /// The collision cylinder of joint `joint`'s child link (JOINTS order), if the URDF
    /// gives one; it moves with [`HandPose::world_from_joint`].
    pub fn link_cylinder(&self, joint: usize) -> Option<&LinkCylinder> {
        self.link_cylinders.get(joint).and_then(Option::as_ref)
    }

    /// The palm's collision box, if the URDF gives one; it moves with
    /// [`HandPose::world_from_palm`].
    pub fn palm_box(&self) -> Option<&PalmBox> {
        self.palm_box.as_ref()
    }

    /// The fixed mount between the wrist and the palm.
    pub fn wrist_from_palm(&self) -> &Isometry3<f64> {
        &self.wrist_from_palm
    }

    /// Joint indices of a finger's chain, from the joint mounted on the palm to the distal
    /// one (for the fingers MCP, MCP-2, PIP, DIP; for the thumb CMC, CMC-2, MCP, IP).
    pub fn chain(&self, finger: Finger) -> &[usize; 4] {
        &self.chains[finger.index()]
    }

    /// Forward kinematics: fills `out` for the wrist pose `world_from_wrist` (metres) and
    /// joint angles `q_rad` (JOINTS order). Angles are not clamped to the limits.
    pub fn forward(
        &self,
        world_from_wrist: &Isometry3<f64>,
        q_rad: &[f64; JOINT_COUNT],
        out: &mut HandPose,
    ) {
        out.world_from_wrist = *world_from_wrist;
        out.world_from_palm = world_from_wrist * self.wrist_from_palm;
        for (f, chain) in self.chains.iter().enumerate() {
            let mut world_from_parent = *world_from_wrist;
            for &k in chain {
                let node = &self.joints[k];
                let parent_from_joint = Isometry3::from_parts(
                    node.parent_from_joint_zero.translation,
                    node.parent_from_joint_zero.rotation
                        * UnitQuaternion::from_axis_angle(&node.axis, q_rad[k]),
                );
                let world_from_joint = world_from_parent * parent_from_joint;
                out.world_from_joint[k] = world_from_joint;
                out.joint_origin_world_m[k] = Point3::from(world_from_joint.translation.vector);
                out.joint_axis_world[k] =
                    Unit::new_unchecked(world_from_joint.rotation * node.axis.into_inner());
                world_from_parent = world_from_joint;
            }
            let world_from_dome = world_from_parent * self.distal_from_dome[f];
            let dome_centre = Point3::from(world_from_dome.translation.vector);
            let dome_axis = Unit::new_unchecked(world_from_dome.rotation * Vector3::z());
            out.world_from_sensor[f] = world_from_parent * self.distal_from_sensor[f];
            out.world_from_dome[f] = world_from_dome;
            out.dome_centre_world_m[f] = dome_centre;
            out.dome_axis_world[f] = dome_axis;
            out.world_from_camera[f] = world_from_parent * self.distal_from_camera[f];

            let base = self.keypoint_base[f];
            let joint_keypoints = &mut out.keypoint_world_m[base..base + CHAIN_LENGTH - 1];
            for (keypoint, &k) in joint_keypoints.iter_mut().zip(&chain[1..]) {
                *keypoint = out.joint_origin_world_m[k];
            }
            out.keypoint_world_m[base + CHAIN_LENGTH - 1] =
                dome_centre + dome_axis.into_inner() * self.dome_radius_m[f];
        }
        out.keypoint_world_m[KEYPOINT_COUNT - 1] =
            Point3::from(out.world_from_palm.translation.vector);
    }

    /// Analytic Jacobians at `pose` (as filled by [`HandKinematics::forward`]); every entry
    /// of `out` is written.
    pub fn jacobians(&self, pose: &HandPose, out: &mut HandJacobians) {
        let wrist_m = pose.world_from_wrist.translation.vector;
        for (f, chain) in self.chains.iter().enumerate() {
            let centre = pose.dome_centre_world_m[f];
            point_jacobian(
                pose,
                chain,
                CHAIN_LENGTH,
                &centre,
                &wrist_m,
                &mut out.dome_centre[f],
            );
            direction_jacobian(pose, chain, &pose.dome_axis_world[f], &mut out.dome_axis[f]);
            let base = self.keypoint_base[f];
            for i in 1..=CHAIN_LENGTH {
                // Keypoint i-1 is the origin of joint i (moved by joints 0..i) or the tip.
                let point = pose.keypoint_world_m[base + i - 1];
                point_jacobian(
                    pose,
                    chain,
                    i,
                    &point,
                    &wrist_m,
                    &mut out.keypoint[base + i - 1],
                );
            }
        }
        let palm = pose.keypoint_world_m[KEYPOINT_COUNT - 1];
        point_jacobian(
            pose,
            &[],
            0,
            &palm,
            &wrist_m,
            &mut out.keypoint[KEYPOINT_COUNT - 1],
        );
    }

    /// [`HandKinematics::forward`] then [`HandKinematics::jacobians`].
    pub fn forward_with_jacobians(
        &self,
        world_from_wrist: &Isometry3<f64>,
        q_rad: &[f64; JOINT_COUNT],
        pose: &mut HandPose,
        jacobians: &mut HandJacobians,
    ) {
        self.forward(world_from_wrist, q_rad, pose);
        self.jacobians(pose, jacobians);
    }
}

/// Jacobian of a world point moved by the first `depth` joints of `chain` and the wrist.
fn point_jacobian(
    pose: &HandPose,
    chain: &[usize],
    depth: usize,
    point: &Point3<f64>,
    wrist_m: &Vector3<f64>,
    out: &mut PointJacobian,
) {
    out.columns_mut(0, JOINT_COUNT).fill(0.0);
    for &k in &chain[..depth] {
        let lever = point - pose.joint_origin_world_m[k];
        out.set_column(k, &pose.joint_axis_world[k].cross(&lever));
    }
    out.fixed_columns_mut::<3>(WRIST_TRANSLATION_COLUMN)
        .copy_from(&Matrix3::identity());
    out.fixed_columns_mut::<3>(WRIST_ROTATION_COLUMN)
        .copy_from(&minus_cross_matrix(&(point.coords - wrist_m)));
}

/// Jacobian of a world direction carried by the whole `chain` and the wrist.
fn direction_jacobian(
    pose: &HandPose,
    chain: &[usize],
    direction: &Unit<Vector3<f64>>,
    out: &mut PointJacobian,
) {
    out.fill(0.0);
    for &k in chain {
        out.set_column(k, &pose.joint_axis_world[k].cross(direction));
    }
    out.fixed_columns_mut::<3>(WRIST_ROTATION_COLUMN)
        .copy_from(&minus_cross_matrix(direction));
}

/// `M` with `M w = w x v` (the derivative of a vector rotated by a small rotation vector w).
fn minus_cross_matrix(v: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, v.z, -v.y, -v.z, 0.0, v.x, v.y, -v.x, 0.0)
}

/// The finger's joints ordered from the wrist outwards; each must hang from the previous.
fn serial_chain(
    finger: Finger,
    parents: &[Option<usize>; JOINT_COUNT],
) -> Result<[usize; CHAIN_LENGTH], KinematicsError> {
    let members: Vec<usize> = (0..JOINT_COUNT)
        .filter(|&k| JOINTS[k].finger == finger)
        .collect();
    let broken = || KinematicsError::NotASerialChain(finger.name());
    if members.len() != CHAIN_LENGTH {
        return Err(broken());
    }
    let mut chain = [0; CHAIN_LENGTH];
    let mut previous = None;
    for slot in &mut chain {
        let next = members
            .iter()
            .copied()
            .filter(|&k| parents[k] == previous)
            .collect::<Vec<_>>();
        let [only] = next[..] else {
            return Err(broken());
        };
        *slot = only;
        previous = Some(only);
    }
    Ok(chain)
}

/// `distal_from_link` of a link hanging below the distal link through fixed joints.
fn below_distal(
    tree: &UrdfTree<'_>,
    robot: &Robot,
    link: &str,
    distal_link: &str,
) -> Result<Isometry3<f64>, KinematicsError> {
    let name = robot
        .links
        .iter()
        .find(|l| l.name == link)
        .map(|l| l.name.as_str())
        .ok_or_else(|| KinematicsError::MissingLink(link.to_owned()))?;
    Ok(tree.fixed_path_up(name, |l| l == distal_link)?.1)
}

/// The first collision element of link `name`: its pose in the link frame and its geometry.
fn collision_of<'r>(robot: &'r Robot, name: &str) -> Option<(Isometry3<f64>, &'r Geometry)> {
    let collision = robot
        .links
        .iter()
        .find(|l| l.name == name)?
        .collision
        .first()?;
    let [x, y, z] = *collision.origin.xyz;
    let [roll, pitch, yaw] = *collision.origin.rpy;
    let pose = Isometry3::from_parts(
        nalgebra::Translation3::new(x, y, z),
        UnitQuaternion::from_euler_angles(roll, pitch, yaw),
    );
    Some((pose, &collision.geometry))
}

fn dome_sphere_radius(robot: &Robot, dome_link: &str) -> Result<f64, KinematicsError> {
    robot
        .links
        .iter()
        .filter(|l| l.name == dome_link)
        .flat_map(|l| l.collision.iter())
        .find_map(|c| match c.geometry {
            Geometry::Sphere { radius } => Some(radius),
            _ => None,
        })
        .ok_or_else(|| KinematicsError::MissingDomeSphere(dome_link.to_owned()))
}
