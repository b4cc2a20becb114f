//! The MCAP writer: one channel per registry topic, JSON messages with a JSON Schema, the
//! header's stamp as the message time, and what the recorder saw and missed in the metadata.
//!
//! No IPC here: [`Recorder::write`] takes a topic's index in [`TOPICS`], the sample's header and
//! its JSON. The live loop ([`crate::capture`]) feeds it from the subscribers; the tests feed it
//! directly.

use std::collections::BTreeMap;
use std::io::{Seek, Write};

use porter_topics::{Header, Payload, TOPICS, Topic, TopicSpec, TopicVisitor, visit_topics};
use serde::Serialize;
use serde_json::Value;

use crate::RecordError;
use crate::schema::json_schema_of;

/// `message_encoding` of every channel.
pub const MESSAGE_ENCODING: &str = "json";
/// `encoding` of every schema.
pub const SCHEMA_ENCODING: &str = "jsonschema";
/// Name of the metadata record written at the start: how the recording was made.
pub const INFO_METADATA: &str = "porter.recording";
/// Name of the metadata record written at the end: what was recorded and missed.
pub const SUMMARY_METADATA: &str = "porter.recording.summary";
/// The clock of every `log_time` / `publish_time` (the header stamps').
pub const CLOCK: &str = "CLOCK_MONOTONIC";

/// A registry topic with its payload's JSON Schema.
#[derive(Debug, Clone)]
pub struct TopicSchema {
    pub spec: TopicSpec,
    pub schema: Value,
}

/// The JSON Schema of every registry topic's payload, in registry order.
pub fn registry_schemas() -> Result<Vec<TopicSchema>, RecordError> {
    struct Collect(Result<Vec<TopicSchema>, RecordError>);
    impl TopicVisitor for Collect {
        fn visit<T: Payload>(&mut self, topic: Topic<T>) {
            let Ok(list) = &mut self.0 else { return };
            let spec = *topic.spec();
            match json_schema_of(&T::default(), T::TYPE_NAME, spec.description) {
                Ok(schema) => list.push(TopicSchema { spec, schema }),
                Err(source) => {
                    self.0 = Err(RecordError::Schema {
                        payload_type: T::TYPE_NAME,
                        source,
                    })
                }
            }
        }
    }
    let mut c = Collect(Ok(Vec::with_capacity(TOPICS.len())));
    visit_topics(&mut c);
    c.0
}

/// Chunk compression.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Compression {
    /// zstd (the default: porter's JSON shrinks ~4×).
    Zstd,
    /// lz4: faster, larger.
    Lz4,
    /// Uncompressed chunks.
    None,
}

impl Compression {
    /// Its name in the metadata.
    pub const fn name(self) -> &'static str {
        match self {
            Compression::Zstd => "zstd",
            Compression::Lz4 => "lz4",
            Compression::None => "none",
        }
    }

    fn mcap(self) -> Option<mcap::Compression> {
        match self {
            Compression::Zstd => Some(mcap::Compression::Zstd),
            Compression::Lz4 => Some(mcap::Compression::Lz4),
            Compression::None => None,
        }
    }
}

/// How the file is written.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RecorderOptions {
    pub compression: Compression,
    /// Uncompressed bytes per chunk before it is compressed and written.
    pub chunk_size: u64,
}

impl Default for RecorderOptions {
    fn default() -> Self {
        Self {
            compression: Compression::Zstd,
            // 1 MiB: ~1 s of the whole stack's JSON at the shipped rates.
            chunk_size: 1 << 20,
        }
    }
}

/// How a recording was made: the `porter.recording` metadata record.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordingInfo {
    /// The configuration file the stack and the recorder were started with.
    pub config_path: String,
    /// Its text, verbatim (the replay builds the cores from it).
    pub config_toml: String,
    /// The iceoryx2 root the recorder joined.
    pub iox2_root: String,
    /// `CLOCK_MONOTONIC` when the recorder started, ns.
    pub started_monotonic_ns: u64,
    /// `CLOCK_REALTIME` at the same instant, ns since the Unix epoch: a message's wall time is
    /// `log_time + started_realtime_ns − started_monotonic_ns`.
    pub started_realtime_ns: u64,
    /// `--duration`, if given [s].
    pub duration_limit_s: Option<f64>,
}

