//! Collision and accuracy filtering of synthesised frames: finger against finger (dome
//! spheres, keypoints), links and palm into the terrain beyond the domes, unreached targets.

use nalgebra::{Point3, Vector3};
use pptac_devices::Finger;
use pptac_kinematics::{HandKinematics, HandPose, KEYPOINT_COUNT};

use crate::terrain::Ground;

/// Why a trajectory was dropped (the first failing check of the first failing frame).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Rejection {
    /// A dome centre ended farther from its target than
    /// [`CollisionLimits::max_dome_error_m`].
    Unreached,
    /// Two dome spheres overlap.
    DomeDome,
    /// Keypoints of two fingers closer than [`CollisionLimits::keypoint_gap_m`].
    KeypointKeypoint,
    /// A phalanx (a capsule of [`CollisionLimits::link_radius_m`] around the segments between
    /// joint origins and the dome centre), outside the dome sphere, below the terrain.
    FingerTerrain,
    /// A corner of the palm box below the terrain.
    PalmTerrain,
}

impl Rejection {
    /// Every rejection, in check order.
    pub const ALL: [Rejection; 5] = [
        Rejection::Unreached,
        Rejection::DomeDome,
        Rejection::KeypointKeypoint,
        Rejection::FingerTerrain,
        Rejection::PalmTerrain,
    ];

    /// Snake-case name used in metadata (`unreached`, `dome_dome`, ...).
    pub fn name(self) -> &'static str {
        match self {
            Rejection::Unreached => "unreached",
            Rejection::DomeDome => "dome_dome",
            Rejection::KeypointKeypoint => "keypoint_keypoint",
            Rejection::FingerTerrain => "finger_terrain",
            Rejection::PalmTerrain => "palm_terrain",
        }
    }
}

/// Thresholds of the filter, metres.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CollisionLimits {
    /// Largest accepted distance of a dome centre to its target.
    pub max_dome_error_m: f64,
    /// Smallest accepted gap between two dome spheres (centre distance minus both radii).
    pub dome_gap_m: f64,
    /// Smallest accepted distance between keypoints of two different fingers (twice the
    /// phalanx radius: the links' cylinders would touch).
    pub keypoint_gap_m: f64,
    /// Radius of the phalanx capsules (the URDF's link cylinders, 10 mm).
    pub link_radius_m: f64,
    /// How far a phalanx capsule or a palm corner may sink below the terrain.
    pub terrain_tolerance_m: f64,
    /// Points sampled per segment of a finger for the terrain check.
    pub samples_per_segment: usize,
}

impl Default for CollisionLimits {
    fn default() -> Self {
        Self {
            max_dome_error_m: 1e-3,
            dome_gap_m: 0.0,
            keypoint_gap_m: 0.02,
            link_radius_m: 0.010,
            terrain_tolerance_m: 1e-3,
            samples_per_segment: 4,
        }
    }
}

/// The palm collision box in the palm frame, metres: `urdf/generate_urdf.py`'s
/// `PALM_SIZE_M` (95 x 120 x 30 mm) from the palm base 45 mm behind the palm origin.
const PALM_BOX_X_M: [f64; 2] = [-0.045, 0.050];
const PALM_BOX_HALF_Y_M: f64 = 0.060;
const PALM_BOX_HALF_Z_M: f64 = 0.015;

/// Finger of keypoint slot `slot` (`HandPose::keypoint_world_m` order: four slots per finger
/// in bus order index, middle, ring, thumb; the palm last, `None`).
fn keypoint_finger(slot: usize) -> Option<usize> {
    const BUS_FINGERS: [Finger; 4] = [Finger::Index, Finger::Middle, Finger::Ring, Finger::Thumb];
    BUS_FINGERS.get(slot / 4).map(|f| f.index())
}

