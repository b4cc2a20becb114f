//! The paper's MPC reference generator (Section III and the Appendix), solved with clarabel.
//!
//! At each sample k it takes X[k] = [θ̈, θ̇, θ, θ̈[k−1], ω_ref[k−1]] (11), u[k−1] = [θ_ref[k−1],
//! ω_ref[k−1]], v_ref and ω_refc, solves the QP (33) subject to (39), (40), (43), and applies
//! Δu(k|k) (23). The solver is built once; each step overwrites P, q, A and b in place
//! (`update_data`, presolve off) — ω_ref[k−1]² enters c2 and c5, so P and A change during a
//! turn, not only q and b. After construction a step does not touch the heap.
//!
//! Typos of the print resolved from the derivation (docs/paper.md has the reasoning):
//! - (31): the u[k−1] column runs up to Σ_{i<Np} AⁱB (see [`prediction`]).
//! - Θ names both a prediction matrix and the θ_ref vector: here `theta` is the matrix and
//!   θ_ref bounds are on u's first component.
//! - (35)/(36): the right-hand sides are [max; −min].
//! - (41)–(44): "M" is the Nu×2Nu selection of θ_ref; (43) reads F_y ΔU ≤ −F_x1 u[k−1] + f
//!   with F_xi = Σ_{j≥i} F_j, i.e. θ_ref(k+j|k) = θ_ref[k−1] + Σ_{l≤j} Δθ_ref(k+l|k) is bounded
//!   for j = 0 … Nu−1 ((21) bounds θ_ref(k|k) … θ_ref(k+Nu−1|k), the ones actually applied).

pub mod node;
pub mod prediction;

use clarabel::algebra::CscMatrix;
use clarabel::solver::{
    DefaultSettings, DefaultSettingsBuilder, DefaultSolver, IPSolver, NonnegativeConeT,
    SolverStatus, SupportedConeT,
};
use nalgebra::{DMatrix, SMatrix, Vector2};
use porter_config::{Bounds, Config, Robot, Weights};
use porter_model::{
    AugmentedModel, Matrix5, Matrix5x2, NU, NX, OutputCoefficients, RollLoopModel, input, state,
};

pub use prediction::Prediction;

/// X[k] of (11).
pub type StateVector = SMatrix<f64, NX, 1>;

/// What the MPC needs at sample k.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MpcInput {
    /// X[k] = [θ̈, θ̇, θ, θ̈[k−1], ω_ref[k−1]] (11). Its last entry also gives ω_ref² for c2, c5.
    pub x: [f64; NX],
    /// u[k−1] = [θ_ref[k−1], ω_ref[k−1]].
    pub u_prev: [f64; NU],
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
            v_ref,
            omega_refc,
        }
    }

    fn is_finite(&self) -> bool {
        self.x.iter().chain(&self.u_prev).all(|v| v.is_finite())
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

/// What a failed step applies instead of the QP's answer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum Fallback {
    /// Δu(k|k−j) from the last successful plan (the receding horizon's next move), j < Nu.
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
    pub iterations: u32,
    pub fallback: Option<Fallback>,
    /// max_i |q̂_y(k+i|k)| [m] of the plan (NaN-free: 0 when there is no plan).
    pub predicted_peak_q_y: f64,
    /// max_i |τ̂(k+i|k)| [N·m] of the plan.
    pub predicted_peak_tau: f64,
}

/// Why the MPC could not be built.
#[derive(Debug, thiserror::Error)]
pub enum MpcError {
    #[error("clarabel rejected the QP at construction: {0}")]
    Setup(String),
    #[error("clarabel settings rejected: {0}")]
    Settings(String),
    #[error("weight preset {0:?} not found in mpc.weight_presets")]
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
    /// q_y / τ constraint points per Ts (1: at the samples, as the paper).
    pub constraint_substeps: usize,
    /// The q_y bounds are tightened by this on each side in the QP [m] (0: the paper).
    pub q_y_margin: f64,
    pub np: usize,
    pub nu: usize,
    pub weights: Weights,
    pub bounds: Bounds,
    pub solver: porter_config::Solver,
}

