//! porter-watchdog: the safety policy of DESIGN section 5 as a functional core.
//!
//! [`Watchdog`] takes what the process shell received (each sample's arrival with its header,
//! the payloads the policy reads, the iceoryx2 node scan, reset requests) and, at every
//! [`Watchdog::tick`], decides the safety level:
//!
//! - **DEGRADED**: the MPC reference is dead, stale, not valid, or fails
//!   `watchdog.mpc_failing_samples` times in a row — it falls back, or its plan exceeds the
//!   q_y or τ bound by more than `watchdog.mpc_excess_q_y` / `mpc_excess_tau` (the soft bounds
//!   let the MPC plan from any state; a plan that far out says the state is one it cannot bring
//!   back); the MPC process died. Control switches to the conventional (5) with a rate-limited
//!   ω_ref. Also the payload identifier's estimate implausible or diverging (its
//!   `payload_status`): the MPC plans with the robust design (the estimate is not confident)
//!   and control keeps following it, the level and reason telling the operator.
//! - **SAFE_STOP**: the motion command is dead or stale; a topic's rate left its bounds; the CAN
//!   controller is error-passive (recoverable faults); the estimator is sure the bag is heavier
//!   than `payload.max_mass` (its estimate minus 3 std above it, with a std within
//!   `payload.identifier.confident_std`): no design holds the bounds with it (docs/payload.md). Control ramps v and ω to zero, balancing, then holds.
//! - **EMERGENCY**: the estimate, the actuator command, the sensor frames or the drive status
//!   dead, stale or not valid; estimator, control or canio died; a drive fault (EMCY, Fault
//!   state), a lost heartbeat, the bus down, the IMU lost; the state unrecoverable (pitch, roll,
//!   ZMP beyond `watchdog.*_unrecoverable`). canio quick-stops the drives; control disables.
//!
//! The strictest demand wins at once. A lower demand takes over only after it held for
//! `watchdog.recover_after`; EMERGENCY is latched until an explicit reset
//! ([`Watchdog::on_reset`], sent by `porter-status reset`) finds every EMERGENCY cause gone.
//!
//! Until the level has been OK once (the whole stack up: canio booting the nodes, the
//! estimator settling), every cause is at most SAFE_STOP and nothing latches.
//!
//! A topic is dead after max(its registry deadline, `watchdog.deadline_floor`) plus one tick
//! (the shell drains at each tick) without a sample (a valid one, for the topics whose
//! `valid` flag the policy judges). A topic never seen since start-up is a start-up cause
//! (at most SAFE_STOP): the stack is still coming up. A gap in the watchdog's own ticks (the
//! watchdog itself was not scheduled) restarts every deadline: what it did not see while it
//! was stopped is not evidence against the others.
//!
//! Time is an input (`now_ns`, CLOCK_MONOTONIC); nothing here allocates after
//! [`Watchdog::new`].

use core::fmt::Write as _;

use porter_config::Config;
use porter_topics::{
    ACTUATOR_COMMAND, BusState, Cia402State, DRIVE_STATUS, DriveStatus, Header, MOTION_COMMAND,
    MPC_REFERENCE, MpcReference, NODE_COUNT, NodeRole, PROCESSES, QuickStopReason, REASON_TEXT_LEN,
    Rates, SAFETY_STATE, SENSOR_FRAME, STATE_ESTIMATE, SafetyLevel, SafetyReason,
    SafetyResetRequest, SafetyState, SensorFrame, StateEstimate, TopicSpec, estimate_valid,
    missing,
};

/// What the policy does when a watched topic is dead, stale or not valid.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TopicRule {
    /// The registry entry.
    pub spec: TopicSpec,
    /// The level its loss demands.
    pub level: SafetyLevel,
    /// The reason reported.
    pub reason: SafetyReason,
    /// Only samples with `valid` = 1 keep it alive.
    pub judge_valid: bool,
}

/// The watched topics, in the order the policy reports them when several demand one level:
/// upstream first, along the chain (canio's frames and status, the estimate, control's
/// command), so that the topics a fault starves downstream in the same tick do not hide its
/// cause (canio killed: its frames stop, and with them the estimate).
pub const RULES: [TopicRule; 6] = [
    TopicRule {
        // Partial frames (`valid` = 0) are normal: the missing bits are judged instead (IMU).
        spec: *SENSOR_FRAME.spec(),
        level: SafetyLevel::Emergency,
        reason: SafetyReason::CanioStale,
        judge_valid: false,
    },
    TopicRule {
        spec: *DRIVE_STATUS.spec(),
        level: SafetyLevel::Emergency,
        reason: SafetyReason::CanioStale,
        judge_valid: false,
    },
    TopicRule {
        spec: *STATE_ESTIMATE.spec(),
        level: SafetyLevel::Emergency,
        reason: SafetyReason::EstimatorStale,
        judge_valid: true,
    },
    TopicRule {
        spec: *ACTUATOR_COMMAND.spec(),
        level: SafetyLevel::Emergency,
        reason: SafetyReason::ControlStale,
        judge_valid: true,
    },
    TopicRule {
        spec: *MOTION_COMMAND.spec(),
        level: SafetyLevel::SafeStop,
        reason: SafetyReason::MotionCommandStale,
        judge_valid: true,
    },
    TopicRule {
        spec: *MPC_REFERENCE.spec(),
        level: SafetyLevel::Degraded,
        reason: SafetyReason::MpcStale,
        judge_valid: false,
    },
];

