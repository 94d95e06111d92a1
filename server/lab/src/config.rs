//! The lab file (`lab.toml`): which backend runs each device, and the lab's parameters.
//!
//! No file means the full simulated lab with defaults. Every table rejects unknown keys, so a
//! typo fails at start with the key and its line instead of being silently ignored.

use std::net::IpAddr;
use std::path::Path;

use pptac_sim::SimLabConfig;
use serde::{Deserialize, Serialize};

/// The whole lab file.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields, default)]
pub struct LabConfig {
    /// HTTP server settings.
    pub server: ServerConfig,
    /// Control-loop settings.
    #[serde(rename = "loop")]
    pub control_loop: LoopConfig,
    /// The hand's motor bus.
    pub hand: HandConfig,
    /// The arm.
    pub arm: ArmConfig,
    /// The four tactile cameras.
    pub cameras: CamerasConfig,
    /// The simulated world (used by every `sim` backend).
    #[cfg_attr(feature = "openapi", schema(value_type = Object))]
    pub sim: SimLabConfig,
    /// Slip detection.
    pub slip: SlipConfig,
    /// The live lab's policy inference.
    pub policy: PolicyConfig,
    /// Recordings' disk budget.
    pub recordings: RecordingsConfig,
}

/// How much disk recordings may take (`[recordings]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields, default)]
pub struct RecordingsConfig {
    /// All recordings of the data folder together at most, GB (10^9 bytes); a recording that
    /// reaches it is stopped.
    pub max_total_gb: f64,
    /// Free space the disk must keep, GB; a recording that would take it is stopped (a
    /// recording at four cameras writes ~68 MB/s).
    pub min_free_gb: f64,
}

impl Default for RecordingsConfig {
    fn default() -> Self {
        Self {
            max_total_gb: 50.0,
            min_free_gb: 2.0,
        }
    }
}

/// How the live lab runs the policy (`[policy]`).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields, default)]
pub struct PolicyConfig {
    /// ONNX Runtime threads for the policy's denoising loop, 1 or 2 (2 spin-wait between
    /// operators). Unset: chosen from the CPU, 1 with VNNI, 2 on a CPU without it that has a
    /// second core (`pptac_policy::PolicyOptions::for_cpu`, docs/policy.md).
    pub threads: Option<usize>,
}

/// Slip detection settings (`[slip]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields, default)]
pub struct SlipConfig {
    /// Run the slip detector (the committed models in `models/slip`).
    pub enabled: bool,
    /// Slip when P_slip exceeds this (the paper: 0.75).
    pub threshold: f64,
}

impl Default for SlipConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            threshold: 0.75,
        }
    }
}

/// HTTP server settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields, default)]
pub struct ServerConfig {
    /// Address to bind; 127.0.0.1 unless the lab decides otherwise.
    #[cfg_attr(feature = "openapi", schema(value_type = String))]
    pub bind: IpAddr,
    /// TCP port.
    pub port: u16,
    /// Bearer token for endpoints that move hardware. Unset: a fresh token is generated
    /// and printed at start.
    #[serde(skip_serializing)]
    pub token: Option<String>,
    /// Highest state rate a WebSocket client may ask for, Hz.
    pub max_ws_rate_hz: f64,
    /// Open connections at most; past them only `POST /api/estop` is served.
    pub max_connections: usize,
    /// WebSocket clients (`/ws` and `/ws/maps` together) at most.
    pub max_websockets: usize,
    /// A connection that sends no complete request head for this long is closed, s.
    pub header_read_timeout_s: f64,
    /// Origins, besides the server's own, whose pages may open WebSockets and send
    /// requests, e.g. `["http://lab-pc.local:8080"]`.
    pub allowed_origins: Vec<String>,
    /// Host names, besides loopback and the bound address, that requests may name in their
    /// `Host` header (a name for the lab PC); anything else is refused, which stops DNS
    /// rebinding.
    pub allowed_hosts: Vec<String>,
}

