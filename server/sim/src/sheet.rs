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
//!
//! The sheet's weight and its rest shape enter where a real sheet's do: a side drags the half
//! of the sheet on its side over the terrain (`mu_terrain * W / 2` more to pull); a sheet that
//! already rises between the sides (over a book's edge, over a hump) buckles like an
//! imperfect column, at `F_buckle (1 - a0 / a)` for a rise `a0` and the fold's amplitude `a`;
//! with nothing on the other side to hold it, a pushed sheet slides as a whole unless its far
//! half's friction resists the buckling load; and a side that lets go of the sheet lets the
//! fold spring back when the fold's push (the buckling load) beats the friction of the
//! released half, else the limp sheet stays crumpled.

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

/// Standard gravity, m/s^2.
const GRAVITY_M_S2: f64 = 9.81;

/// Where the sheet's rest shape is sampled between the sides, points.
const RISE_SAMPLES: usize = 15;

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
    /// Height of the sheet's surface under each dome's centre, m (`Finger::ALL` order).
    pub surface_z_m: &'a [f64; 4],
    /// How far the resting sheet rises between the sides above the straight line between
    /// where they hold it, m ([`rise_between_m`]; 0 on a plane or a slope).
    pub rise_m: f64,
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
    /// Buckling resistance of the flat sheet, N.
    pub buckling_resistance_n: f64,
    /// Weight of the whole sheet, N.
    pub weight_n: f64,
    /// How far the whole sheet has slid since it was laid, world x-y, m.
    pub slid_m: [f64; 2],
    /// Friction force each dome meets moving over what it touches, N (`Finger::ALL` order):
    /// the dome's friction on a sheet it slides over, or the sheet's resistance to being
    /// dragged, shared by the side's gripping domes; 0 for a dome that touches nothing.
    pub friction_n: [f64; 4],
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
            weight_n: sheet_weight_n(sheet),
            slid_m: [0.0; 2],
            friction_n: [0.0; 4],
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
            rise_m,
            dt_s,
        } = *input;
        let friction = sheet.friction();
        let velocity: [Vector2<f64>; 4] = std::array::from_fn(|f| {
            (centres_m[f].coords.xy() - previous_centres_m[f].coords.xy()) / dt_s
        });
        let normal_n = indentation_mm.map(|d| DOME_STIFFNESS_N_PER_MM * d.max(0.0));
        if self.pinched {
            self.step_pinched(centres_m, dome_radius_m, sheet);
            self.slip_velocity_world_m_s = [[0.0; 2]; 4];
            self.friction_n = [0.0; 4];
            return;
        }
        let touching = indentation_mm.map(|d| d > 0.0);
        let grip_margin = (friction.fingertip - friction.terrain).max(0.0);
        let side_capacity = |members: &[Finger]| -> f64 {
            members
                .iter()
                .filter(|f| touching[f.index()])
                .map(|f| grip_margin * normal_n[f.index()])
                .sum()
        };
        let thumb_side = [Finger::Thumb];
        let finger_side = [Finger::Index, Finger::Middle, Finger::Ring];
        let sides: [&[Finger]; 2] = [&thumb_side, &finger_side];
        let side_touches = sides.map(|members| members.iter().any(|f| touching[f.index()]));
        let buckling_n = self.buckling_resistance_n * imperfection_factor(rise_m);
        // Each side draws the half of the sheet on its side over the terrain.
        let half_weight_friction_n = friction.terrain * 0.5 * self.weight_n;
        for (side, members) in sides.into_iter().enumerate() {
            let capacity = side_capacity(members);
            // With nothing on the other side, the far half's friction is all that holds the
            // sheet against buckling: if it is less, the pushed sheet slides as a whole.
            let slides_whole = !side_touches[1 - side] && half_weight_friction_n < buckling_n;
            let resistance_n = if slides_whole {
                2.0 * half_weight_friction_n
            } else {
                buckling_n + half_weight_friction_n
            };
            let drags_sheet = capacity > 0.0 && capacity >= resistance_n;
            let gripping_normal_n: f64 = members
                .iter()
                .filter(|f| touching[f.index()])
                .map(|f| normal_n[f.index()])
                .sum();
            let mut side_motion = Vector2::zeros();
            for finger in members {
                let f = finger.index();
                self.gripping[f] = touching[f] && drags_sheet;
                if self.gripping[f] {
                    let moved = velocity[f] * dt_s;
                    side_motion += moved * normal_n[f] / gripping_normal_n;
                    if !slides_whole {
                        self.dragged_m[f][0] += moved.x;
                        self.dragged_m[f][1] += moved.y;
                    }
                    self.slip_velocity_world_m_s[f] = [0.0; 2];
                    // The dome pulls the sheet: the terrain's friction under it and its share
                    // of what resists the drag.
                    self.friction_n[f] = friction.terrain * normal_n[f]
                        + resistance_n * normal_n[f] / gripping_normal_n;
                } else if touching[f] {
                    // The dome slides over a sheet that stays put: relative to the dome the
                    // sheet moves backwards.
                    self.slip_velocity_world_m_s[f] = [-velocity[f].x, -velocity[f].y];
                    self.friction_n[f] = friction.fingertip * normal_n[f];
                } else {
                    self.slip_velocity_world_m_s[f] = [0.0; 2];
                    self.friction_n[f] = 0.0;
                }
            }
            if drags_sheet && slides_whole {
                self.slid_m[0] += side_motion.x;
                self.slid_m[1] += side_motion.y;
            }
            // A side that lets go of the sheet: the fold pushes the released half back with
            // about its buckling load (an elastica's load stays near Euler's as it folds).
            if !side_touches[side] && buckling_n > half_weight_friction_n {
                for finger in members {
                    self.dragged_m[finger.index()] = [0.0; 2];
                }
            }
        }
        self.compression_m = self.compression(centres_m);
        let thumb = centres_m[Finger::Thumb.index()];
        let gap = holding_distance_m(dome_radius_m, sheet);
        let fold_height_m = fold_height_m(rise_m, self.compression_m);
        // A dome catches the fold when it is within the fold's height of the sheet under it.
        let near_fold = |finger: Finger| {
            centres_m[finger.index()].z - dome_radius_m
                < surface_z_m[finger.index()] + fold_height_m
        };
        if self.compression_m >= PINCH_COMPRESSION_M
            && near_fold(Finger::Thumb)
            && let Some(finger) = finger_side
                .iter()
                .copied()
                .find(|f| (centres_m[f.index()] - thumb).norm() < gap && near_fold(*f))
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
        thumb_side.max(0.0) + finger_side.max(0.0)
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
        let holding = distance < holding_distance_m(dome_radius_m, sheet);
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
    let stiffness_n_mm = stack_bending_stiffness_n_mm(sheet);
    let effective_length_mm = 0.5 * FREE_LENGTH_MM;
    std::f64::consts::PI.powi(2) * stiffness_n_mm * DRAGGED_WIDTH_MM
        / (effective_length_mm * effective_length_mm)
}

