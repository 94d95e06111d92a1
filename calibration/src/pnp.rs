//! Extrinsics by PnP with known intrinsics: a closed-form start (DLT on undistorted rays for
//! non-coplanar points, a homography for coplanar ones), refined by Levenberg-Marquardt on the
//! reprojection error in pixels, like OpenCV's `solvePnP(..., SOLVEPNP_ITERATIVE)`.

use nalgebra::{
    DMatrix, Isometry3, Matrix3, Matrix6, Point2, Point3, Rotation3, SMatrix, Translation3,
    UnitQuaternion, Vector2, Vector3, Vector6,
};
use serde::{Deserialize, Serialize};

use crate::camera::CameraIntrinsics;

/// Why PnP failed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PnpError {
    /// Object and image point lists differ in length.
    #[error("PnP: {object} object points but {image} image points")]
    LengthMismatch {
        /// Object point count.
        object: usize,
        /// Image point count.
        image: usize,
    },
    /// Fewer than the 4 (coplanar) or 6 (general) points PnP needs.
    #[error("PnP: {0} points are too few (need >= 6, or >= 4 when coplanar)")]
    TooFewPoints(usize),
    /// A pixel lies outside the lens model's field.
    #[error("PnP: image point {index} ({u:.1}, {v:.1}) px cannot be undistorted")]
    Undistortable {
        /// Index of the point.
        index: usize,
        /// Pixel u.
        u: f64,
        /// Pixel v.
        v: f64,
    },
    /// The points are degenerate (collinear, or the linear system has no stable solution).
    #[error("PnP: degenerate point configuration ({0})")]
    Degenerate(String),
}

/// A solved pose with its reprojection residuals.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PnpSolution {
    /// Rodrigues rotation vector of camera_from_sensor (OpenCV's rvec), radians.
    pub rvec: Vector3<f64>,
    /// Translation of camera_from_sensor (OpenCV's tvec), mm.
    pub tvec: Vector3<f64>,
    /// Reprojection error per point (projected - observed), px.
    pub residuals_px: Vec<Vector2<f64>>,
    /// Root mean square of the per-point error norms, px.
    pub rms_px: f64,
    /// Indices of points whose error exceeds 3x the median error (kept in the fit; shown to
    /// the operator).
    pub outliers: Vec<usize>,
    /// Levenberg-Marquardt iterations run.
    pub iterations: usize,
}

impl PnpSolution {
    /// The pose as an isometry: camera_from_sensor.
    pub fn camera_from_sensor(&self) -> Isometry3<f64> {
        isometry_from_rvec_tvec(&self.rvec, &self.tvec)
    }

    /// Per-point error norms, px.
    pub fn residual_norms_px(&self) -> Vec<f64> {
        self.residuals_px.iter().map(|r| r.norm()).collect()
    }
}

/// camera_from_sensor from OpenCV's (rvec, tvec).
pub fn isometry_from_rvec_tvec(rvec: &Vector3<f64>, tvec: &Vector3<f64>) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::from(*tvec),
        UnitQuaternion::from_scaled_axis(*rvec),
    )
}

/// OpenCV's (rvec, tvec) from camera_from_sensor.
pub fn rvec_tvec_from_isometry(
    camera_from_sensor: &Isometry3<f64>,
) -> (Vector3<f64>, Vector3<f64>) {
    (
        camera_from_sensor.rotation.scaled_axis(),
        camera_from_sensor.translation.vector,
    )
}

/// Options of the Levenberg-Marquardt refinement.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PnpOptions {
    /// Iteration cap.
    pub max_iterations: usize,
    /// Stop when the relative cost decrease falls below this.
    pub relative_tolerance: f64,
}

impl Default for PnpOptions {
    fn default() -> Self {
        Self {
            max_iterations: 200,
            relative_tolerance: 1e-15,
        }
    }
}

/// Solves camera_from_sensor from 3D points (sensor frame, mm) and their pixels.
pub fn solve_pnp(
    intrinsics: &CameraIntrinsics,
    object_points_mm: &[Point3<f64>],
    image_points_px: &[Point2<f64>],
) -> Result<PnpSolution, PnpError> {
    solve_pnp_with(
        intrinsics,
        object_points_mm,
        image_points_px,
        PnpOptions::default(),
    )
}

