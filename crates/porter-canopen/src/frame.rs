//! The CAN frame value type, node ids, COB-ID helpers and a fixed-capacity frame buffer.
//!
//! Frames are plain values so the protocol can be tested without a bus; the shells convert
//! them to and from SocketCAN frames. Only classic CAN with 11-bit identifiers is modelled:
//! CANopen's pre-defined connection set never uses extended ids.

use core::fmt;

/// Largest 11-bit identifier.
pub const MAX_STD_ID: u16 = 0x7FF;

/// Why a frame value could not be built from raw parts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum FrameError {
    /// The identifier does not fit in 11 bits (extended frames are not part of the catalogue).
    #[error("CAN id {id:#x} does not fit in 11 bits")]
    IdTooLarge { id: u32 },
    /// Classic CAN carries at most 8 data bytes.
    #[error("CAN id {id:#05x}: {len} data bytes, classic CAN carries at most 8")]
    TooLong { id: u16, len: usize },
}

/// One classic CAN data frame: 11-bit id, 0..=8 data bytes.
///
/// The invariants (id ≤ 0x7FF, len ≤ 8) are held by the constructors, so decoders can index
/// `data()` without checks that could panic.
#[derive(Clone, Copy, PartialEq, Eq, Hash)]
pub struct CanFrame {
    id: u16,
    len: u8,
    data: [u8; 8],
}

impl CanFrame {
    /// Builds a frame from an id and up to 8 data bytes.
    pub fn new(id: u16, data: &[u8]) -> Result<Self, FrameError> {
        if id > MAX_STD_ID {
            return Err(FrameError::IdTooLarge { id: u32::from(id) });
        }
        if data.len() > 8 {
            return Err(FrameError::TooLong {
                id,
                len: data.len(),
            });
        }
        let mut buf = [0u8; 8];
        buf[..data.len()].copy_from_slice(data);
        Ok(Self {
            id,
            len: data.len() as u8,
            data: buf,
        })
    }

    /// Builds a frame from the raw id a socket reports (u32, as SocketCAN stores it).
    pub fn from_raw(id: u32, data: &[u8]) -> Result<Self, FrameError> {
        if id > u32::from(MAX_STD_ID) {
            return Err(FrameError::IdTooLarge { id });
        }
        Self::new(id as u16, data)
    }

    /// Internal constructor for encoders whose ids and lengths are correct by construction.
    pub(crate) const fn from_parts(id: u16, len: u8, data: [u8; 8]) -> Self {
        debug_assert!(id <= MAX_STD_ID && len <= 8);
        Self {
            id: id & MAX_STD_ID,
            len: if len > 8 { 8 } else { len },
            data,
        }
    }

    /// The 11-bit identifier (the COB-ID).
    pub const fn id(&self) -> u16 {
        self.id
    }

    /// The data length code (0..=8).
    pub const fn len(&self) -> u8 {
        self.len
    }

    /// True for a frame without data bytes (SYNC).
    pub const fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// The data bytes (exactly `len()` of them).
    pub fn data(&self) -> &[u8] {
        &self.data[..usize::from(self.len)]
    }

    /// All 8 bytes of the payload buffer (bytes past `len()` are zero).
    pub const fn raw_data(&self) -> &[u8; 8] {
        &self.data
    }
}

impl fmt::Debug for CanFrame {
    /// candump style: `181#3700E803`, which is what one greps in a log.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{:03X}#", self.id)?;
        for b in self.data() {
            write!(f, "{b:02X}")?;
        }
        Ok(())
    }
}

impl fmt::Display for CanFrame {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        fmt::Debug::fmt(self, f)
    }
}

/// A CANopen node id, 1..=127 (0 addresses "all nodes" in NMT and is not a node).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct NodeId(u8);

impl NodeId {
    /// Returns `None` outside 1..=127.
    pub const fn new(id: u8) -> Option<Self> {
        if id >= 1 && id <= 127 {
            Some(Self(id))
        } else {
            None
        }
    }

    /// The raw id.
    pub const fn get(self) -> u8 {
        self.0
    }

    /// For constants: panics at compile time if out of range.
    pub const fn must(id: u8) -> Self {
        match Self::new(id) {
            Some(n) => n,
            None => panic!("node id out of range 1..=127"),
        }
    }
}

impl fmt::Display for NodeId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}", self.0)
    }
}

impl TryFrom<u8> for NodeId {
    type Error = u8;
    fn try_from(v: u8) -> Result<Self, u8> {
        Self::new(v).ok_or(v)
    }
}

