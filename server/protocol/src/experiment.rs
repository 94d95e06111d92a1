//! Experiment records: a protocol's plan, progress and results table, as
//! `GET /api/experiments/{id}` answers it and `<data>/experiments/<id>.json` keeps it.

use serde::{Deserialize, Serialize};

/// The paper's overall success rate over its materials and terrains (its abstract: 87.5 %),
/// a fraction.
pub const PAPER_OVERALL_SUCCESS_RATE: f64 = 0.875;

/// Which table an experiment produces.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum ExperimentProtocol {
    /// The paper's four materials x four terrains, one layer.
    #[default]
    MaterialsTerrains,
    /// The paper's ablation: 1, 3, 5 and 7 bonded sheets of paper on the table.
    Layers,
}

/// Where an experiment stands.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum ExperimentStatus {
    /// Trials are running.
    Running,
    /// Every trial ran.
    Done,
    /// It stopped on an error (see `error`).
    Failed,
}

impl ExperimentProtocol {
    /// The name on the wire, e.g. `materials_terrains`.
    pub fn as_str(self) -> &'static str {
        match self {
            ExperimentProtocol::MaterialsTerrains => "materials_terrains",
            ExperimentProtocol::Layers => "layers",
        }
    }
}

impl ExperimentStatus {
    /// The name on the wire, e.g. `running`.
    pub fn as_str(self) -> &'static str {
        match self {
            ExperimentStatus::Running => "running",
            ExperimentStatus::Done => "done",
            ExperimentStatus::Failed => "failed",
        }
    }
}

/// Which seeds an experiment's trials draw their scenes and noise from. Settings are chosen
/// on the development seeds; the tables the docs report come from the evaluation seeds, which
/// no tuning reads. The two sets are disjoint for every `seed`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum SeedSet {
    /// For choosing settings.
    Development,
    /// For reporting (the default).
    #[default]
    Evaluation,
}

impl SeedSet {
    /// The name on the wire, e.g. `evaluation`.
    pub fn as_str(self) -> &'static str {
        match self {
            SeedSet::Development => "development",
            SeedSet::Evaluation => "evaluation",
        }
    }

    /// A number that separates the two sets' random streams (mixed into every trial seed).
    pub fn stream(self) -> u64 {
        match self {
            SeedSet::Development => 0x0064_6576_656c_6f70, // "develop"
            SeedSet::Evaluation => 0x6576_616c_7561_7465,  // "evaluate"
        }
    }
}

/// How an experiment's controllers sense the simulated world.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum Sensing {
    /// Through the live lab's chain (the default): the cameras render each sensor, the
    /// tactile pipeline reconstructs depth, the slip network decides, a frame late.
    #[default]
    Pipeline,
    /// The world's true indentation and slip, at once: what sensing error costs, by
    /// difference.
    Oracle,
}

impl Sensing {
    /// The name on the wire, e.g. `pipeline`.
    pub fn as_str(self) -> &'static str {
        match self {
            Sensing::Pipeline => "pipeline",
            Sensing::Oracle => "oracle",
        }
    }

    /// What records from before sensing was a choice ran with.
    pub fn of_older_records() -> Self {
        Sensing::Oracle
    }
}

impl std::str::FromStr for Sensing {
    type Err = String;

    /// `pipeline` or `oracle`.
    fn from_str(name: &str) -> Result<Self, Self::Err> {
        [Sensing::Pipeline, Sensing::Oracle]
            .into_iter()
            .find(|sensing| sensing.as_str() == name)
            .ok_or_else(|| format!("sensing must be `pipeline` or `oracle`, got `{name}`"))
    }
}

/// One trial of an experiment: which it was, the scene it drew and what it gave. With the
/// record's `settings` and the cell's controller, enough to run it again exactly
/// (`pptac experiment replay`, or `POST /api/grasp` with `scene` and `seed` on the live lab).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct ExperimentTrial {
    /// Position of its cell in `cells` (the plan's order).
    pub cell: usize,
    /// Index of the trial within its cell.
    pub trial: u32,
    /// The controller (as in its cell).
    pub controller: String,
    /// Seed of the trial's random streams (the world's noise, the controller's).
    pub seed: u64,
    /// The scene it ran on, as `POST /api/grasp` takes `scene` (terrain, sheet, hand start).
    #[cfg_attr(feature = "openapi", schema(value_type = Object))]
    pub scene: serde_json::Value,
    /// The sheet was pinched and lifted.
    pub success: bool,
    /// The controller aborted.
    pub aborted: bool,
    /// Slip events responded to.
    pub slips: u32,
    /// How high the held sheet was lifted, mm.
    pub lifted_mm: f64,
}

