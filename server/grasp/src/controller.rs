//! The grasp state machine.

use std::sync::Arc;

use nalgebra::{Isometry3, Point3, Translation3, Unit, Vector3};
use pptac_devices::{Finger, JointVector, clamp_to_limits};
use pptac_kinematics::{HandJacobians, HandKinematics, HandPose};

use crate::closing::{ClosingInput, ClosingMotion, ClosingStart, damped_least_squares};
use crate::contact::{contact_point_world_m, rotate_about_point, rotation_direction};
use crate::live_state::LiveStateHistory;
use crate::settings::GraspSettings;
use crate::types::{GraspCommand, GraspEvent, GraspObservation, Phase, Verdict};

/// How long an open-loop replay takes to reach its first frame before closing, s.
const MOVE_TO_START_S: f64 = 1.5;

/// What every phase of one tick needs.
struct Tick {
    /// Lab time, s.
    now: f64,
    /// Time in the present phase, s.
    in_phase_s: f64,
    /// Time since the previous tick, s.
    dt_s: f64,
    /// Which sensors touch (depth above the contact threshold).
    touching: [bool; 4],
}

/// One grasp trial.
pub struct GraspController {
    settings: GraspSettings,
    kinematics: Arc<HandKinematics>,
    closing: Box<dyn ClosingMotion>,
    /// Where the closing motion starts (open-loop replay: its first frame).
    start_pose: Option<(JointVector, Isometry3<f64>)>,
    establish_contact: bool,
    training_wrist_xy_m: [f64; 2],
    phase: Phase,
    phase_started_s: f64,
    started_s: Option<f64>,
    target_depth_mm: f64,
    last_raise_s: f64,
    contacts: Vec<Finger>,
    pivot_world_m: Vec<Point3<f64>>,
    rotated_rad: f64,
    descended_m: f64,
    few_contacts_since_s: Option<f64>,
    last_tick_s: Option<f64>,
    lift_start_z_m: f64,
    history: LiveStateHistory,
    pose: HandPose,
    jacobians: HandJacobians,
    slip_count: u32,
    verdict: Option<Verdict>,
    events: Vec<GraspEvent>,
}

impl GraspController {
    /// A trial with `settings`, closing with `closing`. `start_pose` (joints, wrist) is where
    /// closing must start when contact is not established first (open-loop replay);
    /// `training_wrist_xy_m` is the policy's training frame (see [`LiveStateHistory`]).
    pub fn new(
        settings: GraspSettings,
        kinematics: Arc<HandKinematics>,
        closing: Box<dyn ClosingMotion>,
        establish_contact: bool,
        start_pose: Option<(JointVector, Isometry3<f64>)>,
        training_wrist_xy_m: [f64; 2],
    ) -> Self {
        let target_depth_mm = settings.target_depth_mm;
        Self {
            settings,
            kinematics,
            closing,
            start_pose,
            establish_contact,
            training_wrist_xy_m,
            phase: Phase::Approach,
            phase_started_s: 0.0,
            started_s: None,
            target_depth_mm,
            last_raise_s: f64::NEG_INFINITY,
            contacts: Vec::new(),
            pivot_world_m: Vec::new(),
            rotated_rad: 0.0,
            descended_m: 0.0,
            few_contacts_since_s: None,
            last_tick_s: None,
            lift_start_z_m: 0.0,
            history: LiveStateHistory::new(),
            pose: HandPose::default(),
            jacobians: HandJacobians::default(),
            slip_count: 0,
            verdict: None,
            events: Vec::new(),
        }
    }

    /// The current phase.
    pub fn phase(&self) -> &Phase {
        &self.phase
    }

    /// The target deformation depth now, mm.
    pub fn target_depth_mm(&self) -> f64 {
        self.target_depth_mm
    }

    /// Slip events responded to so far.
    pub fn slip_count(&self) -> u32 {
        self.slip_count
    }

    /// The verdict, once the trial ended.
    pub fn verdict(&self) -> Option<&Verdict> {
        self.verdict.as_ref()
    }

