//! The WaitSet loop: a Ts interval drives the step (the freshest estimate and motion command
//! taken first); the two inputs' notifications keep the core's latest up to date between
//! ticks. Every decision is the library's (porter_mpc::node::ReferenceGenerator); this file
//! moves samples and time in and out and logs what the reference says.

use std::time::Duration;

use porter_mpc::node::ReferenceGenerator;
use porter_proc::{Input, Throttle};
use porter_topics::{
    CallbackProgression, Exit, FallbackKind, Generator, MPC_REFERENCE, MotionCommand, MpcReference,
    Publisher, StateEstimate, Subscriber, TopicsError, monotonic_ns, run, waitset,
};

pub struct Ports {
    pub estimate: Subscriber<StateEstimate>,
    pub motion: Subscriber<MotionCommand>,
    pub reference: Publisher<MpcReference>,
}

/// Runs until SIGTERM / SIGINT; returns the number of steps.
pub fn run_loop(
    mut core: ReferenceGenerator,
    ports: &Ports,
    generator: Generator,
) -> anyhow::Result<u64> {
    let ws = waitset()?;
    let mut estimate_in = Input::attach(&ws, &ports.estimate)?;
    let mut motion_in = Input::attach(&ws, &ports.motion)?;
    let tick = ws
        .attach_interval(Duration::from_nanos(core.period_ns()))
        .map_err(|source| TopicsError::Attach {
            what: "the Ts interval",
            source,
        })?;
    let mut solver_trouble = Throttle::default();
    let mut io_trouble = Throttle::default();
    let mut excess_trouble = Throttle::default();
    let mut steps = 0u64;
    let mut have_estimate = false;
    let exit = run(&ws, |id| {
        let input_woke = estimate_in.woke(&id) || motion_in.woke(&id);
        // The freshest inputs into the core (the older ones are consumed).
        let mut take_latest = |now: u64, core: &mut ReferenceGenerator| {
            if let Some(e) = estimate_in.latest() {
                have_estimate = true;
                core.on_estimate(&e);
            }
            if let Some(m) = motion_in.latest() {
                core.on_motion(now, &m);
            }
        };
        if id.has_event_from(&tick) {
            let now = monotonic_ns();
            // The freshest inputs, whatever order the WaitSet reports its attachments in.
            take_latest(now, &mut core);
            let t0 = monotonic_ns();
            let mut r = core.step(t0);
            r.step_time_ns = monotonic_ns().saturating_sub(t0);
            // Published first, logs after: the roll loop waits for it.
            if let Err(e) = ports.reference.publish(r)
                && let Some(n) = io_trouble.hit(t0)
            {
                tracing::error!(error = %e, suppressed = n, topic = MPC_REFERENCE.name(), "publishing");
            }
            // The model the MPC plans from keeps θ_ref[k−1] until the step ended and its
            // reference went out (see on_published; the publish itself is microseconds).
            core.on_published(t0 + r.step_time_ns);
            steps += 1;
            if have_estimate {
                porter_proc::sd::ready(format_args!("{generator}: planning from the estimates"));
            }
            let status = r.status().expect("the core writes known codes");
            let fallback = r.fallback().expect("the core writes known codes");
            if generator == Generator::Mpc
                && !status.is_usable()
                && let Some(n) = solver_trouble.hit(t0)
            {
                tracing::warn!(
                    status = %status,
                    iterations = r.iterations,
                    fallback = %fallback,
                    estimate_seq = r.estimate_seq,
                    suppressed = n,
                    "MPC step without a usable solution"
                );
            }
            if let Some(path) = r.path()
                && path.gave_up()
                && let Some(n) = solver_trouble.hit(t0)
            {
                tracing::warn!(
                    path = %path,
                    rounds = r.rounds,
                    step_time_us = r.step_time_ns / 1000,
                    suppressed = n,
                    "MPC working set gave up: the complete QP was solved"
                );
            }
            if (r.q_y_excess > 0.0 || r.tau_excess > 0.0)
                && let Some(n) = excess_trouble.hit(t0)
            {
                tracing::warn!(
                    q_y_excess_m = r.q_y_excess,
                    tau_excess_nm = r.tau_excess,
                    estimate_seq = r.estimate_seq,
                    suppressed = n,
                    "MPC plan beyond the q_y / tau bounds: no plan can hold them from this state"
                );
            }
            if let Some(ev) = core.pop_event() {
                porter_mpc::node::log_event(&ev);
                let porter_mpc::node::MpcEvent::FallbackChanged { to, status, .. } = ev;
                if to == FallbackKind::None {
                    porter_proc::sd::status(format_args!("{generator}: on the QP solution"));
                } else {
                    porter_proc::sd::status(format_args!(
                        "{generator}: fallback {to} (solver {status})"
                    ));
                }
            }
        } else if input_woke {
            take_latest(monotonic_ns(), &mut core);
        }
        CallbackProgression::Continue
    })?;
    if let Exit::Terminated { signal } = exit {
        tracing::info!(signal, "termination requested");
    }
    Ok(steps)
}
