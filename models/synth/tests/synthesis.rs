//! Synthesised pinch motions: targets reached, limits kept, little wrist motion.
#![allow(clippy::unwrap_used)] // test helpers unwrap like the tests themselves

use pptac_devices::{Finger, JOINT_COUNT};
use pptac_kinematics::HandKinematics;
use pptac_synth::{
    FRAME_COUNT, LossWeights, PinchMotion, SolverOptions, SynthFrame, Terrain, synthesize,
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
