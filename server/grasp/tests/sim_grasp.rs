//! The grasp controller on the simulated world, observing the world's true dome indentation
//! (no cameras: the live pipeline's depth is tested elsewhere), at the loop's 120 Hz.

#![allow(clippy::unwrap_used)]

use std::sync::Arc;

use pptac_devices::{Finger, LabClock};
use pptac_grasp::{
    ForceTracking, GraspController, GraspEvent, GraspSettings, OracleSensing, SimTrialOutcome,
    run_sim_trial,
};
use pptac_kinematics::HandKinematics;
use pptac_sim::{Material, SheetSpec, SimLab, SimLabConfig, TerrainSpec, UrdfHand};

const RATE_HZ: f64 = 120.0;

/// Runs one force-tracking trial; `index_slip_mm_s` forces the sheet under the index dome to
/// move at that speed whenever the dome touches (the sim's slip fault).
fn run_trial(
    terrain: TerrainSpec,
    sheet: SheetSpec,
    index_slip_mm_s: Option<f64>,
) -> SimTrialOutcome {
    let kinematics = Arc::new(HandKinematics::pptac().unwrap());
    let hand = Arc::new(UrdfHand::pptac().unwrap());
    let config = SimLabConfig {
        terrain,
        sheet,
        ..SimLabConfig::default()
    };
    let lab = SimLab::new(&config, Arc::new(LabClock::stepped()), hand);
    let world = lab.world().clone();
    let settings = GraspSettings::default();
    let closing = Box::new(ForceTracking::new(
        kinematics.clone(),
        settings.slide_m,
        settings.close_duration_s,
    ));
    {
        let mut shared = world.lock();
        shared.world.reset_for_trial();
        shared.faults.slip_mm_s[Finger::Index.index()] = index_slip_mm_s.map(|speed| [speed, 0.0]);
    }
    let controller = GraspController::new(settings, kinematics, closing, true, None, [0.0, 0.0]);
    run_sim_trial(&world, controller, &mut OracleSensing, RATE_HZ, 60.0)
        .expect("the oracle always reads")
}

fn contacts_reached(events: &[GraspEvent]) -> usize {
    events
        .iter()
        .filter_map(|event| match event {
            GraspEvent::Contact { contacts, .. } => Some(*contacts),
            _ => None,
        })
        .max()
        .unwrap_or(0)
}

fn phases(events: &[GraspEvent]) -> Vec<&'static str> {
    events
        .iter()
        .filter_map(|event| match event {
            GraspEvent::Phase { to, .. } => Some(*to),
            _ => None,
        })
        .collect()
}

#[test]
fn establish_contact_reaches_three_contacts_on_all_four_terrains() {
    for terrain in [
        TerrainSpec::Plane,
        TerrainSpec::Slope { angle_deg: 10.0 },
        TerrainSpec::Book {
            edge_x_m: 0.0,
            yaw_deg: 0.0,
        },
        TerrainSpec::Spline { seed: 3 },
    ] {
        let outcome = run_trial(terrain.clone(), SheetSpec::default(), None);
        let reached = contacts_reached(&outcome.events);
        assert!(
            reached >= 3,
            "{terrain:?}: {reached} contacts, phases {:?}, verdict {}",
            phases(&outcome.events),
            outcome.verdict.reason
        );
        assert!(phases(&outcome.events).contains(&"close"), "{terrain:?}");
    }
}

#[test]
fn force_tracking_pinches_and_lifts_one_sheet_of_paper_on_the_table() {
    let outcome = run_trial(TerrainSpec::Plane, SheetSpec::default(), None);
    // The sim's truth: folded between thumb and a finger and lifted. (The controller's own
    // verdict reads the domes, whose fold indentation the compliant fingers keep shallow.)
    assert!(
        outcome.pinched && !outcome.verdict.aborted,
        "phases {:?}, verdict {:?}, pinched {}, lifted {:.3} m",
        phases(&outcome.events),
        outcome.verdict,
        outcome.pinched,
        outcome.lifted_m
    );
    // Lifted at least the experiments' 3 cm of success (the 5 cm lift less how far the hand
    // had risen when the squeezed fold was caught).
    assert!(
        outcome.lifted_m > 0.03,
        "{} {:?}",
        outcome.lifted_m,
        outcome.events
    );
    assert_eq!(outcome.slip_count, 0, "paper on the table does not slip");
}

#[test]
fn an_injected_slip_raises_the_target_depth() {
    let settings = GraspSettings::default();
    let outcome = run_trial(TerrainSpec::Plane, SheetSpec::default(), Some(5.0));
    let raises: Vec<f64> = outcome
        .events
        .iter()
        .filter_map(|event| match event {
            GraspEvent::Slip {
                target_depth_mm,
                sensor,
                ..
            } => {
                assert_eq!(*sensor, "index");
                Some(*target_depth_mm)
            }
            _ => None,
        })
        .collect();
    assert!(!raises.is_empty(), "phases {:?}", phases(&outcome.events));
    for (k, target) in raises.iter().enumerate() {
        let expected = (settings.target_depth_mm + (k + 1) as f64 * settings.depth_step_mm)
            .min(settings.max_target_depth_mm);
        assert!((target - expected).abs() < 1e-9, "raise {k}: {target} mm");
    }
    assert!(outcome.target_depth_mm > settings.target_depth_mm);
    assert_eq!(outcome.slip_count as usize, raises.len());
}

#[test]
fn seven_bonded_layers_of_kraft_paper_cannot_be_pinched() {
    let sheet = SheetSpec {
        material: Material::KraftPaper,
        layers: 7,
        ..SheetSpec::default()
    };
    let outcome = run_trial(TerrainSpec::Plane, sheet, None);
    assert!(
        !outcome.verdict.success && !outcome.pinched,
        "{:?}",
        outcome.verdict
    );
}
