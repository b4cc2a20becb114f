//! The MCAP writer and reader on the host: every registry topic written with samples whose every
//! field is set, read back bit for bit; schemas agree with the messages; timestamps, sequence
//! numbers and the missed / restart counts; corrupt files are errors, never panics.

mod common;

use std::collections::BTreeSet;

use common::{filled, read, write_recording};
use porter_record::schema::validate;
use porter_record::{
    CLOCK, Compression, INFO_METADATA, MESSAGE_ENCODING, Recorder, RecorderOptions,
    SCHEMA_ENCODING, registry_schemas,
};
use porter_topics::{Payload, TOPICS, Topic, TopicVisitor, visit_topics};
use serde_json::Value;

/// Samples per topic in the round trip.
const N: u64 = 40;
/// Stamp spacing [ns] and the first stamp.
const DT: u64 = 2_000_000;
const T0: u64 = 5_000_000_000;

/// The header of sample `k` of topic `t`: seq 1.., except a gap of 3 after k = 9 on topic 0
/// and a publisher restart (seq back to 1) at k = 20 on topic 1.
fn header_of(t: usize, k: u64) -> (u64, u64) {
    let seq = match (t, k) {
        (0, k) if k >= 10 => k + 1 + 3,
        (1, k) if k >= 20 => k - 19,
        (_, k) => k + 1,
    };
    (T0 + k * DT + t as u64 * 1000, seq)
}

struct Feed<'a> {
    rec: &'a mut Recorder<std::io::Cursor<Vec<u8>>>,
    index: usize,
    /// Per topic: the JSON of every sample written.
    written: Vec<Vec<String>>,
}

impl TopicVisitor for Feed<'_> {
    fn visit<T: Payload>(&mut self, topic: Topic<T>) {
        let schema = registry_schemas().unwrap()[self.index].schema.clone();
        let mut out = Vec::new();
        for k in 0..N {
            let mut x: T = filled(&schema, k);
            let (stamp, seq) = header_of(self.index, k);
            let h = x.header_mut();
            h.stamp_ns = stamp;
            h.seq = seq;
            let json = serde_json::to_string(&x).unwrap();
            self.rec
                .write(self.index, x.header(), json.as_bytes())
                .unwrap();
            out.push(json);
        }
        assert_eq!(topic.spec().payload_type, T::TYPE_NAME);
        self.written.push(out);
        self.index += 1;
    }
}

fn write_all(options: RecorderOptions) -> (Vec<u8>, Vec<Vec<String>>) {
    let mut written = Vec::new();
    let bytes = write_recording(options, |rec| {
        let mut feed = Feed {
            rec,
            index: 0,
            written: Vec::new(),
        };
        visit_topics(&mut feed);
        written = feed.written;
    });
    (bytes, written)
}

/// Decodes every channel as its registry type and serialises it again.
struct Decode<'a> {
    rec: &'a porter_record::Recording,
    out: Vec<Vec<String>>,
}

impl TopicVisitor for Decode<'_> {
    fn visit<T: Payload>(&mut self, topic: Topic<T>) {
        let xs: Vec<T> = self.rec.decode(topic).unwrap();
        self.out.push(
            xs.iter()
                .map(|x| serde_json::to_string(x).unwrap())
                .collect(),
        );
    }
}

#[test]
fn every_topic_round_trips_bit_for_bit_with_each_compression() {
    for compression in [Compression::Zstd, Compression::Lz4, Compression::None] {
        let (bytes, written) = write_all(RecorderOptions {
            compression,
            // Small chunks: many chunks, each compressed and indexed.
            chunk_size: 16 * 1024,
        });
        let rec = read(&bytes);
        assert_eq!(rec.channels.len(), TOPICS.len());
        assert_eq!(rec.messages.len() as u64, N * TOPICS.len() as u64);
        // The raw bytes are what was handed in.
        for (t, spec) in TOPICS.iter().enumerate() {
            let got: Vec<String> = rec
                .messages_on(spec.name)
                .map(|m| String::from_utf8(m.data.clone()).unwrap())
                .collect();
            assert_eq!(got, written[t], "{} ({compression:?})", spec.name);
        }
        // Decoded as the registry's types and serialised again: the same text, so every f64
        // (0.1, -0.0, 5e-324, f64::MAX, ...) and every u64 near u64::MAX came back exactly.
        let mut d = Decode {
            rec: &rec,
            out: Vec::new(),
        };
        visit_topics(&mut d);
        assert_eq!(d.out, written, "{compression:?}");
        assert_eq!(rec.info["compression"], compression.name());
    }
}

