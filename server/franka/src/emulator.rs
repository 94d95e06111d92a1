//! An emulator of the FR3's side of FCI (version 10), for tests and demos without a robot.
//!
//! It speaks the wire protocol, not an API: a TCP command server (`Connect` with the version
//! check, `Move`, `StopMove`, `AutomaticErrorRecovery`, `GetRobotModel`, setters) and a 1 kHz
//! UDP stream of `RobotState` datagrams to the client's port, taking `RobotCommand`s back.
//! The commanded Cartesian pose is followed exactly (ideal tracking), and the robot's checks
//! that a client can violate are emulated: start pose, Cartesian velocity and acceleration
//! limits, and missing commands (`communication_constraints_violation`). Reflexes and the
//! user stop can be injected. The wire structs are franka-rs's own (`franka::wire`), which
//! that crate checks byte for byte against libfranka's headers.

use std::io::{Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream, UdpSocket};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use franka::wire::robot::{
    AutomaticErrorRecoveryStatus, Command, ConnectStatus, ControllerMode as StateControllerMode,
    MotionGeneratorMode as StateMotionGeneratorMode, MoveControllerMode, MoveMotionGeneratorMode,
    RobotCommand, RobotMode as WireRobotMode, RobotState as WireRobotState, StopMoveStatus,
};
use franka::wire::{HeaderLayout, ROBOT_HEADER_LEN, ROBOT_VERSION};
use franka::{ERROR_NAMES, MoveStatus};
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use zerocopy::little_endian::F32;
use zerocopy::{FromBytes, IntoBytes};

use crate::motion::{column_major_from_isometry, isometry_from_column_major};

/// FR3 Cartesian limits the emulated robot enforces on commands (libfranka 0.21 `kMax*`).
const MAX_TRANSLATIONAL_VELOCITY_M_S: f64 = 3.0;
const MAX_TRANSLATIONAL_ACCELERATION_M_S2: f64 = 9.0;
const MAX_ROTATIONAL_VELOCITY_RAD_S: f64 = 2.5;
const MAX_ROTATIONAL_ACCELERATION_RAD_S2: f64 = 17.0;
/// Allowance on the limits above: the client's rate limiter works right up to them on
/// poses that travel as `f32` in the state, so the differenced values exceed them slightly.
const LIMIT_TOLERANCE: f64 = 1.05;
/// How far the first command of a motion may be from the current commanded pose.
const START_POSE_TOLERANCE_M: f64 = 1e-3;
const START_POSE_TOLERANCE_RAD: f64 = 1e-2;

/// The URDF the emulator hands out for `GetRobotModel`: the FR3 joint limits franka-rs
/// derives its joint velocity envelope from (values of libfranka 0.21's FR3 model).
const FR3_LIMITS_URDF: &str = r#"<?xml version="1.0"?>
<robot name="fr3">
  <joint name="fr3_joint1" type="revolute"><limit effort="87.0" lower="-2.7437" upper="2.7437" velocity="2.62"/><position_based_velocity_limits deceleration_limit="6.0" velocity_offset="0.30"/></joint>
  <joint name="fr3_joint2" type="revolute"><limit effort="87.0" lower="-1.7837" upper="1.7837" velocity="2.62"/><position_based_velocity_limits deceleration_limit="2.585" velocity_offset="0.20"/></joint>
  <joint name="fr3_joint3" type="revolute"><limit effort="87.0" lower="-2.9007" upper="2.9007" velocity="2.62"/><position_based_velocity_limits deceleration_limit="6.0" velocity_offset="0.20"/></joint>
  <joint name="fr3_joint4" type="revolute"><limit effort="87.0" lower="-3.0421" upper="-0.1518" velocity="2.62"/><position_based_velocity_limits deceleration_limit="2.585" velocity_offset="0.30"/></joint>
  <joint name="fr3_joint5" type="revolute"><limit effort="12.0" lower="-2.8065" upper="2.8065" velocity="5.26"/><position_based_velocity_limits deceleration_limit="6.0" velocity_offset="0.35"/></joint>
  <joint name="fr3_joint6" type="revolute"><limit effort="12.0" lower="0.5445" upper="4.5169" velocity="4.18"/><position_based_velocity_limits deceleration_limit="6.0" velocity_offset="0.35"/></joint>
  <joint name="fr3_joint7" type="revolute"><limit effort="12.0" lower="-3.0159" upper="3.0159" velocity="5.26"/><position_based_velocity_limits deceleration_limit="6.0" velocity_offset="0.35"/></joint>
