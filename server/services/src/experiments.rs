//! Experiment protocols: many grasp trials over controllers x materials x terrains (or the
//! paper's layers ablation), run on a private simulated world stepped faster than real time
//! (see `pptac_grasp::run_sim_trial`), sensed through the lab's camera, pipeline and slip
//! chain (`pptac_lab::PipelineSensing`) or an oracle, tabulated and kept in
//! `<data>/experiments/<id>.json`.
//!
//! A plan can also run in shards on several machines (`run_shard`, one part of its trials
//! each) and be merged into the record a single run gives (`Experiments::merge`): every trial
//! starts from a world restarted for it and a controller seeded by its index, so its outcome
//! does not depend on which machine ran it or what ran before.

mod shards;

use std::ops::Range;
use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};

use parking_lot::Mutex;
use pptac_devices::LabClock;
use pptac_grasp::{GraspMode, GraspSettings, OracleSensing, TrialSensing, run_sim_trial};
use pptac_lab::PipelineSensing;
use pptac_protocol::{
    ExperimentCell, ExperimentProtocol, ExperimentRecord, ExperimentStatus, ExperimentTrial,
    PAPER_OVERALL_SUCCESS_RATE, SeedSet, Sensing, Shard,
};
use pptac_sim::{
    Material, Scene, SceneSpread, SheetSpec, SimErrors, SimLab, SimLabConfig, TerrainSpec,
    UrdfHand, mix_seed,
};
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use crate::error::{ServiceError, ServiceResult};
use crate::store::RecordStore;
use crate::trials::{
    PolicyInference, SIM_SUCCESS_LIFT_M, TrialModels, TrialStart, build_controller, trial_settings,
};

pub use shards::{SHARD_FORMAT, ShardRecord, SliceCounts, merge_shards, run_shard};

/// Body of `POST /api/experiments`. Every field has the paper's default.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields, default)]
pub struct ExperimentRequest {
    /// `materials_terrains` (default) or `layers`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub protocol: Option<ExperimentProtocol>,
    /// Controllers to compare (default: the protocol's four, `GraspMode::PROTOCOL`; also
    /// `force_tracking_policy_wrist`).
    #[schema(value_type = Option<Vec<String>>)]
    #[serde(skip_serializing_if = "Option::is_none")]
    pub controllers: Option<Vec<GraspMode>>,
    /// Materials (default: the paper's four).
    #[schema(value_type = Option<Vec<String>>)]
    #[serde(skip_serializing_if = "Option::is_none")]
    pub materials: Option<Vec<Material>>,
    /// Terrains (default: plane, 10 degree slope, 2 cm book, random curvature).
    #[schema(value_type = Option<Vec<Object>>)]
    #[serde(skip_serializing_if = "Option::is_none")]
    pub terrains: Option<Vec<TerrainSpec>>,
    /// Bonded layers for the `layers` protocol (default 1, 3, 5, 7).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub layers: Option<Vec<u32>>,
    /// Trials per cell (default 20).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub trials_per_cell: Option<u32>,
    /// Target deformation depth, mm (default 1.5).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub target_depth_mm: Option<f64>,
    /// Seed of the trials' scenes and noise (default 1).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub seed: Option<u64>,
    /// `evaluation` (default: for reporting) or `development` (for choosing settings): two
    /// disjoint sets of trial seeds for every `seed`.
    #[schema(value_type = Option<String>)]
    #[serde(skip_serializing_if = "Option::is_none")]
    pub seeds: Option<SeedSet>,
    /// Each trial draws its own scene around the cell's: sheet pose and friction, the book
    /// edge, the slope, a new uneven surface, the hand's start (default true; false runs the
    /// cell's nominal scene in every trial).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub randomise_scenes: Option<bool>,
    /// Which of a real lab's errors the sim models (default: all): `actuation` (encoder
    /// offsets, horn play), `compliance` (joints give way under load), `perception_limit` (the
    /// sensor reads no deeper than 2 mm). Switch one off to measure what it costs.
    #[schema(value_type = Option<Object>)]
    #[serde(skip_serializing_if = "Option::is_none")]
    pub sim_errors: Option<SimErrors>,
    /// How the controllers sense the world: `pipeline` (default: rendered cameras, the
    /// tactile pipeline and the slip network, a frame late, as in the live lab) or `oracle`
    /// (the true indentation and slip, at once).
    #[schema(value_type = Option<String>)]
    #[serde(skip_serializing_if = "Option::is_none")]
    pub sensing: Option<Sensing>,
    /// Every other trial parameter, as for `POST /api/grasp` (docs/grasp.md); unnamed fields
    /// keep their defaults.
    #[schema(value_type = Option<Object>)]
    #[serde(skip_serializing_if = "Option::is_none")]
    pub settings: Option<GraspSettings>,
}

fn name_of<T: Serialize>(value: &T) -> String {
    match serde_json::to_value(value) {
        Ok(serde_json::Value::String(name)) => name,
        Ok(serde_json::Value::Object(map)) => map
            .get("kind")
            .and_then(|kind| kind.as_str())
            .unwrap_or("?")
            .to_owned(),
        _ => "?".to_owned(),
    }
}

