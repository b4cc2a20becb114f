//! The pure part: what was observed during the window ([`Observations`], fed sample by sample
//! with time as an input) and what the status shows ([`Snapshot`], built from it). No I/O and no
//! clock, so every number is testable from synthetic samples.
//!
//! Time: every age and rate is computed from the samples' `header.stamp_ns` (CLOCK_MONOTONIC,
//! the same clock in every process) against the `now_ns` and `window_start_ns` given in.

use std::any::Any;

use porter_topics::{
    BusCounters, DriveStatus, Header, MpcReference, NodeInfo, NodeLiveness, NodeRole, Payload,
    Rates, SafetyState, StateEstimate, TOPICS, TopicSpec, process,
};
use serde::Serialize;

const NS_PER_S: f64 = 1e9;

/// The bookkeeping of one topic over the window.
#[derive(Debug, Clone, PartialEq)]
pub struct TopicLog {
    /// The registry entry.
    pub spec: TopicSpec,
    window_start_ns: u64,
    /// Samples received (including a history sample published before the window).
    pub received: u64,
    /// Samples received whose stamp lies in the window.
    pub in_window: u64,
    /// Sequence gaps between consecutive in-window samples (lost to buffer overflow).
    pub missed: u64,
    prev_seq: Option<u64>,
    /// The header of the newest sample received.
    pub last: Option<Header>,
    /// Publishers connected at the end of the window.
    pub publishers: usize,
}

impl TopicLog {
    /// A topic observed from `window_start_ns` on.
    pub fn new(spec: TopicSpec, window_start_ns: u64) -> Self {
        Self {
            spec,
            window_start_ns,
            received: 0,
            in_window: 0,
            missed: 0,
            prev_seq: None,
            last: None,
            publishers: 0,
        }
    }

    /// The same topic observed from `window_start_ns` on, keeping only the newest sample's
    /// header (what a subscriber's history sample gives a fresh window).
    pub fn next_window(&self, window_start_ns: u64) -> Self {
        Self {
            last: self.last,
            ..Self::new(self.spec, window_start_ns)
        }
    }

    /// One received sample.
    pub fn note(&mut self, h: &Header) {
        self.received += 1;
        if h.stamp_ns >= self.window_start_ns {
            self.in_window += 1;
            if let Some(prev) = self.prev_seq
                && h.seq > prev + 1
            {
                self.missed += h.seq - prev - 1;
            }
            self.prev_seq = Some(h.seq);
        }
        self.last = Some(*h);
    }

    /// Measured rate over a window of `window_s`: samples stamped in the window plus the ones
    /// lost between them, per second.
    pub fn rate_hz(&self, window_s: f64) -> f64 {
        if window_s > 0.0 {
            (self.in_window + self.missed) as f64 / window_s
        } else {
            0.0
        }
    }
}

/// The MPC's references over the window.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct MpcLog {
    /// The newest reference.
    pub last: Option<MpcReference>,
    /// Largest `step_time_ns` of the references stamped in the window.
    pub max_step_time_ns: Option<u64>,
    /// References in the window whose solve was not usable (a fallback, or invalid input).
    pub unusable: u64,
}

/// Everything observed; the input of [`Snapshot::build`].
#[derive(Debug, Clone, PartialEq)]
pub struct Observations {
    /// The iceoryx2 root read.
    pub root: String,
    /// Nominal rates the registry's rates resolve to.
    pub rates: Rates,
    /// mpc.bounds q_y_max, m.
    pub q_y_max: f64,
    /// When sampling started / ended, ns (CLOCK_MONOTONIC).
    pub window_start_ns: u64,
    pub now_ns: u64,
    /// The nodes under the root at the end of the window.
    pub nodes: Vec<NodeInfo>,
    /// The id of the status tool's own node.
    pub own_node_id: Option<String>,
    /// One per registry topic, in registry order.
    pub topics: Vec<TopicLog>,
    /// The newest typed samples of the topics the safety section reads.
    pub estimate: Option<StateEstimate>,
    pub mpc: MpcLog,
    pub drive: Option<DriveStatus>,
    pub safety: Option<SafetyState>,
}

