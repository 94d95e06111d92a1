//! The first-order baseline of the benchmark: plain gradient descent with momentum on the
//! same per-frame loss, the same warm start and the same joint-limit projection as the
//! Levenberg-Marquardt solver (what a PyTorch `SGD` optimiser over the frame's unknowns does).

use crate::solve::{FrameProblem, FrameSolution, FrameState, Workspace, apply_step};

/// Settings of the gradient-descent baseline.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SgdOptions {
    /// Step per unit gradient of the loss (rad or m per loss unit per unknown unit).
    pub learning_rate: f64,
    /// Heavy-ball momentum.
    pub momentum: f64,
    /// Iterations per frame (each one forward kinematics and one gradient).
    pub iterations: usize,
}

impl Default for SgdOptions {
    /// Largest stable rate found by hand for the default weights (the loss's curvature along
    /// the dome directions is ~1e4 per rad^2), momentum 0.9.
    fn default() -> Self {
        Self {
            learning_rate: 2e-7,
            momentum: 0.9,
            iterations: 200,
        }
    }
}

impl FrameProblem<'_> {
    /// `options.iterations` steps of gradient descent with momentum from `start`; returns the
    /// best state seen (its FK in `work.pose()`).
    pub(crate) fn solve_sgd(
        &self,
        start: FrameState,
        options: &SgdOptions,
        work: &mut Workspace,
    ) -> FrameSolution {
        let limits = self.hand.joint_limits_rad();
        let mut state = start;
        for (q, &(lower, upper)) in state.q_rad.iter_mut().zip(limits) {
            *q = q.clamp(lower, upper);
        }
        let mut velocity = crate::solve::Gradient::zeros();
        let mut r = self.evaluate(&state, work);
        let mut best = (r.norm_squared(), state, r);
        for _ in 0..options.iterations {
            // d(loss)/dx = 2 J^T r.
            let gradient = self.gradient(&state, work.pose(), &r) * 2.0;
            velocity = velocity * options.momentum + gradient;
            state = apply_step(&state, &(-options.learning_rate * velocity), limits);
            r = self.evaluate(&state, work);
            let cost = r.norm_squared();
            if cost < best.0 {
                best = (cost, state, r);
            }
        }
        let (_, state, r) = best;
        self.evaluate(&state, work);
        FrameSolution {
            state,
            loss: Self::breakdown(&r),
            iterations: options.iterations,
        }
    }
}

/// [`crate::synthesize`] with the gradient-descent baseline as the per-frame solver (same warm
/// start as the previous frame, no extrapolation).
pub fn synthesize_sgd(
    hand: &pptac_kinematics::HandKinematics,
    motion: &crate::PinchMotion,
    terrain: &crate::Terrain,
    weights: &crate::LossWeights,
    options: &SgdOptions,
) -> Vec<crate::SynthFrame> {
    let targets = motion.dome_targets(hand, terrain);
    let mut frames = Vec::with_capacity(targets.len());
    crate::run_frames(
        hand,
        motion,
        &targets,
        weights,
        |problem, start, work| problem.solve_sgd(start, options, work),
        |frame, _| frames.push(frame),
    );
    frames
}
