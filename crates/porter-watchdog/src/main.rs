//! porter-watchdog: watches every topic (alive, rate, valid), the iceoryx2 nodes of the porter
//! processes (deaths; it cleans a dead node's stale resources so a restart rejoins), canio's
//! drive status and the state estimate, and publishes the safety level (OK, DEGRADED,
//! SAFE_STOP, EMERGENCY) at the registry's rate. The policy is the library's (docs/safety.md).
//!
//! Exit codes: 0 after SIGTERM / SIGINT; 1 on a start-up or fatal error; 2 on a bad command line.

mod shell;

use std::process::ExitCode;

use clap::Parser;
use porter_topics::{
    ACTUATOR_COMMAND, DRIVE_STATUS, IpcNode, MOTION_COMMAND, MPC_REFERENCE, SAFETY_RESET_REQUEST,
    SAFETY_STATE, SENSOR_FRAME, STATE_ESTIMATE, process,
};
use porter_watchdog::{Settings, Watchdog};

/// porter's safety policy (DESIGN section 5).
#[derive(Debug, Parser)]
#[command(name = "porter-watchdog", version)]
struct Cli {
    #[command(flatten)]
    common: porter_proc::ProcessArgs,
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    porter_proc::main("porter-watchdog", || run(cli))
}

fn run(cli: Cli) -> anyhow::Result<()> {
    let (cfg, path) = cli.common.load_config()?;
    let settings = Settings::from_config(&cfg);
    let ipc_cfg = cli.common.ipc()?;
    let ipc = IpcNode::open(process::WATCHDOG, &ipc_cfg)?;
    let ports = shell::Ports {
        estimate: ipc.subscriber(STATE_ESTIMATE)?,
        command: ipc.subscriber(ACTUATOR_COMMAND)?,
        sensor: ipc.subscriber(SENSOR_FRAME)?,
        drive: ipc.subscriber(DRIVE_STATUS)?,
        motion: ipc.subscriber(MOTION_COMMAND)?,
        reference: ipc.subscriber(MPC_REFERENCE)?,
        reset: ipc.subscriber(SAFETY_RESET_REQUEST)?,
        state: ipc.publisher(SAFETY_STATE)?,
    };
    // Real-time from here on: the start-up above ran at the normal scheduler.
    porter_proc::realtime::enter(process::WATCHDOG, &cfg);
    let deadlines_ms: Vec<String> = porter_watchdog::RULES
        .iter()
        .zip(settings.deadline_ns)
        .map(|(r, d)| format!("{}={}", r.spec.name, d / 1_000_000))
        .collect();
    tracing::info!(
        config = %path.display(),
        tick_ms = settings.tick_ns as f64 * 1e-6,
        deadlines_ms = %deadlines_ms.join(","),
        "watchdog started"
    );
    let scan_period = std::time::Duration::from_secs_f64(cfg.watchdog.node_scan_period);
    shell::run(Watchdog::new(settings), &ports, ipc_cfg, scan_period)
}