impl Observations {
    /// Empty observations starting at `window_start_ns`.
    pub fn new(root: &str, rates: Rates, q_y_max: f64, window_start_ns: u64) -> Self {
        Self {
            root: root.to_owned(),
            rates,
            q_y_max,
            window_start_ns,
            now_ns: window_start_ns,
            nodes: Vec::new(),
            own_node_id: None,
            topics: TOPICS
                .iter()
                .map(|s| TopicLog::new(*s, window_start_ns))
                .collect(),
            estimate: None,
            mpc: MpcLog::default(),
            drive: None,
            safety: None,
        }
    }

    /// The next window, from `window_start_ns` on: the counts start again at zero, the newest
    /// sample of every topic (its header, and the typed samples the safety values read) and the
    /// node list carry over, so ages keep growing while a topic is silent. `--watch` opens one
    /// at each refresh.
    pub fn next_window(&self, window_start_ns: u64) -> Self {
        Self {
            root: self.root.clone(),
            rates: self.rates,
            q_y_max: self.q_y_max,
            window_start_ns,
            now_ns: window_start_ns,
            nodes: self.nodes.clone(),
            own_node_id: self.own_node_id.clone(),
            topics: self
                .topics
                .iter()
                .map(|t| t.next_window(window_start_ns))
                .collect(),
            estimate: self.estimate,
            mpc: MpcLog {
                last: self.mpc.last,
                ..MpcLog::default()
            },
            drive: self.drive,
            safety: self.safety,
        }
    }

    /// One sample of the registry topic at `index` (registry order).
    pub fn note<T: Payload>(&mut self, index: usize, payload: &T) {
        let h = payload.header();
        if let Some(log) = self.topics.get_mut(index) {
            log.note(h);
        }
        let any = payload as &dyn Any;
        if let Some(e) = any.downcast_ref::<StateEstimate>() {
            self.estimate = Some(*e);
        } else if let Some(r) = any.downcast_ref::<MpcReference>() {
            if h.stamp_ns >= self.window_start_ns {
                let m = &mut self.mpc;
                m.max_step_time_ns = Some(m.max_step_time_ns.unwrap_or(0).max(r.step_time_ns));
                if r.fallback_used() || !r.status().is_some_and(|s| s.is_usable()) {
                    m.unusable += 1;
                }
            }
            self.mpc.last = Some(*r);
        } else if let Some(d) = any.downcast_ref::<DriveStatus>() {
            self.drive = Some(*d);
        } else if let Some(s) = any.downcast_ref::<SafetyState>() {
            self.safety = Some(*s);
        }
    }
}

/// A process as iceoryx2's node monitoring sees it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum ProcessState {
    /// A node of this name is alive.
    Alive,
    /// Only dead nodes of this name (killed; resources not yet cleaned up).
    Dead,
    /// Nodes of this name exist but cannot be read (another user, inconsistent).
    Unknown,
    /// No node of this name.
    Absent,
}

impl ProcessState {
    pub fn name(self) -> &'static str {
        match self {
            ProcessState::Alive => "alive",
            ProcessState::Dead => "dead",
            ProcessState::Unknown => "unknown",
            ProcessState::Absent => "absent",
        }
    }
}

/// One row of the process table.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ProcessRow {
    /// Node name (a porter process name, or another node found under the root).
    pub name: String,
    pub state: ProcessState,
    /// Pids of its alive nodes, then of its dead ones.
    pub pids: Vec<i32>,
    /// Nodes of this name that are alive / dead.
    pub alive_nodes: usize,
    pub dead_nodes: usize,
    /// A name of `porter_topics::process::ALL`.
    pub registered: bool,
    /// This status tool's own node is among them.
    pub this_tool: bool,
}

/// One row of the topic table.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TopicRow {
    pub name: &'static str,
    pub publisher: &'static str,
    /// Nominal rate under the configured rates (None: on demand).
    pub nominal_hz: Option<f64>,
    /// Measured rate over the window.
    pub measured_hz: f64,
    /// Samples stamped in the window, and the ones lost between them.
    pub samples: u64,
    pub missed: u64,
    /// Age of the newest sample at the end of the window, s (None: none received).
    pub age_s: Option<f64>,
    /// `header.valid` of the newest sample.
    pub valid: Option<bool>,
    /// The registry's staleness deadline, s (None: never stale).
    pub stale_after_s: Option<f64>,
    /// No sample, or the newest is older than `stale_after_s`.
    pub stale: bool,
    /// Publishers connected.
    pub publishers: usize,
}

