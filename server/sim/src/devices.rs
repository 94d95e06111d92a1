//! The simulated devices: the same traits as the real drivers, all looking at one world.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use parking_lot::{Mutex, MutexGuard};

use nalgebra::{Point3, Vector3};
use pptac_devices::{
    Arm, ArmState, DeviceError, DeviceInfo, EmergencyStop, Finger, HandBus, HandState, JOINT_COUNT,
    JointVector, LabClock, LabTime, TactileCamera, TactileFrame, WristPose,
};

use crate::material::Material;
use crate::optics::SensorOptics;
use crate::slip::{SheetSlip, SheetTexture};
use crate::world::{Indenter, SimWorld};

/// Position resolution of the XC330 encoder, rad (4096 ticks per turn).
const POSITION_RESOLUTION_RAD: f64 = std::f64::consts::TAU / 4096.0;
/// Velocity resolution of the XC330, rad/s (0.229 rpm).
const VELOCITY_RESOLUTION_RAD_S: f64 = 0.229 * std::f64::consts::TAU / 60.0;

/// Which simulated devices are made to fail (fault injection through the sim API).
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize, serde::Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields, default)]
pub struct SimFaults {
    /// The hand bus stops answering.
    pub hand_lost: bool,
    /// The arm reports a reflex and refuses commands.
    pub arm_reflex: bool,
    /// Cameras that stop delivering frames, in `Finger::ALL` order.
    #[cfg_attr(feature = "openapi", schema(min_items = 4, max_items = 4))]
    pub cameras_lost: [bool; 4],
    /// Forced slip, in `Finger::ALL` order: the sheet under a touching fingertip moves at this
    /// velocity relative to the dome (sensor x-y plane, mm/s, each within
    /// [`MAX_FORCED_SLIP_MM_S`]), whatever the grasp physics says.
    #[cfg_attr(feature = "openapi", schema(schema_with = slip_mm_s_schema))]
    pub slip_mm_s: [Option<[f64; 2]>; 4],
    /// The hand's bus hangs in its next call for this long, then answers again (a driver stuck
    /// in a read: it blocks the control loop), ms, at most [`MAX_HAND_STALL_MS`]; once.
    #[cfg_attr(feature = "openapi", schema(maximum = 10000))]
    pub hand_stall_ms: u32,
}

/// Longest injected bus stall, ms.
pub const MAX_HAND_STALL_MS: u32 = 10_000;

/// Fastest forced slip along each sensor axis, mm/s: a sheet crossing a 30 mm dome in 30 ms.
pub const MAX_FORCED_SLIP_MM_S: f64 = 1000.0;

#[cfg(feature = "openapi")]
fn slip_mm_s_schema() -> utoipa::openapi::schema::ArrayBuilder {
    use pptac_protocol::schema::{nullable, number_array};
    utoipa::openapi::schema::ArrayBuilder::new()
        .items(nullable(number_array(
            2,
            -MAX_FORCED_SLIP_MM_S,
            MAX_FORCED_SLIP_MM_S,
        )))
        .min_items(Some(4))
        .max_items(Some(4))
}

impl SimFaults {
    /// Checks the stall and the slip speeds, naming the field that is out of range.
    pub fn validate(&self) -> Result<(), String> {
        if self.hand_stall_ms > MAX_HAND_STALL_MS {
            return Err(format!(
                "hand_stall_ms must be at most {MAX_HAND_STALL_MS} ms, got {}",
                self.hand_stall_ms
            ));
        }
        let too_fast = self
            .slip_mm_s
            .iter()
            .flatten()
            .flatten()
            .any(|speed| !(-MAX_FORCED_SLIP_MM_S..=MAX_FORCED_SLIP_MM_S).contains(speed));
        if too_fast {
            return Err(format!(
                "slip_mm_s: speeds must be within {MAX_FORCED_SLIP_MM_S} mm/s, got {:?}",
                self.slip_mm_s
            ));
        }
        Ok(())
    }
}