impl Default for ServerConfig {
    fn default() -> Self {
        Self {
            bind: IpAddr::from([127, 0, 0, 1]),
            port: 8080,
            token: None,
            max_ws_rate_hz: 120.0,
            max_connections: 256,
            max_websockets: 64,
            header_read_timeout_s: 10.0,
            allowed_origins: Vec::new(),
            allowed_hosts: Vec::new(),
        }
    }
}

/// Control-loop settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields, default)]
pub struct LoopConfig {
    /// Tick rate, Hz (the R-Tac cameras run at up to 120 Hz).
    pub rate_hz: f64,
    /// Run the simulated lab faster than real time (no sleeping between ticks). Only
    /// allowed when every device is simulated.
    pub faster_than_real_time: bool,
    /// A tick this late (on top of its period) engages the e-stop from the watchdog, ms.
    pub watchdog_ms: u64,
}

impl Default for LoopConfig {
    fn default() -> Self {
        Self {
            rate_hz: 120.0,
            faster_than_real_time: false,
            // Above the scheduling hiccups of a loaded 2-core machine (tens of ms), below what
            // a hand can do in the meantime.
            watchdog_ms: 250,
        }
    }
}

/// Which driver runs the hand.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(tag = "backend", rename_all = "snake_case", deny_unknown_fields)]
pub enum HandConfig {
    /// The simulated hand. (A struct variant, so that unknown keys beside it are rejected.)
    Sim {},
    /// Dynamixel XC330 motors on a U2D2 (Protocol 2.0); its settings in `[hand.dynamixel]`.
    Dynamixel {
        /// Port, baud rate, motor ids, offsets and signs, retries (every key has a default).
        #[serde(default)]
        #[cfg_attr(feature = "openapi", schema(value_type = Object))]
        dynamixel: Box<pptac_dynamixel::DynamixelHandConfig>,
    },
}

impl Default for HandConfig {
    fn default() -> Self {
        HandConfig::Sim {}
    }
}

/// Which driver runs the arm.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(tag = "backend", rename_all = "snake_case", deny_unknown_fields)]
pub enum ArmConfig {
    /// The simulated arm.
    Sim {},
    /// A Franka Research 3 over FCI; its settings in `[arm.franka]`.
    Franka {
        /// Address, real-time policy, limits, frames, workspace (docs/franka.md).
        #[cfg_attr(feature = "openapi", schema(value_type = Object))]
        franka: Box<pptac_franka::FrankaConfig>,
    },
}

impl Default for ArmConfig {
    fn default() -> Self {
        ArmConfig::Sim {}
    }
}

/// The four cameras, one table each.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields, default)]
pub struct CamerasConfig {
    /// Thumb sensor camera.
    pub thumb: CameraConfig,
    /// Index sensor camera.
    pub index: CameraConfig,
    /// Middle sensor camera.
    pub middle: CameraConfig,
    /// Ring sensor camera.
    pub ring: CameraConfig,
}

impl CamerasConfig {
    /// The config of each camera, in `Finger::ALL` order.
    pub fn in_sensor_order(&self) -> [&CameraConfig; 4] {
        [&self.thumb, &self.index, &self.middle, &self.ring]
    }
}

/// Which driver runs one camera.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(tag = "backend", rename_all = "snake_case", deny_unknown_fields)]
pub enum CameraConfig {
    /// The simulated R-Tac camera.
    Sim {},
    /// An R-Tac camera over V4L2; its settings in `[cameras.<sensor>.v4l2]`.
    V4l2 {
        /// Device path or the camera's name or serial, frame rate, size.
        #[cfg_attr(feature = "openapi", schema(value_type = Object))]
        v4l2: pptac_v4l2::V4l2CameraConfig,
    },
    /// Recorded 8-bit grey PNGs replayed at a rate; settings in `[cameras.<sensor>.png_folder]`.
    PngFolder {
        /// Folder, rate, looping.
        #[cfg_attr(feature = "openapi", schema(value_type = Object))]
        png_folder: pptac_v4l2::PngFolderConfig,
    },
    /// One sensor of a recorded session replayed as a camera; settings in
    /// `[cameras.<sensor>.replay]`.
    Replay {
        /// Recording, episode, looping.
        #[cfg_attr(feature = "openapi", schema(value_type = Object))]
        replay: ReplayConfig,
    },
}

