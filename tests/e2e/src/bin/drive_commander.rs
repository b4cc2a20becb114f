//! `drive_commander`: stands in for control and the watchdog in front of a lone canio, for
//! tests that drive canio against drives that are not porter's (tests/canopen/canio_vs_emulator.py
//! against an independent CiA 402 emulator). It publishes, on the iceoryx2 root of
//! `$PORTER_IOX2_ROOT`:
//!
//! - `porter/actuator_command` (as node "control") at its registry rate: enabled, the torques of
//!   the last `torque` line, the fault-reset counter of the `reset` lines;
//! - `porter/safety_state` (as node "watchdog") at its registry rate: level ok,
//!
//! and reads `porter/drive_status`. Commands on stdin, one per line:
//!
//! ```text
//! torque L R P     wheel-left, wheel-right and posture torque [N·m]
//! reset            bump fault_reset_request (canio asks the master for a fault reset)
//! quit             exit 0
//! ```
//!
//! stdout, one JSON object per line: `{"ready": …}` once the ports are open, `{"ack": LINE,
//! "t_ns": T}` when a command line took effect (T = CLOCK_MONOTONIC of the first sample
//! published with it), and `{"t_ns": T, "status": DriveStatus}` for every DriveStatus whose
//! node states, EMCY counters, quick-stop reason or master phase differ from the previous one
//! (every sample would be 50 lines a second for a reader in a slow guest). A bad line is
//! answered with `{"error": …}` and ignored.
//!
//!   drive_commander --config FILE

use std::io::{BufRead, Write};
use std::sync::mpsc;
use std::time::Duration;

use anyhow::{Context, Result, bail};
use porter_topics::registry as topics;
use porter_topics::{
    ActuatorCommand, DriveStatus, IpcConfig, IpcNode, Rates, SafetyLevel, SafetyState,
    monotonic_ns, process,
};

enum Line {
    Torque([f64; 3]),
    Reset,
    Quit,
}

fn parse_line(line: &str) -> Result<Line> {
    let words: Vec<&str> = line.split_whitespace().collect();
    match words.as_slice() {
        ["torque", l, r, p] => {
            let mut t = [0.0; 3];
            for (slot, w) in t.iter_mut().zip([l, r, p]) {
                *slot = w
                    .parse::<f64>()
                    .ok()
                    .filter(|v| v.is_finite())
                    .with_context(|| format!("torque {w:?} is not a finite number"))?;
            }
            Ok(Line::Torque(t))
        }
        ["reset"] => Ok(Line::Reset),
        ["quit"] => Ok(Line::Quit),
        _ => bail!("unknown command {line:?} (torque L R P | reset | quit)"),
    }
}

fn emit(v: serde_json::Value) {
    let mut out = std::io::stdout().lock();
    let _ = writeln!(out, "{v}");
    let _ = out.flush();
}

/// What of a DriveStatus a reader waits for: a change of it is printed.
fn key(s: &DriveStatus) -> Vec<u64> {
    let mut k = vec![
        u64::from(s.master_phase),
        u64::from(s.quick_stop_reason),
        u64::from(s.bus_state),
    ];
    for n in &s.nodes {
        k.extend([
            u64::from(n.nmt_state),
            u64::from(n.cia402_state),
            u64::from(n.heartbeat_lost),
            u64::from(n.emcy_count),
            u64::from(n.last_emcy_code),
        ]);
    }
    k
}

fn period(hz: Option<f64>, what: &str) -> Result<u64> {
    let hz = hz.with_context(|| format!("{what} has no rate in the registry"))?;
    Ok((1e9 / hz).round() as u64)
}

