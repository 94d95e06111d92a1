//! The simulated R-Tac camera's optical model: from an indentation field on the dome to an
//! 8-bit grey frame.
//!
//! The reference (no-contact) image has the R-Tac's look: a lit dome with vignetting, eight
//! LED glare arcs at its rim and a dark surround. Indentation d darkens a pixel by
//! `contrast * (1 - exp(-d / depth_scale))` grey levels (a monotone curve, so that a depth
//! table M fitted from a ball press can invert it), either whatever the reference there
//! ([`DarkeningLaw::Additive`], the default) or in proportion to the pixel's reference
//! brightness ([`DarkeningLaw::Proportional`]). A gain scales the whole image, an optional
//! Gaussian blur stands for the lens, and the camera model may bend rays at the elastomer's
//! base. Shot noise grows with the square root of the grey level, read noise is constant.

use std::sync::Arc;

use nalgebra::{Isometry3, Point2, Point3, Vector3};
use pptac_calibration::depth_table::blur_correction_gain;
use pptac_calibration::raster::{blur_separable, gaussian_kernel};
use pptac_calibration::{
    AnalyticDome, BrightnessScaling, CameraIntrinsics, CameraModel, DepthMeasure, DepthTable,
    DomeSurface, SurfaceProjection,
};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::world::{DomeSamples, standard_normal};

/// How indentation darkens a pixel.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DarkeningLaw {
    /// The same drop in grey levels whatever the pixel's reference brightness.
    #[default]
    Additive,
    /// The drop scales with the pixel's reference brightness (before blur): the coating's
    /// reflectance changes, so the light lost is a share of the light there. At a pixel of
    /// `dome_level` it equals the additive drop.
    Proportional,
}

/// Parameters of the optical model (the lab file's `[sim.optics]`; every field optional,
/// the defaults are the sim's standard camera).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OpticsParams {
    /// Grey levels lost at infinite indentation (at gain 1, at a pixel of `dome_level`).
    pub contrast_levels: f32,
    /// Depth scale of the exponential fall-off, mm.
    pub depth_scale_mm: f32,
    /// Shot noise: standard deviation = this * sqrt(grey level).
    pub shot_noise_per_sqrt_level: f32,
    /// Read noise: a constant standard deviation, grey levels (added in quadrature).
    pub read_noise_levels: f32,
    /// Grey level of the lit dome at the image centre (at gain 1).
    pub dome_level: f32,
    /// Grey level of the dark surround (at gain 1).
    pub surround_level: f32,
    /// How indentation darkens a pixel.
    pub darkening: DarkeningLaw,
    /// Lens blur: standard deviation of a Gaussian, px (0: none).
    pub blur_sigma_px: f32,
    /// Vignetting strength v: the lit dome is `dome_level * (1 - v + v cos^2 a)` for a view
    /// angle a off the camera axis (0: uniform).
    pub vignetting: f32,
    /// Gain on every grey level (exposure, amplifier), dimensionless.
    pub gain: f32,
    /// How rays reach the dome (straight or refracted at the elastomer's base).
    pub camera_model: CameraModel,
}

impl Default for OpticsParams {
    fn default() -> Self {
        Self {
            contrast_levels: 90.0,
            depth_scale_mm: 2.0,
            shot_noise_per_sqrt_level: 0.08,
            read_noise_levels: 0.0,
            dome_level: 185.0,
            surround_level: 18.0,
            darkening: DarkeningLaw::Additive,
            blur_sigma_px: 0.0,
            vignetting: 0.4,
            gain: 1.0,
            camera_model: CameraModel::Pinhole,
        }
    }
}

