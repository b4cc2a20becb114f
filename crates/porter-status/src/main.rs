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
    #[command(subcommand)]
    command: Option<Command>,
}

#[derive(Debug, clap::Subcommand)]
enum Command {
    /// Ask the watchdog to leave EMERGENCY (accepted only once every cause is gone); exit 0
    /// when accepted or not needed, 1 when refused.
    Reset {
        /// How long to wait for the watchdog's answer, s.
        #[arg(long, value_name = "SECONDS", default_value_t = 2.0)]
        timeout: f64,
    },
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    porter_proc::main("porter-status", || run(cli))
}

fn run(cli: Cli) -> anyhow::Result<()> {
    if let Some(Command::Reset { timeout }) = cli.command {
        // Refuse a broken config like every other porter command, though reset reads none.
        cli.common.load_config()?;
        return reset(&cli.common, timeout);
    }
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

fn reset(common: &porter_proc::ProcessArgs, timeout: f64) -> anyhow::Result<()> {
    use porter_status::reset::ResetReport;
    anyhow::ensure!(
        timeout.is_finite() && timeout > 0.0 && timeout <= 60.0,
        "--timeout must be in (0, 60] s, got {timeout}"
    );
    let ipc = common.ipc()?;
    let line = |s: &porter_topics::SafetyState| {
        format!(
            "{} ({}: {}), resets {}",
            s.level(),
            s.reason().map_or("?", |r| r.name()),
            s.reason_text(),
            s.reset_count
        )
    };
    match porter_status::reset::reset(&ipc, Duration::from_secs_f64(timeout))? {
        ResetReport::Accepted(s) => println!("reset accepted: now {}", line(&s)),
        ResetReport::NotNeeded(s) => println!("not in EMERGENCY, nothing to reset: {}", line(&s)),
        ResetReport::Refused(s) => anyhow::bail!("reset refused: still {}", line(&s)),
    }
    Ok(())
}