/// The MPC's newest reference.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct MpcView {
    pub generator: String,
    pub solver_status: String,
    pub fallback: String,
    pub iterations: u32,
    /// Which QP the answer came from (working set, or the complete QP and why).
    pub solve_path: String,
    /// Working-set solves of the step.
    pub rounds: u8,
    /// The plan's excess over the q_y / τ bounds (> 0 only when no plan can hold them).
    pub q_y_excess: f64,
    pub tau_excess: f64,
    /// The plan's start after the sample (the computation delay it plans for), ns.
    pub plan_delay_ns: u64,
    pub step_time_last_ns: u64,
    /// Over the references stamped in the window.
    pub step_time_max_ns: Option<u64>,
    /// References in the window with a fallback or no usable solution.
    pub unusable_in_window: u64,
    pub theta_ref: f64,
    pub omega_ref: f64,
    pub omega_refc: f64,
    /// Predicted peak |q_y| over the horizon, m (None: not predicted).
    pub predicted_q_y_peak: Option<f64>,
    pub predicted_tau_peak: Option<f64>,
    pub estimate_seq: u64,
    pub valid: bool,
    /// Which bag the MPC plans with (nominal, robust, estimate) and its mass, kg; whether θ_ref
    /// carries the identification wiggle (docs/payload.md).
    pub payload_plan: String,
    pub planned_payload_mass: f64,
    /// The bag's lateral moment m d the MPC plans with, kg·m.
    pub planned_payload_moment: f64,
    pub excitation: bool,
}

/// The estimator's payload identification (docs/payload.md).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PayloadView {
    /// The bag's estimated mass and its standard deviation, kg.
    pub mass: f64,
    pub std: f64,
    /// Confident (`estimate_valid::PAYLOAD_MASS`): good to plan with.
    pub confident: bool,
    /// The identifier's `payload_status` (identifying, confident, held, implausible, diverging;
    /// unknown in a recording made before it existed).
    pub status: &'static str,
    /// Implausible or diverging: the watchdog goes DEGRADED on it.
    pub fault: bool,
    /// The bag's lateral moment m d and its standard deviation, kg·m; identified
    /// (`estimate_valid::PAYLOAD_MOMENT`).
    pub moment: f64,
    pub moment_std: f64,
    pub moment_identified: bool,
}

/// The watchdog's newest safety state.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SafetyView {
    pub level: String,
    /// Unknown or not-valid read as emergency.
    pub effective_level: String,
    /// The level before the last transition.
    pub previous_level: String,
    /// Time in the current level at the end of the window, s (None: `since_ns` not set, or
    /// ahead of this tool's clock).
    pub in_level_s: Option<f64>,
    pub reason: String,
    pub reason_text: String,
    pub reset_count: u32,
    pub valid: bool,
}

/// One CANopen node of the newest DriveStatus.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct DriveView {
    pub role: &'static str,
    pub node_id: u8,
    pub nmt: String,
    pub cia402: String,
    pub statusword: u16,
    pub last_emcy_code: u16,
    pub last_emcy_error_register: u8,
    pub emcy_count: u32,
    /// Time since the node's last heartbeat as canio reported it, s (None: never seen).
    pub heartbeat_age_s: Option<f64>,
    pub heartbeat_lost: bool,
}

/// canio's newest DriveStatus.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CanioView {
    pub phase: String,
    pub quick_stop_reason: String,
    pub bus_state: String,
    /// canio's bus-wide counters since it started.
    pub bus_counters: BusCounters,
    pub drives: Vec<DriveView>,
    pub valid: bool,
}

