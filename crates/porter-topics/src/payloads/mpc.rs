//! `MpcReference`: the MPC reference generator's output, one per sampling period Ts.

use iceoryx2::prelude::ZeroCopySend;

use crate::header::code_enum;
use crate::{Header, impl_payload};

code_enum! {
    /// Outcome of the QP solve (a subset of clarabel's statuses, plus porter's own).
    pub enum SolverStatus {
        /// No solve has run yet.
        NotRun = 0 => "not-run",
        /// Solved to tolerance.
        Solved = 1 => "solved",
        /// Solved to the reduced tolerance.
        AlmostSolved = 2 => "almost-solved",
        /// Iteration limit reached.
        MaxIterations = 3 => "max-iterations",
        /// Time limit reached.
        MaxTime = 4 => "max-time",
        /// Primal infeasible (the bounds cannot be held).
        PrimalInfeasible = 5 => "primal-infeasible",
        /// Dual infeasible.
        DualInfeasible = 6 => "dual-infeasible",
        /// Numerical error / insufficient progress.
        NumericalError = 7 => "numerical-error",
        /// The inputs were invalid (NaN, stale estimate); no solve attempted.
        InvalidInput = 8 => "invalid-input",
    }
}

impl SolverStatus {
    /// True for the statuses whose solution may be used as is.
    pub const fn is_usable(self) -> bool {
        matches!(self, SolverStatus::Solved | SolverStatus::AlmostSolved)
    }
}

code_enum! {
    /// Which fallback produced the reference when the solve was not usable.
    pub enum FallbackKind {
        /// No fallback: the reference is the QP solution.
        None = 0 => "none",
        /// The previous step's plan, shifted by one sample.
        PreviousPlan = 1 => "previous-plan",
        /// The conventional reference (5) with a rate-limited ω_ref inside the bounds.
        Conventional = 2 => "conventional",
        /// Hold θ_ref and ramp ω_ref to zero.
        Stop = 3 => "stop",
        /// Hold θ_ref and ω_ref (u[k−1]): no usable plan left.
        Hold = 4 => "hold",
    }
}

code_enum! {
    /// Which QP the step's answer came from (the working set, or the complete QP and why).
    pub enum SolvePath {
        /// No solve (invalid input, the conventional generator's own steps).
        NotSolved = 0 => "not-solved",
        /// The working set: its answer satisfied every row of the complete QP.
        WorkingSet = 1 => "working-set",
        /// The complete QP, as configured (`mpc.solver.working_set = false`).
        Complete = 2 => "complete",
        /// The complete QP: the working set took `mpc.solver.max_rounds` solves.
        CompleteAfterRounds = 3 => "complete-after-rounds",
        /// The complete QP: the working set outgrew `mpc.solver.working_set_rows`.
        CompleteAfterSize = 4 => "complete-after-size",
        /// The complete QP: a working-set solve failed.
        CompleteAfterFailure = 5 => "complete-after-failure",
    }
}

impl SolvePath {
    /// True when the working set was tried and given up for the complete QP (its rounds cap,
    /// its size or a failure): a step that took far longer than usual.
    pub const fn gave_up(self) -> bool {
        matches!(
            self,
            SolvePath::CompleteAfterRounds
                | SolvePath::CompleteAfterSize
                | SolvePath::CompleteAfterFailure
        )
    }
}

code_enum! {
    /// Which reference generator produced the stream (`porter-mpc --generator`).
    pub enum Generator {
        /// The paper's MPC (Section III).
        Mpc = 0 => "mpc",
        /// The conventional reference (5): ω_ref = ω_refc, θ_ref from the steady turn. Kept to
        /// show, through the real stack, what the MPC prevents (Fig. 10).
        Conventional = 1 => "conventional",
    }
}

