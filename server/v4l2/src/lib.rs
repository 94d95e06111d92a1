//! Tactile cameras of the PP-Tac lab: the R-Tac's OV9281 (8-bit grey, 640x480, up to
//! 120 Hz over USB/UVC) through Video4Linux2, and a replay camera for recorded PNGs.
//!
//! - [`V4l2Camera`] implements [`pptac_devices::TactileCamera`]: it captures on its own
//!   thread through mmap buffers, keeps only the newest frame, stamps frames with the driver's
//!   `CLOCK_MONOTONIC` time mapped onto the lab clock, and reopens a lost camera with backoff
//!   while `latest_frame` reports [`pptac_devices::DeviceError::Disconnected`].
//! - [`PngFolderCamera`] replays a folder of grey PNGs at a rate on the lab clock.
//! - The parts that need no camera are pure and tested on their own: format choice
//!   ([`format::choose_format`]), pixel conversion ([`convert::to_grey`]), the sysfs lookup
//!   by serial or name ([`discover`]), and the capture thread's reconnect logic, driven
//!   through the small [`capture::FrameSource`] trait that the real device also implements.
//!
//! Feature `v4l` (default) builds the real driver; its `v4l` dependency runs bindgen and needs
//! `libclang-dev` at build time.

pub mod camera;
pub mod capture;
pub mod convert;
#[cfg(feature = "v4l")]
pub mod device;
pub mod discover;
mod error;
pub mod format;
pub mod png_folder;

pub use camera::{V4l2Camera, V4l2CameraConfig};
pub use capture::{CaptureStats, CaptureTiming, FrameSource, Link, SourceError, SourceFrame};
pub use error::V4l2Error;
pub use format::{ChosenFormat, FormatRequest, OfferedMode, PixelFormat};
pub use png_folder::{PngFolderCamera, PngFolderConfig};
