//! porter-status: samples every porter topic for a window and prints the state of the stack:
//! processes (alive / dead / absent), topics (rate, age, valid, stale) and the safety-relevant
//! values. docs/status.md describes the table and the JSON fields.
//!
//! Exit codes: 0 when it could read the root (whatever the stack's state), 1 on an error,
//! 2 on a bad command line.

use std::process::ExitCode;
use std::time::Duration;

use anyhow::Context;
use clap::Parser;
use porter_status::{Settings, Snapshot, format, gather};
use porter_topics::Rates;

/// A one-shot view of the running porter stack.
#[derive(Debug, Parser)]
#[command(name = "porter-status", version)]
struct Cli {
    #[command(flatten)]
    common: porter_proc::ProcessArgs,
    /// How long to sample, s.
    #[arg(long, value_name = "SECONDS", default_value_t = 1.0)]
    window: f64,
    /// Print one JSON object instead of the table.
    #[arg(long)]
    json: bool,
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    porter_proc::main("porter-status", || run(cli))
}

fn run(cli: Cli) -> anyhow::Result<()> {
    anyhow::ensure!(
        cli.window.is_finite() && cli.window > 0.0 && cli.window <= 3600.0,
        "--window must be in (0, 3600] s, got {}",
        cli.window
    );
    let (cfg, path) = cli.common.load_config()?;
    let ipc = cli.common.ipc()?;
    let settings = Settings {
        rates: Rates::new(cfg.can.control_rate_hz, cfg.mpc.ts),
        q_y_max: cfg.mpc.bounds.q_y_max,
        window: Duration::from_secs_f64(cli.window),
    };
    let obs = gather(&ipc, &settings)
        .with_context(|| format!("reading {} (config {})", ipc.root(), path.display()))?;
    let snapshot = Snapshot::build(&obs);
    if cli.json {
        println!("{}", format::json(&snapshot));
    } else {
        print!("{}", format::table(&snapshot));
    }
    Ok(())
}
