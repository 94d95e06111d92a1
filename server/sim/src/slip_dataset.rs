//! The synthetic slip dataset: sequences of frames of a dome pressed into a sheet that holds or
//! slips, rendered by the simulated optics at the slip model's resolution, with their labels
//! (`pptac synth-slip`, the slip model's training and held-out data).

use std::io::Write;
use std::path::{Path, PathBuf};

use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use pptac_calibration::{AnalyticDome, rtac_nominal_camera_from_sensor};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::material::Material;
use crate::optics::{NoiseTable, OpticsParams, SensorOptics, rtac_intrinsics};
use crate::slip::{SheetSlip, SheetTexture};

/// Block-averages a `width` x `height` grey frame to `out_width` x `out_height` (integer
/// factors; the frame is centre-cropped to a multiple of them): the slip model's input.
pub fn downsample(
    frame: &[u8],
    width: usize,
    height: usize,
    out_width: usize,
    out_height: usize,
    out: &mut Vec<u8>,
) {
    out.clear();
    if out_width == 0 || out_height == 0 || frame.len() != width * height {
        return;
    }
    let factor_x = (width / out_width).max(1);
    let factor_y = (height / out_height).max(1);
    let x0 = width.saturating_sub(out_width * factor_x) / 2;
    let y0 = height.saturating_sub(out_height * factor_y) / 2;
    let area = (factor_x * factor_y) as u32;
    let line_width = out_width * factor_x;
    let block_rows = |out_row: usize| {
        (0..factor_y).map(move |row| {
            let start = (y0 + out_row * factor_y + row) * width + x0;
            &frame[start..start + line_width]
        })
    };
    // Sixteen-bit column sums hold up to 257 rows of 255 and take twice the lanes.
    if factor_y * usize::from(u8::MAX) <= usize::from(u16::MAX) {
        block_means::<u16, _>(out_height, line_width, factor_x, area, block_rows, out);
    } else {
        block_means::<u32, _>(out_height, line_width, factor_x, area, block_rows, out);
    }
}

/// The rounded means of `factor_x`-wide blocks of the rows each output row's `block_rows`
/// gives, appended to `out`: column sums over a block row first (a loop the compiler
/// vectorises, in `Sum`), then the blocks'.
fn block_means<'a, Sum, Rows>(
    out_height: usize,
    line_width: usize,
    factor_x: usize,
    area: u32,
    block_rows: impl Fn(usize) -> Rows,
    out: &mut Vec<u8>,
) where
    Sum: Copy + Default + From<u8> + std::ops::AddAssign + Into<u32>,
    Rows: Iterator<Item = &'a [u8]>,
{
    let mut columns = vec![Sum::default(); line_width];
    for out_row in 0..out_height {
        columns.iter_mut().for_each(|sum| *sum = Sum::default());
        for line in block_rows(out_row) {
            for (sum, &value) in columns.iter_mut().zip(line) {
                *sum += Sum::from(value);
            }
        }
        out.extend(columns.chunks_exact(factor_x).map(|block| {
            let sum: u32 = block.iter().map(|&sum| sum.into()).sum();
            ((sum + area / 2) / area) as u8
        }));
    }
}

/// Kinds of synthetic sequence.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum SequenceKind {
    /// Steady press, no slip.
    Hold,
    /// Pressing deeper or shallower, no slip.
    Press,
    /// The dome rolls on the sheet (contact point moves on the dome), no slip.
    Roll,
    /// The sheet starts slipping at an onset frame and keeps slipping.
    Slip,
    /// Slipping while the press depth changes.
    SlipPress,
}

/// What the dataset generator makes.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct SlipDatasetConfig {
    /// Master seed: the same seed gives identical files.
    pub seed: u64,
    /// Number of sequences.
    pub count: usize,
    /// Frames per sequence.
    pub frames: usize,
    /// Camera rate, Hz.
    pub rate_hz: f64,
    /// Model input width, pixels (640 divided by an integer).
    pub width: usize,
    /// Model input height, pixels (480 divided by an integer).
    pub height: usize,
    /// Fraction of sequences with slip.
    pub slip_fraction: f64,
    /// Number of distinct simulated sensors (optics variants) drawn from.
    pub sensor_variants: usize,
}

impl Default for SlipDatasetConfig {
    fn default() -> Self {
        Self {
            seed: 1,
            count: 1000,
            frames: 16,
            rate_hz: 120.0,
            width: MODEL_WIDTH,
            height: MODEL_HEIGHT,
            slip_fraction: 0.4,
            sensor_variants: 8,
        }
    }
}

