//! porter-control: the inner loops of Fig. 4 of the paper, as a functional core.
//!
//! - **WIP control**: speed PI (v_ref − v → pitch set-point ψ_ref, limited to
//!   `control.pitch_ref_limit`, conditional-integration anti-windup) → balance PD (pitch error,
//!   pitch rate → the common wheel torque τ_c = τ_L + τ_R), its gains those of the configured
//!   empty robot's closed pitch poles for the body with the bag the MPC plans with
//!   ([`balance_gains_of`]).
//! - **Yaw-rate control**: PI on ω_ref − ω → the differential torque τ_d (τ_R = τ_c/2 + τ_d,
//!   τ_L = τ_c/2 − τ_d). Balance has priority: τ_d gets what the per-wheel limit leaves; the
//!   integrator stops while τ_d is cut (anti-windup).
//! - **Roll 2-DOF control**: an internal reference model of (6), driven by θ_ref, gives θ_d, θ̇_d,
//!   θ̈_d; the posture torque is the inverse of (27) at θ̈_d with the measured θ, v·ω, ω² (the
//!   feed-forward, which cancels gravity and the lateral acceleration) plus a PD on θ − θ_d, θ̇ −
//!   θ̇_d. With the plant equal to (27) the tracking error obeys I ë + k_d ė + k_p e = 0
//!   (I = J + M h²), so θ follows (6) — what the MPC predicts with. The torque of a step acts
//!   `control.actuation_delay_periods` SYNC periods after the sensors sampled (canio sends it
//!   after the next SYNC, the drives apply it at the one after), so the feed-forward is the
//!   inverse of (27) at the state of then: θ̈_d from (6) run on that far (with the reference
//!   due by then), θ + L θ̇, and ω run toward ω_ref over L and the odometry filter's lag with
//!   `control.yaw_time_constant`. Evaluated now, it came 4 ms late: at a 15 kg bag's turn-in
//!   v ω grows 16 rad/s² × 12.4 kg·m of M h, and the PD made up 1–2 N·m of it (docs/payload.md).
//!   The PD acts on θ, θ̇ of the [`RollObserver`] ((27) run forward with the measured posture
//!   torque, pulled toward the estimate): the gyro's and the encoder's noise through the PD's
//!   gains was ~0.33 N·m (std) of posture torque, most of what the MPC's 1 N·m τ margin is for.
//!
//! The references (θ_ref, ω_ref) come from the MPC while its reference is valid and fresh (held
//! between its samples, as the paper's ZOH, each from where its plan starts: `plan_delay_ns`
//! after its sample); otherwise from the conventional (5) with a
//! rate-limited ω_ref (DEGRADED), its θ_ref moving from the last one applied toward (5) at the
//! rate S α its limits are derived for (no step when the MPC's lean is handed over) and its
//! ω_ref going at once as far as the turn whose (5) is the body's lean (no lean the MPC's
//! turn-in left is held up without its turn, [`FallbackLimits::omega_for_lean`]); a stale
//! motion command ramps v_ref and ω_ref to zero while balancing (SAFE_STOP). A stale, invalid
//! or non-finite estimate disables the drives.
//!
//! The watchdog's safety state ([`Controller::on_safety`]) narrows that choice while it is fresh:
//! DEGRADED → the conventional reference even with a fresh MPC reference (but for the reason
//! `payload-estimate-fault`: the MPC, planning with the robust design), SAFE_STOP → stopping,
//! EMERGENCY → drives disabled. A stale or missing safety state adds nothing (canio quick-stops
//! on it). Each reset the watchdog accepts (its `reset_count` grows) bumps the commands'
//! `fault_reset_request`, which makes canio clear its quick-stop latch.
//!
//! Time is an input (`now_ns`, CLOCK_MONOTONIC); nothing here allocates after [`Controller::new`].

pub mod tuning;

use core::time::Duration;

use nalgebra::{Matrix3, Vector3};
use porter_config::{Bounds, Config, MAX_ACTUATION_DELAY_PERIODS, Robot};
use porter_model::{DiscreteRollLoop, RollLoopModel, tau_nonlinear, theta_ref_conventional};
use porter_topics::{
    ActuatorCommand, MotionCommand, MpcReference, Rates, SAFETY_STATE, SafetyLevel, SafetyReason,
    SafetyState, StateEstimate, estimate_valid,
};

/// The error dynamics of the roll feedback: ω_e = this × ω_r (the (6) bandwidth).
/// `[control]` has no roll-gain keys; the gains follow from `[roll_loop]` and `[robot]`.
pub const ROLL_ERROR_BANDWIDTH_FACTOR: f64 = 2.0;
/// Damping ratio of the roll tracking-error dynamics.
pub const ROLL_ERROR_ZETA: f64 = 1.0;
/// Share of the MPC bounds (q_y, τ) the fallback reference may use (the rest covers the
/// linearisation, the yaw lag and the estimator).
pub const FALLBACK_MARGIN: f64 = 0.8;
/// The v_ref slew rate is this share of the steady acceleration g·tan(pitch_ref_limit) a lean
/// at the pitch set-point limit would give.
pub const V_ACCEL_SHARE: f64 = 0.5;
/// Largest |ω_ref| the fallback's static search looks at [rad/s].
const OMEGA_SEARCH_MAX: f64 = 2.0 * std::f64::consts::PI;
const OMEGA_SEARCH_STEP: f64 = 0.005;

/// Where θ_ref and ω_ref come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ReferenceSource {
    /// The MPC's reference, valid and fresh.
    Mpc,
    /// The conventional (5) with a rate-limited ω_ref (the MPC is stale or invalid): DEGRADED.
    Conventional,
    /// The motion command is stale (or none came yet): v_ref, ω_ref ramp to zero, balancing.
    Stopping,
    /// The estimate is stale, invalid or not finite: drives disabled, zero torque.
    Disabled,
}

impl ReferenceSource {
    pub const fn name(self) -> &'static str {
        match self {
            ReferenceSource::Mpc => "mpc",
            ReferenceSource::Conventional => "conventional",
            ReferenceSource::Stopping => "stopping",
            ReferenceSource::Disabled => "disabled",
        }
    }
}

/// A transition of the controller, for the shells to log (the core decides, the shell reports):
/// [`Controller::pop_event`], [`log_event`]. What happened since the last pop; a source that
/// changed twice in between is one change, from the first source to the last.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ControlEvent {
    /// The first enabled command: from here on every [`Controller::step`] gives a command.
    Armed,
    /// The reference source changed.
    SourceChanged {
        from: ReferenceSource,
        to: ReferenceSource,
        reason: &'static str,
    },
    /// The watchdog accepted a reset: the commands carry this new `fault_reset_request`.
    ResetRequested { fault_reset_request: u32 },
}

