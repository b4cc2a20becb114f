//! The paper's MPC reference generator (Section III and the Appendix), solved with clarabel.
//!
//! At each sample k it takes X[k] = [θ̈, θ̇, θ, θ̈[k−1], ω_ref[k−1]] (11), u[k−1] = [θ_ref[k−1],
//! ω_ref[k−1]], v_ref and ω_refc, solves the QP (33) subject to (39), (40), (43), and applies
//! Δu(k|k) (23). ω_ref[k−1]² enters c2 and c5, so P and A change during a turn, not only q and
//! b: every step rebuilds them (in place, no allocation) from state rows computed once.
//!
//! Beyond the paper:
//! - **Soft output bounds.** The q_y and τ bounds (18), (19) carry one slack each, ε_q and
//!   ε_τ ≥ 0 (the largest violation over the horizon), paid linearly with `mpc.soft` — an exact
//!   penalty: far above the bounds' multipliers, the answer is the hard QP's whenever the bounds
//!   can hold, and the least-violating plan when they cannot; the QP is never infeasible.
//!   θ_ref (20) stays a hard bound.
//! - **Working set.** Only a few of the hundreds of rows are ever active. Each step first
//!   predicts them from the previous step's active ones; a predicted point that satisfies the
//!   complete QP's KKT conditions is the answer without a clarabel solve. Else it solves with
//!   that working set of rows, checks every row of the complete QP at that answer, adds the
//!   violated ones and solves again until none is. The answer then solves the complete QP: it
//!   is optimal for a relaxation of it and feasible for it. Past `mpc.solver.max_rounds` solves, or a set larger than `working_set_rows`, or a
//!   failed solve, the complete QP is solved; [`SolvePath`] says which happened.
//! - **Move blocking and constraint points between samples** ([`prediction`]).
//!
//! Typos of the print resolved from the derivation (docs/paper.md has the reasoning):
//! - (31): the u[k−1] column runs up to Σ_{i<Np} AⁱB (see [`prediction`]).
//! - Θ names both a prediction matrix and the θ_ref vector: here `theta` is the matrix and
//!   θ_ref bounds are on u's first component.
//! - (35)/(36): the right-hand sides are [max; −min].
//! - (41)–(44): "M" is the Nu×2Nu selection of θ_ref; (43) reads F_y ΔU ≤ −F_x1 u[k−1] + f
//!   with F_xi = Σ_{j≥i} F_j, i.e. θ_ref(k+j|k) = θ_ref[k−1] + Σ_{l≤j} Δθ_ref(k+l|k) is bounded
//!   for j = 0 … Nu−1 ((21) bounds θ_ref(k|k) … θ_ref(k+Nu−1|k), the ones actually applied).
//!   With move blocking θ_ref changes only at the moves: it is bounded at each of them.

mod condense;
pub mod node;
pub mod payload;
pub mod prediction;
mod working_set;

use clarabel::algebra::CscMatrix;
use clarabel::solver::{
    DefaultSettings, DefaultSettingsBuilder, DefaultSolver, IPSolver, NonnegativeConeT,
    SolverStatus, SupportedConeT,
};
use nalgebra::{DMatrix, SMatrix, Vector2};
use porter_config::{Bounds, Config, Preset, Robot, Soft, Weights};
use porter_model::{
    AugmentedModel, Matrix5, Matrix5x2, NU, NX, OutputCoefficients, RollLoopModel, input, state,
};

use condense::CostGrams;
pub use prediction::Prediction;
use working_set::WorkingSet;

/// X[k] of (11).
pub type StateVector = SMatrix<f64, NX, 1>;

/// What the MPC needs at sample k.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MpcInput {
    /// X[k] = [θ̈, θ̇, θ, θ̈[k−1], ω_ref[k−1]] (11). Its last entry also gives ω_ref² for c2, c5.
    pub x: [f64; NX],
    /// u[k−1] = [θ_ref[k−1], ω_ref[k−1]].
    pub u_prev: [f64; NU],
    /// ω_ref[k−2] [rad/s]: where ω starts on the first interval when the design models the
    /// yaw loop's lag (`yaw_time_constant` > 0; [`prediction::Prediction::with_yaw_lag`]).
    pub omega_ref_prev2: f64,
    /// v_ref [m/s] (c3, c6).
    pub v_ref: f64,
    /// ω_refc [rad/s], the requested turning rate (22).
    pub omega_refc: f64,
}

impl MpcInput {
    /// From rest: X[0] = 0, u[−1] = 0.
    pub fn at_rest(v_ref: f64, omega_refc: f64) -> Self {
        MpcInput {
            x: [0.0; NX],
            u_prev: [0.0; NU],
            omega_ref_prev2: 0.0,
            v_ref,
            omega_refc,
        }
    }

    fn is_finite(&self) -> bool {
        self.x.iter().chain(&self.u_prev).all(|v| v.is_finite())
            && self.omega_ref_prev2.is_finite()
            && self.v_ref.is_finite()
            && self.omega_refc.is_finite()
    }
}

/// How a step ended. `Solved`/`AlmostSolved` use the QP's answer; everything else uses the
/// fallback. Stable numeric codes (published on the MPC reference topic).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum StepStatus {
    Solved = 0,
    AlmostSolved = 1,
    /// The input held NaN or infinity; the solver was not called.
    InvalidInput = 2,
    PrimalInfeasible = 3,
    DualInfeasible = 4,
    MaxIterations = 5,
    MaxTime = 6,
    NumericalError = 7,
    InsufficientProgress = 8,
    /// The solver reported success but returned a non-finite value.
    NonFiniteSolution = 9,
    /// clarabel refused the data update (should not happen with presolve off).
    UpdateRejected = 10,
    Other = 11,
}

impl StepStatus {
    fn from_clarabel(s: SolverStatus) -> Self {
        match s {
            SolverStatus::Solved => StepStatus::Solved,
            SolverStatus::AlmostSolved => StepStatus::AlmostSolved,
            SolverStatus::PrimalInfeasible | SolverStatus::AlmostPrimalInfeasible => {
                StepStatus::PrimalInfeasible
            }
            SolverStatus::DualInfeasible | SolverStatus::AlmostDualInfeasible => {
                StepStatus::DualInfeasible
            }
            SolverStatus::MaxIterations => StepStatus::MaxIterations,
            SolverStatus::MaxTime => StepStatus::MaxTime,
            SolverStatus::NumericalError => StepStatus::NumericalError,
            SolverStatus::InsufficientProgress => StepStatus::InsufficientProgress,
            _ => StepStatus::Other,
        }
    }

    pub fn is_ok(self) -> bool {
        matches!(self, StepStatus::Solved | StepStatus::AlmostSolved)
    }

    /// The status as a word for logs, tables and JSON.
    pub fn name(self) -> &'static str {
        match self {
            StepStatus::Solved => "Solved",
            StepStatus::AlmostSolved => "AlmostSolved",
            StepStatus::InvalidInput => "InvalidInput",
            StepStatus::PrimalInfeasible => "PrimalInfeasible",
            StepStatus::DualInfeasible => "DualInfeasible",
            StepStatus::MaxIterations => "MaxIterations",
            StepStatus::MaxTime => "MaxTime",
            StepStatus::NumericalError => "NumericalError",
            StepStatus::InsufficientProgress => "InsufficientProgress",
            StepStatus::NonFiniteSolution => "NonFiniteSolution",
            StepStatus::UpdateRejected => "UpdateRejected",
            StepStatus::Other => "Other",
        }
    }
}

