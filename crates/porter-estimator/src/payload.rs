//! The payload identifier: the bag's mass by recursive least squares on the roll equation (27).
//!
//! (27), with the roll joint's viscous friction b_θ θ̇ (which the paper leaves out), is linear
//! in p = [J + M h², M h, M h²]: τ − b_θ θ̇ = p·φ, φ = [θ̈, −(g sin θ + v ω cos θ),
//! −ω² sin θ cos θ] ([`porter_model::RollParameters`]). A bag of mass m at the basket's known
//! height z adds m·[z², z, z²], so with p₀ the empty upper body's (Table I)
//!
//! ```text
//! y = τ − b_θ θ̇ − p₀·φ = m·ψ,   ψ = z²·(φ₁ + φ₃) + z·φ₂   [N·m/kg]
//! ```
//!
//! one parameter, known position: it converges within a fraction of a second of any roll
//! motion (a 3-parameter fit needs much longer and does not converge in straight driving: M h²
//! is excited only through ω² sin θ; see docs/payload.md).
//!
//! - **Filters.** Every signal of (27) goes through the same filter F(s) = a² / (s + a)²
//!   (a = 2π·`filter_cutoff_hz`), so the filtered signals obey the same linear relation (F is
//!   linear and (27) holds at each instant): θ̇, the products in φ₂ and φ₃, and τ. θ̈ is never
//!   differentiated numerically: F[θ̈] = s·F[θ̇] is the filter's second state. Each filter is
//!   discretised exactly (zero-order hold over the step, cached per step length).
//! - **Excitation test.** A sample updates the estimate only when |ψ| ≥ `min_excitation`
//!   (standing upright, driving straight: ψ ≈ 0 and y is noise). The filters settle for 6/a
//!   after a reset before the first update (their start transient breaks the relation).
//! - **Least squares.** Scalar RLS with exponential forgetting λ = exp(−dt / `forgetting_time`)
//!   applied on informative samples only (no information, nothing forgotten), the variance
//!   P [kg²] capped at the prior's `prior_std²`. The residual's variance σ² is an exponential
//!   average (same time constant) floored at `noise_floor²`; the filtered residual is coloured
//!   (correlation time ~ 2/a), so one sample weighs dt·a/2 of an independent one: R = σ² /
//!   min(1, dt·a/2).
//! - **Confidence** ([`PayloadEstimate::confident`]): at least `min_updates` informative samples
//!   since the last reset, std = √P ≤ `confident_std`, the last informative sample at most
//!   `max_info_age` ago, plausible (within [0, `max_mass`] widened by 3 std and
//!   [`PLAUSIBLE_MARGIN_KG`]) and not diverging.
//! - **Faults** ([`PayloadEstimate::status`]): an implausible estimate (judged after
//!   `min_updates` informative samples, as the confidence), or one whose data keep
//!   failing to fit it ([`DIVERGE_CHANGES`] change resets within [`DIVERGE_WINDOW_S`]: not a
//!   bag put in while driving, which is one, but a model that does not hold — a bag higher
//!   than the basket, sliding in it, a roll drive that does not deliver its torque) is
//!   reported as such; a diverging estimate goes back to the prior and stays diverging until
//!   the bag is forgotten (the next standstill); the watchdog goes DEGRADED on it and the MPC
//!   plans with the robust design meanwhile.
//! - **Forgetting a bag.** Standing still for `standstill_forget` (|v| < 0.05 m/s, |ω| < 0.05
//!   rad/s), a bag may be put in or taken out: the estimate goes back to the prior (the robust
//!   design holds until the next identification), once per standstill; the standstill ends
//!   when the robot moves (|v| > 0.2 m/s or |ω| > 0.2 rad/s).
//!
//! Allocation-free, never panics, a non-finite input is ignored (counted).

use core::f64::consts::TAU;

use porter_config::Config;
use porter_model::RollParameters;
use porter_topics::PayloadStatus;

