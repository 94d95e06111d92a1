//! Dome geometry of the elastomer in the sensor frame (millimetres): an analytic ellipsoid cap
//! or a triangle mesh (OBJ) with a bounding-volume hierarchy for ray casting.
//!
//! Sensor frame (the paper's and the dataset's): z along the dome axis, origin on the axis at
//! the bottom face of the sensor body. The real R-Tac mesh is an exact sphere cap of radius
//! 15.1 mm centred at z = 6.0 mm (apex at z = 21.1 mm), see [`AnalyticDome::rtac_default`].

use std::path::Path;

use nalgebra::{Point3, Vector3};
use serde::{Deserialize, Serialize};

/// Why a mesh could not be loaded.
#[derive(Debug, thiserror::Error)]
pub enum MeshError {
    /// The file could not be read.
    #[error("cannot read mesh {path}: {source}")]
    Io {
        /// File path.
        path: String,
        /// Underlying error.
        source: std::io::Error,
    },
    /// A line could not be parsed.
    #[error("mesh {path}, line {line}: {message}")]
    Parse {
        /// File path.
        path: String,
        /// 1-based line number.
        line: usize,
        /// What is wrong.
        message: String,
    },
    /// No triangle is left (empty file, or the filter removed everything).
    #[error("mesh {0} has no triangles")]
    Empty(String),
}

/// Ellipsoid cap about the sensor z axis: (x^2 + y^2) / a^2 + (z - z0)^2 / c^2 = 1, z >= base.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct AnalyticDome {
    /// Semi-axis a in the xy plane, mm.
    pub radial_semi_axis_mm: f64,
    /// Semi-axis c along z, mm.
    pub axial_semi_axis_mm: f64,
    /// z of the ellipsoid centre z0, mm.
    pub centre_z_mm: f64,
    /// The cap keeps points with z >= this, mm (the elastomer's base plane).
    pub base_z_mm: f64,
}

impl AnalyticDome {
    /// The R-Tac elastomer fitted to the dataset's `dome_surface.obj`: a sphere of radius
    /// 15.1 mm centred on the axis at z = 6.0 mm, cut at its equator (apex at z = 21.1 mm,
    /// base radius 15.1 mm). The 5865 dome vertices fit it to 7e-7 mm (largest deviation).
    pub fn rtac_default() -> Self {
        Self {
            radial_semi_axis_mm: 15.1,
            axial_semi_axis_mm: 15.1,
            centre_z_mm: 6.0,
            base_z_mm: 6.0,
        }
    }

    /// Apex (top point on the axis) z, mm.
    pub fn apex_z_mm(&self) -> f64 {
        self.centre_z_mm + self.axial_semi_axis_mm
    }

    /// Point mapped to the unit sphere: (x / a, y / a, (z - z0) / c).
    fn scaled(&self, p: &Point3<f64>) -> Vector3<f64> {
        Vector3::new(
            p.x / self.radial_semi_axis_mm,
            p.y / self.radial_semi_axis_mm,
            (p.z - self.centre_z_mm) / self.axial_semi_axis_mm,
        )
    }

    fn intersect(&self, origin: &Point3<f64>, direction: &Vector3<f64>) -> Option<f64> {
        let o = self.scaled(origin);
        let d = Vector3::new(
            direction.x / self.radial_semi_axis_mm,
            direction.y / self.radial_semi_axis_mm,
            direction.z / self.axial_semi_axis_mm,
        );
        let a = d.norm_squared();
        if a == 0.0 {
            return None;
        }
        let b = o.dot(&d);
        let c = o.norm_squared() - 1.0;
        let disc = b * b - a * c;
        if disc < 0.0 {
            return None;
        }
        let sq = disc.sqrt();
        // Numerically stable pair of roots.
        let q = -(b + b.signum() * sq);
        let (t1, t2) = if q == 0.0 {
            (0.0, 0.0)
        } else {
            let (r1, r2) = (q / a, c / q);
            (r1.min(r2), r1.max(r2))
        };
        [t1, t2]
            .into_iter()
            .find(|&t| t > 1e-9 && origin.z + t * direction.z >= self.base_z_mm - 1e-9)
    }

