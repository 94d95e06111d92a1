//! What moves the fingers and the wrist while the hand closes: the PP-Tac policy and the
//! paper's baselines, behind one trait.

use std::sync::Arc;

use nalgebra::{
    Isometry3, Matrix3, Point3, Rotation3, Translation3, UnitQuaternion, Vector2, Vector3,
};
use pptac_devices::{Finger, JointVector, clamp_to_limits};
use pptac_kinematics::{HandJacobians, HandKinematics, HandPose};
use pptac_state::STATE_DIM;

use crate::live_state::{LIVE_STATE_PERIOD_S, LiveStateHistory, PREFIX_FRAMES, state_q_rad};
use crate::types::GraspCommand;

/// The hand at the moment closing starts.
#[derive(Debug, Clone)]
pub struct ClosingStart {
    /// Lab time, s.
    pub time_s: f64,
    /// Joint angles, rad.
    pub q_rad: JointVector,
    /// Wrist pose, world, m.
    pub world_from_wrist: Isometry3<f64>,
}

/// What a closing motion sees at one tick.
#[derive(Debug, Clone)]
pub struct ClosingInput<'a> {
    /// Lab time, s.
    pub time_s: f64,
    /// Time since closing started, s.
    pub elapsed_s: f64,
    /// Measured joint angles, rad.
    pub q_rad: &'a JointVector,
    /// Measured wrist pose, world, m.
    pub world_from_wrist: &'a Isometry3<f64>,
    /// Deformation depth per sensor, mm (`Finger::ALL` order).
    pub deformation_depth_mm: [f64; 4],
    /// Whether each sensor touches.
    pub contact: [bool; 4],
    /// The target deformation depth now (raised on slip), mm.
    pub target_depth_mm: f64,
    /// The live 20 Hz state history (for the policy).
    pub history: &'a LiveStateHistory,
}

/// Moves the hand while it closes. One call is one tick; it must never block.
pub trait ClosingMotion: Send {
    /// Name in trial records, e.g. `force_tracking`.
    fn name(&self) -> &'static str;

    /// Called once when closing starts.
    fn start(&mut self, start: &ClosingStart) -> Result<(), String>;

    /// This tick's joint goals and wrist target (starting from the previous command).
    /// An `Err` aborts the trial with that reason.
    fn tick(&mut self, input: &ClosingInput<'_>, command: &mut GraspCommand) -> Result<(), String>;
}

/// The finger joints of one chain, in the kinematics' order.
fn chain_joints(kinematics: &HandKinematics, finger: Finger) -> [usize; 4] {
    *kinematics.chain(finger)
}

/// Horizontal pinch axis of a pose: unit vector from the thumb's dome towards the mean of the
/// other three, and the starts of each dome centre.
fn pinch_axis(pose: &HandPose) -> (Vector2<f64>, [Point3<f64>; 4]) {
    let centres = pose.dome_centre_world_m;
    let thumb = centres[Finger::Thumb.index()].coords.xy();
    let fingers = [Finger::Index, Finger::Middle, Finger::Ring]
        .iter()
        .map(|f| centres[f.index()].coords.xy())
        .sum::<Vector2<f64>>()
        / 3.0;
    let towards = (fingers - thumb)
        .try_normalize(1e-9)
        .unwrap_or(Vector2::x());
    (towards, centres)
}

fn smoothstep(t: f64) -> f64 {
    let t = t.clamp(0.0, 1.0);
    t * t * (3.0 - 2.0 * t)
}

/// Model-based force tracking (the paper's baseline): each dome follows the nominal pinch
/// path horizontally (thumb and fingers sliding towards each other with a smoothstep) while
/// its height is servoed on its own deformation depth: too shallow moves the dome down, too
/// deep moves it up. The wrist stays where contact left it. Joint goals come from a damped
/// least-squares step on each finger's dome Jacobian.
pub struct ForceTracking {
    kinematics: Arc<HandKinematics>,
    slide_m: f64,
    duration_s: f64,
    /// Dome height change per second per mm of depth error, m/(s mm).
    depth_gain_m_per_s_mm: f64,
    /// Largest dome height speed of the servo, m/s.
    max_height_speed_m_s: f64,
    towards_fingers: Vector2<f64>,
    start_centres: [Point3<f64>; 4],
    height_m: [f64; 4],
    last_time_s: f64,
    pose: HandPose,
    jacobians: HandJacobians,
}

impl ForceTracking {
    /// Force tracking over `duration_s`, each side sliding `slide_m`.
    pub fn new(kinematics: Arc<HandKinematics>, slide_m: f64, duration_s: f64) -> Self {
        Self {
            kinematics,
            slide_m,
            duration_s,
            depth_gain_m_per_s_mm: 0.004,
            max_height_speed_m_s: 0.008,
            towards_fingers: Vector2::x(),
            start_centres: [Point3::origin(); 4],
            height_m: [0.0; 4],
            last_time_s: 0.0,
            pose: HandPose::default(),
            jacobians: HandJacobians::default(),
        }
    }
}

impl ClosingMotion for ForceTracking {
    fn name(&self) -> &'static str {
        "force_tracking"
    }

