//! The capture thread and `V4l2Camera` driven by a fake device behind `FrameSource`: frames,
//! unplug and replug with backoff, stalls, bad and dropped frames.

// Test code: a failed unwrap is a failed test.
#![allow(clippy::unwrap_used)]

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use pptac_devices::{DeviceError, Finger, LabClock, TactileCamera, TactileFrame};
use pptac_v4l2::capture::monotonic_now_ns;
use pptac_v4l2::{
    CaptureTiming, ChosenFormat, FrameSource, Link, PixelFormat, SourceError, SourceFrame,
    V4l2Camera, V4l2Error,
};

const WIDTH: u32 = 8;
const HEIGHT: u32 = 6;

#[derive(Debug, Default)]
struct Script {
    unplugged: bool,
    stalled: bool,
    bad_frames_left: u32,
    skip_device_sequence: u32,
    opens: Vec<Instant>,
    device_sequence: u32,
    open: bool,
}

#[derive(Clone, Default)]
struct FakeCamera(Arc<Mutex<Script>>);

impl FakeCamera {
    fn script(&self) -> std::sync::MutexGuard<'_, Script> {
        self.0.lock().unwrap()
    }
}

impl FrameSource for FakeCamera {
    fn open(&mut self) -> Result<ChosenFormat, V4l2Error> {
        let mut script = self.script();
        script.opens.push(Instant::now());
        if script.unplugged {
            return Err(V4l2Error::Io {
                path: "/dev/video-fake".into(),
                action: "open",
                source: std::io::Error::from(std::io::ErrorKind::NotFound),
            });
        }
        script.open = true;
        script.device_sequence = 0;
        Ok(ChosenFormat {
            pixel_format: PixelFormat::Grey,
            width: WIDTH,
            height: HEIGHT,
            fps: 1000.0,
        })
    }

    fn next_frame(&mut self, timeout: Duration) -> Result<SourceFrame, SourceError> {
        // A 1 kHz camera.
        std::thread::sleep(Duration::from_millis(1));
        let mut script = self.script();
        assert!(script.open, "next_frame on a closed device");
        if script.unplugged {
            return Err(SourceError::Gone(
                "/dev/video-fake: unplugged: No such device".into(),
            ));
        }
        if script.stalled {
            drop(script);
            std::thread::sleep(timeout);
            return Err(SourceError::Timeout(timeout));
        }
        if script.bad_frames_left > 0 {
            script.bad_frames_left -= 1;
            return Err(SourceError::BadFrame("corrupt".into()));
        }
        script.device_sequence += 1 + std::mem::take(&mut script.skip_device_sequence);
        Ok(SourceFrame {
            pixels: vec![(script.device_sequence % 256) as u8; (WIDTH * HEIGHT) as usize],
            monotonic_ns: monotonic_now_ns(),
            device_sequence: script.device_sequence,
        })
    }

    fn close(&mut self) {
        self.script().open = false;
    }
}

fn timing() -> CaptureTiming {
    CaptureTiming {
        frame_timeout: Duration::from_millis(50),
        reconnect_min: Duration::from_millis(10),
        reconnect_max: Duration::from_millis(40),
    }
}

fn open_fake(fake: &FakeCamera, clock: Arc<LabClock>) -> V4l2Camera {
    V4l2Camera::with_source(Finger::Index, "fake", fake.clone(), timing(), clock).unwrap()
}

/// Polls until `accept` takes a result, or fails after `within`.
fn wait_for<T>(
    camera: &mut V4l2Camera,
    within: Duration,
    mut accept: impl FnMut(Result<Option<TactileFrame>, DeviceError>) -> Option<T>,
) -> T {
    let deadline = Instant::now() + within;
    loop {
        if let Some(value) = accept(camera.latest_frame()) {
            return value;
        }
        assert!(
            Instant::now() < deadline,
            "condition not met within {within:?}"
        );
        std::thread::sleep(Duration::from_millis(1));
    }
}

/// The next frame, waiting through a disconnection.
fn next_frame(camera: &mut V4l2Camera) -> TactileFrame {
    wait_for(camera, Duration::from_secs(2), |result| {
        result.ok().flatten()
    })
}

#[test]
fn frames_arrive_once_each_in_order_with_lab_times() {
    let clock = Arc::new(LabClock::wall());
    let fake = FakeCamera::default();
    let mut camera = open_fake(&fake, clock.clone());
    assert_eq!(camera.sensor(), Finger::Index);
    assert_eq!(camera.info().backend, "v4l2");
    let mut previous: Option<TactileFrame> = None;
    for _ in 0..20 {
        let frame = next_frame(&mut camera);
        assert_eq!((frame.width, frame.height), (WIDTH, HEIGHT));
        assert_eq!(frame.pixels.len(), (WIDTH * HEIGHT) as usize);
        assert_eq!(frame.sensor, Finger::Index);
        let now = clock.now();
        assert!(frame.captured_at <= now, "a frame from the future");
        assert!(
            now.0 - frame.captured_at.0 < 200_000_000,
            "frame stamped {:?} before now",
            Duration::from_nanos(now.0 - frame.captured_at.0)
        );
        if let Some(previous) = &previous {
            assert!(frame.sequence > previous.sequence);
            assert!(frame.captured_at > previous.captured_at);
        }
        previous = Some(frame);
    }
    // The slot keeps only the newest frame: a slow reader skips frames instead of queueing.
    std::thread::sleep(Duration::from_millis(30));
    let latest = next_frame(&mut camera);
    let last_seen = previous.unwrap().sequence;
    assert!(
        latest.sequence >= last_seen + 5,
        "{} after {last_seen}",
        latest.sequence
    );
    assert!(camera.stats().frames > latest.sequence);
}