    fn normal(&self, p: &Point3<f64>) -> Vector3<f64> {
        let a2 = self.radial_semi_axis_mm * self.radial_semi_axis_mm;
        let c2 = self.axial_semi_axis_mm * self.axial_semi_axis_mm;
        Vector3::new(p.x / a2, p.y / a2, (p.z - self.centre_z_mm) / c2).normalize()
    }

    /// Signed distance approximation, mm: positive outside the ellipsoid (exact for a sphere).
    pub fn signed_distance_mm(&self, p: &Point3<f64>) -> f64 {
        let s = self.scaled(p);
        let f = s.norm();
        let scale = self.radial_semi_axis_mm.min(self.axial_semi_axis_mm);
        (f - 1.0) * scale
    }
}

/// Axis-aligned box, mm.
#[derive(Debug, Clone, Copy)]
struct Aabb {
    min: Point3<f64>,
    max: Point3<f64>,
}

impl Aabb {
    fn empty() -> Self {
        Self {
            min: Point3::new(f64::INFINITY, f64::INFINITY, f64::INFINITY),
            max: Point3::new(f64::NEG_INFINITY, f64::NEG_INFINITY, f64::NEG_INFINITY),
        }
    }

    fn grow(&mut self, p: &Point3<f64>) {
        self.min = self.min.inf(p);
        self.max = self.max.sup(p);
    }

    fn merge(&mut self, other: &Aabb) {
        self.min = self.min.inf(&other.min);
        self.max = self.max.sup(&other.max);
    }

    /// Entry distance of the ray (slab test), None when missed or farther than `t_max`.
    fn hit(&self, origin: &Point3<f64>, inv_dir: &Vector3<f64>, t_max: f64) -> Option<f64> {
        let mut t0 = 0.0_f64;
        let mut t1 = t_max;
        for axis in 0..3 {
            let a = (self.min[axis] - origin[axis]) * inv_dir[axis];
            let b = (self.max[axis] - origin[axis]) * inv_dir[axis];
            let (lo, hi) = if a < b { (a, b) } else { (b, a) };
            // NaN (0 * inf) leaves the bound unchanged, which is the right answer for a ray
            // lying in the slab's plane.
            t0 = if lo > t0 { lo } else { t0 };
            t1 = if hi < t1 { hi } else { t1 };
            if t0 > t1 {
                return None;
            }
        }
        Some(t0)
    }

    fn distance_squared(&self, p: &Point3<f64>) -> f64 {
        let mut d2 = 0.0;
        for axis in 0..3 {
            let d = (self.min[axis] - p[axis])
                .max(p[axis] - self.max[axis])
                .max(0.0);
            d2 += d * d;
        }
        d2
    }
}

/// One BVH node: a box and either two children or a range of triangles.
#[derive(Debug, Clone)]
struct BvhNode {
    bounds: Aabb,
    /// For a leaf: first index into `order`; for an inner node: index of the left child
    /// (the right child is `left + 1`).
    start_or_left: u32,
    /// Triangle count for a leaf, 0 for an inner node.
    count: u32,
}

/// Triangles per BVH leaf.
const BVH_LEAF_SIZE: usize = 4;

/// Triangle mesh (mm) with per-vertex normals and a BVH for ray casting.
#[derive(Debug, Clone)]
pub struct TriangleMesh {
    vertices: Vec<Point3<f64>>,
    triangles: Vec<[u32; 3]>,
    vertex_normals: Vec<Vector3<f64>>,
    nodes: Vec<BvhNode>,
    /// Triangle indices in BVH leaf order.
    order: Vec<u32>,
}

