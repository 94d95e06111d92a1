//! A grasp trial's life in the loop: its controller replaces the hold mode from its first tick
//! to its verdict, every event it emits is published, and its end is reported once.

use pptac_grasp::{GraspCommand, GraspController, GraspEvent, GraspObservation, Verdict};
use pptac_protocol::{LabEvent, LabEventKind};

use super::ControlLoop;
use crate::hold::Hold;

/// A trial handed to the loop.
pub struct ActiveTrial {
    /// Trial id.
    pub id: String,
    /// Its controller.
    pub controller: GraspController,
    /// Called on the loop thread when the trial ends; must not block (hand work to a thread).
    pub on_finish: Box<dyn FnOnce(TrialFinish) + Send>,
}

/// What the loop reports when a trial ends.
#[derive(Debug, Clone)]
pub struct TrialFinish {
    /// Trial id.
    pub id: String,
    /// Every event of the trial, oldest first.
    pub events: Vec<GraspEvent>,
    /// The verdict.
    pub verdict: Verdict,
    /// Slip events responded to.
    pub slip_count: u32,
    /// Target depth at the end, mm.
    pub target_depth_mm: f64,
    /// Lab time at the start, s.
    pub started_s: f64,
    /// Lab time at the end, s.
    pub ended_s: f64,
}

/// A trial as the loop runs it.
pub(super) struct RunningTrial {
    pub(super) active: Box<ActiveTrial>,
    events: Vec<GraspEvent>,
    started_s: Option<f64>,
}

/// The lab event announcing a trial's event (kinds `grasp_phase`, `grasp_contact`,
/// `grasp_slip`, `grasp_verdict`; `data` carries the event with the trial id).
fn grasp_lab_event(trial: &str, event: &GraspEvent) -> LabEvent {
    let (time_s, kind, detail) = match event {
        GraspEvent::Phase { time_s, from, to } => (
            *time_s,
            LabEventKind::GraspPhase,
            format!("{trial}: {from} -> {to}"),
        ),
        GraspEvent::Contact {
            time_s,
            sensor,
            contacts,
        } => (
            *time_s,
            LabEventKind::GraspContact,
            format!("{trial}: {sensor} touches ({contacts} in contact)"),
        ),
        GraspEvent::Slip {
            time_s,
            sensor,
            p_slip,
            target_depth_mm,
        } => (
            *time_s,
            LabEventKind::GraspSlip,
            format!(
                "{trial}: slip on {sensor} (P_slip {p_slip:.2}); target depth raised to {target_depth_mm:.2} mm"
            ),
        ),
        GraspEvent::Verdict { time_s, verdict } => (
            *time_s,
            LabEventKind::GraspVerdict,
            format!(
                "{trial}: {} ({})",
                if verdict.success {
                    "success"
                } else {
                    "failure"
                },
                verdict.reason
            ),
        ),
    };
    let mut data = serde_json::to_value(event).unwrap_or(serde_json::Value::Null);
    if let Some(object) = data.as_object_mut() {
        object.insert("trial".into(), serde_json::Value::String(trial.to_owned()));
    }
    LabEvent {
        time_s,
        kind,
        detail,
        data: Some(data),
    }
}

impl ControlLoop {
    /// Takes a trial over, or ends it at once with the reason when one runs or the e-stop is
    /// engaged.
    pub(super) fn start_trial(&mut self, active: Box<ActiveTrial>) {
        if self.trial.is_some() || self.estop {
            let time_s = self.clock.now().as_secs_f64();
            let mut active = active;
            let reason = if self.estop {
                "e-stop engaged"
            } else {
                "another trial runs"
            };
            active.controller.abort(time_s, reason);
            let events = active.controller.take_events();
            self.finish_trial(RunningTrial {
                active,
                events,
                started_s: Some(time_s),
            });
            return;
        }
        self.trial = Some(RunningTrial {
            active,
            events: Vec::new(),
            started_s: None,
        });
    }

    /// Aborts the running trial, if any.
    pub(super) fn abort_trial(&mut self, reason: &str) {
        let Some(mut running) = self.trial.take() else {
            return;
        };
        let time_s = self.clock.now().as_secs_f64();
        running.active.controller.abort(time_s, reason);
        self.drain_trial_events(&mut running);
        self.finish_trial(running);
    }

    fn drain_trial_events(&mut self, running: &mut RunningTrial) {
        for event in running.active.controller.take_events() {
            self.emit(Some(grasp_lab_event(&running.active.id, &event)));
            running.events.push(event);
        }
    }

    fn finish_trial(&mut self, running: RunningTrial) {
        let RunningTrial {
            active,
            events,
            started_s,
        } = running;
        let ended_s = self.clock.now().as_secs_f64();
        let controller = &active.controller;
        let verdict = controller.verdict().cloned().unwrap_or_else(|| Verdict {
            success: false,
            aborted: true,
            reason: "ended without a verdict".into(),
        });
        let finish = TrialFinish {
            id: active.id.clone(),
            events,
            verdict,
            slip_count: controller.slip_count(),
            target_depth_mm: controller.target_depth_mm(),
            started_s: started_s.unwrap_or(ended_s),
            ended_s,
        };
        // The hold mode keeps whatever the trial left commanded.
        self.hold = Hold::default();
        (active.on_finish)(finish);
    }

    /// One tick of the running trial's controller.
    pub(super) fn tick_trial(&mut self, time_s: f64) {
        let Some(mut running) = self.trial.take() else {
            return;
        };
        if running.started_s.is_none() {
            // The trial starts from where the hand is now (the sim may just have reset it).
            running.started_s = Some(time_s);
            self.command.joint_goal_rad = self.hand.position_rad;
            self.command.world_from_wrist_target = self.arm.wrist.world_from_wrist;
        }
        let mut command = GraspCommand {
            joint_goal_rad: self.command.joint_goal_rad,
            world_from_wrist: self.command.world_from_wrist_target,
        };
        let observation = GraspObservation {
            time_s,
            q_rad: &self.hand.position_rad,
            world_from_wrist: &self.arm.wrist.world_from_wrist,
            deformation_depth_mm: self.tactile.map(|estimate| estimate.deformation_depth_mm),
            p_slip: self.slip.p_slip,
            slip: self.slip.slip,
        };
        running.active.controller.tick(&observation, &mut command);
        self.command.joint_goal_rad = command.joint_goal_rad;
        self.command.world_from_wrist_target = command.world_from_wrist;
        self.drain_trial_events(&mut running);
        if running.active.controller.verdict().is_some() {
            self.finish_trial(running);
        } else {
            self.trial = Some(running);
        }
    }
}
