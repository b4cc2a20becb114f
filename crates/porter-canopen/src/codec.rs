//! Codecs for the CiA 301 services of the catalogue: NMT, SYNC, heartbeat/boot-up, EMCY, and
//! the typed decode of any frame ([`decode_message`]). SDO and PDO codecs live in
//! [`crate::sdo`] and [`crate::pdo`].
//!
//! Every `decode_*` checks the function code and the DLC before reading a byte, so no input
//! can make it panic; a frame that does not fit is a [`DecodeError`] naming the COB-ID.

use core::fmt;

use crate::frame::{CanFrame, CobKind, NodeId, classify, cob, cob_id};
use crate::pdo::{self, DriveRpdo1, DriveTpdo1, DriveTpdo2, ImuTpdo1, ImuTpdo2};
use crate::scaling::{NodeKind, ProtocolParams};
use crate::sdo::{self, SdoRequest, SdoResponse};

/// Which frame of the catalogue a decoder expected; used in error messages.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FrameKind {
    Nmt,
    Sync,
    Heartbeat,
    Emcy,
    SdoRequest,
    SdoResponse,
    DriveTpdo1,
    DriveTpdo2,
    DriveRpdo1,
    ImuTpdo1,
    ImuTpdo2,
}

impl fmt::Display for FrameKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Self::Nmt => "NMT",
            Self::Sync => "SYNC",
            Self::Heartbeat => "heartbeat",
            Self::Emcy => "EMCY",
            Self::SdoRequest => "SDO request",
            Self::SdoResponse => "SDO response",
            Self::DriveTpdo1 => "drive TPDO1",
            Self::DriveTpdo2 => "drive TPDO2",
            Self::DriveRpdo1 => "drive RPDO1",
            Self::ImuTpdo1 => "IMU TPDO1",
            Self::ImuTpdo2 => "IMU TPDO2",
        })
    }
}

/// Why a frame could not be decoded. Each variant carries the COB-ID (and node, object
/// address where there is one) so a counter's log line says where the garbage came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum DecodeError {
    #[error("{kind} (COB-ID {cob_id:#05x}): DLC {got}, expected {expected}")]
    WrongDlc {
        kind: FrameKind,
        cob_id: u16,
        expected: u8,
        got: u8,
    },
    #[error("COB-ID {cob_id:#05x} is not a {expected} frame")]
    WrongFunction { cob_id: u16, expected: FrameKind },
    #[error("COB-ID {cob_id:#05x}: not in the catalogue (no known node sends it)")]
    UnknownId { cob_id: u16 },
    #[error("COB-ID {cob_id:#05x}: node {node} is known but this function is not in its catalogue")]
    UnexpectedFunction { cob_id: u16, node: NodeId },
    #[error("NMT (COB-ID 0x000): unknown command specifier {cs:#04x} (node byte {node})")]
    BadNmtCommand { cs: u8, node: u8 },
    #[error("NMT (COB-ID 0x000): node byte {node} outside 0..=127")]
    BadNmtNode { node: u8 },
    #[error("heartbeat (COB-ID {cob_id:#05x}, node {node}): unknown NMT state byte {state:#04x}")]
    BadNmtState {
        cob_id: u16,
        node: NodeId,
        state: u8,
    },
    #[error(
        "SDO (COB-ID {cob_id:#05x}, node {node}): command specifier byte {cs:#04x} not supported"
    )]
    BadSdoCommand { cob_id: u16, node: NodeId, cs: u8 },
}

pub(crate) fn check_dlc(f: &CanFrame, kind: FrameKind, expected: u8) -> Result<(), DecodeError> {
    if f.len() == expected {
        Ok(())
    } else {
        Err(DecodeError::WrongDlc {
            kind,
            cob_id: f.id(),
            expected,
            got: f.len(),
        })
    }
}

pub(crate) fn wrong(f: &CanFrame, expected: FrameKind) -> DecodeError {
    DecodeError::WrongFunction {
        cob_id: f.id(),
        expected,
    }
}

// ---------------------------------------------------------------------------------------------
// NMT

/// NMT command specifiers (CiA 301 §7.2.8.3.1).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum NmtCommand {
    Start = 0x01,
    Stop = 0x02,
    EnterPreOperational = 0x80,
    ResetNode = 0x81,
    ResetCommunication = 0x82,
}

impl NmtCommand {
    pub const fn from_byte(b: u8) -> Option<Self> {
        Some(match b {
            0x01 => Self::Start,
            0x02 => Self::Stop,
            0x80 => Self::EnterPreOperational,
            0x81 => Self::ResetNode,
            0x82 => Self::ResetCommunication,
            _ => return None,
        })
    }
}

/// One NMT frame: a command to one node or to all (`target == None`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Nmt {
    pub command: NmtCommand,
    pub target: Option<NodeId>,
}

