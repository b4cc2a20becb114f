//! Process replay (openpilot's `process_replay`): the recorded inputs of the estimator, the MPC
//! and control fed through their libraries offline, with the recorded stamps as the time
//! input, and the outputs compared field by field with what the live processes published.
//!
//! - **estimator** ([`porter_estimator::Estimator::update`]): for each recorded estimate, the
//!   sensor frame it was computed from (its `sensor_seq` and `sensor_stamp_ns` name the frame),
//!   in order — so frames the live estimator never got (its buffer overflowed) are skipped as
//!   they were. A run starts with a fresh estimator at the estimator's first estimate (seq 1):
//!   its first frame initialises the filters (the `Start` reset), so from there the replay is a
//!   pure function of the frame sequence and must be bit-identical. A run whose first recorded
//!   estimate has seq > 1 began before the recording: the filter state is unknown.
//! - **mpc** ([`porter_mpc::node::ReferenceGenerator`]): each recorded reference names every
//!   input of its step: the motion command in force (`motion_seq`) and when the MPC received it
//!   (`motion_rx_ns`), the estimate it planned from (`estimate_seq`; 0 = none usable), the
//!   sample time (`sample_ns`) and the step's duration (`step_time_ns`). The replay hands
//!   exactly those over, then `step(sample_ns)` and `on_published(sample_ns + step_time_ns)`:
//!   bit-identical, or a bug.
//! - **control** ([`porter_control::Controller`]): for each recorded command, the estimate it
//!   answers (`sensor_seq`, `sensor_stamp_ns`) at the command's stamp, after the references,
//!   motion commands and safety states stamped before it. The order in which the live
//!   WaitSet handed those over is not recorded: besides the stamp order, the replay tries
//!   holding back each input topic's pending samples (all of them, or all but the last) on
//!   copies of the controller and keeps every hypothesis that reproduces the commands bit for
//!   bit (a small beam search).
//!
//! The recording's messages stay in memory (their JSON, ~50 MB per minute at the shipped
//! rates); the typed inputs are decoded once, the recorded outputs parsed one at a time.
//!
//! `header.stamp_ns` and `header.seq` of every output are the publisher's (set by
//! `Publisher::publish`), not the library's: they are not compared.

use std::collections::HashMap;

use porter_config::Config;
use porter_control::Controller;
use porter_estimator::Estimator;
use porter_mpc::node::ReferenceGenerator;
use porter_topics::{
    ACTUATOR_COMMAND, ActuatorCommand, Generator, MOTION_COMMAND, MPC_REFERENCE, MotionCommand,
    MpcReference, Rates, SAFETY_STATE, SENSOR_FRAME, STATE_ESTIMATE, SafetyState, SensorFrame,
    StateEstimate, find_topic,
};
use serde::Serialize;
use serde_json::Value;

use crate::RecordError;
use crate::compare::{Comparison, FieldDiff, identical, to_value};
use crate::read::Recording;
use crate::schema::validate;

/// Fields set by the publisher, not the library.
const PUBLISHER_FIELDS: [&str; 2] = ["header.stamp_ns", "header.seq"];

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
    /// Outputs of the process in the recording.
    pub recorded: u64,
    /// Outputs replayed and compared.
    pub compared: u64,
    /// Of those, bit-identical in every compared field (in stamp order).
    pub identical: u64,
    /// Bit-identical once an input topic's samples were applied after the step (control).
    pub identical_after_reordering: u64,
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
}

impl ProcessReport {
    fn new(process: &'static str, library: &'static str) -> Self {
        Self {
            process,
            library,
            recorded: 0,
            compared: 0,
            identical: 0,
            identical_after_reordering: 0,
            differing: 0,
            not_replayed: 0,
            runs: Vec::new(),
            first_difference: None,
            fields: Vec::new(),
            excluded_fields: Vec::new(),
            notes: Vec::new(),
            nondeterminism: Vec::new(),
        }
    }

