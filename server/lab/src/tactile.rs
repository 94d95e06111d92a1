//! The live tactile pipeline: frames in, depth, normals, d_tac, force and contact out.
//!
//! Each sensor runs a [`Reconstructor`] (calibration crate) built once per sensor model; a
//! frame costs one pass into buffers owned here; a frame that repeats the previous one's
//! image (the sim's idle frames, a replay holding still) costs nothing: its reading is the
//! previous one's, under the new frame's sequence and time. Until a calibration is accepted a sensor runs
//! on its default model (nominal pose and depth table), reported as `calibrated: false`.

use std::sync::Arc;

use image::GrayImage;
use pptac_calibration::{
    AnalyticDome, DepthTable, DomeSurface, FrameSummary, ReconstructError, ReconstructionBuffers,
    Reconstructor, SensorCalibration,
};
use pptac_devices::TactileFrame;

/// One sensor's reading at one frame.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct TactileEstimate {
    /// Deformation depth d_tac, mm.
    pub deformation_depth_mm: f64,
    /// Contact force, N.
    pub force_n: f64,
    /// Whether any pixel is in contact.
    pub contact: bool,
    /// Area in contact, mm^2.
    pub contact_area_mm2: f64,
    /// Sequence number of the frame.
    pub frame_sequence: u64,
    /// Capture time of the frame, lab seconds.
    pub captured_at_s: f64,
}

/// A sensor model ready to run: a reconstructor and where it came from.
pub struct SensorModel {
    /// The per-pixel model.
    pub reconstructor: Reconstructor,
    /// Whether it comes from an accepted calibration (otherwise the default model).
    pub calibrated: bool,
    /// Whether the next frame should become the no-contact reference.
    pub take_reference_from_next_frame: bool,
}

impl SensorModel {
    /// The model of an accepted calibration and the reference it was solved with (~0.1-0.3 s:
    /// build it off the control loop and off the async runtime's threads).
    pub fn from_calibration(
        calibration: &SensorCalibration,
        reference: &GrayImage,
    ) -> Result<Self, ReconstructError> {
        Ok(Self {
            reconstructor: Reconstructor::new(calibration, reference)?,
            calibrated: true,
            take_reference_from_next_frame: false,
        })
    }

    /// The default model of an R-Tac sensor: nominal pose, analytic dome, the given table.
    /// Its reference is the first frame it sees (the hand must not touch anything at start).
    pub fn default_rtac(
        intrinsics: &pptac_calibration::CameraIntrinsics,
        depth_table: &DepthTable,
        force_n_per_mm: f64,
    ) -> Result<Self, ReconstructError> {
        let dome = DomeSurface::Analytic(AnalyticDome::rtac_default());
        let placeholder_reference = vec![0u8; intrinsics.pixel_count()];
        let reconstructor = Reconstructor::from_parts(
            intrinsics,
            &pptac_calibration::rtac_nominal_camera_from_sensor(),
            &dome,
            None,
            depth_table,
            force_n_per_mm,
            &placeholder_reference,
        )?;
        Ok(Self {
            reconstructor,
            calibrated: false,
            take_reference_from_next_frame: true,
        })
    }
}

/// Per-sensor state of the pipeline.
#[derive(Default)]
pub struct TactilePipeline {
    model: Option<SensorModel>,
    buffers: Option<ReconstructionBuffers>,
    last_error: Option<String>,
    /// Counts changes of the no-contact reference (first frame, new model, given reference).
    reference_version: u64,
    /// The image last reconstructed and its reading, while the buffers still hold its maps.
    last: Option<(Arc<[u8]>, TactileEstimate)>,
    /// Reconstructs depth only, without the deformed surface (no normal map).
    depth_only: bool,
}

impl TactilePipeline {
    /// A pipeline running `model` (or nothing, reporting zeros, without one).
    pub fn new(model: Option<SensorModel>) -> Self {
        Self::with_outputs(model, false)
    }

    /// A pipeline running `model` for its readings and depth map only, without the deformed
    /// surface and its normal map ([`Self::normal_map`] is `None`): what a reader of d_tac and
    /// contact needs, such as the experiment runner, for less work per contact pixel.
    pub fn depth_only(model: SensorModel) -> Self {
        Self::with_outputs(Some(model), true)
    }

    fn with_outputs(model: Option<SensorModel>, depth_only: bool) -> Self {
        Self {
            buffers: model
                .as_ref()
                .map(|model| new_buffers(&model.reconstructor, depth_only)),
            model,
            last_error: None,
            reference_version: 0,
            last: None,
            depth_only,
        }
    }

    /// Switches to another model at the next frame (no restart).
    pub fn set_model(&mut self, model: SensorModel) {
        self.buffers = Some(new_buffers(&model.reconstructor, self.depth_only));
        self.model = Some(model);
        self.reference_version += 1;
        self.last = None;
    }