/// Registry topics the policy does not watch, and why (a test checks every registry entry is
/// in [`RULES`] or here).
pub const UNWATCHED: [(&str, &str); 4] = [
    (
        porter_topics::SAFETY_STATE.name(),
        "the watchdog's own output (canio watches it)",
    ),
    (
        porter_topics::SAFETY_RESET_REQUEST.name(),
        "on demand: an operator's request, never stale",
    ),
    (
        porter_topics::SIM_TRUTH.name(),
        "simulation only: a real robot has no such topic",
    ),
    (
        porter_topics::SIM_PAYLOAD.name(),
        "simulation only, on demand: the scenario player's bag",
    ),
];

/// Index of the state estimate in [`RULES`].
pub const ESTIMATE_RULE: usize = 2;

/// Index of a topic in [`RULES`].
pub fn rule_index(name: &str) -> Option<usize> {
    RULES.iter().position(|r| r.spec.name == name)
}

/// Processes whose death the policy acts on: name and level, from the process table
/// (`porter_topics::PROCESSES`, its `on_death`), in its order (upstream first).
pub const PROCESS_RULES: [(&str, SafetyLevel); watched_processes()] = {
    let mut out = [("", SafetyLevel::Ok); watched_processes()];
    let (mut i, mut n) = (0, 0);
    while i < PROCESSES.len() {
        if let Some(level) = PROCESSES[i].on_death {
            out[n] = (PROCESSES[i].name, level);
            n += 1;
        }
        i += 1;
    }
    out
};

/// How many processes of the table the watchdog watches.
const fn watched_processes() -> usize {
    let (mut i, mut n) = (0, 0);
    while i < PROCESSES.len() {
        if PROCESSES[i].on_death.is_some() {
            n += 1;
        }
        i += 1;
    }
    n
}

/// One iceoryx2 node scan, counted per entry of [`PROCESS_RULES`] (the shell fills it).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ProcessScan {
    /// Alive nodes of each process.
    pub alive: [u16; PROCESS_RULES.len()],
    /// Dead nodes (their process is gone, its resources left behind) of each process.
    pub dead: [u16; PROCESS_RULES.len()],
    /// A pid of a dead node of each process (0: none).
    pub dead_pid: [i32; PROCESS_RULES.len()],
}

impl ProcessScan {
    /// Counts one node by its name (nodes of other processes are ignored).
    pub fn count(&mut self, name: &str, alive: bool, pid: Option<i32>) {
        if let Some(i) = PROCESS_RULES.iter().position(|(p, _)| *p == name) {
            if alive {
                self.alive[i] = self.alive[i].saturating_add(1);
            } else {
                self.dead[i] = self.dead[i].saturating_add(1);
                self.dead_pid[i] = pid.unwrap_or(0);
            }
        }
    }
}

/// The policy's settings, from `[watchdog]` and the rates.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Settings {
    /// Tick period: 1 / the safety state's registry rate [ns].
    pub tick_ns: u64,
    /// Deadline of each entry of [`RULES`] [ns].
    pub deadline_ns: [u64; RULES.len()],
    /// Nominal rate of each entry of [`RULES`] [Hz].
    pub nominal_hz: [f64; RULES.len()],
    pub rate_window_ns: u64,
    pub rate_tolerance: f64,
    pub mpc_failing_samples: u32,
    /// A plan beyond the q_y bound by more than this is a failing MPC step [m].
    pub mpc_excess_q_y: f64,
    /// ... beyond the τ bound by more than this [N·m].
    pub mpc_excess_tau: f64,
    pub imu_lost_after_ns: u64,
    pub pitch_unrecoverable: f64,
    pub roll_unrecoverable: f64,
    pub zmp_unrecoverable: f64,
    pub unrecoverable_after_ns: u64,
    pub recover_after_ns: u64,
    pub reset_grace_ns: u64,
    /// A gap in the watchdog's own ticks longer than this means it was not scheduled [ns].
    pub self_stall_ns: u64,
    /// `payload.max_mass` [kg] and `payload.identifier.confident_std` [kg].
    pub max_payload: f64,
    pub payload_confident_std: f64,
    /// g [m/s²] and `mpc.bounds.tau_max` [N·m]: the largest lateral moment of a bag, and
    /// its text.
    pub g: f64,
    pub tau_max: f64,
}