/// [`solve_pnp`] with explicit options.
pub fn solve_pnp_with(
    intrinsics: &CameraIntrinsics,
    object_points_mm: &[Point3<f64>],
    image_points_px: &[Point2<f64>],
    options: PnpOptions,
) -> Result<PnpSolution, PnpError> {
    if object_points_mm.len() != image_points_px.len() {
        return Err(PnpError::LengthMismatch {
            object: object_points_mm.len(),
            image: image_points_px.len(),
        });
    }
    let rays = image_points_px
        .iter()
        .enumerate()
        .map(|(index, p)| {
            intrinsics
                .unproject(p)
                .map(|r| Point2::new(r.x, r.y))
                .ok_or(PnpError::Undistortable {
                    index,
                    u: p.x,
                    v: p.y,
                })
        })
        .collect::<Result<Vec<_>, _>>()?;
    let starts = initial_poses(object_points_mm, &rays)?;
    starts
        .into_iter()
        .map(|start| {
            refine_pose(
                intrinsics,
                object_points_mm,
                image_points_px,
                start,
                options,
            )
        })
        .min_by(|a, b| a.rms_px.total_cmp(&b.rms_px))
        .ok_or_else(|| PnpError::Degenerate("no starting pose".into()))
}

/// Closed-form starting poses: the DLT (non-coplanar points) and the homography of the best
/// fitting plane (exact for coplanar points, a fallback for shallow clouds such as a dome's
/// pins, where the DLT is fragile). Fails only when neither can be computed.
fn initial_poses(
    object: &[Point3<f64>],
    rays: &[Point2<f64>],
) -> Result<Vec<Isometry3<f64>>, PnpError> {
    let n = object.len();
    if n < 4 {
        return Err(PnpError::TooFewPoints(n));
    }
    let planar = initial_pose(object, rays, true);
    if planar_enough(object) {
        return planar.map(|p| vec![p]);
    }
    let dlt = initial_pose(object, rays, false);
    match (dlt, planar) {
        (Ok(a), Ok(b)) => Ok(vec![a, b]),
        (Ok(a), Err(_)) | (Err(_), Ok(a)) => Ok(vec![a]),
        (Err(e), Err(_)) => Err(e),
    }
}

/// Same planarity test idea as OpenCV: a thin point cloud is treated as a plane.
fn planar_enough(object: &[Point3<f64>]) -> bool {
    let (eigenvalues, _) = principal_axes(object);
    eigenvalues[2].max(0.0).sqrt() < 1e-3 * eigenvalues[0].max(0.0).sqrt()
}

/// Eigenvalues (descending) and eigenvectors (columns, same order) of the points' scatter.
fn principal_axes(object: &[Point3<f64>]) -> (Vector3<f64>, Matrix3<f64>) {
    let n = object.len().max(1) as f64;
    let mean = object.iter().fold(Vector3::zeros(), |a, p| a + p.coords) / n;
    let mut scatter = Matrix3::zeros();
    for p in object {
        let d = p.coords - mean;
        scatter += d * d.transpose();
    }
    let eig = scatter.symmetric_eigen();
    let mut order = [0usize, 1, 2];
    order.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
    (
        Vector3::new(
            eig.eigenvalues[order[0]],
            eig.eigenvalues[order[1]],
            eig.eigenvalues[order[2]],
        ),
        Matrix3::from_columns(&[
            eig.eigenvectors.column(order[0]).into_owned(),
            eig.eigenvectors.column(order[1]).into_owned(),
            eig.eigenvectors.column(order[2]).into_owned(),
        ]),
    )
}

/// Closed-form pose from undistorted normalised coordinates: by the homography of the best
/// fitting plane (`planar`, the points projected onto it) or by the DLT.
fn initial_pose(
    object: &[Point3<f64>],
    rays: &[Point2<f64>],
    planar: bool,
) -> Result<Isometry3<f64>, PnpError> {
    let n = object.len();
    let mean = object.iter().fold(Vector3::zeros(), |a, p| a + p.coords) / n as f64;
    let (eigenvalues, axes) = principal_axes(object);
    if eigenvalues[0] <= 0.0 || eigenvalues[1] <= 1e-12 * eigenvalues[0] {
        return Err(PnpError::Degenerate(
            "points are collinear or coincide".into(),
        ));
    }
    if planar {
        let axes = if axes.determinant() < 0.0 {
            Matrix3::from_columns(&[
                axes.column(0).into_owned(),
                axes.column(1).into_owned(),
                -axes.column(2),
            ])
        } else {
            axes
        };
        let rotation = Rotation3::from_matrix_unchecked(axes.transpose());
        let plane_from_sensor = Isometry3::from_parts(
            Translation3::from(-(rotation * mean)),
            UnitQuaternion::from_rotation_matrix(&rotation),
        );
        let in_plane: Vec<Point2<f64>> = object
            .iter()
            .map(|p| (plane_from_sensor * p).xy())
            .collect();
        let camera_from_plane = pose_from_homography(&in_plane, rays)?;
        return Ok(camera_from_plane * plane_from_sensor);
    }
    if n < 6 {
        return Err(PnpError::TooFewPoints(n));
    }
    pose_from_dlt(object, rays, &mean)
}