/// |v| [m/s] and |ω| [rad/s] below these: the robot stands still; a standstill ends only
/// beyond the MOVING ones (a balancing robot's v wobbles around 0 by a few cm/s).
const STILL_V: f64 = 0.05;
const STILL_OMEGA: f64 = 0.05;
const MOVING_V: f64 = 0.2;
const MOVING_OMEGA: f64 = 0.2;
/// An estimate further than this many standard deviations, plus the margin [kg], outside
/// [0, max_mass] is implausible. The margin is the identification's own tolerance (0.5 kg,
/// docs/payload.md): the std says how well the data pin the fit down, not how well (27) fits
/// the robot; the empty robot read −0.14 ± 0.05 kg in the live fast-20ms turn.
const PLAUSIBLE_SIGMAS: f64 = 3.0;
pub const PLAUSIBLE_MARGIN_KG: f64 = 0.5;
/// The normalised innovation's averaging time [s] and the level that means a change.
const CHANGE_TIME_S: f64 = 0.1;
const CHANGE_NIS: f64 = 25.0;
/// This many change resets within this time [s]: the estimate is diverging (a fault), goes
/// back to the prior and is not confident again until the bag is forgotten (the next
/// standstill, a reset): a model that does not fit can fit again in one motion and still be
/// wrong in the next (a bag 0.1 m higher than the basket read 6.9 kg for 5 kg in the wiggle
/// and 1.9 kg, confident, after a turn). A bag put in or taken out while driving is one
/// change; two within 2 s were, in every run measured, a model that does not fit
/// (docs/payload.md).
pub const DIVERGE_CHANGES: usize = 2;
pub const DIVERGE_WINDOW_S: f64 = 2.0;

/// What the identifier needs from the configuration.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PayloadParams {
    /// The empty upper body's p₀ (Table I).
    pub p0: RollParameters,
    /// g [m/s²].
    pub g: f64,
    /// z [m], the basket's height above the roll axis.
    pub z: f64,
    /// b_θ [N·m·s/rad].
    pub roll_damping: f64,
    /// a = 2π f_c [rad/s].
    pub a: f64,
    pub forgetting_time: f64,
    pub min_excitation: f64,
    /// Prior mean [kg] (max_mass / 2) and standard deviation [kg].
    pub prior_mean: f64,
    pub prior_std: f64,
    pub noise_floor: f64,
    pub min_updates: u32,
    pub confident_std: f64,
    pub max_info_age: f64,
    pub max_mass: f64,
    pub standstill_forget: f64,
}

impl PayloadParams {
    pub fn from_config(cfg: &Config) -> Self {
        let id = &cfg.payload.identifier;
        Self {
            p0: RollParameters::of(&cfg.robot),
            g: cfg.robot.g,
            z: cfg.payload.basket_height,
            roll_damping: id.roll_damping,
            a: TAU * id.filter_cutoff_hz,
            forgetting_time: id.forgetting_time,
            min_excitation: id.min_excitation,
            prior_mean: 0.5 * cfg.payload.max_mass,
            prior_std: id.prior_std,
            noise_floor: id.noise_floor,
            min_updates: id.min_updates,
            confident_std: id.confident_std,
            max_info_age: id.max_info_age,
            max_mass: cfg.payload.max_mass,
            standstill_forget: id.standstill_forget,
        }
    }
}

/// One instant of the roll equation's signals, SI units.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct RollSample {
    pub theta: f64,
    pub theta_dot: f64,
    pub v: f64,
    pub omega: f64,
    /// The posture actuator's torque [N·m].
    pub tau: f64,
}

/// What the identifier knows now.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PayloadEstimate {
    /// The bag's mass [kg] (the prior's mean until the first informative sample).
    pub mass: f64,
    /// Its standard deviation [kg].
    pub std: f64,
    /// Time since the last informative sample [s] (infinite: none since the reset).
    pub info_age_s: f64,
    /// Informative samples since the last reset.
    pub informative_updates: u32,
    /// Within [0, max_mass] widened by 3 std and [`PLAUSIBLE_MARGIN_KG`] (or fewer than
    /// `min_updates` informative samples since the last reset or change: not judged yet).
    pub plausible: bool,
    /// Good to plan with (see the module docs).
    pub confident: bool,
    /// [`DIVERGE_CHANGES`] change resets within [`DIVERGE_WINDOW_S`] since the bag was last
    /// forgotten.
    pub diverging: bool,
    /// The residual's standard deviation σ [N·m].
    pub residual_std: f64,
}