</robot>
"#;

/// How the emulated robot starts.
#[derive(Debug, Clone, PartialEq)]
pub struct EmulatorConfig {
    /// Address to listen on for TCP and to send UDP from; port 0 picks a free TCP port.
    pub bind: String,
    /// FCI version the robot answers `Connect` with (an FR3: 10).
    pub server_version: u16,
    /// Initial `O_T_EE`.
    pub base_from_ee: Isometry3<f64>,
    /// `F_T_EE`, the end effector configured in Desk.
    pub flange_from_ee: Isometry3<f64>,
    /// Consecutive states without a command, during a motion, before the
    /// `communication_constraints_violation` reflex.
    pub missed_commands_for_reflex: u32,
    /// When set, each state of a motion waits up to this long for the client's answer
    /// before the next is sent: the stream slows down instead of the client falling behind.
    /// The real robot never waits; this keeps protocol tests exact on a loaded, non-realtime
    /// machine. `None`: a fixed 1 kHz stream like the robot's.
    pub lockstep_wait: Option<Duration>,
}

impl Default for EmulatorConfig {
    fn default() -> Self {
        Self {
            bind: "127.0.0.1:0".into(),
            server_version: ROBOT_VERSION,
            // The FR3's usual ready pose: EE 0.307 m ahead, 0.487 m up, pointing down.
            base_from_ee: Isometry3::from_parts(
                Translation3::new(0.307, 0.0, 0.487),
                UnitQuaternion::from_euler_angles(std::f64::consts::PI, 0.0, 0.0),
            ),
            // The Franka Hand: 103.4 mm along the flange's z, turned -45 degrees.
            flange_from_ee: Isometry3::from_parts(
                Translation3::new(0.0, 0.0, 0.1034),
                UnitQuaternion::from_euler_angles(0.0, 0.0, -std::f64::consts::FRAC_PI_4),
            ),
            missed_commands_for_reflex: 100,
            lockstep_wait: None,
        }
    }
}

/// What the emulated robot is doing, for test assertions.
#[derive(Debug, Clone, PartialEq)]
pub struct EmulatorSnapshot {
    /// Robot mode as on the wire.
    pub robot_mode: WireRobotMode,
    /// Current `O_T_EE` (equal to the last command during a motion).
    pub base_from_ee: Isometry3<f64>,
    /// Whether a motion is running.
    pub motion_running: bool,
    /// Names of the current error flags.
    pub errors: Vec<&'static str>,
    /// TCP connections accepted.
    pub connections: u32,
    /// Motions started.
    pub moves_started: u32,
    /// Motions the client finished itself (`motion_generation_finished`).
    pub moves_finished: u32,
    /// `StopMove` requests.
    pub stop_moves: u32,
    /// Successful automatic error recoveries.
    pub recoveries: u32,
    /// Robot commands received during motions.
    pub commands: u64,
    /// States sent during motions.
    pub motion_states: u64,
    /// Largest commanded translational speed seen, m/s.
    pub max_speed_m_s: f64,
    /// Largest commanded translational acceleration seen, m/s^2.
    pub max_acceleration_m_s2: f64,
    /// What the last limit violation was, with the offending values.
    pub last_violation: Option<String>,
    /// Commanded translational speed of every checked cycle, m/s (the latest 100 000).
    pub speeds_m_s: Vec<f64>,
}

#[derive(Debug, Clone, Copy)]
struct Motion {
    move_command_id: u32,
    controller: StateControllerMode,
    last_command: Option<(u64, Isometry3<f64>)>,
    /// Whether the last two commands came in consecutive cycles, each computed from a state
    /// that showed the one before (the velocity estimate is then fit for an acceleration
    /// check).
    unbroken: bool,
    /// The first state that shows the last applied command.
    first_state_showing_last: u64,
    missed: u32,
}