/// One row of the results table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct ExperimentCell {
    /// Controller.
    pub controller: String,
    /// Sheet material.
    pub material: String,
    /// Terrain kind.
    pub terrain: String,
    /// Bonded layers.
    pub layers: u32,
    /// Trials run.
    pub trials: u32,
    /// Trials where the sheet was pinched and lifted (the sim's truth).
    pub successes: u32,
    /// successes / trials.
    pub success_rate: f64,
    /// Mean slip events responded to per trial.
    pub mean_slips: f64,
    /// Trials the controller aborted (timeouts, lost contact).
    pub aborted: u32,
    /// The controller does not apply to this terrain, so no trial ran: open loop off the
    /// plane and the slope, where no model of the surface exists to plan on (the paper's N/A).
    #[serde(default)]
    pub not_applicable: bool,
    /// Position of the cell in the plan, so that rows keep the plan's order while cells
    /// finish in parallel (the server's bookkeeping; not on the wire).
    #[serde(skip)]
    pub plan_index: usize,
}

/// An experiment and its table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct ExperimentRecord {
    /// Experiment id, e.g. `experiment-000003`.
    pub id: String,
    /// Where it stands.
    pub status: ExperimentStatus,
    /// The protocol.
    pub protocol: ExperimentProtocol,
    /// Trials in all.
    pub total_trials: u32,
    /// Trials finished.
    pub done_trials: u32,
    /// The table so far.
    pub cells: Vec<ExperimentCell>,
    /// How the trials ran, in words.
    pub runner: String,
    /// The paper's overall figure, for comparison.
    pub paper_overall_success_rate: f64,
    /// Wall-clock time so far, s.
    pub elapsed_s: f64,
    /// Why it failed, when it did.
    pub error: Option<String>,
    /// Which seed set the trials drew from.
    #[serde(default)]
    pub seeds: SeedSet,
    /// The experiment's seed.
    #[serde(default)]
    pub seed: u64,
    /// Whether each trial drew its own scene around the cell's (else every trial of a cell ran
    /// the cell's nominal scene).
    #[serde(default)]
    pub randomised_scenes: bool,
    /// The grasp settings every trial ran with (as `POST /api/grasp` takes `settings`).
    #[serde(default)]
    #[cfg_attr(feature = "openapi", schema(value_type = Object))]
    pub settings: serde_json::Value,
    /// Which of a real lab's errors the sim modelled (`actuation`, `compliance`,
    /// `perception_limit`).
    #[serde(default)]
    #[cfg_attr(feature = "openapi", schema(value_type = Object))]
    pub sim_errors: serde_json::Value,
    /// How the controllers sensed the world (`pipeline` or `oracle`).
    #[serde(default = "Sensing::of_older_records")]
    pub sensing: Sensing,
    /// Every finished trial, by cell and index.
    #[serde(default)]
    pub trials: Vec<ExperimentTrial>,
}

impl ExperimentRecord {
    /// Files `trial` among the finished trials, keeping them ordered by cell and index.
    pub fn add_trial(&mut self, trial: ExperimentTrial) {
        let key = (trial.cell, trial.trial);
        let at = self
            .trials
            .partition_point(|existing| (existing.cell, existing.trial) < key);
        self.trials.insert(at, trial);
    }

    /// Whether any trial has finished.
    pub fn has_results(&self) -> bool {
        self.cells.iter().any(|cell| cell.trials > 0)
    }

