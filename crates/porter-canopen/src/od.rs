//! Object dictionary entries the protocol uses (CiA 301 communication area, CiA 402 drive
//! profile, and the IMU's manufacturer-specific objects), and the fixed PDO mapping.
//!
//! Names follow the standards so a reader can look them up; only entries the code touches are
//! listed.

/// An object dictionary address.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct ObjAddr {
    pub index: u16,
    pub sub: u8,
}

impl ObjAddr {
    pub const fn new(index: u16, sub: u8) -> Self {
        Self { index, sub }
    }
}

impl core::fmt::Display for ObjAddr {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(f, "{:#06x}:{:02x}", self.index, self.sub)
    }
}

// CiA 301 communication profile area.
/// Device type (u32): low 16 bits = device profile number (402 for drives).
pub const DEVICE_TYPE: u16 = 0x1000;
/// Error register (u8).
pub const ERROR_REGISTER: u16 = 0x1001;
/// Consumer heartbeat time (array of u32: node id << 16 | time ms).
pub const CONSUMER_HEARTBEAT_TIME: u16 = 0x1016;
/// Producer heartbeat time (u16, ms; 0 = off).
pub const PRODUCER_HEARTBEAT_TIME: u16 = 0x1017;
/// Manufacturer device name (VISIBLE_STRING, read by segmented upload when > 4 bytes).
pub const DEVICE_NAME: u16 = 0x1008;
/// Manufacturer hardware version (VISIBLE_STRING).
pub const HARDWARE_VERSION: u16 = 0x1009;
/// Manufacturer software version (VISIBLE_STRING).
pub const SOFTWARE_VERSION: u16 = 0x100A;
/// Identity object (sub 1 vendor id, u32).
pub const IDENTITY: u16 = 0x1018;
/// Error behaviour (sub 1: communication error → 0 pre-operational, 1 no change, 2 stopped).
pub const ERROR_BEHAVIOUR: u16 = 0x1029;
/// RPDO1 communication parameter (sub 1 COB-ID, sub 2 transmission type, sub 5 event timer =
/// deadline monitoring in ms for an RPDO, CiA 301 v4.2).
pub const RPDO1_COMM: u16 = 0x1400;
/// RPDO1 mapping parameter.
pub const RPDO1_MAP: u16 = 0x1600;
/// TPDO1 communication parameter.
pub const TPDO1_COMM: u16 = 0x1800;
/// TPDO2 communication parameter.
pub const TPDO2_COMM: u16 = 0x1801;
/// TPDO1 mapping parameter.
pub const TPDO1_MAP: u16 = 0x1A00;
/// TPDO2 mapping parameter.
pub const TPDO2_MAP: u16 = 0x1A01;

// CiA 402 drive profile area.
/// Abort connection option code (i16): reaction to heartbeat/RPDO loss. 3 = quick stop.
pub const ABORT_CONNECTION_OPTION: u16 = 0x6007;
pub const CONTROLWORD: u16 = 0x6040;
pub const STATUSWORD: u16 = 0x6041;
/// Quick stop option code (i16). 2 = stop on the quick stop ramp, then Switch on disabled.
pub const QUICK_STOP_OPTION: u16 = 0x605A;
/// Modes of operation (i8). 10 = cyclic synchronous torque (CST).
pub const MODES_OF_OPERATION: u16 = 0x6060;
/// Modes of operation display (i8).
pub const MODES_OF_OPERATION_DISPLAY: u16 = 0x6061;
/// Position actual value (i32, counts).
pub const POSITION_ACTUAL: u16 = 0x6064;
/// Velocity actual value (i32, counts/s).
pub const VELOCITY_ACTUAL: u16 = 0x606C;
/// Target torque (i16, per mille of rated torque).
pub const TARGET_TORQUE: u16 = 0x6071;
/// Motor rated torque (u32, mN·m): the 1000 ‰ reference of every torque object.
pub const RATED_TORQUE: u16 = 0x6076;
/// Torque actual value (i16, per mille of rated torque).
pub const TORQUE_ACTUAL: u16 = 0x6077;
/// Position encoder resolution (sub 1 increments, sub 2 revolutions).
pub const POSITION_ENCODER_RESOLUTION: u16 = 0x608F;
/// Max torque (u16, per mille of rated torque): the drive limits every torque it applies.
pub const MAX_TORQUE: u16 = 0x6072;
/// Torque slope (u32, per mille of rated torque per second): the drive ramps the target
/// torque at most this fast.
pub const TORQUE_SLOPE: u16 = 0x6087;
/// Interpolation time period (record: sub 1 value u8, sub 2 index i8; the period is
/// value × 10^index s): the SYNC period of the cyclic synchronous modes.
pub const INTERPOLATION_TIME_PERIOD: u16 = 0x60C2;

