//! The WaitSet loop: the estimate drives the control step (one command per estimate, in order),
//! drained on its notification and on its deadline; the MPC reference, the motion command and
//! the safety state are drained on their notifications. Every decision
//! is the library's; this file moves samples and time in and out.

use std::time::Duration;

use anyhow::Context;
use porter_control::{ControlEvent, Controller};
use porter_proc::{Input, Throttle};
use porter_topics::{
    ACTUATOR_COMMAND, ActuatorCommand, CallbackProgression, Exit, MotionCommand, MpcReference,
    Publisher, Rates, STATE_ESTIMATE, SafetyState, StateEstimate, Subscriber, monotonic_ns,
    run as run_waitset, waitset,
};

pub struct Ports {
    pub estimate: Subscriber<StateEstimate>,
    pub reference: Subscriber<MpcReference>,
    pub motion: Subscriber<MotionCommand>,
    pub safety: Subscriber<SafetyState>,
    pub command: Publisher<ActuatorCommand>,
}

pub fn run(mut core: Controller, ports: &Ports, rates: &Rates) -> anyhow::Result<()> {
    let ws = waitset()?;
    let stale = STATE_ESTIMATE
        .spec()
        .stale_after(rates)
        .unwrap_or(Duration::from_millis(10));
    let mut estimate_in = Input::attach_with_deadline(&ws, &ports.estimate, stale)?;
    let mut reference_in = Input::attach(&ws, &ports.reference)?;
    let mut motion_in = Input::attach(&ws, &ports.motion)?;
    let mut safety_in = Input::attach(&ws, &ports.safety)?;

    let mut estimate_missing = false;
    // Missed estimate deadlines, logged at most once a second (a stalling machine misses one
    // every few frames; the journal must not flood).
    let mut estimate_gaps = 0u64;
    let mut gap_log = Throttle::default();
    let mut publish_trouble = Throttle::default();
    // Estimates found at deadline wake-ups without their notifications.
    let mut unnotified = porter_proc::Unnotified::default();
    let exit = run_waitset(&ws, |id| {
        if motion_in.woke(&id) {
            motion_in.drain(|m| core.on_motion(monotonic_ns(), m));
        }
        if safety_in.woke(&id) {
            safety_in.drain(|s| core.on_safety(monotonic_ns(), s));
            report_events(&mut core);
        }
        if reference_in.woke(&id) {
            reference_in.drain(|m| core.on_reference(monotonic_ns(), m));
        }
        let missed = estimate_in.missed_deadline(&id);
        // A deadline wake-up drains too: estimates whose notifications no longer arrive are
        // stepped, counted and logged, not left for a notification that may never come
        // (docs/deployment.md).
        let mut stepped = 0u64;
        if estimate_in.woke(&id) || missed {
            let wake = estimate_in.drain(|e| {
                stepped += 1;
                // Silent until the first enabled command (Controller::step says why).
                let cmd = core.step(monotonic_ns(), e);
                // Ports open and the first input in: ready (systemd), armed or not.
                porter_proc::sd::ready(format_args!(
                    "estimates arriving; reference source {}",
                    core.source().name()
                ));
                if let Some(cmd) = cmd
                    && let Err(err) = ports.command.publish(cmd)
                    && let Some(held) = publish_trouble.hit_now()
                {
                    tracing::error!(held_back = held, error = %err, topic = ACTUATOR_COMMAND.name(), "publishing");
                }
                report_events(&mut core);
            });
            if stepped > 0 {
                estimate_missing = false;
            }
            if let Some(r) = unnotified.on_drain(monotonic_ns(), missed, wake.as_ref()) {
                tracing::warn!(
                    estimates = r.samples,
                    total = r.total,
                    held_back = r.held_back,
                    "state estimates arriving without their notifications (found at the deadline)"
                );
            }
        }
        if missed && stepped == 0 && !estimate_missing {
            // canio quick-stops on its own when the commands stop (can.command_stale_cycles).
            estimate_missing = true;
            estimate_gaps += 1;
            if gap_log.hit_now().is_some() {
                tracing::warn!(
                    after_ms = stale.as_secs_f64() * 1e3,
                    gaps = estimate_gaps,
                    "no state estimate: no commands until it returns (logged at most once a second)"
                );
                porter_proc::sd::status(format_args!("no state estimate: no commands"));
            }
        }
        CallbackProgression::Continue
    })?;
    match exit {
        Exit::Terminated { signal } => {
            tracing::info!(signal, "termination requested: disabling the drives");
        }
        Exit::Stopped => {}
    }
    let last = core.final_command();
    ports
        .command
        .publish(last)
        .context("publishing the final (disabled) actuator command")?;
    report_events(&mut core);
    Ok(())
}

/// The core's transitions, logged (porter_control::log_event) and, for a source change, told
/// to systemd.
fn report_events(core: &mut Controller) {
    while let Some(ev) = core.pop_event() {
        porter_control::log_event(&ev);
        if let ControlEvent::SourceChanged { to, reason, .. } = ev {
            porter_proc::sd::status(format_args!("reference source {} ({reason})", to.name()));
        }
    }
}