/// Emergency stops that reached the world from another thread, applied at its next step.
#[derive(Debug, Default)]
struct EmergencyFlags {
    hand: Arc<AtomicBool>,
    arm: Arc<AtomicBool>,
}

/// The world and its fault switches, shared by every simulated device.
pub struct SharedWorld {
    /// The physical world.
    pub world: SimWorld,
    /// Injected faults.
    pub faults: SimFaults,
    /// Slip of the sheet under each fingertip, in `Finger::ALL` order. The grasp physics sets
    /// `velocity_mm_s` (0 while the sheet holds); each [`SimCamera`] integrates the offset and
    /// the wrinkles at its frame times.
    pub slip: [SheetSlip; 4],
    emergency: EmergencyFlags,
}

impl SharedWorld {
    /// A world without faults or slip.
    pub fn new(world: SimWorld) -> Self {
        Self {
            world,
            faults: SimFaults::default(),
            slip: [SheetSlip::default(); 4],
            emergency: EmergencyFlags::default(),
        }
    }

    /// [`SimWorld::restart_for_trial`] and the sheet's slip under every dome at rest: a trial
    /// that starts as if it were the world's first (a private world only).
    pub fn restart_for_trial(&mut self, seed: u64) {
        self.world.restart_for_trial(seed);
        self.slip = [SheetSlip::default(); 4];
    }

    /// Steps the world to `now`, first applying the emergency stops raised since the last
    /// step: in the sim nothing moves between steps, so a stop takes effect from the moment it
    /// was raised.
    pub fn advance_to(&mut self, now: LabTime) {
        if self.emergency.hand.swap(false, Ordering::AcqRel) {
            self.world.hand.torque_enabled = false;
            self.world.hand.velocity_rad_s = [0.0; JOINT_COUNT];
        }
        if self.emergency.arm.swap(false, Ordering::AcqRel) {
            let arm = &mut self.world.arm;
            arm.stopped = true;
            arm.commanded_world_from_wrist = arm.world_from_wrist;
        }
        self.world.advance_to(now);
    }

    /// The sheet's velocity relative to `sensor`'s dome now, mm/s: the injected slip if any,
    /// else what the physics set.
    pub fn slip_velocity_mm_s(&self, sensor: Finger) -> [f64; 2] {
        self.faults.slip_mm_s[sensor.index()]
            .unwrap_or_else(|| self.world.sheet_slip_velocity_sensor_mm_s(sensor))
    }

    /// Whether the sheet slips under `sensor`'s dome now (touching and moving): the ground
    /// truth of slip detection.
    pub fn is_slipping(&self, sensor: Finger) -> bool {
        let [x, y] = self.slip_velocity_mm_s(sensor);
        self.world.contacts()[sensor.index()].max_indentation_mm > 0.0
            && x.hypot(y) > crate::slip::SLIP_SPEED_THRESHOLD_MM_S
    }

    /// Advances `sensor`'s slip state by `dt_s` seconds: integrates the offset while the dome
    /// touches, relaxes everything when it does not.
    fn advance_slip(&mut self, sensor: Finger, dt_s: f64) {
        let velocity_mm_s = self.slip_velocity_mm_s(sensor);
        let touching = self.world.contacts()[sensor.index()].max_indentation_mm > 0.0;
        let material = self.world.sheet().material;
        let slip = &mut self.slip[sensor.index()];
        if !touching {
            slip.release();
            return;
        }
        // The fault's velocity drives this step only; the physics' value stays as it set it.
        let physics_velocity = slip.velocity_mm_s;
        slip.velocity_mm_s = velocity_mm_s;
        slip.advance(dt_s, material);
        slip.velocity_mm_s = physics_velocity;
    }
}

/// Handle on the shared world.
pub type WorldHandle = Arc<Mutex<SharedWorld>>;

/// The sheet reliefs built so far, by material and camera (a relief is a 256 x 256 tile of
/// a few dozen gratings: milliseconds to build, too long for a control tick when a trial
/// changes the material), shared by every camera of the process.
static RELIEFS: Mutex<Vec<(Material, u64, Arc<SheetTexture>)>> = Mutex::new(Vec::new());

