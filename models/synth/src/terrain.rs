//! Per-finger terrains: the height of the surface under each fingertip along the motion, a
//! natural cubic spline through control heights every 25 frames.

use pptac_devices::Finger;

/// Frames between two terrain control points.
pub const CONTROL_SPACING_FRAMES: usize = 25;

/// Control points per finger: frames 0, 25, 50, 75 and 100 (the spline spans 100 frames).
pub const CONTROL_POINT_COUNT: usize = 5;

/// Highest random control height, metres (heights are uniform in [0, this]).
pub const MAX_TERRAIN_HEIGHT_M: f64 = 0.03;

/// A natural cubic spline through values at uniformly spaced knots (zero second derivative at
/// both ends), evaluated by frame number.
#[derive(Debug, Clone, PartialEq)]
pub struct CubicSpline {
    spacing: f64,
    values: [f64; CONTROL_POINT_COUNT],
    second_derivatives: [f64; CONTROL_POINT_COUNT],
}

impl CubicSpline {
    /// The natural spline through `values` at knots `0, spacing, 2 spacing, ...`.
    pub fn natural(spacing: f64, values: [f64; CONTROL_POINT_COUNT]) -> Self {
        // Tridiagonal system for the inner second derivatives (uniform knots):
        // m[i-1] + 4 m[i] + m[i+1] = 6 (y[i-1] - 2 y[i] + y[i+1]) / h^2, m[0] = m[n] = 0.
        let n = CONTROL_POINT_COUNT - 1;
        let mut diagonal = [0.0; CONTROL_POINT_COUNT];
        let mut rhs = [0.0; CONTROL_POINT_COUNT];
        for i in 1..n {
            diagonal[i] = 4.0;
            rhs[i] = 6.0 * (values[i - 1] - 2.0 * values[i] + values[i + 1]) / (spacing * spacing);
        }
        // Thomas algorithm, sub- and super-diagonal all ones.
        for i in 2..n {
            let factor = 1.0 / diagonal[i - 1];
            diagonal[i] -= factor;
            rhs[i] -= factor * rhs[i - 1];
        }
        let mut second_derivatives = [0.0; CONTROL_POINT_COUNT];
        for i in (1..n).rev() {
            second_derivatives[i] = (rhs[i] - second_derivatives[i + 1]) / diagonal[i];
        }
        Self {
            spacing,
            values,
            second_derivatives,
        }
    }

    /// Value at `x` (same unit as the spacing); clamped to the knots' range.
    pub fn value(&self, x: f64) -> f64 {
        let n = CONTROL_POINT_COUNT - 1;
        let h = self.spacing;
        let x = x.clamp(0.0, n as f64 * h);
        let i = ((x / h).floor() as usize).min(n - 1);
        let (a, b) = (((i + 1) as f64 * h - x) / h, (x - i as f64 * h) / h);
        let (y0, y1) = (self.values[i], self.values[i + 1]);
        let (m0, m1) = (self.second_derivatives[i], self.second_derivatives[i + 1]);
        a * y0 + b * y1 + ((a * a * a - a) * m0 + (b * b * b - b) * m1) * h * h / 6.0
    }
}

/// Which terrain a trajectory is synthesised on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum TerrainKind {
    /// Random per-finger height profiles ([`Terrain::random`]): the training terrains.
    RandomTracks,
    /// Evaluation case: the flat table.
    Plane,
    /// Evaluation case: a plane tilted by [`SLOPE_ANGLE_RAD`], rising from the thumb towards
    /// the fingers.
    Slope,
    /// Evaluation case: a [`BOOK_THICKNESS_M`] book under the fingers, its edge half-way
    /// between the thumb and the fingers; the thumb stays on the table.
    Book,
    /// Evaluation case: a fixed smooth, randomly curved surface (sum of plane waves).
    Curved,
}

impl TerrainKind {
    /// The four evaluation terrains of the paper, in its order.
    pub const EVALUATION: [TerrainKind; 4] = [
        TerrainKind::Plane,
        TerrainKind::Slope,
        TerrainKind::Book,
        TerrainKind::Curved,
    ];

