//! The real V4L2 path: errors on this machine without cameras, and a capture check on a
//! camera named by `PPTAC_V4L2_DEVICE` (path, serial or name) when one is plugged in.

// Test code: a failed unwrap is a failed test.
#![allow(clippy::unwrap_used)]
#![cfg(feature = "v4l")]

use std::io::Write;
use std::sync::Arc;
use std::time::{Duration, Instant};

use pptac_devices::{Finger, LabClock, TactileCamera};
use pptac_v4l2::{V4l2Camera, V4l2CameraConfig, V4l2Error};

#[test]
fn a_missing_device_path_fails_the_open_naming_it() {
    let config = V4l2CameraConfig::for_device("/dev/pptac-no-such-video");
    let error = V4l2Camera::open(Finger::Middle, &config, Arc::new(LabClock::wall())).unwrap_err();
    assert!(
        matches!(error, V4l2Error::Io { action: "open", .. }),
        "{error}"
    );
    assert!(
        error.to_string().contains("/dev/pptac-no-such-video"),
        "{error}"
    );
}

#[test]
fn an_unknown_serial_fails_the_open_naming_it() {
    let config = V4l2CameraConfig::for_device("PPTAC-NO-SUCH-SERIAL");
    let error = V4l2Camera::open(Finger::Ring, &config, Arc::new(LabClock::wall())).unwrap_err();
    assert!(matches!(error, V4l2Error::NotFound { .. }), "{error}");
    assert!(
        error.to_string().contains("PPTAC-NO-SUCH-SERIAL"),
        "{error}"
    );
}

#[test]
fn a_real_camera_streams_grey_frames() {
    let Some(device) = std::env::var_os("PPTAC_V4L2_DEVICE") else {
        // Straight to stderr: the harness captures `eprintln!` of passing tests.
        let _ = writeln!(
            std::io::stderr(),
            "\n*** a_real_camera_streams_grey_frames DID NOT RUN: set PPTAC_V4L2_DEVICE to a \
             camera (/dev/videoN, USB serial or name) ***\n"
        );
        return;
    };
    let config = V4l2CameraConfig::for_device(&device.to_string_lossy());
    let clock = Arc::new(LabClock::wall());
    let mut camera = V4l2Camera::open(Finger::Index, &config, clock.clone()).unwrap();
    let format = camera.format();
    let started = Instant::now();
    let mut frames = Vec::new();
    while frames.len() < 120 && started.elapsed() < Duration::from_secs(5) {
        if let Some(frame) = camera.latest_frame().unwrap() {
            frames.push(frame);
        }
        std::thread::sleep(Duration::from_micros(500));
    }
    assert!(frames.len() >= 30, "{} frames in 5 s", frames.len());
    let first = &frames[0];
    let last = &frames[frames.len() - 1];
    let span_s = (last.captured_at.0 - first.captured_at.0) as f64 * 1e-9;
    let fps = (last.sequence - first.sequence) as f64 / span_s;
    let latency_ms = (clock.now().0.saturating_sub(last.captured_at.0)) as f64 * 1e-6;
    eprintln!(
        "{device:?}: {format:?}; {fps:.1} fps by driver timestamps, {latency_ms:.1} ms from \
         exposure stamp to now, stats {:?}",
        camera.stats()
    );
    assert_eq!(last.pixels.len(), (format.width * format.height) as usize);
}
