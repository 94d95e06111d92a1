//! What the loop publishes each tick: the state snapshot with the latest frames, and the row
//! it hands a running recorder.

use std::borrow::Cow;
use std::sync::{Arc, OnceLock};

use nalgebra::Isometry3;
use pptac_devices::{Finger, JOINTS, LabTime, TactileFrame};
use pptac_protocol::{
    ArmReading, ControllerReading, JointReading, LabSnapshot, SensorReading, SlipDetectionReading,
};

use super::ControlLoop;
use super::health::DeviceHealth;
use crate::hold::Hold;

/// A state published by the loop: the snapshot plus its JSON, made once on first use so that
/// fifty WebSocket clients share one serialisation.
pub struct Published {
    /// The snapshot.
    pub snapshot: LabSnapshot,
    /// Latest frame of each sensor, in `Finger::ALL` order.
    pub frames: [Option<TactileFrame>; 4],
    /// The no-contact reference each sensor's pipeline compares frames with (stored beside
    /// a recording, so that its replay gives the live depths); `None` until there is one.
    pub references: [Option<TactileFrame>; 4],
    json: OnceLock<Arc<str>>,
}

impl Published {
    /// The snapshot as JSON.
    pub fn json(&self) -> Arc<str> {
        self.json
            .get_or_init(|| match serde_json::to_string(&self.snapshot) {
                Ok(text) => text.into(),
                Err(error) => {
                    format!("{{\"error\":\"state serialisation failed: {error}\"}}").into()
                }
            })
            .clone()
    }
}

pub(super) fn position_of(pose: &Isometry3<f64>) -> [f64; 3] {
    let t = pose.translation.vector;
    [t.x, t.y, t.z]
}

pub(super) fn orientation_of(pose: &Isometry3<f64>) -> [f64; 4] {
    let q = pose.rotation.quaternion();
    [q.w, q.i, q.j, q.k]
}

impl ControlLoop {
    /// The phase shown in the state and recorded: the e-stop, the trial's phase, or holding.
    fn phase(&self) -> &'static str {
        if self.estop {
            "idle (e-stop)"
        } else if let Some(trial) = &self.trial {
            trial.active.controller.phase().name()
        } else {
            Hold::PHASE
        }
    }

    pub(super) fn publish_snapshot(&self) -> Arc<Published> {
        let joints = JOINTS
            .iter()
            .enumerate()
            .map(|(i, spec)| JointReading {
                name: Cow::Borrowed(spec.name),
                position_rad: self.hand.position_rad[i],
                velocity_rad_s: self.hand.velocity_rad_s[i],
                current_ma: self.hand.current_ma[i],
                goal_rad: self.goal_sent_rad[i],
                hardware_error: self.hand.hardware_error[i],
            })
            .collect();
        let sensors = Finger::ALL
            .iter()
            .map(|finger| {
                let i = finger.index();
                let estimate = &self.tactile[i];
                SensorReading {
                    sensor: Cow::Borrowed(finger.name()),
                    deformation_depth_mm: estimate.deformation_depth_mm,
                    force_n: estimate.force_n,
                    contact: estimate.contact,
                    contact_area_mm2: estimate.contact_area_mm2,
                    frame_sequence: estimate.frame_sequence,
                    captured_at_s: estimate.captured_at_s,
                    frame_rate_hz: self.frame_times[i].len() as f64,
                    calibrated: self.pipelines[i].calibrated(),
                    p_slip: self.slip.p_slip[i],
                    slip: self.slip.slip[i],
                }
            })
            .collect();
        let mut devices = vec![self.hand_health.reading(), self.arm_health.reading()];
        devices.extend(self.camera_health.iter().map(DeviceHealth::reading));
        let trial = self.trial.as_ref().map(|running| &running.active);
        let snapshot = LabSnapshot {
            tick: self.tick,
            time_s: self.clock.now().as_secs_f64(),
            estop: self.estop,
            joints,
            torque_enabled: self.hand.torque_enabled,
            arm: ArmReading {
                wrist_position_m: position_of(&self.arm.wrist.world_from_wrist),
                wrist_orientation_wxyz: orientation_of(&self.arm.wrist.world_from_wrist),
                commanded_position_m: position_of(&self.arm.commanded.world_from_wrist),
                commanded_orientation_wxyz: orientation_of(&self.arm.commanded.world_from_wrist),
                stopped: self.arm.stopped,
                faults: self
                    .arm
                    .faults
                    .iter()
                    .map(|fault| fault.kind.clone())
                    .collect(),
            },
            sensors,
            controller: ControllerReading {
                name: trial
                    .map_or(Hold::NAME, |trial| trial.controller.closing_name())
                    .to_owned(),
                phase: self.phase().to_owned(),
                trial: trial.map(|trial| trial.id.clone()),
                target_depth_mm: trial.map(|trial| trial.controller.target_depth_mm()),
                slip_count: trial.map(|trial| trial.controller.slip_count()),
            },
            loop_timing: self.timing.summary.clone(),
            devices,
            slip_detection: match &self.devices.slip {
                Ok(worker) => SlipDetectionReading {
                    available: true,
                    reason: None,
                    threshold: f64::from(worker.threshold()),
                    dropped_frames: worker.dropped_frames,
                },
                Err(reason) => SlipDetectionReading {
                    available: false,
                    reason: Some(reason.clone()),
                    threshold: f64::from(pptac_slip::DEFAULT_THRESHOLD),
                    dropped_frames: 0,
                },
            },
        };
        Arc::new(Published {
            snapshot,
            frames: self.frames.clone(),
            references: self.references.clone(),
            json: OnceLock::new(),
        })
    }

    /// Hands this tick's state to the recorder, if one is running.
    pub(super) fn record_state(&self, time: LabTime) {
        let Some(recorder) = &self.recorder else {
            return;
        };
        let pose = |pose: &Isometry3<f64>| pptac_recorder::PoseSample {
            position_m: position_of(pose),
            orientation_wxyz: orientation_of(pose),
        };
        recorder.push_state(&pptac_recorder::StateSample {
            time,
            tick: self.tick,
            joint_position_rad: self.hand.position_rad,
            joint_velocity_rad_s: self.hand.velocity_rad_s,
            joint_current_ma: self.hand.current_ma,
            joint_goal_rad: self.goal_sent_rad,
            wrist_pose: pose(&self.arm.wrist.world_from_wrist),
            wrist_command: pose(&self.command.world_from_wrist_target),
            d_tac_mm: self.tactile.map(|estimate| estimate.deformation_depth_mm),
            p_slip: self.slip.p_slip.map(|p| p.unwrap_or(f64::NAN)),
            force_n: self.tactile.map(|estimate| estimate.force_n),
            phase: if self.estop {
                "estop".to_owned()
            } else {
                self.phase().to_owned()
            },
        });
    }
}
