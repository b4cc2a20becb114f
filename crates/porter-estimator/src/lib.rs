//! porter-estimator: the state estimator as a library (functional core, no I/O, no clock).
//!
//! [`Estimator::update`] takes one [`SensorFrame`] (one SYNC cycle) and returns one
//! [`StateEstimate`]. Time is the frame's `sync_stamp_ns`, the SYNC that sampled it, not its
//! publication stamp: a cycle closed incomplete is published at the next SYNC and its successor
//! within a millisecond, which counted as two periods and then one. The step `dt` is the
//! difference of the SYNC stamps rounded to whole control periods (at least one).
//!
//! Sign conventions: docs of the workspace (`x` forward, `y` left, `z` up; pitch ψ > 0 leans
//! forward; roll θ of the upper body about the base's x axis; the IMU on the upper body at the
//! roll axis, `plant.roll_axis_height` = l above the axle, world→IMU = R_x(θ)ᵀ R_y(ψ)ᵀ R_z(yaw)ᵀ).
//!
//! # The filters (`k(T) = 1 − exp(−dt/T)`: the gain of a first-order stage over one step)
//!
//! - **De-rolling**: the posture encoder's θ rotates the IMU readings back into the base frame:
//!   R_x(θ)·gyro = [θ̇ − ω sin ψ, ψ̇, ω cos ψ], R_x(θ)·accel = R_y(ψ)ᵀ(a + g ẑ).
//! - **Odometry**: the wheel encoders measure φ̇_i − ψ̇ (the stator sits on the base), so
//!   v = r((ė_L + ė_R)/2 + ψ̇) with ψ̇ the de-rolled gyro; ω = r(ė_R − ė_L)/d (ψ̇ cancels).
//!   Both through a low-pass at `odometry_cutoff_hz`.
//! - **Pitch**: complementary filter with time constant `pitch_filter_tau`: the gyro's ψ̇
//!   integrated (trapezoid) plus k(τ)·(ψ_acc − ψ). ψ_acc is the accelerometer tilt with the
//!   acceleration of the IMU point removed: the point moves at u = v + l ψ̇ cos ψ forward and
//!   w = −l ψ̇ sin ψ up (forward acceleration from odometry plus the lever arm of the pitching
//!   base), a_x = Δu/dt, a_z = Δw/dt (backward differences, unfiltered: the complementary
//!   filter is the low-pass), ψ_acc = atan2(a_x, a_z + g) − atan2(f_x, f_z) on the de-rolled
//!   specific force. The differences belong to the middle of the step, so the innovation is
//!   taken there (mean of the last two tilts against the mean of the last two pitches); without
//!   that, 1 ms of misalignment costs 1 % of amplitude at 2 Hz. After a reset the gain starts
//!   at 1/n (n = accelerometer samples since the reset): the first frames average the tilt.
//!   The pitch rate out is the de-rolled gyro, unfiltered (its bias is not estimated).
//! - **Roll**: θ is the posture encoder, unfiltered. θ̇ is a complementary blend crossing over
//!   at `roll_rate_cutoff_hz`: the gyro's roll rate (R_x(θ)·gyro)_x + ω sin ψ above it (no lag;
//!   its bias is rejected), the encoder's velocity below it:
//!   θ̇ ← p + k_r·(θ̇_enc − p), p = θ̇ + Δθ̇_gyro.
//!   θ̈ is the backward difference of that θ̇ through two equal first-order stages, −3 dB at
//!   `roll_accel_cutoff_hz` (each stage T = √(√2 − 1)/(2π f)); one stage alone would let the
//!   differentiated noise through at high frequency. Its delay is 2(1 − k)/k·dt + dt/2
//!   (9.4 ms at 20 Hz, 500 Hz).
//! - **Lateral acceleration**: v·ω of the filtered odometry (what (3) and (27) use; the IMU's
//!   de-rolled y axis is not used: its bias is larger than the odometry's error).
//! - **ZMP**: q_y by (3), [`porter_model::q_y_nonlinear`] with the estimated v, ω, θ, θ̈.
//! - **τ**: the posture drive's torque actual, unfiltered.
//! - **Payload mass**: the bag's mass by recursive least squares on (27) ([`payload`]), fed the
//!   estimated θ, θ̇, the unfiltered odometry's v, ω and the measured τ of every frame whose roll, odometry and torque
//!   groups are valid (restarted with the filters). `payload_mass` / `payload_std` are its
//!   estimate; `estimate_valid::PAYLOAD_MASS` is set when it is confident, `payload_status`
//!   says which (identifying, confident, held by irregular steps, or a fault: implausible,
//!   diverging);
//!   `payload_moment` / `payload_moment_std` its lateral moment m d, `PAYLOAD_MOMENT` set once
//!   identified. The measured ZMP (3) (with the bag's offset μ / m once both are known)
//!   uses the upper body with the bag once confident, the empty one until then.
//!
//! # Validity
//!
//! Each group of [`estimate_valid`] needs the inputs listed in [`GROUPS`]; an input counts
//! when its PDO arrived this frame (`SensorFrame::missing`) and every field of it is finite and
//! within ±[`INPUT_LIMIT`], or when it did so no more than `estimator.hold_periods` control
//! periods ago (a lost or late PDO: its last value stands in, so one lost frame does not
//! disable the drives). A group is valid when all its inputs count and the filters have
//! settled: more than `settle_frames` frames since the start or the last reset (τ has no
//! filter and needs no settling). `header.valid` iff every bit of `estimate_valid::REQUIRED`.
//! An input that does not count is replaced by its last good value (the filters keep running
//! on it, nothing non-finite enters them).
//!
//! The filters reset (re-initialise from the current frame) at the first frame, after a stamp
//! gap of more than `max_gap_periods` control periods, on a stamp that does not increase, and
//! when a filtered input comes back after an outage longer than `max_gap_periods` (its held
//! value had gone stale).
//!
//! Never panics, allocation-free, never a non-finite number out.

