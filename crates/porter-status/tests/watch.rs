//! `porter-status --watch` as a process. In a pseudo-terminal (120x40) under a scratch root: it
//! says that nothing runs, shows a publisher that starts later (its q_y margin), quits on `q`,
//! Ctrl-C, Esc and SIGTERM with exit 0 and the terminal restored (alternate screen left, cooked
//! mode back). And the command-line errors: `--json`, stdout not a terminal, bad intervals.

use std::fs::File;
use std::io::{Read, Write};
use std::os::fd::{AsRawFd, FromRawFd, OwnedFd};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use porter_topics::{IpcNode, STATE_ESTIMATE, ScratchRoot, StateEstimate, process};

const STATUS: &str = env!("CARGO_BIN_EXE_porter-status");
const CONFIG: &str = porter_config::SHIPPED_CONFIG;
/// Generous: the machine may be loaded.
const WAIT: Duration = Duration::from_secs(30);

struct Pty {
    master: File,
    slave: OwnedFd,
}

fn pty(cols: u16, rows: u16) -> Pty {
    let (mut master, mut slave) = (-1, -1);
    let size = libc::winsize {
        ws_row: rows,
        ws_col: cols,
        ws_xpixel: 0,
        ws_ypixel: 0,
    };
    // SAFETY: valid out-pointers; the name and termios pointers may be null.
    let rc = unsafe {
        libc::openpty(
            &mut master,
            &mut slave,
            std::ptr::null_mut(),
            std::ptr::null(),
            &size,
        )
    };
    assert_eq!(rc, 0, "openpty: {}", std::io::Error::last_os_error());
    // SAFETY: fresh descriptors owned by nobody else.
    unsafe {
        Pty {
            master: File::from_raw_fd(master),
            slave: OwnedFd::from_raw_fd(slave),
        }
    }
}

fn termios(fd: &OwnedFd) -> libc::termios {
    // SAFETY: a zeroed termios filled by tcgetattr on a valid descriptor.
    unsafe {
        let mut t: libc::termios = std::mem::zeroed();
        assert_eq!(libc::tcgetattr(fd.as_raw_fd(), &mut t), 0);
        t
    }
}

/// Everything the child wrote to the terminal, collected by a thread.
struct Screen {
    bytes: Arc<Mutex<Vec<u8>>>,
}

impl Screen {
    fn collect(mut master: File) -> Self {
        let bytes = Arc::new(Mutex::new(Vec::new()));
        let sink = bytes.clone();
        std::thread::spawn(move || {
            let mut buf = [0u8; 4096];
            // Ends with EIO once every slave descriptor is closed (or with the test process).
            while let Ok(n @ 1..) = master.read(&mut buf) {
                sink.lock().unwrap().extend_from_slice(&buf[..n]);
            }
        });
        Self { bytes }
    }

    fn raw(&self) -> Vec<u8> {
        self.bytes.lock().unwrap().clone()
    }

    /// The text with the escape sequences taken out.
    fn text(&self) -> String {
        let raw = self.raw();
        let mut out = Vec::with_capacity(raw.len());
        let mut i = 0;
        while i < raw.len() {
            if raw[i] == 0x1b {
                i += 1;
                if raw.get(i) == Some(&b'[') {
                    i += 1;
                    while i < raw.len() && !(0x40..=0x7e).contains(&raw[i]) {
                        i += 1;
                    }
                }
                i += 1;
            } else {
                out.push(raw[i]);
                i += 1;
            }
        }
        String::from_utf8_lossy(&out).into_owned()
    }

    fn wait_for(&self, needle: &str) {
        let deadline = Instant::now() + WAIT;
        while !self.text().contains(needle) {
            assert!(
                Instant::now() < deadline,
                "no {needle:?} on the screen within {WAIT:?}:\n{}",
                self.text()
            );
            std::thread::sleep(Duration::from_millis(50));
        }
    }
}

fn spawn_watch(root: &ScratchRoot, pty: &Pty) -> Child {
    let (k, v) = root.env();
    let slave = || Stdio::from(pty.slave.try_clone().unwrap());
    Command::new(STATUS)
        .args(["--watch", "--interval", "0.2", "--config", CONFIG])
        .env(k, v)
        .env("TERM", "xterm")
        .stdin(slave())
        .stdout(slave())
        .stderr(slave())
        .spawn()
        .unwrap()
}