impl MpcParams {
    /// From the configuration, with its active weight preset.
    pub fn from_config(cfg: &Config) -> Self {
        Self::with_preset(cfg, &cfg.mpc.weights).expect("the active preset is validated")
    }

    /// From the configuration, with a named weight preset.
    pub fn with_preset(cfg: &Config, preset: &str) -> Result<Self, MpcError> {
        let weights = *cfg
            .mpc
            .preset(preset)
            .ok_or_else(|| MpcError::UnknownPreset(preset.to_owned()))?;
        Ok(MpcParams {
            robot: cfg.robot,
            model: AugmentedModel::from_config(&cfg.roll_loop, cfg.mpc.ts),
            roll_loop: cfg.roll_loop,
            ts: cfg.mpc.ts,
            constraint_substeps: cfg.mpc.constraint_substeps,
            q_y_margin: cfg.mpc.q_y_margin,
            np: cfg.mpc.np,
            nu: cfg.mpc.nu,
            weights,
            bounds: cfg.mpc.bounds,
            solver: cfg.mpc.solver,
        })
    }
}

/// Where an entry of the constraint matrix A (CSC order) takes its value from.
#[derive(Debug, Clone, Copy)]
enum AEntry {
    QyUpper(usize),
    QyLower(usize),
    TauUpper(usize),
    TauLower(usize),
    ThetaUpper,
    ThetaLower,
}

/// Builds the [`AEntry`] of one q_y/τ row block from its prediction step.
type RowKind = fn(usize) -> AEntry;

/// Dense form of one step's QP, for tests and diagnostics:
/// min ½ xᵀ P x + qᵀ x  s.t.  A x ≤ b.
#[derive(Debug, Clone)]
pub struct DenseQp {
    pub p: DMatrix<f64>,
    pub q: Vec<f64>,
    pub a: DMatrix<f64>,
    pub b: Vec<f64>,
}

/// The condensed QP of one step, rebuilt in place from each input: the cost (33) and the
/// constraints (39), (40), (43) as clarabel's P, q, A, b. Owns every work buffer.
#[derive(Clone)]
pub struct QpBuilder {
    params: MpcParams,
    prediction: Prediction,
    /// Per prediction step: weights [q_y, τ, ω, j_x] (Q_opt, then Q_optf at step Np) (24).
    q_diag: Vec<[f64; 4]>,
    /// The constant part of H: Θ_ωᵀQ_ωΘ_ω + Θ_jᵀQ_jΘ_j + W.
    h_const: DMatrix<f64>,
    p_template: CscMatrix<f64>,
    a_template: CscMatrix<f64>,
    a_entries: Vec<AEntry>,
    theta_q: DMatrix<f64>,
    theta_tau: DMatrix<f64>,
    free_q: Vec<f64>,
    free_tau: Vec<f64>,
    free_omega: Vec<f64>,
    free_jerk: Vec<f64>,
    h: DMatrix<f64>,
    grad: Vec<f64>,
    p_nz: Vec<f64>,
    q_vec: Vec<f64>,
    a_nz: Vec<f64>,
    b_vec: Vec<f64>,
}

/// The reference generator. Built once; [`Mpc::step`] per sample.
pub struct Mpc {
    qp: QpBuilder,
    settings: DefaultSettings<f64>,
    cones: Vec<SupportedConeT<f64>>,
    solver: DefaultSolver<f64>,
    /// ΔU of the last successful solve, and how many steps ago it was made.
    plan: Vec<f64>,
    plan_age: usize,
    have_plan: bool,
}