pub mod payload;

use core::f64::consts::{PI, TAU};

use porter_config::Config;
use porter_model::{Robot, q_y_nonlinear, with_payload};
use porter_topics::{SensorFrame, StateEstimate, estimate_valid, missing};

/// An input beyond ± this magnitude does not count (as if non-finite). Every value the PDO
/// encoding can carry is far below it (positions ±2·10⁵ rad, IMU ±66 m/s²); it keeps the filter
/// states finite whatever a foreign writer puts into shared memory.
pub const INPUT_LIMIT: f64 = 1.0e6;

/// The inputs the estimator reads from a frame (bits of [`Estimator::fresh_inputs`]).
pub mod input {
    use porter_topics::missing;

    /// `wheel_left.velocity` (TPDO2).
    pub const WHEEL_LEFT_VELOCITY: u32 = 1 << 0;
    /// `wheel_right.velocity` (TPDO2).
    pub const WHEEL_RIGHT_VELOCITY: u32 = 1 << 1;
    /// `posture.position` = θ (TPDO2).
    pub const ROLL_POSITION: u32 = 1 << 2;
    /// `posture.velocity` = θ̇ (TPDO2).
    pub const ROLL_VELOCITY: u32 = 1 << 3;
    /// `posture.torque` = τ (TPDO1).
    pub const ROLL_TORQUE: u32 = 1 << 4;
    /// `imu.angular_rate[0..3]` (IMU TPDO1).
    pub const IMU_RATE: u32 = 1 << 5;
    /// `imu.acceleration[0..3]` (IMU TPDO2).
    pub const IMU_ACCEL: u32 = 1 << 6;
    /// Number of inputs.
    pub const COUNT: usize = 7;
    /// Every input.
    pub const ALL: u32 = (1 << COUNT) - 1;
    /// Inputs that feed a filter: a long outage of one re-initialises the filters.
    pub const FILTERED: u32 = ALL & !ROLL_TORQUE;
    /// The `SensorFrame::missing` bit of the PDO that carries each input, index = bit number.
    pub const PDO: [u32; COUNT] = [
        missing::WHEEL_LEFT_TPDO2,
        missing::WHEEL_RIGHT_TPDO2,
        missing::POSTURE_TPDO2,
        missing::POSTURE_TPDO2,
        missing::POSTURE_TPDO1,
        missing::IMU_TPDO1_RATE,
        missing::IMU_TPDO2_ACCEL,
    ];
    /// Name of each input, index = bit number.
    pub const NAMES: [&str; COUNT] = [
        "wheel_left.velocity",
        "wheel_right.velocity",
        "posture.position",
        "posture.velocity",
        "posture.torque",
        "imu.angular_rate",
        "imu.acceleration",
    ];
}

/// Each validity group of [`estimate_valid`] and the [`input`]s it needs.
pub const GROUPS: [(u32, u32); 6] = {
    use input::*;
    // v needs ψ̇ (gyro, de-rolled with θ); ω the wheels only, but they share one bit.
    const ODOMETRY: u32 = WHEEL_LEFT_VELOCITY | WHEEL_RIGHT_VELOCITY | IMU_RATE | ROLL_POSITION;
    // The tilt compensation needs the odometry.
    const PITCH: u32 =
        IMU_RATE | IMU_ACCEL | ROLL_POSITION | WHEEL_LEFT_VELOCITY | WHEEL_RIGHT_VELOCITY;
    // The gyro's roll rate needs ω sin ψ too: a second-order term, taken from the held values.
    const ROLL: u32 = ROLL_POSITION | ROLL_VELOCITY | IMU_RATE;
    [
        (estimate_valid::ODOMETRY, ODOMETRY),
        (estimate_valid::PITCH, PITCH),
        (estimate_valid::ROLL, ROLL),
        (estimate_valid::LATERAL_ACCEL, ODOMETRY),
        (estimate_valid::ZMP, ODOMETRY | ROLL),
        (estimate_valid::TORQUE, ROLL_TORQUE),
    ]
};