// porter's emulated drive, manufacturer-specific area.
/// Quick stop damping (u16, mN·m per rad/s): the emulated drive brakes in Quick stop active
/// with torque = −damping · velocity (limited). A vendor object to configure with
/// `[can.<drive>] sdo`.
pub const QUICK_STOP_DAMPING: u16 = 0x2000;

// IMU, manufacturer-specific area (0x2000..0x5FFF).
/// Angular rate, subs 1..3 = x, y, z (i16, LSB from config, default 0.001 rad/s).
pub const IMU_ANGULAR_RATE: u16 = 0x2100;
/// Linear acceleration, subs 1..3 = x, y, z (i16, LSB from config, default 0.002 m/s²).
pub const IMU_ACCELERATION: u16 = 0x2101;

/// Mode of operation value for cyclic synchronous torque (CiA 402).
pub const MODE_CST: i8 = 10;
/// 0x6007 value: quick stop on connection loss.
pub const ABORT_CONNECTION_QUICK_STOP: i16 = 3;
/// 0x6007 value a fresh emulated drive holds: fault on connection loss (the safe default).
pub const ABORT_CONNECTION_FAULT: i16 = 1;
/// 0x605A value written by the master: quick stop ramp, then Switch on disabled. Not 5..8
/// ("stay in Quick stop active"): those allow transition 16 on "enable operation", so a master
/// that keeps sending 0x000F every cycle would undo a drive's own quick stop at the next SYNC.
/// With 2, leaving a quick stop always takes the explicit walk from Switch on disabled.
pub const QUICK_STOP_TO_DISABLED: i16 = 2;
/// 0x1029:01 value written by the master: keep the NMT state on a communication error, so a
/// drive that stopped itself keeps reporting through its TPDOs and heartbeat.
pub const ERROR_BEHAVIOUR_NO_CHANGE: u8 = 1;
/// CiA 402 device type of a servo drive: profile 402, type 0x0002 (servo).
pub const DEVICE_TYPE_SERVO_DRIVE: u32 = 0x0002_0192;
/// Device type of the IMU: no standard profile (vendor-specific objects).
pub const DEVICE_TYPE_IMU: u32 = 0x0000_0000;
/// Transmission type "synchronous, every SYNC" (CiA 301).
pub const TRANSMISSION_SYNC_EVERY: u8 = 1;
/// 0x1008 of porter's emulated drive.
pub const DRIVE_DEVICE_NAME: &str = "porter emulated CiA 402 drive";
/// 0x1008 of porter's emulated IMU.
pub const IMU_DEVICE_NAME: &str = "porter emulated IMU";
/// 0x1009 of porter's emulated devices.
pub const EMULATED_HARDWARE_VERSION: &str = "emulated";
/// 0x100A of porter's emulated devices.
pub const EMULATED_SOFTWARE_VERSION: &str = concat!("porter-canopen ", env!("CARGO_PKG_VERSION"));

/// A period in µs as 0x60C2 holds it, (value, index) with period = value × 10^index s (the
/// configuration validates with the same function).
pub use porter_config::interpolation_time_period as interpolation_period;