impl OpticsParams {
    /// Checks the numbers (for a lab file): finite, contrast, depth scale, dome level and gain
    /// positive, noise and vignetting in range, blur at most 10 px, a valid camera model.
    pub fn validate(&self) -> Result<(), String> {
        let positive = [
            ("contrast_levels", self.contrast_levels),
            ("depth_scale_mm", self.depth_scale_mm),
            ("dome_level", self.dome_level),
            ("gain", self.gain),
        ];
        if let Some((name, value)) = positive.iter().find(|(_, v)| !(v.is_finite() && *v > 0.0)) {
            return Err(format!("{name} must be > 0, got {value}"));
        }
        let ranges = [
            (
                "shot_noise_per_sqrt_level",
                self.shot_noise_per_sqrt_level,
                0.0,
                10.0,
            ),
            ("read_noise_levels", self.read_noise_levels, 0.0, 50.0),
            ("surround_level", self.surround_level, 0.0, 255.0),
            ("blur_sigma_px", self.blur_sigma_px, 0.0, 10.0),
            ("vignetting", self.vignetting, 0.0, 1.0),
        ];
        if let Some((name, value, lo, hi)) = ranges
            .iter()
            .find(|(_, v, lo, hi)| !(v.is_finite() && (*lo..=*hi).contains(v)))
        {
            return Err(format!("{name} must be within [{lo}, {hi}], got {value}"));
        }
        self.camera_model
            .validate()
            .map_err(|message| format!("camera_model: {message}"))
    }

    /// The depth table that inverts this model exactly at the pixels it renders directly
    /// (indentation along the dome normal; without blur): the "factory" table of a simulated
    /// sensor before any ball press.
    pub fn nominal_depth_table(&self) -> DepthTable {
        // Entries every half grey level up to just below full contrast.
        let step = 0.5f32;
        let contrast = self.gain * self.contrast_levels;
        let entries = (contrast / step) as usize - 1;
        let depth_mm = (0..=entries)
            .map(|k| {
                let fraction = (k as f32 * step / contrast).min(0.995);
                -self.depth_scale_mm * (1.0 - fraction).ln()
            })
            .collect();
        DepthTable {
            delta_step: step,
            depth_mm,
            contact_threshold: 3.0,
            source: "sim optics (nominal)".to_owned(),
            measure: DepthMeasure::AlongNormal,
            brightness: match self.darkening {
                DarkeningLaw::Additive => BrightnessScaling::NONE,
                DarkeningLaw::Proportional => BrightnessScaling {
                    exponent: 1.0,
                    reference_level: self.gain * self.dome_level,
                },
            },
            blur_correction: blur_correction_gain(f64::from(self.blur_sigma_px)),
        }
    }

    /// Grey levels lost at indentation `depth_mm` at a pixel of `dome_level` brightness
    /// (the inverse of a perfect depth table).
    pub fn intensity_drop(&self, depth_mm: f32) -> f32 {
        self.gain * self.contrast_levels * self.darkened_fraction(depth_mm)
    }

    /// Share of the contrast lost at indentation `depth_mm`.
    fn darkened_fraction(&self, depth_mm: f32) -> f32 {
        if depth_mm <= 0.0 {
            0.0
        } else {
            1.0 - (-depth_mm / self.depth_scale_mm).exp()
        }
    }

    /// Grey levels lost at a pixel whose scene brightness (after gain, before blur) is
    /// `scene_level`, at indentation `depth_mm`.
    fn drop_at(&self, scene_level: f32, depth_mm: f32) -> f32 {
        match self.darkening {
            DarkeningLaw::Additive => self.intensity_drop(depth_mm),
            DarkeningLaw::Proportional => {
                scene_level * self.contrast_levels / self.dome_level
                    * self.darkened_fraction(depth_mm)
            }
        }
    }
}

/// An indentation field: indentation (mm) at a dome surface point (sensor frame, mm) with its
/// outward unit normal.
pub type IndentationField<'a> = &'a dyn Fn(&Point3<f64>, &Vector3<f64>) -> f64;

/// Length of the shared table of Gaussian samples; longer than a frame, so that no noise
/// pattern repeats inside one frame.
const NOISE_TABLE_LEN: usize = 1 << 19;
/// No-contact frames (reference plus noise) rendered once at start; a frame without contact
/// is a copy of one of them, so that an idle simulated camera costs a memcpy.
const IDLE_FRAME_COUNT: usize = 16;

