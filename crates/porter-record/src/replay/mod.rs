//! Process replay (openpilot's `process_replay`): the recorded inputs of the estimator, the MPC
//! and control fed through their libraries offline, with the recorded stamps as the time
//! input, and the outputs compared field by field with what the live processes published.
//!
//! [`REPLAYERS`] is the table of replayed processes (openpilot's `CONFIGS`): the process, the
//! library entry point fed, and its replayer, one file each; the topics each reads and
//! publishes come from the process table (`porter_topics::PROCESSES`). Every output names the
//! inputs of its step, so each replayer is a plain loop that hands exactly those over:
//!
//! - **estimator** ([`estimator`]): each estimate names the sensor frame it was computed from
//!   (`sensor_seq`, `sensor_stamp_ns`).
//! - **mpc** ([`mpc`]): each reference names the motion command in force (`motion_seq`) and its
//!   arrival (`motion_rx_ns`), the estimate it planned from (`estimate_seq`), the sample time
//!   (`sample_ns`) and the step's duration (`step_time_ns`).
//! - **control** ([`control`]): each command names the estimate it answers (`sensor_seq`,
//!   `sensor_stamp_ns`), the last reference, motion command and safety state applied
//!   (`reference_seq`, `motion_seq`, `safety_seq`), the reference held pending
//!   (`pending_reference_seq`), the safety state's arrival (`safety_rx_ns`) and the step's time
//!   (`step_ns`).
//!
//! Within a run that starts in the recording each replay is bit-identical, or a bug, or an
//! input the recorder missed (`not_replayed`). The recording's messages stay in memory (their
//! JSON, ~50 MB per minute at the shipped rates); the typed inputs are decoded once, the
//! recorded outputs parsed one at a time.
//!
//! `header.stamp_ns` and `header.seq` of every output are the publisher's (set by
//! `Publisher::publish`), not the library's: they are not compared.

mod control;
mod estimator;
mod mpc;
mod render;

use porter_config::Config;
use porter_topics::{
    ACTUATOR_COMMAND, ActuatorCommand, MOTION_COMMAND, MPC_REFERENCE, MotionCommand, MpcReference,
    Rates, SAFETY_STATE, SENSOR_FRAME, STATE_ESTIMATE, SafetyState, SensorFrame, StateEstimate,
    find_topic, process,
};
use serde::Serialize;
use serde_json::Value;

use crate::RecordError;
use crate::compare::{Comparison, FieldDiff};
use crate::read::Recording;
use crate::schema::validate;

pub use render::render;

/// Fields set by the publisher, not the library.
const PUBLISHER_FIELDS: [&str; 2] = ["header.stamp_ns", "header.seq"];

/// One replayed process.
pub struct Replayer {
    /// The process (a name of the process table).
    pub process: &'static str,
    /// The library entry point fed.
    pub library: &'static str,
    replay: fn(&Replayer, &Config, &Streams) -> Result<ProcessReport, RecordError>,
}

/// The replayed processes, in the report's order.
pub const REPLAYERS: [Replayer; 3] = [
    Replayer {
        process: process::ESTIMATOR,
        library: "porter_estimator::Estimator::update",
        replay: estimator::replay,
    },
    Replayer {
        process: process::MPC,
        library: "porter_mpc::node::ReferenceGenerator::step",
        replay: mpc::replay,
    },
    Replayer {
        process: process::CONTROL,
        library: "porter_control::Controller::step",
        replay: control::replay,
    },
];

/// The recording's topics the replayers read, decoded once.
pub(crate) struct Streams<'a> {
    pub(crate) frames: Stream<'a, SensorFrame>,
    pub(crate) estimates: Stream<'a, StateEstimate>,
    pub(crate) references: Stream<'a, MpcReference>,
    pub(crate) motions: Stream<'a, MotionCommand>,
    pub(crate) safety: Stream<'a, SafetyState>,
    pub(crate) commands: Stream<'a, ActuatorCommand>,
}

/// What the replay found. `processes` holds estimator, mpc, control in that order.
#[derive(Debug, Clone, Serialize)]
pub struct ReplayReport {
    pub recording: RecordingReport,
    pub processes: Vec<ProcessReport>,
}