/// The `SensorFrame::missing` bits the estimator reads (the wheels' TPDO1, torque and
/// statusword, are not used).
pub const USED_PDOS: u32 = missing::WHEEL_LEFT_TPDO2
    | missing::WHEEL_RIGHT_TPDO2
    | missing::POSTURE_TPDO1
    | missing::POSTURE_TPDO2
    | missing::IMU_TPDO1_RATE
    | missing::IMU_TPDO2_ACCEL;

/// A transition of the estimator, for the shells to log ([`Estimator::pop_event`],
/// [`log_event`]): what happened since the last pop, the latest of each kind.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EstimatorEvent {
    /// The filters re-initialised from this frame (not the first frame's `Start`).
    FiltersReset {
        reason: ResetReason,
        sensor_seq: u64,
    },
    /// `settle_frames` frames after a reset: the filtered groups count from here.
    Settled {
        sensor_seq: u64,
        valid: bool,
        validity: u32,
    },
    /// The estimate became valid, or not (`lost`: the required `estimate_valid` bits clear).
    Validity {
        valid: bool,
        sensor_seq: u64,
        lost: u32,
    },
    /// The bag identifier was held by irregular SYNC steps (`irregular_steps` since the last
    /// such event; at most one per second of frame time): it needs samples on the period.
    IdentifierHeld {
        irregular_steps: u64,
        sensor_seq: u64,
    },
}

/// The events not popped yet, one slot per kind (no allocation).
#[derive(Debug, Clone, Copy, Default)]
struct PendingEvents {
    reset: Option<(ResetReason, u64)>,
    settled: Option<(u64, bool, u32)>,
    validity: Option<(bool, u64, u32)>,
    held: Option<(u64, u64)>,
}

/// Logs an [`EstimatorEvent`] as the estimator process does. A validity change is DEBUG: a
/// flaky PDO can toggle it every frame.
pub fn log_event(e: &EstimatorEvent) {
    match *e {
        EstimatorEvent::FiltersReset { reason, sensor_seq } => {
            tracing::info!(
                reason = reason.name(),
                sensor_seq,
                "filters reset; settling"
            )
        }
        EstimatorEvent::Settled {
            sensor_seq,
            valid,
            validity,
        } => tracing::info!(
            sensor_seq,
            valid,
            validity = %format_args!("{validity:#04x}"),
            "filters settled"
        ),
        EstimatorEvent::Validity {
            valid: true,
            sensor_seq,
            ..
        } => tracing::debug!(sensor_seq, "estimate valid"),
        EstimatorEvent::Validity {
            valid: false,
            sensor_seq,
            lost,
        } => tracing::debug!(
            sensor_seq,
            lost = %format_args!("{lost:#04x}"),
            "estimate not valid"
        ),
        EstimatorEvent::IdentifierHeld {
            irregular_steps,
            sensor_seq,
        } => tracing::warn!(
            irregular_steps,
            sensor_seq,
            "bag identification held: SYNC steps off their period by more than a quarter of \
             it (the identifier needs regular samples; logged at most once a second)"
        ),
    }
}

/// Why the filters were (re)initialised.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ResetReason {
    /// The first frame.
    Start,
    /// [`Estimator::reset`] was called.
    Requested,
    /// More than `max_gap_periods` control periods since the previous frame's SYNC.
    Gap,
    /// The SYNC stamp did not increase (canio restarted, a replay, a bogus frame).
    StampNotIncreasing,
    /// A filtered input came back after an outage of more than `max_gap_periods`.
    InputOutage,
    /// A filter state went non-finite (defensive; bounded inputs should never cause it).
    NonFiniteState,
}

impl ResetReason {
    /// Short name for logs.
    pub const fn name(self) -> &'static str {
        match self {
            ResetReason::Start => "start",
            ResetReason::Requested => "requested",
            ResetReason::Gap => "gap",
            ResetReason::StampNotIncreasing => "stamp not increasing",
            ResetReason::InputOutage => "input outage",
            ResetReason::NonFiniteState => "non-finite state",
        }
    }
}

/// What the estimator needs from the configuration, in SI units.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EstimatorParams {
    /// Table I (r for the odometry, g for the tilt, M, J, h for (3)).
    pub robot: Robot,
    /// d [m], distance between the wheels' contact points.
    pub track_width: f64,
    /// l [m], height of the roll axis (and the IMU on it) above the wheel axle.
    pub imu_height: f64,
    /// Control period [s].
    pub period_s: f64,
    /// Pitch complementary filter time constant [s].
    pub pitch_tau: f64,
    /// Time constant of the θ̇ blend's crossover, 1/(2π f) [s].
    pub roll_rate_tc: f64,
    /// Time constant of each of the two stages of the θ̈ low-pass [s] (the cascade is −3 dB
    /// at `roll_accel_cutoff_hz`).
    pub roll_accel_tc: f64,
    /// Time constant of the v, ω low-pass [s].
    pub odometry_tc: f64,
    /// A stamp gap (or a filtered input's outage) beyond this many periods resets the filters.
    pub max_gap_periods: f64,
    /// A missing input keeps its groups valid on its last value this many periods.
    pub hold_periods: f64,
    /// Frames after a reset before the filtered groups are valid.
    pub settle_frames: u32,
    /// The payload identifier's.
    pub payload: payload::PayloadParams,
}