#[test]
fn channels_schemas_and_metadata_describe_the_registry() {
    let (bytes, _) = write_all(RecorderOptions::default());
    let rec = read(&bytes);
    let schemas = registry_schemas().unwrap();
    for ((c, spec), s) in rec.channels.iter().zip(TOPICS).zip(&schemas) {
        assert_eq!(c.topic, spec.name);
        assert_eq!(c.message_encoding, MESSAGE_ENCODING);
        assert_eq!(c.schema_encoding, SCHEMA_ENCODING);
        assert_eq!(c.schema_name, spec.payload_type);
        assert_eq!(c.schema.as_ref(), Some(&s.schema), "{}", spec.name);
        assert_eq!(c.metadata["publisher"], spec.publisher);
        assert_eq!(c.metadata["payload_type"], spec.payload_type);
        assert_eq!(
            c.metadata["subscriber_buffer"],
            spec.qos.subscriber_buffer.to_string()
        );
    }
    let info = &rec.info;
    assert_eq!(info["porter_version"], porter_record::PORTER_VERSION);
    assert_eq!(info["clock"], CLOCK);
    assert_eq!(info["config_toml"], common::info().config_toml);
    assert_eq!(info["started_monotonic_ns"], "1000000000");
    assert_eq!(info["duration_limit_s"], "5");
    assert!(
        rec.other_metadata.is_empty(),
        "{:?}",
        rec.other_metadata.keys()
    );
    // The configuration comes back as the one the file was recorded with.
    assert_eq!(rec.config().unwrap(), common::config());
    assert!(!INFO_METADATA.is_empty());
}

#[test]
fn every_message_matches_its_schema_key_for_key() {
    let (bytes, _) = write_all(RecordingOptionsSmall::get());
    let rec = read(&bytes);
    for m in &rec.messages {
        let c = &rec.channels[m.channel];
        let schema = c.schema.as_ref().unwrap();
        let v: Value = serde_json::from_slice(&m.data).unwrap();
        validate(schema, &v).unwrap_or_else(|e| panic!("{}: {e}", c.topic));
        // Key for key, at every level: what the message has is in the schema and vice versa.
        fn keys(schema: &Value, v: &Value, path: &str) {
            if let Some(props) = schema.get("properties").and_then(Value::as_object) {
                let obj = v.as_object().unwrap();
                let a: BTreeSet<&String> = props.keys().collect();
                let b: BTreeSet<&String> = obj.keys().collect();
                assert_eq!(a, b, "{path}");
                for (k, sub) in props {
                    keys(sub, &obj[k], &format!("{path}.{k}"));
                }
            } else if let Some(items) = schema.get("items") {
                for x in v.as_array().unwrap() {
                    keys(items, x, &format!("{path}[]"));
                }
            }
        }
        keys(schema, &v, &c.topic);
    }
    // No padding in any schema, the header in every one.
    for s in registry_schemas().unwrap() {
        let text = s.schema.to_string();
        assert!(!text.contains("_reserved"), "{}", s.spec.name);
        assert_eq!(
            s.schema["properties"]["header"]["required"],
            serde_json::json!(["stamp_ns", "seq", "valid"])
        );
    }
}

struct RecordingOptionsSmall;
impl RecordingOptionsSmall {
    fn get() -> RecorderOptions {
        RecorderOptions {
            compression: Compression::Zstd,
            chunk_size: 4096,
        }
    }
}

