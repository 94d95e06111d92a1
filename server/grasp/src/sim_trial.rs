//! One trial on the simulated world without cameras (feature `sim`): the controller sees the
//! world's true dome indentation up to the perception layer's 2 mm and an oracle slip signal
//! (the sheet moving under a touching dome). The experiment runner and the tests use it to run many trials fast; live trials go
//! through the cameras, the tactile pipeline and the slip detector instead.

use pptac_devices::{Finger, LabTime};
use pptac_sim::WorldHandle;

use crate::controller::GraspController;
use crate::types::{GraspCommand, GraspEvent, GraspObservation, Verdict};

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

/// Runs `controller` on `world` at `rate_hz` until its verdict (or `max_time_s` of sim
/// time). The world should have been reset for the trial (`SimWorld::reset_for_trial`).
pub fn run_sim_trial(
    world: &WorldHandle,
    mut controller: GraspController,
    rate_hz: f64,
    max_time_s: f64,
) -> SimTrialOutcome {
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
        let mut shared = lock();
        shared.world.advance_to(LabTime::from_secs_f64(time_s));
        let depth = shared.world.sensed_indentation_mm();
        // Physics slip and injected slip (`SimFaults::slip_mm_s`) alike.
        let slip = Finger::ALL.map(|finger| shared.is_slipping(finger));
        let q_rad = shared.world.hand.position_rad;
        let world_from_wrist = shared.world.arm.world_from_wrist;
        let observation = GraspObservation {
            time_s,
            q_rad: &q_rad,
            world_from_wrist: &world_from_wrist,
            deformation_depth_mm: depth,
            p_slip: slip.map(|s| Some(if s { 1.0 } else { 0.0 })),
            slip,
        };
        controller.tick(&observation, &mut command);
        shared.world.set_goal_rad(&command.joint_goal_rad);
        shared.world.arm.commanded_world_from_wrist = command.world_from_wrist;
        events.extend(controller.take_events());
    }
    events.extend(controller.take_events());
    let shared = lock();
    let sheet = shared.world.sheet_state();
    SimTrialOutcome {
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
    }
}
