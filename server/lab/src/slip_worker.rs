//! Slip detection off the control loop's thread: the loop posts each new tactile frame
//! (never waiting: a full queue drops the frame and counts it), a worker runs the CNN + MLP
//! batched over the four sensors, and the loop picks up the newest decisions each tick.
//! The experiment runner uses the same worker run on its own thread ([`SlipWorker::inline`]):
//! the same frames reach the network, and its decisions come one poll later, as the live
//! worker's come a tick later, but deterministically.
//!
//! An idle sensor costs nothing: a frame of a sensor without contact is not sent (no contact,
//! no slip: the worker only forgets that sensor's window, once, when its contact ends), nor
//! is a frame whose pixels are those of the sensor's previous frame (a camera that repeats
//! its image: the sim's idle frames, a replay holding still).

use std::sync::Arc;
use std::sync::mpsc::{Receiver, SyncSender, TryRecvError, TrySendError};

use pptac_devices::{Finger, TactileFrame};
use pptac_slip::{SlipConfig, SlipDecision, SlipDetector};

/// Frames waiting for the worker at most (four sensors, a few ticks).
const QUEUE_FRAMES: usize = 16;

/// What the loop hands the worker.
enum SlipInput {
    /// A new frame of a sensor in contact.
    Frame(TactileFrame),
    /// The sensor's contact ended: forget its window.
    ContactLost(Finger),
    /// The no-contact reference of a sensor (instead of its first frame).
    Reference(TactileFrame),
}

/// What the loop's side remembers of each sensor to decide what to send.
#[derive(Default)]
struct Posted {
    /// Whether the worker has this sensor's reference (given, or its first frame).
    reference_sent: bool,
    /// Whether the last posted frame was in contact (the worker holds a window).
    in_contact: bool,
    /// The pixels of the last frame seen, to recognise a repeated image.
    last_pixels: Option<Arc<[u8]>>,
}

/// Where the posted inputs go and the decisions come from.
enum Backend {
    /// A worker thread (the live lab).
    Thread {
        frames: SyncSender<SlipInput>,
        decisions: Receiver<Result<[Option<SlipDecision>; 4], String>>,
    },
    /// The caller's thread (the experiment runner): inputs are applied as they are posted;
    /// a poll steps the detector on them and answers the previous poll's decisions.
    Inline {
        detector: Box<SlipDetector>,
        /// Whether anything was applied since the last step.
        fed: bool,
        /// The last step's decisions, answered at the next poll.
        stepped: Option<Result<[Option<SlipDecision>; 4], String>>,
    },
}

/// The loop's side of the slip worker.
pub struct SlipWorker {
    backend: Backend,
    /// Frames dropped because the worker was behind.
    pub dropped_frames: u64,
    /// Frames not sent because their sensor had no contact or repeated its previous image.
    pub skipped_frames: u64,
    threshold: f32,
    posted: [Posted; 4],
}

impl SlipWorker {
    /// Loads the committed slip models with ONNX Runtime from `ORT_DYLIB_PATH` and starts
    /// the worker; the error says why slip detection is unavailable.
    pub fn start(threshold: f32) -> Result<Self, String> {
        Self::spawn(load_committed(threshold)?, threshold)
    }

    /// A worker on the caller's thread running the committed models (one ONNX Runtime
    /// thread): each [`SlipWorker::poll`] runs the network on what was posted since the
    /// previous poll and answers that poll's decisions, so a decision reaches the caller one
    /// poll after its frame, whatever the machine's speed.
    pub fn inline(threshold: f32) -> Result<Self, String> {
        Ok(Self::with_backend(
            Backend::Inline {
                detector: Box::new(load_committed(threshold)?),
                fed: false,
                stepped: None,
            },
            threshold,
        ))
    }

    fn with_backend(backend: Backend, threshold: f32) -> Self {
        Self {
            backend,
            dropped_frames: 0,
            skipped_frames: 0,
            threshold,
            posted: Default::default(),
        }
    }

