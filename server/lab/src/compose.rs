//! Builds the lab's devices from the lab file: the simulated twin or the real driver of each.

use std::sync::Arc;

use pptac_calibration::DepthTable;
use pptac_calibration::file::DEFAULT_FORCE_N_PER_MM;
use pptac_devices::{Arm, Finger, HandBus, LabClock, TactileCamera};
use pptac_sim::{READY_POSE_RAD, SimLab, UrdfHand, rtac_intrinsics};

use crate::capture::CaptureThread;
use crate::config::{ArmConfig, CameraConfig, HandConfig, LabConfig};
use crate::control::LabDevices;
use crate::slip_worker::SlipWorker;
use crate::tactile::SensorModel;

/// A device of the lab file that could not be opened.
#[derive(Debug, thiserror::Error)]
#[error("{device}: {what}")]
pub struct BuildError {
    /// `hand`, `arm`, `camera <sensor>`, or `kinematics`.
    pub device: String,
    /// What failed, e.g. `cannot open the Dynamixel bus on /dev/ttyUSB0`.
    pub what: String,
    /// Why.
    #[source]
    pub source: Box<dyn std::error::Error + Send + Sync>,
}

/// Adds the device and what failed to a driver's error.
trait Context<T> {
    fn device(self, device: impl Into<String>, what: impl Into<String>) -> Result<T, BuildError>;
}

impl<T, E: std::error::Error + Send + Sync + 'static> Context<T> for Result<T, E> {
    fn device(self, device: impl Into<String>, what: impl Into<String>) -> Result<T, BuildError> {
        self.map_err(|source| BuildError {
            device: device.into(),
            what: what.into(),
            source: Box::new(source),
        })
    }
}

/// The devices and, when any device is simulated, the simulated world behind them.
pub struct Lab {
    /// Devices for the control loop.
    pub devices: LabDevices,
    /// The lab clock.
    pub clock: Arc<LabClock>,
    /// The simulated lab, present whenever one device or more is simulated.
    pub sim: Option<Arc<SimLab>>,
}