impl Nmt {
    /// Does this command address `node`?
    pub fn addresses(&self, node: NodeId) -> bool {
        self.target.is_none_or(|t| t == node)
    }
}

/// `000#cs nn`, DLC 2.
pub fn encode_nmt(command: NmtCommand, target: Option<NodeId>) -> CanFrame {
    let node = target.map_or(0, NodeId::get);
    CanFrame::from_parts(cob::NMT, 2, [command as u8, node, 0, 0, 0, 0, 0, 0])
}

pub fn decode_nmt(f: &CanFrame) -> Result<Nmt, DecodeError> {
    if f.id() != cob::NMT {
        return Err(wrong(f, FrameKind::Nmt));
    }
    check_dlc(f, FrameKind::Nmt, 2)?;
    let d = f.raw_data();
    let command = NmtCommand::from_byte(d[0]).ok_or(DecodeError::BadNmtCommand {
        cs: d[0],
        node: d[1],
    })?;
    let target = match d[1] {
        0 => None,
        n => Some(NodeId::new(n).ok_or(DecodeError::BadNmtNode { node: n })?),
    };
    Ok(Nmt { command, target })
}

// ---------------------------------------------------------------------------------------------
// SYNC

/// `080#`, DLC 0: no counter (0x1019 = 0), as the catalogue specifies.
pub fn encode_sync() -> CanFrame {
    CanFrame::from_parts(cob::SYNC, 0, [0; 8])
}

/// A SYNC with a counter byte is refused: the catalogue configures none, so DLC 1 means a
/// second SYNC producer on the bus.
pub fn decode_sync(f: &CanFrame) -> Result<(), DecodeError> {
    if f.id() != cob::SYNC {
        return Err(wrong(f, FrameKind::Sync));
    }
    check_dlc(f, FrameKind::Sync, 0)
}

// ---------------------------------------------------------------------------------------------
// Heartbeat / boot-up

/// NMT states as a heartbeat reports them (CiA 301 §7.2.8.3.2.1).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum NmtState {
    /// The boot-up message (sent once on entering pre-operational after initialisation).
    BootUp = 0x00,
    Stopped = 0x04,
    Operational = 0x05,
    PreOperational = 0x7F,
}

impl NmtState {
    pub const fn from_byte(b: u8) -> Option<Self> {
        Some(match b {
            0x00 => Self::BootUp,
            0x04 => Self::Stopped,
            0x05 => Self::Operational,
            0x7F => Self::PreOperational,
            _ => return None,
        })
    }
}

/// `7nn#ss`, DLC 1.
pub fn encode_heartbeat(node: NodeId, state: NmtState) -> CanFrame {
    CanFrame::from_parts(
        cob_id(cob::HEARTBEAT, node),
        1,
        [state as u8, 0, 0, 0, 0, 0, 0, 0],
    )
}

/// Boot-up is a heartbeat frame with state 0x00.
pub fn encode_bootup(node: NodeId) -> CanFrame {
    encode_heartbeat(node, NmtState::BootUp)
}

/// Bit 7 (the node-guarding toggle) must be 0 in a heartbeat; a set bit is refused.
pub fn decode_heartbeat(f: &CanFrame) -> Result<(NodeId, NmtState), DecodeError> {
    let CobKind::Heartbeat(node) = classify(f.id()) else {
        return Err(wrong(f, FrameKind::Heartbeat));
    };
    check_dlc(f, FrameKind::Heartbeat, 1)?;
    let b = f.raw_data()[0];
    let state = NmtState::from_byte(b).ok_or(DecodeError::BadNmtState {
        cob_id: f.id(),
        node,
        state: b,
    })?;
    Ok((node, state))
}

// ---------------------------------------------------------------------------------------------
// EMCY

/// An emergency message: error code (CiA 301/402 table), error register (0x1001), and five
/// manufacturer-specific bytes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Emcy {
    pub code: u16,
    pub register: u8,
    pub vendor: [u8; 5],
}

impl Emcy {
    /// Code 0x0000 announces "error reset / no error".
    pub const fn is_reset(&self) -> bool {
        self.code == 0
    }
}

/// `08n#cccc rr vvvvvvvvvv`, DLC 8.
pub fn encode_emcy(node: NodeId, e: &Emcy) -> CanFrame {
    let c = e.code.to_le_bytes();
    let v = e.vendor;
    CanFrame::from_parts(
        cob_id(cob::EMCY, node),
        8,
        [c[0], c[1], e.register, v[0], v[1], v[2], v[3], v[4]],
    )
}