    /// The largest difference of a field (None: never differed numerically or not compared).
    pub fn max_abs_diff(&self, field: &str) -> Option<f64> {
        self.fields
            .iter()
            .find(|f| f.field == field)
            .and_then(|f| f.max_abs_diff)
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
struct Stream<'a, T> {
    typed: Vec<T>,
    raw: Vec<&'a [u8]>,
}

impl<T> Stream<'_, T> {
    /// The recorded sample `i` as a JSON value (it decoded as `T`, so it parses).
    fn json(&self, i: usize) -> Value {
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
    let frames = stream(rec, SENSOR_FRAME)?;
    let estimates = stream(rec, STATE_ESTIMATE)?;
    let references = stream(rec, MPC_REFERENCE)?;
    let motions = stream(rec, MOTION_COMMAND)?;
    let safety = stream(rec, SAFETY_STATE)?;
    let commands = stream(rec, ACTUATOR_COMMAND)?;
    let processes = vec![
        replay_estimator(&cfg, &frames, &estimates),
        replay_mpc(&cfg, &estimates.typed, &motions.typed, &references)?,
        replay_control(
            &cfg,
            &estimates.typed,
            &references.typed,
            &motions.typed,
            &safety.typed,
            &commands,
        ),
    ];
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

/// Splits a publisher's outputs into runs: a run starts at the first output and wherever
/// `header.seq` does not increase (the process restarted).
fn is_run_start(i: usize, seq: u64, prev_seq: u64) -> bool {
    i == 0 || seq <= prev_seq
}

fn replay_estimator(
    cfg: &Config,
    frames: &Stream<SensorFrame>,
    estimates: &Stream<StateEstimate>,
) -> ProcessReport {
    let mut rep = ProcessReport::new("estimator", "porter_estimator::Estimator::update");
    rep.excluded_fields = vec![
        "header.stamp_ns (the publish time; the library's is the frame's stamp)",
        "header.seq (the publisher's counter)",
    ];
    rep.nondeterminism = vec![
        "none within a run that starts in the recording: the estimator is a function of the \
         sequence of frames it got, its time their stamps (dt = the stamp difference rounded to \
         whole control periods)",
        "a run that started before the recording: the filter state at its first recorded frame \
         is unknown (the filters forget it with their time constants)",
        "a frame the live estimator used but the recorder missed: the replayed run lacks it",
    ];
    rep.recorded = estimates.typed.len() as u64;
    let by_key: HashMap<(u64, u64), usize> = frames
        .typed
        .iter()
        .enumerate()
        .map(|(i, f)| ((f.header.seq, f.header.stamp_ns), i))
        .collect();
    let mut cmp = Comparison::default();
    let mut est: Option<Estimator> = None;
    let mut prev_seq = 0;
    for (i, e) in estimates.typed.iter().enumerate() {
        if is_run_start(i, e.header.seq, prev_seq) {
            est = Some(Estimator::new(cfg));
            rep.runs.push(RunReport {
                first_seq: e.header.seq,
                outputs: 0,
                started_before_recording: e.header.seq != 1,
            });
        }
        prev_seq = e.header.seq;
        if let Some(run) = rep.runs.last_mut() {
            run.outputs += 1;
        }
        let Some(estimator) = est.as_mut() else {
            continue;
        };
        let Some(&fi) = by_key.get(&(e.sensor_seq, e.sensor_stamp_ns)) else {
            rep.not_replayed += 1;
            continue;
        };
        let out = estimator.update(&frames.typed[fi]);
        rep.compared += 1;
        let diff = cmp.add(&to_value(&out), &estimates.json(i), &PUBLISHER_FIELDS);
        if diff.is_empty() {
            rep.identical += 1;
        } else {
            rep.differing += 1;
            rep.note_difference(i, e.header.stamp_ns, diff);
        }
    }
    if rep.not_replayed > 0 {
        rep.notes.push(format!(
            "{} estimates were computed from sensor frames the recorder missed",
            rep.not_replayed
        ));
    }
    for r in rep.runs.iter().filter(|r| r.started_before_recording) {
        rep.notes.push(format!(
            "a run began before the recording (first recorded estimate seq {})",
            r.first_seq
        ));
    }
    rep.fields = cmp.fields().to_vec();
    rep
}

/// The index of the last element whose stamp is ≤ `t` (slices in stamp order).
fn last_at_or_before<T>(xs: &[T], t: u64, stamp: impl Fn(&T) -> u64) -> Option<usize> {
    xs.partition_point(|x| stamp(x) <= t).checked_sub(1)
}

/// Hypotheses about the inputs kept at once (each a copy of the library's state).
const MAX_BRANCHES: usize = 32;

fn replay_mpc(
    cfg: &Config,
    estimates: &[StateEstimate],
    motions: &[MotionCommand],
    refs: &Stream<MpcReference>,
) -> Result<ProcessReport, RecordError> {
    let mut rep = ProcessReport::new("mpc", "porter_mpc::node::ReferenceGenerator::step");
    rep.excluded_fields = vec![
        "header.stamp_ns (the publish time)",
        "header.seq (the publisher's counter)",
        "step_time_ns (the step's wall time: an input of the replay, taken from the recording)",
    ];
    rep.nondeterminism = vec![
        "none known: each reference names every input of its step (estimate_seq, motion_seq \
         and motion_rx_ns, sample_ns, step_time_ns), and the solver is deterministic \
         (clarabel, no time limit, no warm start: a slow solve changes only step_time_ns). A \
         difference is a bug, or an input the recorder missed (not_replayed)",
    ];
    rep.recorded = refs.typed.len() as u64;
    let mut exclude: Vec<&str> = PUBLISHER_FIELDS.to_vec();
    exclude.push("step_time_ns");
    let build_err = |e: porter_mpc::MpcError| RecordError::Config {
        path: "the recorded configuration".into(),
        reason: format!("building the MPC: {e}"),
    };
    // The sample with `seq` among those stamped up to `t` (seq restarts with a publisher: the
    // latest such one is it).
    fn find<T>(
        xs: &[T],
        t: u64,
        seq: u64,
        header: impl Fn(&T) -> &porter_topics::Header,
    ) -> Option<usize> {
        let last = last_at_or_before(xs, t, |x| header(x).stamp_ns)?;
        (0..=last)
            .rev()
            .take(4096)
            .find(|&k| header(&xs[k]).seq == seq)
    }
    let mut cmp = Comparison::default();
    let mut generator: Option<ReferenceGenerator> = None;
    // The motion command (seq, arrival) handed to the generator last.
    let mut motion_applied = (0u64, 0u64);
    let mut prev_seq = 0;
    let (mut missing_estimate, mut missing_motion) = (0u64, 0u64);
    for (i, r) in refs.typed.iter().enumerate() {
        if is_run_start(i, r.header.seq, prev_seq) {
            let kind = r.generator().unwrap_or(Generator::Mpc);
            generator = Some(ReferenceGenerator::new(cfg, kind).map_err(build_err)?);
            motion_applied = (0, 0);
            rep.runs.push(RunReport {
                first_seq: r.header.seq,
                outputs: 0,
                started_before_recording: r.header.seq != 1,
            });
        }
        prev_seq = r.header.seq;
        if let Some(run) = rep.runs.last_mut() {
            run.outputs += 1;
        }
        let g = generator.as_mut().expect("a run has begun");
        let mut complete = true;
        if r.motion_seq != 0 && (r.motion_seq, r.motion_rx_ns) != motion_applied {
            // Among those stamped up to the sample time, not the arrival: the shell reads the
            // clock for the arrival just before it takes the command, which may be stamped a
            // few µs after that (published in between); the sample time is read after.
            match find(motions, r.sample_ns, r.motion_seq, |m| &m.header) {
                Some(k) => g.on_motion(r.motion_rx_ns, &motions[k]),
                None => {
                    missing_motion += 1;
                    complete = false;
                }
            }
            motion_applied = (r.motion_seq, r.motion_rx_ns);
        }
        // The estimate the step planned from, or (estimate_seq 0) one it cannot use: why the
        // live step had none (stale, not valid, not delivered yet) does not change the step.
        match r.estimate_seq {
            0 => g.on_estimate(&StateEstimate::default()),
            seq => match find(estimates, r.sample_ns, seq, |e| &e.header) {
                Some(k) => g.on_estimate(&estimates[k]),
                None => {
                    missing_estimate += 1;
                    complete = false;
                    g.on_estimate(&StateEstimate::default());
                }
            },
        }
        let mut out = g.step(r.sample_ns);
        out.step_time_ns = r.step_time_ns;
        g.on_published(r.sample_ns.saturating_add(r.step_time_ns));
        if !complete {
            rep.not_replayed += 1;
            continue;
        }
        rep.compared += 1;
        let diff = cmp.add(&to_value(&out), &refs.json(i), &exclude);
        if diff.is_empty() {
            rep.identical += 1;
        } else {
            rep.differing += 1;
            rep.note_difference(i, r.header.stamp_ns, diff);
        }
    }
    if missing_estimate + missing_motion > 0 {
        rep.notes.push(format!(
            "{missing_estimate} steps used an estimate and {missing_motion} a motion command \
             that is not in the recording (stepped without it, not compared; the generator's \
             state may differ after them)"
        ));
    }
    for r in rep.runs.iter().filter(|r| r.started_before_recording) {
        rep.notes.push(format!(
            "a run began before the recording (first recorded reference seq {}): the MPC's \
             state (u[k-1], its roll-model state, its last plan) is unknown",
            r.first_seq
        ));
    }
    rep.fields = cmp.fields().to_vec();
    Ok(rep)
}

/// The inputs control drains on notifications, in stamp order.
struct Inputs<'a> {
    references: &'a [MpcReference],
    motions: &'a [MotionCommand],
    safety: &'a [SafetyState],
}

/// How many of a topic's pending samples a variant applies before the step.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Take {
    All,
    AllButLast,
    None,
}

