//! One control tick of the hand against the emulator: a sync read of the 10-byte present
//! block (current, velocity, position) from 16 motors plus a sync write of 16 goal
//! positions, at 4 Mbps and at 1 Mbps with the emulator simulating wire time, and once
//! without wire time (the software's own cost on this machine).
//!
//! `cargo bench -p pptac-dynamixel --bench roundtrip` (add `-- 5000` for more ticks).

use std::time::{Duration, Instant};

use pptac_devices::{HandBus, JOINT_COUNT};
use pptac_dynamixel::{DynamixelHand, DynamixelHandConfig, EmulatorConfig, EmulatorHandle};

fn percentile(sorted: &[Duration], fraction: f64) -> Duration {
    let index = ((sorted.len() - 1) as f64 * fraction).round() as usize;
    sorted[index]
}

fn run(label: &str, baud: u32, simulate_wire_time: bool, ticks: usize) {
    let link = std::env::temp_dir().join(format!("pptac-dxl-bench-{}-{baud}", std::process::id()));
    let mut config = EmulatorConfig::hand(&link);
    config.baud = baud;
    config.simulate_wire_time = simulate_wire_time;
    let emulator = EmulatorHandle::spawn(config).expect("emulator starts");
    let hand_config = DynamixelHandConfig {
        port: link.to_string_lossy().into_owned(),
        baud,
        ..DynamixelHandConfig::default()
    };
    let mut hand = DynamixelHand::open(hand_config).expect("hand opens");
    hand.set_torque_enabled(true).expect("torque on");
    let mut samples = Vec::with_capacity(ticks);
    for tick in 0..ticks + 50 {
        let goal = [0.2 * ((tick as f64) * 0.01).sin(); JOINT_COUNT];
        let start = Instant::now();
        hand.read_state().expect("sync read");
        hand.write_goal_positions(&goal).expect("sync write");
        let elapsed = start.elapsed();
        if tick >= 50 {
            samples.push(elapsed);
        }
    }
    samples.sort_unstable();
    let us = |duration: Duration| duration.as_secs_f64() * 1e6;
    // Bytes on the wire each tick: sync read 30 out + 16 x 21 back, sync write 94 out.
    let wire_us = (30 + 16 * 21 + 94) as f64 * 10.0 / f64::from(baud) * 1e6;
    println!(
        "{label:<28} ticks {ticks:>5}  p50 {:>7.0} us  p99 {:>7.0} us  max {:>7.0} us  (wire alone {wire_us:.0} us)",
        us(percentile(&samples, 0.5)),
        us(percentile(&samples, 0.99)),
        us(*samples.last().expect("samples")),
    );
    let stats = hand.bus_mut().stats();
    if stats.retries > 0 || stats.timeouts > 0 {
        println!("  retries {} timeouts {}", stats.retries, stats.timeouts);
    }
    if simulate_wire_time {
        // What a silent motor costs: every attempt waits out its timeout.
        emulator.control().set_dead(11, true);
        let start = Instant::now();
        let failed = hand.read_state().is_err();
        println!(
            "  motor 11 silent: read_state {} after {:.1} ms (retries {}, margin {} us)",
            if failed { "failed" } else { "passed" },
            start.elapsed().as_secs_f64() * 1e3,
            hand.config().retries,
            hand.config().timeout_margin_us,
        );
    }
    drop(hand);
    emulator.stop().expect("emulator stops");
}

fn main() {
    // `cargo bench` passes `--bench`; a plain number sets the tick count.
    let ticks = std::env::args()
        .skip(1)
        .find_map(|arg| arg.parse().ok())
        .unwrap_or(2000);
    println!("sync read (16 x 10 bytes from 126) + sync write (16 goals), against the emulator");
    run("4 Mbps, wire time simulated", 4_000_000, true, ticks);
    run("1 Mbps, wire time simulated", 1_000_000, true, ticks);
    run("4 Mbps, no wire time", 4_000_000, false, ticks);
}
