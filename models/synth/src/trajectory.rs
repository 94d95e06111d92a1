//! One dataset trajectory: sample a terrain and target depths from a seed, solve the 100
//! frames, assemble the 152-number states (velocities by finite differences), filter.

use nalgebra::{Point3, Vector3};
use pptac_devices::{Finger, JOINT_COUNT};
use pptac_kinematics::{HandKinematics, KEYPOINT_COUNT};
use pptac_state::{STATE_DIM, StateFrame, assemble};

use crate::collision::check_frame;
use crate::terrain::{splitmix64, unit_interval};
use crate::{
    CollisionLimits, LossWeights, PinchMotion, Rejection, SolverOptions, Terrain, TerrainKind,
    synthesize_with,
};

/// Time between two frames, seconds (20 Hz: a 100-frame motion lasts 5 s). An assumption of
/// this crate (the paper gives no rate); it only scales the velocity slices of the state.
pub const FRAME_PERIOD_S: f64 = 0.05;

/// How each trajectory is solved and filtered.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrajectoryOptions {
    /// Loss weights of the per-frame solve.
    pub weights: LossWeights,
    /// Stopping rules of the per-frame solve.
    pub solver: SolverOptions,
    /// Filter thresholds.
    pub collision: CollisionLimits,
    /// Time between frames, seconds (velocities are differences over it).
    pub frame_period_s: f64,
}

impl Default for TrajectoryOptions {
    fn default() -> Self {
        Self {
            weights: LossWeights::default(),
            solver: SolverOptions::default(),
            collision: CollisionLimits::default(),
            frame_period_s: FRAME_PERIOD_S,
        }
    }
}

/// What a trajectory is made from; a pure function of the dataset seed and the index.
#[derive(Debug, Clone, PartialEq)]
pub struct TrajectorySpec {
    /// Position in the dataset.
    pub index: u64,
    /// This trajectory's own seed: [`TrajectorySpec::seed_for`] of the dataset seed and index.
    pub seed: u64,
    /// The terrain.
    pub terrain: Terrain,
    /// Target deformation depth of each dome, metres, [`Finger::ALL`] order.
    pub target_depth_m: [f64; 4],
}

impl TrajectorySpec {
    /// The per-trajectory seed: a hash (two splitmix64 rounds) of the dataset seed and the
    /// index, so that trajectories do not depend on which thread or shard made them.
    pub fn seed_for(dataset_seed: u64, index: u64) -> u64 {
        let mut state = dataset_seed;
        let mut mixed = splitmix64(&mut state) ^ index;
        splitmix64(&mut mixed)
    }

    /// Draws the terrain kind (from `kind_weights`: relative weights of random tracks,
    /// plane, slope, book, curved), the terrain, and the target depths (uniform in
    /// `depth_range_m`, one per finger) for `index` of the dataset `dataset_seed`.
    pub fn sample(
        dataset_seed: u64,
        index: u64,
        kind_weights: &[(TerrainKind, f64)],
        depth_range_m: (f64, f64),
        pinch: crate::PinchFrame,
    ) -> Self {
        let seed = Self::seed_for(dataset_seed, index);
        let mut state = seed;
        let total: f64 = kind_weights.iter().map(|(_, w)| w.max(0.0)).sum();
        let mut pick = unit_interval(&mut state) * total;
        let mut kind = TerrainKind::RandomTracks;
        for &(k, w) in kind_weights {
            kind = k;
            if pick < w.max(0.0) {
                break;
            }
            pick -= w.max(0.0);
        }
        let target_depth_m = std::array::from_fn(|_| {
            depth_range_m.0 + unit_interval(&mut state) * (depth_range_m.1 - depth_range_m.0)
        });
        let terrain = match kind {
            TerrainKind::RandomTracks => Terrain::random(state.wrapping_add(seed)),
            other => Terrain::evaluation(other, pinch),
        };
        Self {
            index,
            seed,
            terrain,
            target_depth_m,
        }
    }
}

/// What the metadata records of one trajectory.
#[derive(Debug, Clone, PartialEq)]
pub struct TrajectoryMeta {
    /// Position in the dataset.
    pub index: u64,
    /// The trajectory's seed.
    pub seed: u64,
    /// Terrain kind.
    pub terrain_kind: TerrainKind,
    /// Control heights of random tracks, metres ([`Finger::ALL`] order, frames 0, 25, ... 100).
    pub terrain_control_heights_m: Option<[[f64; 5]; 4]>,
    /// Target depths, metres.
    pub target_depth_m: [f64; 4],
    /// Mean over frames of the solved loss (L_ee + L_delta + L_wrist, weighted).
    pub mean_loss: f64,
    /// Largest per-frame loss.
    pub max_loss: f64,
    /// Largest dome-centre error over all frames and fingers, metres.
    pub max_dome_error_m: f64,
    /// Mean Levenberg-Marquardt iterations per frame.
    pub mean_iterations: f64,
    /// Why it was dropped (`None`: kept) and at which frame.
    pub rejection: Option<(Rejection, usize)>,
}