#[derive(Debug)]
struct Robot {
    config: EmulatorConfig,
    mode: WireRobotMode,
    motion: Option<Motion>,
    errors: [bool; ERROR_NAMES.len()],
    reflex_reason: [bool; ERROR_NAMES.len()],
    user_stop: bool,
    commanded: Isometry3<f64>,
    velocity: [f64; 6],
    acceleration: [f64; 6],
    client_udp: Option<SocketAddr>,
    tcp_writer: Option<TcpStream>,
    drop_commands: bool,
    cut: bool,
    message_id: u64,
    snapshot: EmulatorSnapshot,
}

impl Robot {
    fn respond(&mut self, command: Command, command_id: u32, payload: &[u8]) {
        let mut message =
            HeaderLayout::Robot.encode_header(command.to_u32(), command_id, payload.len());
        message.extend_from_slice(payload);
        if let Some(stream) = self.tcp_writer.as_mut() {
            let _ = stream.write_all(&message);
        }
    }

    fn end_motion(&mut self, status: MoveStatus) {
        if let Some(motion) = self.motion.take() {
            self.respond(Command::Move, motion.move_command_id, &[status.to_u8()]);
        }
        self.velocity = [0.0; 6];
        self.acceleration = [0.0; 6];
    }

    fn reflex(&mut self, error_index: usize) {
        self.errors[error_index] = true;
        self.reflex_reason = [false; ERROR_NAMES.len()];
        self.reflex_reason[error_index] = true;
        self.mode = WireRobotMode::Reflex;
        self.end_motion(MoveStatus::ReflexAborted);
    }

    fn reflex_named(&mut self, name: &str) -> bool {
        match ERROR_NAMES.iter().position(|candidate| *candidate == name) {
            Some(index) => {
                self.reflex(index);
                true
            }
            None => false,
        }
    }

    fn handle_request(&mut self, command: u32, command_id: u32, payload: &[u8], peer: SocketAddr) {
        let Some(command) = Command::from_u32(command) else {
            return;
        };
        match command {
            Command::Connect => {
                let version = payload
                    .get(0..2)
                    .map_or(0, |b| u16::from_le_bytes([b[0], b[1]]));
                let udp_port = payload
                    .get(2..4)
                    .map_or(0, |b| u16::from_le_bytes([b[0], b[1]]));
                let status = if version == self.config.server_version {
                    self.client_udp = Some(SocketAddr::new(peer.ip(), udp_port));
                    ConnectStatus::Success
                } else {
                    ConnectStatus::IncompatibleLibraryVersion
                };
                let mut response = vec![status.to_u8()];
                response.extend_from_slice(&self.config.server_version.to_le_bytes());
                self.respond(command, command_id, &response);
            }
            Command::Move => {
                let mode_at = |offset: usize| {
                    payload
                        .get(offset..offset + 4)
                        .map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                };
                let controller = match mode_at(0) {
                    Some(mode) if mode == MoveControllerMode::JointImpedance.to_u32() => {
                        Some(StateControllerMode::JointImpedance)
                    }
                    Some(mode) if mode == MoveControllerMode::CartesianImpedance.to_u32() => {
                        Some(StateControllerMode::CartesianImpedance)
                    }
                    _ => None,
                };
                let cartesian =
                    mode_at(4) == Some(MoveMotionGeneratorMode::CartesianPosition.to_u32());
                let status = if self.user_stop {
                    MoveStatus::CommandRejectedDueToActivatedSafetyFunctions
                } else if self.mode != WireRobotMode::Idle || self.motion.is_some() {
                    MoveStatus::CommandNotPossibleRejected
                } else if !cartesian || controller.is_none() {
                    // Only what the lab uses is emulated: Cartesian pose motions with an
                    // internal controller.
                    MoveStatus::InvalidArgumentRejected
                } else {
                    MoveStatus::MotionStarted
                };
                self.respond(command, command_id, &[status.to_u8()]);
                if let (MoveStatus::MotionStarted, Some(controller)) = (status, controller) {
                    self.motion = Some(Motion {
                        move_command_id: command_id,
                        controller,
                        last_command: None,
                        unbroken: false,
                        first_state_showing_last: 0,
                        missed: 0,
                    });
                    self.reflex_reason = [false; ERROR_NAMES.len()];
                    self.mode = WireRobotMode::Move;
                    self.snapshot.moves_started += 1;
                }
            }
            Command::StopMove => {
                self.end_motion(MoveStatus::Preempted);
                if self.mode == WireRobotMode::Move {
                    self.mode = WireRobotMode::Idle;
                }
                self.snapshot.stop_moves += 1;
                self.respond(command, command_id, &[StopMoveStatus::Success.to_u8()]);
            }
            Command::AutomaticErrorRecovery => {
                let status = if self.user_stop {
                    AutomaticErrorRecoveryStatus::CommandRejectedDueToActivatedSafetyFunctions
                } else {
                    self.errors = [false; ERROR_NAMES.len()];
                    self.mode = WireRobotMode::Idle;
                    self.snapshot.recoveries += 1;
                    AutomaticErrorRecoveryStatus::Success
                };
                self.respond(command, command_id, &[status.to_u8()]);
            }
            Command::GetRobotModel => {
                let mut response = vec![0u8];
                response.extend_from_slice(FR3_LIMITS_URDF.as_bytes());
                self.respond(command, command_id, &response);
            }
            // Setters (collision behaviour, impedances, load, frames) are acknowledged.
            _ => self.respond(command, command_id, &[0]),
        }
    }

