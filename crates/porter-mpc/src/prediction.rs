//! The condensed prediction (30)–(32): Z = Φ X[k] + Υ u[k−1] + Θ ΔU[k].
//!
//! C depends on v_ref (c3, c6) and on ω_ref[k−1]² (c2, c5), so Φ, Υ and Θ change every step
//! during a turn. The *state* prediction does not: it is built once here, row by row for each
//! state that C reads, and an output's rows are a linear combination of those rows with the
//! coefficients of (14). That keeps the per-step rebuild to a few multiply-adds per entry.
//!
//! Move blocking: the input may change only at the samples m_0 = 0 < m_1 < … (`moves`; the
//! paper's N_u moves are m_l = l). ΔU = [Δu_0 … Δu_{Nm−1}] and u(k+j) = u[k−1] + Σ_{l: m_l ≤ j}
//! Δu_l, so block (i, l) of Θ (prediction step i, 1-based) is S_{i−m_l} = Σ_{m<i−m_l} A^m B
//! for i > m_l, zero otherwise. With m_l = l that is (31) — whose u[k−1] column, as printed,
//! ends at Σ_{i<Nu} AⁱB; the derivation gives S_i up to S_Np.
//!
//! Constraint points between the samples (S = `constraint_substeps` > 1, on the first
//! `constraint_intervals` intervals): the state at (i + j/S)·Ts is A_j X[k+i] + B_j u(k+i),
//! with (A_j, B_j) the roll loop (6) over j·Ts/S under the held θ_ref and ω held at
//! ω_ref[k+i−1] (10) (the ω state is not advanced: it changes at the sample). Those rows
//! follow the Np sample rows; only the constraints read them.

use nalgebra::{DMatrix, SMatrix};
use porter_model::{AugmentedModel, Matrix5, Matrix5x2, NU, NX, OutputCoefficients, state};

/// The state rows that the output matrix C of (13) reads (θ̇ is not among them).
const READ_STATES: [usize; 4] = [
    state::THETA_DDOT,
    state::THETA,
    state::THETA_DDOT_PREV,
    state::OMEGA_REF_PREV,
];

/// The states whose free responses a build needs: those of q_y, τ, ω (θ̈, θ, ω) and θ̈[k−1]
/// for j_x.
pub const FREE_STATES: [usize; 4] = [
    state::THETA_DDOT,
    state::THETA,
    state::OMEGA_REF_PREV,
    state::THETA_DDOT_PREV,
];

/// One state's rows of the state prediction over the horizon: Np sample rows, then the rows
/// between the samples (interval i < I, point j at row Np + i·(S−1) + j − 1).
#[derive(Debug, Clone)]
pub struct StateRows {
    /// row i < Np is row `s` of A^{i+1}; a sub row of interval i, point j: of A_j A^i.
    pub phi: DMatrix<f64>,
    /// row i < Np is row `s` of S_{i+1}; a sub row: of A_j S_i + B_j.
    pub upsilon: DMatrix<f64>,
    /// row i < Np, column 2l+c: entry (s, c) of S_{i+1−m_l} for m_l ≤ i, else 0; a sub row of
    /// interval i: of A_j S_{i−m_l} + B_j for m_l ≤ i.
    pub theta: DMatrix<f64>,
}

/// The state prediction of the augmented model (12) over N_p steps with the moves `moves`.
#[derive(Debug, Clone)]
pub struct Prediction {
    pub np: usize,
    /// The samples at which the input may change (m_0 = 0 < m_1 < … < Np).
    pub moves: Vec<usize>,
    /// Constraint points per interval, S (1: the samples only).
    pub substeps: usize,
    /// Leading intervals that carry the S − 1 points between samples.
    pub intervals: usize,
    rows: [StateRows; 4],
    /// Per constraint point, the weight of ω at the start of interval 0 in ω there (nonzero
    /// only between the samples of interval 0 with a yaw lag; see [`Prediction::with_yaw_lag`]).
    omega_start: Vec<f64>,
}

