//! The library's errors: what failed, on which file or topic, and why.

use std::path::PathBuf;

use crate::schema::SchemaError;

/// An error of the recorder or the reader.
#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    /// The MCAP library failed writing.
    #[error("writing the MCAP file")]
    Write(#[source] mcap::McapError),
    /// The MCAP library failed reading (a corrupt, truncated or foreign file).
    #[error("{path}: not a readable porter recording")]
    Read {
        path: PathBuf,
        #[source]
        source: mcap::McapError,
    },
    /// File I/O.
    #[error("{path}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// A payload type has no schema.
    #[error("the JSON Schema of {payload_type}")]
    Schema {
        payload_type: &'static str,
        #[source]
        source: SchemaError,
    },
    /// A message for a topic index the recorder does not have.
    #[error("no channel for topic index {0} (the registry has fewer topics)")]
    UnknownTopic(usize),
    /// The file is an MCAP file, but not what porter-record writes.
    #[error("{path}: {what}")]
    NotPorter { path: PathBuf, what: String },
    /// A recorded message does not decode as its payload type.
    #[error("{path}: message {index} on {topic} does not decode as {payload_type}: {reason}")]
    Decode {
        path: PathBuf,
        topic: String,
        payload_type: &'static str,
        index: usize,
        reason: String,
    },
    /// The configuration stored in the recording does not load.
    #[error("{path}: the configuration recorded in it does not load: {reason}")]
    Config { path: PathBuf, reason: String },
}
