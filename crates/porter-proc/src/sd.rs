//! systemd's service notification protocol (sd_notify(3)), for `Type=notify` units.
//!
//! Under systemd (`NOTIFY_SOCKET` set) a process says `READY=1` once its ports are open and its
//! first inputs arrived ([`ready`]), keeps a human-readable `STATUS=` line current ([`status`]),
//! and pings `WATCHDOG=1` from its main loop: [`init`] installs the ping as the
//! [`porter_topics::LoopHook`] of every [`porter_topics::run`] loop, at a quarter of the unit's
//! `WatchdogSec=`, so a loop that hangs (or a process that is stopped) stops pinging and systemd
//! kills and restarts it. Without systemd every call is a no-op.
//!
//! Nothing here allocates after [`init`]: messages are formatted into a stack buffer and sent
//! on a socket opened once (the pings come from loops that run at 500 Hz).

use std::fmt;
use std::io::Write;
use std::os::linux::net::SocketAddrExt;
use std::os::unix::net::{SocketAddr, UnixDatagram};
use std::sync::OnceLock;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::Duration;

use porter_topics::{LoopHook, monotonic_ns};

struct Notify {
    socket: UnixDatagram,
    addr: SocketAddr,
    /// Ping period [ns]; 0 when the unit has no watchdog.
    ping_every_ns: u64,
    last_ping_ns: AtomicU64,
    ready: AtomicBool,
}

static NOTIFY: OnceLock<Notify> = OnceLock::new();

/// Longest message sent; a longer STATUS= is cut (at a character boundary).
const MAX_MESSAGE: usize = 480;

/// What [`init`] found.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Supervision {
    /// No `NOTIFY_SOCKET`: not started by systemd as `Type=notify`.
    None,
    /// Under systemd, with the watchdog ping period if the unit has `WatchdogSec=`.
    Systemd { ping_every: Option<Duration> },
}

/// Reads `NOTIFY_SOCKET`, `WATCHDOG_USEC` and `WATCHDOG_PID`, opens the socket, and installs
/// the watchdog ping as the main loops' hook. Call once at start (`porter_proc::main` does).
pub fn init() -> Result<Supervision, String> {
    let Some(path) = std::env::var_os("NOTIFY_SOCKET") else {
        return Ok(Supervision::None);
    };
    let path = path.to_string_lossy().into_owned();
    let addr = if let Some(name) = path.strip_prefix('@') {
        SocketAddr::from_abstract_name(name.as_bytes())
    } else {
        SocketAddr::from_pathname(&path)
    }
    .map_err(|e| format!("NOTIFY_SOCKET={path}: {e}"))?;
    let socket = UnixDatagram::unbound().map_err(|e| format!("notify socket: {e}"))?;
    socket
        .set_nonblocking(true)
        .map_err(|e| format!("notify socket: {e}"))?;
    let watchdog_usec = watchdog_usec(
        std::env::var("WATCHDOG_USEC").ok().as_deref(),
        std::env::var("WATCHDOG_PID").ok().as_deref(),
        std::process::id(),
    )?;
    let ping_every_ns = watchdog_usec.map_or(0, |us| us * 1000 / 4);
    let _ = NOTIFY.set(Notify {
        socket,
        addr,
        ping_every_ns,
        last_ping_ns: AtomicU64::new(0),
        ready: AtomicBool::new(false),
    });
    let ping_every = (ping_every_ns > 0).then(|| Duration::from_nanos(ping_every_ns));
    if let Some(every) = ping_every {
        porter_topics::set_loop_hook(LoopHook {
            every,
            on_turn: alive,
        });
    }
    Ok(Supervision::Systemd { ping_every })
}

/// The unit's watchdog period [µs] when it applies to this process (sd_watchdog_enabled(3)).
fn watchdog_usec(usec: Option<&str>, pid: Option<&str>, me: u32) -> Result<Option<u64>, String> {
    let Some(usec) = usec else { return Ok(None) };
    let usec: u64 = usec
        .trim()
        .parse()
        .map_err(|_| format!("WATCHDOG_USEC={usec:?} is not a number of microseconds"))?;
    if let Some(pid) = pid
        && pid.trim().parse::<u32>().ok() != Some(me)
    {
        // Meant for another process (a parent that exec'd us without passing it on).
        return Ok(None);
    }
    Ok((usec > 0).then_some(usec))
}

fn send(msg: &[u8]) {
    if let Some(n) = NOTIFY.get() {
        // A full socket buffer (systemd busy) loses one message; the next turn sends again.
        let _ = n.socket.send_to_addr(msg, &n.addr);
    }
}

/// Formats `prefix` + `args` into a stack buffer (cut at [`MAX_MESSAGE`]) and sends it.
fn send_fmt(prefix: &[u8], args: fmt::Arguments<'_>) {
    if NOTIFY.get().is_none() {
        return;
    }
    let mut buf = [0u8; MAX_MESSAGE];
    let len = format_into(&mut buf, prefix, args);
    send(&buf[..len]);
}

