//! porter-record: `record FILE` writes every registry topic of a live run to an MCAP file until
//! SIGTERM / SIGINT or `--duration`; `replay FILE` feeds the recording through the estimator,
//! MPC and control libraries and prints how their outputs compare with the recorded ones.
//!
//! Exit codes: 0 after a recording was finished (SIGTERM / SIGINT / duration) or a replay
//! report was printed; 1 on an error (a corrupt file, a missing root, a full disk: the whole
//! chain on stderr); 2 on a bad command line.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use anyhow::Context;
use clap::{Parser, Subcommand, ValueEnum};
use porter_record::capture::{CaptureOptions, capture};
use porter_record::{Compression, RecorderOptions, Recording, RecordingInfo, render, replay};
use porter_topics::monotonic_ns;

/// Records porter's topics to MCAP, and replays a recording through the libraries.
#[derive(Debug, Parser)]
#[command(name = "porter-record", version)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Record every registry topic to FILE (MCAP) until SIGTERM / SIGINT or --duration.
    Record {
        /// The MCAP file to write (replaced if it exists).
        file: PathBuf,
        /// Stop after this many seconds.
        #[arg(long, value_name = "SECONDS", value_parser = positive_seconds)]
        duration: Option<f64>,
        /// Chunk compression.
        #[arg(long, value_enum, default_value_t = CompressionArg::Zstd)]
        compression: CompressionArg,
        /// No progress line on stderr each second.
        #[arg(long)]
        quiet: bool,
        #[command(flatten)]
        common: porter_proc::ProcessArgs,
    },
    /// Replay FILE through the estimator, MPC and control libraries and compare their
    /// outputs with the recorded ones.
    Replay {
        /// The MCAP file porter-record wrote.
        file: PathBuf,
        /// The report as JSON on stdout.
        #[arg(long)]
        json: bool,
        /// Build the cores from this configuration instead of the recorded one.
        #[arg(long, value_name = "PATH")]
        config: Option<PathBuf>,
    },
}

#[derive(Debug, Clone, Copy, ValueEnum)]
enum CompressionArg {
    Zstd,
    Lz4,
    None,
}

fn positive_seconds(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(x) if x.is_finite() && x > 0.0 => Ok(x),
        _ => Err(format!("expected a positive number of seconds, got {s:?}")),
    }
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    porter_proc::main("porter-record", || match cli.command {
        Command::Record {
            file,
            duration,
            compression,
            quiet,
            common,
        } => record(file, duration, compression, quiet, &common),
        Command::Replay { file, json, config } => replay_file(file, json, config),
    })
}

fn record(
    file: PathBuf,
    duration: Option<f64>,
    compression: CompressionArg,
    quiet: bool,
    common: &porter_proc::ProcessArgs,
) -> anyhow::Result<()> {
    let (_cfg, config_path) = common.load_config()?;
    let config_toml = std::fs::read_to_string(&config_path)
        .with_context(|| format!("reading {}", config_path.display()))?;
    let ipc = common.ipc()?;
    let realtime_ns = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64);
    let info = RecordingInfo {
        config_path: config_path.display().to_string(),
        config_toml,
        iox2_root: ipc.root().to_owned(),
        started_monotonic_ns: monotonic_ns(),
        started_realtime_ns: realtime_ns,
        duration_limit_s: duration,
    };
    let options = CaptureOptions {
        path: file.clone(),
        duration: duration.map(Duration::from_secs_f64),
        recorder: RecorderOptions {
            compression: match compression {
                CompressionArg::Zstd => Compression::Zstd,
                CompressionArg::Lz4 => Compression::Lz4,
                CompressionArg::None => Compression::None,
            },
            ..RecorderOptions::default()
        },
        progress: !quiet,
    };
    let done = capture(&ipc, info, &options)
        .with_context(|| format!("recording to {}", file.display()))?;
    let s = &done.summary;
    eprintln!(
        "porter-record: {} ({}): {:.1} s, {} messages, {} bytes ({:.0} bytes/min; {} bytes of JSON), missed {}",
        file.display(),
        s.stop_reason,
        done.duration_s,
        s.messages,
        done.file_bytes,
        done.file_bytes as f64 * 60.0 / done.duration_s.max(1e-9),
        s.json_bytes,
        s.missed
    );
    for c in &s.channels {
        eprintln!(
            "porter-record:   {:<30} {:>8} messages, missed {}{}",
            c.topic,
            c.messages,
            c.missed,
            if c.restarts > 0 {
                format!(", publisher restarted {} times", c.restarts)
            } else {
                String::new()
            }
        );
    }
    if s.missed > 0 {
        tracing::warn!(
            missed = s.missed,
            "the recording misses samples (the recorder fell behind; see the per-topic counts)"
        );
    }
    Ok(())
}

fn replay_file(file: PathBuf, json: bool, config: Option<PathBuf>) -> anyhow::Result<()> {
    let rec = Recording::read(&file)?;
    let cfg = match &config {
        Some(p) => Some(porter_config::Config::load(p)?),
        None => None,
    };
    let report =
        replay(&rec, cfg.as_ref()).with_context(|| format!("replaying {}", file.display()))?;
    if json {
        println!(
            "{}",
            serde_json::to_string_pretty(&report).context("the report as JSON")?
        );
    } else {
        print!("{}", render(&report));
    }
    Ok(())
}
