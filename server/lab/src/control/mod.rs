//! The control loop: its own OS thread at a fixed rate; devices in, controller, commands out.
//!
//! Nothing here waits on a client: commands arrive on a channel drained without blocking,
//! state leaves through a `watch` channel (readers only ever see the latest), events through
//! a `broadcast` channel (slow readers lose the oldest). The loop is split by concern:
//! [`timing`] (its own period and work time), [`health`] (lost and restored devices),
//! [`trial`] (a grasp trial's life), [`safety`] (e-stop) and [`snapshot`] (what it publishes).

mod health;
mod safety;
mod snapshot;
mod timing;
mod trial;
mod watchdog;

use std::sync::Arc;
use std::sync::mpsc::{Receiver, Sender, TryRecvError};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use nalgebra::Isometry3;
use pptac_devices::{
    Arm, ArmState, Finger, HandBus, HandState, JOINT_COUNT, JointVector, LabClock, LabTime,
    TactileCamera, TactileFrame, WristPose, clamp_to_limits,
};
use pptac_protocol::{LabEvent, LabEventKind};
use tokio::sync::{broadcast, watch};

use crate::hold::{Command, Hold};
use crate::slip_worker::{SlipReadings, SlipWorker};
use crate::tactile::{SensorModel, TactileEstimate, TactilePipeline};
use health::DeviceHealth;
use timing::Timing;

pub use snapshot::Published;
pub use timing::percentile;
pub use trial::{ActiveTrial, TrialFinish};
pub use watchdog::{EmergencyStops, Liveness, LoopHealth};

/// Timing statistics are recomputed every this many ticks.
const TIMING_EVERY: u64 = 12;
/// Share of a period a tick may spend reading cameras (their frames through the tactile
/// pipeline, and a simulated camera's rendering): once past it, the cameras not yet read wait
/// for the next tick, which starts with them. A frame is then a tick late, the tick is on time
/// (not on a stepped clock, where lab time waits for the tick).
const CAMERA_BUDGET_OF_PERIOD: f64 = 0.25;

/// The lab's devices, owned by the loop thread.
pub struct LabDevices {
    /// The four cameras in `Finger::ALL` order.
    pub cameras: Vec<Box<dyn TactileCamera>>,
    /// The hand's motor bus.
    pub hand: Box<dyn HandBus>,
    /// The arm.
    pub arm: Box<dyn Arm>,
    /// Joint goals to hold at start, rad (the sim homes to its ready pose; a real hand holds
    /// where it is).
    pub initial_goal_rad: Option<JointVector>,
    /// The sensor model of each camera at start, in `Finger::ALL` order.
    pub sensor_models: Vec<Option<SensorModel>>,
    /// The slip detector, or why there is none.
    pub slip: Result<SlipWorker, String>,
}

/// A request to the loop.
pub enum LoopCommand {
    /// Torque off, arm stopped, controller idle, at once.
    EStop,
    /// Torque back on holding the present position; arm resumes.
    ReleaseEStop,
    /// New joint goals for the hold controller, rad (clamped to the limits by the loop).
    SetJointGoals(JointVector),
    /// New wrist target for the hold controller, world, metres.
    SetWristTarget(Isometry3<f64>),
    /// New tick rate, Hz.
    SetRate(f64),
    /// Start (`Some`) or stop (`None`) feeding a recorder: every new frame, every tick's state
    /// and every event go to it without blocking (it counts what it has to drop).
    SetRecorder(Option<Arc<pptac_recorder::RecorderHandle>>),
    /// A new sensor model (e.g. an accepted calibration), used from the next frame on. Built
    /// off the loop thread: building one takes ~0.1 s.
    SetSensorModel(Finger, Box<SensorModel>),
    /// Run a grasp trial: the trial's controller replaces the hold controller until its
    /// verdict (the hold controller then keeps the final pose).
    StartTrial(Box<ActiveTrial>),
    /// Abort the running trial, with the reason.
    AbortTrial(String),
    /// Stop the loop thread.
    Shutdown,
}

/// The API's side of the loop.
#[derive(Clone)]
pub struct LoopHandle {
    commands: Sender<LoopCommand>,
    state: watch::Receiver<Arc<Published>>,
    events: broadcast::Sender<LabEvent>,
    health: Arc<LoopHealth>,
}

