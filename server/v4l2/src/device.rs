//! The real camera: a V4L2 capture node streamed through mmap buffers (crate `v4l`).

use std::path::{Path, PathBuf};
use std::time::Duration;

use v4l::buffer::{Flags as BufferFlags, Type as BufferType};
use v4l::capability::Flags as CapabilityFlags;
use v4l::frameinterval::FrameIntervalEnum;
use v4l::framesize::FrameSizeEnum;
use v4l::io::traits::CaptureStream;
use v4l::prelude::{Device, MmapStream};
use v4l::video::Capture as _;
use v4l::video::capture::Parameters;
use v4l::{Format, FourCC, Fraction};

use crate::V4l2Error;
use crate::capture::{FrameSource, SourceError, SourceFrame};
use crate::convert::to_grey;
use crate::discover::{SYSFS_VIDEO4LINUX, resolve_device, scan_video_nodes};
use crate::format::{
    ChosenFormat, FormatRequest, OfferedMode, choose_format, describe_offered, fps_in_range,
};

/// `ENODEV`: the device was unplugged.
const ENODEV: i32 = 19;

struct Streaming {
    path: PathBuf,
    // Declared before `device` so that it is dropped first (it stops the stream).
    stream: MmapStream<'static>,
    _device: Device,
    format: ChosenFormat,
    stride: usize,
}

/// A V4L2 camera named by path, USB serial or name (see [`crate::discover`]); the name is
/// looked up again at every open, because a replugged camera may come back as another
/// `/dev/videoN`.
pub struct V4l2Source {
    spec: String,
    request: FormatRequest,
    buffer_count: u32,
    streaming: Option<Streaming>,
}

impl V4l2Source {
    /// A source for the camera `spec` (`/dev/videoN`, a serial or a name), not yet opened.
    pub fn new(spec: &str, request: FormatRequest, buffer_count: u32) -> Self {
        Self {
            spec: spec.into(),
            request,
            buffer_count,
            streaming: None,
        }
    }

    /// The device file in use, once opened.
    pub fn path(&self) -> Option<&Path> {
        self.streaming
            .as_ref()
            .map(|streaming| streaming.path.as_path())
    }

    fn resolve(&self) -> Result<PathBuf, V4l2Error> {
        let nodes = scan_video_nodes(Path::new(SYSFS_VIDEO4LINUX), Path::new("/dev")).map_err(
            |source| V4l2Error::Io {
                path: SYSFS_VIDEO4LINUX.into(),
                action: "list video devices",
                source,
            },
        )?;
        resolve_device(&self.spec, &nodes).map_err(|source| V4l2Error::NotFound {
            spec: self.spec.clone(),
            source,
        })
    }
}

/// Everything `device` offers, as frame sizes and rates per pixel format. Rates of stepwise
/// ranges are reduced to the one closest to `requested_fps`; stepwise sizes to the requested
/// size when it lies inside.
pub fn offered_modes(
    device: &Device,
    request: &FormatRequest,
) -> std::io::Result<Vec<OfferedMode>> {
    let mut modes = Vec::new();
    for description in device.enum_formats()? {
        let fourcc = description.fourcc;
        let sizes: Vec<(u32, u32)> = match device.enum_framesizes(fourcc) {
            Ok(sizes) => sizes
                .into_iter()
                .flat_map(|size| match size.size {
                    FrameSizeEnum::Discrete(discrete) => vec![(discrete.width, discrete.height)],
                    FrameSizeEnum::Stepwise(range) => {
                        let inside = (range.min_width..=range.max_width).contains(&request.width)
                            && (range.min_height..=range.max_height).contains(&request.height);
                        if inside {
                            vec![(request.width, request.height)]
                        } else {
                            vec![(range.max_width, range.max_height)]
                        }
                    }
                })
                .collect(),
            // Some drivers cannot list sizes: the current one is all we know.
            Err(_) => match device.format() {
                Ok(current) if current.fourcc == fourcc => vec![(current.width, current.height)],
                _ => Vec::new(),
            },
        };
        for (width, height) in sizes {
            let fps = match device.enum_frameintervals(fourcc, width, height) {
                Ok(intervals) => intervals
                    .into_iter()
                    .filter_map(|interval| match interval.interval {
                        FrameIntervalEnum::Discrete(fraction) => fps_of(fraction),
                        FrameIntervalEnum::Stepwise(range) => {
                            let fastest = fps_of(range.min)?;
                            let slowest = fps_of(range.max).unwrap_or(fastest);
                            Some(fps_in_range(request.fps, slowest, fastest))
                        }
                    })
                    .collect(),
                Err(_) => Vec::new(),
            };
            modes.push(OfferedMode {
                fourcc: fourcc.repr,
                width,
                height,
                fps,
            });
        }
    }
    Ok(modes)
}

/// Frames per second of a frame interval (seconds as a fraction).
fn fps_of(interval: Fraction) -> Option<f64> {
    (interval.numerator > 0 && interval.denominator > 0)
        .then(|| f64::from(interval.denominator) / f64::from(interval.numerator))
}

