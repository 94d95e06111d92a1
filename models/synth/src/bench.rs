//! `pptac bench synth`: throughput of the trajectory synthesis (no I/O), the loss
//! distribution, the filter's drop counts, and Levenberg-Marquardt against the
//! gradient-descent baseline on the same frames.

use std::collections::BTreeMap;
use std::time::Instant;

use pptac_kinematics::HandKinematics;
use rayon::prelude::*;

use crate::solve::{FrameProblem, FrameSolution, FrameState, Workspace};
use crate::{
    LossWeights, PinchMotion, SgdOptions, SolverOptions, SynthError, Terrain, TerrainMix,
    TrajectoryMeta, TrajectoryOptions, TrajectorySpec, synthesize_trajectory,
};

/// What the benchmark runs.
#[derive(Debug, Clone, PartialEq)]
pub struct BenchConfig {
    /// Trajectories of the throughput run (all threads).
    pub trajectories: u64,
    /// Threads of the throughput run; `None`: one per core.
    pub threads: Option<usize>,
    /// Dataset seed of the throughput run.
    pub seed: u64,
    /// Random terrains of the solver comparison (their 99 frame problems after the first,
    /// anchored on the LM trajectory, solved by every solver).
    pub comparison_terrains: u64,
    /// The gradient-descent baseline; compared at `iterations` and 10x that.
    pub sgd: SgdOptions,
}

impl Default for BenchConfig {
    fn default() -> Self {
        Self {
            trajectories: 2000,
            threads: None,
            seed: 1,
            comparison_terrains: 10,
            sgd: SgdOptions::default(),
        }
    }
}

/// One solver's figures over the comparison's frame problems.
#[derive(Debug, Clone, PartialEq)]
pub struct SolverFigures {
    /// Which solver and settings.
    pub name: String,
    /// Wall time per frame problem x 100 frames, milliseconds (one thread).
    pub ms_per_trajectory: f64,
    /// Mean over the frame problems of the loss reached.
    pub mean_loss: f64,
    /// Worst dome-centre error over all frames, millimetres.
    pub max_dome_error_mm: f64,
    /// Mean iterations per frame.
    pub mean_iterations: f64,
}

/// What the benchmark measured.
#[derive(Debug, Clone, PartialEq)]
pub struct BenchReport {
    /// Threads of the throughput run.
    pub threads: usize,
    /// Trajectories of the throughput run.
    pub trajectories: u64,
    /// Trajectories per second, all threads (solve, state assembly, filter; no I/O).
    pub trajectories_per_s: f64,
    /// Seconds 500 000 trajectories would take at that rate.
    pub seconds_for_500k: f64,
    /// Mean per-frame loss over trajectories: 5th, 50th, 95th percentile, maximum.
    pub mean_loss_percentiles: [f64; 4],
    /// Worst dome error per trajectory, millimetres: 50th, 95th percentile, maximum.
    pub max_dome_error_mm_percentiles: [f64; 3],
    /// Mean LM iterations per frame.
    pub mean_iterations: f64,
    /// Trajectories dropped per reason (`kept` counts the others).
    pub outcomes: BTreeMap<String, u64>,
    /// LM (fast and converged settings) and gradient descent on the same terrains.
    pub solvers: Vec<SolverFigures>,
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    sorted[(((sorted.len() - 1) as f64) * p).round() as usize]
}

/// One frame problem of a reference trajectory: its targets and the state it starts from
/// and is anchored on (the reference's previous frame).
struct FrameCase {
    targets: [nalgebra::Point3<f64>; 4],
    previous: FrameState,
}

