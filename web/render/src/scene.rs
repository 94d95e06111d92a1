//! Pure scene building: the lab's state in, one triangle list in world coordinates out.
//!
//! No GPU here, so that every step (kinematics, arm posing, dome colours) is unit-tested.

use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};

use crate::mesh::{self, Vertex};
use crate::model::{JointMotion, ModelError, RobotModel, Shape};

/// The sensors in the order of the lab's snapshot: thumb, index, middle, ring.
pub const SENSOR_NAMES: [&str; 4] = ["thumb", "index", "middle", "ring"];

/// Radius of the R-Tac elastomer dome, mm (analytic sphere of the calibration crate).
pub const DOME_RADIUS_MM: f64 = 15.1;

/// Height of the dome's sphere centre above the sensor origin, mm.
pub const DOME_CENTRE_Z_MM: f64 = 6.0;

/// How a sensor's camera sees its dome: a pinhole at map resolution and the camera pose.
/// Distortion is ignored: it moves colours by well under a dome vertex spacing.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DomeProjection {
    /// Focal length x, map pixels.
    pub fx: f64,
    /// Focal length y, map pixels.
    pub fy: f64,
    /// Principal point x, map pixels.
    pub cx: f64,
    /// Principal point y, map pixels.
    pub cy: f64,
    /// Camera pose: maps sensor-frame mm to camera-frame mm.
    pub camera_from_sensor: Isometry3<f64>,
}

impl DomeProjection {
    /// The R-Tac's nominal camera (7.1 mm below the sensor origin, image +v along sensor +x)
    /// with the given pinhole at the map's resolution.
    pub fn rtac_nominal(fx: f64, fy: f64, cx: f64, cy: f64) -> Self {
        Self {
            fx,
            fy,
            cx,
            cy,
            camera_from_sensor: Isometry3::from_parts(
                Translation3::new(0.0, 0.0, 7.1),
                UnitQuaternion::from_axis_angle(&Vector3::z_axis(), std::f64::consts::FRAC_PI_2),
            ),
        }
    }

    /// The map pixel (u, v) that sees a sensor-frame point (mm), if it is in front of the camera.
    pub fn pixel_of(&self, point_sensor_mm: &Point3<f64>) -> Option<(f64, f64)> {
        let point = self.camera_from_sensor * point_sensor_mm;
        (point.z > 1e-6).then(|| {
            (
                self.fx * point.x / point.z + self.cx,
                self.fy * point.y / point.z + self.cy,
            )
        })
    }
}

/// A per-pixel indentation map of one sensor, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct DepthMap {
    /// Width, pixels.
    pub width: u32,
    /// Height, pixels.
    pub height: u32,
    /// Indentation per pixel, mm (NaN where the camera does not see the dome).
    pub depth_mm: Vec<f32>,
    /// How the pixels map onto the dome.
    pub projection: DomeProjection,
}

impl DepthMap {
    /// The depth (mm) the map shows at a sensor-frame point; 0 outside the image or mask.
    pub fn depth_at(&self, point_sensor_mm: &Point3<f64>) -> f32 {
        let Some((u, v)) = self.projection.pixel_of(point_sensor_mm) else {
            return 0.0;
        };
        let (u, v) = (u.round(), v.round());
        if u < 0.0 || v < 0.0 || u >= f64::from(self.width) || v >= f64::from(self.height) {
            return 0.0;
        }
        let index = v as usize * self.width as usize + u as usize;
        match self.depth_mm.get(index) {
            Some(depth) if depth.is_finite() => depth.max(0.0),
            _ => 0.0,
        }
    }
}

/// One dome's live state.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct DomeState {
    /// The indentation map, if any arrived yet.
    pub depth_map: Option<DepthMap>,
    /// Uniform indentation used where no map is known (e.g. d_tac from `/api/state`), mm.
    pub fallback_depth_mm: f32,
}