impl LoopHandle {
    /// Engages the e-stop without waiting for the loop: the devices' emergency stops from
    /// this thread, then the loop's own e-stop at its next tick. Answers the devices whose
    /// emergency stop failed, in words (empty when every one took).
    pub fn emergency_stop(&self) -> Vec<String> {
        let failures = self.health.engage_emergency_stops();
        self.send(LoopCommand::EStop);
        failures
    }

    /// Whether the loop ticks, when it last did, and whether an emergency stop is engaged.
    pub fn liveness(&self) -> Liveness {
        self.health.liveness()
    }

    /// Sends a command; false if the loop has stopped.
    pub fn send(&self, command: LoopCommand) -> bool {
        self.commands.send(command).is_ok()
    }

    /// The latest published state.
    pub fn latest(&self) -> Arc<Published> {
        self.state.borrow().clone()
    }

    /// A receiver that wakes on every new state.
    pub fn subscribe_state(&self) -> watch::Receiver<Arc<Published>> {
        self.state.clone()
    }

    /// A receiver of lab events.
    pub fn subscribe_events(&self) -> broadcast::Receiver<LabEvent> {
        self.events.subscribe()
    }

    /// Publishes an event that did not come from the loop (e.g. a config change).
    pub fn publish_event(&self, event: LabEvent) {
        // No subscriber is fine: nobody is listening.
        let _ = self.events.send(event);
    }
}

/// Starts the loop thread and its watchdog, which engages the emergency stops when a tick is
/// `watchdog_bound` late.
pub fn spawn(
    devices: LabDevices,
    clock: Arc<LabClock>,
    rate_hz: f64,
    watchdog_bound: Duration,
) -> std::io::Result<(LoopHandle, JoinHandle<()>)> {
    let (commands, command_receiver) = std::sync::mpsc::channel();
    let (events, _) = broadcast::channel(256);
    let stops = EmergencyStops::new(devices.hand.emergency_stop(), devices.arm.emergency_stop());
    let health = Arc::new(LoopHealth::new(
        stops,
        Duration::from_secs_f64(1.0 / rate_hz),
    ));
    let control_loop = ControlLoop::new(
        devices,
        clock.clone(),
        rate_hz,
        command_receiver,
        events.clone(),
        health.clone(),
    );
    let initial = control_loop.publish_snapshot();
    let (state_sender, state) = watch::channel(initial);
    let thread = std::thread::Builder::new()
        .name("pptac-control".to_owned())
        .spawn(move || {
            crate::realtime::use_realtime_priority(crate::realtime::ThreadRole::ControlLoop);
            control_loop.run(state_sender);
        })?;
    watchdog::spawn_watchdog(
        health.clone(),
        watchdog_bound,
        commands.clone(),
        events.clone(),
        clock,
    )?;
    Ok((
        LoopHandle {
            commands,
            state,
            events,
            health,
        },
        thread,
    ))
}

struct ControlLoop {
    devices: LabDevices,
    clock: Arc<LabClock>,
    rate_hz: f64,
    commands: Receiver<LoopCommand>,
    events: broadcast::Sender<LabEvent>,
    health: Arc<LoopHealth>,
    hand_health: DeviceHealth,
    arm_health: DeviceHealth,
    camera_health: Vec<DeviceHealth>,
    pipelines: Vec<TactilePipeline>,
    tactile: [TactileEstimate; 4],
    frames: [Option<TactileFrame>; 4],
    frame_times: [std::collections::VecDeque<f64>; 4],
    hand: HandState,
    arm: ArmState,
    hold: Hold,
    command: Command,
    goal_sent_rad: JointVector,
    estop: bool,
    tick: u64,
    timing: Timing,
    recorder: Option<Arc<pptac_recorder::RecorderHandle>>,
    trial: Option<trial::RunningTrial>,
    /// Latest slip probability per sensor and whether each slips now.
    slip: SlipReadings,
    /// Each pipeline's no-contact reference as last copied, and the version copied.
    references: [Option<TactileFrame>; 4],
    reference_versions: [Option<u64>; 4],
    /// The camera the next tick reads first (the first one a tick over its camera budget
    /// left unread).
    first_camera: usize,
}

