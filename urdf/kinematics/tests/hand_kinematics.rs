//! Hand forward kinematics: geometry, sign conventions, and Jacobians against finite
#![allow(clippy::unwrap_used)] // test helpers unwrap like the tests themselves
//! differences.

mod common;

use std::f64::consts::FRAC_PI_2;

use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use pptac_devices::{Finger, JOINT_COUNT, JOINTS};
use pptac_kinematics::{
    HAND_DOF, HandJacobians, HandKinematics, HandPose, KEYPOINT_COUNT, PALM_LINK, PPTAC_HAND_URDF,
    WRIST_ROTATION_COLUMN, WRIST_TRANSLATION_COLUMN, parse_urdf,
};

fn hand_alone() -> HandKinematics {
    HandKinematics::from_urdf(&parse_urdf(PPTAC_HAND_URDF).unwrap(), PALM_LINK).unwrap()
}

fn joint(name: &str) -> usize {
    JOINTS.iter().position(|s| s.name == name).unwrap()
}

fn forward(hand: &HandKinematics, wrist: &Isometry3<f64>, q: &[f64; JOINT_COUNT]) -> HandPose {
    let mut pose = HandPose::default();
    hand.forward(wrist, q, &mut pose);
    pose
}

#[test]
fn open_hand_points_fingers_along_palm_x_and_thumb_along_palm_y() {
    let hand = hand_alone();
    let pose = forward(&hand, &Isometry3::identity(), &[0.0; JOINT_COUNT]);
    for finger in [Finger::Index, Finger::Middle, Finger::Ring] {
        let axis = pose.dome_axis_world[finger.index()];
        assert!((axis.into_inner() - Vector3::x()).norm() < 1e-9, "{finger}");
    }
    let thumb_axis = pose.dome_axis_world[Finger::Thumb.index()];
    assert!((thumb_axis.into_inner() - Vector3::y()).norm() < 1e-9);
    // Index, middle and ring domes lie side by side, one LEAP finger spacing apart, in the
    // fingers' mid-plane (palm z = 0).
    let centre = |f: Finger| pose.dome_centre_world_m[f.index()];
    for (a, b) in [
        (Finger::Index, Finger::Middle),
        (Finger::Middle, Finger::Ring),
    ] {
        let d = centre(a) - centre(b);
        assert!(
            (d - Vector3::new(0.0, 0.04545, 0.0)).norm() < 1e-9,
            "{a}-{b}: {d}"
        );
    }
    assert!(centre(Finger::Middle).z.abs() < 1e-9);
    assert!(centre(Finger::Middle).y.abs() < 1e-9);
    // Dome centre 30 mm beyond the DIP axis; fingertip = apex, one radius (15.1 mm) further.
    let dip = pose.joint_origin_world_m[joint("index_dip")];
    assert!((centre(Finger::Index).x - dip.x - 0.030).abs() < 1e-9);
    let tip = pose.keypoint_world_m[3];
    assert!((tip - centre(Finger::Index) - Vector3::new(0.0151, 0.0, 0.0)).norm() < 1e-9);
}

#[test]
fn positive_flexion_closes_fingers_towards_the_palm() {
    let hand = hand_alone();
    let mut q = [0.0; JOINT_COUNT];
    q[joint("index_mcp")] = FRAC_PI_2;
    let pose = forward(&hand, &Isometry3::identity(), &q);
    // The palm faces -z: a 90 degree MCP flexion points the index dome there.
    let axis = pose.dome_axis_world[Finger::Index.index()].into_inner();
    assert!((axis - (-Vector3::z())).norm() < 1e-9, "{axis}");
    // Flexing the PIP too curls the fingertip back towards the wrist.
    q[joint("index_pip")] = FRAC_PI_2;
    let curled = forward(&hand, &Isometry3::identity(), &q);
    assert!(curled.dome_axis_world[Finger::Index.index()].x < -0.99);
    // Positive abduction (MCP-2, LEAP's sign) swings the open index finger away from the
    // thumb side, towards the middle finger (-y).
    let mut spread = [0.0; JOINT_COUNT];
    spread[joint("index_mcp2")] = 0.3;
    let spread_pose = forward(&hand, &Isometry3::identity(), &spread);
    let open = forward(&hand, &Isometry3::identity(), &[0.0; JOINT_COUNT]);
    let dy = spread_pose.dome_centre_world_m[Finger::Index.index()].y
        - open.dome_centre_world_m[Finger::Index.index()].y;
    assert!(dy < -0.01, "abduction moved the dome by {dy} m");
    // Thumb: positive MCP and IP flexion move its tip towards the fingers (+x).
    let mut thumb = [0.0; JOINT_COUNT];
    thumb[joint("thumb_mcp")] = 0.8;
    thumb[joint("thumb_ip")] = 0.8;
    let thumb_pose = forward(&hand, &Isometry3::identity(), &thumb);
    assert!(
        thumb_pose.dome_centre_world_m[Finger::Thumb.index()].x
            > open.dome_centre_world_m[Finger::Thumb.index()].x + 0.02
    );
}

