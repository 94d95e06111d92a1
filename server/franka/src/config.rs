//! The arm's configuration in `lab.toml`.

use nalgebra::{Isometry3, Translation3, UnitQuaternion};

use crate::FrankaArmError;
use crate::motion::{ArmFrames, MotionLimits};

/// Length of one FCI control cycle, seconds: the motion generator's acceleration limit
/// becomes a jerk of `acceleration / CYCLE_S` when it switches on in one cycle.
const CYCLE_S: f64 = 0.001;

/// Whether the control thread must get realtime priority.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RealtimePolicy {
    /// Require a `PREEMPT_RT` kernel and `SCHED_FIFO` rights (libfranka's default); the
    /// open fails without them.
    #[default]
    Enforce,
    /// Run on any kernel (emulator, tests); the robot may then report
    /// `communication_constraints_violation` under load.
    Ignore,
}

/// The robot's internal controller that tracks the generated poses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ControllerChoice {
    /// Cartesian impedance (compliant at the EE: suits contact with the terrain).
    #[default]
    CartesianImpedance,
    /// Joint impedance (libfranka's default).
    JointImpedance,
}

/// A rigid transform in the config: translation in metres, then roll-pitch-yaw in radians
/// (rotation about x, then y, then z of the fixed frame).
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PoseConfig {
    /// Translation, metres.
    pub translation_m: [f64; 3],
    /// Roll, pitch, yaw, radians.
    pub rpy_rad: [f64; 3],
}

impl PoseConfig {
    /// The transform.
    pub fn isometry(&self) -> Isometry3<f64> {
        let [x, y, z] = self.translation_m;
        let [roll, pitch, yaw] = self.rpy_rad;
        Isometry3::from_parts(
            Translation3::new(x, y, z),
            UnitQuaternion::from_euler_angles(roll, pitch, yaw),
        )
    }
}

/// An axis-aligned box in the world frame that wrist targets must lie in, metres.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WorkspaceBox {
    /// Lowest x, y, z of the wrist origin, metres.
    pub min_m: [f64; 3],
    /// Highest x, y, z of the wrist origin, metres.
    pub max_m: [f64; 3],
}

impl WorkspaceBox {
    /// Whether the world point `position_m` lies inside (bounds included).
    pub fn contains(&self, position_m: &nalgebra::Vector3<f64>) -> bool {
        (0..3).all(|axis| (self.min_m[axis]..=self.max_m[axis]).contains(&position_m[axis]))
    }
}

/// Configuration of the Franka Research 3, as embedded in `lab.toml`. Unknown fields are
/// refused so that a typo does not pass silently.
///
/// ```toml
/// [arm]
/// backend = "franka"
/// address = "172.16.0.2"
/// max_speed_m_s = 0.1
/// world_from_base = { translation_m = [0.0, 0.0, 0.0], rpy_rad = [0.0, 0.0, 0.0] }
/// flange_from_wrist = { translation_m = [0.0, 0.0, 0.012], rpy_rad = [0.0, 0.0, -0.785398] }
/// ```
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FrankaConfig {
    /// The robot's FCI address: an IP or host name, optionally `:port` (default 1337).
    pub address: String,
    /// Realtime priority policy of the control thread.
    #[serde(default)]
    pub realtime: RealtimePolicy,
    /// Controller tracking the generated poses.
    #[serde(default)]
    pub controller: ControllerChoice,
    /// Largest speed of the end effector's origin, m/s.
    #[serde(default = "default_speed")]
    pub max_speed_m_s: f64,
    /// Largest acceleration of the end effector's origin, m/s^2.
    #[serde(default = "default_acceleration")]
    pub max_acceleration_m_s2: f64,
    /// Largest angular speed of the end effector, rad/s.
    #[serde(default = "default_angular_speed")]
    pub max_angular_speed_rad_s: f64,
    /// Largest angular acceleration of the end effector, rad/s^2.
    #[serde(default = "default_angular_acceleration")]
    pub max_angular_acceleration_rad_s2: f64,
    /// Deceleration of a stop, m/s^2 (0.1 m/s stops in 50 ms and 2.5 mm at 2 m/s^2).
    #[serde(default = "default_stop_deceleration")]
    pub stop_deceleration_m_s2: f64,
    /// Angular deceleration of a stop, rad/s^2.
    #[serde(default = "default_stop_angular_deceleration")]
    pub stop_angular_deceleration_rad_s2: f64,
    /// The arm's base in the world frame.
    #[serde(default)]
    pub world_from_base: PoseConfig,
    /// The hand's wrist frame in the arm's flange frame.
    #[serde(default)]
    pub flange_from_wrist: PoseConfig,
    /// When set, wrist targets outside this world-frame box are refused.
    #[serde(default)]
    pub workspace: Option<WorkspaceBox>,
    /// Without a robot state for this long the arm counts as disconnected, milliseconds.
    #[serde(default = "default_state_timeout_ms")]
    pub state_timeout_ms: u64,
    /// How long `resume` waits for the error recovery, milliseconds.
    #[serde(default = "default_resume_timeout_ms")]
    pub resume_timeout_ms: u64,
}

