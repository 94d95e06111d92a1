//! A trial's scene: the terrain, the sheet on it and where the hand starts above them, and how
//! a randomised experiment draws one per trial around a nominal scene.
//!
//! What a real lab cannot hold fixed from one trial to the next (where the sheet lies, how the
//! book was put down, which bumps the uneven surface has, how the friction of this sheet on
//! this table came out) is drawn from a trial seed, so that every trial of a cell is a new
//! situation and any one of them can be run again exactly from its seed or its drawn scene.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::material::SheetSpec;
use crate::terrain::TerrainSpec;

/// Where the hand starts relative to its home pose (domes centred over the world origin):
/// moved in the horizontal plane and turned about the vertical through the domes' centre.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize, serde::Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct HandStart {
    /// Offset of the domes' centre from the world origin, world x and y, metres, each within
    /// 0.1 m.
    #[serde(default)]
    #[cfg_attr(feature = "openapi", schema(schema_with = offset_m_schema))]
    pub offset_m: [f64; 2],
    /// Turn about the vertical, degrees, -30..=30.
    #[serde(default)]
    #[cfg_attr(feature = "openapi", schema(minimum = -30, maximum = 30))]
    pub yaw_deg: f64,
}

#[cfg(feature = "openapi")]
fn offset_m_schema() -> utoipa::openapi::schema::ArrayBuilder {
    pptac_protocol::schema::number_array(2, -0.1, 0.1)
}

impl HandStart {
    /// Checks the parameters, naming the field that is out of range.
    pub fn validate(&self) -> Result<(), String> {
        if self
            .offset_m
            .iter()
            .any(|offset| !offset.is_finite() || offset.abs() > 0.1)
        {
            return Err(format!(
                "hand_start.offset_m must be within 0.1 m of the origin, got {:?}",
                self.offset_m
            ));
        }
        if !(-30.0..=30.0).contains(&self.yaw_deg) {
            return Err(format!(
                "hand_start.yaw_deg must be within -30..=30 degrees, got {}",
                self.yaw_deg
            ));
        }
        Ok(())
    }
}

/// Everything a simulated trial starts from (with the trial's seed, everything it depends on).
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct Scene {
    /// The terrain.
    #[serde(default)]
    pub terrain: TerrainSpec,
    /// The sheet lying on it.
    #[serde(default)]
    pub sheet: SheetSpec,
    /// Where the hand starts.
    #[serde(default)]
    pub hand_start: HandStart,
}

impl Scene {
    /// Checks every part, naming the field that is out of range.
    pub fn validate(&self) -> Result<(), String> {
        self.terrain.validate()?;
        self.sheet.validate()?;
        self.hand_start.validate()
    }

    /// A number that tells nominal scenes apart (FNV-1a over the scene's JSON): what a trial
    /// seed is drawn from, so that the trials of one scene get the same seeds whichever
    /// controller runs them.
    pub fn key(&self) -> u64 {
        let text = serde_json::to_string(self).unwrap_or_default();
        text.bytes().fold(0xcbf2_9ce4_8422_2325, |hash, byte| {
            (hash ^ u64::from(byte)).wrapping_mul(0x0000_0100_0000_01b3)
        })
    }
}

/// One seed from several numbers (SplitMix64's finaliser over each in turn): different inputs
/// give independent-looking streams.
pub fn mix_seed(parts: &[u64]) -> u64 {
    parts.iter().fold(0x9e37_79b9_7f4a_7c15, |state, &part| {
        let mut z = (state ^ part).wrapping_add(0x9e37_79b9_7f4a_7c15);
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    })
}

/// A uniform draw within +-`spread` (0 for a spread of 0 or less).
pub(crate) fn uniform_within(rng: &mut impl Rng, spread: f64) -> f64 {
    if spread > 0.0 {
        rng.random_range(-spread..=spread)
    } else {
        0.0
    }
}

/// How far a randomised trial's scene strays from its nominal scene: uniform draws within
/// +-each figure (docs/simulation.md, "Randomised scenes", gives the reason for each).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SceneSpread {
    /// The sheet's centre along world x and y, metres.
    pub sheet_offset_m: f64,
    /// The sheet's turn, degrees.
    pub sheet_yaw_deg: f64,
    /// The book edge's position along its normal, metres.
    pub book_edge_offset_m: f64,
    /// The book edge's turn, degrees.
    pub book_yaw_deg: f64,
    /// The slope's angle, degrees.
    pub slope_angle_deg: f64,
    /// The hand's start along world x and y, metres.
    pub hand_offset_m: f64,
    /// The hand's start turn, degrees.
    pub hand_yaw_deg: f64,
    /// Each friction coefficient, as a fraction of the material's.
    pub friction_fraction: f64,
}

impl Default for SceneSpread {
    fn default() -> Self {
        Self {
            sheet_offset_m: 0.02,
            sheet_yaw_deg: 15.0,
            book_edge_offset_m: 0.02,
            book_yaw_deg: 15.0,
            slope_angle_deg: 2.0,
            hand_offset_m: 0.01,
            hand_yaw_deg: 5.0,
            friction_fraction: 0.2,
        }
    }
}