impl EstimatorParams {
    /// From a validated configuration: `robot`, `plant.track_width`,
    /// `plant.roll_axis_height` (where the IMU is), `can.control_rate_hz`, `estimator`.
    pub fn from_config(cfg: &Config) -> Self {
        let e = &cfg.estimator;
        let tc = |hz: f64| 1.0 / (TAU * hz);
        EstimatorParams {
            robot: cfg.robot,
            track_width: cfg.plant.track_width,
            imu_height: cfg.plant.roll_axis_height,
            period_s: 1.0 / cfg.can.control_rate_hz,
            pitch_tau: e.pitch_filter_tau,
            roll_rate_tc: tc(e.roll_rate_cutoff_hz),
            // Two equal first-order stages are −3 dB where (ωT)² = √2 − 1.
            roll_accel_tc: (core::f64::consts::SQRT_2 - 1.0).sqrt() * tc(e.roll_accel_cutoff_hz),
            odometry_tc: tc(e.odometry_cutoff_hz),
            max_gap_periods: e.max_gap_periods,
            settle_frames: e.settle_frames,
            hold_periods: e.hold_periods,
            payload: payload::PayloadParams::from_config(cfg),
        }
    }
}

/// The last good value of every input.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
struct Held {
    wheel_left_velocity: f64,
    wheel_right_velocity: f64,
    theta: f64,
    theta_dot: f64,
    tau: f64,
    rate: [f64; 3],
    accel: [f64; 3],
}

/// The filter states.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
struct Filters {
    v: f64,
    omega: f64,
    psi: f64,
    psi_dot_prev: f64,
    /// The de-rolled tilt atan2(f_x, f_z) at the previous frame.
    tilt_prev: f64,
    /// Accelerometer samples since the reset (the pitch filter's fast start).
    pitch_samples: u32,
    /// Forward / upward velocity of the IMU point at the previous frame.
    u_prev: f64,
    w_prev: f64,
    theta_dot: f64,
    gyro_roll_prev: f64,
    theta_dot_prev: f64,
    /// First stage of the θ̈ low-pass.
    theta_ddot_1: f64,
    theta_ddot: f64,
}

impl Filters {
    fn all_finite(&self) -> bool {
        [
            self.v,
            self.omega,
            self.psi,
            self.psi_dot_prev,
            self.tilt_prev,
            self.u_prev,
            self.w_prev,
            self.theta_dot,
            self.gyro_roll_prev,
            self.theta_dot_prev,
            self.theta_ddot_1,
            self.theta_ddot,
        ]
        .iter()
        .all(|x| x.is_finite())
    }
}

/// What one frame's inputs give before any filtering.
#[derive(Debug, Clone, Copy)]
struct Raw {
    psi_dot: f64,
    v: f64,
    omega: f64,
    /// atan2(f_x, f_z) of the de-rolled specific force: −ψ when the IMU point does not
    /// accelerate.
    tilt: f64,
    gyro_x: f64,
}

/// The state estimator. One per process; [`update`](Self::update) once per sensor frame.
#[derive(Debug, Clone)]
pub struct Estimator {
    params: EstimatorParams,
    held: Held,
    filters: Filters,
    /// Control periods each input has been missing (∞ = never received).
    outage_periods: [f64; input::COUNT],
    /// Stamp of the frame that last brought θ [ns]: while it is missing (held), θ is carried on
    /// with θ̇, so a consumer comparing θ with a trajectory in time sees no false error.
    theta_stamp_ns: u64,
    last_stamp_ns: Option<u64>,
    /// A reset asked for before the next frame (the first frame: `Start`).
    pending_reset: Option<ResetReason>,
    /// Frames since the last reset, this one included.
    since_reset: u32,
    seq: u64,
    resets: u64,
    /// The last estimate's `header.valid`, and the transitions not popped yet.
    was_valid: bool,
    events: PendingEvents,
    last_reset: Option<ResetReason>,
    fresh: u32,
    last_out: StateEstimate,
    identifier: payload::PayloadIdentifier,
    /// The step the identifier's next sample is after [s] (0: none since its restart).
    payload_dt: f64,
    /// That step was one SYNC period within [`payload::MAX_JITTER_PERIODS`] (a step that
    /// spans frames the identifier did not see is not).
    payload_regular: bool,
    /// [`EstimatorEvent::IdentifierHeld`] at most once a second of frame time.
    held_log: porter_proc::Throttle,
    /// This frame's v, ω before the odometry low-pass: the identifier filters every signal of
    /// (27) alike, and the low-pass's lag (5 ms at 30 Hz) would be a lag of v ω alone.
    raw_v_omega: (f64, f64),
}