/// The events not popped yet, one slot per kind (no allocation).
#[derive(Debug, Clone, Copy, Default)]
struct PendingEvents {
    armed: bool,
    source: Option<(ReferenceSource, ReferenceSource, &'static str)>,
    reset: Option<u32>,
}

/// Logs a [`ControlEvent`] as the control process does (its shell and the in-process robot).
pub fn log_event(e: &ControlEvent) {
    match *e {
        ControlEvent::Armed => tracing::info!("first valid estimate: commanding the drives"),
        ControlEvent::SourceChanged { from, to, reason } => tracing::info!(
            from = from.name(),
            to = to.name(),
            reason,
            "reference source changed"
        ),
        ControlEvent::ResetRequested {
            fault_reset_request,
        } => tracing::warn!(
            fault_reset_request,
            "the watchdog accepted a reset: asking canio to clear its quick stop"
        ),
    }
}

/// All gains of the inner loops, SI units.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Gains {
    pub pitch_kp: f64,
    pub pitch_kd: f64,
    pub speed_kp: f64,
    pub speed_ki: f64,
    pub pitch_ref_limit: f64,
    pub yaw_kp: f64,
    pub yaw_ki: f64,
    /// L [m]: the speed loop feeds back v + L ψ̇, the velocity of the point whose acceleration
    /// the wheel torque does not move at once (see [`speed_feedback_length`]).
    pub speed_pitch_rate_length: f64,
    /// Roll PD on θ − θ_d [N·m/rad]: I ω_e².
    pub roll_kp: f64,
    /// Roll PD on θ̇ − θ̇_d [N·m·s/rad]: 2 ζ_e ω_e I.
    pub roll_kd: f64,
}

impl Gains {
    pub fn from_config(cfg: &Config) -> Gains {
        let c = &cfg.control;
        let p = &cfg.robot;
        let inertia = p.j + p.m * p.h * p.h;
        let w_e = ROLL_ERROR_BANDWIDTH_FACTOR * cfg.roll_loop.omega_r;
        Gains {
            pitch_kp: c.pitch_kp,
            pitch_kd: c.pitch_kd,
            speed_kp: c.speed_kp,
            speed_ki: c.speed_ki,
            pitch_ref_limit: c.pitch_ref_limit,
            yaw_kp: c.yaw_kp,
            yaw_ki: c.yaw_ki,
            speed_pitch_rate_length: speed_feedback_length(cfg),
            roll_kp: inertia * w_e * w_e,
            roll_kd: 2.0 * ROLL_ERROR_ZETA * w_e * inertia,
        }
    }
}

/// θ, θ̇ for the roll PD with less of the sensors' noise: (27) run forward from the measured
/// posture torque (the estimate's `tau`, the drive's torque actual) predicts θ̇ one step on,
/// (J + M h²) θ̈ = τ + h M g sin θ + h M (v ω + ω² h sin θ) cos θ + μ ρ − c θ̇, and the
/// estimate's θ̇ pulls the prediction back through a first-order gain at `rate_hz`; θ is the
/// prediction's integral pulled toward the estimate's θ at `angle_hz`. A complementary filter
/// whose fast path is the model: no lag while the model holds, the sensors' white noise cut to
/// √(k/(2 − k)) of itself (k = 1 − e^(−2π f dt); 10 Hz at 500 Hz: 0.25), and a torque the model
/// misses, δτ, costs a steady θ̇ error of (1 − k) dt δτ / (k I) (5 mrad/s per N·m with the
/// empty body). The model is the body the MPC plans with (the robust one until the bag is
/// identified). Measured on the whole robot: the τ control asks for with a 10 kg bag 5 cm
/// off the centre line 12.40 → 11.98 N·m, fig7's peak q_y 0.0693 → 0.0655 m (docs/payload.md).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RollObserver {
    /// 2π f [rad/s] of the θ̇ and θ corrections (0: off, the estimate passes through).
    rate_w: f64,
    angle_w: f64,
    /// c [N·m·s/rad]: the roll joint's viscous friction (27) leaves out
    /// (`payload.identifier.roll_damping`).
    damping: f64,
    /// (θ, θ̇) after the last step; None until the first (and after a reset).
    state: Option<(f64, f64)>,
    /// The control period [s] and the two gains over it (a step spanning missed periods
    /// computes its own).
    period: f64,
    gains: (f64, f64),
}

impl RollObserver {
    /// `rate_hz` 0: off. `period` [s]: the usual step.
    pub fn new(rate_hz: f64, angle_hz: f64, damping: f64, period: f64) -> Self {
        let rate_w = core::f64::consts::TAU * rate_hz;
        let angle_w = core::f64::consts::TAU * angle_hz;
        RollObserver {
            rate_w,
            angle_w,
            damping,
            state: None,
            period,
            gains: Self::gains_over(period, rate_w, angle_w),
        }
    }

    pub fn from_config(cfg: &Config) -> Self {
        Self::new(
            cfg.control.roll_observer_rate_hz,
            cfg.control.roll_observer_angle_hz,
            cfg.payload.identifier.roll_damping,
            1.0 / cfg.can.control_rate_hz,
        )
    }

    /// k = 1 − e^(−2π f dt) of the θ̇ and the θ correction.
    fn gains_over(dt: f64, rate_w: f64, angle_w: f64) -> (f64, f64) {
        (-(-dt * rate_w).exp_m1(), -(-dt * angle_w).exp_m1())
    }

    /// The next step starts from the estimate.
    pub fn reset(&mut self) {
        self.state = None;
    }

    /// One step `dt` [s] after the last with the estimate `e`; the body `robot` and the bag's
    /// lateral moment `lateral` as planned. Returns (θ [rad], θ̇ [rad/s]).
    pub fn step(
        &mut self,
        dt: f64,
        robot: &Robot,
        lateral: &porter_model::LateralMoment,
        e: &StateEstimate,
    ) -> (f64, f64) {
        if self.rate_w == 0.0 {
            return (e.theta, e.theta_dot);
        }
        let (theta, theta_dot) = self.state.unwrap_or((e.theta, e.theta_dot));
        // (27) solved for θ̈: tau_nonlinear at θ̈ = 0 is −(the right-hand side but τ).
        let inertia = robot.j + robot.m * robot.h * robot.h;
        let rest = tau_nonlinear(robot, e.v, e.omega, theta, 0.0)
            - lateral.torque(robot.g, e.v, e.omega, theta);
        let theta_ddot = (e.tau - rest - self.damping * theta_dot) / inertia;
        let (k_rate, k_angle) = if dt == self.period {
            self.gains
        } else {
            Self::gains_over(dt, self.rate_w, self.angle_w)
        };
        let predicted_rate = theta_dot + dt * theta_ddot;
        let rate = predicted_rate + k_rate * (e.theta_dot - predicted_rate);
        let predicted = theta + dt * 0.5 * (theta_dot + rate);
        let angle = predicted + k_angle * (e.theta - predicted);
        self.state = Some((angle, rate));
        (angle, rate)
    }
}

/// L of the speed feedback v + L ψ̇ [m].
///
/// Linearised at rest, the pitching body and the wheels obey [m_x, m_p l; m_p l, I_a] [v̇; ψ̈] =
/// [Σ/r; m_p g l ψ − Σ] (porter_model::plant). The common torque Σ moves v̇ by (I_a/r + m_p l)/det
/// and ψ̈ by −(m_x + m_p l/r)/det, so v̇ + L ψ̈ with L = (I_a + m_p l r)/(m_x r + m_p l) does not see
/// Σ at all: it depends on ψ only (7.4 m/s² per rad for porter). Feeding v + L ψ̇ back instead of v removes
/// the non-minimum-phase wheel kick-back (zeros at ±3.5 rad/s) from the speed loop, so the PI
/// can be several times faster. The mass properties are the robot's own, given in `[plant]`
/// (the simulator's model of it): the config has no other place for them. For the empty upper
/// body; control takes it for the body it plans with ([`speed_feedback_length_of`]).
pub fn speed_feedback_length(cfg: &Config) -> f64 {
    speed_feedback_length_of(&cfg.robot, &cfg.plant)
}

