//! What a trial is asked to do, with the defaults a lab member expects.

/// Which controller closes the fingers once contact is established.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GraspMode {
    /// The PP-Tac diffusion policy trained with the paper's data disturbances.
    Policy,
    /// The same policy trained without disturbances (the paper's "non-disturbance" baseline).
    PolicyNoDisturbance,
    /// Model-based force tracking: the nominal pinch path with fingertip compliance from
    /// tactile feedback alone (depth error moves each dome along the surface normal); the
    /// wrist stays where contact left it.
    ForceTracking,
    /// The paper's force-tracking baseline: the fingertips as in [`GraspMode::ForceTracking`],
    /// the wrist following PP-Tac's trajectory (R and p_wrist from the policy, run alongside).
    ForceTrackingPolicyWrist,
    /// Open-loop replay of a motion synthesised for the known terrain (the table, or a slope
    /// of known angle), no feedback.
    OpenLoop,
}

impl GraspMode {
    /// Every mode, in the order of the experiment tables.
    pub const ALL: [GraspMode; 5] = [
        GraspMode::Policy,
        GraspMode::PolicyNoDisturbance,
        GraspMode::ForceTracking,
        GraspMode::ForceTrackingPolicyWrist,
        GraspMode::OpenLoop,
    ];

    /// The controllers of the default experiment protocol.
    pub const PROTOCOL: [GraspMode; 4] = [
        GraspMode::Policy,
        GraspMode::PolicyNoDisturbance,
        GraspMode::ForceTracking,
        GraspMode::OpenLoop,
    ];

    /// Name as in the API, e.g. `force_tracking`.
    pub fn name(self) -> &'static str {
        match self {
            GraspMode::Policy => "policy",
            GraspMode::PolicyNoDisturbance => "policy_no_disturbance",
            GraspMode::ForceTracking => "force_tracking",
            GraspMode::ForceTrackingPolicyWrist => "force_tracking_policy_wrist",
            GraspMode::OpenLoop => "open_loop",
        }
    }

    /// Whether the mode reacts to slip events (and so needs the slip detector).
    pub fn uses_slip(self) -> bool {
        !matches!(self, GraspMode::OpenLoop)
    }

    /// Whether the mode runs the establish-contact sequence first (open-loop replay starts
    /// from its synthesised first frame instead).
    pub fn establishes_contact(self) -> bool {
        !matches!(self, GraspMode::OpenLoop)
    }
}

/// A setting out of its range, naming the field.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{field}: {reason}")]
pub struct SettingsError {
    /// The field, as named in the API.
    pub field: &'static str,
    /// What is wrong and what is allowed.
    pub reason: String,
}

/// Parameters of one grasp trial. Lengths in metres or millimetres as named; times in
/// seconds; angles in radians.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GraspSettings {
    /// Target deformation depth d_bar_tac while closing, mm (0: just touching).
    pub target_depth_mm: f64,
    /// Raise of the target on each slip event (the paper's delta_d), mm.
    pub depth_step_mm: f64,
    /// The target is never raised beyond this, mm.
    pub max_target_depth_mm: f64,
    /// After a raise, slip is ignored this long (one raise per slip episode), s.
    pub slip_cooldown_s: f64,
    /// A sensor touches when its deformation depth exceeds this, mm.
    pub contact_depth_mm: f64,
    /// Pre-grasp joint pose, rad (JOINTS order); `None` keeps the pose at the start.
    pub pregrasp_q_rad: Option<[f64; pptac_devices::JOINT_COUNT]>,
    /// Time allowed to reach the pre-grasp pose, s.
    pub approach_s: f64,
    /// Descent speed while looking for the first contact, m/s.
    pub descend_speed_m_s: f64,
    /// Give up when no fingertip touches after this much descent, m.
    pub max_descent_m: f64,
    /// Wrist rotation speed while looking for the second and third contact, rad/s.
    pub rotate_speed_rad_s: f64,
    /// Give up a rotation after this angle, rad.
    pub max_rotation_rad: f64,
    /// Duration of the closing motion (the policy's 100 frames at 20 Hz), s.
    pub close_duration_s: f64,
    /// How far the thumb and the fingers each slide towards each other while closing, m.
    pub slide_m: f64,
    /// Thumb and a finger pinch when both touch and their dome centres are closer than
    /// this, m (two dome radii plus the folded sheet and some slack).
    pub pinch_distance_m: f64,
    /// Speed at which thumb and fingers close the pinch, m/s.
    pub pinch_speed_m_s: f64,
    /// Speed of the press that follows the third contact, m/s: the wrist descends until the
    /// touching domes' mean depth reaches the target, so that closing starts where the
    /// policy's training motions start (at the target depth). 0 skips the press.
    pub press_speed_m_s: f64,
    /// The press stops after this much descent even if the target is not reached, m.
    pub max_press_m: f64,
    /// Time allowed to close the pinch, s.
    pub pinch_timeout_s: f64,
    /// How far the domes press into each other through the fold while squeezing, mm.
    pub squeeze_mm: f64,
    /// Squeeze time before lifting, s.
    pub squeeze_s: f64,
    /// Lift height, m, and speed, m/s.
    pub lift_height_m: f64,
    /// Lift speed, m/s.
    pub lift_speed_m_s: f64,
    /// Hold time at the top before the verdict, s.
    pub hold_s: f64,
    /// Closing fails when fewer than two sensors touch for this long, s.
    pub lost_contact_s: f64,
    /// The whole trial is aborted after this, s.
    pub timeout_s: f64,
    /// Predicted frames (20 Hz) the policy's motion is followed for before the next
    /// prediction is asked for, 1..5 (the prediction horizon): 1 replans at every new state.
    pub policy_execute_frames: u32,
}