/// 1 − exp(−dt/T): the gain of a first-order low-pass with time constant `tc` over `dt`.
fn gain(dt: f64, tc: f64) -> f64 {
    -(-dt / tc).exp_m1()
}

/// Wraps an angle into (−π, π].
fn wrap(a: f64) -> f64 {
    if a.abs() <= PI {
        a
    } else {
        let w = a.rem_euclid(TAU);
        if w > PI { w - TAU } else { w }
    }
}

fn usable(x: f64) -> bool {
    x.is_finite() && x.abs() <= INPUT_LIMIT
}

impl Estimator {
    /// From a validated configuration.
    pub fn new(cfg: &Config) -> Estimator {
        Self::with_params(EstimatorParams::from_config(cfg))
    }

    /// From explicit parameters.
    pub fn with_params(params: EstimatorParams) -> Estimator {
        Estimator {
            params,
            held: Held::default(),
            filters: Filters::default(),
            outage_periods: [f64::INFINITY; input::COUNT],
            theta_stamp_ns: 0,
            last_stamp_ns: None,
            pending_reset: Some(ResetReason::Start),
            since_reset: 0,
            seq: 0,
            resets: 0,
            was_valid: false,
            events: PendingEvents::default(),
            last_reset: None,
            fresh: 0,
            last_out: StateEstimate {
                payload_mass: params.payload.prior_mean,
                payload_std: params.payload.prior_std,
                payload_moment_std: params.payload.moment_prior_std,
                payload_status: porter_topics::PayloadStatus::Identifying.code(),
                ..StateEstimate::default()
            },
            identifier: payload::PayloadIdentifier::new(params.payload),
            payload_dt: 0.0,
            payload_regular: true,
            held_log: porter_proc::Throttle::default(),
            raw_v_omega: (0.0, 0.0),
        }
    }

    /// The payload identifier.
    pub fn payload(&self) -> &payload::PayloadIdentifier {
        &self.identifier
    }

    /// Forget the bag (it may have changed; the robust design holds until it is identified
    /// again).
    pub fn forget_payload(&mut self) {
        self.identifier.forget();
    }

    /// The parameters in use.
    pub fn params(&self) -> &EstimatorParams {
        &self.params
    }

    /// Times the filters were (re)initialised, the first frame included.
    pub fn resets(&self) -> u64 {
        self.resets
    }

    /// Why they were last (re)initialised.
    pub fn last_reset(&self) -> Option<ResetReason> {
        self.last_reset
    }

    /// The [`input`] bits that counted in the last frame.
    pub fn fresh_inputs(&self) -> u32 {
        self.fresh
    }

    /// Frames since the last reset (the last frame included).
    pub fn frames_since_reset(&self) -> u32 {
        self.since_reset
    }

    /// Re-initialise the filters at the next frame (it counts as frame 1 of the settling).
    pub fn reset(&mut self) {
        self.pending_reset = Some(ResetReason::Requested);
    }

    /// One sensor frame in, one estimate out. See the crate docs. Its transitions (a reset, the
    /// filters settled, the estimate's validity, the bag identifier held) wait in
    /// [`Estimator::pop_event`].
    pub fn update(&mut self, frame: &SensorFrame) -> StateEstimate {
        let resets = self.resets;
        let e = self.estimate(frame);
        let ev = &mut self.events;
        if self.resets != resets
            && let Some(reason) = self.last_reset
            && reason != ResetReason::Start
        {
            ev.reset = Some((reason, e.sensor_seq));
        }
        let valid = e.header.is_valid();
        if self.since_reset == self.params.settle_frames.saturating_add(1) {
            ev.settled = Some((e.sensor_seq, valid, e.validity));
        }
        if valid != self.was_valid {
            self.was_valid = valid;
            ev.validity = Some((valid, e.sensor_seq, estimate_valid::REQUIRED & !e.validity));
        }
        e
    }

    /// The next transition since the last pop (a reset, then the settling, then validity, then
    /// the identifier held).
    pub fn pop_event(&mut self) -> Option<EstimatorEvent> {
        let ev = &mut self.events;
        if let Some((reason, sensor_seq)) = ev.reset.take() {
            return Some(EstimatorEvent::FiltersReset { reason, sensor_seq });
        }
        if let Some((sensor_seq, valid, validity)) = ev.settled.take() {
            return Some(EstimatorEvent::Settled {
                sensor_seq,
                valid,
                validity,
            });
        }
        if let Some((valid, sensor_seq, lost)) = ev.validity.take() {
            return Some(EstimatorEvent::Validity {
                valid,
                sensor_seq,
                lost,
            });
        }
        ev.held.take().map(
            |(irregular_steps, sensor_seq)| EstimatorEvent::IdentifierHeld {
                irregular_steps,
                sensor_seq,
            },
        )
    }