/// Distance between the thumb's and a finger's dome centres within which they squeeze the
/// fold between them, m: two radii plus the folded sheet and a millimetre of slack. The fold
/// is caught and held at the same distance (a fold between domes farther apart is not held,
/// and would slip out as the hand rises).
fn holding_distance_m(dome_radius_m: f64, sheet: &SheetSpec) -> f64 {
    2.0 * dome_radius_m + 2.0 * sheet.thickness_m() + 0.001
}

/// Weight of the whole sheet (every layer), N.
pub fn sheet_weight_n(sheet: &SheetSpec) -> f64 {
    stack_weight_n_m2(sheet) * sheet.size_m[0] * sheet.size_m[1]
}

/// Weight of the bonded stack per area, N/m^2.
fn stack_weight_n_m2(sheet: &SheetSpec) -> f64 {
    sheet.material.properties().areal_mass_g_m2 * 1e-3 * f64::from(sheet.layers) * GRAVITY_M_S2
}

/// Bending stiffness per width of the bonded stack, N mm (one layer's times the cube of the
/// layer count).
fn stack_bending_stiffness_n_mm(sheet: &SheetSpec) -> f64 {
    sheet.material.properties().bending_stiffness_n_mm * f64::from(sheet.layers).powi(3)
}

/// Amplitude of the fold a strip of the free length forms when compressed by `compression_m`
/// from a rest rise of `rise_m`, m: the first buckling mode's `a^2 = a0^2 + 4 L c / pi^2`
/// (end shortening of a half sine, `c = pi^2 (a^2 - a0^2) / (4 L)`).
pub fn fold_height_m(rise_m: f64, compression_m: f64) -> f64 {
    let free_length_m = FREE_LENGTH_MM * 1e-3;
    (rise_m * rise_m + 4.0 * free_length_m * compression_m.max(0.0) / std::f64::consts::PI.powi(2))
        .sqrt()
}

