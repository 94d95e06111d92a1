//! Terrains under the sheet: the paper's four evaluation surfaces plus random spline terrain.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Height of a 2 cm book lying on the table, metres.
pub const BOOK_HEIGHT_M: f64 = 0.02;
/// Spacing of the random terrain's control points, metres.
pub const SPLINE_SPACING_M: f64 = 0.05;
/// Highest control point of the random terrain, metres (the paper: heights in [0, 3] cm).
pub const SPLINE_MAX_HEIGHT_M: f64 = 0.03;
const SPLINE_POINTS_PER_SIDE: usize = 13;

/// What a terrain is, as chosen in `lab.toml` and through the API.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum TerrainSpec {
    /// The flat table, height 0.
    #[default]
    Plane,
    /// A plane rising along +x of the world.
    Slope {
        /// Inclination, degrees, 0..=30 (the paper: 10).
        #[serde(default = "default_slope_deg")]
        #[cfg_attr(feature = "openapi", schema(minimum = 0, maximum = 30))]
        angle_deg: f64,
    },
    /// A 2 cm book on the table, covering the side of its near edge towards +x: the edge runs
    /// through world (`edge_x_m`, 0) along world y turned by `yaw_deg`.
    Book {
        /// World x of the book's near edge at y = 0, metres, -0.2..=0.2.
        #[serde(default)]
        #[cfg_attr(feature = "openapi", schema(minimum = -0.2, maximum = 0.2))]
        edge_x_m: f64,
        /// Rotation of the edge about the vertical, degrees, -45..=45 (0: along world y).
        #[serde(default)]
        #[cfg_attr(feature = "openapi", schema(minimum = -45, maximum = 45))]
        yaw_deg: f64,
    },
    /// Random curvature: a bicubic spline through control points every 5 cm with heights
    /// uniform in [0, 3] cm, drawn from `seed`.
    Spline {
        /// Seed of the control-point heights, 0..=2^63-1 (a lab file's integers).
        #[serde(default)]
        #[cfg_attr(feature = "openapi", schema(maximum = 9223372036854775807_u64))]
        seed: u64,
    },
}

fn default_slope_deg() -> f64 {
    10.0
}

impl TerrainSpec {
    /// Checks the parameters, naming the field that is out of range.
    pub fn validate(&self) -> Result<(), String> {
        match self {
            TerrainSpec::Slope { angle_deg } if !(0.0..=30.0).contains(angle_deg) => Err(format!(
                "terrain.angle_deg must be within 0..=30 degrees, got {angle_deg}"
            )),
            TerrainSpec::Book { edge_x_m, .. } if !(-0.2..=0.2).contains(edge_x_m) => Err(format!(
                "terrain.edge_x_m must be within -0.2..=0.2 m, got {edge_x_m}"
            )),
            TerrainSpec::Book { yaw_deg, .. } if !(-45.0..=45.0).contains(yaw_deg) => Err(format!(
                "terrain.yaw_deg must be within -45..=45 degrees, got {yaw_deg}"
            )),
            TerrainSpec::Spline { seed } if i64::try_from(*seed).is_err() => Err(format!(
                "terrain.seed must be within 0..={}, got {seed}",
                i64::MAX
            )),
            _ => Ok(()),
        }
    }
}

/// A terrain ready for height queries.
#[derive(Debug, Clone)]
pub struct Terrain {
    spec: TerrainSpec,
    slope: f64,
    /// The book edge's unit normal towards the book, world x-y (book terrains only).
    book_normal: [f64; 2],
    spline_heights_m: Vec<f64>,
}

