//! Fault case 7 end to end, on the host (no CAN needed): the real `porter-mpc` and
//! `porter-watchdog` processes, the test playing every other process over real iceoryx2 shared
//! memory. The estimate is first fine (fig7's command), then a state far outside the bounds
//! the QP cannot bring back, then NaN. With the soft q_y and τ bounds the far state is not
//! infeasible: the MPC publishes its least-violating plan with the planned excess, never NaN,
//! never a fallback; that excess beyond `watchdog.mpc_excess_*` makes the watchdog go DEGRADED
//! (mpc-failing), and back to OK when the estimate is sane again. The NaN state is refused
//! (invalid input, a fallback).

use std::sync::Arc;
use std::sync::atomic::{AtomicU8, Ordering};
use std::time::{Duration, Instant};

use porter_e2e::{Proc, ScratchRoot, logdir};
use porter_topics::{
    ACTUATOR_COMMAND, ActuatorCommand, DRIVE_STATUS, DriveStatus, IpcNode, MOTION_COMMAND,
    MPC_REFERENCE, MotionCommand, MpcReference, SAFETY_STATE, SENSOR_FRAME, STATE_ESTIMATE,
    SafetyLevel, SafetyReason, SafetyState, SensorFrame, SolverStatus, StateEstimate,
    estimate_valid, process,
};

const FINE: u8 = 0;
const NAN: u8 = 1;
const FAR: u8 = 2;

/// Publishes the watched topics at their rates; the estimate per `mode`.
fn spawn_publishers(
    root: &ScratchRoot,
    mode: Arc<AtomicU8>,
    stop: Arc<AtomicU8>,
) -> std::thread::JoinHandle<()> {
    let cfg = root.config().clone();
    std::thread::spawn(move || {
        let n_can = IpcNode::open(process::CANIO, &cfg).unwrap();
        let n_est = IpcNode::open(process::ESTIMATOR, &cfg).unwrap();
        let n_ctl = IpcNode::open(process::CONTROL, &cfg).unwrap();
        let n_mot = IpcNode::open(process::MOTION, &cfg).unwrap();
        let sensor = n_can.publisher(SENSOR_FRAME).unwrap();
        let drive = n_can.publisher(DRIVE_STATUS).unwrap();
        let est = n_est.publisher(STATE_ESTIMATE).unwrap();
        let cmd = n_ctl.publisher(ACTUATOR_COMMAND).unwrap();
        let mot = n_mot.publisher(MOTION_COMMAND).unwrap();
        let t0 = Instant::now();
        let mut i = 0u64;
        while stop.load(Ordering::Relaxed) == 0 {
            i += 1;
            let mut f = SensorFrame::default();
            f.header.set_valid(true);
            sensor.publish(f).unwrap();
            let mut e = StateEstimate {
                validity: estimate_valid::REQUIRED,
                v: 1.667,
                ..Default::default()
            };
            match mode.load(Ordering::Relaxed) {
                NAN => e.theta = f64::NAN,
                FAR => {
                    // Leaning 0.25 rad the wrong way at 3 rad/s: far outside what the bounds
                    // allow the QP to recover within the horizon (but short of the watchdog's
                    // roll_unrecoverable 0.30 rad).
                    e.theta = 0.25;
                    e.theta_dot = 3.0;
                    e.theta_ddot = 40.0;
                }
                _ => {}
            }
            e.header.set_valid(true);
            est.publish(e).unwrap();
            let mut c = ActuatorCommand {
                enable: 1,
                ..Default::default()
            };
            c.header.set_valid(true);
            cmd.publish(c).unwrap();
            if i.is_multiple_of(10) {
                // The drives enabled, as canio reports them once it has walked them there.
                let mut d = DriveStatus::default();
                for role in [
                    porter_topics::NodeRole::WheelLeft,
                    porter_topics::NodeRole::WheelRight,
                    porter_topics::NodeRole::Posture,
                ] {
                    d.node_mut(role)
                        .set_cia402(porter_topics::Cia402State::OperationEnabled);
                }
                d.header.set_valid(true);
                drive.publish(d).unwrap();
            }
            if i.is_multiple_of(25) {
                let mut m = MotionCommand {
                    v_ref: 1.667,
                    omega_refc: 1.766,
                    ..Default::default()
                };
                m.header.set_valid(true);
                mot.publish(m).unwrap();
            }
            if let Some(d) =
                (t0 + Duration::from_millis(2 * i)).checked_duration_since(Instant::now())
            {
                std::thread::sleep(d);
            }
        }
    })
}

