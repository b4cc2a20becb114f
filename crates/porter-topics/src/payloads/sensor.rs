//! `SensorFrame`: everything canio received in one SYNC cycle.

use iceoryx2::prelude::ZeroCopySend;

use crate::{Header, impl_payload};

/// Feedback of one CiA 402 drive in one SYNC cycle, in SI units at the joint (after the gear
/// ratio and the encoder scaling configured for the drive).
///
/// Layout: 32 bytes, align 8.
#[derive(
    Debug, Clone, Copy, PartialEq, Default, ZeroCopySend, serde::Serialize, serde::Deserialize,
)]
#[repr(C)]
#[type_name("porter::DriveFeedback::v1")]
pub struct DriveFeedback {
    /// Joint position, rad.
    pub position: f64,
    /// Joint velocity, rad/s.
    pub velocity: f64,
    /// Measured joint torque, N·m.
    pub torque: f64,
    /// CiA 402 statusword (0x6041) as received.
    pub statusword: u16,
    /// Zero.
    #[serde(skip)]
    pub _reserved: [u8; 6],
}

/// IMU reading of one SYNC cycle, in the IMU's body frame (x forward, y left, z up).
///
/// Layout: 48 bytes, align 8.
#[derive(
    Debug, Clone, Copy, PartialEq, Default, ZeroCopySend, serde::Serialize, serde::Deserialize,
)]
#[repr(C)]
#[type_name("porter::ImuFeedback::v1")]
pub struct ImuFeedback {
    /// Angular rate [x, y, z], rad/s (from the IMU's TPDO1).
    pub angular_rate: [f64; 3],
    /// Specific force / acceleration [x, y, z], m/s² (from the IMU's TPDO2).
    pub acceleration: [f64; 3],
}

/// The drives a `SensorFrame` carries, in the order of its fields and of the missing-PDO bits.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Drive {
    /// Left wheel drive (default CAN node id 1).
    WheelLeft,
    /// Right wheel drive (default node id 2).
    WheelRight,
    /// Posture (roll) actuator drive (default node id 3).
    Posture,
}

impl Drive {
    /// All drives in field order.
    pub const ALL: [Drive; 3] = [Drive::WheelLeft, Drive::WheelRight, Drive::Posture];

    /// Short name for logs and tables.
    pub const fn name(self) -> &'static str {
        match self {
            Drive::WheelLeft => "wheel_left",
            Drive::WheelRight => "wheel_right",
            Drive::Posture => "posture",
        }
    }
}

/// Bits of [`SensorFrame::missing`]: one per PDO canio expects every SYNC cycle. A set bit means
/// that PDO did not arrive (or did not decode) before the cycle closed; the matching fields hold
/// the last value received before.
///
/// What each PDO carries is the PDO mapping canio writes at boot (documented with the CAN frame
/// catalogue); this crate only names the slots.
pub mod missing {
    /// Left wheel drive TPDO1.
    pub const WHEEL_LEFT_TPDO1: u32 = 1 << 0;
    /// Left wheel drive TPDO2.
    pub const WHEEL_LEFT_TPDO2: u32 = 1 << 1;
    /// Right wheel drive TPDO1.
    pub const WHEEL_RIGHT_TPDO1: u32 = 1 << 2;
    /// Right wheel drive TPDO2.
    pub const WHEEL_RIGHT_TPDO2: u32 = 1 << 3;
    /// Posture drive TPDO1.
    pub const POSTURE_TPDO1: u32 = 1 << 4;
    /// Posture drive TPDO2.
    pub const POSTURE_TPDO2: u32 = 1 << 5;
    /// IMU TPDO1 (angular rate).
    pub const IMU_TPDO1_RATE: u32 = 1 << 6;
    /// IMU TPDO2 (acceleration).
    pub const IMU_TPDO2_ACCEL: u32 = 1 << 7;
    /// Every expected PDO.
    pub const ALL: u32 = 0xff;

