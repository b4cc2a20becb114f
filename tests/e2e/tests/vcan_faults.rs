//! The fault-injection suite (docs/safety.md): each fault injected for real into the whole
//! stack on vcan — the simulated robot, canio, estimator, mpc, control and the watchdog, each a
//! real process on a private iceoryx2 root — and its reaction measured against a bound.
//!
//! tests/vcan/run-tests runs it on the instruction-count rig ([`porter_e2e::on_icount_rig`]),
//! with the shipped file as it is ([`porter_e2e::write_spec_config`]: every deadline and the
//! real-time scheduling as shipped, at the guest's rates). Every bound is derived from that
//! configuration ([`Bounds`]): the deadline the reaction waits for, the ticks of the processes
//! that react, and the scheduling slack of the machine ([`porter_e2e::scheduling_slack_ms`]:
//! the rig's stall-probe p99). Reaction times are read from the processes' own stamps (the
//! watchdog's SafetyState, canio's DriveStatus: CLOCK_MONOTONIC at publication) against the
//! instant of the fault, so the test's own polling does not count. Every measured time is
//! printed (`reaction:` lines) for docs/safety.md. Elsewhere (a host with vcan) the suite runs
//! with [`porter_e2e::TEST_TIMEOUTS`] and the host clock's slack, the bounds derived the same way.

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use porter_e2e::{Proc, ScratchRoot, Stack, keep_artifacts, logdir};
use porter_topics::{
    ACTUATOR_COMMAND, DRIVE_STATUS, DriveStatus, IpcNode, MOTION_COMMAND, MPC_REFERENCE,
    MotionCommand, PlantTruth, QuickStopReason, Rates, SAFETY_STATE, SENSOR_FRAME, SIM_TRUTH,
    STATE_ESTIMATE, SafetyLevel, SafetyReason, SafetyState, Subscriber, TopicSpec, monotonic_ns,
    process,
};
use porter_watchdog::{RULES, Settings, rule_index};

/// The reaction bounds the configuration implies [s].
struct Bounds {
    wd: Settings,
    /// The watchdog's tick.
    tick: f64,
    /// The watchdog's node scan period.
    scan: f64,
    /// One SYNC (canio's cycle).
    sync: f64,
    /// The drives' RPDO timeout.
    rpdo_timeout: f64,
    /// The simulated drives' step (the plant's period).
    plant_step: f64,
    /// How late a process may act here ([`porter_e2e::scheduling_slack_ms`]).
    slack: f64,
    rates: Rates,
}

impl Bounds {
    fn of(cfg: &porter_config::Config) -> Bounds {
        let wd = Settings::from_config(cfg);
        Bounds {
            tick: wd.tick_ns as f64 * 1e-9,
            scan: cfg.watchdog.node_scan_period,
            sync: 1.0 / cfg.can.control_rate_hz,
            rpdo_timeout: f64::from(cfg.can.drive_rpdo_timeout_ms) * 1e-3,
            plant_step: 1.0 / cfg.plant.rate_hz,
            slack: porter_e2e::scheduling_slack_ms() * 1e-3,
            rates: Rates::new(cfg.can.control_rate_hz, cfg.mpc.ts()),
            wd,
        }
    }

    /// The watchdog's deadline of `topic` (its registry deadline, at least
    /// `watchdog.deadline_floor`, plus the tick in which it drains) [s].
    fn deadline(&self, topic: &TopicSpec) -> f64 {
        let i = rule_index(topic.name).unwrap_or_else(|| panic!("{} has no rule", topic.name));
        assert_eq!(RULES[i].spec.name, topic.name);
        self.wd.deadline_ns[i] as f64 * 1e-9
    }

    /// From the last sample of `topic` published (or the fault, when it comes later) to the
    /// watchdog's reaction: the deadline, one tick until that sample is drained, one tick of
    /// granularity of the check, the slack.
    fn lost(&self, topic: &TopicSpec) -> f64 {
        self.deadline(topic) + 2.0 * self.tick + self.slack
    }

    /// A process's death: its topic's deadline ([`Bounds::lost`]) or the node scan (a period
    /// and one tick), whichever comes first.
    fn died(&self, topic: &TopicSpec) -> f64 {
        self.lost(topic).min(self.scan + self.tick + self.slack)
    }

