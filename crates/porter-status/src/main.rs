//! porter-status: samples every porter topic for a window and prints the state of the stack:
//! processes (alive / dead / absent), topics (rate, age, valid, stale) and the safety-relevant
//! values; or, with `--watch`, keeps a live view of the same open. docs/status.md describes the
//! table, the JSON fields and the live view.
//!
//! Exit codes: 0 when it could read the root (whatever the stack's state), 1 on an error,
//! 2 on a bad command line.

use std::process::ExitCode;
use std::time::Duration;

use anyhow::Context;
use clap::Parser;
use porter_status::windows::intervals_per_window;
use porter_status::{Settings, Snapshot, format, gather};
use porter_topics::Rates;

mod watch;

/// A one-shot (or, with --watch, live) view of the running porter stack.
#[derive(Debug, Parser)]
#[command(name = "porter-status", version)]
struct Cli {
    #[command(flatten)]
    common: porter_proc::ProcessArgs,
    /// How long to sample, s (with --watch: the window the rates are measured over, rounded up
    /// to whole refresh intervals).
    #[arg(long, value_name = "SECONDS", default_value_t = 1.0)]
    window: f64,
    /// Print one JSON object instead of the table.
    #[arg(long)]
    json: bool,
    /// Keep a live view open on the terminal, refreshed every --interval (q / Esc / Ctrl-C
    /// quit).
    #[arg(long, conflicts_with = "json")]
    watch: bool,
    /// Refresh period of --watch, s.
    #[arg(
        long,
        value_name = "SECONDS",
        default_value_t = 0.5,
        requires = "watch"
    )]
    interval: f64,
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
    /// Print iceoryx2's config file for porter's iceoryx2 root (its root path and shared-memory
    /// prefix), for iceoryx2's own tools: `iox2` reads it as config/iceoryx2.toml under its
    /// working directory (docs/topics.md).
    Iox2Config {
        /// Write it to DIR/config/iceoryx2.toml instead (DIR and config/ created), so that
        /// `cd DIR && iox2 node list` sees porter.
        #[arg(long, value_name = "DIR")]
        dir: Option<std::path::PathBuf>,
    },
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    porter_proc::main("porter-status", || run(cli))
}

fn run(cli: Cli) -> anyhow::Result<()> {
    if let Some(Command::Iox2Config { dir }) = &cli.command {
        anyhow::ensure!(
            !cli.watch && !cli.json,
            "--watch and --json do not apply to `porter-status iox2-config`"
        );
        return iox2_config(&cli.common, dir.as_deref());
    }
    if let Some(Command::Reset { timeout }) = cli.command {
        anyhow::ensure!(
            !cli.watch,
            "--watch does not apply to `porter-status reset`"
        );
        // Refuse a broken config like every other porter command, though reset reads none.
        cli.common.load_config()?;
        return reset(&cli.common, timeout);
    }
    anyhow::ensure!(
        cli.window.is_finite() && cli.window > 0.0 && cli.window <= 3600.0,
        "--window must be in (0, 3600] s, got {}",
        cli.window
    );
    if cli.watch {
        anyhow::ensure!(
            cli.interval.is_finite() && (0.1..=60.0).contains(&cli.interval),
            "--interval must be in [0.1, 60] s, got {}",
            cli.interval
        );
        let per_view = intervals_per_window(cli.window, cli.interval);
        anyhow::ensure!(
            per_view <= watch::MAX_INTERVALS_PER_WINDOW,
            "--window {} s spans {per_view} refresh intervals of {} s; with --watch at most {}",
            cli.window,
            cli.interval,
            watch::MAX_INTERVALS_PER_WINDOW
        );
    }
    let (cfg, path) = cli.common.load_config()?;
    let ipc = cli.common.ipc()?;
    let settings = Settings {
        rates: Rates::new(cfg.can.control_rate_hz, cfg.mpc.ts()),
        q_y_max: cfg.mpc.bounds.q_y_max,
        window: Duration::from_secs_f64(cli.window),
    };
    if cli.watch {
        return watch::run(&ipc, &settings, Duration::from_secs_f64(cli.interval))
            .with_context(|| format!("watching {} (config {})", ipc.root(), path.display()));
    }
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

/// `porter-status iox2-config`: the root as every porter process resolves it (the command
/// line, `$PORTER_IOX2_ROOT`, `ipc.root` of the configuration), without becoming its owner:
/// it only reads.
fn iox2_config(
    common: &porter_proc::ProcessArgs,
    dir: Option<&std::path::Path>,
) -> anyhow::Result<()> {
    let (cfg, path) = common.load_config()?;
    let ipc =
        porter_topics::IpcConfig::resolve_or(common.iox2_root.as_deref(), Some(&cfg.ipc.root))
            .with_context(|| format!("the iceoryx2 root (config {})", path.display()))?;
    let text = ipc.iceoryx2_toml();
    match dir {
        None => print!("{text}"),
        Some(dir) => {
            let config_dir = dir.join("config");
            std::fs::create_dir_all(&config_dir)
                .with_context(|| format!("creating {}", config_dir.display()))?;
            let file = config_dir.join("iceoryx2.toml");
            std::fs::write(&file, &text).with_context(|| format!("writing {}", file.display()))?;
            println!(
                "wrote {} for the iceoryx2 root {}: `cd {} && iox2 node list` sees porter",
                file.display(),
                ipc.root(),
                dir.display()
            );
        }
    }
    Ok(())
}