impl ReplayReport {
    /// The report of one process (`estimator`, `mpc`, `control`).
    pub fn process(&self, name: &str) -> Option<&ProcessReport> {
        self.processes.iter().find(|p| p.process == name)
    }
}

/// The recording itself.
#[derive(Debug, Clone, Serialize)]
pub struct RecordingReport {
    pub path: String,
    pub file_bytes: u64,
    /// Recorder start to stop [s] (its metadata), else the span of the messages.
    pub duration_s: f64,
    /// `file_bytes` per minute of `duration_s`.
    pub bytes_per_minute: f64,
    pub messages: u64,
    /// Uncompressed JSON of all messages, bytes.
    pub json_bytes: u64,
    /// Samples the recorder missed (its summary), all channels.
    pub missed: Option<u64>,
    pub porter_version: Option<String>,
    pub config_path: Option<String>,
    /// Where the configuration the cores were built from came from.
    pub config_source: String,
    pub channels: Vec<ChannelReport>,
}

/// One channel of the recording.
#[derive(Debug, Clone, Serialize)]
pub struct ChannelReport {
    pub topic: String,
    pub payload_type: String,
    pub messages: u64,
    /// First to last `log_time` [s].
    pub span_s: f64,
    /// (messages − 1) / span [Hz] (0 with fewer than two).
    pub rate_hz: f64,
    /// The registry's rate at the recorded configuration [Hz] (None: on demand).
    pub nominal_rate_hz: Option<f64>,
    /// Samples missed by the recorder, from its summary.
    pub missed: Option<u64>,
    /// The same, counted here from the recorded sequence numbers (jumps of `sequence`).
    pub sequence_gaps: u64,
    /// Times `log_time` went backwards on this channel.
    pub log_time_reversals: u64,
    /// Messages whose `publish_time` is not their `log_time`.
    pub publish_time_mismatches: u64,
    /// Messages that are not JSON or do not match the channel's schema.
    pub schema_mismatches: u64,
    pub first_schema_mismatch: Option<String>,
}

/// One process's replay.
#[derive(Debug, Clone, Serialize)]
pub struct ProcessReport {
    pub process: &'static str,
    /// The library entry point fed.
    pub library: &'static str,
    /// The topics it reads and publishes (the process table, `porter_topics::PROCESSES`).
    pub inputs: Vec<&'static str>,
    pub outputs: Vec<&'static str>,
    /// Outputs of the process in the recording.
    pub recorded: u64,
    /// Outputs replayed and compared.
    pub compared: u64,
    /// Of those, bit-identical in every compared field.
    pub identical: u64,
    /// Neither.
    pub differing: u64,
    /// Outputs not replayed: an input they were computed from is not in the recording (or
    /// control's disabled steps before its first command, which it never published).
    pub not_replayed: u64,
    /// Runs of the process (a restart begins a new one).
    pub runs: Vec<RunReport>,
    /// The first output that differed.
    pub first_difference: Option<Difference>,
    /// Every compared field: how often it differed, and by how much at most.
    pub fields: Vec<FieldDiff>,
    /// Fields not compared, and why.
    pub excluded_fields: Vec<&'static str>,
    /// What this recording showed (missing inputs, runs started before the recording, ...).
    pub notes: Vec<String>,
    /// The known sources of non-determinism of this replay.
    pub nondeterminism: Vec<&'static str>,
    /// `header.seq` of the last output counted ([`ProcessReport::begin_output`]).
    #[serde(skip)]
    last_seq: u64,
}

impl ProcessReport {
    pub(crate) fn new(r: &Replayer) -> Self {
        let spec = porter_topics::find_process(r.process);
        let inputs = match spec.map(|p| p.reads) {
            Some(porter_topics::Reads::Topics(t)) => t.iter().map(|t| t.name).collect(),
            _ => Vec::new(),
        };
        let outputs = spec.map_or_else(Vec::new, |p| p.publishes().map(|t| t.name).collect());
        Self {
            process: r.process,
            library: r.library,
            inputs,
            outputs,
            recorded: 0,
            compared: 0,
            identical: 0,
            differing: 0,
            not_replayed: 0,
            runs: Vec::new(),
            first_difference: None,
            fields: Vec::new(),
            excluded_fields: Vec::new(),
            notes: Vec::new(),
            nondeterminism: Vec::new(),
            last_seq: 0,
        }
    }