    /// Lower-case name used in metadata (`random_tracks`, `plane`, `slope`, `book`, `curved`).
    pub fn name(self) -> &'static str {
        match self {
            TerrainKind::RandomTracks => "random_tracks",
            TerrainKind::Plane => "plane",
            TerrainKind::Slope => "slope",
            TerrainKind::Book => "book",
            TerrainKind::Curved => "curved",
        }
    }
}

/// Tilt of the evaluation slope, radians (10 degrees).
pub const SLOPE_ANGLE_RAD: f64 = 10.0 * std::f64::consts::PI / 180.0;

/// Thickness of the evaluation book, metres.
pub const BOOK_THICKNESS_M: f64 = 0.02;

/// Plane waves of the curved evaluation surface: (amplitude m, wavelength m, direction rad,
/// phase rad). Fixed numbers (drawn once), so that every dataset shares the same surface;
/// heights stay within [0, 3] cm around its 1.5 cm mean.
pub(crate) const CURVED_WAVES: [(f64, f64, f64, f64); 3] = [
    (0.006, 0.140, 0.35, 1.1),
    (0.004, 0.090, 2.10, 4.0),
    (0.003, 0.060, -0.80, 2.6),
];
pub(crate) const CURVED_MEAN_HEIGHT_M: f64 = 0.015;

/// The pinch's own horizontal frame: origin half-way between the thumb's and the fingers'
/// start, `u` from the thumb towards the fingers. World surfaces are placed in it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PinchFrame {
    /// Origin, world x and y, metres.
    pub origin_m: [f64; 2],
    /// Unit direction from the thumb towards the fingers, world x and y.
    pub towards_fingers: [f64; 2],
}

impl PinchFrame {
    /// Coordinate of `xy` along [`PinchFrame::towards_fingers`], metres from the origin.
    pub fn u_m(&self, xy: [f64; 2]) -> f64 {
        (xy[0] - self.origin_m[0]) * self.towards_fingers[0]
            + (xy[1] - self.origin_m[1]) * self.towards_fingers[1]
    }
}

/// The surface the domes press into, metres above the table plane (world z = 0).
///
/// Two families: random per-finger tracks, where each finger has its own height profile as a
/// function of the frame index (the paper's training terrains: a finger's surface is only
/// known along its own path, and is locally level), and world surfaces h(x, y) (the
/// evaluation cases), shared by the whole hand.
#[derive(Debug, Clone, PartialEq)]
#[allow(clippy::large_enum_variant)] // one per trajectory, never in a collection
pub enum Terrain {
    /// Per finger ([`Finger::ALL`] order), height as a function of the frame index.
    Tracks([CubicSpline; 4]),
    /// A world height field.
    Surface {
        /// Which evaluation case.
        kind: TerrainKind,
        /// Where the surface sits relative to the pinch.
        frame: PinchFrame,
    },
    /// A world plane through the table's origin, h = gradient . (x, y): a known slope of any
    /// angle and direction (or the table, at zero gradient), as a lab plans an open-loop
    /// motion on the terrain it set up.
    Plane {
        /// (dh/dx, dh/dy), metres per metre.
        gradient: [f64; 2],
    },
}

impl Terrain {
    /// Terrain through given control heights (metres) at frames 0, 25, 50, 75, 100, per finger
    /// in [`Finger::ALL`] order.
    pub fn from_control_heights(heights_m: [[f64; CONTROL_POINT_COUNT]; 4]) -> Self {
        Terrain::Tracks(
            heights_m.map(|values| CubicSpline::natural(CONTROL_SPACING_FRAMES as f64, values)),
        )
    }

    /// A flat table as tracks: zero height everywhere.
    pub fn flat() -> Self {
        Self::from_control_heights([[0.0; CONTROL_POINT_COUNT]; 4])
    }

    /// Random control heights, uniform in [0, [`MAX_TERRAIN_HEIGHT_M`]], reproducible from
    /// `seed`.
    pub fn random(seed: u64) -> Self {
        let mut state = seed;
        Self::from_control_heights(std::array::from_fn(|_| {
            std::array::from_fn(|_| unit_interval(&mut state) * MAX_TERRAIN_HEIGHT_M)
        }))
    }

