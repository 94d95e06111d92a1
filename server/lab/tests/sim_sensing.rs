//! The experiment runner's pipeline sensing: what a pressed dome reads through the rendered
//! camera, the reconstruction and the slip network, and when the controller gets it.

use std::sync::Arc;

use pptac_devices::{Finger, LabClock, LabTime};
use pptac_grasp::TrialSensing;
use pptac_lab::PipelineSensing;
use pptac_lab::sim_sensing::CAMERA_RATE_HZ;
use pptac_sim::testing::PlaceholderHand;
use pptac_sim::{SimLab, SimLabConfig};

const TICK_HZ: f64 = 120.0;

fn lab() -> SimLab {
    SimLab::new(
        &SimLabConfig::default(),
        Arc::new(LabClock::stepped()),
        Arc::new(PlaceholderHand::default()),
    )
}

fn at_tick(tick: u64) -> LabTime {
    LabTime::from_secs_f64(tick as f64 / TICK_HZ)
}

#[test]
fn a_pressed_dome_reads_its_depth_one_frame_late_and_a_new_trial_forgets_it() {
    let lab = lab();
    let world = lab.world().clone();
    let mut sensing = PipelineSensing::new(&lab).expect("the sensor models and slip network load");
    // Untouched: the first frames become the references and read nothing.
    for tick in 0..6 {
        let reading = sensing.sense(&world, at_tick(tick)).expect("senses");
        assert_eq!(reading.deformation_depth_mm, [0.0; 4], "tick {tick}");
        assert!(!reading.slip.iter().any(|&slip| slip), "tick {tick}");
    }
    let pressed_depth_mm = 1.5;
    lab.press_ball(Finger::Index, 4.0, pressed_depth_mm, [0.0, 0.0]);
    // The frame that sees the press is captured at tick 6; its reading arrives a frame later.
    let when_captured = sensing.sense(&world, at_tick(6)).expect("senses");
    assert_eq!(
        when_captured.deformation_depth_mm[Finger::Index.index()],
        0.0,
        "a reading cannot arrive before the camera has delivered its frame"
    );
    let frames_of_latency = (TICK_HZ / CAMERA_RATE_HZ).ceil() as u64;
    let mut read_mm = 0.0;
    for tick in 7..7 + frames_of_latency + 3 {
        let reading = sensing.sense(&world, at_tick(tick)).expect("senses");
        read_mm = reading.deformation_depth_mm[Finger::Index.index()];
        for other in [Finger::Middle, Finger::Ring, Finger::Thumb] {
            assert_eq!(reading.deformation_depth_mm[other.index()], 0.0, "{other}");
        }
        assert!(
            !reading.slip[Finger::Index.index()],
            "a ball held still does not slip (tick {tick}, p_slip {:?})",
            reading.p_slip
        );
    }
    // The default (uncalibrated) model on a dome with assembly error: within the
    // perception layer, near the true depth (docs/simulation.md, "Sensing").
    assert!(
        (read_mm - pressed_depth_mm).abs() < 0.2,
        "read {read_mm:.3} mm for a {pressed_depth_mm} mm press"
    );
    // A new trial (the world restarted, time back at 0) starts from a fresh reference: a
    // dome still pressed when its reference is taken reads nothing.
    sensing.start_trial();
    for tick in 0..4 {
        let reading = sensing.sense(&world, at_tick(tick)).expect("senses");
        assert_eq!(
            reading.deformation_depth_mm[Finger::Index.index()],
            0.0,
            "tick {tick} after the restart"
        );
    }
    lab.set_indenter(Finger::Index, None);
}
