//! Surface reference projection D(u, v): which point of the dome each pixel sees.

use nalgebra::{Isometry3, Point2, Point3, Translation3, UnitQuaternion, Vector3};

use crate::camera::CameraIntrinsics;
use crate::dome::DomeSurface;

/// Nominal `camera_from_sensor` of an R-Tac: the camera on the dome axis 7.1 mm below the
/// sensor origin (13.1 mm below the elastomer base), looking up the sensor's +z, image +v along
/// the sensor's +x (a +90 degree turn about z).
///
/// Rounded from the PnP solution on the real sensor-1 captures (rvec = (0.015, 0.005, 1.592) rad,
/// tvec = (0.18, -0.98, 7.09) mm, i.e. the camera at (0.94, 0.07, -7.10) mm in the sensor frame).
pub fn rtac_nominal_camera_from_sensor() -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(0.0, 0.0, 7.1),
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), std::f64::consts::FRAC_PI_2),
    )
}

/// Per-pixel view of the dome for one camera pose: rays, reference depth D, surface points and
/// normals. Arrays are row-major, `width * height` long; index = v * width + u.
#[derive(Debug, Clone)]
pub struct SurfaceProjection {
    width: u32,
    height: u32,
    /// D(u, v): camera-frame z (mm) of the surface point, i.e. the distance along the z = 1 ray;
    /// NaN outside the mask.
    pub depth_mm: Vec<f32>,
    /// True for pixels that see the elastomer.
    pub mask: Vec<bool>,
    /// Undistorted ray (X/Z, Y/Z) per pixel in the camera frame; NaN where undistortion failed.
    pub ray_camera: Vec<[f32; 2]>,
    points_sensor_mm: Vec<Point3<f32>>,
    normals_sensor: Vec<Vector3<f32>>,
    camera_from_sensor: Isometry3<f64>,
}

impl SurfaceProjection {
    /// Casts every pixel's undistorted ray at the dome.
    pub fn compute(
        intrinsics: &CameraIntrinsics,
        camera_from_sensor: &Isometry3<f64>,
        dome: &DomeSurface,
    ) -> SurfaceProjection {
        let count = intrinsics.pixel_count();
        let sensor_from_camera = camera_from_sensor.inverse();
        let origin = Point3::from(sensor_from_camera.translation.vector);
        let mut depth_mm = vec![f32::NAN; count];
        let mut mask = vec![false; count];
        let mut ray_camera = vec![[f32::NAN; 2]; count];
        let nan_point = Point3::new(f32::NAN, f32::NAN, f32::NAN);
        let mut points_sensor_mm = vec![nan_point; count];
        let mut normals_sensor = vec![Vector3::new(f32::NAN, f32::NAN, f32::NAN); count];
        let width = intrinsics.width as usize;
        for index in 0..count {
            let pixel = Point2::new((index % width) as f64, (index / width) as f64);
            let Some(ray) = intrinsics.unproject(&pixel) else {
                continue;
            };
            ray_camera[index] = [ray.x as f32, ray.y as f32];
            let direction = sensor_from_camera.rotation * ray;
            if let Some((t, normal)) = dome.intersect_with_normal(&origin, &direction) {
                depth_mm[index] = t as f32;
                mask[index] = true;
                points_sensor_mm[index] = (origin + direction * t).cast();
                normals_sensor[index] = normal.cast();
            }
        }
        SurfaceProjection {
            width: intrinsics.width,
            height: intrinsics.height,
            depth_mm,
            mask,
            ray_camera,
            points_sensor_mm,
            normals_sensor,
            camera_from_sensor: *camera_from_sensor,
        }
    }

    /// Image width, pixels.
    pub fn width(&self) -> u32 {
        self.width
    }

    /// Image height, pixels.
    pub fn height(&self) -> u32 {
        self.height
    }

    /// The pose this projection was computed for.
    pub fn camera_from_sensor(&self) -> &Isometry3<f64> {
        &self.camera_from_sensor
    }

    /// Sensor-frame surface point (mm) seen by a pixel, None outside the mask or index range.
    pub fn surface_point_sensor_mm(&self, pixel_index: usize) -> Option<Point3<f32>> {
        (*self.mask.get(pixel_index)?).then(|| self.points_sensor_mm[pixel_index])
    }

    /// Outward unit surface normal (sensor frame) at the point a pixel sees, None outside the
    /// mask or index range.
    pub fn surface_normal_sensor(&self, pixel_index: usize) -> Option<Vector3<f32>> {
        (*self.mask.get(pixel_index)?).then(|| self.normals_sensor[pixel_index])
    }

    /// n . r for a pixel: the camera-frame outward normal dotted with the z = 1 ray. An
    /// indentation d along the normal moves the seen point by d / (n . r) in camera z (for a
    /// locally flat surface). None outside the mask.
    pub fn ray_normal_factor(&self, pixel_index: usize) -> Option<f32> {
        let normal = self.surface_normal_sensor(pixel_index)?;
        let normal_camera = self.camera_from_sensor.rotation * normal.cast::<f64>();
        let [x, y] = self.ray_camera[pixel_index];
        Some(
            (normal_camera.x * f64::from(x) + normal_camera.y * f64::from(y) + normal_camera.z)
                as f32,
        )
    }

    /// Number of pixels that see the elastomer.
    pub fn mask_pixel_count(&self) -> usize {
        self.mask.iter().filter(|&&m| m).count()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dome::AnalyticDome;
    use crate::test_support::rtac_intrinsics;

    #[test]
    fn nominal_rtac_projection_covers_a_disc_and_is_consistent() {
        let cam = rtac_intrinsics();
        let camera_from_sensor = rtac_nominal_camera_from_sensor();
        let dome = DomeSurface::Analytic(AnalyticDome::rtac_default());
        let projection = SurfaceProjection::compute(&cam, &camera_from_sensor, &dome);
        assert_eq!(projection.depth_mm.len(), 640 * 480);
        let seen = projection.mask_pixel_count();
        // The whole cap down to its equator spans ~260 px radius (the real image shows ~220 px: the
        // LED ring hides the lowest 3 mm of the dome).
        assert!(
            seen > 190_000 && seen < 230_000,
            "{seen} pixels see the dome"
        );
        let centre = (cam.cy.round() as usize) * 640 + cam.cx.round() as usize;
        let apex_depth = projection.depth_mm[centre];
        assert!((apex_depth - 28.2).abs() < 0.05, "{apex_depth}");
        // On the axis the ray meets the dome head-on; near the base obliquely (n . r > 1 as
        // the ray is longer than its z).
        assert!((projection.ray_normal_factor(centre).unwrap() - 1.0).abs() < 1e-3);
        let rim = centre + 250;
        assert!(projection.ray_normal_factor(rim).unwrap() > 1.05);
        for index in (0..640 * 480).step_by(997) {
            let Some(p) = projection.surface_point_sensor_mm(index) else {
                assert!(projection.depth_mm[index].is_nan());
                continue;
            };
            let p64: Point3<f64> = p.cast();
            let in_camera = camera_from_sensor * p64;
            assert!((in_camera.z - projection.depth_mm[index] as f64).abs() < 1e-3);
            let pixel = cam.project(&in_camera).unwrap();
            let expected = Point2::new((index % 640) as f64, (index / 640) as f64);
            assert!((pixel - expected).norm() < 1e-3, "{index}");
            let n = projection.surface_normal_sensor(index).unwrap();
            assert!((n.norm() - 1.0).abs() < 1e-5 && n.z >= 0.0);
        }
    }
}