/// Everything the scene shows at one instant.
#[derive(Debug, Clone, PartialEq)]
pub struct SceneState {
    /// Joint positions by URDF joint name (hand joints from `/api/state`), rad.
    pub joint_positions_rad: Vec<(String, f64)>,
    /// The measured wrist (FR3 flange) pose in the world (the table's frame), m.
    pub world_from_wrist: Isometry3<f64>,
    /// The domes in [`SENSOR_NAMES`] order.
    pub domes: [DomeState; 4],
}

impl Default for SceneState {
    fn default() -> Self {
        Self {
            joint_positions_rad: Vec::new(),
            // The simulated lab's home pose: flange z along world +x, domes over the origin.
            world_from_wrist: Isometry3::from_parts(
                Translation3::new(-0.126, -0.012, 0.16),
                UnitQuaternion::from_axis_angle(&Vector3::y_axis(), std::f64::consts::FRAC_PI_2),
            ),
            domes: Default::default(),
        }
    }
}

/// Depth at and beyond which [`depth_colour`] no longer changes, mm (its last stop).
pub const DEPTH_COLOUR_SATURATES_MM: f32 = 2.0;

/// Colour of an undeformed dome and the colour map of indentation depth (mm -> linear RGB).
pub fn depth_colour(depth_mm: f32) -> [f32; 4] {
    const STOPS: [(f32, [f32; 3]); 5] = [
        (0.0, [0.92, 0.92, 0.86]),
        (0.15, [0.35, 0.65, 0.95]),
        (0.6, [0.15, 0.8, 0.45]),
        (1.2, [0.98, 0.85, 0.1]),
        (DEPTH_COLOUR_SATURATES_MM, [0.9, 0.12, 0.08]),
    ];
    let depth = if depth_mm.is_finite() { depth_mm } else { 0.0 };
    let mut colour = STOPS[STOPS.len() - 1].1;
    for pair in STOPS.windows(2) {
        let ((d0, c0), (d1, c1)) = (pair[0], pair[1]);
        if depth <= d1 {
            let t = ((depth - d0) / (d1 - d0)).clamp(0.0, 1.0);
            colour = [0, 1, 2].map(|i| c0[i] + (c1[i] - c0[i]) * t);
            break;
        }
    }
    [colour[0], colour[1], colour[2], 1.0]
}

/// Where the arm's base stands in the world (the table frame), m: behind the sheet so that the
/// home wrist pose over the world origin is reachable.
pub fn world_from_arm_base() -> Isometry3<f64> {
    Isometry3::translation(-0.45, 0.0, 0.0)
}

/// Joints of the arm chain in the model, base to flange.
const ARM_JOINTS: [&str; 7] = [
    "fr3_joint1",
    "fr3_joint2",
    "fr3_joint3",
    "fr3_joint4",
    "fr3_joint5",
    "fr3_joint6",
    "fr3_joint7",
];

/// A comfortable FR3 configuration to start the arm's inverse kinematics from, rad.
const ARM_START_RAD: [f64; 7] = [0.0, 0.3, 0.0, -1.9, 0.0, 2.2, 0.785];

/// The scene's triangles, world frame.
#[derive(Debug, Clone, Default)]
pub struct Scene {
    /// Triangle list (three vertices a triangle), world metres.
    pub vertices: Vec<Vertex>,
    /// Range of [`Self::vertices`] that holds the table (top at z = 0), which the renderer
    /// leaves out when the camera looks from below it.
    pub table_vertices: std::ops::Range<usize>,
    /// Between the palm and the domes, m: what the hand's camera presets look at.
    pub focus_m: Point3<f64>,
    /// Mean of the four dome centres, m.
    pub domes_centroid_m: Point3<f64>,
    /// Dome centres in [`SENSOR_NAMES`] order, world m.
    pub dome_centres_m: [Point3<f64>; 4],
    /// Range of [`Self::vertices`] that holds each dome.
    pub dome_vertex_ranges: [std::ops::Range<usize>; 4],
}

