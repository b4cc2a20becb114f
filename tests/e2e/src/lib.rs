//! Harness for porter's end-to-end tests on vcan: start real processes (the simulated robot,
//! canio, ...) on a private iceoryx2 root, watch the bus with a raw socket of our own, and
//! stop everything we started, by PID, whatever happens.
//!
//! These tests need SocketCAN: they are `#[ignore]`d under a plain `cargo test` and run by
//! `tests/vcan/run-tests` through `tests/vcan/with-vcan` (host vcan or a throwaway VM).
//! Emulation runs ~4.5× slower than the host: every wait here is a bounded poll, never a
//! fixed sleep that assumes a speed.

use std::fs::File;
use std::os::fd::AsRawFd;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use porter_canbus::{CanBus, Rx};
use porter_canopen::CanFrame;
pub use porter_topics::{ScratchRoot, monotonic_ns};

/// The vcan interface the tests use (created by the runner).
pub fn iface() -> String {
    std::env::var("PORTER_TEST_IFACE").unwrap_or_else(|_| "vcan0".into())
}

/// Where the binaries under test are: `PORTER_BIN_DIR`, else the profile directory this test
/// binary was built into (`target/<profile>/deps/<test>` → `target/<profile>/`: a debug test
/// never runs stale release binaries, whose payload types may be older), else the workspace's
/// target/release, else target/debug.
pub fn bin(name: &str) -> PathBuf {
    if let Some(dir) = std::env::var_os("PORTER_BIN_DIR") {
        return Path::new(&dir).join(name);
    }
    if let Ok(exe) = std::env::current_exe()
        && let Some(profile_dir) = exe.parent().and_then(Path::parent)
        && profile_dir.join(name).is_file()
    {
        return profile_dir.join(name);
    }
    let target = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../target");
    for profile in ["release", "debug"] {
        let p = target.join(profile).join(name);
        if p.is_file() {
            return p;
        }
    }
    target.join("release").join(name)
}

/// The workspace's shipped configuration.
pub fn config_path() -> PathBuf {
    PathBuf::from(porter_config::SHIPPED_CONFIG)
}

/// Timeouts the vcan suite runs with, widened from the shipped ones.
///
/// The machines these tests run on (developers' and CI's) are shared VMs whose scheduler stalls
/// a process for up to ~80 ms on the host and ~180 ms in the emulated guest about once a second
/// (a plain 1 ms sleep loop shows it; docs/vcan.md). The shipped 20 ms RPDO timeout would trip
/// on every stall. Each test asserts its reaction against these configured values.
pub const TEST_TIMEOUTS: [(&str, &str); 14] = [
    ("drive_rpdo_timeout_ms", "300"),
    ("drive_heartbeat_consumer_ms", "400"),
    ("node_heartbeat_timeout_ms", "500"),
    ("command_stale_cycles", "200"),
    ("tpdo_missing_cycles", "150"),
    // The whole stack: a stalled process must not reset the estimator's filters or disable
    // the drives (which latches canio's quick stop) on the shipped real-time deadlines.
    ("max_gap_periods", "100.0"),
    ("hold_periods", "50.0"),
    ("estimate_stale_periods", "100.0"),
    ("reference_stale_samples", "4.0"),
    ("motion_stale", "1.0"),
    ("estimate_max_age", "0.2"),
    // The watchdog: a stalled process is not dead (docs/safety.md gives the reaction times
    // measured with these).
    ("deadline_floor", "0.5"),
    ("imu_lost_after", "0.5"),
    // A loaded host starves the guest's processes to under half their rate for seconds.
    ("rate_tolerance", "0.9"),
];

/// How late a process may act on a deadline here because of those stalls [ms].
pub const SCHEDULING_SLACK_MS: f64 = 200.0;