/// A planned cell: what to run.
#[derive(Debug, Clone)]
struct PlannedCell {
    mode: GraspMode,
    /// The scene its trials draw theirs around.
    nominal: Scene,
    /// Whether the controller applies to the scene's terrain (else no trial runs).
    applicable: bool,
}

/// Whether `mode` applies to `terrain`: open loop replays a motion planned on a known
/// surface, and the book's edge and the uneven surface have no model it could plan on
/// (the paper reports open loop as N/A there).
fn applies(mode: GraspMode, terrain: &TerrainSpec) -> bool {
    mode != GraspMode::OpenLoop || matches!(terrain, TerrainSpec::Plane | TerrainSpec::Slope { .. })
}

/// Trials the cells of a plan run, `trials_per_cell` each where the controller applies.
fn planned_trials(cells: &[PlannedCell], trials_per_cell: u32) -> u32 {
    cells.iter().filter(|cell| cell.applicable).count() as u32 * trials_per_cell
}

/// Most cells (controllers x scenes) a plan may have.
pub const MAX_CELLS: usize = 256;
/// Most terrains a plan may list.
const MAX_TERRAINS: usize = 16;
/// Most layer counts a layers plan may list.
const MAX_LAYER_COUNTS: usize = 20;
/// Most trials per cell.
const MAX_TRIALS_PER_CELL: u32 = 1000;

/// Refuses a list longer than `max` or with a repeat, naming the field: a plan's size is the
/// product of its lists, so each is bounded before anything is built.
fn bounded<T: PartialEq + std::fmt::Debug>(
    field: &str,
    list: &[T],
    max: usize,
) -> ServiceResult<()> {
    if list.is_empty() || list.len() > max {
        return Err(ServiceError::BadRequest(format!(
            "{field}: 1 to {max} entries, got {}",
            list.len()
        )));
    }
    if let Some((i, repeated)) = list
        .iter()
        .enumerate()
        .find(|(i, x)| list[..*i].contains(x))
    {
        return Err(ServiceError::BadRequest(format!(
            "{field}: entry {i} ({repeated:?}) is listed twice"
        )));
    }
    Ok(())
}

impl PlannedCell {
    /// The table's row of this cell (`plan_index` in the plan) for `counts`.
    fn row(&self, plan_index: usize, counts: &TrialCounts) -> ExperimentCell {
        let per_trial = |count: u32| {
            if counts.trials == 0 {
                0.0
            } else {
                f64::from(count) / f64::from(counts.trials)
            }
        };
        ExperimentCell {
            controller: self.mode.name().to_owned(),
            material: name_of(&self.nominal.sheet.material),
            terrain: name_of(&self.nominal.terrain),
            layers: self.nominal.sheet.layers,
            trials: counts.trials,
            successes: counts.successes,
            success_rate: per_trial(counts.successes),
            mean_slips: per_trial(counts.slips),
            aborted: counts.aborted,
            not_applicable: !self.applicable,
            plan_index,
        }
    }
}

/// What some trials of one cell gave, as counts (which add up exactly over shards).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct TrialCounts {
    /// Trials run.
    pub trials: u32,
    /// Trials where the sheet was pinched and lifted.
    pub successes: u32,
    /// Trials the controller aborted.
    pub aborted: u32,
    /// Slip events responded to, summed over the trials.
    pub slips: u32,
}

impl TrialCounts {
    /// Adds `other`'s trials to these.
    fn add(&mut self, other: &TrialCounts) {
        self.trials += other.trials;
        self.successes += other.successes;
        self.aborted += other.aborted;
        self.slips += other.slips;
    }
}

/// Trials `trials` (indices within the cell) of cell `cell` of a plan: what one worker runs on
/// one private world.
#[derive(Debug, Clone, PartialEq, Eq)]
struct Slice {
    cell: usize,
    trials: Range<u32>,
}

/// The plan's cells in the order workers take them: the controllers alternate, so that two
/// workers seldom wait on the same policy model.
fn work_order(cells: &[PlannedCell]) -> Vec<usize> {
    let mut order: Vec<usize> = (0..cells.len()).collect();
    order.sort_by_key(|&index| {
        let rank = cells[..index]
            .iter()
            .filter(|other| other.mode == cells[index].mode)
            .count();
        (rank, index)
    });
    order
}

/// The slices of `shard`: its contiguous block of the plan's trials counted cell by cell in
/// work order, cut at the cells' ends (so a shard's trials balance the controllers as the
/// work order does). The whole plan, `Shard::WHOLE`, is one slice per cell.
fn shard_slices(cells: &[PlannedCell], trials_per_cell: u32, shard: Shard) -> Vec<Slice> {
    let block = shard.range(u64::from(planned_trials(cells, trials_per_cell)));
    let mut first = 0;
    work_order(cells)
        .into_iter()
        .filter(|&cell| cells[cell].applicable)
        .filter_map(|cell| {
            let per_cell = u64::from(trials_per_cell);
            let start = block.start.max(first) - first;
            let end = block.end.min(first + per_cell).saturating_sub(first);
            first += per_cell;
            // Both lie within 0..=trials_per_cell, a u32.
            (start < end).then_some(Slice {
                cell,
                trials: start as u32..end as u32,
            })
        })
        .collect()
}