impl Take {
    fn count(self, pending: usize) -> usize {
        match self {
            Take::All => pending,
            Take::AllButLast => pending.saturating_sub(1),
            Take::None => 0,
        }
    }
}

impl Inputs<'_> {
    /// Samples of each topic stamped ≤ `t` from `next` on.
    fn pending(&self, next: [usize; 3], t: u64) -> [usize; 3] {
        [
            self.references[next[0]..].partition_point(|r| r.header.stamp_ns <= t),
            self.motions[next[1]..].partition_point(|m| m.header.stamp_ns <= t),
            self.safety[next[2]..].partition_point(|s| s.header.stamp_ns <= t),
        ]
    }

    /// Per topic: whether holding its pending samples back could change anything. Not when
    /// each of them says what the last one applied says (a safety state repeating the level,
    /// a motion command repeating the set-points): then they are applied (their stamps keep
    /// the staleness as it was) without a hypothesis of their own.
    fn branching(&self, next: [usize; 3], pending: [usize; 3]) -> [bool; 3] {
        fn differs<T>(xs: &[T], next: usize, n: usize, key: impl Fn(&T) -> [u64; 3]) -> bool {
            match next.checked_sub(1) {
                Some(last) => xs[next..next + n].iter().any(|x| key(x) != key(&xs[last])),
                None => n > 0,
            }
        }
        [
            differs(self.references, next[0], pending[0], |r| {
                [
                    u64::from(r.header.valid),
                    r.theta_ref.to_bits(),
                    r.omega_ref.to_bits(),
                ]
            }),
            differs(self.motions, next[1], pending[1], |m| {
                [
                    u64::from(m.header.valid),
                    m.v_ref.to_bits(),
                    m.omega_refc.to_bits(),
                ]
            }),
            differs(self.safety, next[2], pending[2], |s| {
                [
                    u64::from(s.effective_level().code()),
                    u64::from(s.reset_count),
                    u64::from(s.header.valid),
                ]
            }),
        ]
    }

    /// Applies `counts[i]` samples of each topic from `next` on; control stamps a safety state
    /// with its arrival, taken as max(its stamp, the previous step's time).
    fn apply(&self, c: &mut Controller, next: [usize; 3], counts: [usize; 3], prev_step_ns: u64) {
        for r in &self.references[next[0]..next[0] + counts[0]] {
            c.on_reference(r.header.stamp_ns, r);
        }
        for m in &self.motions[next[1]..next[1] + counts[1]] {
            c.on_motion(m.header.stamp_ns, m);
        }
        for s in &self.safety[next[2]..next[2] + counts[2]] {
            c.on_safety(s.header.stamp_ns.max(prev_step_ns), s);
        }
    }
}

