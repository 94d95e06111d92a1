//! `pptac bench loop`: the control loop's period and the lab's CPU on the simulated lab, phase
//! by phase: idle (no client: what an idle lab costs), four domes pressed 2 mm deep, 50
//! WebSocket state clients + 1 that never reads, a console's clients (state at 30 Hz and two
//! map streams at 40 maps/s a sensor), and grasp trials with the policy running under those
//! clients (slip and policy workers busy).

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use anyhow::Context;
use futures_util::StreamExt;
use pptac_devices::Finger;
use pptac_lab::{LabConfig, LoopHandle};
use pptac_protocol::LoopTiming;

use super::BenchLab;

/// Ball radius pressed into each dome in the pressed-domes phase, mm.
const PRESS_RADIUS_MM: f64 = 8.0;
/// Depth of that press, mm (the calibration jig's deepest).
const PRESS_DEPTH_MM: f64 = 2.0;
/// Map rate a console asks for, Hz (the web console's default).
const CONSOLE_MAP_RATE_HZ: f64 = 40.0;
/// Map streams of the console-like phase (a console and a second tab).
const CONSOLE_MAP_CLIENTS: usize = 2;

/// What `pptac bench loop` measures.
#[derive(Debug, Clone, Copy)]
pub struct LoopBench {
    /// Seconds per phase.
    pub seconds: f64,
    /// WebSocket state clients of the state-clients phase.
    pub clients: usize,
    /// State rate each of them asks for, Hz.
    pub client_rate_hz: f64,
    /// Control-loop rate, Hz.
    pub rate_hz: f64,
    /// The policy's ONNX Runtime threads in the trials phase (`[policy] threads`; `None`:
    /// chosen from the CPU).
    pub policy_threads: Option<usize>,
}

/// The loop's timing over a phase and what the process used meanwhile.
struct PhaseFigures {
    /// The worst of the timing windows sampled during the phase (each the last 1024 ticks).
    worst: LoopTiming,
    /// Overruns during the phase.
    overruns: u64,
    /// Ticks per second over the phase.
    ticks_per_s: f64,
    /// Cores the whole process used (CPU seconds per second).
    process_cores: f64,
    /// The busiest threads: name and cores.
    threads: Vec<(String, f64)>,
}

/// Ticks in the loop's timing window.
const TIMING_WINDOW_TICKS: f64 = 1024.0;

/// Samples the loop's timing every few seconds for `seconds` and keeps the worst window
/// (a window is the last 1024 ticks, ~8.5 s at 120 Hz: samples start once the phase filled
/// one, so a phase at least that long reports only its own ticks); CPU from /proc over the
/// phase.
fn measure(handle: &LoopHandle, seconds: f64) -> PhaseFigures {
    let window_s = TIMING_WINDOW_TICKS / handle.latest().snapshot.loop_timing.rate_hz.max(1.0);
    let start = Instant::now();
    let first = handle.latest().snapshot.loop_timing.clone();
    let cpu_before = pptac_recorder::cpu::process_cpu_ns();
    let threads_before = thread_cpu_ticks();
    let mut worst = first.clone();
    worst.period_p99_ms = 0.0;
    worst.period_max_ms = 0.0;
    worst.jitter_p99_ms = 0.0;
    worst.work_max_ms = 0.0;
    let sample = Duration::from_secs_f64(4.0_f64.min(seconds));
    while start.elapsed().as_secs_f64() < seconds {
        let left = seconds - start.elapsed().as_secs_f64();
        std::thread::sleep(sample.min(Duration::from_secs_f64(left.max(0.0))));
        let now = handle.latest().snapshot.loop_timing.clone();
        worst.ticks = now.ticks;
        worst.overruns = now.overruns;
        if start.elapsed().as_secs_f64() < window_s.min(seconds) {
            continue;
        }
        worst.period_p50_ms = now.period_p50_ms;
        worst.work_p50_ms = now.work_p50_ms;
        worst.period_p99_ms = worst.period_p99_ms.max(now.period_p99_ms);
        worst.period_max_ms = worst.period_max_ms.max(now.period_max_ms);
        worst.jitter_p99_ms = worst.jitter_p99_ms.max(now.jitter_p99_ms);
        worst.work_max_ms = worst.work_max_ms.max(now.work_max_ms);
    }
    let elapsed_s = start.elapsed().as_secs_f64();
    let process_cores = match (cpu_before, pptac_recorder::cpu::process_cpu_ns()) {
        (Some(before), Some(after)) => (after - before) as f64 * 1e-9 / elapsed_s,
        _ => f64::NAN,
    };
    let mut threads: Vec<(String, f64)> = thread_cpu_ticks()
        .into_iter()
        .map(|(tid, (name, ticks))| {
            let before = threads_before.get(&tid).map_or(0, |(_, t)| *t);
            // Clock ticks of 10 ms (USER_HZ 100).
            (name, (ticks - before) as f64 * 0.01 / elapsed_s)
        })
        .filter(|(_, cores)| *cores > 0.0)
        .collect();
    threads.sort_by(|a, b| b.1.total_cmp(&a.1));
    threads.truncate(5);
    PhaseFigures {
        overruns: worst.overruns.saturating_sub(first.overruns),
        ticks_per_s: worst.ticks.saturating_sub(first.ticks) as f64 / elapsed_s,
        worst,
        process_cores,
        threads,
    }
}