/// The relief of `material` seen by the camera with `seed`, built on first use.
fn relief(material: Material, seed: u64) -> Arc<SheetTexture> {
    if let Some((_, _, texture)) = RELIEFS
        .lock()
        .iter()
        .find(|(m, s, _)| *m == material && *s == seed)
    {
        return texture.clone();
    }
    let texture = Arc::new(SheetTexture::new(material, seed));
    RELIEFS.lock().push((material, seed, texture.clone()));
    texture
}

/// Builds every material's relief for the camera with `seed` on a background thread, so that
/// a trial's first contact finds them ready (a camera that needs one earlier builds it itself).
fn prepare_reliefs(seed: u64) {
    // Without a thread (none could start) the cameras build them on first use.
    let _ = std::thread::Builder::new()
        .name("pptac-sim-relief".to_owned())
        .spawn(move || {
            for material in Material::ALL {
                relief(material, seed);
            }
        });
}

fn lock(world: &WorldHandle) -> MutexGuard<'_, SharedWorld> {
    // parking_lot's lock does not poison: a panic while holding it leaves plain numbers
    // behind, still usable.
    world.lock()
}

fn sim_info() -> DeviceInfo {
    DeviceInfo {
        backend: "sim".to_owned(),
        address: "simulated".to_owned(),
    }
}

/// Raises a flag the world applies at its next step (never waits for the world's lock, which
/// a stuck owner may hold).
struct FlagStop(Arc<AtomicBool>);

impl EmergencyStop for FlagStop {
    fn engage(&self) -> Result<(), DeviceError> {
        self.0.store(true, Ordering::Release);
        Ok(())
    }
}

/// The simulated hand bus.
pub struct SimHand {
    world: WorldHandle,
    clock: Arc<LabClock>,
    emergency: Arc<dyn EmergencyStop>,
}

impl SimHand {
    /// A hand on the shared world.
    pub fn new(world: WorldHandle, clock: Arc<LabClock>) -> Self {
        let emergency = Arc::new(FlagStop(lock(&world).emergency.hand.clone()));
        Self {
            world,
            clock,
            emergency,
        }
    }

    fn advanced(&self) -> Result<MutexGuard<'_, SharedWorld>, DeviceError> {
        let mut shared = lock(&self.world);
        let stall_ms = std::mem::take(&mut shared.faults.hand_stall_ms).min(MAX_HAND_STALL_MS);
        if stall_ms > 0 {
            // A driver stuck in a read: it holds its caller, not the world.
            drop(shared);
            std::thread::sleep(Duration::from_millis(u64::from(stall_ms)));
            shared = lock(&self.world);
        }
        shared.advance_to(self.clock.now());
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

    fn emergency_stop(&self) -> Arc<dyn EmergencyStop> {
        self.emergency.clone()
    }
}

/// The simulated arm.
pub struct SimArm {
    world: WorldHandle,
    clock: Arc<LabClock>,
    emergency: Arc<dyn EmergencyStop>,
}

impl SimArm {
    /// An arm on the shared world.
    pub fn new(world: WorldHandle, clock: Arc<LabClock>) -> Self {
        let emergency = Arc::new(FlagStop(lock(&world).emergency.arm.clone()));
        Self {
            world,
            clock,
            emergency,
        }
    }

    fn advanced(&self) -> MutexGuard<'_, SharedWorld> {
        let mut shared = lock(&self.world);
        shared.advance_to(self.clock.now());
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