/// One hypothesis of the control replay.
#[derive(Clone)]
struct ControlBranch {
    controller: Controller,
    next: [usize; 3],
    deferrals: u32,
}

impl ControlBranch {
    fn same_state(&self, other: &ControlBranch) -> bool {
        self.next == other.next
            && self.controller.terms() == other.controller.terms()
            && self.controller.source() == other.controller.source()
            && self.controller.fault_reset_request() == other.controller.fault_reset_request()
    }
}

fn replay_control(
    cfg: &Config,
    estimates: &[StateEstimate],
    references: &[MpcReference],
    motions: &[MotionCommand],
    safety: &[SafetyState],
    commands: &Stream<ActuatorCommand>,
) -> ProcessReport {
    let mut rep = ProcessReport::new("control", "porter_control::Controller::step");
    rep.excluded_fields = vec![
        "header.stamp_ns (the publish time)",
        "header.seq (the publisher's counter)",
    ];
    rep.nondeterminism = vec![
        "the order in which the WaitSet handed control an estimate and a reference, motion \
         command or safety state stamped just before it (or during a stall; the motion layer \
         also stamps before it publishes) is not recorded: the replay applies them in stamp \
         order, tries holding back each topic's pending samples (all, or all but the last) on \
         copies of the controller, keeps every hypothesis that reproduces the command bit for \
         bit (up to 32; identical_after_reordering when only a held-back one does) and drops \
         the others. A hypothesis can reproduce a command and still be wrong (a torque at its \
         limit, a speed set-point saturated): a later command then tells them apart",
        "the arrival time control stamps a safety state with is not recorded: max(its stamp, \
         the previous step) is used (it matters at the safety state's staleness limit only)",
        "the step's time is the command's stamp (later than the live one by the publish call): \
         an input exactly at its age limit could flip",
        "estimates before the first command are not replayed: control publishes nothing until \
         its first enabled command (Controller::step, which the replay steps too), and a \
         disabled step leaves no state behind",
    ];
    rep.recorded = commands.typed.len() as u64;
    let by_key: HashMap<(u64, u64), usize> = estimates
        .iter()
        .enumerate()
        .map(|(i, e)| ((e.sensor_seq, e.sensor_stamp_ns), i))
        .collect();
    let inputs = Inputs {
        references,
        motions,
        safety,
    };
    let takes = [Take::All, Take::AllButLast, Take::None];
    let mut cmp = Comparison::default();
    let mut branches: Vec<ControlBranch> = Vec::new();
    let mut prev_seq = 0;
    let mut prev_sensor_seq = None;
    let mut prev_step_ns = 0u64;
    for (i, c) in commands.typed.iter().enumerate() {
        let recorded = &commands.json(i);
        if is_run_start(i, c.header.seq, prev_seq) {
            let next = branches.first().map_or([0; 3], |b| b.next);
            branches = vec![ControlBranch {
                controller: Controller::new(cfg),
                next,
                deferrals: 0,
            }];
            rep.runs.push(RunReport {
                first_seq: c.header.seq,
                outputs: 0,
                started_before_recording: c.header.seq != 1,
            });
            prev_sensor_seq = None;
        }
        prev_seq = c.header.seq;
        if let Some(run) = rep.runs.last_mut() {
            run.outputs += 1;
        }
        let t = c.header.stamp_ns;
        // The last command of a run may be control's shutdown command (disabled, tagged with
        // the last estimate it saw).
        let last_of_run = commands
            .typed
            .get(i + 1)
            .is_none_or(|n| n.header.seq <= c.header.seq);
        let shutdown = last_of_run && c.enable == 0 && prev_sensor_seq == Some(c.sensor_seq);
        let estimate = by_key
            .get(&(c.sensor_seq, c.sensor_stamp_ns))
            .map(|&k| &estimates[k]);
        prev_sensor_seq = Some(c.sensor_seq);
        if estimate.is_none() && !shutdown {
            rep.not_replayed += 1;
            prev_step_ns = t;
            continue;
        }
        let mut next: Vec<ControlBranch> = Vec::new();
        let mut in_order = false;
        let mut fallback: Option<(ControlBranch, Value)> = None;
        for (bi, b) in branches.iter().enumerate() {
            let pending = inputs.pending(b.next, t);
            let branching = inputs.branching(b.next, pending);
            let take = |k: usize, t: Take| {
                if branching[k] {
                    t.count(pending[k])
                } else {
                    pending[k]
                }
            };
            // Stamp order first, then every other distinct way of holding samples back.
            let mut candidates = vec![pending];
            for a in takes {
                for m in takes {
                    for s in takes {
                        let counts = [take(0, a), take(1, m), take(2, s)];
                        if !candidates.contains(&counts) {
                            candidates.push(counts);
                        }
                    }
                }
            }
            for (ci, counts) in candidates.into_iter().enumerate() {
                let mut trial = b.clone();
                inputs.apply(&mut trial.controller, b.next, counts, prev_step_ns);
                for (n, k) in trial.next.iter_mut().zip(counts) {
                    *n += k;
                }
                trial.deferrals += u32::from(ci > 0);
                // As the process steps (silent until its first enabled command: a hypothesis
                // that stays silent gives null, which reproduces no recorded command).
                let out = match estimate {
                    Some(e) if !shutdown => trial.controller.step(t, e),
                    _ => Some(trial.controller.final_command()),
                };
                let out = to_value(&out);
                if identical(&out, recorded, &PUBLISHER_FIELDS) {
                    in_order |= ci == 0;
                    if !next.iter().any(|n| n.same_state(&trial)) {
                        next.push(trial);
                    }
                } else if bi == 0 && ci == 0 {
                    fallback = Some((trial, out));
                }
            }
        }
        prev_step_ns = t;
        rep.compared += 1;
        if next.is_empty() {
            let Some((b, out)) = fallback else { continue };
            let diff = cmp.add(&out, recorded, &PUBLISHER_FIELDS);
            rep.differing += 1;
            rep.note_difference(i, t, diff);
            branches = vec![b];
        } else {
            next.sort_by_key(|b| b.deferrals);
            next.truncate(MAX_BRANCHES);
            cmp.add(recorded, recorded, &PUBLISHER_FIELDS);
            if in_order {
                rep.identical += 1;
            } else {
                rep.identical_after_reordering += 1;
            }
            branches = next;
        }
    }
    if rep.not_replayed > 0 {
        rep.notes.push(format!(
            "{} commands answer estimates the recorder missed",
            rep.not_replayed
        ));
    }
    for r in rep.runs.iter().filter(|r| r.started_before_recording) {
        rep.notes.push(format!(
            "a run began before the recording (first recorded command seq {}): its integrators \
             and roll reference model are unknown",
            r.first_seq
        ));
    }
    rep.fields = cmp.fields().to_vec();
    rep
}