/// Width of the slip model's input frames, pixels (640 / 4).
pub const MODEL_WIDTH: usize = 160;
/// Height of the slip model's input frames, pixels (480 / 4).
pub const MODEL_HEIGHT: usize = 120;

/// One generated sequence at model resolution.
#[derive(Debug, Clone, PartialEq)]
pub struct SlipSequence {
    /// What happens in it.
    pub kind: SequenceKind,
    /// The sheet's material.
    pub material: Material,
    /// Which optics variant rendered it.
    pub sensor_variant: usize,
    /// Press depth at the first frame, mm.
    pub depth_mm: f64,
    /// Slip speed, mm/s (0 without slip).
    pub slip_speed_mm_s: f64,
    /// First slipping frame (`frames` when it never slips).
    pub onset_frame: usize,
    /// A no-contact frame of the same sensor, `height * width` bytes.
    pub reference: Vec<u8>,
    /// The frames, each `height * width` bytes.
    pub frames: Vec<Vec<u8>>,
    /// Per frame: whether the sheet moves relative to the dome at that frame.
    pub labels: Vec<bool>,
}

/// Errors of the dataset writer.
#[derive(Debug, thiserror::Error)]
pub enum SlipDatasetError {
    /// The configuration is out of range.
    #[error("invalid slip dataset configuration: {0}")]
    Config(String),
    /// Writing a file failed.
    #[error("writing {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
}

/// A pool of simulated sensors: each with its own assembly error, optics parameters and
/// fixed-pattern texture, so that a model does not learn one sensor's look.
pub struct SensorPool {
    optics: Vec<SensorOptics>,
}

impl SensorPool {
    /// Builds `count` sensor variants from `seed` (~0.1 s each).
    pub fn new(count: usize, seed: u64) -> Self {
        let noise = NoiseTable::new(seed ^ 0x51_1B);
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x9E11);
        let nominal = rtac_nominal_camera_from_sensor();
        let optics = (0..count.max(1))
            .map(|index| {
                let mut offset = || rng.random_range(-1.0..1.0);
                let translation = Vector3::new(offset() * 0.4, offset() * 0.4, offset() * 0.3);
                let rotation = UnitQuaternion::from_scaled_axis(
                    Vector3::new(offset(), offset(), offset()) * 1.5f64.to_radians(),
                );
                let camera_from_sensor: Isometry3<f64> =
                    Isometry3::from_parts(Translation3::from(translation), rotation) * nominal;
                let defaults = OpticsParams::default();
                let params = OpticsParams {
                    contrast_levels: defaults.contrast_levels * (1.0 + 0.2 * offset() as f32),
                    depth_scale_mm: defaults.depth_scale_mm * (1.0 + 0.2 * offset() as f32),
                    shot_noise_per_sqrt_level: defaults.shot_noise_per_sqrt_level
                        * (1.0 + 0.5 * offset() as f32),
                    dome_level: defaults.dome_level * (1.0 + 0.1 * offset() as f32),
                    ..defaults
                };
                SensorOptics::new(
                    rtac_intrinsics(),
                    camera_from_sensor,
                    AnalyticDome::rtac_default(),
                    params,
                    noise.clone(),
                    seed.wrapping_mul(31).wrapping_add(index as u64),
                )
            })
            .collect();
        Self { optics }
    }

    /// The sensors.
    pub fn sensors(&self) -> &[SensorOptics] {
        &self.optics
    }
}

/// Unit vector at polar angle `polar_rad` from +z and azimuth `azimuth_rad`.
fn direction(polar_rad: f64, azimuth_rad: f64) -> Vector3<f64> {
    Vector3::new(
        polar_rad.sin() * azimuth_rad.cos(),
        polar_rad.sin() * azimuth_rad.sin(),
        polar_rad.cos(),
    )
}

