//! The hand's actuation errors reach its links: an encoder offset moves the fingertip as the
//! kinematics says, a finger pressed into the table sits off its goal by its load over the
//! position loop's stiffness with the current that balances the load, a finger loaded past
//! its current limit's torque stalls, a finger driven into the terrain jams with its current
//! at the limit, and the joint torques match the kinematics' finite differences.

mod support;

use nalgebra::{Isometry3, Point3, Vector3};
use pptac_devices::{Finger, JOINT_COUNT, JOINTS, JointVector, LabTime};
use pptac_sim::{
    ActuationErrors, FingertipKinematics, MAX_INDENTATION_MM, READY_POSE_RAD, SimErrors, SimWorld,
    UrdfHand,
};
use support::lab::urdf_lab;

/// Lowers the hand from its start until its domes press the table (the home pose's lowest
/// dome is 3 cm up) and lets it settle for 1.5 s; answers the joint goals it held.
fn press_the_table(world: &mut SimWorld) -> JointVector {
    world.reset_for_trial();
    let mut pressed = world.arm.world_from_wrist;
    pressed.translation.vector.z -= 0.034;
    world.arm.commanded_world_from_wrist = pressed;
    let goal = world.hand.goal_rad;
    let settled = world.time().as_secs_f64() + 1.5;
    world.advance_to(LabTime::from_secs_f64(settled));
    goal
}

/// The index finger's joints.
fn index_joints() -> Vec<usize> {
    (0..JOINT_COUNT)
        .filter(|&j| JOINTS[j].finger == Finger::Index)
        .collect()
}

#[test]
fn an_encoder_offset_moves_the_fingertip_as_the_kinematics_says() {
    let lab = urdf_lab();
    let mut shared = lab.world().lock();
    let world = &mut shared.world;
    world.set_actuation(ActuationErrors::default());
    world.reset_for_trial();
    let wrist = world.arm.world_from_wrist;
    let index = Finger::Index.index();
    let nominal = world.contacts()[index].world_from_sensor.translation.vector;
    let mcp = index_joints()[1];
    let mut offset = [0.0; JOINT_COUNT];
    offset[mcp] = 0.05;
    world.set_actuation(ActuationErrors {
        joint_offset_rad: offset,
        backlash_rad: 0.0,
    });
    let moved = world.contacts()[index].world_from_sensor.translation.vector;
    let hand = UrdfHand::pptac().unwrap();
    let mut q = READY_POSE_RAD;
    q[mcp] += 0.05;
    let expected = hand.world_from_sensors(&wrist, &q)[index]
        .translation
        .vector;
    assert!((moved - expected).norm() < 1e-12);
    // The encoders still read the nominal pose: a controller on the nominal URDF is off by
    // this much at the fingertip.
    assert_eq!(world.hand.position_rad, READY_POSE_RAD);
    let off_mm = (moved - nominal).norm() * 1e3;
    assert!(
        off_mm > 2.0,
        "0.05 rad at the MCP moves the sensor {off_mm:.2} mm"
    );
}

