//! Per-frame Levenberg-Marquardt over 16 hand joints, wrist rotation and wrist height.

use nalgebra::{
    Isometry3, Matrix3, Point3, SMatrix, SVector, Translation3, UnitQuaternion, Vector3,
};
use pptac_devices::{Finger, JOINT_COUNT};
use pptac_kinematics::{
    HandJacobians, HandKinematics, HandPose, WRIST_ROTATION_COLUMN, WRIST_TRANSLATION_COLUMN,
};

/// Unknowns per frame: 16 joints, a wrist rotation increment (3), the wrist height (1).
const VARIABLES: usize = JOINT_COUNT + 4;
const ROTATION_VARIABLE: usize = JOINT_COUNT;
const HEIGHT_VARIABLE: usize = JOINT_COUNT + 3;
/// Residuals: 4 dome centres (12), 16 joint deviations, wrist rotation (3) and height (1).
const RESIDUALS: usize = 12 + JOINT_COUNT + 4;
const DELTA_ROW: usize = 12;
const WRIST_ROTATION_ROW: usize = 12 + JOINT_COUNT;
const WRIST_HEIGHT_ROW: usize = WRIST_ROTATION_ROW + 3;

type Residual = SVector<f64, RESIDUALS>;
type Jacobian = SMatrix<f64, RESIDUALS, VARIABLES>;

/// Weights of the three loss terms (each a sum of squares).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LossWeights {
    /// L_ee: squared distance of each dome centre to its target, per m^2 (1e6 = 1 per mm^2).
    pub end_effector_per_m2: f64,
    /// L_delta: squared deviation of each joint from the initial pose, per rad^2.
    pub delta_per_rad2: f64,
    /// L_wrist, rotation: squared rotation angle from the previous frame's wrist, per rad^2.
    pub wrist_rotation_per_rad2: f64,
    /// L_wrist, height: squared height change from the previous frame's wrist, per m^2.
    pub wrist_height_per_m2: f64,
}

impl Default for LossWeights {
    /// Targets within a fraction of a millimetre, then as little joint deviation and wrist
    /// motion as possible: 1 mm of dome error costs as much as 10 rad^2 of joint deviation,
    /// 0.1 rad (5.7 degrees) of wrist turn in one frame or 10 mm of wrist rise in one frame.
    fn default() -> Self {
        Self {
            end_effector_per_m2: 1e6,
            delta_per_rad2: 0.1,
            wrist_rotation_per_rad2: 100.0,
            wrist_height_per_m2: 1e4,
        }
    }
}

/// Stopping rules of the per-frame solve.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SolverOptions {
    /// Most Levenberg-Marquardt iterations per frame.
    pub max_iterations: usize,
    /// Initial damping, relative to the mean diagonal of J^T J.
    pub initial_damping: f64,
    /// Stop when a step's largest component is below this (rad or m).
    pub step_tolerance: f64,
    /// Stop when an accepted step lowers the loss by less than this fraction of it.
    pub relative_loss_tolerance: f64,
}

impl Default for SolverOptions {
    fn default() -> Self {
        Self {
            max_iterations: 50,
            initial_damping: 1e-3,
            step_tolerance: 1e-9,
            relative_loss_tolerance: 1e-9,
        }
    }
}

/// The free variables of one frame: joints, wrist rotation, wrist height (the wrist's x and y
/// stay where the motion starts).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameState {
    /// Hand joints, radians, `pptac_devices::JOINTS` order.
    pub q_rad: [f64; JOINT_COUNT],
    /// Wrist (flange) orientation in the world.
    pub wrist_rotation: UnitQuaternion<f64>,
    /// Wrist (flange) height above the table plane, metres.
    pub wrist_height_m: f64,
}

impl FrameState {
    /// `world_from_wrist` with the wrist's horizontal position `wrist_xy_m`.
    pub fn world_from_wrist(&self, wrist_xy_m: [f64; 2]) -> Isometry3<f64> {
        Isometry3::from_parts(
            Translation3::new(wrist_xy_m[0], wrist_xy_m[1], self.wrist_height_m),
            self.wrist_rotation,
        )
    }
}

/// The loss terms of one solved frame (each already weighted).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct LossBreakdown {
    /// L_ee.
    pub end_effector: f64,
    /// L_delta.
    pub delta: f64,
    /// L_wrist (rotation and height).
    pub wrist: f64,
}

impl LossBreakdown {
    /// L_ee + L_delta + L_wrist.
    pub fn total(&self) -> f64 {
        self.end_effector + self.delta + self.wrist
    }
}

