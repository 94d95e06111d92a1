//! Direct control of the lab: health, run-time settings, e-stop, the hold mode's joint goals and
//! wrist target, and the simulated lab's scene, faults and indenters.

use std::collections::BTreeMap;

use nalgebra::{Isometry3, Point3, Quaternion, Translation3, UnitQuaternion};
use pptac_devices::{Finger, JOINT_COUNT, JOINTS, clamp_to_limits};
use pptac_lab::{LabConfig, LoopCommand};
use pptac_protocol::{DeviceStatus, LabEvent, LabEventKind, LoopStatus, SlipDetectionReading};
use pptac_sim::{SheetSpec, SimFaults, SimLab, TerrainSpec};
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use crate::Services;
use crate::error::{ServiceError, ServiceResult};

/// Reach of the arm's workspace around its base that the API accepts, metres.
const WORKSPACE_RADIUS_M: f64 = 0.85;
/// Height range of wrist targets the API accepts, metres.
const WORKSPACE_HEIGHT_M: std::ops::RangeInclusive<f64> = 0.0..=1.0;
/// The range of every wrist-target coordinate, metres: the box around the workspace's
/// cylinder, which the schema states (the cylinder is the service's rule).
const WORKSPACE_BOX_M: (f64, f64) = (-WORKSPACE_RADIUS_M, 1.0);
/// Largest number of jig pins pressed at once (the R-Tac jig's holes).
pub const MAX_PINS: usize = 29;

/// Whether the lab is healthy.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum HealthStatus {
    /// Every device answers and the loop ticks.
    Ok,
    /// A device is lost; the loop ticks.
    Degraded,
    /// The control loop is stalled or has failed: the state is stale.
    Failed,
}

/// The control loop's liveness.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct LoopHealth {
    /// Ticking, stalled or failed.
    pub status: LoopStatus,
    /// Time since the last tick ended, ms.
    pub last_tick_age_ms: f64,
}

/// Answer of `GET /api/health`.
#[derive(Debug, Serialize, ToSchema)]
pub struct Health {
    /// `ok` when every device answers, `degraded` otherwise.
    pub status: HealthStatus,
    /// Server version.
    pub version: &'static str,
    /// Seconds since start.
    pub uptime_s: f64,
    /// Whether the e-stop is engaged.
    pub estop: bool,
    /// Devices that are lost, with their error.
    pub lost_devices: Vec<String>,
    /// Whether every device runs on its simulated twin.
    pub simulated: bool,
    /// Whether slip detection runs, and why not.
    pub slip_detection: SlipDetectionReading,
    /// Whether the control loop ticks.
    #[serde(rename = "loop")]
    pub loop_health: LoopHealth,
}

/// Answer of `POST /api/estop`.
#[derive(Debug, Serialize, ToSchema)]
pub struct EstopAnswer {
    /// The e-stop is engaged: the devices' emergency stops went out from the request itself,
    /// and the loop follows at its next tick.
    pub estop: bool,
    /// Devices whose emergency stop failed, with the reason (empty when all took).
    pub failed: Vec<String>,
}

/// What `PUT /api/config` may change while running. Device backends need a restart.
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct ConfigUpdate {
    /// New control-loop rate, Hz (1..=1000).
    #[schema(minimum = 1, maximum = 1000)]
    pub loop_rate_hz: Option<f64>,
    /// New highest WebSocket state rate, Hz (1..=1000).
    #[schema(minimum = 1, maximum = 1000)]
    pub max_ws_rate_hz: Option<f64>,
}

/// Body of `POST /api/hand/goal`: all 16 goals, or some joints by name (the others keep
/// their present goal); exactly one of the two.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HandGoalRequest {
    /// All 16 goals in bus order, rad.
    pub goal_rad: Option<Vec<f64>>,
    /// Goals of named joints, rad, e.g. `{"index_mcp": 0.9}`.
    pub joints_rad: Option<BTreeMap<String, f64>>,
}

/// Answer of `POST /api/hand/goal`.
#[derive(Debug, Serialize, ToSchema)]
pub struct HandGoalAnswer {
    /// The goals sent to the hand after clamping to the joint limits, rad.
    pub goal_rad: Vec<f64>,
    /// Names of joints whose requested goal was outside its limits and was clamped.
    pub clamped: Vec<String>,
}

