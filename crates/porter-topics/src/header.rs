//! The header every payload starts with, the clock that stamps it, and the [`Payload`] trait.

use core::fmt::Debug;

use iceoryx2::prelude::ZeroCopySend;

/// First field of every payload: when it was published, its place in the publisher's sequence,
/// and whether the publisher vouches for its content.
///
/// - `stamp_ns`: `CLOCK_MONOTONIC` in nanoseconds when the sample was published (the same clock
///   in every process of the robot PC, so stamps compare across processes). Set by
///   [`Publisher::publish`](crate::Publisher::publish), or passed in by
///   [`Publisher::publish_at`](crate::Publisher::publish_at) when time is an input (replay, sim).
/// - `seq`: 1 for the first sample a publisher sends, +1 for each next one. A jump tells a
///   subscriber how many samples it missed; a drop back to a smaller value tells it the publisher
///   restarted. 0 means "never published" (a `Default` header).
/// - `valid`: 1 when the publisher vouches for the content, 0 otherwise (stale inputs, a missing
///   PDO, a failed solve...). Consumers must check it; a `Default` header is not valid.
///
/// Layout: 24 bytes, align 8, no implicit padding.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Default, ZeroCopySend, serde::Serialize, serde::Deserialize,
)]
#[repr(C)]
#[type_name("porter::Header::v1")]
pub struct Header {
    /// `CLOCK_MONOTONIC` at publish, ns.
    pub stamp_ns: u64,
    /// Per-publisher sequence number, from 1.
    pub seq: u64,
    /// 1 = content valid, 0 = not.
    pub valid: u8,
    /// Zero. Keeps the layout explicit.
    #[serde(skip)]
    pub _reserved: [u8; 7],
}

impl Header {
    /// `valid` as a bool.
    pub const fn is_valid(&self) -> bool {
        self.valid != 0
    }

    /// Sets `valid`.
    pub fn set_valid(&mut self, valid: bool) {
        self.valid = u8::from(valid);
    }

    /// Age of the sample at `now_ns` (saturating at 0 for a stamp from the future).
    pub const fn age_ns(&self, now_ns: u64) -> u64 {
        now_ns.saturating_sub(self.stamp_ns)
    }
}

/// `CLOCK_MONOTONIC` in nanoseconds: the clock of every [`Header::stamp_ns`].
///
/// Allocation-free (one `clock_gettime` call). The math crates never call it: time is an input
/// there; the process shells read it and pass it in.
pub fn monotonic_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid, writable timespec; CLOCK_MONOTONIC always exists on Linux.
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    debug_assert_eq!(rc, 0, "clock_gettime(CLOCK_MONOTONIC) failed");
    (ts.tv_sec as u64)
        .saturating_mul(1_000_000_000)
        .saturating_add(ts.tv_nsec as u64)
}

/// A type that travels on a porter topic: plain `#[repr(C)]` data, `ZeroCopySend` with a stable
/// type name, a [`Header`] as its first field; serialisable to JSON and back (the recorders
/// write it, porter-record's replay reads it).
///
/// Implemented with [`impl_payload!`](crate::impl_payload) next to each payload type; the layout
/// tests check that `TYPE_NAME` equals the `#[type_name]` iceoryx2 sees.
pub trait Payload:
    ZeroCopySend
    + Copy
    + Default
    + Debug
    + Send
    + serde::Serialize
    + serde::de::DeserializeOwned
    + 'static
{
    /// The stable, versioned type name (`porter::SensorFrame::v1`). iceoryx2 refuses to connect
    /// ports whose type names, sizes or alignments differ, so a layout change must bump `vN`.
    const TYPE_NAME: &'static str;

    /// The header (first field).
    fn header(&self) -> &Header;

    /// The header, mutable.
    fn header_mut(&mut self) -> &mut Header;
}

/// Implements [`Payload`] for a `#[repr(C)]` struct whose first field is `header: Header`.
///
/// The type name must be the same literal as the struct's `#[type_name(...)]` attribute (a test
/// checks it).
#[macro_export]
macro_rules! impl_payload {
    ($ty:ty, $type_name:literal) => {
        impl $crate::Payload for $ty {
            const TYPE_NAME: &'static str = $type_name;

            fn header(&self) -> &$crate::Header {
                &self.header
            }

            fn header_mut(&mut self) -> &mut $crate::Header {
                &mut self.header
            }
        }
    };
}

