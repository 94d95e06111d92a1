//! The policy state of the PP-Tac hand: 152 numbers per frame, one layout shared by the
//! synthesiser, the server's recorder and the Python training code (which reads the
//! generated `state_layout.json`, see [`schema_json`]). Pure: no I/O. See `docs/state.md`.
//!
//! Layout (offsets in numbers, all `f32` in a frame):
//!
//! | slice | offset | length | units | frame |
//! |---|---|---|---|---|
//! | `p` keypoint positions | 0 | 51 | m | world |
//! | `p_dot` keypoint velocities | 51 | 51 | m/s | world |
//! | `q` joint angles | 102 | 16 | rad | joint |
//! | `q_dot` joint velocities | 118 | 16 | rad/s | joint |
//! | `R` wrist rotation, 6D | 134 | 6 | 1 | world |
//! | `Omega` time derivative of the 6D rotation | 140 | 6 | 1/s | world |
//! | `p_wrist` wrist height | 146 | 1 | m | world |
//! | `p_wrist_dot` wrist vertical velocity | 147 | 1 | m/s | world |
//! | `d_tac` deformation depths | 148 | 4 | mm | sensor |

use nalgebra::{Point3, Rotation3, Vector3};
use pptac_devices::{Finger, JOINT_COUNT, JOINTS};
use pptac_kinematics::KEYPOINT_COUNT;

/// Numbers per state frame.
pub const STATE_DIM: usize = 152;

/// Version of the layout written into the schema; bump it whenever a slice changes.
pub const LAYOUT_VERSION: u32 = 1;

/// One named, contiguous part of the state vector.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StateSlice {
    /// Identifier used in code and in the schema (`p`, `p_dot`, `q`, ...).
    pub name: &'static str,
    /// The paper's symbol.
    pub symbol: &'static str,
    /// First index in the state vector.
    pub offset: usize,
    /// Numbers in the slice.
    pub length: usize,
    /// Units of every number of the slice.
    pub units: &'static str,
    /// Coordinate frame the numbers are expressed in.
    pub frame: &'static str,
    /// What the numbers are, in one sentence.
    pub description: &'static str,
}

impl StateSlice {
    /// The index range of the slice in the state vector.
    pub fn range(&self) -> std::ops::Range<usize> {
        self.offset..self.offset + self.length
    }
}

const fn after(previous: &StateSlice) -> usize {
    previous.offset + previous.length
}