/// Renders sequence `index` of the dataset of `config` with the sensors of `pool`.
pub fn generate_sequence(
    config: &SlipDatasetConfig,
    pool: &SensorPool,
    index: usize,
) -> SlipSequence {
    let mut rng = ChaCha8Rng::seed_from_u64(
        config
            .seed
            .wrapping_mul(0x9E37_79B9_7F4A_7C15)
            .wrapping_add(index as u64),
    );
    let frames = config.frames.max(2);
    let dt_s = 1.0 / config.rate_hz;
    let slips = rng.random_bool(config.slip_fraction.clamp(0.0, 1.0));
    let kind = if slips {
        if rng.random_bool(0.3) {
            SequenceKind::SlipPress
        } else {
            SequenceKind::Slip
        }
    } else {
        match rng.random_range(0..10) {
            0..4 => SequenceKind::Hold,
            4..7 => SequenceKind::Press,
            _ => SequenceKind::Roll,
        }
    };
    let material = Material::ALL[rng.random_range(0..Material::ALL.len())];
    let sensor_variant = rng.random_range(0..pool.optics.len());
    let optics = &pool.optics[sensor_variant];
    let texture = SheetTexture::new(material, rng.random());
    let dome = AnalyticDome::rtac_default();
    let centre = Point3::new(0.0, 0.0, dome.centre_z_mm);

    let depth_mm = rng.random_range(0.5..3.0);
    let depth_rate_mm_s = match kind {
        SequenceKind::Press | SequenceKind::SlipPress => {
            let rate = rng.random_range(5.0..25.0);
            if depth_mm > 1.75 { -rate } else { rate }
        }
        _ => rng.random_range(-0.5..0.5),
    };
    let polar_rad = rng.random_range(0.0f64..28.0).to_radians();
    let azimuth_rad = rng.random_range(0.0..std::f64::consts::TAU);
    let roll_rad_s = if kind == SequenceKind::Roll {
        rng.random_range(0.3..1.5)
    } else {
        0.0
    };
    let roll_azimuth = rng.random_range(0.0..std::f64::consts::TAU);
    let slip_speed_mm_s = if slips {
        rng.random_range(15.0..90.0)
    } else {
        0.0
    };
    let slip_angle = rng.random_range(0.0..std::f64::consts::TAU);
    let onset_frame = if slips {
        rng.random_range(2..frames.saturating_sub(3).max(3))
    } else {
        frames
    };
    // A sheet already under some load: where the relief starts is arbitrary.
    let mut slip = SheetSlip {
        offset_mm: [rng.random_range(-20.0..20.0), rng.random_range(-20.0..20.0)],
        ..SheetSlip::default()
    };

    let intrinsics = optics.intrinsics();
    let (full_width, full_height) = (intrinsics.width as usize, intrinsics.height as usize);
    let mut full = vec![0u8; full_width * full_height];
    let mut small = Vec::new();
    optics.render_field(&[], rng.random(), &mut full);
    downsample(
        &full,
        full_width,
        full_height,
        config.width,
        config.height,
        &mut small,
    );
    let reference = small.clone();

    let mut field = Vec::new();
    let mut out_frames = Vec::with_capacity(frames);
    let mut labels = Vec::with_capacity(frames);
    for frame in 0..frames {
        let time_s = frame as f64 * dt_s;
        if frame > 0 {
            slip.velocity_mm_s = if frame >= onset_frame {
                [
                    slip_speed_mm_s * slip_angle.cos(),
                    slip_speed_mm_s * slip_angle.sin(),
                ]
            } else {
                [0.0, 0.0]
            };
            slip.advance(dt_s, material);
        }
        labels.push(slip.is_slipping());
        // Where the sheet's plane touches the dome now (its outward normal there).
        let rolled = direction(polar_rad, azimuth_rad)
            + Vector3::new(roll_azimuth.cos(), roll_azimuth.sin(), 0.0) * roll_rad_s * time_s;
        let normal = rolled.normalize();
        let depth_now = (depth_mm + depth_rate_mm_s * time_s).clamp(0.3, 3.5);
        let touch_mm = centre.coords.dot(&normal) + dome.radial_semi_axis_mm;
        field.clear();
        optics.indentation_field(
            &|point, _| {
                let base = depth_now - (touch_mm - point.coords.dot(&normal));
                texture.textured_indentation_mm(base, point, &slip)
            },
            &mut field,
        );
        optics.render_field(&field, rng.random(), &mut full);
        downsample(
            &full,
            full_width,
            full_height,
            config.width,
            config.height,
            &mut small,
        );
        out_frames.push(small.clone());
    }
    SlipSequence {
        kind,
        material,
        sensor_variant,
        depth_mm,
        slip_speed_mm_s,
        onset_frame: onset_frame.min(frames),
        reference,
        frames: out_frames,
        labels,
    }
}

/// What [`generate_dataset`] wrote.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SlipDatasetSummary {
    /// Sequences written.
    pub sequences: usize,
    /// Sequences with slip.
    pub slip_sequences: usize,
    /// Frames labelled slip.
    pub slip_frames: usize,
    /// Frames in all.
    pub frames: usize,
}