/// A recorded session replayed as a camera (`backend = "replay"`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReplayConfig {
    /// Recording id (in the data folder's `recordings/`) or a recording folder.
    pub recording: String,
    /// Episode to replay.
    #[serde(default)]
    pub episode: u64,
    /// Start over after the last frame.
    #[serde(default = "replay_loops")]
    pub looping: bool,
}

fn replay_loops() -> bool {
    true
}

impl Default for CameraConfig {
    fn default() -> Self {
        CameraConfig::Sim {}
    }
}

/// A lab file that could not be used.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("cannot read lab file {path}: {source}")]
    Read {
        /// The file.
        path: String,
        /// Why.
        #[source]
        source: std::io::Error,
    },
    /// The TOML is malformed or a key is unknown or of the wrong type (the message names
    /// the key, line and column).
    #[error("invalid lab file {path}: {message}")]
    Parse {
        /// The file.
        path: String,
        /// The parser's message, with line, column and key.
        message: String,
    },
    /// A value is out of range.
    #[error("invalid lab file {path}: {message}")]
    Invalid {
        /// The file.
        path: String,
        /// Which field and why.
        message: String,
    },
}

/// `Err("KEY must be within LO..=HI UNIT, got VALUE")` when `value` is outside `range` (NaN is).
fn within<T: PartialOrd + std::fmt::Display>(
    key: &str,
    value: T,
    range: std::ops::RangeInclusive<T>,
    unit: &str,
) -> Result<(), String> {
    if range.contains(&value) {
        Ok(())
    } else {
        Err(format!(
            "{key} must be within {}..={}{unit}, got {value}",
            range.start(),
            range.end()
        ))
    }
}

