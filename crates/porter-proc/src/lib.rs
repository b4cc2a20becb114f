//! The edge every porter binary shares: logs to stderr through `tracing` (level from
//! `RUST_LOG`, default `info`; colour only on a terminal, so journald and test logs stay plain),
//! and the exit-code convention: 0 on a clean stop (SIGTERM / SIGINT), 1 on a start-up or fatal
//! error with the whole context chain on stderr, 2 on a bad command line (clap's own).

use std::io::IsTerminal;
use std::path::PathBuf;
use std::process::ExitCode;

use porter_config::Config;
use porter_topics::IpcConfig;

/// The flags every porter process takes (`#[command(flatten)]` into its own `Cli`).
#[derive(Debug, Clone, clap::Args)]
pub struct ProcessArgs {
    /// porter.toml to read (default: $PORTER_CONFIG, else the checkout's config/porter.toml,
    /// else the installed one).
    #[arg(long, value_name = "PATH")]
    pub config: Option<PathBuf>,
    /// iceoryx2 root path, overriding $PORTER_IOX2_ROOT.
    #[arg(long, value_name = "DIR")]
    pub iox2_root: Option<String>,
}

impl ProcessArgs {
    /// The validated configuration and the file it came from (`porter_config::load`).
    pub fn load_config(&self) -> anyhow::Result<(Config, PathBuf)> {
        Ok(porter_config::load(self.config.as_deref())?)
    }

    /// The iceoryx2 root (`IpcConfig::resolve`).
    pub fn ipc(&self) -> anyhow::Result<IpcConfig> {
        Ok(IpcConfig::resolve(self.iox2_root.as_deref())?)
    }
}

/// Logs the first of a run of recurring errors, then every 1000th: a main loop at 500 Hz that
/// fails each turn must not flood the log. `if throttle.hit() { tracing::warn!(...) }`.
#[derive(Debug, Default)]
pub struct Throttle(u64);

impl Throttle {
    /// Counts one occurrence; true when this one should be logged.
    pub fn hit(&mut self) -> bool {
        self.0 += 1;
        self.0 % 1000 == 1
    }

    /// Occurrences so far.
    pub fn count(&self) -> u64 {
        self.0
    }
}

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

/// The termination handler and logging set up, then `run`; its error becomes exit code 1 with `name: error: <chain>`.
pub fn main(name: &str, run: impl FnOnce() -> anyhow::Result<()>) -> ExitCode {
    // Before anything else: a SIGTERM that arrives while the process is still starting (a
    // launcher stopping the stack at once) is kept and ends the main loop at its first turn,
    // with a clean exit, instead of killing the process half-way (exit 143).
    porter_topics::install_termination_handler();
    init_logging();
    match run() {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("{name}: error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