/// COB-ID bases of the CiA 301 pre-defined connection set.
pub mod cob {
    /// NMT node control (master → all).
    pub const NMT: u16 = 0x000;
    /// SYNC (producer → all); shares function code 1 with EMCY (node id 0 = SYNC).
    pub const SYNC: u16 = 0x080;
    /// EMCY base; COB-ID = 0x080 + node id.
    pub const EMCY: u16 = 0x080;
    /// TIME stamp (unused here, classified so it is not "unknown").
    pub const TIME: u16 = 0x100;
    /// TPDO1 base (device → master).
    pub const TPDO1: u16 = 0x180;
    /// RPDO1 base (master → device).
    pub const RPDO1: u16 = 0x200;
    /// TPDO2 base.
    pub const TPDO2: u16 = 0x280;
    /// RPDO2 base.
    pub const RPDO2: u16 = 0x300;
    /// TPDO3 base.
    pub const TPDO3: u16 = 0x380;
    /// RPDO3 base.
    pub const RPDO3: u16 = 0x400;
    /// TPDO4 base.
    pub const TPDO4: u16 = 0x480;
    /// RPDO4 base.
    pub const RPDO4: u16 = 0x500;
    /// SDO server → client (responses) base.
    pub const SDO_TX: u16 = 0x580;
    /// SDO client → server (requests) base.
    pub const SDO_RX: u16 = 0x600;
    /// Heartbeat / boot-up (NMT error control) base.
    pub const HEARTBEAT: u16 = 0x700;
}

/// COB-ID of a per-node object: `base + node`.
pub const fn cob_id(base: u16, node: NodeId) -> u16 {
    base + node.0 as u16
}

/// The 4-bit function code and 7-bit node id of a COB-ID (CiA 301 §7.3.3).
pub const fn split_cob_id(id: u16) -> (u8, u8) {
    (((id >> 7) & 0x0F) as u8, (id & 0x7F) as u8)
}

/// What a COB-ID means in the pre-defined connection set, independent of the node's role.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CobKind {
    Nmt,
    Sync,
    Time,
    Emcy(NodeId),
    /// Transmit PDO `n` (1..=4) of a node.
    Tpdo(u8, NodeId),
    /// Receive PDO `n` (1..=4) of a node.
    Rpdo(u8, NodeId),
    /// SDO server → client (response).
    SdoTx(NodeId),
    /// SDO client → server (request).
    SdoRx(NodeId),
    Heartbeat(NodeId),
    /// Outside the pre-defined connection set (LSS, function code 13/15, node 0 where a node is
    /// needed, …).
    Other,
}

/// Classifies a COB-ID by function code and node id.
pub const fn classify(id: u16) -> CobKind {
    if id > MAX_STD_ID {
        return CobKind::Other;
    }
    let (fc, node) = split_cob_id(id);
    let Some(n) = NodeId::new(node) else {
        return match (fc, node) {
            (0, 0) => CobKind::Nmt,
            (1, 0) => CobKind::Sync,
            (2, 0) => CobKind::Time,
            _ => CobKind::Other,
        };
    };
    match fc {
        1 => CobKind::Emcy(n),
        3 => CobKind::Tpdo(1, n),
        4 => CobKind::Rpdo(1, n),
        5 => CobKind::Tpdo(2, n),
        6 => CobKind::Rpdo(2, n),
        7 => CobKind::Tpdo(3, n),
        8 => CobKind::Rpdo(3, n),
        9 => CobKind::Tpdo(4, n),
        10 => CobKind::Rpdo(4, n),
        11 => CobKind::SdoTx(n),
        12 => CobKind::SdoRx(n),
        14 => CobKind::Heartbeat(n),
        _ => CobKind::Other,
    }
}

const EMPTY: CanFrame = CanFrame::from_parts(0, 0, [0; 8]);

/// A fixed-capacity list of frames to send, so the cyclic path does not allocate.
///
/// A push into a full buffer is refused and counted in [`FrameBuf::overflowed`]; the state
/// machines size their own output so this only happens if a caller passes a too-small buffer.
#[derive(Clone)]
pub struct FrameBuf<const N: usize> {
    frames: [CanFrame; N],
    len: usize,
    overflowed: u32,
}

/// The buffer size the master and devices are designed for (one tick never emits more).
pub type TxBuf = FrameBuf<32>;

