//! `pptac bench experiment`: how fast the experiment runner plays trials.

use std::time::Instant;

use pptac_protocol::Shard;
use pptac_services::experiments::{ExperimentRequest, run_shard};

/// `pptac bench experiment`: one trial of every cell of the default protocol (four
/// controllers, four materials, four terrains; drawn scenes, evaluation seeds) on `threads`
/// workers, as `pptac experiment` runs them; prints trials per second per controller and in
/// all. Sensing is the oracle's (the true indentation up to the perception layer, the true
/// slip): the runner has no camera pipeline yet.
pub fn run(trials_per_cell: u32, threads: Option<usize>) -> anyhow::Result<()> {
    let models = pptac_services::load_trial_models()?;
    let mut total_trials = 0;
    let mut total_s = 0.0;
    println!(
        "experiment runner, default protocol, {trials_per_cell} trial(s) per cell, worker threads: {}, oracle sensing",
        threads.map_or_else(|| "one per core".to_owned(), |n| n.to_string())
    );
    println!(
        "{:<24} {:>7} {:>9} {:>9}",
        "controller", "trials", "s", "trials/s"
    );
    for controller in [
        "force_tracking",
        "open_loop",
        "policy",
        "policy_no_disturbance",
    ] {
        let request: ExperimentRequest = serde_json::from_value(serde_json::json!({
            "controllers": [controller],
            "trials_per_cell": trials_per_cell,
        }))?;
        let started = Instant::now();
        let record = run_shard(&request, Shard::WHOLE, &models, threads, &|_, _| {})?;
        let seconds = started.elapsed().as_secs_f64();
        let trials = record.trials.len();
        total_trials += trials;
        total_s += seconds;
        println!(
            "{controller:<24} {trials:>7} {seconds:>9.1} {:>9.2}",
            trials as f64 / seconds.max(1e-9)
        );
    }
    println!(
        "{:<24} {total_trials:>7} {total_s:>9.1} {:>9.2}",
        "all",
        total_trials as f64 / total_s.max(1e-9)
    );
    println!("pipeline sensing (cameras, reconstruction, slip network): not in the runner yet");
    Ok(())
}