/// [`speed_feedback_length`] with the upper body `robot` ([`porter_model::with_payload`]: a bag
/// in the basket raises and weighs the pitching body). A bag's L kept at the empty body's left
/// v + L ψ̇ seeing the common torque, and the speed loop rang: 15 kg at 0.46 m moves L from
/// 0.590 to 0.683 m, and with 0.590 the robot's speed swung ±0.14 m/s (std) 1–3 s after fig7's
/// turn, ±0.013 with 0.683 (docs/payload.md).
pub fn speed_feedback_length_of(robot: &Robot, plant: &porter_config::Plant) -> f64 {
    let k = porter_model::plant::Lumped::new(robot, plant);
    let ml = k.m_p * k.l;
    let r = robot.r;
    (k.i_a + ml * r) / (k.m_x * r + ml)
}

/// The balance PD (`control.pitch_kp`, `pitch_kd`, given for the empty upper body `empty`) for
/// the upper body `robot` (a bag in the basket, [`porter_model::with_payload`]): the gains that
/// give its pitch, ψ̈ = a ψ − b Σ ([`porter_model::plant::Lumped::pitch_linear`]), the empty
/// robot's closed loop s² + b₀ k_d₀ s + (b₀ k_p₀ − a₀): k_p = (b₀ k_p₀ − a₀ + a) / b, k_d =
/// b₀ k_d₀ / b. A bag raises and weighs the pitching body (15 kg at 0.46 m: a 26.6 → 32.1
/// 1/s², b 0.765 → 0.652), and with the empty robot's gains its closed pitch loop was slower
/// and less damped: the speed rang in the turn (its std from t90 to the end of fig7's run
/// 0.0111 m/s with 10 kg, 0.0072 empty; 0.0072 with these gains; docs/payload.md).
pub fn balance_gains_of(
    empty: &Robot,
    robot: &Robot,
    plant: &porter_config::Plant,
    (kp0, kd0): (f64, f64),
) -> (f64, f64) {
    let pitch =
        |body: &Robot| porter_model::plant::Lumped::new(body, plant).pitch_linear(body.g, body.r);
    let ((a0, b0), (a, b)) = (pitch(empty), pitch(robot));
    ((b0 * kp0 - a0 + a) / b, b0 * kd0 / b)
}

/// What (6) does with a unit-slope ramp of θ_ref: the lag it settles to and the peak θ̈ at the
/// ramp's start (the impulse response's peak). Used to bound the fallback's rate limit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RampResponse {
    /// θ_ref − θ in the ramp's steady state, per unit slope [s] ((2ζ_r + 1)/ω_r).
    pub lag: f64,
    /// max |θ̈| per unit slope [1/s].
    pub theta_ddot_peak: f64,
}

impl RampResponse {
    /// Simulates the discretised (6) on a unit ramp for 20/ω_r.
    pub fn of(model: &DiscreteRollLoop, omega_r: f64) -> RampResponse {
        let n = (20.0 / omega_r / model.dt).ceil() as usize;
        let mut x = Vector3::zeros();
        let mut peak: f64 = 0.0;
        let mut t = 0.0;
        for _ in 0..n {
            // ZOH of the ramp at the step's midpoint: the exact ramp to first order.
            x = model.step(&x, t + model.dt / 2.0);
            t += model.dt;
            peak = peak.max(x[0].abs());
        }
        RampResponse {
            lag: t - x[2],
            theta_ddot_peak: peak,
        }
    }
}

/// A reference control may apply: valid, θ_ref and ω_ref finite.
fn usable(r: &MpcReference) -> bool {
    r.header.is_valid() && r.theta_ref.is_finite() && r.omega_ref.is_finite()
}

/// The DEGRADED / SAFE_STOP reference limits.
///
/// Quasi-static turn: ω ≈ ω_ref (the yaw loop is much faster than (6)) while θ follows
/// θ_ref = (5)(v, ω_ref) through (6). (5) makes q_y of (26) zero at θ = θ_ref, so with ω_ref
/// ramping at α the residual is what (6) lags: θ − θ_ref ≤ S α T_lag with S = |∂θ_ref/∂ω| ≤
/// v (h + r)/(h g) (its value at ω = 0) and T_lag = (2ζ_r + 1)/ω_r, plus c1·θ̈ with θ̈ ≤ S α ·
/// (peak of (6)'s impulse response) at the ramp's kinks. So by (26) and (28)
///   |q_y| ≤ (|c2| T_lag + c1 θ̈_pk) S α,
///   |τ|  ≤ τ_ss + (|c5| T_lag + c4 θ̈_pk) S α, τ_ss the steady torque of the turn,
/// with c2, c5 at the largest ω the fallback allows. α is the largest rate keeping both inside
/// FALLBACK_MARGIN of the MPC bounds. The largest |ω_ref| itself is where, with θ_ref clamped to
/// its bounds, the steady (3) and (27) reach that margin (found by a scan, cached per v).
#[derive(Debug, Clone)]
pub struct FallbackLimits {
    robot: Robot,
    bounds: Bounds,
    ramp: RampResponse,
    /// v_ref slew rate [m/s²].
    pub v_accel: f64,
    cached_v: f64,
    cached_omega_max: f64,
}

impl FallbackLimits {
    pub fn new(cfg: &Config, model: &DiscreteRollLoop) -> FallbackLimits {
        let mut f = FallbackLimits {
            robot: cfg.robot,
            bounds: cfg.mpc.bounds,
            ramp: RampResponse::of(model, cfg.roll_loop.omega_r),
            v_accel: V_ACCEL_SHARE * cfg.robot.g * cfg.control.pitch_ref_limit.tan(),
            cached_v: f64::NAN,
            cached_omega_max: 0.0,
        };
        f.omega_max(0.0);
        f
    }

    pub fn ramp(&self) -> RampResponse {
        self.ramp
    }

    /// θ_ref of (5), clamped to the MPC's θ_ref bounds (20).
    pub fn theta_ref(&self, v_ref: f64, omega_ref: f64) -> f64 {
        theta_ref_conventional(&self.robot, v_ref, omega_ref)
            .clamp(self.bounds.theta_ref_min, self.bounds.theta_ref_max)
    }

    fn q_y_limit(&self) -> f64 {
        FALLBACK_MARGIN * self.bounds.q_y_max.min(-self.bounds.q_y_min)
    }

    fn tau_limit(&self) -> f64 {
        FALLBACK_MARGIN * self.bounds.tau_max.min(-self.bounds.tau_min)
    }

    /// Steady turn at (v, ω) with θ = clamped (5): q_y by (3) and τ by (27), θ̈ = 0.
    pub fn steady(&self, v: f64, omega: f64) -> (f64, f64) {
        let theta = self.theta_ref(v, omega);
        (
            porter_model::q_y_nonlinear(&self.robot, v, omega, theta, 0.0),
            tau_nonlinear(&self.robot, v, omega, theta, 0.0),
        )
    }