fn default_speed() -> f64 {
    0.1
}
fn default_acceleration() -> f64 {
    0.5
}
fn default_angular_speed() -> f64 {
    0.5
}
fn default_angular_acceleration() -> f64 {
    2.0
}
fn default_stop_deceleration() -> f64 {
    2.0
}
fn default_stop_angular_deceleration() -> f64 {
    8.0
}
fn default_state_timeout_ms() -> u64 {
    100
}
fn default_resume_timeout_ms() -> u64 {
    5_000
}

impl FrankaConfig {
    /// The config for the robot at `address` with every other field at its default.
    pub fn for_address(address: &str) -> Self {
        Self {
            address: address.into(),
            realtime: RealtimePolicy::default(),
            controller: ControllerChoice::default(),
            max_speed_m_s: default_speed(),
            max_acceleration_m_s2: default_acceleration(),
            max_angular_speed_rad_s: default_angular_speed(),
            max_angular_acceleration_rad_s2: default_angular_acceleration(),
            stop_deceleration_m_s2: default_stop_deceleration(),
            stop_angular_deceleration_rad_s2: default_stop_angular_deceleration(),
            world_from_base: PoseConfig::default(),
            flange_from_wrist: PoseConfig::default(),
            workspace: None,
            state_timeout_ms: default_state_timeout_ms(),
            resume_timeout_ms: default_resume_timeout_ms(),
        }
    }

    /// Checks the limits against the FR3's Cartesian limits (libfranka's `kMax*`): speeds
    /// below the velocity limits, accelerations below the acceleration limits and low enough
    /// that switching them on within one 1 ms cycle stays below the jerk limits.
    pub fn validate(&self) -> Result<(), FrankaArmError> {
        let checks: [(&str, f64, f64); 6] = [
            (
                "max_speed_m_s",
                self.max_speed_m_s,
                franka::MAX_TRANSLATIONAL_VELOCITY,
            ),
            (
                "max_acceleration_m_s2",
                self.max_acceleration_m_s2,
                franka::MAX_TRANSLATIONAL_ACCELERATION
                    .min(franka::MAX_TRANSLATIONAL_JERK * CYCLE_S),
            ),
            (
                "stop_deceleration_m_s2",
                self.stop_deceleration_m_s2,
                franka::MAX_TRANSLATIONAL_ACCELERATION
                    .min(franka::MAX_TRANSLATIONAL_JERK * CYCLE_S),
            ),
            (
                "max_angular_speed_rad_s",
                self.max_angular_speed_rad_s,
                franka::MAX_ROTATIONAL_VELOCITY,
            ),
            (
                "max_angular_acceleration_rad_s2",
                self.max_angular_acceleration_rad_s2,
                franka::MAX_ROTATIONAL_ACCELERATION.min(franka::MAX_ROTATIONAL_JERK * CYCLE_S),
            ),
            (
                "stop_angular_deceleration_rad_s2",
                self.stop_angular_deceleration_rad_s2,
                franka::MAX_ROTATIONAL_ACCELERATION.min(franka::MAX_ROTATIONAL_JERK * CYCLE_S),
            ),
        ];
        for (name, value, limit) in checks {
            if !(value.is_finite() && value > 0.0 && value <= limit) {
                return Err(FrankaArmError::Config(format!(
                    "{name} = {value} must be above 0 and at most {limit:.3} (FR3 limit)"
                )));
            }
        }
        if let Some(workspace) = &self.workspace {
            let ordered = (0..3).all(|axis| {
                workspace.min_m[axis].is_finite()
                    && workspace.max_m[axis].is_finite()
                    && workspace.min_m[axis] < workspace.max_m[axis]
            });
            if !ordered {
                return Err(FrankaArmError::Config(format!(
                    "workspace {:?}..{:?} must have finite min < max on every axis",
                    workspace.min_m, workspace.max_m
                )));
            }
        }
        if self.address.trim().is_empty() {
            return Err(FrankaArmError::Config("address is empty".into()));
        }
        Ok(())
    }