/// What of the flat strip's buckling load a strip with a rest rise of `rise_m` needs to fold
/// far enough to be pinched, 0..=1: an imperfect column carries `P = P_euler (1 - a0 / a)`
/// at amplitude `a` (`a` the fold's at [`PINCH_COMPRESSION_M`]); 1 for a flat strip.
pub fn imperfection_factor(rise_m: f64) -> f64 {
    let rise_m = rise_m.max(0.0);
    let pinch_amplitude_m = fold_height_m(rise_m, PINCH_COMPRESSION_M);
    1.0 - rise_m / pinch_amplitude_m
}

/// How far a resting sheet rises above the straight line between two points where it is
/// held, m (world x, y, z of each, m; `rest_height_m` the sheet's underside at rest at world
/// x, y): the largest excess over the line at evenly spaced points between them, >= 0.
pub fn rise_between_m(
    rest_height_m: impl Fn(f64, f64) -> f64,
    from_m: &Point3<f64>,
    to_m: &Point3<f64>,
) -> f64 {
    (1..=RISE_SAMPLES)
        .map(|k| {
            let t = k as f64 / (RISE_SAMPLES + 1) as f64;
            let at = from_m + (to_m - from_m) * t;
            rest_height_m(at.x, at.y) - at.z
        })
        .fold(0.0, f64::max)
}

/// A sheet lying over a book's edge: it does not follow the step but comes down to the table
/// over a lift-off length, as a heavy elastic strip lifted at one point does.
///
/// Small-deflection beam theory for a semi-infinite strip of bending stiffness `D` per width
/// and weight `q` per area lying on a rigid floor and lifted to height `h` at its end, with
/// the end free to turn (no moment there) and a smooth touchdown (no moment, no slope): the
/// suspended length is `L = (24 D h / q)^(1/4)` and the height at distance `s` from the edge
/// is `h (2 u^3 - u^4)` with `u = 1 - s / L`. The strip held flat at the edge instead gives
/// `(72 D h / q)^(1/4)`, 1.32 times longer; the free end is the lower bound taken here.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SheetBridge {
    /// Height of the edge the sheet leaves, m.
    pub height_m: f64,
    /// Where the sheet touches the table again, m from the edge.
    pub length_m: f64,
}

impl SheetBridge {
    /// The bridge of `sheet` over a step of `height_m`.
    pub fn new(sheet: &SheetSpec, height_m: f64) -> Self {
        let length_m = (24.0 * (stack_bending_stiffness_n_mm(sheet) * 1e-3) * height_m
            / stack_weight_n_m2(sheet))
        .powf(0.25);
        Self { height_m, length_m }
    }