impl Prediction {
    /// `sub[j − 1]` = (A_j, B_j) for j = 1 … S−1 (empty: constraints at the samples only);
    /// they apply on the first `intervals` intervals.
    pub fn new(
        model: &AugmentedModel,
        sub: &[(Matrix5, Matrix5x2)],
        np: usize,
        moves: &[usize],
        intervals: usize,
    ) -> Self {
        assert!(
            !moves.is_empty()
                && moves[0] == 0
                && moves.windows(2).all(|w| w[0] < w[1])
                && *moves.last().unwrap() < np,
            "moves start at 0, increase, stay below Np (validated by porter-config)"
        );
        let per = sub.len();
        let intervals = if per == 0 { 0 } else { intervals.min(np) };
        let rows_total = np + intervals * per;
        // A^i and S_i = Σ_{m<i} A^m B for i = 0 … Np.
        let mut a_pow: Vec<Matrix5> = Vec::with_capacity(np + 1);
        let mut s: Vec<Matrix5x2> = Vec::with_capacity(np + 1);
        a_pow.push(Matrix5::identity());
        s.push(Matrix5x2::zeros());
        for i in 1..=np {
            a_pow.push(model.a * a_pow[i - 1]);
            s.push(s[i - 1] + a_pow[i - 1] * model.b);
        }
        let n = NU * moves.len();
        let rows = READ_STATES.map(|st| {
            let mut phi = DMatrix::zeros(rows_total, NX);
            let mut upsilon = DMatrix::zeros(rows_total, NU);
            let mut theta = DMatrix::zeros(rows_total, n);
            for i in 0..np {
                let step = i + 1;
                for c in 0..NX {
                    phi[(i, c)] = a_pow[step][(st, c)];
                }
                for c in 0..NU {
                    upsilon[(i, c)] = s[step][(st, c)];
                }
                for (l, &m) in moves.iter().enumerate().filter(|(_, m)| **m < step) {
                    for c in 0..NU {
                        theta[(i, NU * l + c)] = s[step - m][(st, c)];
                    }
                }
                if i >= intervals {
                    continue;
                }
                // Between X[k+i] and X[k+i+1]: u(k+i) = u[k−1] + Σ_{m_l ≤ i} Δu_l.
                for (j, (aj, bj)) in sub.iter().enumerate() {
                    let r = np + i * per + j;
                    let ph = aj * a_pow[i];
                    let up = aj * s[i] + bj;
                    for c in 0..NX {
                        phi[(r, c)] = ph[(st, c)];
                    }
                    for c in 0..NU {
                        upsilon[(r, c)] = up[(st, c)];
                    }
                    for (l, &m) in moves.iter().enumerate().filter(|(_, m)| **m <= i) {
                        let blk = aj * s[i - m] + bj;
                        for c in 0..NU {
                            theta[(r, NU * l + c)] = blk[(st, c)];
                        }
                    }
                }
            }
            StateRows {
                phi,
                upsilon,
                theta,
            }
        });
        Prediction {
            np,
            moves: moves.to_vec(),
            substeps: per + 1,
            intervals,
            rows,
            omega_start: vec![0.0; rows_total],
        }
    }

    /// Control's yaw loop as a first-order lag of time constant `t_omega` [s] between the
    /// samples: on interval i, ω runs from its value at the interval's start, ω_ref[k+i−2]
    /// (the target of the interval before, reached by its end), toward ω_ref[k+i−1] (10), so
    /// at point j (time s = j·Ts/S into it) ω = (1 − φ_j) ω_ref[k+i−1] + φ_j ω_ref[k+i−2] with
    /// φ_j = e^{−s/t_omega}. At the samples ω = ω_ref[k+i−1] as in (10). `t_omega` = 0: (10)
    /// between the samples too (the paper's model).
    pub fn with_yaw_lag(mut self, ts: f64, t_omega: f64) -> Self {
        if t_omega <= 0.0 || self.intervals == 0 {
            return self;
        }
        let per = self.substeps - 1;
        let idx = READ_STATES
            .iter()
            .position(|&s| s == state::OMEGA_REF_PREV)
            .expect("ω is read");
        let np = self.np;
        let r = &mut self.rows[idx];
        for i in 0..self.intervals {
            for j in 1..=per {
                let row = np + i * per + j - 1;
                let phi_j = (-(ts * j as f64 / self.substeps as f64) / t_omega).exp();
                // The sub row holds X[k+i]'s ω (row i − 1 of the samples; X[k] for i = 0).
                // Its start value: X[k+i−1]'s ω, sample row i − 2 (for i = 1: X[k]'s own ω;
                // for i = 0: ω_ref[k−2], outside X, through `omega_start`).
                let x_omega = |c: usize| f64::from(u8::from(c == state::OMEGA_REF_PREV));
                blend_row(&mut r.phi, row, i, phi_j, x_omega);
                blend_row(&mut r.upsilon, row, i, phi_j, |_| 0.0);
                blend_row(&mut r.theta, row, i, phi_j, |_| 0.0);
                if i == 0 {
                    self.omega_start[row] = phi_j;
                }
            }
        }
        self
    }

    /// Per constraint point, the weight of ω at the start of the horizon's first interval
    /// (ω_ref[k−2]) in ω there: zero but between the samples of interval 0 with a yaw lag.
    pub fn omega_start_weights(&self) -> &[f64] {
        &self.omega_start
    }

    /// Rows of one state the output matrix reads (`state::THETA_DDOT`, `THETA`,
    /// `THETA_DDOT_PREV`, `OMEGA_REF_PREV`).
    pub fn state_rows(&self, st: usize) -> &StateRows {
        let idx = READ_STATES
            .iter()
            .position(|&s| s == st)
            .expect("C of (13) reads only θ̈, θ, θ̈[k−1], ω_ref[k−1]");
        &self.rows[idx]
    }

    /// Constraint points: Np samples plus I·(S−1) between them.
    pub fn n_points(&self) -> usize {
        self.np + self.intervals * (self.substeps - 1)
    }