/// In the emulated guest (`PORTER_IN_VM=1`) the whole stack runs at half the shipped rates:
/// SYNC and the inner loops at 250 Hz, the plant at 500 Hz. At the shipped 500 Hz / 1 kHz the
/// six processes overload the guest's two emulated CPUs, the inner loops stall for tens of ms
/// and the posture drive holds a saturated torque through the stall (the robot behaves, but
/// not as the real-time robot would). The roll loop (ω_e = 25 rad/s) still runs 60× faster
/// than its bandwidth. On a host with vcan the shipped rates stay.
///
/// The MPC runs as shipped: its working-set step (~0.1 ms on the host, `cargo bench -p
/// porter-mpc`) replaced the complete QP that took 26–100 ms there, longer than Ts, and made
/// the guest run it without iterative refinement and at 2 constraint points per Ts.
pub const GUEST_RATES: [(&str, &str); 2] = [("control_rate_hz", "250.0"), ("rate_hz", "500.0")];

/// A configuration text with another MPC preset active (`preset = ...` of [mpc]).
pub fn with_preset(text: &str, preset: &str) -> String {
    let start = text.find("\npreset = ").expect("mpc.preset in the config") + 1;
    let end = start + text[start..].find('\n').unwrap();
    let mut t = text.to_owned();
    t.replace_range(start..end, &format!("preset = \"{preset}\""));
    t
}

/// True inside the vcan runner's VM.
pub fn in_guest() -> bool {
    std::env::var("PORTER_IN_VM").is_ok_and(|v| v == "1")
}

/// The simulator's sensors without noise and bias: the bus tests check values to the
/// protocol's LSB (a torque round trip), which is the protocol's business, not the sensors'.
pub const IDEAL_SENSORS: [(&str, &str); 7] = [
    ("imu_rate_noise", "0.0"),
    ("imu_rate_bias", "[0.0, 0.0, 0.0]"),
    ("imu_accel_noise", "0.0"),
    ("imu_accel_bias", "[0.0, 0.0, 0.0]"),
    ("encoder_noise", "0.0"),
    ("velocity_noise", "0.0"),
    ("torque_noise", "0.0"),
];

/// The bus tests' configuration (vcan_canio), written into `dir`; returns its path. On the
/// instruction-count rig: the shipped file with every deadline and the real-time scheduling as
/// shipped, and [`IDEAL_SENSORS`]. Elsewhere (the host's clock, which stalls processes for up
/// to ~200 ms): [`TEST_TIMEOUTS`] and [`IDEAL_SENSORS`], at the normal scheduler.
pub fn write_test_config(dir: &Path) -> PathBuf {
    if on_icount_rig() {
        write_checked(
            dir,
            &set_keys(
                &shipped_text(),
                &IDEAL_SENSORS,
                "ideal sensors for the bus tests",
            ),
        )
    } else {
        write_config_with(dir, &IDEAL_SENSORS)
    }
}

/// The stall probe's p99 wake-up lateness of 1 ms sleeps in the guest the tests run in [ms]
/// (tests/e2e/src/bin/stall_probe.rs, run by tests/vcan/run-tests before the tests;
/// `PORTER_STALL_PROBE` names its JSON), with the reason when it cannot be read.
pub fn stall_probe_p99_ms() -> anyhow::Result<f64> {
    let path = std::env::var("PORTER_STALL_PROBE").context(
        "PORTER_STALL_PROBE is not set: run the vcan tests through tests/vcan/run-tests",
    )?;
    let text = std::fs::read_to_string(&path).with_context(|| format!("reading {path}"))?;
    let j: serde_json::Value =
        serde_json::from_str(&text).with_context(|| format!("parsing {path}"))?;
    j["late_p99_ms"]
        .as_f64()
        .with_context(|| format!("{path}: no number late_p99_ms"))
}

/// How late a process may act on a deadline where the tests run [ms]: on the
/// instruction-count rig the stall probe's p99 (measured at the suite's start); elsewhere
/// [`SCHEDULING_SLACK_MS`], the host clock's stalls.
pub fn scheduling_slack_ms() -> f64 {
    if on_icount_rig() {
        stall_probe_p99_ms().unwrap_or_else(|e| panic!("the rig's stall probe: {e:#}"))
    } else {
        SCHEDULING_SLACK_MS
    }
}