/// Body and answer of `POST /api/arm/pose`.
#[derive(Debug, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct ArmPoseRequest {
    /// Wrist position, world frame, metres: within 0.85 m of the base's axis, 0..=1 m high
    /// (the schema states the box around that cylinder; outside the cylinder: 422).
    #[schema(schema_with = position_m_schema)]
    pub position_m: [f64; 3],
    /// Wrist orientation (w, x, y, z), normalised (any length but zero); the present one
    /// when left out.
    #[schema(schema_with = orientation_wxyz_schema)]
    pub orientation_wxyz: Option<[f64; 4]>,
}

/// Body and answer of `POST /api/sim/scene`.
#[derive(Debug, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct SceneRequest {
    /// Terrain, e.g. `{"kind": "slope", "angle_deg": 10}`; kinds `plane`, `slope`, `book`,
    /// `spline`; the present one when left out.
    pub terrain: Option<TerrainSpec>,
    /// Sheet, e.g. `{"material": "plastic_bag", "layers": 1}`; materials `paper`, `plastic_bag`,
    /// `cloth`, `kraft_paper`; the present one when left out.
    pub sheet: Option<SheetSpec>,
}

/// Body of `POST /api/sim/sensors/{sensor}/indenter`.
#[derive(Debug, Deserialize, ToSchema)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum IndenterRequest {
    /// Lift whatever is pressed into the sensor.
    None,
    /// Press a ball along the dome axis.
    Ball {
        /// Ball radius, mm (0.5..=20).
        #[schema(minimum = 0.5, maximum = 20)]
        radius_mm: f64,
        /// Indentation at the apex, mm (0..=4).
        #[schema(minimum = 0, maximum = 4)]
        depth_mm: f64,
        /// Offset of the press from the dome axis in the sensor's x, y, mm (each within 10).
        #[serde(default)]
        #[schema(schema_with = ball_offset_mm_schema)]
        offset_mm: [f64; 2],
    },
    /// Press calibration-jig pins at these holes (sensor frame, mm).
    Pins {
        /// Hole positions, sensor frame, mm: 1 to 29 of them, no two alike, coordinates
        /// within 40 mm.
        #[schema(schema_with = holes_sensor_mm_schema)]
        holes_sensor_mm: Vec<[f64; 3]>,
    },
}

impl Services {
    fn send(&self, command: LoopCommand) -> ServiceResult<()> {
        if self.lab.send(command) {
            Ok(())
        } else {
            Err(ServiceError::Unavailable(
                "the control loop has stopped".into(),
            ))
        }
    }

    fn refuse_under_estop(&self) -> ServiceResult<()> {
        if self.lab.latest().snapshot.estop {
            return Err(ServiceError::Conflict(
                "the e-stop is engaged: release it first (POST /api/estop/release)".into(),
            ));
        }
        Ok(())
    }

    /// Liveness and device health.
    pub fn health(&self) -> Health {
        let latest = self.lab.latest();
        let lost_devices: Vec<String> = latest
            .snapshot
            .devices
            .iter()
            .filter(|device| device.status != DeviceStatus::Ok)
            .map(|device| {
                format!(
                    "{}: {}",
                    device.device,
                    device.error.as_deref().unwrap_or("lost")
                )
            })
            .collect();
        let liveness = self.lab.liveness();
        Health {
            slip_detection: latest.snapshot.slip_detection.clone(),
            status: if liveness.status != LoopStatus::Ticking {
                HealthStatus::Failed
            } else if lost_devices.is_empty() {
                HealthStatus::Ok
            } else {
                HealthStatus::Degraded
            },
            version: env!("CARGO_PKG_VERSION"),
            uptime_s: self.started.elapsed().as_secs_f64(),
            // An emergency stop engaged outside the loop counts before the loop has seen it.
            estop: latest.snapshot.estop || liveness.emergency_engaged,
            lost_devices,
            simulated: self.config.read().all_simulated(),
            loop_health: LoopHealth {
                status: liveness.status,
                last_tick_age_ms: liveness.last_tick_age_ms,
            },
        }
    }

