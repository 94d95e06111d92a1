//! `FrankaArm` (through franka-rs) against the FCI emulator: handshake and version check,
//! state stream, motions within limits, stop, reflexes, lost commands, user stop, cable pull.

// Test code: a failed unwrap is a failed test.
#![allow(clippy::unwrap_used)]

use std::time::{Duration, Instant};

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use pptac_devices::{Arm, ArmState, DeviceError, WristPose};
use pptac_franka::motion::ArmFrames;
use pptac_franka::{
    EmulatorConfig, FrankaArm, FrankaArmError, FrankaConfig, FrankaEmulator, PoseConfig,
    RealtimePolicy, WorkspaceBox,
};

fn config_for(emulator: &FrankaEmulator) -> FrankaConfig {
    FrankaConfig {
        realtime: RealtimePolicy::Ignore,
        // The emulator runs on a loaded test machine: allow for scheduling gaps.
        state_timeout_ms: 500,
        world_from_base: PoseConfig {
            translation_m: [0.1, -0.2, 0.75],
            rpy_rad: [0.0, 0.0, 0.3],
        },
        flange_from_wrist: PoseConfig {
            translation_m: [0.0, 0.0, 0.015],
            rpy_rad: [0.0, 0.0, -0.785],
        },
        ..FrankaConfig::for_address(&emulator.address())
    }
}

/// The default emulated robot, in lockstep with the client: this shared test machine has no
/// realtime scheduling.
fn lockstep() -> EmulatorConfig {
    EmulatorConfig {
        lockstep_wait: Some(Duration::from_millis(50)),
        ..EmulatorConfig::default()
    }
}

fn start(emulator_config: EmulatorConfig) -> (FrankaEmulator, FrankaArm, FrankaConfig) {
    let emulator = FrankaEmulator::start(emulator_config).unwrap();
    let config = config_for(&emulator);
    let arm = FrankaArm::open(&config).unwrap();
    (emulator, arm, config)
}

fn wait_until(what: &str, within: Duration, mut done: impl FnMut() -> bool) {
    let deadline = Instant::now() + within;
    while !done() {
        assert!(Instant::now() < deadline, "{what}: not within {within:?}");
        std::thread::sleep(Duration::from_millis(2));
    }
}

fn state(arm: &mut FrankaArm) -> ArmState {
    arm.read_state().unwrap()
}

fn offset(pose: &Isometry3<f64>, dx: f64, dyaw: f64) -> WristPose {
    WristPose {
        world_from_wrist: Isometry3::from_parts(
            Translation3::from(pose.translation.vector + Vector3::new(dx, 0.0, 0.0)),
            UnitQuaternion::from_euler_angles(0.0, 0.0, dyaw) * pose.rotation,
        ),
    }
}

fn distance(a: &Isometry3<f64>, b: &Isometry3<f64>) -> (f64, f64) {
    (
        (a.translation.vector - b.translation.vector).norm(),
        a.rotation.angle_to(&b.rotation),
    )
}

fn has_fault(state: &ArmState, kind: &str) -> bool {
    state.faults.iter().any(|fault| fault.kind == kind)
}

#[test]
fn open_reads_the_wrist_pose_through_the_configured_frames() {
    let emulator_config = lockstep();
    let (emulator, mut arm, config) = start(emulator_config.clone());
    assert_eq!(arm.info().backend, "franka");
    assert_eq!(arm.info().address, emulator.address());
    let state = state(&mut arm);
    let expected = config.frames().world_from_wrist(
        &emulator_config.base_from_ee,
        &emulator_config.flange_from_ee,
    );
    let (metres, radians) = distance(&state.wrist.world_from_wrist, &expected);
    // States travel as f32.
    assert!(metres < 1e-6 && radians < 1e-5, "{metres} m, {radians} rad");
    assert_eq!(state.wrist, state.commanded);
    assert!(state.faults.is_empty(), "{:?}", state.faults);
    assert!(!state.stopped);
    assert_eq!(emulator.snapshot().connections, 1);
}

#[test]
fn a_refusing_address_fails_at_open_naming_it() {
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let address = format!("127.0.0.1:{port}");
    let config = FrankaConfig {
        realtime: RealtimePolicy::Ignore,
        ..FrankaConfig::for_address(&address)
    };
    let error = FrankaArm::open(&config).unwrap_err();
    assert!(matches!(error, FrankaArmError::Connect { .. }));
    let text = error.to_string();
    assert!(
        text.contains(&address) && text.contains("refused"),
        "{text}"
    );
}

#[test]
fn a_robot_with_another_fci_version_is_refused_at_open() {
    let emulator = FrankaEmulator::start(EmulatorConfig {
        server_version: 9,
        ..EmulatorConfig::default()
    })
    .unwrap();
    let error = FrankaArm::open(&config_for(&emulator)).unwrap_err();
    let text = error.to_string();
    assert!(
        text.contains("Incompatible library version (server version: 9, library version: 10)"),
        "{text}"
    );
}

