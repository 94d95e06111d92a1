//! A trial's request and its record (`<data>/trials/<id>.json`, `GET /api/trials/{id}`).

use pptac_grasp::{GraspEvent, GraspMode, GraspSettings, Verdict};
use pptac_protocol::{PhaseTiming, SimOutcome, TrialStatus};
use pptac_sim::{Material, Scene, SimLab, TerrainSpec};
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

/// Body of `POST /api/grasp`.
#[derive(Debug, Clone, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct GraspRequest {
    /// `policy` (default), `policy_no_disturbance`, `force_tracking`,
    /// `force_tracking_policy_wrist` or `open_loop`.
    #[serde(default = "default_mode")]
    #[schema(value_type = String)]
    pub controller: GraspMode,
    /// Target deformation depth while closing, mm (default 1.5).
    pub target_depth_mm: Option<f64>,
    /// Every other trial parameter (docs/grasp.md); unnamed fields keep their defaults.
    #[schema(value_type = Option<Object>)]
    pub settings: Option<GraspSettings>,
    /// Sim only: the sheet's material (`paper`, `plastic_bag`, `cloth`, `kraft_paper`).
    #[schema(value_type = Option<String>)]
    pub material: Option<Material>,
    /// Sim only: bonded layers of the sheet (1 to 20).
    pub layers: Option<u32>,
    /// Sim only: the terrain, e.g. `{"kind": "slope", "angle_deg": 10}`.
    #[schema(value_type = Option<Object>)]
    pub terrain: Option<TerrainSpec>,
    /// Sim only: the whole scene (terrain, sheet, hand start), e.g. a trial's drawn scene
    /// from an experiment record to run it again; not with `material`, `layers` or `terrain`.
    pub scene: Option<Scene>,
    /// Seed of the controller's random stream (the policy's noise; default: the trial's
    /// number), e.g. an experiment trial's `seed`.
    pub seed: Option<u64>,
    /// Record the trial (default true; skipped with a note when another recording runs).
    #[serde(default = "yes")]
    pub record: bool,
}

fn default_mode() -> GraspMode {
    GraspMode::Policy
}

fn yes() -> bool {
    true
}

/// One trial, as `GET /api/trials/{id}` returns it and `<data>/trials/<id>.json` keeps it.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct TrialRecord {
    /// Trial id, e.g. `trial-000012`.
    pub id: String,
    /// The controller.
    #[schema(value_type = String)]
    pub controller: GraspMode,
    /// The parameters it ran with.
    #[schema(value_type = Object)]
    pub settings: GraspSettings,
    /// The simulated scene, on the sim.
    pub scene: Option<Scene>,
    /// Seed of the controller's random stream.
    #[serde(default)]
    pub seed: u64,
    /// Start, ISO 8601 UTC.
    pub started_at: String,
    /// Where it stands.
    pub status: TrialStatus,
    /// The controller's verdict once done.
    #[schema(value_type = Option<Object>)]
    pub verdict: Option<Verdict>,
    /// Success: the sim's ground truth on the sim, else the controller's verdict.
    pub success: Option<bool>,
    /// Slip events the controller responded to.
    pub slip_count: u32,
    /// Target depth at the end (raised on slip), mm.
    pub final_target_depth_mm: f64,
    /// Time per phase.
    pub phases: Vec<PhaseTiming>,
    /// Every event of the trial, oldest first.
    #[schema(value_type = Vec<Object>)]
    pub events: Vec<serde_json::Value>,
    /// The trial's recording id, when recorded.
    pub recording: Option<String>,
    /// Why it was not recorded, when asked to be.
    pub recording_note: Option<String>,
    /// Ground truth on the sim.
    pub sim_outcome: Option<SimOutcome>,
    /// Lab-time duration, s.
    pub duration_s: f64,
}

/// Phase timings from a trial's phase events (`time_s` relative to `started_s`).
pub fn phase_timings(events: &[GraspEvent], started_s: f64, ended_s: f64) -> Vec<PhaseTiming> {
    let mut timings: Vec<PhaseTiming> = Vec::new();
    let mut current = ("approach".to_owned(), started_s);
    for event in events {
        if let GraspEvent::Phase { time_s, to, .. } = event {
            timings.push(PhaseTiming {
                phase: current.0.clone(),
                start_s: current.1 - started_s,
                duration_s: time_s - current.1,
            });
            current = ((*to).to_owned(), *time_s);
        }
    }
    if current.0 != "done" {
        timings.push(PhaseTiming {
            phase: current.0,
            start_s: current.1 - started_s,
            duration_s: ended_s - current.1,
        });
    }
    timings
}

/// The sim's ground truth now.
pub fn sim_outcome(sim: &SimLab, lift_required_m: f64) -> SimOutcome {
    let shared = sim.world().lock();
    let sheet = shared.world.sheet_state();
    SimOutcome {
        pinched: sheet.pinched,
        lifted_m: sheet.lifted_m,
        success: sheet.pinched && sheet.lifted_m >= lift_required_m,
        buckling_resistance_n: sheet.buckling_resistance_n,
    }
}

/// Lift the sim requires for success, m.
pub const SIM_SUCCESS_LIFT_M: f64 = 0.03;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn phase_timings_cover_the_trial() {
        let events = vec![
            GraspEvent::Phase {
                time_s: 11.0,
                from: "approach",
                to: "descend",
            },
            GraspEvent::Phase {
                time_s: 13.5,
                from: "descend",
                to: "done",
            },
        ];
        let timings = phase_timings(&events, 10.0, 13.5);
        assert_eq!(timings.len(), 2);
        assert_eq!(timings[0].phase, "approach");
        assert!((timings[0].duration_s - 1.0).abs() < 1e-12);
        assert!((timings[1].start_s - 1.0).abs() < 1e-12);
        assert!((timings[1].duration_s - 2.5).abs() < 1e-12);
    }
}
