//! The simulated lab's physical state and how it advances in time.

use std::sync::Arc;

use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector2, Vector3};
use pptac_devices::{ArmFault, Finger, JOINT_COUNT, JOINTS, JointVector, LabTime, clamp_to_limits};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::hand_model::{CollisionSphere, FingertipKinematics};
use crate::material::{SheetFootprint, SheetSpec};
use crate::scene::{HandStart, Scene, uniform_within};
use crate::sheet::{DOME_STIFFNESS_N_PER_MM, SheetBridge, SheetState, SheetStep, rise_between_m};
use crate::terrain::{BOOK_HEIGHT_M, Terrain, TerrainSpec};

/// Physics step of the sim, nanoseconds (2 ms: well above the motors' and arm's bandwidth).
pub const PHYSICS_STEP_NS: u64 = 2_000_000;
/// Deepest indentation the elastomer takes before the fingertip is blocked, millimetres.
pub const MAX_INDENTATION_MM: f64 = 4.0;
/// Thickness of the R-Tac elastomer's perception layer, millimetres: the deepest indentation
/// the sensor can read (the PP-Tac paper's sensor); deeper contact reads as this.
pub const PERCEPTION_LAYER_MM: f64 = 2.0;
/// Longest stretch of time one call integrates; a longer gap is skipped, not replayed.
const MAX_CATCH_UP_NS: u64 = 500_000_000;

/// Motor model of the simulated XC330-M288-T in current-based position mode.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MotorModel {
    /// Time constant of the position loop, seconds.
    pub time_constant_s: f64,
    /// Joint speed limit, rad/s.
    pub max_speed_rad_s: f64,
    /// Current limit, mA (address 38 on the real motor).
    pub current_limit_ma: f64,
    /// Current per radian of tracking error, mA/rad.
    pub current_per_error_ma_rad: f64,
    /// Standard deviation of the present-current reading, mA.
    pub current_noise_ma: f64,
    /// Output torque per ampere, N m/A (the XC330-M288-T's stall figures at 5 V: 0.93 N m at
    /// 1.80 A).
    #[serde(default = "default_torque_per_current")]
    pub torque_per_current_nm_a: f64,
}

fn default_torque_per_current() -> f64 {
    0.93 / 1.80
}

impl Default for MotorModel {
    fn default() -> Self {
        Self {
            time_constant_s: 0.05,
            max_speed_rad_s: 6.0,
            current_limit_ma: 800.0,
            current_per_error_ma_rad: 1500.0,
            current_noise_ma: 3.0,
            torque_per_current_nm_a: default_torque_per_current(),
        }
    }
}

/// Where the hand's links are against what its encoders read: the errors a real hand has
/// and its controllers, which use the nominal URDF on the encoder readings, do not know.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct ActuationErrors {
    /// Each joint's true angle minus what its encoder reads (assembly and zeroing), rad.
    pub joint_offset_rad: JointVector,
    /// Play between each motor's horn and its link, rad: the link sits anywhere within
    /// +-half of it about the horn.
    pub backlash_rad: f64,
}

/// How large the drawn actuation errors are (docs/simulation.md, "Motors", for why).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ActuationSpread {
    /// Each joint's offset, uniform within +-this, rad.
    pub joint_offset_rad: f64,
    /// The play of every joint, rad.
    pub backlash_rad: f64,
}

impl Default for ActuationSpread {
    fn default() -> Self {
        Self {
            joint_offset_rad: 0.03,
            backlash_rad: 0.01,
        }
    }
}

impl ActuationSpread {
    /// One hand's errors, drawn from `rng`.
    pub fn draw(&self, rng: &mut impl Rng) -> ActuationErrors {
        ActuationErrors {
            joint_offset_rad: std::array::from_fn(|_| uniform_within(rng, self.joint_offset_rad)),
            backlash_rad: self.backlash_rad,
        }
    }
}

/// Which of a real lab's errors the sim models (all, by default): switching one off measures
/// what it costs a controller.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct SimErrors {
    /// Encoder offsets and horn play ([`ActuationSpread`]).
    #[serde(default = "yes")]
    pub actuation: bool,
    /// Joints give way under the contacts' torque and stall at the current limit.
    #[serde(default = "yes")]
    pub compliance: bool,
    /// The sensor reads no deeper than its perception layer ([`PERCEPTION_LAYER_MM`]).
    #[serde(default = "yes")]
    pub perception_limit: bool,
}

fn yes() -> bool {
    true
}

impl Default for SimErrors {
    fn default() -> Self {
        Self {
            actuation: true,
            compliance: true,
            perception_limit: true,
        }
    }
}

/// Load torque below which a joint's link is not held against one side of its play, N m.
const PLAY_LOAD_NM: f64 = 1e-3;

/// A dome's motion in one physics step below which its friction keeps the direction it had
/// (it sticks rather than turns), m (0.5 mm/s at 2 ms steps).
const FRICTION_MOTION_M: f64 = 1e-6;

/// Arm model: how fast the simulated FR3 follows wrist-pose commands.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ArmModel {
    /// Wrist translation speed limit, m/s.
    pub max_speed_m_s: f64,
    /// Wrist rotation speed limit, rad/s.
    pub max_rotation_rad_s: f64,
}

impl Default for ArmModel {
    fn default() -> Self {
        Self {
            max_speed_m_s: 0.2,
            max_rotation_rad_s: 1.0,
        }
    }
}

/// An indenter pressed straight into one sensor, in its own frame: the calibration jig's
/// pins, the calibration ball, or a shaped stamp. Used by the calibration wizard on the sim.
#[derive(Debug, Clone, PartialEq)]
pub enum Indenter {
    /// Pins of the jig, each a cylinder of `radius_mm` pushing the dome in by `depth_mm`
    /// at the given sensor-frame surface points (mm).
    Pins {
        /// Pin tips, sensor frame, mm.
        tips_sensor_mm: Vec<Point3<f64>>,
        /// Pin radius, mm.
        radius_mm: f64,
        /// Indentation at each pin, mm.
        depth_mm: f64,
    },
    /// A rigid ball of `radius_mm` with its centre at `centre_sensor_mm`.
    Ball {
        /// Ball centre, sensor frame, mm.
        centre_sensor_mm: Point3<f64>,
        /// Ball radius, mm.
        radius_mm: f64,
    },
    /// A rigid stamp with a relief (text, a star, a sheet's edge), see [`crate::Stamp`].
    Stamp(Box<crate::stamps::Stamp>),
}

