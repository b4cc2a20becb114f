//! The WaitSet loop: at every tick (the safety state's rate) drain every watched subscriber into
//! the policy, take the node scanner's latest result, decide, publish. The node scan reads
//! iceoryx2's node files (it allocates and may wait for a concurrent cleanup), so it runs in a
//! thread of its own; the tick loop stays allocation-free.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use anyhow::Context;
use porter_proc::{Throttle, drain_logged};
use porter_topics::{
    ActuatorCommand, CallbackProgression, DriveStatus, Exit, IpcConfig, MotionCommand,
    MpcReference, NodeLiveness, Publisher, SAFETY_STATE, SafetyResetRequest, SafetyState,
    SensorFrame, StateEstimate, Subscriber, TopicsError, monotonic_ns, run as run_waitset, waitset,
};
use porter_watchdog::{ProcessScan, ResetOutcome, Watchdog, rule_index};

pub struct Ports {
    pub estimate: Subscriber<StateEstimate>,
    pub command: Subscriber<ActuatorCommand>,
    pub sensor: Subscriber<SensorFrame>,
    pub drive: Subscriber<DriveStatus>,
    pub motion: Subscriber<MotionCommand>,
    pub reference: Subscriber<MpcReference>,
    pub reset: Subscriber<SafetyResetRequest>,
    pub state: Publisher<SafetyState>,
}

/// The scanner thread's latest result.
#[derive(Default)]
struct Scanned {
    scan: ProcessScan,
    count: u64,
}

/// Lists the nodes under the root every `period`, counts those of the porter processes, and
/// removes the stale resources of dead ones (so a restarted process rejoins its services).
fn spawn_scanner(
    ipc: IpcConfig,
    period: Duration,
    out: Arc<Mutex<Scanned>>,
    stop: Arc<AtomicBool>,
) -> std::io::Result<std::thread::JoinHandle<()>> {
    std::thread::Builder::new()
        .name("node-scan".into())
        .spawn(move || {
            let mut failing = false;
            while !stop.load(Ordering::Relaxed) {
                match porter_topics::list_nodes(&ipc) {
                    Ok(nodes) => {
                        failing = false;
                        let mut scan = ProcessScan::default();
                        let mut any_dead = false;
                        for n in &nodes {
                            let Some(name) = n.name.as_deref() else {
                                continue;
                            };
                            match n.liveness {
                                NodeLiveness::Alive => scan.count(name, true, n.pid),
                                NodeLiveness::Dead => {
                                    any_dead = true;
                                    tracing::warn!(node = name, pid = n.pid, "process died");
                                    scan.count(name, false, n.pid);
                                }
                                _ => {}
                            }
                        }
                        if let Ok(mut o) = out.lock() {
                            o.scan = scan;
                            o.count += 1;
                        }
                        if any_dead && let Err(e) = porter_topics::cleanup_dead_nodes(&ipc) {
                            tracing::error!(error = %e, "cleaning dead nodes");
                        }
                    }
                    Err(e) => {
                        if !failing {
                            tracing::error!(error = %e, "listing the iceoryx2 nodes");
                        }
                        failing = true;
                    }
                }
                // In slices: SIGTERM must not wait a whole period for this thread.
                let until = std::time::Instant::now() + period;
                while !stop.load(Ordering::Relaxed) {
                    let left = until.saturating_duration_since(std::time::Instant::now());
                    if left.is_zero() {
                        break;
                    }
                    std::thread::sleep(left.min(Duration::from_millis(20)));
                }
            }
        })
}