/// A PDO mapping entry as CiA 301 stores it: index << 16 | sub << 8 | bit length.
pub const fn map_entry(index: u16, sub: u8, bits: u8) -> u32 {
    (index as u32) << 16 | (sub as u32) << 8 | bits as u32
}

/// Drive TPDO1 (0x1A00): statusword, torque actual.
pub const DRIVE_TPDO1_MAP: [u32; 2] = [
    map_entry(STATUSWORD, 0, 16),
    map_entry(TORQUE_ACTUAL, 0, 16),
];
/// Drive TPDO2 (0x1A01): position actual, velocity actual.
pub const DRIVE_TPDO2_MAP: [u32; 2] = [
    map_entry(POSITION_ACTUAL, 0, 32),
    map_entry(VELOCITY_ACTUAL, 0, 32),
];
/// Drive RPDO1 (0x1600): controlword, target torque.
pub const DRIVE_RPDO1_MAP: [u32; 2] = [
    map_entry(CONTROLWORD, 0, 16),
    map_entry(TARGET_TORQUE, 0, 16),
];
/// IMU TPDO1 (0x1A00): angular rate x, y, z.
pub const IMU_TPDO1_MAP: [u32; 3] = [
    map_entry(IMU_ANGULAR_RATE, 1, 16),
    map_entry(IMU_ANGULAR_RATE, 2, 16),
    map_entry(IMU_ANGULAR_RATE, 3, 16),
];
/// IMU TPDO2 (0x1A01): acceleration x, y, z.
pub const IMU_TPDO2_MAP: [u32; 3] = [
    map_entry(IMU_ACCELERATION, 1, 16),
    map_entry(IMU_ACCELERATION, 2, 16),
    map_entry(IMU_ACCELERATION, 3, 16),
];

/// Emergency error codes used (CiA 301 / CiA 402).
pub mod emcy_code {
    /// Error reset or no error: sent when all error causes are gone.
    pub const NO_ERROR: u16 = 0x0000;
    pub const GENERIC: u16 = 0x1000;
    pub const OVER_CURRENT: u16 = 0x2310;
    pub const DC_LINK_OVER_VOLTAGE: u16 = 0x3210;
    pub const DRIVE_TEMPERATURE: u16 = 0x4310;
    pub const HARDWARE: u16 = 0x5000;
    pub const ENCODER: u16 = 0x7305;
    /// Life guard or heartbeat consumer error.
    pub const HEARTBEAT: u16 = 0x8130;
    /// PDO not processed due to length error.
    pub const PDO_LENGTH: u16 = 0x8210;
    /// RPDO timeout (deadline monitoring, CiA 301 v4.2).
    pub const RPDO_TIMEOUT: u16 = 0x8250;
}

/// Error register (0x1001) bits.
pub mod error_register {
    pub const GENERIC: u8 = 0x01;
    pub const CURRENT: u8 = 0x02;
    pub const VOLTAGE: u8 = 0x04;
    pub const TEMPERATURE: u8 = 0x08;
    pub const COMMUNICATION: u8 = 0x10;
    pub const PROFILE: u8 = 0x20;
    pub const MANUFACTURER: u8 = 0x80;
}

#[cfg(test)]
mod tests {
    use super::interpolation_period;

    #[test]
    fn interpolation_periods() {
        assert_eq!(interpolation_period(2000), Some((2, -3))); // 500 Hz
        assert_eq!(interpolation_period(4000), Some((4, -3))); // 250 Hz
        assert_eq!(interpolation_period(1000), Some((1, -3)));
        assert_eq!(interpolation_period(2500), Some((25, -4))); // 400 Hz
        assert_eq!(interpolation_period(125), Some((125, -6))); // 8 kHz
        assert_eq!(interpolation_period(255_000), Some((255, -3)));
        assert_eq!(interpolation_period(300_000), Some((30, -2)));
        assert_eq!(interpolation_period(3003), None); // 333 Hz
        assert_eq!(interpolation_period(0), None);
    }
}
