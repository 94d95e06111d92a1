//! [`V4l2Camera`]: a tactile camera captured on its own thread, behind
//! [`pptac_devices::TactileCamera`].

use std::sync::Arc;
use std::time::Duration;

use pptac_devices::{
    DeviceError, DeviceInfo, FRAME_HEIGHT_PX, FRAME_WIDTH_PX, Finger, LabClock, TactileCamera,
    TactileFrame,
};

use crate::V4l2Error;
use crate::capture::{Capture, CaptureStats, CaptureTiming, FrameSource, LabTimeBase, Link};
use crate::format::{ChosenFormat, FormatRequest};

/// Configuration of one V4L2 tactile camera, as embedded in `lab.toml`. Unknown fields are
/// refused so that a typo does not pass silently.
///
/// ```toml
/// [cameras.index]
/// backend = "v4l2"
/// device = "UC621A"        # USB serial, camera name, or a path such as /dev/video2
/// fps = 120
/// ```
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct V4l2CameraConfig {
    /// The camera: a device path (`/dev/video2`, `/dev/v4l/by-id/...`), or the USB serial
    /// number or the name of the camera as listed in `/sys/class/video4linux/*/name`.
    pub device: String,
    /// Wanted frame rate, frames per second (R-Tac: up to 120).
    #[serde(default = "default_fps")]
    pub fps: u32,
    /// Frame width, pixels.
    #[serde(default = "default_width")]
    pub width: u32,
    /// Frame height, pixels.
    #[serde(default = "default_height")]
    pub height: u32,
    /// Number of mmap buffers the driver fills in turn.
    #[serde(default = "default_buffers")]
    pub buffers: u32,
    /// A stream without a frame for this long counts as lost and is reopened, milliseconds.
    #[serde(default = "default_frame_timeout_ms")]
    pub frame_timeout_ms: u64,
    /// First wait before reopening a lost camera, milliseconds; doubles per failed attempt.
    #[serde(default = "default_reconnect_min_ms")]
    pub reconnect_min_ms: u64,
    /// Longest wait between reopen attempts, milliseconds.
    #[serde(default = "default_reconnect_max_ms")]
    pub reconnect_max_ms: u64,
}

fn default_fps() -> u32 {
    120
}
fn default_width() -> u32 {
    FRAME_WIDTH_PX
}
fn default_height() -> u32 {
    FRAME_HEIGHT_PX
}
fn default_buffers() -> u32 {
    4
}
fn default_frame_timeout_ms() -> u64 {
    1_000
}
fn default_reconnect_min_ms() -> u64 {
    100
}
fn default_reconnect_max_ms() -> u64 {
    2_000
}

impl V4l2CameraConfig {
    /// The config for `device` with every other field at its default.
    pub fn for_device(device: &str) -> Self {
        Self {
            device: device.into(),
            fps: default_fps(),
            width: default_width(),
            height: default_height(),
            buffers: default_buffers(),
            frame_timeout_ms: default_frame_timeout_ms(),
            reconnect_min_ms: default_reconnect_min_ms(),
            reconnect_max_ms: default_reconnect_max_ms(),
        }
    }

    /// Checks what serde cannot: non-zero size, rate, buffers and timeout.
    pub fn validate(&self) -> Result<(), V4l2Error> {
        let problem = if self.device.trim().is_empty() {
            Some("device is empty")
        } else if self.fps == 0 {
            Some("fps must be at least 1")
        } else if self.width == 0 || self.height == 0 {
            Some("width and height must be at least 1")
        } else if self.buffers < 2 {
            Some("buffers must be at least 2 (one filled while one is read)")
        } else if self.frame_timeout_ms == 0 {
            Some("frame_timeout_ms must be at least 1")
        } else {
            None
        };
        match problem {
            Some(problem) => Err(V4l2Error::Config(format!("{}: {problem}", self.device))),
            None => Ok(()),
        }
    }

    /// What format negotiation asks for.
    pub fn request(&self) -> FormatRequest {
        FormatRequest {
            width: self.width,
            height: self.height,
            fps: f64::from(self.fps),
        }
    }

