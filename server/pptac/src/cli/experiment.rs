//! `pptac experiment`: runs an experiment protocol without a server (the runner of
//! `POST /api/experiments`), prints progress and the table, and keeps the record in the data
//! folder, where a later `pptac serve` lists it. `--shard I/N` runs one part of the plan's
//! trials and writes a shard record; `pptac experiment merge` makes the experiment record of
//! all the parts (docs/scale-out.md); `pptac experiment replay` runs one trial of a record again
//! from the scene and seed it keeps.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;
use pptac_protocol::{ExperimentRecord, Sensing, Shard};
use pptac_services::experiments::{ExperimentRequest, Experiments, ShardRecord};

/// Options of `pptac experiment`; each plan option maps onto the field of
/// `POST /api/experiments` of the same name (defaults as there: the paper's protocol, 20
/// trials per cell, every controller).
#[derive(Debug, clap::Args)]
#[command(args_conflicts_with_subcommands = true)]
pub struct ExperimentArgs {
    /// `merge`: the experiment record of shard records.
    #[command(subcommand)]
    pub command: Option<ExperimentCommand>,
    /// `materials_terrains` or `layers`.
    #[arg(long)]
    pub protocol: Option<String>,
    /// Controllers, comma-separated (default `policy,policy_no_disturbance,force_tracking,open_loop`;
    /// also `force_tracking_policy_wrist`).
    #[arg(long, value_delimiter = ',')]
    pub controllers: Option<Vec<String>>,
    /// Materials, comma-separated (`paper,plastic_bag,cloth,kraft_paper`).
    #[arg(long, value_delimiter = ',')]
    pub materials: Option<Vec<String>>,
    /// Terrains as JSON, the `terrains` of the request, e.g. `[{"kind": "plane"}]`.
    #[arg(long, value_name = "JSON")]
    pub terrains: Option<String>,
    /// Trials per cell.
    #[arg(long)]
    pub trials_per_cell: Option<u32>,
    /// Target deformation depth, mm.
    #[arg(long)]
    pub target_depth_mm: Option<f64>,
    /// Seed of the trials' scenes and noise.
    #[arg(long)]
    pub seed: Option<u64>,
    /// `evaluation` (default: for reporting) or `development` (for choosing settings).
    #[arg(long)]
    pub seeds: Option<String>,
    /// Run every trial of a cell on the cell's nominal scene instead of a drawn one.
    #[arg(long)]
    pub fixed_scenes: bool,
    /// Errors of a real lab the sim leaves out, comma-separated (`actuation`, `compliance`,
    /// `perception_limit`), to measure what each costs.
    #[arg(long, value_delimiter = ',')]
    pub without: Option<Vec<String>>,
    /// `pipeline` (default: the cameras, the tactile pipeline and the slip network, a frame
    /// late) or `oracle` (the true indentation and slip, at once).
    #[arg(long)]
    pub sensing: Option<Sensing>,
    /// Grasp settings as JSON, the `settings` of the request (unnamed fields keep their
    /// defaults), e.g. `{"policy_execute_frames": 5}`.
    #[arg(long, value_name = "JSON")]
    pub settings: Option<String>,
    /// Run only part I of N of the plan's trials (I from 0) and write a shard record, for
    /// `pptac experiment merge`, instead of the experiment record.
    #[arg(long, value_name = "I/N")]
    pub shard: Option<Shard>,
    /// File of the shard record (default `<data>/experiments/shards/shard-I-of-N.json`).
    #[arg(long, value_name = "FILE", requires = "shard")]
    pub shard_out: Option<PathBuf>,
    /// Worker threads of the shard (default: one per core).
    #[arg(long, requires = "shard")]
    pub threads: Option<usize>,
    /// Data folder the record goes to (default as for `serve`).
    #[arg(long, value_name = "DIR")]
    pub data: Option<PathBuf>,
}

