//! Experiments in shards: one part of a plan's trials per machine ([`run_shard`], written by
//! `pptac experiment --shard I/N`), the parts merged into the record a single run gives
//! ([`merge_shards`], `pptac experiment merge`).

use std::sync::atomic::{AtomicU32, Ordering};
use std::time::Instant;

use parking_lot::Mutex;
use pptac_protocol::{
    ExperimentRecord, ExperimentStatus, ExperimentTrial, PAPER_OVERALL_SUCCESS_RATE, Shard,
};
use serde::{Deserialize, Serialize};

use super::{
    ExperimentRequest, TrialCounts, plan, planned_trials, prepare, run_slices, shard_slices,
};
use crate::error::{ServiceError, ServiceResult};
use crate::trials::TrialModels;

/// Name and version of the shard record's format (its `format`).
pub const SHARD_FORMAT: &str = "pptac-experiment-shard-v2";

/// What one shard of an experiment ran: its part of the plan's trials, as counts per cell.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ShardRecord {
    /// [`SHARD_FORMAT`].
    pub format: String,
    /// The experiment's request; every shard of one experiment has the same.
    pub request: ExperimentRequest,
    /// Which part this is.
    pub shard: Shard,
    /// Trials of the whole plan.
    pub total_trials: u32,
    /// Wall-clock time the shard took, s.
    pub elapsed_s: f64,
    /// Its trials, cell by cell in the order it ran them.
    pub slices: Vec<SliceCounts>,
    /// The grasp settings its trials ran with.
    pub settings: serde_json::Value,
    /// Each of its trials, by cell and index.
    pub trials: Vec<ExperimentTrial>,
}

/// The trials of one cell a shard ran, and what they gave.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SliceCounts {
    /// The cell's position in the plan (its row in the table).
    pub cell: usize,
    /// Index within the cell of the first of its trials; `counts.trials` follow on.
    pub first_trial: u32,
    /// What they gave.
    pub counts: TrialCounts,
}

/// Runs shard `shard` of the experiment `request` here, its trials on `threads` worker
/// threads (`None`: one per core) as a whole plan runs, and answers its record; `progress`
/// gets (trials done, trials of the shard) at the start and after each trial. The part is a
/// contiguous block of the plan's trials (`Shard::range` over the trials counted cell by cell
/// in the plan's work order).
pub fn run_shard(
    request: &ExperimentRequest,
    shard: Shard,
    models: &TrialModels,
    threads: Option<usize>,
    progress: &(dyn Fn(u32, u32) + Sync),
) -> ServiceResult<ShardRecord> {
    let started = Instant::now();
    let (_, plan) = prepare(request, models)?;
    let slices = shard_slices(&plan.cells, plan.trials, shard);
    let shard_trials = slices.iter().map(|slice| slice.trials.len() as u32).sum();
    let counts = Mutex::new(vec![TrialCounts::default(); slices.len()]);
    let finished = Mutex::new(Vec::new());
    let done = AtomicU32::new(0);
    progress(0, shard_trials);
    run_slices(
        &plan,
        &slices,
        models,
        threads,
        &|position, slice_counts, trial| {
            counts.lock()[position] = *slice_counts;
            finished.lock().push(trial.clone());
            progress(done.fetch_add(1, Ordering::Relaxed) + 1, shard_trials);
        },
    )?;
    let mut trials = finished.into_inner();
    trials.sort_by_key(|trial: &ExperimentTrial| (trial.cell, trial.trial));
    Ok(ShardRecord {
        format: SHARD_FORMAT.to_owned(),
        request: request.clone(),
        shard,
        total_trials: plan.total_trials(),
        elapsed_s: started.elapsed().as_secs_f64(),
        slices: slices
            .iter()
            .zip(counts.into_inner())
            .map(|(slice, counts)| SliceCounts {
                cell: slice.cell,
                first_trial: slice.trials.start,
                counts,
            })
            .collect(),
        settings: serde_json::to_value(&plan.settings)
            .map_err(|error| ServiceError::Internal(format!("settings: {error}")))?,
        trials,
    })
}

