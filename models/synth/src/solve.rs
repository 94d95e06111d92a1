//! Per-frame Levenberg-Marquardt over 16 hand joints, wrist rotation and wrist height.
//!
//! Built for throughput: the normal equations are assembled directly from the block structure
//! (each dome depends only on its finger's 4 joints and the 4 wrist unknowns), the dome
//! Jacobians come from the forward-kinematics pose without the 17 keypoint Jacobians, a
//! candidate's pose is kept when it is accepted (no second FK), and a step whose predicted
//! decrease is negligible ends the frame without being evaluated. Nothing allocates.

use nalgebra::{
    Isometry3, Matrix3, Point3, SMatrix, SVector, Translation3, UnitQuaternion, Vector3,
};
use pptac_devices::{Finger, JOINT_COUNT};
use pptac_kinematics::{HandKinematics, HandPose};

/// Unknowns per frame: 16 joints, a wrist rotation increment (3), the wrist height (1).
pub(crate) const VARIABLES: usize = JOINT_COUNT + 4;
const ROTATION_VARIABLE: usize = JOINT_COUNT;
const HEIGHT_VARIABLE: usize = JOINT_COUNT + 3;
/// Residuals: 4 dome centres (12), 16 joint deviations, wrist rotation (3) and height (1).
const RESIDUALS: usize = 12 + JOINT_COUNT + 4;
const DELTA_ROW: usize = 12;
const WRIST_ROTATION_ROW: usize = 12 + JOINT_COUNT;
const WRIST_HEIGHT_ROW: usize = WRIST_ROTATION_ROW + 3;

pub(crate) type Residual = SVector<f64, RESIDUALS>;
pub(crate) type Normal = SMatrix<f64, VARIABLES, VARIABLES>;
pub(crate) type Gradient = SVector<f64, VARIABLES>;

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
    /// Stop when a step would lower the loss (accepted, or predicted by the local quadratic
    /// model) by less than this fraction of it.
    pub relative_loss_tolerance: f64,
}

impl SolverOptions {
    /// Tight tolerances and no extrapolation: the reference solution the fast defaults are
    /// compared with.
    pub fn converged() -> Self {
        Self {
            max_iterations: 100,
            initial_damping: 1e-3,
            step_tolerance: 1e-12,
            relative_loss_tolerance: 1e-12,
        }
    }
}

