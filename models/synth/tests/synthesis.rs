//! Synthesised pinch motions: targets reached on every terrain, limits kept, little wrist
//! motion, smooth joints, the state's velocities consistent.
#![allow(clippy::unwrap_used)] // test helpers unwrap like the tests themselves

use pptac_devices::{Finger, JOINT_COUNT};
use pptac_kinematics::HandKinematics;
use pptac_state::{
    DEFORMATION_DEPTH, JOINT_POSITION, JOINT_VELOCITY, STATE_DIM, WRIST_HEIGHT, WRIST_HEIGHT_RATE,
};
use pptac_synth::{
    FRAME_COUNT, FRAME_PERIOD_S, LossWeights, PinchMotion, Rejection, SolverOptions, SynthFrame,
    Terrain, TerrainKind, TerrainMix, TrajectoryMeta, TrajectoryOptions, TrajectorySpec,
    synthesize, synthesize_trajectory,
};

fn run(terrain: &Terrain) -> (HandKinematics, PinchMotion, Vec<SynthFrame>) {
    let hand = HandKinematics::pptac().unwrap();
    let motion = PinchMotion::nominal(&hand);
    let frames = synthesize(
        &hand,
        &motion,
        terrain,
        &LossWeights::default(),
        &SolverOptions::default(),
    );
    (hand, motion, frames)
}

fn summary(frames: &[SynthFrame]) -> (f64, f64, usize) {
    let worst = frames
        .iter()
        .map(SynthFrame::max_dome_error_m)
        .fold(0.0, f64::max);
    let mean_iterations =
        frames.iter().map(|f| f.iterations).sum::<usize>() as f64 / frames.len() as f64;
    let most = frames.iter().map(|f| f.iterations).max().unwrap();
    (worst, mean_iterations, most)
}

fn check_motion(hand: &HandKinematics, motion: &PinchMotion, frames: &[SynthFrame]) {
    assert_eq!(frames.len(), FRAME_COUNT);
    let (worst, mean_iterations, most) = summary(frames);
    println!(
        "worst dome error {:.3} mm, iterations mean {mean_iterations:.1} max {most}",
        worst * 1e3
    );
    assert!(worst < 0.5e-3, "worst dome error {worst} m");
    for frame in frames {
        for (k, (&q, &(lower, upper))) in
            frame.q_rad.iter().zip(hand.joint_limits_rad()).enumerate()
        {
            assert!((lower..=upper).contains(&q), "joint {k} at {q}");
        }
        let t = frame.world_from_wrist.translation.vector;
        assert_eq!(t.x, motion.initial_wrist_position_m.x);
        assert_eq!(t.y, motion.initial_wrist_position_m.y);
        assert_eq!(t.z, frame.wrist_height_m);
        let m = frame
            .world_from_wrist
            .rotation
            .to_rotation_matrix()
            .into_inner();
        let six = frame.wrist_rotation_6d;
        assert!((m.column(0) - nalgebra::Vector3::new(six[0], six[1], six[2])).norm() < 1e-12);
        assert!((m.column(1) - nalgebra::Vector3::new(six[3], six[4], six[5])).norm() < 1e-12);
    }
    // The domes keep facing the table, so that the contact is on the elastomer.
    let mut pose = pptac_kinematics::HandPose::default();
    for frame in frames {
        hand.forward(&frame.world_from_wrist, &frame.q_rad, &mut pose);
        for finger in Finger::ALL {
            let axis = pose.dome_axis_world[finger.index()];
            assert!(axis.z < -0.5, "{finger} dome axis {axis:?}");
        }
    }
    // Little wrist motion: no frame turns the wrist by more than 2 degrees.
    for pair in frames.windows(2) {
        let turn = pair[0]
            .world_from_wrist
            .rotation
            .angle_to(&pair[1].world_from_wrist.rotation);
        assert!(
            turn < 2f64.to_radians(),
            "wrist turned {turn} rad in one frame"
        );
    }
}

#[test]
fn nominal_pinch_on_a_flat_table_reaches_every_target() {
    let (hand, motion, frames) = run(&Terrain::flat());
    check_motion(&hand, &motion, &frames);
    // The thumb and the index finger end closer together than they started, by about twice
    // the slide.
    let gap = |frame: &SynthFrame| {
        (frame.dome_centre_world_m[Finger::Thumb.index()]
            - frame.dome_centre_world_m[Finger::Index.index()])
        .xy()
        .norm()
    };
    let closing = gap(&frames[0]) - gap(&frames[FRAME_COUNT - 1]);
    assert!(closing > 0.04, "thumb-index gap closed by {closing} m");
    // Every dome is pressed in: its centre is radius - depth above the table.
    for frame in &frames {
        for finger in Finger::ALL {
            let z = frame.dome_centre_world_m[finger.index()].z;
            let expected = hand.dome_radius_m(finger) - motion.target_depth_m[finger.index()];
            assert!((z - expected).abs() < 0.5e-3, "{finger}: {z}");
        }
    }
}