    /// The TPDO1 bit of a drive.
    pub const fn tpdo1(drive: super::Drive) -> u32 {
        match drive {
            super::Drive::WheelLeft => WHEEL_LEFT_TPDO1,
            super::Drive::WheelRight => WHEEL_RIGHT_TPDO1,
            super::Drive::Posture => POSTURE_TPDO1,
        }
    }

    /// The TPDO2 bit of a drive.
    pub const fn tpdo2(drive: super::Drive) -> u32 {
        match drive {
            super::Drive::WheelLeft => WHEEL_LEFT_TPDO2,
            super::Drive::WheelRight => WHEEL_RIGHT_TPDO2,
            super::Drive::Posture => POSTURE_TPDO2,
        }
    }

    /// Name of each bit, index = bit number.
    pub const NAMES: [&str; 8] = [
        "wheel_left.tpdo1",
        "wheel_left.tpdo2",
        "wheel_right.tpdo1",
        "wheel_right.tpdo2",
        "posture.tpdo1",
        "posture.tpdo2",
        "imu.tpdo1_rate",
        "imu.tpdo2_accel",
    ];
}

/// Everything canio received in one SYNC cycle. Published once per SYNC, at the control rate.
///
/// `header.valid` = 1 iff every expected PDO arrived (`missing == 0`) and the bus is operational;
/// with `valid` = 0 the fields whose bits are clear in `missing` are still fresh.
///
/// Layout: 192 bytes, align 8.
#[derive(
    Debug, Clone, Copy, PartialEq, Default, ZeroCopySend, serde::Serialize, serde::Deserialize,
)]
#[repr(C)]
#[type_name("porter::SensorFrame::v1")]
pub struct SensorFrame {
    /// Stamp = when canio closed the cycle and published.
    pub header: Header,
    /// Count of SYNCs canio has sent since it started (not the 8-bit CANopen SYNC counter).
    pub sync_counter: u64,
    /// `CLOCK_MONOTONIC` when this cycle's SYNC was written to the bus, ns.
    pub sync_stamp_ns: u64,
    /// Left wheel drive.
    pub wheel_left: DriveFeedback,
    /// Right wheel drive.
    pub wheel_right: DriveFeedback,
    /// Posture (roll) actuator drive.
    pub posture: DriveFeedback,
    /// IMU.
    pub imu: ImuFeedback,
    /// Bitmask of expected PDOs that did not arrive this cycle, see [`missing`].
    pub missing: u32,
    /// Zero.
    #[serde(skip)]
    pub _reserved: [u8; 4],
}
impl_payload!(SensorFrame, "porter::SensorFrame::v1");

impl SensorFrame {
    /// The feedback of one drive.
    pub const fn drive(&self, drive: Drive) -> &DriveFeedback {
        match drive {
            Drive::WheelLeft => &self.wheel_left,
            Drive::WheelRight => &self.wheel_right,
            Drive::Posture => &self.posture,
        }
    }

    /// The feedback of one drive, mutable.
    pub fn drive_mut(&mut self, drive: Drive) -> &mut DriveFeedback {
        match drive {
            Drive::WheelLeft => &mut self.wheel_left,
            Drive::WheelRight => &mut self.wheel_right,
            Drive::Posture => &mut self.posture,
        }
    }

    /// True when every expected PDO arrived this cycle.
    pub const fn complete(&self) -> bool {
        self.missing & missing::ALL == 0
    }

    /// True when both PDOs of `drive` arrived this cycle.
    pub const fn drive_complete(&self, drive: Drive) -> bool {
        self.missing & (missing::tpdo1(drive) | missing::tpdo2(drive)) == 0
    }

    /// True when both IMU PDOs arrived this cycle.
    pub const fn imu_complete(&self) -> bool {
        self.missing & (missing::IMU_TPDO1_RATE | missing::IMU_TPDO2_ACCEL) == 0
    }

    /// Names of the PDOs missing this cycle (for logs; allocation-free iterator).
    pub fn missing_names(&self) -> impl Iterator<Item = &'static str> + '_ {
        (0..8)
            .filter(move |bit| self.missing & (1 << bit) != 0)
            .map(|bit| missing::NAMES[bit])
    }
}
