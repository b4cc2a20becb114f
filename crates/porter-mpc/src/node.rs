//! The reference generator as a process core: topic payloads in, one [`MpcReference`] per
//! sampling period Ts out. No I/O and no clock: the shell (`src/main.rs`) passes the monotonic
//! time in and fills `step_time_ns` from its own clock around [`ReferenceGenerator::step`].
//!
//! Each step builds the MPC input of (11) from the latest [`StateEstimate`]:
//! X[k] = [θ̈, θ̇, θ, θ̈[k−1], ω_ref[k−1]], where θ̈[k−1] is the θ̈ of the estimate the previous
//! step used and ω_ref[k−1] is this generator's own previous output; u[k−1] = [θ_ref[k−1],
//! ω_ref[k−1]] is its own previous output; v_ref and ω_refc come from the latest
//! [`MotionCommand`].
//!
//! Inputs that cannot be trusted:
//! - **Estimate** missing, not valid (`header.valid` = 0), or older than `mpc.estimate_max_age`
//!   (its `header.stamp_ns`, CLOCK_MONOTONIC in every process, against `now_ns`):
//!   no solve. The library gets a non-finite state, reports `InvalidInput` and applies its own
//!   fallback (the last plan's next move, then hold u[k−1]); θ̈[k−1] keeps the last used value.
//! - **Motion command** missing or older than `MOTION_COMMAND`'s `stale_after` (measured from
//!   its arrival, the `now_ns` given to [`ReferenceGenerator::on_motion`]): ω_refc = 0 (turn
//!   back to straight, upright), and **v_ref is held** at the last commanded value (0 before the
//!   first command). v_ref only parameterises the prediction (c3, c6 of (14)); the robot keeps
//!   the speed it has until the layers that own the speed stop it, so the prediction keeps it
//!   too. A command that is not valid or holds NaN / infinity is ignored (it does not refresh).
//!
//! [`Generator::Conventional`] is the paper's conventional approach (5), kept to show through
//! the real stack what the MPC prevents (Fig. 10, "the conventional approach of (5) to realize
//! the same performance of the turning angular velocity as in Fig. 7[a]"): ω_ref is the paper's
//! MPC's (constraints at the samples, no margin), planned on its own model — a shadow MPC fed
//! the state of the ideal closed roll loop (6) it drives, exactly as `porter-sim paper`
//! computes fig7 — and θ_ref =
//! `porter_model::theta_ref_conventional(v_ref, ω_ref)` = −v ω / (h/(h+r)·g + h ω²), not clamped
//! to the θ_ref bounds. The estimate is not used: `estimate_seq` 0, predicted peaks NaN (the
//! shadow plan's peaks are not this reference's), status and iterations the shadow solve's.

use porter_config::{Config, Robot};
use porter_model::{NU, NX, theta_ref_conventional};
use porter_topics::{
    FallbackKind, Generator, MOTION_COMMAND, MotionCommand, MpcReference, Rates, SolvePath,
    SolverStatus, StateEstimate,
};

use crate::payload::PayloadPlanner;
use crate::{Fallback, Mpc, MpcError, MpcInput, MpcParams, StepStatus};

/// The library's step status as the topic's [`SolverStatus`] code. The topic has fewer codes:
/// insufficient progress, a non-finite solution, a rejected update and "other" all read as
/// `NumericalError`.
pub fn solver_status(s: StepStatus) -> SolverStatus {
    match s {
        StepStatus::Solved => SolverStatus::Solved,
        StepStatus::AlmostSolved => SolverStatus::AlmostSolved,
        StepStatus::InvalidInput => SolverStatus::InvalidInput,
        StepStatus::PrimalInfeasible => SolverStatus::PrimalInfeasible,
        StepStatus::DualInfeasible => SolverStatus::DualInfeasible,
        StepStatus::MaxIterations => SolverStatus::MaxIterations,
        StepStatus::MaxTime => SolverStatus::MaxTime,
        StepStatus::NumericalError
        | StepStatus::InsufficientProgress
        | StepStatus::NonFiniteSolution
        | StepStatus::UpdateRejected
        | StepStatus::Other => SolverStatus::NumericalError,
    }
}

