//! The simulated devices: the same traits as the real drivers, all looking at one world.

use std::sync::{Arc, Mutex, MutexGuard};

use nalgebra::{Point3, Vector3};
use pptac_devices::{
    Arm, ArmState, DeviceError, DeviceInfo, Finger, HandBus, HandState, JOINT_COUNT, JointVector,
    LabClock, TactileCamera, TactileFrame, WristPose,
};

use crate::optics::SensorOptics;
use crate::world::{Indenter, SimWorld};

/// Position resolution of the XC330 encoder, rad (4096 ticks per turn).
const POSITION_RESOLUTION_RAD: f64 = std::f64::consts::TAU / 4096.0;
/// Velocity resolution of the XC330, rad/s (0.229 rpm).
const VELOCITY_RESOLUTION_RAD_S: f64 = 0.229 * std::f64::consts::TAU / 60.0;

/// Which simulated devices are made to fail (fault injection through the sim API).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SimFaults {
    /// The hand bus stops answering.
    pub hand_lost: bool,
    /// The arm reports a reflex and refuses commands.
    pub arm_reflex: bool,
    /// Cameras that stop delivering frames, in `Finger::ALL` order.
    pub cameras_lost: [bool; 4],
}

/// The world and its fault switches, shared by every simulated device.
pub struct SharedWorld {
    /// The physical world.
    pub world: SimWorld,
    /// Injected faults.
    pub faults: SimFaults,
}

/// Handle on the shared world.
pub type WorldHandle = Arc<Mutex<SharedWorld>>;

fn lock(world: &WorldHandle) -> MutexGuard<'_, SharedWorld> {
    // A panic while holding the lock leaves plain numbers behind, still usable.
    world
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner)
}

fn sim_info() -> DeviceInfo {
    DeviceInfo {
        backend: "sim".to_owned(),
        address: "simulated".to_owned(),
    }
}

/// The simulated hand bus.
pub struct SimHand {
    world: WorldHandle,
    clock: Arc<LabClock>,
}

impl SimHand {
    /// A hand on the shared world.
    pub fn new(world: WorldHandle, clock: Arc<LabClock>) -> Self {
        Self { world, clock }
    }

    fn advanced(&self) -> Result<MutexGuard<'_, SharedWorld>, DeviceError> {
        let mut shared = lock(&self.world);
        shared.world.advance_to(self.clock.now());
        if shared.faults.hand_lost {
            return Err(DeviceError::Timeout {
                device: "hand (sim)".to_owned(),
                timeout_ms: 10,
            });
        }
        Ok(shared)
    }
}

fn quantise(value: f64, step: f64) -> f64 {
    (value / step).round() * step
}

impl HandBus for SimHand {
    fn info(&self) -> DeviceInfo {
        sim_info()
    }

    fn read_state(&mut self) -> Result<HandState, DeviceError> {
        let shared = self.advanced()?;
        let hand = &shared.world.hand;
        Ok(HandState {
            position_rad: hand
                .position_rad
                .map(|q| quantise(q, POSITION_RESOLUTION_RAD)),
            velocity_rad_s: hand
                .velocity_rad_s
                .map(|v| quantise(v, VELOCITY_RESOLUTION_RAD_S)),
            current_ma: hand.current_ma.map(f64::round),
            hardware_error: hand.hardware_error,
            torque_enabled: hand.torque_enabled,
        })
    }

    fn write_goal_positions(&mut self, goal_rad: &JointVector) -> Result<(), DeviceError> {
        let mut shared = self.advanced()?;
        shared.world.set_goal_rad(goal_rad);
        Ok(())
    }

    fn set_torque_enabled(&mut self, enabled: bool) -> Result<(), DeviceError> {
        let mut shared = self.advanced()?;
        shared.world.hand.torque_enabled = enabled;
        if !enabled {
            shared.world.hand.velocity_rad_s = [0.0; JOINT_COUNT];
        }
        Ok(())
    }
}

/// The simulated arm.
pub struct SimArm {
    world: WorldHandle,
    clock: Arc<LabClock>,
}

impl SimArm {
    /// An arm on the shared world.
    pub fn new(world: WorldHandle, clock: Arc<LabClock>) -> Self {
        Self { world, clock }
    }