    /// The motion generator's limits.
    pub fn limits(&self) -> MotionLimits {
        MotionLimits {
            max_speed_m_s: self.max_speed_m_s,
            max_acceleration_m_s2: self.max_acceleration_m_s2,
            max_angular_speed_rad_s: self.max_angular_speed_rad_s,
            max_angular_acceleration_rad_s2: self.max_angular_acceleration_rad_s2,
        }
    }

    /// The arm's placement frames.
    pub fn frames(&self) -> ArmFrames {
        ArmFrames {
            world_from_base: self.world_from_base.isometry(),
            flange_from_wrist: self.flange_from_wrist.isometry(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_unknown_fields_and_limits() {
        let config: FrankaConfig = toml::from_str(r#"address = "172.16.0.2""#).unwrap();
        assert_eq!(config, FrankaConfig::for_address("172.16.0.2"));
        config.validate().unwrap();
        let text = "address = \"x\"\nrealtime = \"ignore\"\ncontroller = \"joint_impedance\"\n\
                    flange_from_wrist = { translation_m = [0.0, 0.0, 0.01] }";
        let config: FrankaConfig = toml::from_str(text).unwrap();
        assert_eq!(config.realtime, RealtimePolicy::Ignore);
        assert_eq!(config.controller, ControllerChoice::JointImpedance);
        assert_eq!(config.flange_from_wrist.translation_m, [0.0, 0.0, 0.01]);
        assert!(toml::from_str::<FrankaConfig>("address = \"x\"\nmax_speed = 1.0").is_err());

        let too_fast = FrankaConfig {
            max_speed_m_s: 3.5,
            ..FrankaConfig::for_address("x")
        };
        assert!(
            too_fast
                .validate()
                .unwrap_err()
                .to_string()
                .contains("max_speed_m_s")
        );
        // 5 m/s^2 switched on within 1 ms is a jerk of 5000 m/s^3, above the FR3's 4500.
        let jerky = FrankaConfig {
            stop_deceleration_m_s2: 5.0,
            ..FrankaConfig::for_address("x")
        };
        assert!(jerky.validate().is_err());
        let nan = FrankaConfig {
            max_angular_speed_rad_s: f64::NAN,
            ..FrankaConfig::for_address("x")
        };
        assert!(nan.validate().is_err());
    }

    #[test]
    fn the_workspace_box_parses_checks_and_contains() {
        let text =
            "address = \"x\"\nworkspace = { min_m = [0.2, -0.4, 0.0], max_m = [0.7, 0.4, 0.6] }";
        let config: FrankaConfig = toml::from_str(text).unwrap();
        config.validate().unwrap();
        let workspace = config.workspace.unwrap();
        assert!(workspace.contains(&nalgebra::Vector3::new(0.5, 0.0, 0.3)));
        assert!(workspace.contains(&nalgebra::Vector3::new(0.7, 0.4, 0.0)));
        assert!(!workspace.contains(&nalgebra::Vector3::new(0.5, 0.0, -0.01)));
        let inverted = FrankaConfig {
            workspace: Some(WorkspaceBox {
                min_m: [0.0, 0.0, 0.5],
                max_m: [1.0, 1.0, 0.4],
            }),
            ..FrankaConfig::for_address("x")
        };
        assert!(
            inverted
                .validate()
                .unwrap_err()
                .to_string()
                .contains("workspace")
        );
    }

    #[test]
    fn pose_config_is_translation_then_fixed_axis_rpy() {
        let pose = PoseConfig {
            translation_m: [0.1, 0.2, 0.3],
            rpy_rad: [0.0, 0.0, std::f64::consts::FRAC_PI_2],
        }
        .isometry();
        let x_axis = pose.rotation * nalgebra::Vector3::x();
        assert!((x_axis - nalgebra::Vector3::y()).norm() < 1e-12);
        assert_eq!(
            pose.translation.vector,
            nalgebra::Vector3::new(0.1, 0.2, 0.3)
        );
    }
}