    /// The largest |ω_ref| whose steady turn keeps q_y and τ inside the margin [rad/s].
    pub fn omega_max(&mut self, v: f64) -> f64 {
        let v = v.abs();
        if v == self.cached_v {
            return self.cached_omega_max;
        }
        let (ql, tl) = (self.q_y_limit(), self.tau_limit());
        let mut w = 0.0;
        while w + OMEGA_SEARCH_STEP <= OMEGA_SEARCH_MAX {
            let next = w + OMEGA_SEARCH_STEP;
            let (q, t) = self.steady(v, next);
            if q.abs() > ql || t.abs() > tl {
                break;
            }
            w = next;
        }
        self.cached_v = v;
        self.cached_omega_max = w;
        w
    }

    /// The ω_ref whose steady turn (5) leans θ at speed v [rad/s]: (5) solved for ω, the root
    /// of θ h ω² + v ω + θ a = 0 (a = h g/(h + r)) nearest zero; for a lean beyond the largest
    /// (5) gives at v, the ω of that one, ω² = a/h. None standing (v = 0): no turn leans.
    pub fn omega_for_lean(&self, v: f64, theta: f64) -> Option<f64> {
        if v == 0.0 || !v.is_finite() || !theta.is_finite() {
            return None;
        }
        if theta == 0.0 {
            return Some(0.0);
        }
        let p = &self.robot;
        let a = p.h * p.g / (p.h + p.r);
        let disc = v * v - 4.0 * theta * theta * p.h * a;
        if disc <= 0.0 {
            return Some(-(theta * v).signum() * (a / p.h).sqrt());
        }
        // The smaller root in its cancellation-free form.
        Some(-2.0 * theta * a / (v.abs() + disc.sqrt()) * v.signum())
    }

    /// S = v (h + r)/(h g), the largest |∂θ_ref/∂ω_ref| of (5) at speed v [rad per rad/s]: with
    /// ω_ref ramping at α, θ_ref moves at most S α (see the type's doc).
    pub fn theta_ref_slope(&self, v: f64) -> f64 {
        let p = &self.robot;
        v.abs() * (p.h + p.r) / (p.h * p.g)
    }

    /// The rate limit α of ω_ref at speed v [rad/s²] (see the type's doc).
    pub fn omega_rate(&mut self, v: f64) -> f64 {
        let v = v.abs();
        let w = self.omega_max(v);
        let p = &self.robot;
        let k = porter_model::OutputCoefficients::new(p, v, w * w);
        let slope = self.theta_ref_slope(v);
        if slope <= 0.0 {
            return f64::INFINITY;
        }
        // Steady torque over 0..=w (it peaks at ω = sqrt(g/(h+r)) unclamped).
        let w_peak = (p.g / (p.h + p.r)).sqrt().min(w);
        let tau_ss = self
            .steady(v, w_peak)
            .1
            .abs()
            .max(self.steady(v, w).1.abs());
        let k_q = (k.c2.abs() * self.ramp.lag + k.c1 * self.ramp.theta_ddot_peak) * slope;
        let k_t = (k.c5.abs() * self.ramp.lag + k.c4 * self.ramp.theta_ddot_peak) * slope;
        let a_q = self.q_y_limit() / k_q;
        let a_t = ((self.tau_limit() - tau_ss) / k_t).max(0.0);
        a_q.min(a_t)
    }
}

/// The loops' internal signals of the last step (diagnostics, plots, tests).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Terms {
    pub v_ref: f64,
    pub omega_ref: f64,
    pub theta_ref: f64,
    pub pitch_ref: f64,
    /// Reference model (6): θ_d, θ̇_d, θ̈_d.
    pub theta_d: f64,
    pub theta_dot_d: f64,
    pub theta_ddot_d: f64,
    /// Common and differential wheel torque as applied [N·m].
    pub tau_common: f64,
    pub tau_diff: f64,
    /// Roll feed-forward (inverse (27)) and feedback parts [N·m], before the clamp.
    pub tau_ff: f64,
    pub tau_fb: f64,
    /// The ω the feed-forward takes: its preview of ω where the torque acts [rad/s].
    pub omega_ff: f64,
    /// θ [rad], θ̇ [rad/s] the roll PD took ([`RollObserver`]).
    pub theta_fb: f64,
    pub theta_dot_fb: f64,
    pub speed_integral: f64,
    pub yaw_integral: f64,
}

/// The last reference, motion command and safety state applied (`header.seq`; 0: none yet) and
/// the safety state's arrival: what a command names of its step's inputs.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
struct AppliedInputs {
    reference_seq: u64,
    motion_seq: u64,
    safety_seq: u64,
    safety_rx_ns: u64,
}

#[derive(Debug, Clone, Copy)]
struct Stamped<T> {
    stamp_ns: u64,
    value: T,
}

/// The inner loops. See the crate doc.
#[derive(Debug, Clone)]
pub struct Controller {
    /// The upper body with the bag the MPC plans with (its reference's
    /// `planned_payload_mass`): what the roll feed-forward (27) inverts.
    robot: Robot,
    /// The bag's lateral moment the MPC plans with (`planned_payload_moment`): its moment
    /// −μ ρ the feed-forward adds.
    lateral: porter_model::LateralMoment,
    /// The empty upper body ([robot]), the basket's height and the heaviest bag allowed.
    body: Robot,
    /// The robot's own mass properties (`[plant]`), for the speed feedback's L of the planned
    /// body.
    plant: porter_config::Plant,
    basket_height: f64,
    max_payload: f64,
    gains: Gains,
    period: f64,
    wheel_limit: f64,
    posture_limit: f64,
    estimate_stale_ns: u64,
    reference_stale_ns: u64,
    motion_stale_ns: u64,
    max_steps: u32,
    bounds: Bounds,
    roll_model: DiscreteRollLoop,
    fallback: FallbackLimits,

    motion: Option<Stamped<(f64, f64)>>,
    reference: Option<Stamped<(f64, f64)>>,
    /// A valid MPC reference that arrived before its plan starts (`sample_ns +
    /// plan_delay_ns`), with that time: applied by the first step from then on.
    pending_reference: Option<(u64, MpcReference)>,
    /// The watchdog's level, stamped with its arrival.
    safety: Option<Stamped<(SafetyLevel, Option<SafetyReason>)>>,
    safety_stale_ns: u64,
    /// The watchdog's reset count last seen, and the counter the commands carry.
    safety_reset_count: Option<u32>,
    fault_reset_request: u32,
    reference_valid: bool,
    /// ω_ref of the last valid MPC reference: the yaw loop tracks it over the next Ts (10).
    omega_ref_prev_sample: Option<f64>,
    /// When the last valid reference's own ω_ref takes over from ω_ref[k−1] if no successor
    /// applied by then, and that ω_ref.
    omega_ref_own: Option<(u64, f64)>,
    /// Ts + mpc.max_plan_delay [ns].
    own_omega_after_ns: u64,