fn ns(s: f64) -> u64 {
    (s * 1e9).round().max(0.0) as u64
}

impl Settings {
    /// The bag's lateral moment m d [kg·m] whose standing moment m g d alone is the posture
    /// drive's bound `mpc.bounds.tau_max`: beyond it not even standing holds the bounds.
    pub fn max_lateral_moment(&self) -> f64 {
        self.tau_max / self.g
    }

    pub fn from_config(cfg: &Config) -> Settings {
        let rates = Rates::new(cfg.can.control_rate_hz, cfg.mpc.ts());
        let w = &cfg.watchdog;
        let tick = SAFETY_STATE
            .spec()
            .period(&rates)
            .map_or(10_000_000, |d| d.as_nanos() as u64);
        let floor = core::time::Duration::from_secs_f64(w.deadline_floor);
        let deadline_ns = RULES.map(|r| {
            r.spec
                .stale_after_at_least(&rates, floor)
                .map_or(u64::MAX / 4, |d| d.as_nanos() as u64)
                + tick
        });
        Settings {
            tick_ns: tick,
            deadline_ns,
            nominal_hz: RULES.map(|r| r.spec.rate_hz(&rates).unwrap_or(0.0)),
            rate_window_ns: ns(w.rate_window),
            rate_tolerance: w.rate_tolerance,
            mpc_failing_samples: w.mpc_failing_samples,
            mpc_excess_q_y: w.mpc_excess_q_y,
            mpc_excess_tau: w.mpc_excess_tau,
            imu_lost_after_ns: ns(w.imu_lost_after),
            pitch_unrecoverable: w.pitch_unrecoverable,
            roll_unrecoverable: w.roll_unrecoverable,
            zmp_unrecoverable: w.zmp_unrecoverable,
            unrecoverable_after_ns: ns(w.unrecoverable_after),
            recover_after_ns: ns(w.recover_after),
            reset_grace_ns: ns(w.reset_grace),
            self_stall_ns: 3 * tick,
            max_payload: cfg.payload.max_mass,
            payload_confident_std: cfg.payload.identifier.confident_std,
            g: cfg.robot.g,
            tau_max: cfg.mpc.bounds.tau_max,
        }
    }
}

/// canio holds the drives in quick stop, or a wheel or the posture drive is out of Operation
/// enabled.
fn drives_stopped(d: &DriveStatus) -> bool {
    d.quick_stop().is_some_and(|q| q != QuickStopReason::None)
        || [NodeRole::WheelLeft, NodeRole::WheelRight, NodeRole::Posture]
            .iter()
            .any(|r| d.node(*r).cia402() != Some(Cia402State::OperationEnabled))
}

/// A reason text being composed, in a fixed buffer (allocation-free; truncates).
#[derive(Clone, Copy)]
struct Text {
    buf: [u8; REASON_TEXT_LEN],
    len: usize,
}

impl Text {
    const fn new() -> Text {
        Text {
            buf: [0; REASON_TEXT_LEN],
            len: 0,
        }
    }

    fn as_str(&self) -> &str {
        porter_topics::read_fixed_str(&self.buf[..self.len])
    }
}

impl core::fmt::Write for Text {
    fn write_str(&mut self, s: &str) -> core::fmt::Result {
        for c in s.chars() {
            let mut b = [0u8; 4];
            let e = c.encode_utf8(&mut b).as_bytes();
            if self.len + e.len() > REASON_TEXT_LEN {
                return Ok(());
            }
            self.buf[self.len..self.len + e.len()].copy_from_slice(e);
            self.len += e.len();
        }
        Ok(())
    }
}

impl core::fmt::Debug for Text {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// One active cause: the level it demands, why, and a line for a person.
#[derive(Debug, Clone, Copy)]
struct Cause {
    level: SafetyLevel,
    reason: SafetyReason,
    text: Text,
}

impl Cause {
    const OK: Cause = Cause {
        level: SafetyLevel::Ok,
        reason: SafetyReason::None,
        text: Text::new(),
    };
}

/// The strictest of the causes found so far (ties: the first found).
struct Demand {
    worst: Cause,
    /// The strictest EMERGENCY cause that a reset cannot clear (everything but a drive left in
    /// its Fault state, which the reset itself clears).
    emergency_blocking: bool,
}

impl Demand {
    fn new() -> Demand {
        Demand {
            worst: Cause::OK,
            emergency_blocking: false,
        }
    }

    fn add(&mut self, level: SafetyLevel, reason: SafetyReason, text: core::fmt::Arguments<'_>) {
        self.add_cause(level, reason, true, text);
    }