impl TriangleMesh {
    /// Builds a mesh from vertices (mm) and triangles (vertex indices).
    ///
    /// Vertex normals are area-weighted face normals, oriented away from the vertex centroid
    /// (right for a convex dome whatever the file's winding).
    pub fn new(vertices: Vec<Point3<f64>>, triangles: Vec<[u32; 3]>) -> Result<Self, MeshError> {
        if triangles.is_empty() {
            return Err(MeshError::Empty("(in memory)".into()));
        }
        let n = vertices.len() as u32;
        if let Some(bad) = triangles.iter().flatten().find(|&&i| i >= n) {
            return Err(MeshError::Parse {
                path: "(in memory)".into(),
                line: 0,
                message: format!("vertex index {bad} out of range ({n} vertices)"),
            });
        }
        let centroid = vertices
            .iter()
            .fold(Vector3::zeros(), |acc, v| acc + v.coords)
            / vertices.len().max(1) as f64;
        let mut vertex_normals = vec![Vector3::zeros(); vertices.len()];
        for tri in &triangles {
            let [a, b, c] = tri.map(|i| vertices[i as usize]);
            let mut face = (b - a).cross(&(c - a));
            let middle = (a.coords + b.coords + c.coords) / 3.0;
            if face.dot(&(middle - centroid)) < 0.0 {
                face = -face;
            }
            for &i in tri {
                vertex_normals[i as usize] += face;
            }
        }
        for normal in &mut vertex_normals {
            *normal = normal.try_normalize(1e-300).unwrap_or_else(Vector3::z);
        }
        let mut mesh = Self {
            vertices,
            triangles,
            vertex_normals,
            nodes: Vec::new(),
            order: Vec::new(),
        };
        mesh.build_bvh();
        Ok(mesh)
    }

