//! [`PngFolderCamera`]: recorded frames replayed as a tactile camera, for the pipeline and
//! for demos without a sensor.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use pptac_devices::{
    DeviceError, DeviceInfo, FRAME_HEIGHT_PX, FRAME_WIDTH_PX, Finger, LabClock, LabTime,
    TactileCamera, TactileFrame,
};

use crate::V4l2Error;

/// Configuration of a replay camera, as embedded in `lab.toml`.
///
/// ```toml
/// [cameras.thumb]
/// backend = "replay"
/// folder = "recordings/thumb"
/// fps = 30
/// looping = true
/// ```
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PngFolderConfig {
    /// Folder of 8-bit grey PNGs, replayed in file-name order.
    pub folder: PathBuf,
    /// Replay rate, frames per second of lab time.
    #[serde(default = "default_fps")]
    pub fps: u32,
    /// Start again after the last file; otherwise the camera stops giving frames.
    #[serde(default = "default_looping")]
    pub looping: bool,
    /// Width every PNG must have, pixels.
    #[serde(default = "default_width")]
    pub width: u32,
    /// Height every PNG must have, pixels.
    #[serde(default = "default_height")]
    pub height: u32,
    /// Most files loaded (all are decoded into memory at open: 0.3 MB each at 640x480).
    #[serde(default = "default_max_frames")]
    pub max_frames: usize,
}

fn default_fps() -> u32 {
    30
}
fn default_looping() -> bool {
    true
}
fn default_width() -> u32 {
    FRAME_WIDTH_PX
}
fn default_height() -> u32 {
    FRAME_HEIGHT_PX
}
fn default_max_frames() -> usize {
    2_000
}

impl PngFolderConfig {
    /// The config for `folder` with every other field at its default.
    pub fn for_folder(folder: impl Into<PathBuf>) -> Self {
        Self {
            folder: folder.into(),
            fps: default_fps(),
            looping: default_looping(),
            width: default_width(),
            height: default_height(),
            max_frames: default_max_frames(),
        }
    }
}

/// Replays a folder of PNGs at a fixed rate on the lab clock: frame `n` is due `n / fps`
/// seconds after open and stamped with that time, so a stepped (simulated) clock replays as
/// fast as it runs. Like a camera, it hands out only the newest due frame.
#[derive(Debug)]
pub struct PngFolderCamera {
    sensor: Finger,
    info: DeviceInfo,
    clock: Arc<LabClock>,
    started_at: LabTime,
    fps: u32,
    looping: bool,
    width: u32,
    height: u32,
    files: Vec<PathBuf>,
    frames: Vec<Arc<[u8]>>,
    last_returned: Option<u64>,
}

impl PngFolderCamera {
    /// Loads and checks every PNG of the folder; a PNG of the wrong size, in colour or with
    /// 16-bit samples fails the open, naming the file.
    pub fn open(
        sensor: Finger,
        config: &PngFolderConfig,
        clock: Arc<LabClock>,
    ) -> Result<Self, V4l2Error> {
        let folder_error = |detail: String| V4l2Error::Replay {
            path: config.folder.clone(),
            detail,
        };
        if config.fps == 0 {
            return Err(folder_error("fps must be at least 1".into()));
        }
        let files = list_pngs(&config.folder)
            .map_err(|error| folder_error(format!("cannot list the folder: {error}")))?;
        if files.is_empty() {
            return Err(folder_error("holds no .png file".into()));
        }
        if files.len() > config.max_frames {
            return Err(folder_error(format!(
                "holds {} PNGs, more than max_frames = {}",
                files.len(),
                config.max_frames
            )));
        }
        let frames = files
            .iter()
            .map(|file| load_grey_png(file, config.width, config.height).map(Arc::from))
            .collect::<Result<Vec<Arc<[u8]>>, V4l2Error>>()?;
        Ok(Self {
            sensor,
            info: DeviceInfo {
                backend: "replay".into(),
                address: config.folder.display().to_string(),
            },
            started_at: clock.now(),
            clock,
            fps: config.fps,
            looping: config.looping,
            width: config.width,
            height: config.height,
            files,
            frames,
            last_returned: None,
        })
    }

