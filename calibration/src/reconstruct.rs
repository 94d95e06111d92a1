//! Per-frame reconstruction: indentation depth, deformed 3D points and normals in the sensor
//! frame, deformation depth d_tac, contact area and force, in one pass over the frame.
//!
//! Everything that depends only on the calibration is precomputed per pixel (the paper's
//! A^-1 (D K^-1 [u v 1]^T - b) becomes a surface point S and a sensor-frame line of sight w
//! under the calibration's camera model, so that a deformed point is S - M(I_delta) w; with an
//! along-normal table w is the outward normal). The output buffers are owned by the caller and
//! updated sparsely: a frame rewrites only the pixels in contact now or in the previous frame.

use image::GrayImage;
use nalgebra::Isometry3;
use serde::{Deserialize, Serialize};

use crate::camera::CameraIntrinsics;
use crate::depth_table::{BLUR_CORRECTION_HALF_SIZES, BrightnessScaling, DepthMeasure, DepthTable};
use crate::dome::DomeSurface;
use crate::file::SensorCalibration;
use crate::imprints::DomeImageRegion;
use crate::raster::box3_mean;
use crate::surface::{SurfaceProjection, central_difference, cross3, dot3, norm3};

/// Why a reconstructor could not be built or a frame not processed.
#[derive(Debug, thiserror::Error)]
pub enum ReconstructError {
    /// A frame or reference has the wrong number of pixels.
    #[error("{what} has {got} pixels, the camera has {width}x{height} = {expected}")]
    WrongSize {
        /// Which image.
        what: &'static str,
        /// Pixel count given.
        got: usize,
        /// Camera width, px.
        width: u32,
        /// Camera height, px.
        height: u32,
        /// Expected pixel count.
        expected: usize,
    },
    /// The buffers were made for another reconstructor (other size).
    #[error("output buffers hold {got} pixels, expected {expected}")]
    BuffersMismatch {
        /// Buffer pixel count.
        got: usize,
        /// Expected pixel count.
        expected: usize,
    },
    /// The depth table is invalid.
    #[error(transparent)]
    DepthTable(#[from] crate::depth_table::DepthTableError),
    /// The dome could not be rebuilt from the calibration.
    #[error(transparent)]
    Mesh(#[from] crate::dome::MeshError),
    /// The calibration's camera model is invalid.
    #[error("camera model: {0}")]
    CameraModel(String),
    /// The calibration's intrinsics are invalid.
    #[error(transparent)]
    Intrinsics(#[from] crate::camera::IntrinsicsError),
    /// No pixel sees the dome.
    #[error("no pixel sees the dome with this calibration")]
    EmptyMask,
}

/// Scalar results of one frame.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct FrameSummary {
    /// d_tac: the largest indentation depth, mm. Each pixel's depth comes from the 3x3 mean of
    /// I_delta, so this is the maximum of a 3x3 box filter (robust to single-pixel noise).
    pub deformation_depth_mm: f32,
    /// Contact area: summed dome area of the pixels in contact, mm^2.
    pub contact_area_mm2: f32,
    /// Pixels in contact.
    pub contact_pixels: usize,
    /// Contact force, N: `force_n_per_mm` * d_tac.
    pub force_n: f32,
    /// Depth-weighted centroid of the contact on the undeformed dome, sensor frame, mm
    /// (NaN when there is no contact).
    pub contact_centroid_sensor_mm: [f32; 3],
}

/// Caller-owned per-pixel outputs (row-major, width * height), allocated once by
/// [`Reconstructor::new_buffers`] and updated in place by [`Reconstructor::reconstruct_into`].
#[derive(Debug, Clone)]
pub struct ReconstructionBuffers {
    /// Indentation depth, mm, in the depth table's measure (along the pixel's ray, the paper's
    /// M, or along the surface normal); 0 without contact, NaN outside the mask.
    pub depth_mm: Vec<f32>,
    /// Deformed surface point, sensor frame, mm; NaN outside the mask. Empty in buffers from
    /// [`Reconstructor::new_depth_buffers`].
    pub points_sensor_mm: Vec<[f32; 3]>,
    /// Outward unit normal of the deformed surface, sensor frame; NaN outside the mask. Empty
    /// in buffers from [`Reconstructor::new_depth_buffers`].
    pub normals_sensor: Vec<[f32; 3]>,
    /// Pixels in contact in the last frame.
    pub contact_pixels: Vec<u32>,
    /// Pixels rewritten in the last frame (contact and their neighbours).
    touched: Vec<u32>,
    /// (pixel, sum of the nine I_delta values, sharpened for the camera blur) of the pixels
    /// in contact.
    hits: Vec<(u32, f32)>,
    /// Scratch for the blur correction: the inner and outer box sums of I_delta along a run
    /// of hits.
    inner_box: Vec<i32>,
    outer_box: Vec<i32>,
    /// Scratch: one row of I_delta and three rows of horizontal 3-sums.
    row_delta: Vec<i16>,
    row_sums: Vec<i16>,
    box_row: Vec<i16>,
    stamp: Vec<u32>,
    frame_counter: u32,
}

impl ReconstructionBuffers {
    /// Whether these buffers hold the deformed surface (points and normals) besides depth.
    pub fn has_surface(&self) -> bool {
        !self.normals_sensor.is_empty()
    }
}

/// Precomputed per-pixel model of one sensor.
#[derive(Debug, Clone)]
pub struct Reconstructor {
    width: u32,
    height: u32,
    reference: Vec<u8>,
    usable: Vec<bool>,
    /// `usable` as 0/1 bytes (for the vectorised scan).
    usable_u8: Vec<u8>,
    surface_points: Vec<[f32; 3]>,
    /// Direction in which a pixel's surface point moves per mm of depth (sensor frame): the
    /// z = 1 ray for an along-ray table, the unit outward normal for an along-normal one
    /// (the point moves inward, S - depth * direction).
    displacement_sensor: Vec<[f32; 3]>,
    reference_normals: Vec<[f32; 3]>,
    pixel_area_mm2: Vec<f32>,
    /// Depth for each (brightness-scaled, rounded) sum of nine I_delta values
    /// (0 ..= 2 * 9 * 255), mm.
    depth_by_sum: Vec<f32>,
    /// The table's brightness scaling.
    brightness: BrightnessScaling,
    /// Gain k of the blur correction: the 3x3 mean m3 of I_delta becomes m3 + k (m5 - m9),
    /// the difference of the 5x5 and 9x9 means (0: none).
    sharpening: f32,
    /// Per pixel: the factor on its 3x3 sum of I_delta from the reference's local brightness
    /// (1 without brightness scaling).
    sum_scale: Vec<f32>,
    contact_sum_threshold: i16,
    force_n_per_mm: f32,
    mask_config: ReferenceMaskConfig,
    region: Option<DomeImageRegion>,
    geometric_mask: Vec<bool>,
}

/// Which pixels of the reference frame can show contact. On the real sensor the LED glare
/// segments and the dark notches of the LED ring have sharp edges that move by a pixel
/// between frames; their I_delta is large without any contact.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ReferenceMaskConfig {
    /// Reference pixels at or above this are LED glare, grey level.
    pub glare_level: u8,
    /// Pixels within this distance of glare are excluded, px (Chebyshev).
    pub glare_margin_px: usize,
    /// Pixels whose reference varies by more than this over the surrounding window are on an
    /// edge and excluded, grey levels.
    pub max_edge_range: u8,
    /// Half size of that window, px (2 = 5x5).
    pub edge_window_half_px: usize,
    /// Reference pixels darker than this are excluded (they cannot darken further), grey level.
    pub min_level: u8,
}

impl Default for ReferenceMaskConfig {
    fn default() -> Self {
        // Chosen on the real sensor-1 captures: with these, 1 of 70 500 contact pixels over
        // the 30 jig captures lies away from the pins; without the glare margin and the edge
        // test, 18 000 of 89 000 do.
        Self {
            glare_level: 250,
            glare_margin_px: 3,
            max_edge_range: 40,
            edge_window_half_px: 2,
            min_level: 20,
        }
    }
}

const NAN3: [f32; 3] = [f32::NAN; 3];

impl Reconstructor {
    /// Builds from a calibration file's content and a current no-contact reference frame.
    pub fn new(
        calibration: &SensorCalibration,
        reference: &GrayImage,
    ) -> Result<Self, ReconstructError> {
        calibration.intrinsics.validate()?;
        calibration
            .camera_model
            .validate()
            .map_err(ReconstructError::CameraModel)?;
        let dome = calibration.dome.build()?;
        let projection = SurfaceProjection::compute_with_model(
            &calibration.intrinsics,
            &calibration.camera_model,
            &calibration.camera_from_sensor(),
            &dome,
        );
        Self::from_projection(
            &projection,
            Some(calibration.dome_region),
            &calibration.depth_table,
            calibration.force_n_per_mm,
            reference.as_raw(),
        )
    }