    /// The closing motion's name.
    pub fn closing_name(&self) -> &'static str {
        self.closing.name()
    }

    /// Events since the last call, oldest first.
    pub fn take_events(&mut self) -> Vec<GraspEvent> {
        std::mem::take(&mut self.events)
    }

    /// Ends the trial at once (e-stop, a user's abort): the command is left as it is, the
    /// verdict says why.
    pub fn abort(&mut self, time_s: f64, reason: impl Into<String>) {
        if self.verdict.is_none() {
            self.finish(time_s, false, true, reason.into());
        }
    }

    fn enter(&mut self, phase: Phase, time_s: f64) {
        let from = self.phase.name();
        self.phase = phase;
        self.phase_started_s = time_s;
        self.events.push(GraspEvent::Phase {
            time_s,
            from,
            to: self.phase.name(),
        });
    }

    fn finish(&mut self, time_s: f64, success: bool, aborted: bool, reason: String) {
        let verdict = Verdict {
            success,
            aborted,
            reason,
        };
        self.verdict = Some(verdict.clone());
        self.enter(Phase::Done, time_s);
        self.events.push(GraspEvent::Verdict { time_s, verdict });
    }

    fn touching(&self, observation: &GraspObservation<'_>) -> [bool; 4] {
        observation
            .deformation_depth_mm
            .map(|depth| depth > self.settings.contact_depth_mm)
    }

    /// Runs one tick: updates the phase and writes this tick's command.
    pub fn tick(&mut self, observation: &GraspObservation<'_>, command: &mut GraspCommand) {
        let now = observation.time_s;
        let started = *self.started_s.get_or_insert(now);
        if self.verdict.is_some() {
            return;
        }
        if now - started > self.settings.timeout_s {
            let reason = format!(
                "timeout: {:.0} s in phase {}",
                self.settings.timeout_s,
                self.phase.name()
            );
            self.abort(now, reason);
            return;
        }
        self.kinematics.forward(
            observation.world_from_wrist,
            observation.q_rad,
            &mut self.pose,
        );
        self.history.sample(
            &self.kinematics,
            now,
            observation.q_rad,
            observation.world_from_wrist,
            observation.deformation_depth_mm,
        );
        // The loop's rate can change: steps follow the measured tick period.
        let dt_s = self
            .last_tick_s
            .map_or(1.0 / 120.0, |last| (now - last).clamp(1e-4, 0.05));
        self.last_tick_s = Some(now);
        let tick = Tick {
            now,
            in_phase_s: now - self.phase_started_s,
            dt_s,
            touching: self.touching(observation),
        };
        match self.phase {
            Phase::Approach => self.approach(&tick, command),
            Phase::MoveToStart => self.move_to_start(observation, &tick, command),
            Phase::Descend => self.descend(&tick, command),
            Phase::RotateAboutContact | Phase::RotateAboutAxis => self.rotate(&tick, command),
            Phase::Press => self.press(observation, &tick, command),
            Phase::Close => self.close(observation, &tick, command),
            Phase::Pinch => self.pinch(&tick, command),
            Phase::Squeeze => self.squeeze(observation, &tick, command),
            Phase::Lift => self.lift(observation, &tick, command),
            Phase::Hold => self.hold(&tick),
            Phase::Done => {}
        }
    }

    fn approach(&mut self, tick: &Tick, command: &mut GraspCommand) {
        if let Some(q) = self.settings.pregrasp_q_rad {
            command.joint_goal_rad = clamp_to_limits(&q);
        }
        if tick.in_phase_s >= self.settings.approach_s {
            if self.establish_contact {
                self.enter(Phase::Descend, tick.now);
            } else {
                self.enter(Phase::MoveToStart, tick.now);
            }
        }
    }

    fn move_to_start(
        &mut self,
        observation: &GraspObservation<'_>,
        tick: &Tick,
        command: &mut GraspCommand,
    ) {
        if let Some((q, wrist)) = &self.start_pose {
            command.joint_goal_rad = clamp_to_limits(q);
            command.world_from_wrist = *wrist;
        }
        if tick.in_phase_s >= MOVE_TO_START_S {
            self.start_closing(observation, command);
        }
    }

    fn descend(&mut self, tick: &Tick, command: &mut GraspCommand) {
        let now = tick.now;
        self.note_new_contacts(now, &tick.touching);
        if !self.contacts.is_empty() {
            self.pivot_world_m = vec![self.contact_point(self.contacts[0])];
            self.rotated_rad = 0.0;
            if self.contacts.len() >= 3 {
                self.enter(Phase::Press, now);
            } else if self.contacts.len() == 2 {
                self.pivot_world_m
                    .push(self.contact_point(self.contacts[1]));
                self.enter(Phase::RotateAboutAxis, now);
            } else {
                self.enter(Phase::RotateAboutContact, now);
            }
            return;
        }
        let step = self.settings.descend_speed_m_s * tick.dt_s;
        self.descended_m += step;
        if self.descended_m > self.settings.max_descent_m {
            let reason = format!(
                "no contact: no fingertip touched after {:.0} mm of descent",
                self.settings.max_descent_m * 1e3
            );
            self.abort(now, reason);
            return;
        }
        command.world_from_wrist = Translation3::new(0.0, 0.0, -step) * command.world_from_wrist;
    }

    /// About the first contact until a second touches, then about the line through both
    /// until a third does.
    fn rotate(&mut self, tick: &Tick, command: &mut GraspCommand) {
        let now = tick.now;
        self.note_new_contacts(now, &tick.touching);
        let wanted = if self.phase == Phase::RotateAboutContact {
            2
        } else {
            3
        };
        if self.contacts.len() >= 3 {
            self.enter(Phase::Press, now);
            return;
        }
        if self.contacts.len() >= wanted {
            self.pivot_world_m
                .push(self.contact_point(self.contacts[self.pivot_world_m.len()]));
            self.rotated_rad = 0.0;
            self.enter(Phase::RotateAboutAxis, now);
            return;
        }
        let Some(axis) = self.rotation_axis() else {
            let touching: Vec<&str> = self.contacts.iter().map(|f| f.name()).collect();
            let reason = format!(
                "no rotation axis: every free fingertip is straight above the contact or on the line through the contacts ({})",
                touching.join(", ")
            );
            self.abort(now, reason);
            return;
        };
        let angle = self.settings.rotate_speed_rad_s * tick.dt_s;
        self.rotated_rad += angle;
        if self.rotated_rad > self.settings.max_rotation_rad {
            let reason = format!(
                "only {} contacts after turning {:.0} deg",
                self.contacts.len(),
                self.settings.max_rotation_rad.to_degrees()
            );
            self.abort(now, reason);
            return;
        }
        let pivot = self.pivot_world_m[0];
        command.world_from_wrist =
            rotate_about_point(&command.world_from_wrist, &pivot, &axis, angle);
    }

    /// Down at the press speed until the touching domes' mean depth reaches the target.
    fn press(
        &mut self,
        observation: &GraspObservation<'_>,
        tick: &Tick,
        command: &mut GraspCommand,
    ) {
        let (sum_mm, count, deepest_mm) = observation
            .deformation_depth_mm
            .iter()
            .zip(tick.touching)
            .filter(|&(_, touches)| touches)
            .fold(
                (0.0, 0u32, 0.0_f64),
                |(sum, count, deepest), (&depth, _)| (sum + depth, count + 1, deepest.max(depth)),
            );
        let mean_mm = sum_mm / f64::from(count.max(1));
        let step = self.settings.press_speed_m_s * tick.dt_s;
        if mean_mm >= self.target_depth_mm
            || deepest_mm >= self.settings.max_target_depth_mm
            || step <= 0.0
            || tick.in_phase_s * self.settings.press_speed_m_s >= self.settings.max_press_m
        {
            self.start_closing(observation, command);
            return;
        }
        command.world_from_wrist = Translation3::new(0.0, 0.0, -step) * command.world_from_wrist;
    }

    fn close(
        &mut self,
        observation: &GraspObservation<'_>,
        tick: &Tick,
        command: &mut GraspCommand,
    ) {
        let now = tick.now;
        self.respond_to_slip(observation);
        let contacts = tick.touching.iter().filter(|&&t| t).count();
        if contacts < 2 {
            let since = *self.few_contacts_since_s.get_or_insert(now);
            if now - since > self.settings.lost_contact_s {
                self.abort(
                    now,
                    format!("lost contact while closing: {contacts} sensors touching"),
                );
                return;
            }
        } else {
            self.few_contacts_since_s = None;
        }
        let input = ClosingInput {
            time_s: now,
            elapsed_s: tick.in_phase_s,
            q_rad: observation.q_rad,
            world_from_wrist: observation.world_from_wrist,
            deformation_depth_mm: observation.deformation_depth_mm,
            contact: tick.touching,
            target_depth_mm: self.target_depth_mm,
            history: &self.history,
        };
        if let Err(reason) = self.closing.tick(&input, command) {
            self.abort(now, reason);
            return;
        }
        if tick.in_phase_s >= self.settings.close_duration_s {
            self.enter(Phase::Pinch, now);
        }
    }

    fn pinch(&mut self, tick: &Tick, command: &mut GraspCommand) {
        if self.pinched(&tick.touching) {
            self.enter(Phase::Squeeze, tick.now);
        } else if tick.in_phase_s > self.settings.pinch_timeout_s {
            self.finish(
                tick.now,
                false,
                false,
                "no pinch: thumb and fingers met without feeling the sheet between them".into(),
            );
            return;
        }
        self.close_pinch(command, tick.dt_s, 0.0);
    }

    fn squeeze(
        &mut self,
        observation: &GraspObservation<'_>,
        tick: &Tick,
        command: &mut GraspCommand,
    ) {
        self.close_pinch(command, tick.dt_s, self.settings.squeeze_mm * 1e-3);
        if tick.in_phase_s >= self.settings.squeeze_s {
            self.lift_start_z_m = observation.world_from_wrist.translation.vector.z;
            self.enter(Phase::Lift, tick.now);
        }
    }

    fn lift(
        &mut self,
        observation: &GraspObservation<'_>,
        tick: &Tick,
        command: &mut GraspCommand,
    ) {
        let risen = observation.world_from_wrist.translation.vector.z - self.lift_start_z_m;
        if risen >= self.settings.lift_height_m - 1e-4 {
            self.enter(Phase::Hold, tick.now);
            return;
        }
        let step = self.settings.lift_speed_m_s * tick.dt_s;
        let commanded = command.world_from_wrist.translation.vector.z;
        let top = self.lift_start_z_m + self.settings.lift_height_m;
        command.world_from_wrist.translation.vector.z = (commanded + step).min(top);
    }

    /// Holds at the top, then judges: held when the thumb and a finger still feel the sheet.
    fn hold(&mut self, tick: &Tick) {
        if tick.in_phase_s < self.settings.hold_s {
            return;
        }
        let touching = &tick.touching;
        let thumb = touching[Finger::Thumb.index()];
        let finger = [Finger::Index, Finger::Middle, Finger::Ring]
            .iter()
            .any(|f| touching[f.index()]);
        if thumb && finger {
            self.finish(
                tick.now,
                true,
                false,
                "held: thumb and a finger still feel the sheet after the lift".into(),
            );
        } else {
            self.finish(
                tick.now,
                false,
                false,
                "dropped: contact lost during the lift".into(),
            );
        }
    }

    fn note_new_contacts(&mut self, now: f64, touching: &[bool; 4]) {
        for finger in Finger::ALL {
            if touching[finger.index()] && !self.contacts.contains(&finger) {
                self.contacts.push(finger);
                self.events.push(GraspEvent::Contact {
                    time_s: now,
                    sensor: finger.name(),
                    contacts: self.contacts.len(),
                });
            }
        }
    }

    fn contact_point(&self, finger: Finger) -> Point3<f64> {
        contact_point_world_m(
            &self.pose.dome_centre_world_m[finger.index()],
            self.kinematics.dome_radius_m(finger),
        )
    }

    fn rotation_axis(&self) -> Option<Unit<Vector3<f64>>> {
        let free: Vec<Point3<f64>> = Finger::ALL
            .iter()
            .filter(|f| !self.contacts.contains(f))
            .map(|&f| self.contact_point(f))
            .collect();
        rotation_direction(&self.pivot_world_m[0], self.pivot_world_m.get(1), &free)
    }

    fn start_closing(&mut self, observation: &GraspObservation<'_>, command: &mut GraspCommand) {
        let now = observation.time_s;
        self.history
            .anchor_at(observation.world_from_wrist, self.training_wrist_xy_m);
        self.history.sample(
            &self.kinematics,
            now,
            observation.q_rad,
            observation.world_from_wrist,
            observation.deformation_depth_mm,
        );
        // Hold where contact left the hand: the closing motion takes over from here.
        command.world_from_wrist = *observation.world_from_wrist;
        let start = ClosingStart {
            time_s: now,
            q_rad: *observation.q_rad,
            world_from_wrist: *observation.world_from_wrist,
        };
        match self.closing.start(&start) {
            Ok(()) => self.enter(Phase::Close, now),
            Err(reason) => self.abort(now, reason),
        }
    }

    fn respond_to_slip(&mut self, observation: &GraspObservation<'_>) {
        let now = observation.time_s;
        if now - self.last_raise_s < self.settings.slip_cooldown_s {
            return;
        }
        let Some(finger) = Finger::ALL
            .into_iter()
            .find(|f| observation.slip[f.index()])
        else {
            return;
        };
        self.last_raise_s = now;
        self.slip_count += 1;
        self.target_depth_mm = (self.target_depth_mm + self.settings.depth_step_mm)
            .min(self.settings.max_target_depth_mm);
        self.events.push(GraspEvent::Slip {
            time_s: now,
            sensor: finger.name(),
            p_slip: observation.p_slip[finger.index()].unwrap_or(1.0),
            target_depth_mm: self.target_depth_mm,
        });
    }

    fn pinched(&self, touching: &[bool; 4]) -> bool {
        let thumb = Finger::Thumb.index();
        if !touching[thumb] {
            return false;
        }
        let thumb_centre = self.pose.dome_centre_world_m[thumb];
        [Finger::Index, Finger::Middle, Finger::Ring]
            .iter()
            .any(|f| {
                touching[f.index()]
                    && (self.pose.dome_centre_world_m[f.index()] - thumb_centre).norm()
                        < self.settings.pinch_distance_m
            })
    }

    /// Moves the thumb, index and middle domes towards the point half-way between the thumb
    /// and the two fingers, until their surfaces would overlap by `overlap_m` (what presses
    /// the fold); the ring finger holds. Speeds are bounded by `pinch_speed_m_s`.
    fn close_pinch(&mut self, command: &mut GraspCommand, dt: f64, overlap_m: f64) {
        self.kinematics.jacobians(&self.pose, &mut self.jacobians);
        let centres = self.pose.dome_centre_world_m;
        let thumb = centres[Finger::Thumb.index()];
        let pair =
            (centres[Finger::Index.index()].coords + centres[Finger::Middle.index()].coords) / 2.0;
        let meeting = Point3::from((thumb.coords + pair) / 2.0);
        let mut goal = command.joint_goal_rad;
        for finger in [Finger::Thumb, Finger::Index, Finger::Middle] {
            let f = finger.index();
            let radius = self.kinematics.dome_radius_m(finger);
            let away = centres[f] - meeting;
            let Some(direction) = away.try_normalize(1e-9) else {
                continue;
            };
            let target = meeting + direction * (radius - overlap_m).max(0.0);
            let mut step = target - centres[f];
            let limit = self.settings.pinch_speed_m_s * dt * 4.0;
            if step.norm() > limit {
                step *= limit / step.norm();
            }
            let chain = *self.kinematics.chain(finger);
            let jacobian = &self.jacobians.dome_centre[f];
            let columns: [Vector3<f64>; 4] =
                std::array::from_fn(|k| jacobian.column(chain[k]).into_owned());
            let delta = damped_least_squares(&columns, &step, 0.01);
            // On the last goal, not the measured angle: a position-controlled joint under
            // load sits off its goal by the load over its stiffness, and a goal set from the
            // measured angle would give that preload away (the domes lift off the sheet).
            for (k, &joint) in chain.iter().enumerate() {
                goal[joint] += delta[k];
            }
        }
        command.joint_goal_rad = clamp_to_limits(&goal);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::closing::{ClosingInput, ClosingStart};

    /// A closing motion that holds the command it is given.
    struct Still;

    impl ClosingMotion for Still {
        fn name(&self) -> &'static str {
            "still"
        }

        fn start(&mut self, _start: &ClosingStart) -> Result<(), String> {
            Ok(())
        }

        fn tick(
            &mut self,
            _input: &ClosingInput<'_>,
            _command: &mut GraspCommand,
        ) -> Result<(), String> {
            Ok(())
        }
    }

    /// A controller on the real hand's kinematics that establishes contact from a fixed
    /// pose (the wrist 13 cm up, `q_rad`), ticked at 120 Hz with given dome depths.
    struct Ticking {
        controller: GraspController,
        command: GraspCommand,
        q_rad: JointVector,
        world_from_wrist: Isometry3<f64>,
        time_s: f64,
    }

    impl Ticking {
        fn new(q_rad: impl FnOnce(&HandKinematics) -> JointVector) -> Self {
            let kinematics = Arc::new(HandKinematics::pptac().unwrap());
            let q_rad = q_rad(&kinematics);
            let settings = GraspSettings {
                approach_s: 0.0,
                ..GraspSettings::default()
            };
            let controller =
                GraspController::new(settings, kinematics, Box::new(Still), true, None, [0.0; 2]);
            let world_from_wrist = Isometry3::translation(0.0, 0.0, 0.13);
            Self {
                controller,
                command: GraspCommand {
                    joint_goal_rad: q_rad,
                    world_from_wrist,
                },
                q_rad,
                world_from_wrist,
                time_s: 0.0,
            }
        }

        /// One tick with the domes at `depth_mm` (thumb, index, middle, ring): the phase after it.
        fn tick(&mut self, depth_mm: [f64; 4]) -> Phase {
            self.time_s += 1.0 / 120.0;
            let observation = GraspObservation {
                time_s: self.time_s,
                q_rad: &self.q_rad,
                world_from_wrist: &self.world_from_wrist,
                deformation_depth_mm: depth_mm,
                p_slip: [None; 4],
                slip: [false; 4],
            };
            self.controller.tick(&observation, &mut self.command);
            self.controller.phase().clone()
        }
    }

    #[test]
    fn the_press_after_three_contacts_descends_until_the_target_depth() {
        let mut ticking = Ticking::new(|_| [0.0; 16]);
        let target_mm = GraspSettings::default().target_depth_mm;
        // Approach, then all four domes touch at once on the first descent tick.
        ticking.tick([0.0; 4]);
        assert_eq!(ticking.tick([0.3; 4]), Phase::Press);
        let before_m = ticking.command.world_from_wrist.translation.z;
        assert_eq!(ticking.tick([0.6; 4]), Phase::Press);
        assert!(
            ticking.command.world_from_wrist.translation.z < before_m,
            "the press lowers the wrist"
        );
        assert_eq!(ticking.tick([target_mm; 4]), Phase::Close);
    }

    /// Thumb first, then the middle fingertip: the index and ring fingertips' centroid is on
    /// the line through those two contacts at the nominal pinch pose, and the controller
    /// turns towards the lower of them instead of giving up.
    #[test]
    fn thumb_then_middle_contact_still_gives_a_rotation_axis() {
        let mut ticking =
            Ticking::new(|kinematics| pptac_synth::PinchMotion::nominal(kinematics).initial_q_rad);
        ticking.tick([0.0; 4]);
        let thumb = [0.3, 0.0, 0.0, 0.0];
        let thumb_and_middle = [0.3, 0.0, 0.3, 0.0];
        assert_eq!(ticking.tick(thumb), Phase::RotateAboutContact);
        assert_eq!(ticking.tick(thumb_and_middle), Phase::RotateAboutAxis);
        let before = ticking.command.world_from_wrist;
        assert_eq!(
            ticking.tick(thumb_and_middle),
            Phase::RotateAboutAxis,
            "{:?}",
            ticking.controller.verdict()
        );
        assert!(
            ticking
                .command
                .world_from_wrist
                .rotation
                .angle_to(&before.rotation)
                > 0.0
        );
    }
}