impl Indenter {
    /// Indentation (mm) this indenter causes at a dome surface point with outward normal `normal`.
    pub fn indentation_mm(&self, surface_sensor_mm: &Point3<f64>, normal: &Vector3<f64>) -> f64 {
        match self {
            Indenter::Pins {
                tips_sensor_mm,
                radius_mm,
                depth_mm,
            } => tips_sensor_mm
                .iter()
                .map(|tip| {
                    let offset = surface_sensor_mm - tip;
                    let lateral = (offset - normal * offset.dot(normal)).norm();
                    // A rounded pin tip: full depth inside, smooth fall-off over 0.3 mm.
                    let edge = ((lateral - radius_mm) / 0.3).clamp(0.0, 1.0);
                    depth_mm * (1.0 - edge * edge * (3.0 - 2.0 * edge))
                })
                .fold(0.0, f64::max),
            Indenter::Ball {
                centre_sensor_mm,
                radius_mm,
            } => {
                // Depth along the surface normal from the surface point to the ball's far side.
                let to_centre = centre_sensor_mm - surface_sensor_mm;
                let along = to_centre.dot(normal);
                let lateral_sq = to_centre.norm_squared() - along * along;
                let radius_sq = radius_mm * radius_mm;
                if lateral_sq >= radius_sq {
                    return 0.0;
                }
                // The ball surface nearest the dome, measured inward from the surface point.
                (-(along - (radius_sq - lateral_sq).sqrt())).max(0.0)
            }
            Indenter::Stamp(stamp) => stamp.indentation_mm(surface_sensor_mm, normal),
        }
    }
}

/// The dome's undeformed outer surface, sampled, for contact against the terrain.
#[derive(Debug, Clone)]
pub struct DomeSamples {
    /// Surface points, sensor frame, mm.
    pub points_sensor_mm: Vec<Point3<f64>>,
    /// Outward unit normals at those points, sensor frame.
    pub normals_sensor: Vec<Vector3<f64>>,
    /// Radius of a sphere about the sensor origin containing every point, mm.
    pub bounding_radius_mm: f64,
    /// Centre of the sphere the dome surface lies on, sensor frame, mm.
    pub centre_sensor_mm: Point3<f64>,
    /// Radius of that sphere, mm.
    pub radius_mm: f64,
}

/// The world's contact geometry at one instant, shared by the per-point queries of one dome.
#[derive(Debug, Clone, Copy)]
pub struct ContactFrame {
    centres_m: [Point3<f64>; 4],
}

/// What presses one dome point.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PointContact {
    /// Indentation by the sheet/terrain or the held fold, mm.
    pub indentation_mm: f64,
    /// Whether the sheet lies under the point.
    pub on_sheet: bool,
}

/// The state of the simulated hand's motors.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SimHandState {
    /// Joint positions as the encoders read them (the motors' output shafts), rad.
    pub position_rad: JointVector,
    /// Joint velocities, rad/s.
    pub velocity_rad_s: JointVector,
    /// Goal positions, rad.
    pub goal_rad: JointVector,
    /// Motor currents, mA.
    pub current_ma: JointVector,
    /// Hardware error byte per motor (the sim sets it only through fault injection).
    pub hardware_error: [u8; JOINT_COUNT],
    /// Torque enabled.
    pub torque_enabled: bool,
}

/// The state of the simulated arm.
#[derive(Debug, Clone, PartialEq)]
pub struct SimArmState {
    /// Measured wrist pose, world, metres.
    pub world_from_wrist: Isometry3<f64>,
    /// Commanded wrist pose.
    pub commanded_world_from_wrist: Isometry3<f64>,
    /// Stopped (e-stop or user stop): ignores commands.
    pub stopped: bool,
    /// Injected faults.
    pub faults: Vec<ArmFault>,
}

/// Contact of one fingertip dome with the sheet/terrain, as last computed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DomeContact {
    /// World-from-sensor transform, metres.
    pub world_from_sensor: Isometry3<f64>,
    /// Deepest indentation of the dome surface, mm (0 without contact).
    pub max_indentation_mm: f64,
    /// Direction of the contact's push on the dome, world, unit: up from the terrain, or away
    /// from the opposite dome where the pinched fold presses deepest.
    pub force_direction_world: Vector3<f64>,
}

/// Everything the sim knows, advanced in fixed physics steps. A clone is cheap (the terrain's
/// tables and the dome's samples are shared): a camera renders from one, outside the lock
/// its world is held under.
#[derive(Clone)]
pub struct SimWorld {
    time: LabTime,
    terrain: Terrain,
    sheet: SheetSpec,
    /// `sheet`'s rectangle, kept beside it for the per-point coverage queries.
    sheet_footprint: SheetFootprint,
    hand_start: HandStart,
    motor: MotorModel,
    arm_model: ArmModel,
    kinematics: Arc<dyn FingertipKinematics>,
    dome: Arc<DomeSamples>,
    errors: SimErrors,
    actuation: ActuationErrors,
    /// Where each link sits within its play about the horn, rad.
    play_rad: JointVector,
    /// Torque on each joint from the contacts at the last step (normal and friction), N m.
    load_torque_nm: JointVector,
    /// The friction forces' part of `load_torque_nm`, N m.
    friction_torque_nm: JointVector,
    /// Direction each dome's friction pushes it, world, unit, along the surface against its
    /// last motion over what it touches (zero while it touches nothing).
    friction_direction: [Vector3<f64>; 4],
    /// The sheet's bridge over a book's edge, where it lies across one.
    sheet_bridge: Option<SheetBridge>,
    /// How deep each finger's links and the palm reach into the terrain, m (`Finger::ALL`
    /// order, then the palm; <= 0 clear of it).
    link_penetration_m: [f64; 5],
    /// The hand's collision spheres, reused every step.
    collision_spheres: Vec<CollisionSphere>,
    /// Hand motors.
    pub hand: SimHandState,
    /// Arm.
    pub arm: SimArmState,
    contacts: [DomeContact; 4],
    indenters: [Option<Indenter>; 4],
    sheet_state: SheetState,
    rng: ChaCha8Rng,
}