/// `prefix` then `args` into `buf`; returns the length written, cut at a UTF-8 boundary and
/// with newlines in the text replaced (a newline would start another assignment).
fn format_into(buf: &mut [u8], prefix: &[u8], args: fmt::Arguments<'_>) -> usize {
    let n = prefix.len().min(buf.len());
    buf[..n].copy_from_slice(&prefix[..n]);
    let mut cursor = std::io::Cursor::new(&mut buf[n..]);
    let _ = cursor.write_fmt(args); // a full buffer cuts the text
    let mut len = n + cursor.position() as usize;
    while std::str::from_utf8(&buf[n..len]).is_err() {
        len -= 1;
    }
    for b in &mut buf[n..len] {
        if *b == b'\n' {
            *b = b' ';
        }
    }
    len
}

/// `READY=1` with a STATUS= line; only the first call counts.
pub fn ready(args: fmt::Arguments<'_>) {
    let Some(n) = NOTIFY.get() else { return };
    if n.ready.swap(true, Ordering::Relaxed) {
        return;
    }
    // Logged first: the journal then shows this line before systemd's "Started".
    tracing::info!(status = %args, "telling systemd READY");
    send_fmt(b"READY=1\nSTATUS=", args);
}

/// Whether [`ready`] was called.
pub fn is_ready() -> bool {
    NOTIFY
        .get()
        .is_some_and(|n| n.ready.load(Ordering::Relaxed))
}

/// A new `STATUS=` line (what `systemctl status` shows). Call on transitions, not per sample.
pub fn status(args: fmt::Arguments<'_>) {
    send_fmt(b"STATUS=", args);
}

/// `STOPPING=1`: the process is shutting down cleanly.
pub fn stopping() {
    send(b"STOPPING=1");
}

/// `WATCHDOG=1` when a ping is due; the main loops' hook (see the module docs).
pub fn alive() {
    let Some(n) = NOTIFY.get() else { return };
    if n.ping_every_ns == 0 {
        return;
    }
    let now = monotonic_ns();
    let last = n.last_ping_ns.load(Ordering::Relaxed);
    if last == 0 || now.saturating_sub(last) >= n.ping_every_ns {
        n.last_ping_ns.store(now, Ordering::Relaxed);
        send(b"WATCHDOG=1");
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_watchdog_applies_only_to_its_own_pid() {
        assert_eq!(watchdog_usec(None, None, 7), Ok(None));
        assert_eq!(watchdog_usec(Some("2000000"), None, 7), Ok(Some(2_000_000)));
        assert_eq!(
            watchdog_usec(Some("2000000"), Some("7"), 7),
            Ok(Some(2_000_000))
        );
        assert_eq!(watchdog_usec(Some("2000000"), Some("8"), 7), Ok(None));
        assert_eq!(watchdog_usec(Some("0"), None, 7), Ok(None));
        assert!(
            watchdog_usec(Some("2s"), None, 7)
                .unwrap_err()
                .contains("WATCHDOG_USEC")
        );
    }

    #[test]
    fn messages_are_cut_at_a_character_and_keep_one_line() {
        let mut buf = [0u8; 16];
        let n = format_into(&mut buf, b"STATUS=", format_args!("ok\nnow"));
        assert_eq!(&buf[..n], b"STATUS=ok now");
        // "ééééé" is 10 bytes; 9 fit after the prefix: cut to 4 whole characters.
        let n = format_into(&mut buf, b"STATUS=", format_args!("ééééé"));
        assert_eq!(std::str::from_utf8(&buf[..n]).unwrap(), "STATUS=éééé");
    }

    /// A real datagram socket standing in for systemd's: what the process sends arrives.
    #[test]
    fn ready_status_and_pings_reach_the_socket() {
        let dir = std::env::temp_dir().join(format!("porter-sd-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("notify");
        let _ = std::fs::remove_file(&path);
        let systemd = UnixDatagram::bind(&path).unwrap();
        systemd
            .set_read_timeout(Some(Duration::from_secs(2)))
            .unwrap();
        // SAFETY: this test binary's only test touching these variables; set before init reads them.
        unsafe {
            std::env::set_var("NOTIFY_SOCKET", &path);
            std::env::set_var("WATCHDOG_USEC", "400000");
            std::env::set_var("WATCHDOG_PID", std::process::id().to_string());
        }
        assert_eq!(
            init(),
            Ok(Supervision::Systemd {
                ping_every: Some(Duration::from_millis(100))
            })
        );
        let mut buf = [0u8; 512];
        let mut recv = || {
            let n = systemd.recv(&mut buf).unwrap();
            String::from_utf8(buf[..n].to_vec()).unwrap()
        };
        ready(format_args!("estimating, {} frames", 3));
        assert_eq!(recv(), "READY=1\nSTATUS=estimating, 3 frames");
        ready(format_args!("again"));
        status(format_args!("sensor frames stopped"));
        assert_eq!(
            recv(),
            "STATUS=sensor frames stopped",
            "a second READY is not sent"
        );
        alive();
        assert_eq!(recv(), "WATCHDOG=1");
        alive(); // within the 100 ms period: nothing
        std::thread::sleep(Duration::from_millis(110));
        alive();
        assert_eq!(recv(), "WATCHDOG=1");
        systemd.set_nonblocking(true).unwrap();
        assert!(systemd.recv(&mut buf).is_err(), "exactly two pings");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
