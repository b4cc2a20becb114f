//! The benchmarks' fixed inputs: the bus traffic and the messages between the processes
//! around the start of the fig7 quick turn, recorded once from the whole-robot simulation
//! (`porter_simrobot::full`, the shipped configuration and rates) and committed under
//! `tests/perf/fixtures/`:
//!
//! - `fig7_turn.candump`: every frame on the bus, `candump -L` format;
//! - `fig7_turn.topics.jsonl`: every message between the processes (sensor frames, estimates,
//!   actuator commands, MPC references, motion commands, drive status), one JSON object per
//!   line, in the order they were published;
//! - `fig7_turn.meta.json`: what they were recorded with.
//!
//! The window is [`WINDOW_S`] around the ω_refc step: the part before it brings each
//! benchmark's process to the state of a robot driving straight (unmeasured), the part after
//! it, the turn's transient, is measured. Regenerate with
//! `cargo run --release -p porter-perf -- fixture` (only when the inputs must change: the
//! baselines were measured on these). The actuator commands were recorded as
//! `ActuatorCommand` v2; v3's `pending_reference_seq` was added to them as 0 (none named),
//! which no benchmark reads, rather than re-recording inputs the baselines were measured on.

use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use porter_canopen::CanFrame;
use porter_config::Config;
use porter_simrobot::full::{self, TapEvent};
use porter_simrobot::paper::Scenario;
use serde::{Deserialize, Serialize};

use crate::candump::{self, Logged};

/// The recorded window [s since the ω_refc step].
pub const WINDOW_S: (f64, f64) = (-0.2, 0.2);
/// The fixtures' file stem.
pub const NAME: &str = "fig7_turn";

/// What a fixture was recorded with.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Meta {
    pub scenario: String,
    pub window_s: (f64, f64),
    pub control_rate_hz: f64,
    /// [`crate::fingerprint`] of the configuration file it was recorded with.
    pub config_fingerprint: String,
    pub recorded_by: String,
}

/// A loaded fixture.
#[derive(Debug, Clone)]
pub struct Fixture {
    pub meta: Meta,
    /// Every bus frame, in order.
    pub frames: Vec<Logged>,
    /// Every message (no [`TapEvent::Frame`]), in publish order.
    pub topics: Vec<TapEvent>,
}

/// The committed fixtures' directory.
pub fn dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures")
}

/// The stamp of a message [ns] (`None` for a frame).
pub fn stamp(e: &TapEvent) -> Option<u64> {
    Some(match e {
        TapEvent::Frame { .. } => return None,
        TapEvent::SensorFrame(m) => m.header.stamp_ns,
        TapEvent::StateEstimate(m) => m.header.stamp_ns,
        TapEvent::ActuatorCommand(m) => m.header.stamp_ns,
        TapEvent::MpcReference(m) => m.header.stamp_ns,
        TapEvent::MotionCommand(m) => m.header.stamp_ns,
        TapEvent::DriveStatus(m) => m.header.stamp_ns,
    })
}

impl Fixture {
    /// Records the window from the whole-robot simulation of fig7 with `cfg`.
    pub fn record(cfg: &Config, config_text: &str) -> anyhow::Result<Fixture> {
        let run = full::run_with(
            cfg,
            Scenario::Fig7,
            &full::Options {
                tap: Some(WINDOW_S),
                ..full::Options::default()
            },
        )
        .context("the whole-robot fig7 run")?;
        if let Some((t, cause)) = run.tipped {
            bail!("the whole-robot fig7 run tipped over at {t:.2} s ({cause})");
        }
        let mut frames = Vec::new();
        let mut topics = Vec::new();
        for e in run.tap {
            match e {
                TapEvent::Frame { t_ns, id, data, .. } => {
                    frames.push((t_ns, CanFrame::new(id, &data).context("a tapped frame")?));
                }
                other => topics.push(other),
            }
        }
        Ok(Fixture {
            meta: Meta {
                scenario: "fig7".into(),
                window_s: WINDOW_S,
                control_rate_hz: cfg.can.control_rate_hz,
                config_fingerprint: crate::fingerprint(config_text.as_bytes()),
                recorded_by: "cargo run --release -p porter-perf -- fixture".into(),
            },
            frames,
            topics,
        })
    }

    /// Writes the three files into `dir`.
    pub fn save(&self, dir: &Path) -> anyhow::Result<()> {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        let write = |ext: &str, text: String| {
            let p = dir.join(format!("{NAME}.{ext}"));
            std::fs::write(&p, text).with_context(|| format!("writing {}", p.display()))
        };
        let mut log = String::from(
            "# porter: the bus around the fig7 turn's start, from the whole-robot simulation \
             (tests/perf/src/fixture.rs)\n",
        );
        log.push_str(&candump::write("can0", &self.frames));
        write("candump", log)?;
        let mut jsonl = String::new();
        for e in &self.topics {
            jsonl.push_str(&serde_json::to_string(e)?);
            jsonl.push('\n');
        }
        write("topics.jsonl", jsonl)?;
        write(
            "meta.json",
            serde_json::to_string_pretty(&self.meta)? + "\n",
        )
    }

    /// Reads the three files from `dir`; a malformed line is an error naming file and line.
    pub fn load(dir: &Path) -> anyhow::Result<Fixture> {
        let read = |ext: &str| {
            let p = dir.join(format!("{NAME}.{ext}"));
            std::fs::read_to_string(&p)
                .with_context(|| {
                    format!(
                        "reading {} (cargo run -p porter-perf -- fixture)",
                        p.display()
                    )
                })
                .map(|t| (p, t))
        };
        let (p, text) = read("meta.json")?;
        let meta: Meta =
            serde_json::from_str(&text).with_context(|| format!("parsing {}", p.display()))?;
        let (p, text) = read("candump")?;
        let frames = candump::parse(&text).with_context(|| format!("parsing {}", p.display()))?;
        let (p, text) = read("topics.jsonl")?;
        let mut topics = Vec::new();
        for (i, line) in text.lines().enumerate() {
            let e: TapEvent = serde_json::from_str(line)
                .with_context(|| format!("{}:{}: not a message", p.display(), i + 1))?;
            if matches!(e, TapEvent::Frame { .. }) {
                bail!("{}:{}: frames belong in the candump", p.display(), i + 1);
            }
            topics.push(e);
        }
        let f = Fixture {
            meta,
            frames,
            topics,
        };
        f.turn_ns()
            .with_context(|| format!("{}: no motion command with ω_refc > 0", p.display()))?;
        Ok(f)
    }

    /// The ω_refc step: the stamp of the first motion command asking to turn [ns].
    pub fn turn_ns(&self) -> Option<u64> {
        self.topics.iter().find_map(|e| match e {
            TapEvent::MotionCommand(m) if m.omega_refc > 0.0 => Some(m.header.stamp_ns),
            _ => None,
        })
    }

    /// The messages before the turn (warm-up) and from it on (measured).
    pub fn split_topics(&self) -> (&[TapEvent], &[TapEvent]) {
        let turn = self.turn_ns().unwrap_or(u64::MAX);
        let i = self
            .topics
            .iter()
            .position(|e| stamp(e).is_some_and(|t| t >= turn))
            .unwrap_or(self.topics.len());
        self.topics.split_at(i)
    }
}