/// The library's solve path as the topic's [`SolvePath`] code.
pub fn solve_path(p: crate::SolvePath) -> SolvePath {
    match p {
        crate::SolvePath::NotSolved => SolvePath::NotSolved,
        crate::SolvePath::WorkingSet => SolvePath::WorkingSet,
        crate::SolvePath::Complete => SolvePath::Complete,
        crate::SolvePath::CompleteAfterRounds => SolvePath::CompleteAfterRounds,
        crate::SolvePath::CompleteAfterSize => SolvePath::CompleteAfterSize,
        crate::SolvePath::CompleteAfterFailure => SolvePath::CompleteAfterFailure,
    }
}

/// The library's fallback as the topic's [`FallbackKind`] code.
pub fn fallback_kind(f: Option<Fallback>) -> FallbackKind {
    match f {
        None => FallbackKind::None,
        Some(Fallback::ShiftedPlan) => FallbackKind::PreviousPlan,
        Some(Fallback::Hold) => FallbackKind::Hold,
    }
}

/// A transition of the reference generator, for the shells to log
/// ([`ReferenceGenerator::pop_event`], [`log_event`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MpcEvent {
    /// The reference's fallback changed (to `None`: back on the QP's solution), with the
    /// solver's status at that step.
    FallbackChanged {
        from: FallbackKind,
        to: FallbackKind,
        status: SolverStatus,
    },
}

/// Logs an [`MpcEvent`] as the MPC process does.
pub fn log_event(e: &MpcEvent) {
    let MpcEvent::FallbackChanged { from, to, status } = *e;
    if to == FallbackKind::None {
        tracing::info!(after = %from, "MPC back on the QP solution");
    } else {
        tracing::warn!(fallback = %to, before = %from, status = %status, "MPC fallback changed");
    }
}

/// The reference generator's core: latest inputs in, one reference per [`step`](Self::step).
pub struct ReferenceGenerator {
    generator: Generator,
    /// The last step's fallback, and a change of it not popped yet ([`MpcEvent`]).
    fallback: FallbackKind,
    event: Option<MpcEvent>,
    /// The MPC (only for [`Generator::Mpc`]).
    mpc: Option<Box<Mpc>>,
    robot: Robot,
    estimate_stale_after_ns: u64,
    motion_stale_after_ns: u64,
    period_ns: u64,
    estimate: Option<StateEstimate>,
    /// Arrival time of the last accepted motion command, ns.
    motion_at_ns: Option<u64>,
    /// `header.seq` of the last accepted motion command (0: none).
    motion_seq: u64,
    /// Last commanded v_ref and ω_refc.
    v_ref: f64,
    omega_refc: f64,
    /// u[k−1] = [θ_ref[k−1], ω_ref[k−1]], this generator's previous output.
    u_prev: [f64; NU],
    /// ω_ref[k−2], the output before (the start of the first interval's yaw lag).
    omega_ref_prev2: f64,
    /// Conventional only: the ideal roll loop (6) at Ts the shadow MPC drives, its state
    /// x_r = [θ̈, θ̇, θ] and the shadow's previous output.
    shadow: Option<Shadow>,
    /// MPC only: the closed roll loop (6) at Ts driven by the published θ_ref — the state
    /// the MPC plans from, re-synchronised to the estimate beyond `resync_theta`.
    model: RollModel,
    resync_theta: f64,
    /// Times the model state was re-synchronised to the estimate.
    resyncs: u64,
    /// What the last step handed the MPC (the shadow's for the conventional generator).
    last_input: Option<MpcInput>,
    /// Which bag the MPC's model carries, and the identification wiggle (MPC only).
    payload: PayloadPlanner,
}

