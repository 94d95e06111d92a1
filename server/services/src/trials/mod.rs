//! Grasp trials: building a controller for a request, handing it to the control loop, and
//! keeping every trial's record in the data folder (`<data>/trials/<id>.json`).

mod controllers;
mod policy;
mod record;

use std::sync::Arc;

use parking_lot::{Mutex, MutexGuard};

use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};
use pptac_kinematics::HandKinematics;
use pptac_lab::{ActiveTrial, LoopCommand, TrialFinish};
use pptac_protocol::TrialStatus;
use pptac_recorder::StreamSelection;
use pptac_sim::Scene;
use serde::Serialize;
use utoipa::ToSchema;

pub use controllers::{
    TrialStart, build_controller, known_terrain, training_wrist_xy_m, trial_settings,
};
pub use policy::{InlinePredictor, PolicyInference, PolicyModels, PolicyPredictor};
pub use record::{GraspRequest, SIM_SUCCESS_LIFT_M, TrialRecord, phase_timings, sim_outcome};

use crate::Services;
use crate::error::{ServiceError, ServiceResult};
use crate::recordings::StartRequest;
use crate::store::RecordStore;
use crate::time::utc_now_iso8601;

/// Shared models the trials use.
pub struct TrialModels {
    /// The hand's kinematics.
    pub kinematics: Arc<HandKinematics>,
    /// The committed policies.
    pub policies: PolicyModels,
}

/// Answer of `POST /api/grasp`.
#[derive(Debug, Serialize, ToSchema)]
pub struct GraspStarted {
    /// The trial's id: follow it at `GET /api/trials/{id}` and on the WebSocket
    /// (`grasp_phase`, `grasp_contact`, `grasp_slip`, `grasp_verdict` events).
    pub trial: String,
    /// The trial's recording, when recorded.
    pub recording: Option<String>,
    /// Why it is not recorded, when asked to be.
    pub recording_note: Option<String>,
}

/// Trial records in `<data>/trials`, and the one trial that may run.
pub struct Trials {
    records: RecordStore,
    running: Mutex<Option<String>>,
}

impl Trials {
    /// The store under `data_dir`.
    pub fn new(data_dir: &std::path::Path) -> Self {
        Self {
            records: RecordStore::new(data_dir.join("trials"), "trial-"),
            running: Mutex::new(None),
        }
    }

    fn lock_running(&self) -> MutexGuard<'_, Option<String>> {
        self.running.lock()
    }

    /// Reserves the next id and marks it running, unless a trial runs.
    pub fn begin(&self) -> ServiceResult<String> {
        let mut running = self.lock_running();
        if let Some(id) = running.as_ref() {
            return Err(ServiceError::Conflict(format!(
                "trial `{id}` is running; wait for it or POST /api/grasp/abort"
            )));
        }
        let id = self.records.reserve_id();
        *running = Some(id.clone());
        Ok(id)
    }

    /// Clears the running mark of `id` (it finished or failed to start).
    pub fn end(&self, id: &str) {
        let mut running = self.lock_running();
        if running.as_deref() == Some(id) {
            *running = None;
        }
    }

    /// The running trial's id.
    pub fn running(&self) -> Option<String> {
        self.lock_running().clone()
    }

    /// Writes a record atomically.
    pub fn save(&self, record: &TrialRecord) -> ServiceResult<()> {
        Ok(self.records.save(&record.id, record)?)
    }

    /// Reads one record.
    pub fn load(&self, id: &str) -> ServiceResult<TrialRecord> {
        self.records
            .load(id)?
            .ok_or_else(|| ServiceError::NotFound(format!("no trial `{id}`")))
    }

    /// Every record, oldest first.
    pub fn list(&self) -> ServiceResult<Vec<TrialRecord>> {
        self.records.ids()?.iter().map(|id| self.load(id)).collect()
    }
}