/// Ready pose of the hand: fingers bent so that their domes face the table, the thumb turned
/// under the palm opposite the index finger (the synthesis crate's nominal pinch start).
pub const READY_POSE_RAD: JointVector = [
    0.0, 0.7, 0.7, 0.3, 0.0, 0.7, 0.7, 0.3, 0.0, 0.7, 0.7, 0.3, 1.0, 1.5, 0.5, 0.5,
];

/// Gap between the lowest dome and the table at the home pose, metres.
pub const HOME_CLEARANCE_M: f64 = 0.03;

/// Wrist pose at start: hand level in the ready pose, its domes centred over the world origin
/// (the sheet's centre by default) and [`HOME_CLEARANCE_M`] above the table.
pub fn home_wrist_pose(kinematics: &dyn FingertipKinematics, dome: &DomeSamples) -> Isometry3<f64> {
    let rotation = kinematics.level_wrist_rotation();
    let at_origin = Isometry3::from_parts(Translation3::identity(), rotation);
    let sensors = kinematics.world_from_sensors(&at_origin, &READY_POSE_RAD);
    let mut centroid = Vector3::zeros();
    let mut lowest_m = f64::INFINITY;
    for world_from_sensor in &sensors {
        centroid += world_from_sensor.translation.vector / 4.0;
        for point in &dome.points_sensor_mm {
            let world = world_from_sensor * Point3::from(point.coords * 1e-3);
            lowest_m = lowest_m.min(world.z);
        }
    }
    Isometry3::from_parts(
        Translation3::new(-centroid.x, -centroid.y, HOME_CLEARANCE_M - lowest_m),
        rotation,
    )
}

impl SimWorld {
    /// A world at time zero with the hand flat (all joints at zero, as after power-up) and
    /// the arm at its home pose.
    pub fn new(
        terrain: TerrainSpec,
        sheet: SheetSpec,
        kinematics: Arc<dyn FingertipKinematics>,
        dome: DomeSamples,
        seed: u64,
    ) -> Self {
        let home = home_wrist_pose(kinematics.as_ref(), &dome);
        let position_rad = clamp_to_limits(&[0.0; JOINT_COUNT]);
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        // The lab's one hand: its errors hold for the whole session.
        let actuation = ActuationSpread::default().draw(&mut rng);
        let mut world = Self {
            time: LabTime(0),
            terrain: Terrain::new(terrain),
            sheet_footprint: sheet.footprint(),
            sheet: sheet.clone(),
            hand_start: HandStart::default(),
            motor: MotorModel::default(),
            arm_model: ArmModel::default(),
            kinematics,
            dome: Arc::new(dome),
            errors: SimErrors::default(),
            actuation,
            play_rad: [0.0; JOINT_COUNT],
            load_torque_nm: [0.0; JOINT_COUNT],
            friction_torque_nm: [0.0; JOINT_COUNT],
            friction_direction: [Vector3::zeros(); 4],
            sheet_bridge: None,
            link_penetration_m: [f64::NEG_INFINITY; 5],
            collision_spheres: Vec::new(),
            hand: SimHandState {
                position_rad,
                velocity_rad_s: [0.0; JOINT_COUNT],
                goal_rad: position_rad,
                current_ma: [0.0; JOINT_COUNT],
                hardware_error: [0; JOINT_COUNT],
                torque_enabled: true,
            },
            arm: SimArmState {
                world_from_wrist: home,
                commanded_world_from_wrist: home,
                stopped: false,
                faults: Vec::new(),
            },
            contacts: [DomeContact {
                world_from_sensor: Isometry3::identity(),
                max_indentation_mm: 0.0,
                force_direction_world: Vector3::z(),
            }; 4],
            indenters: [None, None, None, None],
            sheet_state: SheetState::new(&sheet),
            rng,
        };
        world.sheet_bridge = sheet_bridge(&world.terrain, &world.sheet);
        world.contacts =
            world.compute_contacts(&world.hand.position_rad, &world.arm.world_from_wrist);
        world
    }

    /// Current simulated time.
    pub fn time(&self) -> LabTime {
        self.time
    }

    /// The terrain under the sheet.
    pub fn terrain(&self) -> &Terrain {
        &self.terrain
    }

    /// The sheet on the terrain.
    pub fn sheet(&self) -> &SheetSpec {
        &self.sheet
    }

    /// The scene: terrain, sheet and where the hand starts a trial.
    pub fn scene(&self) -> Scene {
        Scene {
            terrain: self.terrain.spec().clone(),
            sheet: self.sheet.clone(),
            hand_start: self.hand_start,
        }
    }

    /// Replaces the scene (the grasp panel's sim settings, a trial's drawn scene); the hand
    /// goes to its new start at the next [`reset_for_trial`](Self::reset_for_trial).
    pub fn set_scene(&mut self, scene: &Scene) {
        self.terrain = Terrain::new(scene.terrain.clone());
        self.sheet_state = SheetState::new(&scene.sheet);
        self.sheet = scene.sheet.clone();
        self.sheet_footprint = scene.sheet.footprint();
        self.sheet_bridge = sheet_bridge(&self.terrain, &self.sheet);
        self.hand_start = scene.hand_start;
        self.contacts = self.compute_contacts(&self.hand.position_rad, &self.arm.world_from_wrist);
    }

    /// The dome's surface samples used for contact.
    pub fn dome(&self) -> &DomeSamples {
        &self.dome
    }

