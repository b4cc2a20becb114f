//! `candump -L` logs: `(SECONDS.MICROS) IFACE ID#DATA`, one frame per line (what
//! `candump -L can0 > x.log` writes and `canplayer` reads). The fixtures' bus traffic is
//! kept in this format so a recording from the robot can replace it.

use std::fmt::Write as _;

use porter_canopen::CanFrame;

/// A line of a candump log that is not a frame.
#[derive(Debug, thiserror::Error, PartialEq)]
#[error("candump line {line}: {reason}: {text:?}")]
pub struct CandumpError {
    pub line: usize,
    pub reason: &'static str,
    pub text: String,
}

/// One logged frame: its receive time [ns] and the frame.
pub type Logged = (u64, CanFrame);

/// The log text of `frames` on `iface` (time stamps rounded to the µs, as candump's).
pub fn write(iface: &str, frames: &[Logged]) -> String {
    let mut out = String::with_capacity(frames.len() * 40);
    for (t_ns, f) in frames {
        let us = t_ns / 1_000;
        let _ = writeln!(
            out,
            "({}.{:06}) {iface} {f}",
            us / 1_000_000,
            us % 1_000_000
        );
    }
    out
}

/// The frames of a log. Blank lines and `#` comments are skipped; anything else that is not
/// `(S.U) IFACE ID#DATA` with an 11-bit id and at most 8 data bytes is an error naming its
/// line.
pub fn parse(text: &str) -> Result<Vec<Logged>, CandumpError> {
    let mut frames = Vec::new();
    for (i, raw) in text.lines().enumerate() {
        let line = raw.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let err = |reason| CandumpError {
            line: i + 1,
            reason,
            text: raw.to_owned(),
        };
        let mut parts = line.split_whitespace();
        let (Some(stamp), Some(_iface), Some(frame), None) =
            (parts.next(), parts.next(), parts.next(), parts.next())
        else {
            return Err(err("want three fields: (stamp) iface id#data"));
        };
        let stamp = stamp
            .strip_prefix('(')
            .and_then(|s| s.strip_suffix(')'))
            .ok_or_else(|| err("the stamp is not in parentheses"))?;
        let (secs, micros) = stamp
            .split_once('.')
            .ok_or_else(|| err("the stamp is not SECONDS.MICROS"))?;
        let secs: u64 = secs.parse().map_err(|_| err("bad seconds"))?;
        if micros.len() != 6 {
            return Err(err("the stamp's fraction is not 6 digits"));
        }
        let micros: u64 = micros.parse().map_err(|_| err("bad microseconds"))?;
        let (id, data) = frame
            .split_once('#')
            .ok_or_else(|| err("the frame has no '#'"))?;
        if id.len() != 3 {
            return Err(err("not an 11-bit id (3 hex digits)"));
        }
        let id = u16::from_str_radix(id, 16).map_err(|_| err("the id is not hex"))?;
        if data.len() % 2 != 0 || data.len() > 16 {
            return Err(err("the data is not 0..8 hex bytes"));
        }
        let bytes: Vec<u8> = (0..data.len() / 2)
            .map(|k| u8::from_str_radix(&data[2 * k..2 * k + 2], 16))
            .collect::<Result<_, _>>()
            .map_err(|_| err("the data is not hex"))?;
        let f = CanFrame::new(id, &bytes).map_err(|_| err("not a CAN frame"))?;
        frames.push(((secs * 1_000_000 + micros) * 1_000, f));
    }
    Ok(frames)
}

/// True for a frame the CANopen master sends (the predefined connection set, CiA 301): NMT
/// (0x000), SYNC (0x080), RPDO1–4 (function codes 4, 6, 8, 10: 0x200, 0x300, 0x400, 0x500 +
/// node; the odd codes between are the nodes' TPDOs), SDO requests (0x600 + node) and the
/// master's own heartbeat (`0x700 + master`). Everything else (EMCY, TPDOs, SDO responses,
/// the nodes' heartbeats) comes from a node.
pub fn from_master(id: u16, master: u8) -> bool {
    let function = id >> 7;
    matches!(id, 0x000 | 0x080)
        || matches!(function, 4 | 6 | 8 | 10 | 12) && id & 0x7f != 0
        || id == 0x700 + u16::from(master)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_log_round_trips_to_the_microsecond() {
        let frames = vec![
            (1_000_000_123_456_789, CanFrame::new(0x080, &[]).unwrap()),
            (
                1_000_000_124_000_000,
                CanFrame::new(0x181, &[0x37, 0x00, 0xe8, 0x03]).unwrap(),
            ),
        ];
        let text = write("vcan0", &frames);
        assert_eq!(
            text,
            "(1000000.123456) vcan0 080#\n(1000000.124000) vcan0 181#3700E803\n"
        );
        let back = parse(&text).unwrap();
        assert_eq!(back[0].0, 1_000_000_123_456_000);
        assert_eq!(back[1], frames[1]);
    }

    #[test]
    fn a_bad_line_is_named() {
        let e = parse("# comment\n(1.000000) can0 181#37\n(1.5) can0 181#37\n").unwrap_err();
        assert_eq!(e.line, 3);
        assert_eq!(e.reason, "the stamp's fraction is not 6 digits");
        let e = parse("(1.000000) can0 1811#37\n").unwrap_err();
        assert_eq!(e.reason, "not an 11-bit id (3 hex digits)");
        let e = parse("(1.000000) can0 181#3\n").unwrap_err();
        assert_eq!(e.reason, "the data is not 0..8 hex bytes");
    }

    #[test]
    fn the_master_s_frames_are_told_from_the_nodes() {
        for id in [0x000, 0x080, 0x201, 0x301, 0x403, 0x504, 0x601, 0x77f] {
            assert!(from_master(id, 127), "{id:#x}");
        }
        for id in [0x081, 0x181, 0x284, 0x381, 0x482, 0x581, 0x701, 0x704] {
            assert!(!from_master(id, 127), "{id:#x}");
        }
    }
}