    fn spawn(mut detector: SlipDetector, threshold: f32) -> Result<Self, String> {
        let (frames, inbox) = std::sync::mpsc::sync_channel::<SlipInput>(QUEUE_FRAMES);
        let (outbox, decisions) = std::sync::mpsc::channel();
        std::thread::Builder::new()
            .name("pptac-slip".into())
            .spawn(move || {
                crate::realtime::use_realtime_priority(crate::realtime::ThreadRole::Worker("slip"));
                while let Ok(first) = inbox.recv() {
                    let mut batch = vec![first];
                    while let Ok(more) = inbox.try_recv() {
                        batch.push(more);
                    }
                    let result = batch
                        .iter()
                        .try_for_each(|input| apply(&mut detector, input))
                        .and_then(|()| detector.step())
                        .map_err(|error| error.to_string());
                    if outbox.send(result).is_err() {
                        return;
                    }
                }
            })
            .map_err(|error| format!("cannot start the slip worker: {error}"))?;
        Ok(Self::with_backend(
            Backend::Thread { frames, decisions },
            threshold,
        ))
    }

    /// The threshold on P_slip.
    pub fn threshold(&self) -> f32 {
        self.threshold
    }

    /// Gives a sensor's no-contact reference (instead of its first frame); never blocks.
    pub fn set_reference(&mut self, reference: &TactileFrame) {
        let posted = &mut self.posted[reference.sensor.index()];
        posted.reference_sent = true;
        posted.in_contact = false;
        self.send(SlipInput::Reference(reference.clone()));
    }

    /// Posts a new frame of a sensor and whether that sensor touches; never blocks. Without
    /// a given reference the sensor's first frame becomes its no-contact reference, as for
    /// the depth pipeline (the hand starts free). Frames without contact and repeated images
    /// are not sent (counted in `skipped_frames`).
    pub fn post(&mut self, frame: &TactileFrame, contact: bool) {
        let posted = &mut self.posted[frame.sensor.index()];
        let repeated = posted
            .last_pixels
            .as_ref()
            .is_some_and(|last| same_pixels(last, &frame.pixels));
        posted.last_pixels = Some(frame.pixels.clone());
        if !posted.reference_sent {
            posted.reference_sent = true;
            self.send(SlipInput::Reference(frame.clone()));
            return;
        }
        if !contact {
            if std::mem::take(&mut posted.in_contact) {
                self.send(SlipInput::ContactLost(frame.sensor));
            } else {
                self.skipped_frames += 1;
            }
            return;
        }
        if repeated && posted.in_contact {
            self.skipped_frames += 1;
            return;
        }
        posted.in_contact = true;
        self.send(SlipInput::Frame(frame.clone()));
    }

    /// Starts over as if no frame had been posted: every sensor's window is forgotten and
    /// its next frame becomes its no-contact reference, and no decision is pending. What a
    /// trial on a restarted world starts from, so that it senses the same whatever ran before.
    pub fn restart(&mut self) {
        for sensor in Finger::ALL {
            if std::mem::take(&mut self.posted[sensor.index()]).in_contact {
                self.send(SlipInput::ContactLost(sensor));
            }
        }
        if let Backend::Inline { fed, stepped, .. } = &mut self.backend {
            *fed = false;
            *stepped = None;
        }
    }

    fn send(&mut self, input: SlipInput) {
        match &mut self.backend {
            Backend::Thread { frames, .. } => match frames.try_send(input) {
                Ok(()) => {}
                Err(TrySendError::Full(_) | TrySendError::Disconnected(_)) => {
                    self.dropped_frames += 1;
                }
            },
            Backend::Inline {
                detector,
                fed,
                stepped,
            } => {
                *fed = true;
                if let Err(error) = apply(detector, &input) {
                    *stepped = Some(Err(error.to_string()));
                }
            }
        }
    }