    /// One of the evaluation surfaces placed in `frame`; `RandomTracks` gives the flat tracks.
    pub fn evaluation(kind: TerrainKind, frame: PinchFrame) -> Self {
        match kind {
            TerrainKind::RandomTracks => Self::flat(),
            _ => Terrain::Surface { kind, frame },
        }
    }

    /// Which kind of terrain this is.
    pub fn kind(&self) -> TerrainKind {
        match self {
            Terrain::Tracks(_) => TerrainKind::RandomTracks,
            Terrain::Surface { kind, .. } => *kind,
            Terrain::Plane { gradient } if *gradient == [0.0, 0.0] => TerrainKind::Plane,
            Terrain::Plane { .. } => TerrainKind::Slope,
        }
    }

    /// Control heights of random tracks ([`Finger::ALL`] order), metres; `None` for surfaces.
    pub fn control_heights_m(&self) -> Option<[[f64; CONTROL_POINT_COUNT]; 4]> {
        match self {
            Terrain::Tracks(splines) => Some(splines.clone().map(|s| s.values)),
            Terrain::Surface { .. } | Terrain::Plane { .. } => None,
        }
    }

    /// Height of the surface under `finger` at frame `frame` (fractional frames allowed) and
    /// world point `xy_m`, metres, with its gradient (dh/dx, dh/dy). Tracks ignore `xy_m`
    /// and are locally level (gradient 0); surfaces ignore the finger and the frame.
    pub fn height_and_gradient(
        &self,
        finger: Finger,
        frame: f64,
        xy_m: [f64; 2],
    ) -> (f64, [f64; 2]) {
        match self {
            Terrain::Tracks(splines) => (splines[finger.index()].value(frame), [0.0, 0.0]),
            _ => self.world_height_and_gradient(xy_m),
        }
    }

    /// Height under `finger` at `frame` and `xy_m`, metres (see
    /// [`Terrain::height_and_gradient`]).
    pub fn height_m(&self, finger: Finger, frame: f64, xy_m: [f64; 2]) -> f64 {
        self.height_and_gradient(finger, frame, xy_m).0
    }

    /// Height under a point of the palm, metres: the surface at `xy_m`, or for tracks the
    /// highest finger track at that frame (the palm spans all fingers).
    pub fn palm_height_m(&self, frame: f64, xy_m: [f64; 2]) -> f64 {
        match self {
            Terrain::Tracks(splines) => splines
                .iter()
                .map(|s| s.value(frame))
                .fold(f64::NEG_INFINITY, f64::max),
            _ => self.world_height_and_gradient(xy_m).0,
        }
    }

    /// Height and gradient of a world surface at `xy_m` (zero for tracks, which are no world
    /// surface).
    fn world_height_and_gradient(&self, xy_m: [f64; 2]) -> (f64, [f64; 2]) {
        match self {
            Terrain::Tracks(_) => (0.0, [0.0, 0.0]),
            Terrain::Surface { kind, frame } => surface_height_and_gradient(*kind, frame, xy_m),
            Terrain::Plane { gradient } => {
                (gradient[0] * xy_m[0] + gradient[1] * xy_m[1], *gradient)
            }
        }
    }
}

/// The terrain at one frame, with the tracks' heights evaluated once (the filter asks for
/// ~100 heights a frame).
pub(crate) struct Ground<'a> {
    terrain: &'a Terrain,
    track_heights_m: [f64; 4],
}

impl Terrain {
    /// The terrain at `frame`.
    pub(crate) fn at_frame(&self, frame: f64) -> Ground<'_> {
        let track_heights_m = match self {
            Terrain::Tracks(splines) => std::array::from_fn(|f| splines[f].value(frame)),
            Terrain::Surface { .. } | Terrain::Plane { .. } => [0.0; 4],
        };
        Ground {
            terrain: self,
            track_heights_m,
        }
    }
}