#[test]
fn pinch_over_random_terrains_follows_each_finger_s_surface() {
    for seed in [1, 2, 3] {
        let terrain = Terrain::random(seed);
        let (hand, motion, frames) = run(&terrain);
        check_motion(&hand, &motion, &frames);
        for (i, frame) in frames.iter().enumerate() {
            for finger in Finger::ALL {
                let above = frame.dome_centre_world_m[finger.index()].z
                    - terrain.height_m(finger, i as f64, [0.0, 0.0]);
                let expected = hand.dome_radius_m(finger) - motion.target_depth_m[finger.index()];
                assert!(
                    (above - expected).abs() < 0.5e-3,
                    "seed {seed} frame {i} {finger}"
                );
            }
        }
    }
}

#[test]
fn joint_deviation_stays_moderate_with_the_default_weights() {
    let (_, motion, frames) = run(&Terrain::random(4));
    let worst = frames
        .iter()
        .flat_map(|f| (0..JOINT_COUNT).map(move |k| (f.q_rad[k] - motion.initial_q_rad[k]).abs()))
        .fold(0.0, f64::max);
    println!("largest joint deviation from the initial pose: {worst:.3} rad");
    assert!(worst < 1.0, "{worst}");
}

/// Synthesises dataset trajectory `index` on `kind` with the default options.
fn trajectory(
    hand: &HandKinematics,
    motion: &PinchMotion,
    kind: TerrainKind,
    index: u64,
) -> (TrajectoryMeta, Vec<[f32; STATE_DIM]>) {
    let spec = TrajectorySpec::sample(
        11,
        index,
        &TerrainMix::only(kind).weights(),
        (0.0, 0.003),
        motion.pinch_frame(hand),
    );
    assert_eq!(spec.terrain.kind(), kind);
    let mut states = Vec::new();
    let meta = synthesize_trajectory(
        hand,
        motion,
        &spec,
        &TrajectoryOptions::default(),
        &mut states,
    );
    (meta, states)
}

fn column(states: &[[f32; STATE_DIM]], slice: &pptac_state::StateSlice, i: usize) -> Vec<f64> {
    states
        .iter()
        .map(|s| f64::from(s[slice.offset + i]))
        .collect()
}

#[test]
fn evaluation_terrains_are_reached_and_pressed_to_the_target_depth() {
    let hand = HandKinematics::pptac().unwrap();
    let motion = PinchMotion::nominal(&hand);
    for kind in TerrainKind::EVALUATION {
        for index in 0..3 {
            let (meta, states) = trajectory(&hand, &motion, kind, index);
            println!(
                "{}: worst dome error {:.4} mm, mean loss {:.4}, {:.1} it/frame, {:?}",
                kind.name(),
                meta.max_dome_error_m * 1e3,
                meta.mean_loss,
                meta.mean_iterations,
                meta.rejection
            );
            let bound = if kind == TerrainKind::Plane {
                0.5e-3
            } else {
                1e-3
            };
            assert!(
                meta.max_dome_error_m < bound,
                "{kind:?}: {}",
                meta.max_dome_error_m
            );
            assert_eq!(meta.rejection, None, "{kind:?}");
            assert_eq!(states.len(), FRAME_COUNT);
            // d_tac in the state is the depth the solved dome reaches: the target, to the
            // dome error (a target of 0 reads 0, as an untouched sensor would).
            for f in 0..4 {
                let target_mm = meta.target_depth_m[f] * 1e3;
                for depth in column(&states, &DEFORMATION_DEPTH, f) {
                    assert!(
                        (depth - target_mm).abs() < 0.1,
                        "{kind:?} finger {f}: {depth} vs {target_mm}"
                    );
                }
            }
        }
    }
}

