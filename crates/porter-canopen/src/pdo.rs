//! Process data objects of the catalogue, in raw CANopen units (the mapping is fixed, see
//! [`crate::od`] and docs/can-protocol.md). Conversion to SI is in [`crate::scaling`].
//!
//! All fields little-endian, packed from byte 0 in mapping order, as CiA 301 packs PDOs.

use crate::codec::{DecodeError, FrameKind, check_dlc, wrong};
use crate::frame::{CanFrame, CobKind, NodeId, classify, cob, cob_id};

/// Drive TPDO1, 0x180 + node, DLC 4: statusword 0x6041, torque actual 0x6077 (‰ of rated).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct DriveTpdo1 {
    pub statusword: u16,
    pub torque_actual: i16,
}

/// Drive TPDO2, 0x280 + node, DLC 8: position actual 0x6064 (counts), velocity actual 0x606C
/// (counts/s).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct DriveTpdo2 {
    pub position_actual: i32,
    pub velocity_actual: i32,
}

/// Drive RPDO1, 0x200 + node, DLC 4: controlword 0x6040, target torque 0x6071 (‰ of rated).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct DriveRpdo1 {
    pub controlword: u16,
    pub target_torque: i16,
}

/// IMU TPDO1, 0x180 + node, DLC 6: angular rate x, y, z (0x2100:01..03, raw LSB).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct ImuTpdo1 {
    pub rate: [i16; 3],
}

/// IMU TPDO2, 0x280 + node, DLC 6: acceleration x, y, z (0x2101:01..03, raw LSB).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct ImuTpdo2 {
    pub accel: [i16; 3],
}

pub const DRIVE_TPDO1_DLC: u8 = 4;
pub const DRIVE_TPDO2_DLC: u8 = 8;
pub const DRIVE_RPDO1_DLC: u8 = 4;
pub const IMU_TPDO1_DLC: u8 = 6;
pub const IMU_TPDO2_DLC: u8 = 6;

fn two16(id: u16, a: u16, b: u16) -> CanFrame {
    let (a, b) = (a.to_le_bytes(), b.to_le_bytes());
    CanFrame::from_parts(id, 4, [a[0], a[1], b[0], b[1], 0, 0, 0, 0])
}

fn three16(id: u16, v: [i16; 3]) -> CanFrame {
    let [x, y, z] = v.map(i16::to_le_bytes);
    CanFrame::from_parts(id, 6, [x[0], x[1], y[0], y[1], z[0], z[1], 0, 0])
}

fn u16_at(d: &[u8; 8], i: usize) -> u16 {
    u16::from_le_bytes([d[i], d[i + 1]])
}

fn i16_at(d: &[u8; 8], i: usize) -> i16 {
    i16::from_le_bytes([d[i], d[i + 1]])
}

fn i32_at(d: &[u8; 8], i: usize) -> i32 {
    i32::from_le_bytes([d[i], d[i + 1], d[i + 2], d[i + 3]])
}

pub fn encode_drive_tpdo1(node: NodeId, p: &DriveTpdo1) -> CanFrame {
    two16(
        cob_id(cob::TPDO1, node),
        p.statusword,
        p.torque_actual as u16,
    )
}

pub fn encode_drive_tpdo2(node: NodeId, p: &DriveTpdo2) -> CanFrame {
    let (a, b) = (
        p.position_actual.to_le_bytes(),
        p.velocity_actual.to_le_bytes(),
    );
    CanFrame::from_parts(
        cob_id(cob::TPDO2, node),
        8,
        [a[0], a[1], a[2], a[3], b[0], b[1], b[2], b[3]],
    )
}

pub fn encode_drive_rpdo1(node: NodeId, p: &DriveRpdo1) -> CanFrame {
    two16(
        cob_id(cob::RPDO1, node),
        p.controlword,
        p.target_torque as u16,
    )
}

pub fn encode_imu_tpdo1(node: NodeId, p: &ImuTpdo1) -> CanFrame {
    three16(cob_id(cob::TPDO1, node), p.rate)
}

pub fn encode_imu_tpdo2(node: NodeId, p: &ImuTpdo2) -> CanFrame {
    three16(cob_id(cob::TPDO2, node), p.accel)
}

fn expect(f: &CanFrame, n: u8, kind: FrameKind, tx: bool, dlc: u8) -> Result<NodeId, DecodeError> {
    let node = match (classify(f.id()), tx) {
        (CobKind::Tpdo(m, node), true) | (CobKind::Rpdo(m, node), false) if m == n => node,
        _ => return Err(wrong(f, kind)),
    };
    check_dlc(f, kind, dlc)?;
    Ok(node)
}

pub fn decode_drive_tpdo1(f: &CanFrame) -> Result<(NodeId, DriveTpdo1), DecodeError> {
    let node = expect(f, 1, FrameKind::DriveTpdo1, true, DRIVE_TPDO1_DLC)?;
    let d = f.raw_data();
    Ok((
        node,
        DriveTpdo1 {
            statusword: u16_at(d, 0),
            torque_actual: i16_at(d, 2),
        },
    ))
}