    fn start(&mut self, start: &ClosingStart) -> Result<(), String> {
        self.kinematics
            .forward(&start.world_from_wrist, &start.q_rad, &mut self.pose);
        let (towards, centres) = pinch_axis(&self.pose);
        self.towards_fingers = towards;
        self.start_centres = centres;
        self.height_m = centres.map(|c| c.z);
        self.last_time_s = start.time_s;
        Ok(())
    }

    fn tick(&mut self, input: &ClosingInput<'_>, command: &mut GraspCommand) -> Result<(), String> {
        let dt = (input.time_s - self.last_time_s).clamp(0.0, 0.1);
        self.last_time_s = input.time_s;
        self.kinematics
            .forward(input.world_from_wrist, input.q_rad, &mut self.pose);
        self.kinematics.jacobians(&self.pose, &mut self.jacobians);
        // Past the nominal duration the path keeps closing at its final speed's tenth, so
        // that a pinch slightly beyond the nominal slide is still reached.
        let progress = smoothstep(input.elapsed_s / self.duration_s)
            + 0.1 * (input.elapsed_s / self.duration_s - 1.0).max(0.0);
        let mut goal = command.joint_goal_rad;
        for finger in Finger::ALL {
            let f = finger.index();
            let error_mm = input.target_depth_mm - input.deformation_depth_mm[f];
            let speed = (self.depth_gain_m_per_s_mm * error_mm)
                .clamp(-self.max_height_speed_m_s, self.max_height_speed_m_s);
            let start = self.start_centres[f];
            // Stay within 15 mm of where contact was made: a dome never chases a cliff.
            self.height_m[f] =
                (self.height_m[f] - speed * dt).clamp(start.z - 0.015, start.z + 0.015);
            let direction = if finger == Finger::Thumb { 1.0 } else { -1.0 };
            let xy =
                start.coords.xy() + self.towards_fingers * (direction * self.slide_m * progress);
            let target = Point3::new(xy.x, xy.y, self.height_m[f]);
            let step = target - self.pose.dome_centre_world_m[f];
            let chain = chain_joints(&self.kinematics, finger);
            let jacobian = &self.jacobians.dome_centre[f];
            let columns: [Vector3<f64>; 4] =
                std::array::from_fn(|k| jacobian.column(chain[k]).into_owned());
            let delta = damped_least_squares(&columns, &step, 0.01);
            for (k, &joint) in chain.iter().enumerate() {
                goal[joint] = input.q_rad[joint] + delta[k].clamp(-0.15, 0.15);
            }
        }
        command.joint_goal_rad = clamp_to_limits(&goal);
        Ok(())
    }
}