impl SceneSpread {
    /// The scene of one trial: `nominal` with what a lab cannot hold fixed drawn from `seed`.
    /// A random-curvature terrain gets a new surface (its own seed); the other terrains keep
    /// their kind and stray by the spread; limits of the specs are kept.
    pub fn draw(&self, nominal: &Scene, seed: u64) -> Scene {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        // Its own stream for the new surface, so that the other draws do not depend on it.
        let surface_seed = rng.random::<u64>() >> 1;
        let mut within = |spread: f64| uniform_within(&mut rng, spread);
        let mut sheet = nominal.sheet.clone();
        sheet.centre_m = sheet
            .centre_m
            .map(|c| (c + within(self.sheet_offset_m)).clamp(-1.0, 1.0));
        sheet.yaw_deg = (sheet.yaw_deg + within(self.sheet_yaw_deg)).clamp(-180.0, 180.0);
        let friction = nominal.sheet.friction();
        sheet.friction_fingertip =
            Some((friction.fingertip * (1.0 + within(self.friction_fraction))).clamp(0.05, 2.0));
        sheet.friction_terrain =
            Some((friction.terrain * (1.0 + within(self.friction_fraction))).clamp(0.05, 2.0));
        let terrain = match nominal.terrain {
            TerrainSpec::Plane => TerrainSpec::Plane,
            TerrainSpec::Slope { angle_deg } => TerrainSpec::Slope {
                angle_deg: (angle_deg + within(self.slope_angle_deg)).clamp(0.0, 30.0),
            },
            TerrainSpec::Book { edge_x_m, yaw_deg } => TerrainSpec::Book {
                edge_x_m: (edge_x_m + within(self.book_edge_offset_m)).clamp(-0.2, 0.2),
                yaw_deg: (yaw_deg + within(self.book_yaw_deg)).clamp(-45.0, 45.0),
            },
            // Any seed of the spec's range (0..=2^63-1).
            TerrainSpec::Spline { .. } => TerrainSpec::Spline { seed: surface_seed },
        };
        let start = nominal.hand_start;
        let hand_start = HandStart {
            offset_m: start
                .offset_m
                .map(|o| (o + within(self.hand_offset_m)).clamp(-0.1, 0.1)),
            yaw_deg: (start.yaw_deg + within(self.hand_yaw_deg)).clamp(-30.0, 30.0),
        };
        Scene {
            terrain,
            sheet,
            hand_start,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::material::Material;

    fn book() -> Scene {
        Scene {
            terrain: TerrainSpec::Book {
                edge_x_m: 0.0,
                yaw_deg: 0.0,
            },
            sheet: SheetSpec {
                material: Material::KraftPaper,
                ..SheetSpec::default()
            },
            hand_start: HandStart::default(),
        }
    }

    #[test]
    fn a_draw_is_a_function_of_its_seed_and_stays_within_the_spread() {
        let spread = SceneSpread::default();
        let nominal = book();
        assert_eq!(spread.draw(&nominal, 7), spread.draw(&nominal, 7));
        assert_ne!(spread.draw(&nominal, 7), spread.draw(&nominal, 8));
        let nominal_friction = Material::KraftPaper.properties();
        for seed in 0..200 {
            let scene = spread.draw(&nominal, seed);
            scene.validate().unwrap();
            let TerrainSpec::Book { edge_x_m, yaw_deg } = scene.terrain else {
                panic!("{:?}", scene.terrain);
            };
            assert!(edge_x_m.abs() <= 0.02 && yaw_deg.abs() <= 15.0);
            assert!(scene.sheet.centre_m.iter().all(|c| c.abs() <= 0.02));
            assert!(scene.sheet.yaw_deg.abs() <= 15.0);
            let friction = scene.sheet.friction();
            assert!((friction.fingertip / nominal_friction.friction_fingertip - 1.0).abs() <= 0.2);
            assert!((friction.terrain / nominal_friction.friction_terrain - 1.0).abs() <= 0.2);
            assert!(scene.hand_start.offset_m.iter().all(|o| o.abs() <= 0.01));
            assert!(scene.hand_start.yaw_deg.abs() <= 5.0);
        }
    }

    #[test]
    fn every_trial_of_uneven_terrain_gets_a_new_surface() {
        let nominal = Scene {
            terrain: TerrainSpec::Spline { seed: 3 },
            ..Scene::default()
        };
        let seeds: std::collections::HashSet<_> = (0..50)
            .map(
                |trial| match SceneSpread::default().draw(&nominal, trial).terrain {
                    TerrainSpec::Spline { seed } => seed,
                    other => panic!("{other:?}"),
                },
            )
            .collect();
        assert_eq!(seeds.len(), 50);
    }

    #[test]
    fn mixed_seeds_and_scene_keys_tell_their_inputs_apart() {
        assert_eq!(mix_seed(&[1, 2, 3]), mix_seed(&[1, 2, 3]));
        assert_ne!(mix_seed(&[1, 2, 3]), mix_seed(&[1, 3, 2]));
        assert_ne!(mix_seed(&[0]), mix_seed(&[1]));
        let plane = Scene::default();
        assert_eq!(plane.key(), Scene::default().key());
        assert_ne!(plane.key(), book().key());
    }

    #[test]
    fn a_scene_round_trips_through_json_and_old_scenes_still_read() {
        let scene = SceneSpread::default().draw(&book(), 11);
        let text = serde_json::to_string(&scene).unwrap();
        assert_eq!(serde_json::from_str::<Scene>(&text).unwrap(), scene);
        // A record written before hand starts and drawn friction existed.
        let old: Scene = serde_json::from_str(
            r#"{"terrain": {"kind": "book", "edge_x_m": 0.0}, "sheet": {"material": "cloth"}}"#,
        )
        .unwrap();
        assert_eq!(old.hand_start, HandStart::default());
        assert_eq!(old.sheet.friction_fingertip, None);
    }
}