/// `p`: the 17 hand keypoints (`pptac_kinematics::HandPose::keypoint_world_m` order), x y z
/// each, world frame, metres.
pub const KEYPOINT_POSITION: StateSlice = StateSlice {
    name: "p",
    symbol: "p",
    offset: 0,
    length: 3 * KEYPOINT_COUNT,
    units: "m",
    frame: "world",
    description: "hand keypoint positions (17 x [x, y, z]: per finger in bus order the 2nd-4th joint origins and the dome apex, then the palm origin)",
};
/// `p_dot`: velocity of each keypoint, same order, world frame, metres per second.
pub const KEYPOINT_VELOCITY: StateSlice = StateSlice {
    name: "p_dot",
    symbol: "p_dot",
    offset: after(&KEYPOINT_POSITION),
    length: 3 * KEYPOINT_COUNT,
    units: "m/s",
    frame: "world",
    description: "hand keypoint velocities (17 x [x, y, z], order of p)",
};
/// `q`: the 16 joint angles (`pptac_devices::JOINTS` order), radians.
pub const JOINT_POSITION: StateSlice = StateSlice {
    name: "q",
    symbol: "q",
    offset: after(&KEYPOINT_VELOCITY),
    length: JOINT_COUNT,
    units: "rad",
    frame: "joint",
    description: "hand joint angles, bus order (pptac_devices::JOINTS)",
};
/// `q_dot`: joint velocities, same order, radians per second.
pub const JOINT_VELOCITY: StateSlice = StateSlice {
    name: "q_dot",
    symbol: "q_dot",
    offset: after(&JOINT_POSITION),
    length: JOINT_COUNT,
    units: "rad/s",
    frame: "joint",
    description: "hand joint velocities, bus order",
};
/// `R`: the wrist (flange) orientation in the world as the 6D representation of Zhou et al.
/// (2019): the first two columns of the rotation matrix, `[r00, r10, r20, r01, r11, r21]`.
pub const WRIST_ROTATION: StateSlice = StateSlice {
    name: "R",
    symbol: "R",
    offset: after(&JOINT_VELOCITY),
    length: 6,
    units: "1",
    frame: "world",
    description: "wrist (flange) rotation, 6D: first two columns of world_from_wrist's rotation matrix [r00, r10, r20, r01, r11, r21]",
};
/// `Omega`: the time derivative of `R`'s six numbers, per second. For an angular velocity
/// `w` (world axes) it is `[w x c0, w x c1]` with `c0, c1` the two columns.
pub const WRIST_ROTATION_RATE: StateSlice = StateSlice {
    name: "Omega",
    symbol: "Omega",
    offset: after(&WRIST_ROTATION),
    length: 6,
    units: "1/s",
    frame: "world",
    description: "time derivative of the 6D wrist rotation R, same component order ([w x c0, w x c1] for angular velocity w)",
};
/// `p_wrist`: the wrist (flange) height above the table plane (world z), metres.
pub const WRIST_HEIGHT: StateSlice = StateSlice {
    name: "p_wrist",
    symbol: "p_wrist",
    offset: after(&WRIST_ROTATION_RATE),
    length: 1,
    units: "m",
    frame: "world",
    description: "wrist (flange) height above the table plane (world z)",
};
/// `p_wrist_dot`: the wrist's vertical velocity, metres per second.
pub const WRIST_HEIGHT_RATE: StateSlice = StateSlice {
    name: "p_wrist_dot",
    symbol: "p_wrist_dot",
    offset: after(&WRIST_HEIGHT),
    length: 1,
    units: "m/s",
    frame: "world",
    description: "wrist (flange) vertical velocity",
};
/// `d_tac`: each R-Tac dome's deformation depth (`Finger::ALL` order: thumb, index, middle,
/// ring), millimetres, 0 without contact.
pub const DEFORMATION_DEPTH: StateSlice = StateSlice {
    name: "d_tac",
    symbol: "d_tac",
    offset: after(&WRIST_HEIGHT_RATE),
    length: 4,
    units: "mm",
    frame: "sensor",
    description: "dome deformation depth per fingertip (thumb, index, middle, ring), 0 without contact",
};

/// The layout: every slice, in state order, covering `0..STATE_DIM` without gaps.
pub const SLICES: [StateSlice; 9] = [
    KEYPOINT_POSITION,
    KEYPOINT_VELOCITY,
    JOINT_POSITION,
    JOINT_VELOCITY,
    WRIST_ROTATION,
    WRIST_ROTATION_RATE,
    WRIST_HEIGHT,
    WRIST_HEIGHT_RATE,
    DEFORMATION_DEPTH,
];

const _: () = assert!(after(&DEFORMATION_DEPTH) == STATE_DIM);

/// The slice called `name` (`p`, `p_dot`, `q`, `q_dot`, `R`, `Omega`, `p_wrist`,
/// `p_wrist_dot`, `d_tac`).
pub fn slice(name: &str) -> Option<&'static StateSlice> {
    SLICES.iter().find(|s| s.name == name)
}

/// The layout as a value, for code that passes it around: [`SLICES`] and [`STATE_DIM`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StateLayout {
    /// Every slice, in state order.
    pub slices: &'static [StateSlice; 9],
    /// Numbers per frame.
    pub dim: usize,
    /// [`LAYOUT_VERSION`].
    pub version: u32,
}

impl StateLayout {
    /// The PP-Tac policy state.
    pub const PPTAC: StateLayout = StateLayout {
        slices: &SLICES,
        dim: STATE_DIM,
        version: LAYOUT_VERSION,
    };

    /// The slice called `name` (see [`slice`]).
    pub fn slice(&self, name: &str) -> Option<&'static StateSlice> {
        self.slices.iter().find(|s| s.name == name)
    }
}