/// Which QP a step's answer came from. Stable numeric codes (published on the MPC reference
/// topic).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum SolvePath {
    /// No solve: the input was refused.
    NotSolved = 0,
    /// The working set; its answer satisfied every row of the complete QP.
    WorkingSet = 1,
    /// The complete QP, as configured (`mpc.solver.working_set = false`).
    Complete = 2,
    /// The complete QP: the working set took `mpc.solver.max_rounds` solves without covering
    /// every violated row.
    CompleteAfterRounds = 3,
    /// The complete QP: the working set outgrew `mpc.solver.working_set_rows`.
    CompleteAfterSize = 4,
    /// The complete QP: a working-set solve failed.
    CompleteAfterFailure = 5,
}

impl SolvePath {
    pub const ALL: [SolvePath; 6] = [
        SolvePath::NotSolved,
        SolvePath::WorkingSet,
        SolvePath::Complete,
        SolvePath::CompleteAfterRounds,
        SolvePath::CompleteAfterSize,
        SolvePath::CompleteAfterFailure,
    ];

    pub const fn code(self) -> u8 {
        self as u8
    }

    pub fn from_code(c: u8) -> Option<Self> {
        Self::ALL.into_iter().find(|p| p.code() == c)
    }

    /// The path as a word for logs, tables and JSON.
    pub fn name(self) -> &'static str {
        match self {
            SolvePath::NotSolved => "not-solved",
            SolvePath::WorkingSet => "working-set",
            SolvePath::Complete => "complete",
            SolvePath::CompleteAfterRounds => "complete-after-rounds",
            SolvePath::CompleteAfterSize => "complete-after-size",
            SolvePath::CompleteAfterFailure => "complete-after-failure",
        }
    }

    /// True when the working set was tried and given up for the complete QP.
    pub fn gave_up(self) -> bool {
        matches!(
            self,
            SolvePath::CompleteAfterRounds
                | SolvePath::CompleteAfterSize
                | SolvePath::CompleteAfterFailure
        )
    }
}

/// What a failed step applies instead of the QP's answer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum Fallback {
    /// Δu from the last successful plan for this sample (the receding horizon's next move),
    /// while the plan lasts.
    ShiftedPlan = 1,
    /// Δu = 0: hold u[k−1] (the last plan is used up, or there was none).
    Hold = 2,
}

/// The result of one step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MpcOutput {
    /// θ_ref[k] [rad]
    pub theta_ref: f64,
    /// ω_ref[k] [rad/s]
    pub omega_ref: f64,
    /// Δu(k|k) applied.
    pub delta_u: [f64; NU],
    pub status: StepStatus,
    /// Interior-point iterations, summed over the step's solves.
    pub iterations: u32,
    /// Working-set solves (0 when none ran).
    pub rounds: u32,
    pub path: SolvePath,
    pub fallback: Option<Fallback>,
    /// max_i |q̂_y(k+i|k)| [m] of the plan (NaN-free: 0 when there is no plan).
    pub predicted_peak_q_y: f64,
    /// max_i |τ̂(k+i|k)| [N·m] of the plan.
    pub predicted_peak_tau: f64,
    /// The plan's largest violation of the (tightened) q_y bounds, ε_q [m]: 0 when they hold.
    pub slack_q_y: f64,
    /// The plan's largest violation of the τ bounds, ε_τ [N·m].
    pub slack_tau: f64,
}

/// Why the MPC could not be built.
#[derive(Debug, thiserror::Error)]
pub enum MpcError {
    #[error("clarabel rejected the QP at construction: {0}")]
    Setup(String),
    #[error("clarabel settings rejected: {0}")]
    Settings(String),
    #[error("MPC preset {0:?} not found in mpc.presets")]
    UnknownPreset(String),
}

/// Everything the MPC is built from (validated values from `porter-config`).
#[derive(Debug, Clone)]
pub struct MpcParams {
    pub robot: Robot,
    pub model: AugmentedModel,
    /// The closed roll loop (6) and Ts it was discretised at (for the points between samples).
    pub roll_loop: porter_config::RollLoop,
    pub ts: f64,
    pub np: usize,
    /// The samples at which the input may change (move blocking).
    pub moves: Vec<usize>,
    /// q_y / τ constraint points per Ts (1: at the samples, as the paper) ...
    pub constraint_substeps: usize,
    /// ... on this many leading intervals.
    pub constraint_intervals: usize,
    /// The q_y bounds are tightened by this on each side in the QP [m] (0: the paper).
    pub q_y_margin: f64,
    /// τ kept this far inside its bounds [N·m] (`tau_margin` of the preset).
    pub tau_margin: f64,
    /// Control's yaw loop between the samples, first order [s] (`yaw_time_constant`; 0: (10)).
    pub yaw_time_constant: f64,
    /// Per second ([`Weights`]); [`MpcParams::step_weights`] gives them per step.
    pub weights: Weights,
    pub bounds: Bounds,
    /// The soft bounds' penalties; `None`: hard q_y and τ bounds, as the paper (the QP can then
    /// be infeasible).
    pub soft: Option<Soft>,
    pub solver: porter_config::Solver,
}

/// The weights of (17)/(24) per prediction step and per move, from the per-second ones.
#[derive(Debug, Clone, PartialEq)]
pub struct StepWeights {
    /// Per prediction step i = 1 … Np: [q_y, τ, ω, j_x] (Q_opt; Q_optf at Np) (24).
    pub q_diag: Vec<[f64; 4]>,
    /// Per move l: W on [Δθ_ref, Δω_ref].
    pub w_diag: Vec<[f64; 2]>,
}

impl MpcParams {
    /// From the configuration, with its active preset.
    pub fn from_config(cfg: &Config) -> Self {
        Self::from_preset(cfg, cfg.mpc.active())
    }

    /// From the configuration, with a named preset.
    pub fn with_preset(cfg: &Config, preset: &str) -> Result<Self, MpcError> {
        let p = cfg
            .mpc
            .preset(preset)
            .ok_or_else(|| MpcError::UnknownPreset(preset.to_owned()))?;
        Ok(Self::from_preset(cfg, p))
    }

    /// From the configuration's shared settings and a design.
    pub fn from_preset(cfg: &Config, p: &Preset) -> Self {
        MpcParams {
            robot: cfg.robot,
            model: AugmentedModel::from_config(&cfg.roll_loop, p.ts),
            roll_loop: cfg.roll_loop,
            ts: p.ts,
            np: p.np,
            moves: p.moves.clone(),
            constraint_substeps: p.constraint_substeps,
            constraint_intervals: p.constraint_intervals,
            q_y_margin: p.q_y_margin,
            tau_margin: p.tau_margin,
            yaw_time_constant: p.yaw_time_constant,
            weights: p.weights,
            bounds: cfg.mpc.bounds,
            soft: Some(cfg.mpc.soft),
            solver: cfg.mpc.solver,
        }
    }