/// Hartley-normalised DLT for P = [R | t] on normalised coordinates, then the nearest rotation.
fn pose_from_dlt(
    object: &[Point3<f64>],
    rays: &[Point2<f64>],
    mean: &Vector3<f64>,
) -> Result<Isometry3<f64>, PnpError> {
    let n = object.len();
    let scale = (object.iter().map(|p| (p.coords - mean).norm()).sum::<f64>() / n as f64)
        .max(1e-12)
        / 3f64.sqrt();
    let mut a = DMatrix::<f64>::zeros(2 * n, 12);
    for (k, (p, r)) in object.iter().zip(rays).enumerate() {
        let q = (p.coords - mean) / scale;
        let h = [q.x, q.y, q.z, 1.0];
        for j in 0..4 {
            a[(2 * k, j)] = h[j];
            a[(2 * k, 8 + j)] = -r.x * h[j];
            a[(2 * k + 1, 4 + j)] = h[j];
            a[(2 * k + 1, 8 + j)] = -r.y * h[j];
        }
    }
    let p = smallest_right_singular_vector(&a)?;
    // P maps q = (X - mean) / scale: X_c ~ M q + t' = A X + b with A = M / scale.
    let m = Matrix3::new(p[0], p[1], p[2], p[4], p[5], p[6], p[8], p[9], p[10]) / scale;
    let b = Vector3::new(p[3], p[7], p[11]) - m * mean;
    let svd = m.svd(true, true);
    let (u, v_t) = match (svd.u, svd.v_t) {
        (Some(u), Some(v_t)) => (u, v_t),
        _ => {
            return Err(PnpError::Degenerate(
                "SVD of the DLT rotation failed".into(),
            ));
        }
    };
    let sigma_mean = svd.singular_values.sum() / 3.0;
    if sigma_mean <= 1e-300 {
        return Err(PnpError::Degenerate("DLT gave a zero matrix".into()));
    }
    // P's overall sign is free: pick the one that puts the points in front of the camera,
    // then the nearest proper rotation (noise can make the 3x3 block a reflection).
    let in_front = object.iter().filter(|p| (m * p.coords + b).z > 0.0).count();
    let sign = if in_front * 2 >= n { 1.0 } else { -1.0 };
    let factor = sign / sigma_mean;
    let mut rotation = u * v_t * sign;
    if rotation.determinant() < 0.0 {
        rotation = u * Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, -1.0)) * v_t * sign;
    }
    let translation = b * factor;
    let pose = Isometry3::from_parts(
        Translation3::from(translation),
        UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(rotation)),
    );
    let in_front = object.iter().filter(|p| (pose * *p).z > 0.0).count();
    if in_front * 2 < n {
        return Err(PnpError::Degenerate(
            "DLT put the points behind the camera".into(),
        ));
    }
    Ok(pose)
}

/// Right singular vector of the smallest singular value of `a` (m x k, m >= k) via A^T A.
fn smallest_right_singular_vector(a: &DMatrix<f64>) -> Result<Vec<f64>, PnpError> {
    let ata = a.transpose() * a;
    let eig = ata.symmetric_eigen();
    let (index, _) = eig
        .eigenvalues
        .iter()
        .enumerate()
        .min_by(|x, y| x.1.total_cmp(y.1))
        .ok_or_else(|| PnpError::Degenerate("empty system".into()))?;
    Ok(eig.eigenvectors.column(index).iter().copied().collect())
}

