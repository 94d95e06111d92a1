//! The part of the XC330-M288-T control table this crate uses, and unit conversions.
//!
//! Addresses and units are those of the ROBOTIS e-manual for the XC330-M288-T. EEPROM items
//! (addresses below 64) can only be written with torque off.

/// Model number the XC330-M288-T reports at address 0 and in its ping answer.
pub const XC330_M288_T_MODEL: u16 = 1200;

/// A control-table item: address and size in bytes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Item {
    /// Address in the control table.
    pub address: u16,
    /// Size in bytes (1, 2 or 4; little-endian).
    pub size: u16,
}

const fn item(address: u16, size: u16) -> Item {
    Item { address, size }
}

/// Model number (R, EEPROM).
pub const MODEL_NUMBER: Item = item(0, 2);
/// Firmware version (R, EEPROM).
pub const FIRMWARE_VERSION: Item = item(6, 1);
/// Motor id (RW, EEPROM).
pub const ID: Item = item(7, 1);
/// Baud rate code (RW, EEPROM), see [`baud_code`].
pub const BAUD_RATE: Item = item(8, 1);
/// Return delay time, units of 2 us (RW, EEPROM; factory value 250 = 500 us).
pub const RETURN_DELAY_TIME: Item = item(9, 1);
/// Drive mode (RW, EEPROM).
pub const DRIVE_MODE: Item = item(10, 1);
/// Operating mode (RW, EEPROM), see [`OperatingMode`].
pub const OPERATING_MODE: Item = item(11, 1);
/// Secondary (group) id, 255 = none (RW, EEPROM).
pub const SECONDARY_ID: Item = item(12, 1);
/// Protocol type, 2 = Protocol 2.0 (RW, EEPROM).
pub const PROTOCOL_TYPE: Item = item(13, 1);
/// Moving threshold, velocity units (RW, EEPROM).
pub const MOVING_THRESHOLD: Item = item(24, 4);
/// Temperature limit, deg C (RW, EEPROM).
pub const TEMPERATURE_LIMIT: Item = item(31, 1);
/// Maximum input voltage, 0.1 V (RW, EEPROM).
pub const MAX_VOLTAGE_LIMIT: Item = item(32, 2);
/// Minimum input voltage, 0.1 V (RW, EEPROM).
pub const MIN_VOLTAGE_LIMIT: Item = item(34, 2);
/// PWM limit (RW, EEPROM).
pub const PWM_LIMIT: Item = item(36, 2);
/// Current limit, mA (RW, EEPROM).
pub const CURRENT_LIMIT: Item = item(38, 2);
/// Velocity limit, velocity units (RW, EEPROM).
pub const VELOCITY_LIMIT: Item = item(44, 4);
/// Maximum position limit, ticks (RW, EEPROM).
pub const MAX_POSITION_LIMIT: Item = item(48, 4);
/// Minimum position limit, ticks (RW, EEPROM).
pub const MIN_POSITION_LIMIT: Item = item(52, 4);
/// Hardware errors that switch the motor off (RW, EEPROM).
pub const SHUTDOWN: Item = item(63, 1);
/// Torque enable, 0 or 1 (RW, RAM).
pub const TORQUE_ENABLE: Item = item(64, 1);
/// Status return level (RW, RAM): 2 = answer every instruction.
pub const STATUS_RETURN_LEVEL: Item = item(68, 1);
/// 1 while a reg write waits for its action (R, RAM).
pub const REGISTERED_INSTRUCTION: Item = item(69, 1);
/// Hardware error status bits (R, RAM), see [`HardwareError`].
pub const HARDWARE_ERROR_STATUS: Item = item(70, 1);
/// Position P gain (RW, RAM).
pub const POSITION_P_GAIN: Item = item(84, 2);
/// Goal current, mA (RW, RAM).
pub const GOAL_CURRENT: Item = item(102, 2);
/// Goal position, ticks (RW, RAM).
pub const GOAL_POSITION: Item = item(116, 4);
/// Milliseconds modulo 32768 (R, RAM).
pub const REALTIME_TICK: Item = item(120, 2);
/// Moving flag (R, RAM).
pub const MOVING: Item = item(122, 1);
/// Present current, mA, signed 16 bit (R, RAM).
pub const PRESENT_CURRENT: Item = item(126, 2);
/// Present velocity, 0.229 rpm units, signed 32 bit (R, RAM).
pub const PRESENT_VELOCITY: Item = item(128, 4);
/// Present position, ticks, signed 32 bit (R, RAM).
pub const PRESENT_POSITION: Item = item(132, 4);
/// Present input voltage, 0.1 V units (R, RAM).
pub const PRESENT_INPUT_VOLTAGE: Item = item(144, 2);
/// Present temperature, deg C (R, RAM).
pub const PRESENT_TEMPERATURE: Item = item(146, 1);

/// Present current, velocity and position read as one 10-byte block (what each tick reads).
pub const PRESENT_BLOCK: Item = item(126, 10);

/// First RAM address: items below it are EEPROM, locked while torque is on.
pub const FIRST_RAM_ADDRESS: u16 = 64;

/// Operating modes (address 11).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
#[repr(u8)]
pub enum OperatingMode {
    /// Current (torque) control.
    Current = 0,
    /// Velocity control.
    Velocity = 1,
    /// Position control within one turn (factory default).
    Position = 3,
    /// Multi-turn position control.
    ExtendedPosition = 4,
    /// Position control with a current limit (what the PP-Tac hand uses).
    CurrentBasedPosition = 5,
    /// PWM (voltage) control.
    Pwm = 16,
}