    /// The largest difference of a field (None: never differed numerically or not compared).
    pub fn max_abs_diff(&self, field: &str) -> Option<f64> {
        self.fields
            .iter()
            .find(|f| f.field == field)
            .and_then(|f| f.max_abs_diff)
    }

    /// Counts an output with this `header.seq` into its run: `true` when it begins one (the
    /// first output, or a restart of the publisher: its seq did not increase).
    pub(crate) fn begin_output(&mut self, seq: u64) -> bool {
        let new_run = self.runs.is_empty() || seq <= self.last_seq;
        if new_run {
            self.runs.push(RunReport {
                first_seq: seq,
                outputs: 0,
                started_before_recording: seq != 1,
            });
        }
        self.last_seq = seq;
        if let Some(run) = self.runs.last_mut() {
            run.outputs += 1;
        }
        new_run
    }

    /// Compares a replayed output with the recorded one (`index` among the outputs, stamped
    /// `stamp_ns`), the `exclude`d fields left out.
    pub(crate) fn judge(
        &mut self,
        cmp: &mut Comparison,
        replayed: &Value,
        recorded: &Value,
        exclude: &[&str],
        (index, stamp_ns): (usize, u64),
    ) {
        self.compared += 1;
        let diff = cmp.add(replayed, recorded, exclude);
        if diff.is_empty() {
            self.identical += 1;
        } else {
            self.differing += 1;
            self.note_difference(index, stamp_ns, diff);
        }
    }

    fn note_difference(&mut self, index: usize, stamp_ns: u64, fields: Vec<String>) {
        if self.first_difference.is_none() {
            self.first_difference = Some(Difference {
                index,
                stamp_ns,
                fields,
            });
        }
    }
}

/// One run of a process: from its first recorded output to a restart or the end.
#[derive(Debug, Clone, Serialize)]
pub struct RunReport {
    /// `header.seq` of its first recorded output (1: the process's first).
    pub first_seq: u64,
    pub outputs: u64,
    /// The process ran before the recording started: its state at the first recorded input
    /// is unknown, so outputs may differ until it has forgotten it.
    pub started_before_recording: bool,
}

/// Where a replay first differed.
#[derive(Debug, Clone, Serialize)]
pub struct Difference {
    /// Index of the output among the process's recorded outputs.
    pub index: usize,
    /// Its `header.stamp_ns`.
    pub stamp_ns: u64,
    pub fields: Vec<String>,
}

/// A topic's samples, typed and as recorded (their JSON, parsed when compared), in file order.
pub(crate) struct Stream<'a, T> {
    pub(crate) typed: Vec<T>,
    raw: Vec<&'a [u8]>,
}

impl<T> Stream<'_, T> {
    /// The recorded sample `i` as a JSON value (it decoded as `T`, so it parses).
    pub(crate) fn json(&self, i: usize) -> Value {
        serde_json::from_slice(self.raw[i]).unwrap_or(Value::Null)
    }
}

fn stream<'a, T: porter_topics::Payload>(
    rec: &'a Recording,
    topic: porter_topics::Topic<T>,
) -> Result<Stream<'a, T>, RecordError> {
    let typed = rec.decode(topic)?;
    let raw = rec
        .messages_on(topic.name())
        .map(|m| m.data.as_slice())
        .collect();
    Ok(Stream { typed, raw })
}

/// Replays `rec` with the configuration it was recorded with, or `config` when given.
pub fn replay(rec: &Recording, config: Option<&Config>) -> Result<ReplayReport, RecordError> {
    let (cfg, config_source) = match config {
        Some(c) => (c.clone(), "given on the command line".to_owned()),
        None => (
            rec.config()?,
            "recorded in the file (porter.recording)".to_owned(),
        ),
    };
    let streams = Streams {
        frames: stream(rec, SENSOR_FRAME)?,
        estimates: stream(rec, STATE_ESTIMATE)?,
        references: stream(rec, MPC_REFERENCE)?,
        motions: stream(rec, MOTION_COMMAND)?,
        safety: stream(rec, SAFETY_STATE)?,
        commands: stream(rec, ACTUATOR_COMMAND)?,
    };
    let processes = REPLAYERS
        .iter()
        .map(|r| (r.replay)(r, &cfg, &streams))
        .collect::<Result<Vec<_>, _>>()?;
    Ok(ReplayReport {
        recording: recording_report(rec, &cfg, config_source),
        processes,
    })
}