/// Pose of a plane (points with z = 0) from the homography to normalised image coordinates.
fn pose_from_homography(
    planar: &[Point2<f64>],
    rays: &[Point2<f64>],
) -> Result<Isometry3<f64>, PnpError> {
    let n = planar.len();
    let mut a = DMatrix::<f64>::zeros(2 * n, 9);
    for (k, (p, r)) in planar.iter().zip(rays).enumerate() {
        let h = [p.x, p.y, 1.0];
        for j in 0..3 {
            a[(2 * k, j)] = h[j];
            a[(2 * k, 6 + j)] = -r.x * h[j];
            a[(2 * k + 1, 3 + j)] = h[j];
            a[(2 * k + 1, 6 + j)] = -r.y * h[j];
        }
    }
    let h = smallest_right_singular_vector(&a)?;
    let hm = Matrix3::new(h[0], h[1], h[2], h[3], h[4], h[5], h[6], h[7], h[8]);
    let c0 = hm.column(0).into_owned();
    let c1 = hm.column(1).into_owned();
    let mut lambda = 2.0 / (c0.norm() + c1.norm());
    if (hm.column(2) * lambda).z < 0.0 {
        lambda = -lambda;
    }
    let r0 = c0 * lambda;
    let r1 = c1 * lambda;
    let approx = Matrix3::from_columns(&[r0, r1, r0.cross(&r1)]);
    let svd = approx.svd(true, true);
    let (u, v_t) = match (svd.u, svd.v_t) {
        (Some(u), Some(v_t)) => (u, v_t),
        _ => return Err(PnpError::Degenerate("SVD of the homography failed".into())),
    };
    let mut rotation = u * v_t;
    if rotation.determinant() < 0.0 {
        rotation = u * Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, -1.0)) * v_t;
    }
    Ok(Isometry3::from_parts(
        Translation3::from(hm.column(2) * lambda),
        UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(rotation)),
    ))
}

/// How a sensor-frame point maps to a pixel under a pose: straight rays
/// ([`StraightRays`]) or, for example, rays refracted by the elastomer
/// ([`crate::refraction::RefractedRays`]).
pub trait PointModel {
    /// Pixel of `point_sensor_mm` under `camera_from_sensor`, None when it cannot be seen.
    fn project(
        &self,
        camera_from_sensor: &Isometry3<f64>,
        point_sensor_mm: &Point3<f64>,
    ) -> Option<Point2<f64>>;

    /// The pixel and its derivative with respect to a left perturbation
    /// [rotation vector; translation] of the pose (px per rad, px per mm). The default
    /// differentiates [`PointModel::project`] numerically (central differences).
    fn project_with_pose_jacobian(
        &self,
        camera_from_sensor: &Isometry3<f64>,
        point_sensor_mm: &Point3<f64>,
    ) -> Option<(Point2<f64>, SMatrix<f64, 2, 6>)> {
        let pixel = self.project(camera_from_sensor, point_sensor_mm)?;
        let mut jacobian = SMatrix::<f64, 2, 6>::zeros();
        let h = 1e-6;
        for k in 0..6 {
            let mut step = Vector6::zeros();
            step[k] = h;
            let plus = self.project(&perturbed(camera_from_sensor, &step), point_sensor_mm)?;
            let minus = self.project(&perturbed(camera_from_sensor, &-step), point_sensor_mm)?;
            jacobian.set_column(k, &((plus - minus) / (2.0 * h)));
        }
        Some((pixel, jacobian))
    }
}

/// Left perturbation of a pose: exp([w]) * pose, then + t.
fn perturbed(pose: &Isometry3<f64>, step: &Vector6<f64>) -> Isometry3<f64> {
    let rotation = UnitQuaternion::from_scaled_axis(step.fixed_rows::<3>(0).into_owned());
    Isometry3::from_parts(
        Translation3::from(rotation * pose.translation.vector + step.fixed_rows::<3>(3)),
        rotation * pose.rotation,
    )
}

/// The pinhole camera with distortion and straight rays (the paper's model, OpenCV's).
#[derive(Debug, Clone, Copy)]
pub struct StraightRays<'a>(pub &'a CameraIntrinsics);

