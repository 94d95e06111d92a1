//! The committed JSON schema equals what the code generates; assembly round-trips.
#![allow(clippy::unwrap_used)]

use nalgebra::{Rotation3, Vector3};
use pptac_kinematics::{HandKinematics, HandPose};
use pptac_state::{
    DEFORMATION_DEPTH, JOINT_POSITION, KEYPOINT_POSITION, STATE_DIM, StateFrame, WRIST_ROTATION,
    assemble, disassemble, rotation_6d, schema_json,
};

#[test]
fn committed_schema_is_up_to_date() {
    let hand = HandKinematics::pptac().unwrap();
    let generated = schema_json(hand.keypoint_names());
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("state_layout.json");
    if std::env::var_os("PPTAC_UPDATE_STATE_LAYOUT").is_some() {
        std::fs::write(&path, &generated).unwrap();
    }
    let committed = std::fs::read_to_string(&path).unwrap_or_default();
    assert!(
        committed == generated,
        "{} is stale: rerun with PPTAC_UPDATE_STATE_LAYOUT=1 and commit it",
        path.display()
    );
    let schema: serde_json::Value = serde_json::from_str(&committed).unwrap();
    assert_eq!(schema["dim"], STATE_DIM);
    let total: u64 = schema["slices"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| {
            assert_eq!(
                s["components"].as_array().unwrap().len() as u64,
                s["length"].as_u64().unwrap()
            );
            s["length"].as_u64().unwrap()
        })
        .sum();
    assert_eq!(total, STATE_DIM as u64);
}

#[test]
fn assemble_places_kinematics_outputs_in_their_slices() {
    let hand = HandKinematics::pptac().unwrap();
    let mut pose = HandPose::default();
    let rotation = Rotation3::from_euler_angles(0.1, 2.9, -0.4);
    let wrist = nalgebra::Isometry3::from_parts(
        nalgebra::Translation3::new(0.4, -0.1, 0.25),
        nalgebra::UnitQuaternion::from_rotation_matrix(&rotation),
    );
    let q = std::array::from_fn(|k| 0.05 * k as f64);
    hand.forward(&wrist, &q, &mut pose);
    let frame = StateFrame {
        keypoint_world_m: pose.keypoint_world_m,
        keypoint_velocity_world_m_s: std::array::from_fn(|k| Vector3::new(k as f64, 0.0, -1.0)),
        q_rad: q,
        q_dot_rad_s: [0.25; 16],
        wrist_rotation_6d: rotation_6d(&rotation),
        wrist_rotation_6d_rate_per_s: [0.5; 6],
        wrist_height_m: 0.25,
        wrist_height_rate_m_s: -0.01,
        deformation_depth_mm: [0.0, 1.0, 1.5, 2.0],
    };
    let state = assemble(&frame);
    let thumb_tip = hand
        .keypoint_names()
        .iter()
        .position(|n| *n == "thumb_tip")
        .unwrap();
    let p = pose.keypoint_world_m[thumb_tip];
    let at = KEYPOINT_POSITION.offset + 3 * thumb_tip;
    assert_eq!(&state[at..at + 3], &[p.x as f32, p.y as f32, p.z as f32]);
    assert_eq!(state[JOINT_POSITION.offset + 15], q[15] as f32);
    assert_eq!(state[DEFORMATION_DEPTH.offset + 3], 2.0);
    assert_eq!(
        state[WRIST_ROTATION.offset + 2],
        rotation.matrix()[(2, 0)] as f32
    );
    let back = disassemble(&state);
    for k in 0..17 {
        assert!((back.keypoint_world_m[k] - frame.keypoint_world_m[k]).norm() < 1e-6);
    }
    assert_eq!(back.deformation_depth_mm, frame.deformation_depth_mm);
    assert!((back.wrist_height_rate_m_s + 0.01).abs() < 1e-8);
}