fn wait_exit(child: &mut Child) -> std::process::ExitStatus {
    let deadline = Instant::now() + WAIT;
    loop {
        if let Some(status) = child.try_wait().unwrap() {
            return status;
        }
        if Instant::now() > deadline {
            let _ = child.kill();
            panic!("porter-status --watch did not quit within {WAIT:?}");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// The alternate screen was entered, then left after the last frame; cooked mode is back.
fn assert_restored(screen: &Screen, pty: &Pty, before: &libc::termios) {
    let raw = screen.raw();
    let find = |needle: &[u8]| raw.windows(needle.len()).rposition(|w| w == needle);
    let entered = find(b"\x1b[?1049h").expect("alternate screen entered");
    let left = find(b"\x1b[?1049l").expect("alternate screen left");
    assert!(left > entered);
    let after = termios(&pty.slave);
    let cooked = libc::ICANON | libc::ECHO | libc::ISIG;
    assert_eq!(before.c_lflag & cooked, cooked, "the pty starts cooked");
    assert_eq!(
        after.c_lflag & cooked,
        cooked,
        "raw mode is switched off again"
    );
}

#[test]
fn live_view_in_a_terminal() {
    let root = ScratchRoot::new("status-watch");
    let pty = pty(120, 40);
    let before = termios(&pty.slave);
    let screen = Screen::collect(pty.master.try_clone().unwrap());
    let mut child = spawn_watch(&root, &pty);

    screen.wait_for("NOTHING RUNNING: no porter process under");
    screen.wait_for("no safety state received");

    // A stack appears: an estimator publishing q_y = 0.0123 m. The margin 0.08 − 0.0123 shows
    // at a later refresh of the same view.
    let stop = Arc::new(AtomicBool::new(false));
    let publisher = {
        let config = root.config().clone();
        let stop = stop.clone();
        std::thread::spawn(move || {
            let node = IpcNode::open(process::ESTIMATOR, &config).unwrap();
            let est = node.publisher(STATE_ESTIMATE).unwrap();
            while !stop.load(Ordering::Relaxed) {
                let mut e = StateEstimate {
                    q_y: 0.0123,
                    ..StateEstimate::default()
                };
                e.header.set_valid(true);
                est.publish(e).unwrap();
                std::thread::sleep(Duration::from_millis(10));
            }
        })
    };
    screen.wait_for("+0.0677 m");
    screen.wait_for("1 alive");

    (&pty.master).write_all(b"q").unwrap();
    let status = wait_exit(&mut child);
    stop.store(true, Ordering::Relaxed);
    publisher.join().unwrap();
    assert!(status.success(), "{status:?}:\n{}", screen.text());
    assert_restored(&screen, &pty, &before);
}

#[test]
fn ctrl_c_esc_and_sigterm_quit() {
    for (how, key) in [
        ("Ctrl-C", Some(&[0x03u8][..])),
        ("Esc", Some(&b"\x1b"[..])),
        ("SIGTERM", None),
    ] {
        let root = ScratchRoot::new("status-watch-quit");
        let pty = pty(80, 24);
        let before = termios(&pty.slave);
        let screen = Screen::collect(pty.master.try_clone().unwrap());
        let mut child = spawn_watch(&root, &pty);
        // The compact layout at 80x24: the safety line still first.
        screen.wait_for("SAFETY no safety state received");
        match key {
            Some(bytes) => (&pty.master).write_all(bytes).unwrap(),
            // SAFETY: signalling the child this test spawned.
            None => assert_eq!(unsafe { libc::kill(child.id() as i32, libc::SIGTERM) }, 0),
        }
        let status = wait_exit(&mut child);
        assert!(status.success(), "{how}: {status:?}:\n{}", screen.text());
        assert_restored(&screen, &pty, &before);
    }
}

fn status(args: &[&str]) -> std::process::Output {
    Command::new(STATUS)
        .args(["--config", CONFIG])
        .args(args)
        .stdin(Stdio::null())
        .output()
        .unwrap()
}

#[test]
fn command_line_errors() {
    let out = status(&["--watch", "--json"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(
        err.contains("'--watch' cannot be used with '--json'"),
        "{err}"
    );

    // stdout is a pipe here.
    let root = ScratchRoot::new("status-watch-pipe");
    let out = status(&["--watch", "--iox2-root", root.config().root()]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(
        err.contains("porter-status: error:")
            && err.contains("--watch draws on a terminal, and stdout is not one"),
        "{err}"
    );
    assert!(out.stdout.is_empty(), "no screen drawn into the pipe");

    let out = status(&["--interval", "1"]);
    assert_eq!(out.status.code(), Some(2), "--interval needs --watch");

    let out = status(&["--watch", "--interval", "0.01"]);
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("--interval must be in [0.1, 60] s"));

    let out = status(&["--watch", "--window", "30", "--interval", "0.5"]);
    assert_eq!(out.status.code(), Some(1));
    assert!(
        String::from_utf8_lossy(&out.stderr)
            .contains("--window 30 s spans 60 refresh intervals of 0.5 s; with --watch at most 20")
    );

    let out = status(&["--watch", "reset"]);
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("--watch does not apply"));
}