    /// The same design with its q_y and τ bounds at the samples only and no margin: the
    /// paper's MPC (what the conventional generator's ω_ref shadow plans with).
    pub fn at_samples_only(mut self) -> Self {
        self.constraint_substeps = 1;
        self.constraint_intervals = 0;
        self.q_y_margin = 0.0;
        self.tau_margin = 0.0;
        self.yaw_time_constant = 0.0;
        self
    }

    /// The same design as a reference solve: the complete QP (no working set), iterative
    /// refinement and equilibration on, up to 400 iterations, every tolerance at `tol`. What the
    /// working set's answers are checked against (tests and benchmarks).
    pub fn complete_qp_reference(mut self, tol: f64) -> Self {
        self.solver.working_set = false;
        self.solver.iterative_refinement = true;
        self.solver.equilibrate = true;
        self.solver.max_iter = 400;
        self.solver.tol_gap_abs = tol;
        self.solver.tol_gap_rel = tol;
        self.solver.tol_feas = tol;
        self
    }

    /// N_m, the number of moves.
    pub fn n_moves(&self) -> usize {
        self.moves.len()
    }

    /// The weights the QP applies per step and per move ([`Weights`] are per second): stage
    /// weights × Ts, the jerk's ÷ Ts, W ÷ (the move's spacing × Ts), terminal as given.
    pub fn step_weights(&self) -> StepWeights {
        let w = &self.weights;
        let ts = self.ts;
        let q_diag = (0..self.np)
            .map(|i| {
                if i + 1 == self.np {
                    [
                        w.q_y_terminal,
                        w.tau_terminal,
                        w.omega_terminal,
                        w.jerk_terminal,
                    ]
                } else {
                    [w.q_y * ts, w.tau * ts, w.omega * ts, w.jerk / ts]
                }
            })
            .collect();
        let w_diag = self
            .moves
            .iter()
            .enumerate()
            .map(|(l, &m)| {
                // Δu_l changes the input held since the previous move (since u[k−1], one
                // sample back, for the first).
                let spacing = if l == 0 { 1 } else { m - self.moves[l - 1] } as f64 * ts;
                [w.delta_theta_ref / spacing, w.delta_omega_ref / spacing]
            })
            .collect();
        StepWeights { q_diag, w_diag }
    }
}

/// Where an entry of the complete constraint matrix A (CSC order) takes its value from.
#[derive(Debug, Clone, Copy)]
enum AEntry {
    QyUpper(usize),
    QyLower(usize),
    TauUpper(usize),
    TauLower(usize),
    ThetaUpper,
    ThetaLower,
    OmegaUpper,
    OmegaLower,
    /// −1: a slack's column in its rows, and −ε ≤ 0.
    MinusOne,
}

/// What a row of the complete QP bounds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RowKind {
    QyUpper,
    QyLower,
    TauUpper,
    TauLower,
    ThetaUpper,
    ThetaLower,
    /// |ω_ref| ≤ `mpc.bounds.omega_ref_max` at each move (hard: the turn rates the robot has).
    OmegaUpper,
    OmegaLower,
    /// −ε_q ≤ 0, −ε_τ ≤ 0.
    SlackSign,
}

/// Dense form of one step's QP, for tests and diagnostics:
/// min ½ xᵀ P x + qᵀ x  s.t.  A x ≤ b, x = [ΔU, ε_q, ε_τ] (no ε with hard bounds).
#[derive(Debug, Clone)]
pub struct DenseQp {
    pub p: DMatrix<f64>,
    pub q: Vec<f64>,
    pub a: DMatrix<f64>,
    pub b: Vec<f64>,
}

/// The condensed QP of one step, rebuilt in place from each input: the cost (33) and the
/// constraints (39), (40), (43) as clarabel's P, q, A, b. Owns every work buffer.
///
/// Variables x = [ΔU (2·N_m), ε_q, ε_τ]. Rows of the complete QP, in order: q_y ≤ max,
/// −q_y ≤ −min, τ ≤ max, −τ ≤ −min (one per constraint point each), θ_ref ≤ max, −θ_ref ≤ −min,
/// ω_ref ≤ max, −ω_ref ≤ max (one per move each), then −ε_q ≤ 0, −ε_τ ≤ 0. The first
/// 4·points + 4·N_m rows are the working set's candidates ([`QpBuilder::n_candidates`]).
#[derive(Clone)]
pub struct QpBuilder {
    params: MpcParams,
    prediction: Prediction,
    weights: StepWeights,
    /// The constant part of H: Θ_ωᵀQ_ωΘ_ω + Θ_jᵀQ_jΘ_j + W.
    h_const: DMatrix<f64>,
    /// The q_y and τ share of H and ΘᵀQE, per pair of state rows.
    grams: CostGrams,
    p_template: CscMatrix<f64>,
    a_template: CscMatrix<f64>,
    a_entries: Vec<AEntry>,
    theta_q: DMatrix<f64>,
    theta_tau: DMatrix<f64>,
    /// max_c |theta_q(i, c)|, max_c |theta_tau(i, c)| per constraint point.
    norm_q: Vec<f64>,
    norm_tau: Vec<f64>,
    /// Free responses Φ_s X + Υ_s u[k−1] of θ̈, θ, ω and θ̈[k−1] at every constraint point.
    free_state: [Vec<f64>; 4],
    free_q: Vec<f64>,
    free_tau: Vec<f64>,
    /// A bag's lateral moment: its constant share of τ and q_y ([`Mpc::set_lateral_moment`]).
    lateral: porter_model::LateralMoment,
    free_omega: Vec<f64>,
    free_jerk: Vec<f64>,
    h: DMatrix<f64>,
    grad: Vec<f64>,
    p_nz: Vec<f64>,
    q_vec: Vec<f64>,
    a_nz: Vec<f64>,
    b_vec: Vec<f64>,
    /// Whether `a_nz` holds this build's values (filled only for the complete QP).
    a_filled: bool,
}