impl Terrain {
    /// Builds the terrain a spec describes.
    pub fn new(spec: TerrainSpec) -> Self {
        let slope = match spec {
            TerrainSpec::Slope { angle_deg } => angle_deg.to_radians().tan(),
            _ => 0.0,
        };
        let spline_heights_m = match spec {
            TerrainSpec::Spline { seed } => {
                let mut rng = ChaCha8Rng::seed_from_u64(seed);
                (0..SPLINE_POINTS_PER_SIDE * SPLINE_POINTS_PER_SIDE)
                    .map(|_| rng.random_range(0.0..SPLINE_MAX_HEIGHT_M))
                    .collect()
            }
            _ => Vec::new(),
        };
        let book_normal = match spec {
            TerrainSpec::Book { yaw_deg, .. } => {
                let (sin, cos) = yaw_deg.to_radians().sin_cos();
                [cos, sin]
            }
            _ => [1.0, 0.0],
        };
        Self {
            spec,
            slope,
            book_normal,
            spline_heights_m,
        }
    }

    /// The spec this terrain was built from.
    pub fn spec(&self) -> &TerrainSpec {
        &self.spec
    }

    /// Height of the terrain surface at world (x, y), metres.
    pub fn height_m(&self, x_m: f64, y_m: f64) -> f64 {
        match self.spec {
            TerrainSpec::Plane => 0.0,
            TerrainSpec::Slope { .. } => x_m * self.slope,
            TerrainSpec::Book { edge_x_m, .. } => {
                if self.past_book_edge_m(edge_x_m, x_m, y_m) >= 0.0 {
                    BOOK_HEIGHT_M
                } else {
                    0.0
                }
            }
            TerrainSpec::Spline { .. } => self.spline_height_m(x_m, y_m),
        }
    }

    /// The highest point of the terrain within `radius_m` of world (x, y), metres (or higher).
    /// Used to skip contact work for fingertips that are clearly in the air.
    pub fn max_height_near_m(&self, x_m: f64, y_m: f64, radius_m: f64) -> f64 {
        match self.spec {
            TerrainSpec::Plane => 0.0,
            TerrainSpec::Slope { .. } => (x_m + radius_m) * self.slope.max(0.0),
            TerrainSpec::Book { edge_x_m, .. } => {
                if self.past_book_edge_m(edge_x_m, x_m, y_m) + radius_m >= 0.0 {
                    BOOK_HEIGHT_M
                } else {
                    0.0
                }
            }
            // Catmull-Rom overshoots its control points by at most a quarter of the span.
            TerrainSpec::Spline { .. } => SPLINE_MAX_HEIGHT_M * 1.25,
        }
    }

    /// Signed distance of world (x, y) past the book's near edge towards the book, metres.
    fn past_book_edge_m(&self, edge_x_m: f64, x_m: f64, y_m: f64) -> f64 {
        let [nx, ny] = self.book_normal;
        (x_m - edge_x_m) * nx + y_m * ny
    }

    fn spline_height_m(&self, x_m: f64, y_m: f64) -> f64 {
        let half = (SPLINE_POINTS_PER_SIDE - 1) as f64 * 0.5;
        let gx = (x_m / SPLINE_SPACING_M + half).clamp(0.0, (SPLINE_POINTS_PER_SIDE - 1) as f64);
        let gy = (y_m / SPLINE_SPACING_M + half).clamp(0.0, (SPLINE_POINTS_PER_SIDE - 1) as f64);
        let (ix, tx) = split_cell(gx);
        let (iy, ty) = split_cell(gy);
        let wx = catmull_rom_weights(tx);
        let wy = catmull_rom_weights(ty);
        let mut height = 0.0;
        for (row, weight_y) in wy.iter().enumerate() {
            let y_index = clamp_index(iy as isize + row as isize - 1);
            for (column, weight_x) in wx.iter().enumerate() {
                let x_index = clamp_index(ix as isize + column as isize - 1);
                height += weight_x
                    * weight_y
                    * self.spline_heights_m[y_index * SPLINE_POINTS_PER_SIDE + x_index];
            }
        }
        height
    }
}

fn split_cell(grid_coordinate: f64) -> (usize, f64) {
    let cell = (grid_coordinate.floor() as usize).min(SPLINE_POINTS_PER_SIDE - 2);
    (cell, grid_coordinate - cell as f64)
}

