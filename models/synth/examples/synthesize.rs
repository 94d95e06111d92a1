//! Stand-alone dataset run until the `pptac synth` CLI is wired:
//! `cargo run --release -p pptac-synth --example synthesize -- COUNT OUT_DIR [SEED [THREADS]]`.

use std::sync::Mutex;
use std::time::Instant;

use pptac_synth::{SynthConfig, run_synthesis};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let (Some(count), Some(out)) = (args.first(), args.get(1)) else {
        eprintln!("usage: synthesize COUNT OUT_DIR [SEED [THREADS]]");
        std::process::exit(2);
    };
    let mut config = SynthConfig::new(
        count.parse()?,
        out,
        args.get(2).map_or(Ok(0), |s| s.parse())?,
    );
    config.threads = args.get(3).map(|t| t.parse()).transpose()?;
    let last_print = Mutex::new(Instant::now());
    let report = run_synthesis(config, &|p| {
        let Ok(mut last) = last_print.lock() else {
            return;
        };
        if last.elapsed().as_secs_f64() >= 5.0 || p.done == p.total {
            *last = Instant::now();
            eprintln!(
                "{}/{} done, {} dropped, {:.0} /s, eta {:.0} s",
                p.done, p.total, p.dropped, p.per_second, p.eta_s
            );
        }
    })?;
    println!("{report}");
    Ok(())
}