fn plan(request: &ExperimentRequest) -> ServiceResult<(ExperimentProtocol, Vec<PlannedCell>, u32)> {
    let protocol = request.protocol.unwrap_or_default();
    let controllers = request
        .controllers
        .clone()
        .unwrap_or_else(|| GraspMode::PROTOCOL.to_vec());
    bounded("controllers", &controllers, GraspMode::ALL.len())?;
    let trials = request.trials_per_cell.unwrap_or(20);
    if trials == 0 || trials > MAX_TRIALS_PER_CELL {
        return Err(ServiceError::BadRequest(format!(
            "trials_per_cell: {trials} is outside 1..={MAX_TRIALS_PER_CELL}"
        )));
    }
    let mut cells = Vec::new();
    let scenes: Vec<(SheetSpec, TerrainSpec)> = match protocol {
        ExperimentProtocol::MaterialsTerrains => {
            let materials = request
                .materials
                .clone()
                .unwrap_or_else(|| Material::ALL.to_vec());
            let terrains = request.terrains.clone().unwrap_or_else(|| {
                vec![
                    TerrainSpec::Plane,
                    TerrainSpec::Slope { angle_deg: 10.0 },
                    TerrainSpec::Book {
                        edge_x_m: 0.0,
                        yaw_deg: 0.0,
                    },
                    TerrainSpec::Spline { seed: 3 },
                ]
            });
            bounded("materials", &materials, Material::ALL.len())?;
            bounded("terrains", &terrains, MAX_TERRAINS)?;
            let cells = controllers.len() * materials.len() * terrains.len();
            if cells > MAX_CELLS {
                return Err(ServiceError::BadRequest(format!(
                    "controllers x materials x terrains: {cells} cells, at most {MAX_CELLS}"
                )));
            }
            materials
                .iter()
                .flat_map(|&material| {
                    terrains.iter().map(move |terrain| {
                        (
                            SheetSpec {
                                material,
                                ..SheetSpec::default()
                            },
                            terrain.clone(),
                        )
                    })
                })
                .collect()
        }
        ExperimentProtocol::Layers => {
            let layers = request.layers.clone().unwrap_or_else(|| vec![1, 3, 5, 7]);
            bounded("layers", &layers, MAX_LAYER_COUNTS)?;
            layers
                .into_iter()
                .map(|layers| {
                    (
                        SheetSpec {
                            layers,
                            ..SheetSpec::default()
                        },
                        TerrainSpec::Plane,
                    )
                })
                .collect()
        }
    };
    for (sheet, terrain) in &scenes {
        sheet
            .validate()
            .map_err(|error| ServiceError::BadRequest(format!("sheet: {error}")))?;
        terrain
            .validate()
            .map_err(|error| ServiceError::BadRequest(format!("terrains: {error}")))?;
    }
    for &mode in &controllers {
        for (sheet, terrain) in &scenes {
            cells.push(PlannedCell {
                mode,
                nominal: Scene {
                    terrain: terrain.clone(),
                    sheet: sheet.clone(),
                    ..Scene::default()
                },
                applicable: applies(mode, terrain),
            });
        }
    }
    if !cells.iter().any(|cell| cell.applicable) {
        return Err(ServiceError::BadRequest(
            "no cell of this plan runs a trial: open loop is N/A on the book and the uneven \
             terrain (it needs a surface it can be planned on)"
                .into(),
        ));
    }
    Ok((protocol, cells, trials))
}

/// How the trials of an experiment sensing with `sensing` run, in words (kept in its record).
fn runner(sensing: Sensing) -> String {
    let senses = match sensing {
        Sensing::Pipeline => {
            "the controllers sense through the lab's chain: rendered camera frames at 120 Hz, \
             the tactile pipeline on each sensor's default model, the slip network, each \
             reading a frame late"
        }
        Sensing::Oracle => {
            "the controllers read the true dome indentation (to the 2 mm perception layer) and \
             an oracle slip signal, at once"
        }
    };
    format!(
        "fast sim: a private simulated world stepped faster than real time, restarted for each \
         trial on its scene; {senses}; the policy runs inline (lab time waits for it)"
    )
}

/// Experiments in `<data>/experiments`, one running at a time.
pub struct Experiments {
    records: RecordStore,
    running: Mutex<Option<Arc<Mutex<ExperimentRecord>>>>,
}

impl Experiments {
    /// The store under `data_dir`.
    pub fn new(data_dir: &Path) -> Self {
        Self {
            records: RecordStore::new(data_dir.join("experiments"), "experiment-"),
            running: Mutex::new(None),
        }
    }

