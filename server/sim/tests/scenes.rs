//! A scene's parts reach the world: the hand starts where the scene says, the sheet lies where
//! it is turned, drawn friction decides whether a side drags the sheet.

mod support;

use nalgebra::Vector3;
use pptac_sim::{ActuationErrors, HandStart, Material, Scene, SheetSpec, SimLab, TerrainSpec};
use support::lab::urdf_lab;

/// Mean of the four sensor origins' x, y (what the home pose centres over the origin), and
/// the direction from the thumb's sensor to the index finger's in the horizontal plane,
/// radians.
fn sensors_centre_and_heading(lab: &SimLab) -> ([f64; 2], f64) {
    let world = lab.world().lock();
    let origins = world
        .world
        .contacts()
        .map(|contact| contact.world_from_sensor.translation.vector);
    let mean = origins
        .iter()
        .fold(Vector3::zeros(), |sum, o| sum + o / 4.0);
    // Finger::ALL order: thumb, index, middle, ring.
    let across = origins[1] - origins[0];
    ([mean.x, mean.y], across.y.atan2(across.x))
}

#[test]
fn the_hand_starts_where_the_scene_says() {
    let lab = urdf_lab();
    let restart = |start: HandStart| {
        let mut world = lab.world().lock();
        world.world.set_scene(&Scene {
            hand_start: start,
            ..Scene::default()
        });
        world.restart_for_trial(1);
        // Without the drawn hand's errors, so that the links are where the encoders say.
        world.world.set_actuation(ActuationErrors::default());
    };
    restart(HandStart::default());
    let (home, home_heading) = sensors_centre_and_heading(&lab);
    assert!(home.iter().all(|c| c.abs() < 1e-9), "{home:?}");
    restart(HandStart {
        offset_m: [0.01, -0.02],
        yaw_deg: 5.0,
    });
    let (moved, moved_heading) = sensors_centre_and_heading(&lab);
    assert!(
        (moved[0] - 0.01).abs() < 1e-9 && (moved[1] + 0.02).abs() < 1e-9,
        "{moved:?}"
    );
    let turned_deg = (moved_heading - home_heading).to_degrees();
    assert!(
        (turned_deg - 5.0).abs() < 1e-6,
        "turned by {turned_deg} degrees"
    );
}

#[test]
fn a_turned_sheet_covers_its_turned_outline() {
    let sheet = SheetSpec {
        size_m: [0.3, 0.1],
        yaw_deg: 90.0,
        ..SheetSpec::default()
    };
    // Turned a quarter: 0.1 m along x, 0.3 m along y.
    assert!(sheet.covers(0.0, 0.14));
    assert!(!sheet.covers(0.14, 0.0));
    assert!(sheet.covers(0.04, 0.0));
    let lab = urdf_lab();
    let mut world = lab.world().lock();
    world.world.set_scene(&Scene {
        sheet: sheet.clone(),
        ..Scene::default()
    });
    assert_eq!(world.world.surface_height_m(0.0, 0.14), sheet.thickness_m());
    assert_eq!(world.world.surface_height_m(0.14, 0.0), 0.0);
}

#[test]
fn drawn_friction_replaces_the_materials() {
    let paper = SheetSpec::default();
    let nominal = Material::Paper.properties();
    assert_eq!(paper.friction().fingertip, nominal.friction_fingertip);
    let slippery = SheetSpec {
        friction_fingertip: Some(0.3),
        ..SheetSpec::default()
    };
    assert_eq!(slippery.friction().fingertip, 0.3);
    assert_eq!(slippery.friction().terrain, nominal.friction_terrain);
    assert!(
        SheetSpec {
            friction_terrain: Some(3.0),
            ..SheetSpec::default()
        }
        .validate()
        .is_err()
    );
    // A book edge turned out of range is refused by name.
    let error = TerrainSpec::Book {
        edge_x_m: 0.0,
        yaw_deg: 60.0,
    }
    .validate()
    .unwrap_err();
    assert!(error.contains("yaw_deg"), "{error}");
}

#[test]
fn a_sheet_across_the_book_edge_bridges_down_to_the_table() {
    let lab = urdf_lab();
    let mut world = lab.world().lock();
    let book = TerrainSpec::Book {
        edge_x_m: 0.0,
        yaw_deg: 0.0,
    };
    world.world.set_scene(&Scene {
        terrain: book.clone(),
        ..Scene::default()
    });
    let bridge = *world
        .world
        .sheet_bridge()
        .expect("an A4 sheet centred on the edge");
    // Paper: (24 D h / q)^(1/4) = 0.111 m.
    assert!((bridge.length_m - 0.111).abs() < 0.001, "{bridge:?}");
    // On the book it lies on the book; in front of the edge it hangs above the table and
    // comes down to it at the lift-off length; the contact surface stays the terrain's (a
    // dome pressing the suspended sheet pushes it down with next to no force).
    let rest = |x: f64| world.world.sheet_rest_height_m(x, 0.0);
    assert_eq!(rest(0.05), 0.02);
    let halfway = rest(-0.5 * bridge.length_m);
    assert!((halfway - 0.02 * 0.1875).abs() < 1e-9, "{halfway}");
    assert_eq!(rest(-bridge.length_m - 0.005), 0.0);
    assert_eq!(
        world.world.surface_height_m(-0.05, 0.0),
        SheetSpec::default().thickness_m()
    );
    // A sheet that does not reach the book lies flat.
    world.world.set_scene(&Scene {
        terrain: book,
        sheet: SheetSpec {
            centre_m: [-0.3, 0.0],
            ..SheetSpec::default()
        },
        ..Scene::default()
    });
    assert!(world.world.sheet_bridge().is_none());
    assert_eq!(world.world.sheet_rest_height_m(-0.05, 0.0), 0.0);
}