pub fn run(
    mut core: Watchdog,
    ports: &Ports,
    ipc: IpcConfig,
    scan_period: Duration,
) -> anyhow::Result<()> {
    let scanned = Arc::new(Mutex::new(Scanned::default()));
    let stop = Arc::new(AtomicBool::new(false));
    let scanner = spawn_scanner(ipc, scan_period, scanned.clone(), stop.clone())
        .context("starting the node-scan thread")?;

    let ws = waitset()?;
    let tick = Duration::from_nanos(core.settings().tick_ns);
    let tick_guard = ws
        .attach_interval(tick)
        .map_err(|source| TopicsError::Attach {
            what: "the watchdog tick",
            source,
        })?;
    let idx = |name: &str| rule_index(name).expect("a watched topic");
    let (i_cmd, i_sensor, i_drive, i_motion, i_ref) = (
        idx(porter_topics::ACTUATOR_COMMAND.name()),
        idx(porter_topics::SENSOR_FRAME.name()),
        idx(porter_topics::DRIVE_STATUS.name()),
        idx(porter_topics::MOTION_COMMAND.name()),
        idx(porter_topics::MPC_REFERENCE.name()),
    );
    let mut seen_scans = 0u64;
    let mut read_trouble = Throttle::default();
    let mut publish_trouble = Throttle::default();
    let exit = run_waitset(&ws, |id| {
        if !id.has_event_from(&tick_guard) {
            return CallbackProgression::Continue;
        }
        let now = monotonic_ns();
        let t = &mut read_trouble;
        drain_logged(t, &ports.estimate, |e| core.on_estimate(now, e));
        drain_logged(t, &ports.command, |c| core.on_header(now, i_cmd, &c.header));
        drain_logged(t, &ports.sensor, |f| {
            core.on_header(now, i_sensor, &f.header);
            core.on_sensor_frame(now, f);
        });
        drain_logged(t, &ports.drive, |d| {
            core.on_header(now, i_drive, &d.header);
            core.on_drive_status(now, d);
        });
        drain_logged(t, &ports.motion, |m| {
            core.on_header(now, i_motion, &m.header)
        });
        drain_logged(t, &ports.reference, |m| {
            core.on_header(now, i_ref, &m.header);
            core.on_mpc_reference(now, m);
        });
        drain_logged(t, &ports.reset, |q| {
            tracing::info!(request_id = q.request_id, "reset requested");
            core.on_reset(now, q);
        });
        if let Ok(s) = scanned.try_lock()
            && s.count != seen_scans
        {
            seen_scans = s.count;
            core.on_processes(now, &s.scan);
        }

        let (state, transition) = core.tick(now);
        if let Some(outcome) = core.take_reset_outcome() {
            match outcome {
                ResetOutcome::Accepted { reset_count } => {
                    tracing::warn!(reset_count, "reset accepted: EMERGENCY left");
                }
                ResetOutcome::NotNeeded => tracing::info!("reset ignored: not in EMERGENCY"),
                ResetOutcome::Refused => tracing::warn!(
                    cause = core.refusal_text(),
                    "reset refused: an EMERGENCY cause is still there"
                ),
                ResetOutcome::Stale => {
                    tracing::info!("reset ignored: sent before this watchdog started")
                }
            }
        }
        if let Some(t) = transition {
            let text = state.reason_text();
            porter_proc::sd::status(format_args!("{} ({}: {text})", t.to, t.reason));
            match t.to {
                porter_topics::SafetyLevel::Ok => {
                    tracing::info!(from = %t.from, to = %t.to, reason = %t.reason, text, "safety level")
                }
                porter_topics::SafetyLevel::Emergency => {
                    tracing::error!(from = %t.from, to = %t.to, reason = %t.reason, text, "safety level")
                }
                _ => {
                    tracing::warn!(from = %t.from, to = %t.to, reason = %t.reason, text, "safety level")
                }
            }
        }
        if let Err(e) = ports.state.publish(state)
            && let Some(held) = publish_trouble.hit_now()
        {
            tracing::error!(held_back = held, error = %e, topic = SAFETY_STATE.name(), "publishing");
        }
        // Its input is the whole stack, which may not run yet: ready once the first state is
        // out (the start-up rule keeps it at SAFE_STOP or worse until everything is seen).
        porter_proc::sd::ready(format_args!(
            "{} ({}: {})",
            state.level(),
            state.reason().map_or("?", |r| r.name()),
            state.reason_text()
        ));
        CallbackProgression::Continue
    });
    stop.store(true, Ordering::Relaxed);
    let _ = scanner.join();
    match exit? {
        Exit::Terminated { signal } => tracing::info!(signal, "termination requested: stopping"),
        Exit::Stopped => {}
    }
    Ok(())
}