/// Force tracking under another motion's wrist: the paper's force-tracking baseline, which
/// follows PP-Tac's wrist trajectory (R and p_wrist from the policy) while every fingertip is
/// under tactile depth control. The wrist motion runs as it would alone, on the same live
/// state, and only its wrist target is kept; the joint goals are [`ForceTracking`]'s, which
/// servo the domes in the world frame from the measured wrist pose, so they follow the wrist
/// wherever it goes.
pub struct ForceTrackingUnderWrist {
    name: &'static str,
    wrist: Box<dyn ClosingMotion>,
    fingers: ForceTracking,
}

impl ForceTrackingUnderWrist {
    /// `fingers` under the wrist of `wrist`, named `name` in trial records.
    pub fn new(name: &'static str, wrist: Box<dyn ClosingMotion>, fingers: ForceTracking) -> Self {
        Self {
            name,
            wrist,
            fingers,
        }
    }
}

impl ClosingMotion for ForceTrackingUnderWrist {
    fn name(&self) -> &'static str {
        self.name
    }

    fn start(&mut self, start: &ClosingStart) -> Result<(), String> {
        self.wrist.start(start)?;
        self.fingers.start(start)
    }

    fn tick(&mut self, input: &ClosingInput<'_>, command: &mut GraspCommand) -> Result<(), String> {
        let mut wrist_command = command.clone();
        self.wrist.tick(input, &mut wrist_command)?;
        self.fingers.tick(input, command)?;
        command.world_from_wrist = wrist_command.world_from_wrist;
        Ok(())
    }
}

/// `J^T (J J^T + lambda^2 I)^-1 step` for a 3 x 4 Jacobian given by its columns.
pub(crate) fn damped_least_squares(
    columns: &[Vector3<f64>; 4],
    step: &Vector3<f64>,
    lambda: f64,
) -> [f64; 4] {
    let mut jjt = Matrix3::identity() * (lambda * lambda);
    for column in columns {
        jjt += column * column.transpose();
    }
    let Some(inverse) = jjt.try_inverse() else {
        return [0.0; 4];
    };
    let y = inverse * step;
    std::array::from_fn(|k| columns[k].dot(&y))
}

/// A motion prediction: the policy's clean future states after the prefix.
#[derive(Debug, Clone)]
pub struct PredictedMotion {
    /// Lab time of the newest prefix state, s; future frame k is at this +
    /// (k + 1) * [`LIVE_STATE_PERIOD_S`].
    pub prefix_time_s: f64,
    /// The future states, 152 numbers each.
    pub future: Vec<[f32; STATE_DIM]>,
}

/// Runs the policy somewhere else (a worker thread): requests return at once, results are
/// polled. This keeps the 10-step denoising off the control loop's thread.
pub trait MotionPredictor: Send {
    /// Asks for a prediction from `prefix` (oldest first) towards `target_depth_mm`
    /// (`Finger::ALL` order). `prefix_time_s` is the newest prefix state's time,
    /// `frame_index` the motion's index of the first future frame. A request made while one
    /// is running replaces the waiting one.
    fn request(
        &mut self,
        prefix: &[[f32; STATE_DIM]; PREFIX_FRAMES],
        prefix_time_s: f64,
        frame_index: u32,
        target_depth_mm: [f32; 4],
    );

    /// The newest finished prediction, if one finished since the last call; an `Err` when
    /// the policy failed (the trial aborts with it).
    fn poll(&mut self) -> Option<Result<PredictedMotion, String>>;
}

/// The PP-Tac policy closing the hand: at every 20 Hz state it asks the predictor for the
/// next five states given the last five and the target depth, and follows the newest
/// prediction between its frames (joint goals from q, the wrist's rotation from R and height
/// from p_wrist; the wrist's x, y stay put, as in the training data).
pub struct PolicyClosing<P: MotionPredictor> {
    name: &'static str,
    predictor: P,
    motion: Option<PredictedMotion>,
    requested_for_s: f64,
    wrist_xy_m: Vector2<f64>,
    execute_frames: u32,
}