impl PayloadEstimate {
    /// What StateEstimate carries of it: a fault first (diverging, then implausible), then
    /// confident or still identifying.
    pub fn status(&self) -> PayloadStatus {
        if self.diverging {
            PayloadStatus::Diverging
        } else if !self.plausible {
            PayloadStatus::Implausible
        } else if self.confident {
            PayloadStatus::Confident
        } else {
            PayloadStatus::Identifying
        }
    }
}

/// The filter a² / (s + a)² as two states, x₁ = F[u], x₂ = s·F[u], discretised exactly.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
struct Svf {
    x1: f64,
    x2: f64,
}

/// e^{A dt} and its input column for A = [[0, 1], [−a², −2a]], B = [0, a²].
#[derive(Debug, Clone, Copy, Default, PartialEq)]
struct Zoh {
    dt: f64,
    phi: [[f64; 2]; 2],
    gamma: [f64; 2],
}

impl Zoh {
    fn new(a: f64, dt: f64) -> Self {
        let e = (-a * dt).exp();
        let phi = [
            [e * (1.0 + a * dt), e * dt],
            [-e * a * a * dt, e * (1.0 - a * dt)],
        ];
        // Γ = A⁻¹ (Φ − I) B: with M = Φ − I, Γ = [−2a M₀₁ − M₁₁, a² M₀₁].
        let (m01, m11) = (phi[0][1], phi[1][1] - 1.0);
        Self {
            dt,
            phi,
            gamma: [-2.0 * a * m01 - m11, a * a * m01],
        }
    }
}

impl Svf {
    fn step(&mut self, z: &Zoh, u: f64) {
        let (x1, x2) = (self.x1, self.x2);
        self.x1 = z.phi[0][0] * x1 + z.phi[0][1] * x2 + z.gamma[0] * u;
        self.x2 = z.phi[1][0] * x1 + z.phi[1][1] * x2 + z.gamma[1] * u;
    }

    /// At rest at `u` (the filter's steady state).
    fn hold(u: f64) -> Self {
        Self { x1: u, x2: 0.0 }
    }
}

/// The identifier. [`update`](Self::update) once per sensor frame.
#[derive(Debug, Clone)]
pub struct PayloadIdentifier {
    p: PayloadParams,
    zoh: Zoh,
    /// F[θ̇] (its x₂ is F[θ̈]), F[g sin θ + v ω cos θ], F[ω² sin θ cos θ], F[τ].
    f_theta_dot: Svf,
    f_lateral: Svf,
    f_centrifugal: Svf,
    f_tau: Svf,
    started: bool,
    /// Time since the filters started [s].
    since_start_s: f64,
    mass: f64,
    var: f64,
    sigma2: f64,
    updates: u32,
    info_age_s: f64,
    still_s: f64,
    forgotten_still: bool,
    ignored: u64,
    forgets: u64,
    /// The averaged normalised innovation e² / (σ² + ψ² P).
    nis: f64,
    changes: u64,
    /// Time since the filters first started [s] (the clock of the change resets).
    clock_s: f64,
    /// The times of the last [`DIVERGE_CHANGES`] change resets (a ring, `changes` indexes it).
    change_at_s: [f64; DIVERGE_CHANGES],
    divergences: u64,
    /// Found diverging since the last forget: latched (see [`DIVERGE_CHANGES`]).
    diverged: bool,
}

impl PayloadIdentifier {
    pub fn new(p: PayloadParams) -> Self {
        Self {
            zoh: Zoh::new(p.a, 0.0),
            f_theta_dot: Svf::default(),
            f_lateral: Svf::default(),
            f_centrifugal: Svf::default(),
            f_tau: Svf::default(),
            started: false,
            since_start_s: 0.0,
            mass: p.prior_mean,
            var: p.prior_std * p.prior_std,
            sigma2: p.noise_floor * p.noise_floor,
            updates: 0,
            info_age_s: f64::INFINITY,
            still_s: 0.0,
            forgotten_still: false,
            ignored: 0,
            forgets: 0,
            nis: 1.0,
            changes: 0,
            clock_s: 0.0,
            change_at_s: [f64::NEG_INFINITY; DIVERGE_CHANGES],
            divergences: 0,
            diverged: false,
            p,
        }
    }

