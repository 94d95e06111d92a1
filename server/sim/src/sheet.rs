//! What the sheet does under the fingertips: drag or slip, buckle, pinch, lift.
//!
//! A quasi-static model of the paper's problem statement, not a cloth simulation. The
//! thumb and the fingers form two sides that press the sheet onto the terrain and slide
//! towards each other. A side drags the sheet along when the static friction its domes get
//! on the sheet beats the sheet's friction on the terrain under them plus the sheet's
//! buckling resistance:
//!
//! `sum over the side's touching domes of (mu_tip - mu_terrain) * F_n >= F_buckle`
//!
//! with `F_n` the dome's normal force (linear in its indentation, as the tactile pipeline
//! assumes) and `F_buckle` the Euler load of the bonded layers (bending stiffness times the
//! cube of the layer count). Otherwise the side's domes slide over the sheet: slip, which
//! their cameras see as the sheet's texture moving (see `slip.rs`). The sheet between the
//! sides is compressed by what the sides drag towards each other; when thumb and a finger
//! meet with enough compression the sheet has buckled into the gap and is pinched; a pinched
//! sheet rises with the hand while the thumb and a finger keep squeezing it.

use nalgebra::{Point3, Vector2, Vector3};
use pptac_devices::Finger;

use crate::material::SheetSpec;

/// Normal force of a dome per mm of indentation, N/mm (the tactile pipeline's default).
pub const DOME_STIFFNESS_N_PER_MM: f64 = 1.0;

/// Sheet compression the gap between thumb and finger needs to hold a fold, m.
pub const PINCH_COMPRESSION_M: f64 = 0.008;

/// Width of the sheet strip a side drags (about a dome's contact row), mm.
const DRAGGED_WIDTH_MM: f64 = 30.0;

/// Free length of the sheet between the sides at the start of closing, mm.
const FREE_LENGTH_MM: f64 = 60.0;

/// What one physics step of the sheet needs from the world.
#[derive(Debug, Clone, Copy)]
pub struct SheetStep<'a> {
    /// Dome centres at the previous step, world, m (`Finger::ALL` order).
    pub previous_centres_m: &'a [Point3<f64>; 4],
    /// Dome centres now, world, m.
    pub centres_m: &'a [Point3<f64>; 4],
    /// Each dome's indentation into the sheet/terrain now, mm.
    pub indentation_mm: &'a [f64; 4],
    /// Dome radius, m.
    pub dome_radius_m: f64,
    /// Height of the sheet's surface between the sides, m.
    pub surface_z_m: f64,
    /// Step, s.
    pub dt_s: f64,
}

/// Sheet state in one physics step.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct SheetState {
    /// Whether each dome (`Finger::ALL` order) drags the sheet along now.
    pub gripping: [bool; 4],
    /// Velocity of the sheet relative to each dome, world x-y, m/s (0 while it grips or does
    /// not touch).
    pub slip_velocity_world_m_s: [[f64; 2]; 4],
    /// How far each dome has dragged the sheet since the sheet was laid, world x-y, m.
    pub dragged_m: [[f64; 2]; 4],
    /// Compression of the sheet between thumb and fingers, m.
    pub compression_m: f64,
    /// Whether the sheet is folded between the thumb and a finger.
    pub pinched: bool,
    /// Height of the sheet's lowest held point above where it was pinched, m.
    pub lifted_m: f64,
    /// Buckling resistance of the sheet, N.
    pub buckling_resistance_n: f64,
    /// Which finger holds the fold with the thumb.
    pub pinching_finger: Option<Finger>,
    /// Height of the thumb's dome centre when the fold was pinched, m.
    pinch_height_m: f64,
}

impl SheetState {
    /// A flat sheet, nothing touching it.
    pub fn new(sheet: &SheetSpec) -> Self {
        Self {
            gripping: [false; 4],
            slip_velocity_world_m_s: [[0.0; 2]; 4],
            dragged_m: [[0.0; 2]; 4],
            compression_m: 0.0,
            pinched: false,
            lifted_m: 0.0,
            buckling_resistance_n: buckling_resistance_n(sheet),
            pinching_finger: None,
            pinch_height_m: 0.0,
        }
    }

