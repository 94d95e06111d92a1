//! Thin flat objects the hand picks up, with the properties the contact and grasp models use.

/// The paper's four test materials.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Hash, Default, serde::Serialize, serde::Deserialize,
)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum Material {
    /// Printer paper, 80 g/m^2.
    #[default]
    Paper,
    /// A thin polyethylene bag.
    PlasticBag,
    /// Cotton cloth.
    Cloth,
    /// A kraft paper bag.
    KraftPaper,
}

/// Physical properties of one layer of a material, as the sim uses them.
///
/// Figures are typical published values for these materials, rounded; the sim is meant to
/// rank materials as the paper's experiments do, not to predict a particular sheet.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct MaterialProperties {
    /// Thickness of one layer, millimetres.
    pub thickness_mm: f64,
    /// Static friction coefficient between the silicone dome and the material.
    pub friction_fingertip: f64,
    /// Static friction coefficient between the material and the terrain.
    pub friction_terrain: f64,
    /// Bending stiffness of one layer, N*mm (resistance to buckling into a pinch).
    pub bending_stiffness_n_mm: f64,
    /// Areal mass, g/m^2.
    pub areal_mass_g_m2: f64,
    /// How strongly the sheet wrinkles under a sliding fingertip, 0..1 (drives the wrinkle
    /// texture the tactile camera sees).
    pub wrinkle_tendency: f64,
}

impl Material {
    /// All materials, in the paper's order.
    pub const ALL: [Material; 4] = [
        Material::Paper,
        Material::PlasticBag,
        Material::Cloth,
        Material::KraftPaper,
    ];

    /// Properties of one layer.
    pub fn properties(self) -> MaterialProperties {
        match self {
            Material::Paper => MaterialProperties {
                thickness_mm: 0.1,
                friction_fingertip: 0.9,
                friction_terrain: 0.35,
                bending_stiffness_n_mm: 0.25,
                areal_mass_g_m2: 80.0,
                wrinkle_tendency: 0.3,
            },
            Material::PlasticBag => MaterialProperties {
                thickness_mm: 0.02,
                friction_fingertip: 0.6,
                friction_terrain: 0.25,
                bending_stiffness_n_mm: 0.002,
                areal_mass_g_m2: 18.0,
                wrinkle_tendency: 0.9,
            },
            Material::Cloth => MaterialProperties {
                thickness_mm: 0.4,
                friction_fingertip: 1.0,
                friction_terrain: 0.6,
                bending_stiffness_n_mm: 0.01,
                areal_mass_g_m2: 150.0,
                wrinkle_tendency: 0.7,
            },
            Material::KraftPaper => MaterialProperties {
                thickness_mm: 0.15,
                friction_fingertip: 0.8,
                friction_terrain: 0.4,
                bending_stiffness_n_mm: 0.6,
                areal_mass_g_m2: 120.0,
                wrinkle_tendency: 0.2,
            },
        }
    }
}

/// The sheet lying on the terrain: a material, a number of bonded layers and its extent.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct SheetSpec {
    /// What it is made of.
    #[serde(default)]
    pub material: Material,
    /// Number of bonded layers, 1..=20 (the paper's ablation: 1, 3, 5, 7).
    #[serde(default = "default_layers")]
    #[cfg_attr(feature = "openapi", schema(minimum = 1, maximum = 20))]
    pub layers: u32,
    /// World x, y of the sheet's centre, metres, each within 1 m of the origin.
    #[serde(default)]
    #[cfg_attr(feature = "openapi", schema(schema_with = centre_m_schema))]
    pub centre_m: [f64; 2],
    /// Side lengths along world x and y, metres, 0.01..=1 (default A4, 0.297 x 0.21).
    #[serde(default = "default_size")]
    #[cfg_attr(feature = "openapi", schema(schema_with = size_m_schema))]
    pub size_m: [f64; 2],
    /// Rotation of the sheet about the vertical through its centre, degrees, -180..=180
    /// (0: its sides along world x and y).
    #[serde(default)]
    #[cfg_attr(feature = "openapi", schema(minimum = -180, maximum = 180))]
    pub yaw_deg: f64,
    /// Static friction of the dome on this sheet, 0.05..=2, in place of the material's
    /// (a randomised trial's drawn value); `None`: the material's.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[cfg_attr(feature = "openapi", schema(minimum = 0.05, maximum = 2))]
    pub friction_fingertip: Option<f64>,
    /// Static friction of this sheet on the terrain, 0.05..=2, in place of the material's;
    /// `None`: the material's.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[cfg_attr(feature = "openapi", schema(minimum = 0.05, maximum = 2))]
    pub friction_terrain: Option<f64>,
}

/// Static friction coefficients of a sheet where it touches, dimensionless.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SheetFriction {
    /// Silicone dome on the sheet.
    pub fingertip: f64,
    /// Sheet on the terrain.
    pub terrain: f64,
}

/// Range a friction coefficient may be given in.
const FRICTION_RANGE: std::ops::RangeInclusive<f64> = 0.05..=2.0;