impl Default for SolverOptions {
    /// The fast settings of the dataset (see docs/synth.md for what they cost in loss).
    fn default() -> Self {
        Self {
            max_iterations: 30,
            initial_damping: 1e-6,
            step_tolerance: 1e-7,
            relative_loss_tolerance: 1e-5,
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

/// Scratch space reused over frames and iterations: the pose of the current state and of
/// the candidate being tried (their roles swap when the candidate is accepted, so that no
/// 2.5 kB pose is copied), and which state the current pose belongs to (the next frame starts
/// from this frame's solution: its FK is already there).
#[derive(Default)]
pub(crate) struct Workspace {
    poses: [HandPose; 2],
    current: usize,
    posed: Option<FrameState>,
}

impl Workspace {
    /// FK of the current state.
    pub(crate) fn pose(&self) -> &HandPose {
        &self.poses[self.current]
    }

    /// The candidate (FK in the other buffer) becomes the current state.
    fn accept(&mut self, candidate: FrameState) {
        self.current = 1 - self.current;
        self.posed = Some(candidate);
    }
}

/// Cholesky factor `L` (`a = L L^T`) of a small symmetric positive definite matrix, stored
/// row-major so that the inner products run over contiguous memory, with the reciprocals of
/// its diagonal (one division per row).
struct Cholesky<const N: usize> {
    l: [[f64; N]; N],
    inverse_diagonal: [f64; N],
}

impl<const N: usize> Cholesky<N> {
    /// `None` if `a` is not (numerically) positive definite.
    fn factor(a: &SMatrix<f64, N, N>) -> Option<Self> {
        let mut l = [[0.0f64; N]; N];
        let mut inverse_diagonal = [0.0f64; N];
        for i in 0..N {
            for j in 0..=i {
                let dot: f64 = l[i][..j].iter().zip(&l[j][..j]).map(|(x, y)| x * y).sum();
                let value = a[(i, j)] - dot;
                if i == j {
                    if value.is_nan() || value <= 0.0 {
                        return None;
                    }
                    let root = value.sqrt();
                    l[i][i] = root;
                    inverse_diagonal[i] = 1.0 / root;
                } else {
                    l[i][j] = value * inverse_diagonal[j];
                }
            }
        }
        Some(Self {
            l,
            inverse_diagonal,
        })
    }

    /// `a^-1 b`.
    fn solve(&self, b: &SVector<f64, N>) -> SVector<f64, N> {
        let mut y = [0.0f64; N];
        for i in 0..N {
            let dot: f64 = self.l[i][..i].iter().zip(&y[..i]).map(|(x, y)| x * y).sum();
            y[i] = (b[i] - dot) * self.inverse_diagonal[i];
        }
        let mut x = SVector::<f64, N>::zeros();
        for i in (0..N).rev() {
            let mut value = y[i];
            for k in i + 1..N {
                value -= self.l[k][i] * x[k];
            }
            x[i] = value * self.inverse_diagonal[i];
        }
        x
    }
}

/// Solves the (damped) normal equations `a x = b` through their block structure: the joints
/// of different fingers are coupled only through the 4 wrist unknowns, so each finger's 4x4
/// joint block is eliminated (Schur complement) and a 4x4 wrist system remains. About 5x
/// fewer operations than a dense 20x20 Cholesky. `None` if `a` is not positive definite.
fn block_solve(hand: &HandKinematics, a: &Normal, b: &Gradient) -> Option<Gradient> {
    type Block = SMatrix<f64, 4, 4>;
    type Part = SVector<f64, 4>;
    let wrist = ROTATION_VARIABLE;
    let mut schur: Block = a.fixed_view::<4, 4>(wrist, wrist).into_owned();
    let mut reduced: Part = b.fixed_rows::<4>(wrist).into_owned();
    let mut eliminated = [(Block::zeros(), Part::zeros()); 4];
    for (finger, slot) in Finger::ALL.iter().zip(&mut eliminated) {
        let chain = hand.chain(*finger);
        let joints = Block::from_fn(|r, c| a[(chain[r], chain[c])]);
        let coupling = Block::from_fn(|r, c| a[(chain[r], wrist + c)]);
        let rhs = Part::from_fn(|r, _| b[chain[r]]);
        let factor = Cholesky::factor(&joints)?;
        let solved_coupling = Block::from_columns(&[
            factor.solve(&coupling.column(0).into_owned()),
            factor.solve(&coupling.column(1).into_owned()),
            factor.solve(&coupling.column(2).into_owned()),
            factor.solve(&coupling.column(3).into_owned()),
        ]);
        let solved_rhs = factor.solve(&rhs);
        schur -= coupling.transpose() * solved_coupling;
        reduced -= coupling.transpose() * solved_rhs;
        *slot = (solved_coupling, solved_rhs);
    }
    let wrist_step = Cholesky::factor(&schur)?.solve(&reduced);
    let mut x = Gradient::zeros();
    x.fixed_rows_mut::<4>(wrist).copy_from(&wrist_step);
    for (finger, (solved_coupling, solved_rhs)) in Finger::ALL.iter().zip(&eliminated) {
        let joints_step = solved_rhs - solved_coupling * wrist_step;
        for (r, &k) in hand.chain(*finger).iter().enumerate() {
            x[k] = joints_step[r];
        }
    }
    Some(x)
}

/// How a frame's solve ended.
pub(crate) struct FrameSolution {
    pub(crate) state: FrameState,
    pub(crate) loss: LossBreakdown,
    pub(crate) iterations: usize,
}

/// Square roots of the weights: the residual scales.
struct Scales {
    end_effector: f64,
    delta: f64,
    rotation: f64,
    height: f64,
}

impl Scales {
    fn new(w: &LossWeights) -> Self {
        Self {
            end_effector: w.end_effector_per_m2.sqrt(),
            delta: w.delta_per_rad2.sqrt(),
            rotation: w.wrist_rotation_per_rad2.sqrt(),
            height: w.wrist_height_per_m2.sqrt(),
        }
    }
}

impl FrameProblem<'_> {
    /// Rotation from the previous frame's wrist to `state`'s, as a rotation vector.
    fn turn(&self, state: &FrameState) -> Vector3<f64> {
        (state.wrist_rotation * self.previous_rotation.inverse()).scaled_axis()
    }

    /// The weighted residuals of `state` as the current state of `work`: its FK is computed
    /// into `work.pose()` unless that already holds it.
    pub(crate) fn evaluate(&self, state: &FrameState, work: &mut Workspace) -> Residual {
        if work.posed.as_ref() != Some(state) {
            let pose = &mut work.poses[work.current];
            self.hand
                .forward(&state.world_from_wrist(self.wrist_xy_m), &state.q_rad, pose);
            work.posed = Some(*state);
        }
        self.residual_of(state, work.pose())
    }

    /// The weighted residuals of a candidate, its FK computed into the spare buffer (see
    /// [`Workspace::accept`]).
    fn evaluate_candidate(&self, state: &FrameState, work: &mut Workspace) -> Residual {
        let pose = &mut work.poses[1 - work.current];
        self.hand
            .forward(&state.world_from_wrist(self.wrist_xy_m), &state.q_rad, pose);
        self.residual_of(state, &work.poses[1 - work.current])
    }

    /// The weighted residuals of `state`, whose FK is `pose`.
    fn residual_of(&self, state: &FrameState, pose: &HandPose) -> Residual {
        let s = Scales::new(self.weights);
        let mut r = Residual::zeros();
        for f in 0..4 {
            let error = pose.dome_centre_world_m[f] - self.dome_targets_m[f];
            r.fixed_rows_mut::<3>(3 * f)
                .copy_from(&(error * s.end_effector));
        }
        for k in 0..JOINT_COUNT {
            r[DELTA_ROW + k] = s.delta * (state.q_rad[k] - self.initial_q_rad[k]);
        }
        r.fixed_rows_mut::<3>(WRIST_ROTATION_ROW)
            .copy_from(&(self.turn(state) * s.rotation));
        r[WRIST_HEIGHT_ROW] = s.height * (state.wrist_height_m - self.previous_height_m);
        r
    }

    /// `J^T J` and `J^T r` at `state` (whose FK is `pose`, residuals `r`), assembled per
    /// finger: dome f depends only on its chain's 4 joints and the 4 wrist unknowns.
    pub(crate) fn normal_equations(
        &self,
        state: &FrameState,
        pose: &HandPose,
        r: &Residual,
    ) -> (Normal, Gradient) {
        let mut normal = Normal::zeros();
        let gradient = self.assemble(state, pose, r, Some(&mut normal));
        (normal, gradient)
    }

    /// `J^T r` alone (half the gradient of the loss), for first-order solvers.
    pub(crate) fn gradient(&self, state: &FrameState, pose: &HandPose, r: &Residual) -> Gradient {
        self.assemble(state, pose, r, None)
    }

    fn assemble(
        &self,
        state: &FrameState,
        pose: &HandPose,
        r: &Residual,
        mut normal: Option<&mut Normal>,
    ) -> Gradient {
        let s = Scales::new(self.weights);
        let mut gradient = Gradient::zeros();
        let wrist_m = pose.world_from_wrist.translation.vector;
        for finger in Finger::ALL {
            let f = finger.index();
            let chain = self.hand.chain(finger);
            let centre = pose.dome_centre_world_m[f];
            let mut block = SMatrix::<f64, 3, 8>::zeros();
            for (c, &k) in chain.iter().enumerate() {
                let lever = centre - pose.joint_origin_world_m[k];
                block.set_column(
                    c,
                    &(pose.joint_axis_world[k].cross(&lever) * s.end_effector),
                );
            }
            // d(centre)/dw = w x (centre - wrist) for a world rotation vector w.
            let arm = (centre.coords - wrist_m) * s.end_effector;
            block.fixed_columns_mut::<3>(4).copy_from(&Matrix3::new(
                0.0, arm.z, -arm.y, -arm.z, 0.0, arm.x, arm.y, -arm.x, 0.0,
            ));
            block[(2, 7)] = s.end_effector;
            let index = [
                chain[0],
                chain[1],
                chain[2],
                chain[3],
                ROTATION_VARIABLE,
                ROTATION_VARIABLE + 1,
                ROTATION_VARIABLE + 2,
                HEIGHT_VARIABLE,
            ];
            let local_gradient = block.transpose() * r.fixed_rows::<3>(3 * f);
            for (a, &ia) in index.iter().enumerate() {
                gradient[ia] += local_gradient[a];
            }
            if let Some(normal) = normal.as_deref_mut() {
                let local_normal = block.transpose() * block;
                for (a, &ia) in index.iter().enumerate() {
                    for (b, &ib) in index.iter().enumerate() {
                        normal[(ia, ib)] += local_normal[(a, b)];
                    }
                }
            }
        }
        for k in 0..JOINT_COUNT {
            gradient[k] += s.delta * r[DELTA_ROW + k];
        }
        let rotation = inverse_left_jacobian(&self.turn(state)) * s.rotation;
        let rotation_gradient = rotation.transpose() * r.fixed_rows::<3>(WRIST_ROTATION_ROW);
        let mut g = gradient.fixed_rows_mut::<3>(ROTATION_VARIABLE);
        g += rotation_gradient;
        gradient[HEIGHT_VARIABLE] += s.height * r[WRIST_HEIGHT_ROW];
        if let Some(normal) = normal {
            for k in 0..JOINT_COUNT {
                normal[(k, k)] += s.delta * s.delta;
            }
            let mut rotation_block =
                normal.fixed_view_mut::<3, 3>(ROTATION_VARIABLE, ROTATION_VARIABLE);
            rotation_block += rotation.transpose() * rotation;
            normal[(HEIGHT_VARIABLE, HEIGHT_VARIABLE)] += s.height * s.height;
        }
        gradient
    }

    pub(crate) fn breakdown(r: &Residual) -> LossBreakdown {
        LossBreakdown {
            end_effector: r.fixed_rows::<12>(0).norm_squared(),
            delta: r.fixed_rows::<JOINT_COUNT>(DELTA_ROW).norm_squared(),
            wrist: r.fixed_rows::<4>(WRIST_ROTATION_ROW).norm_squared(),
        }
    }

    /// Levenberg-Marquardt from `start`, joints kept inside their limits (projection plus an
    /// active set: a joint on a limit whose gradient pushes it outwards is held for the step).
    /// On return `work.pose()` is the FK of the returned state.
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
        let mut r = self.evaluate(&state, work);
        let mut cost = r.norm_squared();
        let mut damping = f64::NAN;
        let mut iterations = 0;
        'outer: while iterations < options.max_iterations {
            iterations += 1;
            let (mut normal, mut gradient) = self.normal_equations(&state, work.pose(), &r);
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
            let cost_before = cost;
            let mut first_try = true;
            loop {
                if damping.is_nan() || damping >= 1e12 {
                    break 'outer;
                }
                let mut damped = normal;
                for k in 0..VARIABLES {
                    damped[(k, k)] += damping;
                }
                let Some(step) = block_solve(self.hand, &damped, &gradient) else {
                    damping *= 10.0;
                    continue;
                };
                let step = -step;
                // Decrease the Gauss-Newton model predicts: -(2 g.s + s^T N s).
                let predicted = -(2.0 * gradient.dot(&step) + (normal * step).dot(&step));
                // A negligible predicted gain ends the frame only for the least-damped step:
                // after a rejection the step is shrunk on purpose, not converged.
                if first_try
                    && (step.amax() < options.step_tolerance
                        || predicted < options.relative_loss_tolerance * cost_before)
                {
                    break 'outer;
                }
                first_try = false;
                let candidate = apply_step(&state, &step, limits);
                let candidate_r = self.evaluate_candidate(&candidate, work);
                let candidate_cost = candidate_r.norm_squared();
                if candidate_cost < cost {
                    state = candidate;
                    work.accept(candidate);
                    r = candidate_r;
                    cost = candidate_cost;
                    damping = (damping / 3.0).max(1e-12);
                    break;
                }
                damping *= 4.0;
            }
            if cost_before - cost < options.relative_loss_tolerance * cost_before {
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

pub(crate) fn apply_step(
    state: &FrameState,
    step: &Gradient,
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
    use pptac_kinematics::{HandJacobians, WRIST_ROTATION_COLUMN, WRIST_TRANSLATION_COLUMN};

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

    #[test]
    fn small_cholesky_solves() {
        let small = SMatrix::<f64, 4, 4>::from_fn(|i, j| if i == j { 2.0 } else { 0.5 });
        let v = SVector::<f64, 4>::new(1.0, -2.0, 0.5, 3.0);
        let x = Cholesky::factor(&small).unwrap().solve(&v);
        assert!((small * x - v).amax() < 1e-12);
        assert!(Cholesky::factor(&(-small)).is_none());
    }

    /// The block-assembled normal equations equal J^T J and J^T r of the dense Jacobian built
    /// from the kinematics crate's own dome Jacobians, and the block solve a dense solve.
    #[test]
    fn block_normal_equations_match_the_dense_jacobian() {
        let hand = HandKinematics::pptac().unwrap();
        let weights = LossWeights::default();
        let targets = [
            Point3::new(0.1, 0.05, 0.01),
            Point3::new(0.2, 0.06, 0.02),
            Point3::new(0.2, 0.0, 0.015),
            Point3::new(0.2, -0.05, 0.0),
        ];
        let initial = [0.2; JOINT_COUNT];
        let problem = FrameProblem {
            hand: &hand,
            weights: &weights,
            wrist_xy_m: [0.01, -0.02],
            dome_targets_m: &targets,
            initial_q_rad: &initial,
            previous_rotation: UnitQuaternion::from_euler_angles(0.1, 1.5, 0.2),
            previous_height_m: 0.1,
        };
        let state = FrameState {
            q_rad: std::array::from_fn(|k| 0.3 + 0.02 * k as f64),
            wrist_rotation: UnitQuaternion::from_euler_angles(0.15, 1.45, 0.25),
            wrist_height_m: 0.12,
        };
        let mut work = Workspace::default();
        let r = problem.evaluate(&state, &mut work);
        let pose = work.pose().clone();
        let (normal, gradient) = problem.normal_equations(&state, &pose, &r);

        let mut jacobians = HandJacobians::default();
        hand.jacobians(&pose, &mut jacobians);
        let s = Scales::new(&weights);
        let mut jac = SMatrix::<f64, RESIDUALS, VARIABLES>::zeros();
        for f in 0..4 {
            let dome = &jacobians.dome_centre[f];
            let mut rows = jac.fixed_rows_mut::<3>(3 * f);
            rows.fixed_columns_mut::<JOINT_COUNT>(0)
                .copy_from(&(dome.fixed_columns::<JOINT_COUNT>(0) * s.end_effector));
            rows.fixed_columns_mut::<3>(ROTATION_VARIABLE)
                .copy_from(&(dome.fixed_columns::<3>(WRIST_ROTATION_COLUMN) * s.end_effector));
            rows.column_mut(HEIGHT_VARIABLE)
                .copy_from(&(dome.column(WRIST_TRANSLATION_COLUMN + 2) * s.end_effector));
        }
        for k in 0..JOINT_COUNT {
            jac[(DELTA_ROW + k, k)] = s.delta;
        }
        jac.fixed_view_mut::<3, 3>(WRIST_ROTATION_ROW, ROTATION_VARIABLE)
            .copy_from(&(inverse_left_jacobian(&problem.turn(&state)) * s.rotation));
        jac[(WRIST_HEIGHT_ROW, HEIGHT_VARIABLE)] = s.height;
        let dense_normal = jac.transpose() * jac;
        let dense_gradient = jac.transpose() * r;
        assert!((normal - dense_normal).amax() < 1e-9 * dense_normal.amax());
        assert!((gradient - dense_gradient).amax() < 1e-9 * dense_gradient.amax());
        // The block (Schur complement) solve equals a dense Cholesky solve of the same system.
        let damped = normal + Normal::identity() * 1e-3;
        let ours = block_solve(&hand, &damped, &gradient).unwrap();
        let reference = damped.cholesky().unwrap().solve(&gradient);
        assert!((ours - reference).amax() < 1e-8 * reference.amax());
        assert!(block_solve(&hand, &(-damped), &gradient).is_none());
    }
}