#[test]
fn an_unplugged_camera_reports_disconnected_is_retried_with_backoff_and_comes_back() {
    let clock = Arc::new(LabClock::wall());
    let fake = FakeCamera::default();
    let mut camera = open_fake(&fake, clock);
    let before = next_frame(&mut camera);

    fake.script().unplugged = true;
    let reason = wait_for(&mut camera, Duration::from_secs(2), |result| match result {
        Err(DeviceError::Disconnected { device, reason }) => {
            assert!(
                device.contains("index") && device.contains("fake"),
                "{device}"
            );
            Some(reason)
        }
        _ => None,
    });
    assert!(reason.contains("unplugged"), "{reason}");
    assert!(matches!(camera.link(), Link::Down { .. }));

    std::thread::sleep(Duration::from_millis(300));
    // Still gone: every call says so, none blocks.
    let started = Instant::now();
    let error = camera.latest_frame().unwrap_err();
    assert!(started.elapsed() < Duration::from_millis(50));
    assert!(
        error.to_string().contains("open"),
        "the failed reopen is reported: {error}"
    );
    let reopens: Vec<Instant> = fake.script().opens[1..].to_vec();
    // Waits of 10, 20, 40, 40 ... ms: about 9 attempts in 300 ms, never one a millisecond.
    assert!(
        (3..=14).contains(&reopens.len()),
        "{} reopen attempts in 300 ms",
        reopens.len()
    );
    let gaps: Vec<Duration> = reopens.windows(2).map(|w| w[1] - w[0]).collect();
    assert!(
        gaps.iter().all(|gap| *gap >= Duration::from_millis(9)),
        "{gaps:?}"
    );
    assert!(
        gaps.last().unwrap() >= &Duration::from_millis(35),
        "{gaps:?}"
    );

    fake.script().unplugged = false;
    let after = next_frame(&mut camera);
    assert!(
        after.sequence > before.sequence,
        "sequence numbers continue"
    );
    let stats = camera.stats();
    assert_eq!((stats.disconnects, stats.reconnects), (1, 1));
    assert!(stats.failed_reopens >= 3);
    assert_eq!(camera.link(), Link::Up);
}

#[test]
fn a_stalled_stream_times_out_and_is_reopened() {
    let fake = FakeCamera::default();
    let mut camera = open_fake(&fake, Arc::new(LabClock::wall()));
    next_frame(&mut camera);
    fake.script().stalled = true;
    let reason = wait_for(&mut camera, Duration::from_secs(2), |result| match result {
        Err(DeviceError::Disconnected { reason, .. }) => Some(reason),
        _ => None,
    });
    assert!(reason.contains("no frame within 50ms"), "{reason}");
    let opens_before = fake.script().opens.len();
    fake.script().stalled = false;
    next_frame(&mut camera);
    assert!(fake.script().opens.len() > opens_before);
    assert_eq!(camera.stats().reconnects, 1);
}

#[test]
fn bad_frames_are_skipped_and_driver_drops_are_counted() {
    let fake = FakeCamera::default();
    let mut camera = open_fake(&fake, Arc::new(LabClock::wall()));
    next_frame(&mut camera);
    {
        let mut script = fake.script();
        script.bad_frames_left = 3;
        script.skip_device_sequence = 4;
    }
    let deadline = Instant::now() + Duration::from_secs(2);
    while camera.stats().dropped < 4 || camera.stats().bad_frames < 3 {
        assert!(Instant::now() < deadline, "{:?}", camera.stats());
        std::thread::sleep(Duration::from_millis(2));
    }
    let stats = camera.stats();
    assert_eq!(
        (stats.bad_frames, stats.dropped, stats.disconnects),
        (3, 4, 0)
    );
    next_frame(&mut camera);
}

#[test]
fn a_camera_absent_at_start_fails_the_open() {
    let fake = FakeCamera::default();
    fake.script().unplugged = true;
    let error = V4l2Camera::with_source(
        Finger::Thumb,
        "fake",
        fake.clone(),
        timing(),
        Arc::new(LabClock::wall()),
    )
    .unwrap_err();
    assert!(error.to_string().contains("/dev/video-fake"), "{error}");
}

#[test]
fn a_stepped_clock_stamps_frames_with_its_own_time() {
    let clock = Arc::new(LabClock::stepped());
    clock.advance(7_000_000_000);
    let fake = FakeCamera::default();
    let mut camera = open_fake(&fake, clock);
    assert_eq!(next_frame(&mut camera).captured_at.0, 7_000_000_000);
}
