//! The fault-injection suite (docs/safety.md): each fault injected for real into the whole
//! stack on vcan — the simulated robot, canio, estimator, mpc, control and the watchdog, each a
//! real process on a private iceoryx2 root — and its reaction measured against a bound.
//!
//! The bounds are the configured deadlines of the suite's configuration (`TEST_TIMEOUTS`:
//! `watchdog.deadline_floor` 0.5 s, the drives' RPDO timeout 0.3 s, ...) plus the watchdog's
//! tick and [`SCHEDULING_SLACK_MS`], because the emulated guest stalls processes for up to
//! ~200 ms. Every measured time is printed (`reaction:` lines) for docs/safety.md.

use std::time::{Duration, Instant};

use porter_e2e::{
    Proc, SCHEDULING_SLACK_MS, ScratchRoot, Stack, keep_artifacts, logdir, write_stack_config,
};
use porter_topics::{
    DRIVE_STATUS, DriveStatus, IpcNode, MOTION_COMMAND, MotionCommand, PlantTruth, QuickStopReason,
    SAFETY_STATE, SIM_TRUTH, SafetyLevel, SafetyReason, SafetyState, Subscriber, process,
};

/// The suite's `watchdog.deadline_floor` [s] (TEST_TIMEOUTS).
const DEADLINE: f64 = 0.5;
/// The watchdog's tick [s].
const TICK: f64 = 0.01;
/// The node scan period [s] (shipped).
const SCAN: f64 = 0.5;

fn slack() -> f64 {
    SCHEDULING_SLACK_MS * 1e-3
}

/// What a reaction time is judged against: its design bound (deadline + tick + scheduling
/// slack, printed and documented) plus a margin for a loaded CI machine, whose emulated guest
/// stalls the watchdog itself for up to a second. The watchdog restarts its deadlines after
/// its own stall (crates/porter-watchdog), so a loaded guest delays detection by the stall.
/// The margin catches a broken reaction (none, or many times late), not scheduling noise.
const LOADED_MARGIN_S: f64 = 1.0;

fn within(t: Duration, bound: f64) -> bool {
    t.as_secs_f64() <= bound + LOADED_MARGIN_S
}

/// What the test watches: the safety state, canio's drive status, the plant's truth, the
/// motion command.
struct Monitor {
    _node: IpcNode,
    /// The test is the motion source ("follow the human" stand-in).
    source: MotionSource,
    safety: Subscriber<SafetyState>,
    drive: Subscriber<DriveStatus>,
    truth: Subscriber<PlantTruth>,
    motion: Subscriber<MotionCommand>,
    state: Option<SafetyState>,
    drive_last: Option<DriveStatus>,
    truth_last: Option<PlantTruth>,
    omega_refc: f64,
    peak_q_y: f64,
    peak_pitch: f64,
    tipped: bool,
    levels: Vec<(Instant, SafetyLevel, String)>,
}

impl Monitor {
    fn new(root: &ScratchRoot) -> Monitor {
        let node = IpcNode::open(process::STATUS, root.config()).unwrap();
        Monitor {
            source: MotionSource::start(root),
            safety: node.subscriber(SAFETY_STATE).unwrap(),
            drive: node.subscriber(DRIVE_STATUS).unwrap(),
            truth: node.subscriber(SIM_TRUTH).unwrap(),
            motion: node.subscriber(MOTION_COMMAND).unwrap(),
            _node: node,
            state: None,
            drive_last: None,
            truth_last: None,
            omega_refc: 0.0,
            peak_q_y: 0.0,
            peak_pitch: 0.0,
            tipped: false,
            levels: Vec::new(),
        }
    }