/// Frames the policy predicts (20 Hz): its motion is defined this far ahead.
pub const POLICY_HORIZON_FRAMES: u32 = 5;

impl<P: MotionPredictor> PolicyClosing<P> {
    /// A policy closing through `predictor`, named `name` in trial records; it asks for a
    /// new prediction every `execute_frames` state frames (1..=`POLICY_HORIZON_FRAMES`).
    pub fn new(name: &'static str, predictor: P, execute_frames: u32) -> Self {
        Self {
            name,
            predictor,
            motion: None,
            requested_for_s: f64::NEG_INFINITY,
            wrist_xy_m: Vector2::zeros(),
            execute_frames: execute_frames.clamp(1, POLICY_HORIZON_FRAMES),
        }
    }

    /// The frame `k` of the newest prediction interpolated at `time_s`.
    fn interpolated(&self, time_s: f64) -> Option<[f32; STATE_DIM]> {
        let motion = self.motion.as_ref()?;
        let position = (time_s - motion.prefix_time_s) / LIVE_STATE_PERIOD_S - 1.0;
        let last = motion.future.len().checked_sub(1)?;
        let position = position.clamp(0.0, last as f64);
        let low = position.floor() as usize;
        let high = (low + 1).min(last);
        let weight = (position - low as f64) as f32;
        let mut out = motion.future[low];
        for (o, h) in out.iter_mut().zip(&motion.future[high]) {
            *o += (h - *o) * weight;
        }
        Some(out)
    }
}

/// The wrist rotation of a state: Gram-Schmidt on its 6D columns.
fn state_rotation(state: &[f32; STATE_DIM]) -> Option<UnitQuaternion<f64>> {
    let r = &state[pptac_state::WRIST_ROTATION.range()];
    let c0 = Vector3::new(f64::from(r[0]), f64::from(r[1]), f64::from(r[2])).try_normalize(1e-6)?;
    let c1 = Vector3::new(f64::from(r[3]), f64::from(r[4]), f64::from(r[5]));
    let c1 = (c1 - c0 * c0.dot(&c1)).try_normalize(1e-6)?;
    let c2 = c0.cross(&c1);
    let matrix = Matrix3::from_columns(&[c0, c1, c2]);
    Some(UnitQuaternion::from_rotation_matrix(
        &Rotation3::from_matrix_unchecked(matrix),
    ))
}

impl<P: MotionPredictor> ClosingMotion for PolicyClosing<P> {
    fn name(&self) -> &'static str {
        self.name
    }

    fn start(&mut self, start: &ClosingStart) -> Result<(), String> {
        self.motion = None;
        self.requested_for_s = f64::NEG_INFINITY;
        self.wrist_xy_m = start.world_from_wrist.translation.vector.xy();
        Ok(())
    }

    fn tick(&mut self, input: &ClosingInput<'_>, command: &mut GraspCommand) -> Result<(), String> {
        match self.predictor.poll() {
            Some(Ok(motion)) => self.motion = Some(motion),
            Some(Err(reason)) => return Err(format!("policy failed: {reason}")),
            None => {}
        }
        // Half a frame of slack: state times are multiples of the period up to rounding.
        let next_request_s =
            self.requested_for_s + (f64::from(self.execute_frames) - 0.5) * LIVE_STATE_PERIOD_S;
        if let (Some(prefix), Some(time)) = (input.history.prefix(), input.history.last_time_s())
            && time > next_request_s
        {
            self.predictor.request(
                &prefix,
                time,
                input.history.pushed(),
                [input.target_depth_mm as f32; 4],
            );
            self.requested_for_s = time;
        }
        let Some(state) = self.interpolated(input.time_s) else {
            return Ok(());
        };
        command.joint_goal_rad = clamp_to_limits(&state_q_rad(&state));
        let height = f64::from(state[pptac_state::WRIST_HEIGHT.offset]);
        let rotation = state_rotation(&state).unwrap_or(input.world_from_wrist.rotation);
        command.world_from_wrist = Isometry3::from_parts(
            Translation3::new(self.wrist_xy_m.x, self.wrist_xy_m.y, height),
            rotation,
        );
        Ok(())
    }
}