/// The configuration of the whole-stack tests. On the instruction-count rig
/// ([`on_icount_rig`]): the spec, [`write_spec_config`] (the shipped file with every deadline
/// and the real-time scheduling as shipped, at [`GUEST_RATES`]). Elsewhere (the host's clock,
/// which stalls processes for up to ~200 ms): [`TEST_TIMEOUTS`], the shipped sensor noise, the
/// normal scheduler, and [`GUEST_RATES`] in a guest.
pub fn write_stack_config(dir: &Path) -> PathBuf {
    if on_icount_rig() {
        write_spec_config(dir, None)
    } else {
        write_config_with(dir, if in_guest() { &GUEST_RATES } else { &[] })
    }
}

/// [`write_stack_config`] with the shipped rates and real-time scheduling also in the guest
/// (the instruction-count guest of tests/perf/gate: there the chain's processes at their
/// SCHED_FIFO priorities are not time-sliced with the watchdog's node scan, which takes ~7 ms
/// of its 1-GIPS core every 0.5 s). The simulated robot there at the normal scheduler: above
/// the stack its step lands between the last TPDO and canio's frame, at a phase that differs
/// from run to run (the chain's p99 measured 102 and 117 µs in two runs), and the gate
/// measures the product's chain, not the simulator (standing still, the robot needs no more).
pub fn write_stack_config_shipped(dir: &Path) -> PathBuf {
    let text = with_overrides(&shipped_text(), &[]);
    let start = text.find("\n[realtime.sim]").expect("[realtime.sim]") + 1;
    let end = text[start + 1..]
        .find("\n[")
        .map_or(text.len(), |i| start + 1 + i);
    let sim = without_realtime(&format!("\n{}", &text[start..end]));
    let text = format!(
        "{}{}{}",
        &text[..start],
        sim.trim_start_matches('\n'),
        &text[end..]
    );
    write_checked(dir, &text)
}

/// The shipped configuration's text.
fn shipped_text() -> String {
    std::fs::read_to_string(config_path()).expect("shipped config")
}

/// Writes `text` as `dir`/porter.toml, checks it loads, returns its path.
fn write_checked(dir: &Path, text: &str) -> PathBuf {
    let path = dir.join("porter.toml");
    std::fs::write(&path, text).unwrap();
    porter_config::Config::load(&path).expect("the test config is valid");
    path
}

/// True on the instruction-count rig (`PORTER_RIG=icount`, set by tests/vcan/run-tests for the
/// tests it runs there): qemu's `-icount shift=0,sleep=off` guest, one 1-GIPS core whose clock
/// is its instruction count. The host's load cannot stall it (the perf gate measured its
/// figures within 0.03 % with both host cores busy), so a late process there is the stack's
/// own: the tests judged there assert the spec, with the shipped deadlines.
pub fn on_icount_rig() -> bool {
    std::env::var("PORTER_RIG").is_ok_and(|v| v == "icount")
}

/// The configuration of the tests judged at the spec: the shipped file as it is — every
/// deadline and the real-time scheduling as shipped (the processes run as root in the guest)
/// — at [`GUEST_RATES`] in a guest (one emulated core does not carry the 500 Hz stack and the
/// MPC: measured in the instruction-count guest, the estimate came at 160 of 500 Hz and the
/// robot tipped over standing); `preset` as the MPC's design.
pub fn write_spec_config(dir: &Path, preset: Option<&str>) -> PathBuf {
    write_spec_config_with(dir, preset, &[], "")
}

/// [`write_spec_config`] with `keys` (key, value) set, the first line `key = ...` of each
/// replaced and commented with `why`: what the scenario changes (e.g. the plant's bag), not a
/// deadline.
pub fn write_spec_config_with(
    dir: &Path,
    preset: Option<&str>,
    keys: &[(&str, &str)],
    why: &str,
) -> PathBuf {
    let shipped = shipped_text();
    let mut text = if in_guest() {
        set_keys(
            &shipped,
            &GUEST_RATES,
            "the emulated guest's rates (porter-e2e GUEST_RATES)",
        )
    } else {
        shipped
    };
    if let Some(p) = preset {
        text = with_preset(&text, p);
    }
    if !keys.is_empty() {
        text = set_keys(&text, keys, why);
    }
    write_checked(dir, &text)
}

