//! canio and the simulated robot on real SocketCAN (vcan): the integration tests.
//!
//! Run by `tests/vcan/run-tests` (host vcan or the throwaway VM); `#[ignore]`d under a plain
//! `cargo test`, where the kernel may have no CAN. Every measured figure is printed
//! (`--nocapture` shows them), so the note can report how close the bounds run.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use porter_canopen::od::{self, emcy_code};
use porter_canopen::pdo::{decode_drive_rpdo1, decode_drive_tpdo1};
use porter_canopen::{CanFrame, cia402};
use porter_e2e::*;
use porter_topics::registry as topics;
use porter_topics::{
    ActuatorCommand, BusState, Cia402State, DriveStatus, IpcNode, MasterPhase, QuickStopReason,
    process,
};

const SYNC: u16 = 0x080;

fn is_enabled(sw: u16) -> bool {
    cia402::State::from_statusword(sw) == Some(cia402::State::OperationEnabled)
}

fn is_quick_stop_cw(cw: u16) -> bool {
    // CiA 402 "quick stop": bit 2 low, bit 1 high, no fault-reset edge.
    cw & 0x0086 == 0x0002
}

/// The simulated robot, canio, a sniffer, and a publisher of commands acting as `control`.
struct Stack {
    root: ScratchRoot,
    logdir: std::path::PathBuf,
    sniffer: Sniffer,
    sim: Proc,
    canio: Option<Proc>,
    canio_spawned_ns: u64,
    commander: Option<Commander>,
    /// The configuration both processes run with (the shipped one, timeouts widened).
    cfg: porter_config::Config,
}

impl Drop for Stack {
    /// Stops what the test started in dependency order — commands, canio, the robot — before
    /// the iceoryx2 root they share is removed (the fields' own drop order would remove it
    /// first).
    fn drop(&mut self) {
        self.commander = None;
        if let Some(mut c) = self.canio.take() {
            c.stop();
        }
        self.sim.stop();
    }
}

impl Stack {
    fn start(test: &str, sim_extra: &[&str]) -> Stack {
        let root = ScratchRoot::new(test);
        let logdir = logdir(test);
        let iface = iface();
        let cfg_path = write_test_config(&logdir);
        let cfg = cfg_path.to_str().unwrap();
        let sniffer =
            Sniffer::start(&iface).expect("sniffer on vcan (run through tests/vcan/run-tests)");
        let t0 = monotonic_ns();
        let mut args = vec!["--config", cfg, "drives", "--iface", &iface];
        args.extend_from_slice(sim_extra);
        let sim = Proc::spawn("porter-sim", &args, &root, &logdir).unwrap();
        // The emulated nodes announce themselves with boot-up messages (0x700 + id, [0]).
        for id in [0x701, 0x702, 0x703, 0x704] {
            sniffer
                .wait_for(t0, Duration::from_secs(20), |f| {
                    f.id() == id && f.data() == [0]
                })
                .unwrap_or_else(|| panic!("no boot-up of {id:#x}; sim log:\n{}", sim.log_text()));
        }
        let canio_spawned_ns = monotonic_ns();
        let canio = Proc::spawn(
            "porter-canio",
            &["--config", cfg, "--iface", &iface],
            &root,
            &logdir,
        )
        .unwrap();
        Stack {
            root,
            logdir,
            sniffer,
            sim,
            canio: Some(canio),
            canio_spawned_ns,
            commander: None,
            cfg: porter_config::Config::load(&cfg_path).unwrap(),
        }
    }

    fn canio(&mut self) -> &mut Proc {
        self.canio.as_mut().unwrap()
    }

    /// Waits until every drive's TPDO1 statusword says Operation enabled; returns when (ns).
    fn wait_enabled(&self, timeout: Duration) -> u64 {
        self.wait_enabled_since(self.canio_spawned_ns, timeout)
    }

    /// Waits until every drive's TPDO1 seen at or after `since_ns` says Operation enabled;
    /// returns when the last of them did (ns).
    fn wait_enabled_since(&self, since_ns: u64, timeout: Duration) -> u64 {
        let mut last = 0;
        for id in [0x181u16, 0x182, 0x183] {
            let seen = self
                .sniffer
                .wait_for(since_ns, timeout, |f| {
                    f.id() == id
                        && decode_drive_tpdo1(f).is_ok_and(|(_, p)| is_enabled(p.statusword))
                })
                .unwrap_or_else(|| panic!("drive {id:#x} not enabled; {}", self.logs()));
            last = last.max(seen.t_ns);
        }
        last
    }

    fn command(&mut self, torque_nm: [f64; 3]) {
        self.commander = Some(Commander::start(&self.root, torque_nm));
    }