    /// The newest decision per sensor since the last call (`None` where nothing new).
    pub fn poll(&mut self) -> Result<[Option<SlipDecision>; 4], String> {
        let decisions = match &mut self.backend {
            Backend::Thread { decisions, .. } => decisions,
            Backend::Inline {
                detector,
                fed,
                stepped,
            } => {
                let answer = stepped.take().unwrap_or(Ok([None; 4]));
                if std::mem::take(fed) {
                    *stepped = Some(detector.step().map_err(|error| error.to_string()));
                }
                return answer;
            }
        };
        let mut newest: [Option<SlipDecision>; 4] = [None; 4];
        loop {
            match decisions.try_recv() {
                Ok(Ok(decisions)) => {
                    for decision in decisions.into_iter().flatten() {
                        newest[decision.sensor.index()] = Some(decision);
                    }
                }
                Ok(Err(error)) => return Err(error),
                Err(TryRecvError::Empty) => return Ok(newest),
                Err(TryRecvError::Disconnected) => {
                    return Err("the slip worker stopped".into());
                }
            }
        }
    }
}

/// What the loop believes of each sensor's slip, from the worker's decisions and the
/// contacts.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct SlipReadings {
    /// Latest slip probability per sensor (`None` without a slip detector).
    pub p_slip: [Option<f64>; 4],
    /// Whether each sensor slips now.
    pub slip: [bool; 4],
}

impl SlipReadings {
    /// Takes in a poll's `decisions` under this tick's `contact` per sensor; answers the
    /// decisions that start a slip. No contact, no slip: a sensor that touches nothing reads
    /// P_slip 0 (the worker does not run for it), and a late decision for it is ignored.
    pub fn update(
        &mut self,
        decisions: [Option<SlipDecision>; 4],
        contact: [bool; 4],
    ) -> Vec<SlipDecision> {
        for (i, touching) in contact.iter().enumerate() {
            if !touching {
                self.p_slip[i] = Some(0.0);
                self.slip[i] = false;
            }
        }
        let mut onsets = Vec::new();
        for decision in decisions.into_iter().flatten() {
            let i = decision.sensor.index();
            if !contact[i] {
                continue;
            }
            let was = self.slip[i];
            self.p_slip[i] = Some(f64::from(decision.p_slip));
            self.slip[i] = decision.slip;
            if decision.slip && !was {
                onsets.push(decision);
            }
        }
        onsets
    }
}

/// The committed slip models with the given threshold.
fn load_committed(threshold: f32) -> Result<SlipDetector, String> {
    let mut config = SlipConfig::in_folder(&pptac_slip::committed_model_folder());
    config.threshold = threshold;
    SlipDetector::load_with_library(None, &config)
        .map_err(|error| format!("slip model not loaded: {error}"))
}

/// Applies one input to the detector (on the worker's thread or the caller's).
fn apply(detector: &mut SlipDetector, input: &SlipInput) -> Result<(), pptac_slip::SlipError> {
    match input {
        SlipInput::Reference(reference) => set_reference(detector, reference),
        SlipInput::ContactLost(sensor) => {
            detector.clear_window(*sensor);
            Ok(())
        }
        SlipInput::Frame(frame) => {
            // A reference lost to a full queue: the first frame that arrives stands in.
            if !detector.has_reference(frame.sensor) {
                set_reference(detector, frame)?;
            }
            detector.push_tactile_frame(frame)
        }
    }
}

/// Whether two frames show the same image: the same buffer (a camera that hands its frame
/// again) or the same bytes.
fn same_pixels(a: &Arc<[u8]>, b: &Arc<[u8]>) -> bool {
    Arc::ptr_eq(a, b) || a[..] == b[..]
}

fn set_reference(
    detector: &mut SlipDetector,
    reference: &TactileFrame,
) -> Result<(), pptac_slip::SlipError> {
    detector.set_reference(
        reference.sensor,
        &reference.pixels,
        reference.width as usize,
        reference.height as usize,
    )
}
