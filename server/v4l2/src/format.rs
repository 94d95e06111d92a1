//! Format negotiation as a pure function: from what a camera offers to what we capture.
//!
//! The OV9281 of an R-Tac sends 8-bit grey (`GREY`) at 640x480 up to 120 Hz. Other UVC
//! bridges only offer MJPEG or YUYV; both are converted to 8-bit grey (see [`crate::convert`]).

use std::fmt;

/// A pixel format this driver can turn into 8-bit grey.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum PixelFormat {
    /// 8-bit grey, one byte a pixel (V4L2 `GREY`, also called Y8). Copied as is.
    Grey,
    /// Packed YUV 4:2:2 (V4L2 `YUYV`): the grey level is the Y byte of each pixel.
    Yuyv,
    /// Motion JPEG (V4L2 `MJPG`): each frame is decoded and converted to grey.
    Mjpeg,
}

impl PixelFormat {
    /// Every supported format, most preferred first: grey needs no work, YUYV only a
    /// byte pick, MJPEG a decode.
    pub const BY_PREFERENCE: [PixelFormat; 3] =
        [PixelFormat::Grey, PixelFormat::Yuyv, PixelFormat::Mjpeg];

    /// The format of a V4L2 four-character code, if supported.
    pub fn from_fourcc(fourcc: [u8; 4]) -> Option<PixelFormat> {
        match &fourcc {
            b"GREY" | b"Y800" => Some(PixelFormat::Grey),
            b"YUYV" | b"YUY2" => Some(PixelFormat::Yuyv),
            b"MJPG" | b"JPEG" => Some(PixelFormat::Mjpeg),
            _ => None,
        }
    }

    /// The canonical V4L2 four-character code.
    pub fn fourcc(self) -> [u8; 4] {
        match self {
            PixelFormat::Grey => *b"GREY",
            PixelFormat::Yuyv => *b"YUYV",
            PixelFormat::Mjpeg => *b"MJPG",
        }
    }

    fn preference_rank(self) -> usize {
        Self::BY_PREFERENCE
            .iter()
            .position(|format| *format == self)
            .unwrap_or(Self::BY_PREFERENCE.len())
    }
}

/// One frame size of one pixel format a camera offers, with the frame rates it offers there.
#[derive(Debug, Clone, PartialEq)]
pub struct OfferedMode {
    /// V4L2 four-character code, e.g. `*b"GREY"`.
    pub fourcc: [u8; 4],
    /// Frame width, pixels.
    pub width: u32,
    /// Frame height, pixels.
    pub height: u32,
    /// Frame rates offered at this size, frames per second. A stepwise range is given as
    /// the rate closest to the requested one inside it (see [`fps_in_range`]).
    pub fps: Vec<f64>,
}

impl fmt::Display for OfferedMode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let fps: Vec<String> = self.fps.iter().map(|fps| format!("{fps:.0}")).collect();
        write!(
            f,
            "{} {}x{} @ [{}] fps",
            String::from_utf8_lossy(&self.fourcc),
            self.width,
            self.height,
            fps.join(", ")
        )
    }
}

/// What [`choose_format`] asks for.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FormatRequest {
    /// Wanted width, pixels (only this exact size is accepted).
    pub width: u32,
    /// Wanted height, pixels.
    pub height: u32,
    /// Wanted frame rate, frames per second.
    pub fps: f64,
}

/// The format to set on the camera.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ChosenFormat {
    /// Pixel format.
    pub pixel_format: PixelFormat,
    /// Frame width, pixels.
    pub width: u32,
    /// Frame height, pixels.
    pub height: u32,
    /// Frame rate, frames per second.
    pub fps: f64,
}

/// A rate counts as the requested one within this relative tolerance (UVC intervals are
/// fractions of 100 ns units, so 120 Hz may come back as 119.99).
const FPS_RELATIVE_TOLERANCE: f64 = 0.01;

/// Picks the capture format among `offered`.
///
/// Only modes of exactly the requested size in a supported pixel format count. Among them,
/// one that reaches the requested rate beats one that does not; then grey beats YUYV beats
/// MJPEG; then the rate closest to the requested one (the slowest rate that reaches it, or the
/// fastest of those that do not). Returns `None` when no mode is usable.
pub fn choose_format(offered: &[OfferedMode], request: &FormatRequest) -> Option<ChosenFormat> {
    let reaches = |fps: f64| fps >= request.fps * (1.0 - FPS_RELATIVE_TOLERANCE);
    let mut candidates: Vec<(bool, usize, f64, ChosenFormat)> = Vec::new();
    for mode in offered {
        let Some(pixel_format) = PixelFormat::from_fourcc(mode.fourcc) else {
            continue;
        };
        if (mode.width, mode.height) != (request.width, request.height) {
            continue;
        }
        for &fps in mode.fps.iter().filter(|fps| fps.is_finite() && **fps > 0.0) {
            // Smaller is better: the slowest rate that reaches the request, else the fastest.
            let rate_cost = if reaches(fps) { fps } else { -fps };
            candidates.push((
                !reaches(fps),
                pixel_format.preference_rank(),
                rate_cost,
                ChosenFormat {
                    pixel_format,
                    width: mode.width,
                    height: mode.height,
                    fps,
                },
            ));
        }
    }
    candidates
        .into_iter()
        .min_by(|a, b| (a.0, a.1).cmp(&(b.0, b.1)).then(a.2.total_cmp(&b.2)))
        .map(|(_, _, _, chosen)| chosen)
}