#[derive(Clone)]
struct RollModel {
    roll: porter_model::DiscreteRollLoop,
    continuous: porter_model::RollLoopModel,
    period_s: f64,
    x_r: nalgebra::Vector3<f64>,
    theta_ddot_prev: f64,
    synced: bool,
    /// The last step's θ_ref change, propagated at the next step when its publish time is
    /// known ([`ReferenceGenerator::on_published`]).
    pending: Option<Pending>,
    /// The last steps' delays from the sample to the publish, ns (a ring).
    delays_ns: [u64; DELAY_WINDOW],
    next_delay: usize,
    /// `mpc.max_plan_delay`, ns.
    max_plan_delay_ns: u64,
    /// θ̈ where the previous plan started (X[k]'s θ̈[k−1]).
    plan_theta_ddot: f64,
}

/// Steps whose computation delay the next plan's start looks back on.
const DELAY_WINDOW: usize = 8;

#[derive(Debug, Clone, Copy)]
struct Pending {
    theta_before: f64,
    theta_after: f64,
    sample_ns: u64,
    /// When the roll loop switches to `theta_after`: the publish, or the plan's start when
    /// that is later (control holds a reference until then).
    published_ns: u64,
    /// The computation delay the plan was made for.
    plan_delay_ns: u64,
}

impl RollModel {
    /// x_r over one Ts from the sample of `p`: θ_ref[k−1] until it was published (the roll
    /// loop cannot act on θ_ref[k] before it has it), θ_ref[k] after.
    fn propagate(&mut self, p: &Pending) {
        self.theta_ddot_prev = self.x_r[0];
        let d = (p.published_ns.saturating_sub(p.sample_ns) as f64 * 1e-9).min(self.period_s);
        self.x_r = if d <= 0.0 {
            self.roll.step(&self.x_r, p.theta_after)
        } else {
            let before = self.continuous.discretize(d);
            let after = self.continuous.discretize(self.period_s - d);
            after.step(&before.step(&self.x_r, p.theta_before), p.theta_after)
        };
    }

    /// How far after the sample this step's reference is expected to reach the roll loop:
    /// the largest of the last steps' delays, at most `mpc.max_plan_delay`, ns.
    fn plan_delay_ns(&self) -> u64 {
        self.delays_ns
            .iter()
            .copied()
            .max()
            .unwrap_or(0)
            .min(self.max_plan_delay_ns)
    }

    /// x_r where the plan starts: the model's state `delay_ns` after the sample, θ_ref[k−1]
    /// (`theta_prev`) still applied until then.
    fn plan_start(&self, delay_ns: u64, theta_prev: f64) -> nalgebra::Vector3<f64> {
        if delay_ns == 0 {
            self.x_r
        } else {
            self.continuous
                .discretize(delay_ns as f64 * 1e-9)
                .step(&self.x_r, theta_prev)
        }
    }
}

#[derive(Clone)]
struct Shadow {
    roll: porter_model::DiscreteRollLoop,
    x_r: nalgebra::Vector3<f64>,
    theta_ddot_prev: f64,
    u_prev: [f64; NU],
}