/// Every solver on the same frame problems: frames 1..99 of each terrain's LM trajectory,
/// each anchored on and started from the LM solution of the frame before. (Comparing whole
/// trajectories would not compare like with like: each frame's loss is measured from the
/// previous frame, which differs between solvers.)
pub(crate) fn compare_solvers(
    hand: &HandKinematics,
    nominal: &PinchMotion,
    terrains: &[Terrain],
    weights: &LossWeights,
    sgd: &SgdOptions,
) -> Vec<SolverFigures> {
    let xy = [
        nominal.initial_wrist_position_m.x,
        nominal.initial_wrist_position_m.y,
    ];
    let mut cases = Vec::new();
    for terrain in terrains {
        let targets = nominal.dome_targets(hand, terrain);
        let mut previous: Option<FrameState> = None;
        crate::synthesize_with(
            hand,
            nominal,
            &targets,
            weights,
            &SolverOptions::default(),
            |frame, _| {
                let state = FrameState {
                    q_rad: frame.q_rad,
                    wrist_rotation: frame.world_from_wrist.rotation,
                    wrist_height_m: frame.wrist_height_m,
                };
                if let Some(previous) = previous {
                    cases.push(FrameCase {
                        targets: frame.dome_target_world_m,
                        previous,
                    });
                }
                previous = Some(state);
            },
        );
    }
    let frames_per_trajectory = nominal.frame_count as f64;
    let run =
        |name: String,
         solve: &dyn Fn(&FrameProblem<'_>, FrameState, &mut Workspace) -> FrameSolution| {
            let mut work = Workspace::default();
            let (mut loss, mut worst, mut iterations) = (0.0, 0.0f64, 0);
            let start = Instant::now();
            for case in &cases {
                let problem = FrameProblem {
                    hand,
                    weights,
                    wrist_xy_m: xy,
                    dome_targets_m: &case.targets,
                    initial_q_rad: &nominal.initial_q_rad,
                    previous_rotation: case.previous.wrist_rotation,
                    previous_height_m: case.previous.wrist_height_m,
                };
                let solution = solve(&problem, case.previous, &mut work);
                loss += solution.loss.total();
                iterations += solution.iterations;
                let pose = work.pose();
                for (c, t) in pose.dome_centre_world_m.iter().zip(&case.targets) {
                    worst = worst.max((c - t).norm());
                }
            }
            let seconds = start.elapsed().as_secs_f64();
            let n = cases.len().max(1) as f64;
            SolverFigures {
                name,
                ms_per_trajectory: seconds * 1e3 / n * frames_per_trajectory,
                mean_loss: loss / n,
                max_dome_error_mm: worst * 1e3,
                mean_iterations: iterations as f64 / n,
            }
        };
    let mut figures = Vec::new();
    for (name, options) in [
        (
            "Levenberg-Marquardt (dataset settings)",
            SolverOptions::default(),
        ),
        (
            "Levenberg-Marquardt (converged)",
            SolverOptions::converged(),
        ),
    ] {
        figures.push(run(name.to_owned(), &|p, s, w| p.solve(s, &options, w)));
    }
    for scale in [1, 10] {
        let options = SgdOptions {
            iterations: sgd.iterations * scale,
            ..*sgd
        };
        figures.push(run(
            format!(
                "gradient descent (lr {:e}, momentum {}, {} it/frame)",
                options.learning_rate, options.momentum, options.iterations
            ),
            &|p, s, w| p.solve_sgd(s, &options, w),
        ));
    }
    figures
}

