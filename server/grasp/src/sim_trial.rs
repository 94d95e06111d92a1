//! One trial on the simulated world, stepped as fast as it computes (feature `sim`). What the
//! controller senses is a [`TrialSensing`]: [`OracleSensing`] reads the world's true dome
//! indentation up to the perception layer's 2 mm and the true slip signal (the sheet moving
//! under a touching dome); the lab's pipeline sensing (`pptac_lab::PipelineSensing`) renders
//! the cameras, reconstructs depth and runs the slip network as the live lab does.

use pptac_devices::{Finger, LabTime};
use pptac_sim::WorldHandle;

use crate::controller::GraspController;
use crate::types::{GraspCommand, GraspEvent, GraspObservation, Verdict};

/// What the controller senses at one tick of a simulated trial.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct TactileReading {
    /// Deformation depth per sensor, mm (`Finger::ALL` order).
    pub deformation_depth_mm: [f64; 4],
    /// Slip probability per sensor, when a slip detector runs.
    pub p_slip: [Option<f64>; 4],
    /// Whether each sensor slips now.
    pub slip: [bool; 4],
}

/// How a simulated trial senses the world.
pub trait TrialSensing {
    /// What the sensors report at lab time `now`; the world has been advanced to `now` and
    /// its lock is free. The error says why the sensors cannot be read (a trial cannot go on).
    fn sense(&mut self, world: &WorldHandle, now: LabTime) -> Result<TactileReading, String>;
}

/// The oracle: the world's true indentation (up to the perception layer) and slip, at once.
#[derive(Debug, Clone, Copy, Default)]
pub struct OracleSensing;

impl TrialSensing for OracleSensing {
    fn sense(&mut self, world: &WorldHandle, _now: LabTime) -> Result<TactileReading, String> {
        let shared = world.lock();
        // Physics slip and injected slip (`SimFaults::slip_mm_s`) alike.
        let slip = Finger::ALL.map(|finger| shared.is_slipping(finger));
        Ok(TactileReading {
            deformation_depth_mm: shared.world.sensed_indentation_mm(),
            p_slip: slip.map(|s| Some(if s { 1.0 } else { 0.0 })),
            slip,
        })
    }
}

/// What one simulated trial gave.
#[derive(Debug, Clone)]
pub struct SimTrialOutcome {
    /// The controller's verdict.
    pub verdict: Verdict,
    /// Every event, oldest first.
    pub events: Vec<GraspEvent>,
    /// Whether the sheet ended folded between thumb and a finger.
    pub pinched: bool,
    /// How high the held sheet was lifted, m.
    pub lifted_m: f64,
    /// Slip events the controller responded to.
    pub slip_count: u32,
    /// Target depth at the end, mm.
    pub target_depth_mm: f64,
    /// Simulated duration, s.
    pub duration_s: f64,
}

/// Runs `controller` on `world` at `rate_hz`, sensing through `sensing`, until its verdict
/// (or `max_time_s` of sim time). The world should have been reset for the trial
/// (`SimWorld::reset_for_trial`). The error is the sensing's: the trial could not be run.
pub fn run_sim_trial(
    world: &WorldHandle,
    mut controller: GraspController,
    sensing: &mut dyn TrialSensing,
    rate_hz: f64,
    max_time_s: f64,
) -> Result<SimTrialOutcome, String> {
    let lock = || world.lock();
    let (mut command, start_s) = {
        let shared = lock();
        (
            GraspCommand {
                joint_goal_rad: shared.world.hand.goal_rad,
                world_from_wrist: shared.world.arm.commanded_world_from_wrist,
            },
            shared.world.time().as_secs_f64(),
        )
    };
    let mut time_s = start_s;
    let mut events = Vec::new();
    while controller.verdict().is_none() {
        time_s += 1.0 / rate_hz;
        if time_s - start_s > max_time_s {
            controller.abort(time_s, "the simulation ran out of time");
            break;
        }
        let now = LabTime::from_secs_f64(time_s);
        lock().world.advance_to(now);
        let reading = sensing.sense(world, now)?;
        let mut shared = lock();
        let q_rad = shared.world.hand.position_rad;
        let world_from_wrist = shared.world.arm.world_from_wrist;
        let observation = GraspObservation {
            time_s,
            q_rad: &q_rad,
            world_from_wrist: &world_from_wrist,
            deformation_depth_mm: reading.deformation_depth_mm,
            p_slip: reading.p_slip,
            slip: reading.slip,
        };
        controller.tick(&observation, &mut command);
        shared.world.set_goal_rad(&command.joint_goal_rad);
        shared.world.arm.commanded_world_from_wrist = command.world_from_wrist;
        events.extend(controller.take_events());
    }
    events.extend(controller.take_events());
    let shared = lock();
    let sheet = shared.world.sheet_state();
    Ok(SimTrialOutcome {
        verdict: controller.verdict().cloned().unwrap_or_else(|| Verdict {
            success: false,
            aborted: true,
            reason: "no verdict".into(),
        }),
        events,
        pinched: sheet.pinched,
        lifted_m: sheet.lifted_m,
        slip_count: controller.slip_count(),
        target_depth_mm: controller.target_depth_mm(),
        duration_s: time_s - start_s,
    })
}