    fn estimate(&mut self, frame: &SensorFrame) -> StateEstimate {
        self.seq += 1;
        let stamp = frame.sync_stamp_ns;
        let (mut reset, elapsed) = match (self.pending_reset.take(), self.last_stamp_ns) {
            (Some(reason), _) => (Some(reason), 1.0),
            (None, None) => (Some(ResetReason::Start), 1.0),
            (None, Some(last)) if stamp <= last => (Some(ResetReason::StampNotIncreasing), 1.0),
            (None, Some(last)) => {
                let periods = (stamp - last) as f64 * 1e-9 / self.params.period_s;
                let gap = periods > self.params.max_gap_periods;
                (gap.then_some(ResetReason::Gap), periods)
            }
        };
        self.last_stamp_ns = Some(stamp);

        self.fresh = self.read_inputs(frame);
        if self.fresh & input::ROLL_POSITION != 0 {
            self.theta_stamp_ns = stamp;
        }
        for i in 0..input::COUNT {
            let bit = 1 << i;
            if self.fresh & bit != 0 {
                if input::FILTERED & bit != 0
                    && self.outage_periods[i] > self.params.max_gap_periods
                    && reset.is_none()
                {
                    reset = Some(ResetReason::InputOutage);
                }
                self.outage_periods[i] = 0.0;
            } else {
                self.outage_periods[i] += elapsed;
            }
        }

        let raw = self.raw();
        self.raw_v_omega = (raw.v, raw.omega);
        match reset {
            Some(reason) => {
                self.initialise(&raw, reason);
                self.identifier.reset();
                self.payload_dt = 0.0;
                self.payload_regular = true;
            }
            None => {
                let dt = self.params.period_s * elapsed.round().max(1.0);
                self.payload_regular =
                    self.payload_dt == 0.0 && (elapsed - 1.0).abs() <= payload::MAX_JITTER_PERIODS;
                self.payload_dt += dt;
                self.step(&raw, dt);
                if !self.filters.all_finite() {
                    self.initialise(&raw, ResetReason::NonFiniteState);
                }
            }
        }
        self.since_reset = self.since_reset.saturating_add(1);
        self.output(frame)
    }

    /// Copies every input that counts this frame into `held`; returns their bits.
    fn read_inputs(&mut self, f: &SensorFrame) -> u32 {
        let arrived = |bit: usize| f.missing & input::PDO[bit] == 0;
        let mut fresh = 0;
        let mut take = |bit: usize, src: &[f64], dst: &mut [f64]| {
            if arrived(bit) && src.iter().all(|&x| usable(x)) {
                dst.copy_from_slice(src);
                fresh |= 1 << bit;
            }
        };
        // The first argument is the input's bit number (`input::*`, `input::PDO`).
        let h = &mut self.held;
        take(
            0,
            &[f.wheel_left.velocity],
            core::slice::from_mut(&mut h.wheel_left_velocity),
        );
        take(
            1,
            &[f.wheel_right.velocity],
            core::slice::from_mut(&mut h.wheel_right_velocity),
        );
        take(
            2,
            &[f.posture.position],
            core::slice::from_mut(&mut h.theta),
        );
        take(
            3,
            &[f.posture.velocity],
            core::slice::from_mut(&mut h.theta_dot),
        );
        take(4, &[f.posture.torque], core::slice::from_mut(&mut h.tau));
        take(5, &f.imu.angular_rate, &mut h.rate);
        take(6, &f.imu.acceleration, &mut h.accel);
        fresh
    }

    /// De-rolling and odometry of the held inputs.
    fn raw(&self) -> Raw {
        let p = &self.params;
        let h = &self.held;
        let (s, c) = h.theta.sin_cos();
        let [gx, gy, gz] = h.rate;
        // R_x(θ)·gyro = [θ̇ − ω sin ψ, ψ̇, ω cos ψ].
        let psi_dot = c * gy - s * gz;
        // R_x(θ)·accel = R_y(ψ)ᵀ (a + g ẑ): its x and z components.
        let f_x = h.accel[0];
        let f_z = s * h.accel[1] + c * h.accel[2];
        Raw {
            psi_dot,
            // The encoders see φ̇ − ψ̇: add the pitch rate back.
            v: p.robot.r * (0.5 * (h.wheel_left_velocity + h.wheel_right_velocity) + psi_dot),
            omega: p.robot.r * (h.wheel_right_velocity - h.wheel_left_velocity) / p.track_width,
            tilt: f_x.atan2(f_z),
            gyro_x: gx,
        }
    }

    /// The IMU point's forward and upward velocity: u = v + l ψ̇ cos ψ, w = −l ψ̇ sin ψ.
    fn imu_point_velocity(&self, raw: &Raw, psi: f64) -> (f64, f64) {
        let l = self.params.imu_height;
        let (s, c) = psi.sin_cos();
        (raw.v + l * raw.psi_dot * c, -l * raw.psi_dot * s)
    }