    source: ReferenceSource,
    reason: &'static str,
    engaged: bool,
    /// Control has sent its first enabled command ([`Controller::step`]).
    armed: bool,
    /// `sensor_seq` of the estimate the last control step was computed from.
    stepped_sensor_seq: u64,
    last_sensor_seq: u64,
    last_sensor_stamp_seen_ns: u64,
    /// The inputs applied so far, as every command names them (ActuatorCommand).
    inputs: AppliedInputs,
    events: PendingEvents,
    v_ref: f64,
    omega_ref: f64,
    speed_integral: f64,
    yaw_integral: f64,
    x_r: Vector3<f64>,
    /// θ_ref of the last step, whatever its source [rad]: where the fallback's starts.
    theta_ref_applied: f64,
    /// The actuation delay in control periods, and in seconds [s].
    actuation_periods: u32,
    actuation_delay: f64,
    /// θ̈_d that many steps of (6) on, as row 0 of A_rⁿ on x_r plus weights on the θ_ref of each
    /// step (row 0 of A_rⁿ⁻ⁱ b_r for step i): the n steps without stepping them.
    preview_state: [f64; 3],
    preview_input: [f64; MAX_ACTUATION_DELAY_PERIODS as usize],
    /// e^{−(L + the odometry filter's lag)/yaw_time_constant}: what is left of ω − ω_ref when
    /// the torque acts.
    omega_settle: f64,
    /// How long ω takes to follow ω_ref: the actuation delay and the yaw loop's time
    /// constant [s].
    yaw_lag: f64,
    terms: Terms,
    /// θ, θ̇ of the roll PD.
    roll_observer: RollObserver,
    /// `control.pitch_kp`, `pitch_kd`: the balance PD of the empty upper body.
    balance_empty: (f64, f64),
}

/// Row 0 of A_rⁿ, and row 0 of A_rⁿ⁻ⁱ b_r for i = 1..=n (zero beyond): θ̈ after n steps of
/// (6) from x with θ_ref u_i over step i is a·x + Σ d_i u_i.
fn roll_preview(
    model: &DiscreteRollLoop,
    n: usize,
) -> ([f64; 3], [f64; MAX_ACTUATION_DELAY_PERIODS as usize]) {
    let mut d = [0.0; MAX_ACTUATION_DELAY_PERIODS as usize];
    let mut power = Matrix3::identity();
    // A_rⁿ⁻ⁱ b_r for i = n, n−1, …, 1.
    for i in (0..n).rev() {
        d[i] = (power * model.b_r)[0];
        power = model.a_r * power;
    }
    ([power[(0, 0)], power[(0, 1)], power[(0, 2)]], d)
}

fn secs_to_ns(s: f64) -> u64 {
    (s * 1e9).round().max(0.0) as u64
}

fn toward(x: f64, target: f64, max_step: f64) -> f64 {
    x + (target - x).clamp(-max_step, max_step)
}

impl Controller {
    pub fn new(cfg: &Config) -> Controller {
        let c = &cfg.control;
        let period = 1.0 / cfg.can.control_rate_hz;
        let roll_model = RollLoopModel::new(&cfg.roll_loop).discretize(period);
        let fallback = FallbackLimits::new(cfg, &roll_model);
        // (Config validation keeps it at most MAX_ACTUATION_DELAY_PERIODS.)
        let actuation_periods = c.actuation_delay_periods.min(MAX_ACTUATION_DELAY_PERIODS);
        let (preview_state, preview_input) = roll_preview(&roll_model, actuation_periods as usize);
        // The estimate's ω lags the wheels' by the first-order odometry filter's τ.
        let omega_horizon = f64::from(actuation_periods) * period
            + 1.0 / (core::f64::consts::TAU * cfg.estimator.odometry_cutoff_hz);
        let omega_settle = (-omega_horizon / c.yaw_time_constant).exp();
        // Until the first reference: the bag the MPC starts planning with.
        let start_mass = match cfg.payload.design {
            porter_config::PayloadDesign::Nominal => 0.0,
            _ => cfg.payload.max_mass,
        };
        let mut controller = Controller {
            robot: cfg.robot,
            plant: cfg.plant,
            lateral: porter_model::LateralMoment {
                mu: 0.0,
                height: cfg.payload.basket_height,
            },
            body: cfg.robot,
            basket_height: cfg.payload.basket_height,
            max_payload: cfg.payload.max_mass,
            gains: Gains::from_config(cfg),
            balance_empty: (c.pitch_kp, c.pitch_kd),
            period,
            wheel_limit: c.wheel_torque_limit,
            posture_limit: c.posture_torque_limit,
            estimate_stale_ns: secs_to_ns(c.estimate_stale_periods * period),
            reference_stale_ns: secs_to_ns(c.reference_stale_samples * cfg.mpc.ts()),
            motion_stale_ns: secs_to_ns(c.motion_stale),
            max_steps: c.estimate_stale_periods.ceil().max(1.0) as u32,
            bounds: cfg.mpc.bounds,
            roll_model,
            fallback,
            motion: None,
            reference: None,
            pending_reference: None,
            safety: None,
            safety_stale_ns: SAFETY_STATE
                .spec()
                .stale_after_at_least(
                    &Rates::new(cfg.can.control_rate_hz, cfg.mpc.ts()),
                    Duration::from_secs_f64(cfg.watchdog.deadline_floor),
                )
                .map_or(0, |d| d.as_nanos() as u64),
            safety_reset_count: None,
            fault_reset_request: 0,
            reference_valid: false,
            omega_ref_prev_sample: None,
            omega_ref_own: None,
            own_omega_after_ns: secs_to_ns(cfg.mpc.ts() + cfg.mpc.max_plan_delay),
            source: ReferenceSource::Disabled,
            reason: "no estimate yet",
            engaged: false,
            armed: false,
            stepped_sensor_seq: 0,
            last_sensor_seq: 0,
            last_sensor_stamp_seen_ns: 0,
            inputs: AppliedInputs::default(),
            events: PendingEvents::default(),
            v_ref: 0.0,
            omega_ref: 0.0,
            speed_integral: 0.0,
            yaw_integral: 0.0,
            x_r: Vector3::zeros(),
            theta_ref_applied: 0.0,
            actuation_periods,
            actuation_delay: f64::from(actuation_periods) * period,
            preview_state,
            preview_input,
            omega_settle,
            yaw_lag: f64::from(actuation_periods) * period + c.yaw_time_constant,
            terms: Terms::default(),
            roll_observer: RollObserver::from_config(cfg),
        };
        controller.plan_with(start_mass);
        controller
    }

    /// The bag the MPC plans with [kg]: the upper body the feed-forward (27) inverts, and the
    /// speed feedback's L and the balance PD of that body.
    fn plan_with(&mut self, mass: f64) {
        self.robot = porter_model::with_payload(&self.body, mass, self.basket_height);
        self.gains.speed_pitch_rate_length = speed_feedback_length_of(&self.robot, &self.plant);
        (self.gains.pitch_kp, self.gains.pitch_kd) =
            balance_gains_of(&self.body, &self.robot, &self.plant, self.balance_empty);
    }

    pub fn gains(&self) -> &Gains {
        &self.gains
    }

    /// The control period [s].
    pub fn period(&self) -> f64 {
        self.period
    }

    pub fn fallback(&mut self) -> &mut FallbackLimits {
        &mut self.fallback
    }

    /// The source used by the last [`Controller::on_estimate`].
    pub fn source(&self) -> ReferenceSource {
        self.source
    }