/// Opens every device named in the config. A real device that cannot be opened fails the
/// start with its name and the reason.
pub fn build(config: &LabConfig) -> Result<Lab, BuildError> {
    let clock = Arc::new(if config.control_loop.faster_than_real_time {
        LabClock::stepped()
    } else {
        LabClock::wall()
    });
    let needs_sim = config.hand == HandConfig::Sim {}
        || config.arm == ArmConfig::Sim {}
        || config
            .cameras
            .in_sensor_order()
            .iter()
            .any(|camera| **camera == CameraConfig::Sim {});
    // The simulated domes are posed by the hand's URDF, the same kinematics as everywhere else.
    let kinematics: Arc<dyn pptac_sim::FingertipKinematics> =
        Arc::new(UrdfHand::pptac().device("kinematics", "the hand's URDF")?);
    let sim =
        needs_sim.then(|| Arc::new(SimLab::new(&config.sim, clock.clone(), kinematics.clone())));
    let sim_lab = || {
        sim.as_ref().ok_or_else(|| BuildError {
            device: "sim".into(),
            what: "internal: a simulated device without a simulated lab".into(),
            source: "no simulated lab".into(),
        })
    };

    let (hand, initial_goal_rad): (Box<dyn HandBus>, _) = match &config.hand {
        HandConfig::Sim {} => (Box::new(sim_lab()?.hand()), Some(READY_POSE_RAD)),
        HandConfig::Dynamixel { dynamixel } => {
            let hand = pptac_dynamixel::DynamixelHand::open((**dynamixel).clone()).device(
                "hand",
                format!("cannot open the Dynamixel bus on {}", dynamixel.port),
            )?;
            // A real hand holds where it is at start; nothing moves until someone asks.
            (Box::new(hand), None)
        }
    };
    let arm: Box<dyn Arm> = match &config.arm {
        ArmConfig::Sim {} => Box::new(sim_lab()?.arm()),
        ArmConfig::Franka { franka } => Box::new(
            pptac_franka::FrankaArm::open(franka)
                .device("arm", format!("cannot open the FR3 at {}", franka.address))?,
        ),
    };
    let mut cameras: Vec<Box<dyn TactileCamera>> = Vec::with_capacity(4);
    let mut sensor_models = Vec::with_capacity(4);
    // A simulated camera renders its frame when asked for it: on a wall clock it is asked on
    // a thread of its own, as a real camera's driver captures, so that rendering never takes
    // the loop's tick (on a stepped clock lab time waits for the tick, which reads it).
    let mut capture =
        (!clock.is_stepped()).then(|| CaptureThread::new(clock.clone(), config.sim.camera_rate_hz));
    for (finger, camera) in Finger::ALL
        .into_iter()
        .zip(config.cameras.in_sensor_order())
    {
        match camera {
            CameraConfig::Sim {} => {
                let sim = sim_lab()?;
                let model = sim_sensor_model(sim, finger)
                    .device(format!("camera {finger}"), "default sensor model")?;
                sensor_models.push(Some(model));
                let camera = sim.camera(finger);
                cameras.push(match capture.as_mut() {
                    Some(capture) => Box::new(capture.add(camera)),
                    None => Box::new(camera),
                });
            }
            CameraConfig::V4l2 { v4l2 } => {
                let camera = pptac_v4l2::V4l2Camera::open(finger, v4l2, clock.clone()).device(
                    format!("camera {finger}"),
                    format!("cannot open {}", v4l2.device),
                )?;
                cameras.push(Box::new(camera));
                sensor_models.push(Some(real_default_model(finger)?));
            }
            CameraConfig::PngFolder { png_folder } => {
                let camera = pptac_v4l2::PngFolderCamera::open(finger, png_folder, clock.clone())
                    .device(
                    format!("camera {finger}"),
                    format!("cannot replay {}", png_folder.folder.display()),
                )?;
                cameras.push(Box::new(camera));
                sensor_models.push(Some(real_default_model(finger)?));
            }
            CameraConfig::Replay { replay } => {
                let dir = std::path::Path::new(&replay.recording);
                let recording = pptac_recorder::Recording::open(dir).device(
                    format!("camera {finger}"),
                    format!("cannot open recording {}", dir.display()),
                )?;
                let camera = pptac_recorder::ReplayCamera::new(
                    &recording,
                    finger,
                    replay.episode,
                    clock.clone(),
                    clock.now(),
                )
                .device(
                    format!("camera {finger}"),
                    format!("cannot replay {}", dir.display()),
                )?
                .looping(replay.looping);
                cameras.push(Box::new(camera));
                // Frames recorded on the sim read back with the sim's model when there is one.
                let model = match &sim {
                    Some(sim) => sim_sensor_model(sim, finger)
                        .device(format!("camera {finger}"), "default sensor model")?,
                    None => real_default_model(finger)?,
                };
                sensor_models.push(Some(model));
            }
        }
    }
    if let Some(capture) = capture {
        capture
            .spawn()
            .device("cameras", "the simulated cameras' capture thread")?;
    }
    Ok(Lab {
        devices: LabDevices {
            cameras,
            hand,
            arm,
            initial_goal_rad,
            sensor_models,
            slip: if !(0.0..1.0).contains(&config.slip.threshold) {
                Err(format!(
                    "slip.threshold {} is outside [0, 1)",
                    config.slip.threshold
                ))
            } else if config.slip.enabled {
                SlipWorker::start(config.slip.threshold as f32)
            } else {
                Err("disabled in the lab file ([slip] enabled = false)".into())
            },
        },
        clock,
        sim,
    })
}

/// The model of a real R-Tac before calibration: the published intrinsics of the R-Tac camera,
/// the nominal pose and the default depth table.
fn real_default_model(finger: Finger) -> Result<SensorModel, BuildError> {
    SensorModel::default_rtac(
        &rtac_intrinsics(),
        &DepthTable::default_rtac(),
        DEFAULT_FORCE_N_PER_MM,
    )
    .device(format!("camera {finger}"), "default sensor model")
}

/// The model of a simulated R-Tac before calibration: its camera's intrinsics, the nominal
/// pose (each simulated sensor is assembled slightly off it) and the optics' nominal table.
pub fn sim_sensor_model(
    sim: &SimLab,
    finger: Finger,
) -> Result<SensorModel, pptac_calibration::ReconstructError> {
    let optics = sim.optics(finger);
    SensorModel::default_rtac(
        optics.intrinsics(),
        &optics.params().nominal_depth_table(),
        DEFAULT_FORCE_N_PER_MM,
    )
}
