//! What the console does with what it reads from the server (the wire types themselves are
//! `pptac-protocol`'s), without touching the DOM:
//!
//! * `/ws/maps` maps put on their domes ([`apply_map`]);
//! * `/ws` states applied to the 3D scene ([`apply_state`]);
//! * map images for the sensor panels ([`DepthPalette`], [`normal_rgba_into`]).

use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};
use pptac_protocol::LabSnapshot;
use pptac_protocol::maps::MapMessage;
use pptac_render::{DEPTH_COLOUR_SATURATES_MM, DepthMap, DomeProjection, SceneState, depth_colour};

/// Puts a map onto its dome in the scene.
pub fn apply_map(scene: &mut SceneState, map: &MapMessage) {
    let header = &map.header;
    let [fx, fy, cx, cy] = header.pinhole.map(f64::from);
    let Some(dome) = scene.domes.get_mut(usize::from(header.sensor)) else {
        return;
    };
    dome.depth_map = Some(DepthMap {
        width: u32::from(header.width),
        height: u32::from(header.height),
        depth_mm: map.depth_mm.clone(),
        projection: DomeProjection::rtac_nominal(fx, fy, cx, cy),
    });
}

/// Applies a state to the scene: joints, wrist pose, d_tac of domes without a map.
pub fn apply_state(scene: &mut SceneState, state: &LabSnapshot) {
    scene.joint_positions_rad = state
        .joints
        .iter()
        .map(|joint| (joint.name.to_string(), joint.position_rad))
        .collect();
    let [x, y, z] = state.arm.wrist_position_m;
    let [w, i, j, k] = state.arm.wrist_orientation_wxyz;
    scene.world_from_wrist = Isometry3::from_parts(
        Translation3::new(x, y, z),
        UnitQuaternion::from_quaternion(Quaternion::new(w, i, j, k)),
    );
    for (dome, sensor) in scene.domes.iter_mut().zip(&state.sensors) {
        dome.fallback_depth_mm = sensor.deformation_depth_mm as f32;
    }
}

/// Linear 0..1 to an sRGB byte.
fn srgb_byte(linear: f32) -> u8 {
    let c = linear.clamp(0.0, 1.0);
    let encoded = if c <= 0.003_130_8 {
        c * 12.92
    } else {
        1.055 * c.powf(1.0 / 2.4) - 0.055
    };
    (encoded * 255.0).round() as u8
}

/// The 3D view's colour map of depth as sRGB bytes, one entry per unit of a map's depth
/// scale up to where the map saturates: a map's depths are whole units of its scale, so a
/// lookup gives each pixel exactly the colour [`depth_colour`] gives it, without three powers
/// a pixel (19 200 pixels a map, four sensors, tens of maps a second).
#[derive(Debug, Clone, Default)]
pub struct DepthPalette {
    /// The depth scale the table was built for, mm per unit.
    scale_mm: f32,
    /// RGBA of each depth unit; depths past the end take the last entry.
    colours: Vec<[u8; 4]>,
}

/// Most entries a palette holds (a scale finer than 2 mm / this is sampled only this far).
const PALETTE_MAX_ENTRIES: usize = 1 << 16;

impl DepthPalette {
    /// Fills `out` with `map`'s depth as RGBA pixels (black where not seen), rebuilding the
    /// table first when the map's depth scale differs from the one it was built for.
    pub fn depth_rgba_into(&mut self, map: &MapMessage, out: &mut Vec<u8>) {
        let scale_mm = map.header.depth_scale_mm;
        if self.colours.is_empty() || self.scale_mm != scale_mm {
            self.rebuild(scale_mm);
        }
        out.clear();
        out.reserve(map.depth_mm.len() * 4);
        let last = self.colours.len() - 1;
        for depth in &map.depth_mm {
            if depth.is_finite() {
                let units = (depth / self.scale_mm).round().max(0.0) as usize;
                out.extend(self.colours[units.min(last)]);
            } else {
                out.extend([0, 0, 0, 255]);
            }
        }
    }

    fn rebuild(&mut self, scale_mm: f32) {
        let usable = scale_mm.is_finite() && scale_mm > 0.0;
        self.scale_mm = if usable { scale_mm } else { 1.0 };
        let entries = ((DEPTH_COLOUR_SATURATES_MM / self.scale_mm).ceil() as usize + 1)
            .clamp(2, PALETTE_MAX_ENTRIES);
        self.colours = (0..entries)
            .map(|units| {
                // The same product the decoder forms, so that the lookup is exact.
                let colour = depth_colour(units as f32 * self.scale_mm);
                [
                    srgb_byte(colour[0]),
                    srgb_byte(colour[1]),
                    srgb_byte(colour[2]),
                    255,
                ]
            })
            .collect();
    }
}

/// Fills `out` with the normal map as RGBA pixels (x, y, z -> R, G, B; black where not seen).
pub fn normal_rgba_into(map: &MapMessage, out: &mut Vec<u8>) {
    out.clear();
    out.reserve(map.normal_rgb.len() / 3 * 4);
    for rgb in map.normal_rgb.chunks_exact(3) {
        out.extend([rgb[0], rgb[1], rgb[2], 255]);
    }
}

/// A number with its unit and a fixed number of decimals, or an em dash when absent.
pub fn with_unit(value: Option<f64>, decimals: usize, unit: &str) -> String {
    match value {
        Some(value) if value.is_finite() => format!("{value:.decimals$} {unit}"),
        _ => format!("— {unit}"),
    }
}