    /// Applies the newest robot command of this cycle, or counts a missing one.
    fn apply_command(&mut self, command: Option<RobotCommand>) {
        let Some(mut motion) = self.motion else {
            return;
        };
        let Some(command) = command else {
            motion.missed += 1;
            self.motion = Some(motion);
            if motion.missed >= self.config.missed_commands_for_reflex {
                self.reflex_named("communication_constraints_violation");
            }
            return;
        };
        self.snapshot.commands += 1;
        let mut matrix = [0.0; 16];
        for (out, value) in matrix.iter_mut().zip(command.motion.O_T_EE_c.iter()) {
            *out = value.get();
        }
        let pose = isometry_from_column_major(&matrix);
        let message_id = command.message_id.get();
        let finished = command.motion.motion_generation_finished != 0;
        motion.missed = 0;
        let violation = match motion.last_command {
            None => {
                let offset = (pose.translation.vector - self.commanded.translation.vector).norm();
                let angle = pose.rotation.angle_to(&self.commanded.rotation);
                (offset > START_POSE_TOLERANCE_M || angle > START_POSE_TOLERANCE_RAD)
                    .then_some("cartesian_position_motion_generator_start_pose_invalid")
            }
            Some((last_id, last_pose)) => {
                // The command answers the state with its message id: the ids say how many
                // 1 ms cycles lie between two commands.
                let cycles = message_id.saturating_sub(last_id).max(1);
                let dt_s = cycles as f64 * 1e-3;
                let linear = (pose.translation.vector - last_pose.translation.vector) / dt_s;
                let angular = (pose.rotation * last_pose.rotation.inverse()).scaled_axis() / dt_s;
                let previous_linear =
                    Vector3::new(self.velocity[0], self.velocity[1], self.velocity[2]);
                let previous_angular =
                    Vector3::new(self.velocity[3], self.velocity[4], self.velocity[5]);
                let linear_acceleration = (linear - previous_linear) / dt_s;
                let angular_acceleration = (angular - previous_angular) / dt_s;
                self.velocity = [
                    linear.x, linear.y, linear.z, angular.x, angular.y, angular.z,
                ];
                self.acceleration = [
                    linear_acceleration.x,
                    linear_acceleration.y,
                    linear_acceleration.z,
                    angular_acceleration.x,
                    angular_acceleration.y,
                    angular_acceleration.z,
                ];
                // Across missed cycles the client's filter and rate limiter (which assume one
                // command a millisecond) catch up: the limits are checked only on unbroken
                // runs of commands. The real robot is stricter; see docs/franka.md.
                // A client whose round trip exceeds a cycle computes from a state that does not
                // show its previous command yet (stale), and its rate limiter then repeats
                // poses; such commands are not checked either.
                let fresh = message_id >= motion.first_state_showing_last;
                let checked = cycles == 1 && fresh && motion.unbroken;
                motion.unbroken = cycles == 1 && fresh;
                if checked {
                    if self.snapshot.speeds_m_s.len() >= 100_000 {
                        self.snapshot.speeds_m_s.remove(0);
                    }
                    self.snapshot.speeds_m_s.push(linear.norm());
                    self.snapshot.max_speed_m_s = self.snapshot.max_speed_m_s.max(linear.norm());
                    self.snapshot.max_acceleration_m_s2 = self
                        .snapshot
                        .max_acceleration_m_s2
                        .max(linear_acceleration.norm());
                }
                if !checked {
                    None
                } else if linear.norm() > MAX_TRANSLATIONAL_VELOCITY_M_S * LIMIT_TOLERANCE
                    || angular.norm() > MAX_ROTATIONAL_VELOCITY_RAD_S * LIMIT_TOLERANCE
                {
                    Some("cartesian_motion_generator_velocity_limits_violation")
                } else if linear_acceleration.norm()
                    > MAX_TRANSLATIONAL_ACCELERATION_M_S2 * LIMIT_TOLERANCE
                    || angular_acceleration.norm()
                        > MAX_ROTATIONAL_ACCELERATION_RAD_S2 * LIMIT_TOLERANCE
                {
                    Some("cartesian_motion_generator_acceleration_discontinuity")
                } else {
                    None
                }
            }
        };
        if let Some(name) = violation {
            self.snapshot.last_violation = Some(format!(
                "{name} at message {message_id} (last {:?}): velocity {:?}, acceleration {:?}",
                motion.last_command.map(|(id, _)| id),
                self.velocity,
                self.acceleration
            ));
            self.reflex_named(name);
            return;
        }
        motion.last_command = Some((message_id, pose));
        motion.first_state_showing_last = self.message_id + 1;
        self.commanded = pose;
        self.motion = Some(motion);
        if finished {
            self.end_motion(MoveStatus::Success);
            self.mode = WireRobotMode::Idle;
            self.snapshot.moves_finished += 1;
        }
    }

