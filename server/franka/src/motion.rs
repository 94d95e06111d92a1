//! The Cartesian motion generator (pure): every millisecond it moves the commanded pose
//! towards the latest target within speed and acceleration limits, and brakes to rest on a
//! stop. Also the frame conversions between the lab's wrist and FCI's `O_T_EE`.

use nalgebra::{Isometry3, Matrix4, Translation3, UnitQuaternion, Vector3};

/// Speed and acceleration limits of the generated motion, for translation (of the EE origin)
/// and rotation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MotionLimits {
    /// Largest translational speed, m/s.
    pub max_speed_m_s: f64,
    /// Largest translational acceleration, m/s^2.
    pub max_acceleration_m_s2: f64,
    /// Largest angular speed, rad/s.
    pub max_angular_speed_rad_s: f64,
    /// Largest angular acceleration, rad/s^2.
    pub max_angular_acceleration_rad_s2: f64,
}

/// The commanded pose and its velocity, advanced one control period at a time.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CartesianPlanner {
    /// Commanded pose, base frame (`O_T_EE_c`).
    pub pose: Isometry3<f64>,
    /// Commanded translational velocity, base frame, m/s.
    pub velocity_m_s: Vector3<f64>,
    /// Commanded angular velocity, base frame, rad/s.
    pub angular_velocity_rad_s: Vector3<f64>,
}

/// Below these speeds a braking motion counts as at rest.
const REST_SPEED_M_S: f64 = 1e-6;
const REST_ANGULAR_SPEED_RAD_S: f64 = 1e-6;

/// One axis of the motion law: the velocity after a period `dt_s`, moving by `error` towards
/// the goal. The wanted speed is the largest that can still stop at the goal
/// (`sqrt(2 a d)`), capped by the speed limit and by the distance left in one period; the
/// velocity then changes by at most `a dt` towards it.
fn limited_velocity(
    velocity: &Vector3<f64>,
    error: &Vector3<f64>,
    max_speed: f64,
    max_acceleration: f64,
    dt_s: f64,
) -> Vector3<f64> {
    let distance = error.norm();
    let wanted = if distance > 0.0 {
        let speed = max_speed
            .min((2.0 * max_acceleration * distance).sqrt())
            .min(distance / dt_s);
        error * (speed / distance)
    } else {
        Vector3::zeros()
    };
    velocity + clamp_norm(wanted - velocity, max_acceleration * dt_s)
}

/// Decelerates `velocity` by at most `deceleration dt` towards zero.
fn braked_velocity(velocity: &Vector3<f64>, deceleration: f64, dt_s: f64) -> Vector3<f64> {
    velocity - clamp_norm(*velocity, deceleration * dt_s)
}

fn clamp_norm(vector: Vector3<f64>, max_norm: f64) -> Vector3<f64> {
    let norm = vector.norm();
    if norm > max_norm && norm > 0.0 {
        vector * (max_norm / norm)
    } else {
        vector
    }
}

impl CartesianPlanner {
    /// A planner at rest at `pose`.
    pub fn at_rest(pose: Isometry3<f64>) -> Self {
        Self {
            pose,
            velocity_m_s: Vector3::zeros(),
            angular_velocity_rad_s: Vector3::zeros(),
        }
    }

    /// Advances one period of `dt_s` seconds towards `target` (base frame) and returns the new
    /// commanded pose.
    pub fn step_towards(
        &mut self,
        target: &Isometry3<f64>,
        limits: &MotionLimits,
        dt_s: f64,
    ) -> Isometry3<f64> {
        if dt_s <= 0.0 {
            return self.pose;
        }
        let translation_error = target.translation.vector - self.pose.translation.vector;
        self.velocity_m_s = limited_velocity(
            &self.velocity_m_s,
            &translation_error,
            limits.max_speed_m_s,
            limits.max_acceleration_m_s2,
            dt_s,
        );
        let rotation_error = (target.rotation * self.pose.rotation.inverse()).scaled_axis();
        self.angular_velocity_rad_s = limited_velocity(
            &self.angular_velocity_rad_s,
            &rotation_error,
            limits.max_angular_speed_rad_s,
            limits.max_angular_acceleration_rad_s2,
            dt_s,
        );
        self.integrate(dt_s)
    }