    fn initialise(&mut self, raw: &Raw, reason: ResetReason) {
        let accel = self.fresh & input::IMU_ACCEL != 0;
        let psi = if accel { wrap(-raw.tilt) } else { 0.0 };
        let (u, w) = self.imu_point_velocity(raw, psi);
        let gyro_roll = raw.gyro_x + raw.omega * psi.sin();
        let theta_dot = if self.fresh & input::ROLL_VELOCITY != 0 {
            self.held.theta_dot
        } else {
            gyro_roll
        };
        self.filters = Filters {
            v: raw.v,
            omega: raw.omega,
            psi,
            psi_dot_prev: raw.psi_dot,
            tilt_prev: raw.tilt,
            pitch_samples: u32::from(accel),
            u_prev: u,
            w_prev: w,
            theta_dot,
            gyro_roll_prev: gyro_roll,
            theta_dot_prev: theta_dot,
            theta_ddot_1: 0.0,
            theta_ddot: 0.0,
        };
        self.since_reset = 0;
        self.resets += 1;
        self.last_reset = Some(reason);
    }

    fn step(&mut self, raw: &Raw, dt: f64) {
        let p = self.params;
        let fresh = self.fresh;
        let (u, w) = self.imu_point_velocity(raw, self.filters.psi);
        let x = &mut self.filters;

        // Odometry.
        let k_odo = gain(dt, p.odometry_tc);
        x.v += k_odo * (raw.v - x.v);
        x.omega += k_odo * (raw.omega - x.omega);

        // Pitch: gyro integrated (trapezoid), pulled towards the compensated tilt. The backward
        // differences a_x, a_z belong to the middle of the step, so the innovation compares
        // there: the mean of the two tilts against the mean of the two pitch estimates.
        let psi_gyro = x.psi + 0.5 * dt * (raw.psi_dot + x.psi_dot_prev);
        let psi_mid = 0.5 * (x.psi + psi_gyro);
        x.psi_dot_prev = raw.psi_dot;
        let a_x = (u - x.u_prev) / dt;
        let a_z = (w - x.w_prev) / dt;
        x.u_prev = u;
        x.w_prev = w;
        let tilt_mid = 0.5 * (raw.tilt + x.tilt_prev);
        x.tilt_prev = raw.tilt;
        x.psi = if fresh & input::IMU_ACCEL != 0 {
            x.pitch_samples = x.pitch_samples.saturating_add(1);
            let k = gain(dt, p.pitch_tau).max(1.0 / f64::from(x.pitch_samples));
            let psi_acc = a_x.atan2(a_z + p.robot.g) - tilt_mid;
            psi_gyro + k * wrap(psi_acc - psi_mid)
        } else {
            psi_gyro
        };
        x.psi = wrap(x.psi);

        // Roll rate: gyro above the crossover, encoder below it.
        let gyro_roll = raw.gyro_x + x.omega * x.psi.sin();
        let predicted = x.theta_dot + (gyro_roll - x.gyro_roll_prev);
        x.gyro_roll_prev = gyro_roll;
        x.theta_dot = if fresh & input::ROLL_VELOCITY != 0 {
            predicted + gain(dt, p.roll_rate_tc) * (self.held.theta_dot - predicted)
        } else {
            predicted
        };

        // Roll acceleration: the backward difference through two first-order stages (a
        // first-order low-pass alone lets the differentiated noise through at high frequency).
        let d = (x.theta_dot - x.theta_dot_prev) / dt;
        x.theta_dot_prev = x.theta_dot;
        let k_acc = gain(dt, p.roll_accel_tc);
        x.theta_ddot_1 += k_acc * (d - x.theta_ddot_1);
        x.theta_ddot += k_acc * (x.theta_ddot_1 - x.theta_ddot);
    }

