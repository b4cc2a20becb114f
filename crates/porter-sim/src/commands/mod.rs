//! The tool's commands, one file each; `main.rs` parses the command line and dispatches here.
//! The library (`porter_sim::*`: the plant, the emulated devices, the in-process robot, the
//! live runner) does the work; these print and write what it found.

pub mod drives;
pub mod live;
pub mod motion;
pub mod paper;
pub mod up;

use std::time::Duration;

/// A command-line value that parsed but makes no sense: exit 2, like clap's own errors.
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct UsageError(pub String);

pub fn positive_seconds(flag: &str, s: f64) -> anyhow::Result<Duration> {
    if s.is_finite() && s > 0.0 && s <= 1e6 {
        Ok(Duration::from_secs_f64(s))
    } else {
        Err(UsageError(format!(
            "{flag} {s}: must be a finite number of seconds > 0"
        ))
        .into())
    }
}