    fn state(&mut self) -> WireRobotState {
        self.message_id += 1;
        let to_f32 =
            |values: &[f64]| -> Vec<F32> { values.iter().map(|v| F32::new(*v as f32)).collect() };
        let pose = to_f32(&column_major_from_isometry(&self.commanded));
        let flange_from_ee = to_f32(&column_major_from_isometry(&self.config.flange_from_ee));
        let identity = to_f32(&column_major_from_isometry(&Isometry3::identity()));
        let mut state = WireRobotState {
            message_id: self.message_id.into(),
            ..WireRobotState::default()
        };
        for (index, value) in pose.iter().enumerate() {
            state.O_T_EE[index] = *value;
            state.O_T_EE_d[index] = *value;
            state.O_T_EE_c[index] = *value;
            state.F_T_EE[index] = flange_from_ee[index];
            state.F_T_NE[index] = flange_from_ee[index];
            state.NE_T_EE[index] = identity[index];
            state.EE_T_K[index] = identity[index];
        }
        for index in 0..6 {
            state.O_dP_EE_c[index] = F32::new(self.velocity[index] as f32);
            state.O_dP_EE_d[index] = F32::new(self.velocity[index] as f32);
            state.O_ddP_EE_c[index] = F32::new(self.acceleration[index] as f32);
        }
        let (motion_mode, controller_mode) = match &self.motion {
            Some(motion) => (
                StateMotionGeneratorMode::CartesianPosition,
                motion.controller,
            ),
            None => (
                StateMotionGeneratorMode::Idle,
                StateControllerMode::JointImpedance,
            ),
        };
        state.motion_generator_mode = motion_mode.to_u8();
        state.controller_mode = controller_mode.to_u8();
        for index in 0..ERROR_NAMES.len() {
            state.errors[index] = u8::from(self.errors[index]);
            state.reflex_reason[index] = u8::from(self.reflex_reason[index]);
        }
        state.robot_mode = self.mode.to_u8();
        state.control_command_success_rate = F32::new(1.0);
        state
    }

    fn refresh_snapshot(&mut self) {
        self.snapshot.robot_mode = self.mode;
        self.snapshot.base_from_ee = self.commanded;
        self.snapshot.motion_running = self.motion.is_some();
        self.snapshot.errors = ERROR_NAMES
            .iter()
            .zip(self.errors)
            .filter_map(|(name, set)| set.then_some(*name))
            .collect();
    }
}