    /// Plans and starts an experiment on its own thread; answers its first record. Nothing is
    /// recorded for a request that is refused.
    pub fn start(
        self: &Arc<Self>,
        request: &ExperimentRequest,
        models: Arc<TrialModels>,
    ) -> ServiceResult<ExperimentRecord> {
        let (protocol, plan) = prepare(request, &models)?;
        let mut running = self.running.lock();
        if let Some(current) = running.as_ref() {
            let current = current.lock();
            if current.status == ExperimentStatus::Running {
                return Err(ServiceError::Conflict(format!(
                    "experiment `{}` is running",
                    current.id
                )));
            }
        }
        let record = ExperimentRecord {
            id: self.records.reserve_id(),
            status: ExperimentStatus::Running,
            protocol,
            total_trials: plan.total_trials(),
            done_trials: 0,
            // The cells no trial runs in, from the start.
            cells: plan
                .cells
                .iter()
                .enumerate()
                .filter(|(_, cell)| !cell.applicable)
                .map(|(index, cell)| cell.row(index, &TrialCounts::default()))
                .collect(),
            runner: runner(plan.sensing),
            paper_overall_success_rate: PAPER_OVERALL_SUCCESS_RATE,
            elapsed_s: 0.0,
            error: None,
            seeds: plan.seeds,
            seed: plan.seed,
            randomised_scenes: plan.spread.is_some(),
            settings: serde_json::to_value(&plan.settings)
                .map_err(|error| ServiceError::Internal(format!("settings: {error}")))?,
            sim_errors: serde_json::to_value(plan.errors)
                .map_err(|error| ServiceError::Internal(format!("sim_errors: {error}")))?,
            sensing: plan.sensing,
            trials: Vec::new(),
        };
        self.save(&record)?;
        let shared = Arc::new(Mutex::new(record.clone()));
        *running = Some(shared.clone());
        drop(running);
        let store = self.clone();
        let spawned = std::thread::Builder::new()
            .name("pptac-experiment".into())
            .spawn(move || store.run(&shared, &plan, &models));
        if let Err(error) = spawned {
            let mut failed = record.clone();
            failed.status = ExperimentStatus::Failed;
            failed.error = Some(format!("cannot start the experiment thread: {error}"));
            self.save(&failed)?;
            return Err(ServiceError::Internal(failed.error.unwrap_or_default()));
        }
        Ok(record)
    }

    fn run(&self, shared: &Mutex<ExperimentRecord>, plan: &Plan, models: &TrialModels) {
        let started = std::time::Instant::now();
        let update = |change: &mut dyn FnMut(&mut ExperimentRecord)| {
            let mut record = shared.lock();
            change(&mut record);
            record.elapsed_s = started.elapsed().as_secs_f64();
            let snapshot = record.clone();
            drop(record);
            if let Err(error) = self.save(&snapshot) {
                tracing::error!("experiment {}: {error}", snapshot.id);
            }
        };
        let slices = shard_slices(&plan.cells, plan.trials, Shard::WHOLE);
        let report = |position: usize, counts: &TrialCounts, trial: &ExperimentTrial| {
            let index = slices[position].cell;
            let row = plan.cells[index].row(index, counts);
            update(&mut |record| {
                record.done_trials += 1;
                record.add_trial(trial.clone());
                record.cells.retain(|existing| existing.plan_index != index);
                let at = record
                    .cells
                    .partition_point(|existing| existing.plan_index < index);
                record.cells.insert(at, row.clone());
            });
        };
        match run_slices(plan, &slices, models, None, &report) {
            Ok(()) => update(&mut |record| record.status = ExperimentStatus::Done),
            Err(error) => update(&mut |record| {
                record.status = ExperimentStatus::Failed;
                record.error = Some(error.to_string());
            }),
        }
    }

    /// Merges a complete set of shard records ([`merge_shards`]) and keeps the experiment
    /// record under a fresh id, where `list` finds it as it finds a local run.
    pub fn merge(&self, shards: &[ShardRecord]) -> ServiceResult<ExperimentRecord> {
        let mut record = merge_shards(shards)?;
        record.id = self.records.reserve_id();
        self.save(&record)?;
        Ok(record)
    }

    fn save(&self, record: &ExperimentRecord) -> ServiceResult<()> {
        Ok(self.records.save(&record.id, record)?)
    }

    /// Every experiment, oldest first (the running one as it stands).
    pub fn list(&self) -> ServiceResult<Vec<ExperimentRecord>> {
        self.records.ids()?.iter().map(|id| self.load(id)).collect()
    }

    /// Reads one experiment (the running one from memory, so it is never half-written).
    pub fn load(&self, id: &str) -> ServiceResult<ExperimentRecord> {
        if let Some(running) = self.running.lock().as_ref() {
            let record = running.lock();
            if record.id == id {
                return Ok(record.clone());
            }
        }
        self.records
            .load(id)?
            .ok_or_else(|| ServiceError::NotFound(format!("no experiment `{id}`")))
    }
}

/// What an experiment runs: its cells, trials per cell, the trial settings, the seeds and
/// how far scenes stray (`None`: every trial on its cell's nominal scene).
struct Plan {
    cells: Vec<PlannedCell>,
    trials: u32,
    settings: GraspSettings,
    seed: u64,
    seeds: SeedSet,
    spread: Option<SceneSpread>,
    errors: SimErrors,
    sensing: Sensing,
}

/// Mixed into a trial's seed for its scene's draw, so that the scene's and the noise's
/// streams differ.
const SCENE_STREAM: u64 = 0x0073_6365_6e65; // "scene"

impl Plan {
    /// Trials of the whole plan.
    fn total_trials(&self) -> u32 {
        planned_trials(&self.cells, self.trials)
    }