    /// Builds from explicit parts with straight rays (any camera, pose and dome; `region`
    /// limits the pixels to a disc of the image, None uses every pixel that sees the dome).
    pub fn from_parts(
        intrinsics: &CameraIntrinsics,
        camera_from_sensor: &Isometry3<f64>,
        dome: &DomeSurface,
        region: Option<DomeImageRegion>,
        depth_table: &DepthTable,
        force_n_per_mm: f64,
        reference: &[u8],
    ) -> Result<Self, ReconstructError> {
        let projection = SurfaceProjection::compute(intrinsics, camera_from_sensor, dome);
        Self::from_projection(&projection, region, depth_table, force_n_per_mm, reference)
    }

    /// Builds from a precomputed surface projection.
    pub fn from_projection(
        projection: &SurfaceProjection,
        region: Option<DomeImageRegion>,
        depth_table: &DepthTable,
        force_n_per_mm: f64,
        reference: &[u8],
    ) -> Result<Self, ReconstructError> {
        depth_table.validate()?;
        let (width, height) = (projection.width(), projection.height());
        let count = width as usize * height as usize;
        let geometric_mask = geometric_pixels(projection, region);
        let mut surface_points = vec![NAN3; count];
        let mut displacement_sensor = vec![NAN3; count];
        let mut reference_normals = vec![NAN3; count];
        for i in (0..count).filter(|&i| geometric_mask[i]) {
            let (Some(point), Some(normal), Some(ray)) = (
                projection.surface_point_sensor_mm(i),
                projection.surface_normal_sensor(i),
                projection.ray_sensor(i),
            ) else {
                continue;
            };
            surface_points[i] = [point.x, point.y, point.z];
            displacement_sensor[i] = match depth_table.measure {
                DepthMeasure::AlongRay => [ray.x, ray.y, ray.z],
                DepthMeasure::AlongNormal => [normal.x, normal.y, normal.z],
            };
            reference_normals[i] = [normal.x, normal.y, normal.z];
        }
        if !geometric_mask.iter().any(|m| *m) {
            return Err(ReconstructError::EmptyMask);
        }
        let pixel_area_mm2 = projection.pixel_areas_mm2(&geometric_mask);
        let depth_by_sum = (0..=2 * 9 * 255)
            .map(|sum| depth_table.depth_for_scaled_delta(sum as f32 / 9.0))
            .collect();
        let mut reconstructor = Self {
            width,
            height,
            reference: Vec::new(),
            usable: Vec::new(),
            usable_u8: Vec::new(),
            surface_points,
            displacement_sensor,
            reference_normals,
            pixel_area_mm2,
            depth_by_sum,
            brightness: depth_table.brightness,
            sharpening: depth_table.blur_correction,
            sum_scale: Vec::new(),
            contact_sum_threshold: (9.0 * depth_table.contact_threshold)
                .ceil()
                .clamp(1.0, 9.0 * 255.0) as i16,
            force_n_per_mm: force_n_per_mm as f32,
            mask_config: ReferenceMaskConfig::default(),
            region,
            geometric_mask,
        };
        reconstructor.set_reference(reference)?;
        Ok(reconstructor)
    }