/// A table of standard normal samples shared by every simulated camera.
#[derive(Debug)]
pub struct NoiseTable(Vec<f32>);

impl NoiseTable {
    /// Draws the table from `seed`.
    pub fn new(seed: u64) -> Arc<Self> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        Arc::new(Self(
            (0..NOISE_TABLE_LEN)
                .map(|_| standard_normal(&mut rng) as f32)
                .collect(),
        ))
    }
}

/// One masked pixel: where its ray meets the dome.
#[derive(Debug, Clone, Copy)]
struct DomePixel {
    index: u32,
    point_sensor_mm: Point3<f64>,
    normal_sensor: Vector3<f64>,
}

/// The optics of one simulated sensor: its camera, its pose in the sensor, its reference image.
#[derive(Debug)]
pub struct SensorOptics {
    intrinsics: CameraIntrinsics,
    camera_from_sensor: Isometry3<f64>,
    dome: DomeSurface,
    params: OpticsParams,
    reference: Vec<u8>,
    /// Per pixel: the scene brightness before blur and quantisation (after gain), grey levels.
    scene: Vec<f32>,
    /// The lens blur's kernel (`[1]` without blur).
    blur_kernel: Vec<f64>,
    noise_sigma: Vec<f32>,
    dome_pixels: Vec<DomePixel>,
    /// The bounding sphere of each run of [`PIXEL_RUN`] consecutive dome pixels, so that a
    /// renderer can rule out whole runs at once.
    dome_pixel_runs: Vec<PixelRunBounds>,
    noise: Arc<NoiseTable>,
    idle_frames: Vec<Vec<u8>>,
}

/// Dome pixels per run of [`SensorOptics::indentation_field_where`]: about 1 mm of dome along an
/// image row, small enough that a contact patch rules most runs out.
const PIXEL_RUN: usize = 16;

/// A sphere holding a run of dome pixels' surface points, sensor frame.
#[derive(Debug, Clone, Copy)]
struct PixelRunBounds {
    centre_sensor_mm: Point3<f64>,
    radius_mm: f64,
}

impl PixelRunBounds {
    fn of(pixels: &[DomePixel]) -> Self {
        let sum = pixels.iter().fold(Vector3::zeros(), |sum, pixel| {
            sum + pixel.point_sensor_mm.coords
        });
        let centre_sensor_mm = Point3::from(sum / pixels.len().max(1) as f64);
        let radius_mm = pixels
            .iter()
            .map(|pixel| (pixel.point_sensor_mm - centre_sensor_mm).norm())
            .fold(0.0, f64::max);
        Self {
            centre_sensor_mm,
            radius_mm,
        }
    }
}

