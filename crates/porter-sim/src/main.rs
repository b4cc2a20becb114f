//! `porter-sim`: the simulated robot. `porter-sim paper` reproduces the paper's figures.

use std::path::PathBuf;

use anyhow::Context;
use clap::{Parser, Subcommand, ValueEnum};
use porter_sim::paper::{self, Scenario, Summary};
use porter_sim::report;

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
}

fn main() -> std::process::ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        .init();
    match run(Cli::parse()) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("porter-sim: error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

fn run(cli: Cli) -> anyhow::Result<()> {
    let (cfg, path) = porter_config::load(cli.config.as_deref())?;
    tracing::info!(config = %path.display(), "configuration loaded");
    match cli.command {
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
