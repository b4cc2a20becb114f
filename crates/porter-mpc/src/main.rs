//! porter-mpc: the reference generator process. Reads the latest `StateEstimate` and
//! `MotionCommand`, steps [`porter_mpc::node::ReferenceGenerator`] once per sampling period Ts
//! (a WaitSet interval) and publishes one `MpcReference` per step.
//!
//! `--generator conventional` publishes the paper's conventional reference (5) instead of the
//! MPC's, through the same topic (Fig. 10 through the real stack).
//!
//! Exit codes: 0 after SIGTERM / SIGINT; 1 on a start-up or fatal error; 2 on a bad command line.

mod shell;

use std::process::ExitCode;

use anyhow::Context;
use clap::{Parser, ValueEnum};
use porter_mpc::node::ReferenceGenerator;
use porter_topics::{Generator, IpcNode, MOTION_COMMAND, MPC_REFERENCE, STATE_ESTIMATE, process};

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
    let core = ReferenceGenerator::new(&cfg, generator)
        .with_context(|| format!("building the MPC from {}", path.display()))?;
    let ipc = IpcNode::open(process::MPC, &cli.common.ipc()?)?;
    let ports = shell::Ports {
        estimate: ipc.subscriber(STATE_ESTIMATE)?,
        motion: ipc.subscriber(MOTION_COMMAND)?,
        reference: ipc.publisher(MPC_REFERENCE)?,
    };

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
    let steps = shell::run_loop(core, &ports, generator)?;
    drop(ports);
    drop(ipc);
    tracing::info!(steps, "mpc stopped");
    Ok(())
}