/// One frame's problem: targets and the anchors of the regularisers.
pub(crate) struct FrameProblem<'a> {
    pub(crate) hand: &'a HandKinematics,
    pub(crate) weights: &'a LossWeights,
    pub(crate) wrist_xy_m: [f64; 2],
    pub(crate) dome_targets_m: &'a [Point3<f64>; 4],
    pub(crate) initial_q_rad: &'a [f64; JOINT_COUNT],
    pub(crate) previous_rotation: UnitQuaternion<f64>,
    pub(crate) previous_height_m: f64,
}

/// Scratch space reused over frames and iterations (FK output, Jacobians).
#[derive(Default)]
pub(crate) struct Workspace {
    pose: HandPose,
    jacobians: HandJacobians,
}

/// How a frame's solve ended.
pub(crate) struct FrameSolution {
    pub(crate) state: FrameState,
    pub(crate) loss: LossBreakdown,
    pub(crate) iterations: usize,
}

impl FrameProblem<'_> {
    fn residual(
        &self,
        state: &FrameState,
        work: &mut Workspace,
        jacobian: Option<&mut Jacobian>,
    ) -> Residual {
        let w = self.weights;
        let (s_ee, s_delta) = (w.end_effector_per_m2.sqrt(), w.delta_per_rad2.sqrt());
        let (s_rot, s_height) = (
            w.wrist_rotation_per_rad2.sqrt(),
            w.wrist_height_per_m2.sqrt(),
        );
        let wrist = state.world_from_wrist(self.wrist_xy_m);
        let mut r = Residual::zeros();
        let turn = (state.wrist_rotation * self.previous_rotation.inverse()).scaled_axis();
        if let Some(jac) = jacobian {
            self.hand.forward_with_jacobians(
                &wrist,
                &state.q_rad,
                &mut work.pose,
                &mut work.jacobians,
            );
            jac.fill(0.0);
            for finger in Finger::ALL {
                let f = finger.index();
                let dome = &work.jacobians.dome_centre[f];
                let mut rows = jac.fixed_rows_mut::<3>(3 * f);
                rows.fixed_columns_mut::<JOINT_COUNT>(0)
                    .copy_from(&(dome.fixed_columns::<JOINT_COUNT>(0) * s_ee));
                rows.fixed_columns_mut::<3>(ROTATION_VARIABLE)
                    .copy_from(&(dome.fixed_columns::<3>(WRIST_ROTATION_COLUMN) * s_ee));
                rows.column_mut(HEIGHT_VARIABLE)
                    .copy_from(&(dome.column(WRIST_TRANSLATION_COLUMN + 2) * s_ee));
            }
            for k in 0..JOINT_COUNT {
                jac[(DELTA_ROW + k, k)] = s_delta;
            }
            jac.fixed_view_mut::<3, 3>(WRIST_ROTATION_ROW, ROTATION_VARIABLE)
                .copy_from(&(inverse_left_jacobian(&turn) * s_rot));
            jac[(WRIST_HEIGHT_ROW, HEIGHT_VARIABLE)] = s_height;
        } else {
            self.hand.forward(&wrist, &state.q_rad, &mut work.pose);
        }
        for f in 0..4 {
            let error = work.pose.dome_centre_world_m[f] - self.dome_targets_m[f];
            r.fixed_rows_mut::<3>(3 * f).copy_from(&(error * s_ee));
        }
        for k in 0..JOINT_COUNT {
            r[DELTA_ROW + k] = s_delta * (state.q_rad[k] - self.initial_q_rad[k]);
        }
        r.fixed_rows_mut::<3>(WRIST_ROTATION_ROW)
            .copy_from(&(turn * s_rot));
        r[WRIST_HEIGHT_ROW] = s_height * (state.wrist_height_m - self.previous_height_m);
        r
    }

    fn breakdown(r: &Residual) -> LossBreakdown {
        LossBreakdown {
            end_effector: r.fixed_rows::<12>(0).norm_squared(),
            delta: r.fixed_rows::<JOINT_COUNT>(DELTA_ROW).norm_squared(),
            wrist: r.fixed_rows::<4>(WRIST_ROTATION_ROW).norm_squared(),
        }
    }

    /// Levenberg-Marquardt from `start`, joints kept inside their limits (projection plus an
    /// active set: a joint on a limit whose gradient pushes it outwards is held for the step).
    pub(crate) fn solve(
        &self,
        start: FrameState,
        options: &SolverOptions,
        work: &mut Workspace,
    ) -> FrameSolution {
        let limits = self.hand.joint_limits_rad();
        let mut state = start;
        for (q, &(lower, upper)) in state.q_rad.iter_mut().zip(limits) {
            *q = q.clamp(lower, upper);
        }
        let mut jac = Jacobian::zeros();
        let mut r = self.residual(&state, work, Some(&mut jac));
        let mut cost = r.norm_squared();
        let mut damping = f64::NAN;
        let mut iterations = 0;
        while iterations < options.max_iterations {
            iterations += 1;
            let mut normal = jac.transpose() * jac;
            let mut gradient = jac.transpose() * r;
            if damping.is_nan() {
                damping = options.initial_damping * normal.trace() / VARIABLES as f64;
            }
            for (k, &(lower, upper)) in limits.iter().enumerate() {
                let q = state.q_rad[k];
                // Descent moves along -gradient: outwards at a limit means hold the joint.
                if (q <= lower && gradient[k] > 0.0) || (q >= upper && gradient[k] < 0.0) {
                    normal.row_mut(k).fill(0.0);
                    normal.column_mut(k).fill(0.0);
                    normal[(k, k)] = 1.0;
                    gradient[k] = 0.0;
                }
            }
            let mut accepted = false;
            let mut step_size = 0.0;
            let cost_before = cost;
            while !accepted && damping < 1e12 {
                let mut damped = normal;
                for k in 0..VARIABLES {
                    damped[(k, k)] += damping;
                }
                let Some(cholesky) = damped.cholesky() else {
                    damping *= 10.0;
                    continue;
                };
                let step = -cholesky.solve(&gradient);
                step_size = step.amax();
                let candidate = apply_step(&state, &step, limits);
                let candidate_r = self.residual(&candidate, work, None);
                let candidate_cost = candidate_r.norm_squared();
                if candidate_cost < cost {
                    state = candidate;
                    r = self.residual(&state, work, Some(&mut jac));
                    cost = candidate_cost;
                    damping = (damping / 3.0).max(1e-12);
                    accepted = true;
                } else {
                    damping *= 4.0;
                }
            }
            if !accepted
                || step_size < options.step_tolerance
                || cost_before - cost < options.relative_loss_tolerance * cost_before
            {
                break;
            }
        }
        FrameSolution {
            state,
            loss: Self::breakdown(&r),
            iterations,
        }
    }
}