/// The experiment record of a complete set of shard records, without an id: the table of a
/// single run of the same request, value for value (the counts add up exactly, and the rates
/// are computed from the sums as a single run computes them), so its JSON and CSV are the
/// single run's byte for byte but for `id` and `elapsed_s`, which is the longest shard's (the
/// sweep's wall-clock time when the shards run side by side). Refused (`BadRequest`, naming
/// the shard) unless the records are one experiment's shards `0/N` to `N-1/N`, each once, each
/// holding exactly its part of the plan.
pub fn merge_shards(shards: &[ShardRecord]) -> ServiceResult<ExperimentRecord> {
    let first = shards
        .first()
        .ok_or_else(|| ServiceError::BadRequest("no shard records to merge".into()))?;
    check_complete(shards, first)?;
    let (protocol, cells, trials) = plan(&first.request)?;
    let mut totals = vec![TrialCounts::default(); cells.len()];
    for record in shards {
        let expected = shard_slices(&cells, trials, record.shard);
        let matches = expected.len() == record.slices.len()
            && expected.iter().zip(&record.slices).all(|(slice, got)| {
                slice.cell == got.cell
                    && slice.trials.start == got.first_trial
                    && slice.trials.len() == got.counts.trials as usize
            });
        if !matches {
            return Err(ServiceError::BadRequest(format!(
                "shard {}: its trials are not the plan's part {} (a record of another pptac \
                 version, or an edited one)",
                record.shard, record.shard
            )));
        }
        for slice in &record.slices {
            totals[slice.cell].add(&slice.counts);
        }
        if record.settings != first.settings {
            return Err(ServiceError::BadRequest(format!(
                "shard {} ran with other settings than shard {}",
                record.shard, first.shard
            )));
        }
    }
    let total_trials = planned_trials(&cells, trials);
    let mut merged = ExperimentRecord {
        id: String::new(),
        status: ExperimentStatus::Done,
        protocol,
        total_trials,
        done_trials: total_trials,
        cells: cells
            .iter()
            .zip(&totals)
            .enumerate()
            .map(|(index, (cell, counts))| cell.row(index, counts))
            .collect(),
        runner: super::runner(first.request.sensing.unwrap_or_default()),
        paper_overall_success_rate: PAPER_OVERALL_SUCCESS_RATE,
        elapsed_s: shards
            .iter()
            .map(|record| record.elapsed_s)
            .fold(0.0, f64::max),
        error: None,
        seeds: first.request.seeds.unwrap_or_default(),
        seed: first.request.seed.unwrap_or(1),
        randomised_scenes: first.request.randomise_scenes.unwrap_or(true),
        settings: first.settings.clone(),
        sim_errors: serde_json::to_value(first.request.sim_errors.unwrap_or_default())
            .map_err(|error| ServiceError::Internal(format!("sim_errors: {error}")))?,
        sensing: first.request.sensing.unwrap_or_default(),
        trials: Vec::new(),
    };
    for trial in shards.iter().flat_map(|record| &record.trials) {
        merged.add_trial(trial.clone());
    }
    Ok(merged)
}

