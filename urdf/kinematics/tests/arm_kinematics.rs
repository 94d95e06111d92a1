//! FR3 kinematics from the URDF against Franka's published DH table and limits.
#![allow(clippy::unwrap_used)] // test helpers unwrap like the tests themselves

mod common;

use std::f64::consts::{FRAC_PI_2, FRAC_PI_4};

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use pptac_kinematics::{ARM_JOINT_COUNT, ArmJacobian, ArmKinematics};

/// Franka's modified DH table (a_{i-1}, d_i, alpha_{i-1}) and the flange offset, as printed in
/// the FR3 documentation; written out again here so that the URDF is checked against it.
const DH: [(f64, f64, f64); ARM_JOINT_COUNT] = [
    (0.0, 0.333, 0.0),
    (0.0, 0.0, -FRAC_PI_2),
    (0.0, 0.316, FRAC_PI_2),
    (0.0825, 0.0, FRAC_PI_2),
    (-0.0825, 0.384, -FRAC_PI_2),
    (0.0, 0.0, FRAC_PI_2),
    (0.088, 0.0, FRAC_PI_2),
];
const FLANGE_D_M: f64 = 0.107;

fn craig_dh(q: &[f64; ARM_JOINT_COUNT]) -> Isometry3<f64> {
    let mut base_from_flange = Isometry3::identity();
    for (&(a, d, alpha), &theta) in DH.iter().zip(q) {
        base_from_flange = base_from_flange
            * UnitQuaternion::from_axis_angle(&Vector3::x_axis(), alpha)
            * Translation3::new(a, 0.0, 0.0)
            * UnitQuaternion::from_axis_angle(&Vector3::z_axis(), theta)
            * Translation3::new(0.0, 0.0, d);
    }
    base_from_flange * Translation3::new(0.0, 0.0, FLANGE_D_M)
}

fn random_q(sampler: &mut common::Sampler, arm: &ArmKinematics) -> [f64; ARM_JOINT_COUNT] {
    std::array::from_fn(|i| {
        let (lower, upper) = arm.joint_limits_rad()[i];
        sampler.uniform(lower, upper)
    })
}

#[test]
fn urdf_forward_kinematics_equals_the_dh_table() {
    let arm = ArmKinematics::fr3().unwrap();
    let zero = arm.forward(&[0.0; ARM_JOINT_COUNT]);
    assert!((zero.translation.vector - Vector3::new(0.088, 0.0, 0.926)).norm() < 1e-9);
    let ready = [
        0.0,
        -FRAC_PI_4,
        0.0,
        -3.0 * FRAC_PI_4,
        0.0,
        FRAC_PI_2,
        FRAC_PI_4,
    ];
    let mut sampler = common::Sampler::new(9);
    let mut configurations = vec![ready];
    configurations.extend((0..50).map(|_| random_q(&mut sampler, &arm)));
    for q in configurations {
        let error = craig_dh(&q).inverse() * arm.forward(&q);
        assert!(error.translation.vector.norm() < 1e-9, "{q:?}");
        assert!(error.rotation.angle() < 1e-9, "{q:?}");
    }
}

#[test]
fn joint_names_and_limits_are_franka_s() {
    let arm = ArmKinematics::fr3().unwrap();
    let names: Vec<String> = (1..=7).map(|i| format!("fr3_joint{i}")).collect();
    assert_eq!(arm.joint_names().to_vec(), names);
    let limits = [
        (-2.7437, 2.7437),
        (-1.7837, 1.7837),
        (-2.9007, 2.9007),
        (-3.0421, -0.1518),
        (-2.8065, 2.8065),
        (0.5445, 4.5169),
        (-3.0159, 3.0159),
    ];
    assert_eq!(arm.joint_limits_rad(), &limits);
    assert_eq!(
        arm.velocity_limits_rad_s(),
        &[2.62, 2.62, 2.62, 2.62, 5.26, 4.18, 5.26]
    );
}

#[test]
fn jacobian_matches_finite_differences() {
    let arm = ArmKinematics::fr3().unwrap();
    let mut sampler = common::Sampler::new(21);
    let mut jacobian = ArmJacobian::zeros();
    let h = 1e-6;
    for _ in 0..20 {
        let q = random_q(&mut sampler, &arm);
        let pose = arm.forward_with_jacobian(&q, &mut jacobian);
        assert_eq!(pose, arm.forward(&q));
        for i in 0..ARM_JOINT_COUNT {
            let (mut plus, mut minus) = (q, q);
            plus[i] += h;
            minus[i] -= h;
            let (p, m) = (arm.forward(&plus), arm.forward(&minus));
            let linear = (p.translation.vector - m.translation.vector) / (2.0 * h);
            let angular = (p.rotation * m.rotation.inverse()).scaled_axis() / (2.0 * h);
            assert!((jacobian.fixed_view::<3, 1>(0, i) - linear).norm() < 1e-7);
            assert!((jacobian.fixed_view::<3, 1>(3, i) - angular).norm() < 1e-7);
        }
    }
}