    /// Replaces the no-contact reference frame (e.g. re-captured at start-up).
    pub fn set_reference(&mut self, reference: &[u8]) -> Result<(), ReconstructError> {
        self.check_size("reference", reference.len())?;
        self.reference = reference.to_vec();
        self.usable = reference_usable(
            reference,
            &self.geometric_mask,
            self.width as usize,
            self.height as usize,
            &self.mask_config,
        );
        self.usable_u8 = self.usable.iter().map(|u| u8::from(*u)).collect();
        self.sum_scale = if self.brightness.exponent == 0.0 {
            vec![1.0; reference.len()]
        } else {
            let levels: Vec<f32> = reference.iter().map(|&v| f32::from(v)).collect();
            box3_mean(&levels, self.width as usize, self.height as usize)
                .into_iter()
                .map(|level| self.brightness.factor(level))
                .collect()
        };
        Ok(())
    }

    /// The no-contact reference frame in use, row-major grey levels.
    pub fn reference(&self) -> &[u8] {
        &self.reference
    }

    /// Changes which reference pixels are used (recomputed from the current reference).
    pub fn set_mask_config(&mut self, config: ReferenceMaskConfig) {
        self.mask_config = config;
        let reference = std::mem::take(&mut self.reference);
        // Same size as before: cannot fail.
        let _ = self.set_reference(&reference);
    }

    fn check_size(&self, what: &'static str, got: usize) -> Result<(), ReconstructError> {
        let expected = self.width as usize * self.height as usize;
        if got != expected {
            return Err(ReconstructError::WrongSize {
                what,
                got,
                width: self.width,
                height: self.height,
                expected,
            });
        }
        Ok(())
    }

    /// Image width, px.
    pub fn width(&self) -> u32 {
        self.width
    }

    /// Image height, px.
    pub fn height(&self) -> u32 {
        self.height
    }

    /// Pixels that are reconstructed (see the dome, inside the image region, not glare).
    pub fn usable_mask(&self) -> &[bool] {
        &self.usable
    }

    /// The image region in use, if any.
    pub fn region(&self) -> Option<&DomeImageRegion> {
        self.region.as_ref()
    }