impl QpBuilder {
    pub fn new(params: MpcParams) -> Self {
        let np = params.np;
        let sub: Vec<(Matrix5, Matrix5x2)> = (1..params.constraint_substeps)
            .map(|j| {
                let dt = params.ts * j as f64 / params.constraint_substeps as f64;
                let r = RollLoopModel::new(&params.roll_loop).discretize(dt);
                let mut a = Matrix5::identity();
                a.fixed_view_mut::<3, 3>(0, 0).copy_from(&r.a_r);
                let mut b = Matrix5x2::zeros();
                b.fixed_view_mut::<3, 1>(0, input::THETA_REF)
                    .copy_from(&r.b_r);
                (a, b)
            })
            .collect();
        let prediction = Prediction::new(
            &params.model,
            &sub,
            np,
            &params.moves,
            params.constraint_intervals,
        )
        .with_yaw_lag(params.ts, params.yaw_time_constant);
        let n_du = prediction.n_du();
        let nm = prediction.n_moves();
        let n_slack = if params.soft.is_some() { 2 } else { 0 };
        let n = n_du + n_slack;
        // Constraint points: the samples, then the points between them.
        let npc = prediction.n_points();
        let m = 4 * npc + 4 * nm + n_slack;
        let weights = params.step_weights();

        // The ω and j_x rows do not depend on v_ref or ω_ref²: their share of H is constant.
        let th_omega = &prediction.state_rows(state::OMEGA_REF_PREV).theta;
        let th_jerk = &prediction.state_rows(state::THETA_DDOT).theta
            - &prediction.state_rows(state::THETA_DDOT_PREV).theta;
        let mut h_const = DMatrix::zeros(n_du, n_du);
        for (i, qd) in weights.q_diag.iter().enumerate() {
            for a in 0..n_du {
                for b in 0..n_du {
                    h_const[(a, b)] += qd[2] * th_omega[(i, a)] * th_omega[(i, b)]
                        + qd[3] * th_jerk[(i, a)] * th_jerk[(i, b)];
                }
            }
        }
        for (l, w) in weights.w_diag.iter().enumerate() {
            h_const[(NU * l + input::THETA_REF, NU * l + input::THETA_REF)] += w[0];
            h_const[(NU * l + input::OMEGA_REF, NU * l + input::OMEGA_REF)] += w[1];
        }

        // Sparsity of P: the dense upper triangle of the ΔU block; the slacks' columns are
        // empty (they are paid linearly).
        let mut colptr = vec![0];
        let mut rowval = Vec::new();
        for j in 0..n {
            if j < n_du {
                rowval.extend(0..=j);
            }
            colptr.push(rowval.len());
        }
        let nnz_p = rowval.len();
        let p_template = CscMatrix::new(n, n, colptr, rowval, vec![0.0; nnz_p]);

        // Sparsity of A: structural, independent of the values (which can be zero, e.g. c3 at
        // v_ref = 0), so one pattern serves every step.
        let mut colptr = vec![0];
        let mut rowval = Vec::new();
        let mut a_entries = Vec::new();
        type Make = fn(usize) -> AEntry;
        let blocks: [(usize, Make); 4] = [
            (0, AEntry::QyUpper),
            (npc, AEntry::QyLower),
            (2 * npc, AEntry::TauUpper),
            (3 * npc, AEntry::TauLower),
        ];
        for col in 0..n_du {
            let l = col / NU;
            let (first_sample, first_sub) = prediction.first_rows_of_move(l);
            for (offset, make) in blocks {
                // Δu_l first acts on the prediction step m_l + 1 (row index m_l) and on the
                // points of interval m_l (after X[k+m_l]).
                for i in first_sample..np {
                    rowval.push(offset + i);
                    a_entries.push(make(i));
                }
                for r in first_sub..npc {
                    rowval.push(offset + r);
                    a_entries.push(make(r));
                }
            }
            // θ_ref (ω_ref) at move j contains Δθ_ref (Δω_ref) of every move l ≤ j.
            let (first, up, lo) = if col % NU == input::THETA_REF {
                (4 * npc, AEntry::ThetaUpper, AEntry::ThetaLower)
            } else {
                (4 * npc + 2 * nm, AEntry::OmegaUpper, AEntry::OmegaLower)
            };
            for j in l..nm {
                rowval.push(first + j);
                a_entries.push(up);
            }
            for j in l..nm {
                rowval.push(first + nm + j);
                a_entries.push(lo);
            }
            colptr.push(rowval.len());
        }
        for s in 0..n_slack {
            // ε_q in every q_y row, ε_τ in every τ row, then its own sign row.
            let offset = 2 * s * npc;
            for r in offset..offset + 2 * npc {
                rowval.push(r);
                a_entries.push(AEntry::MinusOne);
            }
            rowval.push(4 * npc + 4 * nm + s);
            a_entries.push(AEntry::MinusOne);
            colptr.push(rowval.len());
        }
        let nnz_a = rowval.len();
        let a_template = CscMatrix::new(m, n, colptr, rowval, vec![0.0; nnz_a]);

        let grams = CostGrams::new(&prediction);
        QpBuilder {
            params,
            prediction,
            weights,
            h_const,
            grams,
            p_template,
            a_template,
            a_entries,
            theta_q: DMatrix::zeros(npc, n_du),
            theta_tau: DMatrix::zeros(npc, n_du),
            norm_q: vec![0.0; npc],
            norm_tau: vec![0.0; npc],
            free_state: std::array::from_fn(|_| vec![0.0; npc]),
            free_q: vec![0.0; npc],
            free_tau: vec![0.0; npc],
            lateral: porter_model::LateralMoment::default(),
            free_omega: vec![0.0; np],
            free_jerk: vec![0.0; np],
            h: DMatrix::zeros(n_du, n_du),
            grad: vec![0.0; n_du],
            p_nz: vec![0.0; nnz_p],
            q_vec: vec![0.0; n],
            a_nz: vec![0.0; nnz_a],
            b_vec: vec![0.0; m],
            a_filled: false,
        }
    }

    pub fn params(&self) -> &MpcParams {
        &self.params
    }

    pub fn prediction(&self) -> &Prediction {
        &self.prediction
    }

    /// The weights per step and per move.
    pub fn step_weights(&self) -> &StepWeights {
        &self.weights
    }

    /// Number of constraint rows of the complete QP, 4·points + 4·N_m (+ 2 slack signs).
    pub fn n_constraints(&self) -> usize {
        self.b_vec.len()
    }

    /// Number of variables: 2·N_m (+ 2 slacks).
    pub fn n_variables(&self) -> usize {
        self.q_vec.len()
    }

    /// Rows the working set chooses from: every q_y, τ, θ_ref and ω_ref row (the slack signs
    /// are always in).
    pub fn n_candidates(&self) -> usize {
        4 * self.free_q.len() + 4 * self.prediction.n_moves()
    }

    /// Whether the q_y and τ bounds are soft (x ends with ε_q, ε_τ).
    pub fn is_soft(&self) -> bool {
        self.params.soft.is_some()
    }

    /// What row `r` of the complete QP bounds, and at which constraint point (q_y, τ) or move
    /// (θ_ref) or slack (0 = ε_q, 1 = ε_τ).
    pub fn row_kind(&self, r: usize) -> (RowKind, usize) {
        let npc = self.free_q.len();
        let nm = self.prediction.n_moves();
        let kinds = [
            RowKind::QyUpper,
            RowKind::QyLower,
            RowKind::TauUpper,
            RowKind::TauLower,
        ];
        if r < 4 * npc {
            (kinds[r / npc], r % npc)
        } else if r < 4 * npc + nm {
            (RowKind::ThetaUpper, r - 4 * npc)
        } else if r < 4 * npc + 2 * nm {
            (RowKind::ThetaLower, r - 4 * npc - nm)
        } else if r < 4 * npc + 3 * nm {
            (RowKind::OmegaUpper, r - 4 * npc - 2 * nm)
        } else if r < 4 * npc + 4 * nm {
            (RowKind::OmegaLower, r - 4 * npc - 3 * nm)
        } else {
            (RowKind::SlackSign, r - 4 * npc - 4 * nm)
        }
    }