fn recording_report(rec: &Recording, cfg: &Config, config_source: String) -> RecordingReport {
    let rates = Rates::new(cfg.can.control_rate_hz, cfg.mpc.ts());
    let mut channels = Vec::with_capacity(rec.channels.len());
    for (ch, c) in rec.channels.iter().enumerate() {
        let msgs: Vec<_> = rec.messages.iter().filter(|m| m.channel == ch).collect();
        let mut r = ChannelReport {
            topic: c.topic.clone(),
            payload_type: c.schema_name.clone(),
            messages: msgs.len() as u64,
            span_s: 0.0,
            rate_hz: 0.0,
            nominal_rate_hz: find_topic(&c.topic).and_then(|t| t.rate_hz(&rates)),
            missed: rec.summary.as_ref().and_then(|s| {
                s.channels
                    .iter()
                    .find(|x| x.topic == c.topic)
                    .map(|x| x.missed)
            }),
            sequence_gaps: 0,
            log_time_reversals: 0,
            publish_time_mismatches: 0,
            schema_mismatches: 0,
            first_schema_mismatch: None,
        };
        for (i, m) in msgs.iter().enumerate() {
            if m.publish_time != m.log_time {
                r.publish_time_mismatches += 1;
            }
            if i > 0 {
                let p = msgs[i - 1];
                if m.log_time < p.log_time {
                    r.log_time_reversals += 1;
                }
                // `sequence` is the low 32 bits of header.seq: a jump forward is a gap.
                let step = m.sequence.wrapping_sub(p.sequence);
                if step > 1 && step < u32::MAX / 2 {
                    r.sequence_gaps += u64::from(step - 1);
                }
            }
            let checked = match (&c.schema, serde_json::from_slice::<Value>(&m.data)) {
                (Some(schema), Ok(v)) => validate(schema, &v),
                (None, _) => Err("the channel has no JSON schema".to_owned()),
                (_, Err(e)) => Err(format!("not JSON: {e}")),
            };
            if let Err(e) = checked {
                r.schema_mismatches += 1;
                r.first_schema_mismatch.get_or_insert(e);
            }
        }
        if let (Some(first), Some(last)) = (msgs.first(), msgs.last()) {
            r.span_s = last.log_time.saturating_sub(first.log_time) as f64 * 1e-9;
            if msgs.len() > 1 && r.span_s > 0.0 {
                r.rate_hz = (msgs.len() - 1) as f64 / r.span_s;
            }
        }
        channels.push(r);
    }
    let started = rec
        .info
        .get("started_monotonic_ns")
        .and_then(|s| s.parse::<u64>().ok());
    let ended = rec.summary.as_ref().map(|s| s.ended_monotonic_ns);
    let duration_s = match (started, ended) {
        (Some(a), Some(b)) if b > a => (b - a) as f64 * 1e-9,
        _ => {
            let (lo, hi) = rec.time_range();
            hi.saturating_sub(lo) as f64 * 1e-9
        }
    };
    RecordingReport {
        path: rec.path.display().to_string(),
        file_bytes: rec.file_bytes,
        duration_s,
        bytes_per_minute: if duration_s > 0.0 {
            rec.file_bytes as f64 * 60.0 / duration_s
        } else {
            0.0
        },
        messages: rec.messages.len() as u64,
        json_bytes: rec.messages.iter().map(|m| m.data.len() as u64).sum(),
        missed: rec.summary.as_ref().map(|s| s.missed),
        porter_version: rec.info.get("porter_version").cloned(),
        config_path: rec.info.get("config_path").cloned(),
        config_source,
        channels,
    }
}

/// The index of the last element whose stamp is ≤ `t` (slices in stamp order).
pub(crate) fn last_at_or_before<T>(xs: &[T], t: u64, stamp: impl Fn(&T) -> u64) -> Option<usize> {
    xs.partition_point(|x| stamp(x) <= t).checked_sub(1)
}
