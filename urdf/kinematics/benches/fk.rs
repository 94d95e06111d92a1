//! Timing of hand forward kinematics and Jacobians (and the arm's), printed in ns/iteration.
//! Run: `cargo bench -p pptac-kinematics --bench fk`.

use std::hint::black_box;
use std::time::Instant;

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use pptac_kinematics::{ArmJacobian, ArmKinematics, HandJacobians, HandKinematics, HandPose};

const ITERATIONS: usize = 200_000;

/// Best of 5 runs of `ITERATIONS` calls, ns per call (the best run is the least disturbed by
/// the other jobs on a shared machine).
fn time_ns(mut call: impl FnMut(usize)) -> f64 {
    (0..5)
        .map(|_| {
            let start = Instant::now();
            for i in 0..ITERATIONS {
                call(i);
            }
            start.elapsed().as_nanos() as f64 / ITERATIONS as f64
        })
        .fold(f64::INFINITY, f64::min)
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let hand = HandKinematics::pptac()?;
    let arm = ArmKinematics::fr3()?;
    let wrist = Isometry3::from_parts(
        Translation3::new(0.4, 0.1, 0.3),
        UnitQuaternion::from_scaled_axis(Vector3::new(0.3, -2.0, 0.5)),
    );
    let mut pose = HandPose::default();
    let mut jacobians = HandJacobians::default();
    // Angles change every call so that nothing can be hoisted out of the loop.
    let q_at = |i: usize| -> [f64; 16] { std::array::from_fn(|k| 0.3 + 1e-7 * (i + k) as f64) };

    let forward_ns = time_ns(|i| {
        hand.forward(black_box(&wrist), black_box(&q_at(i)), &mut pose);
        black_box(&pose);
    });
    let both_ns = time_ns(|i| {
        hand.forward_with_jacobians(
            black_box(&wrist),
            black_box(&q_at(i)),
            &mut pose,
            &mut jacobians,
        );
        black_box(&jacobians);
    });
    let mut arm_jacobian = ArmJacobian::zeros();
    let arm_ns = time_ns(|i| {
        let q: [f64; 7] = std::array::from_fn(|k| 0.2 + 1e-7 * (i + k) as f64);
        black_box(arm.forward_with_jacobian(black_box(&q), &mut arm_jacobian));
        black_box(&arm_jacobian);
    });
    println!("hand forward kinematics:                    {forward_ns:8.0} ns/iteration");
    println!(
        "hand forward kinematics + all Jacobians:    {both_ns:8.0} ns/iteration (target <= 5000)"
    );
    println!("FR3 forward kinematics + flange Jacobian:   {arm_ns:8.0} ns/iteration");
    Ok(())
}