    fn advanced(&self) -> MutexGuard<'_, SharedWorld> {
        let mut shared = lock(&self.world);
        shared.world.advance_to(self.clock.now());
        shared
    }
}

impl Arm for SimArm {
    fn info(&self) -> DeviceInfo {
        sim_info()
    }

    fn read_state(&mut self) -> Result<ArmState, DeviceError> {
        let shared = self.advanced();
        let arm = &shared.world.arm;
        let mut faults = arm.faults.clone();
        if shared.faults.arm_reflex {
            faults.push(pptac_devices::ArmFault {
                kind: "cartesian_reflex".to_owned(),
                detail: "injected by the sim".to_owned(),
            });
        }
        Ok(ArmState {
            wrist: WristPose {
                world_from_wrist: arm.world_from_wrist,
            },
            commanded: WristPose {
                world_from_wrist: arm.commanded_world_from_wrist,
            },
            stopped: arm.stopped || shared.faults.arm_reflex,
            faults,
        })
    }

    fn command_wrist_pose(&mut self, target: &WristPose) -> Result<(), DeviceError> {
        let mut shared = self.advanced();
        if shared.world.arm.stopped || shared.faults.arm_reflex {
            return Err(DeviceError::Refused {
                device: "arm (sim)".to_owned(),
                reason: "arm is stopped".to_owned(),
            });
        }
        shared.world.arm.commanded_world_from_wrist = target.world_from_wrist;
        Ok(())
    }

    fn stop(&mut self) -> Result<(), DeviceError> {
        let mut shared = self.advanced();
        let arm = &mut shared.world.arm;
        arm.stopped = true;
        arm.commanded_world_from_wrist = arm.world_from_wrist;
        Ok(())
    }

    fn resume(&mut self) -> Result<(), DeviceError> {
        let mut shared = self.advanced();
        shared.world.arm.stopped = false;
        Ok(())
    }
}

/// A simulated R-Tac camera rendering the dome's indentation at its frame rate.
pub struct SimCamera {
    sensor: Finger,
    world: WorldHandle,
    clock: Arc<LabClock>,
    optics: Arc<SensorOptics>,
    rate_hz: f64,
    last_frame_index: Option<u64>,
    sequence: u64,
    /// The indenter last rendered and its field: an indenter stays put between frames, so its
    /// per-pixel field is evaluated once, not at 120 Hz.
    indenter_field: Option<(Indenter, Vec<(u32, f32)>)>,
    terrain_field: Vec<(u32, f32)>,
    merged_field: Vec<(u32, f32)>,
}

impl SimCamera {
    /// A camera of `sensor` at `rate_hz` frames per second.
    pub fn new(
        sensor: Finger,
        world: WorldHandle,
        clock: Arc<LabClock>,
        optics: Arc<SensorOptics>,
        rate_hz: f64,
    ) -> Self {
        Self {
            sensor,
            world,
            clock,
            optics,
            rate_hz,
            last_frame_index: None,
            sequence: 0,
            indenter_field: None,
            terrain_field: Vec::new(),
            merged_field: Vec::new(),
        }
    }

    fn render(&mut self, world: &SimWorld, noise_seed: u64) -> Vec<u8> {
        let indenter = world.indenter(self.sensor);
        let cached =
            matches!((&self.indenter_field, indenter), (Some((old, _)), Some(new)) if old == new);
        if !cached {
            self.indenter_field = indenter.map(|indenter| {
                let mut field = Vec::new();
                self.optics
                    .indentation_field(&|p, n| indenter.indentation_mm(p, n), &mut field);
                (indenter.clone(), field)
            });
        }
        self.terrain_field.clear();
        terrain_field(world, self.sensor, &self.optics, &mut self.terrain_field);
        let indenter_field = self
            .indenter_field
            .as_ref()
            .map_or(&[][..], |(_, field)| field.as_slice());
        merge_max(&self.terrain_field, indenter_field, &mut self.merged_field);
        let mut pixels = vec![0u8; self.optics.intrinsics().pixel_count()];
        self.optics.render_field(
            &self.merged_field,
            noise_seed ^ ((self.sensor.index() as u64) << 40),
            &mut pixels,
        );
        pixels
    }
}

impl TactileCamera for SimCamera {
    fn sensor(&self) -> Finger {
        self.sensor
    }