fn apply_step(
    state: &FrameState,
    step: &SVector<f64, VARIABLES>,
    limits: &[(f64, f64); JOINT_COUNT],
) -> FrameState {
    let mut next = *state;
    for (k, q) in next.q_rad.iter_mut().enumerate() {
        *q = (*q + step[k]).clamp(limits[k].0, limits[k].1);
    }
    let turn: Vector3<f64> = step.fixed_rows::<3>(ROTATION_VARIABLE).into();
    next.wrist_rotation = UnitQuaternion::from_scaled_axis(turn) * state.wrist_rotation;
    next.wrist_height_m += step[HEIGHT_VARIABLE];
    next
}

/// d log(exp(d) exp(phi)) / d d at d = 0: the inverse left Jacobian of SO(3).
fn inverse_left_jacobian(phi: &Vector3<f64>) -> Matrix3<f64> {
    let theta = phi.norm();
    let cross = phi.cross_matrix();
    let coefficient = if theta < 1e-4 {
        1.0 / 12.0 + theta * theta / 720.0
    } else {
        1.0 / (theta * theta) - (1.0 + theta.cos()) / (2.0 * theta * theta.sin())
    };
    Matrix3::identity() - cross * 0.5 + cross * cross * coefficient
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn inverse_left_jacobian_matches_finite_differences() {
        for phi in [
            Vector3::new(0.3, -0.2, 0.5),
            Vector3::new(1e-6, 0.0, 2e-6),
            Vector3::new(-1.2, 0.4, 0.9),
        ] {
            let base = UnitQuaternion::from_scaled_axis(phi);
            let analytic = inverse_left_jacobian(&phi);
            for c in 0..3 {
                let h = 1e-6;
                let mut d = Vector3::zeros();
                d[c] = h;
                let plus = (UnitQuaternion::from_scaled_axis(d) * base).scaled_axis();
                let minus = (UnitQuaternion::from_scaled_axis(-d) * base).scaled_axis();
                let numeric = (plus - minus) / (2.0 * h);
                assert!(
                    (analytic.column(c) - numeric).norm() < 1e-6,
                    "{phi} column {c}"
                );
            }
        }
    }
}
