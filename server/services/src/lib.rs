//! PP-Tac Console's services: the domain logic between the API and the lab.
//!
//! [`Services`] is the one object the API holds: the control loop's handle, the lab file in
//! force, the simulated lab, and the stores of the data folder, with the operations the API
//! offers on them:
//!
//! * [`store`]: one id rule, one atomic writer, numbered JSON records; [`time`]: UTC stamps;
//! * [`trials`]: grasp trials from request to record;
//! * [`experiments`]: protocols of many trials on private fast sims;
//! * [`recordings`]: the recorder the loop feeds and the recordings in the data folder;
//! * [`wizard`]: the calibration wizard and the store of accepted calibrations;
//! * [`maps`]: the live depth/normal maps hub; [`events`]: the recent events log;
//! * [`control`]: health, run-time settings, e-stop, the hold mode's goals, the sim's scene.
//!
//! Nothing here knows about HTTP: errors are [`ServiceError`]s the API maps to status codes.

pub mod control;
pub mod error;
pub mod events;
pub mod experiments;
pub mod maps;
pub mod recordings;
pub mod store;
pub mod time;
pub mod trials;
pub mod wizard;
pub mod work;

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Instant;

use parking_lot::RwLock;
use pptac_lab::{BuildError, LabConfig, LoopCommand, LoopHandle};
use pptac_sim::SimLab;

pub use error::{ServiceError, ServiceResult, StoreError};
pub use store::ID_PATTERN;
pub use trials::{TrialModels, TrialRecord};

/// Why the lab could not start.
#[derive(Debug, thiserror::Error)]
pub enum StartError {
    /// The data folder could not be made.
    #[error("cannot create data folder {}: {source}", path.display())]
    DataFolder {
        /// The folder.
        path: PathBuf,
        /// Why.
        #[source]
        source: std::io::Error,
    },
    /// A device of the lab file could not be opened.
    #[error(transparent)]
    Lab(#[from] BuildError),
    /// The hand's kinematics could not be built from its URDF.
    #[error("cannot build the hand's kinematics from its URDF: {0}")]
    Kinematics(String),
    /// The control loop's thread could not start.
    #[error("cannot start the control loop: {0}")]
    Loop(#[source] std::io::Error),
}

/// Everything the API works with.
pub struct Services {
    /// The control loop.
    pub lab: LoopHandle,
    /// The lab file as running now.
    pub config: RwLock<LabConfig>,
    /// The simulated lab, when any device is simulated.
    pub sim: Option<Arc<SimLab>>,
    /// Recent events.
    pub events: Arc<events::EventLog>,
    /// When the lab started.
    pub started: Instant,
    /// The data folder.
    pub data_dir: PathBuf,
    /// The calibration wizard's sessions and calibration store.
    pub wizard: Arc<wizard::Wizard>,
    /// The recordings and the running recorder.
    pub recordings: recordings::Recordings,
    /// Grasp trial records and the running trial.
    pub trials: trials::Trials,
    /// Kinematics and policies the trials use.
    pub models: Arc<TrialModels>,
    /// Experiment protocols and the running one.
    pub experiments: Arc<experiments::Experiments>,
    /// Why slip detection is unavailable (`None` when it runs).
    pub slip_unavailable: Option<Arc<str>>,
    /// The live maps.
    pub maps: Arc<maps::MapHub>,
}

/// A started lab: its services and the control loop's thread.
pub struct RunningLab {
    /// The services.
    pub services: Arc<Services>,
    /// The control loop's thread; join it after [`Services::stop`].
    pub loop_thread: JoinHandle<()>,
}

/// The trial models: the hand's kinematics and the committed policies, run with `policy`.
pub fn load_trial_models(policy: pptac_policy::PolicyOptions) -> Result<TrialModels, StartError> {
    Ok(TrialModels {
        kinematics: Arc::new(
            pptac_kinematics::HandKinematics::pptac()
                .map_err(|error| StartError::Kinematics(error.to_string()))?,
        ),
        policies: trials::PolicyModels::load(policy),
    })
}

/// How the live lab runs its policy: the lab file's `[policy] threads`, else what suits this
/// CPU; logged.
fn live_policy_options(config: &pptac_lab::config::PolicyConfig) -> pptac_policy::PolicyOptions {
    let cpu = pptac_policy::CpuFeatures::detect();
    let options = match config.threads {
        Some(threads) => pptac_policy::PolicyOptions::with_threads(threads),
        None => pptac_policy::PolicyOptions::for_cpu(&cpu),
    };
    tracing::info!(
        "policy: {} ONNX Runtime thread(s){} on {cpu}",
        options.intra_threads,
        if options.spinning {
            ", spin-waiting"
        } else {
            ""
        }
    );
    options
}

impl Services {
    /// Opens the lab file's devices, puts each sensor on its active calibration from the data
    /// folder, and starts the control loop.
    pub fn start(config: LabConfig, data_dir: &Path) -> Result<RunningLab, StartError> {
        std::fs::create_dir_all(data_dir).map_err(|source| StartError::DataFolder {
            path: data_dir.to_owned(),
            source,
        })?;
        let mut lab = pptac_lab::build(&recordings::with_replay_paths(&config, data_dir))?;
        let calibrations = wizard::store::Store::new(data_dir);
        wizard::load_active_models(&calibrations, &mut lab.devices.sensor_models);
        let slip_unavailable: Option<Arc<str>> = lab
            .devices
            .slip
            .as_ref()
            .err()
            .map(|reason| reason.as_str().into());
        let (handle, loop_thread) = pptac_lab::control::spawn(
            lab.devices,
            lab.clock,
            config.control_loop.rate_hz,
            std::time::Duration::from_millis(config.control_loop.watchdog_ms),
        )
        .map_err(StartError::Loop)?;
        let models = Arc::new(load_trial_models(live_policy_options(&config.policy))?);
        let maps = Arc::new(maps::MapHub::new(
            handle.clone(),
            lab.sim.clone(),
            calibrations,
        ));
        let services = Arc::new(Services {
            lab: handle,
            config: RwLock::new(config),
            sim: lab.sim,
            events: Arc::default(),
            started: Instant::now(),
            data_dir: data_dir.to_owned(),
            wizard: Arc::new(wizard::Wizard::new(data_dir)),
            recordings: recordings::Recordings::new(data_dir),
            trials: trials::Trials::new(data_dir),
            models,
            experiments: Arc::new(experiments::Experiments::new(data_dir)),
            slip_unavailable,
            maps,
        });
        Ok(RunningLab {
            services,
            loop_thread,
        })
    }

    /// Starts the tasks that follow the loop (the event log, the maps hub); call once inside
    /// the tokio runtime.
    pub fn start_background_tasks(&self) {
        tokio::spawn(self.events.clone().follow(self.lab.clone()));
        tokio::spawn(self.maps.clone().run());
    }

    /// Leaves the hardware safe (e-stop: torque off, arm stopped) and stops the loop.
    pub fn stop(&self) {
        self.lab.send(LoopCommand::EStop);
        self.lab.send(LoopCommand::Shutdown);
    }
}