    /// Fills P, q, b for `input` (assumed finite), and the condensed rows every row of A is
    /// made of; A's own values only on [`QpBuilder::fill_a`]. No allocation.
    pub fn build(&mut self, input: &MpcInput) {
        let np = self.params.np;
        let n_du = self.prediction.n_du();
        let npc = self.free_q.len();
        let x = StateVector::from_column_slice(&input.x);
        let u_prev = Vector2::new(input.u_prev[0], input.u_prev[1]);
        // ω_ref[k−1]², held over the horizon (Appendix A).
        let omega_sq = input.x[state::OMEGA_REF_PREV].powi(2);
        let k = OutputCoefficients::new(&self.params.robot, input.v_ref, omega_sq);
        let cq = [k.c1, k.c2, k.c3];
        let ct = [k.c4, k.c5, k.c6];
        let pr = &self.prediction;
        // The free response of each state the outputs read, once; the outputs combine them.
        for (f, st) in self.free_state.iter_mut().zip(prediction::FREE_STATES) {
            pr.state_free_into(st, &x, &u_prev, f);
        }
        for (f, w) in self.free_state[2].iter_mut().zip(pr.omega_start_weights()) {
            *f += w * input.omega_ref_prev2;
        }
        let [f_dd, f_th, f_w, f_ddp] = &self.free_state;
        // A bag off the centre line: a constant over the horizon at ω_ref[k−1]² held, as c2,
        // c5 take it (0 for a centred bag).
        let (tau_mu, q_mu) = self.lateral.linear_shares(&self.params.robot, omega_sq);
        for i in 0..npc {
            self.free_q[i] = cq[0] * f_dd[i] + cq[1] * f_th[i] + cq[2] * f_w[i] + q_mu;
            self.free_tau[i] = ct[0] * f_dd[i] + ct[1] * f_th[i] + ct[2] * f_w[i] + tau_mu;
        }
        for i in 0..np {
            self.free_omega[i] = f_w[i];
            self.free_jerk[i] = f_dd[i] - f_ddp[i];
        }
        // The condensed q_y and τ rows at every constraint point: Σ_s c_s Θ_s, column by column.
        let th = [
            &pr.state_rows(state::THETA_DDOT).theta,
            &pr.state_rows(state::THETA).theta,
            &pr.state_rows(state::OMEGA_REF_PREV).theta,
        ];
        self.norm_q.fill(0.0);
        self.norm_tau.fill(0.0);
        for c in 0..n_du {
            let (a0, a1, a2) = (th[0].column(c), th[1].column(c), th[2].column(c));
            let oq = &mut self.theta_q.as_mut_slice()[c * npc..(c + 1) * npc];
            let ot = &mut self.theta_tau.as_mut_slice()[c * npc..(c + 1) * npc];
            for i in 0..npc {
                let (d, t, w) = (a0[i], a1[i], a2[i]);
                let q = cq[0] * d + cq[1] * t + cq[2] * w;
                let tau = ct[0] * d + ct[1] * t + ct[2] * w;
                oq[i] = q;
                ot[i] = tau;
                self.norm_q[i] = self.norm_q[i].max(q.abs());
                self.norm_tau[i] = self.norm_tau[i].max(tau.abs());
            }
        }

        // H = ΘᵀQΘ + W (33) (upper triangle), and ΘᵀQE with E = R − ΦX − Υu[k−1] (34), R (22):
        // the ω and j_x shares (constant H, the gradient over the horizon), then q_y and τ.
        self.h.copy_from(&self.h_const);
        self.grad.fill(0.0);
        let th_omega = &pr.state_rows(state::OMEGA_REF_PREV).theta;
        let th_dd = &pr.state_rows(state::THETA_DDOT).theta;
        let th_ddp = &pr.state_rows(state::THETA_DDOT_PREV).theta;
        for a in 0..n_du {
            let (cw, cd, cp) = (th_omega.column(a), th_dd.column(a), th_ddp.column(a));
            let mut g = 0.0;
            for i in 0..np {
                let [_, _, ww, wj] = self.weights.q_diag[i];
                let e_w = input.omega_refc - self.free_omega[i];
                let e_j = -self.free_jerk[i];
                g += ww * cw[i] * e_w + wj * (cd[i] - cp[i]) * e_j;
            }
            self.grad[a] = g;
        }
        let stage = self.weights.q_diag.first().copied().unwrap_or_default();
        let terminal = self.weights.q_diag.last().copied().unwrap_or_default();
        // With Np = 1 the only step is the terminal one: no stage share.
        let stage = if np > 1 { stage } else { [0.0; 4] };
        let mut xu = [0.0; NX + NU];
        xu[..NX].copy_from_slice(&input.x);
        xu[NX..].copy_from_slice(&input.u_prev);
        self.grams.add_to(
            &mut self.h,
            &mut self.grad,
            condense::Outputs {
                q_y: cq,
                tau: ct,
                w_q_y: [stage[0], terminal[0]],
                w_tau: [stage[1], terminal[1]],
            },
            &xu,
        );
        // clarabel minimises ½xᵀPx + qᵀx: P = 2H, q = −2ΘᵀQE is V[k] − EᵀQE of (33); the
        // slacks cost ρ·ε.
        let mut idx = 0;
        for j in 0..n_du {
            for i in 0..=j {
                self.p_nz[idx] = 2.0 * self.h[(i, j)];
                idx += 1;
            }
        }
        for (qv, g) in self.q_vec.iter_mut().zip(&self.grad) {
            *qv = -2.0 * g;
        }
        if let Some(soft) = self.params.soft {
            self.q_vec[n_du] = soft.q_y;
            self.q_vec[n_du + 1] = soft.tau;
        }

        // b: [max − free; −min + free] for q_y and τ ((35), (36) with the signs corrected), and
        // (43) for θ_ref.
        let bd = &self.params.bounds;
        let m_q = self.params.q_y_margin;
        let m_tau = self.params.tau_margin;
        for i in 0..npc {
            self.b_vec[i] = bd.q_y_max - m_q - self.free_q[i];
            self.b_vec[npc + i] = -(bd.q_y_min + m_q) + self.free_q[i];
            self.b_vec[2 * npc + i] = bd.tau_max - m_tau - self.free_tau[i];
            self.b_vec[3 * npc + i] = -(bd.tau_min + m_tau) + self.free_tau[i];
        }
        let nm = self.prediction.n_moves();
        let theta_prev = input.u_prev[input::THETA_REF];
        for j in 0..nm {
            self.b_vec[4 * npc + j] = bd.theta_ref_max - theta_prev;
            self.b_vec[4 * npc + nm + j] = -bd.theta_ref_min + theta_prev;
        }
        let omega_prev = input.u_prev[input::OMEGA_REF];
        for j in 0..nm {
            self.b_vec[4 * npc + 2 * nm + j] = bd.omega_ref_max - omega_prev;
            self.b_vec[4 * npc + 3 * nm + j] = bd.omega_ref_max + omega_prev;
        }
        for b in &mut self.b_vec[4 * npc + 4 * nm..] {
            *b = 0.0;
        }
        self.a_filled = false;
    }