impl QpBuilder {
    pub fn new(params: MpcParams) -> Self {
        let (np, nu) = (params.np, params.nu);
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
        let prediction = Prediction::new(&params.model, &sub, np, nu);
        let n = prediction.n_du();
        // Constraint points: the samples, then the points between them.
        let npc = prediction.n_points();
        let m = 4 * npc + 2 * nu;
        let w = &params.weights;
        let q_diag: Vec<[f64; 4]> = (0..np)
            .map(|i| {
                if i + 1 == np {
                    [
                        w.q_y_terminal,
                        w.tau_terminal,
                        w.omega_terminal,
                        w.jerk_terminal,
                    ]
                } else {
                    [w.q_y, w.tau, w.omega, w.jerk]
                }
            })
            .collect();

        // The ω and j_x rows do not depend on v_ref or ω_ref²: their share of H is constant.
        let th_omega = &prediction.state_rows(state::OMEGA_REF_PREV).theta;
        let th_jerk = &prediction.state_rows(state::THETA_DDOT).theta
            - &prediction.state_rows(state::THETA_DDOT_PREV).theta;
        let mut h_const = DMatrix::zeros(n, n);
        for (i, qd) in q_diag.iter().enumerate() {
            for a in 0..n {
                for b in 0..n {
                    h_const[(a, b)] += qd[2] * th_omega[(i, a)] * th_omega[(i, b)]
                        + qd[3] * th_jerk[(i, a)] * th_jerk[(i, b)];
                }
            }
        }
        for l in 0..nu {
            h_const[(NU * l + input::THETA_REF, NU * l + input::THETA_REF)] += w.delta_theta_ref;
            h_const[(NU * l + input::OMEGA_REF, NU * l + input::OMEGA_REF)] += w.delta_omega_ref;
        }

        // Sparsity of P: the dense upper triangle, column by column.
        let mut colptr = vec![0];
        let mut rowval = Vec::new();
        for j in 0..n {
            rowval.extend(0..=j);
            colptr.push(rowval.len());
        }
        let nnz_p = rowval.len();
        let p_template = CscMatrix::new(n, n, colptr, rowval, vec![0.0; nnz_p]);

        // Sparsity of A: structural, independent of the values (which can be zero, e.g. c3 at
        // v_ref = 0), so one pattern serves every step. Rows: q_y ≤ max (Np), −q_y ≤ −min (Np),
        // τ ≤ max (Np), −τ ≤ −min (Np), θ_ref ≤ max (Nu), −θ_ref ≤ −min (Nu).
        let mut colptr = vec![0];
        let mut rowval = Vec::new();
        let mut a_entries = Vec::new();
        for col in 0..n {
            let l = col / NU;
            let blocks: [(usize, RowKind); 4] = [
                (0, AEntry::QyUpper),
                (npc, AEntry::QyLower),
                (2 * npc, AEntry::TauUpper),
                (3 * npc, AEntry::TauLower),
            ];
            let per = prediction.substeps - 1;
            for (offset, make) in blocks {
                // Δu(k+l) first acts on the prediction step l+1 (row index l) and on the
                // points of interval l (after X[k+l]), rows Np + l·(S−1) …
                for i in l..np {
                    rowval.push(offset + i);
                    a_entries.push(make(i));
                }
                for r in (np + l * per)..npc {
                    rowval.push(offset + r);
                    a_entries.push(make(r));
                }
            }
            if col % NU == input::THETA_REF {
                // θ_ref(k+j|k) contains Δθ_ref(k+l|k) for j ≥ l.
                for j in l..nu {
                    rowval.push(4 * npc + j);
                    a_entries.push(AEntry::ThetaUpper);
                }
                for j in l..nu {
                    rowval.push(4 * npc + nu + j);
                    a_entries.push(AEntry::ThetaLower);
                }
            }
            colptr.push(rowval.len());
        }
        let nnz_a = rowval.len();
        let a_template = CscMatrix::new(m, n, colptr, rowval, vec![0.0; nnz_a]);

        QpBuilder {
            params,
            prediction,
            q_diag,
            h_const,
            p_template,
            a_template,
            a_entries,
            theta_q: DMatrix::zeros(npc, n),
            theta_tau: DMatrix::zeros(npc, n),
            free_q: vec![0.0; npc],
            free_tau: vec![0.0; npc],
            free_omega: vec![0.0; np],
            free_jerk: vec![0.0; np],
            h: DMatrix::zeros(n, n),
            grad: vec![0.0; n],
            p_nz: vec![0.0; nnz_p],
            q_vec: vec![0.0; n],
            a_nz: vec![0.0; nnz_a],
            b_vec: vec![0.0; m],
        }
    }

