//! SDO (CiA 301 §7.2.4): expedited download (write) and upload (read) of up to 4 bytes,
//! segmented transfers of longer objects (§7.2.4.3: initiate, then segments of 7 bytes whose
//! toggle bit alternates, the last one flagged), and abort. Block transfers are out of the
//! subset.
//!
//! The codec is stateless: it turns each frame into one [`SdoRequest`] / [`SdoResponse`] and
//! back. The transfers' state lives with the client (`crate::master`, its boot steps) and the
//! server (`crate::device`, the emulated devices).
//!
//! Requests travel client → server on 0x600 + node, responses server → client on
//! 0x580 + node, always with DLC 8. A segment frame has no object address: bytes 1..=7 are
//! data.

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

/// Up to 7 data bytes of one segment of a segmented transfer.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Segment {
    len: u8,
    bytes: [u8; 7],
}

impl Segment {
    /// The most data bytes a segment carries.
    pub const CAPACITY: usize = 7;

    /// The first 7 bytes of `bytes` (a segment may be empty).
    pub fn new(bytes: &[u8]) -> Self {
        let n = bytes.len().min(Self::CAPACITY);
        let mut b = [0u8; 7];
        b[..n].copy_from_slice(&bytes[..n]);
        Self {
            len: n as u8,
            bytes: b,
        }
    }

    pub const fn len(&self) -> u8 {
        self.len
    }

    pub const fn is_empty(&self) -> bool {
        self.len == 0
    }

    pub fn bytes(&self) -> &[u8] {
        &self.bytes[..usize::from(self.len)]
    }
}

/// An SDO abort code (CiA 301 §7.2.4.3.17); the well-known ones are associated constants.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct AbortCode(pub u32);

impl AbortCode {
    pub const TOGGLE: Self = Self(0x0503_0000);
    pub const TIMEOUT: Self = Self(0x0504_0000);
    pub const BAD_COMMAND: Self = Self(0x0504_0001);
    pub const OUT_OF_MEMORY: Self = Self(0x0504_0005);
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
            0x0503_0000 => "toggle bit not alternated",
            0x0504_0000 => "SDO protocol timed out",
            0x0504_0001 => "client/server command specifier not valid or unknown",
            0x0504_0005 => "out of memory",
            0x0601_0000 => "unsupported access to an object",
            0x0601_0001 => "attempt to read a write only object",
            0x0601_0002 => "attempt to write a read only object",
            0x0602_0000 => "object does not exist in the object dictionary",
            0x0604_0041 => "object cannot be mapped to the PDO",
            0x0604_0042 => {
                "the number and length of the objects to be mapped would exceed PDO length"
            }
            0x0607_0010 => "data type does not match, length of service parameter does not match",
            0x0607_0012 => "data type does not match, length of service parameter too high",
            0x0607_0013 => "data type does not match, length of service parameter too low",
            0x0609_0011 => "sub-index does not exist",
            0x0609_0030 => "invalid value for parameter",
            0x0609_0031 => "value of parameter written too high",
            0x0609_0032 => "value of parameter written too low",
            0x0800_0000 => "general error",
            0x0800_0020 => "data cannot be transferred or stored to the application",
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
    /// Initiate download, segmented: `size` bytes (when indicated) follow in segments.
    DownloadSegmented {
        addr: ObjAddr,
        size: Option<u32>,
    },
    /// Download segment: the next bytes; the first segment has `toggle` false.
    DownloadSegment {
        toggle: bool,
        last: bool,
        data: Segment,
    },
    /// Initiate upload: read `addr` (the server answers expedited or segmented).
    Upload {
        addr: ObjAddr,
    },
    /// Upload segment request: the next segment; the first has `toggle` false.
    UploadSegment {
        toggle: bool,
    },
    Abort {
        addr: ObjAddr,
        code: AbortCode,
    },
}

/// Server → client.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SdoResponse {
    /// Initiate download response: the expedited write was accepted, or the segments may come.
    DownloadAck {
        addr: ObjAddr,
    },
    /// Download segment response, with the toggle bit of the segment it acknowledges.
    DownloadSegmentAck {
        toggle: bool,
    },
    /// Initiate upload response, expedited.
    Upload {
        addr: ObjAddr,
        data: SdoData,
    },
    /// Initiate upload response, segmented: `size` bytes (when indicated) follow in segments.
    UploadSegmented {
        addr: ObjAddr,
        size: Option<u32>,
    },
    /// Upload segment response: the next bytes, `last` on the final one.
    UploadSegment {
        toggle: bool,
        last: bool,
        data: Segment,
    },
    Abort {
        addr: ObjAddr,
        code: AbortCode,
    },
}