struct Shared {
    robot: Mutex<Robot>,
    stop: AtomicBool,
}

impl Shared {
    fn robot(&self) -> MutexGuard<'_, Robot> {
        self.robot
            .lock()
            .unwrap_or_else(|poisoned| poisoned.into_inner())
    }
}

/// A running emulated FR3. Dropping it stops its threads.
pub struct FrankaEmulator {
    address: SocketAddr,
    shared: Arc<Shared>,
    threads: Vec<JoinHandle<()>>,
}

impl FrankaEmulator {
    /// Starts the TCP command server and the 1 kHz state stream.
    pub fn start(config: EmulatorConfig) -> std::io::Result<Self> {
        let listener = TcpListener::bind(&config.bind)?;
        listener.set_nonblocking(true)?;
        let address = listener.local_addr()?;
        let udp = UdpSocket::bind(SocketAddr::new(address.ip(), 0))?;
        udp.set_nonblocking(true)?;
        let commanded = config.base_from_ee;
        let shared = Arc::new(Shared {
            robot: Mutex::new(Robot {
                config,
                mode: WireRobotMode::Idle,
                motion: None,
                errors: [false; ERROR_NAMES.len()],
                reflex_reason: [false; ERROR_NAMES.len()],
                user_stop: false,
                commanded,
                velocity: [0.0; 6],
                acceleration: [0.0; 6],
                client_udp: None,
                tcp_writer: None,
                drop_commands: false,
                cut: false,
                message_id: 0,
                snapshot: EmulatorSnapshot {
                    robot_mode: WireRobotMode::Idle,
                    base_from_ee: commanded,
                    motion_running: false,
                    errors: Vec::new(),
                    connections: 0,
                    moves_started: 0,
                    moves_finished: 0,
                    stop_moves: 0,
                    recoveries: 0,
                    commands: 0,
                    motion_states: 0,
                    max_speed_m_s: 0.0,
                    max_acceleration_m_s2: 0.0,
                    last_violation: None,
                    speeds_m_s: Vec::new(),
                },
            }),
            stop: AtomicBool::new(false),
        });
        let tcp_shared = shared.clone();
        let udp_shared = shared.clone();
        let threads = vec![
            std::thread::Builder::new()
                .name("fci-emulator-tcp".into())
                .spawn(move || serve_tcp(&tcp_shared, &listener))?,
            std::thread::Builder::new()
                .name("fci-emulator-udp".into())
                .spawn(move || stream_states(&udp_shared, &udp))?,
        ];
        Ok(Self {
            address,
            shared,
            threads,
        })
    }

    /// `host:port` to give the client (`FrankaConfig::address`).
    pub fn address(&self) -> String {
        self.address.to_string()
    }

    /// The robot's state now.
    pub fn snapshot(&self) -> EmulatorSnapshot {
        let mut robot = self.shared.robot();
        robot.refresh_snapshot();
        robot.snapshot.clone()
    }

    /// Fires a reflex with the error flag `name` (one of [`franka::ERROR_NAMES`], e.g.
    /// `cartesian_reflex`); returns false for an unknown name.
    pub fn inject_reflex(&self, name: &str) -> bool {
        self.shared.robot().reflex_named(name)
    }

    /// Presses or releases the user stop (the external enabling device).
    pub fn set_user_stop(&self, pressed: bool) {
        let mut robot = self.shared.robot();
        robot.user_stop = pressed;
        if pressed {
            robot.end_motion(MoveStatus::EmergencyAborted);
            robot.mode = WireRobotMode::UserStopped;
        } else if robot.mode == WireRobotMode::UserStopped {
            robot.mode = WireRobotMode::Idle;
        }
    }

    /// Discards (or again accepts) the client's robot commands, as a lossy link would.
    pub fn set_dropping_commands(&self, dropping: bool) {
        self.shared.robot().drop_commands = dropping;
    }

    /// Pulls the cable: closes the command connection and stops the state stream for good.
    pub fn cut_connection(&self) {
        let mut robot = self.shared.robot();
        robot.cut = true;
        if let Some(stream) = robot.tcp_writer.take() {
            let _ = stream.shutdown(std::net::Shutdown::Both);
        }
    }
}