    /// Number of moves N_m.
    pub fn n_moves(&self) -> usize {
        self.moves.len()
    }

    /// Number of input decision variables, 2·N_m.
    pub fn n_du(&self) -> usize {
        NU * self.moves.len()
    }

    /// The first constraint rows Δu_l acts on: sample rows from m_l on, and the points between
    /// samples from interval m_l on (rows at or after the returned one, in each block).
    pub fn first_rows_of_move(&self, l: usize) -> (usize, usize) {
        let m = self.moves[l];
        (m, self.np + m.min(self.intervals) * (self.substeps - 1))
    }

    /// The free response Φ_s X + Υ_s u[k−1] of state `st` at the first `out.len()` points.
    /// No allocation.
    pub fn state_free_into(
        &self,
        st: usize,
        x: &SMatrix<f64, NX, 1>,
        u_prev: &SMatrix<f64, NU, 1>,
        out: &mut [f64],
    ) {
        let r = self.state_rows(st);
        let n = out.len();
        out.fill(0.0);
        for c in 0..NX {
            let xc = x[c];
            if xc != 0.0 {
                for (o, p) in out.iter_mut().zip(&r.phi.column(c).as_slice()[..n]) {
                    *o += p * xc;
                }
            }
        }
        for c in 0..NU {
            let uc = u_prev[c];
            if uc != 0.0 {
                for (o, p) in out.iter_mut().zip(&r.upsilon.column(c).as_slice()[..n]) {
                    *o += p * uc;
                }
            }
        }
    }

    /// Fills one output's condensed rows `theta_out` (every constraint point × 2N_m) and its
    /// free response, for the output Σ_s coef_s · state_s. No allocation.
    pub fn output_rows_into(
        &self,
        coefs: &[(usize, f64)],
        x: &SMatrix<f64, NX, 1>,
        u_prev: &SMatrix<f64, NU, 1>,
        theta_out: &mut DMatrix<f64>,
        free_out: &mut [f64],
    ) {
        theta_out.fill(0.0);
        for &(st, k) in coefs {
            if k != 0.0 {
                theta_out.zip_apply(&self.state_rows(st).theta, |o, t| *o += k * t);
            }
        }
        self.free_response_into(coefs, x, u_prev, free_out);
    }

    /// The free response Φ_o X + Υ_o u[k−1] of the output Σ_s coef_s · state_s at the first
    /// `free_out.len()` points (Np: the samples; [`Prediction::n_points`]: with the points
    /// between them): the prediction with ΔU = 0. No allocation.
    pub fn free_response_into(
        &self,
        coefs: &[(usize, f64)],
        x: &SMatrix<f64, NX, 1>,
        u_prev: &SMatrix<f64, NU, 1>,
        free_out: &mut [f64],
    ) {
        free_out.fill(0.0);
        for &(st, k) in coefs {
            if k == 0.0 {
                continue;
            }
            let r = self.state_rows(st);
            for (i, f) in free_out.iter_mut().enumerate() {
                let mut acc = 0.0;
                for c in 0..NX {
                    acc += r.phi[(i, c)] * x[c];
                }
                for c in 0..NU {
                    acc += r.upsilon[(i, c)] * u_prev[c];
                }
                *f += k * acc;
            }
        }
    }
}

/// Row `row` ← (1 − φ)·row + φ·start, start = sample row i − 2 (the state X[k+i−1]), `at_x(c)`
/// on interval 1 (X[k] itself), 0 on interval 0 (what X does not hold).
fn blend_row(m: &mut DMatrix<f64>, row: usize, i: usize, phi: f64, at_x: impl Fn(usize) -> f64) {
    for c in 0..m.ncols() {
        let start = match i {
            0 => 0.0,
            1 => at_x(c),
            _ => m[(i - 2, c)],
        };
        m[(row, c)] = (1.0 - phi) * m[(row, c)] + phi * start;
    }
}

/// The linear combination of state rows that gives each output of (13).
pub fn output_combinations(k: &OutputCoefficients) -> [[(usize, f64); 3]; 4] {
    [
        // q_y = c1 θ̈ + c2 θ + c3 ω, ω[k] = ω_ref[k−1] (10)
        [
            (state::THETA_DDOT, k.c1),
            (state::THETA, k.c2),
            (state::OMEGA_REF_PREV, k.c3),
        ],
        // τ = c4 θ̈ + c5 θ + c6 ω
        [
            (state::THETA_DDOT, k.c4),
            (state::THETA, k.c5),
            (state::OMEGA_REF_PREV, k.c6),
        ],
        // ω
        [
            (state::OMEGA_REF_PREV, 1.0),
            (state::THETA, 0.0),
            (state::THETA_DDOT, 0.0),
        ],
        // j_x = θ̈[k] − θ̈[k−1] (29)
        [
            (state::THETA_DDOT, 1.0),
            (state::THETA_DDOT_PREV, -1.0),
            (state::THETA, 0.0),
        ],
    ]
}