impl ReferenceGenerator {
    /// Built from the validated configuration: the MPC with the active weight preset, the
    /// estimate's deadline `mpc.estimate_max_age`, the motion command's from the topic
    /// registry at the configured rates.
    pub fn new(cfg: &Config, generator: Generator) -> Result<Self, MpcError> {
        let mut params = MpcParams::from_config(cfg);
        if generator == Generator::Conventional {
            // The paper's Fig. 7 ω_ref: its MPC, constraints at the samples, no margin.
            params = params.at_samples_only();
        }
        let mpc = Some(Box::new(Mpc::new(params)?));
        let shadow = match generator {
            Generator::Mpc => None,
            Generator::Conventional => Some(Shadow {
                roll: porter_model::RollLoopModel::new(&cfg.roll_loop).discretize(cfg.mpc.ts()),
                x_r: nalgebra::Vector3::zeros(),
                theta_ddot_prev: 0.0,
                u_prev: [0.0; NU],
            }),
        };
        let rates = Rates::new(cfg.can.control_rate_hz, cfg.mpc.ts());
        let ns = |d: Option<core::time::Duration>| {
            d.map_or(u64::MAX, |d| {
                u64::try_from(d.as_nanos()).unwrap_or(u64::MAX)
            })
        };
        Ok(Self {
            generator,
            mpc,
            robot: cfg.robot,
            estimate_stale_after_ns: (cfg.mpc.estimate_max_age * 1e9).round() as u64,
            motion_stale_after_ns: ns(MOTION_COMMAND.spec().stale_after(&rates)),
            period_ns: (cfg.mpc.ts() * 1e9).round() as u64,
            estimate: None,
            motion_at_ns: None,
            motion_seq: 0,
            v_ref: 0.0,
            omega_refc: 0.0,
            u_prev: [0.0; NU],
            omega_ref_prev2: 0.0,
            shadow,
            model: RollModel {
                roll: porter_model::RollLoopModel::new(&cfg.roll_loop).discretize(cfg.mpc.ts()),
                continuous: porter_model::RollLoopModel::new(&cfg.roll_loop),
                period_s: cfg.mpc.ts(),
                x_r: nalgebra::Vector3::zeros(),
                theta_ddot_prev: 0.0,
                synced: false,
                pending: None,
                delays_ns: [0; DELAY_WINDOW],
                next_delay: 0,
                max_plan_delay_ns: (cfg.mpc.max_plan_delay * 1e9).round() as u64,
                plan_theta_ddot: 0.0,
            },
            resync_theta: cfg.mpc.resync_theta,
            resyncs: 0,
            last_input: None,
            payload: PayloadPlanner::new(cfg),
            fallback: FallbackKind::None,
            event: None,
        })
    }

    /// An independent copy with a solver of its own ([`Mpc::try_clone`]; allocates, not for
    /// the real-time loop): what the two do with the same inputs from here is the same.
    pub fn try_clone(&self) -> Result<Self, MpcError> {
        let mpc = match &self.mpc {
            Some(m) => Some(Box::new(m.try_clone()?)),
            None => None,
        };
        Ok(Self {
            generator: self.generator,
            mpc,
            robot: self.robot,
            estimate_stale_after_ns: self.estimate_stale_after_ns,
            motion_stale_after_ns: self.motion_stale_after_ns,
            period_ns: self.period_ns,
            estimate: self.estimate,
            motion_at_ns: self.motion_at_ns,
            motion_seq: self.motion_seq,
            v_ref: self.v_ref,
            omega_refc: self.omega_refc,
            u_prev: self.u_prev,
            omega_ref_prev2: self.omega_ref_prev2,
            shadow: self.shadow.clone(),
            model: self.model.clone(),
            resync_theta: self.resync_theta,
            resyncs: self.resyncs,
            last_input: self.last_input,
            payload: self.payload,
            fallback: self.fallback,
            event: self.event,
        })
    }

    /// Which generator runs.
    pub fn generator(&self) -> Generator {
        self.generator
    }

    /// The sampling period Ts, ns: call [`step`](Self::step) once per period.
    pub fn period_ns(&self) -> u64 {
        self.period_ns
    }

    /// An estimate older than this (by its stamp) is stale, ns.
    pub fn estimate_stale_after_ns(&self) -> u64 {
        self.estimate_stale_after_ns
    }

    /// A motion command older than this (by its arrival) is stale, ns.
    pub fn motion_stale_after_ns(&self) -> u64 {
        self.motion_stale_after_ns
    }

