//! The live tactile pipeline: frames in, deformation depth, force and contact out.

use pptac_devices::TactileFrame;

/// Indentation above which a fingertip counts as in contact, mm.
pub const CONTACT_THRESHOLD_MM: f64 = 0.15;
/// Side of the blocks averaged before taking the maximum, pixels: a robust maximum that a
/// single noisy pixel cannot set.
const BLOCK_PX: usize = 4;

/// One sensor's reading at one frame.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct TactileEstimate {
    /// Deformation depth d_tac, mm.
    pub deformation_depth_mm: f64,
    /// Contact force, N.
    pub force_n: f64,
    /// Whether d_tac exceeds the contact threshold.
    pub contact: bool,
    /// Area indented by more than the contact threshold, mm^2.
    pub contact_area_mm2: f64,
    /// Sequence number of the frame.
    pub frame_sequence: u64,
    /// Capture time of the frame, lab seconds.
    pub captured_at_s: f64,
}

/// Per-sensor state of the pipeline. Until a calibration is loaded it uses the default
/// R-Tac intensity model and takes the first frame as its no-contact reference.
#[derive(Debug, Default)]
pub struct TactilePipeline {
    reference: Option<Vec<u8>>,
    block_delta: Vec<f32>,
}

/// Default sensor model: grey levels lost at full indentation, and the depth scale of
/// the exponential fall-off (the sim's optics use the same figures).
const DEFAULT_CONTRAST_LEVELS: f64 = 90.0;
const DEFAULT_DEPTH_SCALE_MM: f64 = 2.0;
/// Default force coefficient, N per mm of d_tac.
const DEFAULT_FORCE_N_PER_MM: f64 = 1.2;
/// Default area of one pixel on the dome, mm^2 (about 0.1 mm per pixel at the apex).
const DEFAULT_PIXEL_AREA_MM2: f64 = 0.01;

impl TactilePipeline {
    /// Whether a calibration file is in use.
    pub fn calibrated(&self) -> bool {
        false
    }

    /// Processes one frame.
    pub fn process(&mut self, frame: &TactileFrame) -> TactileEstimate {
        let reference = self.reference.get_or_insert_with(|| frame.pixels.to_vec());
        let width = frame.width as usize;
        let height = frame.height as usize;
        if reference.len() != frame.pixels.len() {
            *reference = frame.pixels.to_vec();
        }
        let blocks_x = width / BLOCK_PX;
        let blocks_y = height / BLOCK_PX;
        self.block_delta.clear();
        self.block_delta.resize(blocks_x * blocks_y, 0.0);
        // Every other pixel of every other row: a quarter of the work, and still four
        // samples per block to average the noise down.
        for y in (0..blocks_y * BLOCK_PX).step_by(2) {
            let reference_row = &reference[y * width..][..blocks_x * BLOCK_PX];
            let frame_row = &frame.pixels[y * width..][..blocks_x * BLOCK_PX];
            let blocks = &mut self.block_delta[(y / BLOCK_PX) * blocks_x..][..blocks_x];
            for ((block, reference_px), frame_px) in blocks
                .iter_mut()
                .zip(reference_row.chunks_exact(BLOCK_PX))
                .zip(frame_row.chunks_exact(BLOCK_PX))
            {
                let delta = i32::from(reference_px[0]) - i32::from(frame_px[0])
                    + i32::from(reference_px[2])
                    - i32::from(frame_px[2]);
                *block += delta as f32;
            }
        }
        let scale = 1.0 / (BLOCK_PX * BLOCK_PX / 4) as f32;
        let mut max_delta = 0.0f32;
        let mut contact_blocks = 0usize;
        let contact_delta = intensity_for_depth(CONTACT_THRESHOLD_MM) as f32;
        for value in &mut self.block_delta {
            *value *= scale;
            max_delta = max_delta.max(*value);
            if *value > contact_delta {
                contact_blocks += 1;
            }
        }
        let deformation_depth_mm = depth_for_intensity(f64::from(max_delta));
        let contact = deformation_depth_mm > CONTACT_THRESHOLD_MM;
        TactileEstimate {
            deformation_depth_mm,
            force_n: deformation_depth_mm * DEFAULT_FORCE_N_PER_MM,
            contact,
            contact_area_mm2: (contact_blocks * BLOCK_PX * BLOCK_PX) as f64
                * DEFAULT_PIXEL_AREA_MM2,
            frame_sequence: frame.sequence,
            captured_at_s: frame.captured_at.as_secs_f64(),
        }
    }
}

fn depth_for_intensity(delta_levels: f64) -> f64 {
    let fraction = (delta_levels / DEFAULT_CONTRAST_LEVELS).clamp(0.0, 0.999);
    -DEFAULT_DEPTH_SCALE_MM * (1.0 - fraction).ln()
}

fn intensity_for_depth(depth_mm: f64) -> f64 {
    DEFAULT_CONTRAST_LEVELS * (1.0 - (-depth_mm / DEFAULT_DEPTH_SCALE_MM).exp())
}