    fn output(&mut self, frame: &SensorFrame) -> StateEstimate {
        let p = &self.params;
        let x = &self.filters;
        // θ held over a missing posture PDO: carried on at the estimated θ̈-free rate θ̇.
        let held_for_s = if self.fresh & input::ROLL_POSITION != 0 {
            0.0
        } else {
            frame.sync_stamp_ns.saturating_sub(self.theta_stamp_ns) as f64 * 1e-9
        };
        let theta = self.held.theta + x.theta_dot * held_for_s.min(p.hold_periods * p.period_s);
        let settled = self.since_reset > p.settle_frames;
        // Fresh this frame, or missing no longer than `hold_periods` (held value).
        let mut current = self.fresh;
        for i in 0..input::COUNT {
            if self.outage_periods[i] <= p.hold_periods {
                current |= 1 << i;
            }
        }
        let mut validity = 0;
        for (bit, needs) in GROUPS {
            let settled = settled || bit == estimate_valid::TORQUE;
            if current & needs == needs && settled {
                validity |= bit;
            }
        }
        // The identifier sees the frames whose roll, odometry and torque are valid; the others
        // lengthen its next step.
        const PAYLOAD_INPUTS: u32 =
            estimate_valid::ROLL | estimate_valid::ODOMETRY | estimate_valid::TORQUE;
        let bag = if validity & PAYLOAD_INPUTS == PAYLOAD_INPUTS && self.payload_dt > 0.0 {
            let s = payload::RollSample {
                theta,
                theta_dot: x.theta_dot,
                v: self.raw_v_omega.0,
                omega: self.raw_v_omega.1,
                tau: self.held.tau,
            };
            let dt = core::mem::take(&mut self.payload_dt);
            if !self.payload_regular {
                let counted = self.identifier.irregular_steps();
                self.identifier.irregular_step();
                // Counted (the identifier has started), and the first line in a second: with
                // the steps held back since the last one.
                if self.identifier.irregular_steps() > counted
                    && let Some(held_back) = self.held_log.hit(frame.sync_stamp_ns)
                {
                    self.events.held = Some((held_back + 1, frame.header.seq));
                }
            }
            self.identifier.update(dt, &s)
        } else {
            self.identifier.estimate()
        };
        if bag.confident {
            validity |= estimate_valid::PAYLOAD_MASS;
        }
        if bag.moment_identified {
            validity |= estimate_valid::PAYLOAD_MOMENT;
        }
        // The bag's offset d = μ / m, for (3), once both are known (a bag of a few hundred
        // grams has no offset worth dividing by).
        let offset = porter_model::BagOffset {
            mass: bag.mass,
            height: p.payload.z,
            lateral: if bag.confident && bag.moment_identified && bag.mass >= 0.5 {
                bag.moment / bag.mass
            } else {
                0.0
            },
        };
        // (3) of the upper body with the bag once it is known.
        let body = if bag.confident {
            with_payload(&p.robot, bag.mass.max(0.0), p.payload.z)
        } else {
            p.robot
        };
        let mut e = StateEstimate {
            v: x.v,
            omega: x.omega,
            pitch: x.psi,
            pitch_rate: x.psi_dot_prev,
            theta,
            theta_dot: x.theta_dot,
            theta_ddot: x.theta_ddot,
            lateral_accel: x.v * x.omega,
            // (3)
            q_y: offset.q_y(
                &body,
                q_y_nonlinear(&body, x.v, x.omega, theta, x.theta_ddot),
                x.v,
                x.omega,
                theta,
                x.theta_ddot,
            ),
            tau: self.held.tau,
            payload_mass: bag.mass,
            payload_std: bag.std,
            payload_moment: bag.moment,
            payload_moment_std: bag.moment_std,
            sensor_seq: frame.header.seq,
            sensor_stamp_ns: frame.header.stamp_ns,
            validity: 0,
            ..StateEstimate::default()
        };
        // Nothing non-finite leaves: hold the last finite value and clear the group.
        let last = &self.last_out;
        let fields: [(&mut f64, f64, u32); 10] = [
            (&mut e.v, last.v, estimate_valid::ODOMETRY),
            (&mut e.omega, last.omega, estimate_valid::ODOMETRY),
            (&mut e.pitch, last.pitch, estimate_valid::PITCH),
            (&mut e.pitch_rate, last.pitch_rate, estimate_valid::PITCH),
            (&mut e.theta, last.theta, estimate_valid::ROLL),
            (&mut e.theta_dot, last.theta_dot, estimate_valid::ROLL),
            (&mut e.theta_ddot, last.theta_ddot, estimate_valid::ROLL),
            (
                &mut e.lateral_accel,
                last.lateral_accel,
                estimate_valid::LATERAL_ACCEL,
            ),
            (&mut e.q_y, last.q_y, estimate_valid::ZMP),
            (&mut e.tau, last.tau, estimate_valid::TORQUE),
        ];
        for (value, previous, bit) in fields {
            if !value.is_finite() {
                *value = previous;
                validity &= !bit;
            }
        }
        e.validity = validity;
        e.set_payload_status(bag.status());
        e.header.seq = self.seq;
        e.header.stamp_ns = frame.header.stamp_ns;
        e.header
            .set_valid(validity & estimate_valid::REQUIRED == estimate_valid::REQUIRED);
        self.last_out = e;
        e
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gain_and_wrap() {
        // 1 − e^{−1} for dt = T.
        assert!((gain(0.5, 0.5) - 0.632_120_558_828_557_7).abs() < 1e-15);
        assert!((gain(0.002, 0.5) - 0.003_992_010_66).abs() < 1e-11);
        assert_eq!(wrap(0.3), 0.3);
        assert!((wrap(3.0 * PI / 2.0) + PI / 2.0).abs() < 1e-12);
        assert!((wrap(-3.0 * PI / 2.0) - PI / 2.0).abs() < 1e-12);
        assert_eq!(wrap(PI), PI);
    }

    #[test]
    fn every_pdo_the_groups_read_is_in_used_pdos() {
        let mut pdos = 0;
        for (_, needs) in GROUPS {
            for (i, pdo) in input::PDO.iter().enumerate() {
                if needs & (1 << i) != 0 {
                    pdos |= pdo;
                }
            }
        }
        assert_eq!(pdos, USED_PDOS);
        assert_eq!(USED_PDOS & missing::WHEEL_LEFT_TPDO1, 0);
    }
}