#[test]
fn a_target_is_reached_within_the_speed_and_acceleration_limits() {
    let emulator_config = lockstep();
    let (emulator, mut arm, config) = start(emulator_config.clone());
    let start_pose = state(&mut arm).wrist.world_from_wrist;
    let target = offset(&start_pose, 0.05, 0.1);
    let started = Instant::now();
    arm.command_wrist_pose(&target).unwrap();
    wait_until("target reached", Duration::from_secs(10), || {
        let (metres, radians) = distance(
            &state(&mut arm).wrist.world_from_wrist,
            &target.world_from_wrist,
        );
        metres < 1e-4 && radians < 1e-3
    });
    let took = started.elapsed();
    // 5 cm at 0.1 m/s with 0.2 s ramps: no faster than 0.7 s.
    assert!(took >= Duration::from_millis(650), "took {took:?}");
    let snapshot = emulator.snapshot();
    // The generator's limits hold exactly (unit tests of `motion`). What reaches the robot
    // also carries franka-rs's rate limiter catching up, at up to the FR3's own limits, after
    // cycles this non-realtime test machine misses: those are rare, so the 95th percentile
    // of the commanded speed must respect the configured limit.
    let mut speeds = snapshot.speeds_m_s.clone();
    speeds.sort_by(f64::total_cmp);
    assert!(speeds.len() > 300, "{} checked cycles", speeds.len());
    let p95 = speeds[speeds.len() * 95 / 100];
    assert!(
        p95 <= config.max_speed_m_s * 1.02,
        "95th percentile speed {p95} m/s"
    );
    assert!(
        snapshot.max_speed_m_s >= config.max_speed_m_s * 0.95,
        "cruised at {}",
        snapshot.max_speed_m_s
    );
    assert_eq!(snapshot.moves_started, 1);
    assert!(snapshot.motion_running, "the motion holds the target");
    // What the emulated robot holds is the O_T_EE that puts the wrist at the target.
    let expected_ee = config
        .frames()
        .base_from_ee(&target.world_from_wrist, &emulator_config.flange_from_ee);
    let (metres, radians) = distance(&snapshot.base_from_ee, &expected_ee);
    assert!(metres < 1e-4 && radians < 1e-3);
    let state = state(&mut arm);
    assert!(state.faults.is_empty() && !state.stopped, "{state:?}");
    // Identity frames are not what was tested.
    assert_ne!(config.frames(), ArmFrames::default());
}

#[test]
fn targets_outside_the_workspace_are_refused_without_moving() {
    let emulator = FrankaEmulator::start(lockstep()).unwrap();
    let mut config = config_for(&emulator);
    let mut arm = FrankaArm::open(&config).unwrap();
    let here = state(&mut arm).wrist.world_from_wrist.translation.vector;
    drop(arm);
    let margin = 0.1;
    config.workspace = Some(WorkspaceBox {
        min_m: [here.x - margin, here.y - margin, here.z - margin],
        max_m: [here.x + margin, here.y + margin, here.z + margin],
    });
    let mut arm = FrankaArm::open(&config).unwrap();
    let start_pose = state(&mut arm).wrist.world_from_wrist;
    let error = arm
        .command_wrist_pose(&offset(&start_pose, 0.2, 0.0))
        .unwrap_err();
    assert!(
        error.to_string().contains("outside the workspace"),
        "{error}"
    );
    std::thread::sleep(Duration::from_millis(20));
    assert_eq!(emulator.snapshot().moves_started, 0);
    arm.command_wrist_pose(&offset(&start_pose, 0.05, 0.0))
        .unwrap();
    wait_until("inside target taken", Duration::from_secs(5), || {
        emulator.snapshot().moves_started == 1
    });
}

#[test]
fn stop_brakes_ends_the_motion_and_refuses_commands_until_resume() {
    let (emulator, mut arm, _) = start(lockstep());
    let start_pose = state(&mut arm).wrist.world_from_wrist;
    arm.command_wrist_pose(&offset(&start_pose, 0.3, 0.0))
        .unwrap();
    wait_until("cruising", Duration::from_secs(5), || {
        emulator.snapshot().max_speed_m_s > 0.09
    });
    arm.stop().unwrap();
    let error = arm
        .command_wrist_pose(&offset(&start_pose, 0.0, 0.0))
        .unwrap_err();
    assert!(matches!(error, DeviceError::Refused { .. }), "{error}");
    assert!(state(&mut arm).stopped);
    wait_until("motion finished", Duration::from_secs(2), || {
        let snapshot = emulator.snapshot();
        !snapshot.motion_running && snapshot.moves_finished == 1
    });
    let snapshot = emulator.snapshot();
    assert!(
        snapshot.errors.is_empty(),
        "a clean stop, no reflex: {:?}",
        snapshot.errors
    );
    let held = snapshot.base_from_ee;
    std::thread::sleep(Duration::from_millis(50));
    assert_eq!(
        emulator.snapshot().base_from_ee,
        held,
        "the arm stays where it stopped"
    );

    arm.resume().unwrap();
    assert!(!state(&mut arm).stopped);
    let here = state(&mut arm).wrist.world_from_wrist;
    arm.command_wrist_pose(&offset(&here, -0.01, 0.0)).unwrap();
    wait_until("second motion", Duration::from_secs(5), || {
        emulator.snapshot().moves_started == 2
    });
}