    fn add_cause(
        &mut self,
        level: SafetyLevel,
        reason: SafetyReason,
        blocks_reset: bool,
        text: core::fmt::Arguments<'_>,
    ) {
        if level == SafetyLevel::Emergency && blocks_reset {
            self.emergency_blocking = true;
        }
        if level > self.worst.level {
            let mut t = Text::new();
            let _ = t.write_fmt(text);
            self.worst = Cause {
                level,
                reason,
                text: t,
            };
        }
    }
}

/// Rate of a topic over one window, from the publisher's own sequence numbers and stamps (a
/// late drain by the watchdog does not change it).
#[derive(Debug, Clone, Copy, Default)]
struct RateWindow {
    start_ns: u64,
    first: Option<(u64, u64)>,
    last: Option<(u64, u64)>,
    /// The last complete window's rate [Hz] (`None`: fewer than two samples).
    rate_hz: Option<f64>,
}

impl RateWindow {
    fn on_sample(&mut self, h: &Header, deadline_ns: u64) {
        if let Some((seq, stamp)) = self.last
            && (h.seq <= seq || h.stamp_ns.saturating_sub(stamp) > deadline_ns)
        {
            // The publisher restarted, or it was dead for a while (the deadline rule judged
            // that): measure the rate from here.
            self.first = None;
        }
        if self.first.is_none() {
            self.first = Some((h.seq, h.stamp_ns));
        }
        self.last = Some((h.seq, h.stamp_ns));
    }

    /// Closes the window when it is over; returns true when it did.
    fn roll(&mut self, now_ns: u64, window_ns: u64) -> bool {
        if now_ns < self.start_ns.saturating_add(window_ns) {
            return false;
        }
        self.rate_hz = match (self.first, self.last) {
            (Some((s0, t0)), Some((s1, t1))) if s1 > s0 && t1 > t0 => {
                Some((s1 - s0) as f64 / ((t1 - t0) as f64 * 1e-9))
            }
            _ => None,
        };
        self.start_ns = now_ns;
        // The next window starts at the last sample of this one (no gap between windows).
        self.first = self.last;
        true
    }
}

#[derive(Debug, Clone, Copy, Default)]
struct TopicState {
    last_seen_ns: Option<u64>,
    last_valid_ns: Option<u64>,
    window: RateWindow,
}

/// A change of the published level, for the shell's log.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Transition {
    pub from: SafetyLevel,
    pub to: SafetyLevel,
    pub reason: SafetyReason,
}

/// What became of a reset request.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ResetOutcome {
    /// EMERGENCY left; the new reset count.
    Accepted { reset_count: u32 },
    /// Not in EMERGENCY: nothing to reset.
    NotNeeded,
    /// An EMERGENCY cause is still there (the state's reason text says which).
    Refused,
    /// Stamped before this watchdog started (an old request): ignored.
    Stale,
}

/// The policy. See the crate doc.
#[derive(Debug, Clone)]
pub struct Watchdog {
    s: Settings,
    started_ns: Option<u64>,
    last_tick_ns: Option<u64>,
    /// Deadlines count from here after the watchdog's own stall.
    resumed_ns: u64,
    /// The last tick before that stall.
    stalled_at_ns: u64,
    topics: [TopicState; RULES.len()],
    rate_bad: [bool; RULES.len()],
    drive: Option<(u64, DriveStatus)>,
    imu_missing_since: Option<u64>,
    unrecoverable_since: Option<u64>,
    /// Since when canio's DriveStatus shows its quick stop or a drive out of Operation enabled.
    drives_stopped_since: Option<u64>,
    estimate: Option<StateEstimate>,
    mpc_failing_run: u32,
    mpc_last: Option<MpcReference>,
    died: [bool; PROCESS_RULES.len()],
    died_pid: [i32; PROCESS_RULES.len()],
    reset_pending: bool,
    reset_at_ns: Option<u64>,
    refusal: Text,
    last_reset: Option<ResetOutcome>,
    state: SafetyState,
    armed: bool,
    latched: bool,
    /// Since when the demand has been below the published level (recovery timer).
    lower_since: Option<u64>,
}

impl Watchdog {
    pub fn new(settings: Settings) -> Watchdog {
        let mut state = SafetyState::default();
        state.set_level(SafetyLevel::SafeStop);
        state.set_reason(SafetyReason::Startup);
        state.set_reason_text("starting");
        Watchdog {
            s: settings,
            started_ns: None,
            last_tick_ns: None,
            resumed_ns: 0,
            stalled_at_ns: 0,
            topics: [TopicState::default(); RULES.len()],
            rate_bad: [false; RULES.len()],
            drive: None,
            imu_missing_since: None,
            unrecoverable_since: None,
            drives_stopped_since: None,
            estimate: None,
            mpc_failing_run: 0,
            mpc_last: None,
            died: [false; PROCESS_RULES.len()],
            died_pid: [0; PROCESS_RULES.len()],
            reset_pending: false,
            reset_at_ns: None,
            refusal: Text::new(),
            last_reset: None,
            state,
            armed: false,
            latched: false,
            lower_since: None,
        }
    }