impl ControlLoop {
    fn new(
        mut devices: LabDevices,
        clock: Arc<LabClock>,
        rate_hz: f64,
        commands: Receiver<LoopCommand>,
        events: broadcast::Sender<LabEvent>,
        health: Arc<LoopHealth>,
    ) -> Self {
        let mut hand_health = DeviceHealth::new("hand".to_owned(), devices.hand.info());
        let mut arm_health = DeviceHealth::new("arm".to_owned(), devices.arm.info());
        let camera_health = devices
            .cameras
            .iter()
            .map(|camera| DeviceHealth::new(format!("camera:{}", camera.sensor()), camera.info()))
            .collect();
        let (hand, _) = hand_health.record(devices.hand.read_state(), 0.0);
        let hand = hand.unwrap_or(HandState {
            position_rad: [0.0; JOINT_COUNT],
            velocity_rad_s: [0.0; JOINT_COUNT],
            current_ma: [0.0; JOINT_COUNT],
            hardware_error: [0; JOINT_COUNT],
            torque_enabled: false,
        });
        let (arm, _) = arm_health.record(devices.arm.read_state(), 0.0);
        let arm = arm.unwrap_or_else(|| {
            let identity = WristPose {
                world_from_wrist: Isometry3::identity(),
            };
            ArmState {
                wrist: identity,
                commanded: identity,
                faults: Vec::new(),
                stopped: true,
            }
        });
        let mut models = std::mem::take(&mut devices.sensor_models);
        models.resize_with(4, || None);
        let mut pipelines: Vec<TactilePipeline> =
            models.into_iter().map(TactilePipeline::new).collect();
        for (camera, pipeline) in devices.cameras.iter().zip(pipelines.iter_mut()) {
            let Some(reference) = camera.no_contact_reference() else {
                continue;
            };
            if let Err(error) = pipeline.use_reference(&reference.pixels) {
                tracing::warn!(
                    "camera {}: the camera's reference does not fit its model ({error}); \
                     taking the first frame instead",
                    camera.sensor()
                );
                continue;
            }
            if let Ok(slip) = &mut devices.slip {
                slip.set_reference(&reference);
            }
        }
        let initial_goal =
            clamp_to_limits(&devices.initial_goal_rad.take().unwrap_or(hand.position_rad));
        let command = Command {
            joint_goal_rad: initial_goal,
            world_from_wrist_target: arm.commanded.world_from_wrist,
        };
        Self {
            devices,
            clock,
            rate_hz,
            commands,
            events,
            health,
            hand_health,
            arm_health,
            camera_health,
            pipelines,
            tactile: [TactileEstimate::default(); 4],
            frames: [None, None, None, None],
            frame_times: Default::default(),
            hand,
            arm,
            hold: Hold::default(),
            goal_sent_rad: command.joint_goal_rad,
            command,
            // A hand that comes up without torque (a real one does) starts under e-stop: it
            // moves only once someone releases it.
            estop: !hand.torque_enabled,
            tick: 0,
            timing: Timing::new(),
            recorder: None,
            trial: None,
            slip: SlipReadings::default(),
            references: Default::default(),
            reference_versions: [None; 4],
            first_camera: 0,
        }
        .with_references_copied()
    }

    /// Copies the pipelines' references that changed since the last copy (rarely: at the
    /// first frame and when a calibration is accepted).
    fn with_references_copied(mut self) -> Self {
        self.copy_references(self.clock.now());
        self
    }

    fn copy_references(&mut self, now: LabTime) {
        for (index, pipeline) in self.pipelines.iter().enumerate() {
            let version = pipeline.reference_version();
            if self.reference_versions[index] == Some(version) {
                continue;
            }
            self.reference_versions[index] = Some(version);
            self.references[index] =
                pipeline
                    .reference()
                    .map(|(width, height, pixels)| TactileFrame {
                        sensor: Finger::ALL[index],
                        sequence: self.frames[index].as_ref().map_or(0, |f| f.sequence),
                        captured_at: now,
                        width,
                        height,
                        pixels: pixels.into(),
                    });
        }
    }