    /// Changes run-time settings; answers the lab file now in force.
    pub fn update_config(&self, update: &ConfigUpdate) -> ServiceResult<LabConfig> {
        let mut candidate = self.config.read().clone();
        if let Some(rate_hz) = update.loop_rate_hz {
            candidate.control_loop.rate_hz = rate_hz;
        }
        if let Some(rate_hz) = update.max_ws_rate_hz {
            candidate.server.max_ws_rate_hz = rate_hz;
        }
        candidate.validate().map_err(|message| {
            ServiceError::BadRequest(message.replace("loop.rate_hz", "loop_rate_hz"))
        })?;
        if let Some(rate_hz) = update.loop_rate_hz {
            self.send(LoopCommand::SetRate(rate_hz))?;
        }
        *self.config.write() = candidate.clone();
        self.publish(LabEventKind::Config, "run-time config changed".to_owned());
        Ok(candidate)
    }

    fn publish(&self, kind: LabEventKind, detail: String) {
        self.lab.publish_event(LabEvent {
            time_s: self.lab.latest().snapshot.time_s,
            kind,
            detail,
            data: None,
        });
    }

    /// Engages the e-stop: the devices' emergency stops at once, from this thread (whatever
    /// the loop is doing), then the loop's own e-stop at its next tick.
    pub fn engage_estop(&self) -> EstopAnswer {
        EstopAnswer {
            estop: true,
            failed: self.lab.emergency_stop(),
        }
    }

    /// Releases the e-stop: torque back on holding the present position.
    pub fn release_estop(&self) -> ServiceResult<()> {
        self.send(LoopCommand::ReleaseEStop)
    }

    /// Sets joint goals of the hold mode, clamped to the joint limits.
    pub fn set_joint_goals(&self, request: &HandGoalRequest) -> ServiceResult<HandGoalAnswer> {
        self.refuse_under_estop()?;
        let latest = self.lab.latest();
        let mut goal = [0.0; JOINT_COUNT];
        for (value, joint) in goal.iter_mut().zip(&latest.snapshot.joints) {
            *value = joint.goal_rad;
        }
        match (&request.goal_rad, &request.joints_rad) {
            (Some(_), Some(_)) | (None, None) => {
                return Err(ServiceError::BadRequest(
                    "send exactly one of `goal_rad` (16 values) or `joints_rad` (by name)".into(),
                ));
            }
            (Some(all), None) => {
                if all.len() != JOINT_COUNT {
                    return Err(ServiceError::BadRequest(format!(
                        "goal_rad: expected {JOINT_COUNT} values, got {}",
                        all.len()
                    )));
                }
                goal.copy_from_slice(all);
            }
            (None, Some(named)) => {
                for (name, value) in named {
                    let index = JOINTS
                        .iter()
                        .position(|spec| spec.name == name)
                        .ok_or_else(|| {
                            ServiceError::BadRequest(format!(
                                "joints_rad: unknown joint `{name}`; joints are {}",
                                JOINTS
                                    .iter()
                                    .map(|spec| spec.name)
                                    .collect::<Vec<_>>()
                                    .join(", ")
                            ))
                        })?;
                    goal[index] = *value;
                }
            }
        }
        if let Some(index) = goal.iter().position(|value| !value.is_finite()) {
            return Err(ServiceError::BadRequest(format!(
                "goal of {} is not a finite number",
                JOINTS[index].name
            )));
        }
        let clamped_goal = clamp_to_limits(&goal);
        let clamped = JOINTS
            .iter()
            .zip(goal.iter().zip(&clamped_goal))
            .filter(|(_, (asked, sent))| asked != sent)
            .map(|(spec, _)| spec.name.to_owned())
            .collect();
        self.send(LoopCommand::SetJointGoals(clamped_goal))?;
        Ok(HandGoalAnswer {
            goal_rad: clamped_goal.to_vec(),
            clamped,
        })
    }

