//! Cameras whose [`TactileCamera::latest_frame`] makes the frame itself (the simulated R-Tacs
//! render their dome's indentation there: milliseconds while a dome touches), read on a
//! thread of their own, as a real driver reads its device: the control loop only ever takes
//! the newest finished frame, however long a frame takes to make.
//!
//! One thread serves every camera given to it. It wakes just after each frame boundary of the
//! lab clock, takes each camera's newest frame into that camera's slot, and sleeps to the next
//! boundary; the loop's [`CapturedCamera`] empties its slot without waiting. The thread runs
//! at normal priority, as a real driver's capture thread does: below the loop and its
//! real-time workers (slip, policy), level with the API and a browser on the same machine, so
//! that the sim's rendering, which a real camera does not cost the PC, neither delays them
//! nor starves the console (on a loaded machine a frame then comes late, as a real one
//! would). Only while it holds the sim world's lock, which the loop also takes to step the
//! hand and the arm, does it run at the workers' real-time priority (a priority ceiling):
//! a worker preempting it there would make the loop wait for the lock as long as the worker
//! runs (measured with two spinning policy threads: ticks of 17-28 ms). It ends when the
//! last [`CapturedCamera`] is dropped. On a
//! stepped clock lab time moves only when the loop ticks: cameras are then read in the tick
//! itself (see `compose::build`), never here.

use std::sync::{Arc, Weak};
use std::time::Duration;

use parking_lot::Mutex;
use pptac_devices::{DeviceError, DeviceInfo, Finger, LabClock, TactileCamera, TactileFrame};

use crate::realtime;

/// How long after a frame boundary the thread looks for the frame, s: past the boundary
/// whatever the sleep's rounding.
const AFTER_BOUNDARY_S: f64 = 2e-4;

/// What the capture thread last took from a camera and the loop has not yet collected.
type Slot = Mutex<Option<Result<TactileFrame, DeviceError>>>;

/// A camera whose frame is made in two steps: [`expose`](Self::expose) holds a lock the
/// control loop also takes, [`develop`](Self::develop) none (the simulated R-Tacs: the world's
/// lock, then the rendering on a copy).
pub trait ExposingCamera: TactileCamera + 'static {
    /// What `expose` hands to `develop`.
    type Exposure;

    /// The locked step of the newest frame; `Ok(None)` when no new frame is due.
    fn expose(&mut self) -> Result<Option<Self::Exposure>, DeviceError>;

    /// The frame, from its exposure, without the lock.
    fn develop(&mut self, exposure: Self::Exposure) -> TactileFrame;
}

impl ExposingCamera for pptac_sim::SimCamera {
    type Exposure = pptac_sim::Exposure;

    fn expose(&mut self) -> Result<Option<Self::Exposure>, DeviceError> {
        pptac_sim::SimCamera::expose(self)
    }

    fn develop(&mut self, exposure: Self::Exposure) -> TactileFrame {
        pptac_sim::SimCamera::develop(self, exposure)
    }
}

/// The cameras to read on one capture thread, gathered before it starts.
pub struct CaptureThread<C: ExposingCamera> {
    clock: Arc<LabClock>,
    frame_rate_hz: f64,
    cameras: Vec<(C, Arc<Slot>)>,
}

impl<C: ExposingCamera> CaptureThread<C> {
    /// A capture thread that will read its cameras at each frame boundary of `frame_rate_hz`
    /// frames per second on `clock`.
    pub fn new(clock: Arc<LabClock>, frame_rate_hz: f64) -> Self {
        Self {
            clock,
            frame_rate_hz,
            cameras: Vec::new(),
        }
    }

    /// Hands `camera` to the thread; the loop reads it through the answer.
    pub fn add(&mut self, camera: C) -> CapturedCamera {
        let slot = Arc::new(Slot::new(None));
        let captured = CapturedCamera {
            sensor: camera.sensor(),
            info: camera.info(),
            reference: camera.no_contact_reference(),
            slot: slot.clone(),
        };
        self.cameras.push((camera, slot));
        captured
    }

    /// Starts the thread (none when no camera was added).
    pub fn spawn(self) -> std::io::Result<()> {
        if self.cameras.is_empty() {
            return Ok(());
        }
        std::thread::Builder::new()
            .name("pptac-capture".to_owned())
            .spawn(move || {
                self.run();
            })?;
        Ok(())
    }

    fn run(self) {
        let Self {
            clock,
            frame_rate_hz,
            cameras,
        } = self;
        let mut cameras: Vec<(C, Weak<Slot>)> = cameras
            .into_iter()
            .map(|(camera, slot)| (camera, Arc::downgrade(&slot)))
            .collect();
        let mut ceiling = realtime::LockCeiling::default();
        loop {
            // A camera whose handle is gone is closed here; the thread ends with the last.
            cameras.retain(|(_, slot)| slot.strong_count() > 0);
            if cameras.is_empty() {
                return;
            }
            ceiling.raise();
            let exposures: Vec<_> = cameras
                .iter_mut()
                .map(|(camera, _)| camera.expose().transpose())
                .collect();
            ceiling.lower();
            for ((camera, slot), exposure) in cameras.iter_mut().zip(exposures) {
                let Some(taken) = exposure.map(|exposed| exposed.map(|e| camera.develop(e))) else {
                    continue;
                };
                if let Some(slot) = slot.upgrade() {
                    *slot.lock() = Some(taken);
                }
            }
            std::thread::sleep(until_next_frame(clock.now().as_secs_f64(), frame_rate_hz));
        }
    }
}