/// The rate in `[min_fps, max_fps]` closest to `requested_fps`: how a stepwise interval range
/// becomes one entry of [`OfferedMode::fps`].
pub fn fps_in_range(requested_fps: f64, min_fps: f64, max_fps: f64) -> f64 {
    requested_fps.clamp(min_fps.min(max_fps), max_fps.max(min_fps))
}

/// Lists offered modes for an error message, one per line.
pub fn describe_offered(offered: &[OfferedMode]) -> String {
    if offered.is_empty() {
        return "nothing (the device lists no capture format)".into();
    }
    offered
        .iter()
        .map(|mode| mode.to_string())
        .collect::<Vec<_>>()
        .join("; ")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn mode(fourcc: &[u8; 4], width: u32, height: u32, fps: &[f64]) -> OfferedMode {
        OfferedMode {
            fourcc: *fourcc,
            width,
            height,
            fps: fps.to_vec(),
        }
    }

    const RTAC: FormatRequest = FormatRequest {
        width: 640,
        height: 480,
        fps: 120.0,
    };

    #[test]
    fn grey_at_the_requested_rate_wins() {
        let offered = [
            mode(b"MJPG", 640, 480, &[30.0, 60.0, 120.0]),
            mode(b"GREY", 1280, 800, &[30.0, 60.0, 120.0]),
            mode(b"GREY", 640, 480, &[30.0, 60.0, 120.0, 210.0]),
            mode(b"YUYV", 640, 480, &[30.0]),
        ];
        let chosen = choose_format(&offered, &RTAC).unwrap();
        assert_eq!(
            chosen,
            ChosenFormat {
                pixel_format: PixelFormat::Grey,
                width: 640,
                height: 480,
                fps: 120.0
            }
        );
    }

    #[test]
    fn the_requested_rate_beats_the_pixel_preference() {
        // A USB 2 bridge: YUYV at 640x480 only reaches 30 Hz, MJPEG reaches 120 Hz.
        let offered = [
            mode(b"YUYV", 640, 480, &[30.0, 15.0]),
            mode(b"MJPG", 640, 480, &[120.0, 60.0]),
        ];
        let chosen = choose_format(&offered, &RTAC).unwrap();
        assert_eq!(chosen.pixel_format, PixelFormat::Mjpeg);
        assert_eq!(chosen.fps, 120.0);
    }

    #[test]
    fn without_the_requested_rate_the_fastest_preferred_format_is_taken() {
        let offered = [
            mode(b"YUYV", 640, 480, &[15.0, 60.0, 30.0]),
            mode(b"MJPG", 640, 480, &[60.0]),
        ];
        let chosen = choose_format(&offered, &RTAC).unwrap();
        assert_eq!(chosen.pixel_format, PixelFormat::Yuyv);
        assert_eq!(chosen.fps, 60.0);
    }

    #[test]
    fn the_slowest_rate_reaching_the_request_is_taken_and_rounding_is_tolerated() {
        let offered = [mode(b"GREY", 640, 480, &[210.0, 119.99, 60.0])];
        let chosen = choose_format(&offered, &RTAC).unwrap();
        assert_eq!(chosen.fps, 119.99);
    }

    #[test]
    fn wrong_sizes_and_unknown_formats_give_none() {
        let offered = [
            mode(b"GREY", 1280, 800, &[120.0]),
            mode(b"Y10 ", 640, 480, &[120.0]),
            mode(b"H264", 640, 480, &[120.0]),
        ];
        assert_eq!(choose_format(&offered, &RTAC), None);
        assert_eq!(choose_format(&[], &RTAC), None);
        let text = describe_offered(&offered);
        assert!(text.contains("GREY 1280x800 @ [120] fps"), "{text}");
        assert!(text.contains("H264 640x480"), "{text}");
    }

    #[test]
    fn stepwise_ranges_give_the_closest_rate() {
        assert_eq!(fps_in_range(120.0, 5.0, 60.0), 60.0);
        assert_eq!(fps_in_range(120.0, 5.0, 200.0), 120.0);
        assert_eq!(fps_in_range(2.0, 5.0, 200.0), 5.0);
    }

    #[test]
    fn fourcc_aliases_map_to_formats() {
        assert_eq!(PixelFormat::from_fourcc(*b"Y800"), Some(PixelFormat::Grey));
        assert_eq!(PixelFormat::from_fourcc(*b"YUY2"), Some(PixelFormat::Yuyv));
        assert_eq!(PixelFormat::from_fourcc(*b"NV12"), None);
        for format in PixelFormat::BY_PREFERENCE {
            assert_eq!(PixelFormat::from_fourcc(format.fourcc()), Some(format));
        }
    }
}