    pub fn params(&self) -> &MpcParams {
        &self.params
    }

    pub fn prediction(&self) -> &Prediction {
        &self.prediction
    }

    /// Number of constraint rows, 4·Np·S + 2·Nu.
    pub fn n_constraints(&self) -> usize {
        self.b_vec.len()
    }

    /// Fills P, q, A, b for `input` (assumed finite). No allocation.
    pub fn build(&mut self, input: &MpcInput) {
        let np = self.params.np;
        let n = self.prediction.n_du();
        let x = StateVector::from_column_slice(&input.x);
        let u_prev = Vector2::new(input.u_prev[0], input.u_prev[1]);
        // ω_ref[k−1]², held over the horizon (Appendix A).
        let omega_sq = input.x[state::OMEGA_REF_PREV].powi(2);
        let k = OutputCoefficients::new(&self.params.robot, input.v_ref, omega_sq);
        let combos = prediction::output_combinations(&k);
        let pr = &self.prediction;
        pr.output_rows_into(&combos[0], &x, &u_prev, &mut self.theta_q, &mut self.free_q);
        pr.output_rows_into(
            &combos[1],
            &x,
            &u_prev,
            &mut self.theta_tau,
            &mut self.free_tau,
        );
        pr.free_response_into(&combos[2], &x, &u_prev, &mut self.free_omega);
        pr.free_response_into(&combos[3], &x, &u_prev, &mut self.free_jerk);
        let th_omega = &pr.state_rows(state::OMEGA_REF_PREV).theta;
        let th_dd = &pr.state_rows(state::THETA_DDOT).theta;
        let th_ddp = &pr.state_rows(state::THETA_DDOT_PREV).theta;

        // H = ΘᵀQΘ + W (33) (upper triangle), and ΘᵀQE with E = R − ΦX − Υu[k−1] (34), R (22).
        self.h.copy_from(&self.h_const);
        self.grad.fill(0.0);
        for i in 0..np {
            let [wq, wt, ww, wj] = self.q_diag[i];
            let e_q = -self.free_q[i];
            let e_t = -self.free_tau[i];
            let e_w = input.omega_refc - self.free_omega[i];
            let e_j = -self.free_jerk[i];
            for a in 0..n {
                let (tq, tt) = (self.theta_q[(i, a)], self.theta_tau[(i, a)]);
                let tj = th_dd[(i, a)] - th_ddp[(i, a)];
                self.grad[a] +=
                    wq * tq * e_q + wt * tt * e_t + ww * th_omega[(i, a)] * e_w + wj * tj * e_j;
                for b in a..n {
                    self.h[(a, b)] +=
                        wq * tq * self.theta_q[(i, b)] + wt * tt * self.theta_tau[(i, b)];
                }
            }
        }
        // clarabel minimises ½ΔUᵀPΔU + qᵀΔU: P = 2H, q = −2ΘᵀQE is V[k] − EᵀQE of (33).
        let mut idx = 0;
        for j in 0..n {
            for i in 0..=j {
                self.p_nz[idx] = 2.0 * self.h[(i, j)];
                idx += 1;
            }
        }
        for (qv, g) in self.q_vec.iter_mut().zip(&self.grad) {
            *qv = -2.0 * g;
        }

        // A: (39), (40), (43) in the CSC order fixed at construction.
        for col in 0..n {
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
                    AEntry::ThetaUpper => 1.0,
                    AEntry::ThetaLower => -1.0,
                };
            }
        }
        // b: [max − free; −min + free] for q_y and τ ((35), (36) with the signs corrected), and
        // (43) for θ_ref.
        let bd = &self.params.bounds;
        let m_q = self.params.q_y_margin;
        let npc = self.free_q.len();
        for i in 0..npc {
            self.b_vec[i] = bd.q_y_max - m_q - self.free_q[i];
            self.b_vec[npc + i] = -(bd.q_y_min + m_q) + self.free_q[i];
            self.b_vec[2 * npc + i] = bd.tau_max - self.free_tau[i];
            self.b_vec[3 * npc + i] = -bd.tau_min + self.free_tau[i];
        }
        let nu = self.params.nu;
        let theta_prev = input.u_prev[input::THETA_REF];
        for j in 0..nu {
            self.b_vec[4 * npc + j] = bd.theta_ref_max - theta_prev;
            self.b_vec[4 * npc + nu + j] = -bd.theta_ref_min + theta_prev;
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
        let (mut pq, mut pt) = (0.0f64, 0.0f64);
        for i in 0..self.free_q.len() {
            let (mut q, mut t) = (self.free_q[i], self.free_tau[i]);
            for (a, du) in delta_u.iter().enumerate() {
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
                for (a, du) in delta_u.iter().enumerate() {
                    z[0] += self.theta_q[(i, a)] * du;
                    z[1] += self.theta_tau[(i, a)] * du;
                    z[2] += th_omega[(i, a)] * du;
                    z[3] += (th_dd[(i, a)] - th_ddp[(i, a)]) * du;
                }
                z
            })
            .collect()
    }

    /// The QP of the last build in dense form (allocates; for tests and diagnostics).
    pub fn dense(&self) -> DenseQp {
        let n = self.prediction.n_du();
        let mut p = DMatrix::zeros(n, n);
        let mut idx = 0;
        for j in 0..n {
            for i in 0..=j {
                p[(i, j)] = self.p_nz[idx];
                p[(j, i)] = self.p_nz[idx];
                idx += 1;
            }
        }
        let mut a = DMatrix::zeros(self.b_vec.len(), n);
        for col in 0..n {
            for k in self.a_template.colptr[col]..self.a_template.colptr[col + 1] {
                a[(self.a_template.rowval[k], col)] = self.a_nz[k];
            }
        }
        DenseQp {
            p,
            q: self.q_vec.clone(),
            a,
            b: self.b_vec.clone(),
        }
    }

    /// P and A with the current values (allocates: copies of the templates).
    fn csc(&self) -> (CscMatrix<f64>, CscMatrix<f64>) {
        let mut p = self.p_template.clone();
        p.nzval.copy_from_slice(&self.p_nz);
        let mut a = self.a_template.clone();
        a.nzval.copy_from_slice(&self.a_nz);
        (p, a)
    }
}