/// Checks one frame (pose from forward kinematics, the terrain at that frame, targets for
/// the accuracy check); `None` when it passes.
pub(crate) fn check_frame(
    hand: &HandKinematics,
    pose: &HandPose,
    targets: &[Point3<f64>; 4],
    ground: &Ground<'_>,
    limits: &CollisionLimits,
) -> Option<Rejection> {
    let centres = &pose.dome_centre_world_m;
    if centres
        .iter()
        .zip(targets)
        .any(|(c, t)| (c - t).norm_squared() > limits.max_dome_error_m.powi(2))
    {
        return Some(Rejection::Unreached);
    }
    for a in 0..4 {
        for b in a + 1..4 {
            let reach = hand.dome_radius_m(Finger::ALL[a])
                + hand.dome_radius_m(Finger::ALL[b])
                + limits.dome_gap_m;
            if (centres[a] - centres[b]).norm_squared() < reach * reach {
                return Some(Rejection::DomeDome);
            }
        }
    }
    let keypoints = &pose.keypoint_world_m;
    let gap2 = limits.keypoint_gap_m * limits.keypoint_gap_m;
    for a in 0..KEYPOINT_COUNT - 1 {
        for b in a + 1..KEYPOINT_COUNT - 1 {
            if keypoint_finger(a) != keypoint_finger(b)
                && (keypoints[a] - keypoints[b]).norm_squared() < gap2
            {
                return Some(Rejection::KeypointKeypoint);
            }
        }
    }
    for finger in Finger::ALL {
        let f = finger.index();
        let radius = hand.dome_radius_m(finger);
        let chain = hand.chain(finger);
        let mut points = [Point3::origin(); 5];
        for (point, &k) in points.iter_mut().zip(chain) {
            *point = pose.joint_origin_world_m[k];
        }
        points[4] = centres[f];
        let n = limits.samples_per_segment.max(1);
        for segment in points.windows(2) {
            for s in 0..=n {
                let p = segment[0] + (segment[1] - segment[0]) * (s as f64 / n as f64);
                if (p - centres[f]).norm_squared() < radius * radius {
                    continue; // inside the dome: pressing in there is the point of the motion
                }
                let ground = ground.height_m(finger, [p.x, p.y]);
                if p.z - limits.link_radius_m < ground - limits.terrain_tolerance_m {
                    return Some(Rejection::FingerTerrain);
                }
            }
        }
    }
    for x in PALM_BOX_X_M {
        for y in [-PALM_BOX_HALF_Y_M, PALM_BOX_HALF_Y_M] {
            for z in [-PALM_BOX_HALF_Z_M, PALM_BOX_HALF_Z_M] {
                let corner = pose.world_from_palm * Point3::from(Vector3::new(x, y, z));
                let ground = ground.palm_height_m([corner.x, corner.y]);
                if corner.z < ground - limits.terrain_tolerance_m {
                    return Some(Rejection::PalmTerrain);
                }
            }
        }
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{PinchMotion, Terrain};
    use nalgebra::{Isometry3, Translation3};

    fn posed(hand: &HandKinematics, motion: &PinchMotion, lift_m: f64) -> HandPose {
        let mut pose = HandPose::default();
        let wrist = Translation3::new(0.0, 0.0, lift_m) * motion.initial_world_from_wrist();
        hand.forward(&wrist, &motion.initial_q_rad, &mut pose);
        pose
    }

    #[test]
    fn the_nominal_pose_passes_and_each_fault_is_caught() {
        let hand = HandKinematics::pptac().unwrap();
        let motion = PinchMotion::nominal(&hand);
        let limits = CollisionLimits::default();
        let terrain = Terrain::flat();
        let pose = posed(&hand, &motion, 0.0);
        let targets = pose.dome_centre_world_m;
        assert_eq!(
            check_frame(&hand, &pose, &targets, &terrain.at_frame(0.0), &limits),
            None
        );

        let mut far = targets;
        far[2].x += 2e-3;
        assert_eq!(
            check_frame(&hand, &pose, &far, &terrain.at_frame(0.0), &limits),
            Some(Rejection::Unreached)
        );

        // Two domes on top of each other.
        let mut crossed = pose.clone();
        crossed.dome_centre_world_m[2] =
            crossed.dome_centre_world_m[1] + Vector3::new(0.0, 0.02, 0.0);
        assert_eq!(
            check_frame(
                &hand,
                &crossed,
                &crossed.dome_centre_world_m,
                &terrain.at_frame(0.0),
                &limits
            ),
            Some(Rejection::DomeDome)
        );

        let mut touching = pose.clone();
        touching.keypoint_world_m[5] = touching.keypoint_world_m[1] + Vector3::new(0.0, 0.0, 0.01);
        assert_eq!(
            check_frame(&hand, &touching, &targets, &terrain.at_frame(0.0), &limits),
            Some(Rejection::KeypointKeypoint)
        );

        // The same hand 3 cm lower: phalanges (or the palm) go through the table.
        let sunk = posed(&hand, &motion, -0.03);
        let rejection = check_frame(
            &hand,
            &sunk,
            &sunk.dome_centre_world_m,
            &terrain.at_frame(0.0),
            &limits,
        );
        assert!(
            matches!(
                rejection,
                Some(Rejection::FingerTerrain | Rejection::PalmTerrain)
            ),
            "{rejection:?}"
        );

        // The palm alone 30 cm lower (fingers untouched): palm collision.
        let mut palm_low = pose.clone();
        palm_low.world_from_palm =
            Isometry3::translation(0.0, 0.0, -0.3) * palm_low.world_from_palm;
        assert_eq!(
            check_frame(
                &hand,
                &palm_low,
                &targets,
                &Terrain::flat().at_frame(0.0),
                &limits
            ),
            Some(Rejection::PalmTerrain)
        );
    }
}