    /// Why the last step used its source (one short phrase, for the log).
    pub fn reason(&self) -> &'static str {
        self.reason
    }

    pub fn terms(&self) -> &Terms {
        &self.terms
    }

    /// A new motion command (v_ref, ω_refc). An invalid or non-finite one is ignored (the last
    /// good one ages into "stale").
    pub fn on_motion(&mut self, _now_ns: u64, m: &MotionCommand) {
        self.inputs.motion_seq = m.header.seq;
        if m.header.is_valid() && m.v_ref.is_finite() && m.omega_refc.is_finite() {
            self.motion = Some(Stamped {
                stamp_ns: m.header.stamp_ns,
                value: (m.v_ref, m.omega_refc),
            });
        }
    }

    /// A new MPC reference (θ_ref, ω_ref), held until the next one. An invalid one switches to
    /// the conventional fallback at once.
    ///
    /// It applies when its plan starts: `plan_delay_ns` after its sample, the computation
    /// delay the MPC planned for (θ_ref[k−1] and ω_ref[k−1] until then); one that arrives
    /// later applies at once. So a step faster than the delay it planned for does not act
    /// early, and the plan's start is where the roll loop really switches.
    ///
    /// θ_ref[k] applies then; the yaw-rate loop tracks ω_ref[k−1], the previous sample's:
    /// the MPC predicts with (10) — over [kTs, (k+1)Ts) the yaw loop delivers ω_ref[k−1] — so
    /// the lean it plans comes before the turn rate that needs it. Tracking ω_ref[k] at once
    /// (this yaw loop is faster than Ts) brings the centripetal load a sample early, before the
    /// lean, and drives q_y and τ past the bounds the plan respected. With no successor
    /// applied Ts + `mpc.max_plan_delay` after its sample, the held reference turns at its own
    /// ω_ref[k]: by (10) the plan for the sample after it.
    pub fn on_reference(&mut self, now_ns: u64, r: &MpcReference) {
        // A reference still waiting is superseded: it applies now, before the new one.
        if let Some((_, p)) = self.pending_reference.take() {
            self.apply_reference(&p);
        }
        let ok = usable(r);
        let starts_ns = r.sample_ns.saturating_add(r.plan_delay_ns);
        if ok && r.plan_delay_ns > 0 && now_ns < starts_ns {
            self.pending_reference = Some((starts_ns, *r));
        } else {
            self.apply_reference(r);
        }
    }

    /// The pending reference, once its plan has started.
    fn apply_due_reference(&mut self, now_ns: u64) {
        if let Some((starts_ns, r)) = self.pending_reference
            && now_ns >= starts_ns
        {
            self.pending_reference = None;
            self.apply_reference(&r);
        }
    }

    fn apply_reference(&mut self, r: &MpcReference) {
        self.inputs.reference_seq = r.header.seq;
        let ok = usable(r);
        self.reference_valid = ok;
        // By (10) the yaw loop delivers ω_ref[k] over the next sample: when no successor has
        // applied by then (the next sample, with the longest plan delay), the held reference
        // is the plan's u[k] held, ω_ref[k] included. Timed from its sample, not from its
        // arrival: a replay of the recorded inputs reproduces every step.
        self.omega_ref_own = ok.then_some((
            r.sample_ns.saturating_add(self.own_omega_after_ns),
            r.omega_ref,
        ));
        let omega_prev = match self.omega_ref_prev_sample {
            Some(w) if ok => w,
            _ => r.omega_ref,
        };
        self.omega_ref_prev_sample = ok.then_some(r.omega_ref);
        let m = r.planned_payload_mass;
        if ok && m.is_finite() && (0.0..=self.max_payload).contains(&m) {
            self.plan_with(m);
        }
        if ok && r.planned_payload_moment.is_finite() {
            self.lateral.mu = r.planned_payload_moment;
        }
        self.reference = Some(Stamped {
            stamp_ns: r.header.stamp_ns,
            value: (r.theta_ref, omega_prev),
        });
    }

    /// The upper body the roll feed-forward inverts (27) for.
    pub fn planned_robot(&self) -> &Robot {
        &self.robot
    }

    /// The bag's lateral moment μ [kg·m] whose moment the feed-forward cancels.
    pub fn planned_lateral_moment(&self) -> f64 {
        self.lateral.mu
    }

    /// The watchdog's safety state. Its level applies while fresh (see the crate doc); a grown
    /// `reset_count` bumps `fault_reset_request` (the first state seen only sets the baseline).
    pub fn on_safety(&mut self, now_ns: u64, s: &SafetyState) {
        self.inputs.safety_seq = s.header.seq;
        self.inputs.safety_rx_ns = now_ns;
        self.safety = Some(Stamped {
            stamp_ns: now_ns,
            value: (s.effective_level(), s.reason()),
        });
        if s.header.is_valid()
            && self
                .safety_reset_count
                .replace(s.reset_count)
                .is_some_and(|c| c != s.reset_count)
        {
            self.fault_reset_request = self.fault_reset_request.wrapping_add(1);
            self.events.reset = Some(self.fault_reset_request);
        }
    }

    /// The fresh safety level and its reason, if any.
    fn safety_level(&self, now_ns: u64) -> Option<(SafetyLevel, Option<SafetyReason>)> {
        self.safety
            .filter(|s| now_ns.saturating_sub(s.stamp_ns) <= self.safety_stale_ns)
            .map(|s| s.value)
    }

    /// The `fault_reset_request` counter the commands carry.
    pub fn fault_reset_request(&self) -> u32 {
        self.fault_reset_request
    }

    fn disabled(&mut self, e: &StateEstimate, reason: &'static str) -> ActuatorCommand {
        self.source = ReferenceSource::Disabled;
        self.reason = reason;
        self.engaged = false;
        self.speed_integral = 0.0;
        self.yaw_integral = 0.0;
        self.roll_observer.reset();
        self.terms = Terms::default();
        let mut cmd = ActuatorCommand {
            sensor_seq: e.sensor_seq,
            sensor_stamp_ns: e.sensor_stamp_ns,
            enable: 0,
            fault_reset_request: self.fault_reset_request,
            ..ActuatorCommand::default()
        };
        // Valid: control vouches for "disable, zero torque".
        cmd.header.set_valid(true);
        cmd
    }

    fn estimate_finite(e: &StateEstimate) -> bool {
        [e.v, e.omega, e.pitch, e.pitch_rate, e.theta, e.theta_dot]
            .iter()
            .all(|x| x.is_finite())
    }

    /// The command to publish when the process stops: drives disabled, zero torque, tagged
    /// with the last estimate seen. Leaves the controller disengaged.
    /// It is no step: its `step_ns` is 0.
    pub fn final_command(&mut self) -> ActuatorCommand {
        let e = StateEstimate {
            sensor_seq: self.last_sensor_seq,
            sensor_stamp_ns: self.last_sensor_stamp_seen_ns,
            ..StateEstimate::default()
        };
        let from = self.source;
        let cmd = self.disabled(&e, "shutdown");
        self.note_source_change(from);
        self.naming_inputs(cmd, 0)
    }

    /// Records a change of the source since `from` for [`Controller::pop_event`].
    fn note_source_change(&mut self, from: ReferenceSource) {
        if self.source != from {
            let first = self.events.source.map_or(from, |(f, _, _)| f);
            self.events.source = Some((first, self.source, self.reason));
        }
    }

    /// `cmd` with the inputs of its step named (ActuatorCommand's doc).
    fn naming_inputs(&self, mut cmd: ActuatorCommand, step_ns: u64) -> ActuatorCommand {
        let i = self.inputs;
        cmd.step_ns = step_ns;
        cmd.reference_seq = i.reference_seq;
        cmd.pending_reference_seq = self.pending_reference.map_or(0, |(_, r)| r.header.seq);
        cmd.motion_seq = i.motion_seq;
        cmd.safety_seq = i.safety_seq;
        cmd.safety_rx_ns = i.safety_rx_ns;
        cmd
    }

    /// One step as the control process runs it: [`Controller::on_estimate`]'s command, or
    /// `None` while control is silent — until its first enabled command. canio gives enabled
    /// drives 0 N·m until a first command arrives but latches a quick stop on a disabled one
    /// (which then needs a reset), and control starts before the estimate settles, so its
    /// first commands are disabled. The process, the in-process whole robot and the replay
    /// step through this one rule.
    pub fn step(&mut self, now_ns: u64, e: &StateEstimate) -> Option<ActuatorCommand> {
        let from = self.source;
        let cmd = self.on_estimate(now_ns, e);
        if !self.armed && cmd.is_enabled() {
            self.armed = true;
            self.events.armed = true;
        }
        self.note_source_change(from);
        self.armed.then_some(cmd)
    }

    /// The next transition since the last pop (armed first, then the source, then a reset).
    pub fn pop_event(&mut self) -> Option<ControlEvent> {
        let ev = &mut self.events;
        if core::mem::take(&mut ev.armed) {
            return Some(ControlEvent::Armed);
        }
        if let Some((from, to, reason)) = ev.source.take() {
            // Back where it was since the last pop: nothing to report.
            if from != to {
                return Some(ControlEvent::SourceChanged { from, to, reason });
            }
        }
        ev.reset
            .take()
            .map(|fault_reset_request| ControlEvent::ResetRequested {
                fault_reset_request,
            })
    }

    /// Whether control has sent its first enabled command: from then on every
    /// [`Controller::step`] gives a command.
    pub fn armed(&self) -> bool {
        self.armed
    }

    /// One control step: one command per estimate (published or not: [`Controller::step`]),
    /// naming the inputs it was computed from.
    pub fn on_estimate(&mut self, now_ns: u64, e: &StateEstimate) -> ActuatorCommand {
        self.apply_due_reference(now_ns);
        let cmd = self.control_step(now_ns, e);
        self.naming_inputs(cmd, now_ns)
    }

    /// θ̈_d, θ and ω when this step's torque acts, `actuation_delay_periods` on: (6) stepped on
    /// with θ_ref (the pending MPC reference's from its start), θ + L θ̇, and ω run toward the
    /// ω_ref the yaw loop tracks as a first-order lag over L and the odometry filter's lag.
    fn at_actuation(
        &self,
        now_ns: u64,
        source: ReferenceSource,
        theta_ref: f64,
        e: &StateEstimate,
    ) -> (f64, f64, f64) {
        let period_ns = secs_to_ns(self.period);
        // (Only a usable reference is ever pending: on_reference.)
        let pending = match &self.pending_reference {
            Some((starts_ns, r)) if source == ReferenceSource::Mpc => Some((
                *starts_ns,
                r.theta_ref
                    .clamp(self.bounds.theta_ref_min, self.bounds.theta_ref_max),
            )),
            _ => None,
        };
        let [a0, a1, a2] = self.preview_state;
        let mut theta_ddot = a0 * self.x_r[0] + a1 * self.x_r[1] + a2 * self.x_r[2];
        let n = self.actuation_periods as usize;
        for (i, d) in self.preview_input[..n].iter().enumerate() {
            let at_ns = now_ns.saturating_add((i as u64 + 1) * period_ns);
            let target = match pending {
                Some((starts_ns, theta)) if at_ns >= starts_ns => theta,
                _ => theta_ref,
            };
            theta_ddot += d * target;
        }
        let theta = e.theta + self.actuation_delay * e.theta_dot;
        let omega = self.omega_ref + (e.omega - self.omega_ref) * self.omega_settle;
        (theta_ddot, theta, omega)
    }

    fn control_step(&mut self, now_ns: u64, e: &StateEstimate) -> ActuatorCommand {
        self.last_sensor_seq = e.sensor_seq;
        self.last_sensor_stamp_seen_ns = e.sensor_stamp_ns;
        if !e.header.is_valid() || !e.has(estimate_valid::REQUIRED) {
            return self.disabled(e, "estimate invalid");
        }
        if !Self::estimate_finite(e) {
            return self.disabled(e, "estimate not finite");
        }
        if e.header.age_ns(now_ns) > self.estimate_stale_ns {
            return self.disabled(e, "estimate stale");
        }
        let (safety, safety_reason) = self.safety_level(now_ns).unzip();
        if safety == Some(SafetyLevel::Emergency) {
            return self.disabled(e, "safety state EMERGENCY");
        }

        // Steps of the control grid since the last estimate (a missed one still advances the
        // reference model and the integrators by its period). Counted by the sensor frames'
        // sequence numbers: canio publishes one frame per SYNC, complete or closed incomplete
        // (docs/canio.md), so they count SYNC periods exactly. Their stamps are publication
        // times: a cycle closed incomplete is stamped at the next SYNC and its successor ~1 ms
        // later, and rounding the stamps advanced (6) three steps over two periods, a 4.6 N·m
        // kick of the posture torque in the turn (seen on the instruction-count rig).
        let steps = if self.engaged && e.sensor_seq > self.stepped_sensor_seq {
            let n = (e.sensor_seq - self.stepped_sensor_seq).min(u64::from(self.max_steps));
            n as u32
        } else {
            1
        };
        if !self.engaged {
            // Bumpless start: the references and (6) begin where the robot is.
            self.engaged = true;
            self.v_ref = e.v;
            self.omega_ref = e.omega;
            self.speed_integral = 0.0;
            self.yaw_integral = 0.0;
            self.x_r = Vector3::new(0.0, e.theta_dot, e.theta);
            self.theta_ref_applied = e.theta;
        }
        self.stepped_sensor_seq = e.sensor_seq;
        let dt = f64::from(steps) * self.period;

        // Source and references.
        let motion = self
            .motion
            .filter(|m| now_ns.saturating_sub(m.stamp_ns) <= self.motion_stale_ns);
        let reference = self.reference.filter(|r| {
            self.reference_valid && now_ns.saturating_sub(r.stamp_ns) <= self.reference_stale_ns
        });
        let (source, reason) = match (motion, reference) {
            (None, _) if self.motion.is_none() => (ReferenceSource::Stopping, "no motion command"),
            (None, _) => (ReferenceSource::Stopping, "motion command stale"),
            (Some(_), Some(_)) => (ReferenceSource::Mpc, "MPC reference fresh"),
            (Some(_), None) if self.reference.is_none() => {
                (ReferenceSource::Conventional, "no MPC reference")
            }
            (Some(_), None) if !self.reference_valid => {
                (ReferenceSource::Conventional, "MPC reference invalid")
            }
            (Some(_), None) => (ReferenceSource::Conventional, "MPC reference stale"),
        };
        let (source, reason) = match (safety, source) {
            (Some(SafetyLevel::SafeStop), _) => {
                (ReferenceSource::Stopping, "safety state SAFE_STOP")
            }
            // The bag's estimate at fault: the MPC plans with the robust design already (the
            // estimate is not confident), which holds the bounds for any bag up to the maximum;
            // (5) knows no bag (docs/payload.md).
            (Some(SafetyLevel::Degraded), ReferenceSource::Mpc)
                if safety_reason == Some(Some(SafetyReason::PayloadEstimateFault)) =>
            {
                (
                    ReferenceSource::Mpc,
                    "safety state DEGRADED for the bag estimate: the MPC plans robust",
                )
            }
            (Some(SafetyLevel::Degraded), ReferenceSource::Mpc) => {
                (ReferenceSource::Conventional, "safety state DEGRADED")
            }
            _ => (source, reason),
        };
        let motion = motion.filter(|_| source != ReferenceSource::Stopping);
        self.source = source;
        self.reason = reason;
        let (v_target, omega_target) = motion.map_or((0.0, 0.0), |m| m.value);
        self.v_ref = toward(self.v_ref, v_target, self.fallback.v_accel * dt);
        let v_for_limits = self.v_ref.abs().max(v_target.abs());
        let theta_ref = match (source, reference) {
            (ReferenceSource::Mpc, Some(r)) => {
                let (theta_ref, omega_prev) = r.value;
                self.omega_ref = match self.omega_ref_own {
                    Some((after_ns, own)) if now_ns >= after_ns => own,
                    _ => omega_prev,
                };
                theta_ref.clamp(self.bounds.theta_ref_min, self.bounds.theta_ref_max)
            }
            _ => {
                let omega_max = self.fallback.omega_max(v_for_limits);
                let alpha = self.fallback.omega_rate(v_for_limits);
                let target = if source == ReferenceSource::Stopping {
                    0.0
                } else {
                    omega_target.clamp(-omega_max, omega_max)
                };
                let ramped = toward(self.omega_ref, target, alpha * dt);
                // The lean leads, the turn follows (as the MPC plans it): toward the target,
                // ω_ref goes at once as far as the turn whose (5) is the lean (6) will hold
                // once ω has followed, θ_d + L θ̇_d (L the yaw lag), never faster. A body
                // leaning ahead of its turn rate is held up by torque the turn would cancel.
                // Handed over mid-turn-in (the MPC dying 0.1 s into fig7's turn with 15 kg:
                // the body leaning, ω_ref the counter-steer), the rate limit alone left the
                // lean unbalanced and asked for 14.45 N·m (docs/payload.md).
                let lean_ahead = self.x_r[2] + self.yaw_lag * self.x_r[1];
                let balanced = (source != ReferenceSource::Stopping)
                    .then(|| self.fallback.omega_for_lean(self.v_ref, lean_ahead))
                    .flatten();
                self.omega_ref = match balanced {
                    None => ramped,
                    Some(b) if target >= ramped => ramped.max(b.min(target)),
                    Some(b) => ramped.min(b.max(target)),
                };
                // Bumpless: from the θ_ref applied last (the MPC's, when it just went) toward (5)
                // no faster than the ramp the limits are derived for, S α. Stepping to (5) mid-
                // turn, with (6) mid-transient toward the MPC's lean, asked a 15 kg bag's body
                // for 19.9 N·m (docs/payload.md).
                let rate = self.fallback.theta_ref_slope(v_for_limits) * alpha;
                let conventional = self.fallback.theta_ref(self.v_ref, self.omega_ref);
                if rate.is_finite() {
                    toward(self.theta_ref_applied, conventional, rate * dt)
                } else {
                    conventional
                }
            }
        };
        self.theta_ref_applied = theta_ref;

        // Roll reference model (6), θ_ref held over the steps.
        for _ in 0..steps {
            self.x_r = self.roll_model.step(&self.x_r, theta_ref);
        }
        let (theta_ddot_d, theta_dot_d, theta_d) = (self.x_r[0], self.x_r[1], self.x_r[2]);

        let g = self.gains;
        // WIP: speed PI → pitch set-point (anti-windup: no integration into the limit).
        let e_v = self.v_ref - (e.v + g.speed_pitch_rate_length * e.pitch_rate);
        let pitch_ref_raw = g.speed_kp * e_v + g.speed_ki * self.speed_integral;
        let pitch_ref = pitch_ref_raw.clamp(-g.pitch_ref_limit, g.pitch_ref_limit);
        if pitch_ref == pitch_ref_raw || pitch_ref_raw.signum() != e_v.signum() {
            self.speed_integral += e_v * dt;
        }
        // Balance PD → common torque (both wheels), limited to what the wheels can give.
        let tau_common = (g.pitch_kp * (e.pitch - pitch_ref) + g.pitch_kd * e.pitch_rate)
            .clamp(-2.0 * self.wheel_limit, 2.0 * self.wheel_limit);
        let half = tau_common / 2.0;
        // Yaw PI → differential torque, inside what the wheel limit leaves.
        let e_w = self.omega_ref - e.omega;
        let tau_diff_raw = g.yaw_kp * e_w + g.yaw_ki * self.yaw_integral;
        let room = self.wheel_limit - half.abs();
        let tau_diff = tau_diff_raw.clamp(-room, room);
        if tau_diff == tau_diff_raw || tau_diff_raw.signum() != e_w.signum() {
            self.yaw_integral += e_w * dt;
        }

        // Roll 2-DOF: inverse of (27) where the torque will act (the crate doc), plus PD on
        // the error now.
        let (theta_ddot_a, theta_a, omega_a) = self.at_actuation(now_ns, source, theta_ref, e);
        // A bag off the centre line: its moment μ ρ on the right of (27), cancelled.
        let tau_ff = tau_nonlinear(&self.robot, e.v, omega_a, theta_a, theta_ddot_a)
            - self.lateral.torque(self.robot.g, e.v, omega_a, theta_a);
        let (theta, theta_dot) = self.roll_observer.step(dt, &self.robot, &self.lateral, e);
        let tau_fb = -g.roll_kp * (theta - theta_d) - g.roll_kd * (theta_dot - theta_dot_d);
        let posture = (tau_ff + tau_fb).clamp(-self.posture_limit, self.posture_limit);

        let wheel_left = (half - tau_diff).clamp(-self.wheel_limit, self.wheel_limit);
        let wheel_right = (half + tau_diff).clamp(-self.wheel_limit, self.wheel_limit);
        self.terms = Terms {
            v_ref: self.v_ref,
            omega_ref: self.omega_ref,
            theta_ref,
            pitch_ref,
            theta_d,
            theta_dot_d,
            theta_ddot_d,
            tau_common,
            tau_diff,
            tau_ff,
            tau_fb,
            omega_ff: omega_a,
            theta_fb: theta,
            theta_dot_fb: theta_dot,
            speed_integral: self.speed_integral,
            yaw_integral: self.yaw_integral,
        };
        let cmd = ActuatorCommand {
            wheel_left_torque: wheel_left,
            wheel_right_torque: wheel_right,
            posture_torque: posture,
            sensor_seq: e.sensor_seq,
            sensor_stamp_ns: e.sensor_stamp_ns,
            enable: 1,
            fault_reset_request: self.fault_reset_request,
            ..ActuatorCommand::default()
        };
        if cmd.torques_finite() {
            let mut cmd = cmd;
            cmd.header.set_valid(true);
            cmd
        } else {
            self.disabled(e, "torque not finite")
        }
    }
}