    /// Timing of the capture thread.
    pub fn timing(&self) -> CaptureTiming {
        CaptureTiming {
            frame_timeout: Duration::from_millis(self.frame_timeout_ms),
            reconnect_min: Duration::from_millis(self.reconnect_min_ms),
            reconnect_max: Duration::from_millis(self.reconnect_max_ms),
        }
    }
}

/// A tactile camera read on its own capture thread. `latest_frame` never waits on the camera:
/// it takes the newest frame from a one-frame slot.
#[derive(Debug)]
pub struct V4l2Camera {
    sensor: Finger,
    info: DeviceInfo,
    format: ChosenFormat,
    capture: Capture,
}

impl V4l2Camera {
    /// Opens the camera of `sensor` as configured and starts capturing. A camera that is
    /// absent, offers no usable format or refuses the format fails here, naming the device.
    #[cfg(feature = "v4l")]
    pub fn open(
        sensor: Finger,
        config: &V4l2CameraConfig,
        clock: Arc<LabClock>,
    ) -> Result<Self, V4l2Error> {
        config.validate()?;
        let source =
            crate::device::V4l2Source::new(&config.device, config.request(), config.buffers);
        Self::with_source(sensor, &config.device, source, config.timing(), clock)
    }

    /// Without the `v4l` feature there is no V4L2 support: always an error.
    #[cfg(not(feature = "v4l"))]
    pub fn open(
        _sensor: Finger,
        config: &V4l2CameraConfig,
        _clock: Arc<LabClock>,
    ) -> Result<Self, V4l2Error> {
        Err(V4l2Error::Unsupported(config.device.clone()))
    }

    /// Opens `source` and starts capturing from it: how [`V4l2Camera::open`] runs the real
    /// device, and how the tests run fakes. `address` is what [`TactileCamera::info`] reports.
    pub fn with_source<S: FrameSource>(
        sensor: Finger,
        address: &str,
        mut source: S,
        timing: CaptureTiming,
        clock: Arc<LabClock>,
    ) -> Result<Self, V4l2Error> {
        let format = source.open()?;
        let capture = Capture::start(sensor, source, format, timing, LabTimeBase::new(clock))
            .map_err(|error| V4l2Error::Io {
                path: address.into(),
                action: "start the capture thread",
                source: error,
            })?;
        Ok(Self {
            sensor,
            info: DeviceInfo {
                backend: "v4l2".into(),
                address: address.into(),
            },
            format,
            capture,
        })
    }

    /// The format negotiated at open.
    pub fn format(&self) -> ChosenFormat {
        self.format
    }

    /// Capture counters (frames, dropped, bad, disconnects, reconnects).
    pub fn stats(&self) -> CaptureStats {
        self.capture.stats()
    }

    /// Whether the camera is streaming or lost.
    pub fn link(&self) -> Link {
        self.capture.link()
    }

    fn device_name(&self) -> String {
        format!("camera {} ({})", self.sensor, self.info.address)
    }
}

impl TactileCamera for V4l2Camera {
    fn sensor(&self) -> Finger {
        self.sensor
    }

    fn info(&self) -> DeviceInfo {
        self.info.clone()
    }

    fn latest_frame(&mut self) -> Result<Option<TactileFrame>, DeviceError> {
        self.capture
            .latest_frame()
            .map_err(|reason| DeviceError::Disconnected {
                device: self.device_name(),
                reason,
            })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn config_defaults_and_unknown_fields() {
        let config: V4l2CameraConfig = toml::from_str(r#"device = "/dev/video2""#).unwrap();
        assert_eq!(config, V4l2CameraConfig::for_device("/dev/video2"));
        assert_eq!((config.fps, config.width, config.height), (120, 640, 480));
        config.validate().unwrap();
        let error = toml::from_str::<V4l2CameraConfig>("device = \"x\"\nfsp = 60").unwrap_err();
        assert!(error.to_string().contains("fsp"), "{error}");
        let zero = V4l2CameraConfig {
            fps: 0,
            ..V4l2CameraConfig::for_device("UC621A")
        };
        assert!(zero.validate().unwrap_err().to_string().contains("UC621A"));
    }
}
