//! `porter-sim`: the simulated robot. `porter-sim paper` reproduces the paper's figures;
//! `porter-sim drives` emulates the drives and the IMU on a (v)can interface.
//!
//! Exit codes: 0 done (also on SIGTERM / SIGINT), 1 failure (configuration, CAN interface),
//! 2 bad command line (clap's own errors, a bad `--inject` spec or `--duration`).

use std::io::IsTerminal;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use anyhow::Context;
use clap::{Parser, Subcommand, ValueEnum};
use porter_sim::bus_sim::SimulatedRobot;
use porter_sim::inject::{self, InjectSpec};
use porter_sim::paper::{self, Scenario, Summary};
use porter_sim::{drives, report};

#[derive(Parser)]
#[command(version, about = "porter's simulated robot")]
struct Cli {
    /// Configuration file (default: $PORTER_CONFIG, else config/porter.toml of this checkout,
    /// else /etc/porter/porter.toml).
    #[arg(long, global = true)]
    config: Option<PathBuf>,
    #[command(subcommand)]
    command: Command,
}

#[derive(Clone, Copy, PartialEq, Eq, ValueEnum)]
enum Plant {
    /// The paper's assumptions: (6) for roll, ω = ω_ref[k−1], v = v_ref.
    Ideal,
}

#[derive(Subcommand)]
enum Command {
    /// Reproduce Fig. 7, 8, 10 (and fig7 with the printed weights) offline.
    Paper {
        /// Output directory.
        #[arg(long, default_value = "out/paper")]
        out: PathBuf,
        /// Scenarios to run (default: all).
        #[arg(long = "scenario", value_enum)]
        scenarios: Vec<Scenario>,
        /// Plant model.
        #[arg(long, value_enum, default_value = "ideal")]
        plant: Plant,
    },
    /// Emulate the three CiA 402 drives and the IMU on a CAN interface, with the plant
    /// (wheels + roll axis) integrated at plant.rate_hz behind them. Runs until SIGTERM /
    /// SIGINT or --duration; exits 0 with a one-line summary on stdout.
    Drives {
        /// CAN interface (default: can.interface of the configuration).
        #[arg(long)]
        iface: Option<String>,
        /// Inject a fault: AT:NODE:FAULT. AT = seconds after start; NODE = node id or
        /// wheel_left | wheel_right | posture | imu; FAULT = emcy=0xCODE | clear-fault |
        /// heartbeat-stop | heartbeat-resume | tpdo-drop | tpdo-delay=MS | tpdo-normal.
        /// Repeatable.
        #[arg(long = "inject", value_name = "SPEC")]
        inject: Vec<String>,
        /// Stop after this many seconds (default: run until SIGTERM / SIGINT).
        #[arg(long, value_name = "SECONDS")]
        duration: Option<f64>,
    },
}

/// A command-line value that parsed but makes no sense: exit 2, like clap's own errors.
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
struct UsageError(String);

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        .with_ansi(std::io::stderr().is_terminal())
        .init();
    match run(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("porter-sim: error: {e:#}");
            if e.downcast_ref::<UsageError>().is_some() {
                ExitCode::from(2)
            } else {
                ExitCode::FAILURE
            }
        }
    }
}

fn run(cli: Cli) -> anyhow::Result<()> {
    // Command-line mistakes first, before anything is loaded or opened.
    let drives_args = match &cli.command {
        Command::Drives {
            inject, duration, ..
        } => Some(drives_args(inject, *duration)?),
        Command::Paper { .. } => None,
    };
    let (cfg, path) = porter_config::load(cli.config.as_deref())?;
    tracing::info!(config = %path.display(), "configuration loaded");
    match cli.command {
        Command::Drives { iface, .. } => {
            let (specs, duration) = drives_args.unwrap_or_default();
            run_drives(&cfg, iface, &specs, duration)
        }
        Command::Paper {
            out,
            scenarios,
            plant,
        } => {
            let Plant::Ideal = plant;
            let wanted = if scenarios.is_empty() {
                Scenario::ALL.to_vec()
            } else {
                scenarios
            };
            std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
            let trajectories = paper::run_all(&cfg, &wanted)?;
            let mut summaries = Vec::new();
            for tr in &trajectories {
                report::write_scenario(&cfg, tr, &out)?;
                let s = Summary::of(&cfg, tr);
                print!("{}", report::table(&cfg, &s));
                summaries.push(s);
            }
            report::write_summary(&summaries, &out.join("summary.json"))?;
            println!(
                "wrote {} scenario(s) to {}",
                trajectories.len(),
                out.display()
            );
            Ok(())
        }
    }
}

fn drives_args(
    inject: &[String],
    duration: Option<f64>,
) -> anyhow::Result<(Vec<InjectSpec>, Option<Duration>)> {
    let specs = inject
        .iter()
        .map(|s| s.parse::<InjectSpec>())
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| UsageError(e.to_string()))?;
    let duration = match duration {
        None => None,
        Some(d) if d.is_finite() && d > 0.0 && d <= 1e9 => Some(Duration::from_secs_f64(d)),
        Some(d) => {
            return Err(UsageError(format!(
                "--duration {d}: must be a finite number of seconds > 0"
            ))
            .into());
        }
    };
    Ok((specs, duration))
}

fn run_drives(
    cfg: &porter_config::Config,
    iface: Option<String>,
    specs: &[InjectSpec],
    duration: Option<Duration>,
) -> anyhow::Result<()> {
    let (params, _) = porter_canopen::config::from_config(cfg).context("the [can] section")?;
    let schedule = inject::schedule(specs, &params).map_err(|e| UsageError(e.to_string()))?;
    let iface = iface.unwrap_or_else(|| cfg.can.interface.clone());
    let robot = SimulatedRobot::new(params, cfg.robot, cfg.plant, schedule);
    let summary = drives::run(robot, &iface, duration)?;
    tracing::info!(%summary, "porter-sim drives: done");
    println!("porter-sim drives: {summary}");
    Ok(())
}