fn npy_header(dtype: &str, shape: &[usize]) -> Vec<u8> {
    let dims: Vec<String> = shape.iter().map(usize::to_string).collect();
    let shape = if dims.len() == 1 {
        format!("({},)", dims[0])
    } else {
        format!("({})", dims.join(", "))
    };
    let mut header = format!("{{'descr': '{dtype}', 'fortran_order': False, 'shape': {shape}, }}");
    // Magic (6) + version (2) + length (2) + header + newline, padded to 64 bytes.
    while (10 + header.len() + 1) % 64 != 0 {
        header.push(' ');
    }
    header.push('\n');
    let mut bytes = b"\x93NUMPY\x01\x00".to_vec();
    bytes.extend_from_slice(&(header.len() as u16).to_le_bytes());
    bytes.extend_from_slice(header.as_bytes());
    bytes
}

fn write_file(path: &Path, parts: &[&[u8]]) -> Result<(), SlipDatasetError> {
    let io = |source| SlipDatasetError::Io {
        path: path.to_owned(),
        source,
    };
    let temporary = path.with_extension("partial");
    let mut file = std::io::BufWriter::new(std::fs::File::create(&temporary).map_err(io)?);
    for part in parts {
        file.write_all(part).map_err(io)?;
    }
    file.flush().map_err(io)?;
    drop(file);
    std::fs::rename(&temporary, path).map_err(io)
}