impl OperatingMode {
    /// The mode for a control-table value.
    pub fn from_code(code: u8) -> Option<Self> {
        Some(match code {
            0 => Self::Current,
            1 => Self::Velocity,
            3 => Self::Position,
            4 => Self::ExtendedPosition,
            5 => Self::CurrentBasedPosition,
            16 => Self::Pwm,
            _ => return None,
        })
    }
}

/// Bits of the hardware error status (address 70).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub struct HardwareError(pub u8);

impl HardwareError {
    /// Input voltage out of the operating range.
    pub const INPUT_VOLTAGE: u8 = 0x01;
    /// Internal temperature above the limit.
    pub const OVERHEATING: u8 = 0x04;
    /// Motor encoder fault.
    pub const MOTOR_ENCODER: u8 = 0x08;
    /// Electrical shock on the circuit, or insufficient power.
    pub const ELECTRICAL_SHOCK: u8 = 0x10;
    /// Persistent load above the maximum.
    pub const OVERLOAD: u8 = 0x20;

    /// The set bits in words, e.g. `"overload, overheating"`; `"none"` when clear.
    pub fn describe(self) -> String {
        let names = [
            (Self::INPUT_VOLTAGE, "input voltage"),
            (Self::OVERHEATING, "overheating"),
            (Self::MOTOR_ENCODER, "motor encoder"),
            (Self::ELECTRICAL_SHOCK, "electrical shock"),
            (Self::OVERLOAD, "overload"),
        ];
        let set: Vec<&str> = names
            .iter()
            .filter(|(bit, _)| self.0 & bit != 0)
            .map(|(_, name)| *name)
            .collect();
        if set.is_empty() {
            if self.0 == 0 {
                "none".into()
            } else {
                format!("unknown bits {:#04x}", self.0)
            }
        } else {
            set.join(", ")
        }
    }
}

/// Baud rates the XC330 supports, with their control-table codes (address 8).
pub const BAUD_RATES: [(u8, u32); 7] = [
    (0, 9_600),
    (1, 57_600),
    (2, 115_200),
    (3, 1_000_000),
    (4, 2_000_000),
    (5, 3_000_000),
    (6, 4_000_000),
];

/// Control-table code of a baud rate, if the XC330 supports it.
pub fn baud_code(baud: u32) -> Option<u8> {
    BAUD_RATES
        .iter()
        .find(|(_, rate)| *rate == baud)
        .map(|(code, _)| *code)
}

/// Baud rate of a control-table code.
pub fn baud_from_code(code: u8) -> Option<u32> {
    BAUD_RATES
        .iter()
        .find(|(c, _)| *c == code)
        .map(|(_, rate)| *rate)
}

/// Encoder ticks per motor revolution.
pub const TICKS_PER_REV: f64 = 4096.0;
/// Radians per position tick (0.088 deg).
pub const RAD_PER_TICK: f64 = std::f64::consts::TAU / TICKS_PER_REV;
/// The tick value of the zero angle (the middle of the single-turn range).
pub const CENTER_TICK: i32 = 2048;
/// rad/s per velocity unit (0.229 rpm).
pub const RAD_S_PER_VELOCITY_UNIT: f64 = 0.229 * std::f64::consts::TAU / 60.0;
/// mA per current unit.
pub const MA_PER_CURRENT_UNIT: f64 = 1.0;

/// Motor angle in radians (2048 ticks = 0 rad) of a present/goal position value.
pub fn ticks_to_rad(ticks: i32) -> f64 {
    f64::from(ticks - CENTER_TICK) * RAD_PER_TICK
}

/// Position value of a motor angle in radians, rounded to the nearest tick.
pub fn rad_to_ticks(angle_rad: f64) -> i32 {
    let ticks = (angle_rad / RAD_PER_TICK).round() + f64::from(CENTER_TICK);
    ticks.clamp(f64::from(i32::MIN), f64::from(i32::MAX)) as i32
}

/// rad/s of a present velocity value.
pub fn velocity_to_rad_s(units: i32) -> f64 {
    f64::from(units) * RAD_S_PER_VELOCITY_UNIT
}

/// Present velocity value of a speed in rad/s, rounded.
pub fn rad_s_to_velocity(speed_rad_s: f64) -> i32 {
    (speed_rad_s / RAD_S_PER_VELOCITY_UNIT).round() as i32
}

/// mA of a present current value.
pub fn current_to_ma(units: i16) -> f64 {
    f64::from(units) * MA_PER_CURRENT_UNIT
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn positions_convert_both_ways_around_the_center_tick() {
        assert_eq!(ticks_to_rad(2048), 0.0);
        assert!((ticks_to_rad(3072) - std::f64::consts::FRAC_PI_2).abs() < 1e-12);
        assert!((RAD_PER_TICK.to_degrees() - 0.088).abs() < 1e-3);
        for ticks in [0, 1, 2047, 2048, 4095, -500, 10_000] {
            assert_eq!(rad_to_ticks(ticks_to_rad(ticks)), ticks);
        }
    }

    #[test]
    fn velocity_and_current_units() {
        // 0.229 rpm = 0.02398 rad/s.
        assert!((velocity_to_rad_s(1) - 0.023_981).abs() < 1e-5);
        assert_eq!(rad_s_to_velocity(velocity_to_rad_s(-123)), -123);
        assert_eq!(current_to_ma(-250), -250.0);
    }

    #[test]
    fn baud_codes_and_hardware_error_words() {
        assert_eq!(baud_code(4_000_000), Some(6));
        assert_eq!(baud_code(57_600), Some(1));
        assert_eq!(baud_code(250_000), None);
        assert_eq!(baud_from_code(3), Some(1_000_000));
        assert_eq!(HardwareError(0x24).describe(), "overheating, overload");
        assert_eq!(HardwareError(0).describe(), "none");
    }
}