pub fn decode_drive_tpdo2(f: &CanFrame) -> Result<(NodeId, DriveTpdo2), DecodeError> {
    let node = expect(f, 2, FrameKind::DriveTpdo2, true, DRIVE_TPDO2_DLC)?;
    let d = f.raw_data();
    Ok((
        node,
        DriveTpdo2 {
            position_actual: i32_at(d, 0),
            velocity_actual: i32_at(d, 4),
        },
    ))
}

pub fn decode_drive_rpdo1(f: &CanFrame) -> Result<(NodeId, DriveRpdo1), DecodeError> {
    let node = expect(f, 1, FrameKind::DriveRpdo1, false, DRIVE_RPDO1_DLC)?;
    let d = f.raw_data();
    Ok((
        node,
        DriveRpdo1 {
            controlword: u16_at(d, 0),
            target_torque: i16_at(d, 2),
        },
    ))
}

pub fn decode_imu_tpdo1(f: &CanFrame) -> Result<(NodeId, ImuTpdo1), DecodeError> {
    let node = expect(f, 1, FrameKind::ImuTpdo1, true, IMU_TPDO1_DLC)?;
    let d = f.raw_data();
    Ok((
        node,
        ImuTpdo1 {
            rate: [i16_at(d, 0), i16_at(d, 2), i16_at(d, 4)],
        },
    ))
}

pub fn decode_imu_tpdo2(f: &CanFrame) -> Result<(NodeId, ImuTpdo2), DecodeError> {
    let node = expect(f, 2, FrameKind::ImuTpdo2, true, IMU_TPDO2_DLC)?;
    let d = f.raw_data();
    Ok((
        node,
        ImuTpdo2 {
            accel: [i16_at(d, 0), i16_at(d, 2), i16_at(d, 4)],
        },
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn n(x: u8) -> NodeId {
        NodeId::new(x).unwrap()
    }

    #[test]
    fn drive_pdo_bytes() {
        // Operation enabled (0x0637), torque actual 1000 ‰ = 0x03E8.
        let p = DriveTpdo1 {
            statusword: 0x0637,
            torque_actual: 1000,
        };
        let f = encode_drive_tpdo1(n(1), &p);
        assert_eq!((f.id(), f.data()), (0x181, &[0x37, 0x06, 0xE8, 0x03][..]));
        assert_eq!(decode_drive_tpdo1(&f), Ok((n(1), p)));

        let p = DriveTpdo2 {
            position_actual: -2,
            velocity_actual: 0x0102_0304,
        };
        let f = encode_drive_tpdo2(n(2), &p);
        assert_eq!(
            (f.id(), f.data()),
            (0x282, &[0xFE, 0xFF, 0xFF, 0xFF, 0x04, 0x03, 0x02, 0x01][..])
        );
        assert_eq!(decode_drive_tpdo2(&f), Ok((n(2), p)));

        let p = DriveRpdo1 {
            controlword: 0x000F,
            target_torque: -500,
        };
        let f = encode_drive_rpdo1(n(3), &p);
        assert_eq!((f.id(), f.data()), (0x203, &[0x0F, 0x00, 0x0C, 0xFE][..]));
        assert_eq!(decode_drive_rpdo1(&f), Ok((n(3), p)));
    }

    #[test]
    fn imu_pdo_bytes() {
        let p = ImuTpdo1 {
            rate: [1, -1, 0x1234],
        };
        let f = encode_imu_tpdo1(n(4), &p);
        assert_eq!(
            (f.id(), f.data()),
            (0x184, &[0x01, 0x00, 0xFF, 0xFF, 0x34, 0x12][..])
        );
        assert_eq!(decode_imu_tpdo1(&f), Ok((n(4), p)));
        let p = ImuTpdo2 {
            accel: [0, 4905, -32768],
        };
        let f = encode_imu_tpdo2(n(4), &p);
        assert_eq!(
            (f.id(), f.data()),
            (0x284, &[0x00, 0x00, 0x29, 0x13, 0x00, 0x80][..])
        );
        assert_eq!(decode_imu_tpdo2(&f), Ok((n(4), p)));
    }

    #[test]
    fn pdo_errors() {
        let f = CanFrame::new(0x181, &[0; 5]).unwrap();
        assert!(matches!(
            decode_drive_tpdo1(&f),
            Err(DecodeError::WrongDlc {
                expected: 4,
                got: 5,
                ..
            })
        ));
        let f = CanFrame::new(0x201, &[0; 4]).unwrap();
        assert!(matches!(
            decode_drive_tpdo1(&f),
            Err(DecodeError::WrongFunction { .. })
        ));
        let f = CanFrame::new(0x181, &[0; 4]).unwrap();
        assert!(matches!(
            decode_drive_rpdo1(&f),
            Err(DecodeError::WrongFunction { .. })
        ));
    }
}