/// The shipped config with a deadline floor (this machine stalls the publisher thread) and
/// the MPC's estimate age widened the same way.
fn config(dir: &std::path::Path) -> std::path::PathBuf {
    let shipped = std::fs::read_to_string(porter_e2e::config_path()).unwrap();
    let text = shipped
        .replace("\ndeadline_floor = 0.0 ", "\ndeadline_floor = 0.3 ")
        .replace("\nestimate_max_age = 0.02 ", "\nestimate_max_age = 0.2 ");
    let p = dir.join("porter.toml");
    std::fs::write(&p, text).unwrap();
    porter_config::Config::load(&p).expect("valid");
    p
}

#[test]
fn an_unrecoverable_state_is_planned_beyond_the_bounds_a_nan_falls_back_and_the_watchdog_degrades()
{
    let root = ScratchRoot::new("mpc-failure");
    let dir = logdir("mpc-failure");
    let cfg = config(&dir);
    let mode = Arc::new(AtomicU8::new(FINE));
    let stop = Arc::new(AtomicU8::new(0));
    let publishers = spawn_publishers(&root, mode.clone(), stop.clone());
    let c = cfg.to_str().unwrap();
    let mut mpc = Proc::spawn("porter-mpc", &["--config", c], &root, &dir).unwrap();
    let mut wd = Proc::spawn("porter-watchdog", &["--config", c], &root, &dir).unwrap();
    let node = IpcNode::open(process::STATUS, root.config()).unwrap();
    let refs = node.subscriber(MPC_REFERENCE).unwrap();
    let safety = node.subscriber(SAFETY_STATE).unwrap();
    let mut all: Vec<(u8, MpcReference)> = Vec::new();
    let poll_until = |mode_now: u8,
                      timeout: Duration,
                      all: &mut Vec<(u8, MpcReference)>,
                      f: &mut dyn FnMut(&SafetyState) -> bool|
     -> Option<(Duration, SafetyState)> {
        let t0 = Instant::now();
        let mut last: Option<SafetyState> = None;
        while t0.elapsed() < timeout {
            refs.drain(|r| all.push((mode_now, *r))).unwrap();
            safety.drain(|s| last = Some(*s)).unwrap();
            if let Some(s) = last
                && f(&s)
            {
                return Some((t0.elapsed(), s));
            }
            std::thread::sleep(Duration::from_millis(2));
        }
        None
    };
    let result = (|| -> Result<Vec<String>, String> {
        let mut lines = Vec::new();
        poll_until(FINE, Duration::from_secs(30), &mut all, &mut |s| {
            s.level() == SafetyLevel::Ok
        })
        .ok_or("never OK")?;
        // A state the QP cannot bring back within the bounds: the MPC's plan exceeds them by
        // far, the estimate itself is fine → DEGRADED, and OK again once the state is sane.
        mode.store(FAR, Ordering::Relaxed);
        let (t, s) = poll_until(FAR, Duration::from_secs(5), &mut all, &mut |s| {
            s.level() == SafetyLevel::Degraded
        })
        .ok_or("far state: no DEGRADED")?;
        if s.reason() != Some(SafetyReason::MpcFailing) {
            return Err(format!("far state: reason {:?}", s.reason()));
        }
        lines.push(format!(
            "reaction: MPC fed a state far outside the bounds: DEGRADED after {:.0} ms ({})",
            t.as_secs_f64() * 1e3,
            s.reason_text()
        ));
        mode.store(FINE, Ordering::Relaxed);
        poll_until(FINE, Duration::from_secs(10), &mut all, &mut |s| {
            s.level() == SafetyLevel::Ok
        })
        .ok_or("far state: not OK again")?;
        // A NaN state: the MPC refuses it (invalid input, fallback), and the watchdog sees the
        // estimate itself broken → EMERGENCY (invalid-data), stricter than the MPC's DEGRADED.
        mode.store(NAN, Ordering::Relaxed);
        let (t, s) = poll_until(NAN, Duration::from_secs(5), &mut all, &mut |s| {
            s.level() == SafetyLevel::Emergency
        })
        .ok_or("NaN state: no EMERGENCY")?;
        if s.reason() != Some(SafetyReason::InvalidData) {
            return Err(format!("NaN state: reason {:?}", s.reason()));
        }
        lines.push(format!(
            "reaction: MPC fed a NaN state: EMERGENCY after {:.0} ms ({})",
            t.as_secs_f64() * 1e3,
            s.reason_text()
        ));
        // Keep collecting the MPC's references for a while.
        let _ = poll_until(NAN, Duration::from_millis(400), &mut all, &mut |_| false);
        Ok(lines)
    })();
    stop.store(1, Ordering::Relaxed);
    publishers.join().unwrap();
    let mpc_code = mpc.stop();
    let wd_code = wd.stop();
    let lines = result.unwrap_or_else(|e| {
        panic!(
            "{e}\n--- mpc ---\n{}\n--- watchdog ---\n{}",
            mpc.log_text(),
            wd.log_text()
        )
    });
    for l in &lines {
        println!("{l}");
    }
    assert_eq!(mpc_code, Some(0));
    assert_eq!(wd_code, Some(0));
    // Never NaN, in any reference, whatever the input.
    for (_, r) in &all {
        for x in [
            r.theta_ref,
            r.omega_ref,
            r.omega_refc,
            r.q_y_peak,
            r.tau_peak,
        ] {
            assert!(x.is_finite(), "NaN published: {r:?}");
        }
    }
    let by = |m: u8| all.iter().filter(move |(k, _)| *k == m).map(|(_, r)| r);
    // The NaN state: refused as invalid input, a fallback used, nothing predicted.
    let nan: Vec<_> = by(NAN).collect();
    assert!(nan.len() >= 3, "{} references while NaN", nan.len());
    assert!(
        nan.iter()
            .skip(1)
            .all(|r| r.status() == Some(SolverStatus::InvalidInput) && r.fallback_used()),
        "{nan:?}"
    );
    assert!(nan.iter().skip(1).all(|r| r.predicted == 0));
    // The far state: solved (soft bounds: never infeasible), no fallback, the plan's excess
    // over the bounds beyond what the watchdog accepts, θ_ref and ω_ref inside their hard
    // bounds.
    let far: Vec<_> = by(FAR).collect();
    let statuses: Vec<_> = far
        .iter()
        .map(|r| (r.status(), r.fallback(), r.q_y_excess, r.tau_excess))
        .collect();
    println!("far outside the bounds: {statuses:?}");
    let c = porter_config::Config::load(&cfg).unwrap();
    assert!(far.len() >= 3, "{} references in the far state", far.len());
    for r in far.iter().skip(1) {
        assert!(
            r.status().is_some_and(|s| s.is_usable()) && !r.fallback_used(),
            "the least-violating plan, not a fallback: {statuses:?}"
        );
        assert!(
            r.q_y_excess > c.watchdog.mpc_excess_q_y || r.tau_excess > c.watchdog.mpc_excess_tau,
            "planned beyond the bounds: {statuses:?}"
        );
        assert!(r.theta_ref.abs() <= c.mpc.bounds.theta_ref_max + 1e-9);
        assert!(r.omega_ref.abs() <= c.mpc.bounds.omega_ref_max + 1e-9);
    }
    let _ = std::fs::remove_dir_all(&dir);
}