impl SensorOptics {
    /// Builds the optics of a sensor; `seed` draws its fixed-pattern texture.
    pub fn new(
        intrinsics: CameraIntrinsics,
        camera_from_sensor: Isometry3<f64>,
        dome: AnalyticDome,
        params: OpticsParams,
        noise: Arc<NoiseTable>,
        seed: u64,
    ) -> Self {
        let dome = DomeSurface::Analytic(dome);
        let projection = SurfaceProjection::compute_with_model(
            &intrinsics,
            &params.camera_model,
            &camera_from_sensor,
            &dome,
        );
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let pixel_count = intrinsics.pixel_count();
        let mut scene = vec![0f32; pixel_count];
        let mut dome_pixels = Vec::new();
        let base_z_mm = match dome {
            DomeSurface::Analytic(analytic) => analytic.base_z_mm,
            DomeSurface::Mesh(_) => 0.0,
        };
        for (index, value) in scene.iter_mut().enumerate() {
            let texture: f32 = rng.random_range(-2.0..2.0);
            let (Some(point), Some(normal)) = (
                projection.surface_point_sensor_mm(index),
                projection.surface_normal_sensor(index),
            ) else {
                *value = params.gain * (params.surround_level + texture);
                continue;
            };
            let point: Point3<f64> = point.cast();
            let normal: Vector3<f64> = normal.cast();
            dome_pixels.push(DomePixel {
                index: index as u32,
                point_sensor_mm: point,
                normal_sensor: normal,
            });
            *value = reference_level(&params, &point, &camera_from_sensor, base_z_mm, texture);
        }
        let blur_kernel = gaussian_kernel(f64::from(params.blur_sigma_px));
        let mut blurred: Vec<f64> = scene.iter().map(|&v| f64::from(v)).collect();
        blur_separable(
            &mut blurred,
            intrinsics.width as usize,
            intrinsics.height as usize,
            &blur_kernel,
            &mut Vec::new(),
        );
        let reference: Vec<u8> = blurred
            .iter()
            .map(|&level| level.round().clamp(0.0, 255.0) as u8)
            .collect();
        let noise_sigma: Vec<f32> = reference
            .iter()
            .map(|&level| {
                let shot = params.shot_noise_per_sqrt_level * f32::from(level).max(1.0).sqrt();
                shot.hypot(params.read_noise_levels)
            })
            .collect();
        let idle_frames = (0..IDLE_FRAME_COUNT)
            .map(|_| {
                let start = rng.random_range(0..NOISE_TABLE_LEN);
                reference
                    .iter()
                    .zip(&noise_sigma)
                    .enumerate()
                    .map(|(index, (&level, &sigma))| {
                        let noise = noise.0[(start + index) % NOISE_TABLE_LEN] * sigma;
                        (f32::from(level) + noise).round().clamp(0.0, 255.0) as u8
                    })
                    .collect()
            })
            .collect();
        Self {
            intrinsics,
            camera_from_sensor,
            dome,
            params,
            reference,
            scene,
            blur_kernel,
            noise_sigma,
            dome_pixel_runs: dome_pixels
                .chunks(PIXEL_RUN)
                .map(PixelRunBounds::of)
                .collect(),
            dome_pixels,
            noise,
            idle_frames,
        }
    }

    /// The camera's intrinsics.
    pub fn intrinsics(&self) -> &CameraIntrinsics {
        &self.intrinsics
    }

    /// The true camera_from_sensor of this sensor (what calibration should recover).
    pub fn camera_from_sensor(&self) -> &Isometry3<f64> {
        &self.camera_from_sensor
    }

    /// The dome surface.
    pub fn dome(&self) -> &DomeSurface {
        &self.dome
    }

    /// The model's parameters.
    pub fn params(&self) -> &OpticsParams {
        &self.params
    }

    /// The noise-free no-contact image.
    pub fn reference(&self) -> &[u8] {
        &self.reference
    }

    /// Samples of the dome surface for contact (every `stride`-th dome pixel).
    pub fn dome_samples(&self, stride: usize) -> DomeSamples {
        let picked: Vec<&DomePixel> = self.dome_pixels.iter().step_by(stride.max(1)).collect();
        let bounding_radius_mm = picked
            .iter()
            .map(|pixel| pixel.point_sensor_mm.coords.norm())
            .fold(0.0, f64::max);
        // The sphere through the samples, centred on the dome axis: p - c = R n, so R from the
        // lateral parts and the centre height from the rest (least squares).
        let (lateral_dot, lateral_norm) = picked.iter().fold((0.0, 0.0), |(dot, norm), pixel| {
            let n = pixel.normal_sensor.xy();
            (
                dot + pixel.point_sensor_mm.coords.xy().dot(&n),
                norm + n.norm_squared(),
            )
        });
        let radius_mm = if lateral_norm > 0.0 {
            lateral_dot / lateral_norm
        } else {
            0.0
        };
        let centre_z_mm = picked
            .iter()
            .map(|pixel| pixel.point_sensor_mm.z - radius_mm * pixel.normal_sensor.z)
            .sum::<f64>()
            / picked.len().max(1) as f64;
        DomeSamples {
            points_sensor_mm: picked.iter().map(|pixel| pixel.point_sensor_mm).collect(),
            normals_sensor: picked.iter().map(|pixel| pixel.normal_sensor).collect(),
            bounding_radius_mm,
            centre_sensor_mm: Point3::new(0.0, 0.0, centre_z_mm),
            radius_mm,
        }
    }

