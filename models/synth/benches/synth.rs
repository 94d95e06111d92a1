//! `pptac_synth::bench`: trajectories per second (all cores, no I/O), the loss and accuracy
//! distribution, the filter's outcomes, and Levenberg-Marquardt against gradient descent.
//! Run: `cargo bench -p pptac-synth --bench synth [-- TRAJECTORIES [THREADS]]`.

use pptac_synth::{BenchConfig, bench};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1).filter(|a| !a.starts_with('-'));
    let mut config = BenchConfig::default();
    if let Some(n) = args.next() {
        config.trajectories = n.parse()?;
    }
    if let Some(t) = args.next() {
        config.threads = Some(t.parse()?);
    }
    print!("{}", bench(&config)?);
    Ok(())
}
