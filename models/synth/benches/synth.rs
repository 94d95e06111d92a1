//! Time to synthesise one 100-frame pinch over a random terrain, printed in ms.
//! Run: `cargo bench -p pptac-synth --bench synth`.

use std::hint::black_box;
use std::time::Instant;

use pptac_kinematics::HandKinematics;
use pptac_synth::{LossWeights, PinchMotion, SolverOptions, Terrain, synthesize};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let hand = HandKinematics::pptac()?;
    let motion = PinchMotion::nominal(&hand);
    let (weights, options) = (LossWeights::default(), SolverOptions::default());
    let runs = 20;
    let mut best_ms = f64::INFINITY;
    let mut iterations = 0;
    for seed in 0..runs {
        let terrain = Terrain::random(seed);
        let start = Instant::now();
        let frames = black_box(synthesize(&hand, &motion, &terrain, &weights, &options));
        best_ms = best_ms.min(start.elapsed().as_secs_f64() * 1e3);
        iterations += frames.iter().map(|f| f.iterations).sum::<usize>();
    }
    println!(
        "synthesis of a {}-frame pinch: best {best_ms:.2} ms over {runs} terrains, {:.1} LM iterations per frame",
        motion.frame_count,
        iterations as f64 / (runs as usize * motion.frame_count) as f64
    );
    Ok(())
}