/// The R-Tac's nominal `camera_from_sensor` of the calibration crate
/// (`pptac_calibration::rtac_nominal_camera_from_sensor`, there in mm): the camera on the axis
/// 7.1 mm below the sensor origin, turned +90 degrees about z.
fn nominal_camera_from_sensor() -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(0.0, 0.0, 0.0071),
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), FRAC_PI_2),
    )
}

#[test]
fn sensor_dome_and_camera_frames_are_the_r_tac_s() {
    let hand = hand_alone();
    let mut sampler = common::Sampler::new(11);
    for _ in 0..10 {
        let pose = forward(&hand, &sampler.pose(), &sampler.hand_q());
        for finger in Finger::ALL {
            let f = finger.index();
            let camera_from_sensor = pose.camera(finger).inverse() * pose.sensor(finger);
            let error = nominal_camera_from_sensor().inverse() * camera_from_sensor;
            assert!(error.translation.vector.norm() < 1e-9, "{finger}");
            assert!(error.rotation.angle() < 1e-9, "{finger}");
            // The dome frame is the sensor frame 6 mm up its axis; the camera looks out along it.
            let sensor_from_dome = pose.sensor(finger).inverse() * pose.dome(finger);
            assert!(
                (sensor_from_dome.translation.vector - Vector3::new(0.0, 0.0, 0.006)).norm() < 1e-9
            );
            assert!(sensor_from_dome.rotation.angle() < 1e-9);
            let axis = pose.dome_axis_world[f].into_inner();
            assert!((pose.camera(finger).rotation * Vector3::z() - axis).norm() < 1e-9);
            assert_eq!(pose.dome(finger), &pose.world_from_dome[f]);
        }
    }
    // Image down (camera +y) and sensor +x point to the palmar side (-z of the palm for the
    // open index finger).
    let open = forward(&hand, &Isometry3::identity(), &[0.0; JOINT_COUNT]);
    let down = open.camera(Finger::Index).rotation * Vector3::y();
    assert!((down + Vector3::z()).norm() < 1e-9, "{down}");
}

#[test]
fn keypoints_are_named_and_moved_by_the_wrist_like_a_rigid_body() {
    let hand = hand_alone();
    let names = hand.keypoint_names();
    assert_eq!(
        &names[..4],
        &["index_mcp2", "index_pip", "index_dip", "index_tip"]
    );
    assert_eq!(
        &names[12..],
        &["thumb_cmc2", "thumb_mcp", "thumb_ip", "thumb_tip", "palm"]
    );
    let mut sampler = common::Sampler::new(3);
    let q = sampler.hand_q();
    let wrist = sampler.pose();
    let local = forward(&hand, &Isometry3::identity(), &q);
    let world = forward(&hand, &wrist, &q);
    for k in 0..KEYPOINT_COUNT {
        assert!((wrist * local.keypoint_world_m[k] - world.keypoint_world_m[k]).norm() < 1e-9);
    }
    assert_eq!(
        world.keypoint_world_m[16],
        Point3::from(wrist.translation.vector)
    );
}