    /// A's values of the complete QP for the last build, in the CSC order fixed at
    /// construction ((39), (40), (43)). No allocation.
    pub fn fill_a(&mut self) {
        let n_du = self.prediction.n_du();
        for col in 0..self.a_template.n {
            let range = self.a_template.colptr[col]..self.a_template.colptr[col + 1];
            for (nz, e) in self.a_nz[range.clone()]
                .iter_mut()
                .zip(&self.a_entries[range])
            {
                *nz = match *e {
                    AEntry::QyUpper(i) => self.theta_q[(i, col)],
                    AEntry::QyLower(i) => -self.theta_q[(i, col)],
                    AEntry::TauUpper(i) => self.theta_tau[(i, col)],
                    AEntry::TauLower(i) => -self.theta_tau[(i, col)],
                    AEntry::ThetaUpper | AEntry::OmegaUpper => 1.0,
                    AEntry::ThetaLower | AEntry::OmegaLower => -1.0,
                    AEntry::MinusOne => {
                        debug_assert!(col >= n_du);
                        -1.0
                    }
                };
            }
        }
        self.a_filled = true;
    }

    /// Row `r` of the complete QP: its coefficients over x into `a` (length
    /// [`QpBuilder::n_variables`]) and its right-hand side. No allocation.
    pub fn row(&self, r: usize, a: &mut [f64]) -> f64 {
        let n_du = self.prediction.n_du();
        a.fill(0.0);
        let (kind, i) = self.row_kind(r);
        let (src, sign, slack) = match kind {
            RowKind::QyUpper => (Some(&self.theta_q), 1.0, Some(0)),
            RowKind::QyLower => (Some(&self.theta_q), -1.0, Some(0)),
            RowKind::TauUpper => (Some(&self.theta_tau), 1.0, Some(1)),
            RowKind::TauLower => (Some(&self.theta_tau), -1.0, Some(1)),
            RowKind::ThetaUpper
            | RowKind::ThetaLower
            | RowKind::OmegaUpper
            | RowKind::OmegaLower => {
                let sign = if matches!(kind, RowKind::ThetaUpper | RowKind::OmegaUpper) {
                    1.0
                } else {
                    -1.0
                };
                let c = if matches!(kind, RowKind::ThetaUpper | RowKind::ThetaLower) {
                    input::THETA_REF
                } else {
                    input::OMEGA_REF
                };
                for l in 0..=i {
                    a[NU * l + c] = sign;
                }
                (None, sign, None)
            }
            RowKind::SlackSign => {
                a[n_du + i] = -1.0;
                (None, 1.0, None)
            }
        };
        if let Some(th) = src {
            for c in 0..n_du {
                a[c] = sign * th[(i, c)];
            }
        }
        if let (Some(s), true) = (slack, self.is_soft()) {
            a[n_du + s] = -1.0;
        }
        self.b_vec[r]
    }

    /// The right-hand side of row `r` of the last build.
    pub fn rhs(&self, r: usize) -> f64 {
        self.b_vec[r]
    }

    /// Every right-hand side of the last build (row order of the complete QP).
    pub fn rhs_all(&self) -> &[f64] {
        &self.b_vec
    }

    /// max_c |Θ_q(i, c)| and max_c |Θ_τ(i, c)| per constraint point (ΔU columns only).
    pub fn row_norms(&self) -> (&[f64], &[f64]) {
        (&self.norm_q, &self.norm_tau)
    }

    /// q̂_y and τ̂ at every constraint point for ΔU `du` (the first 2·N_m entries of x are
    /// read), from the last build, into `q_out`, `tau_out`. No allocation.
    pub fn outputs_at(&self, du: &[f64], q_out: &mut [f64], tau_out: &mut [f64]) {
        let n_du = self.prediction.n_du();
        for i in 0..self.free_q.len() {
            let (mut q, mut t) = (self.free_q[i], self.free_tau[i]);
            for (a, d) in du[..n_du].iter().enumerate() {
                q += self.theta_q[(i, a)] * d;
                t += self.theta_tau[(i, a)] * d;
            }
            q_out[i] = q;
            tau_out[i] = t;
        }
    }

    /// The q_y and τ constraint rows of the last build at every constraint point (the Np
    /// samples, then the points between them): free responses and condensed rows. For tests.
    pub fn constraint_rows(&self) -> (&[f64], &[f64], &DMatrix<f64>, &DMatrix<f64>) {
        (&self.free_q, &self.free_tau, &self.theta_q, &self.theta_tau)
    }

    /// max |q̂_y| and |τ̂| over the horizon (every constraint point) for a ΔU, from the last
    /// [`QpBuilder::build`].
    pub fn peaks(&self, delta_u: &[f64]) -> (f64, f64) {
        let n_du = self.prediction.n_du();
        let (mut pq, mut pt) = (0.0f64, 0.0f64);
        for i in 0..self.free_q.len() {
            let (mut q, mut t) = (self.free_q[i], self.free_tau[i]);
            for (a, du) in delta_u[..n_du].iter().enumerate() {
                q += self.theta_q[(i, a)] * du;
                t += self.theta_tau[(i, a)] * du;
            }
            pq = pq.max(q.abs());
            pt = pt.max(t.abs());
        }
        (pq, pt)
    }

    /// Predicted outputs z(k+i|k) = [q_y, τ, ω, j_x], i = 1 … Np, for a ΔU through the condensed
    /// matrices of the last build (32). Allocates; for tests and diagnostics.
    pub fn predict(&self, delta_u: &[f64]) -> Vec<[f64; 4]> {
        let pr = &self.prediction;
        let th_omega = &pr.state_rows(state::OMEGA_REF_PREV).theta;
        let th_dd = &pr.state_rows(state::THETA_DDOT).theta;
        let th_ddp = &pr.state_rows(state::THETA_DDOT_PREV).theta;
        (0..self.params.np)
            .map(|i| {
                let mut z = [
                    self.free_q[i],
                    self.free_tau[i],
                    self.free_omega[i],
                    self.free_jerk[i],
                ];
                for (a, du) in delta_u[..pr.n_du()].iter().enumerate() {
                    z[0] += self.theta_q[(i, a)] * du;
                    z[1] += self.theta_tau[(i, a)] * du;
                    z[2] += th_omega[(i, a)] * du;
                    z[3] += (th_dd[(i, a)] - th_ddp[(i, a)]) * du;
                }
                z
            })
            .collect()
    }

    /// The complete QP of the last build in dense form (allocates; for tests and diagnostics).
    pub fn dense(&self) -> DenseQp {
        let n = self.n_variables();
        let n_du = self.prediction.n_du();
        let mut p = DMatrix::zeros(n, n);
        let mut idx = 0;
        for j in 0..n_du {
            for i in 0..=j {
                p[(i, j)] = self.p_nz[idx];
                p[(j, i)] = self.p_nz[idx];
                idx += 1;
            }
        }
        let m = self.b_vec.len();
        let mut a = DMatrix::zeros(m, n);
        let mut row = vec![0.0; n];
        for r in 0..m {
            self.row(r, &mut row);
            for (c, v) in row.iter().enumerate() {
                a[(r, c)] = *v;
            }
        }
        DenseQp {
            p,
            q: self.q_vec.clone(),
            a,
            b: self.b_vec.clone(),
        }
    }

