//! The `porter-watchdog` binary against real publishers over real iceoryx2 shared memory (the
//! test plays every other process): OK once every topic arrives, DEGRADED on a failing MPC
//! (references that fall back, as porter-mpc publishes them for a NaN or infeasible state),
//! EMERGENCY on a lost estimate, the reset refused while the cause lasts and accepted through
//! `porter_status::reset` (what `porter-status reset` runs) once it is gone; SIGTERM → exit 0.

use std::process::{Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use porter_status::reset::{ResetReport, reset};
use porter_topics::testing::sigterm_and_wait;
use porter_topics::{
    ACTUATOR_COMMAND, ActuatorCommand, Cia402State, DRIVE_STATUS, DriveStatus, FallbackKind,
    IpcNode, MOTION_COMMAND, MPC_REFERENCE, MotionCommand, MpcReference, NodeRole, SAFETY_STATE,
    SENSOR_FRAME, STATE_ESTIMATE, SafetyLevel, SafetyReason, SafetyState, ScratchRoot, SensorFrame,
    StateEstimate, estimate_valid, process,
};

const BIN: &str = env!("CARGO_BIN_EXE_porter-watchdog");

/// The shipped config with a deadline floor: this machine's scheduler stalls the test's
/// publisher thread now and then (a real-time PC would not).
fn config(dir: &std::path::Path) -> std::path::PathBuf {
    let shipped = std::fs::read_to_string(porter_config::SHIPPED_CONFIG).unwrap();
    let text = shipped.replace("\ndeadline_floor = 0.0 ", "\ndeadline_floor = 0.3 ");
    assert_ne!(text, shipped);
    let p = dir.join("porter.toml");
    std::fs::write(&p, text).unwrap();
    p
}

struct Knobs {
    stop: AtomicBool,
    estimate_off: AtomicBool,
    mpc_fallback: AtomicBool,
}

/// Publishes every watched topic at its nominal rate, each from a node of its process's name.
fn spawn_publishers(root: &ScratchRoot, k: Arc<Knobs>) -> std::thread::JoinHandle<()> {
    let cfg = root.config().clone();
    std::thread::spawn(move || {
        let n_can = IpcNode::open(process::CANIO, &cfg).unwrap();
        let n_est = IpcNode::open(process::ESTIMATOR, &cfg).unwrap();
        let n_ctl = IpcNode::open(process::CONTROL, &cfg).unwrap();
        let n_mpc = IpcNode::open(process::MPC, &cfg).unwrap();
        let n_mot = IpcNode::open(process::MOTION, &cfg).unwrap();
        let sensor = n_can.publisher(SENSOR_FRAME).unwrap();
        let drive = n_can.publisher(DRIVE_STATUS).unwrap();
        let est = n_est.publisher(STATE_ESTIMATE).unwrap();
        let cmd = n_ctl.publisher(ACTUATOR_COMMAND).unwrap();
        let mpc = n_mpc.publisher(MPC_REFERENCE).unwrap();
        let mot = n_mot.publisher(MOTION_COMMAND).unwrap();
        let mut i = 0u64;
        let t0 = Instant::now();
        while !k.stop.load(Ordering::Relaxed) {
            i += 1;
            let mut f = SensorFrame::default();
            f.header.set_valid(true);
            sensor.publish(f).unwrap();
            if !k.estimate_off.load(Ordering::Relaxed) {
                let mut e = StateEstimate {
                    validity: estimate_valid::REQUIRED,
                    v: 1.0,
                    ..Default::default()
                };
                e.header.set_valid(true);
                est.publish(e).unwrap();
            }
            let mut c = ActuatorCommand {
                enable: 1,
                ..Default::default()
            };
            c.header.set_valid(true);
            cmd.publish(c).unwrap();
            if i.is_multiple_of(10) {
                // The drives enabled, as canio reports them once it has walked them there.
                let mut d = DriveStatus::default();
                for role in [NodeRole::WheelLeft, NodeRole::WheelRight, NodeRole::Posture] {
                    d.node_mut(role).set_cia402(Cia402State::OperationEnabled);
                }
                d.header.set_valid(true);
                drive.publish(d).unwrap();
            }
            if i.is_multiple_of(25) {
                let mut m = MotionCommand {
                    v_ref: 1.0,
                    ..Default::default()
                };
                m.header.set_valid(true);
                mot.publish(m).unwrap();
            }
            if i.is_multiple_of(40) {
                let mut r = MpcReference::default();
                if k.mpc_fallback.load(Ordering::Relaxed) {
                    r.set_fallback(FallbackKind::PreviousPlan);
                }
                r.header.set_valid(true);
                mpc.publish(r).unwrap();
            }
            // The 2 ms grid, without drift.
            let next = t0 + Duration::from_millis(2 * i);
            if let Some(d) = next.checked_duration_since(Instant::now()) {
                std::thread::sleep(d);
            }
        }
    })
}

struct Watch {
    _node: IpcNode,
    sub: porter_topics::Subscriber<SafetyState>,
    last: Option<SafetyState>,
}

impl Watch {
    fn until(&mut self, timeout: Duration, level: SafetyLevel) -> Option<Duration> {
        let t0 = Instant::now();
        while t0.elapsed() < timeout {
            let mut last = self.last;
            self.sub.drain(|s| last = Some(*s)).unwrap();
            self.last = last;
            if self.last.is_some_and(|s| s.level() == level) {
                return Some(t0.elapsed());
            }
            std::thread::sleep(Duration::from_millis(2));
        }
        None
    }

    fn state(&self) -> SafetyState {
        self.last.unwrap()
    }
}

#[test]
fn the_watchdog_process_decides_and_the_reset_path_works_end_to_end() {
    let root = ScratchRoot::new("watchdog-process");
    let dir = std::env::temp_dir().join(format!("porter-watchdog-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let cfg = config(&dir);
    let knobs = Arc::new(Knobs {
        stop: AtomicBool::new(false),
        estimate_off: AtomicBool::new(false),
        mpc_fallback: AtomicBool::new(false),
    });
    let publishers = spawn_publishers(&root, knobs.clone());
    let (k, v) = root.env();
    let child = Command::new(BIN)
        .args(["--config", cfg.to_str().unwrap()])
        .env(k, v)
        .env("RUST_LOG", "info")
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let node = IpcNode::open(process::STATUS, root.config()).unwrap();
    let mut w = Watch {
        sub: node.subscriber(SAFETY_STATE).unwrap(),
        _node: node,
        last: None,
    };
    let mut run = || -> Result<(), String> {
        let fail = |what: &str, w: &Watch| {
            Err(format!(
                "{what}: {:?} {}",
                w.last.map(|s| s.level()),
                w.last
                    .map(|s| s.reason_text().to_owned())
                    .unwrap_or_default()
            ))
        };
        let Some(t) = w.until(Duration::from_secs(20), SafetyLevel::Ok) else {
            return fail("never OK", &w);
        };
        println!("OK {:.0} ms after the start", t.as_secs_f64() * 1e3);

        // A failing MPC: 3 fallbacks in a row (12.5 Hz) → DEGRADED.
        knobs.mpc_fallback.store(true, Ordering::Relaxed);
        let Some(t) = w.until(Duration::from_secs(5), SafetyLevel::Degraded) else {
            return fail("no DEGRADED", &w);
        };
        println!(
            "DEGRADED {:.0} ms after the first fallback",
            t.as_secs_f64() * 1e3
        );
        assert_eq!(w.state().reason(), Some(SafetyReason::MpcFailing));
        assert!(
            w.state().reason_text().contains("fallback previous-plan"),
            "{}",
            w.state().reason_text()
        );
        // Bounded by 3 samples + a tick, plus this machine's scheduling.
        assert!(t < Duration::from_millis(240 + 10 + 500), "{t:?}");
        knobs.mpc_fallback.store(false, Ordering::Relaxed);
        if w.until(Duration::from_secs(5), SafetyLevel::Ok).is_none() {
            return fail("not OK after the MPC recovered", &w);
        }

        // The estimate stops → EMERGENCY at its deadline (0.3 s floor + a tick).
        knobs.estimate_off.store(true, Ordering::Relaxed);
        let Some(t) = w.until(Duration::from_secs(5), SafetyLevel::Emergency) else {
            return fail("no EMERGENCY", &w);
        };
        println!(
            "EMERGENCY {:.0} ms after the estimate stopped",
            t.as_secs_f64() * 1e3
        );
        assert_eq!(w.state().reason(), Some(SafetyReason::EstimatorStale));
        assert!(t >= Duration::from_millis(290), "{t:?}");
        match reset(root.config(), Duration::from_secs(2)).unwrap() {
            ResetReport::Refused(s) => {
                assert!(
                    s.reason_text()
                        .starts_with("reset refused: porter/state_estimate"),
                    "{}",
                    s.reason_text()
                );
            }
            other => return Err(format!("expected a refusal: {other:?}")),
        }
        knobs.estimate_off.store(false, Ordering::Relaxed);
        std::thread::sleep(Duration::from_millis(500));
        let _ = w.until(Duration::from_millis(100), SafetyLevel::Ok);
        assert_eq!(w.state().level(), SafetyLevel::Emergency, "latched");
        match reset(root.config(), Duration::from_secs(2)).unwrap() {
            ResetReport::Accepted(s) => {
                assert_eq!(s.reset_count, 1);
                assert_eq!(s.level(), SafetyLevel::Ok, "{}", s.reason_text());
            }
            other => return Err(format!("expected the reset accepted: {other:?}")),
        }
        match reset(root.config(), Duration::from_secs(2)).unwrap() {
            ResetReport::NotNeeded(s) => assert_eq!(s.level(), SafetyLevel::Ok),
            other => return Err(format!("expected nothing to reset: {other:?}")),
        }
        Ok(())
    };
    let outcome = run();
    knobs.stop.store(true, Ordering::Relaxed);
    publishers.join().unwrap();
    let (code, log) = sigterm_and_wait(child, Duration::from_secs(10));
    if let Err(e) = outcome {
        panic!("{e}\n--- watchdog log ---\n{log}");
    }
    assert_eq!(code, Some(0), "{log}");
    for needle in [
        "watchdog started",
        "safety level",
        "reset refused",
        "reset accepted",
    ] {
        assert!(log.contains(needle), "{needle} not in the log:\n{log}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}
