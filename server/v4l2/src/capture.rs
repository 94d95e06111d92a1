//! The capture thread: a [`FrameSource`] is read on its own thread, the newest frame waits in
//! a one-frame slot, and a lost device is reopened with exponential backoff.
//!
//! The real camera ([`crate::device::V4l2Source`]) and the fakes of the tests implement the
//! same small [`FrameSource`] trait, so the reconnect logic is tested without a camera.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use pptac_devices::{Finger, LabClock, LabTime, TactileFrame};

use crate::V4l2Error;
use crate::format::ChosenFormat;

/// One captured frame, already converted to grey.
#[derive(Debug, Clone, PartialEq)]
pub struct SourceFrame {
    /// Row-major grey levels, `width * height` bytes of the negotiated format.
    pub pixels: Vec<u8>,
    /// The driver's capture time on `CLOCK_MONOTONIC`, nanoseconds, when it gives one.
    pub monotonic_ns: Option<u64>,
    /// The driver's frame counter (restarts at each open); gaps are dropped frames.
    pub device_sequence: u32,
}

/// Why no frame came.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum SourceError {
    /// The device is gone (unplugged: `ENODEV`, read error); it will be reopened.
    #[error("{0}")]
    Gone(String),
    /// No frame within the timeout; the device is reopened as if gone.
    #[error("no frame within {0:?}")]
    Timeout(Duration),
    /// One frame was unusable (corrupt JPEG, error flag); the stream goes on.
    #[error("bad frame: {0}")]
    BadFrame(String),
}

/// A camera as the capture thread sees it. Implemented by the V4L2 device and by test fakes.
pub trait FrameSource: Send + 'static {
    /// Opens (or reopens after a loss) the device and negotiates its format.
    fn open(&mut self) -> Result<ChosenFormat, V4l2Error>;
    /// Waits up to `timeout` for the next frame.
    fn next_frame(&mut self, timeout: Duration) -> Result<SourceFrame, SourceError>;
    /// Releases the device (before a reopen, or at shutdown).
    fn close(&mut self);
}

/// Timing of the capture thread.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CaptureTiming {
    /// A stream without a frame for this long counts as lost.
    pub frame_timeout: Duration,
    /// First wait before a reopen.
    pub reconnect_min: Duration,
    /// Longest wait between reopen attempts.
    pub reconnect_max: Duration,
}

/// Exponential backoff between reopen attempts: `min`, `2 min`, `4 min` ... capped at `max`.
#[derive(Debug, Clone, PartialEq)]
pub struct Backoff {
    min: Duration,
    max: Duration,
    next: Duration,
}

impl Backoff {
    /// A backoff starting at `min`, doubling up to `max`.
    pub fn new(min: Duration, max: Duration) -> Self {
        Self {
            min,
            max: max.max(min),
            next: min,
        }
    }

    /// The wait before the next attempt; each call doubles the following one.
    pub fn next_delay(&mut self) -> Duration {
        let delay = self.next;
        self.next = (self.next * 2).min(self.max);
        delay
    }

    /// Back to the shortest wait (after a successful open).
    pub fn reset(&mut self) {
        self.next = self.min;
    }
}

/// Counters of a capture thread.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct CaptureStats {
    /// Frames captured and put in the slot.
    pub frames: u64,
    /// Frames the driver dropped (gaps in its frame counter).
    pub dropped: u64,
    /// Frames that came but could not be used (corrupt, error flag).
    pub bad_frames: u64,
    /// Times the device was lost.
    pub disconnects: u64,
    /// Successful reopens after a loss.
    pub reconnects: u64,
    /// Failed reopen attempts.
    pub failed_reopens: u64,
}

/// Whether the device is there.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Link {
    /// Streaming.
    Up,
    /// Lost; being reopened. The reason is what the driver saw last.
    Down {
        /// Why the device is considered gone.
        reason: String,
    },
}

#[derive(Debug)]
struct Slot {
    latest: Option<TactileFrame>,
    link: Link,
    stats: CaptureStats,
}

#[derive(Debug)]
struct Shared {
    slot: Mutex<Slot>,
    shutdown: AtomicBool,
}

impl Shared {
    fn slot(&self) -> MutexGuard<'_, Slot> {
        // A panic while holding the lock leaves plain data behind; keep serving it.
        self.slot
            .lock()
            .unwrap_or_else(|poisoned| poisoned.into_inner())
    }
}

/// Maps driver timestamps (`CLOCK_MONOTONIC`) onto the lab clock.
#[derive(Debug, Clone)]
pub struct LabTimeBase {
    clock: Arc<LabClock>,
    /// `CLOCK_MONOTONIC` at lab start, nanoseconds; `None` for a stepped clock.
    lab_start_monotonic_ns: Option<i128>,
}

