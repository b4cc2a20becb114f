//! Reading a recording back: its channels and schemas, its metadata, its messages (in file
//! order) and the payloads decoded as the registry's types.
//!
//! The file is streamed and checked as it is parsed (magic at both ends, every record
//! well-formed, the CRCs of every chunk, of the data section and of the summary section): a
//! truncated or corrupt file is an error naming the file, never a panic. The messages are kept
//! in memory (the replay needs them all). A recording whose recorder was killed (no summary, no end magic) can be
//! repaired with `mcap recover` first.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use std::io::Read;

use mcap::records::Record;
use mcap::sans_io::{LinearReadEvent, LinearReader, LinearReaderOptions};
use porter_config::Config;
use porter_topics::{Payload, Topic};
use serde_json::Value;

use crate::RecordError;
use crate::record::{INFO_METADATA, RecordingSummary, SUMMARY_METADATA};

/// The largest record (a chunk, compressed or not) the reader accepts, bytes.
pub const MAX_RECORD_BYTES: usize = 256 << 20;

/// One channel of a recording.
#[derive(Debug, Clone, PartialEq)]
pub struct Channel {
    /// MCAP channel id.
    pub id: u16,
    pub topic: String,
    pub message_encoding: String,
    /// The schema's name (porter: the payload's type name) and encoding.
    pub schema_name: String,
    pub schema_encoding: String,
    /// The schema, parsed (None when it is not JSON).
    pub schema: Option<Value>,
    pub metadata: BTreeMap<String, String>,
}

/// One message.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Message {
    /// Index into [`Recording::channels`].
    pub channel: usize,
    pub sequence: u32,
    pub log_time: u64,
    pub publish_time: u64,
    pub data: Vec<u8>,
}

/// A recording read into memory.
#[derive(Debug, Clone)]
pub struct Recording {
    pub path: PathBuf,
    /// Size of the file, bytes.
    pub file_bytes: u64,
    pub channels: Vec<Channel>,
    /// Every message, in file order (per channel: publish order).
    pub messages: Vec<Message>,
    /// The `porter.recording` metadata (empty when absent).
    pub info: BTreeMap<String, String>,
    /// The `porter.recording.summary` metadata, parsed (None when absent).
    pub summary: Option<RecordingSummary>,
    /// Other metadata records by name.
    pub other_metadata: BTreeMap<String, BTreeMap<String, String>>,
}

impl Recording {
    /// Reads and checks the file (streamed: the messages are kept, not the file).
    pub fn read(path: &Path) -> Result<Recording, RecordError> {
        let file = std::fs::File::open(path).map_err(|source| RecordError::Io {
            path: path.to_owned(),
            source,
        })?;
        Self::from_reader(file, path)
    }

    /// Parses a recording held in memory (`path` only names it in errors).
    pub fn from_bytes(bytes: &[u8], path: &Path) -> Result<Recording, RecordError> {
        Self::from_reader(bytes, path)
    }