fn main() -> Result<()> {
    let mut args = std::env::args().skip(1);
    let cfg_path = match (args.next().as_deref(), args.next(), args.next()) {
        (Some("--config"), Some(p), None) => std::path::PathBuf::from(p),
        _ => bail!("usage: drive_commander --config FILE"),
    };
    let cfg = porter_config::Config::load(&cfg_path)
        .with_context(|| format!("loading {}", cfg_path.display()))?;
    let rates = Rates::new(cfg.can.control_rate_hz, cfg.mpc.ts());
    let command_period = period(
        topics::ACTUATOR_COMMAND.spec().rate_hz(&rates),
        "porter/actuator_command",
    )?;
    let safety_period = period(
        topics::SAFETY_STATE.spec().rate_hz(&rates),
        "porter/safety_state",
    )?;

    let ipc = IpcConfig::from_env().context("iceoryx2 root ($PORTER_IOX2_ROOT)")?;
    let control = IpcNode::open(process::CONTROL, &ipc)?;
    let watchdog = IpcNode::open(process::WATCHDOG, &ipc)?;
    let probe = IpcNode::open("drive-commander", &ipc)?;
    let command_pub = control.publisher(topics::ACTUATOR_COMMAND)?;
    let safety_pub = watchdog.publisher(topics::SAFETY_STATE)?;
    let status_sub = probe.subscriber(topics::DRIVE_STATUS)?;

    let (tx, rx) = mpsc::channel::<String>();
    std::thread::spawn(move || {
        for line in std::io::stdin().lock().lines() {
            let Ok(line) = line else { break };
            if tx.send(line).is_err() {
                break;
            }
        }
    });
    emit(serde_json::json!({
        "ready": {
            "command_period_ns": command_period,
            "safety_period_ns": safety_period,
        }
    }));

    let mut torque = [0.0; 3];
    let mut reset_counter = 0u32;
    let mut pending_ack: Option<String> = None;
    let mut last_key: Option<Vec<u64>> = None;
    let t0 = monotonic_ns();
    let (mut next_command, mut next_safety) = (t0, t0);
    loop {
        match rx.try_recv() {
            Ok(line) => match parse_line(&line) {
                Ok(Line::Torque(t)) => {
                    torque = t;
                    pending_ack = Some(line);
                }
                Ok(Line::Reset) => {
                    reset_counter = reset_counter.wrapping_add(1);
                    pending_ack = Some(line);
                }
                Ok(Line::Quit) => return Ok(()),
                Err(e) => emit(serde_json::json!({ "error": format!("{e:#}") })),
            },
            // stdin closed: the test that drove us is gone.
            Err(mpsc::TryRecvError::Disconnected) => return Ok(()),
            Err(mpsc::TryRecvError::Empty) => {}
        }
        let now = monotonic_ns();
        if now >= next_safety {
            let mut s = SafetyState::default();
            s.header.set_valid(true);
            s.set_level(SafetyLevel::Ok);
            s.previous_level = SafetyLevel::Ok.code();
            s.since_ns = t0;
            safety_pub.publish(s)?;
            next_safety += safety_period;
        }
        if now >= next_command {
            let mut c = ActuatorCommand {
                wheel_left_torque: torque[0],
                wheel_right_torque: torque[1],
                posture_torque: torque[2],
                enable: 1,
                fault_reset_request: reset_counter,
                ..Default::default()
            };
            c.header.set_valid(true);
            command_pub.publish(c)?;
            if let Some(line) = pending_ack.take() {
                emit(serde_json::json!({ "ack": line, "t_ns": monotonic_ns() }));
            }
            next_command += command_period;
        }
        status_sub.drain(|s| {
            let k = key(s);
            if last_key.as_ref() != Some(&k) {
                emit(serde_json::json!({ "t_ns": monotonic_ns(), "status": s }));
                last_key = Some(k);
            }
        })?;
        let wake = next_command.min(next_safety);
        let now = monotonic_ns();
        // Short naps: stdin and the status are polled between publications.
        std::thread::sleep(Duration::from_nanos(
            wake.saturating_sub(now).min(2_000_000),
        ));
    }
}