/// Runs the benchmark (a few seconds with the defaults on two cores).
pub fn bench(config: &BenchConfig) -> Result<BenchReport, SynthError> {
    let hand = HandKinematics::pptac()?;
    let nominal = PinchMotion::nominal(&hand);
    let weights = LossWeights::default();

    let terrains: Vec<Terrain> = (0..config.comparison_terrains)
        .map(|seed| Terrain::random(1000 + seed))
        .collect();
    let solvers = compare_solvers(&hand, &nominal, &terrains, &weights, &config.sgd);

    let mut builder = rayon::ThreadPoolBuilder::new();
    if let Some(threads) = config.threads {
        builder = builder.num_threads(threads.max(1));
    }
    let pool = builder
        .build()
        .map_err(|e| SynthError::ThreadPool(e.to_string()))?;
    let pinch = nominal.pinch_frame(&hand);
    let mix = TerrainMix::default().weights();
    let options = TrajectoryOptions::default();
    let start = Instant::now();
    let metas: Vec<TrajectoryMeta> = pool.install(|| {
        (0..config.trajectories)
            .into_par_iter()
            .map_init(Vec::new, |states, index| {
                let spec = TrajectorySpec::sample(config.seed, index, &mix, (0.0, 0.003), pinch);
                synthesize_trajectory(&hand, &nominal, &spec, &options, states)
            })
            .collect()
    });
    let elapsed = start.elapsed().as_secs_f64();
    let per_s = config.trajectories as f64 / elapsed.max(1e-9);
    let mut losses: Vec<f64> = metas.iter().map(|m| m.mean_loss).collect();
    let mut errors: Vec<f64> = metas.iter().map(|m| m.max_dome_error_m * 1e3).collect();
    losses.sort_by(f64::total_cmp);
    errors.sort_by(f64::total_cmp);
    let mut outcomes = BTreeMap::new();
    for m in &metas {
        let reason = m.rejection.map_or("kept", |(r, _)| r.name());
        *outcomes.entry(reason.to_owned()).or_default() += 1;
    }
    Ok(BenchReport {
        threads: pool.current_num_threads(),
        trajectories: config.trajectories,
        trajectories_per_s: per_s,
        seconds_for_500k: 500_000.0 / per_s,
        mean_loss_percentiles: [0.05, 0.5, 0.95, 1.0].map(|p| percentile(&losses, p)),
        max_dome_error_mm_percentiles: [0.5, 0.95, 1.0].map(|p| percentile(&errors, p)),
        mean_iterations: metas.iter().map(|m| m.mean_iterations).sum::<f64>()
            / metas.len().max(1) as f64,
        outcomes,
        solvers,
    })
}

impl std::fmt::Display for BenchReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(
            f,
            "synthesis: {} trajectories on {} threads: {:.0} trajectories/s ({:.2} ms per trajectory per thread; 500 000 in {:.0} s)",
            self.trajectories,
            self.threads,
            self.trajectories_per_s,
            self.threads as f64 * 1e3 / self.trajectories_per_s,
            self.seconds_for_500k
        )?;
        let [p5, p50, p95, max] = self.mean_loss_percentiles;
        writeln!(
            f,
            "mean per-frame loss: p5 {p5:.4} p50 {p50:.4} p95 {p95:.4} max {max:.4}; LM iterations per frame {:.2}",
            self.mean_iterations
        )?;
        let [e50, e95, emax] = self.max_dome_error_mm_percentiles;
        writeln!(
            f,
            "worst dome error per trajectory: p50 {e50:.4} mm, p95 {e95:.4} mm, max {emax:.4} mm"
        )?;
        let outcomes: Vec<String> = self
            .outcomes
            .iter()
            .map(|(reason, n)| format!("{reason} {n}"))
            .collect();
        writeln!(f, "outcomes: {}", outcomes.join(", "))?;
        writeln!(
            f,
            "solvers on the same frame problems (one thread; time per 100 frames):"
        )?;
        for s in &self.solvers {
            writeln!(
                f,
                "  {:<62} {:>8.2} ms/trajectory  mean loss {:.5}  worst dome error {:.4} mm  {:.1} it/frame",
                s.name, s.ms_per_trajectory, s.mean_loss, s.max_dome_error_mm, s.mean_iterations
            )?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn levenberg_marquardt_beats_gradient_descent_on_the_same_frames() {
        let hand = HandKinematics::pptac().unwrap();
        let nominal = PinchMotion::nominal(&hand);
        let terrains = [Terrain::random(5), Terrain::random(6)];
        let sgd = SgdOptions {
            iterations: 300,
            ..SgdOptions::default()
        };
        let figures = compare_solvers(&hand, &nominal, &terrains, &LossWeights::default(), &sgd);
        for f in &figures {
            println!(
                "{}: mean loss {:.6}, worst {:.4} mm",
                f.name, f.mean_loss, f.max_dome_error_mm
            );
        }
        let (fast, converged) = (&figures[0], &figures[1]);
        assert!(fast.mean_loss <= converged.mean_loss * 1.001);
        for gradient_descent in &figures[2..] {
            assert!(fast.mean_loss < gradient_descent.mean_loss);
            assert!(fast.mean_iterations * 10.0 < gradient_descent.mean_iterations);
        }
    }
}