impl Default for GraspSettings {
    fn default() -> Self {
        Self {
            target_depth_mm: 1.5,
            depth_step_mm: 0.3,
            max_target_depth_mm: 3.0,
            slip_cooldown_s: 0.4,
            contact_depth_mm: 0.15,
            pregrasp_q_rad: None,
            approach_s: 1.0,
            descend_speed_m_s: 0.015,
            max_descent_m: 0.08,
            rotate_speed_rad_s: 0.15,
            max_rotation_rad: 0.4,
            close_duration_s: 5.0,
            press_speed_m_s: 0.005,
            max_press_m: 0.005,
            slide_m: 0.025,
            pinch_distance_m: 0.036,
            pinch_speed_m_s: 0.02,
            pinch_timeout_s: 4.0,
            squeeze_mm: 2.0,
            squeeze_s: 0.5,
            lift_height_m: 0.05,
            lift_speed_m_s: 0.025,
            hold_s: 1.0,
            lost_contact_s: 1.0,
            timeout_s: 40.0,
            policy_execute_frames: 3,
        }
    }
}

impl GraspSettings {
    /// Checks every field, naming the first that is out of range.
    pub fn validate(&self) -> Result<(), SettingsError> {
        let check = |field: &'static str, value: f64, low: f64, high: f64| {
            if value.is_finite() && (low..=high).contains(&value) {
                Ok(())
            } else {
                Err(SettingsError {
                    field,
                    reason: format!("{value} is outside [{low}, {high}]"),
                })
            }
        };
        check("target_depth_mm", self.target_depth_mm, 0.0, 4.0)?;
        check("depth_step_mm", self.depth_step_mm, 0.0, 2.0)?;
        check(
            "max_target_depth_mm",
            self.max_target_depth_mm,
            self.target_depth_mm,
            4.0,
        )?;
        check("slip_cooldown_s", self.slip_cooldown_s, 0.0, 10.0)?;
        check("contact_depth_mm", self.contact_depth_mm, 0.01, 2.0)?;
        check("approach_s", self.approach_s, 0.0, 30.0)?;
        check("descend_speed_m_s", self.descend_speed_m_s, 1e-4, 0.1)?;
        check("max_descent_m", self.max_descent_m, 0.0, 0.5)?;
        check("rotate_speed_rad_s", self.rotate_speed_rad_s, 1e-3, 1.0)?;
        check("max_rotation_rad", self.max_rotation_rad, 0.0, 1.5)?;
        check("close_duration_s", self.close_duration_s, 0.5, 60.0)?;
        check("press_speed_m_s", self.press_speed_m_s, 0.0, 0.05)?;
        check("max_press_m", self.max_press_m, 0.0, 0.02)?;
        check("slide_m", self.slide_m, 0.0, 0.06)?;
        check("pinch_distance_m", self.pinch_distance_m, 0.02, 0.2)?;
        check("pinch_speed_m_s", self.pinch_speed_m_s, 1e-3, 0.1)?;
        check("pinch_timeout_s", self.pinch_timeout_s, 0.1, 30.0)?;
        check("squeeze_mm", self.squeeze_mm, 0.0, 4.0)?;
        check("squeeze_s", self.squeeze_s, 0.0, 10.0)?;
        check("lift_height_m", self.lift_height_m, 0.0, 0.3)?;
        check("lift_speed_m_s", self.lift_speed_m_s, 1e-3, 0.2)?;
        check("hold_s", self.hold_s, 0.0, 30.0)?;
        check("lost_contact_s", self.lost_contact_s, 0.05, 30.0)?;
        check("timeout_s", self.timeout_s, 1.0, 600.0)?;
        check(
            "policy_execute_frames",
            f64::from(self.policy_execute_frames),
            1.0,
            f64::from(crate::closing::POLICY_HORIZON_FRAMES),
        )?;
        if let Some(q) = &self.pregrasp_q_rad
            && q.iter().any(|v| !v.is_finite())
        {
            return Err(SettingsError {
                field: "pregrasp_q_rad",
                reason: "every angle must be a finite number of radians".into(),
            });
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_valid_and_bad_fields_are_named() {
        GraspSettings::default().validate().unwrap();
        let bad = GraspSettings {
            target_depth_mm: 9.0,
            ..GraspSettings::default()
        };
        assert_eq!(bad.validate().unwrap_err().field, "target_depth_mm");
        let replan = GraspSettings {
            policy_execute_frames: 6,
            ..GraspSettings::default()
        };
        assert_eq!(
            replan.validate().unwrap_err().field,
            "policy_execute_frames"
        );
        let inverted = GraspSettings {
            target_depth_mm: 2.0,
            max_target_depth_mm: 1.0,
            ..GraspSettings::default()
        };
        assert_eq!(
            inverted.validate().unwrap_err().field,
            "max_target_depth_mm"
        );
    }
}