    /// Height of the sheet's underside above the table `before_edge_m` in front of the edge
    /// (m, >= 0 off the book), m; 0 past the lift-off length.
    pub fn height_at_m(&self, before_edge_m: f64) -> f64 {
        if !(0.0..self.length_m).contains(&before_edge_m) {
            return if before_edge_m < 0.0 {
                self.height_m
            } else {
                0.0
            };
        }
        let u = 1.0 - before_edge_m / self.length_m;
        self.height_m * u * u * u * (2.0 - u)
    }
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
        closing_step_with(state, spec, [depth_mm; 4], 0.0, t)
    }

    /// One 2 ms step of the two sides closing at 5 mm/s each, with each dome's indentation
    /// and the sheet's rest rise between the sides given.
    fn closing_step_with(
        state: &mut SheetState,
        spec: &SheetSpec,
        depth_mm: [f64; 4],
        rise_m: f64,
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
                indentation_mm: &depth_mm,
                dome_radius_m: 0.0151,
                surface_z_m: &[0.0; 4],
                rise_m,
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

    /// The thumb's indentation at which it alone just drags `spec` (the finger side holding
    /// the sheet), mm: its grip margin times the normal force equal to the drag resistance.
    fn thumb_drag_threshold_mm(spec: &SheetSpec, rise_m: f64) -> f64 {
        let friction = spec.friction();
        let resistance_n = buckling_resistance_n(spec) * imperfection_factor(rise_m)
            + friction.terrain * 0.5 * sheet_weight_n(spec);
        resistance_n / ((friction.fingertip - friction.terrain) * DOME_STIFFNESS_N_PER_MM)
    }

    #[test]
    fn euler_load_of_the_strip_and_weight_of_the_sheet_have_their_textbook_values() {
        let paper = sheet(Material::Paper, 1);
        // Clamped-clamped strip, 30 mm wide, 60 mm free: pi^2 D w / (0.5 L)^2.
        let expected_n = std::f64::consts::PI.powi(2) * 0.25 * 30.0 / (30.0 * 30.0);
        assert!((buckling_resistance_n(&paper) - expected_n).abs() < 1e-12);
        // A4 at 80 g/m^2: 4.99 g.
        let a4_n = 0.297 * 0.21 * 0.080 * 9.81;
        assert!((sheet_weight_n(&paper) - a4_n).abs() < 1e-12);
        assert!((sheet_weight_n(&sheet(Material::Paper, 3)) - 3.0 * a4_n).abs() < 1e-12);
    }

    #[test]
    fn fold_height_matches_the_end_shortening_of_a_half_sine() {
        // A half sine of amplitude a over L shortens its ends by its arc length minus L.
        let free_length_m = FREE_LENGTH_MM * 1e-3;
        for compression_m in [0.001, 0.004, 0.008] {
            let a = fold_height_m(0.0, compression_m);
            let steps = 20_000;
            let arc_m: f64 = (0..steps)
                .map(|k| {
                    let x = (k as f64 + 0.5) / steps as f64 * free_length_m;
                    let slope = a * std::f64::consts::PI / free_length_m
                        * (std::f64::consts::PI * x / free_length_m).cos();
                    (1.0 + slope * slope).sqrt() * free_length_m / steps as f64
                })
                .sum();
            let shortening_m = arc_m - free_length_m;
            // Small-slope theory: within 15 % at a fold as high as the pinch's.
            assert!(
                (shortening_m - compression_m).abs() < 0.15 * compression_m,
                "c {compression_m}: a {a}, exact shortening {shortening_m}"
            );
        }
    }

    #[test]
    fn a_side_drags_the_sheet_exactly_above_its_drag_threshold() {
        let paper = sheet(Material::Paper, 1);
        let threshold_mm = thumb_drag_threshold_mm(&paper, 0.0);
        // The fingers press lightly (they hold the sheet and slip over it): only the thumb
        // can drag.
        for (factor, drags) in [(0.99, false), (1.01, true)] {
            let mut state = SheetState::new(&paper);
            let depth_mm = [threshold_mm * factor, 0.01, 0.01, 0.01];
            closing_step_with(&mut state, &paper, depth_mm, 0.0, 0.0);
            assert_eq!(state.gripping[0], drags, "at {factor} x {threshold_mm} mm");
        }
        // The sheet's weight is part of it: the buckling load alone would need less.
        let friction = paper.friction();
        let buckling_only_mm = buckling_resistance_n(&paper)
            / ((friction.fingertip - friction.terrain) * DOME_STIFFNESS_N_PER_MM);
        assert!(threshold_mm > 1.05 * buckling_only_mm);
    }

    #[test]
    fn a_sheet_that_already_rises_between_the_sides_is_dragged_with_less() {
        // An imperfect column: a 10 mm rise carries 1 - a0 / a of the Euler load.
        let rise_m = 0.010;
        let pi_sq = std::f64::consts::PI.powi(2);
        let a = (rise_m * rise_m + 4.0 * 0.060 * PINCH_COMPRESSION_M / pi_sq).sqrt();
        assert!((imperfection_factor(rise_m) - (1.0 - rise_m / a)).abs() < 1e-12);
        assert!(imperfection_factor(rise_m) < 0.5);
        assert_eq!(imperfection_factor(0.0), 1.0);
        let paper = sheet(Material::Paper, 1);
        let flat_threshold_mm = thumb_drag_threshold_mm(&paper, 0.0);
        let depth_mm = [0.8 * flat_threshold_mm, 0.01, 0.01, 0.01];
        let mut flat = SheetState::new(&paper);
        closing_step_with(&mut flat, &paper, depth_mm, 0.0, 0.0);
        assert!(!flat.gripping[0], "{flat:?}");
        let mut risen = SheetState::new(&paper);
        closing_step_with(&mut risen, &paper, depth_mm, rise_m, 0.0);
        assert!(risen.gripping[0], "{risen:?}");
    }

    #[test]
    fn a_sheet_released_springs_back() {
        // Paper folds under both sides, then the hand lifts before it pinches: the fold's push
        // beats the friction of either released half and the sheet lies flat again. Cloth is
        // too limp to push its own weight back: it stays crumpled.
        for (material, springs_back) in [(Material::Paper, true), (Material::Cloth, false)] {
            let spec = sheet(material, 1);
            let mut state = SheetState::new(&spec);
            let mut t = 0.0;
            while state.compression_m < 0.5 * PINCH_COMPRESSION_M && t < 6.0 {
                closing_step(&mut state, &spec, 1.5, t);
                t += 0.002;
            }
            let folded_m = state.compression_m;
            assert!(
                folded_m >= 0.5 * PINCH_COMPRESSION_M && !state.pinched,
                "{material:?}"
            );
            closing_step_with(&mut state, &spec, [0.0; 4], 0.0, t);
            if springs_back {
                assert!(state.compression_m < 1e-12, "{material:?}: {state:?}");
            } else {
                assert!(
                    (state.compression_m - folded_m).abs() < 1e-4,
                    "{material:?}: {state:?}"
                );
            }
        }
    }

    #[test]
    fn a_sheet_pushed_from_one_side_slides_as_a_whole_unless_it_is_limp() {
        // Only the thumb touches. Paper: its far half's friction (0.35 x 2.5 g) is far below
        // its buckling load, so the sheet slides with the thumb, uncompressed. Cloth buckles
        // against its own weight's friction.
        for (material, slides) in [(Material::Paper, true), (Material::Cloth, false)] {
            let spec = sheet(material, 1);
            let mut state = SheetState::new(&spec);
            let mut t = 0.0;
            for _ in 0..500 {
                closing_step_with(&mut state, &spec, [1.5, 0.0, 0.0, 0.0], 0.0, t);
                t += 0.002;
            }
            // The thumb moved 5 mm along +x in that second.
            let slid_m = state.slid_m[0];
            if slides {
                assert!((slid_m - 0.005).abs() < 1e-4, "{material:?}: {state:?}");
                assert!(state.compression_m < 1e-12);
            } else {
                assert!(slid_m.abs() < 1e-12, "{material:?}: {state:?}");
                assert!(
                    (state.compression_m - 0.005).abs() < 1e-4,
                    "{material:?}: {state:?}"
                );
            }
        }
    }

    #[test]
    fn a_sheet_over_a_book_edge_bridges() {
        // Paper over a 2 cm step: L = (24 D h / q)^(1/4) with D = 0.25e-3 N m, q = 0.785 N/m^2.
        let paper = sheet(Material::Paper, 1);
        let bridge = SheetBridge::new(&paper, 0.02);
        let expected_m = (24.0_f64 * 0.25e-3 * 0.02 / (0.080 * 9.81)).powf(0.25);
        assert!((bridge.length_m - expected_m).abs() < 1e-12);
        assert!((0.10..0.12).contains(&bridge.length_m), "{bridge:?}");
        // On the book, at the edge and past the lift-off length.
        assert_eq!(bridge.height_at_m(-0.01), 0.02);
        assert!((bridge.height_at_m(0.0) - 0.02).abs() < 1e-12);
        assert_eq!(bridge.height_at_m(bridge.length_m + 0.001), 0.0);
        // The suspended strip satisfies the heavy beam's equation (D w'''' = -q) and its end
        // conditions: no moment at the edge, no slope at touchdown.
        let q_over_d = 0.080 * 9.81 / 0.25e-3;
        let h = 1e-3;
        let w = |s: f64| bridge.height_at_m(s);
        let s = 0.5 * bridge.length_m;
        let fourth = (w(s - 2.0 * h) - 4.0 * w(s - h) + 6.0 * w(s) - 4.0 * w(s + h)
            + w(s + 2.0 * h))
            / h.powi(4);
        assert!(
            (fourth + q_over_d).abs() < 0.01 * q_over_d,
            "{fourth} vs {}",
            -q_over_d
        );
        let second = |s: f64| (w(s - h) - 2.0 * w(s) + w(s + h)) / (h * h);
        assert!(second(h).abs() < 0.05 * second(0.5 * bridge.length_m).abs());
        let touchdown = bridge.length_m - h;
        assert!(((w(touchdown) - w(touchdown - h)) / h).abs() < 1e-3);
        // Cloth is limp: a short bridge; seven bonded paper layers a long one.
        assert!(SheetBridge::new(&sheet(Material::Cloth, 1), 0.02).length_m < 0.05);
        assert!(SheetBridge::new(&sheet(Material::Paper, 7), 0.02).length_m > 0.25);
    }
}