/// Subcommands of `pptac experiment`.
#[derive(Debug, clap::Subcommand)]
pub enum ExperimentCommand {
    /// Merge the shard records of one experiment (every part I/N once) into its experiment
    /// record, kept in the data folder under a fresh id, and print its table.
    Merge(MergeArgs),
    /// Run one trial of an experiment record again from the scene and seed it keeps, and
    /// say whether it gives what the record says.
    Replay(ReplayArgs),
}

/// Options of `pptac experiment replay`.
#[derive(Debug, clap::Args)]
pub struct ReplayArgs {
    /// The experiment: a record file, or an id in the data folder (`experiment-000003`).
    #[arg(value_name = "EXPERIMENT")]
    pub experiment: String,
    /// Position of the trial in the record's `trials`.
    #[arg(long)]
    pub trial: usize,
    /// Data folder the id is looked up in (default as for `serve`).
    #[arg(long, value_name = "DIR")]
    pub data: Option<PathBuf>,
}

/// Options of `pptac experiment merge`.
#[derive(Debug, clap::Args)]
pub struct MergeArgs {
    /// The shard records, one per part.
    #[arg(required = true, value_name = "SHARD_RECORD")]
    pub shards: Vec<PathBuf>,
    /// Data folder the experiment record goes to (default as for `serve`).
    #[arg(long, value_name = "DIR")]
    pub data: Option<PathBuf>,
}

/// Runs the protocol (or one shard of it) to its end and prints the table, or merges shards.
pub fn run(args: ExperimentArgs) -> anyhow::Result<()> {
    match &args.command {
        Some(ExperimentCommand::Merge(merge_args)) => return merge(merge_args),
        Some(ExperimentCommand::Replay(replay_args)) => return replay(replay_args),
        None => {}
    }
    let request = request_of(&args)?;
    let data = args
        .data
        .clone()
        .unwrap_or_else(pptac_services::store::default_data_dir);
    let models = Arc::new(pptac_services::load_trial_models(
        pptac_policy::PolicyOptions::default(),
    )?);
    if let Some(shard) = args.shard {
        let out = args.shard_out.clone().unwrap_or_else(|| {
            data.join("experiments/shards")
                .join(format!("shard-{}-of-{}.json", shard.index, shard.count))
        });
        return run_shard(&request, shard, &models, args.threads, &out);
    }
    let store = Arc::new(Experiments::new(&data));
    let first = store.start(&request, models)?;
    eprintln!(
        "{}: {} trials, record in {}",
        first.id,
        first.total_trials,
        data.join("experiments").display()
    );
    let record = loop {
        std::thread::sleep(Duration::from_secs(2));
        let record = store.load(&first.id)?;
        eprint!(
            "\r{}/{} trials, {:.0} s   ",
            record.done_trials, record.total_trials, record.elapsed_s
        );
        if record.status != pptac_protocol::ExperimentStatus::Running {
            eprintln!();
            break record;
        }
    };
    if let Some(error) = &record.error {
        anyhow::bail!("{} failed: {error}", record.id);
    }
    print_table(&record);
    Ok(())
}

/// The request of the plan options, parsed as the API parses its body, so that both refuse
/// the same input alike.
fn request_of(args: &ExperimentArgs) -> anyhow::Result<ExperimentRequest> {
    let mut request = serde_json::Map::new();
    let mut set = |name: &str, value: serde_json::Value| {
        if !value.is_null() {
            request.insert(name.to_owned(), value);
        }
    };
    set("protocol", serde_json::json!(args.protocol));
    set("controllers", serde_json::json!(args.controllers));
    set("materials", serde_json::json!(args.materials));
    set("trials_per_cell", serde_json::json!(args.trials_per_cell));
    set("target_depth_mm", serde_json::json!(args.target_depth_mm));
    set("seed", serde_json::json!(args.seed));
    set("seeds", serde_json::json!(args.seeds));
    set("sensing", serde_json::json!(args.sensing));
    if args.fixed_scenes {
        set("randomise_scenes", serde_json::json!(false));
    }
    if let Some(without) = &args.without {
        let off: serde_json::Map<String, serde_json::Value> = without
            .iter()
            .map(|name| (name.clone(), serde_json::Value::Bool(false)))
            .collect();
        set("sim_errors", serde_json::Value::Object(off));
    }
    for (name, json) in [("terrains", &args.terrains), ("settings", &args.settings)] {
        if let Some(json) = json {
            let value =
                serde_json::from_str(json).with_context(|| format!("--{name} is not JSON"))?;
            set(name, value);
        }
    }
    serde_json::from_value(serde_json::Value::Object(request)).context("bad experiment options")
}