impl SdoRequest {
    /// The object of an initiate or abort; `None` for a segment (it carries none).
    pub const fn addr(&self) -> Option<ObjAddr> {
        match *self {
            Self::Download { addr, .. }
            | Self::DownloadSegmented { addr, .. }
            | Self::Upload { addr }
            | Self::Abort { addr, .. } => Some(addr),
            Self::DownloadSegment { .. } | Self::UploadSegment { .. } => None,
        }
    }
}

impl SdoResponse {
    /// The object of an initiate response or abort; `None` for a segment.
    pub const fn addr(&self) -> Option<ObjAddr> {
        match *self {
            Self::DownloadAck { addr }
            | Self::Upload { addr, .. }
            | Self::UploadSegmented { addr, .. }
            | Self::Abort { addr, .. } => Some(addr),
            Self::DownloadSegmentAck { .. } | Self::UploadSegment { .. } => None,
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

/// Command byte of a segmented initiate: `base | s`, the size (if indicated) in bytes 4..8.
fn segmented_init(id: u16, base: u8, addr: ObjAddr, size: Option<u32>) -> CanFrame {
    let cs = base | u8::from(size.is_some());
    frame8(id, cs, addr, size.unwrap_or(0).to_le_bytes())
}

/// A segment frame: `scs/ccs << 5 | t << 4 | n << 1 | c`, n = bytes of the 7 without data.
fn segment_frame(id: u16, toggle: bool, last: bool, data: &Segment) -> CanFrame {
    let cs = u8::from(toggle) << 4 | (7 - data.len) << 1 | u8::from(last);
    let mut b = [0u8; 8];
    b[0] = cs;
    b[1..8].copy_from_slice(&data.bytes);
    CanFrame::from_parts(id, 8, b)
}

/// A frame of only a command byte (bytes 1..8 reserved, zero).
fn command_only(id: u16, cs: u8) -> CanFrame {
    CanFrame::from_parts(id, 8, [cs, 0, 0, 0, 0, 0, 0, 0])
}

const TOGGLE_BIT: u8 = 0x10;

pub fn encode_sdo_request(node: NodeId, req: &SdoRequest) -> CanFrame {
    let id = cob_id(cob::SDO_RX, node);
    match *req {
        SdoRequest::Download { addr, data } => {
            frame8(id, expedited_cs(0x20, data.len), addr, data.bytes)
        }
        SdoRequest::DownloadSegmented { addr, size } => segmented_init(id, 0x20, addr, size),
        SdoRequest::DownloadSegment { toggle, last, data } => {
            segment_frame(id, toggle, last, &data)
        }
        SdoRequest::Upload { addr } => frame8(id, 0x40, addr, [0; 4]),
        SdoRequest::UploadSegment { toggle } => {
            command_only(id, 0x60 | if toggle { TOGGLE_BIT } else { 0 })
        }
        SdoRequest::Abort { addr, code } => frame8(id, 0x80, addr, code.0.to_le_bytes()),
    }
}

pub fn encode_sdo_response(node: NodeId, resp: &SdoResponse) -> CanFrame {
    let id = cob_id(cob::SDO_TX, node);
    match *resp {
        SdoResponse::DownloadAck { addr } => frame8(id, 0x60, addr, [0; 4]),
        SdoResponse::DownloadSegmentAck { toggle } => {
            command_only(id, 0x20 | if toggle { TOGGLE_BIT } else { 0 })
        }
        SdoResponse::Upload { addr, data } => {
            frame8(id, expedited_cs(0x40, data.len), addr, data.bytes)
        }
        SdoResponse::UploadSegmented { addr, size } => segmented_init(id, 0x40, addr, size),
        SdoResponse::UploadSegment { toggle, last, data } => segment_frame(id, toggle, last, &data),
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

/// What an initiate frame (download request, upload response) carries.
enum Initiate {
    Expedited(SdoData),
    /// e = 0: segmented, with the size when s = 1.
    Segmented(Option<u32>),
}

/// The data of an initiate frame: `e = 1` expedited (`s = 0`, size not indicated, means 4
/// bytes), `e = 0` segmented (`s = 1`: the size in bytes 4..8).
fn initiate(cs: u8, p: [u8; 4]) -> Initiate {
    let e = cs & 0x02 != 0;
    let s = cs & 0x01 != 0;
    if !e {
        return Initiate::Segmented(s.then(|| u32::from_le_bytes(p)));
    }
    let len = if s { 4 - ((cs >> 2) & 0x03) } else { 4 };
    Initiate::Expedited(SdoData::new(&p[..usize::from(len)]))
}

/// A segment frame's toggle, last flag and data (7 − n bytes).
fn segment(f: &CanFrame) -> (bool, bool, Segment) {
    let d = f.raw_data();
    let cs = d[0];
    let n = usize::from((cs >> 1) & 0x07);
    (
        cs & TOGGLE_BIT != 0,
        cs & 0x01 != 0,
        Segment::new(&d[1..8 - n]),
    )
}

/// Decodes a client → server frame (0x600 + node).
pub fn decode_sdo_request(f: &CanFrame) -> Result<(NodeId, SdoRequest), DecodeError> {
    let CobKind::SdoRx(node) = classify(f.id()) else {
        return Err(wrong(f, FrameKind::SdoRequest));
    };
    check_dlc(f, FrameKind::SdoRequest, 8)?;
    let (cs, addr, p) = parts(f);
    let req = match cs >> 5 {
        0 => {
            let (toggle, last, data) = segment(f);
            SdoRequest::DownloadSegment { toggle, last, data }
        }
        1 => match initiate(cs, p) {
            Initiate::Expedited(data) => SdoRequest::Download { addr, data },
            Initiate::Segmented(size) => SdoRequest::DownloadSegmented { addr, size },
        },
        2 => SdoRequest::Upload { addr },
        3 => SdoRequest::UploadSegment {
            toggle: cs & TOGGLE_BIT != 0,
        },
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
        0 => {
            let (toggle, last, data) = segment(f);
            SdoResponse::UploadSegment { toggle, last, data }
        }
        1 => SdoResponse::DownloadSegmentAck {
            toggle: cs & TOGGLE_BIT != 0,
        },
        2 => match initiate(cs, p) {
            Initiate::Expedited(data) => SdoResponse::Upload { addr, data },
            Initiate::Segmented(size) => SdoResponse::UploadSegmented { addr, size },
        },
        3 => SdoResponse::DownloadAck { addr },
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
    fn size_not_indicated_and_block() {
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
        // block download (ccs 6) and upload (ccs 5) are not part of the subset.
        for cs in [0xC6, 0xA0, 0xE0] {
            let f = CanFrame::new(0x601, &[cs, 0, 0, 0, 0, 0, 0, 0]).unwrap();
            assert!(matches!(
                decode_sdo_request(&f),
                Err(DecodeError::BadSdoCommand { cs: c, .. }) if c == cs
            ));
        }
        let f = CanFrame::new(0x581, &[0xC4, 0, 0, 0, 0, 0, 0, 0]).unwrap();
        assert!(matches!(
            decode_sdo_response(&f),
            Err(DecodeError::BadSdoCommand { cs: 0xC4, .. })
        ));
        let f = CanFrame::new(0x601, &[0x40, 0, 0]).unwrap();
        assert!(matches!(
            decode_sdo_request(&f),
            Err(DecodeError::WrongDlc { .. })
        ));
    }

    /// The segmented frames of CiA 301 §7.2.4.3, byte for byte: an upload of 0x1008 (29
    /// bytes) and a download of 10 bytes.
    #[test]
    fn segmented_frames_bytes() {
        let addr = ObjAddr::new(0x1008, 0);
        // Initiate upload response, segmented, size indicated: 41 08 10 00 1D 00 00 00.
        let r = SdoResponse::UploadSegmented {
            addr,
            size: Some(29),
        };
        let f = encode_sdo_response(n(1), &r);
        assert_eq!(f.data(), &[0x41, 0x08, 0x10, 0x00, 29, 0, 0, 0]);
        assert_eq!(decode_sdo_response(&f), Ok((n(1), r)));
        // Size not indicated: 40, like the upload request's byte but from the server.
        let f = CanFrame::new(0x581, &[0x40, 0x08, 0x10, 0, 9, 9, 9, 9]).unwrap();
        assert_eq!(
            decode_sdo_response(&f),
            Ok((n(1), SdoResponse::UploadSegmented { addr, size: None }))
        );
        // Upload segment requests: 60 (toggle 0), 70 (toggle 1); reserved bytes zero.
        let r = SdoRequest::UploadSegment { toggle: false };
        let f = encode_sdo_request(n(1), &r);
        assert_eq!(f.data(), &[0x60, 0, 0, 0, 0, 0, 0, 0]);
        assert_eq!(decode_sdo_request(&f), Ok((n(1), r)));
        let r = SdoRequest::UploadSegment { toggle: true };
        assert_eq!(encode_sdo_request(n(1), &r).data()[0], 0x70);
        assert_eq!(r.addr(), None);
        // A full segment, toggle 0, more to come: 00 + 7 bytes.
        let r = SdoResponse::UploadSegment {
            toggle: false,
            last: false,
            data: Segment::new(b"porter "),
        };
        let f = encode_sdo_response(n(1), &r);
        assert_eq!(f.data(), b"\x00porter ");
        assert_eq!(decode_sdo_response(&f), Ok((n(1), r)));
        // The last segment, toggle 1, one byte: 1 << 4 | 6 << 1 | 1 = 0x1D.
        let r = SdoResponse::UploadSegment {
            toggle: true,
            last: true,
            data: Segment::new(b"e"),
        };
        let f = encode_sdo_response(n(1), &r);
        assert_eq!(f.data(), &[0x1D, b'e', 0, 0, 0, 0, 0, 0]);
        assert_eq!(decode_sdo_response(&f), Ok((n(1), r)));
        // Initiate download, segmented, size 10: 21 00 20 00 0A 00 00 00; without size: 20.
        let addr = ObjAddr::new(0x2000, 0);
        let r = SdoRequest::DownloadSegmented {
            addr,
            size: Some(10),
        };
        let f = encode_sdo_request(n(2), &r);
        assert_eq!(f.data(), &[0x21, 0x00, 0x20, 0x00, 10, 0, 0, 0]);
        assert_eq!(decode_sdo_request(&f), Ok((n(2), r)));
        let r = SdoRequest::DownloadSegmented { addr, size: None };
        assert_eq!(encode_sdo_request(n(2), &r).data()[0], 0x20);
        assert_eq!(
            decode_sdo_request(&encode_sdo_request(n(2), &r)),
            Ok((n(2), r))
        );
        // Download segments: 7 bytes, toggle 0 (00); 3 bytes, toggle 1, last (1 << 4 | 4 << 1
        // | 1 = 0x19).
        let r = SdoRequest::DownloadSegment {
            toggle: false,
            last: false,
            data: Segment::new(&[1, 2, 3, 4, 5, 6, 7]),
        };
        let f = encode_sdo_request(n(2), &r);
        assert_eq!(f.data(), &[0x00, 1, 2, 3, 4, 5, 6, 7]);
        assert_eq!(decode_sdo_request(&f), Ok((n(2), r)));
        let r = SdoRequest::DownloadSegment {
            toggle: true,
            last: true,
            data: Segment::new(&[8, 9, 10]),
        };
        let f = encode_sdo_request(n(2), &r);
        assert_eq!(f.data(), &[0x19, 8, 9, 10, 0, 0, 0, 0]);
        assert_eq!(decode_sdo_request(&f), Ok((n(2), r)));
        // Download segment responses: 20 (toggle 0), 30 (toggle 1).
        let r = SdoResponse::DownloadSegmentAck { toggle: true };
        let f = encode_sdo_response(n(2), &r);
        assert_eq!(f.data(), &[0x30, 0, 0, 0, 0, 0, 0, 0]);
        assert_eq!(decode_sdo_response(&f), Ok((n(2), r)));
        assert_eq!(
            encode_sdo_response(n(2), &SdoResponse::DownloadSegmentAck { toggle: false }).data()[0],
            0x20
        );
        // n = 7: an empty segment.
        let f = CanFrame::new(0x582, &[0x0F, 0xAA, 0, 0, 0, 0, 0, 0]).unwrap();
        assert_eq!(
            decode_sdo_response(&f),
            Ok((
                n(2),
                SdoResponse::UploadSegment {
                    toggle: false,
                    last: true,
                    data: Segment::new(&[])
                }
            ))
        );
    }

    #[test]
    fn sdo_data_values() {
        assert_eq!(SdoData::i16(-2).as_i32(), -2);
        assert_eq!(SdoData::i16(-2).as_u32(), 0xFFFE);
        assert_eq!(SdoData::i8(-1).as_i32(), -1);
        assert_eq!(SdoData::u32(0xDEAD_BEEF).as_u32(), 0xDEAD_BEEF);
        assert_eq!(SdoData::new(&[]).len(), 1);
        assert_eq!(SdoData::new(&[1, 2, 3, 4, 5]).bytes(), &[1, 2, 3, 4]);
        assert_eq!(Segment::new(&[1; 9]).len(), 7);
        assert!(Segment::new(&[]).is_empty());
        assert_eq!(
            AbortCode::TOGGLE.to_string(),
            "0x05030000 (toggle bit not alternated)"
        );
    }
}
