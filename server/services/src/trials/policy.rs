//! The committed policy models and where a trial's policy runs: on its own thread beside the
//! live loop, or inline in the fast sim.

use std::sync::Arc;
use std::sync::mpsc::{Receiver, Sender, TryRecvError};

use parking_lot::Mutex;

use pptac_grasp::{GraspMode, MotionPredictor, PredictedMotion};
use pptac_policy::{PolicyOptions, PolicyRunner};
use pptac_state::STATE_DIM;

/// The committed policy models and whether each could be loaded.
pub struct PolicyModels {
    default: Result<Arc<Mutex<PolicyRunner>>, String>,
    no_disturbance: Result<Arc<Mutex<PolicyRunner>>, String>,
}

impl PolicyModels {
    /// Loads both committed models (int8 when present: the faster) to run with `options`;
    /// failures are kept as reasons, so the console runs without them.
    pub fn load(options: PolicyOptions) -> Self {
        let load = |name: &str| -> Result<Arc<Mutex<PolicyRunner>>, String> {
            let int8 = pptac_policy::bench::committed_model(name, true);
            let path = if int8.is_file() {
                int8
            } else {
                pptac_policy::bench::committed_model(name, false)
            };
            PolicyRunner::load(&path, options)
                .map(|runner| Arc::new(Mutex::new(runner)))
                .map_err(|error| format!("policy `{name}` unavailable: {error}"))
        };
        Self {
            default: load("default"),
            no_disturbance: load("no_disturbance"),
        }
    }

    pub(super) fn for_mode(
        &self,
        mode: GraspMode,
    ) -> Option<&Result<Arc<Mutex<PolicyRunner>>, String>> {
        match mode {
            // The force-tracking baseline takes PP-Tac's wrist from the policy.
            GraspMode::Policy | GraspMode::ForceTrackingPolicyWrist => Some(&self.default),
            GraspMode::PolicyNoDisturbance => Some(&self.no_disturbance),
            _ => None,
        }
    }

    /// Why `mode` cannot run, if it cannot.
    pub fn unavailable_reason(&self, mode: GraspMode) -> Option<String> {
        self.for_mode(mode)
            .and_then(|loaded| loaded.as_ref().err().cloned())
    }
}

/// Runs a [`PolicyRunner`] on its own thread: the control loop only posts windows and
/// picks up predictions, so 10 denoising steps never delay a tick.
pub struct PolicyPredictor {
    requests: Sender<PredictionRequest>,
    results: Receiver<Result<PredictedMotion, String>>,
}

struct PredictionRequest {
    prefix: [[f32; STATE_DIM]; pptac_grasp::PREFIX_FRAMES],
    prefix_time_s: f64,
    frame_index: u32,
    target_depth_mm: [f32; 4],
}

impl PolicyPredictor {
    /// Starts the worker on `runner`; `seed` fixes the sampler's noise sequence.
    pub fn spawn(runner: Arc<Mutex<PolicyRunner>>, seed: u64) -> std::io::Result<Self> {
        let (requests, inbox) = std::sync::mpsc::channel::<PredictionRequest>();
        let (outbox, results) = std::sync::mpsc::channel();
        std::thread::Builder::new()
            .name("pptac-policy".into())
            .spawn(move || {
                pptac_lab::realtime::use_realtime_priority(
                    pptac_lab::realtime::ThreadRole::Worker("policy"),
                );
                let mut inline = InlinePredictor::new(runner, seed);
                while let Ok(mut request) = inbox.recv() {
                    // Only the newest window matters: older ones are stale by now.
                    while let Ok(newer) = inbox.try_recv() {
                        request = newer;
                    }
                    inline.request(
                        &request.prefix,
                        request.prefix_time_s,
                        request.frame_index,
                        request.target_depth_mm,
                    );
                    let Some(result) = inline.poll() else {
                        continue;
                    };
                    if outbox.send(result).is_err() {
                        return;
                    }
                }
            })?;
        Ok(Self { requests, results })
    }
}

impl MotionPredictor for PolicyPredictor {
    fn request(
        &mut self,
        prefix: &[[f32; STATE_DIM]; pptac_grasp::PREFIX_FRAMES],
        prefix_time_s: f64,
        frame_index: u32,
        target_depth_mm: [f32; 4],
    ) {
        // A send fails only when the worker died; the next poll reports it.
        let _ = self.requests.send(PredictionRequest {
            prefix: *prefix,
            prefix_time_s,
            frame_index,
            target_depth_mm,
        });
    }

    fn poll(&mut self) -> Option<Result<PredictedMotion, String>> {
        let mut newest = None;
        loop {
            match self.results.try_recv() {
                Ok(result) => newest = Some(result),
                Err(TryRecvError::Empty) => return newest,
                Err(TryRecvError::Disconnected) => {
                    return newest.or(Some(Err("the policy worker stopped".into())));
                }
            }
        }
    }
}

/// Runs the policy inside `request`, for the fast sim: its lab time advances only as fast
/// as the computer steps it, so a worker thread's answer would arrive many simulated ticks
/// late (the fast sim runs several times faster than real time). Inline, lab time waits for
/// the policy, as if inference took no time; live, the worker answers within ~2 ticks of the
/// 120 Hz loop (`pptac bench policy`: ~10-18 ms), against a 50 ms state period. The worker
/// of [`PolicyPredictor`] runs one of these, so both sample alike.
pub struct InlinePredictor {
    runner: Arc<Mutex<PolicyRunner>>,
    seed: u64,
    count: u64,
    result: Option<Result<PredictedMotion, String>>,
}

impl InlinePredictor {
    /// A predictor on `runner`; `seed` fixes the sampler's noise sequence.
    pub fn new(runner: Arc<Mutex<PolicyRunner>>, seed: u64) -> Self {
        Self {
            runner,
            seed,
            count: 0,
            result: None,
        }
    }
}

impl MotionPredictor for InlinePredictor {
    fn request(
        &mut self,
        prefix: &[[f32; STATE_DIM]; pptac_grasp::PREFIX_FRAMES],
        prefix_time_s: f64,
        frame_index: u32,
        target_depth_mm: [f32; 4],
    ) {
        self.count += 1;
        let mut runner = self.runner.lock();
        let result = runner
            .predict(
                prefix,
                frame_index,
                target_depth_mm,
                self.seed.wrapping_add(self.count),
            )
            .map(|prediction| PredictedMotion {
                prefix_time_s,
                future: prediction.future_state.to_vec(),
            })
            .map_err(|error| error.to_string());
        drop(runner);
        self.result = Some(result);
    }

    fn poll(&mut self) -> Option<Result<PredictedMotion, String>> {
        self.result.take()
    }
}

/// Where a trial's policy runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PolicyInference {
    /// On its own thread (the live control loop, which must never wait).
    Worker,
    /// Inside the controller's tick (the fast sim, whose lab time waits for it).
    Inline,
}