/// Open-loop replay (the paper's baseline): a motion synthesised before the trial for the
/// known terrain, replayed at 20 Hz without looking at the sensors.
pub struct OpenLoopReplay {
    frames: Vec<(JointVector, Isometry3<f64>)>,
}

impl OpenLoopReplay {
    /// Synthesises the nominal pinch from the present pose on `terrain` (the known terrain:
    /// the flat table, or a slope as [`pptac_synth::Terrain::Plane`]) with the given target
    /// depth, using the synthesiser's solver.
    pub fn synthesise(
        kinematics: &HandKinematics,
        (q_rad, world_from_wrist): (&JointVector, &Isometry3<f64>),
        terrain: &pptac_synth::Terrain,
        target_depth_mm: f64,
        slide_m: f64,
    ) -> Self {
        let mut motion = pptac_synth::PinchMotion::from_start(kinematics, *q_rad, world_from_wrist);
        motion.target_depth_m = [target_depth_mm * 1e-3; 4];
        motion.slide_m = slide_m;
        let frames = pptac_synth::synthesize(
            kinematics,
            &motion,
            terrain,
            &pptac_synth::LossWeights::default(),
            &pptac_synth::SolverOptions::default(),
        );
        Self {
            frames: frames
                .into_iter()
                .map(|frame| (frame.q_rad, frame.world_from_wrist))
                .collect(),
        }
    }

    /// The first frame: where the replay starts.
    pub fn first(&self) -> Option<&(JointVector, Isometry3<f64>)> {
        self.frames.first()
    }
}

