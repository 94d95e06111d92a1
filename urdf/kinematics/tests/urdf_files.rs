//! The URDF files: joint table equal to the devices crate's, valid for `check_urdf`, and the
#![allow(clippy::unwrap_used)] // test helpers unwrap like the tests themselves
//! hand identical in both files.

mod common;

use std::path::PathBuf;
use std::process::Command;

use nalgebra::Isometry3;
use pptac_devices::{Finger, JOINTS};
use pptac_kinematics::{
    FR3_PPTAC_URDF, HandKinematics, HandPose, PALM_LINK, PPTAC_HAND_URDF, WRIST_LINK, parse_urdf,
};
use urdf_rs::JointType;

fn urdf_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

#[test]
fn revolute_hand_joints_equal_the_devices_table_in_both_files() {
    for xml in [PPTAC_HAND_URDF, FR3_PPTAC_URDF] {
        let robot = parse_urdf(xml).unwrap();
        let hand: Vec<(&str, f64, f64)> = robot
            .joints
            .iter()
            .filter(|j| j.joint_type == JointType::Revolute && !j.name.starts_with("fr3_"))
            .map(|j| (j.name.as_str(), j.limit.lower, j.limit.upper))
            .collect();
        let table: Vec<(&str, f64, f64)> = JOINTS
            .iter()
            .map(|s| (s.name, s.lower_rad, s.upper_rad))
            .collect();
        assert_eq!(hand, table, "robot {}", robot.name);
    }
}

/// Without a tool a test fails, unless PPTAC_ALLOW_MISSING_TOOLS=1: then it says loudly that
/// it did not check. Returns whether the tool is there.
fn tool_available(program: &str, install_hint: &str) -> bool {
    if Command::new(program).arg("--help").output().is_ok() {
        return true;
    }
    if std::env::var("PPTAC_ALLOW_MISSING_TOOLS").as_deref() == Ok("1") {
        eprintln!(
            "\n!!!!! {program} is not on PATH: this check did NOT run \
             (PPTAC_ALLOW_MISSING_TOOLS=1). {install_hint} !!!!!\n"
        );
        return false;
    }
    panic!("{program} is not on PATH: {install_hint}, or set PPTAC_ALLOW_MISSING_TOOLS=1 to skip");
}

#[test]
fn the_files_are_what_the_generator_writes() {
    if !tool_available("python3", "install Python 3") {
        return;
    }
    let out_dir = std::env::temp_dir().join(format!("pptac-urdf-{}", std::process::id()));
    std::fs::create_dir_all(&out_dir).unwrap();
    let status = Command::new("python3")
        .arg(urdf_dir().join("generate_urdf.py"))
        .arg(&out_dir)
        .status()
        .unwrap();
    assert!(status.success());
    for name in ["pptac_hand.urdf", "fr3_pptac.urdf"] {
        let generated = std::fs::read_to_string(out_dir.join(name)).unwrap();
        let committed = std::fs::read_to_string(urdf_dir().join(name)).unwrap();
        assert!(
            generated == committed,
            "urdf/{name} differs from what urdf/generate_urdf.py writes: edit the generator \
             and rerun it rather than editing the file"
        );
    }
    std::fs::remove_dir_all(&out_dir).unwrap();
}

#[test]
fn hand_alone_and_hand_on_the_arm_have_the_same_kinematics() {
    let alone =
        HandKinematics::from_urdf(&parse_urdf(PPTAC_HAND_URDF).unwrap(), PALM_LINK).unwrap();
    let mounted = HandKinematics::pptac().unwrap();
    assert_eq!(*alone.wrist_from_palm(), Isometry3::identity());
    let mut sampler = common::Sampler::new(7);
    let (mut pose_alone, mut pose_mounted) = (HandPose::default(), HandPose::default());
    for _ in 0..20 {
        let q = sampler.hand_q();
        let world_from_palm = sampler.pose();
        alone.forward(&world_from_palm, &q, &mut pose_alone);
        let world_from_wrist = world_from_palm * mounted.wrist_from_palm().inverse();
        mounted.forward(&world_from_wrist, &q, &mut pose_mounted);
        for finger in Finger::ALL {
            let f = finger.index();
            let error =
                pose_alone.world_from_camera[f].inverse() * pose_mounted.world_from_camera[f];
            assert!(error.translation.vector.norm() < 1e-12);
            assert!(error.rotation.angle() < 1e-12);
            assert_eq!(alone.dome_radius_m(finger), mounted.dome_radius_m(finger));
        }
        for (a, b) in pose_alone
            .keypoint_world_m
            .iter()
            .zip(&pose_mounted.keypoint_world_m)
        {
            assert!((a - b).norm() < 1e-12);
        }
    }
}

/// Runs `check_urdf` (Debian liburdfdom-tools) on both files.
#[test]
fn check_urdf_accepts_both_files() {
    if !tool_available(
        "check_urdf",
        "install it with apt-get install liburdfdom-tools",
    ) {
        return;
    }
    for (name, root) in [("pptac_hand.urdf", "palm"), ("fr3_pptac.urdf", "fr3_link0")] {
        let output = Command::new("check_urdf")
            .arg(urdf_dir().join(name))
            .output()
            .unwrap();
        let stdout = String::from_utf8_lossy(&output.stdout);
        assert!(
            output.status.success(),
            "check_urdf {name} failed:\n{stdout}\n{}",
            String::from_utf8_lossy(&output.stderr)
        );
        assert!(stdout.contains("Successfully Parsed XML"), "{stdout}");
        assert!(stdout.contains(&format!("root Link: {root} ")), "{stdout}");
        for finger in Finger::ALL {
            assert!(
                stdout.contains(&format!("{}_camera", finger.name())),
                "{stdout}"
            );
        }
    }
}

#[test]
fn the_wrist_is_the_flange_of_the_arm() {
    let robot = parse_urdf(FR3_PPTAC_URDF).unwrap();
    assert!(robot.links.iter().any(|l| l.name == WRIST_LINK));
    let missing_wrist =
        HandKinematics::from_urdf(&parse_urdf(PPTAC_HAND_URDF).unwrap(), WRIST_LINK);
    assert!(matches!(
        missing_wrist,
        Err(pptac_kinematics::KinematicsError::MissingLink(link)) if link == WRIST_LINK
    ));
}

#[test]
fn a_urdf_without_a_hand_joint_is_refused() {
    let xml = PPTAC_HAND_URDF.replace("name=\"ring_pip\"", "name=\"ring_pip_renamed\"");
    let error = HandKinematics::from_urdf(&parse_urdf(&xml).unwrap(), PALM_LINK).unwrap_err();
    assert!(
        matches!(&error, pptac_kinematics::KinematicsError::MissingJoint(j) if j == "ring_pip"),
        "{error}"
    );
}