    fn emergency_stop(&self) -> Arc<dyn EmergencyStop> {
        self.emergency.clone()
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
    /// The relief of the sheet under this fingertip (looked up when the material changes).
    texture: Option<Arc<SheetTexture>>,
    /// Capture time of the last frame whose slip was integrated.
    slip_time: Option<LabTime>,
    /// The image of an untouched dome, rendered once: while nothing presses, every frame
    /// hands out this buffer again (its noise frozen), so that an idle camera costs nothing
    /// here nor downstream (the tactile pipeline and the slip worker skip a repeated image).
    idle_pixels: Option<Arc<[u8]>>,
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
        prepare_reliefs(sensor.index() as u64);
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
            texture: None,
            slip_time: None,
            idle_pixels: None,
        }
    }

    /// Integrates this fingertip's slip up to `captured_at` and returns the state to render.
    fn update_slip(&mut self, shared: &mut SharedWorld, captured_at: LabTime) -> SheetSlip {
        let dt_s = self.slip_time.map_or(0.0, |last| {
            // A long gap (camera paused) is not replayed as one huge slip.
            (captured_at.0.saturating_sub(last.0) as f64 * 1e-9).min(0.1)
        });
        self.slip_time = Some(captured_at);
        shared.advance_slip(self.sensor, dt_s);
        let mut seen = shared.slip[self.sensor.index()];
        seen.velocity_mm_s = shared.slip_velocity_mm_s(self.sensor);
        let material = shared.world.sheet().material;
        if self.texture.as_ref().map(|texture| texture.material()) != Some(material) {
            self.texture = Some(relief(material, self.sensor.index() as u64));
        }
        seen
    }

    /// The contact field of this frame (terrain and sheet relief merged with the indenter's),
    /// in `merged_field`; empty when nothing touches the dome.
    fn update_field(&mut self, world: &SimWorld, slip: &SheetSlip) {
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
        let relief = self.texture.as_deref().map(|texture| (texture, slip));
        terrain_field(
            world,
            self.sensor,
            &self.optics,
            relief,
            &mut self.terrain_field,
        );
        let indenter_field = self
            .indenter_field
            .as_ref()
            .map_or(&[][..], |(_, field)| field.as_slice());
        merge_max(&self.terrain_field, indenter_field, &mut self.merged_field);
    }

    /// Renders `merged_field` (outside the world's lock: it needs only the optics).
    fn render(&mut self, noise_seed: u64) -> Arc<[u8]> {
        if self.merged_field.is_empty()
            && let Some(idle) = &self.idle_pixels
        {
            return idle.clone();
        }
        let mut pixels = vec![0u8; self.optics.intrinsics().pixel_count()];
        self.optics.render_field(
            &self.merged_field,
            noise_seed ^ ((self.sensor.index() as u64) << 40),
            &mut pixels,
        );
        let pixels: Arc<[u8]> = pixels.into();
        if self.merged_field.is_empty() {
            self.idle_pixels = Some(pixels.clone());
        }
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
        Ok(self.expose()?.map(|exposure| self.develop(exposure)))
    }
}

/// What a simulated camera took for one frame while holding the world's lock; the rest of
/// the frame is made without it ([`SimCamera::develop`]).
pub struct Exposure {
    frame_index: u64,
    captured_at: LabTime,
    slip: SheetSlip,
    /// A copy of the world when the dome touches (its field takes milliseconds to compute);
    /// `None` when it does not, and the (empty or indenter-only) field was made under the lock.
    touching_world: Option<SimWorld>,
}

impl SimCamera {
    /// The part of a frame that needs the world's lock, which the hand and the arm wait on:
    /// steps the world to now, integrates this fingertip's slip and, when its dome touches,
    /// copies the world. `Ok(None)` when no new frame is due. [`TactileCamera::latest_frame`]
    /// is this and [`SimCamera::develop`]; a capture thread calls them apart, to hold the
    /// lock at a priority no worker preempts (pptac-lab's `capture`).
    pub fn expose(&mut self) -> Result<Option<Exposure>, DeviceError> {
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
        shared.advance_to(now);
        let captured_at = LabTime::from_secs_f64(frame_index as f64 / self.rate_hz);
        let slip = self.update_slip(&mut shared, captured_at);
        let touching_world =
            if shared.world.contacts()[self.sensor.index()].max_indentation_mm > 0.0 {
                Some(shared.world.clone())
            } else {
                self.update_field(&shared.world, &slip);
                None
            };
        self.last_frame_index = Some(frame_index);
        Ok(Some(Exposure {
            frame_index,
            captured_at,
            slip,
            touching_world,
        }))
    }

