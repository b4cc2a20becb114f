//! The edge every porter binary shares: logging through `tracing` (level from `RUST_LOG`,
//! default `info`) to journald when systemd connected stderr to the journal, else to stderr
//! (colour only on a terminal); systemd's notification protocol ([`sd`]); real-time scheduling
//! from the config ([`realtime`]); and the exit-code convention: 0 on a clean stop (SIGTERM /
//! SIGINT), 1 on a start-up or fatal error with the whole context chain on stderr, 2 on a bad
//! command line (clap's own).

mod input;
pub mod privileges;
pub mod realtime;
pub mod sd;

use std::io::IsTerminal;
use std::path::PathBuf;
use std::process::ExitCode;

pub use input::{Input, Unnotified, UnnotifiedReport, drain_logged};

use porter_config::Config;
use porter_topics::IpcConfig;

/// `ipc.root` of the configuration [`ProcessArgs::load_config`] read (one per process).
static CONFIGURED_ROOT: std::sync::OnceLock<String> = std::sync::OnceLock::new();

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
        let (cfg, path) = porter_config::load(self.config.as_deref())?;
        let _ = CONFIGURED_ROOT.set(cfg.ipc.root.clone());
        Ok((cfg, path))
    }

    /// The iceoryx2 root: `--iox2-root`, else `$PORTER_IOX2_ROOT`, else `ipc.root` of the
    /// configuration loaded before (`IpcConfig::resolve_or`).
    ///
    /// Run as root against a root directory another user owns (an operator's `sudo
    /// porter-status` on the robot PC), the process first becomes that user
    /// ([`privileges::adopt_owner_of`]): files it would create as root there could not be
    /// opened or cleaned up by the services.
    pub fn ipc(&self) -> anyhow::Result<IpcConfig> {
        let ipc = IpcConfig::resolve_or(
            self.iox2_root.as_deref(),
            CONFIGURED_ROOT.get().map(String::as_str),
        )?;
        match privileges::adopt_owner_of(ipc.root()) {
            Ok(None) => {}
            Ok(Some(b)) => tracing::info!(
                uid = b.uid,
                gid = b.gid,
                root = ipc.root(),
                "running as root: switched to the owner of the iceoryx2 root"
            ),
            Err(e) => anyhow::bail!(
                "running as root, cannot become the owner of the iceoryx2 root {}: {e}",
                ipc.root()
            ),
        }
        Ok(ipc)
    }
}

/// How often a [`Throttle::default`] lets a line through.
pub const LOG_EVERY_NS: u64 = 1_000_000_000;

/// At most one log line per interval for a recurring condition, counting what it held back: a
/// main loop at 500 Hz that fails each turn must not flood the journal. The one rate limiter
/// of every process: `if let Some(held) = throttle.hit_now() { tracing::warn!(held_back =
/// held, ...) }`.
#[derive(Debug, Clone, Copy)]
pub struct Throttle {
    interval_ns: u64,
    last_ns: Option<u64>,
    suppressed: u64,
    count: u64,
}

impl Default for Throttle {
    /// One line a second ([`LOG_EVERY_NS`]).
    fn default() -> Self {
        Self::new(LOG_EVERY_NS)
    }
}

impl Throttle {
    /// One line per `interval_ns` at most.
    pub const fn new(interval_ns: u64) -> Self {
        Self {
            interval_ns,
            last_ns: None,
            suppressed: 0,
            count: 0,
        }
    }

    /// The condition happened at `now_ns`: `Some(held back since the last line)` when a line
    /// may be logged now, `None` when it is held back.
    pub fn hit(&mut self, now_ns: u64) -> Option<u64> {
        self.count += 1;
        match self.last_ns {
            Some(t) if now_ns.saturating_sub(t) < self.interval_ns => {
                self.suppressed += 1;
                None
            }
            _ => {
                self.last_ns = Some(now_ns);
                Some(core::mem::take(&mut self.suppressed))
            }
        }
    }

    /// [`Throttle::hit`] now (`CLOCK_MONOTONIC`).
    pub fn hit_now(&mut self) -> Option<u64> {
        self.hit(porter_topics::monotonic_ns())
    }

    /// Occurrences so far, logged or not.
    pub fn count(&self) -> u64 {
        self.count
    }
}

/// Sets up logging. Call once, first thing in `main`.
///
/// To journald (structured fields, priorities) when `JOURNAL_STREAM` names our stderr — what
/// systemd sets for a unit whose output goes to the journal (systemd.exec(5)) — else plain
/// text on stderr.
pub fn init_logging() {
    use tracing_subscriber::layer::SubscriberExt;
    use tracing_subscriber::util::SubscriberInitExt;
    let filter = || {
        tracing_subscriber::EnvFilter::try_from_default_env()
            .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"))
    };
    let mut journal_error = None;
    if stderr_is_journal() {
        match tracing_journald::layer() {
            Ok(layer) => {
                tracing_subscriber::registry()
                    .with(filter())
                    .with(layer)
                    .init();
                return;
            }
            Err(e) => journal_error = Some(e),
        }
    }
    tracing_subscriber::fmt()
        .with_env_filter(filter())
        .with_writer(std::io::stderr)
        .with_ansi(std::io::stderr().is_terminal())
        .init();
    if let Some(e) = journal_error {
        tracing::warn!(error = %e, "stderr is the journal but its socket is not usable; logging as text");
    }
}

/// `JOURNAL_STREAM` is `<dev>:<inode>` of the journal stream; it applies only while stderr is
/// still that stream (a child whose stderr was redirected inherits the variable).
fn stderr_is_journal() -> bool {
    let Ok(v) = std::env::var("JOURNAL_STREAM") else {
        return false;
    };
    let Some((dev, ino)) = v.split_once(':') else {
        return false;
    };
    let (Ok(dev), Ok(ino)) = (dev.parse::<u64>(), ino.parse::<u64>()) else {
        return false;
    };
    // SAFETY: fstat on fd 2 into a zeroed struct.
    let mut st: libc::stat = unsafe { std::mem::zeroed() };
    if unsafe { libc::fstat(2, &mut st) } != 0 {
        return false;
    }
    st.st_dev == dev && st.st_ino == ino
}

/// The termination handler and logging set up, then `run`; its error becomes exit code 1 with `name: error: <chain>`.
pub fn main(name: &str, run: impl FnOnce() -> anyhow::Result<()>) -> ExitCode {
    // Before anything else: a SIGTERM that arrives while the process is still starting (a
    // launcher stopping the stack at once) is kept and ends the main loop at its first turn,
    // with a clean exit, instead of killing the process half-way (exit 143).
    porter_topics::install_termination_handler();
    init_logging();
    match sd::init() {
        Ok(sd::Supervision::None) => {}
        Ok(sd::Supervision::Systemd { ping_every }) => {
            tracing::info!(watchdog_ping_every = ?ping_every, "started by systemd (Type=notify)");
        }
        Err(e) => {
            tracing::warn!(error = %e, "NOTIFY_SOCKET set but unusable; systemd will not see READY")
        }
    }
    let result = run();
    sd::stopping();
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("{name}: error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

#[cfg(test)]
mod throttle_tests {
    use super::Throttle;

    #[test]
    fn one_line_per_interval_with_what_it_held_back() {
        let mut t = Throttle::new(1_000);
        assert_eq!(t.hit(10), Some(0));
        assert_eq!(t.hit(500), None);
        assert_eq!(t.hit(1_009), None);
        assert_eq!(t.hit(1_010), Some(2));
        assert_eq!(t.hit(5_000), Some(0));
        assert_eq!(t.count(), 5);
    }
}