impl Drop for FrankaEmulator {
    fn drop(&mut self) {
        self.shared.stop.store(true, Ordering::Release);
        for thread in self.threads.drain(..) {
            let _ = thread.join();
        }
    }
}

fn serve_tcp(shared: &Shared, listener: &TcpListener) {
    while !shared.stop.load(Ordering::Acquire) {
        match listener.accept() {
            Ok((stream, peer)) => {
                if shared.robot().cut {
                    continue;
                }
                serve_connection(shared, stream, peer);
            }
            Err(_) => std::thread::sleep(Duration::from_millis(5)),
        }
    }
}

fn serve_connection(shared: &Shared, mut stream: TcpStream, peer: SocketAddr) {
    let ready = stream.set_nonblocking(false).is_ok()
        && stream
            .set_read_timeout(Some(Duration::from_millis(20)))
            .is_ok();
    let Ok(writer) = stream.try_clone() else {
        return;
    };
    if !ready {
        return;
    }
    {
        let mut robot = shared.robot();
        robot.tcp_writer = Some(writer);
        robot.snapshot.connections += 1;
    }
    let mut buffer: Vec<u8> = Vec::new();
    let mut chunk = [0u8; 4096];
    while !shared.stop.load(Ordering::Acquire) && !shared.robot().cut {
        match stream.read(&mut chunk) {
            Ok(0) => break,
            Ok(read) => buffer.extend_from_slice(&chunk[..read]),
            Err(error)
                if matches!(
                    error.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                ) =>
            {
                continue;
            }
            Err(_) => break,
        }
        while let Some((command, command_id, size)) = HeaderLayout::Robot.decode_header(&buffer) {
            let size = (size as usize).max(ROBOT_HEADER_LEN);
            if buffer.len() < size {
                break;
            }
            let message: Vec<u8> = buffer.drain(..size).collect();
            shared
                .robot()
                .handle_request(command, command_id, &message[ROBOT_HEADER_LEN..], peer);
        }
    }
    let mut robot = shared.robot();
    robot.tcp_writer = None;
    // A client that goes away ends its motion and stops the stream, as the robot does.
    robot.motion = None;
    robot.client_udp = None;
    if robot.mode == WireRobotMode::Move {
        robot.mode = WireRobotMode::Idle;
    }
}

fn stream_states(shared: &Shared, udp: &UdpSocket) {
    const PERIOD: Duration = Duration::from_millis(1);
    let mut next = Instant::now();
    let mut datagram = [0u8; 1024];
    let mut newest: Option<RobotCommand> = None;
    let mut receive = |newest: &mut Option<RobotCommand>| {
        while let Ok((length, _)) = udp.recv_from(&mut datagram) {
            if let Ok(command) = RobotCommand::read_from_bytes(&datagram[..length]) {
                *newest = Some(command);
            }
        }
    };
    while !shared.stop.load(Ordering::Acquire) {
        receive(&mut newest);
        let (sent_id, lockstep) = {
            let mut robot = shared.robot();
            if robot.drop_commands {
                newest = None;
            }
            robot.apply_command(newest.take());
            let mut sent_id = None;
            if let (Some(client), false) = (robot.client_udp, robot.cut) {
                let state = robot.state();
                let _ = udp.send_to(state.as_bytes(), client);
                if robot.motion.is_some() {
                    robot.snapshot.motion_states += 1;
                }
                sent_id = Some(state.message_id.get());
            }
            let lockstep = robot.motion.and(robot.config.lockstep_wait);
            (sent_id, lockstep)
        };
        if let (Some(sent_id), Some(wait)) = (sent_id, lockstep) {
            // Lockstep: give the client up to `wait` to answer this state before the next.
            let deadline = Instant::now() + wait;
            while newest.is_none_or(|command| command.message_id.get() < sent_id)
                && Instant::now() < deadline
            {
                std::thread::sleep(Duration::from_micros(50));
                receive(&mut newest);
            }
        }
        next += PERIOD;
        let now = Instant::now();
        if next > now {
            std::thread::sleep(next - now);
        } else if now - next > Duration::from_millis(20) {
            // Far behind (a loaded test machine): skip the missed cycles instead of bursting.
            next = now;
        }
    }
}
