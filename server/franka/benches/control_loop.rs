//! Figures of the 1 kHz loop: cost of one motion-generator step, and how well franka-rs
//! keeps up with the emulator's free-running 1 kHz stream on this machine (no realtime
//! scheduling), printed.

use std::time::{Duration, Instant};

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use pptac_devices::{Arm, WristPose};
use pptac_franka::motion::{CartesianPlanner, MotionLimits};
use pptac_franka::{EmulatorConfig, FrankaArm, FrankaConfig, FrankaEmulator, RealtimePolicy};

fn planner_step_ns() -> f64 {
    let limits = MotionLimits {
        max_speed_m_s: 0.1,
        max_acceleration_m_s2: 0.5,
        max_angular_speed_rad_s: 0.5,
        max_angular_acceleration_rad_s2: 2.0,
    };
    let mut planner = CartesianPlanner::at_rest(Isometry3::identity());
    let target = Isometry3::from_parts(
        Translation3::new(10.0, 0.0, 0.0),
        UnitQuaternion::from_euler_angles(0.0, 0.0, 1.0),
    );
    let steps = 200_000;
    let started = Instant::now();
    for _ in 0..steps {
        std::hint::black_box(planner.step_towards(&target, &limits, 0.001));
    }
    started.elapsed().as_secs_f64() * 1e9 / f64::from(steps)
}

fn main() {
    println!("motion generator step: {:.0} ns", planner_step_ns());

    let emulator = FrankaEmulator::start(EmulatorConfig::default()).expect("emulator");
    let config = FrankaConfig {
        realtime: RealtimePolicy::Ignore,
        state_timeout_ms: 1_000,
        ..FrankaConfig::for_address(&emulator.address())
    };
    let mut arm = FrankaArm::open(&config).expect("open");
    let start = arm.read_state().expect("state").wrist.world_from_wrist;
    let mut target = start;
    target.translation.vector += Vector3::new(0.05, 0.0, 0.0);
    arm.command_wrist_pose(&WristPose {
        world_from_wrist: target,
    })
    .expect("command");
    std::thread::sleep(Duration::from_secs(3));
    let snapshot = emulator.snapshot();
    let states = snapshot.motion_states.max(1) as f64;
    println!(
        "free-running 1 kHz emulator, 3 s motion: {} states, commands for {:.1} %, \
         fresh consecutive commands {:.1} %, faults {:?}",
        snapshot.motion_states,
        snapshot.commands as f64 / states * 100.0,
        snapshot.speeds_m_s.len() as f64 / states * 100.0,
        arm.read_state()
            .map(|state| state.faults)
            .unwrap_or_default()
    );
    let load = std::fs::read_to_string("/proc/loadavg").unwrap_or_default();
    println!("load average: {}", load.trim());
}
