//! Dynamixel Protocol 2.0 for the PP-Tac hand: 16 XC330-M288-T motors (ids 1..16) on one
//! ROBOTIS U2D2 USB-serial adapter.
//!
//! - [`protocol`]: packets, CRC, byte stuffing, a resynchronising stream parser (pure).
//! - [`control_table`]: the XC330-M288-T addresses used and unit conversions.
//! - [`bus`]: [`DynamixelBus`], the protocol on a `serialport` port, with timeouts from the
//!   baud rate and bounded retries.
//! - [`hand`]: [`DynamixelHand`], the [`pptac_devices::HandBus`] implementation.
//! - [`emulator`]: motors on a pseudo-terminal, with fault injection, for tests and for
//!   `pptac dxl-emulator`.
//!
//! Units: angles in radians at the API, ticks (4096 a turn, 2048 = 0 rad) on the wire;
//! velocities in rad/s (0.229 rpm a unit on the wire); currents in mA.

pub mod bus;
pub mod control_table;
pub mod emulator;
mod error;
pub mod hand;
pub mod protocol;

pub use bus::{
    BusStats, BusTiming, DynamixelBus, MotorData, PingReply, reply_timeout, usb_latency_timer_ms,
};
pub use emulator::{
    Emulator, EmulatorConfig, EmulatorControl, EmulatorError, EmulatorHandle, EmulatorStats,
    FaultConfig, MotionModel, MotorSnapshot, parse_id_list, run_emulator,
};
pub use error::DxlError;
pub use hand::{DynamixelHand, DynamixelHandConfig};