impl<const N: usize> FrameBuf<N> {
    pub const fn new() -> Self {
        Self {
            frames: [EMPTY; N],
            len: 0,
            overflowed: 0,
        }
    }

    /// Appends a frame; returns false (and counts) when full.
    pub fn push(&mut self, f: CanFrame) -> bool {
        if self.len < N {
            self.frames[self.len] = f;
            self.len += 1;
            true
        } else {
            self.overflowed = self.overflowed.saturating_add(1);
            false
        }
    }

    pub fn as_slice(&self) -> &[CanFrame] {
        &self.frames[..self.len]
    }

    pub fn iter(&self) -> core::slice::Iter<'_, CanFrame> {
        self.as_slice().iter()
    }

    pub const fn len(&self) -> usize {
        self.len
    }

    pub const fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Empties the list (the overflow counter is kept; see [`FrameBuf::take_overflowed`]).
    pub fn clear(&mut self) {
        self.len = 0;
    }

    /// Frames refused since the last `take_overflowed`.
    pub const fn overflowed(&self) -> u32 {
        self.overflowed
    }

    pub fn take_overflowed(&mut self) -> u32 {
        core::mem::take(&mut self.overflowed)
    }
}

impl<const N: usize> Default for FrameBuf<N> {
    fn default() -> Self {
        Self::new()
    }
}

impl<const N: usize> fmt::Debug for FrameBuf<N> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_list().entries(self.as_slice()).finish()
    }
}

impl<'a, const N: usize> IntoIterator for &'a FrameBuf<N> {
    type Item = &'a CanFrame;
    type IntoIter = core::slice::Iter<'a, CanFrame>;
    fn into_iter(self) -> Self::IntoIter {
        self.iter()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frame_limits() {
        assert!(CanFrame::new(0x7FF, &[0; 8]).is_ok());
        assert_eq!(
            CanFrame::new(0x800, &[]),
            Err(FrameError::IdTooLarge { id: 0x800 })
        );
        assert_eq!(
            CanFrame::new(0x100, &[0; 9]),
            Err(FrameError::TooLong { id: 0x100, len: 9 })
        );
        assert_eq!(
            CanFrame::from_raw(0x1234_5678, &[]),
            Err(FrameError::IdTooLarge { id: 0x1234_5678 })
        );
        let f = CanFrame::new(0x181, &[0x37, 0x00, 0xE8, 0x03]).unwrap();
        assert_eq!(f.len(), 4);
        assert_eq!(f.data(), &[0x37, 0x00, 0xE8, 0x03]);
        assert_eq!(format!("{f:?}"), "181#3700E803");
    }

    #[test]
    fn classify_predefined_set() {
        let n = |x| NodeId::new(x).unwrap();
        assert_eq!(classify(0x000), CobKind::Nmt);
        assert_eq!(classify(0x080), CobKind::Sync);
        assert_eq!(classify(0x081), CobKind::Emcy(n(1)));
        assert_eq!(classify(0x100), CobKind::Time);
        assert_eq!(classify(0x184), CobKind::Tpdo(1, n(4)));
        assert_eq!(classify(0x202), CobKind::Rpdo(1, n(2)));
        assert_eq!(classify(0x283), CobKind::Tpdo(2, n(3)));
        assert_eq!(classify(0x4FF), CobKind::Tpdo(4, n(127)));
        assert_eq!(classify(0x581), CobKind::SdoTx(n(1)));
        assert_eq!(classify(0x601), CobKind::SdoRx(n(1)));
        assert_eq!(classify(0x77F), CobKind::Heartbeat(n(127)));
        assert_eq!(classify(0x7E5), CobKind::Other); // LSS
        assert_eq!(classify(0x001), CobKind::Other);
        assert_eq!(classify(0x180), CobKind::Other);
        assert_eq!(classify(0x700), CobKind::Other);
        assert_eq!(split_cob_id(0x77F), (14, 127));
    }

    #[test]
    fn framebuf_counts_overflow() {
        let mut b = FrameBuf::<2>::new();
        let f = CanFrame::new(1, &[]).unwrap();
        assert!(b.push(f) && b.push(f));
        assert!(!b.push(f));
        assert_eq!(b.len(), 2);
        assert_eq!(b.take_overflowed(), 1);
        b.clear();
        assert!(b.is_empty());
    }

    #[test]
    fn node_id_range() {
        assert!(NodeId::new(0).is_none());
        assert!(NodeId::new(128).is_none());
        assert_eq!(NodeId::try_from(127).map(NodeId::get), Ok(127));
    }
}