    /// Loads a Wavefront OBJ (only `v` and `f` records are used; polygons are fanned into
    /// triangles; `f` indices may be `i`, `i/t`, `i/t/n`, `i//n` and negative).
    pub fn load_obj(path: &Path) -> Result<Self, MeshError> {
        let shown = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|source| MeshError::Io {
            path: shown.clone(),
            source,
        })?;
        let parse_error = |line: usize, message: String| MeshError::Parse {
            path: shown.clone(),
            line,
            message,
        };
        let mut vertices = Vec::new();
        let mut triangles = Vec::new();
        for (index, line) in text.lines().enumerate() {
            let line_no = index + 1;
            let mut fields = line.split_whitespace();
            match fields.next() {
                Some("v") => {
                    let mut xyz = [0.0; 3];
                    for value in &mut xyz {
                        let field = fields
                            .next()
                            .ok_or_else(|| parse_error(line_no, "vertex with < 3 values".into()))?;
                        *value = field
                            .parse::<f64>()
                            .ok()
                            .filter(|v| v.is_finite())
                            .ok_or_else(|| parse_error(line_no, format!("bad number {field:?}")))?;
                    }
                    vertices.push(Point3::from(xyz));
                }
                Some("f") => {
                    let mut corners = Vec::with_capacity(4);
                    for field in fields {
                        let first = field.split('/').next().unwrap_or("");
                        let raw: i64 = first
                            .parse()
                            .map_err(|_| parse_error(line_no, format!("bad index {field:?}")))?;
                        let resolved = if raw > 0 {
                            raw - 1
                        } else {
                            vertices.len() as i64 + raw
                        };
                        if raw == 0 || resolved < 0 || resolved >= vertices.len() as i64 {
                            return Err(parse_error(
                                line_no,
                                format!("index {raw} out of range ({} vertices)", vertices.len()),
                            ));
                        }
                        corners.push(resolved as u32);
                    }
                    if corners.len() < 3 {
                        return Err(parse_error(line_no, "face with < 3 corners".into()));
                    }
                    for k in 1..corners.len() - 1 {
                        triangles.push([corners[0], corners[k], corners[k + 1]]);
                    }
                }
                _ => {}
            }
        }
        if triangles.is_empty() {
            return Err(MeshError::Empty(shown));
        }
        Self::new(vertices, triangles).map_err(|e| match e {
            MeshError::Parse { line, message, .. } => MeshError::Parse {
                path: shown.clone(),
                line,
                message,
            },
            MeshError::Empty(_) => MeshError::Empty(shown.clone()),
            other => other,
        })
    }

    /// Keeps the triangles all of whose corners satisfy `keep` (e.g. the elastomer part of a
    /// whole-sensor mesh); unused vertices are dropped.
    pub fn retain_vertices(&self, keep: impl Fn(&Point3<f64>) -> bool) -> Result<Self, MeshError> {
        let mut remap = vec![u32::MAX; self.vertices.len()];
        let mut vertices = Vec::new();
        let mut triangles = Vec::new();
        for tri in &self.triangles {
            if tri.iter().all(|&i| keep(&self.vertices[i as usize])) {
                triangles.push(tri.map(|i| {
                    let slot = &mut remap[i as usize];
                    if *slot == u32::MAX {
                        *slot = vertices.len() as u32;
                        vertices.push(self.vertices[i as usize]);
                    }
                    *slot
                }));
            }
        }
        Self::new(vertices, triangles)
    }

    /// Loads the R-Tac `dome_surface.obj` and keeps only the elastomer: corners with
    /// z >= `base_z_mm` - 0.05 and distance from the axis <= `max_radius_mm` + 0.05. The file
    /// also holds the sensor body (flange, housing wall), which the camera must not "see".
    pub fn load_elastomer_obj(
        path: &Path,
        base_z_mm: f64,
        max_radius_mm: f64,
    ) -> Result<Self, MeshError> {
        let whole = Self::load_obj(path)?;
        whole
            .retain_vertices(|p| p.z >= base_z_mm - 0.05 && p.x.hypot(p.y) <= max_radius_mm + 0.05)
            .map_err(|e| match e {
                MeshError::Empty(_) => MeshError::Empty(format!(
                    "{} (after keeping z >= {base_z_mm} mm, r <= {max_radius_mm} mm)",
                    path.display()
                )),
                other => other,
            })
    }

    /// Vertex positions, mm.
    pub fn vertices(&self) -> &[Point3<f64>] {
        &self.vertices
    }

    /// Triangles as vertex indices.
    pub fn triangles(&self) -> &[[u32; 3]] {
        &self.triangles
    }

    fn triangle_bounds(&self, tri: usize) -> Aabb {
        let mut b = Aabb::empty();
        for &i in &self.triangles[tri] {
            b.grow(&self.vertices[i as usize]);
        }
        b
    }

    fn build_bvh(&mut self) {
        let count = self.triangles.len();
        let centroids: Vec<Point3<f64>> = (0..count)
            .map(|t| {
                let [a, b, c] = self.triangles[t].map(|i| self.vertices[i as usize].coords);
                Point3::from((a + b + c) / 3.0)
            })
            .collect();
        let boxes: Vec<Aabb> = (0..count).map(|t| self.triangle_bounds(t)).collect();
        let mut order: Vec<u32> = (0..count as u32).collect();
        let mut nodes = vec![BvhNode {
            bounds: Aabb::empty(),
            start_or_left: 0,
            count: 0,
        }];
        // (node index, start, end) still to split.
        let mut stack = vec![(0usize, 0usize, count)];
        while let Some((node, start, end)) = stack.pop() {
            let mut bounds = Aabb::empty();
            let mut centre_bounds = Aabb::empty();
            for &t in &order[start..end] {
                bounds.merge(&boxes[t as usize]);
                centre_bounds.grow(&centroids[t as usize]);
            }
            nodes[node].bounds = bounds;
            if end - start <= BVH_LEAF_SIZE {
                nodes[node].start_or_left = start as u32;
                nodes[node].count = (end - start) as u32;
                continue;
            }
            let extent = centre_bounds.max - centre_bounds.min;
            let axis = extent.imax();
            let mid = start + (end - start) / 2;
            order[start..end].select_nth_unstable_by(mid - start, |&a, &b| {
                centroids[a as usize][axis].total_cmp(&centroids[b as usize][axis])
            });
            let left = nodes.len();
            for _ in 0..2 {
                nodes.push(BvhNode {
                    bounds: Aabb::empty(),
                    start_or_left: 0,
                    count: 0,
                });
            }
            nodes[node].start_or_left = left as u32;
            stack.push((left, start, mid));
            stack.push((left + 1, mid, end));
        }
        self.nodes = nodes;
        self.order = order;
    }

    /// Möller-Trumbore; returns (t, barycentric u, v) for a hit with t > epsilon.
    fn intersect_triangle(
        &self,
        tri: usize,
        origin: &Point3<f64>,
        direction: &Vector3<f64>,
    ) -> Option<(f64, f64, f64)> {
        let [a, b, c] = self.triangles[tri].map(|i| self.vertices[i as usize]);
        let e1 = b - a;
        let e2 = c - a;
        let p = direction.cross(&e2);
        let det = e1.dot(&p);
        if det.abs() < 1e-14 {
            return None;
        }
        let inv = 1.0 / det;
        let s = origin - a;
        let u = s.dot(&p) * inv;
        if !(-1e-12..=1.0 + 1e-12).contains(&u) {
            return None;
        }
        let q = s.cross(&e1);
        let v = direction.dot(&q) * inv;
        if v < -1e-12 || u + v > 1.0 + 1e-12 {
            return None;
        }
        let t = e2.dot(&q) * inv;
        (t > 1e-9).then_some((t, u, v))
    }

    /// First hit along the ray: (t, triangle, barycentric u, v).
    fn cast(
        &self,
        origin: &Point3<f64>,
        direction: &Vector3<f64>,
    ) -> Option<(f64, usize, f64, f64)> {
        let inv_dir = direction.map(|d| 1.0 / d);
        let mut best: Option<(f64, usize, f64, f64)> = None;
        let mut t_max = f64::INFINITY;
        let mut stack = [0u32; 64];
        let mut depth = 1usize;
        while depth > 0 {
            depth -= 1;
            let node = &self.nodes[stack[depth] as usize];
            if node.bounds.hit(origin, &inv_dir, t_max).is_none() {
                continue;
            }
            if node.count > 0 {
                let start = node.start_or_left as usize;
                for &tri in &self.order[start..start + node.count as usize] {
                    if let Some((t, u, v)) =
                        self.intersect_triangle(tri as usize, origin, direction)
                        && t < t_max
                    {
                        t_max = t;
                        best = Some((t, tri as usize, u, v));
                    }
                }
            } else {
                let left = node.start_or_left as usize;
                // Visit the nearer child first so that t_max shrinks early.
                let near_left = self.nodes[left].bounds.hit(origin, &inv_dir, t_max);
                let near_right = self.nodes[left + 1].bounds.hit(origin, &inv_dir, t_max);
                let (first, second) = match (near_left, near_right) {
                    (Some(l), Some(r)) if r < l => (left + 1, Some(left)),
                    (Some(_), Some(_)) => (left, Some(left + 1)),
                    (Some(_), None) => (left, None),
                    (None, Some(_)) => (left + 1, None),
                    (None, None) => continue,
                };
                if let Some(second) = second
                    && depth < stack.len()
                {
                    stack[depth] = second as u32;
                    depth += 1;
                }
                if depth < stack.len() {
                    stack[depth] = first as u32;
                    depth += 1;
                }
            }
        }
        best
    }

    fn interpolated_normal(&self, tri: usize, u: f64, v: f64) -> Vector3<f64> {
        let [a, b, c] = self.triangles[tri].map(|i| self.vertex_normals[i as usize]);
        (a * (1.0 - u - v) + b * u + c * v)
            .try_normalize(1e-300)
            .unwrap_or(a)
    }

    /// Closest point on triangle `tri` to `p` and its barycentric (u, v) (Ericson, RTCD 5.1.5).
    fn closest_on_triangle(&self, tri: usize, p: &Point3<f64>) -> (Point3<f64>, f64, f64) {
        let [a, b, c] = self.triangles[tri].map(|i| self.vertices[i as usize]);
        let ab = b - a;
        let ac = c - a;
        let ap = p - a;
        let d1 = ab.dot(&ap);
        let d2 = ac.dot(&ap);
        if d1 <= 0.0 && d2 <= 0.0 {
            return (a, 0.0, 0.0);
        }
        let bp = p - b;
        let d3 = ab.dot(&bp);
        let d4 = ac.dot(&bp);
        if d3 >= 0.0 && d4 <= d3 {
            return (b, 1.0, 0.0);
        }
        let vc = d1 * d4 - d3 * d2;
        if vc <= 0.0 && d1 >= 0.0 && d3 <= 0.0 {
            let v = d1 / (d1 - d3);
            return (a + ab * v, v, 0.0);
        }
        let cp = p - c;
        let d5 = ab.dot(&cp);
        let d6 = ac.dot(&cp);
        if d6 >= 0.0 && d5 <= d6 {
            return (c, 0.0, 1.0);
        }
        let vb = d5 * d2 - d1 * d6;
        if vb <= 0.0 && d2 >= 0.0 && d6 <= 0.0 {
            let w = d2 / (d2 - d6);
            return (a + ac * w, 0.0, w);
        }
        let va = d3 * d6 - d5 * d4;
        if va <= 0.0 && (d4 - d3) >= 0.0 && (d5 - d6) >= 0.0 {
            let w = (d4 - d3) / ((d4 - d3) + (d5 - d6));
            return (b + (c - b) * w, 1.0 - w, w);
        }
        let denom = 1.0 / (va + vb + vc);
        let v = vb * denom;
        let w = vc * denom;
        (a + ab * v + ac * w, v, w)
    }

    /// Nearest triangle to `p`: (triangle, barycentric u, v).
    fn nearest(&self, p: &Point3<f64>) -> (usize, f64, f64) {
        let mut best = (0usize, 0.0, 0.0);
        let mut best_d2 = f64::INFINITY;
        let mut stack = vec![0u32];
        while let Some(index) = stack.pop() {
            let node = &self.nodes[index as usize];
            if node.bounds.distance_squared(p) >= best_d2 {
                continue;
            }
            if node.count > 0 {
                let start = node.start_or_left as usize;
                for &tri in &self.order[start..start + node.count as usize] {
                    let (q, u, v) = self.closest_on_triangle(tri as usize, p);
                    let d2 = (q - p).norm_squared();
                    if d2 < best_d2 {
                        best_d2 = d2;
                        best = (tri as usize, u, v);
                    }
                }
            } else {
                stack.push(node.start_or_left);
                stack.push(node.start_or_left + 1);
            }
        }
        best
    }
}