    /// The image pixel at which a sensor-frame point appears, if in view (under the camera
    /// model).
    pub fn project_sensor_point(&self, point_sensor_mm: &Point3<f64>) -> Option<Point2<f64>> {
        self.params.camera_model.project(
            &self.intrinsics,
            &self.camera_from_sensor,
            point_sensor_mm,
        )
    }

    /// Renders a frame into `out` (width * height bytes). `indentation_mm` gives the indentation
    /// at a dome surface point (sensor frame, mm) with its outward normal; `None` means no
    /// contact anywhere, which skips the per-pixel field. `noise_seed` picks the noise.
    pub fn render(
        &self,
        indentation_mm: Option<IndentationField<'_>>,
        noise_seed: u64,
        out: &mut [u8],
    ) {
        let mut field = Vec::new();
        if let Some(indentation_mm) = indentation_mm {
            self.indentation_field(indentation_mm, &mut field);
        }
        self.render_field(&field, noise_seed, out);
    }

    /// Evaluates an indentation field over the dome's pixels, appending the indented ones as
    /// (pixel index, depth mm) in increasing pixel order.
    pub fn indentation_field(
        &self,
        indentation_mm: IndentationField<'_>,
        out: &mut Vec<(u32, f32)>,
    ) {
        self.indentation_field_where(|_, _| true, indentation_mm, out);
    }

    /// As [`Self::indentation_field`], skipping the dome pixels of every run whose bounding
    /// sphere `may_press(centre_sensor_mm, radius_mm)` rules out: a contact presses a small
    /// patch of the dome, and a sphere test spares the rest its per-pixel evaluation.
    pub fn indentation_field_where(
        &self,
        may_press: impl Fn(&Point3<f64>, f64) -> bool,
        indentation_mm: impl Fn(&Point3<f64>, &Vector3<f64>) -> f64,
        out: &mut Vec<(u32, f32)>,
    ) {
        for (run, bounds) in self
            .dome_pixels
            .chunks(PIXEL_RUN)
            .zip(&self.dome_pixel_runs)
        {
            if !may_press(&bounds.centre_sensor_mm, bounds.radius_mm) {
                continue;
            }
            for pixel in run {
                let depth_mm = indentation_mm(&pixel.point_sensor_mm, &pixel.normal_sensor);
                if depth_mm > 0.0 {
                    out.push((pixel.index, depth_mm as f32));
                }
            }
        }
    }

    /// Renders a frame from a sparse indentation field ((pixel index, depth mm), each pixel at
    /// most once) into `out` (width * height bytes).
    pub fn render_field(&self, field: &[(u32, f32)], noise_seed: u64, out: &mut [u8]) {
        let table = &self.noise.0;
        let mixed = (noise_seed as usize).wrapping_mul(0x9E37_79B9);
        out.copy_from_slice(&self.idle_frames[mixed % IDLE_FRAME_COUNT]);
        let start = mixed % NOISE_TABLE_LEN;
        let mut shade = |index: usize, drop: f32| {
            let noise = table[(start + index) % NOISE_TABLE_LEN] * self.noise_sigma[index];
            let level = f32::from(self.reference[index]) - drop;
            out[index] = (level + noise).round().clamp(0.0, 255.0) as u8;
        };
        if self.blur_kernel.len() <= 1 {
            for &(index, depth_mm) in field {
                let index = index as usize;
                shade(index, self.params.drop_at(self.scene[index], depth_mm));
            }
            return;
        }
        // The lens blurs the darkening too: blur the drop over the field's bounding box,
        // grown by the kernel's radius.
        let Some(window) = BlurWindow::around(
            field,
            self.intrinsics.width as usize,
            self.intrinsics.height as usize,
            self.blur_kernel.len() / 2,
        ) else {
            return;
        };
        let mut drops = vec![0.0f64; window.width * window.height];
        for &(index, depth_mm) in field {
            let index = index as usize;
            drops[window.local(index)] =
                f64::from(self.params.drop_at(self.scene[index], depth_mm));
        }
        blur_separable(
            &mut drops,
            window.width,
            window.height,
            &self.blur_kernel,
            &mut Vec::new(),
        );
        for (local, drop) in drops.iter().enumerate() {
            if drop.abs() > 1e-3 {
                shade(window.global(local), *drop as f32);
            }
        }
    }
}