#[test]
fn a_finger_pressed_into_the_table_sits_off_its_goal_with_the_current_that_holds_the_load() {
    let lab = urdf_lab();
    let mut shared = lab.world().lock();
    let world = &mut shared.world;
    world.set_actuation(ActuationErrors::default());
    let goal = press_the_table(world);
    let depths = world.contacts().map(|contact| contact.max_indentation_mm);
    let index = Finger::Index.index();
    assert!(
        depths[index] > 0.5 && depths[index] < MAX_INDENTATION_MM,
        "index dome pressed {:.2} mm ({depths:?})",
        depths[index]
    );
    let load = *world.load_torque_nm();
    let stiffness_nm_rad = 0.93 / 1.80 * 1.5;
    for joint in index_joints() {
        let deflection = goal[joint] - world.hand.position_rad[joint];
        let expected = -load[joint] / stiffness_nm_rad;
        assert!(
            (deflection - expected).abs() < 0.2 * expected.abs().max(1e-3),
            "{}: sits {deflection:.4} rad off its goal, load {:.4} N m wants {expected:.4}",
            JOINTS[joint].name,
            load[joint]
        );
        // Present current balances the load (within the reading's noise).
        let holding_ma = -load[joint] / (0.93 / 1.80) * 1e3;
        assert!(
            (world.hand.current_ma[joint] - holding_ma).abs() < 20.0 + 0.2 * holding_ma.abs(),
            "{}: {} mA, the load wants {holding_ma:.0} mA",
            JOINTS[joint].name,
            world.hand.current_ma[joint]
        );
    }
    let mcp = index_joints()[1];
    assert!(
        goal[mcp] - world.hand.position_rad[mcp] > 0.01,
        "the loaded MCP gives way: {:.4} rad",
        goal[mcp] - world.hand.position_rad[mcp]
    );
}

#[test]
fn a_finger_driven_into_the_table_jams_with_its_current_at_the_limit() {
    let lab = urdf_lab();
    let mut shared = lab.world().lock();
    let world = &mut shared.world;
    world.set_actuation(ActuationErrors::default());
    let goal = press_the_table(world);
    let index = Finger::Index.index();
    let mcp = index_joints()[1];
    let holding_ma = world.hand.current_ma[mcp].abs();
    // Which way the MCP must turn to drive the dome down into the table.
    let hand = UrdfHand::pptac().unwrap();
    let wrist = world.arm.world_from_wrist;
    let dome_z = |q: &JointVector| hand.world_from_sensors(&wrist, q)[index].translation.z;
    let mut flexed = world.hand.position_rad;
    flexed[mcp] += 0.1;
    let down = if dome_z(&flexed) < dome_z(&world.hand.position_rad) {
        1.0
    } else {
        -1.0
    };
    let mut driven = goal;
    driven[mcp] += down * 0.6;
    world.set_goal_rad(&driven);
    let start_rad = world.hand.position_rad[mcp];
    let later = world.time().as_secs_f64() + 1.0;
    world.advance_to(LabTime::from_secs_f64(later));
    let moved_rad = (world.hand.position_rad[mcp] - start_rad) * down;
    assert!(
        moved_rad < 0.1,
        "the MCP went {moved_rad:.3} rad of the 0.6 it was sent"
    );
    assert!(
        world.contacts()[index].max_indentation_mm <= MAX_INDENTATION_MM + 0.1,
        "the dome is {:.2} mm into the table",
        world.contacts()[index].max_indentation_mm
    );
    let limit_ma = world.motor().current_limit_ma;
    let jammed_ma = world.hand.current_ma[mcp].abs();
    assert!(
        jammed_ma > limit_ma - 15.0 && jammed_ma > holding_ma + 300.0,
        "{jammed_ma:.0} mA jammed, {holding_ma:.0} mA holding, limit {limit_ma:.0} mA"
    );
    assert!(world.hand.velocity_rad_s[mcp].abs() < 0.01, "it stopped");
}

/// The URDF hand's poses with the trait's default, finite-difference joint torques.
struct FiniteDifferences(UrdfHand);

impl FingertipKinematics for FiniteDifferences {
    fn world_from_sensors(
        &self,
        world_from_wrist: &Isometry3<f64>,
        position_rad: &JointVector,
    ) -> [Isometry3<f64>; 4] {
        self.0.world_from_sensors(world_from_wrist, position_rad)
    }
}