impl Services {
    /// Starts a grasp trial: checks the request, sets the sim's scene, builds the controller
    /// and hands it to the loop. Blocks briefly (the recorder's start, an open-loop motion's
    /// synthesis): call it off the async runtime.
    pub fn start_trial(self: &Arc<Self>, request: GraspRequest) -> ServiceResult<GraspStarted> {
        let settings = trial_settings(
            request.settings.clone(),
            request.target_depth_mm,
            &self.models.kinematics,
        )
        .map_err(|error| ServiceError::BadRequest(format!("settings.{error}")))?;
        let mode = request.controller;
        if let Some(reason) = self.models.policies.unavailable_reason(mode) {
            return Err(ServiceError::Unavailable(format!(
                "controller `{}` cannot run: {reason}",
                mode.name()
            )));
        }
        if mode.uses_slip()
            && let Some(reason) = self.slip_unavailable.as_deref()
        {
            return Err(ServiceError::Unavailable(format!(
                "controller `{}` responds to slip, and slip detection is unavailable: {reason}",
                mode.name()
            )));
        }
        if self.lab.latest().snapshot.estop {
            return Err(ServiceError::Conflict(
                "the e-stop is engaged: release it (POST /api/estop/release) before a grasp".into(),
            ));
        }
        let scene = self.trial_scene(&request)?;
        // The id is reserved before the sim's world changes: a refused trial leaves the
        // running one's world alone.
        let id = self.trials.begin()?;
        let seed = request
            .seed
            .unwrap_or_else(|| id.trim_start_matches("trial-").parse::<u64>().unwrap_or(0));
        let started = self.hand_over_trial(&id, request.record, mode, settings, (scene, seed));
        if started.is_err() {
            self.trials.end(&id);
        }
        started
    }

    /// The scene a request asks for (checked), or `None` off the sim.
    fn trial_scene(&self, request: &GraspRequest) -> ServiceResult<Option<Scene>> {
        let parts_named =
            request.material.is_some() || request.layers.is_some() || request.terrain.is_some();
        let Some(sim) = &self.sim else {
            if parts_named || request.scene.is_some() {
                return Err(ServiceError::BadRequest(
                    "scene, material, layers and terrain: only the simulated lab takes them".into(),
                ));
            }
            return Ok(None);
        };
        if let Some(scene) = &request.scene {
            if parts_named {
                return Err(ServiceError::BadRequest(
                    "scene: give the whole scene or material, layers and terrain, not both".into(),
                ));
            }
            scene
                .validate()
                .map_err(|error| ServiceError::BadRequest(format!("scene: {error}")))?;
            return Ok(Some(scene.clone()));
        }
        let mut scene = sim.world().lock().world.scene();
        if let Some(material) = request.material {
            scene.sheet.material = material;
        }
        if let Some(layers) = request.layers {
            scene.sheet.layers = layers;
        }
        if let Some(terrain) = &request.terrain {
            scene.terrain = terrain.clone();
        }
        scene
            .terrain
            .validate()
            .map_err(|error| ServiceError::BadRequest(format!("terrain: {error}")))?;
        scene
            .sheet
            .validate()
            .map_err(|error| ServiceError::BadRequest(format!("layers: {error}")))?;
        Ok(Some(scene))
    }

    /// Sets the scene, builds the controller from the hand's pose, saves the first record and
    /// hands the trial to the loop.
    fn hand_over_trial(
        self: &Arc<Self>,
        id: &str,
        record_it: bool,
        mode: pptac_grasp::GraspMode,
        settings: pptac_grasp::GraspSettings,
        (scene, seed): (Option<Scene>, u64),
    ) -> ServiceResult<GraspStarted> {
        let (q, wrist) = match (&self.sim, &scene) {
            (Some(sim), Some(scene)) => {
                let mut shared = sim.world().lock();
                shared.world.set_scene(scene);
                shared.world.reset_for_trial();
                (
                    shared.world.hand.position_rad,
                    shared.world.arm.world_from_wrist,
                )
            }
            _ => {
                let snapshot = &self.lab.latest().snapshot;
                let q = std::array::from_fn(|j| snapshot.joints[j].position_rad);
                let [x, y, z] = snapshot.arm.wrist_position_m;
                let [w, i, j, k] = snapshot.arm.wrist_orientation_wxyz;
                let rotation = UnitQuaternion::from_quaternion(Quaternion::new(w, i, j, k));
                (
                    q,
                    Isometry3::from_parts(Translation3::new(x, y, z), rotation),
                )
            }
        };
        let controller = build_controller(
            mode,
            settings.clone(),
            self.models.kinematics.clone(),
            &self.models.policies,
            TrialStart {
                q_rad: &q,
                world_from_wrist: &wrist,
                terrain: scene.as_ref().map(|scene| &scene.terrain),
            },
            seed,
            PolicyInference::Worker,
        )?;
        let (recording, recording_note) = if record_it {
            self.start_trial_recording(id)
        } else {
            (None, None)
        };
        let record = TrialRecord {
            id: id.to_owned(),
            controller: mode,
            final_target_depth_mm: settings.target_depth_mm,
            settings,
            scene,
            seed,
            started_at: utc_now_iso8601(),
            status: TrialStatus::Running,
            verdict: None,
            success: None,
            slip_count: 0,
            phases: Vec::new(),
            events: Vec::new(),
            recording: recording.clone(),
            recording_note: recording_note.clone(),
            sim_outcome: None,
            duration_s: 0.0,
        };
        self.trials.save(&record)?;
        let services = self.clone();
        let on_finish = Box::new(move |finish: TrialFinish| {
            // On the loop thread: read the sim's truth now, write files elsewhere.
            let outcome = services
                .sim
                .as_deref()
                .map(|sim| sim_outcome(sim, SIM_SUCCESS_LIFT_M));
            std::thread::spawn(move || services.complete_trial(record, finish, outcome));
        });
        let active = Box::new(ActiveTrial {
            id: id.to_owned(),
            controller,
            on_finish,
        });
        if !self.lab.send(LoopCommand::StartTrial(active)) {
            return Err(ServiceError::Conflict(
                "the control loop has stopped".into(),
            ));
        }
        Ok(GraspStarted {
            trial: id.to_owned(),
            recording,
            recording_note,
        })
    }