    /// The seed and scene of trial `trial` of `cell`: from the seed set, the experiment's
    /// seed, the cell's nominal scene and the index, not the controller, so that every
    /// controller meets the same situations.
    fn trial(&self, cell: &PlannedCell, trial: u32) -> (u64, Scene) {
        let seed = mix_seed(&[
            self.seeds.stream(),
            self.seed,
            cell.nominal.key(),
            u64::from(trial),
        ]);
        let scene = match &self.spread {
            Some(spread) => spread.draw(&cell.nominal, mix_seed(&[seed, SCENE_STREAM])),
            None => cell.nominal.clone(),
        };
        (seed, scene)
    }
}

/// The plan of `request` (with its protocol), refused when a controller's model is missing
/// or a setting is out of range.
fn prepare(
    request: &ExperimentRequest,
    models: &TrialModels,
) -> ServiceResult<(ExperimentProtocol, Plan)> {
    let (protocol, cells, trials) = plan(request)?;
    for cell in &cells {
        if let Some(reason) = models.policies.unavailable_reason(cell.mode) {
            return Err(ServiceError::Unavailable(reason));
        }
    }
    let settings = trial_settings(
        request.settings.clone(),
        request.target_depth_mm,
        &models.kinematics,
    )
    .map_err(|error| ServiceError::BadRequest(format!("settings.{error}")))?;
    let plan = Plan {
        cells,
        trials,
        settings,
        seed: request.seed.unwrap_or(1),
        seeds: request.seeds.unwrap_or_default(),
        spread: request
            .randomise_scenes
            .unwrap_or(true)
            .then(SceneSpread::default),
        errors: request.sim_errors.unwrap_or_default(),
        sensing: request.sensing.unwrap_or_default(),
    };
    Ok((protocol, plan))
}

/// Runs `slices` of `plan` on `threads` worker threads (`None`: one per core; at most one per
/// slice) that take them in order from a shared queue; `report` gets a slice's position in
/// `slices`, its counts and the trial after each of its trials. Stops at the first error and
/// answers it.
fn run_slices(
    plan: &Plan,
    slices: &[Slice],
    models: &TrialModels,
    threads: Option<usize>,
    report: &(dyn Fn(usize, &TrialCounts, &ExperimentTrial) + Sync),
) -> ServiceResult<()> {
    let hand = Arc::new(
        UrdfHand::pptac()
            .map_err(|error| ServiceError::Internal(format!("hand kinematics: {error}")))?,
    );
    let next = AtomicUsize::new(0);
    let failure = Mutex::new(None);
    let workers = threads
        .unwrap_or_else(|| {
            std::thread::available_parallelism().map_or(1, std::num::NonZeroUsize::get)
        })
        .min(slices.len())
        .max(1);
    std::thread::scope(|scope| {
        for _ in 0..workers {
            scope.spawn(|| {
                // Built on the worker's first slice and kept for the rest: every trial
                // restarts the world on its own scene, so a lab serves any cell.
                let mut bench: Option<TrialBench> = None;
                while failure.lock().is_none() {
                    let position = next.fetch_add(1, Ordering::Relaxed);
                    let Some(slice) = slices.get(position) else {
                        return;
                    };
                    let mut report = |counts: &TrialCounts, trial: &ExperimentTrial| {
                        report(position, counts, trial)
                    };
                    let outcome = match &mut bench {
                        Some(bench) => Ok(bench),
                        None => TrialBench::new(&plan.cells[slice.cell].nominal, &hand, plan)
                            .map(|built| bench.insert(built)),
                    }
                    .and_then(|bench| run_slice(plan, slice, models, bench, &mut report));
                    if let Err(error) = outcome {
                        failure.lock().get_or_insert(error);
                    }
                }
            });
        }
    });
    failure.into_inner().map_or(Ok(()), Err)
}

/// A private lab and its sensing, on which a worker runs trial after trial.
struct TrialBench {
    lab: SimLab,
    sensing: LabSensing,
}

impl TrialBench {
    /// A lab first set on `scene`, modelling `plan`'s errors and sensing through its chain.
    fn new(scene: &Scene, hand: &Arc<UrdfHand>, plan: &Plan) -> ServiceResult<Self> {
        let lab = private_lab(scene, hand, plan.errors);
        let sensing = LabSensing::new(plan.sensing, &lab)?;
        Ok(Self { lab, sensing })
    }
}

/// Runs the trials of `slice` on `bench`'s private world, reporting the slice's counts and
/// the trial after each trial. Each trial starts on a world restarted for it on its scene
/// (`SharedWorld::restart_for_trial`) with a controller seeded by its seed, so that its
/// outcome is the same whichever slice, thread or machine runs it, and whatever ran on the
/// bench before.
fn run_slice(
    plan: &Plan,
    slice: &Slice,
    models: &TrialModels,
    bench: &mut TrialBench,
    report: &mut dyn FnMut(&TrialCounts, &ExperimentTrial),
) -> ServiceResult<()> {
    let cell = &plan.cells[slice.cell];
    let mut counts = TrialCounts::default();
    for trial in slice.trials.clone() {
        let (seed, scene) = plan.trial(cell, trial);
        let outcome = run_trial(
            &bench.lab,
            &mut bench.sensing,
            cell.mode,
            &plan.settings,
            models,
            (&scene, seed),
        )?;
        counts.trials += 1;
        counts.successes += u32::from(outcome.success);
        counts.aborted += u32::from(outcome.aborted);
        counts.slips += outcome.slips;
        let scene = serde_json::to_value(&scene)
            .map_err(|error| ServiceError::Internal(format!("scene: {error}")))?;
        let record = outcome.record((slice.cell, trial), cell.mode.name(), seed, scene);
        report(&counts, &record);
    }
    Ok(())
}