/// utime + stime clock ticks of each of this process's threads, by thread id, with its name.
fn thread_cpu_ticks() -> std::collections::HashMap<u64, (String, u64)> {
    let mut threads = std::collections::HashMap::new();
    let Ok(tasks) = std::fs::read_dir("/proc/self/task") else {
        return threads;
    };
    for task in tasks.flatten() {
        let Ok(tid) = task.file_name().to_string_lossy().parse::<u64>() else {
            continue;
        };
        let Ok(stat) = std::fs::read_to_string(task.path().join("stat")) else {
            continue;
        };
        let (Some(open), Some(close)) = (stat.find('('), stat.rfind(')')) else {
            continue;
        };
        let name = stat[open + 1..close].to_owned();
        let fields: Vec<&str> = stat[close + 1..].split_whitespace().collect();
        let ticks = |i: usize| {
            fields
                .get(i)
                .and_then(|f| f.parse::<u64>().ok())
                .unwrap_or(0)
        };
        // After the name: state is field 0, utime 11, stime 12.
        threads.insert(tid, (name, ticks(11) + ticks(12)));
    }
    threads
}

fn print_header() {
    println!(
        "{:<30} {:>8} {:>8} {:>8} {:>9} {:>9} {:>9} {:>9} {:>8} {:>7}",
        "phase",
        "p50",
        "p99",
        "max",
        "jitter99",
        "work p50",
        "work max",
        "overruns",
        "ticks/s",
        "cores"
    );
}

fn print_phase(phase: &str, figures: &PhaseFigures) {
    let timing = &figures.worst;
    println!(
        "{phase:<30} {:>8.3} {:>8.3} {:>8.3} {:>9.3} {:>9.3} {:>9.3} {:>9} {:>8.1} {:>7.3}",
        timing.period_p50_ms,
        timing.period_p99_ms,
        timing.period_max_ms,
        timing.jitter_p99_ms,
        timing.work_p50_ms,
        timing.work_max_ms,
        figures.overruns,
        figures.ticks_per_s,
        figures.process_cores
    );
    let threads: Vec<String> = figures
        .threads
        .iter()
        .map(|(name, cores)| format!("{name} {cores:.3}"))
        .collect();
    println!("{:<30} busiest threads (cores): {}", "", threads.join(", "));
}