/// Runs one shard with a progress line on stderr and writes its record to `out`.
fn run_shard(
    request: &ExperimentRequest,
    shard: Shard,
    models: &pptac_services::trials::TrialModels,
    threads: Option<usize>,
    out: &Path,
) -> anyhow::Result<()> {
    let started = std::time::Instant::now();
    let progress = |done: u32, total: u32| {
        eprint!(
            "\rshard {shard}: {done}/{total} trials, {:.0} s   ",
            started.elapsed().as_secs_f64()
        );
    };
    let record =
        pptac_services::experiments::run_shard(request, shard, models, threads, &progress)?;
    eprintln!();
    pptac_services::store::write_json(out, &record)?;
    let trials: u32 = record.slices.iter().map(|slice| slice.counts.trials).sum();
    eprintln!(
        "shard {shard}: {trials} of {} trials in {:.1} s ({:.3} trials/s)",
        record.total_trials,
        record.elapsed_s,
        f64::from(trials) / record.elapsed_s.max(1e-9)
    );
    println!("{}", out.display());
    Ok(())
}

/// `pptac experiment merge`.
fn merge(args: &MergeArgs) -> anyhow::Result<()> {
    let shards = args
        .shards
        .iter()
        .map(|path| {
            pptac_services::store::read_json::<ShardRecord>(path)?
                .with_context(|| format!("no shard record at {}", path.display()))
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    let data = args
        .data
        .clone()
        .unwrap_or_else(pptac_services::store::default_data_dir);
    let record = Experiments::new(&data).merge(&shards)?;
    eprintln!(
        "{}: {} shards merged, record in {}",
        record.id,
        shards.len(),
        data.join("experiments").display()
    );
    print_table(&record);
    Ok(())
}

/// `pptac experiment replay`: prints the trial's scene, what the record says and what the run
/// gave now; fails when they differ.
fn replay(args: &ReplayArgs) -> anyhow::Result<()> {
    let path = Path::new(&args.experiment);
    let record: ExperimentRecord = if path.is_file() {
        pptac_services::store::read_json(path)?
            .with_context(|| format!("no experiment record at {}", path.display()))?
    } else {
        let data = args
            .data
            .clone()
            .unwrap_or_else(pptac_services::store::default_data_dir);
        Experiments::new(&data).load(&args.experiment)?
    };
    let models = pptac_services::load_trial_models(pptac_policy::PolicyOptions::default())?;
    let again = pptac_services::experiments::replay_trial(&record, args.trial, &models)?;
    let kept = &record.trials[args.trial];
    eprintln!(
        "{} trial {} (cell {}, trial {} of the cell, {}, seed {}, {} seeds)",
        record.id,
        args.trial,
        kept.cell,
        kept.trial,
        kept.controller,
        kept.seed,
        record.seeds.as_str()
    );
    println!("scene: {}", kept.scene);
    let summary = |trial: &pptac_protocol::ExperimentTrial| {
        format!(
            "success {}, aborted {}, slips {}, lifted {:.1} mm",
            trial.success, trial.aborted, trial.slips, trial.lifted_mm
        )
    };
    println!("recorded: {}", summary(kept));
    println!("replayed: {}", summary(&again));
    if again != *kept {
        anyhow::bail!("the replay differs from the record (other models or another pptac?)");
    }
    println!("the replay gives what the record says");
    Ok(())
}

/// Prints the table as CSV and a summary line.
fn print_table(record: &ExperimentRecord) {
    print!("{}", record.csv());
    println!(
        "# {} trials in {:.0} s; the paper's overall success rate: {:.1} %",
        record.done_trials,
        record.elapsed_s,
        record.paper_overall_success_rate * 100.0
    );
}
