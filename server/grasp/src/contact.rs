//! Geometry of the establish-contact sequence: contact points and wrist rotations about them.

use nalgebra::{Isometry3, Point3, Translation3, Unit, UnitQuaternion, Vector3};

/// Where a dome touches a surface below it: the dome's lowest point, world frame, m.
///
/// `dome_centre_world_m` is the hemisphere's centre, `radius_m` its radius. The fingertip
/// domes face the table during a grasp, so their lowest point is the first to touch.
pub fn contact_point_world_m(dome_centre_world_m: &Point3<f64>, radius_m: f64) -> Point3<f64> {
    dome_centre_world_m - Vector3::z() * radius_m
}

/// The wrist pose after turning the whole hand by `angle_rad` about the line through
/// `pivot_world_m` along `axis` (Rodrigues' rotation as a unit quaternion): the pivot stays
/// where it is, so a touching fingertip keeps touching.
pub fn rotate_about_point(
    world_from_wrist: &Isometry3<f64>,
    pivot_world_m: &Point3<f64>,
    axis: &Unit<Vector3<f64>>,
    angle_rad: f64,
) -> Isometry3<f64> {
    let turn = UnitQuaternion::from_axis_angle(axis, angle_rad);
    let about_pivot =
        Translation3::from(pivot_world_m.coords) * turn * Translation3::from(-pivot_world_m.coords);
    about_pivot * world_from_wrist
}

/// The rotation that brings the free fingertips down towards the surface, or `None` when
/// the geometry gives no usable axis (no free fingertip, or every one straight above the
/// contact or on the two contacts' line).
///
/// With one contact (`second_contact_world_m` = `None`) the axis is the paper's: `R_z(90
/// deg)` applied to the horizontal direction from the contact to the free fingertips'
/// centroid. With two contacts it is the line through both. The sign is chosen so that the
/// centroid moves down; the returned axis turns the hand by a positive angle.
///
/// Where the centroid gives no direction it is replaced by the lowest free fingertip that
/// does (the nearest to a third contact). That happens with this hand when the thumb and the
/// middle fingertip touch first: the index and ring fingertips sit either side of the middle
/// one, so their centroid is on the line through the two contacts and turning about it
/// lowers one exactly as much as it raises the other.
pub fn rotation_direction(
    first_contact_world_m: &Point3<f64>,
    second_contact_world_m: Option<&Point3<f64>>,
    free_fingertips_world_m: &[Point3<f64>],
) -> Option<Unit<Vector3<f64>>> {
    if free_fingertips_world_m.is_empty() {
        return None;
    }
    let centroid = Point3::from(
        free_fingertips_world_m
            .iter()
            .map(|p| p.coords)
            .sum::<Vector3<f64>>()
            / free_fingertips_world_m.len() as f64,
    );
    let mut lowest_first = free_fingertips_world_m.to_vec();
    lowest_first.sort_by(|a, b| a.z.total_cmp(&b.z));
    std::iter::once(centroid)
        .chain(lowest_first)
        .find_map(|target| {
            direction_lowering(first_contact_world_m, second_contact_world_m, &target)
        })
}

/// The axis through the contact(s) that lowers `target_world_m`, if one does.
fn direction_lowering(
    first_contact_world_m: &Point3<f64>,
    second_contact_world_m: Option<&Point3<f64>>,
    target_world_m: &Point3<f64>,
) -> Option<Unit<Vector3<f64>>> {
    let lever = target_world_m - first_contact_world_m;
    let axis = match second_contact_world_m {
        None => {
            let horizontal = Vector3::new(lever.x, lever.y, 0.0);
            let quarter_turn =
                UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 0.5 * std::f64::consts::PI);
            quarter_turn * horizontal
        }
        Some(second) => second - first_contact_world_m,
    };
    let axis = Unit::try_new(axis, 1e-9)?;
    // d(target)/d(angle) = axis x lever: its z must be negative (the target goes down).
    let descent = axis.cross(&lever).z;
    if descent.abs() < 1e-9 {
        return None;
    }
    Some(if descent < 0.0 { axis } else { -axis })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rotation_keeps_the_pivot_and_lowers_the_free_centroid() {
        let wrist = Isometry3::translation(0.0, 0.0, 0.1);
        let pivot = Point3::new(0.05, 0.0, 0.0);
        let free = Point3::new(-0.05, 0.02, 0.01);
        let axis = rotation_direction(&pivot, None, &[free]).unwrap();
        // R_z(90 deg) of the horizontal lever: perpendicular to it, horizontal.
        assert!(axis.z.abs() < 1e-12);
        assert!(axis.dot(&Vector3::new(-0.1, 0.02, 0.0)).abs() < 1e-12);
        let turned = rotate_about_point(&wrist, &pivot, &axis, 0.1);
        // A point rigidly attached to the hand at the pivot stays put.
        let pivot_in_wrist = wrist.inverse() * pivot;
        assert!((turned * pivot_in_wrist - pivot).norm() < 1e-12);
        let free_in_wrist = wrist.inverse() * free;
        assert!((turned * free_in_wrist).z < free.z);
    }

    #[test]
    fn second_rotation_turns_about_the_line_through_both_contacts() {
        let first = Point3::new(0.0, 0.0, 0.0);
        let second = Point3::new(0.0, 0.06, 0.0);
        let free = Point3::new(0.05, 0.03, 0.004);
        let axis = rotation_direction(&first, Some(&second), &[free]).unwrap();
        assert!((axis.into_inner().abs() - Vector3::y()).norm() < 1e-12);
        let wrist = Isometry3::identity();
        let turned = rotate_about_point(&wrist, &first, &axis, 0.05);
        assert!((turned * second - second).norm() < 1e-12);
        assert!((turned * free).z < free.z);
    }

    #[test]
    fn no_axis_when_the_free_fingers_are_straight_above() {
        let first = Point3::new(0.0, 0.0, 0.0);
        let free = Point3::new(0.0, 0.0, 0.02);
        assert!(rotation_direction(&first, None, &[free]).is_none());
        assert!(rotation_direction(&first, None, &[]).is_none());
    }

    /// The hand's fingertips at the nominal pinch pose (thumb, then index, middle, ring in a
    /// row 45.45 mm apart), thumb and middle touching: the index/ring centroid is the middle
    /// fingertip itself, on the axis, so the lower of the two decides.
    #[test]
    fn thumb_and_middle_first_turn_towards_the_lower_neighbour() {
        let thumb = Point3::new(0.1146, 0.0443, 0.0);
        let middle = Point3::new(0.0, 0.0, 0.0);
        for (index_z_m, ring_z_m) in [(0.002, 0.003), (0.003, 0.002)] {
            let index = Point3::new(0.0, 0.04545, index_z_m);
            let ring = Point3::new(0.0, -0.04545, ring_z_m);
            let free = [index, ring];
            for (first, second) in [(thumb, middle), (middle, thumb)] {
                let axis = rotation_direction(&first, Some(&second), &free)
                    .expect("an axis from the lower free fingertip");
                let turned = rotate_about_point(&Isometry3::identity(), &first, &axis, 0.05);
                let lower = if index_z_m < ring_z_m { index } else { ring };
                assert!(
                    (turned * lower).z < lower.z,
                    "the lower free fingertip goes down"
                );
                assert!((turned * second - second).norm() < 1e-12);
            }
        }
    }
}