    /// Parses a recording from `source`, checking as it goes: the magic at both ends, every
    /// record's framing, every chunk's CRC, the data section's and the summary section's CRC.
    pub fn from_reader(mut source: impl Read, path: &Path) -> Result<Recording, RecordError> {
        let read_err = |source| RecordError::Read {
            path: path.to_owned(),
            source,
        };
        let not_porter = |what: String| RecordError::NotPorter {
            path: path.to_owned(),
            what,
        };
        let mut schemas: HashMap<u16, (String, String, Vec<u8>)> = HashMap::new();
        let mut channels: Vec<Channel> = Vec::new();
        let mut by_id: HashMap<u16, usize> = HashMap::new();
        let mut messages = Vec::new();
        let mut metadata: BTreeMap<String, BTreeMap<String, String>> = BTreeMap::new();
        let mut saw_data_end = false;
        let mut file_bytes = 0u64;
        let mut reader = LinearReader::new_with_options(
            LinearReaderOptions::default()
                .with_validate_chunk_crcs(true)
                .with_validate_data_section_crc(true)
                .with_validate_summary_section_crc(true)
                .with_check_finishes_after_end_magic(true)
                // No record of a recording is near this; a corrupt length must not make the
                // reader ask for gigabytes.
                .with_record_length_limit(MAX_RECORD_BYTES),
        );
        while let Some(event) = reader.next_event() {
            let record = match event.map_err(read_err)? {
                LinearReadEvent::ReadRequest(n) => {
                    let got = source
                        .read(reader.insert(n))
                        .map_err(|source| RecordError::Io {
                            path: path.to_owned(),
                            source,
                        })?;
                    file_bytes += got as u64;
                    reader.notify_read(got);
                    continue;
                }
                LinearReadEvent::Record { opcode, data } => {
                    mcap::parse_record(opcode, data).map_err(read_err)?
                }
            };
            match record {
                Record::Schema { header, data } => {
                    let entry = (header.name, header.encoding, data.into_owned());
                    match schemas.get(&header.id) {
                        Some(known) if *known != entry => {
                            return Err(not_porter(format!(
                                "schema {} is defined twice, differently",
                                header.id
                            )));
                        }
                        Some(_) => {}
                        None => {
                            schemas.insert(header.id, entry);
                        }
                    }
                }
                Record::Channel(c) => {
                    if by_id.contains_key(&c.id) {
                        // The summary section repeats the channels.
                        continue;
                    }
                    let (schema_name, schema_encoding, data) = match c.schema_id {
                        0 => (String::new(), String::new(), Vec::new()),
                        id => schemas.get(&id).cloned().ok_or_else(|| {
                            not_porter(format!(
                                "channel {} refers to schema {id}, which comes later or never",
                                c.topic
                            ))
                        })?,
                    };
                    by_id.insert(c.id, channels.len());
                    channels.push(Channel {
                        id: c.id,
                        topic: c.topic,
                        message_encoding: c.message_encoding,
                        schema: serde_json::from_slice(&data).ok(),
                        schema_name,
                        schema_encoding,
                        metadata: c.metadata,
                    });
                }
                Record::Message { header, data } => {
                    let channel = *by_id.get(&header.channel_id).ok_or_else(|| {
                        not_porter(format!(
                            "message {} on channel {}, which was never defined",
                            messages.len(),
                            header.channel_id
                        ))
                    })?;
                    messages.push(Message {
                        channel,
                        sequence: header.sequence,
                        log_time: header.log_time,
                        publish_time: header.publish_time,
                        data: data.into_owned(),
                    });
                }
                Record::Metadata(m) => {
                    metadata.insert(m.name, m.metadata);
                }
                Record::DataEnd(_) => saw_data_end = true,
                _ => {}
            }
        }
        if !saw_data_end {
            return Err(not_porter(
                "no data-end record: the recorder did not finish the file".to_owned(),
            ));
        }
        let info = metadata.remove(INFO_METADATA).unwrap_or_default();
        let summary = match metadata.remove(SUMMARY_METADATA) {
            Some(m) => Some(
                m.get("summary_json")
                    .and_then(|s| serde_json::from_str(s).ok())
                    .ok_or_else(|| {
                        not_porter(format!("{SUMMARY_METADATA} has no readable summary_json"))
                    })?,
            ),
            None => None,
        };
        Ok(Recording {
            path: path.to_owned(),
            file_bytes,
            channels,
            messages,
            info,
            summary,
            other_metadata: metadata,
        })
    }

    /// The index of the channel of `topic`.
    pub fn channel(&self, topic: &str) -> Option<usize> {
        self.channels.iter().position(|c| c.topic == topic)
    }

    /// The messages of `topic`, in file order.
    pub fn messages_on<'a>(&'a self, topic: &str) -> impl Iterator<Item = &'a Message> + 'a {
        let ch = self.channel(topic);
        self.messages.iter().filter(move |m| Some(m.channel) == ch)
    }

    /// Every message of `topic` decoded as its payload type, in file order. A channel recorded
    /// with another version of the type (its schema name) is refused; a topic without a channel
    /// gives nothing.
    pub fn decode<T: Payload>(&self, topic: Topic<T>) -> Result<Vec<T>, RecordError> {
        let Some(ch) = self.channel(topic.name()) else {
            return Ok(Vec::new());
        };
        let c = &self.channels[ch];
        if c.schema_name != T::TYPE_NAME || c.message_encoding != crate::MESSAGE_ENCODING {
            return Err(RecordError::NotPorter {
                path: self.path.clone(),
                what: format!(
                    "{} was recorded as {} ({}), this build reads {} (json)",
                    c.topic,
                    c.schema_name,
                    c.message_encoding,
                    T::TYPE_NAME
                ),
            });
        }
        self.messages
            .iter()
            .enumerate()
            .filter(|(_, m)| m.channel == ch)
            .map(|(index, m)| {
                serde_json::from_slice::<T>(&m.data).map_err(|e| RecordError::Decode {
                    path: self.path.clone(),
                    topic: c.topic.clone(),
                    payload_type: T::TYPE_NAME,
                    index,
                    reason: e.to_string(),
                })
            })
            .collect()
    }

    /// The configuration the recording was made with (its `config_toml`).
    pub fn config(&self) -> Result<Config, RecordError> {
        let err = |reason: String| RecordError::Config {
            path: self.path.clone(),
            reason,
        };
        let text = self
            .info
            .get("config_toml")
            .ok_or_else(|| err(format!("{INFO_METADATA} has no config_toml")))?;
        let origin = self
            .info
            .get("config_path")
            .map_or_else(|| self.path.clone(), PathBuf::from);
        Config::from_toml_str(text, &origin).map_err(|e| err(e.to_string()))
    }

    /// `log_time` of the first and last message (0, 0 when empty).
    pub fn time_range(&self) -> (u64, u64) {
        let lo = self.messages.iter().map(|m| m.log_time).min().unwrap_or(0);
        let hi = self.messages.iter().map(|m| m.log_time).max().unwrap_or(0);
        (lo, hi)
    }
}