impl RecordingInfo {
    /// The metadata map.
    pub fn to_metadata(&self, options: &RecorderOptions) -> BTreeMap<String, String> {
        let mut m = BTreeMap::new();
        let mut put = |k: &str, v: String| {
            m.insert(k.to_owned(), v);
        };
        put("porter_version", crate::PORTER_VERSION.to_owned());
        put(
            "recorder",
            format!("porter-record {}", crate::PORTER_VERSION),
        );
        put("mcap_library", mcap::LIBRARY_IDENTIFIER.to_owned());
        put("clock", CLOCK.to_owned());
        put("message_encoding", MESSAGE_ENCODING.to_owned());
        put("schema_encoding", SCHEMA_ENCODING.to_owned());
        put("compression", options.compression.name().to_owned());
        put("chunk_size", options.chunk_size.to_string());
        put("config_path", self.config_path.clone());
        put("config_toml", self.config_toml.clone());
        put("iox2_root", self.iox2_root.clone());
        put(
            "started_monotonic_ns",
            self.started_monotonic_ns.to_string(),
        );
        put("started_realtime_ns", self.started_realtime_ns.to_string());
        put(
            "duration_limit_s",
            self.duration_limit_s
                .map_or_else(|| "none".to_owned(), |d| d.to_string()),
        );
        put("topics", TOPICS.len().to_string());
        m
    }
}

/// What one channel got.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, serde::Deserialize)]
pub struct ChannelStats {
    pub topic: String,
    /// Messages written.
    pub messages: u64,
    /// Bytes of JSON written (before compression).
    pub json_bytes: u64,
    /// Samples the recorder did not get: the sum of the jumps in `header.seq` (its subscriber's
    /// buffer overflowed). A first sample with seq > 1 is not counted (published before the
    /// recorder connected, or the publisher's history).
    pub missed: u64,
    /// Times `header.seq` went backwards: the publisher restarted.
    pub restarts: u64,
    /// `header.seq` of the first and last message (0: none).
    pub first_seq: u64,
    pub last_seq: u64,
    /// `header.stamp_ns` of the first and last message (0: none).
    pub first_stamp_ns: u64,
    pub last_stamp_ns: u64,
    /// Messages whose stamp was below the previous one's on this channel.
    pub stamp_reversals: u64,
}

impl ChannelStats {
    fn note(&mut self, header: &Header, bytes: usize) {
        if self.messages == 0 {
            self.first_seq = header.seq;
            self.first_stamp_ns = header.stamp_ns;
        } else {
            if header.seq > self.last_seq + 1 {
                self.missed += header.seq - self.last_seq - 1;
            } else if header.seq <= self.last_seq {
                self.restarts += 1;
            }
            if header.stamp_ns < self.last_stamp_ns {
                self.stamp_reversals += 1;
            }
        }
        self.messages += 1;
        self.json_bytes += bytes as u64;
        self.last_seq = header.seq;
        self.last_stamp_ns = header.stamp_ns;
    }
}

/// How a recording ended: the `porter.recording.summary` metadata record.
#[derive(Debug, Clone, PartialEq, Serialize, serde::Deserialize)]
pub struct RecordingSummary {
    /// `CLOCK_MONOTONIC` when the recorder stopped, ns.
    pub ended_monotonic_ns: u64,
    /// Why it stopped (`SIGTERM`, `SIGINT`, `duration`, ...).
    pub stop_reason: String,
    pub messages: u64,
    pub json_bytes: u64,
    /// Sum of the channels' `missed`.
    pub missed: u64,
    pub channels: Vec<ChannelStats>,
}

impl RecordingSummary {
    /// The metadata map: totals, per-topic `<topic>.messages` / `<topic>.missed`, and the whole
    /// summary as JSON under `summary_json`.
    pub fn to_metadata(&self) -> BTreeMap<String, String> {
        let mut m = BTreeMap::new();
        m.insert(
            "ended_monotonic_ns".into(),
            self.ended_monotonic_ns.to_string(),
        );
        m.insert("stop_reason".into(), self.stop_reason.clone());
        m.insert("messages".into(), self.messages.to_string());
        m.insert("json_bytes".into(), self.json_bytes.to_string());
        m.insert("missed".into(), self.missed.to_string());
        for c in &self.channels {
            m.insert(format!("{}.messages", c.topic), c.messages.to_string());
            m.insert(format!("{}.missed", c.topic), c.missed.to_string());
        }
        // Plain data of numbers and strings: serialising cannot fail.
        m.insert(
            "summary_json".into(),
            serde_json::to_string(self).unwrap_or_default(),
        );
        m
    }
}

struct ChannelState {
    id: u16,
    stats: ChannelStats,
}

/// Writes a recording. See the module docs.
pub struct Recorder<W: Write + Seek> {
    out: mcap::Writer<W>,
    channels: Vec<ChannelState>,
}