    pub fn settings(&self) -> &Settings {
        &self.s
    }

    /// The state the last tick published.
    pub fn state(&self) -> &SafetyState {
        &self.state
    }

    /// The EMERGENCY cause that made the last reset fail. While latched, the published reason
    /// stays the cause that latched it.
    pub fn refusal_text(&self) -> &str {
        self.refusal.as_str()
    }

    /// What the last reset request led to (taken: `None` until the next request).
    pub fn take_reset_outcome(&mut self) -> Option<ResetOutcome> {
        self.last_reset.take()
    }

    fn start(&mut self, now_ns: u64) -> u64 {
        *self.started_ns.get_or_insert(now_ns)
    }

    /// A sample of watched topic `index` (into [`RULES`]) arrived (was drained) at `now_ns`.
    /// For the state estimate call [`Watchdog::on_estimate`] instead.
    pub fn on_header(&mut self, now_ns: u64, index: usize, h: &Header) {
        self.seen(now_ns, index, h, h.is_valid());
    }

    fn seen(&mut self, now_ns: u64, index: usize, h: &Header, valid: bool) {
        self.start(now_ns);
        let t = &mut self.topics[index];
        t.last_seen_ns = Some(now_ns);
        if valid {
            t.last_valid_ns = Some(now_ns);
        }
        t.window.on_sample(h, self.s.deadline_ns[index]);
    }

    /// A state estimate: alive, valid (the header, every required group and finite values)
    /// and the recoverable-state checks.
    pub fn on_estimate(&mut self, now_ns: u64, e: &StateEstimate) {
        let valid = e.header.is_valid()
            && e.has(estimate_valid::REQUIRED)
            && [e.pitch, e.theta, e.q_y, e.v, e.omega]
                .iter()
                .all(|x| x.is_finite());
        self.seen(now_ns, ESTIMATE_RULE, &e.header, valid);
        if !valid {
            self.unrecoverable_since = None;
            return;
        }
        self.estimate = Some(*e);
        let beyond = e.pitch.abs() > self.s.pitch_unrecoverable
            || e.theta.abs() > self.s.roll_unrecoverable
            || e.q_y.abs() > self.s.zmp_unrecoverable;
        if beyond {
            self.unrecoverable_since.get_or_insert(now_ns);
        } else {
            self.unrecoverable_since = None;
        }
    }

    /// A sensor frame: the IMU's PDOs.
    pub fn on_sensor_frame(&mut self, now_ns: u64, f: &SensorFrame) {
        let imu = missing::IMU_TPDO1_RATE | missing::IMU_TPDO2_ACCEL;
        if f.missing & imu != 0 {
            self.imu_missing_since.get_or_insert(now_ns);
        } else {
            self.imu_missing_since = None;
        }
    }

    /// canio's drive status.
    pub fn on_drive_status(&mut self, now_ns: u64, d: &DriveStatus) {
        self.drive = Some((now_ns, *d));
        if drives_stopped(d) {
            self.drives_stopped_since.get_or_insert(now_ns);
        } else {
            self.drives_stopped_since = None;
        }
    }

    /// An MPC reference: a run of fallbacks, invalid references or plans far beyond the bounds
    /// is a failing MPC.
    pub fn on_mpc_reference(&mut self, _now_ns: u64, r: &MpcReference) {
        let finite = r.theta_ref.is_finite() && r.omega_ref.is_finite();
        let within =
            !(r.q_y_excess > self.s.mpc_excess_q_y || r.tau_excess > self.s.mpc_excess_tau);
        if r.header.is_valid() && finite && !r.fallback_used() && within {
            self.mpc_failing_run = 0;
        } else {
            self.mpc_failing_run = self.mpc_failing_run.saturating_add(1);
        }
        self.mpc_last = Some(*r);
    }

    /// The shell's latest node scan.
    pub fn on_processes(&mut self, _now_ns: u64, scan: &ProcessScan) {
        for i in 0..PROCESS_RULES.len() {
            if scan.dead[i] > 0 {
                self.died[i] = true;
                self.died_pid[i] = scan.dead_pid[i];
            } else if scan.alive[i] > 0 {
                self.died[i] = false;
            }
        }
    }

    /// An operator's reset request; decided at the next tick.
    pub fn on_reset(&mut self, _now_ns: u64, r: &SafetyResetRequest) {
        if !r.header.is_valid() {
            return;
        }
        if self.started_ns.is_some_and(|t| r.header.stamp_ns < t) {
            self.last_reset = Some(ResetOutcome::Stale);
            return;
        }
        self.reset_pending = true;
    }

