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
//! **The lateral moment.** A bag d off the centre line adds μ ρ to (27)'s right-hand side, μ =
//! m d, ρ = g cos θ − v ω sin θ + ω² z cos 2θ ([`porter_model::LateralMoment`], to first order
//! in d), so y = m ψ − μ ρ: a 2×2 RLS of [m, μ] on [ψ, −F[ρ]]. ρ ≈ g whatever the robot does,
//! ψ ≈ 0 standing or swinging about 0 in the wiggle: μ is identified while the robot goes
//! straight (on samples without mass information only while ψ is quiet) and held in turns,
//! the mass on the excited samples with μ̂'s moment in the prediction. Unmodelled, the
//! standing moment m g d read as tens of kilograms (10 kg 5 cm off: 86 kg).
//!
//! - **Filters.** Every signal of (27) goes through the same filter F(s) = a² / (s + a)²
//!   (a = 2π·`filter_cutoff_hz`), so the filtered signals obey the same linear relation (F is
//!   linear and (27) holds at each instant): θ̇, the products in φ₂ and φ₃, and τ. θ̈ is never
//!   differentiated numerically: F[θ̈] = s·F[θ̇] is the filter's second state. Each filter is
//!   discretised exactly (zero-order hold over the step, cached per step length).
//! - **Excitation test.** A sample updates the estimate only when |ψ| ≥ `min_excitation`
//!   (standing upright, driving straight: ψ ≈ 0 and y is noise). The filters settle for 6/a
//!   after a reset before the first update (their start transient breaks the relation).
//! - **Regular samples only.** The filters are discretised for the step the estimator gives;
//!   a step whose SYNC interval is off the control period by more than [`MAX_JITTER_PERIODS`]
//!   (a late SYNC, a lost frame) breaks that: the samples do not fit (27) until the filters
//!   have forgotten it (6/a), and nothing updates meanwhile ([`irregular_step`]
//!   (PayloadIdentifier::irregular_step), counted); for [`HELD_FOR_S`] after one the status
//!   is held (not confident: the MPC plans robust and starts no wiggle, which could not
//!   inform the estimate). Measured in the CPU-starved emulated guest
//!   (SYNC intervals 1–38 ms for 4, the roll loop chattering at the torque limit): an empty
//!   robot read −1.9 ± 0.2 kg, implausible, and a lateral moment of 0.23 kg·m standing.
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
/// A sample without mass information updates the lateral moment only when |ψ| is below this
/// fraction of `min_excitation`: the mass's error (m − m̂) ψ is in its residual (right after
/// a load change up to 7 kg × 0.05 N·m/kg = 0.35 N·m; with the threshold at `min_excitation`
/// itself a 5 → 12 kg load change ended diverging); at a tenth, 0.035 N·m.
const QUIET_FRACTION: f64 = 0.1;
/// The normalised innovation's averaging time [s] and the level that means a change.
const CHANGE_TIME_S: f64 = 0.1;
const CHANGE_NIS: f64 = 25.0;
/// The averaged normalised innovation of data that fit the estimate is about 1; above this,
/// an estimate is not judged implausible (see [`PayloadIdentifier::estimate`]).
const FIT_NIS: f64 = 4.0;
/// This many change resets within this time [s]: the estimate is diverging (a fault), goes
/// back to the prior and is not confident again until the bag is forgotten (the next
/// standstill, a reset): a model that does not fit can fit again in one motion and still be
/// wrong in the next (a bag 0.1 m higher than the basket read 6.9 kg for 5 kg in the wiggle
/// and 1.9 kg, confident, after a turn). A bag put in or taken out while driving is one
/// change; two within 2 s were, in every run measured, a model that does not fit
/// (docs/payload.md).
pub const DIVERGE_CHANGES: usize = 2;
pub const DIVERGE_WINDOW_S: f64 = 2.0;

/// A step whose SYNC interval is further than this from one control period [periods] is
/// irregular (see the module docs). On the robot and on the instruction-count rig the SYNC
/// stamps are on their period within 0.5 % (3.98–4.02 ms for 4 ms, measured).
pub const MAX_JITTER_PERIODS: f64 = 0.25;

