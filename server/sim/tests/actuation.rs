//! The hand's actuation errors reach its links: an encoder offset moves the fingertip as the
//! kinematics says, a finger pressed into the table sits off its goal by its load over the
//! position loop's stiffness (give or take what the dome's friction holds) with the current
//! that balances the load, a finger loaded past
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

/// Advances the world by `seconds` in steps short enough to be integrated, not skipped.
fn run_for(world: &mut SimWorld, seconds: f64) {
    let end = world.time().as_secs_f64() + seconds;
    while world.time().as_secs_f64() < end - 1e-9 {
        let next = (world.time().as_secs_f64() + 0.1).min(end);
        world.advance_to(LabTime::from_secs_f64(next));
    }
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
    // The dome's friction on the table holds the finger anywhere within what it can carry:
    // the joint settles where the position loop's push balances the normal load give or
    // take the friction's torque.
    let friction = *world.friction_torque_nm();
    let load = *world.load_torque_nm();
    let normal_load: JointVector = std::array::from_fn(|joint| load[joint] - friction[joint]);
    let stiffness_nm_rad = 0.93 / 1.80 * 1.5;
    assert!(
        friction.iter().any(|nm| nm.abs() > 1e-3),
        "the dome's friction loads the finger"
    );
    for joint in index_joints() {
        let deflection = goal[joint] - world.hand.position_rad[joint];
        let expected = -normal_load[joint] / stiffness_nm_rad;
        let give_rad = friction[joint].abs() / stiffness_nm_rad;
        assert!(
            (deflection - expected).abs() < give_rad + 0.2 * expected.abs().max(1e-3),
            "{}: sits {deflection:.4} rad off its goal, normal load {:.4} N m wants {expected:.4} +- {give_rad:.4}",
            JOINTS[joint].name,
            normal_load[joint]
        );
        // Present current is the push that balances the load (within the reading's noise).
        let holding_ma = -normal_load[joint] / (0.93 / 1.80) * 1e3;
        let give_ma = friction[joint].abs() / (0.93 / 1.80) * 1e3;
        assert!(
            (world.hand.current_ma[joint] - holding_ma).abs()
                < give_ma + 20.0 + 0.2 * holding_ma.abs(),
            "{}: {} mA, the normal load wants {holding_ma:.0} +- {give_ma:.0} mA",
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

#[test]
fn a_flat_hand_lowered_onto_the_table_stops_on_its_links_and_palm() {
    let lab = urdf_lab();
    let mut shared = lab.world().lock();
    let world = &mut shared.world;
    world.set_actuation(ActuationErrors::default());
    world.reset_for_trial();
    // Fingers straight (as after power-up): the domes point along the palm, the phalanges
    // and the palm face the table.
    world.set_goal_rad(&[0.0; JOINT_COUNT]);
    run_for(world, 1.0);
    let mut lowered = world.arm.world_from_wrist;
    lowered.translation.vector.z -= 0.3;
    world.arm.commanded_world_from_wrist = lowered;
    run_for(world, 2.5);
    let penetration_m = *world.link_penetration_m();
    let deepest_m = penetration_m
        .iter()
        .copied()
        .fold(f64::NEG_INFINITY, f64::max);
    // Something rests on the table, no deeper than the last 2 ms step's motion.
    assert!(
        deepest_m > -1e-3 && deepest_m < 1e-3,
        "links and palm reach {penetration_m:?} m into the table"
    );
    assert!(
        world.arm.world_from_wrist.translation.z > lowered.translation.z + 0.1,
        "the arm stopped on the hand"
    );
    let depths = world.contacts().map(|contact| contact.max_indentation_mm);
    assert!(depths.iter().all(|&d| d < MAX_INDENTATION_MM), "{depths:?}");
}

#[test]
fn a_dome_pressed_on_a_slope_is_pushed_along_its_normal() {
    let lab = urdf_lab();
    let mut shared = lab.world().lock();
    let world = &mut shared.world;
    world.set_scene(&pptac_sim::Scene {
        terrain: pptac_sim::TerrainSpec::Slope { angle_deg: 20.0 },
        ..pptac_sim::Scene::default()
    });
    world.set_actuation(ActuationErrors::default());
    world.reset_for_trial();
    // Down at 1 cm/s until a dome is pressed 0.5 mm, then let it settle.
    while world
        .contacts()
        .iter()
        .all(|contact| contact.max_indentation_mm < 0.5)
    {
        let mut lower = world.arm.world_from_wrist;
        lower.translation.vector.z -= 0.0001;
        world.arm.commanded_world_from_wrist = lower;
        run_for(world, 0.01);
        assert!(world.time().as_secs_f64() < 20.0, "never reached the slope");
    }
    run_for(world, 0.5);
    let (sin, cos) = 20.0_f64.to_radians().sin_cos();
    let slope_normal = Vector3::new(-sin, 0.0, cos);
    let pressed: Vec<_> = world
        .contacts()
        .iter()
        .filter(|contact| contact.max_indentation_mm > 0.3)
        .collect();
    assert!(!pressed.is_empty());
    for contact in pressed {
        let off_deg = contact
            .force_direction_world
            .angle(&slope_normal)
            .to_degrees();
        assert!(off_deg < 3.0, "{off_deg} degrees off the slope's normal");
    }
}

#[test]
fn a_dome_dragged_over_the_table_is_held_back_by_its_friction() {
    let lab = urdf_lab();
    let mut shared = lab.world().lock();
    let world = &mut shared.world;
    world.set_actuation(ActuationErrors::default());
    press_the_table(world);
    let index = Finger::Index.index();
    let depth_mm = world.contacts()[index].max_indentation_mm;
    assert!(depth_mm > 0.3, "{depth_mm}");
    // Drag the whole hand 1 cm sideways (world -y) at 2 cm/s.
    let start = world.arm.world_from_wrist;
    for step in 1..=50 {
        let mut target = start;
        target.translation.vector.y -= 0.01 * f64::from(step) / 50.0;
        world.arm.commanded_world_from_wrist = target;
        run_for(world, 0.01);
    }
    let sheet = world.sheet_state();
    let friction = world.sheet().friction();
    let normal_n = world.contacts()[index].max_indentation_mm;
    // Sliding over the sheet it meets the dome's friction; dragging it, at least the
    // terrain's friction under it.
    let friction_n = sheet.friction_n[index];
    assert!(
        friction_n >= friction.terrain * normal_n - 1e-9
            && friction_n <= friction.fingertip * normal_n + 0.2,
        "{friction_n} N at {normal_n} N normal"
    );
    // It loads the finger's joints against the motion: the torque a force along +y (the
    // friction's direction) gives them.
    let torque = world.friction_torque_nm();
    let hand = UrdfHand::pptac().unwrap();
    let centre_m = Point3::new(0.0, 0.0, 0.006);
    let mut along_y = [Vector3::zeros(); 4];
    along_y[index] = Vector3::y() * friction_n;
    let expected = hand.joint_torques_nm(
        &world.arm.world_from_wrist,
        &world.hand.position_rad,
        &centre_m,
        &along_y,
    );
    let loaded: Vec<usize> = index_joints()
        .into_iter()
        .filter(|&joint| expected[joint].abs() > 1e-3)
        .collect();
    assert!(!loaded.is_empty(), "a +y force gives {expected:?}");
    for joint in loaded {
        assert!(
            (torque[joint] - expected[joint]).abs() < 0.1 * expected[joint].abs(),
            "{}: friction torque {:.5} N m, a +y force of {friction_n:.3} N gives {:.5}",
            JOINTS[joint].name,
            torque[joint],
            expected[joint]
        );
    }
}