    pub fn from_config(cfg: &Config) -> Self {
        Self::new(PayloadParams::from_config(cfg))
    }

    pub fn params(&self) -> &PayloadParams {
        &self.p
    }

    /// Back to the prior (a bag may have been put in or taken out); the filters keep running.
    pub fn forget(&mut self) {
        self.mass = self.p.prior_mean;
        self.var = self.p.prior_std * self.p.prior_std;
        self.sigma2 = self.p.noise_floor * self.p.noise_floor;
        self.updates = 0;
        self.info_age_s = f64::INFINITY;
        self.nis = 1.0;
        self.forgets += 1;
        // A bag put in or taken out: the changes before say nothing of the new one.
        self.change_at_s = [f64::NEG_INFINITY; DIVERGE_CHANGES];
        self.diverged = false;
    }

    /// Times the data stopped fitting the estimate and its variance went back to the prior's.
    pub fn changes(&self) -> u64 {
        self.changes
    }

    /// [`forget`](Self::forget) and restart the filters from the next sample (a gap in the
    /// signals: the estimator's reset).
    pub fn reset(&mut self) {
        self.forget();
        self.started = false;
    }

    /// Samples ignored for a non-finite value or a non-positive step.
    pub fn ignored(&self) -> u64 {
        self.ignored
    }

    /// Times the estimate went back to the prior (standing still, a reset, a request).
    pub fn forgets(&self) -> u64 {
        self.forgets
    }