/// The safety-relevant values.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SafetyValues {
    /// mpc.bounds q_y_max, m.
    pub q_y_max: f64,
    /// q_y of the newest StateEstimate, m, and its `header.valid`.
    pub q_y: Option<f64>,
    pub estimate_valid: Option<bool>,
    /// q_y_max − |q_y|, m (negative: the ZMP is outside the bound).
    pub q_y_margin: Option<f64>,
    /// q_y_max − the MPC's predicted peak |q_y|, m.
    pub predicted_q_y_margin: Option<f64>,
    /// The newest StateEstimate's payload estimate.
    pub payload: Option<PayloadView>,
    pub mpc: Option<MpcView>,
    pub safety: Option<SafetyView>,
    pub canio: Option<CanioView>,
}

/// What porter-status prints (the table) or serialises (`--json`).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Snapshot {
    pub root: String,
    pub window_s: f64,
    pub processes: Vec<ProcessRow>,
    pub topics: Vec<TopicRow>,
    pub values: SafetyValues,
}

fn finite(x: f64) -> Option<f64> {
    x.is_finite().then_some(x)
}

fn code_name<E: core::fmt::Display>(e: Option<E>, code: u8) -> String {
    e.map_or_else(|| format!("code {code}"), |e| e.to_string())
}

impl Snapshot {
    /// The view of `obs`.
    pub fn build(obs: &Observations) -> Self {
        let window_s = obs.now_ns.saturating_sub(obs.window_start_ns) as f64 / NS_PER_S;
        Self {
            root: obs.root.clone(),
            window_s,
            processes: processes(&obs.nodes, obs.own_node_id.as_deref()),
            topics: obs
                .topics
                .iter()
                .map(|t| topic_row(t, &obs.rates, obs.now_ns, window_s))
                .collect(),
            values: values(obs),
        }
    }
}

fn topic_row(t: &TopicLog, rates: &Rates, now_ns: u64, window_s: f64) -> TopicRow {
    let stale_after_s = t.spec.stale_after(rates).map(|d| d.as_secs_f64());
    let age_s = t.last.map(|h| h.age_ns(now_ns) as f64 / NS_PER_S);
    let stale = match (stale_after_s, age_s) {
        (None, _) => false,
        (Some(_), None) => true,
        (Some(limit), Some(age)) => age > limit,
    };
    TopicRow {
        name: t.spec.name,
        publisher: t.spec.publisher,
        nominal_hz: t.spec.rate_hz(rates),
        measured_hz: t.rate_hz(window_s),
        samples: t.in_window,
        missed: t.missed,
        age_s,
        valid: t.last.map(|h| h.is_valid()),
        stale_after_s,
        stale,
        publishers: t.publishers,
    }
}

fn processes(nodes: &[NodeInfo], own: Option<&str>) -> Vec<ProcessRow> {
    let mut names: Vec<String> = process::ALL.iter().map(|s| (*s).to_owned()).collect();
    for n in nodes {
        let name = n.name.clone().unwrap_or_else(|| "?".to_owned());
        if !names.contains(&name) {
            names.push(name);
        }
    }
    names
        .into_iter()
        .map(|name| {
            let mine: Vec<&NodeInfo> = nodes
                .iter()
                .filter(|n| n.name.as_deref().unwrap_or("?") == name)
                .collect();
            let count = |l: NodeLiveness| mine.iter().filter(|n| n.liveness == l).count();
            let (alive, dead) = (count(NodeLiveness::Alive), count(NodeLiveness::Dead));
            let state = if alive > 0 {
                ProcessState::Alive
            } else if dead > 0 {
                ProcessState::Dead
            } else if !mine.is_empty() {
                ProcessState::Unknown
            } else {
                ProcessState::Absent
            };
            let mut pids: Vec<i32> = mine
                .iter()
                .filter(|n| n.liveness == NodeLiveness::Alive)
                .filter_map(|n| n.pid)
                .collect();
            pids.extend(
                mine.iter()
                    .filter(|n| n.liveness == NodeLiveness::Dead)
                    .filter_map(|n| n.pid),
            );
            ProcessRow {
                registered: process::ALL.contains(&name.as_str()),
                this_tool: own.is_some_and(|id| mine.iter().any(|n| n.id == id)),
                name,
                state,
                pids,
                alive_nodes: alive,
                dead_nodes: dead,
            }
        })
        .collect()
}