    /// Fresh output buffers in the no-contact state: depth, deformed points and normals.
    pub fn new_buffers(&self) -> ReconstructionBuffers {
        let count = self.usable.len();
        ReconstructionBuffers {
            points_sensor_mm: (0..count)
                .map(|i| {
                    if self.usable[i] {
                        self.surface_points[i]
                    } else {
                        NAN3
                    }
                })
                .collect(),
            normals_sensor: (0..count)
                .map(|i| {
                    if self.usable[i] {
                        self.reference_normals[i]
                    } else {
                        NAN3
                    }
                })
                .collect(),
            ..self.new_depth_buffers()
        }
    }

    /// Fresh output buffers for the summary and the depth map only, without the deformed
    /// surface: what a reader of d_tac and contact needs (the experiment runner), at a
    /// fraction of the per-contact-pixel work (no points, no normals).
    pub fn new_depth_buffers(&self) -> ReconstructionBuffers {
        let count = self.usable.len();
        ReconstructionBuffers {
            depth_mm: self
                .usable
                .iter()
                .map(|u| if *u { 0.0 } else { f32::NAN })
                .collect(),
            points_sensor_mm: Vec::new(),
            normals_sensor: Vec::new(),
            contact_pixels: Vec::with_capacity(count / 8),
            touched: Vec::with_capacity(count / 8),
            hits: Vec::with_capacity(count / 8),
            inner_box: vec![0; self.width as usize],
            outer_box: vec![0; self.width as usize],
            row_delta: vec![0; self.width as usize],
            row_sums: vec![0; 3 * self.width as usize],
            box_row: vec![0; self.width as usize],
            stamp: vec![0; count],
            frame_counter: 0,
        }
    }

    /// Reconstructs one frame (row-major 8-bit grey, width * height) into `out`, which must
    /// come from [`Reconstructor::new_buffers`] (or [`Reconstructor::new_depth_buffers`]: then
    /// no points and normals) of this reconstructor (after a reference change too: buffers stay
    /// valid). Allocates nothing once the buffers have grown to the contact size.
    pub fn reconstruct_into(
        &self,
        frame: &[u8],
        out: &mut ReconstructionBuffers,
    ) -> Result<FrameSummary, ReconstructError> {
        self.check_size("frame", frame.len())?;
        if out.depth_mm.len() != self.usable.len() {
            return Err(ReconstructError::BuffersMismatch {
                got: out.depth_mm.len(),
                expected: self.usable.len(),
            });
        }
        let surface = out.has_surface();
        // Undo the previous frame.
        for &i in &out.touched {
            let i = i as usize;
            let usable = self.usable[i];
            out.depth_mm[i] = if usable { 0.0 } else { f32::NAN };
            if surface {
                out.points_sensor_mm[i] = if usable { self.surface_points[i] } else { NAN3 };
                out.normals_sensor[i] = if usable {
                    self.reference_normals[i]
                } else {
                    NAN3
                };
            }
        }
        out.touched.clear();
        out.contact_pixels.clear();
        out.hits.clear();
        out.frame_counter = out.frame_counter.wrapping_add(1);
        if out.frame_counter == 0 {
            out.stamp.iter_mut().for_each(|s| *s = 0);
            out.frame_counter = 1;
        }
        self.scan_box_sums(frame, out);
        let max_sum = (self.depth_by_sum.len() - 1) as f32;
        let mut summary = FrameSummary {
            contact_centroid_sensor_mm: [f32::NAN; 3],
            ..FrameSummary::default()
        };
        let mut centroid = [0.0_f32; 3];
        let mut centroid_weight = 0.0_f32;
        if self.sharpening > 0.0 {
            self.sharpen_hits(frame, out);
        }
        for &(pixel, sum) in &out.hits {
            let i = pixel as usize;
            let scaled = (sum * self.sum_scale[i] + 0.5).clamp(0.0, max_sum);
            let depth = self.depth_by_sum[scaled as usize];
            if depth <= 0.0 {
                continue;
            }
            out.depth_mm[i] = depth;
            let s = self.surface_points[i];
            if surface {
                let r = self.displacement_sensor[i];
                out.points_sensor_mm[i] = [
                    s[0] - depth * r[0],
                    s[1] - depth * r[1],
                    s[2] - depth * r[2],
                ];
            }
            out.contact_pixels.push(pixel);
            summary.deformation_depth_mm = summary.deformation_depth_mm.max(depth);
            summary.contact_area_mm2 += self.pixel_area_mm2[i];
            for (c, s) in centroid.iter_mut().zip(s) {
                *c += depth * s;
            }
            centroid_weight += depth;
        }
        summary.contact_pixels = out.contact_pixels.len();
        summary.force_n = self.force_n_per_mm * summary.deformation_depth_mm;
        if centroid_weight > 0.0 {
            summary.contact_centroid_sensor_mm = centroid.map(|c| c / centroid_weight);
        }
        if !surface {
            out.touched.extend_from_slice(&out.contact_pixels);
            return Ok(summary);
        }
        // Normals of the contact pixels and their 4-neighbours (whose differences changed).
        let w = self.width as usize;
        let stamp = out.frame_counter;
        for k in 0..out.contact_pixels.len() {
            let i = out.contact_pixels[k] as usize;
            for j in [i, i - 1, i + 1, i - w, i + w] {
                if out.stamp[j] == stamp || !self.usable[j] {
                    continue;
                }
                out.stamp[j] = stamp;
                out.touched.push(j as u32);
                out.normals_sensor[j] = self.deformed_normal(&out.points_sensor_mm, j);
            }
        }
        Ok(summary)
    }