/// The elastomer's outer surface: analytic or meshed.
#[derive(Debug, Clone)]
pub enum DomeSurface {
    /// Ellipsoid cap about the z axis.
    Analytic(AnalyticDome),
    /// Triangle mesh (only the elastomer part: every triangle counts as elastomer).
    Mesh(TriangleMesh),
}

impl DomeSurface {
    /// First intersection of the ray `origin + t * direction` (sensor frame, mm) with the dome,
    /// as t in units of the direction's length (t > 0). From a camera below the dome this is the
    /// inner side of the cap; None when the ray misses the elastomer.
    pub fn intersect_ray_sensor(
        &self,
        origin_sensor_mm: &Point3<f64>,
        direction_sensor: &Vector3<f64>,
    ) -> Option<f64> {
        self.intersect_with_normal(origin_sensor_mm, direction_sensor)
            .map(|(t, _)| t)
    }

    /// Like [`DomeSurface::intersect_ray_sensor`] and also the outward unit normal at the hit
    /// (interpolated vertex normals for a mesh).
    pub fn intersect_with_normal(
        &self,
        origin_sensor_mm: &Point3<f64>,
        direction_sensor: &Vector3<f64>,
    ) -> Option<(f64, Vector3<f64>)> {
        match self {
            DomeSurface::Analytic(dome) => {
                let t = dome.intersect(origin_sensor_mm, direction_sensor)?;
                Some((t, dome.normal(&(origin_sensor_mm + direction_sensor * t))))
            }
            DomeSurface::Mesh(mesh) => {
                let (t, tri, u, v) = mesh.cast(origin_sensor_mm, direction_sensor)?;
                Some((t, mesh.interpolated_normal(tri, u, v)))
            }
        }
    }