    /// The rest of `exposure`'s frame, without the world's lock: a touching dome's contact
    /// field, then the image.
    pub fn develop(&mut self, exposure: Exposure) -> TactileFrame {
        if let Some(world) = &exposure.touching_world {
            self.update_field(world, &exposure.slip);
        }
        let pixels = self.render(exposure.frame_index);
        self.sequence += 1;
        TactileFrame {
            sensor: self.sensor,
            sequence: self.sequence,
            captured_at: exposure.captured_at,
            width: self.optics.intrinsics().width,
            height: self.optics.intrinsics().height,
            pixels,
        }
    }
}

/// Indentation of a sensor's dome by the sheet/terrain, over its pixels, with the sheet's
/// relief under its slip state where given. Most dome pixels of a touching fingertip are well
/// above the surface: a cheap height check skips them.
fn terrain_field(
    world: &SimWorld,
    sensor: Finger,
    optics: &SensorOptics,
    relief: Option<(&SheetTexture, &SheetSlip)>,
    out: &mut Vec<(u32, f32)>,
) {
    let contact = world.contacts()[sensor.index()];
    if contact.max_indentation_mm <= 0.0 {
        return;
    }
    let world_from_sensor = contact.world_from_sensor;
    let centre = world_from_sensor.translation.vector;
    let reach_m = world.dome().bounding_radius_mm * 1e-3;
    let highest_m = world
        .terrain()
        .max_height_near_m(centre.x, centre.y, reach_m)
        + world.sheet().thickness_m();
    // A dome holding the fold is also pressed across the fold's plane: only the points on
    // its far side can be.
    let fold = world.fold_half_space_sensor_mm(sensor, &world_from_sensor);
    let rotation = world_from_sensor.rotation.to_rotation_matrix();
    let row = |axis: usize| rotation.matrix().row(axis).transpose() * 1e-3;
    let (x_row, y_row, z_row) = (row(0), row(1), row(2));
    let sheet_m = world.sheet().thickness_m();
    let contact_frame = world.contact_frame();
    // Whether any point within `radius_mm` of `point` may touch: below the highest surface
    // near the dome and below the highest surface near the point itself, or across the
    // fold's plane (a single point: radius 0).
    let may_press = |point: &Point3<f64>, radius_mm: f64| {
        let radius_m = radius_mm * 1e-3;
        let lowest_m = z_row.dot(&point.coords) + centre.z - radius_m;
        let above_surface = lowest_m > highest_m
            || lowest_m
                > world.terrain().max_height_near_m(
                    x_row.dot(&point.coords) + centre.x,
                    y_row.dot(&point.coords) + centre.y,
                    radius_m,
                ) + sheet_m;
        let clear_of_fold = fold.as_ref().is_none_or(|(row, offset_mm)| {
            row.dot(&point.coords) + offset_mm + radius_mm * row.norm() <= 0.0
        });
        !(above_surface && clear_of_fold)
    };
    let field = |point: &Point3<f64>, _normal: &Vector3<f64>| {
        if !may_press(point, 0.0) {
            return 0.0;
        }
        let world_point = world_from_sensor * Point3::from(point.coords * 1e-3);
        let contact = world.contact_at(&contact_frame, sensor, &world_point);
        let depth_mm = contact.indentation_mm;
        match relief {
            Some((texture, slip)) if depth_mm > 0.0 && contact.on_sheet => {
                texture.textured_indentation_mm(depth_mm, point, slip)
            }
            _ => depth_mm,
        }
    };
    optics.indentation_field_where(may_press, field, out);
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
/// indenter pressed into it, as pure geometry (without the sheet's relief and slip, which only
/// [`SimCamera`] renders). `noise_seed` picks the frame's noise.
pub fn render_sensor(
    world: &SimWorld,
    sensor: Finger,
    optics: &SensorOptics,
    noise_seed: u64,
) -> Vec<u8> {
    let mut terrain = Vec::new();
    terrain_field(world, sensor, optics, None, &mut terrain);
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