    /// The reference of the last [`step`](Self::step) was published at `published_ns` (the
    /// shell: after the solve). The MPC's model of the roll loop then keeps θ_ref[k−1] until
    /// then — what the roll loop really gets — instead of assuming θ_ref[k] from the sample
    /// instant; or until its plan starts (`plan_delay_ns` after the sample) when that is later:
    /// control holds an early reference until then. (The solve takes well under 1 ms on the
    /// robot PC, up to ~10 ms in the emulated guest.)
    pub fn on_published(&mut self, published_ns: u64) {
        let m = &mut self.model;
        if let Some(p) = &mut m.pending {
            let published_ns = published_ns.max(p.sample_ns);
            m.delays_ns[m.next_delay] = published_ns - p.sample_ns;
            p.published_ns = published_ns.max(p.sample_ns + p.plan_delay_ns);
            m.next_delay = (m.next_delay + 1) % DELAY_WINDOW;
        }
    }

    /// Times the MPC's model state was re-synchronised to the estimate (the first sync
    /// included).
    pub fn resyncs(&self) -> u64 {
        self.resyncs
    }

    /// What the last [`step`](Self::step) handed the MPC (`None` before the first; the
    /// shadow MPC's for the conventional generator).
    pub fn last_input(&self) -> Option<&MpcInput> {
        self.last_input.as_ref()
    }

    /// Which bag the MPC plans with.
    pub fn payload(&self) -> &PayloadPlanner {
        &self.payload
    }

    /// The MPC (`None` for the conventional generator).
    pub fn mpc(&self) -> Option<&Mpc> {
        self.mpc.as_deref()
    }

    /// u[k−1]: the last published [θ_ref, ω_ref].
    pub fn u_prev(&self) -> [f64; NU] {
        self.u_prev
    }

    /// A new state estimate (the latest one wins; validity is judged at the step).
    pub fn on_estimate(&mut self, e: &StateEstimate) {
        self.estimate = Some(*e);
    }

    /// A new motion command, received at `now_ns`. Ignored unless valid and finite.
    pub fn on_motion(&mut self, now_ns: u64, m: &MotionCommand) {
        if m.header.is_valid() && m.v_ref.is_finite() && m.omega_refc.is_finite() {
            self.v_ref = m.v_ref;
            self.omega_refc = m.omega_refc;
            self.motion_at_ns = Some(now_ns);
            self.motion_seq = m.header.seq;
        }
    }

    /// The estimate to use at `now_ns`: valid and not stale.
    /// The estimate to plan from: valid, fresh, carrying the roll group, and finite in what
    /// the MPC reads (a NaN θ would otherwise slip past the resync test, NaN > x being false).
    fn usable_estimate(&self, now_ns: u64) -> Option<&StateEstimate> {
        self.estimate.as_ref().filter(|e| {
            e.header.is_valid()
                && e.header.age_ns(now_ns) <= self.estimate_stale_after_ns
                && [e.theta, e.theta_dot, e.theta_ddot, e.v, e.omega]
                    .iter()
                    .all(|x| x.is_finite())
        })
    }

    /// ω_refc to answer at `now_ns`: the command's, or 0 when it is stale or missing.
    fn omega_refc_at(&self, now_ns: u64) -> f64 {
        match self.motion_at_ns {
            Some(t) if now_ns.saturating_sub(t) <= self.motion_stale_after_ns => self.omega_refc,
            _ => 0.0,
        }
    }

    /// One sample at `now_ns`: the reference to publish (`step_time_ns` 0: the shell's).
    pub fn step(&mut self, now_ns: u64) -> MpcReference {
        let r = self.compute(now_ns);
        let to = r.fallback().unwrap_or(FallbackKind::None);
        if to != self.fallback {
            let from = self
                .event
                .map_or(self.fallback, |MpcEvent::FallbackChanged { from, .. }| from);
            let status = r.status().unwrap_or(SolverStatus::NotRun);
            self.event = (from != to).then_some(MpcEvent::FallbackChanged { from, to, status });
            self.fallback = to;
        }
        r
    }