impl PointModel for StraightRays<'_> {
    fn project(
        &self,
        camera_from_sensor: &Isometry3<f64>,
        point_sensor_mm: &Point3<f64>,
    ) -> Option<Point2<f64>> {
        self.0.project(&(camera_from_sensor * point_sensor_mm))
    }

    fn project_with_pose_jacobian(
        &self,
        camera_from_sensor: &Isometry3<f64>,
        point_sensor_mm: &Point3<f64>,
    ) -> Option<(Point2<f64>, SMatrix<f64, 2, 6>)> {
        let in_camera = camera_from_sensor * point_sensor_mm;
        let (pixel, d_pixel) = self.0.project_with_jacobian(&in_camera)?;
        // d(exp(w) X_c + dt)/d(w, dt) = [-[X_c]x, I]
        let c = in_camera.coords;
        let skew = Matrix3::new(0.0, -c.z, c.y, c.z, 0.0, -c.x, -c.y, c.x, 0.0);
        let mut block = SMatrix::<f64, 2, 6>::zeros();
        block
            .fixed_view_mut::<2, 3>(0, 0)
            .copy_from(&(d_pixel * -skew));
        block.fixed_view_mut::<2, 3>(0, 3).copy_from(&d_pixel);
        Some((pixel, block))
    }
}

/// Residuals (projected - observed, px) and their pose Jacobians. Points that cannot be
/// projected get a large constant residual and zero Jacobian.
fn residuals_and_jacobian(
    model: &dyn PointModel,
    object: &[Point3<f64>],
    image: &[Point2<f64>],
    pose: &Isometry3<f64>,
    jacobian: Option<&mut Vec<SMatrix<f64, 2, 6>>>,
) -> Vec<Vector2<f64>> {
    let mut residuals = Vec::with_capacity(object.len());
    let mut jacobians = jacobian;
    for (p, observed) in object.iter().zip(image) {
        let projected = match jacobians.as_deref_mut() {
            Some(j) => model
                .project_with_pose_jacobian(pose, p)
                .map(|(pixel, block)| {
                    j.push(block);
                    pixel
                }),
            None => model.project(pose, p),
        };
        match projected {
            Some(pixel) => residuals.push(pixel - observed),
            None => {
                residuals.push(Vector2::new(1e4, 1e4));
                if let Some(j) = jacobians.as_deref_mut() {
                    j.push(SMatrix::zeros());
                }
            }
        }
    }
    residuals
}

fn cost(residuals: &[Vector2<f64>]) -> f64 {
    residuals.iter().map(|r| r.norm_squared()).sum()
}

/// Levenberg-Marquardt on the pixel reprojection error from a starting pose (straight rays).
pub fn refine_pose(
    intrinsics: &CameraIntrinsics,
    object_points_mm: &[Point3<f64>],
    image_points_px: &[Point2<f64>],
    start: Isometry3<f64>,
    options: PnpOptions,
) -> PnpSolution {
    refine_pose_with_model(
        &StraightRays(intrinsics),
        object_points_mm,
        image_points_px,
        start,
        options,
    )
}

