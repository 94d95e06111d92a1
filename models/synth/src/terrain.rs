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

/// The surface height under each finger along the motion, metres above the table plane
/// (world z = 0), as a function of the frame index. [`Finger::ALL`] order.
#[derive(Debug, Clone, PartialEq)]
pub struct Terrain {
    fingers: [CubicSpline; 4],
}

impl Terrain {
    /// Terrain through given control heights (metres) at frames 0, 25, 50, 75, 100, per finger
    /// in [`Finger::ALL`] order.
    pub fn from_control_heights(heights_m: [[f64; CONTROL_POINT_COUNT]; 4]) -> Self {
        Self {
            fingers: heights_m
                .map(|values| CubicSpline::natural(CONTROL_SPACING_FRAMES as f64, values)),
        }
    }

    /// A flat table: zero height everywhere.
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

    /// Height of the surface under `finger` at frame `frame` (fractional frames allowed),
    /// metres.
    pub fn height_m(&self, finger: Finger, frame: f64) -> f64 {
        self.fingers[finger.index()].value(frame)
    }
}

/// splitmix64 mapped to [0, 1): enough for terrain sampling, and no dependency.
fn unit_interval(state: &mut u64) -> f64 {
    *state = state.wrapping_add(0x9e37_79b9_7f4a_7c15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    (z ^ (z >> 31)) as f64 / (u64::MAX as f64 + 1.0)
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
    fn random_terrain_is_reproducible_and_in_range() {
        let a = Terrain::random(1);
        assert_eq!(a, Terrain::random(1));
        assert_ne!(a, Terrain::random(2));
        for finger in Finger::ALL {
            for k in 0..CONTROL_POINT_COUNT {
                let h = a.height_m(finger, (k * CONTROL_SPACING_FRAMES) as f64);
                assert!((0.0..=MAX_TERRAIN_HEIGHT_M).contains(&h), "{h}");
            }
        }
    }
}