/// Defines a `#[repr(u8)]` code enum as it is stored in a payload: the payload field is a plain
/// `u8` (a foreign process can write any byte, and an invalid enum discriminant in shared memory
/// would be undefined behaviour), the enum is the typed view of it.
///
/// Generates `code()`, `from_code(u8) -> Option<Self>`, `name()`, `ALL` and `Display`.
/// Codes are stable: append new variants, never renumber.
macro_rules! code_enum {
    (
        $(#[$meta:meta])*
        pub enum $name:ident {
            $( $(#[$vmeta:meta])* $variant:ident = $code:literal => $text:literal, )+
        }
    ) => {
        $(#[$meta])*
        #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
        #[repr(u8)]
        pub enum $name {
            $( $(#[$vmeta])* $variant = $code, )+
        }

        impl $name {
            /// Every variant, in code order.
            pub const ALL: &'static [$name] = &[ $( $name::$variant, )+ ];

            /// The `u8` stored in the payload.
            pub const fn code(self) -> u8 {
                self as u8
            }

            /// The variant for a stored code; `None` for a code this build does not know.
            pub const fn from_code(code: u8) -> Option<Self> {
                match code {
                    $( $code => Some($name::$variant), )+
                    _ => None,
                }
            }

            /// Short lower-case name, for logs and the status CLI.
            pub const fn name(self) -> &'static str {
                match self {
                    $( $name::$variant => $text, )+
                }
            }
        }

        impl core::fmt::Display for $name {
            fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
                f.write_str(self.name())
            }
        }
    };
}
pub(crate) use code_enum;

/// Writes `text` into a fixed NUL-padded UTF-8 buffer, truncated at a character boundary.
/// Returns `true` when the whole text fitted. Allocation-free.
pub fn write_fixed_str<const N: usize>(buf: &mut [u8; N], text: &str) -> bool {
    let mut end = text.len().min(N);
    while !text.is_char_boundary(end) {
        end -= 1;
    }
    buf[..end].copy_from_slice(&text.as_bytes()[..end]);
    buf[end..].fill(0);
    end == text.len()
}

/// Reads a NUL-padded UTF-8 buffer written by [`write_fixed_str`]: the text up to the first NUL,
/// or the longest valid UTF-8 prefix if a foreign writer left invalid bytes. Never panics.
pub fn read_fixed_str(buf: &[u8]) -> &str {
    let len = buf.iter().position(|&b| b == 0).unwrap_or(buf.len());
    let bytes = &buf[..len];
    match core::str::from_utf8(bytes) {
        Ok(s) => s,
        // SAFETY-free fallback: `valid_up_to` marks a prefix that is valid UTF-8.
        Err(e) => core::str::from_utf8(&bytes[..e.valid_up_to()]).unwrap_or(""),
    }
}

/// Serialises a fixed NUL-padded text field as the string [`read_fixed_str`] reads (serde has
/// no impl for arrays longer than 32, and a string is what a log reader wants).
pub fn serialize_fixed_str<S: serde::Serializer, const N: usize>(
    buf: &[u8; N],
    s: S,
) -> Result<S::Ok, S::Error> {
    s.serialize_str(read_fixed_str(buf))
}

/// Reads what [`serialize_fixed_str`] wrote back into the fixed buffer (a recording's replay);
/// a longer text is truncated at a character boundary as [`write_fixed_str`] does.
pub fn deserialize_fixed_str<'de, D: serde::Deserializer<'de>, const N: usize>(
    d: D,
) -> Result<[u8; N], D::Error> {
    let text = <std::borrow::Cow<'de, str> as serde::Deserialize>::deserialize(d)?;
    let mut buf = [0u8; N];
    write_fixed_str(&mut buf, &text);
    Ok(buf)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn monotonic_clock_moves_forward() {
        let a = monotonic_ns();
        let b = monotonic_ns();
        assert!(a > 0);
        assert!(b >= a);
    }

    #[test]
    fn header_age_saturates() {
        let h = Header {
            stamp_ns: 100,
            ..Header::default()
        };
        assert_eq!(h.age_ns(150), 50);
        assert_eq!(h.age_ns(50), 0);
        assert!(!h.is_valid());
    }

    #[test]
    fn fixed_str_truncates_at_char_boundary() {
        let mut buf = [0u8; 5];
        assert!(write_fixed_str(&mut buf, "abc"));
        assert_eq!(read_fixed_str(&buf), "abc");
        // "θθθ" is 6 bytes; only two characters (4 bytes) fit in 5.
        assert!(!write_fixed_str(&mut buf, "θθθ"));
        assert_eq!(read_fixed_str(&buf), "θθ");
        assert_eq!(buf[4], 0);
        // Invalid bytes from a foreign writer: the valid prefix is returned.
        let raw = [b'o', b'k', 0xff, b'x', 0];
        assert_eq!(read_fixed_str(&raw), "ok");
        assert_eq!(read_fixed_str(&[b'a'; 3]), "aaa");
    }
}