/// A simulated lab of its own on a stepped clock, for trials its owner steps, modelling
/// `errors`.
fn private_lab(scene: &Scene, hand: &Arc<UrdfHand>, errors: SimErrors) -> SimLab {
    let config = SimLabConfig {
        terrain: scene.terrain.clone(),
        sheet: scene.sheet.clone(),
        ..SimLabConfig::default()
    };
    let lab = SimLab::new(&config, Arc::new(LabClock::stepped()), hand.clone());
    lab.world().lock().world.set_errors(errors);
    lab
}

/// The sensing of one private lab, kept from trial to trial (the pipeline's models and
/// network are loaded once).
enum LabSensing {
    Oracle(OracleSensing),
    Pipeline(Box<PipelineSensing>),
}

impl LabSensing {
    /// `sensing` on `lab`; unavailable when the slip network cannot be loaded.
    fn new(sensing: Sensing, lab: &SimLab) -> ServiceResult<Self> {
        Ok(match sensing {
            Sensing::Oracle => LabSensing::Oracle(OracleSensing),
            Sensing::Pipeline => LabSensing::Pipeline(Box::new(
                PipelineSensing::new(lab)
                    .map_err(|error| ServiceError::Unavailable(format!("sensing: {error}")))?,
            )),
        })
    }

    /// Ready for a trial on the world just restarted.
    fn start_trial(&mut self) -> &mut dyn TrialSensing {
        match self {
            LabSensing::Oracle(oracle) => oracle,
            LabSensing::Pipeline(pipeline) => {
                pipeline.start_trial();
                pipeline.as_mut()
            }
        }
    }
}

/// What one trial gave.
struct TrialOutcome {
    success: bool,
    aborted: bool,
    slips: u32,
    lifted_mm: f64,
}

impl TrialOutcome {
    /// The record's row of this outcome: trial `trial` of cell `cell`, run by `controller`
    /// with `seed` on `scene` (its JSON).
    fn record(
        self,
        (cell, trial): (usize, u32),
        controller: &str,
        seed: u64,
        scene: serde_json::Value,
    ) -> ExperimentTrial {
        ExperimentTrial {
            cell,
            trial,
            controller: controller.to_owned(),
            seed,
            scene,
            success: self.success,
            aborted: self.aborted,
            slips: self.slips,
            lifted_mm: self.lifted_mm,
        }
    }
}

/// Runs one trial of `mode` on `lab`'s world restarted on `scene` with `seed`, sensing it
/// through `sensing`; answers what it gave.
fn run_trial(
    lab: &SimLab,
    sensing: &mut LabSensing,
    mode: GraspMode,
    settings: &GraspSettings,
    models: &TrialModels,
    (scene, seed): (&Scene, u64),
) -> ServiceResult<TrialOutcome> {
    let (q, wrist) = {
        let mut world = lab.world().lock();
        world.world.set_scene(scene);
        world.restart_for_trial(seed);
        (
            world.world.hand.position_rad,
            world.world.arm.world_from_wrist,
        )
    };
    let controller = build_controller(
        mode,
        settings.clone(),
        models.kinematics.clone(),
        &models.policies,
        TrialStart {
            q_rad: &q,
            world_from_wrist: &wrist,
            terrain: Some(&scene.terrain),
        },
        seed,
        PolicyInference::Inline,
    )?;
    let outcome = run_sim_trial(
        lab.world(),
        controller,
        sensing.start_trial(),
        120.0,
        settings.timeout_s,
    )
    .map_err(|error| ServiceError::Internal(format!("sensing failed: {error}")))?;
    Ok(TrialOutcome {
        success: outcome.pinched && outcome.lifted_m >= SIM_SUCCESS_LIFT_M,
        aborted: outcome.verdict.aborted,
        slips: outcome.slip_count,
        lifted_mm: outcome.lifted_m * 1e3,
    })
}