    /// Outward unit normal of the surface at (or nearest to) a sensor-frame point, mm.
    pub fn normal_at(&self, point_sensor_mm: &Point3<f64>) -> Vector3<f64> {
        match self {
            DomeSurface::Analytic(dome) => dome.normal(point_sensor_mm),
            DomeSurface::Mesh(mesh) => {
                let (tri, u, v) = mesh.nearest(point_sensor_mm);
                mesh.interpolated_normal(tri, u, v)
            }
        }
    }
}

/// Serialisable description of the dome, enough to rebuild a [`DomeSurface`] (stored in the
/// calibration file).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum DomeGeometry {
    /// An analytic ellipsoid cap.
    Analytic(AnalyticDome),
    /// An OBJ mesh on disk, reduced to its elastomer part (see
    /// [`TriangleMesh::load_elastomer_obj`]).
    MeshObj {
        /// Path of the OBJ file.
        path: String,
        /// Lowest z kept, mm.
        base_z_mm: f64,
        /// Largest distance from the axis kept, mm.
        max_radius_mm: f64,
    },
}

impl DomeGeometry {
    /// The R-Tac default: [`AnalyticDome::rtac_default`].
    pub fn rtac_default() -> Self {
        DomeGeometry::Analytic(AnalyticDome::rtac_default())
    }