impl<W: Write + Seek> Recorder<W> {
    /// Starts the file: header, one schema and one channel per registry topic, the
    /// `porter.recording` metadata.
    pub fn new(w: W, info: &RecordingInfo, options: RecorderOptions) -> Result<Self, RecordError> {
        let schemas = registry_schemas()?;
        let mut out = mcap::WriteOptions::new()
            .compression(options.compression.mcap())
            .chunk_size(Some(options.chunk_size))
            // Compressed on the writer's own thread: no zstd worker threads competing with
            // the real-time processes.
            .compression_threads(0)
            .create(w)
            .map_err(RecordError::Write)?;
        let mut channels = Vec::with_capacity(schemas.len());
        for t in &schemas {
            // Plain data: serialising cannot fail.
            let data = serde_json::to_vec(&t.schema).unwrap_or_default();
            let schema_id = out
                .add_schema(t.spec.payload_type, SCHEMA_ENCODING, &data)
                .map_err(RecordError::Write)?;
            let id = out
                .add_channel(
                    schema_id,
                    t.spec.name,
                    MESSAGE_ENCODING,
                    &channel_metadata(&t.spec),
                )
                .map_err(RecordError::Write)?;
            channels.push(ChannelState {
                id,
                stats: ChannelStats {
                    topic: t.spec.name.to_owned(),
                    ..ChannelStats::default()
                },
            });
        }
        out.write_metadata(&mcap::records::Metadata {
            name: INFO_METADATA.to_owned(),
            metadata: info.to_metadata(&options),
        })
        .map_err(RecordError::Write)?;
        Ok(Self { out, channels })
    }

    /// One sample of `TOPICS[topic]`: its header and its JSON. `log_time` and `publish_time` are
    /// `header.stamp_ns`, `sequence` is `header.seq` (its low 32 bits).
    pub fn write(&mut self, topic: usize, header: &Header, json: &[u8]) -> Result<(), RecordError> {
        let c = self
            .channels
            .get_mut(topic)
            .ok_or(RecordError::UnknownTopic(topic))?;
        self.out
            .write_to_known_channel(
                &mcap::records::MessageHeader {
                    channel_id: c.id,
                    sequence: header.seq as u32,
                    log_time: header.stamp_ns,
                    publish_time: header.stamp_ns,
                },
                json,
            )
            .map_err(RecordError::Write)?;
        c.stats.note(header, json.len());
        Ok(())
    }

    /// What each channel got so far, in registry order.
    pub fn stats(&self) -> impl Iterator<Item = &ChannelStats> {
        self.channels.iter().map(|c| &c.stats)
    }

    /// Writes the `porter.recording.summary` metadata, the MCAP summary and footer; returns the
    /// summary and the writer (flushed).
    pub fn finish(
        mut self,
        ended_monotonic_ns: u64,
        stop_reason: &str,
    ) -> Result<(RecordingSummary, W), RecordError> {
        let channels: Vec<ChannelStats> = self.channels.iter().map(|c| c.stats.clone()).collect();
        let summary = RecordingSummary {
            ended_monotonic_ns,
            stop_reason: stop_reason.to_owned(),
            messages: channels.iter().map(|c| c.messages).sum(),
            json_bytes: channels.iter().map(|c| c.json_bytes).sum(),
            missed: channels.iter().map(|c| c.missed).sum(),
            channels,
        };
        self.out
            .write_metadata(&mcap::records::Metadata {
                name: SUMMARY_METADATA.to_owned(),
                metadata: summary.to_metadata(),
            })
            .map_err(RecordError::Write)?;
        self.out.finish().map_err(RecordError::Write)?;
        let mut w = self.out.into_inner();
        w.flush()
            .map_err(|e| RecordError::Write(mcap::McapError::Io(e)))?;
        Ok((summary, w))
    }
}

/// A channel's metadata: what the registry says about the topic.
pub fn channel_metadata(spec: &TopicSpec) -> BTreeMap<String, String> {
    let mut m = BTreeMap::new();
    m.insert("payload_type".into(), spec.payload_type.to_owned());
    m.insert("publisher".into(), spec.publisher.to_owned());
    m.insert(
        "rate".into(),
        match spec.rate {
            porter_topics::Rate::Control => "control".to_owned(),
            porter_topics::Rate::Mpc => "mpc".to_owned(),
            porter_topics::Rate::Fixed(hz) => format!("{hz} Hz"),
            porter_topics::Rate::OnDemand => "on demand".to_owned(),
        },
    );
    m.insert("description".into(), spec.description.to_owned());
    m.insert(
        "subscriber_buffer".into(),
        spec.qos.subscriber_buffer.to_string(),
    );
    m
}
