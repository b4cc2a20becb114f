//! porter-mpc: the reference generator process. Reads the latest `StateEstimate` and
//! `MotionCommand`, steps [`porter_mpc::node::ReferenceGenerator`] once per sampling period Ts
//! (a WaitSet interval) and publishes one `MpcReference` per step.
//!
//! `--generator conventional` publishes the paper's conventional reference (5) instead of the
//! MPC's, through the same topic (Fig. 10 through the real stack).
//!
//! Exit codes: 0 after SIGTERM / SIGINT; 1 on a start-up or fatal error; 2 on a bad command line.

use std::process::ExitCode;
use std::time::Duration;

use anyhow::Context;
use clap::{Parser, ValueEnum};
use porter_mpc::node::ReferenceGenerator;
use porter_proc::Throttle;
use porter_topics::{
    CallbackProgression, Exit, FallbackKind, Generator, IpcNode, MOTION_COMMAND, MPC_REFERENCE,
    STATE_ESTIMATE, TopicsError, monotonic_ns, process, run, waitset,
};

/// porter's MPC reference generator (θ_ref, ω_ref once per Ts).
#[derive(Debug, Parser)]
#[command(name = "porter-mpc", version)]
struct Cli {
    #[command(flatten)]
    common: porter_proc::ProcessArgs,
    /// Which reference generator runs.
    #[arg(long, value_enum, default_value_t = GeneratorArg::Mpc)]
    generator: GeneratorArg,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
enum GeneratorArg {
    /// The paper's MPC (Section III).
    Mpc,
    /// The conventional reference (5): no QP, ω_ref = ω_refc.
    Conventional,
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    porter_proc::main("porter-mpc", || run_mpc(cli))
}

fn run_mpc(cli: Cli) -> anyhow::Result<()> {
    let (cfg, path) = cli.common.load_config()?;
    let generator = match cli.generator {
        GeneratorArg::Mpc => Generator::Mpc,
        GeneratorArg::Conventional => Generator::Conventional,
    };
    let mut core = ReferenceGenerator::new(&cfg, generator)
        .with_context(|| format!("building the MPC from {}", path.display()))?;
    let ipc = IpcNode::open(process::MPC, &cli.common.ipc()?)?;
    let estimate = ipc.subscriber(STATE_ESTIMATE)?;
    let motion = ipc.subscriber(MOTION_COMMAND)?;
    let reference = ipc.publisher(MPC_REFERENCE)?;

    let ws = waitset()?;
    let attach = |what| move |source| TopicsError::Attach { what, source };
    let estimate_guard = ws
        .attach_notification(&estimate)
        .map_err(estimate.attach_error())?;
    let motion_guard = ws
        .attach_notification(&motion)
        .map_err(motion.attach_error())?;
    let tick = ws
        .attach_interval(Duration::from_nanos(core.period_ns()))
        .map_err(attach("the Ts interval"))?;
    // Real-time from here on: the start-up above ran at the normal scheduler.
    porter_proc::realtime::enter(process::MPC, &cfg);
    tracing::info!(
        generator = %generator,
        preset = %cfg.mpc.preset,
        ts_s = cfg.mpc.ts(),
        np = cfg.mpc.active().np,
        moves = ?cfg.mpc.active().moves,
        config = %path.display(),
        "mpc started"
    );

    let mut solver_trouble = Throttle::default();
    let mut io_trouble = Throttle::default();
    let mut excess_trouble = Throttle::default();
    let mut last_fallback = FallbackKind::None;
    let mut steps = 0u64;
    let mut have_estimate = false;
    let exit = run(&ws, |id| {
        let mut take_latest = |now: u64, core: &mut ReferenceGenerator| {
            match estimate.latest() {
                Ok(Some(e)) => {
                    have_estimate = true;
                    core.on_estimate(&e);
                }
                Ok(None) => {}
                Err(e) => {
                    if let Some(n) = io_trouble.hit(now) {
                        tracing::warn!(error = %e, suppressed = n, "reading porter/state_estimate");
                    }
                }
            }
            match motion.latest() {
                Ok(Some(m)) => core.on_motion(now, &m),
                Ok(None) => {}
                Err(e) => {
                    if let Some(n) = io_trouble.hit(now) {
                        tracing::warn!(error = %e, suppressed = n, "reading porter/motion_command");
                    }
                }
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
            if let Err(e) = reference.publish(r)
                && let Some(n) = io_trouble.hit(t0)
            {
                tracing::error!(error = %e, suppressed = n, "publishing porter/mpc_reference");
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
            if fallback != last_fallback {
                if fallback == FallbackKind::None {
                    tracing::info!(after = %last_fallback, "MPC back on the QP solution");
                    porter_proc::sd::status(format_args!("{generator}: on the QP solution"));
                } else {
                    tracing::warn!(fallback = %fallback, before = %last_fallback, status = %status, "MPC fallback changed");
                    porter_proc::sd::status(format_args!(
                        "{generator}: fallback {fallback} (solver {status})"
                    ));
                }
                last_fallback = fallback;
            }
        } else if id.has_event_from(&estimate_guard) || id.has_event_from(&motion_guard) {
            take_latest(monotonic_ns(), &mut core);
        }
        CallbackProgression::Continue
    })?;
    if let Exit::Terminated { signal } = exit {
        tracing::info!(signal, "termination requested");
    }
    drop((tick, motion_guard, estimate_guard));
    drop((reference, motion, estimate));
    drop(ipc);
    tracing::info!(steps, "mpc stopped");
    Ok(())
}