/// Everything one state frame holds, in the units of the layout (before the cast to `f32`).
#[derive(Debug, Clone, PartialEq)]
pub struct StateFrame {
    /// Keypoints, world frame, metres (`HandPose::keypoint_world_m`).
    pub keypoint_world_m: [Point3<f64>; KEYPOINT_COUNT],
    /// Keypoint velocities, world frame, metres per second.
    pub keypoint_velocity_world_m_s: [Vector3<f64>; KEYPOINT_COUNT],
    /// Joint angles, radians, JOINTS order.
    pub q_rad: [f64; JOINT_COUNT],
    /// Joint velocities, radians per second.
    pub q_dot_rad_s: [f64; JOINT_COUNT],
    /// Wrist rotation, 6D ([`rotation_6d`]).
    pub wrist_rotation_6d: [f64; 6],
    /// Time derivative of `wrist_rotation_6d`, per second.
    pub wrist_rotation_6d_rate_per_s: [f64; 6],
    /// Wrist height, metres.
    pub wrist_height_m: f64,
    /// Wrist vertical velocity, metres per second.
    pub wrist_height_rate_m_s: f64,
    /// Deformation depth of each dome, millimetres, `Finger::ALL` order.
    pub deformation_depth_mm: [f64; 4],
}

/// The 6D representation of a rotation: its first two columns, `[r00, r10, r20, r01, r11, r21]`.
pub fn rotation_6d(rotation: &Rotation3<f64>) -> [f64; 6] {
    let m = rotation.matrix();
    [
        m[(0, 0)],
        m[(1, 0)],
        m[(2, 0)],
        m[(0, 1)],
        m[(1, 1)],
        m[(2, 1)],
    ]
}

/// `Omega` for a rotation turning at `angular_velocity_rad_s` (world axes): d/dt R = [w]x R,
/// so each column `c` moves at `w x c`.
pub fn rotation_6d_rate(
    rotation: &Rotation3<f64>,
    angular_velocity_rad_s: &Vector3<f64>,
) -> [f64; 6] {
    let m = rotation.matrix();
    let c0 = angular_velocity_rad_s.cross(&m.column(0).into_owned());
    let c1 = angular_velocity_rad_s.cross(&m.column(1).into_owned());
    [c0.x, c0.y, c0.z, c1.x, c1.y, c1.z]
}

/// Packs a frame into the state vector (the cast to `f32` is the only loss).
pub fn assemble(frame: &StateFrame) -> [f32; STATE_DIM] {
    let mut state = [0.0f32; STATE_DIM];
    let mut put = |slice: &StateSlice, values: &mut dyn Iterator<Item = f64>| {
        let mut written = 0;
        for (out, value) in state[slice.range()].iter_mut().zip(values) {
            *out = value as f32;
            written += 1;
        }
        debug_assert_eq!(written, slice.length, "{}", slice.name);
    };
    put(
        &KEYPOINT_POSITION,
        &mut frame
            .keypoint_world_m
            .iter()
            .flat_map(|p| p.coords.iter().copied()),
    );
    put(
        &KEYPOINT_VELOCITY,
        &mut frame
            .keypoint_velocity_world_m_s
            .iter()
            .flat_map(|v| v.iter().copied()),
    );
    put(&JOINT_POSITION, &mut frame.q_rad.iter().copied());
    put(&JOINT_VELOCITY, &mut frame.q_dot_rad_s.iter().copied());
    put(
        &WRIST_ROTATION,
        &mut frame.wrist_rotation_6d.iter().copied(),
    );
    put(
        &WRIST_ROTATION_RATE,
        &mut frame.wrist_rotation_6d_rate_per_s.iter().copied(),
    );
    put(&WRIST_HEIGHT, &mut std::iter::once(frame.wrist_height_m));
    put(
        &WRIST_HEIGHT_RATE,
        &mut std::iter::once(frame.wrist_height_rate_m_s),
    );
    put(
        &DEFORMATION_DEPTH,
        &mut frame.deformation_depth_mm.iter().copied(),
    );
    state
}

/// Unpacks a state vector (the inverse of [`assemble`], up to `f32` rounding).
pub fn disassemble(state: &[f32; STATE_DIM]) -> StateFrame {
    let get = |slice: &StateSlice, i: usize| f64::from(state[slice.offset + i]);
    let point = |slice: &StateSlice, k: usize| {
        Vector3::new(
            get(slice, 3 * k),
            get(slice, 3 * k + 1),
            get(slice, 3 * k + 2),
        )
    };
    StateFrame {
        keypoint_world_m: std::array::from_fn(|k| Point3::from(point(&KEYPOINT_POSITION, k))),
        keypoint_velocity_world_m_s: std::array::from_fn(|k| point(&KEYPOINT_VELOCITY, k)),
        q_rad: std::array::from_fn(|i| get(&JOINT_POSITION, i)),
        q_dot_rad_s: std::array::from_fn(|i| get(&JOINT_VELOCITY, i)),
        wrist_rotation_6d: std::array::from_fn(|i| get(&WRIST_ROTATION, i)),
        wrist_rotation_6d_rate_per_s: std::array::from_fn(|i| get(&WRIST_ROTATION_RATE, i)),
        wrist_height_m: get(&WRIST_HEIGHT, 0),
        wrist_height_rate_m_s: get(&WRIST_HEIGHT_RATE, 0),
        deformation_depth_mm: std::array::from_fn(|i| get(&DEFORMATION_DEPTH, i)),
    }
}

