/// What a device reports about itself: which backend runs it and where it is connected.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct DeviceInfo {
    /// Backend name as written in `lab.toml`: `sim`, `dynamixel`, `v4l2`, `replay`, `franka`.
    pub backend: String,
    /// Where the device is: a serial port, a `/dev/video*` path, an IP address, or `simulated`.
    pub address: String,
}

/// Errors every device driver can report. Drivers keep their own detailed error types and
/// convert into this one at the trait boundary.
#[derive(Debug, thiserror::Error)]
pub enum DeviceError {
    /// The device did not answer in time (a motor that stopped replying, a camera without frames).
    #[error("{device}: no answer within {timeout_ms} ms")]
    Timeout {
        /// Which device.
        device: String,
        /// How long we waited, in milliseconds.
        timeout_ms: u64,
    },
    /// The device is gone (unplugged port, closed socket, camera removed).
    #[error("{device}: disconnected: {reason}")]
    Disconnected {
        /// Which device.
        device: String,
        /// What the driver saw.
        reason: String,
    },
    /// The device answered, but with something we could not use (CRC error, bad format).
    #[error("{device}: protocol error: {detail}")]
    Protocol {
        /// Which device.
        device: String,
        /// What was wrong.
        detail: String,
    },
    /// The device refused the command (reflex, hardware error, torque off).
    #[error("{device}: refused: {reason}")]
    Refused {
        /// Which device.
        device: String,
        /// Why.
        reason: String,
    },
    /// An operating-system I/O error.
    #[error("{device}: {source}")]
    Io {
        /// Which device.
        device: String,
        /// The underlying error.
        #[source]
        source: std::io::Error,
    },
}