    /// [`reset_for_trial`](Self::reset_for_trial), and also the world's time back at zero and
    /// its random stream reseeded from `seed`: what follows depends on the scene and `seed`
    /// alone, not on the trials before, so any trial of a series can run first, or alone on
    /// another machine. Only for a private world its owner steps (the experiments' fast sim): a
    /// world that devices read on a running lab clock keeps its time.
    ///
    /// The hand's actuation errors are drawn again from `seed` too: each trial of an
    /// experiment stands for another assembly and zeroing of the hand.
    pub fn restart_for_trial(&mut self, seed: u64) {
        self.time = LabTime(0);
        self.rng = ChaCha8Rng::seed_from_u64(seed);
        let drawn = ActuationSpread::default().draw(&mut self.rng);
        self.actuation = if self.errors.actuation {
            drawn
        } else {
            ActuationErrors::default()
        };
        self.hand.current_ma = [0.0; JOINT_COUNT];
        self.reset_for_trial();
    }

    /// Which errors the world models.
    pub fn errors(&self) -> SimErrors {
        self.errors
    }

    /// Chooses which errors the world models; without actuation errors the hand's links are
    /// where its encoders say from now on.
    pub fn set_errors(&mut self, errors: SimErrors) {
        self.errors = errors;
        if !errors.actuation {
            self.set_actuation(ActuationErrors::default());
        }
    }

    /// The motors' model.
    pub fn motor(&self) -> &MotorModel {
        &self.motor
    }

    /// Replaces the motors' model (a lab's current limit at address 38, a test's).
    pub fn set_motor(&mut self, motor: MotorModel) {
        self.motor = motor;
    }

    /// The hand's actuation errors.
    pub fn actuation(&self) -> &ActuationErrors {
        &self.actuation
    }

    /// Replaces the hand's actuation errors (a test's or a lab file's); the links move at once.
    pub fn set_actuation(&mut self, actuation: ActuationErrors) {
        self.actuation = actuation;
        self.contacts = self.compute_contacts(&self.hand.position_rad, &self.arm.world_from_wrist);
    }

    /// Torque on each joint from the contacts at the last physics step (the domes' normal
    /// and friction forces), N m.
    pub fn load_torque_nm(&self) -> &JointVector {
        &self.load_torque_nm
    }

    /// How deep each finger's links and the palm reach into the contact surface, m
    /// (`Finger::ALL` order, then the palm; negative: clear by at least that much).
    pub fn link_penetration_m(&self) -> &[f64; 5] {
        &self.link_penetration_m
    }

    /// The friction forces' part of [`Self::load_torque_nm`], N m: the most friction can
    /// hold against each joint's motion (a joint it holds still is in balance anywhere
    /// within it).
    pub fn friction_torque_nm(&self) -> &JointVector {
        &self.friction_torque_nm
    }

    /// The links' true angles for encoder readings `encoder_rad`, rad.
    fn link_rad(&self, encoder_rad: &JointVector) -> JointVector {
        std::array::from_fn(|joint| {
            encoder_rad[joint] + self.actuation.joint_offset_rad[joint] + self.play_rad[joint]
        })
    }

    /// Puts the hand back in its ready pose at rest at the scene's hand start, its lowest dome
    /// `HOME_CLEARANCE_M` above the highest terrain under the hand, and lays the sheet flat
    /// again: the start of a trial.
    pub fn reset_for_trial(&mut self) {
        let start = self.hand_start;
        // The home pose has the domes' centre over the origin: turn about it, then move.
        let home = Translation3::new(start.offset_m[0], start.offset_m[1], 0.0)
            * UnitQuaternion::from_axis_angle(&Vector3::z_axis(), start.yaw_deg.to_radians())
            * home_wrist_pose(self.kinematics.as_ref(), &self.dome);
        let sensors = self.kinematics.world_from_sensors(&home, &READY_POSE_RAD);
        let reach_m = 0.06;
        let highest_m = sensors
            .iter()
            .map(|pose| {
                let origin = pose.translation.vector;
                self.terrain.ceiling_near_m(origin.x, origin.y, reach_m)
            })
            .fold(0.0, f64::max)
            + self.sheet.thickness_m();
        let home = Translation3::new(0.0, 0.0, highest_m) * home;
        self.hand.position_rad = READY_POSE_RAD;
        self.hand.goal_rad = READY_POSE_RAD;
        self.hand.velocity_rad_s = [0.0; JOINT_COUNT];
        self.play_rad = [0.0; JOINT_COUNT];
        self.load_torque_nm = [0.0; JOINT_COUNT];
        self.friction_torque_nm = [0.0; JOINT_COUNT];
        self.friction_direction = [Vector3::zeros(); 4];
        self.link_penetration_m = [f64::NEG_INFINITY; 5];
        self.arm.world_from_wrist = home;
        self.arm.commanded_world_from_wrist = home;
        self.sheet_state = SheetState::new(&self.sheet);
        self.contacts = self.compute_contacts(&self.hand.position_rad, &self.arm.world_from_wrist);
    }

    /// What the sheet does under the fingertips (drag, slip, fold, lift).
    pub fn sheet_state(&self) -> &SheetState {
        &self.sheet_state
    }

    /// Velocity of the sheet relative to `sensor`'s dome from the grasp physics, in the
    /// sensor's x-y plane, mm/s (0 while the dome drags it or does not touch it).
    pub fn sheet_slip_velocity_sensor_mm_s(&self, sensor: Finger) -> [f64; 2] {
        let [x, y] = self.sheet_state.slip_velocity_world_m_s[sensor.index()];
        let sensor_from_world = self.contacts[sensor.index()]
            .world_from_sensor
            .rotation
            .inverse();
        let velocity = sensor_from_world * Vector3::new(x, y, 0.0) * 1e3;
        [velocity.x, velocity.y]
    }

    /// Dome centres of `contacts`, world, m.
    fn dome_centres_m(&self, contacts: &[DomeContact; 4]) -> [Point3<f64>; 4] {
        let centre = Point3::from(self.dome.centre_sensor_mm.coords * 1e-3);
        contacts.map(|contact| contact.world_from_sensor * centre)
    }