    /// A topic's nominal period [s].
    fn period(&self, topic: &TopicSpec) -> f64 {
        topic
            .period(&self.rates)
            .map_or(f64::INFINITY, |d| d.as_secs_f64())
    }
}

fn secs(ns: u64) -> f64 {
    ns as f64 * 1e-9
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
    /// Every level transition: the SafetyState's stamp, the level, its reason, "reason: text".
    levels: Vec<(u64, SafetyLevel, Option<SafetyReason>, String)>,
    /// DriveStatus stamped before this does not count for the two below: the start-up (the
    /// drives report their boot-time timeouts until canio has enabled them).
    since_ns: u64,
    /// The stamp of the first DriveStatus that showed a quick stop.
    quick_stop_ns: Option<u64>,
    /// The stamp of the first DriveStatus that reported a node's EMCY or a lost node.
    node_fault_ns: Option<u64>,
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
            since_ns: u64::MAX,
            quick_stop_ns: None,
            node_fault_ns: None,
        }
    }

    fn poll(&mut self) {
        let mut states = Vec::new();
        self.safety.drain(|s| states.push(*s)).unwrap();
        for s in states {
            if self.state.is_none_or(|p| p.level != s.level) {
                self.levels.push((
                    s.header.stamp_ns,
                    s.level(),
                    s.reason(),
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
        let (mut qs, mut nf, since) = (self.quick_stop_ns, self.node_fault_ns, self.since_ns);
        self.drive
            .drain(|x| {
                if x.header.stamp_ns < since {
                    d = Some(*x);
                    return;
                }
                if x.quick_stop().is_some_and(|r| r != QuickStopReason::None) {
                    qs.get_or_insert(x.header.stamp_ns);
                }
                if x.nodes.iter().any(|n| n.last_emcy_code != 0 || n.is_lost()) {
                    nf.get_or_insert(x.header.stamp_ns);
                }
                d = Some(*x);
            })
            .unwrap();
        (self.quick_stop_ns, self.node_fault_ns) = (qs, nf);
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

    /// The stamp of the first transition to `level` at or after `since_ns`.
    fn reached(&self, level: SafetyLevel, since_ns: u64) -> Option<u64> {
        self.transition(level, since_ns).map(|(t, _)| t)
    }

    /// The first transition to `level` at or after `since_ns`: its stamp and reason.
    fn transition(&self, level: SafetyLevel, since_ns: u64) -> Option<(u64, Option<SafetyReason>)> {
        self.levels
            .iter()
            .find(|(t, l, _, _)| *l == level && *t >= since_ns)
            .map(|(t, _, r, _)| (*t, *r))
    }

    fn history(&self) -> String {
        self.levels
            .iter()
            .map(|(_, l, _, r)| format!("{l} ({r})"))
            .collect::<Vec<_>>()
            .join(" → ")
    }
}

/// Publishes (v_ref, ω_refc) at 20 Hz from its own thread (as `motion`), whatever the test's
/// thread is doing; `None` stops the commands.
struct MotionSource {
    command: Arc<std::sync::Mutex<Option<(f64, f64)>>>,
    stop: Arc<std::sync::atomic::AtomicBool>,
    /// CLOCK_MONOTONIC just before the last command was published [ns].
    last_ns: Arc<AtomicU64>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl MotionSource {
    fn start(root: &ScratchRoot) -> MotionSource {
        let command = Arc::new(std::sync::Mutex::new(Some((0.0, 0.0))));
        let stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
        let last_ns = Arc::new(AtomicU64::new(0));
        let cfg = root.config().clone();
        let (c, st, last) = (command.clone(), stop.clone(), last_ns.clone());
        let thread = std::thread::spawn(move || {
            let node = IpcNode::open(process::MOTION, &cfg).unwrap();
            let out = node.publisher(MOTION_COMMAND).unwrap();
            while !st.load(Ordering::Relaxed) {
                let now = *c.lock().unwrap();
                if let Some((v_ref, omega_refc)) = now {
                    let mut m = MotionCommand {
                        v_ref,
                        omega_refc,
                        ..Default::default()
                    };
                    m.header.set_valid(true);
                    last.store(monotonic_ns(), Ordering::Relaxed);
                    out.publish(m).unwrap();
                }
                std::thread::sleep(Duration::from_millis(50));
            }
        });
        MotionSource {
            command,
            stop,
            last_ns,
            thread: Some(thread),
        }
    }

    fn set(&self, c: Option<(f64, f64)>) {
        *self.command.lock().unwrap() = c;
    }
}

impl Drop for MotionSource {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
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
    b: Bounds,
    tag: String,
}

impl Rig {
    /// Starts everything (the simulator with `sim_inject` faults), commands a stand (the test
    /// is the motion source), and waits until the watchdog says OK.
    fn up(tag: &str, sim_inject: &[&str]) -> Rig {
        let root = ScratchRoot::new(tag);
        let dir = logdir(tag);
        let cfg = porter_e2e::write_stack_config(&dir);
        let b = Bounds::of(&porter_config::Config::load(&cfg).unwrap());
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
            b,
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
        rig.mon.since_ns = rig.mon.reached(SafetyLevel::Ok, 0).unwrap_or(0);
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

    /// Sends `sig` to process `name`; CLOCK_MONOTONIC just before [ns].
    fn kill(&mut self, name: &str, sig: i32) -> u64 {
        let t = monotonic_ns();
        self.stack.get(name).signal(sig);
        t
    }

    fn done(mut self) {
        let _ = self.stack.stop_all();
        keep_artifacts(&self.dir, &self.tag);
    }
}

/// When each drive (nodes 1–3) first sent EMCY 0x8250 (RPDO timeout) at or after `since_ns`,
/// by the kernel's receive stamps of `sniffer`, waiting up to `timeout` for each.
fn rpdo_timeout_emcys(
    sniffer: &porter_e2e::Sniffer,
    since_ns: u64,
    timeout: Duration,
) -> [Option<u64>; 3] {
    [0x081u16, 0x082, 0x083].map(|id| {
        sniffer
            .wait_for(since_ns, timeout, |f| {
                f.id() == id
                    && f.data().len() >= 2
                    && u16::from_le_bytes([f.data()[0], f.data()[1]]) == 0x8250
            })
            .map(|s| s.t_ns)
    })
}

/// Prints a reaction and asserts it within `bound` [s].
fn judge(case: &str, what: &str, t: f64, bound: f64) {
    println!(
        "reaction: {case}: {what} after {:.1} ms (bound {:.1} ms)",
        t * 1e3,
        bound * 1e3
    );
    assert!(
        t <= bound,
        "{case}: {what} after {:.1} ms, bound {:.1} ms",
        t * 1e3,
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
        m.reached(SafetyLevel::Degraded, t_kill).is_some()
    });
    let Some(_) = degraded else {
        panic!("no DEGRADED: {}\n{}", rig.mon.history(), rig.logs());
    };
    let t = secs(rig.mon.reached(SafetyLevel::Degraded, t_kill).unwrap() - t_kill);
    // The node scan (the death) or the MPC's deadline (its references stop), whichever first.
    judge(
        "mpc SIGKILL",
        "DEGRADED",
        t,
        rig.b.died(MPC_REFERENCE.spec()),
    );
    let why = rig.mon.transition(SafetyLevel::Degraded, t_kill).unwrap().1;
    assert!(
        matches!(
            why,
            Some(SafetyReason::ProcessDied | SafetyReason::MpcStale)
        ),
        "{why:?}: {}",
        rig.mon.history()
    );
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
    let t_restart = monotonic_ns();
    rig.stack.restart(&rig.root, &rig.dir, &rig.cfg, "mpc");
    let ok = rig.mon.wait(Duration::from_secs(30), |m| {
        m.reached(SafetyLevel::Ok, t_restart).is_some()
    });
    let Some(_) = ok else {
        panic!(
            "not OK after the restart: {}\n{}",
            rig.mon.history(),
            rig.logs()
        );
    };
    let t_ok = rig.mon.reached(SafetyLevel::Ok, t_restart).unwrap();
    // A DEGRADED cause must be gone for watchdog.recover_after before the level drops: the
    // restart is judged by its figure (printed for docs/safety.md), not a bound.
    println!(
        "reaction: mpc restart: OK after {:.0} ms (recover_after {:.0} ms); kill to OK again {:.1} s",
        secs(t_ok - t_restart) * 1e3,
        secs(rig.b.wd.recover_after_ns) * 1e3,
        secs(t_ok - t_kill)
    );
    assert!(
        secs(t_ok - t_restart) >= secs(rig.b.wd.recover_after_ns),
        "OK before recover_after"
    );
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
    for (name, topics) in [
        ("estimator", [STATE_ESTIMATE.spec(), STATE_ESTIMATE.spec()]),
        (
            "control",
            [ACTUATOR_COMMAND.spec(), ACTUATOR_COMMAND.spec()],
        ),
        ("canio", [SENSOR_FRAME.spec(), DRIVE_STATUS.spec()]),
    ] {
        let mut rig = Rig::up(&format!("fault-kill-{name}"), &[]);
        rig.mon.run_for(Duration::from_millis(500));
        // Recording the bus from before the kill: the drives' EMCYs come one RPDO timeout after.
        let sniffer =
            (name == "canio").then(|| porter_e2e::Sniffer::start(&porter_e2e::iface()).unwrap());
        let t_kill = rig.kill(name, libc::SIGKILL);
        let em = rig.mon.wait(Duration::from_secs(5), |m| {
            m.reached(SafetyLevel::Emergency, t_kill).is_some()
        });
        let Some(_) = em else {
            panic!(
                "{name}: no EMERGENCY: {}\n{}",
                rig.mon.history(),
                rig.logs()
            );
        };
        let t_em = rig.mon.reached(SafetyLevel::Emergency, t_kill).unwrap();
        let bound = rig.b.died(topics[0]).min(rig.b.died(topics[1]));
        judge(
            &format!("{name} SIGKILL"),
            "EMERGENCY",
            secs(t_em - t_kill),
            bound,
        );
        println!("  reason {:?}: {}", rig.mon.reason(), rig.mon.text());
        let expected = match name {
            "estimator" => [SafetyReason::EstimatorStale, SafetyReason::ProcessDied],
            "control" => [SafetyReason::ControlStale, SafetyReason::ProcessDied],
            _ => [SafetyReason::CanioStale, SafetyReason::ProcessDied],
        };
        let why = rig
            .mon
            .transition(SafetyLevel::Emergency, t_kill)
            .unwrap()
            .1;
        assert!(
            why.is_some_and(|r| expected.contains(&r)),
            "{name}: reason {why:?}, expected one of {expected:?}: {}",
            rig.mon.history()
        );
        if let Some(sniffer) = sniffer {
            // The drives stop on their own: no RPDO for their timeout → quick stop, reported
            // by EMCY 0x8250 from each of the three drives (a drive checks the timeout at its
            // step).
            let seen = rpdo_timeout_emcys(&sniffer, t_kill, Duration::from_secs(5));
            let Some(last) = seen.iter().copied().collect::<Option<Vec<u64>>>() else {
                panic!(
                    "drives did not report their RPDO timeout: {seen:?}\n{}",
                    rig.logs()
                );
            };
            let t = secs(last.into_iter().max().unwrap() - t_kill);
            judge(
                "canio SIGKILL",
                "every drive in quick stop on its own (EMCY 0x8250)",
                t,
                rig.b.rpdo_timeout + rig.b.plant_step + rig.b.slack,
            );
        } else {
            let qs = rig
                .mon
                .wait(Duration::from_secs(5), |m| m.quick_stop_ns.is_some());
            let Some(_) = qs else {
                panic!("{name}: canio did not quick-stop\n{}", rig.logs());
            };
            // canio reads the safety state at its next SYNC and quick-stops in that cycle; its
            // DriveStatus shows it at the next publication (drive_status_rate_hz).
            let cfg = porter_config::Config::load(&rig.cfg).unwrap();
            let status_period = 1.0 / cfg.can.drive_status_rate_hz;
            let t = secs(rig.mon.quick_stop_ns.unwrap().saturating_sub(t_em));
            judge(
                &format!("{name} SIGKILL"),
                "canio quick stop after the EMERGENCY (its DriveStatus)",
                t,
                rig.b.sync + status_period + rig.b.slack,
            );
            println!("  quick stop {:?}", rig.mon.quick_stop());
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
    let t_stop = rig.kill("estimator", libc::SIGSTOP);
    let em = rig.mon.wait(Duration::from_secs(5), |m| {
        m.reached(SafetyLevel::Emergency, t_stop).is_some()
    });
    rig.stack.get("estimator").signal(libc::SIGCONT);
    let Some(_) = em else {
        panic!("no EMERGENCY: {}\n{}", rig.mon.history(), rig.logs());
    };
    let t = secs(rig.mon.reached(SafetyLevel::Emergency, t_stop).unwrap() - t_stop);
    let topic = STATE_ESTIMATE.spec();
    judge("estimator SIGSTOP", "EMERGENCY", t, rig.b.lost(topic));
    println!("  reason {:?}: {}", rig.mon.reason(), rig.mon.text());
    assert_eq!(
        rig.mon
            .transition(SafetyLevel::Emergency, t_stop)
            .unwrap()
            .1,
        Some(SafetyReason::EstimatorStale),
        "{}",
        rig.mon.history()
    );
    // Not before the deadline: the last estimate was published at most one period before the
    // stop.
    let earliest = rig.b.deadline(topic) - rig.b.period(topic);
    assert!(
        t >= earliest,
        "EMERGENCY {:.1} ms after the stop, before the deadline allows ({:.1} ms)",
        t * 1e3,
        earliest * 1e3
    );
    // Latched: the estimator back does not end it.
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
    let t_set = monotonic_ns();
    let ss = rig.mon.wait(Duration::from_secs(5), |m| {
        m.reached(SafetyLevel::SafeStop, t_set).is_some()
    });
    let Some(_) = ss else {
        panic!("no SAFE_STOP: {}\n{}", rig.mon.history(), rig.logs());
    };
    // The deadline counts from the last command published.
    let t_last = rig.mon.source.last_ns.load(Ordering::Relaxed);
    let t = secs(rig.mon.reached(SafetyLevel::SafeStop, t_set).unwrap() - t_last);
    judge(
        "motion command lost",
        "SAFE_STOP after the last command",
        t,
        rig.b.lost(MOTION_COMMAND.spec()),
    );
    println!("  reason {:?}: {}", rig.mon.reason(), rig.mon.text());
    assert_eq!(
        rig.mon.transition(SafetyLevel::SafeStop, t_set).unwrap().1,
        Some(SafetyReason::MotionCommandStale),
        "{}",
        rig.mon.history()
    );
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
        // Injected 8 s after the simulator starts: the stack is OK after ~1 s on the rig (it
        // must be: a fault before OK leaves the level at SAFE_STOP, and Rig::up fails).
        let spec = format!("8:{fault}");
        let mut rig = Rig::up(tag, &[&spec]);
        // When canio reports it (EMCY seen / heartbeat declared lost) → EMERGENCY.
        let seen = rig
            .mon
            .wait(Duration::from_secs(60), |m| m.node_fault_ns.is_some());
        assert!(
            seen.is_some(),
            "{tag}: canio never reported it\n{}",
            rig.logs()
        );
        let t_report = rig.mon.node_fault_ns.unwrap();
        // The first EMERGENCY since start-up (one before canio's report would be judged too:
        // its reason is then not the fault's).
        let em = rig.mon.wait(Duration::from_secs(5), |m| {
            m.reached(SafetyLevel::Emergency, 0).is_some()
        });
        let Some(_) = em else {
            panic!("{tag}: no EMERGENCY: {}\n{}", rig.mon.history(), rig.logs());
        };
        let (t_em, why) = rig.mon.transition(SafetyLevel::Emergency, 0).unwrap();
        let t = (t_em as f64 - t_report as f64) * 1e-9;
        // The watchdog drains the DriveStatus at its next tick and decides in it.
        judge(
            tag,
            "EMERGENCY after canio's report (its DriveStatus)",
            t,
            rig.b.tick + rig.b.slack,
        );
        println!("  reason {:?}: {}", rig.mon.reason(), rig.mon.text());
        assert_eq!(why, Some(reason), "{tag}: {}", rig.mon.history());
        let qs = rig
            .mon
            .wait(Duration::from_secs(5), |m| m.quick_stop_ns.is_some());
        assert!(qs.is_some(), "{tag}: no quick stop\n{}", rig.logs());
        println!("  quick stop {:?}", rig.mon.quick_stop());
        rig.done();
    }
}

/// Case 10: the IMU's PDOs stop (the sensor unplugged) → EMERGENCY (imu-lost) at the shipped
/// `watchdog.imu_lost_after`, and canio quick-stops.
#[test]
#[ignore = "needs vcan: run through tests/vcan/run-tests"]
fn fault_10_imu_pdos_lost_is_an_emergency_at_imu_lost_after() {
    let mut rig = Rig::up("fault-imu", &["8:imu:tpdo-drop"]);
    let node = IpcNode::open(process::STATUS, rig.root.config()).unwrap();
    let sensor = node.subscriber(porter_topics::SENSOR_FRAME).unwrap();
    let imu = porter_topics::missing::IMU_TPDO1_RATE | porter_topics::missing::IMU_TPDO2_ACCEL;
    // The first frame canio closed without the IMU's PDOs (its stamp: the cycle's end).
    let mut first_missing = None;
    let t0 = Instant::now();
    while first_missing.is_none() && t0.elapsed() < Duration::from_secs(30) {
        sensor
            .drain(|f| {
                if f.missing & imu != 0 && f.header.stamp_ns >= rig.mon.since_ns {
                    first_missing.get_or_insert(f.header.stamp_ns);
                }
            })
            .unwrap();
        rig.mon.poll();
        std::thread::sleep(Duration::from_millis(2));
    }
    let Some(t_missing) = first_missing else {
        panic!("no frame without the IMU's PDOs\n{}", rig.logs());
    };
    let em = rig.mon.wait(Duration::from_secs(5), |m| {
        m.reached(SafetyLevel::Emergency, 0).is_some()
    });
    let Some(_) = em else {
        panic!("no EMERGENCY: {}\n{}", rig.mon.history(), rig.logs());
    };
    let (t_em, why) = rig.mon.transition(SafetyLevel::Emergency, 0).unwrap();
    let t = (t_em as f64 - t_missing as f64) * 1e-9;
    // The watchdog drains the frame at its next tick, and decides at the first tick after
    // imu_lost_after has passed.
    let bound = secs(rig.b.wd.imu_lost_after_ns) + 2.0 * rig.b.tick + rig.b.slack;
    judge(
        "IMU PDOs dropped",
        "EMERGENCY after the first frame without them",
        t,
        bound,
    );
    println!("  reason {why:?}: {}", rig.mon.text());
    assert_eq!(why, Some(SafetyReason::ImuLost), "{}", rig.mon.history());
    // Not before: the watchdog counts from the frame's arrival, after its stamp.
    assert!(
        t > secs(rig.b.wd.imu_lost_after_ns),
        "EMERGENCY {:.1} ms after the first frame without the IMU: before imu_lost_after",
        t * 1e3
    );
    let qs = rig
        .mon
        .wait(Duration::from_secs(5), |m| m.quick_stop_ns.is_some());
    assert!(qs.is_some(), "no quick stop\n{}", rig.logs());
    println!("  quick stop {:?}", rig.mon.quick_stop());
    drop(sensor);
    drop(node);
    rig.done();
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
    // (seq, the SYNC stamp) of every SensorFrame: canio publishes one per SYNC, so consecutive
    // seqs tell the test lost none, and the stamps give the SYNC grid.
    let mut sync_stamps: Vec<(u64, u64)> = Vec::new();
    let t0 = Instant::now();
    for (i, f) in frames.iter().enumerate() {
        while bus.send(f).unwrap() == porter_canbus::Sent::QueueFull {
            std::thread::yield_now();
        }
        // ~10 kHz (bursts of 10 each millisecond), the malformed burst back to back.
        if i < 5_000 && i % 10 == 9 {
            std::thread::sleep(Duration::from_micros(900));
        }
        // Drained in the burst too: it takes longer than the subscriber's 128 frames (0.5 s at
        // 250 Hz) on the rig's core, and a frame the test lost would read as a skipped SYNC.
        if i % 100 == 99 {
            sensor
                .1
                .drain(|s| sync_stamps.push((s.header.seq, s.sync_stamp_ns)))
                .unwrap();
            rig.mon.poll();
        }
    }
    let flood_s = t0.elapsed().as_secs_f64();
    rig.mon.run_for(Duration::from_millis(500));
    sensor
        .1
        .drain(|s| sync_stamps.push((s.header.seq, s.sync_stamp_ns)))
        .unwrap();
    let after = rig.mon.drive_last.expect("drive status").bus;
    let lost_by_the_test = sync_stamps
        .windows(2)
        .filter(|w| w[1].0 != w[0].0 + 1)
        .count();
    let stamps: Vec<u64> = sync_stamps.iter().map(|s| s.1).collect();
    let nominal_ns = 1e9 / write_cfg_rate(&rig.cfg);
    let sync = porter_e2e::SyncStats::of(&stamps, nominal_ns);
    let (d_unknown, d_malformed, d_dropped) = (
        after.unknown_id - before.unknown_id,
        after.malformed - before.malformed,
        after.rx_dropped - before.rx_dropped,
    );
    println!(
        "reaction: bus flood: {} frames in {flood_s:.2} s ({n_unknown} unknown-id, {n_malformed} \
         malformed, 1000 of them back to back); canio counted {d_unknown} unknown, \
         {d_malformed} malformed, and the kernel dropped {d_dropped} before canio read them \
         (its receive queue full); SYNC during and after it (SensorFrame stamps): {sync}; \
         level {}",
        frames.len(),
        rig.mon.history()
    );
    drop(sensor);
    // Every frame accounted for: read and counted by canio, or dropped by the kernel and
    // counted by it (the drops may include a few of the stack's own PDOs).
    if d_dropped == 0 {
        assert_eq!(d_unknown, n_unknown, "unknown ids counted");
        assert_eq!(d_malformed, n_malformed, "malformed frames counted");
    } else {
        assert!(
            d_unknown + d_malformed <= n_unknown + n_malformed
                && d_unknown + d_malformed + d_dropped >= n_unknown + n_malformed,
            "sent {n_unknown} + {n_malformed}, counted {d_unknown} + {d_malformed} + {d_dropped} dropped"
        );
    }
    assert!(!rig.mon.tipped, "tipped\n{}", rig.logs());
    assert_eq!(rig.mon.level(), SafetyLevel::Ok, "{}", rig.mon.history());
    assert!(
        rig.mon.levels[levels_before..]
            .iter()
            .all(|(_, l, _, _)| *l == SafetyLevel::Ok),
        "left OK during the flood: {}",
        rig.mon.history()
    );
    // The cycle kept: no SYNC skipped, none late by the drives' RPDO timeout.
    assert_eq!(
        lost_by_the_test, 0,
        "the test lost SensorFrames (its buffer overflowed): the SYNC count cannot be judged"
    );
    assert_eq!(sync.skipped, 0, "SYNC cycles skipped: {sync}");
    assert!(
        sync.max_us * 1e-6 < rig.b.rpdo_timeout,
        "a SYNC gap as long as the RPDO timeout ({} s): {sync}",
        rig.b.rpdo_timeout
    );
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
        b: _,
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

/// The bounds the suite judges by, against the values derived by hand from the shipped file at
/// the guest's rates (SYNC 250 Hz, Ts 80 ms, the watchdog's tick 10 ms): each topic's deadline
/// is its registry's periods plus the tick in which it drains, each loss two ticks and the
/// slack later. Runs on the host (no vcan): a bound that moved would show here first.
#[test]
fn the_bounds_are_the_shipped_deadlines() {
    let mut cfg = porter_config::Config::load(&porter_e2e::config_path()).unwrap();
    cfg.can.control_rate_hz = 250.0;
    let b = Bounds::of(&cfg);
    // [ms], to the ns (the slack is the stall probe's measured p99 on the rig).
    let ms = |x: f64| (x * 1e9).round() / 1e6;
    let slack = (porter_e2e::scheduling_slack_ms() * 1e6).round() / 1e6;
    assert_eq!(ms(b.tick), 10.0);
    assert_eq!(ms(b.sync), 4.0);
    assert_eq!(ms(b.rpdo_timeout), 20.0);
    assert_eq!(ms(b.scan), 500.0);
    // 5 SYNC periods of 4 ms, plus the tick.
    assert_eq!(ms(b.deadline(STATE_ESTIMATE.spec())), 30.0);
    assert_eq!(ms(b.deadline(SENSOR_FRAME.spec())), 30.0);
    assert_eq!(ms(b.deadline(ACTUATOR_COMMAND.spec())), 30.0);
    // 3 Ts of 80 ms; 5 periods of the 20 Hz motion command; each plus the tick.
    assert_eq!(ms(b.deadline(MPC_REFERENCE.spec())), 250.0);
    assert_eq!(ms(b.deadline(MOTION_COMMAND.spec())), 260.0);
    assert!((ms(b.lost(STATE_ESTIMATE.spec())) - (50.0 + slack)).abs() < 1e-6);
    assert!((ms(b.died(MPC_REFERENCE.spec())) - (270.0 + slack)).abs() < 1e-6);
    assert_eq!(ms(b.period(STATE_ESTIMATE.spec())), 4.0);
    assert_eq!(ms(secs(b.wd.imu_lost_after_ns)), 10.0);
}