impl LabConfig {
    /// Reads and checks a lab file.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let shown = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            path: shown.clone(),
            source,
        })?;
        Self::parse(&text, &shown)
    }

    /// Parses and checks lab-file text; `origin` names it in errors.
    pub fn parse(text: &str, origin: &str) -> Result<Self, ConfigError> {
        let config: LabConfig = toml::from_str(text).map_err(|error| ConfigError::Parse {
            path: origin.to_owned(),
            message: error.to_string(),
        })?;
        config.validate().map_err(|message| ConfigError::Invalid {
            path: origin.to_owned(),
            message,
        })?;
        Ok(config)
    }

    /// Checks ranges and combinations, naming the field at fault.
    pub fn validate(&self) -> Result<(), String> {
        let (control_loop, server) = (&self.control_loop, &self.server);
        within("loop.rate_hz", control_loop.rate_hz, 1.0..=1000.0, " Hz")?;
        within(
            "loop.watchdog_ms",
            control_loop.watchdog_ms,
            20..=10_000,
            " ms",
        )?;
        within(
            "server.max_connections",
            server.max_connections,
            1..=10_000,
            "",
        )?;
        within("server.max_websockets", server.max_websockets, 1..=1000, "")?;
        if let Some(threads) = self.policy.threads {
            within("policy.threads", threads, 1..=2, "")?;
        }
        within(
            "server.header_read_timeout_s",
            server.header_read_timeout_s,
            0.5..=300.0,
            " s",
        )?;
        within(
            "server.max_ws_rate_hz",
            server.max_ws_rate_hz,
            1.0..=1000.0,
            " Hz",
        )?;
        if let Some(token) = &self.server.token
            && token.len() < 8
        {
            return Err("server.token must be at least 8 characters".to_owned());
        }
        self.sim
            .validate()
            .map_err(|message| format!("sim.{message}"))?;
        for (name, value) in [
            ("max_total_gb", self.recordings.max_total_gb),
            ("min_free_gb", self.recordings.min_free_gb),
        ] {
            if !(value.is_finite() && value >= 0.0) {
                return Err(format!("recordings.{name} must be >= 0 GB, got {value}"));
            }
        }
        if self.control_loop.faster_than_real_time && !self.all_simulated() {
            return Err(
                "loop.faster_than_real_time needs every device on the `sim` backend".to_owned(),
            );
        }
        Ok(())
    }

    /// Whether every device runs on its simulated twin.
    pub fn all_simulated(&self) -> bool {
        self.hand == HandConfig::Sim {}
            && self.arm == ArmConfig::Sim {}
            && self
                .cameras
                .in_sensor_order()
                .iter()
                .all(|camera| **camera == CameraConfig::Sim {})
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn empty_file_is_the_simulated_lab() {
        let config = LabConfig::parse("", "lab.toml").unwrap();
        assert!(config.all_simulated());
        assert_eq!(config.server.bind, IpAddr::from([127, 0, 0, 1]));
        assert_eq!(config.control_loop.rate_hz, 120.0);
    }

    #[test]
    fn real_devices_parse() {
        let text = r#"
            [hand]
            backend = "dynamixel"
            [hand.dynamixel]
            port = "/dev/ttyUSB0"
            [arm]
            backend = "franka"
            [arm.franka]
            address = "172.16.0.2"
            [cameras.index]
            backend = "v4l2"
            [cameras.index.v4l2]
            device = "/dev/video2"
            [sim.terrain]
            kind = "book"
        "#;
        let config = LabConfig::parse(text, "lab.toml").unwrap();
        let HandConfig::Dynamixel { dynamixel } = &config.hand else {
            panic!("{:?}", config.hand)
        };
        assert_eq!(dynamixel.port, "/dev/ttyUSB0");
        assert_eq!(dynamixel.baud, 4_000_000);
        let CameraConfig::V4l2 { v4l2 } = &config.cameras.index else {
            panic!("{:?}", config.cameras.index)
        };
        assert_eq!(v4l2.device, "/dev/video2");
        assert_eq!(config.cameras.thumb, CameraConfig::Sim {});
        assert!(!config.all_simulated());
    }

    #[test]
    fn unknown_key_is_named_with_its_line() {
        let error = LabConfig::parse("[loop]\nrate_hz = 100\nrat_hz = 3\n", "lab.toml")
            .unwrap_err()
            .to_string();
        assert!(error.contains("rat_hz"), "{error}");
        assert!(error.contains("line 3"), "{error}");
    }

    #[test]
    fn keys_of_another_backend_are_rejected() {
        let error = LabConfig::parse("[hand]\nbackend = \"sim\"\nbaud = 57600\n", "lab.toml")
            .unwrap_err()
            .to_string();
        assert!(error.contains("baud") && error.contains("line"), "{error}");
    }

    #[test]
    fn out_of_range_value_is_named() {
        let error = LabConfig::parse("[loop]\nrate_hz = 5000\n", "lab.toml")
            .unwrap_err()
            .to_string();
        assert!(error.contains("loop.rate_hz"), "{error}");
        let error = LabConfig::parse("[sim.sheet]\nlayers = 0\n", "lab.toml")
            .unwrap_err()
            .to_string();
        assert!(error.contains("sim.sheet.layers"), "{error}");
        let error = LabConfig::parse("[policy]\nthreads = 3\n", "lab.toml")
            .unwrap_err()
            .to_string();
        assert!(error.contains("policy.threads"), "{error}");
        let config = LabConfig::parse("[policy]\nthreads = 2\n", "lab.toml").unwrap();
        assert_eq!(config.policy.threads, Some(2));
    }
}