/// A rectangle of the image (for blurring a sparse field).
struct BlurWindow {
    u0: usize,
    v0: usize,
    width: usize,
    height: usize,
    image_width: usize,
}

impl BlurWindow {
    /// The bounding box of the field's pixels grown by `margin` px, clipped to the image; None
    /// for an empty field.
    fn around(
        field: &[(u32, f32)],
        image_width: usize,
        image_height: usize,
        margin: usize,
    ) -> Option<Self> {
        let (mut u0, mut u1, mut v0, mut v1) = (usize::MAX, 0, usize::MAX, 0);
        for &(index, _) in field {
            let (u, v) = (index as usize % image_width, index as usize / image_width);
            (u0, u1, v0, v1) = (u0.min(u), u1.max(u), v0.min(v), v1.max(v));
        }
        if field.is_empty() {
            return None;
        }
        let (u0, v0) = (u0.saturating_sub(margin), v0.saturating_sub(margin));
        let (u1, v1) = (
            (u1 + margin).min(image_width - 1),
            (v1 + margin).min(image_height - 1),
        );
        Some(Self {
            u0,
            v0,
            width: u1 - u0 + 1,
            height: v1 - v0 + 1,
            image_width,
        })
    }

    fn local(&self, index: usize) -> usize {
        let (u, v) = (index % self.image_width, index / self.image_width);
        (v - self.v0) * self.width + (u - self.u0)
    }

    fn global(&self, local: usize) -> usize {
        (self.v0 + local / self.width) * self.image_width + self.u0 + local % self.width
    }
}

/// Scene brightness of a dome pixel without contact (after gain, before blur and
/// quantisation): vignetting towards the rim, LED glare arcs just above the elastomer's base
/// (saturated), and a fixed-pattern texture.
fn reference_level(
    params: &OpticsParams,
    point_sensor_mm: &Point3<f64>,
    camera_from_sensor: &Isometry3<f64>,
    base_z_mm: f64,
    texture: f32,
) -> f32 {
    let in_camera = camera_from_sensor * point_sensor_mm;
    let cos_angle = (in_camera.z / in_camera.coords.norm()).clamp(0.0, 1.0) as f32;
    let vignetting = params.vignetting;
    let level = params.dome_level * (1.0 - vignetting + vignetting * cos_angle * cos_angle);
    let azimuth = point_sensor_mm.y.atan2(point_sensor_mm.x);
    let led_spacing = std::f64::consts::TAU / 8.0;
    let from_led = (azimuth.rem_euclid(led_spacing) - led_spacing * 0.5).abs();
    if point_sensor_mm.z < base_z_mm + 2.0 && from_led < 0.22 {
        return 255.0;
    }
    params.gain * (level + texture)
}

/// Intrinsics of the simulated cameras: the real R-Tac sensor 1 camera as calibrated with
/// OpenCV (the PP-Tac release), so that the sim sees through the same wide lens.
const RTAC_INTRINSICS_JSON: &str = r#"{"width": 640, "height": 480,
    "camera_matrix": [[299.97297618394043, 0.0, 325.2448075365583],
                      [0.0, 299.81689506705544, 264.8979069809129], [0.0, 0.0, 1.0]],
    "dist_coeffs": [-0.25971253956661766, 0.0870041618277516, -1.4872719847160291e-05,
                    -0.00022889520370614243, -0.015351918730466424]}"#;