/// Runs `pptac bench loop`.
pub fn run(bench: LoopBench) -> anyhow::Result<()> {
    let mut config = LabConfig::default();
    config.control_loop.rate_hz = bench.rate_hz;
    config.server.max_ws_rate_hz = bench.client_rate_hz.max(30.0);
    config.policy.threads = bench.policy_threads;
    config.validate().map_err(anyhow::Error::msg)?;
    let lab = BenchLab::start(config, "loop")?;
    let handle = lab.services.lab.clone();
    println!(
        "control loop at {} Hz on the simulated lab, {} s per phase (figures in ms; the worst \
         1024-tick window of each phase; cores: CPU seconds of the whole process per second)",
        bench.rate_hz, bench.seconds
    );
    print_header();
    std::thread::sleep(Duration::from_secs(2));
    print_phase("idle lab, no client", &measure(&handle, bench.seconds));
    pressed_domes_phase(&lab, bench.seconds)?;

    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    let address = runtime.block_on(lab.serve())?;
    let state_url = format!("ws://{address}/ws?rate_hz={}", bench.client_rate_hz);
    let (figures, per_client) = runtime.block_on(state_clients_phase(
        &handle,
        &state_url,
        bench.clients,
        bench.seconds,
    ))?;
    print_phase(&format!("{} ws clients + 1 stuck", bench.clients), &figures);
    println!(
        "{:<30} each client {per_client:.1} states/s (asked for {} Hz); one never read",
        "", bench.client_rate_hz
    );

    let console = runtime.block_on(ConsoleClients::connect(&address.to_string()))?;
    std::thread::sleep(Duration::from_secs(1));
    let maps_before = console.maps_received();
    let figures = measure(&handle, bench.seconds);
    print_phase("console (state + 2 map streams)", &figures);
    console.print_rate(maps_before, bench.seconds);

    let maps_before = console.maps_received();
    let (figures, trials) = trials_phase(&lab, bench.seconds)?;
    print_phase("policy trials + console", &figures);
    console.print_rate(maps_before, bench.seconds);
    println!("{:<30} {trials} policy trial(s) started", "");
    console.stop();
    drop(runtime);
    drop(lab);
    Ok(())
}

/// Presses a ball into each of the four domes, measures, lifts them again.
fn pressed_domes_phase(lab: &BenchLab, seconds: f64) -> anyhow::Result<()> {
    let sim = lab
        .services
        .sim
        .clone()
        .context("the benchmark lab is simulated")?;
    for finger in Finger::ALL {
        sim.press_ball(finger, PRESS_RADIUS_MM, PRESS_DEPTH_MM, [0.0, 0.0]);
    }
    std::thread::sleep(Duration::from_secs(1));
    let figures = measure(&lab.services.lab, seconds);
    let contacts = lab
        .services
        .lab
        .latest()
        .snapshot
        .sensors
        .iter()
        .filter(|sensor| sensor.contact)
        .count();
    for finger in Finger::ALL {
        sim.set_indenter(finger, None);
    }
    print_phase(&format!("4 domes pressed {PRESS_DEPTH_MM} mm"), &figures);
    println!("{:<30} {contacts} of 4 sensors in contact", "");
    std::thread::sleep(Duration::from_secs(1));
    Ok(())
}

/// `clients` state readers at the asked rate plus one that never reads.
async fn state_clients_phase(
    handle: &LoopHandle,
    url: &str,
    clients: usize,
    seconds: f64,
) -> anyhow::Result<(PhaseFigures, f64)> {
    let received = Arc::new(AtomicU64::new(0));
    let stop = Arc::new(AtomicBool::new(false));
    let (_never_reads, _) = tokio_tungstenite::connect_async(url)
        .await
        .context("ws connect")?;
    for _ in 0..clients {
        let (mut socket, _) = tokio_tungstenite::connect_async(url)
            .await
            .context("ws connect")?;
        let received = received.clone();
        let stop = stop.clone();
        tokio::spawn(async move {
            while let Some(Ok(_)) = socket.next().await {
                received.fetch_add(1, Ordering::Relaxed);
                if stop.load(Ordering::Relaxed) {
                    break;
                }
            }
        });
    }
    tokio::time::sleep(Duration::from_secs(1)).await;
    let before = received.load(Ordering::Relaxed);
    let handle = handle.clone();
    let figures = tokio::task::spawn_blocking(move || measure(&handle, seconds)).await?;
    let messages = received.load(Ordering::Relaxed) - before;
    stop.store(true, Ordering::Relaxed);
    Ok((figures, messages as f64 / seconds / clients.max(1) as f64))
}

/// A console's connections: the state at 30 Hz and [`CONSOLE_MAP_CLIENTS`] map streams at
/// [`CONSOLE_MAP_RATE_HZ`], each counting the maps it received per sensor.
struct ConsoleClients {
    maps: Arc<[AtomicU64; 4]>,
    stop: Arc<AtomicBool>,
}