impl LabTimeBase {
    /// Reads `CLOCK_MONOTONIC` and the lab clock's start instant once. On Linux `Instant` is
    /// `CLOCK_MONOTONIC` too, so the offset does not drift. A stepped (simulated) clock has no
    /// relation to the driver's times: frames then get the lab time at which they arrive.
    pub fn new(clock: Arc<LabClock>) -> Self {
        let lab_start_monotonic_ns = match &*clock {
            LabClock::Wall { start } => monotonic_now_ns()
                .map(|now_ns| i128::from(now_ns) - start.elapsed().as_nanos() as i128),
            LabClock::Stepped { .. } => None,
        };
        Self {
            clock,
            lab_start_monotonic_ns,
        }
    }

    /// The lab time of a frame the driver stamped `monotonic_ns` (or did not stamp).
    pub fn lab_time(&self, monotonic_ns: Option<u64>) -> LabTime {
        match (self.lab_start_monotonic_ns, monotonic_ns) {
            (Some(start_ns), Some(stamp_ns)) => lab_time_from_monotonic(stamp_ns, start_ns),
            _ => self.clock.now(),
        }
    }
}

/// `stamp_ns - lab_start_monotonic_ns`, clamped at the lab's start.
pub fn lab_time_from_monotonic(stamp_ns: u64, lab_start_monotonic_ns: i128) -> LabTime {
    let since_start = i128::from(stamp_ns) - lab_start_monotonic_ns;
    LabTime(since_start.clamp(0, i128::from(u64::MAX)) as u64)
}

/// `CLOCK_MONOTONIC` now, nanoseconds.
pub fn monotonic_now_ns() -> Option<u64> {
    let now = nix::time::clock_gettime(nix::time::ClockId::CLOCK_MONOTONIC).ok()?;
    Some(now.tv_sec() as u64 * 1_000_000_000 + now.tv_nsec() as u64)
}

/// A running capture thread and the consumer's side of its slot.
#[derive(Debug)]
pub struct Capture {
    shared: Arc<Shared>,
    thread: Option<JoinHandle<()>>,
    last_returned: Option<u64>,
}

impl Capture {
    /// Starts capturing from an already opened `source` of format `format`.
    pub fn start<S: FrameSource>(
        sensor: Finger,
        source: S,
        format: ChosenFormat,
        timing: CaptureTiming,
        time_base: LabTimeBase,
    ) -> std::io::Result<Self> {
        let shared = Arc::new(Shared {
            slot: Mutex::new(Slot {
                latest: None,
                link: Link::Up,
                stats: CaptureStats::default(),
            }),
            shutdown: AtomicBool::new(false),
        });
        let thread_shared = shared.clone();
        let thread = std::thread::Builder::new()
            .name(format!("camera-{sensor}"))
            .spawn(move || {
                CaptureLoop {
                    sensor,
                    source,
                    format,
                    timing,
                    time_base,
                    shared: thread_shared,
                    sequence: 0,
                    last_device_sequence: None,
                    backoff: Backoff::new(timing.reconnect_min, timing.reconnect_max),
                }
                .run()
            })?;
        Ok(Self {
            shared,
            thread: Some(thread),
            last_returned: None,
        })
    }

    /// The newest frame if it is newer than the last one returned; `Err(reason)` while the
    /// device is lost. Holds the slot's lock only to clone an `Arc`.
    pub fn latest_frame(&mut self) -> Result<Option<TactileFrame>, String> {
        let slot = self.shared.slot();
        if let Link::Down { reason } = &slot.link {
            return Err(reason.clone());
        }
        let Some(frame) = slot.latest.as_ref() else {
            return Ok(None);
        };
        if self.last_returned == Some(frame.sequence) {
            return Ok(None);
        }
        self.last_returned = Some(frame.sequence);
        Ok(Some(frame.clone()))
    }

    /// Counters so far.
    pub fn stats(&self) -> CaptureStats {
        self.shared.slot().stats
    }

    /// Whether the device is streaming or lost.
    pub fn link(&self) -> Link {
        self.shared.slot().link.clone()
    }
}

impl Drop for Capture {
    fn drop(&mut self) {
        self.shared.shutdown.store(true, Ordering::Release);
        if let Some(thread) = self.thread.take() {
            let _ = thread.join();
        }
    }
}

struct CaptureLoop<S> {
    sensor: Finger,
    source: S,
    format: ChosenFormat,
    timing: CaptureTiming,
    time_base: LabTimeBase,
    shared: Arc<Shared>,
    sequence: u64,
    last_device_sequence: Option<u32>,
    backoff: Backoff,
}

/// Longest sleep between shutdown checks while waiting to reopen.
const SHUTDOWN_POLL: Duration = Duration::from_millis(20);

