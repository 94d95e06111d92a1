//! The visual signature of slip: a sheet's surface relief under a pressed dome (the dataset
//! rendered from it is [`crate::slip_dataset`]).
//!
//! Every sheet has a fine relief (per material: paper fibres, the sharp creases of a plastic
//! bag, cloth weave, coarse kraft fibres; amplitudes of a few hundredths to tenths of a mm) that
//! adds to the indentation where the sheet presses into the dome. The relief lives in sheet
//! coordinates; [`SheetSlip`] holds, per fingertip, how far the sheet has moved relative to the
//! dome (`offset_mm`, in the sensor's x-y plane) and how fast (`velocity_mm_s`). While the sheet
//! holds, the offset stays put and so does the pattern in the image; while it slips, the pattern
//! translates, is smeared over the exposure, and wrinkles build up across the slip direction
//! (faster for materials with a high wrinkle tendency) and relax once the slip stops.
//!
//! Who sets the velocity: the grasp physics (when the tangential load exceeds friction) or the
//! `slip_mm_s` fault of [`crate::SimFaults`]; [`crate::SimCamera`] integrates the offset from
//! the velocity and the frame times, so the pattern's motion follows the lab clock.

use nalgebra::Point3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::material::Material;

/// Relative speed (mm/s) above which a sheet counts as slipping.
pub const SLIP_SPEED_THRESHOLD_MM_S: f64 = 0.5;
/// Exposure time of the R-Tac camera, s: a slipping pattern is smeared over it.
pub const EXPOSURE_S: f64 = 0.006;
/// Side of the relief's periodic tile, mm (longer than any contact patch).
const TILE_MM: f64 = 51.2;
/// Relief samples per tile side (0.2 mm apart).
const TILE_SAMPLES: usize = 256;
const _: () = assert!(TILE_SAMPLES.is_power_of_two());

/// `value.floor()` for the sheet coordinates the relief is sampled at (|value| < 2^52),
/// without the library call the baseline x86-64 target makes of it.
fn floor(value: f64) -> f64 {
    let truncated = value as i64 as f64;
    if truncated > value {
        truncated - 1.0
    } else {
        truncated
    }
}

/// Slip state of the sheet under one fingertip.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct SheetSlip {
    /// Displacement of the sheet relative to the dome since contact, sensor x-y plane, mm.
    pub offset_mm: [f64; 2],
    /// Velocity of the sheet relative to the dome, sensor x-y plane, mm/s (0 while it holds).
    pub velocity_mm_s: [f64; 2],
    /// Development of slip wrinkles, 0 (none) ..= 1 (fully formed).
    pub wrinkle: f64,
    /// Unit direction (sensor x-y) of the slip that formed the wrinkles; they run across it.
    pub wrinkle_direction: [f64; 2],
}

impl SheetSlip {
    /// Relative speed, mm/s.
    pub fn speed_mm_s(&self) -> f64 {
        self.velocity_mm_s[0].hypot(self.velocity_mm_s[1])
    }

    /// Whether the sheet is moving relative to the dome now.
    pub fn is_slipping(&self) -> bool {
        self.speed_mm_s() > SLIP_SPEED_THRESHOLD_MM_S
    }

    /// Advances by `dt_s` seconds on `material`: moves the offset by the velocity, grows the
    /// wrinkles with the distance slipped (within ~0.6 mm for a plastic bag, ~1.3 mm for
    /// kraft paper) and relaxes them (time constant 0.3 s) while the sheet holds.
    pub fn advance(&mut self, dt_s: f64, material: Material) {
        if !(dt_s.is_finite() && dt_s > 0.0) {
            return;
        }
        let speed = self.speed_mm_s();
        if self.is_slipping() {
            for axis in 0..2 {
                self.offset_mm[axis] += self.velocity_mm_s[axis] * dt_s;
            }
            let tendency = material.properties().wrinkle_tendency;
            let build_mm = 0.6 / tendency.max(0.05).sqrt();
            let grown = 1.0 - (-speed * dt_s / build_mm).exp();
            self.wrinkle += (0.5 + 0.5 * tendency - self.wrinkle).max(0.0) * grown;
            self.wrinkle_direction = [self.velocity_mm_s[0] / speed, self.velocity_mm_s[1] / speed];
        } else {
            self.wrinkle *= (-dt_s / 0.3).exp();
        }
    }

    /// The contact was lost: the sheet lies flat again and a new contact starts at rest.
    pub fn release(&mut self) {
        *self = Self {
            offset_mm: self.offset_mm,
            ..Self::default()
        };
    }
}

/// The relief of one sheet: a periodic height tile plus the slip wrinkles' parameters.
#[derive(Debug, Clone)]
pub struct SheetTexture {
    material: Material,
    tile_mm: Vec<f32>,
    wrinkle_amplitude_mm: f64,
    wrinkle_wavelength_mm: f64,
    wrinkle_sharpness: i32,
    wrinkle_phase: f64,
}

