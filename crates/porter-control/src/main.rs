//! porter-control: the inner loops of Fig. 4 (WIP balance + speed, yaw rate, roll 2-DOF).
//! One `ActuatorCommand` per `StateEstimate`, in order; the `MpcReference` and `MotionCommand`
//! streams are drained as they arrive (the library holds the latest). SIGTERM / SIGINT → one
//! last command with enable = 0, exit 0.
//!
//! Exit codes: 0 after SIGTERM / SIGINT; 1 on a start-up or fatal error; 2 on a bad command line.

mod shell;

use std::process::ExitCode;

use clap::Parser;
use porter_control::Controller;
use porter_topics::{
    ACTUATOR_COMMAND, IpcNode, MOTION_COMMAND, MPC_REFERENCE, Rates, SAFETY_STATE, STATE_ESTIMATE,
    process,
};

/// porter's inner loops (one actuator command per state estimate).
#[derive(Debug, Parser)]
#[command(name = "porter-control", version)]
struct Cli {
    #[command(flatten)]
    common: porter_proc::ProcessArgs,
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    porter_proc::main("porter-control", || run(cli))
}

fn run(cli: Cli) -> anyhow::Result<()> {
    let (cfg, path) = cli.common.load_config()?;
    let core = Controller::new(&cfg);
    let ipc = IpcNode::open(process::CONTROL, &cli.common.ipc()?)?;
    let ports = shell::Ports {
        estimate: ipc.subscriber(STATE_ESTIMATE)?,
        reference: ipc.subscriber(MPC_REFERENCE)?,
        motion: ipc.subscriber(MOTION_COMMAND)?,
        safety: ipc.subscriber(SAFETY_STATE)?,
        command: ipc.publisher(ACTUATOR_COMMAND)?,
    };
    // Real-time from here on: the start-up above ran at the normal scheduler.
    porter_proc::realtime::enter(process::CONTROL, &cfg);
    let rates = Rates::new(cfg.can.control_rate_hz, cfg.mpc.ts());
    let g = core.gains();
    tracing::info!(
        config = %path.display(),
        control_hz = cfg.can.control_rate_hz,
        pitch_kp = g.pitch_kp,
        pitch_kd = g.pitch_kd,
        speed_kp = g.speed_kp,
        speed_ki = g.speed_ki,
        yaw_kp = g.yaw_kp,
        yaw_ki = g.yaw_ki,
        roll_kp = g.roll_kp,
        roll_kd = g.roll_kd,
        "control started"
    );
    shell::run(core, &ports, &rates)
}