#[test]
fn joint_torques_match_finite_differences() {
    let hand = UrdfHand::pptac().unwrap();
    let wrist = Isometry3::translation(0.1, -0.05, 0.2);
    let point = Point3::new(0.0, 0.0, 0.006);
    let forces = [
        Vector3::new(0.0, 0.0, 1.5),
        Vector3::new(0.3, 0.0, 2.0),
        Vector3::zeros(),
        Vector3::new(0.0, -0.2, 0.7),
    ];
    let analytic = hand.joint_torques_nm(&wrist, &READY_POSE_RAD, &point, &forces);
    let numeric = FiniteDifferences(UrdfHand::pptac().unwrap()).joint_torques_nm(
        &wrist,
        &READY_POSE_RAD,
        &point,
        &forces,
    );
    for joint in 0..JOINT_COUNT {
        assert!(
            (analytic[joint] - numeric[joint]).abs() < 1e-6,
            "{}: {} against {}",
            JOINTS[joint].name,
            analytic[joint],
            numeric[joint]
        );
    }
    assert!(analytic.iter().any(|torque| torque.abs() > 0.01));
}

#[test]
fn switched_off_errors_leave_the_hand_ideal() {
    let lab = urdf_lab();
    let mut shared = lab.world().lock();
    let world = &mut shared.world;
    world.set_errors(SimErrors {
        compliance: false,
        ..SimErrors::default()
    });
    let goal = press_the_table(world);
    let index = Finger::Index.index();
    assert!(world.contacts()[index].max_indentation_mm > 0.5);
    assert_eq!(*world.load_torque_nm(), [0.0; JOINT_COUNT]);
    for joint in index_joints() {
        assert!((goal[joint] - world.hand.position_rad[joint]).abs() < 1e-6);
    }
    // Switching actuation errors off zeroes the drawn ones, and a restart draws none.
    world.set_errors(SimErrors {
        actuation: false,
        ..SimErrors::default()
    });
    assert_eq!(*world.actuation(), ActuationErrors::default());
    world.restart_for_trial(7);
    assert_eq!(*world.actuation(), ActuationErrors::default());
    world.set_errors(SimErrors::default());
    world.restart_for_trial(7);
    assert_ne!(*world.actuation(), ActuationErrors::default());
}

#[test]
fn a_finger_loaded_past_its_current_limit_stalls_with_the_current_at_the_limit() {
    let lab = urdf_lab();
    let mut shared = lab.world().lock();
    let world = &mut shared.world;
    world.set_actuation(ActuationErrors::default());
    let goal = press_the_table(world);
    let index = index_joints();
    let mcp = index[1];
    let load_nm = world.load_torque_nm()[mcp];
    let held_off_rad = goal[mcp] - world.hand.position_rad[mcp];
    // The same press with the current limited to a twentieth of the load's torque: the
    // motor cannot hold, the finger is pushed back until the load falls to what it can give.
    let motor = *world.motor();
    let limit_ma = 0.5 * load_nm.abs() / motor.torque_per_current_nm_a * 1e3;
    world.set_motor(pptac_sim::MotorModel {
        current_limit_ma: limit_ma,
        ..motor
    });
    let goal = press_the_table(world);
    let stalled_off_rad = goal[mcp] - world.hand.position_rad[mcp];
    assert!(
        stalled_off_rad > held_off_rad + 0.005,
        "stalled {stalled_off_rad:.4} rad off its goal, held {held_off_rad:.4} rad off"
    );
    // Pushed back until the load is what the limited current gives.
    let limit_nm = limit_ma * 1e-3 * motor.torque_per_current_nm_a;
    let now_nm = world.load_torque_nm()[mcp].abs();
    assert!(
        (now_nm - limit_nm).abs() < 0.2 * limit_nm,
        "load {now_nm:.4} N m against the limit's {limit_nm:.4} N m (it was {:.4})",
        load_nm.abs()
    );
    assert!(
        (world.hand.current_ma[mcp].abs() - limit_ma).abs() < 15.0,
        "{} mA at a limit of {limit_ma:.0} mA",
        world.hand.current_ma[mcp]
    );
    assert!(world.hand.velocity_rad_s[mcp].abs() < 0.01, "it stopped");
}