    /// Builds the surface (loads the mesh for [`DomeGeometry::MeshObj`]).
    pub fn build(&self) -> Result<DomeSurface, MeshError> {
        match self {
            DomeGeometry::Analytic(dome) => Ok(DomeSurface::Analytic(*dome)),
            DomeGeometry::MeshObj {
                path,
                base_z_mm,
                max_radius_mm,
            } => TriangleMesh::load_elastomer_obj(Path::new(path), *base_z_mm, *max_radius_mm)
                .map(DomeSurface::Mesh),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn icosphere_cap(radius: f64, centre_z: f64, subdivisions: usize) -> TriangleMesh {
        // Latitude-longitude sphere, upper half only.
        let rings = 8 * subdivisions;
        let segments = 16 * subdivisions;
        let mut vertices = vec![Point3::new(0.0, 0.0, centre_z + radius)];
        for ring in 1..=rings {
            let polar = std::f64::consts::FRAC_PI_2 * ring as f64 / rings as f64;
            for seg in 0..segments {
                let az = std::f64::consts::TAU * seg as f64 / segments as f64;
                vertices.push(Point3::new(
                    radius * polar.sin() * az.cos(),
                    radius * polar.sin() * az.sin(),
                    centre_z + radius * polar.cos(),
                ));
            }
        }
        let index = |ring: usize, seg: usize| (1 + (ring - 1) * segments + seg % segments) as u32;
        let mut triangles = Vec::new();
        for seg in 0..segments {
            triangles.push([0, index(1, seg), index(1, seg + 1)]);
        }
        for ring in 1..rings {
            for seg in 0..segments {
                let (a, b) = (index(ring, seg), index(ring, seg + 1));
                let (c, d) = (index(ring + 1, seg), index(ring + 1, seg + 1));
                triangles.push([a, c, d]);
                triangles.push([a, d, b]);
            }
        }
        TriangleMesh::new(vertices, triangles).unwrap()
    }

    #[test]
    fn analytic_dome_hit_from_below_is_the_cap() {
        let dome = DomeSurface::Analytic(AnalyticDome::rtac_default());
        let origin = Point3::new(0.0, 0.0, -7.1);
        let t = dome
            .intersect_ray_sensor(&origin, &Vector3::new(0.0, 0.0, 2.0))
            .unwrap();
        assert!((origin.z + 2.0 * t - 21.1).abs() < 1e-12);
        // A slanted ray first crosses the (absent) lower half, then hits the cap.
        let dir = Vector3::new(0.5, 0.2, 1.0);
        let t = dome.intersect_ray_sensor(&origin, &dir).unwrap();
        let p = origin + dir * t;
        assert!(p.z >= 6.0);
        assert!(((p - Point3::new(0.0, 0.0, 6.0)).norm() - 15.1).abs() < 1e-9);
        let n = dome.normal_at(&p);
        assert!((n - (p - Point3::new(0.0, 0.0, 6.0)) / 15.1).norm() < 1e-12);
        // From inside, straight up, and a ray that misses above the rim.
        let inside = Point3::new(1.0, 0.0, 7.0);
        assert!(dome.intersect_ray_sensor(&inside, &Vector3::z()).is_some());
        assert!(
            dome.intersect_ray_sensor(&origin, &Vector3::new(3.0, 0.0, 1.0))
                .is_none()
        );
    }

    #[test]
    fn mesh_dome_matches_the_analytic_sphere() {
        let mesh = DomeSurface::Mesh(icosphere_cap(15.1, 6.0, 6));
        let analytic = DomeSurface::Analytic(AnalyticDome::rtac_default());
        let origin = Point3::new(0.3, -0.2, -7.0);
        let mut hits = 0;
        for i in 0..40 {
            for j in 0..40 {
                let dir = Vector3::new(-0.8 + 0.04 * i as f64, -0.8 + 0.04 * j as f64, 1.0);
                let a = analytic.intersect_with_normal(&origin, &dir);
                let m = mesh.intersect_with_normal(&origin, &dir);
                match (a, m) {
                    (Some((ta, na)), Some((tm, nm))) => {
                        // A facet of a 48-ring sphere lies within ~0.01 mm of the sphere.
                        assert!(((ta - tm) * dir.norm()).abs() < 0.02, "{i} {j}");
                        assert!((na - nm).norm() < 0.01);
                        let p = origin + dir * tm;
                        assert!((mesh.normal_at(&p) - nm).norm() < 0.01);
                        hits += 1;
                    }
                    (None, None) => {}
                    // Grazing the rim may disagree.
                    _ => assert!(dir.xy().norm() > 0.7, "{i} {j}"),
                }
            }
        }
        assert!(hits > 1000);
    }

    #[test]
    fn obj_parser_reads_polygons_and_rejects_bad_indices() {
        let dir = std::env::temp_dir().join(format!("pptac-calib-obj-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let good = dir.join("quad.obj");
        std::fs::write(
            &good,
            "# quad\nv 0 0 1\nv 1 0 1\nv 1 1 1\nv 0 1 1\nvn 0 0 1\nf 1//1 2//1 3//1 -1//1\n",
        )
        .unwrap();
        let mesh = TriangleMesh::load_obj(&good).unwrap();
        assert_eq!(mesh.triangles().len(), 2);
        let surface = DomeSurface::Mesh(mesh);
        let t = surface
            .intersect_ray_sensor(&Point3::new(0.2, 0.7, 0.0), &Vector3::z())
            .unwrap();
        assert!((t - 1.0).abs() < 1e-12);
        // Rebuilt from a calibration file's description, with the filter applied.
        let geometry = DomeGeometry::MeshObj {
            path: good.display().to_string(),
            base_z_mm: 0.5,
            max_radius_mm: 5.0,
        };
        assert!(
            matches!(geometry.build().unwrap(), DomeSurface::Mesh(m) if m.triangles().len() == 2)
        );
        let filtered_out = DomeGeometry::MeshObj {
            path: good.display().to_string(),
            base_z_mm: 2.0,
            max_radius_mm: 5.0,
        };
        let err = filtered_out.build().unwrap_err().to_string();
        assert!(
            err.contains("no triangles") && err.contains("z >= 2"),
            "{err}"
        );
        let bad = dir.join("bad.obj");
        std::fs::write(&bad, "v 0 0 0\nv 1 0 0\nf 1 2 3\n").unwrap();
        let err = TriangleMesh::load_obj(&bad).unwrap_err().to_string();
        assert!(
            err.contains("line 3") && err.contains("out of range"),
            "{err}"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