/// `text` (a porter.toml) with [`TEST_TIMEOUTS`] and then `extra` (key, value) applied: the
/// first line `key = ...` of each key is replaced.
pub fn with_overrides(text: &str, extra: &[(&str, &str)]) -> String {
    let pairs: Vec<(&str, &str)> = TEST_TIMEOUTS.iter().chain(extra).copied().collect();
    set_keys(text, &pairs, "widened for the vcan suite")
}

/// `text` (a porter.toml) with the first line `key = ...` of each key replaced by `key = value
/// # why`.
fn set_keys(text: &str, pairs: &[(&str, &str)], why: &str) -> String {
    let mut text = text.to_owned();
    for &(key, value) in pairs {
        let start = text
            .find(&format!("\n{key} = "))
            .unwrap_or_else(|| panic!("{key} in the config"))
            + 1;
        let end = start + text[start..].find('\n').unwrap();
        text.replace_range(start..end, &format!("{key} = {value}   # {why}"));
    }
    text
}

/// The `[realtime.*]` tables set to the normal scheduler: the suites' timing figures were
/// measured that way, and real-time priorities for every process of a test (as root in the
/// guest) would starve the test's own threads. The systemd guest test runs the shipped ones.
pub fn without_realtime(text: &str) -> String {
    let start = text
        .find("\n[realtime.")
        .expect("[realtime.*] in the shipped config");
    let (head, tables) = text.split_at(start);
    let tables: String = tables
        .lines()
        .map(|l| {
            let key = l.split('=').next().unwrap_or("").trim();
            match key {
                "policy" => "policy = \"other\"".to_owned(),
                "priority" => "priority = 0".to_owned(),
                "lock_memory" => "lock_memory = false".to_owned(),
                _ => l.to_owned(),
            }
        })
        .collect::<Vec<_>>()
        .join("\n");
    format!("{head}{tables}\n")
}

fn write_config_with(dir: &Path, extra: &[(&str, &str)]) -> PathBuf {
    write_checked(
        dir,
        &without_realtime(&with_overrides(&shipped_text(), extra)),
    )
}

/// A process we started; SIGTERM then SIGKILL on drop, and its stderr kept for the failure
/// message.
pub struct Proc {
    pub name: String,
    child: Option<Child>,
    pub log: PathBuf,
}

impl Proc {
    /// Starts `bin(name)` with `args`, joined to `root`, stderr and stdout to a log file.
    pub fn spawn(
        name: &str,
        args: &[&str],
        root: &ScratchRoot,
        logdir: &Path,
    ) -> anyhow::Result<Proc> {
        Self::spawn_as(name, name, args, root, logdir)
    }

    /// [`Proc::spawn`] with its own log name (`<log_name>.log`), for two processes of one binary.
    pub fn spawn_as(
        log_name: &str,
        name: &str,
        args: &[&str],
        root: &ScratchRoot,
        logdir: &Path,
    ) -> anyhow::Result<Proc> {
        let log = logdir.join(format!("{log_name}.log"));
        let file = File::create(&log)?;
        let (k, v) = root.env();
        let child = Command::new(bin(name))
            .args(args)
            .env(k, v)
            .env(
                "RUST_LOG",
                std::env::var("RUST_LOG").unwrap_or_else(|_| "info".into()),
            )
            .env_remove("PORTER_CONFIG")
            .stdin(Stdio::null())
            .stdout(file.try_clone()?)
            .stderr(file)
            .spawn()
            .with_context(|| format!("starting {}", bin(name).display()))?;
        Ok(Proc {
            name: log_name.to_owned(),
            child: Some(child),
            log,
        })
    }

    pub fn pid(&self) -> i32 {
        self.child.as_ref().map_or(0, |c| c.id() as i32)
    }

    /// Sends a signal to this process (and only it).
    pub fn signal(&self, sig: i32) {
        if let Some(c) = &self.child {
            // SAFETY: plain syscall on a pid we own (our child, not yet reaped).
            unsafe {
                libc::kill(c.id() as i32, sig);
            }
        }
    }

    /// `Some(code)` once it has exited (signal deaths as 128 + n).
    pub fn try_exit(&mut self) -> Option<i32> {
        use std::os::unix::process::ExitStatusExt;
        let c = self.child.as_mut()?;
        match c.try_wait() {
            Ok(Some(st)) => Some(st.code().unwrap_or_else(|| 128 + st.signal().unwrap_or(0))),
            _ => None,
        }
    }

