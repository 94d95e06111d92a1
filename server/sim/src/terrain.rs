//! Terrains under the sheet: the paper's four evaluation surfaces plus random spline terrain.

use std::sync::Arc;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Height of a 2 cm book lying on the table, metres.
pub const BOOK_HEIGHT_M: f64 = 0.02;
/// Spacing of the random terrain's control points, metres.
pub const SPLINE_SPACING_M: f64 = 0.05;
/// Highest control point of the random terrain, metres (the paper: heights in [0, 3] cm).
pub const SPLINE_MAX_HEIGHT_M: f64 = 0.03;
const SPLINE_POINTS_PER_SIDE: usize = 13;
/// Cells (patches between four control points) per side of the random terrain.
const SPLINE_CELLS_PER_SIDE: usize = SPLINE_POINTS_PER_SIDE - 1;
/// Sub-cells per spline cell side in the table of height bounds (2.5 mm sub-cells: about
/// the radius of a dome's pressed patch, so that few of a touching dome's points clear of
/// the surface escape the bound).
const BOUND_SUBCELLS_PER_CELL: usize = 20;
/// Sub-cells per side of the whole spline terrain's table of height bounds.
const BOUND_SUBCELLS_PER_SIDE: usize = SPLINE_CELLS_PER_SIDE * BOUND_SUBCELLS_PER_CELL;
/// Margin added to each sub-cell's bound against rounding, metres (a nanometre).
const BOUND_MARGIN_M: f64 = 1e-9;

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
    /// The 4 x 4 control heights each spline cell's patch blends, metres, `[row][column]`,
    /// cells row-major in (y, x) (spline terrains only): gathered once, so that a height
    /// query reads one contiguous patch. Shared: a terrain is cloned with every view of the
    /// world a camera renders.
    spline_patches_m: Arc<[[[f64; 4]; 4]]>,
    /// Upper bound of the spline's height over each 2.5 mm sub-cell, metres, row-major in
    /// (y, x) (spline terrains only).
    spline_bounds_m: Arc<[f64]>,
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
        let (spline_patches_m, spline_bounds_m) = if spline_heights_m.is_empty() {
            (Arc::from([]), Arc::from([]))
        } else {
            let patches = spline_patches_m(&spline_heights_m);
            let bounds = spline_height_bounds_m(&patches);
            (patches.into(), bounds.into())
        };
        Self {
            spec,
            slope,
            book_normal,
            spline_patches_m,
            spline_bounds_m,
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
    /// Used to skip contact work for points that are clearly in the air: on a spline terrain
    /// the bound of the 2.5 mm sub-cells the square about (x, y) overlaps.
    pub fn max_height_near_m(&self, x_m: f64, y_m: f64, radius_m: f64) -> f64 {
        match self.spec {
            TerrainSpec::Spline { .. } => self.spline_bound_near_m(x_m, y_m, radius_m),
            _ => self.ceiling_near_m(x_m, y_m, radius_m),
        }
    }

    /// A bound of the terrain's height within `radius_m` of world (x, y) that does not depend
    /// on a spline's drawn control points, metres: where the hand starts, so that every trial
    /// on a spline terrain starts at the same height whatever the draw.
    pub fn ceiling_near_m(&self, x_m: f64, y_m: f64, radius_m: f64) -> f64 {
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

    /// The largest sub-cell bound over the square of half-side `radius_m` about (x, y),
    /// metres. Outside the control grid the spline holds its edge values (its coordinates
    /// clamp), so the square is clamped to the grid as well.
    fn spline_bound_near_m(&self, x_m: f64, y_m: f64, radius_m: f64) -> f64 {
        let grid = |at_m: f64| {
            let cells = (grid_coordinate(at_m) * BOUND_SUBCELLS_PER_CELL as f64)
                .clamp(0.0, (BOUND_SUBCELLS_PER_SIDE - 1) as f64);
            cells as usize
        };
        if radius_m == 0.0 {
            // A point: its one sub-cell (the dome's pixels ask this, one by one).
            return self.spline_bounds_m[grid(y_m) * BOUND_SUBCELLS_PER_SIDE + grid(x_m)];
        }
        let (first_column, last_column) = (grid(x_m - radius_m), grid(x_m + radius_m));
        let mut highest_m = f64::NEG_INFINITY;
        for row in grid(y_m - radius_m)..=grid(y_m + radius_m) {
            let start = row * BOUND_SUBCELLS_PER_SIDE;
            for &bound_m in &self.spline_bounds_m[start + first_column..=start + last_column] {
                highest_m = highest_m.max(bound_m);
            }
        }
        highest_m
    }

    /// Signed distance of world (x, y) past the book's near edge towards the book, metres
    /// (negative in front of it); `None` on terrains without a book.
    pub fn book_edge_distance_m(&self, x_m: f64, y_m: f64) -> Option<f64> {
        match self.spec {
            TerrainSpec::Book { edge_x_m, .. } => Some(self.past_book_edge_m(edge_x_m, x_m, y_m)),
            _ => None,
        }
    }

    /// Signed distance of world (x, y) past the book's near edge towards the book, metres.
    fn past_book_edge_m(&self, edge_x_m: f64, x_m: f64, y_m: f64) -> f64 {
        let [nx, ny] = self.book_normal;
        (x_m - edge_x_m) * nx + y_m * ny
    }

    fn spline_height_m(&self, x_m: f64, y_m: f64) -> f64 {
        let last = (SPLINE_POINTS_PER_SIDE - 1) as f64;
        let gx = grid_coordinate(x_m).clamp(0.0, last);
        let gy = grid_coordinate(y_m).clamp(0.0, last);
        let (ix, tx) = split_cell(gx);
        let (iy, ty) = split_cell(gy);
        let wx = catmull_rom_weights(tx);
        let wy = catmull_rom_weights(ty);
        let patch = &self.spline_patches_m[iy * SPLINE_CELLS_PER_SIDE + ix];
        let mut height = 0.0;
        for (row, weight_y) in patch.iter().zip(&wy) {
            for (control_m, weight_x) in row.iter().zip(&wx) {
                height += weight_x * weight_y * control_m;
            }
        }
        height
    }
}

/// World coordinate `at_m` in control-point spacings from the grid's first point (unclamped).
fn grid_coordinate(at_m: f64) -> f64 {
    at_m / SPLINE_SPACING_M + (SPLINE_POINTS_PER_SIDE - 1) as f64 * 0.5
}

/// Indices of the four control points a cell's Catmull-Rom patch uses along one axis (the
/// grid's edge points repeated past it).
fn control_indices(cell: usize) -> [usize; 4] {
    std::array::from_fn(|k| clamp_index(cell as isize + k as isize - 1))
}

fn split_cell(grid_coordinate: f64) -> (usize, f64) {
    // The coordinate is clamped to >= 0, where truncation is the floor (and needs no call).
    let cell = (grid_coordinate as usize).min(SPLINE_POINTS_PER_SIDE - 2);
    (cell, grid_coordinate - cell as f64)
}

fn clamp_index(index: isize) -> usize {
    index.clamp(0, SPLINE_POINTS_PER_SIDE as isize - 1) as usize
}

/// Power-basis coefficients of the four Catmull-Rom weights: weight k is
/// `sum_a CATMULL_ROM_POWER[k][a] t^a` (the same polynomials as [`catmull_rom_weights`]).
const CATMULL_ROM_POWER: [[f64; 4]; 4] = [
    [0.0, -0.5, 1.0, -0.5],
    [1.0, 0.0, -2.5, 1.5],
    [0.0, 0.5, 2.0, -1.5],
    [0.0, 0.0, -0.5, 0.5],
];

/// Bernstein coefficients over t in [t0, t1] of each Catmull-Rom weight: `[j][k]` is the
/// j-th coefficient of weight k. A cubic's j-th coefficient on [t0, t1] is its blossom at
/// (t0 three minus j times, t1 j times).
fn catmull_rom_bernstein(t0: f64, t1: f64) -> [[f64; 4]; 4] {
    std::array::from_fn(|j| {
        let arguments: [f64; 3] = std::array::from_fn(|i| if i < j { t1 } else { t0 });
        let [u1, u2, u3] = arguments;
        let symmetric = [
            1.0,
            (u1 + u2 + u3) / 3.0,
            (u1 * u2 + u1 * u3 + u2 * u3) / 3.0,
            u1 * u2 * u3,
        ];
        std::array::from_fn(|k| (0..4).map(|a| CATMULL_ROM_POWER[k][a] * symmetric[a]).sum())
    })
}

/// The 4 x 4 control heights of each cell's Catmull-Rom patch (the grid's edge points
/// repeated past it), cells row-major in (y, x).
fn spline_patches_m(heights_m: &[f64]) -> Vec<[[f64; 4]; 4]> {
    (0..SPLINE_CELLS_PER_SIDE * SPLINE_CELLS_PER_SIDE)
        .map(|cell| {
            let columns = control_indices(cell % SPLINE_CELLS_PER_SIDE);
            let rows = control_indices(cell / SPLINE_CELLS_PER_SIDE);
            rows.map(|y| columns.map(|x| heights_m[y * SPLINE_POINTS_PER_SIDE + x]))
        })
        .collect()
}

/// An upper bound of the spline's height over each sub-cell of the cells' `patches_m`: the
/// largest of the bicubic patch's Bernstein coefficients there (a Bernstein polynomial lies
/// within the hull of its coefficients), plus [`BOUND_MARGIN_M`].
fn spline_height_bounds_m(patches_m: &[[[f64; 4]; 4]]) -> Vec<f64> {
    let step = 1.0 / BOUND_SUBCELLS_PER_CELL as f64;
    let pieces: Vec<[[f64; 4]; 4]> = (0..BOUND_SUBCELLS_PER_CELL)
        .map(|i| catmull_rom_bernstein(i as f64 * step, (i + 1) as f64 * step))
        .collect();
    let mut bounds = vec![0.0; BOUND_SUBCELLS_PER_SIDE * BOUND_SUBCELLS_PER_SIDE];
    for cell_y in 0..SPLINE_CELLS_PER_SIDE {
        for cell_x in 0..SPLINE_CELLS_PER_SIDE {
            let control = &patches_m[cell_y * SPLINE_CELLS_PER_SIDE + cell_x];
            for (sub_y, by) in pieces.iter().enumerate() {
                // Rows of the patch's coefficients: by * control, one per Bernstein index in y.
                let rows: [[f64; 4]; 4] = std::array::from_fn(|j| {
                    std::array::from_fn(|column| {
                        (0..4).map(|r| by[j][r] * control[r][column]).sum()
                    })
                });
                for (sub_x, bx) in pieces.iter().enumerate() {
                    let mut highest = f64::NEG_INFINITY;
                    for row in &rows {
                        for bx_i in bx {
                            let coefficient: f64 = (0..4).map(|c| bx_i[c] * row[c]).sum();
                            highest = highest.max(coefficient);
                        }
                    }
                    let y = cell_y * BOUND_SUBCELLS_PER_CELL + sub_y;
                    let x = cell_x * BOUND_SUBCELLS_PER_CELL + sub_x;
                    bounds[y * BOUND_SUBCELLS_PER_SIDE + x] = highest + BOUND_MARGIN_M;
                }
            }
        }
    }
    bounds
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
        // The cell whose corner is the centre point holds it second in its patch's second row.
        let control = terrain.spline_patches_m[centre * SPLINE_CELLS_PER_SIDE + centre][1][1];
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
    fn spline_bounds_hold_every_height_and_stay_close_to_them() {
        let terrain = Terrain::new(TerrainSpec::Spline { seed: 11 });
        let mut worst_excess_m = 0.0f64;
        let mut total_excess_m = 0.0;
        for i in 0..300 {
            for j in 0..300 {
                // Past the grid's edge as well (x, y within +-0.33 m; the grid spans +-0.3).
                let (x, y) = (-0.33 + i as f64 * 0.0022, -0.33 + j as f64 * 0.0022);
                let height = terrain.height_m(x, y);
                let bound = terrain.max_height_near_m(x, y, 0.0);
                assert!(
                    bound >= height,
                    "({x}, {y}): bound {bound} < height {height}"
                );
                worst_excess_m = worst_excess_m.max(bound - height);
                total_excess_m += bound - height;
                let near = terrain.max_height_near_m(x - 0.004, y + 0.003, 0.006);
                assert!(near >= height, "({x}, {y}) within 6 mm of its neighbour");
            }
        }
        // Tight enough to skip the domes' points clear of the surface: the bound of a 2.5 mm
        // sub-cell lies within what the spline rises across it (the loose bound is 37.5 mm
        // everywhere).
        let mean_excess_m = total_excess_m / 90_000.0;
        assert!(
            worst_excess_m < 0.003,
            "bound exceeds the height by {worst_excess_m} m"
        );
        assert!(
            mean_excess_m < 0.0006,
            "bound exceeds the height by {mean_excess_m} m on average"
        );
        assert_eq!(
            terrain.ceiling_near_m(0.0, 0.0, 0.01),
            SPLINE_MAX_HEIGHT_M * 1.25
        );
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