#[cfg(feature = "openapi")]
fn centre_m_schema() -> utoipa::openapi::schema::ArrayBuilder {
    pptac_protocol::schema::number_array(2, -1.0, 1.0)
}

#[cfg(feature = "openapi")]
fn size_m_schema() -> utoipa::openapi::schema::ArrayBuilder {
    pptac_protocol::schema::number_array(2, 0.01, 1.0)
}

fn default_layers() -> u32 {
    1
}

fn default_size() -> [f64; 2] {
    [0.297, 0.21]
}

impl Default for SheetSpec {
    fn default() -> Self {
        Self {
            material: Material::Paper,
            layers: 1,
            centre_m: [0.0, 0.0],
            size_m: default_size(),
            yaw_deg: 0.0,
            friction_fingertip: None,
            friction_terrain: None,
        }
    }
}

impl SheetSpec {
    /// Checks the parameters, naming the field that is out of range.
    pub fn validate(&self) -> Result<(), String> {
        if !(1..=20).contains(&self.layers) {
            return Err(format!(
                "sheet.layers must be within 1..=20, got {}",
                self.layers
            ));
        }
        if self.size_m.iter().any(|side| !(0.01..=1.0).contains(side)) {
            return Err(format!(
                "sheet.size_m sides must be within 0.01..=1.0 m, got {:?}",
                self.size_m
            ));
        }
        if self
            .centre_m
            .iter()
            .any(|c| !c.is_finite() || c.abs() > 1.0)
        {
            return Err(format!(
                "sheet.centre_m must be within 1 m of the origin, got {:?}",
                self.centre_m
            ));
        }
        if !(-180.0..=180.0).contains(&self.yaw_deg) {
            return Err(format!(
                "sheet.yaw_deg must be within -180..=180 degrees, got {}",
                self.yaw_deg
            ));
        }
        for (field, value) in [
            ("friction_fingertip", self.friction_fingertip),
            ("friction_terrain", self.friction_terrain),
        ] {
            if let Some(value) = value
                && !FRICTION_RANGE.contains(&value)
            {
                return Err(format!(
                    "sheet.{field} must be within 0.05..=2, got {value}"
                ));
            }
        }
        Ok(())
    }

    /// The friction coefficients in force: the drawn ones where given, else the material's.
    pub fn friction(&self) -> SheetFriction {
        let properties = self.material.properties();
        SheetFriction {
            fingertip: self
                .friction_fingertip
                .unwrap_or(properties.friction_fingertip),
            terrain: self.friction_terrain.unwrap_or(properties.friction_terrain),
        }
    }

    /// Total thickness of the stack, metres.
    pub fn thickness_m(&self) -> f64 {
        self.material.properties().thickness_mm * 1e-3 * f64::from(self.layers)
    }

    /// Whether the sheet covers world (x, y).
    pub fn covers(&self, x_m: f64, y_m: f64) -> bool {
        self.footprint().covers(x_m, y_m)
    }

    /// Where the sheet lies on the table, ready for many [`SheetFootprint::covers`] queries.
    pub fn footprint(&self) -> SheetFootprint {
        let (sin_yaw, cos_yaw) = self.yaw_deg.to_radians().sin_cos();
        SheetFootprint {
            centre_m: self.centre_m,
            half_size_m: [self.size_m[0] * 0.5, self.size_m[1] * 0.5],
            sin_yaw,
            cos_yaw,
        }
    }
}

/// A sheet's rectangle on the table with its turn's sine and cosine worked out once (the
/// renderer asks whether the sheet covers a point for every touching dome pixel).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SheetFootprint {
    centre_m: [f64; 2],
    half_size_m: [f64; 2],
    sin_yaw: f64,
    cos_yaw: f64,
}

impl SheetFootprint {
    /// Whether the sheet covers world (x, y), m.
    pub fn covers(&self, x_m: f64, y_m: f64) -> bool {
        let (dx, dy) = (x_m - self.centre_m[0], y_m - self.centre_m[1]);
        // The point in the sheet's own axes.
        let along_x = self.cos_yaw * dx + self.sin_yaw * dy;
        let along_y = -self.sin_yaw * dx + self.cos_yaw * dy;
        along_x.abs() <= self.half_size_m[0] && along_y.abs() <= self.half_size_m[1]
    }

    /// The sheet's four corners, world x, y, m.
    pub fn corners_m(&self) -> [[f64; 2]; 4] {
        let [half_x, half_y] = self.half_size_m;
        [(-1.0, -1.0), (-1.0, 1.0), (1.0, -1.0), (1.0, 1.0)].map(|(side_x, side_y)| {
            let (along_x, along_y) = (side_x * half_x, side_y * half_y);
            [
                self.centre_m[0] + self.cos_yaw * along_x - self.sin_yaw * along_y,
                self.centre_m[1] + self.sin_yaw * along_x + self.cos_yaw * along_y,
            ]
        })
    }
}