    /// The replayed files, in replay order.
    pub fn files(&self) -> &[PathBuf] {
        &self.files
    }

    /// Whether a non-looping replay has passed its last frame.
    pub fn finished(&self) -> bool {
        !self.looping && self.due_index() >= self.frames.len() as u64
    }

    fn due_index(&self) -> u64 {
        let elapsed_ns = self.clock.now().0.saturating_sub(self.started_at.0);
        (u128::from(elapsed_ns) * u128::from(self.fps) / 1_000_000_000) as u64
    }
}

impl TactileCamera for PngFolderCamera {
    fn sensor(&self) -> Finger {
        self.sensor
    }

    fn info(&self) -> DeviceInfo {
        self.info.clone()
    }

    fn latest_frame(&mut self) -> Result<Option<TactileFrame>, DeviceError> {
        let due = self.due_index();
        let count = self.frames.len() as u64;
        if (!self.looping && due >= count) || self.last_returned == Some(due) {
            return Ok(None);
        }
        self.last_returned = Some(due);
        let due_ns = u128::from(due) * 1_000_000_000 / u128::from(self.fps);
        Ok(Some(TactileFrame {
            sensor: self.sensor,
            sequence: due,
            captured_at: LabTime(self.started_at.0 + due_ns as u64),
            width: self.width,
            height: self.height,
            pixels: self.frames[(due % count) as usize].clone(),
        }))
    }
}

/// The `.png` files of `folder`, sorted by name.
pub fn list_pngs(folder: &Path) -> std::io::Result<Vec<PathBuf>> {
    let mut files = Vec::new();
    for entry in std::fs::read_dir(folder)? {
        let path = entry?.path();
        let is_png = path
            .extension()
            .is_some_and(|extension| extension.eq_ignore_ascii_case("png"));
        if is_png && path.is_file() {
            files.push(path);
        }
    }
    files.sort();
    Ok(files)
}

/// Loads an 8-bit grey PNG of `width` x `height` as row-major grey levels.
///
/// RGB(A) files whose three channels are equal everywhere (and alpha opaque) count as grey:
/// the published R-Tac captures are stored that way. Colour, 16-bit and wrong-size files are
/// refused with an error naming the file.
pub fn load_grey_png(path: &Path, width: u32, height: u32) -> Result<Vec<u8>, V4l2Error> {
    let refuse = |detail: String| V4l2Error::Replay {
        path: path.to_path_buf(),
        detail,
    };
    let bytes = std::fs::read(path).map_err(|error| refuse(format!("cannot read: {error}")))?;
    let image = image::load_from_memory_with_format(&bytes, image::ImageFormat::Png)
        .map_err(|error| refuse(format!("not a readable PNG: {error}")))?;
    if (image.width(), image.height()) != (width, height) {
        return Err(refuse(format!(
            "is {}x{}, {width}x{height} expected",
            image.width(),
            image.height()
        )));
    }
    let colour = image.color();
    let bits = colour.bits_per_pixel() / u16::from(colour.channel_count());
    if bits != 8 {
        return Err(refuse(format!(
            "has {bits}-bit samples ({colour:?}), 8-bit grey expected"
        )));
    }
    let channels = usize::from(colour.channel_count());
    let samples = image.as_bytes();
    let coloured = samples
        .chunks_exact(channels)
        .position(|pixel| match pixel {
            [_] => false,
            [_, alpha] => *alpha != 255,
            [r, g, b] => r != g || r != b,
            [r, g, b, alpha] => r != g || r != b || *alpha != 255,
            _ => true,
        });
    if let Some(index) = coloured {
        let index = index as u32;
        return Err(refuse(format!(
            "is in colour ({colour:?}; pixel u={}, v={} is not grey or not opaque), 8-bit grey expected",
            index % width,
            index / width
        )));
    }
    Ok(samples.iter().step_by(channels).copied().collect())
}