/// The report as text: the recording's channels, then per process the counts, the fields that
/// differed, and the known sources of non-determinism.
pub fn render(r: &ReplayReport) -> String {
    use std::fmt::Write as _;
    let mut s = String::new();
    let rec = &r.recording;
    let _ = writeln!(
        s,
        "recording {}: {:.1} s, {} messages, {} bytes ({:.0} bytes/min; {} bytes of JSON), missed {}",
        rec.path,
        rec.duration_s,
        rec.messages,
        rec.file_bytes,
        rec.bytes_per_minute,
        rec.json_bytes,
        rec.missed
            .map_or_else(|| "unknown".to_owned(), |m| m.to_string()),
    );
    let _ = writeln!(
        s,
        "  porter {}, configuration {} ({})",
        rec.porter_version.as_deref().unwrap_or("?"),
        rec.config_path.as_deref().unwrap_or("?"),
        rec.config_source
    );
    let _ = writeln!(
        s,
        "  {:<30} {:>8} {:>9} {:>9} {:>7} {:>6} {:>9} {:>7}",
        "topic", "messages", "rate Hz", "nominal", "missed", "gaps", "reversals", "schema"
    );
    for c in &rec.channels {
        let _ = writeln!(
            s,
            "  {:<30} {:>8} {:>9.1} {:>9} {:>7} {:>6} {:>9} {:>7}",
            c.topic,
            c.messages,
            c.rate_hz,
            c.nominal_rate_hz
                .map_or_else(|| "-".to_owned(), |h| format!("{h:.1}")),
            c.missed.map_or_else(|| "?".to_owned(), |m| m.to_string()),
            c.sequence_gaps,
            c.log_time_reversals,
            if c.schema_mismatches == 0 {
                "ok".to_owned()
            } else {
                format!("{} bad", c.schema_mismatches)
            },
        );
    }
    for p in &r.processes {
        let _ = writeln!(
            s,
            "\n{} ({}): {} of {} outputs compared, {} identical{}, {} differ, {} not replayed",
            p.process,
            p.library,
            p.compared,
            p.recorded,
            p.identical,
            if p.process == "estimator" {
                String::new()
            } else {
                format!(
                    " + {} identical after reordering inputs",
                    p.identical_after_reordering
                )
            },
            p.differing,
            p.not_replayed
        );
        for run in &p.runs {
            let _ = writeln!(
                s,
                "  run from seq {}: {} outputs{}",
                run.first_seq,
                run.outputs,
                if run.started_before_recording {
                    " (began before the recording)"
                } else {
                    ""
                }
            );
        }
        let differing: Vec<&FieldDiff> = p.fields.iter().filter(|f| f.differing > 0).collect();
        if differing.is_empty() {
            let _ = writeln!(s, "  every compared field ({}) identical", p.fields.len());
        } else {
            let _ = writeln!(
                s,
                "  {:<28} {:>9} {:>14}",
                "field", "differing", "max |diff|"
            );
            for f in differing {
                let _ = writeln!(
                    s,
                    "  {:<28} {:>9} {:>14}",
                    f.field,
                    f.differing,
                    f.max_abs_diff
                        .map_or_else(|| "n/a".to_owned(), |d| format!("{d:.3e}"))
                );
            }
        }
        if let Some(d) = &p.first_difference {
            let _ = writeln!(
                s,
                "  first difference: output {} (stamp {} ns): {}",
                d.index,
                d.stamp_ns,
                d.fields.join(", ")
            );
        }
        for n in &p.notes {
            let _ = writeln!(s, "  note: {n}");
        }
        let _ = writeln!(s, "  not compared: {}", p.excluded_fields.join("; "));
        for n in &p.nondeterminism {
            let _ = writeln!(s, "  non-determinism: {n}");
        }
    }
    s
}