/// Runs trial `index` of `record` again, from what the record keeps (its cell's controller,
/// the settings, the trial's scene and seed), and answers what it gave now: the same as the
/// record's when the models and the sim are the ones it ran with.
pub fn replay_trial(
    record: &ExperimentRecord,
    index: usize,
    models: &TrialModels,
) -> ServiceResult<ExperimentTrial> {
    let kept = record.trials.get(index).ok_or_else(|| {
        ServiceError::NotFound(format!(
            "{} keeps {} trials; there is no trial {index}",
            record.id,
            record.trials.len()
        ))
    })?;
    let unreadable =
        |what: &str, error: serde_json::Error| ServiceError::BadRequest(format!("{what}: {error}"));
    let mode: GraspMode = serde_json::from_value(kept.controller.clone().into())
        .map_err(|error| unreadable("controller", error))?;
    let settings: GraspSettings = serde_json::from_value(record.settings.clone())
        .map_err(|error| unreadable("settings", error))?;
    let scene: Scene =
        serde_json::from_value(kept.scene.clone()).map_err(|error| unreadable("scene", error))?;
    scene.validate().map_err(ServiceError::BadRequest)?;
    // Records from before the errors were switchable ran with all of them.
    let errors: SimErrors = if record.sim_errors.is_null() {
        SimErrors::default()
    } else {
        serde_json::from_value(record.sim_errors.clone())
            .map_err(|error| unreadable("sim_errors", error))?
    };
    if let Some(reason) = models.policies.unavailable_reason(mode) {
        return Err(ServiceError::Unavailable(reason));
    }
    let hand = Arc::new(
        UrdfHand::pptac()
            .map_err(|error| ServiceError::Internal(format!("hand kinematics: {error}")))?,
    );
    let lab = private_lab(&scene, &hand, errors);
    let mut sensing = LabSensing::new(record.sensing, &lab)?;
    let outcome = run_trial(
        &lab,
        &mut sensing,
        mode,
        &settings,
        models,
        (&scene, kept.seed),
    )?;
    Ok(outcome.record(
        (kept.cell, kept.trial),
        &kept.controller,
        kept.seed,
        kept.scene.clone(),
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_default_plan_is_the_papers_protocol() {
        let (protocol, cells, trials) = plan(&ExperimentRequest::default()).unwrap();
        assert_eq!(protocol, ExperimentProtocol::MaterialsTerrains);
        assert_eq!(cells.len(), 4 * 4 * 4);
        assert_eq!(trials, 20);
        let layers = ExperimentRequest {
            protocol: Some(ExperimentProtocol::Layers),
            controllers: Some(vec![GraspMode::ForceTracking]),
            ..ExperimentRequest::default()
        };
        let (_, cells, _) = plan(&layers).unwrap();
        assert_eq!(
            cells
                .iter()
                .map(|c| c.nominal.sheet.layers)
                .collect::<Vec<_>>(),
            [1, 3, 5, 7]
        );
        let zero = ExperimentRequest {
            trials_per_cell: Some(0),
            ..ExperimentRequest::default()
        };
        assert!(matches!(plan(&zero), Err(ServiceError::BadRequest(_))));
    }

    /// Starts `request` on a store in a fresh folder and waits for its end.
    fn run_to_end(request: &ExperimentRequest, name: &str) -> ExperimentRecord {
        let data = std::env::temp_dir().join(format!("pptac-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&data);
        let experiments = Arc::new(Experiments::new(&data));
        let models =
            Arc::new(crate::load_trial_models(pptac_policy::PolicyOptions::default()).unwrap());
        let started = experiments.start(request, models).unwrap();
        let record = loop {
            let record = experiments.load(&started.id).unwrap();
            if record.status != ExperimentStatus::Running {
                break record;
            }
            std::thread::sleep(std::time::Duration::from_millis(100));
        };
        let _ = std::fs::remove_dir_all(&data);
        assert_eq!(record.status, ExperimentStatus::Done, "{record:?}");
        record
    }

    #[test]
    fn every_trial_draws_its_scene_and_replays_exactly_from_its_record() {
        let request = ExperimentRequest {
            controllers: Some(vec![GraspMode::ForceTracking, GraspMode::OpenLoop]),
            materials: Some(vec![Material::Cloth]),
            terrains: Some(vec![TerrainSpec::Slope { angle_deg: 10.0 }]),
            trials_per_cell: Some(2),
            ..ExperimentRequest::default()
        };
        let record = run_to_end(&request, "replay");
        assert_eq!(record.seeds, SeedSet::Evaluation);
        assert!(record.randomised_scenes);
        let cells_and_trials: Vec<(usize, u32)> =
            record.trials.iter().map(|t| (t.cell, t.trial)).collect();
        assert_eq!(cells_and_trials, [(0, 0), (0, 1), (1, 0), (1, 1)]);
        let [a0, a1, b0, b1] = [0, 1, 2, 3].map(|i| &record.trials[i]);
        assert_ne!(a0.scene, a1.scene, "two trials of a cell, two situations");
        assert_eq!(
            a0.scene, b0.scene,
            "both controllers meet the same situation"
        );
        assert_eq!((a0.seed, a1.seed), (b0.seed, b1.seed));
        assert_eq!(a0.controller, "force_tracking");
        assert_eq!(b1.controller, "open_loop");
        let models = crate::load_trial_models(pptac_policy::PolicyOptions::default()).unwrap();
        for index in [1, 2] {
            let again = replay_trial(&record, index, &models).unwrap();
            assert_eq!(again, record.trials[index], "trial {index} replays exactly");
        }
        assert!(matches!(
            replay_trial(&record, 4, &models),
            Err(ServiceError::NotFound(_))
        ));
        // The development seeds are another set; fixed scenes repeat the nominal one.
        let development = plan_of(&ExperimentRequest {
            seeds: Some(SeedSet::Development),
            ..request.clone()
        });
        let evaluation = plan_of(&request);
        let cell = &evaluation.cells[0];
        assert_ne!(development.trial(cell, 0), evaluation.trial(cell, 0));
        let fixed = plan_of(&ExperimentRequest {
            randomise_scenes: Some(false),
            ..request
        });
        assert_eq!(fixed.trial(cell, 1).1, cell.nominal);
    }

    #[test]
    fn a_worker_runs_a_cell_on_the_lab_it_kept_as_on_a_fresh_one() {
        // Two cells on one worker: the second runs on the lab and sensing chain built for
        // the first (cloth), and must give what a fresh lab gives.
        let request = ExperimentRequest {
            controllers: Some(vec![GraspMode::OpenLoop]),
            materials: Some(vec![Material::Cloth, Material::Paper]),
            terrains: Some(vec![TerrainSpec::Slope { angle_deg: 10.0 }]),
            trials_per_cell: Some(1),
            ..ExperimentRequest::default()
        };
        let plan = plan_of(&request);
        assert_eq!(plan.sensing, Sensing::Pipeline);
        let slices = shard_slices(&plan.cells, plan.trials, Shard::WHOLE);
        let models = crate::load_trial_models(pptac_policy::PolicyOptions::default()).unwrap();
        let run = |slices: &[Slice]| {
            let trials = Mutex::new(Vec::new());
            let keep = |_: usize, _: &TrialCounts, trial: &ExperimentTrial| {
                trials.lock().push(trial.clone());
            };
            run_slices(&plan, slices, &models, Some(1), &keep).unwrap();
            trials.into_inner()
        };
        let kept = run(&slices);
        assert_eq!(kept.len(), 2);
        assert!(kept[1].lifted_mm > 0.0, "{:?}", kept[1]);
        assert_eq!(
            run(&slices[1..]),
            kept[1..],
            "paper after cloth, as on its own"
        );
    }

    /// The plan of `request` with the committed models' kinematics.
    fn plan_of(request: &ExperimentRequest) -> Plan {
        let models = crate::load_trial_models(pptac_policy::PolicyOptions::default()).unwrap();
        prepare(request, &models).unwrap().1
    }

    #[test]
    fn open_loop_is_not_applicable_off_the_plane_and_the_slope() {
        let request = ExperimentRequest {
            controllers: Some(vec![GraspMode::ForceTracking, GraspMode::OpenLoop]),
            materials: Some(vec![Material::Paper]),
            ..ExperimentRequest::default()
        };
        let (_, cells, trials) = plan(&request).unwrap();
        let applicable: Vec<(&str, bool)> = cells
            .iter()
            .map(|cell| (cell.mode.name(), cell.applicable))
            .collect();
        assert_eq!(
            applicable,
            [
                ("force_tracking", true),
                ("force_tracking", true),
                ("force_tracking", true),
                ("force_tracking", true),
                ("open_loop", true),
                ("open_loop", true),
                ("open_loop", false),
                ("open_loop", false),
            ]
        );
        assert_eq!(planned_trials(&cells, trials), 6 * 20);
        // No shard gets a trial of a cell that does not apply, and together they hold all.
        let slices: Vec<Slice> = Shard::all(3)
            .flat_map(|shard| shard_slices(&cells, trials, shard))
            .collect();
        assert!(slices.iter().all(|slice| cells[slice.cell].applicable));
        let total: usize = slices.iter().map(|slice| slice.trials.len()).sum();
        assert_eq!(total, 120);
        let row = cells[6].row(6, &TrialCounts::default());
        assert!(row.not_applicable && row.trials == 0);
        let nothing_applies = ExperimentRequest {
            controllers: Some(vec![GraspMode::OpenLoop]),
            terrains: Some(vec![TerrainSpec::Spline { seed: 1 }]),
            ..ExperimentRequest::default()
        };
        assert!(matches!(
            plan(&nothing_applies),
            Err(ServiceError::BadRequest(_))
        ));
    }

    #[test]
    fn a_plan_is_bounded_before_it_is_built() {
        let terrains = (0..MAX_TERRAINS as u64)
            .map(|seed| TerrainSpec::Spline { seed })
            .collect::<Vec<_>>();
        // 4 x 4 x 16 = 256 cells: the largest plan.
        let largest = ExperimentRequest {
            terrains: Some(terrains.clone()),
            ..ExperimentRequest::default()
        };
        assert_eq!(plan(&largest).unwrap().1.len(), MAX_CELLS);
        let mut too_many = terrains;
        too_many.push(TerrainSpec::Plane);
        let refused = |request: ExperimentRequest| match plan(&request) {
            Err(ServiceError::BadRequest(detail)) => detail,
            other => panic!("{other:?}"),
        };
        assert!(
            refused(ExperimentRequest {
                terrains: Some(too_many),
                ..ExperimentRequest::default()
            })
            .contains("terrains")
        );
        assert!(
            refused(ExperimentRequest {
                controllers: Some(vec![GraspMode::Policy, GraspMode::Policy]),
                ..ExperimentRequest::default()
            })
            .contains("twice")
        );
        assert!(
            refused(ExperimentRequest {
                protocol: Some(ExperimentProtocol::Layers),
                layers: Some((1..=21).collect()),
                ..ExperimentRequest::default()
            })
            .contains("layers")
        );
    }
}
