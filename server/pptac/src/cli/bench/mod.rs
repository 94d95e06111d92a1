//! `pptac bench ...`: performance figures printed for the docs, one file per benchmark.

mod control_loop;
mod experiment;
mod maps;
mod policy;
mod slip;
mod synth;

use std::net::SocketAddr;
use std::path::PathBuf;
use std::thread::JoinHandle;

use pptac_lab::LabConfig;
use pptac_services::{RunningLab, Services};

/// What to measure.
#[derive(Debug, clap::Subcommand)]
pub enum BenchCommand {
    /// Control-loop period p50/p99/max and the lab's CPU on the simulated lab: idle, four
    /// domes pressed, WebSocket state clients, a console's clients, policy trials.
    Loop {
        /// Seconds per phase (the loop's timing window is its last 1024 ticks).
        #[arg(long, default_value_t = 10.0)]
        seconds: f64,
        /// WebSocket clients reading state in the second phase.
        #[arg(long, default_value_t = 50)]
        clients: usize,
        /// State rate each client asks for, Hz.
        #[arg(long, default_value_t = 30.0)]
        client_rate_hz: f64,
        /// Control-loop rate, Hz.
        #[arg(long, default_value_t = 120.0)]
        rate_hz: f64,
        /// The policy's ONNX Runtime threads in the trials phase, 1 or 2 (the lab file's
        /// `[policy] threads`; 2 spin-wait). Default: chosen from the CPU, as the lab does.
        #[arg(long)]
        policy_threads: Option<usize>,
    },
    /// Grasp-motion synthesis: trajectories/s, loss distribution, solver against SGD.
    Synth {
        /// Trajectories of the throughput run.
        #[arg(long)]
        trajectories: Option<u64>,
        /// Worker threads (default: one per core).
        #[arg(long)]
        threads: Option<usize>,
    },
    /// Slip detection: latency of one decision for the four sensors (target <= 1 ms a sensor).
    Slip {
        /// Decisions to time.
        #[arg(long, default_value_t = 2000)]
        iterations: usize,
    },
    /// The policy's 10-step denoising loop, fp32 and int8 (target <= 11 ms).
    Policy {
        /// ONNX Runtime intra-op threads (2: the second core; int8 only). Default: what the
        /// live lab chooses for this CPU (2 spin-waiting without VNNI, else 1).
        #[arg(long)]
        threads: Option<usize>,
        /// Let ONNX Runtime's threads spin-wait between operators (with `--threads`).
        #[arg(long)]
        spin: bool,
    },
    /// The experiment runner: trials per second per controller on the default protocol's
    /// cells (drawn scenes, oracle sensing).
    Experiment {
        /// Trials per cell.
        #[arg(long, default_value_t = 1)]
        trials_per_cell: u32,
        /// Worker threads (default: one per core).
        #[arg(long)]
        threads: Option<usize>,
    },
    /// The binary map stream (/ws/maps): fps per sensor and capture-to-client latency with
    /// real WebSocket clients (target: >= 30 fps a sensor, <= 50 ms added).
    Maps {
        /// Seconds to measure.
        #[arg(long, default_value_t = 10.0)]
        seconds: f64,
        /// WebSocket clients.
        #[arg(long, default_value_t = 1)]
        clients: usize,
        /// Maps per second per sensor each client asks for (default: every camera frame).
        #[arg(long)]
        rate_hz: Option<f64>,
    },
}

/// Runs a benchmark and prints its figures.
pub fn run(command: BenchCommand) -> anyhow::Result<()> {
    match command {
        BenchCommand::Loop {
            seconds,
            clients,
            client_rate_hz,
            rate_hz,
            policy_threads,
        } => control_loop::run(control_loop::LoopBench {
            seconds,
            clients,
            client_rate_hz,
            rate_hz,
            policy_threads,
        }),
        BenchCommand::Synth {
            trajectories,
            threads,
        } => synth::run(trajectories, threads),
        BenchCommand::Slip { iterations } => slip::run(iterations),
        BenchCommand::Experiment {
            trials_per_cell,
            threads,
        } => experiment::run(trials_per_cell, threads),
        BenchCommand::Policy { threads, spin } => {
            let options = match threads {
                Some(threads) => pptac_policy::PolicyOptions {
                    spinning: spin,
                    ..pptac_policy::PolicyOptions::with_threads(threads.max(1))
                },
                None => pptac_policy::PolicyOptions::for_cpu(&pptac_policy::CpuFeatures::detect()),
            };
            policy::run(options.intra_threads, options.spinning)
        }
        BenchCommand::Maps {
            seconds,
            clients,
            rate_hz,
        } => maps::run(seconds, clients, rate_hz),
    }
}

/// A simulated lab started in this process for a benchmark, with a throw-away data folder.
struct BenchLab {
    services: std::sync::Arc<Services>,
    loop_thread: Option<JoinHandle<()>>,
    data_dir: PathBuf,
}

impl BenchLab {
    fn start(config: LabConfig, name: &str) -> anyhow::Result<Self> {
        let data_dir =
            std::env::temp_dir().join(format!("pptac-bench-{name}-{}", std::process::id()));
        let RunningLab {
            services,
            loop_thread,
        } = Services::start(config, &data_dir)?;
        Ok(Self {
            services,
            loop_thread: Some(loop_thread),
            data_dir,
        })
    }

    /// Serves the API on an ephemeral loopback port (inside the runtime); answers its address.
    async fn serve(&self) -> anyhow::Result<SocketAddr> {
        self.services.start_background_tasks();
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
        let address = listener.local_addr()?;
        let state = pptac_api::AppState::new(
            self.services.clone(),
            &pptac_api::generate_token(),
            address.port(),
        );
        let limits = state.edge_limits();
        let estop_only = pptac_api::estop_only_router(state.clone());
        let (app, _) = pptac_api::router(state, None);
        tokio::spawn(pptac_api::serve(
            listener,
            app,
            estop_only,
            limits,
            std::future::pending(),
        ));
        Ok(address)
    }
}

impl Drop for BenchLab {
    fn drop(&mut self) {
        self.services.stop();
        if let Some(thread) = self.loop_thread.take() {
            let _ = thread.join();
        }
        let _ = std::fs::remove_dir_all(&self.data_dir);
    }
}