    /// What [`Self::contact_at`] needs of the world once per dome rather than once per
    /// point: the domes' centres now, world, m.
    pub fn contact_frame(&self) -> ContactFrame {
        ContactFrame {
            centres_m: self.dome_centres_m(&self.contacts),
        }
    }

    /// What presses a dome point at `world_m` (world, m): the sheet on the terrain, or the
    /// fold held against the opposite dome; `frame` is this world's [`Self::contact_frame`].
    pub fn contact_at(
        &self,
        frame: &ContactFrame,
        sensor: Finger,
        world_m: &Point3<f64>,
    ) -> PointContact {
        let (surface_m, on_sheet) = self.surface_at(world_m.x, world_m.y);
        let mut indentation_mm = ((surface_m - world_m.z) * 1e3).max(0.0);
        if self.sheet_state.pinched {
            indentation_mm = indentation_mm.max(self.sheet_state.fold_indentation_mm(
                sensor,
                world_m,
                &frame.centres_m,
                &self.sheet,
            ));
        }
        PointContact {
            indentation_mm,
            on_sheet,
        }
    }

    /// Where the fold held between thumb and finger can press `sensor`'s dome, in its own
    /// frame: dome points p (mm) with `normal · p + offset_mm > 0`; `None` when this dome
    /// holds no fold. Lets a renderer skip the dome's other pixels without evaluating them.
    pub fn fold_half_space_sensor_mm(
        &self,
        sensor: Finger,
        world_from_sensor: &Isometry3<f64>,
    ) -> Option<(Vector3<f64>, f64)> {
        let centres = self.dome_centres_m(&self.contacts);
        let (normal, offset_m) = self.sheet_state.fold_plane(sensor, &centres, &self.sheet)?;
        // normal · (R p 1e-3 + t) + offset > 0, in mm: (R^T normal) · p + 1e3 (normal · t + offset).
        let row = world_from_sensor.rotation.inverse() * normal;
        let offset_mm = (normal.dot(&world_from_sensor.translation.vector) + offset_m) * 1e3;
        Some((row, offset_mm))
    }

    /// What each sensor reads of its dome's indentation, mm (`Finger::ALL` order): the true
    /// deepest indentation, no deeper than the perception layer where the world models it.
    pub fn sensed_indentation_mm(&self) -> [f64; 4] {
        let readable_mm = if self.errors.perception_limit {
            PERCEPTION_LAYER_MM
        } else {
            f64::INFINITY
        };
        self.contacts
            .map(|contact| contact.max_indentation_mm.min(readable_mm))
    }

    /// Last computed contact of each dome, in `Finger::ALL` order.
    pub fn contacts(&self) -> &[DomeContact; 4] {
        &self.contacts
    }

    /// The indenter pressed into a sensor, if any.
    pub fn indenter(&self, sensor: Finger) -> Option<&Indenter> {
        self.indenters[sensor.index()].as_ref()
    }

    /// Presses an indenter into a sensor (or lifts it with `None`).
    pub fn set_indenter(&mut self, sensor: Finger, indenter: Option<Indenter>) {
        self.indenters[sensor.index()] = indenter;
    }

    /// Whether the sheet covers world (x, y), m (where it lies now: it may have slid).
    pub fn sheet_covers(&self, x_m: f64, y_m: f64) -> bool {
        let [slid_x, slid_y] = self.sheet_state.slid_m;
        self.sheet_footprint.covers(x_m - slid_x, y_m - slid_y)
    }

    /// The sheet's bridge over a book's edge, where it lies across one.
    pub fn sheet_bridge(&self) -> Option<&SheetBridge> {
        self.sheet_bridge.as_ref()
    }

    /// Height of the resting sheet's underside at world (x, y), m: the terrain's, or the
    /// sheet's bridge over a book's edge where it is suspended there. A dome pressing a
    /// suspended sheet pushes it down with next to no force (a bridged strip's stiffness
    /// under a point load is ~1e-4 N/mm for the paper), so contact takes the terrain.
    pub fn sheet_rest_height_m(&self, x_m: f64, y_m: f64) -> f64 {
        let terrain_m = self.terrain.height_m(x_m, y_m);
        match (
            &self.sheet_bridge,
            self.terrain.book_edge_distance_m(x_m, y_m),
        ) {
            (Some(bridge), Some(past_edge_m)) => terrain_m.max(bridge.height_at_m(-past_edge_m)),
            _ => terrain_m,
        }
    }

    /// Height of the contact surface (terrain plus the sheet where it lies), world metres.
    pub fn surface_height_m(&self, x_m: f64, y_m: f64) -> f64 {
        self.surface_at(x_m, y_m).0
    }

    /// Height of the contact surface at world (x, y), m, and whether the sheet lies there.
    fn surface_at(&self, x_m: f64, y_m: f64) -> (f64, bool) {
        let terrain = self.terrain.height_m(x_m, y_m);
        if self.sheet_covers(x_m, y_m) {
            (terrain + self.sheet.thickness_m(), true)
        } else {
            (terrain, false)
        }
    }

    /// Indentation (mm) of the dome surface point `surface_sensor_mm` of a dome posed at
    /// `world_from_sensor`, pressed into the sheet/terrain: the vertical overlap.
    pub fn terrain_indentation_mm(
        &self,
        world_from_sensor: &Isometry3<f64>,
        surface_sensor_mm: &Point3<f64>,
    ) -> f64 {
        let world = world_from_sensor * Point3::from(surface_sensor_mm.coords * 1e-3);
        self.surface_indentation_mm(&world)
    }

    /// Indentation (mm) of the sheet/terrain surface at world point `world_m` (m): how far
    /// below the surface it lies, 0 above it.
    fn surface_indentation_mm(&self, world_m: &Point3<f64>) -> f64 {
        ((self.surface_height_m(world_m.x, world_m.y) - world_m.z) * 1e3).max(0.0)
    }

    /// Integrates the world up to `target` in fixed physics steps.
    pub fn advance_to(&mut self, target: LabTime) {
        if target.0 > self.time.0 + MAX_CATCH_UP_NS {
            self.time = LabTime(target.0 - MAX_CATCH_UP_NS);
        }
        while self.time.0 + PHYSICS_STEP_NS <= target.0 {
            self.step(PHYSICS_STEP_NS as f64 * 1e-9);
            self.time = LabTime(self.time.0 + PHYSICS_STEP_NS);
        }
    }