fn clamp_index(index: isize) -> usize {
    index.clamp(0, SPLINE_POINTS_PER_SIDE as isize - 1) as usize
}

/// Weights of the four control points around a Catmull-Rom segment at parameter t in [0, 1].
fn catmull_rom_weights(t: f64) -> [f64; 4] {
    let t2 = t * t;
    let t3 = t2 * t;
    [
        0.5 * (-t3 + 2.0 * t2 - t),
        0.5 * (3.0 * t3 - 5.0 * t2 + 2.0),
        0.5 * (-3.0 * t3 + 4.0 * t2 + t),
        0.5 * (t3 - t2),
    ]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn evaluation_terrains_have_their_heights() {
        assert_eq!(Terrain::new(TerrainSpec::Plane).height_m(0.1, -0.2), 0.0);
        let slope = Terrain::new(TerrainSpec::Slope { angle_deg: 10.0 });
        assert!((slope.height_m(0.1, 0.0) - 0.1 * 10f64.to_radians().tan()).abs() < 1e-12);
        let book = Terrain::new(TerrainSpec::Book {
            edge_x_m: 0.0,
            yaw_deg: 0.0,
        });
        assert_eq!(book.height_m(-0.01, 0.0), 0.0);
        assert_eq!(book.height_m(0.01, 0.0), BOOK_HEIGHT_M);
        // An edge turned by 30 degrees: at y = 0.1 it lies at x = -0.1 tan 30 = -0.0577.
        let turned = Terrain::new(TerrainSpec::Book {
            edge_x_m: 0.0,
            yaw_deg: 30.0,
        });
        assert_eq!(turned.height_m(-0.055, 0.1), BOOK_HEIGHT_M);
        assert_eq!(turned.height_m(-0.060, 0.1), 0.0);
        assert_eq!(turned.max_height_near_m(-0.060, 0.1, 0.003), BOOK_HEIGHT_M);
    }

    #[test]
    fn spline_terrain_interpolates_its_control_points_and_is_continuous() {
        let terrain = Terrain::new(TerrainSpec::Spline { seed: 7 });
        let centre = SPLINE_POINTS_PER_SIDE / 2;
        let control = terrain.spline_heights_m[centre * SPLINE_POINTS_PER_SIDE + centre];
        assert!((terrain.height_m(0.0, 0.0) - control).abs() < 1e-12);
        let mut max_step = 0.0f64;
        let mut previous = terrain.height_m(-0.2, 0.03);
        for step in 1..=4000 {
            let x = -0.2 + step as f64 * 1e-4;
            let height = terrain.height_m(x, 0.03);
            max_step = max_step.max((height - previous).abs());
            previous = height;
            assert!((-0.01..=SPLINE_MAX_HEIGHT_M * 1.25).contains(&height));
        }
        assert!(max_step < 1e-4, "terrain jumps by {max_step} m over 0.1 mm");
    }

    #[test]
    fn same_seed_same_terrain_other_seed_other_terrain() {
        let a = Terrain::new(TerrainSpec::Spline { seed: 3 });
        let b = Terrain::new(TerrainSpec::Spline { seed: 3 });
        let c = Terrain::new(TerrainSpec::Spline { seed: 4 });
        assert_eq!(a.height_m(0.013, 0.021), b.height_m(0.013, 0.021));
        assert_ne!(a.height_m(0.013, 0.021), c.height_m(0.013, 0.021));
    }

    #[test]
    fn specs_parse_from_toml_style_json() {
        let spec: TerrainSpec = serde_json::from_str(r#"{"kind":"slope"}"#).unwrap();
        assert_eq!(spec, TerrainSpec::Slope { angle_deg: 10.0 });
        assert!(serde_json::from_str::<TerrainSpec>(r#"{"kind":"slope","angel":3}"#).is_err());
        assert!(TerrainSpec::Slope { angle_deg: 45.0 }.validate().is_err());
    }
}