impl ClosingMotion for OpenLoopReplay {
    fn name(&self) -> &'static str {
        "open_loop"
    }

    fn start(&mut self, _start: &ClosingStart) -> Result<(), String> {
        if self.frames.is_empty() {
            return Err("the synthesised motion has no frames".into());
        }
        Ok(())
    }

    fn tick(&mut self, input: &ClosingInput<'_>, command: &mut GraspCommand) -> Result<(), String> {
        let position = input.elapsed_s / LIVE_STATE_PERIOD_S;
        let last = self.frames.len() - 1;
        let low = (position.floor().max(0.0) as usize).min(last);
        let high = (low + 1).min(last);
        let weight = (position - low as f64).clamp(0.0, 1.0);
        let (q_low, wrist_low) = &self.frames[low];
        let (q_high, wrist_high) = &self.frames[high];
        command.joint_goal_rad =
            std::array::from_fn(|j| q_low[j] + (q_high[j] - q_low[j]) * weight);
        command.world_from_wrist = wrist_low.lerp_slerp(wrist_high, weight);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Answers every request at once with a still motion and counts the requests.
    struct CountingPredictor {
        requests: usize,
        answer: Option<PredictedMotion>,
    }

    impl MotionPredictor for CountingPredictor {
        fn request(
            &mut self,
            prefix: &[[f32; STATE_DIM]; PREFIX_FRAMES],
            prefix_time_s: f64,
            _frame_index: u32,
            _target_depth_mm: [f32; 4],
        ) {
            self.requests += 1;
            self.answer = Some(PredictedMotion {
                prefix_time_s,
                future: vec![prefix[PREFIX_FRAMES - 1]; POLICY_HORIZON_FRAMES as usize],
            });
        }

        fn poll(&mut self) -> Option<Result<PredictedMotion, String>> {
            self.answer.take().map(Ok)
        }
    }

    /// Requests a policy makes over one second of 120 Hz ticks (20 state frames).
    fn requests_in_one_second(execute_frames: u32) -> usize {
        let kinematics = HandKinematics::pptac().unwrap();
        let predictor = CountingPredictor {
            requests: 0,
            answer: None,
        };
        let mut closing = PolicyClosing::new("policy", predictor, execute_frames);
        let q = [0.2; pptac_devices::JOINT_COUNT];
        let wrist = Isometry3::translation(0.3, 0.1, 0.12);
        closing
            .start(&ClosingStart {
                time_s: 0.0,
                q_rad: q,
                world_from_wrist: wrist,
            })
            .unwrap();
        let mut history = LiveStateHistory::new();
        history.anchor_at(&wrist, [0.3, 0.1]);
        let mut command = GraspCommand {
            joint_goal_rad: q,
            world_from_wrist: wrist,
        };
        for tick in 0..120 {
            let time_s = f64::from(tick) / 120.0;
            history.sample(&kinematics, time_s, &q, &wrist, [0.0; 4]);
            let input = ClosingInput {
                time_s,
                elapsed_s: time_s,
                q_rad: &q,
                world_from_wrist: &wrist,
                deformation_depth_mm: [0.0; 4],
                contact: [true; 4],
                target_depth_mm: 1.5,
                history: &history,
            };
            closing.tick(&input, &mut command).unwrap();
        }
        closing.predictor.requests
    }

    #[test]
    fn the_policy_replans_every_execute_frames_state_frames() {
        assert_eq!(requests_in_one_second(1), 20);
        assert_eq!(requests_in_one_second(2), 10);
        assert_eq!(requests_in_one_second(5), 4);
    }

    /// Commands a fixed wrist pose and joint goals of its own.
    struct FixedWrist(Isometry3<f64>);

    impl ClosingMotion for FixedWrist {
        fn name(&self) -> &'static str {
            "fixed_wrist"
        }

        fn start(&mut self, _start: &ClosingStart) -> Result<(), String> {
            Ok(())
        }

        fn tick(
            &mut self,
            _input: &ClosingInput<'_>,
            command: &mut GraspCommand,
        ) -> Result<(), String> {
            command.world_from_wrist = self.0;
            command.joint_goal_rad = [1.0; pptac_devices::JOINT_COUNT];
            Ok(())
        }
    }

    #[test]
    fn force_tracking_under_a_wrist_takes_the_wrist_from_it_and_the_fingers_from_force_tracking() {
        let kinematics = Arc::new(HandKinematics::pptac().unwrap());
        let q = pptac_synth::PinchMotion::nominal(&kinematics).initial_q_rad;
        let wrist = Isometry3::translation(0.3, 0.1, 0.12);
        let moved_wrist = Isometry3::new(Vector3::new(0.3, 0.1, 0.11), Vector3::new(0.0, 0.1, 0.0));
        let start = ClosingStart {
            time_s: 0.0,
            q_rad: q,
            world_from_wrist: wrist,
        };
        let mut alone = ForceTracking::new(kinematics.clone(), 0.025, 5.0);
        let mut under = ForceTrackingUnderWrist::new(
            "under",
            Box::new(FixedWrist(moved_wrist)),
            ForceTracking::new(kinematics, 0.025, 5.0),
        );
        alone.start(&start).unwrap();
        under.start(&start).unwrap();
        let history = LiveStateHistory::new();
        let initial = GraspCommand {
            joint_goal_rad: q,
            world_from_wrist: wrist,
        };
        let (mut from_alone, mut from_under) = (initial.clone(), initial);
        let input = ClosingInput {
            time_s: 0.5,
            elapsed_s: 0.5,
            q_rad: &q,
            world_from_wrist: &wrist,
            deformation_depth_mm: [0.5, 1.0, 1.5, 2.0],
            contact: [true; 4],
            target_depth_mm: 1.5,
            history: &history,
        };
        alone.tick(&input, &mut from_alone).unwrap();
        under.tick(&input, &mut from_under).unwrap();
        assert_eq!(from_under.world_from_wrist, moved_wrist);
        assert_eq!(from_under.joint_goal_rad, from_alone.joint_goal_rad);
        assert_ne!(
            from_under.joint_goal_rad, q,
            "force tracking moved the fingers"
        );
        assert_eq!(under.name(), "under");
    }

    /// Each dome's lowest point above `terrain` at its x, y over the frames of a replay, m.
    fn dome_clearances_m(replay: &OpenLoopReplay, terrain: &pptac_synth::Terrain) -> Vec<[f64; 4]> {
        let kinematics = HandKinematics::pptac().unwrap();
        let mut pose = HandPose::default();
        replay
            .frames
            .iter()
            .map(|(q, wrist)| {
                kinematics.forward(wrist, q, &mut pose);
                Finger::ALL.map(|finger| {
                    let centre = pose.dome_centre_world_m[finger.index()];
                    centre.z
                        - kinematics.dome_radius_m(finger)
                        - terrain.height_m(finger, 0.0, [centre.x, centre.y])
                })
            })
            .collect()
    }

    #[test]
    fn open_loop_planned_on_a_known_slope_keeps_every_dome_on_it() {
        let kinematics = HandKinematics::pptac().unwrap();
        let nominal = pptac_synth::PinchMotion::nominal(&kinematics);
        let wrist = nominal.initial_world_from_wrist();
        let start = (&nominal.initial_q_rad, &wrist);
        let slope = pptac_synth::Terrain::Plane {
            gradient: [10.0_f64.to_radians().tan(), 0.0],
        };
        let on_slope = OpenLoopReplay::synthesise(&kinematics, start, &slope, 1.5, 0.025);
        let on_table = OpenLoopReplay::synthesise(
            &kinematics,
            start,
            &pptac_synth::Terrain::flat(),
            1.5,
            0.025,
        );
        let spread = |clearances: &[f64; 4]| {
            let (low, high) = clearances
                .iter()
                .fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), c| {
                    (l.min(*c), h.max(*c))
                });
            high - low
        };
        // Planned on the slope, the domes keep one clearance above it all along the motion;
        // planned on the table, they keep it above the table and miss the slope by the rise
        // between thumb and fingers.
        for (frame, clearances) in dome_clearances_m(&on_slope, &slope).iter().enumerate() {
            assert!(spread(clearances) < 0.0015, "frame {frame}: {clearances:?}");
        }
        let table_on_slope = dome_clearances_m(&on_table, &slope);
        assert!(
            spread(&table_on_slope[0]) > 0.005,
            "{:?}",
            table_on_slope[0]
        );
    }

    #[test]
    fn damped_least_squares_moves_along_the_step() {
        let columns = [Vector3::x(), Vector3::y(), Vector3::z(), Vector3::zeros()];
        let step = Vector3::new(0.001, -0.002, 0.0005);
        let delta = damped_least_squares(&columns, &step, 1e-6);
        assert!((delta[0] - 0.001).abs() < 1e-9);
        assert!((delta[1] + 0.002).abs() < 1e-9);
        assert!(delta[3].abs() < 1e-12);
    }

    #[test]
    fn state_rotation_round_trips_the_6d_columns() {
        let rotation = UnitQuaternion::from_euler_angles(0.1, -0.2, 0.3);
        let mut state = [0.0f32; STATE_DIM];
        let six = pptac_state::rotation_6d(&rotation.to_rotation_matrix());
        for (out, value) in state[pptac_state::WRIST_ROTATION.range()]
            .iter_mut()
            .zip(six)
        {
            *out = value as f32;
        }
        let back = state_rotation(&state).unwrap();
        assert!(back.angle_to(&rotation) < 1e-6);
    }
}
