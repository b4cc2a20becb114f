//! Shared by the tests: the shipped configuration, samples whose every field is set, and a
//! recording held in memory.
#![allow(dead_code)]

use std::io::Cursor;
use std::path::{Path, PathBuf};

use porter_record::{Recorder, RecorderOptions, Recording, RecordingInfo};
use porter_topics::Payload;
use serde_json::{Map, Value};

pub fn config_path() -> PathBuf {
    PathBuf::from(porter_config::SHIPPED_CONFIG)
}

pub fn config() -> porter_config::Config {
    porter_config::Config::load(&config_path()).expect("the shipped configuration")
}

pub fn info() -> RecordingInfo {
    RecordingInfo {
        config_path: config_path().display().to_string(),
        config_toml: std::fs::read_to_string(config_path()).unwrap(),
        iox2_root: "/tmp/porter-record-test/".into(),
        started_monotonic_ns: 1_000_000_000,
        started_realtime_ns: 1_700_000_000_000_000_000,
        duration_limit_s: Some(5.0),
    }
}

/// f64 values a JSON round trip gets wrong without `float_roundtrip` or with a naive printer.
pub const EDGE_F64: [f64; 10] = [
    0.1,
    -0.0,
    1.0 / 3.0,
    -2.718_281_828_459_1,
    1e-300,
    5e-324,
    1.797_693_134_862_315_7e308,
    123_456_789.123_456_78,
    -9.81,
    0.30000000000000004,
];

/// A value of `schema`'s shape with every leaf set, distinct per `k` and leaf position.
pub fn filled_value(schema: &Value, k: u64, leaf: &mut u64) -> Value {
    let s = schema.as_object().expect("schema object");
    match s.get("type").and_then(Value::as_str) {
        Some("object") => {
            let mut m = Map::new();
            for (key, sub) in s["properties"].as_object().unwrap() {
                m.insert(key.clone(), filled_value(sub, k, leaf));
            }
            Value::Object(m)
        }
        Some("array") => {
            let n = s["minItems"].as_u64().unwrap();
            Value::Array((0..n).map(|_| filled_value(&s["items"], k, leaf)).collect())
        }
        Some("integer") => {
            *leaf += 1;
            let max = s.get("maximum").and_then(Value::as_u64).unwrap_or(u64::MAX);
            // Large values where the type allows them (stamps near u64::MAX lose bits as f64).
            let x = if max == u64::MAX {
                u64::MAX - 1000 * k - *leaf
            } else {
                (7 * k + *leaf) % (max + 1)
            };
            Value::from(x)
        }
        Some("number") => {
            *leaf += 1;
            let i = ((k + *leaf) % EDGE_F64.len() as u64) as usize;
            Value::from(EDGE_F64[i])
        }
        Some("string") => {
            *leaf += 1;
            Value::from(format!("θ reason {k}.{leaf}"))
        }
        other => panic!("unexpected schema type {other:?}"),
    }
}

/// A `T` with every field set (through its JSON, from its schema).
pub fn filled<T: Payload>(schema: &Value, k: u64) -> T {
    let v = filled_value(schema, k, &mut 0);
    serde_json::from_value(v).expect("the filled value decodes")
}

/// Writes `f`'s samples with `options`; returns the file's bytes.
pub fn write_recording(
    options: RecorderOptions,
    f: impl FnOnce(&mut Recorder<Cursor<Vec<u8>>>),
) -> Vec<u8> {
    let mut rec = Recorder::new(Cursor::new(Vec::new()), &info(), options).unwrap();
    f(&mut rec);
    let (_, w) = rec.finish(9_000_000_000, "test").unwrap();
    w.into_inner()
}

pub fn read(bytes: &[u8]) -> Recording {
    Recording::from_bytes(bytes, Path::new("test.mcap")).expect("the recording reads back")
}