    /// Waits up to `timeout` for the exit code.
    pub fn wait_exit(&mut self, timeout: Duration) -> Option<i32> {
        let t0 = Instant::now();
        while t0.elapsed() < timeout {
            if let Some(c) = self.try_exit() {
                return Some(c);
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        None
    }

    /// SIGTERM, wait, SIGKILL if needed; returns the exit code.
    pub fn stop(&mut self) -> Option<i32> {
        if let Some(code) = self.try_exit() {
            self.child = None;
            return Some(code);
        }
        self.signal(libc::SIGTERM);
        let code = self.wait_exit(Duration::from_secs(10)).or_else(|| {
            self.signal(libc::SIGKILL);
            self.wait_exit(Duration::from_secs(5))
        });
        self.child = None;
        code
    }

    pub fn log_text(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }

    /// Waits until the log contains `needle`.
    pub fn wait_log(&self, needle: &str, timeout: Duration) -> anyhow::Result<()> {
        let t0 = Instant::now();
        while t0.elapsed() < timeout {
            if self.log_text().contains(needle) {
                return Ok(());
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        bail!(
            "{} did not log {needle:?} within {timeout:?}; log:\n{}",
            self.name,
            self.log_text()
        )
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        if self.child.is_some() {
            self.stop();
        }
    }
}

/// One frame seen on the bus, with the kernel's receive time on the monotonic clock.
#[derive(Debug, Clone, Copy)]
pub struct Seen {
    pub t_ns: u64,
    pub frame: CanFrame,
}

/// Records every data frame on the bus from a raw socket of the test's own.
pub struct Sniffer {
    frames: Arc<Mutex<Vec<Seen>>>,
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
}

impl Sniffer {
    pub fn start(iface: &str) -> anyhow::Result<Sniffer> {
        let bus = CanBus::open(iface)?;
        let frames = Arc::new(Mutex::new(Vec::with_capacity(1 << 20)));
        let stop = Arc::new(AtomicBool::new(false));
        let (f, s) = (frames.clone(), stop.clone());
        let thread = std::thread::spawn(move || {
            let mut pfd = libc::pollfd {
                fd: bus.as_raw_fd(),
                events: libc::POLLIN,
                revents: 0,
            };
            while !s.load(Ordering::Relaxed) {
                // SAFETY: one valid pollfd.
                unsafe { libc::poll(&mut pfd, 1, 20) };
                loop {
                    match bus.recv() {
                        Ok(Some(Rx::Frame(frame))) => f.lock().unwrap().push(Seen {
                            t_ns: kernel_rx_ns(pfd.fd).unwrap_or_else(monotonic_ns),
                            frame,
                        }),
                        Ok(Some(_)) => {}
                        Ok(None) => break,
                        // The interface is down (a test took it down): poll reports the error
                        // at once, so back off instead of spinning.
                        Err(_) => {
                            std::thread::sleep(Duration::from_millis(10));
                            break;
                        }
                    }
                }
            }
        });
        Ok(Sniffer {
            frames,
            stop,
            thread: Some(thread),
        })
    }

    /// A copy of what was seen so far.
    pub fn snapshot(&self) -> Vec<Seen> {
        self.frames.lock().unwrap().clone()
    }

    /// Frames with this COB-ID seen at or after `since_ns`.
    pub fn with_id(&self, id: u16, since_ns: u64) -> Vec<Seen> {
        self.frames
            .lock()
            .unwrap()
            .iter()
            .filter(|s| s.frame.id() == id && s.t_ns >= since_ns)
            .copied()
            .collect()
    }

    /// Waits for a frame matching `pred` seen at or after `since_ns`. Scans each frame once
    /// (the guest's CPU is scarce: rescanning the whole recording every poll starved the
    /// processes under test).
    pub fn wait_for(
        &self,
        since_ns: u64,
        timeout: Duration,
        pred: impl Fn(&CanFrame) -> bool,
    ) -> Option<Seen> {
        let t0 = Instant::now();
        let mut next = 0;
        while t0.elapsed() < timeout {
            {
                let frames = self.frames.lock().unwrap();
                if let Some(s) = frames[next..]
                    .iter()
                    .find(|s| s.t_ns >= since_ns && pred(&s.frame))
                {
                    return Some(*s);
                }
                next = frames.len();
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        None
    }
}

/// The kernel's receive time of the frame just read from `fd` (`SIOCGSTAMPNS`), moved from
/// CLOCK_REALTIME onto the monotonic clock the tests compare with. A stamp taken when the
/// sniffer thread gets to read is late by however long the (emulated) machine stalled it: a
/// 15 ms stall made a drive's 300 ms RPDO timeout look like 285 ms.
fn kernel_rx_ns(fd: i32) -> Option<u64> {
    const SIOCGSTAMPNS: libc::c_ulong = 0x8907;
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: SIOCGSTAMPNS writes one timespec; fd is the sniffer's open CAN socket.
    if unsafe { libc::ioctl(fd, SIOCGSTAMPNS as _, &mut ts) } != 0 {
        return None;
    }
    let rx_real = ts.tv_sec as i128 * 1_000_000_000 + ts.tv_nsec as i128;
    let mut now = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime writes one timespec.
    unsafe { libc::clock_gettime(libc::CLOCK_REALTIME, &mut now) };
    let now_real = now.tv_sec as i128 * 1_000_000_000 + now.tv_nsec as i128;
    let age = now_real - rx_real;
    // A stamp in the future or older than 10 s is not this frame's (clock stepped): unusable.
    if !(0..10_000_000_000).contains(&age) {
        return None;
    }
    Some(monotonic_ns().saturating_sub(age as u64))
}

impl Drop for Sniffer {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// A temporary directory for a test's logs, kept on failure (its path is printed).
///
/// Under `PORTER_TEST_LOGDIR` if set: the runner points it at a tmpfs in the VM, because each
/// log line written through the VM's shared filesystem is a round trip to the host.
pub fn logdir(test: &str) -> PathBuf {
    let base =
        std::env::var_os("PORTER_TEST_LOGDIR").map_or_else(std::env::temp_dir, PathBuf::from);
    let d = base.join(format!("porter-e2e-{test}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Copies a test's output directory to `$PORTER_TEST_ARTIFACTS/<name>` when that is set (the
/// runner points it at the host's target/e2e-artifacts: the logs and recordings of a run in
/// the VM would vanish with its tmpfs). Best effort: a failed copy is reported, not fatal.
pub fn keep_artifacts(dir: &Path, name: &str) {
    let Some(base) = std::env::var_os("PORTER_TEST_ARTIFACTS") else {
        return;
    };
    let dst = Path::new(&base).join(name);
    let _ = std::fs::remove_dir_all(&dst);
    fn copy(src: &Path, dst: &Path) -> std::io::Result<()> {
        std::fs::create_dir_all(dst)?;
        for e in std::fs::read_dir(src)? {
            let e = e?;
            let to = dst.join(e.file_name());
            if e.file_type()?.is_dir() {
                copy(&e.path(), &to)?;
            } else {
                std::fs::copy(e.path(), &to)?;
            }
        }
        Ok(())
    }
    match copy(dir, &dst) {
        Ok(()) => println!("artifacts of {name}: {}", dst.display()),
        Err(e) => println!("artifacts of {name}: copy to {} failed: {e}", dst.display()),
    }
}

/// Polls `f` until it returns Some, for at most `timeout`.
pub fn poll_until<T>(timeout: Duration, mut f: impl FnMut() -> Option<T>) -> Option<T> {
    let t0 = Instant::now();
    loop {
        if let Some(v) = f() {
            return Some(v);
        }
        if t0.elapsed() >= timeout {
            return None;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
}

/// Percentile of a sorted slice.
pub fn percentile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    sorted[((sorted.len() - 1) as f64 * p).round() as usize]
}

/// A SYNC gap this many periods long or longer is the machine freezing the process (host
/// stalls of ~80 ms and guest stalls of ~180 ms are seen here), not canio falling behind: its
/// loop never blocks, so on its own it slips by a cycle or two at most.
pub const MACHINE_STALL_PERIODS: usize = 10;

/// SYNC timing over a window, read against the SYNC grid.
///
/// canio keeps SYNC on a fixed grid and skips the cycles a scheduling stall swallows, so each
/// SYNC's grid index is round((t − t_first)/T) and the producer's mean period is the slope over
/// the window; the skipped cycles are counted separately.
#[derive(Debug, Clone, Copy)]
pub struct SyncStats {
    pub count: usize,
    /// Mean period on the grid [µs].
    pub mean_us: f64,
    /// Mean of the gaps actually seen [µs] (stalls included).
    pub raw_mean_us: f64,
    pub skipped: usize,
    /// Of `skipped`, the cycles lost in gaps shorter than [`MACHINE_STALL_PERIODS`] periods:
    /// canio falling behind, rather than the whole machine (or the emulated guest) freezing.
    pub skipped_short: usize,
    pub p50_us: f64,
    pub p99_us: f64,
    pub max_us: f64,
}

impl SyncStats {
    pub fn of(times_ns: &[u64], nominal_ns: f64) -> SyncStats {
        assert!(times_ns.len() >= 2, "need at least two SYNCs");
        let span = (times_ns[times_ns.len() - 1] - times_ns[0]) as f64;
        let k_last = (span / nominal_ns).round();
        let mut gaps: Vec<f64> = times_ns
            .windows(2)
            .map(|w| (w[1] - w[0]) as f64 / 1e3)
            .collect();
        // The cycles swallowed by the long gaps; the rest of `skipped` fell in short ones. (Not
        // a per-gap count of the short gaps: the receiver's own jitter bunches SYNCs, a 1.6-period
        // gap followed by a 0.4-period one, and rounding each would count skips that the grid
        // shows were not there.)
        let skipped_long: usize = gaps
            .iter()
            .map(|g| (g * 1e3 / nominal_ns).round() as usize)
            .filter(|&n| n >= MACHINE_STALL_PERIODS)
            .map(|n| n - 1)
            .sum();
        let skipped = (k_last as usize + 1).saturating_sub(times_ns.len());
        gaps.sort_by(f64::total_cmp);
        SyncStats {
            count: times_ns.len(),
            mean_us: span / k_last / 1e3,
            raw_mean_us: span / (times_ns.len() - 1) as f64 / 1e3,
            skipped,
            skipped_short: skipped.saturating_sub(skipped_long),
            p50_us: percentile(&gaps, 0.5),
            p99_us: percentile(&gaps, 0.99),
            max_us: gaps[gaps.len() - 1],
        }
    }
}

impl std::fmt::Display for SyncStats {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "mean period {:.2} µs on the grid, {} SYNCs, {} cycles skipped by stalls, {} of them in short gaps (mean of the gaps seen {:.2} µs); gaps p50 {:.0} µs, p99 {:.0} µs, max {:.0} µs",
            self.mean_us,
            self.count,
            self.skipped,
            self.skipped_short,
            self.raw_mean_us,
            self.p50_us,
            self.p99_us,
            self.max_us
        )
    }
}

/// The stack's processes (the launcher's list, `porter_sim::up::stack`), each a [`Proc`].
pub struct Stack {
    pub procs: Vec<Proc>,
}

impl Stack {
    /// Starts the processes in the order given by `order` (indices into the launcher's list),
    /// each with `--config cfg` and the launcher's arguments.
    pub fn start(root: &ScratchRoot, dir: &Path, cfg: &Path, order: &[usize]) -> Stack {
        let all = porter_sim::up::stack(&iface(), "mpc");
        let mut procs = Vec::new();
        for &i in order {
            procs.push(Self::spawn(&all[i], root, dir, cfg, all[i].name));
        }
        Stack { procs }
    }

    /// Every process, in the launcher's order.
    pub fn start_all(root: &ScratchRoot, dir: &Path, cfg: &Path) -> Stack {
        let n = porter_sim::up::stack(&iface(), "mpc").len();
        Self::start(root, dir, cfg, &(0..n).collect::<Vec<_>>())
    }

    fn spawn(
        spec: &porter_sim::up::ProcSpec,
        root: &ScratchRoot,
        dir: &Path,
        cfg: &Path,
        log_name: &str,
    ) -> Proc {
        let mut args: Vec<&str> = vec!["--config", cfg.to_str().unwrap()];
        args.extend(spec.args.iter().map(String::as_str));
        Proc::spawn_as(log_name, spec.binary, &args, root, dir).unwrap()
    }

    /// The process of that launcher name (`mpc`, `canio`, ...).
    pub fn get(&mut self, name: &str) -> &mut Proc {
        self.procs
            .iter_mut()
            .rev()
            .find(|p| p.name == name || p.name.starts_with(&format!("{name}-")))
            .unwrap_or_else(|| panic!("no process {name}"))
    }

    /// Starts the launcher's process `name` again (its log `<name>-again.log`).
    pub fn restart(&mut self, root: &ScratchRoot, dir: &Path, cfg: &Path, name: &str) {
        let all = porter_sim::up::stack(&iface(), "mpc");
        let spec = all
            .iter()
            .find(|s| s.name == name)
            .expect("a stack process");
        let p = Self::spawn(spec, root, dir, cfg, &format!("{name}-again"));
        self.procs.push(p);
    }

    /// SIGTERM each in `order`; returns the exit codes.
    pub fn stop_in(&mut self, order: &[usize]) -> Vec<(String, Option<i32>)> {
        let mut codes = Vec::new();
        for &i in order {
            let p = &mut self.procs[i];
            codes.push((p.name.clone(), p.stop()));
        }
        codes
    }

    /// SIGTERM every process still running, last started first.
    pub fn stop_all(&mut self) -> Vec<(String, Option<i32>)> {
        let order: Vec<usize> = (0..self.procs.len()).rev().collect();
        self.stop_in(&order)
    }

    /// The quick stops canio latched while the stack ran (its log's "quick stop latched"
    /// lines before its SIGTERM; the shutdown's own latch comes after). Coming up in any order
    /// latches none: until its first safety state canio holds zero torque without a latch, and
    /// every process starts up at the normal scheduler, so none starves the watchdog's safety
    /// state past its deadline (porter_proc::realtime::enter).
    pub fn canio_latches_while_running(&self) -> Vec<String> {
        self.procs
            .iter()
            .filter(|p| p.name == "canio" || p.name.starts_with("canio-"))
            .flat_map(|p| {
                p.log_text()
                    .lines()
                    .take_while(|l| !l.contains("termination requested"))
                    .filter(|l| l.contains("quick stop latched") || l.contains("missing or stale"))
                    .map(str::to_owned)
                    .collect::<Vec<_>>()
            })
            .collect()
    }

    /// The last lines of every log.
    pub fn logs(&self) -> String {
        self.procs
            .iter()
            .map(|p| {
                let t = p.log_text();
                let tail: Vec<&str> = t.lines().rev().take(15).collect();
                format!(
                    "--- {} ---\n{}",
                    p.log.display(),
                    tail.into_iter().rev().collect::<Vec<_>>().join("\n")
                )
            })
            .collect::<Vec<_>>()
            .join("\n")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// 2 ms SYNCs seen with the receiver's jitter (one pair bunched 1.6 / 0.4 periods), one
    /// cycle truly missing in a short gap, and a 30-period freeze: 1 + 29 skipped, 1 of them
    /// short.
    #[test]
    fn sync_skips_split_into_short_gaps_and_machine_freezes() {
        let t = 2_000_000u64;
        let mut times: Vec<u64> = (0..100).map(|k| k * t).collect();
        times[10] += 1_200_000; // seen 0.6 period late: gaps 1.6 and 0.4
        times.remove(50); // one cycle lost: a 2-period gap
        let last = *times.last().unwrap();
        times.extend((1..=20).map(|k| last + 30 * t + (k - 1) * t)); // after a 30-period freeze
        let s = SyncStats::of(&times, t as f64);
        assert_eq!(s.skipped, 1 + 29, "{s}");
        assert_eq!(s.skipped_short, 1, "{s}");
        assert!((s.mean_us - 2000.0).abs() < 1e-9, "{s}");
    }
}