    /// Records the trial when no other recording runs; else says why not.
    fn start_trial_recording(self: &Arc<Self>, id: &str) -> (Option<String>, Option<String>) {
        if let Some(running) = self.recordings.active_id() {
            return (
                None,
                Some(format!("not recorded: recording `{running}` is running")),
            );
        }
        let request = StartRequest {
            name: id.to_owned(),
            task: "grasp".to_owned(),
            streams: StreamSelection::default(),
        };
        match self.start_recording(request) {
            Ok(manifest) => (Some(manifest.id), None),
            Err(error) => (None, Some(format!("not recorded: {error}"))),
        }
    }

    fn complete_trial(
        &self,
        mut record: TrialRecord,
        finish: TrialFinish,
        outcome: Option<pptac_protocol::SimOutcome>,
    ) {
        if let Some(recording) = &record.recording
            && let Err(error) = self.recordings.stop(recording, &self.lab)
        {
            record.recording_note = Some(format!("recording not closed cleanly: {error}"));
        }
        record.status = TrialStatus::Done;
        record.success = Some(
            outcome
                .as_ref()
                .map_or(finish.verdict.success, |outcome| outcome.success),
        );
        record.verdict = Some(finish.verdict);
        record.slip_count = finish.slip_count;
        record.final_target_depth_mm = finish.target_depth_mm;
        record.phases = phase_timings(&finish.events, finish.started_s, finish.ended_s);
        record.events = finish
            .events
            .iter()
            .filter_map(|event| serde_json::to_value(event).ok())
            .collect();
        record.sim_outcome = outcome;
        record.duration_s = finish.ended_s - finish.started_s;
        if let Err(error) = self.trials.save(&record) {
            tracing::error!("trial {}: {error}", record.id);
        }
        self.trials.end(&record.id);
    }

    /// Aborts the running trial; the hand holds where it is. Answers its id.
    pub fn abort_trial(&self) -> ServiceResult<String> {
        let Some(id) = self.trials.running() else {
            return Err(ServiceError::Conflict("no trial is running".into()));
        };
        self.lab
            .send(LoopCommand::AbortTrial("aborted by the user".into()));
        Ok(id)
    }
}

#[cfg(test)]
mod tests {
    use pptac_grasp::{GraspMode, GraspSettings};

    use super::*;

    #[test]
    fn ids_continue_after_a_restart_and_one_trial_runs_at_a_time() {
        let dir = std::env::temp_dir().join(format!("pptac-trials-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let trials = Trials::new(&dir);
        let first = trials.begin().unwrap();
        assert_eq!(first, "trial-000001");
        assert!(matches!(trials.begin(), Err(ServiceError::Conflict(_))));
        let record = TrialRecord {
            id: first.clone(),
            controller: GraspMode::ForceTracking,
            settings: GraspSettings::default(),
            scene: None,
            seed: 1,
            started_at: "2026-12-13T00:00:00Z".into(),
            status: TrialStatus::Done,
            verdict: None,
            success: Some(false),
            slip_count: 0,
            final_target_depth_mm: 1.5,
            phases: Vec::new(),
            events: Vec::new(),
            recording: None,
            recording_note: None,
            sim_outcome: None,
            duration_s: 1.0,
        };
        trials.save(&record).unwrap();
        trials.end(&first);
        let reopened = Trials::new(&dir);
        assert_eq!(reopened.begin().unwrap(), "trial-000002");
        assert_eq!(reopened.list().unwrap().len(), 1);
        assert!(matches!(
            reopened.load("../x"),
            Err(ServiceError::NotFound(_))
        ));
        let _ = std::fs::remove_dir_all(&dir);
    }
}