/// After an irregular step the estimate is reported held ([`PayloadStatus::Held`]) this long
/// [s]: one period of the 1 Hz identification wiggle. In the CPU-starved emulated guest one
/// step in two was irregular (2354 of 4791), each holding the fit for 6/a = 0.19 s: the
/// identifier was held nearly all the time, and the wiggle the MPC ran for it, never informed,
/// came back every 4 s (2 periods and as long a pause) on a roll loop already at its limit.
pub const HELD_FOR_S: f64 = 1.0;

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
    /// The lateral moment's prior standard deviation [kg·m] (its prior mean is 0).
    pub moment_prior_std: f64,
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
            moment_prior_std: id.moment_prior_std,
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
    /// The bag's lateral moment μ = m d [kg·m] (0, centred, until the first sample that
    /// informs it: standing or driving straight).
    pub moment: f64,
    /// Its standard deviation [kg·m].
    pub moment_std: f64,
    /// At least `min_updates` samples have updated μ since its last reset, the last at most
    /// `max_info_age` ago.
    pub moment_identified: bool,
    /// An irregular step within the last [`HELD_FOR_S`]: updates are held.
    pub held: bool,
}

impl PayloadEstimate {
    /// What StateEstimate carries of it: a fault first (diverging, then implausible), then
    /// confident (a confident estimate stays so while held, until `max_info_age`), held, or
    /// still identifying.
    pub fn status(&self) -> PayloadStatus {
        if self.diverging {
            PayloadStatus::Diverging
        } else if !self.plausible {
            PayloadStatus::Implausible
        } else if self.confident {
            PayloadStatus::Confident
        } else if self.held {
            PayloadStatus::Held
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
    /// F[θ̇] (its x₂ is F[θ̈]), F[g sin θ + v ω cos θ], F[ω² sin θ cos θ], F[τ], F[ρ].
    f_theta_dot: Svf,
    f_lateral: Svf,
    f_centrifugal: Svf,
    f_tau: Svf,
    f_moment: Svf,
    started: bool,
    /// Time since the filters started [s].
    since_start_s: f64,
    /// The filters still carry an irregular step for this long [s].
    unsettled_s: f64,
    /// Time since the last irregular step [s].
    since_irregular_s: f64,
    irregular: u64,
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
    /// The lateral moment μ [kg·m], its variance, its covariance with the mass, the samples
    /// that updated it since its reset, the time since the last, its averaged normalised
    /// innovation (samples without mass information) and change resets.
    moment: f64,
    moment_var: f64,
    cov: f64,
    moment_updates: u32,
    moment_age_s: f64,
    moment_nis: f64,
    moment_changes: u64,
}

impl PayloadIdentifier {
    pub fn new(p: PayloadParams) -> Self {
        Self {
            zoh: Zoh::new(p.a, 0.0),
            f_theta_dot: Svf::default(),
            f_lateral: Svf::default(),
            f_centrifugal: Svf::default(),
            f_tau: Svf::default(),
            f_moment: Svf::default(),
            started: false,
            since_start_s: 0.0,
            unsettled_s: 0.0,
            since_irregular_s: f64::INFINITY,
            irregular: 0,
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
            moment: 0.0,
            moment_var: p.moment_prior_std * p.moment_prior_std,
            cov: 0.0,
            moment_updates: 0,
            moment_age_s: f64::INFINITY,
            moment_nis: 1.0,
            moment_changes: 0,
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
    /// The lateral moment keeps its mean (going back to 0 would step control's feed-forward
    /// by μ g) with the prior's variance: a new bag has its own offset. Keeping μ's variance
    /// too was tried: a centred 10 kg bag put in during the wiggle left μ at 0.033 ± 0.002
    /// kg·m, fitted while the mass was still far off (−0.7 … 5.5 kg), kept through the
    /// forget (the bag within 0.5 kg only 1.17 s after it went in, against 0.66 s).
    pub fn forget(&mut self) {
        self.moment_var = self.p.moment_prior_std * self.p.moment_prior_std;
        self.cov = 0.0;
        self.moment_updates = 0;
        self.moment_age_s = f64::INFINITY;
        self.moment_nis = 1.0;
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

    /// The same for the lateral moment.
    pub fn moment_changes(&self) -> u64 {
        self.moment_changes
    }

    /// [`forget`](Self::forget) and restart the filters from the next sample (a gap in the
    /// signals: the estimator's reset).
    pub fn reset(&mut self) {
        self.forget();
        self.started = false;
    }

    /// The step about to be given ([`update`](Self::update)) was irregular (see
    /// [`MAX_JITTER_PERIODS`]): no update until the filters have settled from it. Before the
    /// filters' start it is nothing (they start from that sample, their settling covers it).
    pub fn irregular_step(&mut self) {
        if !self.started {
            return;
        }
        self.irregular += 1;
        self.unsettled_s = 6.0 / self.p.a;
        self.since_irregular_s = 0.0;
    }

    /// Irregular steps so far.
    pub fn irregular_steps(&self) -> u64 {
        self.irregular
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
        let rho = porter_model::LateralMoment::regressor(p.g, p.z, s.v, s.omega, s.theta);
        if !self.started {
            // From rest at the current values: no start transient in the low-order signals
            // (θ̇'s derivative state starts at 0, which the settling time covers).
            self.f_theta_dot = Svf::hold(s.theta_dot);
            self.f_lateral = Svf::hold(lateral);
            self.f_centrifugal = Svf::hold(centrifugal);
            self.f_tau = Svf::hold(s.tau);
            self.f_moment = Svf::hold(rho);
            self.started = true;
            self.since_start_s = 0.0;
            self.unsettled_s = 0.0;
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
        self.f_moment.step(&z, rho);
        self.since_start_s += dt;
        self.clock_s += dt;
        self.info_age_s += dt;
        self.moment_age_s += dt;
        self.since_irregular_s += dt;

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
        // The filters' start, or an irregular step, still in their states: the samples do
        // not fit (27) yet (the step's own dt is in the states from this sample on).
        let unsettled = self.unsettled_s > 0.0;
        self.unsettled_s -= dt;
        if self.since_start_s < 6.0 / p.a || unsettled {
            return self.estimate();
        }
        let lambda = (-dt / p.forgetting_time).exp();
        let weight = (dt * p.a / 2.0).min(1.0);
        let excited = psi.abs() >= p.min_excitation;
        // What each sample informs: the mass when excited; μ when the robot goes straight
        // (standing, the wiggle: there ρ ≈ g stays while ψ swings about 0) and, without mass
        // information, only when ψ is quiet (a wrong mass's (m − m̂) ψ would read as μ). In a
        // turn ψ and ρ both follow the lean, a misfit of the mass (a bag higher than the
        // basket) would read as a lateral moment: μ is held there.
        let straight = s.omega.abs() <= MOVING_OMEGA;
        let informs = [
            excited,
            straight && (excited || psi.abs() < QUIET_FRACTION * p.min_excitation),
        ];
        if !informs[0] && !informs[1] {
            return self.estimate();
        }
        // y = m ψ − μ ρ: x, the regressor of [m, μ], 0 where the sample does not inform (a
        // non-excited ψ is noise and model error: an IMU bias standing still read −13 kg over
        // 7 s, the excitation test's very reason); the held parameter's share stays in the
        // prediction.
        let x = [
            if informs[0] { psi } else { 0.0 },
            if informs[1] { -self.f_moment.x1 } else { 0.0 },
        ];
        let prior = [
            p.prior_std * p.prior_std,
            p.moment_prior_std * p.moment_prior_std,
        ];
        // Forgetting where the data inform, nothing of a held parameter forgotten; each
        // variance capped at its prior's (the row and column scaled together: P stays
        // positive).
        let mut pm = [[self.var, self.cov], [self.cov, self.moment_var]];
        let forget = informs.map(|i| if i { 1.0 / lambda } else { 1.0 });
        for (i, row) in pm.iter_mut().enumerate() {
            for (j, v) in row.iter_mut().enumerate() {
                *v *= (forget[i] * forget[j]).sqrt();
            }
        }
        for i in 0..2 {
            if pm[i][i] > prior[i] {
                let f = (prior[i] / pm[i][i]).sqrt();
                pm[i][0] *= f;
                pm[0][i] *= f;
                pm[i][1] *= f;
                pm[1][i] *= f;
            }
        }
        let quad = |pm: &[[f64; 2]; 2]| {
            x[0] * (pm[0][0] * x[0] + pm[0][1] * x[1]) + x[1] * (pm[1][0] * x[0] + pm[1][1] * x[1])
        };
        // y's innovation against [m, μ]: the whole regressor, held parameters included.
        let rho_f = self.f_moment.x1;
        let innovation = |mass: f64, moment: f64| y - (mass * psi - moment * rho_f);
        let mut e = innovation(self.mass, self.moment);
        // The normalised innovation, against the residual's own variance (not R's, inflated
        // for the colour), averaged over CHANGE_TIME_S: far above 1, the data no longer fit
        // the estimate (a bag put in or taken out, a model error): back to the prior's
        // variance so the estimate moves at once, not confident until it has settled again
        // (min_updates). The mass's on the informative samples, μ's on the others.
        let ld = (-dt / CHANGE_TIME_S).exp();
        let nis = e * e / (self.sigma2 + quad(&pm));
        if excited {
            self.nis = ld * self.nis + (1.0 - ld) * nis;
            if self.updates >= p.min_updates && self.nis > CHANGE_NIS {
                self.change_at_s[(self.changes % DIVERGE_CHANGES as u64) as usize] = self.clock_s;
                self.changes += 1;
                self.updates = 0;
                self.nis = 1.0;
                self.sigma2 = p.noise_floor * p.noise_floor;
                // Which parameter moved the data do not say (a bag put in has its own
                // offset): both back to their priors' variance where the sample informs
                // them, μ's mean kept.
                pm[0] = [prior[0], 0.0];
                pm[1][0] = 0.0;
                if informs[1] {
                    pm[1] = [0.0, prior[1]];
                    self.moment_updates = 0;
                    self.moment_nis = 1.0;
                }
                if self.changes_within_window() {
                    self.diverged = true;
                    // The data keep failing to fit: nothing of the estimate is to be trusted,
                    // not even as the start of the next fit (a bag 0.1 m higher than the
                    // basket read 1.9 kg for 5 kg, confident, after its turn). Back to the
                    // prior, latched until the next standstill forgets the bag and the wiggle
                    // identifies it anew.
                    self.mass = p.prior_mean;
                    self.divergences += 1;
                    e = innovation(self.mass, self.moment);
                }
            }
        } else {
            self.moment_nis = ld * self.moment_nis + (1.0 - ld) * nis;
            if self.moment_updates >= p.min_updates && self.moment_nis > CHANGE_NIS {
                self.moment_changes += 1;
                self.moment_updates = 0;
                self.moment_nis = 1.0;
                pm[1] = [0.0, prior[1]];
                pm[0][1] = 0.0;
            }
        }
        let r = self.sigma2 / weight;
        let px = [
            pm[0][0] * x[0] + pm[0][1] * x[1],
            pm[1][0] * x[0] + pm[1][1] * x[1],
        ];
        let s_k = r + x[0] * px[0] + x[1] * px[1];
        let k = [px[0] / s_k, px[1] / s_k];
        self.mass += k[0] * e;
        self.moment += k[1] * e;
        // P − K xᵀP, symmetric by construction (xᵀP = (Px)ᵀ).
        self.var = pm[0][0] - k[0] * px[0];
        self.cov = pm[0][1] - k[0] * px[1];
        self.moment_var = pm[1][1] - k[1] * px[1];
        let resid = innovation(self.mass, self.moment);
        let floor = p.noise_floor * p.noise_floor;
        if informs[1] {
            self.moment_updates = self.moment_updates.saturating_add(1);
            self.moment_age_s = 0.0;
        }
        if excited {
            // The residual's variance of the informative samples only (the quiet ones, standing
            // or driving straight, would pull it to the sensors' noise and hide a misfit in
            // the turns).
            self.sigma2 = (lambda * self.sigma2 + (1.0 - lambda) * resid * resid).max(floor);
            self.updates = self.updates.saturating_add(1);
            self.info_age_s = 0.0;
        }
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
        let in_range = self.mass >= -room && self.mass <= p.max_mass + room;
        // Nor while its data do not fit it (the averaged normalised innovation above
        // FIT_NIS): that is a change under way, which the change test resolves within
        // CHANGE_TIME_S, not a verdict on the bag (a 10 kg bag 5 cm off put in during the
        // wiggle read −21.9 kg for one sample before its change reset).
        let plausible = self.updates < p.min_updates || self.nis > FIT_NIS || in_range;
        PayloadEstimate {
            mass: self.mass,
            std,
            info_age_s: self.info_age_s,
            informative_updates: self.updates,
            plausible,
            diverging: self.diverged,
            confident: plausible
                && in_range
                && !self.diverged
                && self.updates >= p.min_updates
                && std <= p.confident_std
                && self.info_age_s <= p.max_info_age,
            residual_std: self.sigma2.sqrt(),
            moment: self.moment,
            moment_std: self.moment_var.max(0.0).sqrt(),
            moment_identified: self.moment_updates >= p.min_updates
                && self.moment_age_s <= p.max_info_age,
            held: self.since_irregular_s < HELD_FOR_S,
        }
    }
}
