//! A trial's settings and controller, built the same way for live trials and experiments.

use std::sync::Arc;

use pptac_grasp::{
    ClosingMotion, ForceTracking, ForceTrackingUnderWrist, GraspController, GraspMode,
    GraspSettings, OpenLoopReplay, PolicyClosing,
};
use pptac_kinematics::HandKinematics;
use pptac_sim::TerrainSpec;

use super::policy::{InlinePredictor, PolicyInference, PolicyModels, PolicyPredictor};
use crate::error::ServiceError;

/// The settings of a trial: `settings` (defaults where absent) with the request's target
/// depth, starting from the synthesiser's nominal pinch pose unless told otherwise (the
/// policy was trained on motions from there), checked.
pub fn trial_settings(
    settings: Option<GraspSettings>,
    target_depth_mm: Option<f64>,
    kinematics: &HandKinematics,
) -> Result<GraspSettings, pptac_grasp::SettingsError> {
    let mut settings = settings.unwrap_or_default();
    if let Some(depth) = target_depth_mm {
        settings.target_depth_mm = depth;
    }
    settings
        .pregrasp_q_rad
        .get_or_insert(pptac_synth::PinchMotion::nominal(kinematics).initial_q_rad);
    if settings.max_target_depth_mm < settings.target_depth_mm {
        settings.max_target_depth_mm = settings.target_depth_mm;
    }
    settings.validate()?;
    Ok(settings)
}

/// The wrist x, y of the training data (the synthesiser's nominal pinch), m.
pub fn training_wrist_xy_m(kinematics: &HandKinematics) -> [f64; 2] {
    let motion = pptac_synth::PinchMotion::nominal(kinematics);
    let position = motion.initial_wrist_position_m;
    [position.x, position.y]
}

/// Where a trial starts: the hand's present pose and the terrain, where the lab knows it.
#[derive(Debug, Clone, Copy)]
pub struct TrialStart<'a> {
    /// Joint angles, rad.
    pub q_rad: &'a pptac_devices::JointVector,
    /// Wrist pose, world, m.
    pub world_from_wrist: &'a nalgebra::Isometry3<f64>,
    /// The scene's terrain (the simulated lab's; `None` on hardware, where the table is
    /// assumed flat).
    pub terrain: Option<&'a TerrainSpec>,
}

/// The terrain an open-loop motion is planned on: the true one where a lab knows it exactly
/// (the table, a slope of known angle: the sim's rises along world +x), else the flat table
/// (the book and the uneven surface are not planned for; experiments report them N/A).
pub fn known_terrain(terrain: Option<&TerrainSpec>) -> pptac_synth::Terrain {
    match terrain {
        Some(TerrainSpec::Slope { angle_deg }) => pptac_synth::Terrain::Plane {
            gradient: [angle_deg.to_radians().tan(), 0.0],
        },
        _ => pptac_synth::Terrain::flat(),
    }
}

/// Builds the controller of one trial from where it starts.
pub fn build_controller(
    mode: GraspMode,
    settings: GraspSettings,
    kinematics: Arc<HandKinematics>,
    policies: &PolicyModels,
    start: TrialStart<'_>,
    seed: u64,
    inference: PolicyInference,
) -> Result<GraspController, ServiceError> {
    let mut start_pose = None;
    let force_tracking = || {
        ForceTracking::new(
            kinematics.clone(),
            settings.slide_m,
            settings.close_duration_s,
        )
    };
    let closing: Box<dyn ClosingMotion> = match mode {
        GraspMode::ForceTracking => Box::new(force_tracking()),
        GraspMode::ForceTrackingPolicyWrist => Box::new(ForceTrackingUnderWrist::new(
            mode.name(),
            policy_closing(mode, &settings, policies, seed, inference)?,
            force_tracking(),
        )),
        GraspMode::OpenLoop => {
            let replay = OpenLoopReplay::synthesise(
                &kinematics,
                (start.q_rad, start.world_from_wrist),
                &known_terrain(start.terrain),
                settings.target_depth_mm,
                settings.slide_m,
            );
            start_pose = replay.first().cloned();
            Box::new(replay)
        }
        GraspMode::Policy | GraspMode::PolicyNoDisturbance => {
            policy_closing(mode, &settings, policies, seed, inference)?
        }
    };
    let training_xy = training_wrist_xy_m(&kinematics);
    Ok(GraspController::new(
        settings,
        kinematics,
        closing,
        mode.establishes_contact(),
        start_pose,
        training_xy,
    ))
}

/// The policy of `mode` closing the hand, its predictions made on a worker thread or inline.
fn policy_closing(
    mode: GraspMode,
    settings: &GraspSettings,
    policies: &PolicyModels,
    seed: u64,
    inference: PolicyInference,
) -> Result<Box<dyn ClosingMotion>, ServiceError> {
    let runner = match policies.for_mode(mode) {
        Some(Ok(runner)) => runner.clone(),
        Some(Err(reason)) => return Err(ServiceError::Unavailable(reason.clone())),
        None => return Err(ServiceError::Unavailable("no policy".into())),
    };
    Ok(match inference {
        PolicyInference::Worker => {
            let predictor = PolicyPredictor::spawn(runner, seed).map_err(|error| {
                ServiceError::Internal(format!("cannot start the policy thread: {error}"))
            })?;
            Box::new(PolicyClosing::new(
                mode.name(),
                predictor,
                settings.policy_execute_frames,
            ))
        }
        PolicyInference::Inline => Box::new(PolicyClosing::new(
            mode.name(),
            InlinePredictor::new(runner, seed),
            settings.policy_execute_frames,
        )),
    })
}