    fn run(mut self, state: watch::Sender<Arc<Published>>) {
        let mut period = Duration::from_secs_f64(1.0 / self.rate_hz);
        let mut deadline = Instant::now();
        let mut previous_start: Option<Instant> = None;
        loop {
            if self.clock.is_stepped() {
                self.clock.advance(period.as_nanos() as u64);
            } else {
                let now = Instant::now();
                if deadline > now {
                    std::thread::sleep(deadline - now);
                } else if now - deadline > period {
                    // Too late for the missed ticks: skip them rather than run them back to back.
                    deadline = now;
                }
            }
            let start = Instant::now();
            match self.drain_commands() {
                Flow::Stop => return,
                Flow::NewRate(rate_hz) => {
                    self.rate_hz = rate_hz;
                    period = Duration::from_secs_f64(1.0 / rate_hz);
                    self.health.set_period(period);
                }
                Flow::Continue => {}
            }
            // A panic inside a tick leaves the loop's state unknown: stop the hardware from
            // here and end the loop, rather than tick on with it.
            let ticked = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                self.tick_once();
            }));
            if let Err(panic) = ticked {
                self.fail(&panic);
                return;
            }
            self.tick += 1;
            if self.tick.is_multiple_of(TIMING_EVERY) {
                self.timing.summarise(self.rate_hz, self.tick);
            }
            // A watch send never waits for readers; it fails only when all have gone.
            let _ = state.send(self.publish_snapshot());
            let end = Instant::now();
            if let Some(previous) = previous_start {
                self.timing.record(
                    (start - previous).as_secs_f64(),
                    (end - start).as_secs_f64(),
                    period.as_secs_f64(),
                );
            }
            previous_start = Some(start);
            deadline += period;
            self.health.beat();
        }
    }

    /// After a panic: emergency stops, a `loop_failed` event, and the loop marked failed.
    fn fail(&self, panic: &Box<dyn std::any::Any + Send>) {
        let what = panic
            .downcast_ref::<&str>()
            .map(|text| (*text).to_owned())
            .or_else(|| panic.downcast_ref::<String>().cloned())
            .unwrap_or_else(|| "a panic".to_owned());
        let failures = self.health.engage_emergency_stops();
        self.health.set_failed();
        tracing::error!("the control loop failed: {what}; emergency stop engaged");
        let _ = self.events.send(LabEvent {
            time_s: self.clock.now().as_secs_f64(),
            kind: LabEventKind::LoopFailed,
            detail: format!(
                "control loop failed ({what}): emergency stop engaged{}",
                if failures.is_empty() {
                    String::new()
                } else {
                    format!(" (failed: {})", failures.join("; "))
                }
            ),
            data: None,
        });
    }

    fn drain_commands(&mut self) -> Flow {
        let mut flow = Flow::Continue;
        loop {
            match self.commands.try_recv() {
                Ok(LoopCommand::Shutdown) | Err(TryRecvError::Disconnected) => {
                    self.health.set_failed();
                    return Flow::Stop;
                }
                Ok(LoopCommand::EStop) => self.engage_estop(),
                Ok(LoopCommand::ReleaseEStop) => self.release_estop(),
                Ok(LoopCommand::SetJointGoals(goal)) => self.hold.set_joint_goals(goal),
                Ok(LoopCommand::SetWristTarget(target)) => self.hold.set_wrist_target(target),
                Ok(LoopCommand::SetRate(rate_hz)) => flow = Flow::NewRate(rate_hz),
                Ok(LoopCommand::SetRecorder(recorder)) => self.recorder = recorder,
                Ok(LoopCommand::SetSensorModel(sensor, model)) => {
                    self.pipelines[sensor.index()].set_model(*model)
                }
                Ok(LoopCommand::StartTrial(active)) => self.start_trial(active),
                Ok(LoopCommand::AbortTrial(reason)) => self.abort_trial(&reason),
                Err(TryRecvError::Empty) => return flow,
            }
        }
    }

    fn emit(&self, event: Option<LabEvent>) {
        if let Some(event) = event {
            if let Some(recorder) = &self.recorder {
                recorder.push_event(
                    LabTime::from_secs_f64(event.time_s),
                    event.kind.as_str(),
                    &event.detail,
                );
            }
            let _ = self.events.send(event);
        }
    }

    /// One tick: read every device, run the trial or the hold mode, command the devices.
    fn tick_once(&mut self) {
        let now = Instant::now();
        let now_lab = self.clock.now();
        let time_s = now_lab.as_secs_f64();
        self.read_cameras(now, time_s);
        self.read_hand_and_arm(now, time_s);
        self.copy_references(now_lab);
        self.update_slip(time_s);
        self.record_state(now_lab);
        if self.estop {
            return;
        }
        if self.trial.is_some() {
            self.tick_trial(time_s);
        } else {
            self.hold.tick(&mut self.command);
        }
        self.send_commands(time_s);
    }

    /// Takes each camera's newest frame through its tactile pipeline, to the slip worker and
    /// to the recorder.
    fn read_cameras(&mut self, now: Instant, time_s: f64) {
        let budget = Duration::from_secs_f64(CAMERA_BUDGET_OF_PERIOD / self.rate_hz);
        let count = self.devices.cameras.len();
        let first = self.first_camera % count.max(1);
        self.first_camera = first;
        for index in (first..count).chain(0..first) {
            // On a stepped clock lab time waits for the tick: no frame is ever late.
            if index != first && !self.clock.is_stepped() && now.elapsed() > budget {
                self.first_camera = index;
                break;
            }
            let camera = &mut self.devices.cameras[index];
            if !self.camera_health[index].should_try(now) {
                continue;
            }
            let (frame, event) = self.camera_health[index].record(camera.latest_frame(), time_s);
            if let Some(event) = event {
                let _ = self.events.send(event);
            }
            let Some(Some(frame)) = frame else {
                continue;
            };
            self.tactile[index] = self.pipelines[index].process(&frame);
            if let Ok(slip) = &mut self.devices.slip {
                slip.post(&frame, self.tactile[index].contact);
            }
            let times = &mut self.frame_times[index];
            times.push_back(frame.captured_at.as_secs_f64());
            while times.front().is_some_and(|&first| first < time_s - 1.0) {
                times.pop_front();
            }
            if let Some(recorder) = &self.recorder {
                recorder.push_frame(&frame);
            }
            self.frames[index] = Some(frame);
        }
    }

    fn read_hand_and_arm(&mut self, now: Instant, time_s: f64) {
        if self.hand_health.should_try(now) {
            let (hand, event) = self
                .hand_health
                .record(self.devices.hand.read_state(), time_s);
            self.emit(event);
            if let Some(hand) = hand {
                self.hand = hand;
            }
        }
        if self.arm_health.should_try(now) {
            let (arm, event) = self
                .arm_health
                .record(self.devices.arm.read_state(), time_s);
            self.emit(event);
            if let Some(arm) = arm {
                self.arm = arm;
            }
        }
    }

    /// Sends this tick's joint goals (clamped to the limits) and, when it changed, the wrist
    /// target.
    fn send_commands(&mut self, time_s: f64) {
        let goal = clamp_to_limits(&self.command.joint_goal_rad);
        self.command.joint_goal_rad = goal;
        if self.hand_health.is_ok() {
            let write = self.devices.hand.write_goal_positions(&goal);
            let (written, event) = self.hand_health.record(write, time_s);
            self.emit(event);
            if written.is_some() {
                self.goal_sent_rad = goal;
            }
        }
        if self.arm_health.is_ok()
            && self.arm.commanded.world_from_wrist != self.command.world_from_wrist_target
        {
            let target = WristPose {
                world_from_wrist: self.command.world_from_wrist_target,
            };
            let (_, event) = self
                .arm_health
                .record(self.devices.arm.command_wrist_pose(&target), time_s);
            self.emit(event);
        }
    }

    /// Picks up the slip worker's newest decisions; a sensor that starts slipping is an
    /// event (`slip`, with the sensor and P_slip).
    fn update_slip(&mut self, time_s: f64) {
        let polled = match &mut self.devices.slip {
            Ok(worker) => worker.poll(),
            Err(_) => return,
        };
        let decisions = match polled {
            Ok(decisions) => decisions,
            Err(reason) => {
                self.devices.slip = Err(reason.clone());
                self.slip = SlipReadings::default();
                self.emit(Some(LabEvent {
                    time_s,
                    kind: LabEventKind::SlipUnavailable,
                    detail: format!("slip detection stopped: {reason}"),
                    data: None,
                }));
                return;
            }
        };
        let contact = self.tactile.map(|estimate| estimate.contact);
        for decision in self.slip.update(decisions, contact) {
            self.emit(Some(LabEvent {
                time_s,
                kind: LabEventKind::Slip,
                detail: format!(
                    "slip on {} (P_slip {:.2})",
                    decision.sensor, decision.p_slip
                ),
                data: Some(serde_json::json!({
                    "sensor": decision.sensor.name(),
                    "p_slip": decision.p_slip,
                    "time_s": time_s,
                })),
            }));
        }
    }
}

enum Flow {
    Continue,
    NewRate(f64),
    Stop,
}