    /// Commands the wrist pose of the hold mode; answers the pose sent (the orientation
    /// normalised).
    pub fn set_wrist_pose(&self, request: &ArmPoseRequest) -> ServiceResult<ArmPoseRequest> {
        self.refuse_under_estop()?;
        let latest = self.lab.latest();
        let [x, y, z] = request.position_m;
        let (low, high) = WORKSPACE_BOX_M;
        if !request
            .position_m
            .iter()
            .all(|coordinate| (low..=high).contains(coordinate))
        {
            return Err(ServiceError::BadRequest(format!(
                "position_m: each coordinate must be within {low}..={high} m, got {:?}",
                request.position_m
            )));
        }
        if (x * x + y * y).sqrt() > WORKSPACE_RADIUS_M || !WORKSPACE_HEIGHT_M.contains(&z) {
            return Err(ServiceError::Unprocessable(format!(
                "position_m: {:?} is outside the workspace (within {WORKSPACE_RADIUS_M} m horizontally, 0..=1 m high)",
                request.position_m
            )));
        }
        let [w, i, j, k] = request
            .orientation_wxyz
            .unwrap_or(latest.snapshot.arm.commanded_orientation_wxyz);
        // Scaled by its largest component first, a quaternion of huge or tiny components
        // normalises without its norm overflowing or underflowing.
        let largest = [w, i, j, k].iter().fold(0.0_f64, |acc, c| acc.max(c.abs()));
        if !largest.is_finite() || largest == 0.0 {
            return Err(ServiceError::Unprocessable(
                "orientation_wxyz: expected a quaternion (w, x, y, z) other than zero".into(),
            ));
        }
        let quaternion = Quaternion::new(w, i, j, k) / largest;
        let rotation = UnitQuaternion::from_quaternion(quaternion);
        self.send(LoopCommand::SetWristTarget(Isometry3::from_parts(
            Translation3::new(x, y, z),
            rotation,
        )))?;
        let q = rotation.quaternion();
        Ok(ArmPoseRequest {
            position_m: [x, y, z],
            orientation_wxyz: Some([q.w, q.i, q.j, q.k]),
        })
    }

    fn sim(&self) -> ServiceResult<&SimLab> {
        self.sim
            .as_deref()
            .ok_or_else(|| ServiceError::Conflict("this lab has no simulated devices".into()))
    }

    /// Sets the simulated terrain and sheet; answers the scene now in force.
    pub fn set_scene(&self, request: SceneRequest) -> ServiceResult<SceneRequest> {
        let sim = self.sim()?;
        if let Some(terrain) = &request.terrain {
            terrain.validate().map_err(ServiceError::BadRequest)?;
        }
        if let Some(sheet) = &request.sheet {
            sheet.validate().map_err(ServiceError::BadRequest)?;
        }
        if let Some(trial) = self.trials.running() {
            return Err(ServiceError::Conflict(format!(
                "trial `{trial}` is running on this scene; wait for it or POST /api/grasp/abort"
            )));
        }
        let (terrain, sheet) = {
            let mut shared = sim.world().lock();
            let terrain = request
                .terrain
                .unwrap_or_else(|| shared.world.terrain().spec().clone());
            let sheet = request
                .sheet
                .unwrap_or_else(|| shared.world.sheet().clone());
            let mut scene = shared.world.scene();
            scene.terrain = terrain.clone();
            scene.sheet = sheet.clone();
            shared.world.set_scene(&scene);
            (terrain, sheet)
        };
        {
            let mut config = self.config.write();
            config.sim.terrain = terrain.clone();
            config.sim.sheet = sheet.clone();
        }
        self.publish(
            LabEventKind::Config,
            format!(
                "sim scene: {terrain:?} with {} x{}",
                serde_json::to_string(&sheet.material).unwrap_or_default(),
                sheet.layers
            ),
        );
        Ok(SceneRequest {
            terrain: Some(terrain),
            sheet: Some(sheet),
        })
    }

    /// Injects or clears device faults in the sim.
    pub fn set_sim_faults(&self, faults: SimFaults) -> ServiceResult<SimFaults> {
        faults.validate().map_err(ServiceError::BadRequest)?;
        self.sim()?.world().lock().faults = faults;
        Ok(faults)
    }

    /// Presses a ball or jig pins into a simulated sensor, or lifts them; answers whether
    /// something is pressed in now.
    pub fn press_indenter(&self, sensor: Finger, request: IndenterRequest) -> ServiceResult<bool> {
        let sim = self.sim()?;
        match request {
            IndenterRequest::None => sim.set_indenter(sensor, None),
            IndenterRequest::Ball {
                radius_mm,
                depth_mm,
                offset_mm,
            } => {
                if !(0.5..=20.0).contains(&radius_mm) {
                    return Err(ServiceError::BadRequest(format!(
                        "radius_mm must be within 0.5..=20 mm, got {radius_mm}"
                    )));
                }
                if !(0.0..=4.0).contains(&depth_mm) {
                    return Err(ServiceError::BadRequest(format!(
                        "depth_mm must be within 0..=4 mm, got {depth_mm}"
                    )));
                }
                if offset_mm
                    .iter()
                    .any(|offset| !offset.is_finite() || offset.abs() > 10.0)
                {
                    return Err(ServiceError::BadRequest(
                        "offset_mm must be within 10 mm of the dome axis".into(),
                    ));
                }
                sim.press_ball(sensor, radius_mm, depth_mm, offset_mm);
            }
            IndenterRequest::Pins { holes_sensor_mm } => {
                let holes = pin_positions(&holes_sensor_mm)?;
                sim.insert_pins(sensor, &holes);
            }
        }
        Ok(sim.world().lock().world.indenter(sensor).is_some())
    }
}

