//! Expedited SDO (CiA 301 §7.2.4): download (write) and upload (read) of up to 4 bytes,
//! and abort. Segmented and block transfers are out of the subset: every object the
//! protocol touches fits in 4 bytes.
//!
//! Requests travel client → server on 0x600 + node, responses server → client on
//! 0x580 + node, always with DLC 8.

use core::fmt;

use crate::codec::{DecodeError, FrameKind, check_dlc, wrong};
use crate::frame::{CanFrame, CobKind, NodeId, classify, cob, cob_id};
use crate::od::ObjAddr;

/// 1..=4 data bytes of an expedited transfer, little-endian as CANopen stores them.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SdoData {
    len: u8,
    bytes: [u8; 4],
}

impl SdoData {
    /// `len` is clamped to 1..=4; bytes beyond it are zeroed.
    pub fn new(bytes: &[u8]) -> Self {
        let len = bytes.len().clamp(1, 4);
        let mut b = [0u8; 4];
        let n = bytes.len().min(4);
        b[..n].copy_from_slice(&bytes[..n]);
        Self {
            len: len as u8,
            bytes: b,
        }
    }
    pub const fn u8(v: u8) -> Self {
        Self {
            len: 1,
            bytes: [v, 0, 0, 0],
        }
    }
    pub const fn i8(v: i8) -> Self {
        Self::u8(v as u8)
    }
    pub const fn u16(v: u16) -> Self {
        let b = v.to_le_bytes();
        Self {
            len: 2,
            bytes: [b[0], b[1], 0, 0],
        }
    }
    pub const fn i16(v: i16) -> Self {
        Self::u16(v as u16)
    }
    pub const fn u32(v: u32) -> Self {
        Self {
            len: 4,
            bytes: v.to_le_bytes(),
        }
    }
    pub const fn i32(v: i32) -> Self {
        Self::u32(v as u32)
    }
    /// Number of meaningful bytes (1..=4).
    pub const fn len(&self) -> u8 {
        self.len
    }
    /// Never true: an expedited transfer carries at least one byte.
    pub const fn is_empty(&self) -> bool {
        false
    }
    pub fn bytes(&self) -> &[u8] {
        &self.bytes[..usize::from(self.len)]
    }
    /// The value zero-extended to u32.
    pub const fn as_u32(&self) -> u32 {
        u32::from_le_bytes(self.bytes)
    }
    /// The value sign-extended from its length.
    pub const fn as_i32(&self) -> i32 {
        let shift = 32 - 8 * self.len as u32;
        ((self.as_u32() << shift) as i32) >> shift
    }
}

/// An SDO abort code (CiA 301 §7.2.4.3.17); the well-known ones are associated constants.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct AbortCode(pub u32);

impl AbortCode {
    pub const TIMEOUT: Self = Self(0x0504_0000);
    pub const BAD_COMMAND: Self = Self(0x0504_0001);
    pub const UNSUPPORTED_ACCESS: Self = Self(0x0601_0000);
    pub const WRITE_ONLY: Self = Self(0x0601_0001);
    pub const READ_ONLY: Self = Self(0x0601_0002);
    pub const NO_OBJECT: Self = Self(0x0602_0000);
    pub const CANNOT_MAP: Self = Self(0x0604_0041);
    pub const MAPPING_LENGTH: Self = Self(0x0604_0042);
    pub const LENGTH_MISMATCH: Self = Self(0x0607_0010);
    pub const NO_SUBINDEX: Self = Self(0x0609_0011);
    pub const VALUE_RANGE: Self = Self(0x0609_0030);
    pub const GENERAL: Self = Self(0x0800_0000);
    pub const DEVICE_STATE: Self = Self(0x0800_0022);

    /// The standard's wording, for logs.
    pub const fn describe(self) -> &'static str {
        match self.0 {
            0x0504_0000 => "SDO protocol timed out",
            0x0504_0001 => "client/server command specifier not valid or unknown",
            0x0601_0000 => "unsupported access to an object",
            0x0601_0001 => "attempt to read a write only object",
            0x0601_0002 => "attempt to write a read only object",
            0x0602_0000 => "object does not exist in the object dictionary",
            0x0604_0041 => "object cannot be mapped to the PDO",
            0x0604_0042 => {
                "the number and length of the objects to be mapped would exceed PDO length"
            }
            0x0607_0010 => "data type does not match, length of service parameter does not match",
            0x0609_0011 => "sub-index does not exist",
            0x0609_0030 => "invalid value for parameter",
            0x0800_0000 => "general error",
            0x0800_0022 => "data cannot be transferred because of the present device state",
            _ => "unknown abort code",
        }
    }
}

