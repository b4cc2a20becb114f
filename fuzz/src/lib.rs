//! What porter's fuzz targets share: a byte reader, the frame format of the inputs, the
//! checks on the CAN decoders and the master, and the config mutations (docs/fuzzing.md).
//!
//! The targets (`fuzz_targets/*.rs`) are one-liners over [`canopen`] and [`config`], so the
//! seed writer (`examples/seeds.rs`) encodes inputs with the same code that decodes them.

pub mod canopen;
pub mod config;

use porter_canopen::CanFrame;

/// Reads an input front to back; every read past the end gives `None`.
pub struct Reader<'a> {
    data: &'a [u8],
}

impl<'a> Reader<'a> {
    pub fn new(data: &'a [u8]) -> Self {
        Self { data }
    }

    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }

    pub fn u8(&mut self) -> Option<u8> {
        let (&b, rest) = self.data.split_first()?;
        self.data = rest;
        Some(b)
    }

    pub fn u16(&mut self) -> Option<u16> {
        let b = self.array::<2>()?;
        Some(u16::from_le_bytes(b))
    }

    pub fn u64(&mut self) -> Option<u64> {
        let b = self.array::<8>()?;
        Some(u64::from_le_bytes(b))
    }

    pub fn array<const N: usize>(&mut self) -> Option<[u8; N]> {
        if self.data.len() < N {
            self.data = &[];
            return None;
        }
        let (head, rest) = self.data.split_at(N);
        self.data = rest;
        head.try_into().ok()
    }

    /// Up to `n` bytes (fewer at the end of the input).
    pub fn take(&mut self, n: usize) -> &'a [u8] {
        let (head, rest) = self.data.split_at(n.min(self.data.len()));
        self.data = rest;
        head
    }

    pub fn rest(&mut self) -> &'a [u8] {
        self.take(self.data.len())
    }
}

/// One frame as the inputs carry it: `id_lo id_hi len data…` — the id little-endian, `len`'s
/// low nibble the DLC, then that many data bytes (fewer at the end of the input).
///
/// [`read_frame`] masks the id to 11 bits and clamps the DLC to 8; the `decoders` target reads
/// the same bytes without masking, to check that [`CanFrame::new`] refuses what does not fit.
pub struct RawFrame<'a> {
    pub id: u16,
    /// The whole length byte (its high nibble is spare: `decoders` uses it for `from_raw`).
    pub len_byte: u8,
    pub data: &'a [u8],
}

pub fn read_raw_frame<'a>(r: &mut Reader<'a>) -> Option<RawFrame<'a>> {
    let id = r.u16()?;
    let len_byte = r.u8()?;
    let data = r.take(usize::from(len_byte & 0x0F));
    Some(RawFrame { id, len_byte, data })
}

/// The next frame of the input, made valid (id masked to 11 bits, at most 8 data bytes).
pub fn read_frame(r: &mut Reader<'_>) -> Option<CanFrame> {
    let raw = read_raw_frame(r)?;
    let n = raw.data.len().min(8);
    Some(CanFrame::new(raw.id & 0x7FF, &raw.data[..n]).expect("masked id, at most 8 bytes"))
}

/// Appends `f` in the format [`read_frame`] reads.
pub fn write_frame(out: &mut Vec<u8>, f: &CanFrame) {
    out.extend_from_slice(&f.id().to_le_bytes());
    out.push(f.len());
    out.extend_from_slice(f.data());
}