pub fn decode_emcy(f: &CanFrame) -> Result<(NodeId, Emcy), DecodeError> {
    let CobKind::Emcy(node) = classify(f.id()) else {
        return Err(wrong(f, FrameKind::Emcy));
    };
    check_dlc(f, FrameKind::Emcy, 8)?;
    let d = f.raw_data();
    Ok((
        node,
        Emcy {
            code: u16::from_le_bytes([d[0], d[1]]),
            register: d[2],
            vendor: [d[3], d[4], d[5], d[6], d[7]],
        },
    ))
}

// ---------------------------------------------------------------------------------------------
// Any frame

/// A decoded frame of the catalogue.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Message {
    Nmt(Nmt),
    Sync,
    Heartbeat { node: NodeId, state: NmtState },
    Emcy { node: NodeId, emcy: Emcy },
    SdoRequest { node: NodeId, req: SdoRequest },
    SdoResponse { node: NodeId, resp: SdoResponse },
    DriveTpdo1 { node: NodeId, pdo: DriveTpdo1 },
    DriveTpdo2 { node: NodeId, pdo: DriveTpdo2 },
    DriveRpdo1 { node: NodeId, pdo: DriveRpdo1 },
    ImuTpdo1 { node: NodeId, pdo: ImuTpdo1 },
    ImuTpdo2 { node: NodeId, pdo: ImuTpdo2 },
}