fn values(obs: &Observations) -> SafetyValues {
    let q_y = obs.estimate.map(|e| e.q_y);
    let mpc = obs.mpc.last.map(|r| MpcView {
        generator: code_name(r.generator(), r.generator),
        solver_status: code_name(r.status(), r.solver_status),
        fallback: code_name(r.fallback(), r.fallback_kind),
        iterations: r.iterations,
        solve_path: code_name(r.path(), r.solve_path),
        rounds: r.rounds,
        q_y_excess: r.q_y_excess,
        tau_excess: r.tau_excess,
        plan_delay_ns: r.plan_delay_ns,
        step_time_last_ns: r.step_time_ns,
        step_time_max_ns: obs.mpc.max_step_time_ns,
        unusable_in_window: obs.mpc.unusable,
        theta_ref: r.theta_ref,
        omega_ref: r.omega_ref,
        omega_refc: r.omega_refc,
        predicted_q_y_peak: (r.predicted != 0).then_some(r.q_y_peak).and_then(finite),
        predicted_tau_peak: (r.predicted != 0).then_some(r.tau_peak).and_then(finite),
        estimate_seq: r.estimate_seq,
        valid: r.header.is_valid(),
        payload_plan: code_name(r.payload_plan(), r.payload_plan),
        planned_payload_mass: r.planned_payload_mass,
        planned_payload_moment: r.planned_payload_moment,
        excitation: r.excitation != 0,
    });
    let safety = obs.safety.map(|s| SafetyView {
        level: s.level().to_string(),
        effective_level: s.effective_level().to_string(),
        previous_level: s.previous_level().to_string(),
        in_level_s: (s.since_ns != 0 && s.since_ns <= obs.now_ns)
            .then(|| (obs.now_ns - s.since_ns) as f64 / NS_PER_S),
        reason: code_name(s.reason(), s.reason),
        reason_text: s.reason_text().to_owned(),
        reset_count: s.reset_count,
        valid: s.header.is_valid(),
    });
    let canio = obs.drive.map(|d| CanioView {
        phase: code_name(d.phase(), d.master_phase),
        quick_stop_reason: code_name(d.quick_stop(), d.quick_stop_reason),
        bus_state: code_name(d.bus(), d.bus_state),
        bus_counters: d.bus,
        drives: NodeRole::ALL
            .iter()
            .map(|&role| {
                let n = d.node(role);
                DriveView {
                    role: role.name(),
                    node_id: n.node_id,
                    nmt: code_name(n.nmt(), n.nmt_state),
                    cia402: code_name(n.cia402(), n.cia402_state),
                    statusword: n.statusword,
                    last_emcy_code: n.last_emcy_code,
                    last_emcy_error_register: n.emcy_error_register,
                    emcy_count: n.emcy_count,
                    heartbeat_age_s: (n.heartbeat_age_ns != u64::MAX)
                        .then(|| n.heartbeat_age_ns as f64 / NS_PER_S),
                    heartbeat_lost: n.is_lost(),
                }
            })
            .collect(),
        valid: d.header.is_valid(),
    });
    SafetyValues {
        q_y_max: obs.q_y_max,
        q_y,
        estimate_valid: obs.estimate.map(|e| e.header.is_valid()),
        q_y_margin: q_y.and_then(|q| finite(obs.q_y_max - q.abs())),
        predicted_q_y_margin: mpc
            .as_ref()
            .and_then(|m| m.predicted_q_y_peak)
            .map(|p| obs.q_y_max - p),
        payload: obs.estimate.map(|e| PayloadView {
            mass: e.payload_mass,
            std: e.payload_std,
            confident: e.has(porter_topics::estimate_valid::PAYLOAD_MASS),
            status: e.payload_status().map_or("unknown", |s| s.name()),
            fault: e.payload_status().is_some_and(|s| s.is_fault()),
            moment: e.payload_moment,
            moment_std: e.payload_moment_std,
            moment_identified: e.has(porter_topics::estimate_valid::PAYLOAD_MOMENT),
        }),
        mpc,
        safety,
        canio,
    }
}