/// Time from `now_s` to just after the next frame boundary at `frame_rate_hz`.
fn until_next_frame(now_s: f64, frame_rate_hz: f64) -> Duration {
    let next_boundary_s = ((now_s * frame_rate_hz).floor() + 1.0) / frame_rate_hz;
    Duration::from_secs_f64((next_boundary_s - now_s + AFTER_BOUNDARY_S).max(0.0))
}

/// A camera read on a [`CaptureThread`]: the loop's side.
pub struct CapturedCamera {
    sensor: Finger,
    info: DeviceInfo,
    reference: Option<TactileFrame>,
    slot: Arc<Slot>,
}

impl TactileCamera for CapturedCamera {
    fn sensor(&self) -> Finger {
        self.sensor
    }

    fn info(&self) -> DeviceInfo {
        self.info.clone()
    }

    /// The newest frame the capture thread took since the last call, or the error it got
    /// taking it.
    fn latest_frame(&mut self) -> Result<Option<TactileFrame>, DeviceError> {
        self.slot.lock().take().transpose()
    }

    fn no_contact_reference(&self) -> Option<TactileFrame> {
        self.reference.clone()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::{AtomicU64, Ordering};

    /// A camera that makes a numbered frame at every call, slowly, and fails on request.
    struct SlowCamera {
        made: Arc<AtomicU64>,
        fail: Arc<std::sync::atomic::AtomicBool>,
    }

    impl TactileCamera for SlowCamera {
        fn sensor(&self) -> Finger {
            Finger::Index
        }

        fn info(&self) -> DeviceInfo {
            DeviceInfo {
                backend: "test".to_owned(),
                address: "slow".to_owned(),
            }
        }

        fn latest_frame(&mut self) -> Result<Option<TactileFrame>, DeviceError> {
            Ok(self.expose()?.map(|exposure| self.develop(exposure)))
        }
    }

    impl ExposingCamera for SlowCamera {
        type Exposure = ();

        fn expose(&mut self) -> Result<Option<()>, DeviceError> {
            if self.fail.load(Ordering::Acquire) {
                return Err(DeviceError::Disconnected {
                    device: "camera:index".to_owned(),
                    reason: "unplugged".to_owned(),
                });
            }
            Ok(Some(()))
        }

        fn develop(&mut self, (): ()) -> TactileFrame {
            std::thread::sleep(Duration::from_millis(5));
            let sequence = self.made.fetch_add(1, Ordering::AcqRel) + 1;
            TactileFrame {
                sensor: Finger::Index,
                sequence,
                captured_at: pptac_devices::LabTime(0),
                width: 1,
                height: 1,
                pixels: vec![0u8].into(),
            }
        }
    }

    fn wait_for(mut condition: impl FnMut() -> bool) -> bool {
        let deadline = std::time::Instant::now() + Duration::from_secs(5);
        while std::time::Instant::now() < deadline {
            if condition() {
                return true;
            }
            std::thread::sleep(Duration::from_millis(2));
        }
        false
    }

    #[test]
    fn the_loop_takes_the_newest_frame_without_waiting_for_one_to_be_made() {
        let made = Arc::new(AtomicU64::new(0));
        let fail = Arc::new(std::sync::atomic::AtomicBool::new(false));
        let mut capture = CaptureThread::new(Arc::new(LabClock::wall()), 200.0);
        let mut camera = capture.add(SlowCamera {
            made: made.clone(),
            fail: fail.clone(),
        });
        assert_eq!(camera.sensor(), Finger::Index);
        assert_eq!(camera.info().address, "slow");
        capture.spawn().expect("capture thread");

        assert!(wait_for(|| made.load(Ordering::Acquire) >= 3));
        // Each call returns at once (the camera takes 5 ms a frame), with the newest frame
        // made so far, then nothing until the next one.
        let started = std::time::Instant::now();
        let frame = camera.latest_frame().expect("no error").expect("a frame");
        assert!(started.elapsed() < Duration::from_millis(2));
        assert!(frame.sequence >= 2, "an older frame: {}", frame.sequence);
        assert!(camera.latest_frame().expect("no error").is_none());
        assert!(wait_for(
            || matches!(camera.latest_frame(), Ok(Some(newer)) if newer.sequence > frame.sequence)
        ));

        // An error reaches the loop, and frames come back once the camera does.
        fail.store(true, Ordering::Release);
        assert!(wait_for(|| camera.latest_frame().is_err()));
        fail.store(false, Ordering::Release);
        assert!(wait_for(|| matches!(camera.latest_frame(), Ok(Some(_)))));

        // The thread closes the camera once its handle is dropped.
        drop(camera);
        std::thread::sleep(Duration::from_millis(50));
        let after_drop = made.load(Ordering::Acquire);
        std::thread::sleep(Duration::from_millis(50));
        assert!(made.load(Ordering::Acquire) <= after_drop + 1);
    }

    #[test]
    fn the_thread_wakes_just_after_each_frame_boundary() {
        let wait = until_next_frame(1.0 + 0.25 / 120.0, 120.0);
        assert!((wait.as_secs_f64() - (0.75 / 120.0 + AFTER_BOUNDARY_S)).abs() < 1e-9);
        let at_boundary = until_next_frame(2.0, 120.0);
        assert!((at_boundary.as_secs_f64() - (1.0 / 120.0 + AFTER_BOUNDARY_S)).abs() < 1e-9);
    }
}