#[test]
fn times_and_sequences_come_from_the_header_and_gaps_are_counted() {
    let (bytes, _) = write_all(RecorderOptions::default());
    let rec = read(&bytes);
    for (t, spec) in TOPICS.iter().enumerate() {
        let msgs: Vec<_> = rec.messages_on(spec.name).collect();
        for (k, m) in msgs.iter().enumerate() {
            let (stamp, seq) = header_of(t, k as u64);
            assert_eq!(m.log_time, stamp, "{}", spec.name);
            assert_eq!(m.publish_time, stamp);
            assert_eq!(m.sequence, seq as u32);
            // The header inside the message says the same.
            let v: Value = serde_json::from_slice(&m.data).unwrap();
            assert_eq!(v["header"]["stamp_ns"], stamp);
            assert_eq!(v["header"]["seq"], seq);
        }
        assert!(msgs.windows(2).all(|w| w[1].log_time > w[0].log_time));
    }
    let s = rec.summary.as_ref().expect("the summary metadata");
    assert_eq!(s.messages, N * TOPICS.len() as u64);
    assert_eq!(s.stop_reason, "test");
    assert_eq!(s.ended_monotonic_ns, 9_000_000_000);
    assert_eq!(s.channels[0].missed, 3, "the gap after seq 10");
    assert_eq!(s.channels[0].restarts, 0);
    assert_eq!(s.channels[1].missed, 0);
    assert_eq!(s.channels[1].restarts, 1, "seq back to 1");
    assert_eq!(s.missed, 3);
    assert!(
        s.channels[2..]
            .iter()
            .all(|c| c.missed == 0 && c.restarts == 0)
    );
    assert_eq!(s.channels[0].first_seq, 1);
    assert_eq!(s.channels[0].last_seq, N + 3);
    assert_eq!(s.channels[2].first_stamp_ns, T0 + 2000);
    let json: u64 = rec.messages.iter().map(|m| m.data.len() as u64).sum();
    assert_eq!(s.json_bytes, json);
    // The replay's recording report counts the same gap from the MCAP sequence numbers.
    let report = porter_record::replay(&rec, None).unwrap().recording;
    assert_eq!(report.channels[0].sequence_gaps, 3);
    assert_eq!(report.channels[0].missed, Some(3));
    assert!(report.channels.iter().all(|c| c.log_time_reversals == 0
        && c.publish_time_mismatches == 0
        && c.schema_mismatches == 0));
    // 40 samples 2 ms apart: 39 / 78 ms.
    assert!((report.channels[3].rate_hz - 500.0).abs() < 1e-6);
    assert!(
        (report.duration_s - 8.0).abs() < 1e-9,
        "{}",
        report.duration_s
    );
}

#[test]
fn an_empty_recording_still_has_every_channel() {
    let bytes = write_recording(RecorderOptions::default(), |_| {});
    let rec = read(&bytes);
    assert_eq!(rec.channels.len(), TOPICS.len());
    assert!(rec.messages.is_empty());
    assert_eq!(rec.summary.unwrap().messages, 0);
}

#[test]
fn a_corrupt_or_truncated_file_is_an_error_not_a_panic() {
    let (bytes, _) = write_all(RecordingOptionsSmall::get());
    let path = std::path::Path::new("bad.mcap");
    let read = |b: &[u8]| porter_record::Recording::from_bytes(b, path);
    assert!(read(&bytes).is_ok());
    // Cut anywhere: never a panic, always an error naming the file.
    for cut in (0..bytes.len()).step_by(997).chain([bytes.len() - 1]) {
        let e = read(&bytes[..cut]).expect_err("a truncated file");
        assert!(e.to_string().starts_with("bad.mcap"), "{e}");
    }
    // A flipped byte anywhere (magic, a compressed chunk, a message index, the metadata, the
    // summary, the footer): a CRC, the framing or the decompressor catches it.
    let mut undetected = Vec::new();
    for at in (0..bytes.len())
        .step_by(163)
        .chain([bytes.len() / 2, bytes.len() - 1])
    {
        let mut flipped = bytes.clone();
        flipped[at] ^= 0x55;
        if read(&flipped).is_ok() {
            undetected.push(at);
        }
    }
    assert!(
        undetected.is_empty(),
        "flips not detected at {undetected:?} of {}",
        bytes.len()
    );
    // Bytes after the end magic.
    let mut longer = bytes.clone();
    longer.push(0);
    assert!(read(&longer).is_err());
    // Not an MCAP file at all.
    assert!(read(b"{\"topic\": \"porter/sensor_frame\"}\n").is_err());
    assert!(read(&[]).is_err());
    let e =
        porter_record::Recording::read(std::path::Path::new("/nonexistent/x.mcap")).unwrap_err();
    assert!(e.to_string().contains("/nonexistent/x.mcap"), "{e}");
}