/// References for the inner loops, published by mpc once per sampling period Ts.
///
/// Layout: 160 bytes, align 8.
#[derive(
    Debug, Clone, Copy, PartialEq, Default, ZeroCopySend, serde::Serialize, serde::Deserialize,
)]
#[repr(C)]
#[type_name("porter::MpcReference::v6")]
pub struct MpcReference {
    /// Header. `valid` = 0 when neither the solve nor a fallback gave a usable reference.
    pub header: Header,
    /// Roll angle reference θ_ref, rad.
    pub theta_ref: f64,
    /// Modified turning angular velocity reference ω_ref, rad/s.
    pub omega_ref: f64,
    /// The target ω_refc this step answered, rad/s.
    pub omega_refc: f64,
    /// Predicted peak |q_y| over the horizon, m (0 when `predicted` = 0).
    pub q_y_peak: f64,
    /// Predicted peak |τ| over the horizon, N·m (0 when `predicted` = 0).
    pub tau_peak: f64,
    /// Wall time of the whole MPC step (build + solve), ns.
    pub step_time_ns: u64,
    /// `header.seq` of the state estimate the step used (0: none was usable).
    pub estimate_seq: u64,
    /// The step's sample time (`CLOCK_MONOTONIC`, ns): the instant the inputs' ages were
    /// judged at. `header.stamp_ns` is later by the solve and the publish.
    pub sample_ns: u64,
    /// `header.seq` of the motion command in force at the step (the last valid one received;
    /// 0: none yet). Its v_ref is used; its ω_refc unless it was stale at `sample_ns`.
    pub motion_seq: u64,
    /// When the MPC received that motion command (`CLOCK_MONOTONIC`, ns; 0: none): its
    /// staleness is measured from here. With `estimate_seq` and `sample_ns` this names every
    /// input of the step, so a recording replays the MPC exactly (porter-record).
    pub motion_rx_ns: u64,
    /// The plan starts from the state predicted this far after `sample_ns`, when the
    /// reference is expected to reach the roll loop (the computation delay, bounded by
    /// `mpc.max_plan_delay`), ns.
    pub plan_delay_ns: u64,
    /// The plan's largest excess over the (tightened) q_y bounds, m: 0 when they hold; > 0
    /// only when no plan can hold them (the soft bounds' slack ε_q).
    pub q_y_excess: f64,
    /// The plan's largest excess over the τ bounds, N·m (ε_τ).
    pub tau_excess: f64,
    /// Interior-point iterations, summed over the step's solves.
    pub iterations: u32,
    /// [`SolverStatus`] code.
    pub solver_status: u8,
    /// [`FallbackKind`] code (0 = no fallback).
    pub fallback_kind: u8,
    /// [`Generator`] code: which reference generator the process runs.
    pub generator: u8,
    /// 1 = `q_y_peak` and `tau_peak` are the solved plan's predictions; 0 = nothing was
    /// predicted (a fallback, or the conventional generator): both are 0. The MPC never
    /// publishes NaN.
    pub predicted: u8,
    /// Working-set solves of the step (0: none ran).
    pub rounds: u8,
    /// [`SolvePath`] code.
    pub solve_path: u8,
    /// [`PayloadPlan`] code: which bag the MPC's model (and control's feed-forward) carries.
    #[serde(default)]
    pub payload_plan: u8,
    /// 1 while θ_ref carries the identification wiggle (`payload.excitation`).
    #[serde(default)]
    pub excitation: u8,
    /// Zero.
    #[serde(skip)]
    pub _reserved: [u8; 4],
    /// The bag's mass the MPC's model carries, kg (`payload_plan` says where it comes from).
    #[serde(default)]
    pub planned_payload_mass: f64,
    /// The bag's lateral moment m d the MPC's model and control's feed-forward carry, kg·m
    /// (absent before v6: 0, centred).
    #[serde(default)]
    pub planned_payload_moment: f64,
}
impl_payload!(MpcReference, "porter::MpcReference::v6");

impl MpcReference {
    /// Solver status (`None` for an unknown code).
    pub const fn status(&self) -> Option<SolverStatus> {
        SolverStatus::from_code(self.solver_status)
    }

    /// Sets the solver status.
    pub fn set_status(&mut self, status: SolverStatus) {
        self.solver_status = status.code();
    }

    /// Fallback kind (`None` for an unknown code).
    pub const fn fallback(&self) -> Option<FallbackKind> {
        FallbackKind::from_code(self.fallback_kind)
    }

    /// Sets the fallback kind.
    pub fn set_fallback(&mut self, kind: FallbackKind) {
        self.fallback_kind = kind.code();
    }

    /// Generator (`None` for an unknown code).
    pub const fn generator(&self) -> Option<Generator> {
        Generator::from_code(self.generator)
    }

    /// Sets the generator.
    pub fn set_generator(&mut self, g: Generator) {
        self.generator = g.code();
    }

    /// Solve path (`None` for an unknown code).
    pub const fn path(&self) -> Option<SolvePath> {
        SolvePath::from_code(self.solve_path)
    }

    /// Sets the solve path.
    pub fn set_path(&mut self, p: SolvePath) {
        self.solve_path = p.code();
    }

    /// Payload plan (`None` for an unknown code).
    pub const fn payload_plan(&self) -> Option<PayloadPlan> {
        PayloadPlan::from_code(self.payload_plan)
    }

    /// Sets the payload plan.
    pub fn set_payload_plan(&mut self, p: PayloadPlan) {
        self.payload_plan = p.code();
    }

    /// True when a fallback, not the QP solution, produced this reference.
    pub const fn fallback_used(&self) -> bool {
        self.fallback_kind != FallbackKind::None.code()
    }
}

/// Which bag the MPC plans with (`payload.design`, docs/payload.md).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PayloadPlan {
    /// The empty upper body, whatever is carried (`design = "nominal"`: the paper's MPC).
    Nominal,
    /// The heaviest bag allowed (`design = "robust"`, or adaptive without a confident
    /// estimate).
    Robust,
    /// The identified bag (`design = "adaptive"`, the estimate confident).
    Estimate,
}

impl PayloadPlan {
    pub const ALL: [PayloadPlan; 3] = [
        PayloadPlan::Nominal,
        PayloadPlan::Robust,
        PayloadPlan::Estimate,
    ];

    pub const fn code(self) -> u8 {
        match self {
            PayloadPlan::Nominal => 0,
            PayloadPlan::Robust => 1,
            PayloadPlan::Estimate => 2,
        }
    }

    pub const fn from_code(c: u8) -> Option<Self> {
        match c {
            0 => Some(PayloadPlan::Nominal),
            1 => Some(PayloadPlan::Robust),
            2 => Some(PayloadPlan::Estimate),
            _ => None,
        }
    }

    pub const fn name(self) -> &'static str {
        match self {
            PayloadPlan::Nominal => "nominal",
            PayloadPlan::Robust => "robust",
            PayloadPlan::Estimate => "estimate",
        }
    }
}

impl core::fmt::Display for PayloadPlan {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str(self.name())
    }
}