/// Refuses a set of records that is not shards `0/N` to `N-1/N` of `first`'s experiment,
/// each once.
fn check_complete(shards: &[ShardRecord], first: &ShardRecord) -> ServiceResult<()> {
    let bad = |message: String| Err(ServiceError::BadRequest(message));
    let count = first.shard.count;
    if count == 0 || count as usize > shards.len().max(1) * 1024 {
        return bad(format!("shard {}: not a shard of a job", first.shard));
    }
    let mut seen = vec![false; count as usize];
    for record in shards {
        if record.format != SHARD_FORMAT {
            return bad(format!(
                "shard {}: format `{}`, not `{SHARD_FORMAT}`",
                record.shard, record.format
            ));
        }
        if record.request != first.request {
            return bad(format!(
                "shard {} ran another experiment than shard {} (their requests differ)",
                record.shard, first.shard
            ));
        }
        if record.shard.count != count || record.shard.index >= count {
            return bad(format!(
                "shard {} is not one of {count} (shard {} is)",
                record.shard, first.shard
            ));
        }
        if std::mem::replace(&mut seen[record.shard.index as usize], true) {
            return bad(format!("shard {} is given twice", record.shard));
        }
    }
    let missing: Vec<String> = seen
        .iter()
        .enumerate()
        .filter(|(_, seen)| !**seen)
        .map(|(index, _)| format!("{index}/{count}"))
        .collect();
    if !missing.is_empty() {
        return bad(format!("shards missing: {}", missing.join(", ")));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;
    use std::time::Duration;

    use pptac_grasp::GraspMode;
    use pptac_sim::{Material, TerrainSpec};

    use super::*;
    use crate::experiments::Experiments;

    /// 2 controllers x 1 material x 1 terrain x 2 trials.
    fn small_request() -> ExperimentRequest {
        ExperimentRequest {
            controllers: Some(vec![GraspMode::ForceTracking, GraspMode::OpenLoop]),
            materials: Some(vec![Material::Paper]),
            terrains: Some(vec![TerrainSpec::Plane]),
            trials_per_cell: Some(2),
            ..ExperimentRequest::default()
        }
    }

    fn models() -> Arc<TrialModels> {
        Arc::new(crate::load_trial_models(pptac_policy::PolicyOptions::default()).unwrap())
    }

    /// The record as JSON without what differs between runs (`id`, `elapsed_s`).
    fn comparable(record: &ExperimentRecord) -> String {
        let mut record = record.clone();
        record.id = String::new();
        record.elapsed_s = 0.0;
        serde_json::to_string_pretty(&record).unwrap()
    }

    #[test]
    fn shards_merge_into_the_record_of_a_single_run() {
        let data = std::env::temp_dir().join(format!("pptac-shards-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&data);
        let experiments = Arc::new(Experiments::new(&data));
        let models = models();
        let request = small_request();
        let started = experiments.start(&request, models.clone()).unwrap();
        let single = loop {
            let record = experiments.load(&started.id).unwrap();
            if record.status != ExperimentStatus::Running {
                break record;
            }
            std::thread::sleep(Duration::from_millis(100));
        };
        assert_eq!(single.status, ExperimentStatus::Done, "{single:?}");
        // Three shards of four trials: the first cell's two trials run in two shards (the
        // second starting at trial 1 of the cell), the third shard takes the second cell.
        let shards: Vec<ShardRecord> = Shard::all(3)
            .map(|shard| run_shard(&request, shard, &models, Some(2), &|_, _| {}).unwrap())
            .collect();
        assert_eq!(
            shards
                .iter()
                .map(|record| record.slices.len())
                .collect::<Vec<_>>(),
            [1, 1, 1]
        );
        let mut reversed = shards.clone();
        reversed.reverse();
        let merged = experiments.merge(&reversed).unwrap();
        assert_ne!(merged.id, single.id);
        assert_eq!(comparable(&merged), comparable(&single));
        assert_eq!(merged.csv(), single.csv());
        let kept = experiments.load(&merged.id).unwrap();
        assert_eq!(
            serde_json::to_value(kept).unwrap(),
            serde_json::to_value(&merged).unwrap(),
            "kept in the data folder"
        );
        let _ = std::fs::remove_dir_all(&data);
    }

    /// Shard records of `request` split `count` ways, as run_shard writes them, with made-up
    /// counts (no trial runs).
    fn fake_shards(request: &ExperimentRequest, count: u32) -> Vec<ShardRecord> {
        let (_, cells, trials) = plan(request).unwrap();
        Shard::all(count)
            .map(|shard| ShardRecord {
                format: SHARD_FORMAT.into(),
                request: request.clone(),
                shard,
                total_trials: cells.len() as u32 * trials,
                elapsed_s: 1.0 + f64::from(shard.index),
                slices: shard_slices(&cells, trials, shard)
                    .iter()
                    .map(|slice| SliceCounts {
                        cell: slice.cell,
                        first_trial: slice.trials.start,
                        counts: TrialCounts {
                            trials: slice.trials.len() as u32,
                            successes: slice.trials.len() as u32,
                            aborted: 0,
                            slips: slice.trials.end,
                        },
                    })
                    .collect(),
                settings: serde_json::Value::Null,
                trials: Vec::new(),
            })
            .collect()
    }

    #[test]
    fn merging_refuses_sets_that_are_not_one_experiments_shards() {
        let request = small_request();
        let shards = fake_shards(&request, 3);
        let merged = merge_shards(&shards).unwrap();
        assert_eq!(merged.done_trials, 4);
        assert_eq!(merged.elapsed_s, 3.0, "the longest shard's");
        assert_eq!(
            merged
                .cells
                .iter()
                .map(|c| c.mean_slips)
                .collect::<Vec<_>>(),
            [1.5, 1.0],
            "cell 0: slips 1 + 2 over shards 0 and 1; cell 1: 2 in shard 2"
        );
        let refused = |shards: &[ShardRecord], expected: &str| {
            let error = merge_shards(shards).unwrap_err().to_string();
            assert!(error.contains(expected), "{error}");
        };
        refused(&shards[..2], "shards missing: 2/3");
        refused(
            &[&shards[..], &shards[1..2]].concat(),
            "shard 1/3 is given twice",
        );
        refused(&[], "no shard records");
        let mut other = shards.clone();
        other[2].request.seed = Some(7);
        refused(&other, "requests differ");
        let mut other = shards.clone();
        other[1].slices[0].counts.trials += 1;
        refused(&other, "not the plan's part 1/3");
        let mut other = fake_shards(&request, 2);
        other.push(shards[2].clone());
        refused(&other, "is not one of 2");
    }
}