/// Renders the dataset of `config` into `out_dir`: `frames.npy` (u8 [n, T, H, W]),
/// `references.npy` (u8 [n, H, W]), `labels.npy` (u8 [n, T], 1 = slip) and `meta.json`
/// (configuration and per-sequence parameters); see docs/slip.md. `progress` is called with
/// (sequences done, count). The same configuration writes identical bytes.
pub fn generate_dataset(
    config: &SlipDatasetConfig,
    out_dir: &Path,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<SlipDatasetSummary, SlipDatasetError> {
    if config.count == 0 || config.frames < 6 || config.width == 0 || config.height == 0 {
        return Err(SlipDatasetError::Config(format!(
            "count must be > 0, frames >= 6 (reference + 5 latest), size > 0; got count {}, frames {}, {}x{}",
            config.count, config.frames, config.width, config.height
        )));
    }
    if 640 % config.width != 0 || 480 % config.height != 0 {
        return Err(SlipDatasetError::Config(format!(
            "width must divide 640 and height 480, got {}x{}",
            config.width, config.height
        )));
    }
    std::fs::create_dir_all(out_dir).map_err(|source| SlipDatasetError::Io {
        path: out_dir.to_owned(),
        source,
    })?;
    let pool = SensorPool::new(config.sensor_variants, config.seed);
    let pixels = config.width * config.height;
    let mut frames = Vec::with_capacity(config.count * config.frames * pixels);
    let mut references = Vec::with_capacity(config.count * pixels);
    let mut labels = Vec::with_capacity(config.count * config.frames);
    let mut sequences_meta = Vec::with_capacity(config.count);
    let mut summary = SlipDatasetSummary {
        sequences: config.count,
        slip_sequences: 0,
        slip_frames: 0,
        frames: config.count * config.frames,
    };
    for index in 0..config.count {
        let sequence = generate_sequence(config, &pool, index);
        for frame in &sequence.frames {
            frames.extend_from_slice(frame);
        }
        references.extend_from_slice(&sequence.reference);
        labels.extend(sequence.labels.iter().map(|&slip| u8::from(slip)));
        summary.slip_frames += sequence.labels.iter().filter(|&&slip| slip).count();
        if sequence.onset_frame < config.frames {
            summary.slip_sequences += 1;
        }
        sequences_meta.push(serde_json::json!({
            "kind": sequence.kind,
            "material": sequence.material,
            "sensor_variant": sequence.sensor_variant,
            "depth_mm": (sequence.depth_mm * 1000.0).round() / 1000.0,
            "slip_speed_mm_s": (sequence.slip_speed_mm_s * 100.0).round() / 100.0,
            "onset_frame": sequence.onset_frame,
        }));
        progress(index + 1, config.count);
    }
    let (n, t, h, w) = (config.count, config.frames, config.height, config.width);
    write_file(
        &out_dir.join("frames.npy"),
        &[&npy_header("|u1", &[n, t, h, w]), &frames],
    )?;
    write_file(
        &out_dir.join("references.npy"),
        &[&npy_header("|u1", &[n, h, w]), &references],
    )?;
    write_file(
        &out_dir.join("labels.npy"),
        &[&npy_header("|u1", &[n, t]), &labels],
    )?;
    let meta = serde_json::json!({
        "format": "pptac-slip-dataset/1",
        "config": config,
        "summary": {
            "sequences": summary.sequences,
            "slip_sequences": summary.slip_sequences,
            "slip_frames": summary.slip_frames,
            "frames": summary.frames,
        },
        "sequences": sequences_meta,
    });
    let text = serde_json::to_string_pretty(&meta)
        .map_err(|error| SlipDatasetError::Config(error.to_string()))?;
    write_file(&out_dir.join("meta.json"), &[text.as_bytes()])?;
    Ok(summary)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn downsample_averages_blocks() {
        let frame: Vec<u8> = (0..640 * 480).map(|i| ((i % 640) / 5) as u8).collect();
        let mut out = Vec::new();
        downsample(&frame, 640, 480, 128, 96, &mut out);
        assert_eq!(out.len(), 128 * 96);
        assert_eq!(out[0], 0);
        assert_eq!(out[127], 127);
        downsample(&frame[1..], 640, 480, 128, 96, &mut out);
        assert!(out.is_empty());
        // Blocks taller than 16-bit sums hold (480 rows of 255): no overflow.
        let bright = vec![u8::MAX; 640 * 480];
        downsample(&bright, 640, 480, 2, 1, &mut out);
        assert_eq!(out, [u8::MAX; 2]);
        downsample(&bright, 640, 480, 160, 120, &mut out);
        assert!(out.iter().all(|&mean| mean == u8::MAX));
    }

    #[test]
    fn same_seed_writes_identical_files() {
        let config = SlipDatasetConfig {
            seed: 9,
            count: 2,
            frames: 6,
            sensor_variants: 1,
            ..SlipDatasetConfig::default()
        };
        let root = std::env::temp_dir().join(format!("pptac-slip-dataset-{}", std::process::id()));
        let write = |name: &str, config: &SlipDatasetConfig| {
            let dir = root.join(name);
            generate_dataset(config, &dir, &mut |_, _| {}).unwrap();
            ["frames.npy", "references.npy", "labels.npy", "meta.json"]
                .map(|file| std::fs::read(dir.join(file)).unwrap())
        };
        let first = write("a", &config);
        assert_eq!(first, write("b", &config));
        let other = write(
            "c",
            &SlipDatasetConfig {
                seed: 10,
                ..config.clone()
            },
        );
        assert_ne!(first[0], other[0]);
        // The .npy header says what numpy needs: u8, [n, T, H, W].
        let header = String::from_utf8_lossy(&first[0][..128]).into_owned();
        let shape = format!("'shape': (2, 6, {MODEL_HEIGHT}, {MODEL_WIDTH})");
        assert!(header.contains("'descr': '|u1'") && header.contains(&shape));
        assert_eq!(
            first[0].len() % 64,
            (2 * 6 * MODEL_HEIGHT * MODEL_WIDTH) % 64
        );
        assert!(matches!(
            generate_dataset(
                &SlipDatasetConfig {
                    width: 100,
                    ..config
                },
                &root.join("d"),
                &mut |_, _| {}
            ),
            Err(SlipDatasetError::Config(_))
        ));
        std::fs::remove_dir_all(&root).unwrap();
    }

    #[test]
    fn dataset_is_deterministic_and_labelled() {
        let config = SlipDatasetConfig {
            seed: 5,
            count: 6,
            frames: 8,
            sensor_variants: 1,
            slip_fraction: 0.5,
            ..SlipDatasetConfig::default()
        };
        let pool = SensorPool::new(1, 5);
        let a = generate_sequence(&config, &pool, 2);
        let b = generate_sequence(&config, &pool, 2);
        assert_eq!(a, b);
        for index in 0..config.count {
            let sequence = generate_sequence(&config, &pool, index);
            assert_eq!(sequence.frames.len(), 8);
            assert_eq!(sequence.reference.len(), MODEL_WIDTH * MODEL_HEIGHT);
            for (frame, &label) in sequence.labels.iter().enumerate() {
                assert_eq!(label, frame >= sequence.onset_frame);
            }
            // Contact darkens the frame against the reference.
            let mean = |pixels: &[u8]| pixels.iter().map(|&v| f64::from(v)).sum::<f64>();
            assert!(mean(&sequence.frames[0]) < mean(&sequence.reference));
        }
    }
}