    /// The table as CSV (one row per cell, a header first).
    pub fn csv(&self) -> String {
        let mut out = String::from(
            "controller,material,terrain,layers,trials,successes,success_rate,mean_slips,aborted\n",
        );
        for cell in &self.cells {
            let (successes, rate, slips) = if cell.not_applicable {
                ("N/A".to_owned(), "N/A".to_owned(), "N/A".to_owned())
            } else {
                (
                    cell.successes.to_string(),
                    format!("{:.3}", cell.success_rate),
                    format!("{:.2}", cell.mean_slips),
                )
            };
            out.push_str(&format!(
                "{},{},{},{},{},{successes},{rate},{slips},{}\n",
                cell.controller,
                cell.material,
                cell.terrain,
                cell.layers,
                cell.trials,
                cell.aborted
            ));
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_cell_that_does_not_apply_says_n_a_in_the_csv() {
        let cell = |controller: &str, terrain: &str, not_applicable| ExperimentCell {
            controller: controller.into(),
            material: "paper".into(),
            terrain: terrain.into(),
            layers: 1,
            trials: if not_applicable { 0 } else { 20 },
            successes: if not_applicable { 0 } else { 15 },
            success_rate: if not_applicable { 0.0 } else { 0.75 },
            mean_slips: 0.0,
            aborted: 0,
            not_applicable,
            plan_index: 0,
        };
        let record = ExperimentRecord {
            id: "experiment-000001".into(),
            status: ExperimentStatus::Done,
            protocol: ExperimentProtocol::MaterialsTerrains,
            total_trials: 20,
            done_trials: 20,
            cells: vec![
                cell("open_loop", "plane", false),
                cell("open_loop", "book", true),
            ],
            runner: String::new(),
            paper_overall_success_rate: PAPER_OVERALL_SUCCESS_RATE,
            elapsed_s: 1.0,
            error: None,
            seeds: SeedSet::Evaluation,
            seed: 1,
            randomised_scenes: true,
            settings: serde_json::Value::Null,
            sim_errors: serde_json::Value::Null,
            sensing: Sensing::Pipeline,
            trials: Vec::new(),
        };
        let csv = record.csv();
        let lines: Vec<&str> = csv.lines().collect();
        assert_eq!(lines[1], "open_loop,paper,plane,1,20,15,0.750,0.00,0");
        assert_eq!(lines[2], "open_loop,paper,book,1,0,N/A,N/A,N/A,0");
    }

    #[test]
    fn names_are_the_wire_names() {
        for protocol in [
            ExperimentProtocol::MaterialsTerrains,
            ExperimentProtocol::Layers,
        ] {
            assert_eq!(serde_json::to_value(protocol).unwrap(), protocol.as_str());
        }
        for status in [
            ExperimentStatus::Running,
            ExperimentStatus::Done,
            ExperimentStatus::Failed,
        ] {
            assert_eq!(serde_json::to_value(status).unwrap(), status.as_str());
        }
        for seeds in [SeedSet::Development, SeedSet::Evaluation] {
            assert_eq!(serde_json::to_value(seeds).unwrap(), seeds.as_str());
        }
        assert_ne!(SeedSet::Development.stream(), SeedSet::Evaluation.stream());
        for sensing in [Sensing::Pipeline, Sensing::Oracle] {
            assert_eq!(serde_json::to_value(sensing).unwrap(), sensing.as_str());
            assert_eq!(sensing.as_str().parse::<Sensing>(), Ok(sensing));
        }
        assert!("psychic".parse::<Sensing>().is_err());
    }

    #[test]
    fn a_record_from_before_the_sensing_choice_reads_as_oracle() {
        let mut record = serde_json::json!({
            "id": "experiment-000001", "status": "done", "protocol": "materials_terrains",
            "total_trials": 0, "done_trials": 0, "cells": [], "runner": "",
            "paper_overall_success_rate": 0.875, "elapsed_s": 0.0, "error": null,
            "seeds": "evaluation", "seed": 1, "randomised_scenes": true,
            "settings": null, "sim_errors": null, "trials": []
        });
        let older: ExperimentRecord = serde_json::from_value(record.clone()).unwrap();
        assert_eq!(older.sensing, Sensing::Oracle);
        record["sensing"] = "pipeline".into();
        let newer: ExperimentRecord = serde_json::from_value(record).unwrap();
        assert_eq!(newer.sensing, Sensing::Pipeline);
    }
}