    fn step(&mut self, dt_s: f64) {
        let previous_q = self.hand.position_rad;
        let previous_wrist = self.arm.world_from_wrist;
        let mut q = if self.hand.torque_enabled {
            self.driven_joints(dt_s)
        } else {
            previous_q
        };
        self.settle_play(&q, &previous_q);
        let wrist = if self.arm.stopped {
            previous_wrist
        } else {
            self.step_arm(dt_s)
        };
        let (contacts, final_wrist) =
            self.stop_at_the_terrain(&mut q, &previous_q, wrist, previous_wrist);

        for joint in 0..JOINT_COUNT {
            self.hand.velocity_rad_s[joint] = (q[joint] - previous_q[joint]) / dt_s;
            let error = self.hand.goal_rad[joint] - q[joint];
            let noise = self.motor.current_noise_ma * standard_normal(&mut self.rng);
            self.hand.current_ma[joint] = if self.hand.torque_enabled {
                (error * self.motor.current_per_error_ma_rad)
                    .clamp(-self.motor.current_limit_ma, self.motor.current_limit_ma)
                    + noise
            } else {
                noise
            };
        }
        self.step_sheet_and_loads(&contacts, &q, &final_wrist, dt_s);
        self.hand.position_rad = q;
        self.arm.world_from_wrist = final_wrist;
        self.contacts = contacts;
    }

    /// Where the motors move the joints in one step, rad: the position loop drives with a
    /// current proportional to the error up to its limit; the contacts' torque on the joint,
    /// in the same units, pushes back. At rest the current balances the load: a loaded joint
    /// sits off its goal (deflection) and one loaded beyond the current limit's torque is
    /// pushed back (it stalls).
    fn driven_joints(&self, dt_s: f64) -> JointVector {
        let motor = &self.motor;
        let max_error_rad = motor.current_limit_ma / motor.current_per_error_ma_rad;
        let stiffness_nm_rad =
            motor.torque_per_current_nm_a * motor.current_per_error_ma_rad * 1e-3;
        let mut q = self.hand.position_rad;
        for (joint, value) in q.iter_mut().enumerate() {
            let drive = (self.hand.goal_rad[joint] - *value).clamp(-max_error_rad, max_error_rad);
            let friction_nm = self.friction_torque_nm[joint];
            let load = (self.load_torque_nm[joint] - friction_nm) / stiffness_nm_rad;
            let free_speed = (drive + load) / motor.time_constant_s;
            // Friction only slows a joint: it neither drives it nor turns it back, so a joint
            // whose drive it exceeds sticks.
            let friction_speed = friction_nm / stiffness_nm_rad / motor.time_constant_s;
            let speed = if friction_speed * free_speed < 0.0 {
                if friction_speed.abs() < free_speed.abs() {
                    free_speed + friction_speed
                } else {
                    0.0
                }
            } else {
                free_speed
            };
            *value += speed.clamp(-motor.max_speed_rad_s, motor.max_speed_rad_s) * dt_s;
        }
        q
    }

    /// Where each link rests within its play after the horns moved from `previous_q` to `q`.
    fn settle_play(&mut self, q: &JointVector, previous_q: &JointVector) {
        let half_play = 0.5 * self.actuation.backlash_rad;
        for joint in 0..JOINT_COUNT {
            // Friction holds a link where it is within its play rather than pushing it across.
            let load = self.load_torque_nm[joint] - self.friction_torque_nm[joint];
            let moved = q[joint] - previous_q[joint];
            // A loaded link rests against the side of its play the load pushes it to; an
            // unloaded one trails the horn that drags it.
            if load.abs() > PLAY_LOAD_NM {
                self.play_rad[joint] = half_play * load.signum();
            } else if moved != 0.0 {
                self.play_rad[joint] = -half_play * moved.signum();
            }
        }
    }

    /// Undoes the motion that would push a dome deeper than [`MAX_INDENTATION_MM`] or a link
    /// or the palm deeper into the terrain: the finger's joints go back to `previous_q`, and
    /// the wrist to `previous_wrist` if the arm still pushes. Answers the contacts where the
    /// hand ends and the wrist pose.
    fn stop_at_the_terrain(
        &mut self,
        q: &mut JointVector,
        previous_q: &JointVector,
        wrist: Isometry3<f64>,
        previous_wrist: Isometry3<f64>,
    ) -> ([DomeContact; 4], Isometry3<f64>) {
        let mut final_wrist = wrist;
        let before_mm = self.contacts.map(|contact| contact.max_indentation_mm);
        let (mut contacts, _) = hold_back(
            q,
            previous_q,
            &mut final_wrist,
            &previous_wrist,
            |q, wrist| self.compute_contacts(q, wrist),
            |contacts: &[DomeContact; 4], i| {
                contacts[i].max_indentation_mm > MAX_INDENTATION_MM
                    && contacts[i].max_indentation_mm > before_mm[i]
            },
            4,
        );
        // Links and palm are rigid: a finger whose links would reach deeper into the terrain
        // stays where it was, and so does the arm if it still pushes one deeper.
        let before_m = self.link_penetration_m.map(|depth_m| depth_m.max(0.0));
        let (penetration, held) = hold_back(
            q,
            previous_q,
            &mut final_wrist,
            &previous_wrist,
            |q, wrist| self.link_penetration(q, wrist),
            |penetration: &[f64; 5], i| penetration[i] > before_m[i],
            5,
        );
        if held {
            contacts = self.compute_contacts(q, &final_wrist);
        }
        self.link_penetration_m = penetration;
        (contacts, final_wrist)
    }