    /// Finds the usable pixels whose 3x3 sum of I_delta reaches the contact threshold, with
    /// their sums, into `out.hits`. Row by row: I_delta, horizontal 3-sums (three rows kept),
    /// vertical sum, threshold; all in i16 slices that the compiler vectorises. Only chunks of
    /// 64 pixels holding a hit are walked pixel by pixel.
    fn scan_box_sums(&self, frame: &[u8], out: &mut ReconstructionBuffers) {
        const CHUNK: usize = 64;
        let (w, h) = (self.width as usize, self.height as usize);
        let threshold = self.contact_sum_threshold;
        let (first, rest) = out.row_sums.split_at_mut(w);
        let (second, third) = rest.split_at_mut(w);
        let slots = [first, second, third];
        let delta = &mut out.row_delta;
        for row in 0..2.min(h) {
            horizontal_sums(
                &self.reference[row * w..(row + 1) * w],
                &frame[row * w..(row + 1) * w],
                delta,
                slots[row],
            );
        }
        for v in 1..h.saturating_sub(1) {
            let next = v + 1;
            horizontal_sums(
                &self.reference[next * w..(next + 1) * w],
                &frame[next * w..(next + 1) * w],
                delta,
                slots[next % 3],
            );
            let (above, middle, below) = (&*slots[(v - 1) % 3], &*slots[v % 3], &*slots[next % 3]);
            for (((b, a), m), c) in out.box_row.iter_mut().zip(above).zip(middle).zip(below) {
                *b = a + m + c;
            }
            let usable = &self.usable_u8[v * w..(v + 1) * w];
            for (chunk, (sums, usable)) in out
                .box_row
                .chunks(CHUNK)
                .zip(usable.chunks(CHUNK))
                .enumerate()
            {
                let any = sums
                    .iter()
                    .zip(usable)
                    .fold(0u8, |acc, (s, u)| acc | (u8::from(*s >= threshold) & u));
                if any == 0 {
                    continue;
                }
                for (k, (s, u)) in sums.iter().zip(usable).enumerate() {
                    if *u != 0 && *s >= threshold {
                        let pixel = v * w + chunk * CHUNK + k;
                        out.hits.push((pixel as u32, f32::from(*s)));
                    }
                }
            }
        }
    }

    /// Corrects the hits' 3x3 sums for the camera blur: m3 + k (m5 - m9) with the table's
    /// gain k ([`crate::depth_table::blur_correction_gain`]). The box sums are formed per run
    /// of adjacent hits in a row, so the cost follows the contact, not the image. Runs within
    /// 4 px of the image border are left as they are.
    fn sharpen_hits(&self, frame: &[u8], out: &mut ReconstructionBuffers) {
        let (w, h) = (self.width as usize, self.height as usize);
        let (inner, outer) = BLUR_CORRECTION_HALF_SIZES;
        let inner_area = ((2 * inner + 1) * (2 * inner + 1)) as f32;
        let outer_area = ((2 * outer + 1) * (2 * outer + 1)) as f32;
        // In units of nine pixels, like the hits' sums.
        let gain = self.sharpening * 9.0;
        let position = |hit: &(u32, f32)| (hit.0 as usize % w, hit.0 as usize / w);
        let mut start = 0;
        while start < out.hits.len() {
            let (first, v) = position(&out.hits[start]);
            let mut end = start + 1;
            while end < out.hits.len() && out.hits[end].0 == out.hits[end - 1].0 + 1 {
                end += 1;
            }
            let last = first + (end - start) - 1;
            let run = start..end;
            start = end;
            if first < outer || v < outer || last + outer >= w || v + outer >= h {
                continue;
            }
            let length = run.len();
            out.inner_box[..length].iter_mut().for_each(|s| *s = 0);
            out.outer_box[..length].iter_mut().for_each(|s| *s = 0);
            for row in v - outer..=v + outer {
                let reference = &self.reference[row * w..(row + 1) * w];
                let frame = &frame[row * w..(row + 1) * w];
                add_box_row_sums(reference, frame, outer, first, &mut out.outer_box[..length]);
                if row.abs_diff(v) <= inner {
                    add_box_row_sums(reference, frame, inner, first, &mut out.inner_box[..length]);
                }
            }
            for (k, hit) in out.hits[run].iter_mut().enumerate() {
                let laplacian =
                    out.inner_box[k] as f32 / inner_area - out.outer_box[k] as f32 / outer_area;
                hit.1 += gain * laplacian;
            }
        }
    }