/// Builds scenes from states; keeps the arm's last joint solution to start the next from.
#[derive(Debug, Clone)]
pub struct SceneBuilder {
    model: RobotModel,
    flange: usize,
    domes: [usize; 4],
    arm_q_rad: [f64; 7],
    dome_mesh: Vec<Point3<f64>>,
}

impl SceneBuilder {
    /// A builder for the FR3 carrying the PP-Tac hand.
    pub fn fr3_pptac() -> Result<Self, ModelError> {
        Self::new(RobotModel::fr3_pptac()?)
    }

    /// A builder for a model with links `fr3_flange` and `<sensor>_dome`.
    pub fn new(model: RobotModel) -> Result<Self, ModelError> {
        let find = |name: &str| {
            model.link(name).ok_or_else(|| ModelError::UnknownLink {
                joint: "(scene)".to_owned(),
                link: name.to_owned(),
            })
        };
        let flange = find("fr3_flange")?;
        let domes = [
            find("thumb_dome")?,
            find("index_dome")?,
            find("middle_dome")?,
            find("ring_dome")?,
        ];
        Ok(Self {
            model,
            flange,
            domes,
            arm_q_rad: ARM_START_RAD,
            dome_mesh: mesh::dome_grid_unit(),
        })
    }

    /// The arm's joint angles of the last built scene, rad.
    pub fn arm_joints_rad(&self) -> [f64; 7] {
        self.arm_q_rad
    }

    fn arm_flange(&self, q_rad: &[f64; 7]) -> Isometry3<f64> {
        let poses = self.model.forward(|name| {
            ARM_JOINTS
                .iter()
                .position(|joint| *joint == name)
                .map(|i| q_rad[i])
        });
        poses[self.flange]
    }

    /// Damped least squares on a numeric Jacobian: the arm follows the wrist pose closely
    /// enough to draw (the hand itself is placed at the measured wrist pose exactly).
    fn solve_arm(&mut self, base_from_flange_goal: &Isometry3<f64>) {
        let error_of = |pose: &Isometry3<f64>| {
            let position = base_from_flange_goal.translation.vector - pose.translation.vector;
            let rotation = (base_from_flange_goal.rotation * pose.rotation.inverse()).scaled_axis();
            nalgebra::Vector6::new(
                position.x,
                position.y,
                position.z,
                0.3 * rotation.x,
                0.3 * rotation.y,
                0.3 * rotation.z,
            )
        };
        let mut q = self.arm_q_rad;
        for _ in 0..30 {
            let pose = self.arm_flange(&q);
            let error = error_of(&pose);
            if error.norm() < 1e-5 {
                break;
            }
            let mut jacobian = nalgebra::SMatrix::<f64, 6, 7>::zeros();
            for column in 0..7 {
                let mut moved = q;
                moved[column] += 1e-6;
                let delta = (error_of(&pose) - error_of(&self.arm_flange(&moved))) / 1e-6;
                jacobian.set_column(column, &delta);
            }
            let damping = 1e-3;
            let jjt = jacobian * jacobian.transpose()
                + nalgebra::Matrix6::identity() * (damping * damping);
            let Some(step) = jjt.lu().solve(&error) else {
                break;
            };
            let dq = jacobian.transpose() * step;
            for (value, delta) in q.iter_mut().zip(dq.iter()) {
                *value += delta.clamp(-0.3, 0.3);
            }
        }
        if q.iter().all(|value| value.is_finite()) {
            self.arm_q_rad = q;
        }
    }