    /// Advances one period while braking at the given decelerations; returns the new
    /// commanded pose and whether the motion is at rest.
    pub fn step_braking(
        &mut self,
        deceleration_m_s2: f64,
        angular_deceleration_rad_s2: f64,
        dt_s: f64,
    ) -> (Isometry3<f64>, bool) {
        if dt_s > 0.0 {
            self.velocity_m_s = braked_velocity(&self.velocity_m_s, deceleration_m_s2, dt_s);
            self.angular_velocity_rad_s = braked_velocity(
                &self.angular_velocity_rad_s,
                angular_deceleration_rad_s2,
                dt_s,
            );
            self.integrate(dt_s);
        }
        (self.pose, self.at_rest_now())
    }

    /// Whether the commanded velocity is zero.
    pub fn at_rest_now(&self) -> bool {
        self.velocity_m_s.norm() < REST_SPEED_M_S
            && self.angular_velocity_rad_s.norm() < REST_ANGULAR_SPEED_RAD_S
    }

    fn integrate(&mut self, dt_s: f64) -> Isometry3<f64> {
        self.pose.translation.vector += self.velocity_m_s * dt_s;
        self.pose.rotation = UnitQuaternion::from_scaled_axis(self.angular_velocity_rad_s * dt_s)
            * self.pose.rotation;
        self.pose.rotation.renormalize();
        self.pose
    }
}

/// A column-major homogeneous transform (FCI's `O_T_EE` layout) as an isometry. The rotation
/// part is re-orthonormalised (FCI sends `float`s).
pub fn isometry_from_column_major(matrix: &[f64; 16]) -> Isometry3<f64> {
    let m = Matrix4::from_column_slice(matrix);
    // Shepperd's method on the (nearly orthonormal) matrix, then normalised. nalgebra's
    // iterative `Rotation3::from_matrix` starts from the identity and can land far off for
    // rotations near half a turn, such as an end effector pointing down.
    let rotation =
        nalgebra::Rotation3::from_matrix_unchecked(m.fixed_view::<3, 3>(0, 0).into_owned());
    let quaternion = *UnitQuaternion::from_rotation_matrix(&rotation).quaternion();
    Isometry3::from_parts(
        Translation3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)]),
        UnitQuaternion::new_normalize(quaternion),
    )
}

/// An isometry as a column-major homogeneous transform (FCI's `O_T_EE` layout).
pub fn column_major_from_isometry(pose: &Isometry3<f64>) -> [f64; 16] {
    let mut out = [0.0; 16];
    out.copy_from_slice(pose.to_homogeneous().as_slice());
    out
}

/// Where the arm sits in the lab, and where the hand's wrist sits on the arm's flange.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ArmFrames {
    /// The arm's base frame `O` in the world.
    pub world_from_base: Isometry3<f64>,
    /// The hand's wrist frame in the flange frame `F`.
    pub flange_from_wrist: Isometry3<f64>,
}

impl Default for ArmFrames {
    fn default() -> Self {
        Self {
            world_from_base: Isometry3::identity(),
            flange_from_wrist: Isometry3::identity(),
        }
    }
}

impl ArmFrames {
    /// The wrist in the world from FCI's `O_T_EE` (`base_from_ee`) and `F_T_EE`
    /// (`flange_from_ee`, the end effector set in Desk).
    pub fn world_from_wrist(
        &self,
        base_from_ee: &Isometry3<f64>,
        flange_from_ee: &Isometry3<f64>,
    ) -> Isometry3<f64> {
        self.world_from_base * base_from_ee * flange_from_ee.inverse() * self.flange_from_wrist
    }