    fn deformed_normal(&self, points: &[[f32; 3]], i: usize) -> [f32; 3] {
        let w = self.width as usize;
        let du = central_difference(points, &self.usable, i, 1);
        let dv = central_difference(points, &self.usable, i, w);
        let n = cross3(du, dv);
        let length = norm3(n);
        let reference = self.reference_normals[i];
        if length.is_nan() || length <= 0.0 {
            return reference;
        }
        // Orient like the undeformed normal (outward), whatever the image handedness.
        let sign = if dot3(n, reference) < 0.0 { -1.0 } else { 1.0 } / length;
        [n[0] * sign, n[1] * sign, n[2] * sign]
    }

    /// Reconstructs into fresh buffers (allocates; for one-off use).
    pub fn reconstruct(
        &self,
        frame: &[u8],
    ) -> Result<(ReconstructionBuffers, FrameSummary), ReconstructError> {
        let mut buffers = self.new_buffers();
        let summary = self.reconstruct_into(frame, &mut buffers)?;
        Ok((buffers, summary))
    }
}

/// Pixels that see the dome, lie inside `region` (when given) and off the image border (so
/// that 3x3 neighbourhoods never leave the image).
pub fn geometric_pixels(
    projection: &SurfaceProjection,
    region: Option<DomeImageRegion>,
) -> Vec<bool> {
    let (w, h) = (projection.width() as usize, projection.height() as usize);
    (0..w * h)
        .map(|i| {
            let (u, v) = (i % w, i / w);
            let inside_border = u > 0 && v > 0 && u + 1 < w && v + 1 < h;
            let in_region = region
                .map(|r| r.radial_distance_px(u as f64, v as f64) <= r.radius_px)
                .unwrap_or(true);
            inside_border && in_region && projection.mask[i]
        })
        .collect()
}

/// The pixels a reconstructor with this projection, region, reference and mask settings
/// uses: [`geometric_pixels`] that, in the reference, are not glare (nor near it), not on a
/// sharp edge, not too dark. A reference of another size than the projection's leaves none.
pub fn usable_pixels(
    projection: &SurfaceProjection,
    region: Option<DomeImageRegion>,
    reference: &[u8],
    config: &ReferenceMaskConfig,
) -> Vec<bool> {
    let count = projection.width() as usize * projection.height() as usize;
    if reference.len() != count {
        return vec![false; count];
    }
    reference_usable(
        reference,
        &geometric_pixels(projection, region),
        projection.width() as usize,
        projection.height() as usize,
        config,
    )
}

/// The usable pixels: `geometric` and, in the reference, not glare (nor near it), not on a
/// sharp edge, not too dark.
fn reference_usable(
    reference: &[u8],
    geometric: &[bool],
    width: usize,
    height: usize,
    config: &ReferenceMaskConfig,
) -> Vec<bool> {
    let window_extremes = |half: usize, pick_max: bool| -> Vec<u8> {
        // Separable max (or min) filter over a (2 half + 1)^2 window.
        let pick = |a: u8, b: u8| if pick_max { a.max(b) } else { a.min(b) };
        let mut rows = vec![0u8; reference.len()];
        for v in 0..height {
            for u in 0..width {
                let lo = u.saturating_sub(half);
                let hi = (u + half).min(width - 1);
                rows[v * width + u] = reference[v * width + lo..=v * width + hi]
                    .iter()
                    .copied()
                    .reduce(pick)
                    .unwrap_or(0);
            }
        }
        let mut out = vec![0u8; reference.len()];
        for v in 0..height {
            for u in 0..width {
                let lo = v.saturating_sub(half);
                let hi = (v + half).min(height - 1);
                out[v * width + u] = (lo..=hi)
                    .map(|r| rows[r * width + u])
                    .reduce(pick)
                    .unwrap_or(0);
            }
        }
        out
    };
    let near_glare = window_extremes(config.glare_margin_px, true);
    let local_max = window_extremes(config.edge_window_half_px, true);
    let local_min = window_extremes(config.edge_window_half_px, false);
    (0..reference.len())
        .map(|i| {
            geometric[i]
                && near_glare[i] < config.glare_level
                && local_max[i] - local_min[i] <= config.max_edge_range
                && reference[i] >= config.min_level
        })
        .collect()
}

/// Adds to `sums[k]` the sum of I_delta = reference - frame over the `half`-wide window
/// around column `first + k` of one row (the caller keeps the windows inside the row).
fn add_box_row_sums(reference: &[u8], frame: &[u8], half: usize, first: usize, sums: &mut [i32]) {
    let delta = |u: usize| i32::from(reference[u]) - i32::from(frame[u]);
    let mut running: i32 = (first - half..=first + half).map(delta).sum();
    let mut u = first;
    for (k, sum) in sums.iter_mut().enumerate() {
        if k > 0 {
            u += 1;
            running += delta(u + half) - delta(u - half - 1);
        }
        *sum += running;
    }
}

/// `sums[u]` = I_delta(u - 1) + I_delta(u) + I_delta(u + 1) of one row (0 at both ends),
/// with I_delta = reference - frame in `delta` (scratch).
fn horizontal_sums(reference: &[u8], frame: &[u8], delta: &mut [i16], sums: &mut [i16]) {
    for ((d, r), f) in delta.iter_mut().zip(reference).zip(frame) {
        *d = i16::from(*r) - i16::from(*f);
    }
    let n = sums.len();
    if n < 3 {
        sums.iter_mut().for_each(|s| *s = 0);
        return;
    }
    for (s, ((a, b), c)) in sums[1..n - 1]
        .iter_mut()
        .zip(delta.iter().zip(&delta[1..]).zip(&delta[2..]))
    {
        *s = a + b + c;
    }
    sums[0] = 0;
    sums[n - 1] = 0;
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::depth_table::{BrightnessScaling, ball_indentation_mm};
    use crate::dome::AnalyticDome;
    use crate::surface::rtac_nominal_camera_from_sensor;
    use crate::test_support::rtac_intrinsics;
    use nalgebra::Point3;

    #[test]
    fn reconstructs_a_rendered_ball_press_and_resets_between_frames() {
        let cam = rtac_intrinsics();
        let pose = rtac_nominal_camera_from_sensor();
        let dome = DomeSurface::Analytic(AnalyticDome::rtac_default());
        let projection = SurfaceProjection::compute(&cam, &pose, &dome);
        let table = DepthTable::linear(0.01, 6.0);
        let reference = vec![180u8; 640 * 480];
        let reconstructor =
            Reconstructor::from_projection(&projection, None, &table, 2.0, &reference).unwrap();
        let contact = Point3::new(0.0, 0.0, 21.1);
        let centre = contact + nalgebra::Vector3::z() * (4.0 - 0.6);
        let truth = ball_indentation_mm(&projection, &centre, 4.0);
        let frame: Vec<u8> = truth
            .iter()
            .map(|d| (180.0 - d / 0.01).round().clamp(0.0, 255.0) as u8)
            .collect();
        let mut buffers = reconstructor.new_buffers();
        let summary = reconstructor
            .reconstruct_into(&frame, &mut buffers)
            .unwrap();
        // The ray through the ball's lowest point is (nearly) the optical axis: 0.6 mm deep.
        assert!(
            (summary.deformation_depth_mm - 0.6).abs() < 0.02,
            "{summary:?}"
        );
        assert!((summary.force_n - 2.0 * summary.deformation_depth_mm).abs() < 1e-6);
        // Contact patch radius sqrt(2 R d) ~ 2.1 mm over a curved dome: ~14 mm^2 (the cut at
        // 0.06 mm makes it a bit smaller).
        assert!(
            summary.contact_area_mm2 > 8.0 && summary.contact_area_mm2 < 16.0,
            "{summary:?}"
        );
        let centroid = summary.contact_centroid_sensor_mm;
        assert!(
            centroid[0].abs() < 0.05 && centroid[1].abs() < 0.05,
            "{centroid:?}"
        );
        let mut worst = 0.0_f32;
        for &i in &buffers.contact_pixels {
            let i = i as usize;
            worst = worst.max((buffers.depth_mm[i] - truth[i]).abs());
            // Deformed points lie on the ball.
            let p = buffers.points_sensor_mm[i];
            let r = ((p[0] as f64 - centre.x).powi(2)
                + (p[1] as f64 - centre.y).powi(2)
                + (p[2] as f64 - centre.z).powi(2))
            .sqrt();
            assert!((r - 4.0).abs() < 0.05, "pixel {i}: {r}");
        }
        assert!(worst < 0.03, "worst depth error {worst}");
        // Normal at the bottom of the indentation points along the ball's (inward) surface:
        // still +z-ish on the axis.
        let axis_pixel = (cam.cy.round() as usize) * 640 + cam.cx.round() as usize;
        assert!(buffers.normals_sensor[axis_pixel][2] > 0.99);
        // The next, contact-free frame restores the reference state everywhere.
        let summary = reconstructor
            .reconstruct_into(&reference, &mut buffers)
            .unwrap();
        assert_eq!(summary.contact_pixels, 0);
        let fresh = reconstructor.new_buffers();
        for i in 0..640 * 480 {
            let same = |a: f32, b: f32| a == b || (a.is_nan() && b.is_nan());
            assert!(same(buffers.depth_mm[i], fresh.depth_mm[i]));
            assert!(
                (0..3).all(|k| same(buffers.points_sensor_mm[i][k], fresh.points_sensor_mm[i][k]))
            );
            assert!((0..3).all(|k| same(buffers.normals_sensor[i][k], fresh.normals_sensor[i][k])));
        }
        assert!(
            reconstructor
                .reconstruct_into(&frame[1..], &mut buffers)
                .is_err()
        );
    }

    #[test]
    fn depth_buffers_give_the_full_buffers_summary_and_depth_and_reset() {
        let cam = rtac_intrinsics();
        let projection = SurfaceProjection::compute(
            &cam,
            &rtac_nominal_camera_from_sensor(),
            &DomeSurface::Analytic(AnalyticDome::rtac_default()),
        );
        let reference = vec![180u8; 640 * 480];
        let reconstructor = Reconstructor::from_projection(
            &projection,
            None,
            &DepthTable::linear(0.01, 6.0),
            2.0,
            &reference,
        )
        .unwrap();
        let centre = Point3::new(0.3, -0.2, 21.1) + nalgebra::Vector3::z() * (4.0 - 0.8);
        let frame: Vec<u8> = ball_indentation_mm(&projection, &centre, 4.0)
            .iter()
            .map(|d| (180.0 - d / 0.01).round().clamp(0.0, 255.0) as u8)
            .collect();
        let mut full = reconstructor.new_buffers();
        let mut depth_only = reconstructor.new_depth_buffers();
        assert!(full.has_surface() && !depth_only.has_surface());
        for image in [&frame, &reference, &frame, &reference] {
            let expected = reconstructor.reconstruct_into(image, &mut full).unwrap();
            let got = reconstructor
                .reconstruct_into(image, &mut depth_only)
                .unwrap();
            assert_eq!(format!("{got:?}"), format!("{expected:?}"));
            assert!(
                full.depth_mm
                    .iter()
                    .zip(&depth_only.depth_mm)
                    .all(|(a, b)| a == b || (a.is_nan() && b.is_nan()))
            );
        }
        assert!(depth_only.normals_sensor.is_empty() && depth_only.points_sensor_mm.is_empty());
    }

    #[test]
    fn brightness_scaling_and_blur_correction_match_their_definitions() {
        let cam = rtac_intrinsics();
        let pose = rtac_nominal_camera_from_sensor();
        let dome = DomeSurface::Analytic(AnalyticDome::rtac_default());
        let projection = SurfaceProjection::compute(&cam, &pose, &dome);
        let table = DepthTable {
            brightness: BrightnessScaling {
                exponent: 1.0,
                reference_level: 180.0,
            },
            blur_correction: 1.2,
            ..DepthTable::linear(0.01, 6.0)
        };
        // A reference that darkens to the right, and a press.
        let reference: Vec<u8> = (0..640 * 480)
            .map(|i| (120 + (640 - i % 640) / 8) as u8)
            .collect();
        let reconstructor =
            Reconstructor::from_projection(&projection, None, &table, 1.0, &reference).unwrap();
        let centre = Point3::new(2.0, 1.0, 21.1) + nalgebra::Vector3::z() * (4.0 - 0.6);
        let truth = ball_indentation_mm(&projection, &centre, 4.0);
        let frame: Vec<u8> = truth
            .iter()
            .zip(&reference)
            .map(|(d, r)| (f32::from(*r) * (1.0 - d * 0.4)).round() as u8)
            .collect();
        let (buffers, summary) = reconstructor.reconstruct(&frame).unwrap();
        assert!(summary.contact_pixels > 500);
        let mean = |i: usize, half: usize, values: &dyn Fn(usize) -> f32| {
            let (u, v) = (i % 640, i / 640);
            let mut sum = 0.0;
            for y in v - half..=v + half {
                for x in u - half..=u + half {
                    sum += values(y * 640 + x);
                }
            }
            sum / ((2 * half + 1) * (2 * half + 1)) as f32
        };
        let delta = |j: usize| f32::from(reference[j]) - f32::from(frame[j]);
        let level = |j: usize| f32::from(reference[j]);
        for &pixel in &buffers.contact_pixels {
            let i = pixel as usize;
            let m3 = mean(i, 1, &delta);
            let corrected = m3 + 1.2 * (mean(i, 2, &delta) - mean(i, 4, &delta));
            let expected = table.depth_for_scaled_delta(corrected * 180.0 / mean(i, 1, &level));
            // The lookup is by the sum of nine, rounded: 1/18 grey level, 0.01 mm per level.
            assert!(
                (buffers.depth_mm[i] - expected).abs() < 0.0012,
                "pixel {i}: {} vs {expected}",
                buffers.depth_mm[i]
            );
        }
    }
}