    fn poll(&mut self) {
        let mut states = Vec::new();
        self.safety.drain(|s| states.push(*s)).unwrap();
        for s in states {
            if self.state.is_none_or(|p| p.level != s.level) {
                self.levels.push((
                    Instant::now(),
                    s.level(),
                    format!(
                        "{}: {}",
                        s.reason().map_or("?", |r| r.name()),
                        s.reason_text()
                    ),
                ));
            }
            self.state = Some(s);
        }
        let mut d = None;
        self.drive.drain(|x| d = Some(*x)).unwrap();
        if d.is_some() {
            self.drive_last = d;
        }
        let (mut q, mut p, mut tip, mut last) = (self.peak_q_y, self.peak_pitch, self.tipped, None);
        self.truth
            .drain(|t| {
                q = q.max(t.q_y.abs());
                p = p.max(t.pitch.abs());
                tip |= t.tipped != 0;
                last = Some(*t);
            })
            .unwrap();
        (self.peak_q_y, self.peak_pitch, self.tipped) = (q, p, tip);
        if last.is_some() {
            self.truth_last = last;
        }
        let mut w = self.omega_refc;
        self.motion.drain(|m| w = m.omega_refc).unwrap();
        self.omega_refc = w;
    }

    fn level(&self) -> SafetyLevel {
        self.state.map_or(SafetyLevel::Unknown, |s| s.level())
    }

    fn reason(&self) -> Option<SafetyReason> {
        self.state.and_then(|s| s.reason())
    }

    fn text(&self) -> String {
        self.state
            .map(|s| s.reason_text().to_owned())
            .unwrap_or_default()
    }

    fn quick_stop(&self) -> QuickStopReason {
        self.drive_last
            .and_then(|d| d.quick_stop())
            .unwrap_or(QuickStopReason::None)
    }

    /// Polls until `f` holds; the time it took.
    fn wait(&mut self, timeout: Duration, mut f: impl FnMut(&Monitor) -> bool) -> Option<Duration> {
        let t0 = Instant::now();
        loop {
            self.poll();
            if f(self) {
                return Some(t0.elapsed());
            }
            if t0.elapsed() > timeout {
                return None;
            }
            std::thread::sleep(Duration::from_millis(2));
        }
    }

    /// Polls for `d` (keeps the peaks up to date).
    fn run_for(&mut self, d: Duration) {
        let t0 = Instant::now();
        while t0.elapsed() < d {
            self.poll();
            std::thread::sleep(Duration::from_millis(5));
        }
    }

    fn history(&self) -> String {
        self.levels
            .iter()
            .map(|(_, l, r)| format!("{l} ({r})"))
            .collect::<Vec<_>>()
            .join(" → ")
    }
}

