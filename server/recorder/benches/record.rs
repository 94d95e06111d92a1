//! Sustained recording benchmark: four 640x480 sensors at 120 Hz plus state at 120 Hz,
//! paced in real time, for N seconds.
//!
//! `cargo bench -p pptac-recorder --bench record -- [SECONDS] [--level fastest|fast|balanced]
//! [--noise LEVELS] [--keep]`
//!
//! Prints the PNG cost per level, then for the sustained run: MB/s written, CPU time per
//! writer thread, queue high-water marks, push latency and dropped samples.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use pptac_devices::{Finger, LabTime, TactileFrame};
use pptac_recorder::synthetic::{dome_frame, state_sample};
use pptac_recorder::{
    PngLevel, Recorder, RecorderConfig, Recording, RecordingMeta, cpu, decode_grey_png,
    encode_grey_png,
};

const RATE_HZ: u64 = 120;
const POOL: u64 = 8;

struct Args {
    seconds: f64,
    level: PngLevel,
    noise: u8,
    keep: bool,
}

fn parse_args() -> Args {
    let mut args = Args {
        seconds: 10.0,
        level: PngLevel::Fastest,
        noise: 2,
        keep: false,
    };
    let mut it = std::env::args().skip(1);
    while let Some(arg) = it.next() {
        match arg.as_str() {
            "--level" => {
                args.level = match it.next().as_deref() {
                    Some("fast") => PngLevel::Fast,
                    Some("balanced") => PngLevel::Balanced,
                    _ => PngLevel::Fastest,
                }
            }
            "--noise" => args.noise = it.next().and_then(|v| v.parse().ok()).unwrap_or(2),
            "--keep" => args.keep = true,
            other => {
                if let Ok(seconds) = other.parse() {
                    args.seconds = seconds;
                }
            }
        }
    }
    args
}

/// Thread CPU time (not wall time: this machine is shared, wall time measures the others).
fn cpu_s_of(f: impl FnOnce()) -> f64 {
    let before = cpu::thread_cpu_ns().unwrap_or(0);
    f();
    cpu::thread_cpu_ns().unwrap_or(0).saturating_sub(before) as f64 * 1e-9
}

fn png_costs(frames: &[TactileFrame]) {
    const PASSES: usize = 3;
    println!(
        "PNG of one 640x480 frame (thread CPU time, mean over {} encodes):",
        PASSES * frames.len()
    );
    for level in [PngLevel::Fastest, PngLevel::Fast, PngLevel::Balanced] {
        let passes = if level == PngLevel::Balanced {
            1
        } else {
            PASSES
        };
        let mut out = Vec::new();
        let mut bytes = 0;
        let encode_s = cpu_s_of(|| {
            for _ in 0..passes {
                for f in frames {
                    encode_grey_png(f.width, f.height, &f.pixels, level, &mut out)
                        .unwrap_or_default();
                    bytes += out.len();
                }
            }
        });
        let encodes = (passes * frames.len()) as f64;
        let encode_ms = encode_s * 1e3 / encodes;
        let mut pixels = Vec::new();
        let decode_ms = cpu_s_of(|| {
            for _ in 0..10 {
                pixels = decode_grey_png(&out).unwrap_or_default().2;
            }
        }) * 1e3
            / 10.0;
        assert!(
            *pixels == *frames[frames.len() - 1].pixels,
            "PNG must be lossless"
        );
        let per_frame = bytes as f64 / encodes;
        println!(
            "  {level:?}: encode {encode_ms:.2} ms, decode {decode_ms:.2} ms, {:.0} kB ({:.1}% of raw); \
             4 x 120 Hz: {:.1} MB/s, {:.0}% of a core",
            per_frame / 1e3,
            100.0 * per_frame / (640.0 * 480.0),
            per_frame * 480.0 / 1e6,
            encode_ms * 480.0 / 10.0,
        );
    }
}

/// What the console does with a recording: open it, fetch frames, list frame times.
fn read_back(dir: &std::path::Path) {
    let mut recording = None;
    let open_s = cpu_s_of(|| recording = Recording::open(dir).ok());
    let Some(recording) = recording else {
        eprintln!("cannot open {}", dir.display());
        return;
    };
    let count = recording.frame_count(Finger::Thumb);
    if count == 0 {
        return;
    }
    let picks: Vec<u64> = (0..20).map(|i| (i * 7919) % count).collect();
    let random_s = cpu_s_of(|| {
        for n in &picks {
            let _ = recording.frame(Finger::Thumb, *n);
        }
    });
    let sequential_s = cpu_s_of(|| {
        for n in 0..count.min(120) {
            let _ = recording.frame(Finger::Thumb, n);
        }
    });
    let times_s = cpu_s_of(|| {
        let _ = recording.frame_times(Finger::Thumb);
    });
    println!(
        "read back (thread CPU): open {:.1} ms ({} state rows, {count} frames per sensor), \
         random frame {:.2} ms, sequential frame {:.2} ms, frame_times of one sensor {:.1} ms",
        open_s * 1e3,
        recording.state_count(),
        random_s * 1e3 / picks.len() as f64,
        sequential_s * 1e3 / count.min(120) as f64,
        times_s * 1e3
    );
}