/// Levenberg-Marquardt on the pixel reprojection error of any [`PointModel`].
pub fn refine_pose_with_model(
    model: &dyn PointModel,
    object_points_mm: &[Point3<f64>],
    image_points_px: &[Point2<f64>],
    start: Isometry3<f64>,
    options: PnpOptions,
) -> PnpSolution {
    let mut pose = start;
    let mut jac = Vec::with_capacity(object_points_mm.len());
    let mut residuals = residuals_and_jacobian(
        model,
        object_points_mm,
        image_points_px,
        &pose,
        Some(&mut jac),
    );
    let mut current = cost(&residuals);
    let mut lambda = 1e-3;
    let mut iterations = 0;
    while iterations < options.max_iterations {
        iterations += 1;
        let mut jtj = Matrix6::<f64>::zeros();
        let mut jtr = Vector6::<f64>::zeros();
        for (j, r) in jac.iter().zip(&residuals) {
            jtj += j.transpose() * j;
            jtr += j.transpose() * r;
        }
        let mut improved = false;
        for _ in 0..30 {
            let mut damped = jtj;
            for d in 0..6 {
                damped[(d, d)] += lambda * jtj[(d, d)].max(1e-12);
            }
            let Some(step) = damped.cholesky().map(|c| c.solve(&-jtr)) else {
                lambda *= 10.0;
                continue;
            };
            let candidate = perturbed(&pose, &step);
            let candidate_residuals =
                residuals_and_jacobian(model, object_points_mm, image_points_px, &candidate, None);
            let candidate_cost = cost(&candidate_residuals);
            if candidate_cost <= current {
                let relative = (current - candidate_cost) / current.max(1e-300);
                pose = candidate;
                current = candidate_cost;
                lambda = (lambda * 0.1).max(1e-12);
                improved = relative > options.relative_tolerance
                    && step.norm() > 1e-14 * (1.0 + pose.translation.vector.norm());
                break;
            }
            lambda *= 10.0;
        }
        jac.clear();
        residuals = residuals_and_jacobian(
            model,
            object_points_mm,
            image_points_px,
            &pose,
            Some(&mut jac),
        );
        if !improved {
            break;
        }
    }
    let norms: Vec<f64> = residuals.iter().map(|r| r.norm()).collect();
    let rms_px = (norms.iter().map(|e| e * e).sum::<f64>() / norms.len().max(1) as f64).sqrt();
    let mut sorted = norms.clone();
    sorted.sort_by(f64::total_cmp);
    let median = sorted.get(sorted.len() / 2).copied().unwrap_or(0.0);
    let outliers = norms
        .iter()
        .enumerate()
        .filter(|(_, e)| **e > 3.0 * median && median > 0.0)
        .map(|(i, _)| i)
        .collect();
    let (rvec, tvec) = rvec_tvec_from_isometry(&pose);
    PnpSolution {
        rvec,
        tvec,
        residuals_px: residuals,
        rms_px,
        outliers,
        iterations,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_support::rtac_intrinsics;

    fn jig_like_points() -> Vec<Point3<f64>> {
        let mut points = vec![Point3::new(0.0, 0.0, 20.5)];
        for (ring, (r, z)) in [(4.45, 19.8), (8.47, 17.77), (11.68, 14.6), (13.75, 10.6)]
            .iter()
            .enumerate()
        {
            let count = if ring == 0 { 4 } else { 8 };
            for k in 0..count {
                let a = std::f64::consts::TAU * k as f64 / count as f64;
                points.push(Point3::new(r * a.cos(), r * a.sin(), *z));
            }
        }
        points
    }

    #[test]
    fn recovers_a_known_pose_exactly_and_with_noise() {
        let cam = rtac_intrinsics();
        let truth = isometry_from_rvec_tvec(
            &Vector3::new(0.0148, 0.0051, 1.5923),
            &Vector3::new(0.1806, -0.9828, 7.0911),
        );
        let object = jig_like_points();
        let image: Vec<Point2<f64>> = object
            .iter()
            .map(|p| cam.project(&(truth * p)).unwrap())
            .collect();
        let solution = solve_pnp(&cam, &object, &image).unwrap();
        assert!(solution.rms_px < 1e-8, "{}", solution.rms_px);
        assert!((solution.rvec - truth.rotation.scaled_axis()).norm() < 1e-9);
        assert!((solution.tvec - truth.translation.vector).norm() < 1e-8);
        assert!(solution.outliers.is_empty());
        // A gross error on one point is flagged, not dropped.
        let mut corrupted = image.clone();
        corrupted[7].x += 25.0;
        let noisy = solve_pnp(&cam, &object, &corrupted).unwrap();
        assert_eq!(noisy.residuals_px.len(), object.len());
        assert!(noisy.outliers.contains(&7), "{:?}", noisy.outliers);
    }

    #[test]
    fn planar_points_use_the_homography_start() {
        let cam = rtac_intrinsics();
        let truth =
            isometry_from_rvec_tvec(&Vector3::new(0.1, -0.2, 0.3), &Vector3::new(1.0, 2.0, 30.0));
        let object: Vec<Point3<f64>> = (0..12)
            .map(|k| {
                let a = k as f64 * 0.5;
                Point3::new(8.0 * a.cos() + k as f64 * 0.3, 6.0 * a.sin(), 0.0)
            })
            .collect();
        let image: Vec<Point2<f64>> = object
            .iter()
            .map(|p| cam.project(&(truth * p)).unwrap())
            .collect();
        let solution = solve_pnp(&cam, &object, &image).unwrap();
        assert!(solution.rms_px < 1e-8);
        assert!((solution.tvec - truth.translation.vector).norm() < 1e-7);
        assert!(matches!(
            solve_pnp(&cam, &object[..3], &image[..3]),
            Err(PnpError::TooFewPoints(3))
        ));
    }
}