/// Checks jig pin positions (sensor frame, mm): 1 to [`MAX_PINS`] of them, finite, within
/// 40 mm, no two at the same place.
pub fn pin_positions(holes_sensor_mm: &[[f64; 3]]) -> ServiceResult<Vec<Point3<f64>>> {
    if holes_sensor_mm.is_empty() || holes_sensor_mm.len() > MAX_PINS {
        return Err(ServiceError::BadRequest(format!(
            "holes_sensor_mm: between 1 and {MAX_PINS} holes, got {}",
            holes_sensor_mm.len()
        )));
    }
    if holes_sensor_mm
        .iter()
        .flatten()
        .any(|c| !c.is_finite() || c.abs() > 40.0)
    {
        return Err(ServiceError::BadRequest(
            "holes_sensor_mm: coordinates must be finite and within 40 mm".into(),
        ));
    }
    for (i, hole) in holes_sensor_mm.iter().enumerate() {
        if holes_sensor_mm[..i].contains(hole) {
            return Err(ServiceError::BadRequest(format!(
                "holes_sensor_mm: hole {hole:?} is listed twice"
            )));
        }
    }
    Ok(holes_sensor_mm
        .iter()
        .map(|[x, y, z]| Point3::new(*x, *y, *z))
        .collect())
}

// Schemas the derive cannot state: bounded fixed-length arrays and the hand goal's one-of.

/// The box around the workspace's cylinder (whose round side is the service's rule: 422).
fn position_m_schema() -> utoipa::openapi::schema::ArrayBuilder {
    pptac_protocol::schema::number_array(3, WORKSPACE_BOX_M.0, WORKSPACE_BOX_M.1)
}

fn orientation_wxyz_schema() -> utoipa::openapi::schema::OneOfBuilder {
    pptac_protocol::schema::nullable(pptac_protocol::schema::number_array(4, -f64::MAX, f64::MAX))
}

fn ball_offset_mm_schema() -> utoipa::openapi::schema::ArrayBuilder {
    pptac_protocol::schema::number_array(2, -10.0, 10.0)
}

fn holes_sensor_mm_schema() -> utoipa::openapi::schema::ArrayBuilder {
    utoipa::openapi::schema::ArrayBuilder::new()
        .items(pptac_protocol::schema::number_array(3, -40.0, 40.0))
        .min_items(Some(1))
        .max_items(Some(MAX_PINS))
        .unique_items(true)
}

impl utoipa::PartialSchema for HandGoalRequest {
    fn schema() -> utoipa::openapi::RefOr<utoipa::openapi::Schema> {
        use pptac_protocol::schema::{no_other_properties, number_array};
        use utoipa::openapi::schema::{ObjectBuilder, OneOfBuilder, Type};
        let null = || ObjectBuilder::new().schema_type(Type::Null);
        let all = ObjectBuilder::new()
            .description(Some("All 16 goals in bus order, rad."))
            .property("goal_rad", number_array(JOINT_COUNT, -f64::MAX, f64::MAX))
            .required("goal_rad")
            .property("joints_rad", null())
            .additional_properties(no_other_properties());
        let by_name = JOINTS.iter().fold(
            ObjectBuilder::new()
                .schema_type(Type::Object)
                .additional_properties(no_other_properties()),
            |joints, spec| {
                joints.property(spec.name, ObjectBuilder::new().schema_type(Type::Number))
            },
        );
        let named = ObjectBuilder::new()
            .description(Some(
                "Goals of named joints, rad, e.g. `{\"index_mcp\": 0.9}`; the others keep theirs.",
            ))
            .property("joints_rad", by_name)
            .required("joints_rad")
            .property("goal_rad", null())
            .additional_properties(no_other_properties());
        OneOfBuilder::new()
            .description(Some(
                "All 16 goals, or some joints by name: exactly one of `goal_rad` and `joints_rad`.",
            ))
            .item(all)
            .item(named)
            .into()
    }
}

impl ToSchema for HandGoalRequest {}