    /// Age of a topic's last sample for its deadline `deadline_ns`. After the watchdog's own
    /// stall the age counts from the resumption, but only for a topic that was still alive
    /// when the stall began: one already dead stays dead.
    fn deadline_age(&self, now_ns: u64, t: u64, deadline_ns: u64) -> u64 {
        let alive_at_stall = t.saturating_add(deadline_ns) >= self.stalled_at_ns;
        let from = if alive_at_stall {
            t.max(self.resumed_ns)
        } else {
            t
        };
        now_ns.saturating_sub(from)
    }

    fn demand(&self, now_ns: u64) -> Demand {
        let mut d = Demand::new();
        // Within reset_grace of an accepted reset: a drive's way back (Fault, re-enable) is not judged yet.
        let in_grace = self
            .reset_at_ns
            .is_some_and(|t| now_ns.saturating_sub(t) < self.s.reset_grace_ns);
        for (i, rule) in RULES.iter().enumerate() {
            let t = &self.topics[i];
            let name = rule.spec.name;
            let last = if rule.judge_valid {
                t.last_valid_ns
            } else {
                t.last_seen_ns
            };
            match last {
                None => {
                    // Never (validly) seen since start-up: the stack is coming up.
                    let what = if t.last_seen_ns.is_some() {
                        "waiting for a valid"
                    } else {
                        "waiting for"
                    };
                    d.add(
                        rule.level.min(SafetyLevel::SafeStop),
                        SafetyReason::Startup,
                        format_args!("{what} {name}"),
                    );
                }
                Some(last) => {
                    let age = self.deadline_age(now_ns, last, self.s.deadline_ns[i]);
                    if age > self.s.deadline_ns[i] {
                        let what = if rule.judge_valid && t.last_seen_ns.is_some_and(|s| s > last) {
                            "no valid sample"
                        } else {
                            "no sample"
                        };
                        let reason =
                            if what == "no valid sample" && rule.reason != SafetyReason::MpcStale {
                                SafetyReason::InvalidData
                            } else {
                                rule.reason
                            };
                        d.add(
                            rule.level,
                            reason,
                            format_args!("{name}: {what} for {} ms", age / 1_000_000),
                        );
                    }
                }
            }
            if self.rate_bad[i]
                && let Some(hz) = t.window.rate_hz
            {
                d.add(
                    rule.level.min(SafetyLevel::SafeStop),
                    SafetyReason::RateOutOfBounds,
                    format_args!("{name} at {hz:.1} Hz, nominal {}", self.s.nominal_hz[i]),
                );
            }
        }
        for (i, (p, level)) in PROCESS_RULES.iter().enumerate() {
            if self.died[i] {
                d.add(
                    *level,
                    SafetyReason::ProcessDied,
                    format_args!("process {p} (pid {}) died", self.died_pid[i]),
                );
            }
        }
        if let Some((_, ds)) = &self.drive {
            let roles: [NodeRole; NODE_COUNT] = [
                NodeRole::WheelLeft,
                NodeRole::WheelRight,
                NodeRole::Posture,
                NodeRole::Imu,
            ];
            for role in &roles {
                let n = ds.node(*role);
                if n.is_lost() {
                    d.add(
                        SafetyLevel::Emergency,
                        if *role == NodeRole::Imu {
                            SafetyReason::ImuLost
                        } else {
                            SafetyReason::HeartbeatLost
                        },
                        format_args!("{} heartbeat lost", role.name()),
                    );
                }
                if n.last_emcy_code != 0 {
                    d.add(
                        SafetyLevel::Emergency,
                        SafetyReason::DriveFault,
                        format_args!("{} EMCY 0x{:04X}", role.name(), n.last_emcy_code),
                    );
                }
                match n.cia402() {
                    Some(Cia402State::FaultReactionActive) => d.add(
                        SafetyLevel::Emergency,
                        SafetyReason::DriveFault,
                        format_args!("{} fault reaction active", role.name()),
                    ),
                    Some(Cia402State::Fault) if !in_grace => d.add_cause(
                        SafetyLevel::Emergency,
                        SafetyReason::DriveFault,
                        // The reset clears the Fault state (CiA 402 fault reset): not a reason
                        // to refuse it.
                        false,
                        format_args!("{} in fault", role.name()),
                    ),
                    _ => {}
                }
            }
            if ds.bus() == Some(BusState::ErrorPassive) {
                // Frames still get through, but the controller counts many errors: stop the
                // robot while the bus still carries the commands.
                d.add(
                    SafetyLevel::SafeStop,
                    SafetyReason::BusErrors,
                    format_args!("CAN bus error-passive"),
                );
            }
            if matches!(ds.bus(), Some(BusState::BusOff | BusState::Down)) {
                d.add(
                    SafetyLevel::Emergency,
                    SafetyReason::BusDown,
                    format_args!("CAN bus {}", ds.bus().map_or("?", |b| b.name())),
                );
            }
        }
        if let Some(t) = self.imu_missing_since
            && now_ns.saturating_sub(t.max(self.resumed_ns)) > self.s.imu_lost_after_ns
        {
            d.add(
                SafetyLevel::Emergency,
                SafetyReason::ImuLost,
                format_args!(
                    "no IMU data for {} ms",
                    now_ns.saturating_sub(t) / 1_000_000
                ),
            );
        }
        if let (Some(t), Some(e)) = (self.unrecoverable_since, &self.estimate)
            && now_ns.saturating_sub(t) >= self.s.unrecoverable_after_ns
        {
            d.add(
                SafetyLevel::Emergency,
                SafetyReason::StateUnrecoverable,
                format_args!(
                    "pitch {:.2} rad, roll {:.2} rad, q_y {:.3} m",
                    e.pitch, e.theta, e.q_y
                ),
            );
        }
        if let Some(e) = &self.estimate
            && e.payload_std <= self.s.payload_confident_std
            && e.payload_mass - 3.0 * e.payload_std > self.s.max_payload
        {
            d.add(
                SafetyLevel::SafeStop,
                SafetyReason::PayloadOverMax,
                format_args!(
                    "bag {:.1} +- {:.1} kg over the maximum {} kg",
                    e.payload_mass, e.payload_std, self.s.max_payload
                ),
            );
        }
        if let Some(e) = &self.estimate
            && e.has(porter_topics::estimate_valid::PAYLOAD_MOMENT)
            && e.payload_moment.abs() - 3.0 * e.payload_moment_std > self.s.max_lateral_moment()
        {
            d.add(
                SafetyLevel::SafeStop,
                SafetyReason::PayloadOverMax,
                format_args!(
                    "bag off centre {:.2} +- {:.2} kg m: {:.1} Nm to stand (max {})",
                    e.payload_moment,
                    e.payload_moment_std,
                    e.payload_moment.abs() * self.s.g,
                    self.s.tau_max
                ),
            );
        }
        if self.mpc_failing_run >= self.s.mpc_failing_samples {
            let (status, fallback, q, t) = self.mpc_last.map_or(("?", "?", 0.0, 0.0), |r| {
                (
                    r.status().map_or("?", |s| s.name()),
                    r.fallback().map_or("?", |f| f.name()),
                    r.q_y_excess,
                    r.tau_excess,
                )
            });
            d.add(
                SafetyLevel::Degraded,
                SafetyReason::MpcFailing,
                format_args!(
                    "{} MPC steps failed: {status}, fallback {fallback}, beyond q_y {q:.3} m / tau {t:.1} Nm",
                    self.mpc_failing_run
                ),
            );
        }
        // After the MPC's rules: at DEGRADED the first cause found names the level, and control
        // keeps following the MPC (planning robust, the estimate not confident) only when the
        // payload is that cause; an MPC cause means (5).
        if let Some(e) = &self.estimate
            && let Some(status) = e.payload_status().filter(|s| s.is_fault())
        {
            d.add(
                SafetyLevel::Degraded,
                SafetyReason::PayloadEstimateFault,
                format_args!(
                    "bag estimate {status}: {:.1} +- {:.1} kg (max {} kg)",
                    e.payload_mass, e.payload_std, self.s.max_payload
                ),
            );
        }
        // canio holding the drives in quick stop, or a drive out of Operation enabled: the
        // robot cannot balance, whatever else is well (found on the rig: canio latched a quick
        // stop just after the first enable, and the level went OK with every drive disabled).
        // Judged last and only once it has held for `unrecoverable_after`, like the robot's
        // state: canio has stopped the drives already, and by then the cause upstream that
        // made it (the IMU lost, the estimate, a fault) has been named by its own rule, not by
        // its consequence. canio's own reason names the cause otherwise. Neither refuses the
        // reset: canio's latch clears with it (canio refuses it while its own cause remains),
        // and the reset's grace lets the walk re-enable the drives.
        if let (Some(t), Some((_, ds))) = (self.drives_stopped_since, &self.drive)
            && now_ns.saturating_sub(t) >= self.s.unrecoverable_after_ns
            && !in_grace
        {
            if let Some(q) = ds.quick_stop().filter(|q| *q != QuickStopReason::None) {
                let reason = match q {
                    QuickStopReason::CommandStale => SafetyReason::ControlStale,
                    QuickStopReason::DriveFault => SafetyReason::DriveFault,
                    QuickStopReason::HeartbeatLost => SafetyReason::HeartbeatLost,
                    QuickStopReason::ImuLost => SafetyReason::ImuLost,
                    QuickStopReason::BusDown => SafetyReason::BusDown,
                    _ => SafetyReason::DrivesNotEnabled,
                };
                d.add_cause(
                    SafetyLevel::Emergency,
                    reason,
                    false,
                    format_args!("canio holds the drives in quick stop ({})", q.name()),
                );
            }
            for role in [NodeRole::WheelLeft, NodeRole::WheelRight, NodeRole::Posture] {
                let state = ds.node(role).cia402();
                if state != Some(Cia402State::OperationEnabled) {
                    d.add_cause(
                        SafetyLevel::Emergency,
                        SafetyReason::DrivesNotEnabled,
                        false,
                        format_args!(
                            "{} {}",
                            role.name(),
                            state.map_or("state unknown", |s| s.name())
                        ),
                    );
                }
            }
        }
        d
    }