impl<S: FrameSource> CaptureLoop<S> {
    fn run(mut self) {
        let mut retry_at: Option<Instant> = None;
        while !self.shared.shutdown.load(Ordering::Acquire) {
            match retry_at {
                None => {
                    if let Some(reason) = self.capture_one() {
                        self.source.close();
                        self.last_device_sequence = None;
                        let mut slot = self.shared.slot();
                        slot.stats.disconnects += 1;
                        slot.link = Link::Down { reason };
                        drop(slot);
                        retry_at = Some(Instant::now() + self.backoff.next_delay());
                    }
                }
                Some(at) => {
                    let now = Instant::now();
                    if now < at {
                        std::thread::sleep((at - now).min(SHUTDOWN_POLL));
                        continue;
                    }
                    retry_at = self.reopen();
                }
            }
        }
        self.source.close();
    }

    /// Reads one frame into the slot; returns why the device counts as lost, if it does.
    fn capture_one(&mut self) -> Option<String> {
        match self.source.next_frame(self.timing.frame_timeout) {
            Ok(frame) => {
                self.publish(frame);
                None
            }
            Err(SourceError::BadFrame(_)) => {
                self.shared.slot().stats.bad_frames += 1;
                None
            }
            Err(lost) => Some(lost.to_string()),
        }
    }

    /// One reopen attempt; returns when to try again if it failed.
    fn reopen(&mut self) -> Option<Instant> {
        let reason = match self.source.open() {
            Ok(format) if same_frame_size(&format, &self.format) => {
                self.format = format;
                self.backoff.reset();
                let mut slot = self.shared.slot();
                slot.stats.reconnects += 1;
                slot.link = Link::Up;
                return None;
            }
            Ok(format) => {
                self.source.close();
                format!(
                    "reopened with {}x{} instead of {}x{}",
                    format.width, format.height, self.format.width, self.format.height
                )
            }
            Err(error) => error.to_string(),
        };
        let mut slot = self.shared.slot();
        slot.stats.failed_reopens += 1;
        slot.link = Link::Down { reason };
        drop(slot);
        Some(Instant::now() + self.backoff.next_delay())
    }

    fn publish(&mut self, frame: SourceFrame) {
        let dropped = match self.last_device_sequence {
            Some(last) => u64::from(frame.device_sequence.wrapping_sub(last).saturating_sub(1)),
            None => 0,
        };
        self.last_device_sequence = Some(frame.device_sequence);
        let captured_at = self.time_base.lab_time(frame.monotonic_ns);
        let tactile = TactileFrame {
            sensor: self.sensor,
            sequence: self.sequence,
            captured_at,
            width: self.format.width,
            height: self.format.height,
            pixels: frame.pixels.into(),
        };
        self.sequence += 1;
        let mut slot = self.shared.slot();
        slot.stats.frames += 1;
        slot.stats.dropped += dropped;
        // The previous frame is released after the lock (its pixels may be the last Arc).
        let previous = slot.latest.replace(tactile);
        drop(slot);
        drop(previous);
    }
}

fn same_frame_size(a: &ChosenFormat, b: &ChosenFormat) -> bool {
    (a.width, a.height) == (b.width, b.height)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn backoff_doubles_up_to_its_cap_and_resets() {
        let mut backoff = Backoff::new(Duration::from_millis(100), Duration::from_millis(500));
        let delays: Vec<u128> = (0..5).map(|_| backoff.next_delay().as_millis()).collect();
        assert_eq!(delays, [100, 200, 400, 500, 500]);
        backoff.reset();
        assert_eq!(backoff.next_delay(), Duration::from_millis(100));
    }

    #[test]
    fn driver_times_map_onto_the_lab_clock() {
        let start_ns = 5_000_000_000_i128;
        assert_eq!(
            lab_time_from_monotonic(5_250_000_000, start_ns),
            LabTime(250_000_000)
        );
        // A frame exposed before the lab started is stamped at its start.
        assert_eq!(lab_time_from_monotonic(4_000_000_000, start_ns), LabTime(0));
    }

    #[test]
    fn the_wall_time_base_agrees_with_the_lab_clock() {
        let clock = Arc::new(LabClock::wall());
        std::thread::sleep(Duration::from_millis(5));
        let base = LabTimeBase::new(clock.clone());
        let stamped = base.lab_time(monotonic_now_ns());
        let lab_now = clock.now();
        let difference_ns = lab_now.0.abs_diff(stamped.0);
        assert!(
            difference_ns < 2_000_000,
            "monotonic and lab clock differ by {difference_ns} ns"
        );
        assert!(stamped.0 >= 5_000_000);
    }

    #[test]
    fn a_stepped_clock_stamps_frames_with_lab_time() {
        let clock = Arc::new(LabClock::stepped());
        clock.advance(42);
        let base = LabTimeBase::new(clock);
        assert_eq!(base.lab_time(Some(9_999_999_999)), LabTime(42));
    }
}