#[test]
fn random_terrains_are_reached_within_a_millimetre_and_kept() {
    let hand = HandKinematics::pptac().unwrap();
    let motion = PinchMotion::nominal(&hand);
    let mut worst = 0.0f64;
    for index in 0..20 {
        let (meta, _) = trajectory(&hand, &motion, TerrainKind::RandomTracks, index);
        assert!(meta.terrain_control_heights_m.is_some());
        assert_eq!(meta.rejection, None);
        worst = worst.max(meta.max_dome_error_m);
    }
    println!(
        "worst dome error over 20 random terrains: {:.4} mm",
        worst * 1e3
    );
    assert!(worst < 1e-3);
}

#[test]
fn trajectories_are_smooth_and_velocities_match_the_positions() {
    let hand = HandKinematics::pptac().unwrap();
    let motion = PinchMotion::nominal(&hand);
    let dt = FRAME_PERIOD_S;
    let mut worst_acceleration = 0.0f64;
    let cases = TerrainKind::EVALUATION
        .iter()
        .map(|&k| (k, 0))
        .chain((0..20).map(|i| (TerrainKind::RandomTracks, i)));
    for (kind, index) in cases {
        let (_, states) = trajectory(&hand, &motion, kind, index);
        for k in 0..16 {
            let q = column(&states, &JOINT_POSITION, k);
            let q_dot = column(&states, &JOINT_VELOCITY, k);
            for i in 1..q.len() - 1 {
                let acceleration = (q[i + 1] - 2.0 * q[i] + q[i - 1]) / (dt * dt);
                worst_acceleration = worst_acceleration.max(acceleration.abs());
                let central = (q[i + 1] - q[i - 1]) / (2.0 * dt);
                assert!(
                    (central - q_dot[i]).abs() < 1e-4,
                    "{kind:?} joint {k} frame {i}"
                );
            }
        }
        let height = column(&states, &WRIST_HEIGHT, 0);
        let height_rate = column(&states, &WRIST_HEIGHT_RATE, 0);
        assert!(((height[51] - height[49]) / (2.0 * dt) - height_rate[50]).abs() < 1e-5);
    }
    // 20 rad/s^2 at 20 Hz: no joint changes its per-frame step by more than 0.05 rad.
    println!("largest joint acceleration: {worst_acceleration:.2} rad/s^2");
    assert!(worst_acceleration < 20.0, "{worst_acceleration}");
}

#[test]
fn a_pinch_from_a_recorded_start_touches_the_table_and_keeps_the_pose() {
    let hand = HandKinematics::pptac().unwrap();
    let nominal = PinchMotion::nominal(&hand);
    let lifted =
        nalgebra::Translation3::new(0.01, -0.02, 0.07) * nominal.initial_world_from_wrist();
    let motion = PinchMotion::from_start(&hand, nominal.initial_q_rad, &lifted);
    let t = motion.initial_wrist_position_m;
    assert!((t.x - lifted.translation.x).abs() < 1e-12);
    assert!((t.y - lifted.translation.y).abs() < 1e-12);
    assert!((t.z - nominal.initial_wrist_position_m.z).abs() < 1e-9);
    let frames = synthesize(
        &hand,
        &motion,
        &Terrain::flat(),
        &LossWeights::default(),
        &SolverOptions::default(),
    );
    assert!(frames.iter().all(|f| f.max_dome_error_m() < 0.5e-3));
}

#[test]
fn the_filter_drops_a_pinch_that_drives_the_domes_into_each_other() {
    let hand = HandKinematics::pptac().unwrap();
    let mut motion = PinchMotion::nominal(&hand);
    // Thumb and index domes start ~112 mm apart: sliding 50 mm each brings them within 12 mm.
    motion.slide_m = 0.05;
    let spec = TrajectorySpec::sample(
        3,
        0,
        &TerrainMix::only(TerrainKind::Plane).weights(),
        (0.001, 0.001),
        motion.pinch_frame(&hand),
    );
    let mut states = Vec::new();
    let meta = synthesize_trajectory(
        &hand,
        &motion,
        &spec,
        &TrajectoryOptions::default(),
        &mut states,
    );
    println!("{:?}", meta.rejection);
    let (reason, frame) = meta.rejection.unwrap();
    assert!(
        matches!(reason, Rejection::DomeDome | Rejection::KeypointKeypoint),
        "{reason:?}"
    );
    assert!(frame > 50 && frame < FRAME_COUNT, "{frame}");
    // The nominal 25 mm slide on the same terrain passes.
    let nominal = PinchMotion::nominal(&hand);
    let meta = synthesize_trajectory(
        &hand,
        &nominal,
        &spec,
        &TrajectoryOptions::default(),
        &mut states,
    );
    assert_eq!(meta.rejection, None);
}
