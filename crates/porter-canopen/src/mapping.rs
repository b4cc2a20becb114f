//! A PDO's communication and mapping parameters as an emulated device keeps them (CiA 301
//! 7.5.2.35–7.5.2.38: 0x14xx / 0x16xx for an RPDO, 0x18xx / 0x1Axx for a TPDO), and the
//! rules by which a master may change them. The device packs its TPDOs and unpacks its RPDO
//! from these entries, so a master that remaps a PDO gets what it mapped.
//!
//! The procedure a master follows (CiA 301 7.3.3.3, what canio's boot does):
//! 1. COB-ID (sub 1 of the communication parameter) with bit 31 set: the PDO is not valid;
//! 2. mapping sub 0 = 0: the mapping is disabled;
//! 3. mapping subs 1..n = the entries (index << 16 | sub << 8 | bit length);
//! 4. mapping sub 0 = n: checked here against the device's objects and the 64-bit limit;
//! 5. transmission type (sub 2);
//! 6. COB-ID with bit 31 clear: the PDO is valid again.
//!
//! Refused, with the abort codes of CANopenNode / CiA 301: a mapping change while the PDO is
//! valid, or an entry written while sub 0 ≠ 0 (0x06010000 unsupported access); an object that
//! does not exist, is not mappable in this direction, or has another length (0x06040041); more
//! than [`MAX_ENTRIES`] entries or 64 bits (0x06040042); a COB-ID other than the predefined
//! connection set's, a change of it while valid, or validating an empty mapping (0x06090030);
//! a transmission type other than synchronous-every-SYNC (0x06090030). A locked device
//! (`porter-sim drives --locked-mapping`) keeps its mapping fixed: a write of the present value
//! succeeds, any other is refused with 0x06010002 (read only).

use crate::device::len_is as len;
use crate::od::ObjAddr;
use crate::sdo::{AbortCode, SdoData};

/// Entries a mapping holds at most (8 × 8 bits fill a classic CAN frame).
pub const MAX_ENTRIES: usize = 8;
/// COB-ID bit 31: the PDO does not exist (is not valid).
pub const COB_ID_INVALID: u32 = 1 << 31;
/// COB-ID bit 30: no RTR allowed on this PDO (accepted either way; porter never uses RTR).
pub const COB_ID_NO_RTR: u32 = 1 << 30;

/// The direction of a PDO, for the mappability of an object.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Direction {
    /// The device sends it (TPDO): objects it reads from its process.
    Transmit,
    /// The device receives it (RPDO): objects the master writes.
    Receive,
}

/// A mapping entry: the object and its length in bits.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MapEntry {
    pub addr: ObjAddr,
    pub bits: u8,
}

impl MapEntry {
    pub const fn from_raw(raw: u32) -> Self {
        Self {
            addr: ObjAddr::new((raw >> 16) as u16, (raw >> 8) as u8),
            bits: raw as u8,
        }
    }

    pub const fn raw(self) -> u32 {
        crate::od::map_entry(self.addr.index, self.addr.sub, self.bits)
    }

    pub const fn bytes(self) -> usize {
        self.bits as usize / 8
    }
}

/// One PDO of a device: its COB-ID, transmission type and mapping.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PdoParams {
    /// The predefined connection set's COB-ID of this PDO (the only one this emulator uses).
    predefined: u16,
    /// Sub 1 of the communication parameter as written (bit 31 = not valid).
    cob_id: u32,
    /// Sub 2.
    transmission: u8,
    /// Mapping sub 0.
    count: u8,
    entries: [u32; MAX_ENTRIES],
}

impl PdoParams {
    /// A valid PDO on `predefined` with `map` (at most [`MAX_ENTRIES`]; longer is cut).
    pub fn new(predefined: u16, map: &[u32]) -> Self {
        let mut entries = [0; MAX_ENTRIES];
        let n = map.len().min(MAX_ENTRIES);
        entries[..n].copy_from_slice(&map[..n]);
        Self {
            predefined,
            cob_id: u32::from(predefined),
            transmission: crate::od::TRANSMISSION_SYNC_EVERY,
            count: n as u8,
            entries,
        }
    }

    pub const fn valid(&self) -> bool {
        self.cob_id & COB_ID_INVALID == 0
    }

    /// The CAN id the PDO travels on.
    pub const fn can_id(&self) -> u16 {
        self.predefined
    }