impl Ground<'_> {
    /// As [`Terrain::height_and_gradient`] at this frame.
    pub(crate) fn height_and_gradient(&self, finger: Finger, xy_m: [f64; 2]) -> (f64, [f64; 2]) {
        match self.terrain {
            Terrain::Tracks(_) => (self.track_heights_m[finger.index()], [0.0, 0.0]),
            _ => self.terrain.world_height_and_gradient(xy_m),
        }
    }

    /// As [`Terrain::height_m`] at this frame.
    pub(crate) fn height_m(&self, finger: Finger, xy_m: [f64; 2]) -> f64 {
        self.height_and_gradient(finger, xy_m).0
    }

    /// As [`Terrain::palm_height_m`] at this frame.
    pub(crate) fn palm_height_m(&self, xy_m: [f64; 2]) -> f64 {
        match self.terrain {
            Terrain::Tracks(_) => self
                .track_heights_m
                .iter()
                .copied()
                .fold(f64::NEG_INFINITY, f64::max),
            _ => self.terrain.world_height_and_gradient(xy_m).0,
        }
    }
}

fn surface_height_and_gradient(
    kind: TerrainKind,
    frame: &PinchFrame,
    xy: [f64; 2],
) -> (f64, [f64; 2]) {
    let [ux, uy] = frame.towards_fingers;
    match kind {
        TerrainKind::RandomTracks | TerrainKind::Plane => (0.0, [0.0, 0.0]),
        TerrainKind::Slope => {
            // Zero under the pinch's middle; the thumb side dips below the table plane, which
            // is fine: the wrist height is free.
            let t = SLOPE_ANGLE_RAD.tan();
            (t * frame.u_m(xy), [t * ux, t * uy])
        }
        TerrainKind::Book => {
            let height = if frame.u_m(xy) >= 0.0 {
                BOOK_THICKNESS_M
            } else {
                0.0
            };
            (height, [0.0, 0.0])
        }
        TerrainKind::Curved => {
            let mut height = CURVED_MEAN_HEIGHT_M;
            let mut gradient = [0.0, 0.0];
            for (amplitude, wavelength, direction, phase) in CURVED_WAVES {
                let k = 2.0 * std::f64::consts::PI / wavelength;
                let (kx, ky) = (k * direction.cos(), k * direction.sin());
                let arg = kx * xy[0] + ky * xy[1] + phase;
                height += amplitude * arg.sin();
                gradient[0] += amplitude * kx * arg.cos();
                gradient[1] += amplitude * ky * arg.cos();
            }
            (height, gradient)
        }
    }
}