fn io_error(path: &Path, action: &'static str) -> impl FnOnce(std::io::Error) -> V4l2Error {
    let path = path.to_path_buf();
    move |source| V4l2Error::Io {
        path,
        action,
        source,
    }
}

impl FrameSource for V4l2Source {
    fn open(&mut self) -> Result<ChosenFormat, V4l2Error> {
        self.close();
        let path = self.resolve()?;
        let device = Device::with_path(&path).map_err(io_error(&path, "open"))?;
        let capabilities = device
            .query_caps()
            .map_err(io_error(&path, "query capabilities"))?;
        let needed = CapabilityFlags::VIDEO_CAPTURE | CapabilityFlags::STREAMING;
        if !capabilities.capabilities.contains(needed) {
            return Err(V4l2Error::NoUsableFormat {
                path,
                width: self.request.width,
                height: self.request.height,
                offered: format!(
                    "no streaming video capture (capabilities {})",
                    capabilities.capabilities
                ),
            });
        }
        let offered =
            offered_modes(&device, &self.request).map_err(io_error(&path, "list formats"))?;
        let chosen =
            choose_format(&offered, &self.request).ok_or_else(|| V4l2Error::NoUsableFormat {
                path: path.clone(),
                width: self.request.width,
                height: self.request.height,
                offered: describe_offered(&offered),
            })?;
        let asked = Format::new(
            chosen.width,
            chosen.height,
            FourCC::new(&chosen.pixel_format.fourcc()),
        );
        let set = device
            .set_format(&asked)
            .map_err(io_error(&path, "set format"))?;
        if (set.width, set.height, set.fourcc) != (asked.width, asked.height, asked.fourcc) {
            return Err(V4l2Error::Negotiation {
                path,
                asked: asked.to_string(),
                got: set.to_string(),
            });
        }
        // The driver rounds to the nearest interval it supports.
        let interval = Fraction::new(1000, (chosen.fps * 1000.0).round().max(1.0) as u32);
        let parameters = device
            .set_params(&Parameters::new(interval))
            .map_err(io_error(&path, "set frame rate"))?;
        let fps = fps_of(parameters.interval).unwrap_or(chosen.fps);
        let mut stream =
            MmapStream::with_buffers(&device, BufferType::VideoCapture, self.buffer_count)
                .map_err(io_error(&path, "map buffers"))?;
        stream.set_timeout(Duration::from_secs(1));
        let format = ChosenFormat { fps, ..chosen };
        self.streaming = Some(Streaming {
            path,
            stream,
            _device: device,
            format,
            stride: set.stride as usize,
        });
        Ok(format)
    }

    fn next_frame(&mut self, timeout: Duration) -> Result<SourceFrame, SourceError> {
        let Some(streaming) = self.streaming.as_mut() else {
            return Err(SourceError::Gone("not open".into()));
        };
        streaming.stream.set_timeout(timeout);
        let (buffer, meta) = match streaming.stream.next() {
            Ok(next) => next,
            Err(error) if error.kind() == std::io::ErrorKind::TimedOut => {
                return Err(SourceError::Timeout(timeout));
            }
            Err(error) => {
                let what = if error.raw_os_error() == Some(ENODEV) {
                    "unplugged"
                } else {
                    "read error"
                };
                return Err(SourceError::Gone(format!(
                    "{}: {what}: {error}",
                    streaming.path.display()
                )));
            }
        };
        if meta.flags.contains(BufferFlags::ERROR) {
            return Err(SourceError::BadFrame("driver flagged the buffer".into()));
        }
        let used = (meta.bytesused as usize).min(buffer.len());
        let format = streaming.format;
        let pixels = to_grey(
            format.pixel_format,
            &buffer[..used],
            format.width,
            format.height,
            streaming.stride,
        )
        .map_err(|error| SourceError::BadFrame(error.to_string()))?;
        let monotonic =
            (meta.flags & BufferFlags::TIMESTAMP_MASK) == BufferFlags::TIMESTAMP_MONOTONIC;
        let monotonic_ns =
            (monotonic && meta.timestamp.sec >= 0 && meta.timestamp.usec >= 0).then(|| {
                meta.timestamp.sec as u64 * 1_000_000_000 + meta.timestamp.usec as u64 * 1_000
            });
        Ok(SourceFrame {
            pixels,
            monotonic_ns,
            device_sequence: meta.sequence,
        })
    }

    fn close(&mut self) {
        if let Some(streaming) = self.streaming.take() {
            // `v4l`'s stream panics in `drop` when stopping fails with anything but ENODEV
            // (a half-gone USB device can answer EIO or EPROTO); a lost camera must not take
            // the capture thread down with it.
            let _ = std::panic::catch_unwind(std::panic::AssertUnwindSafe(move || drop(streaming)));
        }
    }
}

impl Drop for V4l2Source {
    fn drop(&mut self) {
        self.close();
    }
}