    /// Advances the sheet under the domes' new `contacts` and works out the joints' load
    /// from the domes' normal and friction forces, with the hand at `q` and the wrist at
    /// `wrist`.
    fn step_sheet_and_loads(
        &mut self,
        contacts: &[DomeContact; 4],
        q: &JointVector,
        wrist: &Isometry3<f64>,
        dt_s: f64,
    ) {
        let previous_centres = self.dome_centres_m(&self.contacts);
        let centres = self.dome_centres_m(contacts);
        let indentation = contacts.map(|contact| contact.max_indentation_mm);
        let surface_z_m = centres.map(|centre| self.surface_height_m(centre.x, centre.y));
        let rise_m = self.sheet_rise_between_sides_m(&centres, &indentation);
        self.sheet_state.step(
            &self.sheet,
            &SheetStep {
                previous_centres_m: &previous_centres,
                centres_m: &centres,
                indentation_mm: &indentation,
                dome_radius_m: self.dome.radius_mm * 1e-3,
                surface_z_m: &surface_z_m,
                rise_m,
                dt_s,
            },
        );
        for (f, direction) in self.friction_direction.iter_mut().enumerate() {
            let normal = contacts[f].force_direction_world;
            let moved = centres[f] - previous_centres[f];
            let along_surface = moved - normal * moved.dot(&normal);
            if indentation[f] <= 0.0 {
                *direction = Vector3::zeros();
            } else if along_surface.norm() > FRICTION_MOTION_M {
                *direction = -along_surface.normalize();
            }
        }
        let normal_forces_n = contacts.map(|contact| {
            contact.force_direction_world * (DOME_STIFFNESS_N_PER_MM * contact.max_indentation_mm)
        });
        let friction_forces_n: [Vector3<f64>; 4] =
            std::array::from_fn(|f| self.friction_direction[f] * self.sheet_state.friction_n[f]);
        let centre_sensor_m = Point3::from(self.dome.centre_sensor_mm.coords * 1e-3);
        let link_rad = self.link_rad(q);
        let torques = |forces_world_n: &[Vector3<f64>; 4]| {
            self.kinematics
                .joint_torques_nm(wrist, &link_rad, &centre_sensor_m, forces_world_n)
        };
        (self.load_torque_nm, self.friction_torque_nm) =
            if self.errors.compliance && indentation.iter().any(|&d| d > 0.0) {
                let normal_nm = torques(&normal_forces_n);
                let friction_nm = torques(&friction_forces_n);
                (
                    std::array::from_fn(|joint| normal_nm[joint] + friction_nm[joint]),
                    friction_nm,
                )
            } else {
                ([0.0; JOINT_COUNT], [0.0; JOINT_COUNT])
            };
    }

    /// How deep each finger's links and the palm reach into the contact surface with the
    /// hand's encoders at `encoder_rad` and the wrist at `world_from_wrist`, m (`Finger::ALL`
    /// order, then the palm; negative: clear by at least that much).
    fn link_penetration(
        &mut self,
        encoder_rad: &JointVector,
        world_from_wrist: &Isometry3<f64>,
    ) -> [f64; 5] {
        let mut spheres = std::mem::take(&mut self.collision_spheres);
        self.kinematics.collision_spheres(
            world_from_wrist,
            &self.link_rad(encoder_rad),
            &mut spheres,
        );
        let mut penetration = [f64::NEG_INFINITY; 5];
        let thickness_m = self.sheet.thickness_m();
        for sphere in &spheres {
            let centre = sphere.centre_m;
            let bottom_m = centre.z - sphere.radius_m;
            let slot = sphere.finger.map_or(4, Finger::index);
            // Above everything near it: clear by at least the gap to the surface's bound,
            // without evaluating the surface.
            let highest_m = self
                .terrain
                .max_height_near_m(centre.x, centre.y, sphere.radius_m)
                + thickness_m;
            let depth_m = if bottom_m > highest_m {
                highest_m - bottom_m
            } else {
                self.surface_height_m(centre.x, centre.y) - bottom_m
            };
            penetration[slot] = penetration[slot].max(depth_m);
        }
        self.collision_spheres = spheres;
        penetration
    }

    /// How far the resting sheet rises between the thumb and the fingers above the straight
    /// line between where they hold it, m: where a side touches, its domes press the sheet
    /// onto the terrain; where it does not, the sheet lies at rest.
    fn sheet_rise_between_sides_m(
        &self,
        centres_m: &[Point3<f64>; 4],
        indentation_mm: &[f64; 4],
    ) -> f64 {
        let held = |members: &[Finger]| {
            let any_touching = members.iter().any(|f| indentation_mm[f.index()] > 0.0);
            // The touching domes hold the sheet; with none touching, the side's domes mark
            // where it lies.
            let chosen = || {
                members
                    .iter()
                    .filter(move |f| !any_touching || indentation_mm[f.index()] > 0.0)
            };
            let xy = chosen()
                .map(|f| centres_m[f.index()].coords.xy())
                .sum::<Vector2<f64>>()
                / chosen().count() as f64;
            let z = if any_touching {
                self.terrain.height_m(xy.x, xy.y)
            } else {
                self.sheet_rest_height_m(xy.x, xy.y)
            };
            Point3::new(xy.x, xy.y, z)
        };
        let thumb = held(&[Finger::Thumb]);
        let fingers = held(&[Finger::Index, Finger::Middle, Finger::Ring]);
        rise_between_m(|x, y| self.sheet_rest_height_m(x, y), &thumb, &fingers)
    }

    fn step_arm(&self, dt_s: f64) -> Isometry3<f64> {
        let current = self.arm.world_from_wrist;
        let target = self.arm.commanded_world_from_wrist;
        let delta = target.translation.vector - current.translation.vector;
        let max_step = self.arm_model.max_speed_m_s * dt_s;
        let translation = if delta.norm() > max_step {
            current.translation.vector + delta.normalize() * max_step
        } else {
            target.translation.vector
        };
        let angle = current.rotation.angle_to(&target.rotation);
        let max_turn = self.arm_model.max_rotation_rad_s * dt_s;
        let rotation = if angle > max_turn {
            current.rotation.slerp(&target.rotation, max_turn / angle)
        } else {
            target.rotation
        };
        Isometry3::from_parts(Translation3::from(translation), rotation)
    }