    /// The mapped entries (none while the mapping is disabled).
    pub fn entries(&self) -> impl Iterator<Item = MapEntry> + '_ {
        self.entries[..usize::from(self.count)]
            .iter()
            .map(|&e| MapEntry::from_raw(e))
    }

    /// The raw mapping entries.
    pub fn raw_entries(&self) -> &[u32] {
        &self.entries[..usize::from(self.count)]
    }

    /// The PDO's data length in bytes.
    pub fn len(&self) -> usize {
        self.entries().map(MapEntry::bytes).sum()
    }

    pub fn is_empty(&self) -> bool {
        self.count == 0
    }

    /// Sub 1 / sub 2 of the communication parameter; `None` for the other subs.
    pub const fn read_comm(&self, sub: u8) -> Option<SdoData> {
        match sub {
            1 => Some(SdoData::u32(self.cob_id)),
            2 => Some(SdoData::u8(self.transmission)),
            _ => None,
        }
    }

    /// A sub of the mapping parameter.
    pub fn read_map(&self, sub: u8) -> Result<SdoData, AbortCode> {
        match usize::from(sub) {
            0 => Ok(SdoData::u8(self.count)),
            s if s <= MAX_ENTRIES => Ok(SdoData::u32(self.entries[s - 1])),
            _ => Err(AbortCode::NO_SUBINDEX),
        }
    }

    /// A write of sub 1 (COB-ID) or sub 2 (transmission type) of the communication parameter.
    pub fn write_comm(&mut self, sub: u8, data: SdoData) -> Result<(), AbortCode> {
        match sub {
            1 => {
                len(data, 4)?;
                let v = data.as_u32();
                let id = v & !(COB_ID_INVALID | COB_ID_NO_RTR);
                let now_valid = v & COB_ID_INVALID == 0;
                if id != u32::from(self.predefined) || (now_valid && self.count == 0) {
                    return Err(AbortCode::VALUE_RANGE);
                }
                self.cob_id = v;
                Ok(())
            }
            2 => {
                len(data, 1)?;
                if data.as_u32() as u8 != crate::od::TRANSMISSION_SYNC_EVERY {
                    return Err(AbortCode::VALUE_RANGE);
                }
                self.transmission = data.as_u32() as u8;
                Ok(())
            }
            _ => Err(AbortCode::NO_SUBINDEX),
        }
    }

    /// A write of a mapping sub. `object_bits(addr, dir)` is the device's answer to "is this
    /// object mappable in this direction, and how many bits has it".
    pub fn write_map(
        &mut self,
        sub: u8,
        data: SdoData,
        dir: Direction,
        object_bits: impl Fn(ObjAddr, Direction) -> Option<u8>,
    ) -> Result<(), AbortCode> {
        if self.valid() {
            return Err(AbortCode::UNSUPPORTED_ACCESS);
        }
        match usize::from(sub) {
            0 => {
                len(data, 1)?;
                let n = data.as_u32() as usize;
                if n > MAX_ENTRIES {
                    return Err(AbortCode::MAPPING_LENGTH);
                }
                let mut bits = 0usize;
                for &raw in &self.entries[..n] {
                    let e = MapEntry::from_raw(raw);
                    if object_bits(e.addr, dir) != Some(e.bits) {
                        return Err(AbortCode::CANNOT_MAP);
                    }
                    bits += usize::from(e.bits);
                }
                if bits > 64 {
                    return Err(AbortCode::MAPPING_LENGTH);
                }
                self.count = n as u8;
                Ok(())
            }
            s if s <= MAX_ENTRIES => {
                len(data, 4)?;
                if self.count != 0 {
                    return Err(AbortCode::UNSUPPORTED_ACCESS);
                }
                let e = MapEntry::from_raw(data.as_u32());
                if object_bits(e.addr, dir) != Some(e.bits) {
                    return Err(AbortCode::CANNOT_MAP);
                }
                self.entries[s - 1] = data.as_u32();
                Ok(())
            }
            _ => Err(AbortCode::NO_SUBINDEX),
        }
    }

    /// Packs the mapped objects, read by `value`, into `buf`; returns the length. An object
    /// that cannot be read (it was mappable, so it exists) packs as zeros.
    pub fn pack(&self, buf: &mut [u8; 8], value: impl Fn(ObjAddr) -> Option<SdoData>) -> usize {
        let mut at = 0;
        for e in self.entries() {
            let n = e.bytes();
            let v = value(e.addr).map_or(0, |d| d.as_u32());
            buf[at..at + n].copy_from_slice(&v.to_le_bytes()[..n]);
            at += n;
        }
        at
    }

    /// The mapped objects of a received PDO, in mapping order, each with its raw bytes as
    /// [`SdoData`]; `None` when the frame's length is not the mapping's.
    pub fn unpack<'a>(
        &'a self,
        data: &'a [u8],
    ) -> Option<impl Iterator<Item = (ObjAddr, SdoData)> + 'a> {
        (data.len() == self.len()).then(|| {
            let mut at = 0;
            self.entries().map(move |e| {
                let n = e.bytes();
                let d = SdoData::new(&data[at..at + n]);
                at += n;
                (e.addr, d)
            })
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::od::{self, map_entry};

    /// A drive's TPDO1 objects: statusword and torque actual (16 bits), modes display (8).
    fn bits(a: ObjAddr, dir: Direction) -> Option<u8> {
        match (a.index, a.sub, dir) {
            (od::STATUSWORD | od::TORQUE_ACTUAL, 0, Direction::Transmit) => Some(16),
            (od::MODES_OF_OPERATION_DISPLAY, 0, Direction::Transmit) => Some(8),
            (od::POSITION_ACTUAL | od::VELOCITY_ACTUAL, 0, Direction::Transmit) => Some(32),
            (od::CONTROLWORD, 0, Direction::Receive) => Some(16),
            _ => None,
        }
    }

    fn pdo() -> PdoParams {
        PdoParams::new(0x181, &od::DRIVE_TPDO1_MAP)
    }

    #[test]
    fn the_cia301_procedure_remaps() {
        let mut p = pdo();
        let sw = map_entry(od::STATUSWORD, 0, 16);
        let mode = map_entry(od::MODES_OF_OPERATION_DISPLAY, 0, 8);
        p.write_comm(1, SdoData::u32(0x181 | COB_ID_INVALID))
            .unwrap();
        assert!(!p.valid());
        p.write_map(0, SdoData::u8(0), Direction::Transmit, bits)
            .unwrap();
        p.write_map(1, SdoData::u32(mode), Direction::Transmit, bits)
            .unwrap();
        p.write_map(2, SdoData::u32(sw), Direction::Transmit, bits)
            .unwrap();
        p.write_map(0, SdoData::u8(2), Direction::Transmit, bits)
            .unwrap();
        p.write_comm(2, SdoData::u8(1)).unwrap();
        p.write_comm(1, SdoData::u32(0x181)).unwrap();
        assert!(p.valid());
        assert_eq!(p.raw_entries(), &[mode, sw]);
        assert_eq!(p.len(), 3);
        assert_eq!(p.read_map(0).unwrap().as_u32(), 2);
        assert_eq!(p.read_map(2).unwrap().as_u32(), sw);
        // Packed in mapping order, little-endian, each object its own length.
        let mut buf = [0; 8];
        let n = p.pack(&mut buf, |a| match a.index {
            od::STATUSWORD => Some(SdoData::u16(0x0237)),
            od::MODES_OF_OPERATION_DISPLAY => Some(SdoData::i8(10)),
            _ => None,
        });
        assert_eq!(&buf[..n], &[10, 0x37, 0x02]);
    }

    #[test]
    fn refusals_carry_the_cia301_abort_codes() {
        let sw = SdoData::u32(map_entry(od::STATUSWORD, 0, 16));
        let mut p = pdo();
        // Valid PDO: no mapping change.
        assert_eq!(
            p.write_map(0, SdoData::u8(0), Direction::Transmit, bits),
            Err(AbortCode::UNSUPPORTED_ACCESS)
        );
        p.write_comm(1, SdoData::u32(0x181 | COB_ID_INVALID))
            .unwrap();
        // An entry while sub 0 ≠ 0.
        assert_eq!(
            p.write_map(1, sw, Direction::Transmit, bits),
            Err(AbortCode::UNSUPPORTED_ACCESS)
        );
        p.write_map(0, SdoData::u8(0), Direction::Transmit, bits)
            .unwrap();
        // Not mappable: unknown object, wrong direction, wrong length.
        for raw in [
            map_entry(0x5FFF, 0, 16),
            map_entry(od::CONTROLWORD, 0, 16),
            map_entry(od::STATUSWORD, 0, 32),
        ] {
            assert_eq!(
                p.write_map(1, SdoData::u32(raw), Direction::Transmit, bits),
                Err(AbortCode::CANNOT_MAP),
                "{raw:#010x}"
            );
        }
        // Validating an empty mapping, another COB-ID.
        assert_eq!(
            p.write_comm(1, SdoData::u32(0x181)),
            Err(AbortCode::VALUE_RANGE)
        );
        assert_eq!(
            p.write_comm(1, SdoData::u32(0x190 | COB_ID_INVALID)),
            Err(AbortCode::VALUE_RANGE)
        );
        // More than 64 bits: three 32-bit objects.
        let pos = SdoData::u32(map_entry(od::POSITION_ACTUAL, 0, 32));
        for s in 1..=3 {
            p.write_map(s, pos, Direction::Transmit, bits).unwrap();
        }
        assert_eq!(
            p.write_map(0, SdoData::u8(3), Direction::Transmit, bits),
            Err(AbortCode::MAPPING_LENGTH)
        );
        assert_eq!(
            p.write_map(0, SdoData::u8(9), Direction::Transmit, bits),
            Err(AbortCode::MAPPING_LENGTH)
        );
        // Transmission types other than synchronous every SYNC.
        assert_eq!(
            p.write_comm(2, SdoData::u8(0xFE)),
            Err(AbortCode::VALUE_RANGE)
        );
        assert_eq!(
            p.write_comm(1, SdoData::u16(0x181)),
            Err(AbortCode::LENGTH_MISMATCH)
        );
    }

    #[test]
    fn unpack_takes_the_mapped_lengths_and_refuses_another_frame_length() {
        let p = PdoParams::new(0x201, &od::DRIVE_RPDO1_MAP);
        let got: Vec<_> = p
            .unpack(&[0x0F, 0x00, 0x32, 0x00])
            .unwrap()
            .map(|(a, d)| (a.index, d.as_i32()))
            .collect();
        assert_eq!(got, [(od::CONTROLWORD, 0x000F), (od::TARGET_TORQUE, 50)]);
        assert!(p.unpack(&[0x0F, 0x00, 0x32]).is_none());
        assert!(p.unpack(&[0; 5]).is_none());
    }
}