    fn set(&mut self, now_ns: u64, cause: &Cause) -> Option<Transition> {
        let from = self.state.level();
        let changed_level = from != cause.level;
        if changed_level {
            self.state.previous_level = from.code();
            self.state.since_ns = now_ns;
        }
        let changed_reason = self.state.reason() != Some(cause.reason);
        // The text follows the cause (an age grows, another topic of the same reason).
        self.state.set_level(cause.level);
        self.state.set_reason(cause.reason);
        self.state.set_reason_text(cause.text.as_str());
        (changed_level || changed_reason).then_some(Transition {
            from,
            to: cause.level,
            reason: cause.reason,
        })
    }

    /// One decision (call at the safety state's rate); returns the state to publish and the
    /// transition, if the level or its reason changed.
    pub fn tick(&mut self, now_ns: u64) -> (SafetyState, Option<Transition>) {
        let started = self.start(now_ns);
        if self.state.since_ns == 0 {
            self.state.since_ns = started;
        }
        if self
            .last_tick_ns
            .is_some_and(|t| now_ns.saturating_sub(t) > self.s.self_stall_ns)
        {
            self.stalled_at_ns = self.last_tick_ns.unwrap_or(now_ns);
            self.resumed_ns = now_ns;
        }
        self.last_tick_ns = Some(now_ns);
        for i in 0..RULES.len() {
            if self.topics[i].window.roll(now_ns, self.s.rate_window_ns) {
                let nominal = self.s.nominal_hz[i];
                self.rate_bad[i] = self.topics[i].window.rate_hz.is_some_and(|hz| {
                    nominal > 0.0 && (hz / nominal - 1.0).abs() > self.s.rate_tolerance
                });
            }
        }

        if self.reset_pending {
            self.reset_pending = false;
            let outcome = if !self.latched {
                ResetOutcome::NotNeeded
            } else {
                // Judge with the Fault grace a reset would start.
                let saved = self.reset_at_ns.replace(now_ns);
                let d = self.demand(now_ns);
                if d.emergency_blocking {
                    self.reset_at_ns = saved;
                    self.refusal = d.worst.text;
                    // Show why on the published state (the status CLI prints it).
                    let mut t = Text::new();
                    let _ = write!(t, "reset refused: {}", d.worst.text.as_str());
                    self.state.set_reason_text(t.as_str());
                    ResetOutcome::Refused
                } else {
                    self.latched = false;
                    self.lower_since = None;
                    self.state.reset_count = self.state.reset_count.wrapping_add(1);
                    ResetOutcome::Accepted {
                        reset_count: self.state.reset_count,
                    }
                }
            };
            self.last_reset = Some(outcome);
            if let ResetOutcome::Accepted { .. } = outcome {
                let d = self.demand(now_ns);
                let transition = self.set(now_ns, &d.worst);
                return (self.publishable(), transition);
            }
        }

        let mut d = self.demand(now_ns);
        if !self.armed && d.worst.level > SafetyLevel::SafeStop {
            // Still starting: the stack has not been whole yet (canio boots the nodes, the
            // estimator settles); nothing latches before the first OK.
            d.worst.level = SafetyLevel::SafeStop;
        }
        let current = self.state.level();
        let transition = if self.latched {
            self.lower_since = None;
            None
        } else if d.worst.level >= current {
            self.lower_since = None;
            if d.worst.level == SafetyLevel::Emergency {
                self.latched = true;
            }
            // A stricter demand at once; at the same level a new reason replaces the old.
            self.set(now_ns, &d.worst)
        } else {
            let since = *self.lower_since.get_or_insert(now_ns);
            if now_ns - since >= self.s.recover_after_ns {
                self.lower_since = None;
                self.set(now_ns, &d.worst)
            } else {
                None
            }
        };
        if self.state.level() == SafetyLevel::Ok && !self.armed {
            self.armed = true;
        }
        (self.publishable(), transition)
    }

    /// True once the level has been OK (the stack was whole): from then on every cause has
    /// its full level. Before, at most SAFE_STOP.
    pub fn armed(&self) -> bool {
        self.armed
    }

    fn publishable(&self) -> SafetyState {
        let mut s = self.state;
        s.header.set_valid(true);
        s
    }

    /// True while EMERGENCY is latched (it needs a reset).
    pub fn latched(&self) -> bool {
        self.latched
    }
}