    /// The domes' contacts with the hand's encoders at `encoder_rad` (its links where the
    /// actuation errors put them) and the wrist at `world_from_wrist`.
    fn compute_contacts(
        &self,
        encoder_rad: &JointVector,
        world_from_wrist: &Isometry3<f64>,
    ) -> [DomeContact; 4] {
        let poses = self
            .kinematics
            .world_from_sensors(world_from_wrist, &self.link_rad(encoder_rad));
        let centre = Point3::from(self.dome.centre_sensor_mm.coords * 1e-3);
        let centres = poses.map(|world_from_sensor| world_from_sensor * centre);
        let mut sensor = 0;
        poses.map(|world_from_sensor| {
            let finger = Finger::ALL[sensor];
            sensor += 1;
            let origin = world_from_sensor.translation.vector;
            let reach_m = self.dome.bounding_radius_mm * 1e-3;
            let highest = self.terrain.max_height_near_m(origin.x, origin.y, reach_m)
                + self.sheet.thickness_m();
            // The indented points' normals weighted by their indentation: the direction of the
            // resultant of a contact pressure proportional to indentation, sensor frame.
            let (terrain_mm, pressed_normal) = if origin.z - reach_m > highest {
                (0.0, Vector3::zeros())
            } else {
                // A point above the highest surface near the dome cannot be pressed: its
                // world height is one row of the rotation away, the surface a spline away.
                let z_row = world_from_sensor
                    .rotation
                    .to_rotation_matrix()
                    .matrix()
                    .row(2)
                    * 1e-3;
                let thickness_m = self.sheet.thickness_m();
                self.dome
                    .points_sensor_mm
                    .iter()
                    .zip(&self.dome.normals_sensor)
                    .filter(|(point, _)| (z_row * point.coords)[0] + origin.z <= highest)
                    .fold(
                        (0.0_f64, Vector3::zeros()),
                        |(deepest_mm, sum), (point, normal)| {
                            let world = world_from_sensor * Point3::from(point.coords * 1e-3);
                            // Above the surface's bound where it lies: not pressed, and no
                            // spline to evaluate.
                            if world.z
                                > self.terrain.max_height_near_m(world.x, world.y, 0.0)
                                    + thickness_m
                            {
                                return (deepest_mm, sum);
                            }
                            let depth_mm = self.surface_indentation_mm(&world);
                            (deepest_mm.max(depth_mm), sum + normal * depth_mm)
                        },
                    )
            };
            let fold_mm = if self.sheet_state.pinched {
                self.dome
                    .points_sensor_mm
                    .iter()
                    .map(|point| {
                        let world = world_from_sensor * Point3::from(point.coords * 1e-3);
                        self.sheet_state
                            .fold_indentation_mm(finger, &world, &centres, &self.sheet)
                    })
                    .fold(0.0, f64::max)
            } else {
                0.0
            };
            // The push acts against the pressed part's mean outward normal: up on a level
            // surface, against the climb on a rising one, sideways on an edge.
            let force_direction_world = if fold_mm > terrain_mm {
                self.sheet_state
                    .fold_plane(finger, &centres, &self.sheet)
                    .map_or(Vector3::z(), |(normal, _)| -normal)
            } else if let Some(outward) = pressed_normal.try_normalize(1e-12) {
                -(world_from_sensor.rotation * outward)
            } else {
                Vector3::z()
            };
            DomeContact {
                world_from_sensor,
                max_indentation_mm: terrain_mm.max(fold_mm),
                force_direction_world,
            }
        })
    }

    /// Sets motor goals (clamped to the joint limits).
    pub fn set_goal_rad(&mut self, goal_rad: &JointVector) {
        self.hand.goal_rad = clamp_to_limits(goal_rad);
    }

    /// A standard normal sample from the world's random stream (for sensor noise).
    pub fn noise(&mut self) -> f64 {
        standard_normal(&mut self.rng)
    }
}

/// Holds back the motion that goes too deep: with the hand at `q` and the wrist at `wrist`,
/// `measure` gives what `too_deep(measured, slot)` judges for slots `0..slots` (the first four
/// the fingers, `Finger::ALL` order); each finger too deep goes back to `previous_q`, and if
/// any slot is still too deep the wrist goes back to `previous_wrist`. Answers the last
/// measurement and whether anything was held back.
fn hold_back<M>(
    q: &mut JointVector,
    previous_q: &JointVector,
    wrist: &mut Isometry3<f64>,
    previous_wrist: &Isometry3<f64>,
    mut measure: impl FnMut(&JointVector, &Isometry3<f64>) -> M,
    too_deep: impl Fn(&M, usize) -> bool,
    slots: usize,
) -> (M, bool) {
    let measured = measure(q, wrist);
    if !(0..slots).any(|slot| too_deep(&measured, slot)) {
        return (measured, false);
    }
    for finger in Finger::ALL {
        if too_deep(&measured, finger.index()) {
            for (joint, spec) in JOINTS.iter().enumerate() {
                if spec.finger == finger {
                    q[joint] = previous_q[joint];
                }
            }
        }
    }
    let mut measured = measure(q, wrist);
    if (0..slots).any(|slot| too_deep(&measured, slot)) {
        *wrist = *previous_wrist;
        measured = measure(q, wrist);
    }
    (measured, true)
}

/// The bridge of `sheet` over the book's edge of `terrain`, if the sheet lies across it.
fn sheet_bridge(terrain: &Terrain, sheet: &SheetSpec) -> Option<SheetBridge> {
    let past_edge_m = sheet
        .footprint()
        .corners_m()
        .map(|[x, y]| terrain.book_edge_distance_m(x, y));
    let on_book = past_edge_m.iter().flatten().any(|&distance| distance > 0.0);
    let off_book = past_edge_m.iter().flatten().any(|&distance| distance < 0.0);
    (on_book && off_book).then(|| SheetBridge::new(sheet, BOOK_HEIGHT_M))
}

/// One standard normal sample (Box-Muller).
pub fn standard_normal(rng: &mut impl Rng) -> f64 {
    let u1: f64 = rng.random_range(f64::EPSILON..1.0);
    let u2: f64 = rng.random();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}