    /// Advances by one physics step.
    pub fn step(&mut self, sheet: &SheetSpec, input: &SheetStep<'_>) {
        let SheetStep {
            previous_centres_m,
            centres_m,
            indentation_mm,
            dome_radius_m,
            surface_z_m,
            dt_s,
        } = *input;
        let friction = sheet.friction();
        let velocity: [Vector2<f64>; 4] = std::array::from_fn(|f| {
            (centres_m[f].coords.xy() - previous_centres_m[f].coords.xy()) / dt_s
        });
        if self.pinched {
            self.step_pinched(centres_m, dome_radius_m, sheet);
            self.slip_velocity_world_m_s = [[0.0; 2]; 4];
            return;
        }
        let touching = indentation_mm.map(|d| d > 0.0);
        let grip_margin = (friction.fingertip - friction.terrain).max(0.0);
        let side_capacity = |members: &[Finger]| -> f64 {
            members
                .iter()
                .filter(|f| touching[f.index()])
                .map(|f| grip_margin * DOME_STIFFNESS_N_PER_MM * indentation_mm[f.index()])
                .sum()
        };
        let thumb_side = [Finger::Thumb];
        let finger_side = [Finger::Index, Finger::Middle, Finger::Ring];
        let drags = [
            (side_capacity(&thumb_side), &thumb_side[..]),
            (side_capacity(&finger_side), &finger_side[..]),
        ];
        for (capacity, members) in drags {
            let drags_sheet = capacity >= self.buckling_resistance_n && capacity > 0.0;
            for finger in members {
                let f = finger.index();
                self.gripping[f] = touching[f] && drags_sheet;
                if self.gripping[f] {
                    let moved = velocity[f] * dt_s;
                    self.dragged_m[f][0] += moved.x;
                    self.dragged_m[f][1] += moved.y;
                    self.slip_velocity_world_m_s[f] = [0.0; 2];
                } else if touching[f] {
                    // The dome slides over a sheet that stays put: relative to the dome the
                    // sheet moves backwards.
                    self.slip_velocity_world_m_s[f] = [-velocity[f].x, -velocity[f].y];
                } else {
                    self.slip_velocity_world_m_s[f] = [0.0; 2];
                }
            }
        }
        self.compression_m = self.compression(centres_m);
        let thumb = centres_m[Finger::Thumb.index()];
        let gap = 2.0 * dome_radius_m + 2.0 * sheet.thickness_m() + 0.004;
        // The buckled sheet rises between the sides, (2 / pi) sqrt(L c) high for a strip of
        // free length L compressed by c: domes closing on each other within that height catch
        // the fold even after leaving the table.
        let fold_height_m =
            2.0 / std::f64::consts::PI * (FREE_LENGTH_MM * 1e-3 * self.compression_m).sqrt();
        let near_fold =
            |centre: &Point3<f64>| centre.z - dome_radius_m < surface_z_m + fold_height_m;
        if self.compression_m >= PINCH_COMPRESSION_M
            && near_fold(&thumb)
            && let Some(finger) = finger_side.iter().copied().find(|f| {
                (centres_m[f.index()] - thumb).norm() < gap && near_fold(&centres_m[f.index()])
            })
        {
            self.pinched = true;
            self.pinching_finger = Some(finger);
            self.pinch_height_m = thumb.z;
        }
    }

    /// Sheet drawn towards the gap: what the sides dragged towards each other along the
    /// thumb-to-fingers line.
    fn compression(&self, centres_m: &[Point3<f64>; 4]) -> f64 {
        let thumb = centres_m[Finger::Thumb.index()].coords.xy();
        let fingers: Vector2<f64> = [Finger::Index, Finger::Middle, Finger::Ring]
            .iter()
            .map(|f| centres_m[f.index()].coords.xy())
            .sum::<Vector2<f64>>()
            / 3.0;
        let Some(towards_fingers) = (fingers - thumb).try_normalize(1e-9) else {
            return self.compression_m;
        };
        let dragged = |f: Finger| Vector2::from(self.dragged_m[f.index()]);
        let thumb_side = dragged(Finger::Thumb).dot(&towards_fingers);
        let finger_side = [Finger::Index, Finger::Middle, Finger::Ring]
            .iter()
            .map(|&f| -dragged(f).dot(&towards_fingers))
            .fold(0.0, f64::max);
        (thumb_side.max(0.0) + finger_side.max(0.0)).max(self.compression_m)
    }

    fn step_pinched(
        &mut self,
        centres_m: &[Point3<f64>; 4],
        dome_radius_m: f64,
        sheet: &SheetSpec,
    ) {
        let Some(finger) = self.pinching_finger else {
            self.pinched = false;
            return;
        };
        let thumb = centres_m[Finger::Thumb.index()];
        let distance = (centres_m[finger.index()] - thumb).norm();
        // The fold stays held while the thumb and the finger squeeze it: their domes closer
        // than two radii plus the folded sheet and a millimetre of slack.
        let holding = distance < 2.0 * dome_radius_m + 2.0 * sheet.thickness_m() + 0.001;
        if holding {
            self.lifted_m = (thumb.z - self.pinch_height_m).max(0.0);
        } else {
            self.pinched = false;
            self.pinching_finger = None;
            self.lifted_m = 0.0;
        }
    }

    /// Indentation of a dome point (world, m) by the fold held between thumb and finger, mm:
    /// the two domes press each other through the sheet across the plane half-way between
    /// their centres. `0` for domes that hold nothing.
    pub fn fold_indentation_mm(
        &self,
        sensor: Finger,
        point_world_m: &Point3<f64>,
        centres_m: &[Point3<f64>; 4],
        sheet: &SheetSpec,
    ) -> f64 {
        self.fold_plane(sensor, centres_m, sheet)
            .map_or(0.0, |(normal, offset_m)| {
                ((point_world_m.coords.dot(&normal) + offset_m) * 1e3).max(0.0)
            })
    }