/// Decodes any frame against the catalogue: the node roles of `params` decide what a PDO id
/// carries (0x184 is the IMU's rates by default, 0x181 a drive's statusword).
///
/// Unknown nodes give [`DecodeError::UnknownId`]; a known node with a function outside its
/// catalogue gives [`DecodeError::UnexpectedFunction`]; a wrong DLC or bad content from a
/// known node gives the specific error.
pub fn decode_message(f: &CanFrame, params: &ProtocolParams) -> Result<Message, DecodeError> {
    let unknown = DecodeError::UnknownId { cob_id: f.id() };
    match classify(f.id()) {
        CobKind::Nmt => decode_nmt(f).map(Message::Nmt),
        CobKind::Sync => decode_sync(f).map(|()| Message::Sync),
        CobKind::Time | CobKind::Other => Err(unknown),
        CobKind::Heartbeat(node) => {
            params.kind_of(node).ok_or(unknown)?;
            decode_heartbeat(f).map(|(node, state)| Message::Heartbeat { node, state })
        }
        CobKind::Emcy(node) => match params.kind_of(node) {
            None => Err(unknown),
            Some(NodeKind::Master) => Err(DecodeError::UnexpectedFunction {
                cob_id: f.id(),
                node,
            }),
            Some(_) => decode_emcy(f).map(|(node, emcy)| Message::Emcy { node, emcy }),
        },
        CobKind::SdoRx(node) => match params.kind_of(node) {
            None => Err(unknown),
            Some(NodeKind::Master) => Err(DecodeError::UnexpectedFunction {
                cob_id: f.id(),
                node,
            }),
            Some(_) => {
                sdo::decode_sdo_request(f).map(|(node, req)| Message::SdoRequest { node, req })
            }
        },
        CobKind::SdoTx(node) => match params.kind_of(node) {
            None => Err(unknown),
            Some(NodeKind::Master) => Err(DecodeError::UnexpectedFunction {
                cob_id: f.id(),
                node,
            }),
            Some(_) => {
                sdo::decode_sdo_response(f).map(|(node, resp)| Message::SdoResponse { node, resp })
            }
        },
        CobKind::Tpdo(n, node) | CobKind::Rpdo(n, node) => {
            let kind = params.kind_of(node).ok_or(unknown)?;
            let tx = matches!(classify(f.id()), CobKind::Tpdo(..));
            let bad = DecodeError::UnexpectedFunction {
                cob_id: f.id(),
                node,
            };
            match (kind, tx, n) {
                (NodeKind::Drive(_), true, 1) => {
                    pdo::decode_drive_tpdo1(f).map(|(node, pdo)| Message::DriveTpdo1 { node, pdo })
                }
                (NodeKind::Drive(_), true, 2) => {
                    pdo::decode_drive_tpdo2(f).map(|(node, pdo)| Message::DriveTpdo2 { node, pdo })
                }
                (NodeKind::Drive(_), false, 1) => {
                    pdo::decode_drive_rpdo1(f).map(|(node, pdo)| Message::DriveRpdo1 { node, pdo })
                }
                (NodeKind::Imu, true, 1) => {
                    pdo::decode_imu_tpdo1(f).map(|(node, pdo)| Message::ImuTpdo1 { node, pdo })
                }
                (NodeKind::Imu, true, 2) => {
                    pdo::decode_imu_tpdo2(f).map(|(node, pdo)| Message::ImuTpdo2 { node, pdo })
                }
                _ => Err(bad),
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn n(x: u8) -> NodeId {
        NodeId::new(x).unwrap()
    }

    #[test]
    fn nmt_bytes() {
        let f = encode_nmt(NmtCommand::Start, Some(n(3)));
        assert_eq!((f.id(), f.data()), (0x000, &[0x01, 0x03][..]));
        assert_eq!(
            decode_nmt(&f),
            Ok(Nmt {
                command: NmtCommand::Start,
                target: Some(n(3))
            })
        );
        let f = encode_nmt(NmtCommand::ResetCommunication, None);
        assert_eq!(f.data(), &[0x82, 0x00]);
        assert_eq!(decode_nmt(&f).unwrap().target, None);
        for cs in [0x01, 0x02, 0x80, 0x81, 0x82] {
            let c = NmtCommand::from_byte(cs).unwrap();
            assert_eq!(decode_nmt(&encode_nmt(c, Some(n(127)))).unwrap().command, c);
        }
        let bad = CanFrame::new(0, &[0x03, 0x01]).unwrap();
        assert_eq!(
            decode_nmt(&bad),
            Err(DecodeError::BadNmtCommand { cs: 3, node: 1 })
        );
        let bad = CanFrame::new(0, &[0x01, 0x80]).unwrap();
        assert_eq!(
            decode_nmt(&bad),
            Err(DecodeError::BadNmtNode { node: 0x80 })
        );
        let bad = CanFrame::new(0, &[0x01]).unwrap();
        assert!(matches!(
            decode_nmt(&bad),
            Err(DecodeError::WrongDlc {
                expected: 2,
                got: 1,
                ..
            })
        ));
    }

    #[test]
    fn sync_bytes() {
        let f = encode_sync();
        assert_eq!((f.id(), f.len()), (0x080, 0));
        assert_eq!(decode_sync(&f), Ok(()));
        let with_counter = CanFrame::new(0x080, &[1]).unwrap();
        assert!(matches!(
            decode_sync(&with_counter),
            Err(DecodeError::WrongDlc { .. })
        ));
    }

    #[test]
    fn heartbeat_bytes() {
        let f = encode_heartbeat(n(1), NmtState::Operational);
        assert_eq!((f.id(), f.data()), (0x701, &[0x05][..]));
        assert_eq!(decode_heartbeat(&f), Ok((n(1), NmtState::Operational)));
        let f = encode_bootup(n(4));
        assert_eq!((f.id(), f.data()), (0x704, &[0x00][..]));
        assert_eq!(
            encode_heartbeat(n(2), NmtState::PreOperational).data(),
            &[0x7F]
        );
        assert_eq!(encode_heartbeat(n(2), NmtState::Stopped).data(), &[0x04]);
        let toggled = CanFrame::new(0x701, &[0x85]).unwrap();
        assert!(matches!(
            decode_heartbeat(&toggled),
            Err(DecodeError::BadNmtState { state: 0x85, .. })
        ));
    }

    #[test]
    fn emcy_bytes() {
        let e = Emcy {
            code: 0x8130,
            register: 0x11,
            vendor: [1, 2, 3, 4, 5],
        };
        let f = encode_emcy(n(2), &e);
        assert_eq!(f.id(), 0x082);
        assert_eq!(f.data(), &[0x30, 0x81, 0x11, 1, 2, 3, 4, 5]);
        assert_eq!(decode_emcy(&f), Ok((n(2), e)));
        assert!(!e.is_reset());
        // 0x080 is SYNC, never EMCY.
        assert!(decode_emcy(&encode_sync()).is_err());
    }

    #[test]
    fn decode_message_uses_roles() {
        let p = ProtocolParams::default();
        let imu = CanFrame::new(0x184, &[1, 0, 2, 0, 3, 0]).unwrap();
        assert!(matches!(
            decode_message(&imu, &p),
            Ok(Message::ImuTpdo1 { .. })
        ));
        let drive = CanFrame::new(0x181, &[0x37, 0, 0, 0]).unwrap();
        assert!(matches!(
            decode_message(&drive, &p),
            Ok(Message::DriveTpdo1 { .. })
        ));
        let stranger = CanFrame::new(0x185, &[0; 4]).unwrap();
        assert_eq!(
            decode_message(&stranger, &p),
            Err(DecodeError::UnknownId { cob_id: 0x185 })
        );
        let tpdo3 = CanFrame::new(0x381, &[0; 4]).unwrap();
        assert!(matches!(
            decode_message(&tpdo3, &p),
            Err(DecodeError::UnexpectedFunction { .. })
        ));
        let imu_rpdo = CanFrame::new(0x204, &[0; 4]).unwrap();
        assert!(matches!(
            decode_message(&imu_rpdo, &p),
            Err(DecodeError::UnexpectedFunction { .. })
        ));
        let short = CanFrame::new(0x281, &[0; 7]).unwrap();
        assert!(matches!(
            decode_message(&short, &p),
            Err(DecodeError::WrongDlc {
                expected: 8,
                got: 7,
                ..
            })
        ));
    }
}