#[test]
fn a_reflex_is_reported_by_name_and_cleared_by_resume() {
    let (emulator, mut arm, _) = start(lockstep());
    let start_pose = state(&mut arm).wrist.world_from_wrist;
    arm.command_wrist_pose(&offset(&start_pose, 0.2, 0.0))
        .unwrap();
    wait_until("moving", Duration::from_secs(5), || {
        emulator.snapshot().commands > 50
    });
    assert!(emulator.inject_reflex("cartesian_reflex"));
    assert!(!emulator.inject_reflex("no_such_flag"));
    wait_until("reflex reported", Duration::from_secs(2), || {
        has_fault(&state(&mut arm), "cartesian_reflex")
    });
    let reported = state(&mut arm);
    assert!(reported.stopped);
    let fault = reported
        .faults
        .iter()
        .find(|fault| fault.kind == "cartesian_reflex")
        .unwrap();
    assert!(!fault.detail.is_empty());
    let error = arm
        .command_wrist_pose(&offset(&start_pose, 0.0, 0.0))
        .unwrap_err();
    assert!(error.to_string().contains("cartesian_reflex"), "{error}");

    arm.resume().unwrap();
    assert_eq!(emulator.snapshot().recoveries, 1);
    let cleared = state(&mut arm);
    assert!(cleared.faults.is_empty() && !cleared.stopped, "{cleared:?}");
    let here = cleared.wrist.world_from_wrist;
    arm.command_wrist_pose(&offset(&here, 0.01, 0.0)).unwrap();
    wait_until("moving again", Duration::from_secs(5), || {
        emulator.snapshot().moves_started == 2
    });
}

#[test]
fn lost_commands_raise_communication_constraints_violation() {
    let (emulator, mut arm, _) = start(EmulatorConfig {
        missed_commands_for_reflex: 30,
        ..lockstep()
    });
    let start_pose = state(&mut arm).wrist.world_from_wrist;
    arm.command_wrist_pose(&offset(&start_pose, 0.1, 0.0))
        .unwrap();
    wait_until("moving", Duration::from_secs(5), || {
        emulator.snapshot().commands > 50
    });
    emulator.set_dropping_commands(true);
    wait_until("violation reported", Duration::from_secs(2), || {
        has_fault(&state(&mut arm), "communication_constraints_violation")
    });
    emulator.set_dropping_commands(false);
    arm.resume().unwrap();
    let state = state(&mut arm);
    assert!(state.faults.is_empty(), "{state:?}");
}

#[test]
fn the_user_stop_is_reported_and_blocks_resume_while_pressed() {
    let (emulator, mut arm, _) = start(lockstep());
    emulator.set_user_stop(true);
    wait_until("user stop reported", Duration::from_secs(2), || {
        has_fault(&state(&mut arm), "user_stop")
    });
    assert!(state(&mut arm).stopped);
    let here = state(&mut arm).wrist.world_from_wrist;
    assert!(arm.command_wrist_pose(&offset(&here, 0.01, 0.0)).is_err());
    let error = arm.resume().unwrap_err();
    assert!(error.to_string().contains("recovery"), "{error}");
    emulator.set_user_stop(false);
    arm.resume().unwrap();
    let state = state(&mut arm);
    assert!(!state.stopped && state.faults.is_empty(), "{state:?}");
}

#[test]
fn a_pulled_cable_reports_disconnected() {
    let (emulator, mut arm, _) = start(lockstep());
    state(&mut arm);
    emulator.cut_connection();
    wait_until("disconnected", Duration::from_secs(3), || {
        matches!(arm.read_state(), Err(DeviceError::Disconnected { .. }))
    });
    let here = Isometry3::identity();
    assert!(
        arm.command_wrist_pose(&WristPose {
            world_from_wrist: here
        })
        .is_err()
            || arm.read_state().is_err()
    );
    // Once the client's receive times out (1 s), the reason names the lost link.
    wait_until(
        "link loss named",
        Duration::from_secs(3),
        || matches!(arm.read_state(), Err(DeviceError::Disconnected { reason, .. }) if reason.contains("communication_lost")),
    );
    assert!(
        arm.resume().is_err(),
        "the emulator no longer accepts connections"
    );
}