    /// The fold's pressing half-space for `sensor`'s dome: world points q with
    /// `normal · q + offset_m > 0` (the normal from the dome towards the other one, unit;
    /// offset in m); `None` for domes that hold nothing.
    pub fn fold_plane(
        &self,
        sensor: Finger,
        centres_m: &[Point3<f64>; 4],
        sheet: &SheetSpec,
    ) -> Option<(Vector3<f64>, f64)> {
        let finger = self.pinching_finger.filter(|_| self.pinched)?;
        let other = match sensor {
            Finger::Thumb => finger,
            s if s == finger => Finger::Thumb,
            _ => return None,
        };
        let own = centres_m[sensor.index()];
        let towards: Vector3<f64> = centres_m[other.index()] - own;
        let normal = towards.try_normalize(1e-9)?;
        let middle = own + towards * 0.5;
        // The folded sheet's two layers share the gap: each side has one sheet thickness.
        Some((normal, sheet.thickness_m() - middle.coords.dot(&normal)))
    }
}

/// Euler buckling load of the bonded sheet strip a side pushes, N: `pi^2 D w / (K L)^2`,
/// clamped at both sides (K = 0.5), `D` the bending stiffness per width of the bonded layers
/// (one layer's times the cube of the layer count).
pub fn buckling_resistance_n(sheet: &SheetSpec) -> f64 {
    let layers = f64::from(sheet.layers);
    let stiffness_n_mm = sheet.material.properties().bending_stiffness_n_mm * layers.powi(3);
    let effective_length_mm = 0.5 * FREE_LENGTH_MM;
    std::f64::consts::PI.powi(2) * stiffness_n_mm * DRAGGED_WIDTH_MM
        / (effective_length_mm * effective_length_mm)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::material::Material;

    fn sheet(material: Material, layers: u32) -> SheetSpec {
        SheetSpec {
            material,
            layers,
            ..SheetSpec::default()
        }
    }

    fn closing_step(
        state: &mut SheetState,
        spec: &SheetSpec,
        depth_mm: f64,
        t: f64,
    ) -> [Point3<f64>; 4] {
        // Thumb at x = -0.04 moving +x, fingers at x = +0.04 moving -x, 5 mm/s each side.
        let at = |t: f64| -> [Point3<f64>; 4] {
            let s = 0.005 * t;
            [
                Point3::new(-0.04 + s, 0.0, 0.014),
                Point3::new(0.04 - s, 0.02, 0.014),
                Point3::new(0.04 - s, 0.0, 0.014),
                Point3::new(0.04 - s, -0.02, 0.014),
            ]
        };
        let dt = 0.002;
        state.step(
            spec,
            &SheetStep {
                previous_centres_m: &at(t),
                centres_m: &at(t + dt),
                indentation_mm: &[depth_mm; 4],
                dome_radius_m: 0.0151,
                surface_z_m: 0.0,
                dt_s: dt,
            },
        );
        at(t + dt)
    }

    #[test]
    fn paper_is_dragged_and_seven_bonded_layers_slip() {
        let one = sheet(Material::Paper, 1);
        let mut state = SheetState::new(&one);
        closing_step(&mut state, &one, 1.5, 0.0);
        assert!(state.gripping.iter().all(|&g| g), "{state:?}");
        let seven = sheet(Material::Paper, 7);
        let mut state = SheetState::new(&seven);
        closing_step(&mut state, &seven, 1.5, 0.0);
        assert!(state.gripping.iter().all(|&g| !g));
        // Sliding over it: the sheet moves backwards relative to the thumb (-x).
        assert!(state.slip_velocity_world_m_s[0][0] < -0.004);
        assert!(buckling_resistance_n(&seven) > 100.0 * buckling_resistance_n(&one));
    }

    #[test]
    fn drawn_friction_decides_whether_a_side_drags() {
        // Paper dragged at 1.5 mm with its own friction; the same sheet with a dome friction
        // only a little above its terrain friction slips.
        let drawn = SheetSpec {
            friction_fingertip: Some(0.36),
            ..sheet(Material::Paper, 1)
        };
        let mut state = SheetState::new(&drawn);
        closing_step(&mut state, &drawn, 1.5, 0.0);
        assert!(state.gripping.iter().all(|&g| !g), "{state:?}");
    }

    #[test]
    fn dragging_sides_compress_the_sheet_until_thumb_and_finger_pinch_it() {
        let spec = sheet(Material::Paper, 1);
        let mut state = SheetState::new(&spec);
        let mut t = 0.0;
        while !state.pinched && t < 6.0 {
            closing_step(&mut state, &spec, 1.5, t);
            t += 0.002;
        }
        assert!(state.pinched, "{state:?}");
        assert_eq!(state.pinching_finger, Some(Finger::Middle));
        assert!(state.compression_m >= PINCH_COMPRESSION_M);
    }

    #[test]
    fn a_slipping_pinch_meets_above_a_flat_sheet_and_holds_nothing() {
        let spec = sheet(Material::KraftPaper, 7);
        let mut state = SheetState::new(&spec);
        let mut t = 0.0;
        while t < 6.0 {
            closing_step(&mut state, &spec, 1.5, t);
            t += 0.002;
        }
        assert!(!state.pinched);
        assert!(state.compression_m < 1e-9);
    }
}