impl Mpc {
    pub fn new(params: MpcParams) -> Result<Self, MpcError> {
        let s = params.solver;
        let settings = DefaultSettingsBuilder::default()
            .verbose(false)
            .presolve_enable(false)
            .input_sparse_dropzeros(false)
            .max_iter(s.max_iter)
            .tol_gap_abs(s.tol_gap_abs)
            .tol_gap_rel(s.tol_gap_rel)
            .tol_feas(s.tol_feas)
            .equilibrate_enable(s.equilibrate)
            .iterative_refinement_enable(s.iterative_refinement)
            .build()
            .map_err(|e| MpcError::Settings(e.to_string()))?;
        let mut qp = QpBuilder::new(params);
        let cones = vec![NonnegativeConeT(qp.n_constraints())];
        // Built once, on the data of a robot at rest asked to turn at 1 rad/s: the equilibration
        // computed here is reused by every update.
        qp.build(&MpcInput::at_rest(0.0, 1.0));
        let solver = new_solver(&qp, &cones, &settings)?;
        let n = qp.prediction().n_du();
        Ok(Mpc {
            qp,
            settings,
            cones,
            solver,
            plan: vec![0.0; n],
            plan_age: 0,
            have_plan: false,
        })
    }

    pub fn params(&self) -> &MpcParams {
        self.qp.params()
    }

    /// An independent copy (allocates; not for the real-time loop): a solver built as
    /// [`Mpc::new`] builds it (the same equilibration, from the same at-rest data) with this
    /// one's plan. Every solve starts afresh (clarabel's default start, no warm start, the QP
    /// rebuilt from the input), so the copy's steps equal this one's for the same inputs
    /// (tested). porter-record's replay tries several hypotheses about a step's inputs on
    /// copies.
    pub fn try_clone(&self) -> Result<Self, MpcError> {
        // The builder's matrices are copied, its QP rebuilt on the data `new` builds the
        // solver from.
        let mut qp = self.qp.clone();
        qp.build(&MpcInput::at_rest(0.0, 1.0));
        let solver = new_solver(&qp, &self.cones, &self.settings)?;
        Ok(Mpc {
            qp,
            settings: self.settings.clone(),
            cones: self.cones.clone(),
            solver,
            plan: self.plan.clone(),
            plan_age: self.plan_age,
            have_plan: self.have_plan,
        })
    }