/// The simulated camera's intrinsics (the real R-Tac camera's).
pub fn rtac_intrinsics() -> CameraIntrinsics {
    // The constant is checked by a unit test; a failure here is a programming error.
    serde_json::from_str(RTAC_INTRINSICS_JSON)
        .unwrap_or_else(|error| panic!("built-in intrinsics: {error}"))
}

#[cfg(test)]
mod tests {
    use super::rtac_intrinsics;
    use super::*;
    use pptac_calibration::rtac_nominal_camera_from_sensor;

    #[test]
    fn optics_read_from_a_lab_file_with_defaults_and_checks() {
        let empty: OpticsParams = serde_json::from_str("{}").unwrap();
        assert_eq!(empty, OpticsParams::default());
        let variant: OpticsParams = serde_json::from_str(
            r#"{"darkening": "proportional", "blur_sigma_px": 1.5, "gain": 0.8,
                "camera_model": {"kind": "flat_refraction", "plane_z_mm": 6.0, "refractive_index": 1.45}}"#,
        )
        .unwrap();
        assert_eq!(variant.darkening, DarkeningLaw::Proportional);
        assert_eq!(variant.blur_sigma_px, 1.5);
        assert_eq!(variant.contrast_levels, 90.0);
        assert!(variant.validate().is_ok());
        assert!(serde_json::from_str::<OpticsParams>(r#"{"blur": 1.0}"#).is_err());
        let bad = OpticsParams {
            gain: 0.0,
            ..OpticsParams::default()
        };
        assert!(bad.validate().unwrap_err().contains("gain"));
        let bad = OpticsParams {
            blur_sigma_px: 20.0,
            ..OpticsParams::default()
        };
        assert!(bad.validate().unwrap_err().contains("blur_sigma_px"));
    }

    fn optics(params: OpticsParams) -> SensorOptics {
        SensorOptics::new(
            rtac_intrinsics(),
            rtac_nominal_camera_from_sensor(),
            AnalyticDome::rtac_default(),
            params,
            NoiseTable::new(3),
            4,
        )
    }

    #[test]
    fn proportional_darkening_follows_the_reference_and_blur_spreads_it() {
        let quiet = OpticsParams {
            shot_noise_per_sqrt_level: 0.0,
            darkening: DarkeningLaw::Proportional,
            vignetting: 0.6,
            ..OpticsParams::default()
        };
        let sharp = optics(quiet);
        // The image centre and a dimmer pixel towards the rim, both on the dome.
        let (centre, rim) = (265 * 640 + 325, 265 * 640 + 140);
        let mut frame = vec![0u8; 640 * 480];
        sharp.render_field(&[(centre as u32, 1.0), (rim as u32, 1.0)], 1, &mut frame);
        let drop = |i: usize| f32::from(sharp.reference()[i]) - f32::from(frame[i]);
        let expected = 1.0 - (-0.5f32).exp();
        for i in [centre, rim] {
            let share = drop(i) / f32::from(sharp.reference()[i]);
            assert!(
                (share - expected * 90.0 / 185.0).abs() < 0.01,
                "pixel {i}: share {share}"
            );
        }
        assert!(sharp.reference()[rim] + 20 < sharp.reference()[centre]);
        // A blurred camera spreads one pixel's darkening over its neighbours, keeping its sum.
        let blurred = optics(OpticsParams {
            blur_sigma_px: 1.5,
            ..quiet
        });
        let mut frame = vec![0u8; 640 * 480];
        let depth = 3.0;
        blurred.render_field(&[(centre as u32, depth)], 1, &mut frame);
        let total: f32 = (0..640 * 480)
            .map(|i| f32::from(blurred.reference()[i]) - f32::from(frame[i]))
            .sum();
        let alone = blurred.params().drop_at(blurred.scene[centre], depth);
        assert!(
            (total - alone).abs() < 6.0,
            "sum {total}, unblurred {alone}"
        );
        let at_centre = f32::from(blurred.reference()[centre]) - f32::from(frame[centre]);
        assert!(at_centre < 0.2 * alone, "{at_centre} of {alone}");
    }
}