    /// Compares frames with `pixels` from now on instead of taking the next frame as the
    /// no-contact reference (a replayed recording brings the reference the live run used).
    pub fn use_reference(&mut self, pixels: &[u8]) -> Result<(), ReconstructError> {
        if let Some(model) = self.model.as_mut() {
            model.reconstructor.set_reference(pixels)?;
            model.take_reference_from_next_frame = false;
            self.reference_version += 1;
            self.buffers = Some(new_buffers(&model.reconstructor, self.depth_only));
            self.last = None;
        }
        Ok(())
    }

    /// Takes the next frame as the no-contact reference again (a default model only): what
    /// a trial on a restarted world starts from.
    pub fn retake_reference(&mut self) {
        if let Some(model) = self.model.as_mut()
            && !model.calibrated
        {
            model.take_reference_from_next_frame = true;
            self.last = None;
        }
    }

    /// The no-contact reference in use: `(width, height, grey levels)`; `None` before a
    /// default model has seen its first frame.
    pub fn reference(&self) -> Option<(u32, u32, &[u8])> {
        let model = self.model.as_ref()?;
        if model.take_reference_from_next_frame {
            return None;
        }
        let reconstructor = &model.reconstructor;
        Some((
            reconstructor.width(),
            reconstructor.height(),
            reconstructor.reference(),
        ))
    }

    /// Increases whenever the reference changes, so that a reader copies it only then.
    pub fn reference_version(&self) -> u64 {
        self.reference_version
    }

    /// Whether a calibration is in use.
    pub fn calibrated(&self) -> bool {
        self.model.as_ref().is_some_and(|model| model.calibrated)
    }

    /// Per-pixel indentation depth of the last frame, mm (NaN outside the dome).
    pub fn depth_map_mm(&self) -> Option<&[f32]> {
        self.buffers
            .as_ref()
            .map(|buffers| buffers.depth_mm.as_slice())
    }

    /// Per-pixel unit normals of the last frame, sensor frame; `None` without a model or for
    /// a [`Self::depth_only`] pipeline.
    pub fn normal_map(&self) -> Option<&[[f32; 3]]> {
        self.buffers
            .as_ref()
            .filter(|buffers| buffers.has_surface())
            .map(|buffers| buffers.normals_sensor.as_slice())
    }

    /// The last reconstruction error, if the last frame could not be used.
    pub fn last_error(&self) -> Option<&str> {
        self.last_error.as_deref()
    }

    /// Processes one frame.
    pub fn process(&mut self, frame: &TactileFrame) -> TactileEstimate {
        let mut estimate = TactileEstimate {
            frame_sequence: frame.sequence,
            captured_at_s: frame.captured_at.as_secs_f64(),
            ..TactileEstimate::default()
        };
        if let Some((pixels, previous)) = &self.last
            && (Arc::ptr_eq(pixels, &frame.pixels) || pixels[..] == frame.pixels[..])
        {
            return TactileEstimate {
                frame_sequence: estimate.frame_sequence,
                captured_at_s: estimate.captured_at_s,
                ..*previous
            };
        }
        self.last = None;
        let (Some(model), Some(buffers)) = (self.model.as_mut(), self.buffers.as_mut()) else {
            return estimate;
        };
        if model.take_reference_from_next_frame {
            if let Err(error) = model.reconstructor.set_reference(&frame.pixels) {
                self.last_error = Some(error.to_string());
                return estimate;
            }
            model.take_reference_from_next_frame = false;
            self.reference_version += 1;
            // Buffers keep the masks of the reference they were made with.
            *buffers = new_buffers(&model.reconstructor, self.depth_only);
        }
        match model.reconstructor.reconstruct_into(&frame.pixels, buffers) {
            Ok(summary) => {
                self.last_error = None;
                fill(&mut estimate, &summary);
                self.last = Some((frame.pixels.clone(), estimate));
            }
            Err(error) => self.last_error = Some(error.to_string()),
        }
        estimate
    }
}

/// Buffers for `reconstructor`: depth only, or with the deformed surface.
fn new_buffers(reconstructor: &Reconstructor, depth_only: bool) -> ReconstructionBuffers {
    if depth_only {
        reconstructor.new_depth_buffers()
    } else {
        reconstructor.new_buffers()
    }
}

fn fill(estimate: &mut TactileEstimate, summary: &FrameSummary) {
    estimate.deformation_depth_mm = f64::from(summary.deformation_depth_mm);
    estimate.force_n = f64::from(summary.force_n);
    estimate.contact = summary.contact_pixels > 0;
    estimate.contact_area_mm2 = f64::from(summary.contact_area_mm2);
}