    /// The `O_T_EE` that puts the wrist at `world_from_wrist`.
    pub fn base_from_ee(
        &self,
        world_from_wrist: &Isometry3<f64>,
        flange_from_ee: &Isometry3<f64>,
    ) -> Isometry3<f64> {
        self.world_from_base.inverse()
            * world_from_wrist
            * self.flange_from_wrist.inverse()
            * flange_from_ee
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const LIMITS: MotionLimits = MotionLimits {
        max_speed_m_s: 0.1,
        max_acceleration_m_s2: 0.5,
        max_angular_speed_rad_s: 0.5,
        max_angular_acceleration_rad_s2: 2.0,
    };
    const DT: f64 = 0.001;

    fn pose(x: f64, y: f64, z: f64, roll: f64, pitch: f64, yaw: f64) -> Isometry3<f64> {
        Isometry3::from_parts(
            Translation3::new(x, y, z),
            UnitQuaternion::from_euler_angles(roll, pitch, yaw),
        )
    }

    /// Runs the planner to `target`, checking the limits every step; returns the steps taken.
    fn run_to(planner: &mut CartesianPlanner, target: &Isometry3<f64>, max_steps: usize) -> usize {
        let mut previous = *planner;
        for step in 1..=max_steps {
            planner.step_towards(target, &LIMITS, DT);
            let speed = planner.velocity_m_s.norm();
            let acceleration = (planner.velocity_m_s - previous.velocity_m_s).norm() / DT;
            let angular_speed = planner.angular_velocity_rad_s.norm();
            let angular_acceleration =
                (planner.angular_velocity_rad_s - previous.angular_velocity_rad_s).norm() / DT;
            assert!(speed <= LIMITS.max_speed_m_s + 1e-9, "speed {speed}");
            assert!(
                acceleration <= LIMITS.max_acceleration_m_s2 + 1e-6,
                "acc {acceleration}"
            );
            assert!(angular_speed <= LIMITS.max_angular_speed_rad_s + 1e-9);
            assert!(angular_acceleration <= LIMITS.max_angular_acceleration_rad_s2 + 1e-6);
            // The integrated pose moves by the commanded velocity.
            let moved = (planner.pose.translation.vector - previous.pose.translation.vector).norm();
            assert!((moved - speed * DT).abs() < 1e-12);
            previous = *planner;
            let distance = (target.translation.vector - planner.pose.translation.vector).norm();
            let angle = target.rotation.angle_to(&planner.pose.rotation);
            if distance < 1e-6 && angle < 1e-6 && planner.at_rest_now() {
                return step;
            }
        }
        panic!("target not reached in {max_steps} steps: {planner:?}");
    }

    #[test]
    fn a_long_move_cruises_at_the_speed_limit_and_arrives_at_rest() {
        let start = pose(0.3, 0.0, 0.5, std::f64::consts::PI, 0.0, 0.0);
        let target = pose(0.5, 0.0, 0.5, std::f64::consts::PI, 0.0, 0.0);
        let mut planner = CartesianPlanner::at_rest(start);
        let steps = run_to(&mut planner, &target, 5_000);
        // 0.2 m at 0.1 m/s with 0.2 s ramps at each end: about 2.2 s.
        let seconds = steps as f64 * DT;
        assert!((2.1..2.5).contains(&seconds), "took {seconds} s");
    }

    #[test]
    fn rotations_take_the_short_way_within_limits() {
        let start = pose(0.4, 0.0, 0.4, 0.0, 0.0, 0.0);
        let target = pose(0.4, 0.0, 0.4, 0.0, 0.0, 0.6);
        let mut planner = CartesianPlanner::at_rest(start);
        let steps = run_to(&mut planner, &target, 5_000);
        let seconds = steps as f64 * DT;
        // 0.6 rad at 0.5 rad/s with 0.25 s ramps: about 1.45 s.
        assert!((1.3..1.7).contains(&seconds), "took {seconds} s");
        assert!(planner.angular_velocity_rad_s.norm() < 1e-6);
    }

    #[test]
    fn a_new_target_mid_motion_keeps_the_velocity_continuous() {
        let mut planner = CartesianPlanner::at_rest(pose(0.0, 0.0, 0.0, 0.0, 0.0, 0.0));
        let ahead = pose(1.0, 0.0, 0.0, 0.0, 0.0, 0.0);
        for _ in 0..300 {
            planner.step_towards(&ahead, &LIMITS, DT);
        }
        assert!((planner.velocity_m_s.x - 0.1).abs() < 1e-9);
        // Reversing: the velocity runs down at the acceleration limit, never jumps.
        let behind = pose(-1.0, 0.0, 0.0, 0.0, 0.0, 0.0);
        let before = planner.velocity_m_s;
        planner.step_towards(&behind, &LIMITS, DT);
        assert!((planner.velocity_m_s - before).norm() <= 0.5 * DT + 1e-12);
        run_to(&mut planner, &behind, 30_000);
    }

    #[test]
    fn braking_stops_within_the_deceleration_distance() {
        let mut planner = CartesianPlanner::at_rest(pose(0.0, 0.0, 0.0, 0.0, 0.0, 0.0));
        let far = pose(1.0, 0.0, 0.0, 0.0, 0.0, 0.0);
        for _ in 0..400 {
            planner.step_towards(&far, &LIMITS, DT);
        }
        let x_at_stop_request = planner.pose.translation.x;
        let mut steps = 0;
        loop {
            steps += 1;
            let (_, at_rest) = planner.step_braking(2.0, 8.0, DT);
            if at_rest {
                break;
            }
            assert!(steps < 1_000);
        }
        // 0.1 m/s at 2 m/s^2: 50 ms and 2.5 mm.
        assert!((49..=52).contains(&steps), "{steps} steps");
        let braking_distance = planner.pose.translation.x - x_at_stop_request;
        assert!(
            (braking_distance - 0.0025).abs() < 1e-4,
            "{braking_distance}"
        );
        let (still, at_rest) = planner.step_braking(2.0, 8.0, DT);
        assert!(at_rest);
        assert_eq!(still.translation, planner.pose.translation);
    }

    #[test]
    fn column_major_round_trip_matches_fci_layout() {
        let original = pose(0.3, -0.2, 0.5, 0.1, -0.4, 2.0);
        let matrix = column_major_from_isometry(&original);
        // Column major: the translation is elements 12, 13, 14; the last row is 0 0 0 1.
        assert_eq!([matrix[12], matrix[13], matrix[14]], [0.3, -0.2, 0.5]);
        assert_eq!(
            [matrix[3], matrix[7], matrix[11], matrix[15]],
            [0.0, 0.0, 0.0, 1.0]
        );
        let back = isometry_from_column_major(&matrix);
        assert!((back.translation.vector - original.translation.vector).norm() < 1e-12);
        assert!(back.rotation.angle_to(&original.rotation) < 1e-9);
    }

    #[test]
    fn half_turns_and_f32_rounding_parse_to_the_right_rotation() {
        for original in [
            pose(0.3, 0.0, 0.5, std::f64::consts::PI, 0.0, 0.0),
            pose(0.3, 0.0, 0.5, std::f64::consts::PI, 0.0, 0.01),
            pose(0.0, 0.0, 0.0, 0.0, std::f64::consts::PI - 1e-4, 0.0),
        ] {
            // FCI states carry f32.
            let matrix = column_major_from_isometry(&original).map(|v| f64::from(v as f32));
            let back = isometry_from_column_major(&matrix);
            let angle = back.rotation.angle_to(&original.rotation);
            assert!(angle < 1e-6, "{angle} rad off for {original:?}");
        }
    }

    #[test]
    fn wrist_and_ee_frames_convert_both_ways() {
        let frames = ArmFrames {
            world_from_base: pose(0.0, 0.5, 0.8, 0.0, 0.0, std::f64::consts::FRAC_PI_2),
            flange_from_wrist: pose(0.0, 0.0, 0.02, 0.0, 0.0, 0.3),
        };
        // The Franka Hand's F_T_EE: 103.4 mm along z, turned -45 degrees.
        let flange_from_ee = pose(0.0, 0.0, 0.1034, 0.0, 0.0, -std::f64::consts::FRAC_PI_4);
        let wrist = pose(0.4, 0.1, 0.3, 3.0, 0.1, -0.5);
        let base_from_ee = frames.base_from_ee(&wrist, &flange_from_ee);
        let back = frames.world_from_wrist(&base_from_ee, &flange_from_ee);
        assert!((back.translation.vector - wrist.translation.vector).norm() < 1e-12);
        assert!(back.rotation.angle_to(&wrist.rotation) < 1e-12);
        // Identity frames and EE: the wrist is O_T_EE.
        let identity = ArmFrames::default();
        assert_eq!(
            identity.world_from_wrist(&wrist, &Isometry3::identity()),
            wrist
        );
    }
}