    /// One sample `dt` [s] after the previous one.
    pub fn update(&mut self, dt: f64, s: &RollSample) -> PayloadEstimate {
        let finite = [s.theta, s.theta_dot, s.v, s.omega, s.tau, dt]
            .iter()
            .all(|x| x.is_finite());
        if !finite || dt <= 0.0 {
            self.ignored += 1;
            return self.estimate();
        }
        let p = self.p;
        let (sn, cs) = s.theta.sin_cos();
        let lateral = p.g * sn + s.v * s.omega * cs;
        let centrifugal = s.omega * s.omega * sn * cs;
        if !self.started {
            // From rest at the current values: no start transient in the low-order signals
            // (θ̇'s derivative state starts at 0, which the settling time covers).
            self.f_theta_dot = Svf::hold(s.theta_dot);
            self.f_lateral = Svf::hold(lateral);
            self.f_centrifugal = Svf::hold(centrifugal);
            self.f_tau = Svf::hold(s.tau);
            self.started = true;
            self.since_start_s = 0.0;
            return self.estimate();
        }
        if (self.zoh.dt - dt).abs() > 1e-9 {
            self.zoh = Zoh::new(p.a, dt);
        }
        let z = self.zoh;
        self.f_theta_dot.step(&z, s.theta_dot);
        self.f_lateral.step(&z, lateral);
        self.f_centrifugal.step(&z, centrifugal);
        self.f_tau.step(&z, s.tau);
        self.since_start_s += dt;
        self.clock_s += dt;
        self.info_age_s += dt;

        // Standing still long enough: the bag may change.
        if s.v.abs() < STILL_V && s.omega.abs() < STILL_OMEGA {
            self.still_s += dt;
            if self.still_s >= p.standstill_forget && !self.forgotten_still {
                self.forgotten_still = true;
                self.forget();
            }
        } else if s.v.abs() > MOVING_V || s.omega.abs() > MOVING_OMEGA {
            self.still_s = 0.0;
            self.forgotten_still = false;
        }

        let phi = [
            self.f_theta_dot.x2,
            -self.f_lateral.x1,
            -self.f_centrifugal.x1,
        ];
        let y = self.f_tau.x1 - p.roll_damping * self.f_theta_dot.x1 - p.p0.dot(&phi);
        let psi = p.z * p.z * (phi[0] + phi[2]) + p.z * phi[1];
        if self.since_start_s < 6.0 / p.a || psi.abs() < p.min_excitation {
            return self.estimate();
        }
        let lambda = (-dt / p.forgetting_time).exp();
        let prior_var = p.prior_std * p.prior_std;
        let var = (self.var / lambda).min(prior_var);
        let weight = (dt * p.a / 2.0).min(1.0);
        let r = self.sigma2 / weight;
        let e = y - self.mass * psi;
        // Against the residual's own variance, not R's (which is inflated for the colour).
        let s_e = self.sigma2 + psi * psi * var;
        // The normalised innovation, averaged over CHANGE_TIME_S: far above 1, the data no
        // longer fit the estimate (a bag put in or taken out while driving, a model error):
        // back to the prior's variance so the estimate moves at once, not confident until it
        // has settled again (min_updates).
        let ld = (-dt / CHANGE_TIME_S).exp();
        self.nis = ld * self.nis + (1.0 - ld) * e * e / s_e;
        let mut e = e;
        let (var, r) = if self.updates >= self.p.min_updates && self.nis > CHANGE_NIS {
            self.change_at_s[(self.changes % DIVERGE_CHANGES as u64) as usize] = self.clock_s;
            self.changes += 1;
            self.updates = 0;
            self.nis = 1.0;
            self.sigma2 = p.noise_floor * p.noise_floor;
            if self.changes_within_window() {
                self.diverged = true;
                // The data keep failing to fit: nothing of the estimate is to be trusted, not
                // even as the start of the next fit (a bag 0.1 m higher than the basket read
                // 1.9 kg for 5 kg, confident, after its turn). Back to the prior, latched
                // until the next standstill forgets the bag and the wiggle identifies it anew.
                self.mass = p.prior_mean;
                self.divergences += 1;
                e = y - self.mass * psi;
            }
            (prior_var, self.sigma2 / weight)
        } else {
            (var, r)
        };
        let k = var * psi / (r + psi * psi * var);
        self.mass += k * e;
        self.var = (1.0 - k * psi) * var;
        let resid = y - self.mass * psi;
        let floor = p.noise_floor * p.noise_floor;
        self.sigma2 = (lambda * self.sigma2 + (1.0 - lambda) * resid * resid).max(floor);
        self.updates = self.updates.saturating_add(1);
        self.info_age_s = 0.0;
        self.estimate()
    }

    /// The last [`DIVERGE_CHANGES`] change resets within [`DIVERGE_WINDOW_S`].
    fn changes_within_window(&self) -> bool {
        let (oldest, newest) = self
            .change_at_s
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), t| {
                (lo.min(*t), hi.max(*t))
            });
        newest - oldest <= DIVERGE_WINDOW_S
    }

    /// Times the estimate was found diverging (and went back to the prior).
    pub fn divergences(&self) -> u64 {
        self.divergences
    }

    /// The estimate now.
    pub fn estimate(&self) -> PayloadEstimate {
        let p = &self.p;
        let std = self.var.max(0.0).sqrt();
        // Judged only once the estimate has had `min_updates` informative samples, as its
        // confidence: the first ones after a reset or a change carry the filters' and the
        // roll loop's start (an empty robot read −1.2 ± 0.4 kg 30 samples into its first
        // wiggle, 0 kg 0.2 s later).
        let room = PLAUSIBLE_SIGMAS * std + PLAUSIBLE_MARGIN_KG;
        let plausible =
            self.updates < p.min_updates || (self.mass >= -room && self.mass <= p.max_mass + room);
        PayloadEstimate {
            mass: self.mass,
            std,
            info_age_s: self.info_age_s,
            informative_updates: self.updates,
            plausible,
            diverging: self.diverged,
            confident: plausible
                && !self.diverged
                && self.updates >= p.min_updates
                && std <= p.confident_std
                && self.info_age_s <= p.max_info_age,
            residual_std: self.sigma2.sqrt(),
        }
    }
}
