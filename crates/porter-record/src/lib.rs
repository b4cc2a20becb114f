//! porter-record: every topic of a live run to an MCAP file, and the process replay of a
//! recording through the estimator, MPC and control libraries (openpilot's process replay).
//!
//! - [`record`]: the MCAP writer. One channel per registry topic (`visit_topics`), message
//!   encoding `json`, a schema of encoding `jsonschema` per payload type generated from the
//!   type ([`schema`]); `log_time` = `publish_time` = the header's `stamp_ns`
//!   (`CLOCK_MONOTONIC`, ns), `sequence` = the header's `seq`. Metadata `porter.recording`
//!   (porter version, the configuration verbatim, clocks) at the start and
//!   `porter.recording.summary` (messages and missed samples per topic) at the end.
//! - [`capture`]: the live loop that feeds it (a subscriber of every topic, a writer thread).
//! - [`read`]: a recording read back and checked; payloads decoded as the registry's types.
//! - [`replay`]: the recorded inputs through the libraries, the outputs compared with the
//!   recorded ones field by field ([`compare`]).
//!
//! The layout of the file and how to read the replay's report: `docs/recording.md`.

pub mod capture;
pub mod compare;
mod error;
pub mod read;
pub mod record;
pub mod replay;
pub mod schema;

pub use error::RecordError;
pub use read::Recording;
pub use record::{
    CLOCK, ChannelStats, Compression, INFO_METADATA, MESSAGE_ENCODING, Recorder, RecorderOptions,
    RecordingInfo, RecordingSummary, SCHEMA_ENCODING, SUMMARY_METADATA, registry_schemas,
};
pub use replay::{ProcessReport, ReplayReport, render, replay};

/// The porter version this build records as (`porter_version` in the metadata).
pub const PORTER_VERSION: &str = env!("CARGO_PKG_VERSION");