/// A solved trajectory: its metadata and states.
#[derive(Debug, Clone, PartialEq)]
pub struct Trajectory {
    /// Metadata.
    pub meta: TrajectoryMeta,
    /// One 152-number state per frame (`pptac_state` layout).
    pub states: Vec<[f32; STATE_DIM]>,
}

/// The f64 quantities of one frame that the state holds, before differencing.
#[derive(Clone, Copy)]
struct Sample {
    keypoints: [Point3<f64>; KEYPOINT_COUNT],
    q: [f64; JOINT_COUNT],
    rotation_6d: [f64; 6],
    height: f64,
    depth_mm: [f64; 4],
}

/// Synthesises one trajectory of `nominal` (its target depths replaced by the spec's) into
/// `states` (one entry per frame; resized to the frame count). Allocates only the targets and
/// per-frame scratch.
pub fn synthesize_trajectory(
    hand: &HandKinematics,
    nominal: &PinchMotion,
    spec: &TrajectorySpec,
    options: &TrajectoryOptions,
    states: &mut Vec<[f32; STATE_DIM]>,
) -> TrajectoryMeta {
    let mut motion = nominal.clone();
    motion.target_depth_m = spec.target_depth_m;
    let targets = motion.dome_targets(hand, &spec.terrain);
    let mut samples: Vec<Sample> = Vec::with_capacity(targets.len());
    let (mut loss_sum, mut max_loss, mut max_error, mut iterations) = (0.0, 0.0f64, 0.0f64, 0);
    let mut rejection = None;
    synthesize_with(
        hand,
        &motion,
        &targets,
        &options.weights,
        &options.solver,
        |frame, pose| {
            let i = samples.len();
            let total = frame.loss.total();
            loss_sum += total;
            max_loss = max_loss.max(total);
            max_error = max_error.max(frame.max_dome_error_m());
            iterations += frame.iterations;
            let ground = spec.terrain.at_frame(i as f64);
            if rejection.is_none() {
                rejection = check_frame(
                    hand,
                    pose,
                    &frame.dome_target_world_m,
                    &ground,
                    &options.collision,
                )
                .map(|r| (r, i));
            }
            let depth_mm = std::array::from_fn(|f| {
                let finger = Finger::ALL[f];
                let c = pose.dome_centre_world_m[f];
                let (height, [gx, gy]) = ground.height_and_gradient(finger, [c.x, c.y]);
                let distance = (c.z - height) / (1.0 + gx * gx + gy * gy).sqrt();
                ((hand.dome_radius_m(finger) - distance) * 1e3).max(0.0)
            });
            samples.push(Sample {
                keypoints: pose.keypoint_world_m,
                q: frame.q_rad,
                rotation_6d: frame.wrist_rotation_6d,
                height: frame.wrist_height_m,
                depth_mm,
            });
        },
    );
    fill_states(&samples, options.frame_period_s, states);
    let n = samples.len().max(1) as f64;
    TrajectoryMeta {
        index: spec.index,
        seed: spec.seed,
        terrain_kind: spec.terrain.kind(),
        terrain_control_heights_m: spec.terrain.control_heights_m(),
        target_depth_m: spec.target_depth_m,
        mean_loss: loss_sum / n,
        max_loss,
        max_dome_error_m: max_error,
        mean_iterations: iterations as f64 / n,
        rejection,
    }
}

/// States with velocities by central differences (one-sided at both ends).
fn fill_states(samples: &[Sample], dt: f64, states: &mut Vec<[f32; STATE_DIM]>) {
    states.clear();
    let n = samples.len();
    for i in 0..n {
        let (a, b) = (i.saturating_sub(1), (i + 1).min(n - 1));
        let span = (b - a).max(1) as f64 * dt;
        let (sa, sb, s) = (&samples[a], &samples[b], &samples[i]);
        let rate = |x: f64, y: f64| (y - x) / span;
        states.push(assemble(&StateFrame {
            keypoint_world_m: s.keypoints,
            keypoint_velocity_world_m_s: std::array::from_fn(|k| {
                Vector3::from_fn(|c, _| rate(sa.keypoints[k][c], sb.keypoints[k][c]))
            }),
            q_rad: s.q,
            q_dot_rad_s: std::array::from_fn(|k| rate(sa.q[k], sb.q[k])),
            wrist_rotation_6d: s.rotation_6d,
            wrist_rotation_6d_rate_per_s: std::array::from_fn(|k| {
                rate(sa.rotation_6d[k], sb.rotation_6d[k])
            }),
            wrist_height_m: s.height,
            wrist_height_rate_m_s: rate(sa.height, sb.height),
            deformation_depth_mm: s.depth_mm,
        }));
    }
}