    /// The scene of one state.
    pub fn build(&mut self, state: &SceneState) -> Scene {
        let world_from_base = world_from_arm_base();
        self.solve_arm(&(world_from_base.inverse() * state.world_from_wrist));
        let arm_q = self.arm_q_rad;
        let base_from_link = self.model.forward(|name| {
            ARM_JOINTS
                .iter()
                .position(|joint| *joint == name)
                .map(|i| arm_q[i])
                .or_else(|| {
                    state
                        .joint_positions_rad
                        .iter()
                        .find(|(joint, _)| joint == name)
                        .map(|(_, position)| *position)
                })
        });
        let flange_from_base = base_from_link[self.flange].inverse();
        let world_from_link: Vec<Isometry3<f64>> = base_from_link
            .iter()
            .enumerate()
            .map(|(link, base_from_link)| {
                if self.model.is_descendant(link, self.flange) {
                    state.world_from_wrist * flange_from_base * base_from_link
                } else {
                    world_from_base * base_from_link
                }
            })
            .collect();
        let mut vertices = Vec::with_capacity(40_000);
        mesh::push_box(
            &mut vertices,
            &Isometry3::translation(-0.15, 0.0, -0.01),
            [1.0, 0.8, 0.02],
            [0.32, 0.3, 0.28, 1.0],
        );
        let table = 0..vertices.len();
        let mut children_of_link = vec![0usize; self.model.links.len()];
        for joint in &self.model.joints {
            children_of_link[joint.parent] += 1;
        }
        for (index, link) in self.model.links.iter().enumerate() {
            if self.domes.contains(&index) {
                continue;
            }
            let world_from_this = &world_from_link[index];
            for visual in &link.visuals {
                let pose = world_from_this * visual.link_from_shape;
                match visual.shape {
                    Shape::Box(size) => mesh::push_box(&mut vertices, &pose, size, visual.colour),
                    Shape::Cylinder { radius_m, length_m } => {
                        mesh::push_cylinder(&mut vertices, &pose, radius_m, length_m, visual.colour)
                    }
                    Shape::Sphere(radius) => {
                        mesh::push_sphere(&mut vertices, &pose, radius, visual.colour)
                    }
                }
            }
            // The arm's URDF has cylinders at its joints only, and a URDF without visuals has
            // nothing: rods from each link to its moving children show the chain.
            let in_hand = self.model.is_descendant(index, self.flange);
            if (link.visuals.is_empty() || !in_hand) && children_of_link[index] > 0 {
                for joint in self.model.joints.iter().filter(|joint| {
                    joint.parent == index && !matches!(joint.motion, JointMotion::Fixed)
                }) {
                    let from = world_from_this.translation.vector;
                    let to = world_from_link[joint.child].translation.vector;
                    let (radius, colour) = match link.visuals.first() {
                        Some(visual) if !in_hand => (0.045, visual.colour),
                        _ => (0.006, [0.6, 0.6, 0.6, 1.0]),
                    };
                    mesh::push_rod(&mut vertices, &from, &to, radius, colour);
                }
            }
        }
        let mut dome_vertex_ranges: [std::ops::Range<usize>; 4] = Default::default();
        let mut dome_centres_m = [Point3::origin(); 4];
        for (sensor, &dome_link) in self.domes.iter().enumerate() {
            let world_from_dome = &world_from_link[dome_link];
            dome_centres_m[sensor] = Point3::from(world_from_dome.translation.vector);
            let start = vertices.len();
            let dome = &state.domes[sensor];
            mesh::push_dome(
                &mut vertices,
                world_from_dome,
                &self.dome_mesh,
                DOME_RADIUS_MM * 1e-3,
                |unit_point| {
                    // Dome frame (centre) -> sensor frame, mm.
                    let point_sensor_mm = Point3::new(
                        unit_point.x * DOME_RADIUS_MM,
                        unit_point.y * DOME_RADIUS_MM,
                        unit_point.z * DOME_RADIUS_MM + DOME_CENTRE_Z_MM,
                    );
                    let depth = match &dome.depth_map {
                        Some(map) => map.depth_at(&point_sensor_mm),
                        None => dome.fallback_depth_mm * unit_point.z.max(0.0) as f32,
                    };
                    depth_colour(depth)
                },
            );
            dome_vertex_ranges[sensor] = start..vertices.len();
        }
        let palm = self.model.link("palm").unwrap_or(self.flange);
        let palm_m = Point3::from(world_from_link[palm].translation.vector);
        let domes_m = dome_centres_m
            .iter()
            .fold(Vector3::zeros(), |sum, centre| sum + centre.coords / 4.0);
        Scene {
            vertices,
            table_vertices: table,
            focus_m: Point3::from((palm_m.coords + domes_m) / 2.0),
            domes_centroid_m: Point3::from(domes_m),
            dome_centres_m,
            dome_vertex_ranges,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn projection() -> DomeProjection {
        DomeProjection::rtac_nominal(60.0, 60.0, 80.0, 60.0)
    }

    #[test]
    fn colour_map_runs_from_elastomer_white_to_red() {
        let rest = depth_colour(0.0);
        let deep = depth_colour(3.0);
        assert!(rest[0] > 0.8 && rest[1] > 0.8 && rest[2] > 0.8);
        assert!(deep[0] > 0.8 && deep[1] < 0.2);
        assert_eq!(depth_colour(f32::NAN), rest);
    }

    #[test]
    fn apex_projects_to_the_principal_point() {
        let (u, v) = projection()
            .pixel_of(&Point3::new(0.0, 0.0, DOME_RADIUS_MM + DOME_CENTRE_Z_MM))
            .unwrap();
        assert!((u - 80.0).abs() < 1e-9 && (v - 60.0).abs() < 1e-9);
        // Image +v along sensor +x.
        let (_, v_x) = projection().pixel_of(&Point3::new(5.0, 0.0, 19.0)).unwrap();
        assert!(v_x > 60.0);
    }

    #[test]
    fn pressed_pixels_colour_only_their_part_of_the_dome() {
        let mut builder = SceneBuilder::fr3_pptac().unwrap();
        let mut depth_mm = vec![0.0f32; 160 * 120];
        // A 2 mm press around the apex.
        for v in 50..70 {
            for u in 70..90 {
                depth_mm[v * 160 + u] = 2.0;
            }
        }
        let mut state = SceneState::default();
        state.domes[1].depth_map = Some(DepthMap {
            width: 160,
            height: 120,
            depth_mm,
            projection: projection(),
        });
        let scene = builder.build(&state);
        let red = |range: &std::ops::Range<usize>| {
            scene.vertices[range.clone()]
                .iter()
                .filter(|vertex| vertex.colour[0] > 0.8 && vertex.colour[1] < 0.3)
                .count()
        };
        let index = red(&scene.dome_vertex_ranges[1]);
        assert!(index > 0, "the pressed dome shows red");
        assert!(
            index < scene.dome_vertex_ranges[1].len() / 2,
            "only near the apex"
        );
        assert_eq!(
            red(&scene.dome_vertex_ranges[0]),
            0,
            "the thumb is untouched"
        );
    }

    #[test]
    fn hand_sits_at_the_wrist_and_the_arm_reaches_it() {
        let mut builder = SceneBuilder::fr3_pptac().unwrap();
        let state = SceneState::default();
        let scene = builder.build(&state);
        let flange = builder.arm_flange(&builder.arm_joints_rad());
        let goal = world_from_arm_base().inverse() * state.world_from_wrist;
        assert!((flange.translation.vector - goal.translation.vector).norm() < 2e-3);
        assert!(flange.rotation.angle_to(&goal.rotation) < 0.02);
        // The domes are on the hand, within a hand's length of the wrist.
        for centre in scene.dome_centres_m {
            assert!((centre - Point3::new(-0.126, -0.012, 0.16)).norm() < 0.25);
        }
    }

    #[test]
    fn bending_a_finger_moves_its_dome() {
        let mut builder = SceneBuilder::fr3_pptac().unwrap();
        let straight = builder.build(&SceneState::default());
        let bent = builder.build(&SceneState {
            joint_positions_rad: vec![("middle_pip".to_owned(), 1.2)],
            ..SceneState::default()
        });
        assert!((straight.dome_centres_m[2] - bent.dome_centres_m[2]).norm() > 0.01);
        assert!((straight.dome_centres_m[1] - bent.dome_centres_m[1]).norm() < 1e-6);
    }
}