    /// The change of fallback since the last pop, if any.
    pub fn pop_event(&mut self) -> Option<MpcEvent> {
        self.event.take()
    }

    fn compute(&mut self, now_ns: u64) -> MpcReference {
        let omega_refc = self.omega_refc_at(now_ns);
        let v_ref = self.v_ref;
        // What the step had, so a recording names every input (porter-record's replay).
        let mut r = MpcReference {
            omega_refc,
            sample_ns: now_ns,
            motion_seq: self.motion_seq,
            motion_rx_ns: self.motion_at_ns.unwrap_or(0),
            ..MpcReference::default()
        };
        r.set_generator(self.generator);
        match self.generator {
            Generator::Conventional => {
                // The MPC's ω_ref, planned on the ideal roll loop (6) it drives (Fig. 7[a]) ...
                let sh = self
                    .shadow
                    .as_mut()
                    .expect("the conventional generator has a shadow");
                let mpc = self.mpc.as_mut().expect("the generator has an MPC");
                let input = MpcInput {
                    x: [
                        sh.x_r[0],
                        sh.x_r[1],
                        sh.x_r[2],
                        sh.theta_ddot_prev,
                        sh.u_prev[1],
                    ],
                    u_prev: sh.u_prev,
                    // The shadow plans at the samples only: no yaw lag.
                    omega_ref_prev2: sh.u_prev[1],
                    v_ref,
                    omega_refc,
                };
                self.last_input = Some(input);
                let out = mpc.step(&input);
                sh.theta_ddot_prev = sh.x_r[0];
                sh.x_r = sh.roll.step(&sh.x_r, out.theta_ref);
                sh.u_prev = [out.theta_ref, out.omega_ref];
                // ... and (5), the steady-turn lean for it, in place of the MPC's θ_ref.
                r.omega_ref = out.omega_ref;
                r.theta_ref = theta_ref_conventional(&self.robot, v_ref, out.omega_ref);
                // (5) predicts nothing.
                r.predicted = 0;
                r.q_y_peak = 0.0;
                r.tau_peak = 0.0;
                r.iterations = out.iterations;
                r.rounds = u8::try_from(out.rounds).unwrap_or(u8::MAX);
                r.set_path(solve_path(out.path));
                r.set_status(solver_status(out.status));
                r.set_fallback(fallback_kind(out.fallback));
                // (5) and control's feed-forward with it: the empty upper body (the paper's).
                r.set_payload_plan(porter_topics::PayloadPlan::Nominal);
                r.planned_payload_mass = 0.0;
                r.planned_payload_moment = 0.0;
            }
            Generator::Mpc => {
                let used = self.usable_estimate(now_ns).copied();
                // The bag the model carries this step (slewed toward the design's target).
                self.payload
                    .update(self.period_ns as f64 * 1e-9, used.as_ref());
                let m = &mut self.model;
                // The model to this sample, with the last θ_ref from when it was published.
                if let Some(p) = m.pending.take() {
                    m.propagate(&p);
                }
                let delay_ns = m.plan_delay_ns();
                let x: [f64; NX] = match &used {
                    // (11): X[k] = [θ̈, θ̇, θ, θ̈[k−1], ω_ref[k−1]], the roll states from the
                    // model (6) the roll loop tracks, re-synchronised when θ departs from it,
                    // where the reference will take effect: the computation delay after the
                    // sample (θ_ref[k−1] and ω_ref[k−1] apply until then, so the whole plan
                    // moves by it).
                    Some(e) => {
                        if !m.synced || (e.theta - m.x_r[2]).abs() > self.resync_theta {
                            m.x_r = nalgebra::Vector3::new(e.theta_ddot, e.theta_dot, e.theta);
                            if !m.synced {
                                m.theta_ddot_prev = e.theta_ddot;
                                m.plan_theta_ddot = e.theta_ddot;
                            }
                            m.synced = true;
                            self.resyncs += 1;
                        }
                        let start = m.plan_start(delay_ns, self.u_prev[0]);
                        let prev = m.plan_theta_ddot;
                        m.plan_theta_ddot = start[0];
                        [start[0], start[1], start[2], prev, self.u_prev[1]]
                    }
                    // No trustworthy state: the library refuses it and falls back; the model
                    // re-synchronises when estimates return.
                    None => {
                        m.synced = false;
                        [f64::NAN; NX]
                    }
                };
                let input = MpcInput {
                    x,
                    u_prev: self.u_prev,
                    omega_ref_prev2: self.omega_ref_prev2,
                    v_ref,
                    omega_refc,
                };
                self.last_input = Some(input);
                let mpc = self.mpc.as_mut().expect("the MPC generator has an MPC");
                mpc.set_robot(self.payload.robot());
                mpc.set_lateral_moment(self.payload.lateral());
                let out = mpc.step(&input);
                // While the bag is unknown and the robot goes straight, θ_ref is the
                // identification wiggle instead of the plan's (ω_ref stays the plan's).
                let wiggle = self
                    .payload
                    .wiggle(now_ns, omega_refc, self.u_prev[1], used.as_ref());
                let theta_ref = wiggle.unwrap_or(out.theta_ref);
                let m = &mut self.model;
                if m.synced && theta_ref.is_finite() {
                    // Published at once unless the shell says otherwise (on_published).
                    m.pending = Some(Pending {
                        theta_before: self.u_prev[0],
                        theta_after: theta_ref,
                        sample_ns: now_ns,
                        published_ns: now_ns + delay_ns,
                        plan_delay_ns: delay_ns,
                    });
                }
                r.theta_ref = theta_ref;
                r.omega_ref = out.omega_ref;
                r.excitation = u8::from(wiggle.is_some());
                r.set_payload_plan(self.payload.plan());
                r.planned_payload_mass = self.payload.mass();
                r.planned_payload_moment = self.payload.moment();
                // A fallback predicts nothing: `predicted` = 0 says so (the peaks are 0, never
                // NaN), so a reader never mistakes it for a plan with zero ZMP; nor does a
                // wiggle (the plan's θ_ref was not published).
                let predicted = wiggle.is_none()
                    && out.fallback.is_none()
                    && out.predicted_peak_q_y.is_finite()
                    && out.predicted_peak_tau.is_finite();
                r.predicted = u8::from(predicted);
                r.q_y_peak = if predicted {
                    out.predicted_peak_q_y
                } else {
                    0.0
                };
                r.tau_peak = if predicted {
                    out.predicted_peak_tau
                } else {
                    0.0
                };
                r.iterations = out.iterations;
                r.rounds = u8::try_from(out.rounds).unwrap_or(u8::MAX);
                r.set_path(solve_path(out.path));
                r.q_y_excess = out.slack_q_y;
                r.tau_excess = out.slack_tau;
                r.plan_delay_ns = if used.is_some() { delay_ns } else { 0 };
                r.estimate_seq = used.map_or(0, |e| e.header.seq);
                r.set_status(solver_status(out.status));
                r.set_fallback(fallback_kind(out.fallback));
            }
        }
        r.header
            .set_valid(r.theta_ref.is_finite() && r.omega_ref.is_finite());
        self.omega_ref_prev2 = self.u_prev[1];
        self.u_prev = [r.theta_ref, r.omega_ref];
        r
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use porter_topics::PayloadPlan;

    /// A copy made mid-run steps exactly as the original from there (bit for bit): every
    /// solve starts afresh, so the copy's new solver gives what the old one gives — with the
    /// empty body (nominal) and with the heaviest bag (adaptive, no confident estimate: the
    /// robust design, the model rebuilt for it, the wiggle while straight).
    #[test]
    fn a_copy_steps_exactly_as_the_original() {
        for design in [
            porter_config::PayloadDesign::Nominal,
            porter_config::PayloadDesign::Adaptive,
        ] {
            copy_steps_exactly_as_the_original(design);
        }
    }

    fn copy_steps_exactly_as_the_original(design: porter_config::PayloadDesign) {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../../config/porter.toml");
        let mut cfg = Config::load(std::path::Path::new(path)).unwrap();
        cfg.payload.design = design;
        let feed = |g: &mut ReferenceGenerator, k: u64| {
            let t = 1_000_000_000 + k * g.period_ns();
            let x = k as f64 * 0.3;
            let mut e = StateEstimate {
                theta: 0.01 * x.sin(),
                theta_dot: 0.003 * x.cos(),
                theta_ddot: -0.001 * x.sin(),
                v: 1.0,
                validity: porter_topics::estimate_valid::REQUIRED,
                ..StateEstimate::default()
            };
            e.header.seq = k + 1;
            e.header.stamp_ns = t - 1_000_000;
            e.header.set_valid(true);
            let mut m = MotionCommand {
                v_ref: 1.0,
                omega_refc: if k >= 10 { 1.5 } else { 0.0 },
                ..MotionCommand::default()
            };
            m.header.set_valid(true);
            g.on_motion(t - 2_000_000, &m);
            g.on_estimate(&e);
            let r = g.step(t);
            g.on_published(t + 1_500_000);
            r
        };
        let mut a = ReferenceGenerator::new(&cfg, Generator::Mpc).unwrap();
        let mut wiggled = 0;
        for k in 0..8 {
            wiggled += usize::from(feed(&mut a, k).excitation == 1);
        }
        let mut b = a.try_clone().unwrap();
        let bits =
            |r: &MpcReference| [r.theta_ref, r.omega_ref, r.q_y_peak, r.tau_peak].map(f64::to_bits);
        let mut solved = 0;
        for k in 8..30 {
            let (ra, rb) = (feed(&mut a, k), feed(&mut b, k));
            assert_eq!(bits(&ra), bits(&rb), "step {k}");
            assert_eq!(
                (ra.planned_payload_mass.to_bits(), ra.payload_plan),
                (rb.planned_payload_mass.to_bits(), rb.payload_plan)
            );
            assert_eq!(
                (ra.iterations, ra.solver_status, ra.fallback_kind),
                (rb.iterations, rb.solver_status, rb.fallback_kind)
            );
            solved += usize::from(ra.status() == Some(SolverStatus::Solved));
        }
        assert!(solved >= 15, "{solved} of 22 steps solved");
        let (plan, min_omega, wiggles) = match design {
            porter_config::PayloadDesign::Nominal => (PayloadPlan::Nominal, 0.5, 0),
            // 15 kg planned: a slower turn (from this upright, never-leaning body ω_ref 0.263
            // after 20 samples, 0.355 before the 1 N·m τ margin of robot-80ms); straight
            // before it, the wiggle.
            _ => (PayloadPlan::Robust, 0.25, 8),
        };
        assert_eq!(a.payload().plan(), plan);
        assert_eq!(wiggled, wiggles);
        assert!(
            a.u_prev()[1] > min_omega,
            "the turn was planned: ω_ref {}",
            a.u_prev()[1]
        );
    }

    #[test]
    fn status_and_fallback_codes() {
        assert_eq!(solver_status(StepStatus::Solved), SolverStatus::Solved);
        assert_eq!(
            solver_status(StepStatus::InvalidInput),
            SolverStatus::InvalidInput
        );
        assert_eq!(
            solver_status(StepStatus::NonFiniteSolution),
            SolverStatus::NumericalError
        );
        assert_eq!(fallback_kind(None), FallbackKind::None);
        assert_eq!(
            fallback_kind(Some(Fallback::ShiftedPlan)),
            FallbackKind::PreviousPlan
        );
        assert_eq!(fallback_kind(Some(Fallback::Hold)), FallbackKind::Hold);
    }
}