/// Per-material relief: (component count, wavelength range mm, total amplitude mm, ridge-like).
fn relief_spectrum(material: Material) -> (usize, [f64; 2], f64, bool) {
    match material {
        Material::Paper => (24, [1.0, 3.0], 0.06, false),
        Material::PlasticBag => (6, [3.0, 9.0], 0.18, true),
        Material::Cloth => (0, [1.6, 2.2], 0.1, false),
        Material::KraftPaper => (18, [1.5, 5.0], 0.12, false),
    }
}

impl SheetTexture {
    /// The relief of a sheet of `material`, drawn from `seed`.
    pub fn new(material: Material, seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x7E87_u64);
        let (count, wavelength_mm, amplitude_mm, ridged) = relief_spectrum(material);
        // Components on the tile's periodic lattice, so that the tile repeats seamlessly.
        let mut components: Vec<([f64; 2], f64, f64)> = Vec::new();
        if material == Material::Cloth {
            let period = rng.random_range(wavelength_mm[0]..wavelength_mm[1]);
            let cycles = (TILE_MM / period).round();
            let angle: f64 = rng.random_range(0.0..std::f64::consts::PI);
            let (sin, cos) = angle.sin_cos();
            // Warp and weft: two orthogonal gratings, each snapped to the lattice.
            for (kx, ky) in [(cos, sin), (-sin, cos)] {
                let k = [(kx * cycles).round(), (ky * cycles).round()];
                components.push((k, 0.5, rng.random_range(0.0..std::f64::consts::TAU)));
            }
        } else {
            for _ in 0..count {
                let wavelength = rng.random_range(wavelength_mm[0]..wavelength_mm[1]);
                let angle: f64 = rng.random_range(0.0..std::f64::consts::PI);
                let cycles = TILE_MM / wavelength;
                let k = [
                    (angle.cos() * cycles).round(),
                    (angle.sin() * cycles).round(),
                ];
                let weight = rng.random_range(0.3..1.0);
                components.push((k, weight, rng.random_range(0.0..std::f64::consts::TAU)));
            }
        }
        let weight_sum: f64 = components.iter().map(|c| c.1).sum::<f64>().max(1e-9);
        let mut tile_mm = vec![0f32; TILE_SAMPLES * TILE_SAMPLES];
        for (row, chunk) in tile_mm.chunks_mut(TILE_SAMPLES).enumerate() {
            let v = row as f64 / TILE_SAMPLES as f64;
            for (column, value) in chunk.iter_mut().enumerate() {
                let u = column as f64 / TILE_SAMPLES as f64;
                let mut height = 0.0;
                for &(k, weight, phase) in &components {
                    let wave = (std::f64::consts::TAU * (k[0] * u + k[1] * v) + phase).sin();
                    // Creases: sharp crests, flat troughs.
                    let shaped = if ridged {
                        1.0 - 2.0 * wave.abs().sqrt()
                    } else {
                        wave
                    };
                    height += weight * shaped;
                }
                *value = (amplitude_mm * height / weight_sum.sqrt()) as f32;
            }
        }
        let tendency = material.properties().wrinkle_tendency;
        Self {
            material,
            tile_mm,
            wrinkle_amplitude_mm: 0.15 + 0.3 * tendency,
            wrinkle_wavelength_mm: rng.random_range(2.5..4.5),
            wrinkle_sharpness: if tendency > 0.5 { 4 } else { 2 },
            wrinkle_phase: rng.random_range(0.0..std::f64::consts::TAU),
        }
    }

    /// The material this relief belongs to.
    pub fn material(&self) -> Material {
        self.material
    }

    /// Height of the sheet's own relief at sheet coordinates `sheet_mm`, mm (periodic,
    /// bilinear between samples 0.2 mm apart).
    pub fn relief_mm(&self, sheet_mm: [f64; 2]) -> f64 {
        let scale = TILE_SAMPLES as f64 / TILE_MM;
        let (x, y) = (sheet_mm[0] * scale, sheet_mm[1] * scale);
        let (x0, y0) = (floor(x), floor(y));
        let (fx, fy) = ((x - x0) as f32, (y - y0) as f32);
        // The tile's side is a power of two: the euclidean remainder is the low bits.
        let wrap = |value: f64| (value as i64 & (TILE_SAMPLES as i64 - 1)) as usize;
        let (c0, r0) = (wrap(x0), wrap(y0));
        let (c1, r1) = ((c0 + 1) % TILE_SAMPLES, (r0 + 1) % TILE_SAMPLES);
        let at = |row: usize, column: usize| self.tile_mm[row * TILE_SAMPLES + column];
        let top = at(r0, c0) + (at(r0, c1) - at(r0, c0)) * fx;
        let bottom = at(r1, c0) + (at(r1, c1) - at(r1, c0)) * fx;
        f64::from(top + (bottom - top) * fy)
    }

    /// Height of the slip wrinkles at sheet coordinates `sheet_mm`, mm: crests across the slip
    /// direction, broken into finite lengths, scaled by the wrinkles' development.
    pub fn wrinkle_mm(&self, sheet_mm: [f64; 2], slip: &SheetSlip) -> f64 {
        if slip.wrinkle <= 1e-4 {
            return 0.0;
        }
        let [dx, dy] = slip.wrinkle_direction;
        let along = sheet_mm[0] * dx + sheet_mm[1] * dy;
        let across = -sheet_mm[0] * dy + sheet_mm[1] * dx;
        let crest = (std::f64::consts::PI * along / self.wrinkle_wavelength_mm
            + self.wrinkle_phase)
            .cos()
            .abs()
            .powi(self.wrinkle_sharpness);
        let length = 0.6
            + 0.4
                * (std::f64::consts::TAU * across / (3.0 * self.wrinkle_wavelength_mm)
                    + 0.7 * along / self.wrinkle_wavelength_mm)
                    .sin();
        slip.wrinkle * self.wrinkle_amplitude_mm * crest * length
    }

    /// The relief a dome point sees at sensor-plane coordinates `sensor_xy_mm` (mm) under the
    /// slip state `slip`: the sheet's relief and wrinkles at the sheet point now under it,
    /// averaged over the exposure while the sheet moves (motion smear).
    pub fn seen_relief_mm(&self, sensor_xy_mm: [f64; 2], slip: &SheetSlip) -> f64 {
        let sample = |back_s: f64| {
            let sheet = [
                sensor_xy_mm[0] - slip.offset_mm[0] + slip.velocity_mm_s[0] * back_s,
                sensor_xy_mm[1] - slip.offset_mm[1] + slip.velocity_mm_s[1] * back_s,
            ];
            self.relief_mm(sheet) + self.wrinkle_mm(sheet, slip)
        };
        if slip.is_slipping() {
            (sample(0.0) + sample(EXPOSURE_S * 0.5) + sample(EXPOSURE_S)) / 3.0
        } else {
            sample(0.0)
        }
    }

    /// Adds the seen relief to a contact's indentation `base_mm` at a dome point (sensor frame,
    /// mm): only where the sheet presses (`base_mm > 0`), never below zero.
    pub fn textured_indentation_mm(
        &self,
        base_mm: f64,
        point_sensor_mm: &Point3<f64>,
        slip: &SheetSlip,
    ) -> f64 {
        if base_mm <= 0.0 {
            return 0.0;
        }
        (base_mm + self.seen_relief_mm([point_sensor_mm.x, point_sensor_mm.y], slip)).max(0.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    #[test]
    fn holding_keeps_the_pattern_and_slipping_moves_it() {
        let texture = SheetTexture::new(Material::KraftPaper, 3);
        let mut slip = SheetSlip::default();
        let point = [1.3, -2.1];
        let before = texture.seen_relief_mm(point, &slip);
        slip.advance(0.1, Material::KraftPaper);
        assert_eq!(texture.seen_relief_mm(point, &slip), before);
        slip.velocity_mm_s = [40.0, 0.0];
        slip.advance(0.05, Material::KraftPaper);
        assert!((slip.offset_mm[0] - 2.0).abs() < 1e-9);
        assert!(slip.wrinkle > 0.0);
        // The pattern moved with the sheet: what was at x - 2 mm is now at x.
        let moved = SheetSlip {
            velocity_mm_s: [0.0, 0.0],
            wrinkle: 0.0,
            ..slip
        };
        let shifted = texture.seen_relief_mm([point[0] + 2.0, point[1]], &moved);
        assert!((shifted - before).abs() < 1e-6, "{shifted} vs {before}");
        slip.velocity_mm_s = [0.0, 0.0];
        let wrinkle = slip.wrinkle;
        slip.advance(1.0, Material::KraftPaper);
        assert!(slip.wrinkle < wrinkle * 0.1);
    }

    #[test]
    fn relief_is_periodic_and_of_its_materials_size() {
        for material in Material::ALL {
            let texture = SheetTexture::new(material, 11);
            let a = texture.relief_mm([3.7, 8.1]);
            let b = texture.relief_mm([3.7 + TILE_MM, 8.1 - TILE_MM]);
            assert!((a - b).abs() < 1e-5);
            let peak = texture.tile_mm.iter().fold(0f32, |m, v| m.max(v.abs()));
            assert!(peak > 0.02 && peak < 0.6, "{material:?}: {peak}");
        }
    }
}