impl fmt::Display for AbortCode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{:#010x} ({})", self.0, self.describe())
    }
}

/// Client → server.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SdoRequest {
    /// Initiate download, expedited: write `data` to `addr`.
    Download {
        addr: ObjAddr,
        data: SdoData,
    },
    /// Initiate upload: read `addr`.
    Upload {
        addr: ObjAddr,
    },
    Abort {
        addr: ObjAddr,
        code: AbortCode,
    },
}

/// Server → client.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SdoResponse {
    /// Initiate download response: the write was accepted.
    DownloadAck {
        addr: ObjAddr,
    },
    /// Initiate upload response, expedited.
    Upload {
        addr: ObjAddr,
        data: SdoData,
    },
    Abort {
        addr: ObjAddr,
        code: AbortCode,
    },
}

impl SdoRequest {
    pub const fn addr(&self) -> ObjAddr {
        match *self {
            Self::Download { addr, .. } | Self::Upload { addr } | Self::Abort { addr, .. } => addr,
        }
    }
}

impl SdoResponse {
    pub const fn addr(&self) -> ObjAddr {
        match *self {
            Self::DownloadAck { addr } | Self::Upload { addr, .. } | Self::Abort { addr, .. } => {
                addr
            }
        }
    }
}

fn frame8(id: u16, cs: u8, addr: ObjAddr, payload: [u8; 4]) -> CanFrame {
    let i = addr.index.to_le_bytes();
    CanFrame::from_parts(
        id,
        8,
        [
            cs, i[0], i[1], addr.sub, payload[0], payload[1], payload[2], payload[3],
        ],
    )
}

/// Command byte of an expedited transfer with size indicated: `base | n << 2 | e | s`, where
/// n = number of unused bytes.
const fn expedited_cs(base: u8, len: u8) -> u8 {
    base | ((4 - len) << 2) | 0x03
}

pub fn encode_sdo_request(node: NodeId, req: &SdoRequest) -> CanFrame {
    let id = cob_id(cob::SDO_RX, node);
    match *req {
        SdoRequest::Download { addr, data } => {
            frame8(id, expedited_cs(0x20, data.len), addr, data.bytes)
        }
        SdoRequest::Upload { addr } => frame8(id, 0x40, addr, [0; 4]),
        SdoRequest::Abort { addr, code } => frame8(id, 0x80, addr, code.0.to_le_bytes()),
    }
}

pub fn encode_sdo_response(node: NodeId, resp: &SdoResponse) -> CanFrame {
    let id = cob_id(cob::SDO_TX, node);
    match *resp {
        SdoResponse::DownloadAck { addr } => frame8(id, 0x60, addr, [0; 4]),
        SdoResponse::Upload { addr, data } => {
            frame8(id, expedited_cs(0x40, data.len), addr, data.bytes)
        }
        SdoResponse::Abort { addr, code } => frame8(id, 0x80, addr, code.0.to_le_bytes()),
    }
}

fn parts(f: &CanFrame) -> (u8, ObjAddr, [u8; 4]) {
    let d = f.raw_data();
    (
        d[0],
        ObjAddr::new(u16::from_le_bytes([d[1], d[2]]), d[3]),
        [d[4], d[5], d[6], d[7]],
    )
}

/// The data of an expedited initiate frame; `s = 0` (size not indicated) means 4 bytes.
fn expedited_data(
    f: &CanFrame,
    node: NodeId,
    cs: u8,
    addr: ObjAddr,
    p: [u8; 4],
) -> Result<SdoData, DecodeError> {
    let e = cs & 0x02 != 0;
    let s = cs & 0x01 != 0;
    if !e {
        return Err(DecodeError::SdoNotExpedited {
            cob_id: f.id(),
            node,
            index: addr.index,
            sub: addr.sub,
        });
    }
    let len = if s { 4 - ((cs >> 2) & 0x03) } else { 4 };
    Ok(SdoData::new(&p[..usize::from(len)]))
}