/// Applies a step along coordinate `c` of the Jacobian columns (see HAND_DOF).
fn stepped(
    wrist: &Isometry3<f64>,
    q: &[f64; JOINT_COUNT],
    c: usize,
    h: f64,
) -> (Isometry3<f64>, [f64; JOINT_COUNT]) {
    let mut q = *q;
    let mut wrist = *wrist;
    if c < JOINT_COUNT {
        q[c] += h;
    } else if c < WRIST_ROTATION_COLUMN {
        let mut t = Vector3::zeros();
        t[c - WRIST_TRANSLATION_COLUMN] = h;
        wrist = Translation3::from(t) * wrist;
    } else {
        let mut w = Vector3::zeros();
        w[c - WRIST_ROTATION_COLUMN] = h;
        wrist.rotation = UnitQuaternion::from_scaled_axis(w) * wrist.rotation;
    }
    (wrist, q)
}

#[test]
fn jacobians_match_central_finite_differences() {
    let hand = HandKinematics::pptac().unwrap();
    let mut sampler = common::Sampler::new(42);
    let mut jacobians = HandJacobians::default();
    let mut pose = HandPose::default();
    let h = 1e-6;
    let mut worst = 0.0_f64;
    for _ in 0..25 {
        let q = sampler.hand_q();
        let wrist = sampler.pose();
        hand.forward_with_jacobians(&wrist, &q, &mut pose, &mut jacobians);
        for c in 0..HAND_DOF {
            let (wp, qp) = stepped(&wrist, &q, c, h);
            let (wm, qm) = stepped(&wrist, &q, c, -h);
            let plus = forward(&hand, &wp, &qp);
            let minus = forward(&hand, &wm, &qm);
            let mut check = |analytic: Vector3<f64>, numeric: Vector3<f64>| {
                let error = (analytic - numeric).norm();
                worst = worst.max(error);
                assert!(
                    error < 1e-7,
                    "column {c}: analytic {analytic} numeric {numeric}"
                );
            };
            for f in 0..4 {
                let d = (plus.dome_centre_world_m[f] - minus.dome_centre_world_m[f]) / (2.0 * h);
                check(jacobians.dome_centre[f].column(c).into(), d);
                let d = (plus.dome_axis_world[f].into_inner()
                    - minus.dome_axis_world[f].into_inner())
                    / (2.0 * h);
                check(jacobians.dome_axis[f].column(c).into(), d);
            }
            for k in 0..KEYPOINT_COUNT {
                let d = (plus.keypoint_world_m[k] - minus.keypoint_world_m[k]) / (2.0 * h);
                check(jacobians.keypoint[k].column(c).into(), d);
            }
        }
    }
    println!("worst Jacobian error against finite differences: {worst:.2e}");
}

#[test]
fn jacobians_overwrite_stale_entries() {
    let hand = hand_alone();
    let mut pose = HandPose::default();
    let mut fresh = HandJacobians::default();
    let mut stale = HandJacobians::default();
    for m in stale
        .dome_centre
        .iter_mut()
        .chain(&mut stale.dome_axis)
        .chain(&mut stale.keypoint)
    {
        m.fill(f64::NAN);
    }
    let mut sampler = common::Sampler::new(5);
    hand.forward_with_jacobians(&sampler.pose(), &sampler.hand_q(), &mut pose, &mut fresh);
    hand.jacobians(&pose, &mut stale);
    assert_eq!(fresh, stale);
    // Other fingers' joints do not move a dome.
    let index = Finger::Index.index();
    for (k, spec) in JOINTS.iter().enumerate() {
        let moves = fresh.dome_centre[index].column(k).norm() > 0.0;
        assert_eq!(moves, spec.finger == Finger::Index, "{}", spec.name);
    }
}

#[test]
fn joint_limits_come_from_the_urdf() {
    let hand = hand_alone();
    for (limits, spec) in hand.joint_limits_rad().iter().zip(JOINTS.iter()) {
        assert_eq!(*limits, (spec.lower_rad, spec.upper_rad), "{}", spec.name);
    }
    for finger in Finger::ALL {
        assert_eq!(hand.dome_radius_m(finger), 0.0151);
    }
    let chain: Vec<&str> = hand
        .chain(Finger::Index)
        .iter()
        .map(|&k| JOINTS[k].name)
        .collect();
    assert_eq!(chain, ["index_mcp", "index_mcp2", "index_pip", "index_dip"]);
}
