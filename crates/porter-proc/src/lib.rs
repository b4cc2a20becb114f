//! The edge every porter binary shares: logs to stderr through `tracing` (level from
//! `RUST_LOG`, default `info`; colour only on a terminal, so journald and test logs stay plain),
//! and the exit-code convention: 0 on a clean stop (SIGTERM / SIGINT), 1 on a start-up or fatal
//! error with the whole context chain on stderr, 2 on a bad command line (clap's own).

use std::io::IsTerminal;
use std::process::ExitCode;

/// Sets up logging. Call once, first thing in `main`.
pub fn init_logging() {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        .with_ansi(std::io::stderr().is_terminal())
        .init();
}

/// Logging set up, then `run`; its error becomes exit code 1 with `name: error: <chain>`.
pub fn main(name: &str, run: impl FnOnce() -> anyhow::Result<()>) -> ExitCode {
    init_logging();
    match run() {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("{name}: error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
