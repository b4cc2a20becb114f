//! The q_y and τ share of the cost (33), condensed once for every v_ref and ω_ref².
//!
//! q_y = c1 θ̈ + c2 θ + c3 ω and τ = c4 θ̈ + c5 θ + c6 ω (13), with c2, c5 affine in ω_ref²
//! and c3, c6 in v_ref (14): over the prediction, each output's rows are Σ_s c_s Θ_s (the
//! state rows of θ̈, θ, ω, fixed), so its share of H = ΘᵀQΘ is Σ_{s,t} c_s c_t Σ_i w_i
//! Θ_s,iᵀ Θ_t,i and its share of ΘᵀQE (E = −Φ X − Υ u[k−1] for these outputs) is
//! −Σ_{s,t} c_s c_t Σ_i w_i Θ_s,iᵀ [Φ_t,i Υ_t,i] [X; u[k−1]]. The sums over i are computed
//! here once (the stage steps and the terminal step apart, their weights differ), so a step
//! combines nine n×n and nine n×7 matrices instead of summing over the horizon: its cost no
//! longer grows with N_p.

use nalgebra::DMatrix;
use porter_model::{NU, NX, state};

use crate::prediction::Prediction;

/// The states the outputs q_y and τ read, in the order of their coefficients.
const STATES: [usize; 3] = [state::THETA_DDOT, state::THETA, state::OMEGA_REF_PREV];
/// [X; u[k−1]]
const NXU: usize = NX + NU;

/// q_y and τ of one step: their coefficients over [θ̈, θ, ω] (c1 … c6 of (14)) and their
/// weights [stage, terminal].
#[derive(Debug, Clone, Copy)]
pub(crate) struct Outputs {
    pub q_y: [f64; 3],
    pub tau: [f64; 3],
    pub w_q_y: [f64; 2],
    pub w_tau: [f64; 2],
}

#[derive(Debug, Clone)]
pub(crate) struct CostGrams {
    n_du: usize,
    /// [stage | terminal][s][t]: Σ_i Θ_s,iᵀ Θ_t,i over the stage steps i < Np−1 | over i = Np−1
    /// (n_du × n_du).
    g: [[[DMatrix<f64>; 3]; 3]; 2],
    /// [stage | terminal][s][t]: Σ_i Θ_s,iᵀ [Φ_t,i Υ_t,i] (n_du × 7).
    f: [[[DMatrix<f64>; 3]; 3]; 2],
}

impl CostGrams {
    pub(crate) fn new(pr: &Prediction) -> Self {
        let n_du = pr.n_du();
        let np = pr.np;
        let zeros_g =
            || std::array::from_fn(|_| std::array::from_fn(|_| DMatrix::zeros(n_du, n_du)));
        let zeros_f =
            || std::array::from_fn(|_| std::array::from_fn(|_| DMatrix::zeros(n_du, NXU)));
        let mut g: [[[DMatrix<f64>; 3]; 3]; 2] = [zeros_g(), zeros_g()];
        let mut f: [[[DMatrix<f64>; 3]; 3]; 2] = [zeros_f(), zeros_f()];
        for i in 0..np {
            let part = usize::from(i + 1 == np);
            for (si, &s) in STATES.iter().enumerate() {
                let rs = pr.state_rows(s);
                for (ti, &t) in STATES.iter().enumerate() {
                    let rt = pr.state_rows(t);
                    let gm = &mut g[part][si][ti];
                    for a in 0..n_du {
                        let ta = rs.theta[(i, a)];
                        if ta == 0.0 {
                            continue;
                        }
                        for b in 0..n_du {
                            gm[(a, b)] += ta * rt.theta[(i, b)];
                        }
                    }
                    let fm = &mut f[part][si][ti];
                    for a in 0..n_du {
                        let ta = rs.theta[(i, a)];
                        if ta == 0.0 {
                            continue;
                        }
                        for c in 0..NX {
                            fm[(a, c)] += ta * rt.phi[(i, c)];
                        }
                        for c in 0..NU {
                            fm[(a, NX + c)] += ta * rt.upsilon[(i, c)];
                        }
                    }
                }
            }
        }
        CostGrams { n_du, g, f }
    }

    /// Adds the q_y and τ share to H (upper triangle) and to ΘᵀQE for the outputs `o`,
    /// `xu` = [X; u[k−1]]. No allocation.
    pub(crate) fn add_to(
        &self,
        h: &mut DMatrix<f64>,
        grad: &mut [f64],
        o: Outputs,
        xu: &[f64; NXU],
    ) {
        let (cq, ct, wq, wt) = (o.q_y, o.tau, o.w_q_y, o.w_tau);
        let n = self.n_du;
        for part in 0..2 {
            for s in 0..3 {
                for t in 0..3 {
                    let k = cq[s] * cq[t] * wq[part] + ct[s] * ct[t] * wt[part];
                    if k == 0.0 {
                        continue;
                    }
                    let gm = &self.g[part][s][t];
                    for b in 0..n {
                        let col = gm.column(b);
                        let hc = &mut h.as_mut_slice()[b * n..b * n + b + 1];
                        for (hv, gv) in hc.iter_mut().zip(col.iter()) {
                            *hv += k * gv;
                        }
                    }
                    // ΘᵀQE: E = −free for q_y and τ.
                    let fm = &self.f[part][s][t];
                    for (c, &x) in xu.iter().enumerate() {
                        if x == 0.0 {
                            continue;
                        }
                        let kx = k * x;
                        for (gv, fv) in grad.iter_mut().zip(fm.column(c).iter()) {
                            *gv -= kx * fv;
                        }
                    }
                }
            }
        }
    }
}