    fn logs(&self) -> String {
        let canio = self
            .canio
            .as_ref()
            .map(|c| c.log_text())
            .unwrap_or_default();
        format!(
            "logs in {}\n--- sim ---\n{}\n--- canio ---\n{}",
            self.logdir.display(),
            tail(&self.sim.log_text()),
            tail(&canio)
        )
    }
}

fn tail(s: &str) -> String {
    let lines: Vec<&str> = s.lines().collect();
    lines[lines.len().saturating_sub(40)..].join("\n")
}

/// Publishes an ActuatorCommand every 2 ms from its own thread, as the control process would.
struct Commander {
    stop: Arc<AtomicBool>,
    /// CLOCK_MONOTONIC just after the last command was published [ns].
    last_ns: Arc<std::sync::atomic::AtomicU64>,
    /// `fault_reset_request` of every command; bump it to ask canio for a fault reset.
    reset: Arc<std::sync::atomic::AtomicU32>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Commander {
    fn start(root: &ScratchRoot, torque_nm: [f64; 3]) -> Commander {
        let stop = Arc::new(AtomicBool::new(false));
        let s = stop.clone();
        let reset = Arc::new(std::sync::atomic::AtomicU32::new(0));
        let r = reset.clone();
        let last_ns = Arc::new(std::sync::atomic::AtomicU64::new(0));
        let l = last_ns.clone();
        let cfg = root.config().clone();
        let thread = std::thread::spawn(move || {
            // iceoryx2 ports are not Send: the node lives in this thread.
            let node = IpcNode::open(process::CONTROL, &cfg).expect("control node");
            let publisher = node
                .publisher(topics::ACTUATOR_COMMAND)
                .expect("command publisher");
            while !s.load(Ordering::Relaxed) {
                let mut c = ActuatorCommand {
                    wheel_left_torque: torque_nm[0],
                    wheel_right_torque: torque_nm[1],
                    posture_torque: torque_nm[2],
                    enable: 1,
                    fault_reset_request: r.load(Ordering::Relaxed),
                    ..Default::default()
                };
                c.header.set_valid(true);
                let _ = publisher.publish(c);
                l.store(monotonic_ns(), Ordering::Relaxed);
                std::thread::sleep(Duration::from_millis(2));
            }
        });
        Commander {
            stop,
            last_ns,
            reset,
            thread: Some(thread),
        }
    }
}

impl Drop for Commander {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// The latest DriveStatus for which `pred` holds, within `timeout`; with our receive time.
fn wait_status(
    node: &IpcNode,
    timeout: Duration,
    pred: impl Fn(&DriveStatus) -> bool,
) -> Option<(u64, DriveStatus)> {
    let sub = node.subscriber(topics::DRIVE_STATUS).unwrap();
    poll_until(timeout, || {
        let mut hit = None;
        let _ = sub.drain(|s| {
            if hit.is_none() && pred(s) {
                hit = Some(*s);
            }
        });
        hit.map(|s| (monotonic_ns(), s))
    })
}

fn ms(ns: u64) -> f64 {
    ns as f64 / 1e6
}

#[test]
#[ignore = "needs vcan: run through tests/vcan/run-tests"]
fn nodes_enable_within_one_second_and_sync_keeps_its_period() {
    let mut st = Stack::start("boot-sync", &[]);
    let enabled = st.wait_enabled(Duration::from_secs(10));
    let boot_ms = ms(enabled - st.canio_spawned_ns);
    let first_frame = st
        .sniffer
        .wait_for(st.canio_spawned_ns, Duration::from_secs(1), |f| {
            f.id() == 0x77F || f.id() == 0x000
        })
        .map(|s| ms(enabled - s.t_ns));
    println!(
        "boot: all drives Operation enabled {boot_ms:.1} ms after canio was spawned ({first_frame:?} ms after its first frame)"
    );
    assert!(boot_ms <= 1000.0, "took {boot_ms:.1} ms; {}", st.logs());
    // Each node's 0x1008, read by segmented upload at its boot, logged with its node id.
    let log = st.canio().log_text();
    for (node, name) in [
        (1, od::DRIVE_DEVICE_NAME),
        (2, od::DRIVE_DEVICE_NAME),
        (3, od::DRIVE_DEVICE_NAME),
        (4, od::IMU_DEVICE_NAME),
    ] {
        assert!(
            log.lines().any(|l| l.contains("device name (0x1008)")
                && l.contains(&format!("node={node} "))
                && l.contains(&format!("name={name} "))
                && l.contains("truncated=false")),
            "no device name of node {node} logged; {}",
            st.logs()
        );
    }

    // The DriveStatus topic agrees.
    let node = IpcNode::open(process::STATUS, st.root.config()).unwrap();
    let (_, status) = wait_status(&node, Duration::from_secs(2), |s| {
        s.nodes[..3]
            .iter()
            .all(|n| n.cia402_state == Cia402State::OperationEnabled.code())
    })
    .unwrap_or_else(|| panic!("DriveStatus never showed all enabled; {}", st.logs()));
    assert_eq!(status.nodes[3].node_id, 4);

    // SYNC over 2 s: the mean period within 1 % of 2 ms (on the grid, see SyncStats), and no gap
    // as long as the drives' RPDO timeout (they would quick-stop). The share of cycles lost to
    // this machine's scheduling stalls is a latency figure, reported, not asserted: on a loaded
    // host the emulated guest loses 5-15 % of them.
    let t0 = monotonic_ns();
    std::thread::sleep(Duration::from_millis(2200));
    let nominal_ns = 1e9 / st.cfg.can.control_rate_hz;
    let window: Vec<u64> = st
        .sniffer
        .with_id(SYNC, t0)
        .iter()
        .map(|s| s.t_ns)
        .filter(|&t| t <= t0 + 2_000_000_000)
        .collect();
    assert!(
        window.len() > 100,
        "only {} SYNCs; {}",
        window.len(),
        st.logs()
    );
    let sync = SyncStats::of(&window, nominal_ns);
    println!("SYNC over 2 s: {sync} (nominal {:.0} µs)", nominal_ns / 1e3);
    assert!(
        (sync.mean_us * 1e3 - nominal_ns).abs() <= 0.01 * nominal_ns,
        "{sync}"
    );
    assert!(
        sync.max_us < f64::from(st.cfg.can.drive_rpdo_timeout_ms) * 1e3,
        "{sync}"
    );
    assert_eq!(
        st.canio().stop(),
        Some(0),
        "canio exits 0 on SIGTERM; {}",
        st.logs()
    );
}

#[test]
#[ignore = "needs vcan: run through tests/vcan/run-tests"]
fn a_torque_command_comes_back_within_one_lsb() {
    let mut st = Stack::start("torque", &[]);
    st.wait_enabled(Duration::from_secs(10));
    // Wheels rated 10 N·m (1 LSB = 0.01 N·m), posture 20 N·m (0.02 N·m).
    let cmd = [1.234, -2.5, 3.21];
    let lsb = [0.01, 0.01, 0.02];
    st.command(cmd);
    let t0 = monotonic_ns();
    let node = IpcNode::open(process::STATUS, st.root.config()).unwrap();
    let sensor = node.subscriber(topics::SENSOR_FRAME).unwrap();
    // The first complete frame (every PDO of its cycle arrived) that carries the left wheel's
    // new torque: the drives apply a command at one SYNC, so the other two axes must carry it
    // in that same frame. A frame with a missing PDO holds that axis's previous value (a
    // clean-clone run once took such a frame: "axis 2: sent 3.21 got 0"); those are counted.
    let mut incomplete = 0u32;
    let mut last_sync = u64::MAX;
    let frame = poll_until(Duration::from_secs(5), || {
        let f = sensor.latest().ok().flatten()?;
        if !f.complete() {
            if f.sync_counter != last_sync {
                incomplete += 1;
                last_sync = f.sync_counter;
            }
            return None;
        }
        ((f.wheel_left.torque - cmd[0]).abs() <= lsb[0]).then_some(f)
    })
    .unwrap_or_else(|| {
        panic!(
            "no complete SensorFrame carried the command ({incomplete} incomplete seen); {}",
            st.logs()
        )
    });
    println!("{incomplete} incomplete SensorFrames polled before the answer");
    let got = [
        frame.wheel_left.torque,
        frame.wheel_right.torque,
        frame.posture.torque,
    ];
    for i in 0..3 {
        assert!(
            (got[i] - cmd[i]).abs() <= lsb[i],
            "axis {i}: sent {} got {}",
            cmd[i],
            got[i]
        );
    }
    // On the bus: the RPDO target torque and the TPDO torque actual, in per mille.
    for (i, node_id) in [1u16, 2, 3].into_iter().enumerate() {
        let rpdo = st
            .sniffer
            .wait_for(t0, Duration::from_secs(2), |f| {
                f.id() == 0x200 + node_id
                    && decode_drive_rpdo1(f).is_ok_and(|(_, p)| p.target_torque != 0)
            })
            .expect("RPDO with the command");
        let (_, r) = decode_drive_rpdo1(&rpdo.frame).unwrap();
        // RPDOs are synchronous: the drive applies the torque at the next SYNC, so the TPDOs
        // answering that SYNC carry it.
        let tpdo = st
            .sniffer
            .wait_for(rpdo.t_ns, Duration::from_secs(2), |f| {
                f.id() == 0x180 + node_id
                    && decode_drive_tpdo1(f).is_ok_and(|(_, p)| p.torque_actual != 0)
            })
            .expect("TPDO with the applied torque");
        let (_, t) = decode_drive_tpdo1(&tpdo.frame).unwrap();
        println!(
            "axis {i}: command {} N·m → RPDO {}‰ → TPDO {}‰ → SensorFrame {:.4} N·m",
            cmd[i], r.target_torque, t.torque_actual, got[i]
        );
        assert!((i32::from(r.target_torque) - i32::from(t.torque_actual)).abs() <= 1);
    }
}

#[test]
#[ignore = "needs vcan: run through tests/vcan/run-tests"]
fn sigkill_of_canio_makes_every_drive_stop_on_its_own() {
    let mut st = Stack::start("kill-canio", &[]);
    st.wait_enabled(Duration::from_secs(10));
    st.command([0.5, 0.5, 0.0]);
    std::thread::sleep(Duration::from_millis(300));
    let cfg = st.cfg.clone();
    st.canio().signal(libc::SIGKILL);
    let kill_ns = monotonic_ns();
    assert_eq!(
        st.canio().wait_exit(Duration::from_secs(5)),
        Some(128 + libc::SIGKILL)
    );
    // Each drive's timers start at the master's last frame of their own kind: the RPDO timeout
    // at the last RPDO to that drive, the heartbeat consumer at the master's last heartbeat.
    // (Measured from the master's last frame of any kind, a clean-clone run found drive 1's
    // RPDO-timeout EMCY 283.5 ms after it, against the 300 ms timeout: its last RPDO was older
    // than the last SYNC or heartbeat.)
    std::thread::sleep(Duration::from_millis(1000));
    let frames = st.sniffer.snapshot();
    let last_of = |pred: &dyn Fn(u16) -> bool| {
        frames
            .iter()
            .filter(|s| pred(s.frame.id()) && s.t_ns <= kill_ns + 50_000_000)
            .map(|s| s.t_ns)
            .max()
    };
    let master_ids = |id: u16| id == 0x77F || id == SYNC || (0x201..=0x203).contains(&id);
    let last_master = last_of(&master_ids).expect("the master's frames on the bus");
    let last_heartbeat = last_of(&|id| id == 0x77F).expect("the master's heartbeat on the bus");
    let slack_ms = scheduling_slack_ms();
    for node_id in [1u16, 2, 3] {
        let last_rpdo = last_of(&|id| id == 0x200 + node_id).expect("an RPDO to the drive");
        let emcy = frames
            .iter()
            .find(|s| s.frame.id() == 0x080 + node_id && s.t_ns > last_master)
            .unwrap_or_else(|| {
                panic!(
                    "drive {node_id} sent no EMCY after canio died; {}",
                    st.logs()
                )
            });
        let code = u16::from_le_bytes([emcy.frame.data()[0], emcy.frame.data()[1]]);
        let (since, timeout_ms) = match code {
            emcy_code::RPDO_TIMEOUT => (last_rpdo, cfg.can.drive_rpdo_timeout_ms),
            emcy_code::HEARTBEAT => (last_heartbeat, cfg.can.drive_heartbeat_consumer_ms),
            other => panic!("drive {node_id}: reason code {other:#06x}"),
        };
        let react_ms = ms(emcy.t_ns - since);
        println!(
            "drive {node_id}: EMCY {code:#06x} {react_ms:.1} ms after the frame its timer watches (timeout {timeout_ms} ms); its last RPDO {:.1} ms, the master's last heartbeat {:.1} ms, the master's last frame {:.1} ms before the EMCY",
            ms(emcy.t_ns - last_rpdo),
            ms(emcy.t_ns - last_heartbeat),
            ms(emcy.t_ns - last_master)
        );
        // Not before its timeout, and no later than it plus one step of the simulated drive
        // (it checks its timers once per plant step) plus what a scheduling stall where the
        // test runs can add (the rig: its stall probe's p99).
        let bound = f64::from(timeout_ms) + 1e3 / cfg.plant.rate_hz + slack_ms;
        assert!(
            react_ms >= f64::from(timeout_ms) - 1.0,
            "drive {node_id} stopped early, after {react_ms:.1} ms (timeout {timeout_ms} ms)"
        );
        assert!(
            react_ms <= bound,
            "drive {node_id} reacted after {react_ms:.1} ms > {bound:.1} ms (timeout {timeout_ms} ms + a plant step + slack)"
        );
    }
}

#[test]
#[ignore = "needs vcan: run through tests/vcan/run-tests"]
fn a_lost_drive_heartbeat_is_reported_and_the_others_quick_stop() {
    let mut st = Stack::start("hb-loss", &["--inject", "4:wheel_right:heartbeat-stop"]);
    st.wait_enabled(Duration::from_secs(10));
    st.command([0.2, 0.2, 0.0]);
    let cfg = st.cfg.clone();
    let node = IpcNode::open(process::STATUS, st.root.config()).unwrap();
    let (seen_ns, status) = wait_status(&node, Duration::from_secs(15), |s| {
        s.nodes[1].heartbeat_lost != 0
    })
    .unwrap_or_else(|| panic!("heartbeat loss never reported; {}", st.logs()));
    let last_hb = st
        .sniffer
        .snapshot()
        .iter()
        .filter(|s| s.frame.id() == 0x702 && s.t_ns < seen_ns)
        .map(|s| s.t_ns)
        .max()
        .unwrap();
    // The first quick-stop controlword to `node_id` after the last heartbeat.
    let quick_stop_after = |frames: &[porter_e2e::Seen], node_id: u16| {
        frames
            .iter()
            .find(|s| {
                s.t_ns > last_hb
                    && s.frame.id() == 0x200 + node_id
                    && decode_drive_rpdo1(&s.frame)
                        .is_ok_and(|(_, p)| is_quick_stop_cw(p.controlword))
            })
            .cloned()
    };
    // DriveStatus may report the loss before the quick-stop RPDOs of the next SYNC reach the
    // sniffer: wait for them (or 2 s) before looking.
    let waited = std::time::Instant::now();
    let frames = loop {
        let frames = st.sniffer.snapshot();
        if [1u16, 3]
            .iter()
            .all(|&n| quick_stop_after(&frames, n).is_some())
            || waited.elapsed() > Duration::from_secs(2)
        {
            break frames;
        }
        std::thread::sleep(Duration::from_millis(10));
    };
    // The other drives ran normally until the loss: a quick stop before it had another cause,
    // and this run would not measure the heartbeat's reaction. On the instruction-count rig the
    // host cannot stall the stack, so that is a fault (no repeat).
    for node_id in [1u16, 3] {
        let cw = frames
            .iter()
            .rfind(|s| s.t_ns <= last_hb && s.frame.id() == 0x200 + node_id)
            .and_then(|s| decode_drive_rpdo1(&s.frame).ok())
            .expect("RPDOs before the loss")
            .1
            .controlword;
        assert!(
            !is_quick_stop_cw(cw),
            "drive {node_id} was already quick-stopped before the heartbeat loss; {}",
            st.logs()
        );
    }
    let slack_ms = scheduling_slack_ms();
    for node_id in [1u16, 3] {
        let qs = quick_stop_after(&frames, node_id)
            .unwrap_or_else(|| panic!("no quick stop to drive {node_id}; {}", st.logs()));
        let react_ms = ms(qs.t_ns - last_hb);
        println!(
            "drive 2 heartbeat lost → quick stop to drive {node_id} {react_ms:.1} ms after its last heartbeat (timeout {} ms); DriveStatus saw it {:.1} ms after",
            cfg.can.node_heartbeat_timeout_ms,
            ms(seen_ns - last_hb)
        );
        // Detected at the timeout (not before) by the next tick of canio (at least one per
        // SYNC period), acted on at the SYNC after it (the tick sends the cycle's RPDOs before
        // it checks the heartbeats), plus what a scheduling stall where the test runs can add.
        let timeout = f64::from(cfg.can.node_heartbeat_timeout_ms);
        let bound = timeout + 2e3 / cfg.can.control_rate_hz + slack_ms;
        assert!(
            react_ms >= timeout - 1.0,
            "reported early: {react_ms:.1} ms"
        );
        assert!(
            react_ms <= bound,
            "{react_ms:.1} ms > {bound:.1} ms (timeout + two SYNC periods + slack)"
        );
    }
    // The reason is the heartbeat's own: the first reason canio latched (it keeps the first).
    let (_, later) = wait_status(&node, Duration::from_secs(2), |s| s.quick_stop_reason != 0)
        .unwrap_or_else(|| panic!("no quick-stop reason in DriveStatus; {}", st.logs()));
    assert_eq!(
        porter_topics::QuickStopReason::from_code(later.quick_stop_reason),
        Some(porter_topics::QuickStopReason::HeartbeatLost),
        "DriveStatus says why (at the loss: {}); {}",
        status.quick_stop_reason,
        st.logs()
    );
}

/// The shipped `can.command_stale_cycles`: the commands stop (control hung or dead) → canio
/// quick-stops every drive itself, reason command-stale, that many SYNC cycles after the last
/// command (canio runs here without a watchdog: the reaction is canio's own).
#[test]
#[ignore = "needs vcan: run through tests/vcan/run-tests"]
fn commands_that_stop_are_a_quick_stop_after_command_stale_cycles() {
    let mut st = Stack::start("cmd-stale", &[]);
    st.wait_enabled(Duration::from_secs(10));
    st.command([0.2, 0.2, 0.0]);
    std::thread::sleep(Duration::from_millis(500));
    let commander = st.commander.take().unwrap();
    let last_ns = commander.last_ns.clone();
    drop(commander);
    let t_last = last_ns.load(Ordering::Relaxed);
    let period_ms = 1e3 / st.cfg.can.control_rate_hz;
    let n = f64::from(st.cfg.can.command_stale_cycles);
    let node = IpcNode::open(process::STATUS, st.root.config()).unwrap();
    let (_, status) = wait_status(&node, Duration::from_secs(5), |s| s.quick_stop_reason != 0)
        .unwrap_or_else(|| panic!("no quick stop after the commands stopped; {}", st.logs()));
    // The first quick-stop controlword to each drive after the last command, by its kernel
    // stamp; none before it.
    let frames = st.sniffer.snapshot();
    let slack_ms = scheduling_slack_ms();
    for node_id in [1u16, 2, 3] {
        let rpdo = |s: &&porter_e2e::Seen| s.frame.id() == 0x200 + node_id;
        let quick = |s: &porter_e2e::Seen| {
            decode_drive_rpdo1(&s.frame).is_ok_and(|(_, p)| is_quick_stop_cw(p.controlword))
        };
        let before = frames
            .iter()
            .filter(rpdo)
            .rfind(|s| s.t_ns <= t_last)
            .expect("RPDOs before the stop");
        assert!(
            !quick(before),
            "drive {node_id} quick-stopped before the commands stopped; {}",
            st.logs()
        );
        let qs = frames
            .iter()
            .filter(rpdo)
            .find(|s| s.t_ns > t_last && quick(s))
            .unwrap_or_else(|| panic!("no quick stop to drive {node_id}; {}", st.logs()));
        let react_ms = ms(qs.t_ns - t_last);
        // canio counts the SYNC cycles without a command: past N of them the tick latches the
        // quick stop and that cycle's RPDOs carry it. The last command may have arrived just
        // before a SYNC (so at least N − 1 full periods) and canio's tick sees it one cycle
        // late at most.
        let (lo, hi) = ((n - 1.0) * period_ms, (n + 2.0) * period_ms + slack_ms);
        println!(
            "commands stopped → quick stop to drive {node_id} {react_ms:.1} ms after the last command ({n} cycles of {period_ms} ms; bounds {lo:.1} … {hi:.1} ms)"
        );
        assert!(
            react_ms >= lo,
            "drive {node_id}: {react_ms:.1} ms < {lo:.1} ms"
        );
        assert!(
            react_ms <= hi,
            "drive {node_id}: {react_ms:.1} ms > {hi:.1} ms"
        );
    }
    assert_eq!(
        QuickStopReason::from_code(status.quick_stop_reason),
        Some(QuickStopReason::CommandStale),
        "DriveStatus says why; {}",
        st.logs()
    );
}

#[test]
#[ignore = "needs vcan: run through tests/vcan/run-tests"]
fn random_frames_are_counted_and_the_command_stream_survives() {
    use rand::{Rng, SeedableRng};
    let mut st = Stack::start("random", &[]);
    st.wait_enabled(Duration::from_secs(10));
    let cmd = [1.0, -1.0, 2.0];
    st.command(cmd);
    let node = IpcNode::open(process::STATUS, st.root.config()).unwrap();
    // Every check is functional: each frame counted, every RPDO kept the command, SYNC on its
    // grid with no cycle skipped, no gap reaching the drives' RPDO timeout, no drive stopped.
    {
        let (_, before) = wait_status(&node, Duration::from_secs(5), |_| true).unwrap();
        let expected_raw = [100i16, -100, 100]; // ‰ of 10, 10, 20 N·m
        // Wait for the command to be on the bus before the flood.
        st.sniffer
            .wait_for(monotonic_ns(), Duration::from_secs(2), |f| {
                f.id() == 0x201 && decode_drive_rpdo1(f).is_ok_and(|(_, p)| p.target_torque == 100)
            })
            .expect("command on the bus");

        let bus = porter_canbus::CanBus::open(&iface()).unwrap();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let known = [1u16, 2, 3, 4, 127];
        let (mut n_unknown, mut n_malformed) = (0u64, 0u64);
        let flood_start = monotonic_ns();
        let t0 = Instant::now();
        for i in 0..10_000 {
            let mut data = [0u8; 8];
            rng.fill(&mut data);
            let frame = if i % 10 == 0 {
                // A TPDO canio consumes, with a wrong length: malformed.
                let (id, good) = [(0x181u16, 4usize), (0x282, 8), (0x184, 6), (0x284, 6)]
                    [rng.random_range(0..4)];
                let mut len = rng.random_range(0..=8usize);
                if len == good {
                    len = (len + 1) % 9;
                }
                n_malformed += 1;
                CanFrame::new(id, &data[..len]).unwrap()
            } else {
                // Any other id of a node that is not on this bus (never NMT 0x000 or SYNC 0x080).
                let id = loop {
                    let id: u16 = rng.random_range(1..=0x7FF);
                    if id != SYNC && !known.contains(&(id & 0x7F)) {
                        break id;
                    }
                };
                n_unknown += 1;
                CanFrame::new(id, &data[..rng.random_range(0..=8usize)]).unwrap()
            };
            while bus.send(&frame).unwrap() == porter_canbus::Sent::QueueFull {
                std::thread::yield_now();
            }
            // ~10 kHz: bursts of 10 frames each millisecond.
            if i % 10 == 9 {
                std::thread::sleep(Duration::from_micros(900));
            }
        }
        let flood_s = t0.elapsed().as_secs_f64();
        let flood_end = monotonic_ns();
        std::thread::sleep(Duration::from_millis(300));
        assert_eq!(st.canio().try_exit(), None, "canio died; {}", st.logs());
        let (_, after) = wait_status(&node, Duration::from_secs(5), |s| {
            s.header.stamp_ns > flood_end + 50_000_000
        })
        .expect("DriveStatus after the flood");
        let d_unknown = after.bus.unknown_id - before.bus.unknown_id;
        let d_malformed = after.bus.malformed - before.bus.malformed;
        let d_dropped = after.bus.rx_dropped - before.bus.rx_dropped;
        // SYNC kept its cycle during the flood; the RPDOs kept the command.
        let flood_syncs: Vec<u64> = st
            .sniffer
            .with_id(SYNC, flood_start)
            .iter()
            .map(|s| s.t_ns)
            .filter(|&t| t <= flood_end)
            .collect();
        let sync = SyncStats::of(&flood_syncs, 1e9 / st.cfg.can.control_rate_hz);
        let rpdos = st.sniffer.snapshot();
        let mut wrong = 0;
        let mut checked = 0;
        for s in rpdos
            .iter()
            .filter(|s| s.t_ns >= flood_start && s.t_ns <= flood_end)
        {
            for (k, id) in [0x201u16, 0x202, 0x203].into_iter().enumerate() {
                if s.frame.id() == id {
                    checked += 1;
                    if decode_drive_rpdo1(&s.frame).map(|(_, p)| p.target_torque)
                        != Ok(expected_raw[k])
                    {
                        wrong += 1;
                    }
                }
            }
        }
        println!(
            "flood: 10000 frames in {flood_s:.2} s ({n_unknown} unknown-id, {n_malformed} malformed); canio counted {d_unknown} unknown, {d_malformed} malformed, {d_dropped} dropped by the kernel; {checked} RPDOs checked, {wrong} wrong; SYNC during the flood: {sync}"
        );
        // Every frame read and counted, or dropped by the kernel (receive queue full while the
        // machine starved canio) and counted as such.
        if d_dropped == 0 {
            assert_eq!(d_unknown, n_unknown, "unknown ids counted");
            assert_eq!(d_malformed, n_malformed, "malformed frames counted");
        } else {
            assert!(
                d_unknown + d_malformed + d_dropped >= n_unknown + n_malformed,
                "{d_unknown} + {d_malformed} + {d_dropped} dropped < {n_unknown} + {n_malformed}"
            );
        }
        assert!(
            checked > 100 && wrong == 0,
            "{wrong} of {checked} RPDOs lost the command (quick stop after the flood: {:?})\n{}",
            after.quick_stop(),
            st.logs()
        );
        let nominal_us = 1e6 / st.cfg.can.control_rate_hz;
        assert!(
            (sync.mean_us - nominal_us).abs() <= 0.01 * nominal_us,
            "{sync}"
        );
        assert!(
            sync.max_us < f64::from(st.cfg.can.drive_rpdo_timeout_ms) * 1e3,
            "a SYNC gap as long as the RPDO timeout: {sync}"
        );
        // On the instruction-count rig (tests/vcan/run-tests runs this binary there) the flood
        // cost canio no cycle: 0 skipped, and every drive stayed in Operation enabled. In the
        // two-vCPU guest on the host's clock the drives were twice found in quick stop after
        // the flood (all three RPDO-timeout EMCYs at once, 0.73 s into it, with SYNC on time
        // on the bus: as if the simulated robot, one process for the three drives, had not
        // read the bus for 300 ms; not measured further), a guest whose stalls are the host's.
        assert_eq!(
            sync.skipped, 0,
            "SYNC cycles skipped during the flood: {sync}"
        );
        let states: Vec<Option<porter_topics::Cia402State>> =
            after.nodes[..3].iter().map(|n| n.cia402()).collect();
        println!("flood: drive states after it {states:?}");
        assert!(
            states
                .iter()
                .all(|s| *s == Some(porter_topics::Cia402State::OperationEnabled)),
            "drives after the flood: {states:?} (quick stop: {:?})",
            after.quick_stop()
        );
    }
}

#[test]
#[ignore = "needs vcan: run through tests/vcan/run-tests"]
fn an_emcy_from_a_drive_reaches_drive_status() {
    use porter_topics::QuickStopReason;
    let st = Stack::start("emcy", &["--inject", "4:posture:emcy=0x2310"]);
    st.wait_enabled(Duration::from_secs(10));
    let node = IpcNode::open(process::STATUS, st.root.config()).unwrap();
    let (seen_ns, status) = wait_status(&node, Duration::from_secs(15), |s| {
        s.nodes[2].last_emcy_code == 0x2310
    })
    .unwrap_or_else(|| panic!("EMCY never reached DriveStatus; {}", st.logs()));
    let emcy = st
        .sniffer
        .snapshot()
        .into_iter()
        .find(|s| s.frame.id() == 0x083 && s.frame.data().starts_with(&[0x10, 0x23]))
        .expect("the EMCY on the bus");
    println!(
        "EMCY 0x2310 from the posture drive in DriveStatus {:.1} ms after it was on the bus (emcy_count {})",
        ms(seen_ns - emcy.t_ns),
        status.nodes[2].emcy_count
    );
    assert!(status.nodes[2].emcy_count >= 1);
    assert_eq!(status.nodes[2].node_id, 3);
    // A faulted drive quick-stops everyone: canio latches the reason at its next cycle, and
    // the reason is the fault's own. On the instruction-count rig the host cannot stall the
    // stack into latching another reason first (the two-vCPU guest did: IMU lost, command
    // stale), so there is no repeat.
    let (_, later) = wait_status(&node, Duration::from_secs(2), |s| s.quick_stop_reason != 0)
        .unwrap_or_else(|| panic!("no quick-stop reason after the fault; {}", st.logs()));
    assert_eq!(
        QuickStopReason::from_code(later.quick_stop_reason),
        Some(QuickStopReason::DriveFault),
        "{}",
        st.logs()
    );
}

fn ip_link(iface: &str, state: &str) {
    let st = std::process::Command::new("ip")
        .args(["link", "set", iface, state])
        .status()
        .expect("ip");
    assert!(st.success(), "ip link set {iface} {state}");
}

#[test]
#[ignore = "needs vcan: run through tests/vcan/run-tests"]
fn canio_rides_through_the_interface_going_down_and_up() {
    let mut st = Stack::start("link-flap", &[]);
    st.wait_enabled(Duration::from_secs(10));
    st.command([0.3, 0.3, 0.0]);
    let node = IpcNode::open(process::STATUS, st.root.config()).unwrap();
    let iface = iface();
    let bus_is = |s: &DriveStatus, b: BusState| s.bus_state == b.code();

    let down_ns = monotonic_ns();
    ip_link(&iface, "down");
    let (seen_down, _) = wait_status(&node, Duration::from_secs(5), |s| bus_is(s, BusState::Down))
        .unwrap_or_else(|| panic!("bus down never reported; {}", st.logs()));
    std::thread::sleep(Duration::from_millis(500));
    assert_eq!(
        st.canio().try_exit(),
        None,
        "canio must not exit; {}",
        st.logs()
    );
    let up_ns = monotonic_ns();
    ip_link(&iface, "up");
    // canio reopens, re-boots every node (boot-up messages again) and holds the quick stop:
    // coming back from a bus failure needs an explicit reset.
    let (seen_up, status) = wait_status(&node, Duration::from_secs(10), |s| {
        !bus_is(s, BusState::Down) && s.master_phase == MasterPhase::Operational.code()
    })
    .unwrap_or_else(|| panic!("canio never came back; {}", st.logs()));
    let rebooted = st
        .sniffer
        .wait_for(up_ns, Duration::from_secs(5), |f| {
            f.id() == 0x701 && f.data() == [0]
        })
        .expect("the drives boot again");
    assert_eq!(
        QuickStopReason::from_code(status.quick_stop_reason),
        Some(QuickStopReason::BusDown),
        "the reason is held until a reset"
    );
    assert!(status.bus.reopens >= 1);
    // The operator's reset: drives enabled again.
    st.commander
        .as_ref()
        .unwrap()
        .reset
        .fetch_add(1, Ordering::Relaxed);
    let reset_ns = monotonic_ns();
    let enabled_ns = st.wait_enabled_since(reset_ns, Duration::from_secs(10));
    println!(
        "link flap: down reported {:.1} ms after starting `ip link set down`; operational again {:.1} ms after starting `up` (boot-up seen after {:.1} ms); drives enabled {:.1} ms after the reset request; reopens {}",
        ms(seen_down - down_ns),
        ms(seen_up - up_ns),
        ms(rebooted.t_ns - up_ns),
        ms(enabled_ns - reset_ns),
        status.bus.reopens
    );
    assert_eq!(st.canio().stop(), Some(0), "{}", st.logs());
}
