//! `pptac bench experiment`: how fast the experiment runner plays trials.

use std::time::Instant;

use pptac_protocol::{Sensing, Shard};
use pptac_services::experiments::{ExperimentRequest, run_shard};

/// `pptac bench experiment`: one trial of every cell of the default protocol (four
/// controllers, four materials, four terrains; drawn scenes, evaluation seeds) on `threads`
/// workers, as `pptac experiment` runs them, with pipeline sensing (the cameras, the tactile
/// pipeline, the slip network) and with the oracle's; prints trials per second per
/// controller and in all for each.
pub fn run(trials_per_cell: u32, threads: Option<usize>) -> anyhow::Result<()> {
    let models = pptac_services::load_trial_models(pptac_policy::PolicyOptions::default())?;
    println!(
        "experiment runner, default protocol, {trials_per_cell} trial(s) per cell, worker threads: {}",
        threads.map_or_else(|| "one per core".to_owned(), |n| n.to_string())
    );
    println!(
        "{:<9} {:<24} {:>7} {:>9} {:>9}",
        "sensing", "controller", "trials", "s", "trials/s"
    );
    for sensing in [Sensing::Pipeline, Sensing::Oracle] {
        let mut total_trials = 0;
        let mut total_s = 0.0;
        for controller in [
            "force_tracking",
            "open_loop",
            "policy",
            "policy_no_disturbance",
        ] {
            let request: ExperimentRequest = serde_json::from_value(serde_json::json!({
                "controllers": [controller],
                "trials_per_cell": trials_per_cell,
                "sensing": sensing,
            }))?;
            let started = Instant::now();
            let record = run_shard(&request, Shard::WHOLE, &models, threads, &|_, _| {})?;
            let seconds = started.elapsed().as_secs_f64();
            let trials = record.trials.len();
            total_trials += trials;
            total_s += seconds;
            println!(
                "{:<9} {controller:<24} {trials:>7} {seconds:>9.1} {:>9.2}",
                sensing.as_str(),
                trials as f64 / seconds.max(1e-9)
            );
        }
        println!(
            "{:<9} {:<24} {total_trials:>7} {total_s:>9.1} {:>9.2}",
            sensing.as_str(),
            "all",
            total_trials as f64 / total_s.max(1e-9)
        );
    }
    Ok(())
}
