//! porter-estimator: the state estimator process. Sleeps in a WaitSet on the sensor-frame
//! notification, runs [`porter_estimator::Estimator`] over every frame in order and publishes
//! one `StateEstimate` per frame. Logs once when the frames stop (no frame for the topic's
//! stale-after deadline) and once when they resume.
//!
//! Exit codes: 0 after SIGTERM / SIGINT; 1 on a start-up or fatal error; 2 on a bad command line.

mod shell;

use std::process::ExitCode;

use anyhow::Context;
use clap::Parser;
use porter_estimator::Estimator;
use porter_topics::{IpcNode, Rates, SENSOR_FRAME, STATE_ESTIMATE, process};

/// porter's state estimator (odometry, pitch, roll, measured ZMP; one estimate per frame).
#[derive(Debug, Parser)]
#[command(name = "porter-estimator", version)]
struct Cli {
    #[command(flatten)]
    common: porter_proc::ProcessArgs,
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    porter_proc::main("porter-estimator", || run(cli))
}

fn run(cli: Cli) -> anyhow::Result<()> {
    let (cfg, path) = cli.common.load_config()?;
    let estimator = Estimator::new(&cfg);
    let rates = Rates::new(cfg.can.control_rate_hz, cfg.mpc.ts());
    let stale_after = SENSOR_FRAME.spec().stale_after(&rates).with_context(|| {
        format!(
            "{} has no stale-after deadline in the registry",
            SENSOR_FRAME.name()
        )
    })?;
    let ipc = IpcNode::open(process::ESTIMATOR, &cli.common.ipc()?)?;
    let ports = shell::Ports {
        sensor: ipc.subscriber(SENSOR_FRAME)?,
        estimate: ipc.publisher(STATE_ESTIMATE)?,
    };
    // Real-time from here on: the start-up above ran at the normal scheduler.
    porter_proc::realtime::enter(process::ESTIMATOR, &cfg);
    let e = &cfg.estimator;
    tracing::info!(
        config = %path.display(),
        control_hz = cfg.can.control_rate_hz,
        pitch_filter_tau_s = e.pitch_filter_tau,
        roll_rate_cutoff_hz = e.roll_rate_cutoff_hz,
        roll_accel_cutoff_hz = e.roll_accel_cutoff_hz,
        odometry_cutoff_hz = e.odometry_cutoff_hz,
        settle_frames = e.settle_frames,
        stale_after_ms = stale_after.as_secs_f64() * 1e3,
        "estimator started"
    );
    let frames = shell::run(estimator, &ports, stale_after)?;
    drop(ports);
    drop(ipc);
    tracing::info!(frames, "estimator stopped");
    Ok(())
}