impl ConsoleClients {
    async fn connect(address: &str) -> anyhow::Result<Self> {
        let maps: Arc<[AtomicU64; 4]> = Arc::new(Default::default());
        let stop = Arc::new(AtomicBool::new(false));
        let (mut state, _) =
            tokio_tungstenite::connect_async(format!("ws://{address}/ws?rate_hz=30"))
                .await
                .context("ws connect")?;
        let stop_state = stop.clone();
        tokio::spawn(async move {
            while let Some(Ok(_)) = state.next().await {
                if stop_state.load(Ordering::Relaxed) {
                    break;
                }
            }
        });
        let url = format!("ws://{address}/ws/maps?rate_hz={CONSOLE_MAP_RATE_HZ}");
        for _ in 0..CONSOLE_MAP_CLIENTS {
            let (mut socket, _) = tokio_tungstenite::connect_async(&url)
                .await
                .context("ws/maps connect")?;
            let maps = maps.clone();
            let stop = stop.clone();
            tokio::spawn(async move {
                while let Some(Ok(message)) = socket.next().await {
                    if stop.load(Ordering::Relaxed) {
                        break;
                    }
                    let tokio_tungstenite::tungstenite::Message::Binary(data) = message else {
                        continue;
                    };
                    if let Ok(header) = pptac_protocol::maps::decode_header(&data) {
                        maps[usize::from(header.sensor).min(3)].fetch_add(1, Ordering::Relaxed);
                    }
                }
            });
        }
        Ok(Self { maps, stop })
    }

    fn maps_received(&self) -> [u64; 4] {
        std::array::from_fn(|i| self.maps[i].load(Ordering::Relaxed))
    }

    /// Prints the maps per second per sensor and stream since `before`.
    fn print_rate(&self, before: [u64; 4], seconds: f64) {
        let now = self.maps_received();
        let rates: Vec<String> = (0..4)
            .map(|i| {
                format!(
                    "{:.1}",
                    (now[i] - before[i]) as f64 / seconds / CONSOLE_MAP_CLIENTS as f64
                )
            })
            .collect();
        println!(
            "{:<30} maps/s per sensor and stream (asked {CONSOLE_MAP_RATE_HZ}): {}",
            "",
            rates.join(" / ")
        );
    }

    fn stop(&self) {
        self.stop.store(true, Ordering::Relaxed);
    }
}

/// Policy grasp trials back to back (unrecorded) for `seconds`; answers the figures and the
/// trials started.
fn trials_phase(lab: &BenchLab, seconds: f64) -> anyhow::Result<(PhaseFigures, usize)> {
    let services = lab.services.clone();
    let started = Arc::new(AtomicU64::new(0));
    let stop = Arc::new(AtomicBool::new(false));
    let starter = {
        let started = started.clone();
        let stop = stop.clone();
        std::thread::spawn(move || -> anyhow::Result<()> {
            let request: pptac_services::trials::GraspRequest = serde_json::from_value(
                serde_json::json!({"controller": "policy", "record": false}),
            )?;
            while !stop.load(Ordering::Relaxed) {
                if services.trials.running().is_none() {
                    services
                        .start_trial(request.clone())
                        .map_err(|error| anyhow::anyhow!("starting a trial: {error}"))?;
                    started.fetch_add(1, Ordering::Relaxed);
                }
                std::thread::sleep(Duration::from_millis(200));
            }
            Ok(())
        })
    };
    std::thread::sleep(Duration::from_secs(1));
    let figures = measure(&lab.services.lab, seconds);
    stop.store(true, Ordering::Relaxed);
    starter
        .join()
        .map_err(|_| anyhow::anyhow!("the trial starter panicked"))??;
    if lab.services.trials.running().is_some() {
        let _ = lab.services.abort_trial();
    }
    // The aborted trial writes its record into the lab's data folder: let it finish.
    let deadline = Instant::now() + Duration::from_secs(5);
    while lab.services.trials.running().is_some() && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(50));
    }
    Ok((figures, started.load(Ordering::Relaxed) as usize))
}