#[cfg(test)]
mod tests {
    use pptac_protocol::maps::{MAP_HEIGHT, MAP_WIDTH, SensorMap, decode, encode};

    use super::*;

    /// The depth map as RGBA pixels, computed pixel by pixel: what the palette must give.
    fn depth_rgba(map: &MapMessage) -> Vec<u8> {
        let mut out = Vec::with_capacity(map.depth_mm.len() * 4);
        for depth in &map.depth_mm {
            if depth.is_finite() {
                let colour = depth_colour(*depth);
                out.extend([
                    srgb_byte(colour[0]),
                    srgb_byte(colour[1]),
                    srgb_byte(colour[2]),
                    255,
                ]);
            } else {
                out.extend([0, 0, 0, 255]);
            }
        }
        out
    }

    fn map() -> MapMessage {
        let pixels = (MAP_WIDTH * MAP_HEIGHT) as usize;
        let mut depth_mm = vec![1.0f32; pixels];
        depth_mm[0] = f32::NAN;
        let bytes = encode(
            &SensorMap {
                sensor: 1,
                sequence: 9,
                captured_at_s: 1.5,
                depth_mm,
                normals: vec![[0.0, 0.0, 1.0]; pixels],
                pinhole: [40.0, 41.0, 2.0, 1.5],
                contact: true,
                calibrated: true,
                deformation_depth_mm: 0.8,
                force_n: 0.9,
            },
            1.52,
        );
        decode(&bytes).unwrap()
    }

    #[test]
    fn a_map_lands_on_its_dome_and_colours_its_panels() {
        let map = map();
        let mut scene = SceneState::default();
        apply_map(&mut scene, &map);
        let placed = scene.domes[1].depth_map.as_ref().unwrap();
        assert_eq!((placed.width, placed.height), (MAP_WIDTH, MAP_HEIGHT));
        assert!(scene.domes[0].depth_map.is_none());
        let mut rgba = Vec::new();
        normal_rgba_into(&map, &mut rgba);
        assert_eq!(rgba[..4], [128, 128, 255, 255]);
        DepthPalette::default().depth_rgba_into(&map, &mut rgba);
        assert_eq!(rgba[..4], [0, 0, 0, 255]);
        assert_ne!(rgba[4..8], [0, 0, 0, 255]);
    }

    #[test]
    fn the_palette_gives_every_depth_the_colour_map_s_own_colour() {
        let mut map = map();
        let scale = map.header.depth_scale_mm;
        // Every unit up to past saturation, as the decoder forms them, and one not seen.
        let units = (0..map.depth_mm.len()).map(|i| (i % 4500) as u16);
        for (depth, unit) in map.depth_mm.iter_mut().zip(units) {
            *depth = f32::from(unit) * scale;
        }
        map.depth_mm[7] = f32::NAN;
        let mut palette = DepthPalette::default();
        let mut rgba = Vec::new();
        palette.depth_rgba_into(&map, &mut rgba);
        assert_eq!(rgba, depth_rgba(&map));
        // Another scale rebuilds the table.
        map.header.depth_scale_mm = scale * 2.0;
        for depth in &mut map.depth_mm {
            *depth *= 2.0;
        }
        palette.depth_rgba_into(&map, &mut rgba);
        assert_eq!(rgba, depth_rgba(&map));
    }

    #[test]
    fn state_moves_joints_and_wrist() {
        let mut scene = SceneState::default();
        let state: LabSnapshot = serde_json::from_value(serde_json::json!({
            "tick": 1, "time_s": 0.5, "estop": false, "torque_enabled": true,
            "joints": [{"name": "index_mcp", "position_rad": 0.5, "velocity_rad_s": 0.0,
                "current_ma": 0.0, "goal_rad": 0.5, "hardware_error": 0}],
            "arm": {"wrist_position_m": [0.1, 0.0, 0.2], "wrist_orientation_wxyz": [1, 0, 0, 0],
                "commanded_position_m": [0.1, 0.0, 0.2], "commanded_orientation_wxyz": [1, 0, 0, 0],
                "stopped": false, "faults": []},
            "sensors": [{"sensor": "thumb", "deformation_depth_mm": 0.4, "force_n": 0.4,
                "contact": true, "contact_area_mm2": 3.0, "frame_sequence": 2, "captured_at_s": 0.4,
                "frame_rate_hz": 120.0, "calibrated": false, "p_slip": null, "slip": false}],
            "controller": {"name": "hold", "phase": "holding", "trial": null,
                "target_depth_mm": null, "slip_count": null},
            "loop": {"rate_hz": 120.0, "ticks": 1, "period_p50_ms": 8.3, "period_p99_ms": 8.4,
                "period_max_ms": 8.5, "jitter_p99_ms": 0.1, "work_p50_ms": 1.0,
                "work_max_ms": 2.0, "overruns": 0},
            "devices": [],
            "slip_detection": {"available": false, "reason": "off", "threshold": 0.75,
                "dropped_frames": 0}
        }))
        .unwrap();
        apply_state(&mut scene, &state);
        assert_eq!(
            scene.joint_positions_rad,
            vec![("index_mcp".to_owned(), 0.5)]
        );
        assert!((scene.world_from_wrist.translation.vector.z - 0.2).abs() < 1e-12);
        assert!((scene.domes[0].fallback_depth_mm - 0.4).abs() < 1e-6);
    }

    #[test]
    fn numbers_carry_units() {
        assert_eq!(with_unit(Some(1.234), 2, "mm"), "1.23 mm");
        assert_eq!(with_unit(None, 1, "N"), "— N");
    }
}