    /// P and the complete A with the current values (allocates: copies of the templates).
    fn csc(&mut self) -> (CscMatrix<f64>, CscMatrix<f64>) {
        if !self.a_filled {
            self.fill_a();
        }
        let mut p = self.p_template.clone();
        p.nzval.copy_from_slice(&self.p_nz);
        let mut a = self.a_template.clone();
        a.nzval.copy_from_slice(&self.a_nz);
        (p, a)
    }

    /// The P template's sparsity (upper triangle of the ΔU block) and values of the last build.
    pub(crate) fn p_csc(&self) -> (&CscMatrix<f64>, &Vec<f64>) {
        (&self.p_template, &self.p_nz)
    }

    pub(crate) fn q(&self) -> &Vec<f64> {
        &self.q_vec
    }
}

/// The reference generator. Built once; [`Mpc::step`] per sample.
pub struct Mpc {
    qp: QpBuilder,
    settings: DefaultSettings<f64>,
    cones: Vec<SupportedConeT<f64>>,
    /// The complete QP's solver.
    solver: DefaultSolver<f64>,
    /// The working-set path (`mpc.solver.working_set`).
    working_set: Option<WorkingSet>,
    /// x of the last successful solve, and how many samples ago it was made.
    plan: Vec<f64>,
    plan_age: usize,
    have_plan: bool,
    /// The upper body the solvers' equilibration was computed on ([`Mpc::new`]'s).
    built_for: Robot,
}

/// clarabel's settings from porter's.
fn settings_of(
    s: &porter_config::Solver,
    equilibrate: bool,
) -> Result<DefaultSettings<f64>, MpcError> {
    DefaultSettingsBuilder::default()
        .verbose(false)
        .presolve_enable(false)
        .input_sparse_dropzeros(false)
        .max_iter(s.max_iter)
        .tol_gap_abs(s.tol_gap_abs)
        .tol_gap_rel(s.tol_gap_rel)
        .tol_feas(s.tol_feas)
        .equilibrate_enable(equilibrate)
        .iterative_refinement_enable(s.iterative_refinement)
        .build()
        .map_err(|e| MpcError::Settings(e.to_string()))
}

impl Mpc {
    pub fn new(params: MpcParams) -> Result<Self, MpcError> {
        let s = params.solver;
        let settings = settings_of(&s, s.equilibrate)?;
        let mut qp = QpBuilder::new(params);
        let cones = vec![NonnegativeConeT(qp.n_constraints())];
        // Built once, on the data of a robot at rest asked to turn at 1 rad/s: the equilibration
        // computed here is reused by every update.
        qp.build(&MpcInput::at_rest(0.0, 1.0));
        let solver = new_solver(&mut qp, &cones, &settings)?;
        let working_set = if s.working_set {
            // porter normalises every working-set row itself.
            Some(WorkingSet::new(&qp, settings_of(&s, false)?)?)
        } else {
            None
        };
        let n = qp.n_variables();
        let built_for = qp.params.robot;
        Ok(Mpc {
            qp,
            settings,
            cones,
            solver,
            working_set,
            plan: vec![0.0; n],
            plan_age: 0,
            have_plan: false,
            built_for,
        })
    }

    /// The upper body the model is built for (c1 … c6 of (14), so the q_y and τ rows and
    /// their weights): from the next step on. A bag changes M, J and h
    /// (porter_model::with_payload). No allocation; the solvers' equilibration stays
    /// [`Mpc::new`]'s (it only scales the rows).
    pub fn set_robot(&mut self, robot: Robot) {
        self.qp.params.robot = robot;
    }

    /// A bag's lateral moment (porter_model::LateralMoment), from the next step on: the
    /// constant share −μ (g + ω² z) of τ and −μ (g + ω² (r + z)) / (M' g) of q_y it adds to
    /// every prediction, so the bounds budget the standing moment. No allocation.
    pub fn set_lateral_moment(&mut self, lateral: porter_model::LateralMoment) {
        self.qp.lateral = lateral;
    }

    pub fn params(&self) -> &MpcParams {
        self.qp.params()
    }

    /// An independent copy (allocates; not for the real-time loop): solvers built as
    /// [`Mpc::new`] builds them (the same equilibration, from the same at-rest data) with this
    /// one's plan and working set. Every solve starts afresh (clarabel's default start, no warm
    /// start, the QP rebuilt from the input), so the copy's steps equal this one's for the same
    /// inputs (tested).
    pub fn try_clone(&self) -> Result<Self, MpcError> {
        let mut qp = self.qp.clone();
        // The equilibration of the original's solvers: on its at-rest data.
        let robot = qp.params.robot;
        qp.params.robot = self.built_for;
        qp.build(&MpcInput::at_rest(0.0, 1.0));
        let solver = new_solver(&mut qp, &self.cones, &self.settings)?;
        let working_set = match &self.working_set {
            Some(ws) => Some(ws.try_clone(&qp)?),
            None => None,
        };
        qp.params.robot = robot;
        Ok(Mpc {
            qp,
            settings: self.settings.clone(),
            cones: self.cones.clone(),
            solver,
            working_set,
            plan: self.plan.clone(),
            plan_age: self.plan_age,
            have_plan: self.have_plan,
            built_for: self.built_for,
        })
    }

    /// The QP builder (its buffers hold the last step's QP).
    pub fn qp(&self) -> &QpBuilder {
        &self.qp
    }

    /// x = [ΔU, ε_q, ε_τ] of the last successful solve (zeros before the first).
    pub fn plan(&self) -> &[f64] {
        &self.plan
    }

    /// The working set the next step starts from (candidate row indices; empty without the
    /// working-set path).
    pub fn working_set_rows(&self) -> &[usize] {
        self.working_set.as_ref().map_or(&[], |ws| ws.carried())
    }

    /// Working-set answers certified from the prediction alone (no clarabel solve), those the
    /// polish made exact, and those left at clarabel's tolerance (diagnostics).
    pub fn polish_counts(&self) -> (u64, u64, u64) {
        self.working_set
            .as_ref()
            .map_or((0, 0, 0), |ws| (ws.predicted, ws.polished, ws.unpolished))
    }

    /// One sample: build the QP from `input`, solve it, apply Δu(k|k).
    pub fn step(&mut self, input: &MpcInput) -> MpcOutput {
        self.step_impl(input, false)
    }

    /// The same step on the complete QP with a new clarabel solver built from scratch
    /// (allocates). Only for measuring what reusing the solver saves.
    pub fn step_with_fresh_solver(&mut self, input: &MpcInput) -> MpcOutput {
        self.step_impl(input, true)
    }

