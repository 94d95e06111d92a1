//! Errors of the driver, each naming the serial port and, where one is to blame, the motor.

use pptac_devices::DeviceError;

use crate::protocol::{ProtocolError, StatusError};

/// What can go wrong talking to Dynamixel motors.
#[derive(Debug, thiserror::Error)]
pub enum DxlError {
    /// The serial port could not be opened (missing device, no permission, in use).
    #[error("cannot open serial port {port} at {baud} baud: {source}")]
    Open {
        /// Port path.
        port: String,
        /// Requested baud rate.
        baud: u32,
        /// What the OS said.
        #[source]
        source: serialport::Error,
    },
    /// Reading or writing the port failed (adapter unplugged, ...).
    #[error("serial port {port}: {source}")]
    Io {
        /// Port path.
        port: String,
        /// What the OS said.
        #[source]
        source: std::io::Error,
    },
    /// Motors did not answer (in time, or with an intact packet), after all retries.
    #[error(
        "{port}: motor {} did not answer within {timeout_us} us ({attempts} attempts, {corrupt_replies} corrupt replies)",
        join_ids(.ids)
    )]
    NoReply {
        /// Port path.
        port: String,
        /// Motors that stayed silent.
        ids: Vec<u8>,
        /// Timeout of the last attempt, microseconds.
        timeout_us: u64,
        /// Attempts made.
        attempts: u32,
        /// Packets dropped for a bad CRC or length during those attempts.
        corrupt_replies: u32,
    },
    /// Not one motor answered a ping: the baud rate is wrong, the motors are unpowered, or
    /// this is not the hand's port.
    #[error(
        "{port}: no motor answered at {baud} baud (ids {}): wrong baud rate, motors unpowered, or wrong port",
        join_ids(.ids)
    )]
    NoMotorAnswered {
        /// Port path.
        port: String,
        /// Baud rate tried.
        baud: u32,
        /// Ids pinged.
        ids: Vec<u8>,
    },
    /// A motor answered with the error bits of its status packet set.
    #[error("{port}: motor {id} refused the instruction: {error}")]
    Refused {
        /// Port path.
        port: String,
        /// Motor id.
        id: u8,
        /// The status error byte.
        error: StatusError,
    },
    /// A motor reports a hardware error (address 70); it has switched its torque off.
    #[error(
        "{port}: motor {id} has a hardware error: {description} (status {bits:#04x}); reboot it to clear"
    )]
    HardwareError {
        /// Port path.
        port: String,
        /// Motor id.
        id: u8,
        /// Hardware error status bits.
        bits: u8,
        /// The bits in words.
        description: String,
    },
    /// A motor answered with a packet of the wrong shape (length, instruction).
    #[error("{port}: motor {id}: unexpected reply: {detail}")]
    UnexpectedReply {
        /// Port path.
        port: String,
        /// Motor id.
        id: u8,
        /// What was wrong.
        detail: String,
    },
    /// A motor is not the model the hand is built from.
    #[error("{port}: motor {id} is model {found}, expected {expected} (XC330-M288-T)")]
    WrongModel {
        /// Port path.
        port: String,
        /// Motor id.
        id: u8,
        /// Model number read.
        found: u16,
        /// Model number expected.
        expected: u16,
    },
    /// The configuration cannot work.
    #[error("invalid Dynamixel configuration: {0}")]
    Config(String),
    /// A request that cannot be encoded.
    #[error(transparent)]
    Protocol(#[from] ProtocolError),
}

fn join_ids(ids: &[u8]) -> String {
    let names: Vec<String> = ids.iter().map(u8::to_string).collect();
    names.join(", ")
}

impl DxlError {
    /// The port path the error happened on, if any.
    pub fn port(&self) -> Option<&str> {
        match self {
            Self::Open { port, .. }
            | Self::Io { port, .. }
            | Self::NoReply { port, .. }
            | Self::NoMotorAnswered { port, .. }
            | Self::Refused { port, .. }
            | Self::HardwareError { port, .. }
            | Self::UnexpectedReply { port, .. }
            | Self::WrongModel { port, .. } => Some(port),
            Self::Config(_) | Self::Protocol(_) => None,
        }
    }

    /// The motor ids the error is about (empty when it is about the port or the config).
    pub fn motor_ids(&self) -> Vec<u8> {
        match self {
            Self::NoReply { ids, .. } => ids.clone(),
            Self::Refused { id, .. }
            | Self::HardwareError { id, .. }
            | Self::UnexpectedReply { id, .. }
            | Self::WrongModel { id, .. } => vec![*id],
            _ => Vec::new(),
        }
    }

    fn device_name(&self) -> String {
        let port = self.port().unwrap_or("(no port)");
        let ids = self.motor_ids();
        match ids.len() {
            0 => format!("dynamixel {port}"),
            1 => format!("dynamixel {port} motor {}", ids[0]),
            _ => format!("dynamixel {port} motors {}", join_ids(&ids)),
        }
    }
}

impl From<DxlError> for DeviceError {
    fn from(error: DxlError) -> Self {
        let device = error.device_name();
        match error {
            DxlError::NoReply { timeout_us, .. } => DeviceError::Timeout {
                device,
                timeout_ms: timeout_us.div_ceil(1000),
            },
            DxlError::NoMotorAnswered { .. } => DeviceError::Timeout {
                device: format!("{device}: {error}"),
                timeout_ms: 0,
            },
            DxlError::Open { .. } => DeviceError::Disconnected {
                device,
                reason: error.to_string(),
            },
            DxlError::Io { source, .. } => DeviceError::Io { device, source },
            DxlError::Refused { .. } | DxlError::HardwareError { .. } | DxlError::Config(_) => {
                DeviceError::Refused {
                    device,
                    reason: error.to_string(),
                }
            }
            DxlError::UnexpectedReply { .. }
            | DxlError::WrongModel { .. }
            | DxlError::Protocol(_) => DeviceError::Protocol {
                device,
                detail: error.to_string(),
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn device_errors_name_port_and_motor() {
        let error = DxlError::NoReply {
            port: "/dev/ttyUSB0".into(),
            ids: vec![5],
            timeout_us: 2500,
            attempts: 3,
            corrupt_replies: 0,
        };
        assert!(error.to_string().contains("motor 5"));
        let device: DeviceError = error.into();
        match device {
            DeviceError::Timeout { device, timeout_ms } => {
                assert_eq!(device, "dynamixel /dev/ttyUSB0 motor 5");
                assert_eq!(timeout_ms, 3);
            }
            other => panic!("unexpected {other}"),
        }
    }
}