fn main() {
    let args = parse_args();
    println!(
        "pptac-recorder record bench: 4 sensors 640x480 @ {RATE_HZ} Hz + state @ {RATE_HZ} Hz, \
         {} s, PNG {:?}, noise +-{} levels",
        args.seconds, args.level, args.noise
    );
    // Pre-generated frames, cycled: generating a frame costs more than recording it.
    let pool: Vec<Vec<TactileFrame>> = Finger::ALL
        .iter()
        .map(|s| {
            (0..POOL)
                .map(|k| dome_frame(*s, k, LabTime(0), 640, 480, args.noise))
                .collect()
        })
        .collect();
    png_costs(&pool[0]);

    let dir: PathBuf =
        std::env::temp_dir().join(format!("pptac-record-bench-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let config = RecorderConfig {
        png_level: args.level,
        ..RecorderConfig::default()
    };
    let meta = RecordingMeta::new(
        "bench",
        "benchmark",
        RATE_HZ as u32,
        "2026-01-01T00:00:00Z",
        LabTime(0),
    );
    let handle = match Recorder::start_with(&dir, meta, config) {
        Ok(handle) => handle,
        Err(e) => {
            eprintln!("cannot start recording in {}: {e}", dir.display());
            std::process::exit(1);
        }
    };
    let ticks = (args.seconds * RATE_HZ as f64) as u64;
    let period = Duration::from_nanos(1_000_000_000 / RATE_HZ);
    let process_cpu_start = cpu::process_cpu_ns().unwrap_or(0);
    let caller_cpu_start = cpu::thread_cpu_ns().unwrap_or(0);
    let started = Instant::now();
    let mut push_max = Duration::ZERO;
    let mut push_total = Duration::ZERO;
    let mut late_ticks = 0;
    for tick in 0..ticks {
        let due = started + period * tick as u32;
        let now = Instant::now();
        if now < due {
            std::thread::sleep(due - now);
        } else if now - due > period {
            late_ticks += 1;
        }
        let time = LabTime(tick * 1_000_000_000 / RATE_HZ);
        let push_started = Instant::now();
        for (sensor, frames) in pool.iter().enumerate() {
            let mut frame = frames[(tick % POOL) as usize].clone();
            frame.sequence = tick;
            frame.captured_at = LabTime(time.0 + sensor as u64 * 500_000);
            handle.push_frame(&frame);
        }
        handle.push_state(&state_sample(tick, time));
        if tick % RATE_HZ == 0 {
            handle.push_event(time, "bench", &format!("second {}", tick / RATE_HZ));
        }
        let push = push_started.elapsed();
        push_max = push_max.max(push);
        push_total += push;
    }
    let pushing = started.elapsed().as_secs_f64();
    let caller_cpu = cpu::thread_cpu_ns()
        .unwrap_or(0)
        .saturating_sub(caller_cpu_start);
    let summary = match handle.stop() {
        Ok(summary) => summary,
        Err(e) => {
            eprintln!("stop failed: {e}");
            std::process::exit(1);
        }
    };
    let total = started.elapsed().as_secs_f64();
    let process_cpu = cpu::process_cpu_ns()
        .unwrap_or(0)
        .saturating_sub(process_cpu_start);
    let bytes: u64 = summary
        .stats
        .streams
        .values()
        .map(|s| s.bytes_written)
        .sum();
    let frames_bytes: u64 = Finger::ALL
        .iter()
        .map(|s| summary.stats.streams[s.name()].bytes_written)
        .sum();
    let raw = 4.0 * 640.0 * 480.0 * RATE_HZ as f64;
    println!(
        "sustained: {pushing:.2} s of pushing, stop after {:.2} s more; {late_ticks} ticks late by > 1 period",
        total - pushing
    );
    println!(
        "  written {:.1} MB: {:.1} MB/s (frames {:.1} MB/s = {:.1}% of the {:.1} MB/s raw)",
        bytes as f64 / 1e6,
        bytes as f64 / 1e6 / pushing,
        frames_bytes as f64 / 1e6 / pushing,
        100.0 * frames_bytes as f64 / (raw * pushing),
        raw / 1e6
    );
    println!(
        "  CPU: process {:.2} s ({:.0}% of one core); pushing thread {:.1} us CPU per tick (pacing included); \
         push wall time per tick (4 frames + state): mean {:.1} us, max {:.2} ms",
        process_cpu as f64 * 1e-9,
        100.0 * process_cpu as f64 * 1e-9 / total,
        caller_cpu as f64 * 1e-3 / ticks.max(1) as f64,
        push_total.as_secs_f64() * 1e6 / ticks.max(1) as f64,
        push_max.as_secs_f64() * 1e3
    );
    println!(
        "  {:<7} {:>8} {:>8} {:>8} {:>10} {:>9} {:>11} {:>10}",
        "stream", "queued", "written", "dropped", "high-water", "capacity", "cpu s", "cpu %core"
    );
    for (name, s) in &summary.stats.streams {
        println!(
            "  {:<7} {:>8} {:>8} {:>8} {:>10} {:>9} {:>11.3} {:>10.1}",
            name,
            s.queued,
            s.written,
            s.dropped,
            s.queue_high_water,
            s.queue_capacity,
            s.cpu_time_s,
            100.0 * s.cpu_time_s / total
        );
    }
    println!(
        "  dropped total: {} ({})",
        summary.stats.dropped_total(),
        if summary.stats.dropped_total() == 0 {
            "none".to_owned()
        } else {
            summary.stats.warning().unwrap_or_default()
        }
    );
    read_back(&dir);
    if args.keep {
        println!("  kept {}", dir.display());
    } else {
        let _ = std::fs::remove_dir_all(&dir);
    }
}