    fn step_impl(&mut self, input: &MpcInput, fresh: bool) -> MpcOutput {
        if !input.is_finite() {
            return self.fallback(input, StepStatus::InvalidInput, 0, 0, SolvePath::NotSolved);
        }
        self.qp.build(input);
        let mut iterations = 0;
        let mut rounds = 0;
        let path = match (&mut self.working_set, fresh) {
            (Some(ws), false) => {
                let r = ws.solve(&self.qp);
                iterations += r.iterations;
                rounds = r.rounds;
                match r.outcome {
                    working_set::Outcome::Solved(status) => {
                        let x = ws.solution();
                        if !x.iter().all(|v| v.is_finite()) {
                            SolvePath::CompleteAfterFailure
                        } else {
                            self.plan.copy_from_slice(x);
                            return self.accept(
                                input,
                                status,
                                iterations,
                                rounds,
                                SolvePath::WorkingSet,
                            );
                        }
                    }
                    working_set::Outcome::TooManyRounds => SolvePath::CompleteAfterRounds,
                    working_set::Outcome::TooManyRows => SolvePath::CompleteAfterSize,
                    working_set::Outcome::Failed | working_set::Outcome::Uncertified => {
                        SolvePath::CompleteAfterFailure
                    }
                }
            }
            _ => SolvePath::Complete,
        };
        // The complete QP.
        let updated = if fresh {
            new_solver(&mut self.qp, &self.cones, &self.settings)
                .map(|s| self.solver = s)
                .is_ok()
        } else {
            self.qp.fill_a();
            let q = &self.qp;
            self.solver
                .update_data(&q.p_nz, &q.q_vec, &q.a_nz, &q.b_vec)
                .is_ok()
        };
        if !updated {
            return self.fallback(input, StepStatus::UpdateRejected, iterations, rounds, path);
        }
        self.solver.solve();
        let sol = &self.solver.solution;
        let status = StepStatus::from_clarabel(sol.status);
        iterations += sol.iterations;
        if !status.is_ok() {
            return self.fallback(input, status, iterations, rounds, path);
        }
        if !sol.x.iter().all(|v| v.is_finite()) {
            return self.fallback(
                input,
                StepStatus::NonFiniteSolution,
                iterations,
                rounds,
                path,
            );
        }
        self.plan.copy_from_slice(&sol.x);
        if let Some(ws) = &mut self.working_set {
            // The next step starts from what is active in the complete answer.
            ws.carry_from(&self.qp, &self.plan);
        }
        self.accept(input, status, iterations, rounds, path)
    }

    /// A solve succeeded: `self.plan` holds its x.
    fn accept(
        &mut self,
        input: &MpcInput,
        status: StepStatus,
        iterations: u32,
        rounds: u32,
        path: SolvePath,
    ) -> MpcOutput {
        self.plan_age = 0;
        self.have_plan = true;
        let du = [self.plan[input::THETA_REF], self.plan[input::OMEGA_REF]];
        let (peak_q, peak_tau) = self.qp.peaks(&self.plan);
        let n_du = self.qp.prediction().n_du();
        let (slack_q_y, slack_tau) = if self.qp.is_soft() {
            (self.plan[n_du].max(0.0), self.plan[n_du + 1].max(0.0))
        } else {
            (0.0, 0.0)
        };
        let mut out = self.output(input, du, status, iterations, None, peak_q, peak_tau);
        out.rounds = rounds;
        out.path = path;
        out.slack_q_y = slack_q_y;
        out.slack_tau = slack_tau;
        out
    }

    fn fallback(
        &mut self,
        input: &MpcInput,
        status: StepStatus,
        iterations: u32,
        rounds: u32,
        path: SolvePath,
    ) -> MpcOutput {
        // The last plan's move for this sample: Δu_l where m_l is its age (move blocking: the
        // input is held between the moves).
        let moves = &self.qp.params().moves;
        let (du, kind) = match self.have_plan {
            true if self.plan_age < *moves.last().unwrap_or(&0) => {
                self.plan_age += 1;
                let du = match moves.iter().position(|&m| m == self.plan_age) {
                    Some(l) => [
                        self.plan[NU * l + input::THETA_REF],
                        self.plan[NU * l + input::OMEGA_REF],
                    ],
                    None => [0.0, 0.0],
                };
                (du, Fallback::ShiftedPlan)
            }
            _ => {
                self.have_plan = false;
                ([0.0, 0.0], Fallback::Hold)
            }
        };
        let mut out = self.output(input, du, status, iterations, Some(kind), 0.0, 0.0);
        out.rounds = rounds;
        out.path = path;
        out
    }

    #[allow(clippy::too_many_arguments)]
    fn output(
        &self,
        input: &MpcInput,
        du: [f64; NU],
        status: StepStatus,
        iterations: u32,
        fallback: Option<Fallback>,
        predicted_peak_q_y: f64,
        predicted_peak_tau: f64,
    ) -> MpcOutput {
        let b = &self.params().bounds;
        // A non-finite u[k−1] cannot be held: the only finite thing left is upright, straight.
        let finite_or_zero = |v: f64| if v.is_finite() { v } else { 0.0 };
        let theta_prev = finite_or_zero(input.u_prev[input::THETA_REF]);
        let omega_prev = finite_or_zero(input.u_prev[input::OMEGA_REF]);
        // The QP already bounds θ_ref; the clamp only guards the fallback paths.
        let theta_ref = (theta_prev + du[0]).clamp(b.theta_ref_min, b.theta_ref_max);
        let omega_ref = (omega_prev + du[1]).clamp(-b.omega_ref_max, b.omega_ref_max);
        MpcOutput {
            theta_ref,
            omega_ref,
            delta_u: [theta_ref - theta_prev, omega_ref - omega_prev],
            status,
            iterations,
            rounds: 0,
            path: SolvePath::NotSolved,
            fallback,
            predicted_peak_q_y,
            predicted_peak_tau,
            slack_q_y: 0.0,
            slack_tau: 0.0,
        }
    }

    /// The complete QP solver's last primal x, dual z and slack s (after a complete solve).
    pub fn last_solution(&self) -> (&[f64], &[f64], &[f64]) {
        let s = &self.solver.solution;
        (&s.x, &s.z, &s.s)
    }
}

fn new_solver(
    qp: &mut QpBuilder,
    cones: &[SupportedConeT<f64>],
    settings: &DefaultSettings<f64>,
) -> Result<DefaultSolver<f64>, MpcError> {
    let (p, a) = qp.csc();
    DefaultSolver::new(&p, &qp.q_vec, &a, &qp.b_vec, cones, settings.clone())
        .map_err(|e| MpcError::Setup(e.to_string()))
}

/// The inputs the MPC sees when the plant is its own model (12): from rest, `steps` samples of
/// X[k+1] = A X[k] + B u[k] with u[k] the step's answer, under a constant (v_ref, ω_refc).
/// The benchmarks' fixed inputs (the ideal plant at the samples, as `porter-sim paper`).
pub fn closed_loop_on_model(
    params: &MpcParams,
    v_ref: f64,
    omega_refc: f64,
    steps: usize,
) -> Result<Vec<MpcInput>, MpcError> {
    let model = params.model;
    let mut mpc = Mpc::new(params.clone())?;
    let mut x = nalgebra::SVector::<f64, NX>::zeros();
    let mut u = nalgebra::SVector::<f64, NU>::zeros();
    let mut omega_ref_prev2 = 0.0;
    let mut inputs = Vec::with_capacity(steps);
    for _ in 0..steps {
        let input = MpcInput {
            x: x.into(),
            u_prev: u.into(),
            omega_ref_prev2,
            v_ref,
            omega_refc,
        };
        let out = mpc.step(&input);
        omega_ref_prev2 = u[1];
        u = nalgebra::SVector::<f64, NU>::new(out.theta_ref, out.omega_ref);
        x = model.a * x + model.b * u;
        inputs.push(input);
    }
    Ok(inputs)
}