/// Decodes a client → server frame (0x600 + node).
pub fn decode_sdo_request(f: &CanFrame) -> Result<(NodeId, SdoRequest), DecodeError> {
    let CobKind::SdoRx(node) = classify(f.id()) else {
        return Err(wrong(f, FrameKind::SdoRequest));
    };
    check_dlc(f, FrameKind::SdoRequest, 8)?;
    let (cs, addr, p) = parts(f);
    let req = match cs >> 5 {
        1 => SdoRequest::Download {
            addr,
            data: expedited_data(f, node, cs, addr, p)?,
        },
        2 => SdoRequest::Upload { addr },
        4 => SdoRequest::Abort {
            addr,
            code: AbortCode(u32::from_le_bytes(p)),
        },
        _ => {
            return Err(DecodeError::BadSdoCommand {
                cob_id: f.id(),
                node,
                cs,
            });
        }
    };
    Ok((node, req))
}

/// Decodes a server → client frame (0x580 + node).
pub fn decode_sdo_response(f: &CanFrame) -> Result<(NodeId, SdoResponse), DecodeError> {
    let CobKind::SdoTx(node) = classify(f.id()) else {
        return Err(wrong(f, FrameKind::SdoResponse));
    };
    check_dlc(f, FrameKind::SdoResponse, 8)?;
    let (cs, addr, p) = parts(f);
    let resp = match cs >> 5 {
        3 => SdoResponse::DownloadAck { addr },
        2 => SdoResponse::Upload {
            addr,
            data: expedited_data(f, node, cs, addr, p)?,
        },
        4 => SdoResponse::Abort {
            addr,
            code: AbortCode(u32::from_le_bytes(p)),
        },
        _ => {
            return Err(DecodeError::BadSdoCommand {
                cob_id: f.id(),
                node,
                cs,
            });
        }
    };
    Ok((node, resp))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn n(x: u8) -> NodeId {
        NodeId::new(x).unwrap()
    }

    #[test]
    fn download_request_bytes() {
        // 0x6060:00 = 10 (i8): 2F 60 60 00 0A 00 00 00
        let r = SdoRequest::Download {
            addr: ObjAddr::new(0x6060, 0),
            data: SdoData::i8(10),
        };
        let f = encode_sdo_request(n(1), &r);
        assert_eq!(f.id(), 0x601);
        assert_eq!(f.data(), &[0x2F, 0x60, 0x60, 0x00, 0x0A, 0, 0, 0]);
        assert_eq!(decode_sdo_request(&f), Ok((n(1), r)));
        // 0x1017:00 = 50 ms (u16): 2B 17 10 00 32 00 00 00
        let r = SdoRequest::Download {
            addr: ObjAddr::new(0x1017, 0),
            data: SdoData::u16(50),
        };
        assert_eq!(
            encode_sdo_request(n(2), &r).data(),
            &[0x2B, 0x17, 0x10, 0x00, 0x32, 0, 0, 0]
        );
        // 0x1016:01 = 0x007F_0032 (u32): 23 16 10 01 32 00 7F 00
        let r = SdoRequest::Download {
            addr: ObjAddr::new(0x1016, 1),
            data: SdoData::u32(0x007F_0032),
        };
        let f = encode_sdo_request(n(3), &r);
        assert_eq!(f.data(), &[0x23, 0x16, 0x10, 0x01, 0x32, 0x00, 0x7F, 0x00]);
        assert_eq!(decode_sdo_request(&f), Ok((n(3), r)));
        // three bytes: 0x27
        let r = SdoRequest::Download {
            addr: ObjAddr::new(0x2000, 0),
            data: SdoData::new(&[1, 2, 3]),
        };
        assert_eq!(encode_sdo_request(n(3), &r).data()[0], 0x27);
    }

    #[test]
    fn upload_and_abort_bytes() {
        let r = SdoRequest::Upload {
            addr: ObjAddr::new(0x6041, 0),
        };
        let f = encode_sdo_request(n(1), &r);
        assert_eq!(f.data(), &[0x40, 0x41, 0x60, 0, 0, 0, 0, 0]);
        assert_eq!(decode_sdo_request(&f), Ok((n(1), r)));

        let resp = SdoResponse::Upload {
            addr: ObjAddr::new(0x6041, 0),
            data: SdoData::u16(0x0237),
        };
        let f = encode_sdo_response(n(1), &resp);
        assert_eq!(f.id(), 0x581);
        assert_eq!(f.data(), &[0x4B, 0x41, 0x60, 0x00, 0x37, 0x02, 0, 0]);
        assert_eq!(decode_sdo_response(&f), Ok((n(1), resp)));

        let resp = SdoResponse::Upload {
            addr: ObjAddr::new(0x1000, 0),
            data: SdoData::u32(0x0002_0192),
        };
        assert_eq!(
            encode_sdo_response(n(1), &resp).data(),
            &[0x43, 0x00, 0x10, 0x00, 0x92, 0x01, 0x02, 0x00]
        );
        let resp = SdoResponse::Upload {
            addr: ObjAddr::new(0x1001, 0),
            data: SdoData::u8(0x11),
        };
        assert_eq!(encode_sdo_response(n(1), &resp).data()[0], 0x4F);

        let ack = SdoResponse::DownloadAck {
            addr: ObjAddr::new(0x6060, 0),
        };
        let f = encode_sdo_response(n(2), &ack);
        assert_eq!(f.data(), &[0x60, 0x60, 0x60, 0x00, 0, 0, 0, 0]);
        assert_eq!(decode_sdo_response(&f), Ok((n(2), ack)));

        let ab = SdoResponse::Abort {
            addr: ObjAddr::new(0x2345, 7),
            code: AbortCode::NO_OBJECT,
        };
        let f = encode_sdo_response(n(2), &ab);
        assert_eq!(f.data(), &[0x80, 0x45, 0x23, 0x07, 0x00, 0x00, 0x02, 0x06]);
        assert_eq!(decode_sdo_response(&f), Ok((n(2), ab)));
        let ab = SdoRequest::Abort {
            addr: ObjAddr::new(0x1017, 0),
            code: AbortCode::TIMEOUT,
        };
        assert_eq!(
            decode_sdo_request(&encode_sdo_request(n(2), &ab)),
            Ok((n(2), ab))
        );
    }

    #[test]
    fn size_not_indicated_and_segmented() {
        // e = 1, s = 0: four bytes.
        let f = CanFrame::new(0x601, &[0x22, 0x17, 0x10, 0, 1, 2, 3, 4]).unwrap();
        let (_, r) = decode_sdo_request(&f).unwrap();
        assert_eq!(
            r,
            SdoRequest::Download {
                addr: ObjAddr::new(0x1017, 0),
                data: SdoData::new(&[1, 2, 3, 4])
            }
        );
        // e = 0: segmented, refused with the object address.
        let f = CanFrame::new(0x581, &[0x41, 0x08, 0x10, 0, 20, 0, 0, 0]).unwrap();
        assert_eq!(
            decode_sdo_response(&f),
            Err(DecodeError::SdoNotExpedited {
                cob_id: 0x581,
                node: n(1),
                index: 0x1008,
                sub: 0
            })
        );
        // block download (ccs 6) is not part of the subset.
        let f = CanFrame::new(0x601, &[0xC6, 0, 0, 0, 0, 0, 0, 0]).unwrap();
        assert!(matches!(
            decode_sdo_request(&f),
            Err(DecodeError::BadSdoCommand { cs: 0xC6, .. })
        ));
        let f = CanFrame::new(0x601, &[0x40, 0, 0]).unwrap();
        assert!(matches!(
            decode_sdo_request(&f),
            Err(DecodeError::WrongDlc { .. })
        ));
    }

    #[test]
    fn sdo_data_values() {
        assert_eq!(SdoData::i16(-2).as_i32(), -2);
        assert_eq!(SdoData::i16(-2).as_u32(), 0xFFFE);
        assert_eq!(SdoData::i8(-1).as_i32(), -1);
        assert_eq!(SdoData::u32(0xDEAD_BEEF).as_u32(), 0xDEAD_BEEF);
        assert_eq!(SdoData::new(&[]).len(), 1);
        assert_eq!(SdoData::new(&[1, 2, 3, 4, 5]).bytes(), &[1, 2, 3, 4]);
    }
}