/// Names of the numbers of a slice, e.g. `index_mcp2.x` for `p`, `thumb_ip` for `q`.
/// `keypoint_names` is `HandKinematics::keypoint_names()`.
pub fn component_names(slice: &StateSlice, keypoint_names: &[&str; KEYPOINT_COUNT]) -> Vec<String> {
    let xyz = |suffix: &str| {
        keypoint_names
            .iter()
            .flat_map(|k| ["x", "y", "z"].map(|a| format!("{k}{suffix}.{a}")))
            .collect()
    };
    let six = ["c0.x", "c0.y", "c0.z", "c1.x", "c1.y", "c1.z"];
    match slice.name {
        "p" => xyz(""),
        "p_dot" => xyz("_dot"),
        "q" => JOINTS.iter().map(|j| j.name.to_owned()).collect(),
        "q_dot" => JOINTS.iter().map(|j| format!("{}_dot", j.name)).collect(),
        "R" => six.iter().map(|c| format!("R.{c}")).collect(),
        "Omega" => six.iter().map(|c| format!("Omega.{c}")).collect(),
        "d_tac" => Finger::ALL
            .iter()
            .map(|f| format!("d_tac.{}", f.name()))
            .collect(),
        other => vec![other.to_owned()],
    }
}

/// The layout as JSON (the committed `models/state/state_layout.json`, read by the Python
/// training code): dimension, dtype, version and every slice with its component names.
pub fn schema_json(keypoint_names: &[&str; KEYPOINT_COUNT]) -> String {
    let slices: Vec<serde_json::Value> = SLICES
        .iter()
        .map(|s| {
            serde_json::json!({
                "name": s.name,
                "symbol": s.symbol,
                "offset": s.offset,
                "length": s.length,
                "units": s.units,
                "frame": s.frame,
                "description": s.description,
                "components": component_names(s, keypoint_names),
            })
        })
        .collect();
    let schema = serde_json::json!({
        "format": "pptac-state",
        "version": LAYOUT_VERSION,
        "dim": STATE_DIM,
        "dtype": "float32",
        "generated_by": "cargo test -p pptac-state (PPTAC_UPDATE_STATE_LAYOUT=1 rewrites it)",
        "slices": slices,
    });
    let mut text = serde_json::to_string_pretty(&schema).unwrap_or_default();
    text.push('\n');
    text
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn slices_tile_the_state_in_order() {
        let mut next = 0;
        for s in SLICES {
            assert_eq!(s.offset, next, "{}", s.name);
            assert!(s.length > 0);
            next += s.length;
        }
        assert_eq!(next, STATE_DIM);
        assert_eq!(slice("d_tac").map(|s| s.offset), Some(148));
        assert_eq!(slice("Omega").map(|s| s.range()), Some(140..146));
        assert!(slice("nothing").is_none());
        assert_eq!(StateLayout::PPTAC.slice("q"), Some(&JOINT_POSITION));
        assert_eq!(StateLayout::PPTAC.dim, 152);
    }

    #[test]
    fn rotation_rate_matches_finite_differences() {
        let rotation = Rotation3::from_euler_angles(0.3, -0.7, 1.1);
        let w = Vector3::new(0.4, -0.2, 0.9);
        let h = 1e-6;
        let ahead = rotation_6d(&(Rotation3::new(w * h) * rotation));
        let behind = rotation_6d(&(Rotation3::new(-w * h) * rotation));
        let rate = rotation_6d_rate(&rotation, &w);
        for i in 0..6 {
            let numeric = (ahead[i] - behind[i]) / (2.0 * h);
            assert!(
                (numeric - rate[i]).abs() < 1e-8,
                "{i}: {numeric} vs {}",
                rate[i]
            );
        }
    }
}