    fn info(&self) -> DeviceInfo {
        sim_info()
    }

    fn latest_frame(&mut self) -> Result<Option<TactileFrame>, DeviceError> {
        let now = self.clock.now();
        let frame_index = (now.as_secs_f64() * self.rate_hz).floor() as u64;
        if self.last_frame_index == Some(frame_index) {
            return Ok(None);
        }
        let world = self.world.clone();
        let mut shared = lock(&world);
        if shared.faults.cameras_lost[self.sensor.index()] {
            return Err(DeviceError::Disconnected {
                device: format!("camera:{} (sim)", self.sensor),
                reason: "no frames (injected by the sim)".to_owned(),
            });
        }
        shared.world.advance_to(now);
        let captured_at = pptac_devices::LabTime::from_secs_f64(frame_index as f64 / self.rate_hz);
        let pixels = self.render(&shared.world, frame_index);
        drop(shared);
        self.last_frame_index = Some(frame_index);
        self.sequence += 1;
        Ok(Some(TactileFrame {
            sensor: self.sensor,
            sequence: self.sequence,
            captured_at,
            width: self.optics.intrinsics().width,
            height: self.optics.intrinsics().height,
            pixels: pixels.into(),
        }))
    }
}

/// Indentation of a sensor's dome by the sheet/terrain, over its pixels. Most dome pixels of a
/// touching fingertip are well above the surface: a cheap height check skips them.
fn terrain_field(
    world: &SimWorld,
    sensor: Finger,
    optics: &SensorOptics,
    out: &mut Vec<(u32, f32)>,
) {
    let contact = world.contacts()[sensor.index()];
    if contact.max_indentation_mm <= 0.0 {
        return;
    }
    let world_from_sensor = contact.world_from_sensor;
    let centre = world_from_sensor.translation.vector;
    let reach_m = world.dome().bounding_radius_mm * 1e-3;
    let highest_m =
        world.terrain().max_height_near_m(centre.x, reach_m) + world.sheet().thickness_m();
    let rotation = world_from_sensor.rotation.to_rotation_matrix();
    let z_row = rotation.matrix().row(2).transpose() * 1e-3;
    let field = |point: &Point3<f64>, _normal: &Vector3<f64>| {
        if z_row.dot(&point.coords) + centre.z > highest_m {
            return 0.0;
        }
        world.terrain_indentation_mm(&world_from_sensor, point)
    };
    optics.indentation_field(&field, out);
}

/// Merges two fields sorted by pixel, keeping the deeper indentation where both press.
fn merge_max(a: &[(u32, f32)], b: &[(u32, f32)], out: &mut Vec<(u32, f32)>) {
    out.clear();
    let (mut i, mut j) = (0, 0);
    while i < a.len() && j < b.len() {
        match a[i].0.cmp(&b[j].0) {
            std::cmp::Ordering::Less => {
                out.push(a[i]);
                i += 1;
            }
            std::cmp::Ordering::Greater => {
                out.push(b[j]);
                j += 1;
            }
            std::cmp::Ordering::Equal => {
                out.push((a[i].0, a[i].1.max(b[j].1)));
                i += 1;
                j += 1;
            }
        }
    }
    out.extend_from_slice(&a[i..]);
    out.extend_from_slice(&b[j..]);
}

/// Renders what `sensor` sees in `world` now: contact with the sheet/terrain plus any
/// indenter pressed into it. `noise_seed` picks the frame's noise.
pub fn render_sensor(
    world: &SimWorld,
    sensor: Finger,
    optics: &SensorOptics,
    noise_seed: u64,
) -> Vec<u8> {
    let mut terrain = Vec::new();
    terrain_field(world, sensor, optics, &mut terrain);
    let mut pressed = Vec::new();
    if let Some(indenter) = world.indenter(sensor) {
        optics.indentation_field(&|p, n| indenter.indentation_mm(p, n), &mut pressed);
    }
    let mut field = Vec::new();
    merge_max(&terrain, &pressed, &mut field);
    let mut pixels = vec![0u8; optics.intrinsics().pixel_count()];
    optics.render_field(
        &field,
        noise_seed ^ ((sensor.index() as u64) << 40),
        &mut pixels,
    );
    pixels
}