    /// The QP builder (its buffers hold the last step's QP).
    pub fn qp(&self) -> &QpBuilder {
        &self.qp
    }

    /// One sample: build the QP from `input`, update the solver in place, solve, apply Δu(k|k).
    pub fn step(&mut self, input: &MpcInput) -> MpcOutput {
        self.step_impl(input, false)
    }

    /// The same step, but with a new clarabel solver built from scratch (allocates). Only for
    /// measuring what reusing the solver saves.
    pub fn step_with_fresh_solver(&mut self, input: &MpcInput) -> MpcOutput {
        self.step_impl(input, true)
    }

    fn step_impl(&mut self, input: &MpcInput, fresh: bool) -> MpcOutput {
        if !input.is_finite() {
            return self.fallback(input, StepStatus::InvalidInput, 0);
        }
        self.qp.build(input);
        let updated = if fresh {
            new_solver(&self.qp, &self.cones, &self.settings)
                .map(|s| self.solver = s)
                .is_ok()
        } else {
            let q = &self.qp;
            self.solver
                .update_data(&q.p_nz, &q.q_vec, &q.a_nz, &q.b_vec)
                .is_ok()
        };
        if !updated {
            return self.fallback(input, StepStatus::UpdateRejected, 0);
        }
        self.solver.solve();
        let sol = &self.solver.solution;
        let status = StepStatus::from_clarabel(sol.status);
        let iterations = sol.iterations;
        if !status.is_ok() {
            return self.fallback(input, status, iterations);
        }
        if !sol.x.iter().all(|v| v.is_finite()) {
            return self.fallback(input, StepStatus::NonFiniteSolution, iterations);
        }
        self.plan.copy_from_slice(&sol.x);
        self.plan_age = 0;
        self.have_plan = true;
        let du = [self.plan[input::THETA_REF], self.plan[input::OMEGA_REF]];
        let (peak_q, peak_tau) = self.qp.peaks(&self.plan);
        self.output(input, du, status, iterations, None, peak_q, peak_tau)
    }

    fn fallback(&mut self, input: &MpcInput, status: StepStatus, iterations: u32) -> MpcOutput {
        let (du, kind) = if self.have_plan && self.plan_age + 1 < self.params().nu {
            self.plan_age += 1;
            let l = NU * self.plan_age;
            (
                [
                    self.plan[l + input::THETA_REF],
                    self.plan[l + input::OMEGA_REF],
                ],
                Fallback::ShiftedPlan,
            )
        } else {
            self.have_plan = false;
            ([0.0, 0.0], Fallback::Hold)
        };
        self.output(input, du, status, iterations, Some(kind), 0.0, 0.0)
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
        let omega_ref = omega_prev + du[1];
        MpcOutput {
            theta_ref,
            omega_ref,
            delta_u: [theta_ref - theta_prev, omega_ref - omega_prev],
            status,
            iterations,
            fallback,
            predicted_peak_q_y,
            predicted_peak_tau,
        }
    }

    /// The solver's last primal x (ΔU), dual z and slack s.
    pub fn last_solution(&self) -> (&[f64], &[f64], &[f64]) {
        let s = &self.solver.solution;
        (&s.x, &s.z, &s.s)
    }
}

fn new_solver(
    qp: &QpBuilder,
    cones: &[SupportedConeT<f64>],
    settings: &DefaultSettings<f64>,
) -> Result<DefaultSolver<f64>, MpcError> {
    let (p, a) = qp.csc();
    DefaultSolver::new(&p, &qp.q_vec, &a, &qp.b_vec, cones, settings.clone())
        .map_err(|e| MpcError::Setup(e.to_string()))
}