/// One splitmix64 step: a well-mixed 64-bit value from a counter (no dependency).
pub(crate) fn splitmix64(state: &mut u64) -> u64 {
    *state = state.wrapping_add(0x9e37_79b9_7f4a_7c15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// splitmix64 mapped to [0, 1): enough for terrain sampling.
pub(crate) fn unit_interval(state: &mut u64) -> f64 {
    splitmix64(state) as f64 / (u64::MAX as f64 + 1.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spline_interpolates_knots_and_is_natural() {
        let values = [0.0, 0.02, 0.005, 0.03, 0.01];
        let spline = CubicSpline::natural(25.0, values);
        for (i, v) in values.iter().enumerate() {
            assert!((spline.value(25.0 * i as f64) - v).abs() < 1e-15);
        }
        // Second derivative by finite differences: zero at both ends, continuous inside.
        let second = |x: f64| {
            let h = 1e-3;
            (spline.value(x + h) - 2.0 * spline.value(x) + spline.value(x - h)) / (h * h)
        };
        assert!(second(0.002).abs() < 1e-6);
        assert!(second(99.998).abs() < 1e-6);
        assert!((second(49.99) - second(50.01)).abs() < 1e-5);
        // First derivative continuous at an inner knot.
        let slope = |x: f64| (spline.value(x + 1e-6) - spline.value(x - 1e-6)) / 2e-6;
        assert!((slope(24.9) - slope(25.1)).abs() < 1e-4);
        // A straight line is reproduced exactly.
        let line = CubicSpline::natural(25.0, [0.0, 1.0, 2.0, 3.0, 4.0]);
        assert!((line.value(37.0) - 37.0 / 25.0).abs() < 1e-12);
    }

    #[test]
    fn a_known_plane_is_the_world_plane_for_every_finger_and_the_palm() {
        let tilt = 9.0_f64.to_radians().tan();
        let slope = Terrain::Plane {
            gradient: [tilt, 0.0],
        };
        assert_eq!(slope.kind(), TerrainKind::Slope);
        assert_eq!(
            Terrain::Plane { gradient: [0.0; 2] }.kind(),
            TerrainKind::Plane
        );
        for finger in Finger::ALL {
            let (height, gradient) = slope.height_and_gradient(finger, 40.0, [0.05, -0.3]);
            assert!((height - 0.05 * tilt).abs() < 1e-15);
            assert_eq!(gradient, [tilt, 0.0]);
        }
        assert!((slope.at_frame(10.0).palm_height_m([-0.02, 0.1]) + 0.02 * tilt).abs() < 1e-15);
        assert_eq!(slope.control_heights_m(), None);
    }

    #[test]
    fn random_terrain_is_reproducible_and_in_range() {
        let a = Terrain::random(1);
        assert_eq!(a, Terrain::random(1));
        assert_ne!(a, Terrain::random(2));
        for finger in Finger::ALL {
            for k in 0..CONTROL_POINT_COUNT {
                let h = a.height_m(finger, (k * CONTROL_SPACING_FRAMES) as f64, [0.0, 0.0]);
                assert!((0.0..=MAX_TERRAIN_HEIGHT_M).contains(&h), "{h}");
            }
        }
    }
}

#[cfg(test)]
mod surface_tests {
    use super::*;

    #[test]
    fn surface_gradients_match_finite_differences() {
        let frame = PinchFrame {
            origin_m: [0.1, 0.02],
            towards_fingers: [0.8, 0.6],
        };
        for kind in [TerrainKind::Slope, TerrainKind::Curved] {
            let terrain = Terrain::evaluation(kind, frame);
            let xy = [0.13, -0.01];
            let (_, gradient) = terrain.height_and_gradient(Finger::Index, 0.0, xy);
            let h = 1e-6;
            for axis in 0..2 {
                let mut plus = xy;
                let mut minus = xy;
                plus[axis] += h;
                minus[axis] -= h;
                let numeric = (terrain.height_m(Finger::Index, 0.0, plus)
                    - terrain.height_m(Finger::Index, 0.0, minus))
                    / (2.0 * h);
                assert!((numeric - gradient[axis]).abs() < 1e-7, "{kind:?} {axis}");
            }
        }
        let slope = Terrain::evaluation(TerrainKind::Slope, frame);
        let (_, g) = slope.height_and_gradient(Finger::Thumb, 0.0, [0.0, 0.0]);
        assert!(((g[0] * g[0] + g[1] * g[1]).sqrt() - SLOPE_ANGLE_RAD.tan()).abs() < 1e-12);
    }

    #[test]
    fn book_is_a_step_at_the_pinch_middle_and_curved_stays_in_range() {
        let frame = PinchFrame {
            origin_m: [0.0, 0.0],
            towards_fingers: [1.0, 0.0],
        };
        let book = Terrain::evaluation(TerrainKind::Book, frame);
        assert_eq!(book.height_m(Finger::Thumb, 0.0, [-0.01, 0.3]), 0.0);
        assert_eq!(
            book.height_m(Finger::Index, 0.0, [0.01, -0.3]),
            BOOK_THICKNESS_M
        );
        let curved = Terrain::evaluation(TerrainKind::Curved, frame);
        for i in 0..400 {
            let xy = [-0.2 + 0.001 * i as f64, 0.05 - 0.0003 * i as f64];
            let h = curved.height_m(Finger::Ring, 0.0, xy);
            assert!((0.0..=MAX_TERRAIN_HEIGHT_M).contains(&h), "{h}");
        }
    }
}
