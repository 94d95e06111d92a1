//! The sheet relief seen by a simulated camera: still while the sheet holds, moving when the
//! `slip_mm_s` fault makes it slip.

#![allow(clippy::unwrap_used)] // test helpers may unwrap

use std::sync::Arc;

use pptac_devices::{Arm, Finger, LabClock, TactileCamera};
use pptac_sim::slip_dataset::downsample;
use pptac_sim::testing::PlaceholderHand;
use pptac_sim::{SimLab, SimLabConfig};

const FRAME_NS: u64 = 8_333_333;

/// Lowers the wrist until a dome presses ~1.5 mm into the sheet; returns that fingertip.
fn press_a_fingertip(lab: &SimLab) -> Finger {
    let mut arm = lab.arm();
    for _ in 0..1000 {
        let mut target = arm.read_state().unwrap().wrist;
        target.world_from_wrist.translation.vector.z -= 0.0002;
        arm.command_wrist_pose(&target).unwrap();
        lab.clock().advance(4_000_000);
        let shared = lab.world().lock();
        if let Some(sensor) = Finger::ALL
            .into_iter()
            .find(|sensor| shared.world.contacts()[sensor.index()].max_indentation_mm > 1.5)
        {
            return sensor;
        }
    }
    panic!("no fingertip reached the sheet");
}

/// Mean absolute change between consecutive frames at 128x96 (5x5 block means, which average
/// the shot noise away better than the slip model's 4x4) over the pixels darker than the
/// reference by more than 8 levels (the contact), grey levels.
fn mean_change(frames: &[Vec<u8>], reference: &[u8]) -> f64 {
    let small = |frame: &[u8]| {
        let mut out = Vec::new();
        downsample(frame, 640, 480, 128, 96, &mut out);
        out
    };
    let frames: Vec<Vec<u8>> = frames.iter().map(|frame| small(frame)).collect();
    let reference = small(reference);
    let mut total = 0.0;
    let mut count = 0usize;
    for pair in frames.windows(2) {
        for ((&a, &b), &r) in pair[0].iter().zip(&pair[1]).zip(&reference) {
            if i32::from(r) - i32::from(b) > 8 {
                total += (f64::from(a) - f64::from(b)).abs();
                count += 1;
            }
        }
    }
    assert!(count > 50, "contact too small: {count} pixels");
    total / count as f64
}

#[test]
fn the_relief_moves_only_when_the_sheet_slips() {
    let lab = SimLab::new(
        &SimLabConfig::default(),
        Arc::new(LabClock::stepped()),
        Arc::new(PlaceholderHand::default()),
    );
    let sensor = press_a_fingertip(&lab);
    // Let the pressed finger come to rest: its joints give way under the load over ~0.2 s.
    let mut arm = lab.arm();
    for _ in 0..100 {
        lab.clock().advance(4_000_000);
        arm.read_state().unwrap();
    }
    let mut camera = lab.camera(sensor);
    let reference = lab.optics(sensor).reference().to_vec();
    let mut grab = |count: usize| {
        (0..count)
            .map(|_| {
                lab.clock().advance(FRAME_NS);
                camera.latest_frame().unwrap().unwrap().pixels.to_vec()
            })
            .collect::<Vec<_>>()
    };
    let holding = grab(6);
    assert!(!lab.world().lock().is_slipping(sensor));
    lab.world().lock().faults.slip_mm_s[sensor.index()] = Some([40.0, 0.0]);
    let slipping = grab(6);
    {
        let shared = lab.world().lock();
        assert!(shared.is_slipping(sensor));
        let slip = shared.slip[sensor.index()];
        // Six frames at 40 mm/s: the sheet moved ~2 mm and wrinkled; the physics' own
        // velocity is untouched by the fault.
        assert!((slip.offset_mm[0].abs() - 2.0).abs() < 0.5, "{slip:?}");
        assert!(slip.wrinkle > 0.1, "{slip:?}");
        assert_eq!(slip.velocity_mm_s, [0.0, 0.0]);
    }
    let still = mean_change(&holding, &reference);
    let moving = mean_change(&slipping, &reference);
    assert!(
        moving > 3.0 * still,
        "change while slipping {moving}, holding {still}"
    );
}