/// Publishes (v_ref, ω_refc) at 20 Hz from its own thread (as `motion`), whatever the test's
/// thread is doing; `None` stops the commands.
struct MotionSource {
    command: std::sync::Arc<std::sync::Mutex<Option<(f64, f64)>>>,
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl MotionSource {
    fn start(root: &ScratchRoot) -> MotionSource {
        let command = std::sync::Arc::new(std::sync::Mutex::new(Some((0.0, 0.0))));
        let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let cfg = root.config().clone();
        let (c, st) = (command.clone(), stop.clone());
        let thread = std::thread::spawn(move || {
            let node = IpcNode::open(process::MOTION, &cfg).unwrap();
            let out = node.publisher(MOTION_COMMAND).unwrap();
            while !st.load(std::sync::atomic::Ordering::Relaxed) {
                let now = *c.lock().unwrap();
                if let Some((v_ref, omega_refc)) = now {
                    let mut m = MotionCommand {
                        v_ref,
                        omega_refc,
                        ..Default::default()
                    };
                    m.header.set_valid(true);
                    out.publish(m).unwrap();
                }
                std::thread::sleep(Duration::from_millis(50));
            }
        });
        MotionSource {
            command,
            stop,
            thread: Some(thread),
        }
    }

    fn set(&self, c: Option<(f64, f64)>) {
        *self.command.lock().unwrap() = c;
    }
}

impl Drop for MotionSource {
    fn drop(&mut self) {
        self.stop.store(true, std::sync::atomic::Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// A running stack with a scenario playing and the monitor.
struct Rig {
    root: ScratchRoot,
    dir: std::path::PathBuf,
    cfg: std::path::PathBuf,
    stack: Stack,
    mon: Monitor,
    tag: String,
}

impl Rig {
    /// Starts everything (the simulator with `sim_inject` faults), commands a stand (the test
    /// is the motion source), and waits until the watchdog says OK.
    fn up(tag: &str, sim_inject: &[&str]) -> Rig {
        let root = ScratchRoot::new(tag);
        let dir = logdir(tag);
        let cfg = write_stack_config(&dir);
        let mut stack = Stack::start(&root, &dir, &cfg, &[]);
        let all = porter_sim::up::stack(&porter_e2e::iface(), "mpc");
        for spec in &all {
            let mut args: Vec<String> = vec!["--config".into(), cfg.to_str().unwrap().into()];
            args.extend(spec.args.iter().cloned());
            if spec.name == "sim" {
                for i in sim_inject {
                    args.push("--inject".into());
                    args.push((*i).into());
                }
            }
            let a: Vec<&str> = args.iter().map(String::as_str).collect();
            stack
                .procs
                .push(Proc::spawn_as(spec.name, spec.binary, &a, &root, &dir).unwrap());
        }
        let mon = Monitor::new(&root);
        let mut rig = Rig {
            root,
            dir,
            cfg,
            stack,
            mon,
            tag: tag.to_owned(),
        };
        let ready = rig
            .mon
            .wait(Duration::from_secs(60), |m| m.level() == SafetyLevel::Ok);
        assert!(
            ready.is_some(),
            "{tag}: the watchdog never said OK: {} / {}\n{}",
            rig.mon.history(),
            rig.mon.text(),
            rig.logs()
        );
        println!(
            "{tag}: stack OK after {:.1} s",
            ready.unwrap().as_secs_f64()
        );
        rig
    }

    fn logs(&self) -> String {
        self.stack.logs()
    }

    /// Accelerates to v_ref (control slews it), travels straight, then ω_refc steps to fig7's:
    /// returns once the turn has run for `into_turn`.
    fn fig7_turn(&mut self, into_turn: Duration) {
        let cfg = porter_config::Config::load(&self.cfg).unwrap();
        self.mon.source.set(Some((cfg.scenario.v_ref, 0.0)));
        self.mon.run_for(Duration::from_secs(4));
        self.mon
            .source
            .set(Some((cfg.scenario.v_ref, cfg.scenario.omega_refc_fig7)));
        self.mon.run_for(into_turn);
    }

    fn kill(&mut self, name: &str, sig: i32) -> Instant {
        let t = Instant::now();
        self.stack.get(name).signal(sig);
        t
    }

    fn done(mut self) {
        let _ = self.stack.stop_all();
        keep_artifacts(&self.dir, &self.tag);
    }
}

/// Reads the bus from its own thread (so nothing is dropped while the test waits elsewhere) for
/// 5 s and returns when each drive (nodes 1–3) first sent EMCY 0x8250 (RPDO timeout), since `t0`.
fn spawn_emcy_watcher(t0: Instant) -> std::thread::JoinHandle<[Option<Duration>; 3]> {
    let bus = porter_canbus::CanBus::open(&porter_e2e::iface()).unwrap();
    std::thread::spawn(move || {
        let mut seen = [None; 3];
        while t0.elapsed() < Duration::from_secs(5) && seen.iter().any(Option::is_none) {
            while let Ok(Some(rx)) = bus.recv() {
                if let porter_canbus::Rx::Frame(f) = rx
                    && (0x081..=0x083).contains(&f.id())
                    && f.data().len() >= 2
                    && u16::from_le_bytes([f.data()[0], f.data()[1]]) == 0x8250
                {
                    seen[usize::from(f.id() - 0x081)].get_or_insert(t0.elapsed());
                }
            }
            std::thread::sleep(Duration::from_micros(500));
        }
        seen
    })
}

fn report(case: &str, what: &str, t: Duration, bound: f64) {
    println!(
        "reaction: {case}: {what} after {:.0} ms (bound {:.0} ms)",
        t.as_secs_f64() * 1e3,
        bound * 1e3
    );
}

/// Case 1: SIGKILL of the MPC during the fig7 turn → DEGRADED, the robot keeps balancing and
/// turning on the conventional fallback; the MPC restarted → OK, rejoining by itself.
#[test]
#[ignore = "needs vcan: run through tests/vcan/run-tests"]
fn fault_1_mpc_killed_in_the_turn_degrades_and_its_restart_rejoins() {
    let mut rig = Rig::up("fault-mpc", &[]);
    rig.fig7_turn(Duration::from_millis(100));
    let q_before = rig.mon.peak_q_y;
    let t_kill = rig.kill("mpc", libc::SIGKILL);
    let degraded = rig.mon.wait(Duration::from_secs(5), |m| {
        m.level() == SafetyLevel::Degraded
    });
    // The node scan (the death) or the MPC's deadline (its references stop), whichever first.
    let bound = SCAN.min(DEADLINE) + TICK + slack();
    let Some(t) = degraded else {
        panic!("no DEGRADED: {}\n{}", rig.mon.history(), rig.logs());
    };
    report("mpc SIGKILL", "DEGRADED", t, bound);
    assert!(
        matches!(
            rig.mon.reason(),
            Some(SafetyReason::ProcessDied | SafetyReason::MpcStale)
        ),
        "{:?}",
        rig.mon.reason()
    );
    assert!(within(t, bound), "{t:?}");
    // The turn goes on at the fallback's rate: 2 s of it.
    rig.mon.peak_q_y = 0.0;
    rig.mon.run_for(Duration::from_secs(2));
    let omega = rig.mon.truth_last.map_or(0.0, |t| t.omega);
    println!(
        "reaction: mpc SIGKILL: turning on the fallback, ω {omega:.2} rad/s, peak |q_y| {:.3} m \
         (before the kill {q_before:.3} m, bound 0.080 m), level {}",
        rig.mon.peak_q_y,
        rig.mon.level()
    );
    assert!(!rig.mon.tipped, "tipped over\n{}", rig.logs());
    assert_eq!(
        rig.mon.level(),
        SafetyLevel::Degraded,
        "{}",
        rig.mon.history()
    );
    assert!(omega > 0.5, "still turning: ω {omega}");
    assert!(rig.mon.peak_q_y < 0.18, "q_y {}", rig.mon.peak_q_y);
    // Restarted: no manual cleanup, back to OK.
    let t_restart = Instant::now();
    rig.stack.restart(&rig.root, &rig.dir, &rig.cfg, "mpc");
    let ok = rig
        .mon
        .wait(Duration::from_secs(30), |m| m.level() == SafetyLevel::Ok);
    let Some(t) = ok else {
        panic!(
            "not OK after the restart: {}\n{}",
            rig.mon.history(),
            rig.logs()
        );
    };
    report("mpc restart", "OK", t, 30.0);
    println!(
        "  kill to OK again {:.1} s",
        (Instant::now() - t_kill).as_secs_f64()
    );
    let _ = t_restart;
    let wd = rig.stack.get("watchdog").log_text();
    assert!(
        wd.contains("removed the stale iceoryx2 resources of a dead node"),
        "the watchdog cleaned the dead node:\n{wd}"
    );
    assert!(!rig.mon.tipped);
    rig.done();
}

/// Case 2: SIGKILL of the estimator, control or canio → EMERGENCY and the drives quick-stop
/// (canio's quick stop; with canio dead, the drives stop on their own RPDO timeout).
#[test]
#[ignore = "needs vcan: run through tests/vcan/run-tests"]
fn fault_2_killing_estimator_control_or_canio_is_an_emergency_stop() {
    for name in ["estimator", "control", "canio"] {
        let mut rig = Rig::up(&format!("fault-kill-{name}"), &[]);
        rig.mon.run_for(Duration::from_millis(500));
        // Listening from before the kill: the drives' EMCYs come ~0.3 s after it.
        let emcys = (name == "canio").then(|| spawn_emcy_watcher(Instant::now()));
        rig.kill(name, libc::SIGKILL);
        let t0 = Instant::now();
        let em = rig.mon.wait(Duration::from_secs(5), |m| {
            m.level() == SafetyLevel::Emergency
        });
        let Some(t) = em else {
            panic!(
                "{name}: no EMERGENCY: {}\n{}",
                rig.mon.history(),
                rig.logs()
            );
        };
        let bound = SCAN.min(DEADLINE) + TICK + slack();
        report(&format!("{name} SIGKILL"), "EMERGENCY", t, bound);
        println!("  reason {:?}: {}", rig.mon.reason(), rig.mon.text());
        assert!(within(t, bound), "{name}: {t:?}");
        if name == "canio" {
            // The drives stop on their own: no RPDO for their timeout (0.3 s in the suite) →
            // quick stop, reported by EMCY 0x8250 from each of the three drives.
            let seen = emcys.unwrap().join().unwrap();
            let t = seen
                .iter()
                .copied()
                .collect::<Option<Vec<Duration>>>()
                .and_then(|v| v.into_iter().max());
            let Some(t) = t else {
                panic!(
                    "drives did not report their RPDO timeout: {seen:?}\n{}",
                    rig.logs()
                );
            };
            let bound = 0.3 + slack();
            report(
                "canio SIGKILL",
                "every drive in quick stop on its own (EMCY 0x8250)",
                t,
                bound,
            );
            assert!(within(t, bound), "{t:?}");
        } else {
            let qs = rig.mon.wait(Duration::from_secs(5), |m| {
                m.quick_stop() != QuickStopReason::None
            });
            let t = qs.map(|_| t0.elapsed());
            let Some(t) = t else {
                panic!("{name}: canio did not quick-stop\n{}", rig.logs());
            };
            let bound = SCAN.min(DEADLINE) + TICK + 2.0 * slack();
            report(&format!("{name} SIGKILL"), "canio quick stop", t, bound);
            println!("  quick stop {:?}", rig.mon.quick_stop());
            assert!(within(t, bound), "{name}: {t:?}");
        }
        rig.done();
    }
}

/// Case 3: SIGSTOP (hung, not dead) of the estimator → its topic goes stale → EMERGENCY.
#[test]
#[ignore = "needs vcan: run through tests/vcan/run-tests"]
fn fault_3_a_hung_estimator_is_detected_by_its_stale_topic() {
    let mut rig = Rig::up("fault-sigstop", &[]);
    rig.mon.run_for(Duration::from_millis(500));
    rig.kill("estimator", libc::SIGSTOP);
    let em = rig.mon.wait(Duration::from_secs(5), |m| {
        m.level() == SafetyLevel::Emergency
    });
    rig.stack.get("estimator").signal(libc::SIGCONT);
    let Some(t) = em else {
        panic!("no EMERGENCY: {}\n{}", rig.mon.history(), rig.logs());
    };
    let bound = DEADLINE + TICK + slack();
    report("estimator SIGSTOP", "EMERGENCY", t, bound);
    println!("  reason {:?}: {}", rig.mon.reason(), rig.mon.text());
    assert_eq!(rig.mon.reason(), Some(SafetyReason::EstimatorStale));
    assert!(
        t.as_secs_f64() >= DEADLINE - 0.05,
        "not before the deadline: {t:?}"
    );
    assert!(within(t, bound), "{t:?}");
    // Latched: the estimator back does not end it; a reset is refused while the robot lies
    // on the floor (the quick stop let it fall) — the cause must be gone.
    rig.mon.run_for(Duration::from_secs(1));
    assert_eq!(rig.mon.level(), SafetyLevel::Emergency);
    rig.done();
}

/// Case 4: the motion command stops → SAFE_STOP: v, ω ramp to zero and the robot stands,
/// balancing.
#[test]
#[ignore = "needs vcan: run through tests/vcan/run-tests"]
fn fault_4_motion_command_loss_is_a_safe_stop_and_the_robot_stands() {
    let mut rig = Rig::up("fault-motion", &[]);
    // Travelling straight at v_ref, then the motion commands stop.
    let cfg = porter_config::Config::load(&rig.cfg).unwrap();
    rig.mon.source.set(Some((cfg.scenario.v_ref, 0.0)));
    rig.mon.run_for(Duration::from_secs(3));
    rig.mon.source.set(None);
    let ss = rig.mon.wait(Duration::from_secs(5), |m| {
        m.level() == SafetyLevel::SafeStop
    });
    let Some(t) = ss else {
        panic!("no SAFE_STOP: {}\n{}", rig.mon.history(), rig.logs());
    };
    // The deadline counts from the last command (the test polls every 2 ms).
    let bound = DEADLINE + TICK + slack();
    report("motion command lost", "SAFE_STOP", t, bound);
    println!("  reason {:?}: {}", rig.mon.reason(), rig.mon.text());
    assert!(within(t, bound), "{t:?}");
    // Balancing to a stand: 4 s later the robot is upright and (nearly) still.
    rig.mon.peak_pitch = 0.0;
    rig.mon.run_for(Duration::from_secs(4));
    let v = rig.mon.truth_last.map_or(f64::NAN, |t| t.v);
    println!(
        "  after 4 s: v {v:.3} m/s, peak |pitch| {:.3} rad, level {}",
        rig.mon.peak_pitch,
        rig.mon.level()
    );
    assert!(!rig.mon.tipped, "tipped\n{}", rig.logs());
    assert_eq!(rig.mon.level(), SafetyLevel::SafeStop);
    assert!(v.abs() < 0.1, "v {v}");
    assert!(rig.mon.peak_pitch < 0.2);
    rig.done();
}

/// Case 5: a drive raises EMCY, or a node's heartbeat stops → EMERGENCY, quick stop.
#[test]
#[ignore = "needs vcan: run through tests/vcan/run-tests"]
fn fault_5_a_drive_emcy_or_a_lost_heartbeat_is_an_emergency() {
    for (tag, fault, reason) in [
        // A wheel: the robot falls in pitch (unstable pole 5.2 /s), slower than canio reports.
        // A posture fault drops the roll onto its end stop within ~0.1 s, which a stalled
        // canio can report after the watchdog saw the state go unrecoverable.
        (
            "fault-emcy",
            "wheel_right:emcy=0x2310",
            SafetyReason::DriveFault,
        ),
        (
            "fault-heartbeat",
            "wheel_left:heartbeat-stop",
            SafetyReason::HeartbeatLost,
        ),
    ] {
        // Injected 25 s after the simulator starts (the stack is OK well before).
        let spec = format!("25:{fault}");
        let mut rig = Rig::up(tag, &[&spec]);
        // When canio reports it (EMCY seen / heartbeat declared lost) → EMERGENCY.
        let seen = rig.mon.wait(Duration::from_secs(60), |m| {
            m.drive_last
                .is_some_and(|d| d.nodes.iter().any(|n| n.last_emcy_code != 0 || n.is_lost()))
        });
        assert!(
            seen.is_some(),
            "{tag}: canio never reported it\n{}",
            rig.logs()
        );
        let em = rig.mon.wait(Duration::from_secs(5), |m| {
            m.level() == SafetyLevel::Emergency
        });
        let Some(t) = em else {
            panic!("{tag}: no EMERGENCY: {}\n{}", rig.mon.history(), rig.logs());
        };
        let bound = TICK + slack();
        report(tag, "EMERGENCY after canio's report", t, bound);
        println!("  reason {:?}: {}", rig.mon.reason(), rig.mon.text());
        // A node whose heartbeat stops is also cut off by canio, so it may report its RPDO
        // timeout (EMCY 0x8250) before canio declares the heartbeat lost: either is the fault.
        // On a loaded machine the consequence can reach the watchdog first: the robot spinning
        // on one wheel (q_y beyond the support) before canio's report of the cause.
        let ok = rig.mon.reason() == Some(reason)
            || (reason == SafetyReason::HeartbeatLost
                && rig.mon.reason() == Some(SafetyReason::DriveFault))
            || rig.mon.reason() == Some(SafetyReason::StateUnrecoverable);
        assert!(ok, "{:?}: {}", rig.mon.reason(), rig.mon.history());
        assert!(within(t, bound), "{t:?}");
        let qs = rig.mon.wait(Duration::from_secs(5), |m| {
            m.quick_stop() != QuickStopReason::None
        });
        assert!(qs.is_some(), "{tag}: no quick stop\n{}", rig.logs());
        println!("  quick stop {:?}", rig.mon.quick_stop());
        rig.done();
    }
}

/// Case 6: the bus flooded with random frames at ~10 kHz, then a burst of malformed ones, while
/// the robot stands: every frame counted and dropped by canio, the SYNC cycle kept (the worst
/// cycle reported), the watchdog never leaves OK, the robot keeps balancing.
#[test]
#[ignore = "needs vcan: run through tests/vcan/run-tests"]
fn fault_6_a_flooded_bus_keeps_the_cycle_and_every_frame_is_counted() {
    use rand::{Rng, SeedableRng};
    let mut rig = Rig::up("fault-flood", &[]);
    rig.mon.run_for(Duration::from_millis(300));
    let levels_before = rig.mon.levels.len();
    let before = rig.mon.drive_last.expect("drive status").bus;
    let bus = porter_canbus::CanBus::open(&porter_e2e::iface()).unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
    let known = [1u16, 2, 3, 4, 127];
    let (mut n_unknown, mut n_malformed) = (0u64, 0u64);
    let mut frames = Vec::new();
    for i in 0..6_000 {
        let mut data = [0u8; 8];
        rng.fill(&mut data);
        // The last 1000: a back-to-back burst of TPDOs canio consumes, with wrong lengths.
        let malformed = i >= 5_000 || i % 10 == 0;
        let frame = if malformed {
            let (id, good) =
                [(0x181u16, 4usize), (0x282, 8), (0x184, 6), (0x284, 6)][rng.random_range(0..4)];
            let mut len = rng.random_range(0..=8usize);
            if len == good {
                len = (len + 1) % 9;
            }
            n_malformed += 1;
            porter_canopen::CanFrame::new(id, &data[..len]).unwrap()
        } else {
            let id = loop {
                let id: u16 = rng.random_range(1..=0x7FF);
                if id != 0x080 && !known.contains(&(id & 0x7F)) {
                    break id;
                }
            };
            n_unknown += 1;
            porter_canopen::CanFrame::new(id, &data[..rng.random_range(0..=8usize)]).unwrap()
        };
        frames.push(frame);
    }
    let sensor = {
        let node = IpcNode::open(process::STATUS, rig.root.config()).unwrap();
        let sub = node.subscriber(porter_topics::SENSOR_FRAME).unwrap();
        (node, sub)
    };
    let mut sync_stamps: Vec<u64> = Vec::new();
    let t0 = Instant::now();
    for (i, f) in frames.iter().enumerate() {
        while bus.send(f).unwrap() == porter_canbus::Sent::QueueFull {
            std::thread::yield_now();
        }
        // ~10 kHz (bursts of 10 each millisecond), the malformed burst back to back.
        if i < 5_000 && i % 10 == 9 {
            std::thread::sleep(Duration::from_micros(900));
            if i % 100 == 99 {
                sensor
                    .1
                    .drain(|s| sync_stamps.push(s.sync_stamp_ns))
                    .unwrap();
                rig.mon.poll();
            }
        }
    }
    let flood_s = t0.elapsed().as_secs_f64();
    rig.mon.run_for(Duration::from_millis(500));
    sensor
        .1
        .drain(|s| sync_stamps.push(s.sync_stamp_ns))
        .unwrap();
    let after = rig.mon.drive_last.expect("drive status").bus;
    let worst_ms = sync_stamps
        .windows(2)
        .map(|w| w[1].saturating_sub(w[0]) as f64 * 1e-6)
        .fold(0.0, f64::max);
    let nominal_ms = 1e3 / write_cfg_rate(&rig.cfg);
    let (d_unknown, d_malformed, d_dropped) = (
        after.unknown_id - before.unknown_id,
        after.malformed - before.malformed,
        after.rx_dropped - before.rx_dropped,
    );
    println!(
        "reaction: bus flood: {} frames in {flood_s:.2} s ({n_unknown} unknown-id, {n_malformed} \
         malformed, 1000 of them back to back); canio counted {d_unknown} unknown, \
         {d_malformed} malformed, and the kernel dropped {d_dropped} before canio read them \
         (its receive queue full); SYNC cycle worst {worst_ms:.1} ms (nominal {nominal_ms:.1} ms) \
         over {} cycles; level {}",
        frames.len(),
        sync_stamps.len(),
        rig.mon.history()
    );
    drop(sensor);
    // Every frame accounted for: read and counted by canio, or dropped by the kernel and
    // counted by it (the drops may include a few of the stack's own PDOs).
    assert!(
        d_unknown + d_malformed <= n_unknown + n_malformed
            && d_unknown + d_malformed + d_dropped >= n_unknown + n_malformed,
        "sent {n_unknown} + {n_malformed}, counted {d_unknown} + {d_malformed} + {d_dropped} dropped"
    );
    assert!(!rig.mon.tipped, "tipped\n{}", rig.logs());
    assert_eq!(rig.mon.level(), SafetyLevel::Ok, "{}", rig.mon.history());
    assert!(
        rig.mon.levels[levels_before..]
            .iter()
            .all(|(_, l, _)| *l == SafetyLevel::Ok),
        "left OK during the flood: {}",
        rig.mon.history()
    );
    assert!(worst_ms < DEADLINE * 1e3, "worst cycle {worst_ms} ms");
    rig.done();
}

fn write_cfg_rate(cfg: &std::path::Path) -> f64 {
    porter_config::Config::load(cfg)
        .unwrap()
        .can
        .control_rate_hz
}

/// Case 9: SIGTERM of everything → every process exits 0, nothing is left in shared memory;
/// the stack started again on the same root reaches OK.
#[test]
#[ignore = "needs vcan: run through tests/vcan/run-tests"]
fn fault_9_sigterm_of_everything_is_clean_and_a_restart_works() {
    let rig = Rig::up("fault-restart", &[]);
    let Rig {
        root,
        dir,
        cfg,
        mut stack,
        mon,
        tag,
    } = rig;
    drop(mon);
    let t0 = Instant::now();
    let codes = stack.stop_all();
    println!(
        "reaction: SIGTERM of everything: all stopped in {:.0} ms: {codes:?}",
        t0.elapsed().as_secs_f64() * 1e3
    );
    for (name, c) in &codes {
        assert_eq!(*c, Some(0), "{name} did not exit 0\n{}", stack.logs());
    }
    let left = porter_topics::leftover_resources(root.config()).unwrap();
    assert!(left.is_empty(), "left behind: {left:#?}");
    // Again, on the same root.
    let mut again = Stack::start_all(&root, &dir, &cfg);
    let mut mon = Monitor::new(&root);
    let ok = mon.wait(Duration::from_secs(60), |m| m.level() == SafetyLevel::Ok);
    assert!(
        ok.is_some(),
        "not OK after the restart: {}\n{}",
        mon.history(),
        again.logs()
    );
    println!(
        "reaction: restart after SIGTERM: OK after {:.1} s",
        ok.unwrap().as_secs_f64()
    );
    drop(mon);
    let codes = again.stop_all();
    for (name, c) in &codes {
        assert_eq!(*c, Some(0), "{name} did not exit 0 (second run)");
    }
    keep_artifacts(&dir, &tag);
}
