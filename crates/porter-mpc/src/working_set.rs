//! The working-set ("lazy rows") path of a step: clarabel solves the QP with only a few of the
//! complete QP's rows, porter checks every row at that answer, adds the violated ones and
//! solves again until none is violated.
//!
//! Why the answer is the complete QP's: the working-set QP is a relaxation of the complete one
//! (fewer rows, the same cost), so its optimum costs no more than the complete optimum; when
//! that optimum also satisfies every omitted row it is feasible for the complete QP, hence
//! optimal for it — and, the cost being strictly convex in ΔU, the same ΔU. (The slacks ε are
//! then the complete QP's as well: each is the largest violation of its rows.)
//!
//! Three things make it cheap:
//! - **The set is predicted.** A step starts from the rows active (or nearly) in the last
//!   step's answer, each also shifted one sample earlier (the horizon moves on). Before
//!   clarabel runs, the equality-constrained QP on those rows (ε = 0) gives a guess of the
//!   answer; the rows it violates join the set. When the last guess passes the polish's test
//!   below it is the answer and clarabel does not run (`mpc.solver.certify_prediction`:
//!   every step of the shipped fig7); else one clarabel solve usually completes the step.
//! - **Slots.** clarabel keeps its problem's dimensions, so the set lives in solvers of 1 … 8,
//!   16, 32 … dense row slots built once; a step uses the smallest that holds its set, and an
//!   empty slot carries 0·x ≤ 1, which never binds. Each row is scaled to unit ∞-norm (porter's
//!   own equilibration: q_y rows are in metres, τ rows in N·m; clarabel's stays off here).
//! - **The polish.** clarabel's answer is accurate to its tolerance; on the rows it found
//!   active, the equality-constrained QP is solved exactly (a dense KKT system of ≤ 50
//!   unknowns). When every multiplier is ≥ 0 and every row of the complete QP holds there, that
//!   point satisfies the complete QP's KKT conditions: it is the optimum to rounding. When not
//!   (a row clarabel left undecided), the row with the most negative multiplier is dropped and
//!   the system solved again, a few times at most, else clarabel's answer stands.
//!
//! Nothing here allocates after construction.

use clarabel::algebra::CscMatrix;
use clarabel::solver::{DefaultSettings, DefaultSolver, IPSolver, NonnegativeConeT};

use crate::{MpcError, QpBuilder, RowKind, StepStatus};

/// The next step starts from the rows within this (scaled) distance of their bound at this
/// step's answer: the active ones. (Carrying rows further off, up to 3e-3, saved no solves
/// once the set is predicted, and every row in the set costs every clarabel iteration.)
const CARRY_NEAR: f64 = 1e-6;

/// Runs of violated rows added to the set at most per round (the most violated row of each).
const MAX_ADD: usize = 4;

/// Equality-constrained solves at most in the prediction of a step's set (each adds a row).
const PREDICT_ROUNDS: usize = 12;

/// The tolerances of the second solve of a set whose answer the polish could not certify:
/// along rows 1 ms apart the QP is ill-conditioned, and 1e-10 left ΔU up to 1e-6 off the
/// optimum there (fast-10ms, fig7).
const TIGHT_TOL: f64 = 1e-11;

/// A polished point holds every row to this (scaled); see [`WorkingSet::check`].
const EXACT_TOL: f64 = 1e-9;

/// A row whose component orthogonal to the rows before it is shorter than this (it is scaled
/// to unit ∞-norm) depends on them.
const INDEPENDENCE_TOL: f64 = 1e-9;

/// Rows with a negative multiplier dropped at most per equality-constrained solve.
const MAX_DROPS: usize = 4;

/// One clarabel solver with `k` dense row slots (plus the slack signs).
struct Slots {
    k: usize,
    solver: DefaultSolver<f64>,
    /// A's values in CSC order: per column, the sign rows it has, then its k slot entries.
    a_nz: Vec<f64>,
    b: Vec<f64>,
    /// Index into `a_nz` of slot 0 of each column.
    slot0: Vec<usize>,
    /// The step whose P and q this solver holds.
    pq_step: u64,
}

/// How the working set ended.
pub(crate) enum Outcome {
    /// Every row of the complete QP holds at [`WorkingSet::solution`].
    Solved(StepStatus),
    /// `max_rounds` solves and still a violated row.
    TooManyRounds,
    /// The set outgrew the largest slot solver.
    TooManyRows,
    /// A solve failed (the complete QP is tried next).
    Failed,
    /// Every row holds at clarabel's answer, but the polish could not make it exact: along
    /// rows 1 ms apart the QP is so ill-conditioned that clarabel's tolerance on the set's rows
    /// (1e-7) left ΔU 2.4e-5 from the optimum (9e-4 of the largest |ΔU|; fast-10ms, fig7 on the
    /// whole robot, found 2026-12-23). The complete QP is solved instead.
    Uncertified,
}

pub(crate) struct SolveReport {
    pub outcome: Outcome,
    pub rounds: u32,
    pub iterations: u32,
}

pub(crate) struct WorkingSet {
    n: usize,
    n_du: usize,
    n_slack: usize,
    sizes: Vec<Slots>,
    /// The same sizes at tolerances [`TIGHT_TOL`] (refinement on): a set solved again when the
    /// polish cannot certify clarabel's answer.
    tight: Vec<Slots>,
    settings: DefaultSettings<f64>,
    max_rounds: u32,
    /// A row counts as violated beyond this (scaled): clarabel's own feasibility tolerance.
    tol: f64,
    step: u64,
    /// This step's rows (candidate indices) and membership.
    set: Vec<usize>,
    in_set: Vec<bool>,
    /// The rows the next step starts from.
    carry: Vec<usize>,
    /// Of those, the ones its prediction starts from as equalities: the active rows one
    /// sample on.
    carry_eq: Vec<usize>,
    x: Vec<f64>,
    row: Vec<f64>,
    /// Scaled violation of every candidate at the last point checked.
    viol: Vec<f64>,
    q_pts: Vec<f64>,
    t_pts: Vec<f64>,
    eq: EqualityQp,
    /// The tolerance of the last [`WorkingSet::check`].
    last_tol: f64,
    /// The polish's active rows with their multipliers, for ordering.
    order: Vec<(f64, usize)>,
    /// [`Solver::certify_prediction`](porter_config::Solver): a certified prediction is the
    /// answer without clarabel.
    certify_prediction: bool,
    /// Answers the prediction certified (no clarabel solve).
    pub(crate) predicted: u64,
    /// Answers the polish made exact, and those left at clarabel's tolerance.
    pub(crate) polished: u64,
    pub(crate) unpolished: u64,
}

impl WorkingSet {
    pub(crate) fn new(qp: &QpBuilder, settings: DefaultSettings<f64>) -> Result<Self, MpcError> {
        let s = qp.params().solver;
        // Every size up to 8 (each slot costs a row in every factorisation), then doubling.
        let tight_settings = tight_settings(&settings);
        let mut sizes = Vec::new();
        let mut tight = Vec::new();
        let mut k = 1usize;
        loop {
            let kk = k.min(s.working_set_rows);
            sizes.push(Slots::new(qp, kk, &settings)?);
            tight.push(Slots::new(qp, kk, &tight_settings)?);
            if k >= s.working_set_rows {
                break;
            }
            k = if k < 8 { k + 1 } else { 2 * k };
        }
        let n = qp.n_variables();
        let n_du = qp.prediction().n_du();
        let n_cand = qp.n_candidates();
        let npc = qp.prediction().n_points();
        Ok(WorkingSet {
            n,
            n_du,
            n_slack: n - n_du,
            sizes,
            tight,
            settings,
            max_rounds: s.max_rounds,
            certify_prediction: s.certify_prediction,
            tol: s.tol_feas,
            step: 0,
            set: Vec::with_capacity(n_cand),
            in_set: vec![false; n_cand],
            carry: Vec::with_capacity(2 * n_cand),
            carry_eq: Vec::with_capacity(n_cand),
            x: vec![0.0; n],
            row: vec![0.0; n],
            viol: vec![0.0; n_cand],
            q_pts: vec![0.0; npc],
            t_pts: vec![0.0; npc],
            eq: EqualityQp::new(n, n - n_du + s.working_set_rows),
            last_tol: s.tol_feas,
            order: Vec::with_capacity(s.working_set_rows),
            predicted: 0,
            polished: 0,
            unpolished: 0,
        })
    }

    /// A copy with solvers of its own (allocates), carrying the same rows.
    pub(crate) fn try_clone(&self, qp: &QpBuilder) -> Result<Self, MpcError> {
        let mut c = WorkingSet::new(qp, self.settings.clone())?;
        c.carry.extend_from_slice(&self.carry);
        c.carry_eq.extend_from_slice(&self.carry_eq);
        Ok(c)
    }

    /// The answer of the last successful [`WorkingSet::solve`].
    pub(crate) fn solution(&self) -> &[f64] {
        &self.x
    }

    /// The rows the next step starts from.
    pub(crate) fn carried(&self) -> &[usize] {
        &self.carry
    }

    fn add(&mut self, r: usize) {
        if !self.in_set[r] {
            self.in_set[r] = true;
            self.set.push(r);
        }
    }

    /// The rows to add after [`WorkingSet::check`]: among the violated rows `skip` does not
    /// exclude, the most violated row of each run of consecutive ones (neighbouring constraint
    /// points of one bound), the [`MAX_ADD`] worst runs, into `top` (`usize::MAX`: none). When a
    /// turn starts the unconstrained plan violates whole plateaus of q_y points of which the
    /// answer keeps one per plateau, and every row in the set costs every clarabel iteration.
    fn worst_runs(&self, skip: impl Fn(usize) -> bool, top: &mut [(f64, usize); MAX_ADD]) {
        *top = [(0.0, usize::MAX); MAX_ADD];
        let keep = |best: (f64, usize), top: &mut [(f64, usize); MAX_ADD]| {
            if best.0 > top[MAX_ADD - 1].0 {
                let mut i = MAX_ADD - 1;
                while i > 0 && top[i - 1].0 < best.0 {
                    top[i] = top[i - 1];
                    i -= 1;
                }
                top[i] = best;
            }
        };
        let mut run: Option<(f64, usize)> = None;
        for r in 0..self.viol.len() {
            let v = self.viol[r];
            if v > self.last_tol && !skip(r) {
                run = Some(match run {
                    Some(b) if b.0 >= v => b,
                    _ => (v, r),
                });
            } else if let Some(b) = run.take() {
                keep(b, top);
            }
        }
        if let Some(b) = run {
            keep(b, top);
        }
    }

    /// Adds the worst runs of violated rows outside the set ([`WorkingSet::worst_runs`]);
    /// false when no row outside the set is violated.
    fn add_violated(&mut self) -> bool {
        let mut top = [(0.0, usize::MAX); MAX_ADD];
        self.worst_runs(|r| self.in_set[r], &mut top);
        for &(_, r) in top.iter().filter(|t| t.1 != usize::MAX) {
            self.add(r);
        }
        top[0].1 != usize::MAX
    }

    /// Solves the last [`QpBuilder::build`] on a working set, starting from the carried rows.
    pub(crate) fn solve(&mut self, qp: &QpBuilder) -> SolveReport {
        self.step += 1;
        for &r in &self.set {
            self.in_set[r] = false;
        }
        self.set.clear();
        for i in 0..self.carry.len() {
            let r = self.carry[i];
            if r < self.in_set.len() {
                self.add(r);
            }
        }
        let certified = self.predict(qp);
        let mut rounds = 0;
        let mut iterations = 0;
        let report = |outcome, rounds, iterations| SolveReport {
            outcome,
            rounds,
            iterations,
        };
        if certified && self.certify_prediction {
            // The prediction's point passes the test the polish applies to clarabel's: the
            // complete QP's optimum to rounding, without a solve (rounds 0).
            self.predicted += 1;
            self.carry_rows(qp);
            return report(Outcome::Solved(StepStatus::Solved), 0, 0);
        }
        loop {
            let Some(size) = self.sizes.iter().position(|s| s.k >= self.set.len()) else {
                return report(Outcome::TooManyRows, rounds, iterations);
            };
            let status = self.solve_with(qp, size, false);
            rounds += 1;
            iterations += self.sizes[size].solver.solution.iterations;
            if !status.is_ok() {
                return report(Outcome::Failed, rounds, iterations);
            }
            // The polished point must hold every row.
            let mut violated = None;
            let mut judge_tol = self.tol;
            let polished = self.polish(qp, size, false);
            if polished && self.check(qp, true, EXACT_TOL) == 0 {
                violated = Some(0);
            } else if polished && self.add_violated() {
                // The point exact on clarabel's active rows breaks rows the set does not have:
                // the set misses active rows (along a plateau of q_y points 1 ms apart the
                // active one moves a point per round), not clarabel's accuracy. Add them and
                // solve again; a tight solve of this set could not help (fast-20ms, fig7 on
                // the live rig: three rounds each spent a tight solve, then the complete QP).
                // (Rows added past the cap are harmless: the next step builds its set anew.)
                if rounds >= self.max_rounds {
                    return report(Outcome::TooManyRounds, rounds, iterations);
                }
                continue;
            } else {
                // clarabel's answer is accurate to its tolerance only, and along a set of rows
                // 1 ms apart the QP is ill-conditioned: the same set again, at TIGHT_TOL.
                let status = self.solve_with(qp, size, true);
                rounds += 1;
                iterations += self.tight[size].solver.solution.iterations;
                if status.is_ok() {
                    if self.polish(qp, size, true) && self.check(qp, true, EXACT_TOL) == 0 {
                        violated = Some(0);
                    } else {
                        self.x.copy_from_slice(&self.tight[size].solver.solution.x);
                        // Rows outside the set judged as tightly as the answer is accurate.
                        judge_tol = EXACT_TOL;
                    }
                } else {
                    self.x.copy_from_slice(&self.sizes[size].solver.solution.x);
                }
            }
            // Unpolished: clarabel's own answer holds the set's rows to its tolerance, the
            // others are judged.
            let (violated, certified) = match violated {
                Some(v) => {
                    self.polished += 1;
                    (v, true)
                }
                None => {
                    self.unpolished += 1;
                    (self.check(qp, false, judge_tol), false)
                }
            };
            if violated == 0 {
                self.carry_rows(qp);
                if !certified {
                    return report(Outcome::Uncertified, rounds, iterations);
                }
                return report(Outcome::Solved(status), rounds, iterations);
            }
            if rounds >= self.max_rounds {
                return report(Outcome::TooManyRounds, rounds, iterations);
            }
            self.add_violated();
        }
    }

    /// Grows the set towards the answer's active rows before clarabel runs: the equality-
    /// constrained QP on the set (slacks at 0), the most violated rows at its solution added,
    /// again, [`PREDICT_ROUNDS`] times at most or until nothing is violated. Only the set is
    /// kept: clarabel solves the step's QP on it, and the check judges clarabel's answer.
    ///
    /// True when the last equality-constrained point is certified as the polish's is (every
    /// multiplier ≥ 0, every row of the complete QP held to [`EXACT_TOL`]): it satisfies the
    /// complete QP's KKT conditions and is in `self.x`, with `self.viol` of it.
    fn predict(&mut self, qp: &QpBuilder) -> bool {
        self.eq.clear();
        for j in 0..self.n_slack {
            self.eq.push_sign(j);
        }
        for i in 0..self.carry_eq.len() {
            let r = self.carry_eq[i];
            if r < self.in_set.len() {
                self.eq.push_row(r);
            }
        }
        let mut top = [(0.0, usize::MAX); MAX_ADD];
        for _ in 0..PREDICT_ROUNDS {
            // Rows with a negative multiplier leave the equalities (not the set).
            if !self.eq.solve(qp, &mut self.row) {
                return false;
            }
            self.x.copy_from_slice(self.eq.x());
            let violated = self.check(qp, true, EXACT_TOL);
            self.worst_runs(|r| self.eq.has_row(r), &mut top);
            // One row a round: rows of one constraint point (q_y and τ at the start of the
            // horizon depend on the first move alone) added together make the system singular.
            let (_, r) = top[0];
            if r == usize::MAX {
                return violated == 0;
            }
            self.add(r);
            self.eq.push_row(r);
        }
        false
    }

    /// One clarabel solve with the current set in solver `size` (of the tight family when
    /// `tight`).
    fn solve_with(&mut self, qp: &QpBuilder, size: usize, tight: bool) -> StepStatus {
        let n = self.n;
        let step = self.step;
        let slots = if tight {
            &mut self.tight[size]
        } else {
            &mut self.sizes[size]
        };
        if slots.pq_step != step {
            let (_, p_nz) = qp.p_csc();
            if slots.solver.update_P(p_nz).is_err() || slots.solver.update_q(qp.q()).is_err() {
                return StepStatus::UpdateRejected;
            }
            slots.pq_step = step;
        }
        for s in 0..slots.k {
            let b = match self.set.get(s) {
                Some(&r) => scaled_row(qp, r, &mut self.row),
                None => {
                    self.row.fill(0.0);
                    1.0
                }
            };
            for c in 0..n {
                slots.a_nz[slots.slot0[c] + s] = self.row[c];
            }
            slots.b[self.n_slack + s] = b;
        }
        if slots.solver.update_A(&slots.a_nz).is_err() || slots.solver.update_b(&slots.b).is_err() {
            return StepStatus::UpdateRejected;
        }
        slots.solver.solve();
        StepStatus::from_clarabel(slots.solver.solution.status)
    }

    /// The equality-constrained QP on the rows clarabel found active (multiplier above slack)
    /// into `self.x`; false when it cannot be certified (see the module doc).
    fn polish(&mut self, qp: &QpBuilder, size: usize, tight: bool) -> bool {
        let sol = if tight {
            &self.tight[size].solver.solution
        } else {
            &self.sizes[size].solver.solution
        };
        let (z, s) = (&sol.z, &sol.s);
        self.eq.clear();
        // The sign rows first, then the set's rows from the most strongly active (largest
        // multiplier) down: the independence test keeps those.
        for j in 0..self.n_slack {
            if z[j] > s[j] {
                self.eq.push_sign(j);
            }
        }
        self.order.clear();
        for (t, &r) in self.set.iter().enumerate() {
            let k = self.n_slack + t;
            if z[k] > s[k] {
                self.order.push((z[k], r));
            }
        }
        self.order.sort_unstable_by(|a, b| b.0.total_cmp(&a.0));
        for &(_, r) in &self.order {
            self.eq.push_row(r);
        }
        if self.eq.solve(qp, &mut self.row) {
            self.x.copy_from_slice(self.eq.x());
            true
        } else {
            false
        }
    }

    /// Every candidate row's scaled violation at `self.x` (the row scaled to unit ∞-norm, as
    /// in the slots); returns how many exceed `tol` — of the rows outside the set unless
    /// `whole` (clarabel's answer holds the set's own rows to its tolerance). A polished point
    /// is exact to rounding and is held to [`EXACT_TOL`]: a row it barely violates (the set
    /// missing an active row) would move an ill-conditioned answer far more than that.
    fn check(&mut self, qp: &QpBuilder, whole: bool, tol: f64) -> usize {
        let (_, _, th_q, th_t) = qp.constraint_rows();
        let (norm_q, norm_t) = qp.row_norms();
        let npc = norm_q.len();
        let n_du = self.n_du;
        // q̂_y − free and τ̂ − free at every point: Θ ΔU, column by column.
        self.q_pts.fill(0.0);
        self.t_pts.fill(0.0);
        for c in 0..n_du {
            let d = self.x[c];
            if d == 0.0 {
                continue;
            }
            for (q, t) in self.q_pts.iter_mut().zip(th_q.column(c).iter()) {
                *q += d * t;
            }
            for (q, t) in self.t_pts.iter_mut().zip(th_t.column(c).iter()) {
                *q += d * t;
            }
        }
        let soft = self.n_slack > 0;
        let (eq, et) = if soft {
            (self.x[n_du], self.x[n_du + 1])
        } else {
            (0.0, 0.0)
        };
        // The slack's −1 is part of the row's norm.
        let one = if soft { 1.0 } else { 0.0 };
        let b = qp.rhs_all();
        self.last_tol = tol;
        let mut violated = 0;
        for i in 0..npc {
            let iq = inverse_norm(norm_q[i].max(one));
            let it = inverse_norm(norm_t[i].max(one));
            let v = [
                (self.q_pts[i] - eq - b[i]) * iq,
                (-self.q_pts[i] - eq - b[npc + i]) * iq,
                (self.t_pts[i] - et - b[2 * npc + i]) * it,
                (-self.t_pts[i] - et - b[3 * npc + i]) * it,
            ];
            for (blk, v) in v.into_iter().enumerate() {
                let r = blk * npc + i;
                self.viol[r] = v;
                violated += usize::from(v > tol && (whole || !self.in_set[r]));
            }
        }
        // θ_ref (ω_ref) at move j: θ_ref[k−1] + Σ_{l≤j} Δθ_ref,l (the rows' norm is 1).
        let nm = qp.prediction().n_moves();
        for (c, first) in [(0, 4 * npc), (1, 4 * npc + 2 * nm)] {
            let mut u = 0.0;
            for j in 0..nm {
                u += self.x[2 * j + c];
                let (ru, rl) = (first + j, first + nm + j);
                let up = u - b[ru];
                let lo = -u - b[rl];
                self.viol[ru] = up;
                self.viol[rl] = lo;
                violated += usize::from(up > tol && (whole || !self.in_set[ru]))
                    + usize::from(lo > tol && (whole || !self.in_set[rl]));
            }
        }
        violated
    }

    /// The rows the next step starts from, from `self.viol` of the final answer: those within
    /// [`CARRY_NEAR`] of their bound, each also shifted one sample earlier (point i one sample
    /// later is point i − 1 of the next step's horizon).
    fn carry_rows(&mut self, qp: &QpBuilder) {
        self.carry.clear();
        self.carry_eq.clear();
        let pr = qp.prediction();
        let (np, npc) = (pr.np, pr.n_points());
        let per = pr.substeps - 1;
        for r in 0..self.viol.len() {
            if self.viol[r] <= -CARRY_NEAR {
                continue;
            }
            self.carry.push(r);
            let (kind, i) = qp.row_kind(r);
            let block = match kind {
                RowKind::QyUpper => 0,
                RowKind::QyLower => 1,
                RowKind::TauUpper => 2,
                RowKind::TauLower => 3,
                _ => {
                    self.carry_eq.push(r);
                    continue;
                }
            };
            let shifted = if i < np {
                i.checked_sub(1)
            } else if per > 0 {
                (i - np).checked_sub(per).map(|j| np + j)
            } else {
                None
            };
            if let Some(j) = shifted {
                self.carry.push(block * npc + j);
                self.carry_eq.push(block * npc + j);
            }
        }
    }

    /// After a complete solve: the next step starts from the rows active in its answer.
    pub(crate) fn carry_from(&mut self, qp: &QpBuilder, x: &[f64]) {
        self.x.copy_from_slice(x);
        self.check(qp, true, self.tol);
        self.carry_rows(qp);
    }
}

/// `s` at tolerances [`TIGHT_TOL`] with iterative refinement.
fn tight_settings(s: &DefaultSettings<f64>) -> DefaultSettings<f64> {
    let mut t = s.clone();
    t.tol_gap_abs = TIGHT_TOL;
    t.tol_gap_rel = TIGHT_TOL;
    t.tol_feas = TIGHT_TOL;
    t.iterative_refinement_enable = true;
    t.max_iter = t.max_iter.max(200);
    t
}

fn inverse_norm(norm: f64) -> f64 {
    if norm > 0.0 { 1.0 / norm } else { 1.0 }
}

/// Row `r` of the complete QP scaled to unit ∞-norm into `a`; returns its scaled right-hand
/// side.
fn scaled_row(qp: &QpBuilder, r: usize, a: &mut [f64]) -> f64 {
    let b = qp.row(r, a);
    let s = inverse_norm(a.iter().fold(0.0f64, |m, v| m.max(v.abs())));
    for v in a.iter_mut() {
        *v *= s;
    }
    b * s
}

/// Which row of an [`EqualityQp`].
#[derive(Debug, Clone, Copy)]
enum EqRow {
    /// A candidate row of the complete QP.
    Row(usize),
    /// −ε_j ≤ 0 (ε_j = 0 as an equality).
    Sign(usize),
}

/// The equality-constrained QP min ½xᵀPx + qᵀx s.t. A_E x = b_E, solved densely from its KKT
/// system [P A_Eᵀ; A_E 0][x; y] = [−q; b_E] by Gaussian elimination with partial pivoting, in
/// buffers sized at construction. y are the multipliers of A_E x ≤ b_E: an optimum of the
/// inequality QP has y ≥ 0 (stationarity P x + q + A_Eᵀ y = 0).
struct EqualityQp {
    n: usize,
    max_rows: usize,
    rows: Vec<EqRow>,
    kkt: Vec<f64>,
    rhs: Vec<f64>,
    /// An orthonormal basis of the kept rows (row-major, n each), for the independence test.
    basis: Vec<f64>,
}

impl EqualityQp {
    fn new(n: usize, max_rows: usize) -> Self {
        let d = n + max_rows;
        EqualityQp {
            n,
            max_rows,
            rows: Vec::with_capacity(max_rows + 1),
            kkt: vec![0.0; d * d],
            rhs: vec![0.0; d],
            basis: vec![0.0; (max_rows + 1) * n],
        }
    }

    /// The row's coefficients into `row` (scaled to unit ∞-norm) and its right-hand side.
    fn fill(qp: &QpBuilder, e: EqRow, row: &mut [f64]) -> f64 {
        match e {
            EqRow::Row(r) => scaled_row(qp, r, row),
            EqRow::Sign(s) => {
                row.fill(0.0);
                row[qp.prediction().n_du() + s] = -1.0;
                0.0
            }
        }
    }

    /// Drops every row that depends linearly on the rows before it (Gram–Schmidt in list
    /// order). At a degenerate corner more rows are active than the point needs — points 1 ms
    /// apart that only the first move reaches, a sign row with them — and the KKT system of
    /// all of them is singular; the kept ones give the same point, and the check still judges
    /// the dropped ones.
    fn keep_independent(&mut self, qp: &QpBuilder, row: &mut [f64]) {
        let n = self.n;
        let mut kept = 0;
        let mut i = 0;
        while i < self.rows.len() {
            Self::fill(qp, self.rows[i], row);
            let (done, rest) = self.basis.split_at_mut(kept * n);
            let v = &mut rest[..n];
            v.copy_from_slice(row);
            for b in done.chunks_exact(n) {
                let dot: f64 = b.iter().zip(v.iter()).map(|(x, y)| x * y).sum();
                for (vi, bi) in v.iter_mut().zip(b) {
                    *vi -= dot * bi;
                }
            }
            let norm = v.iter().map(|x| x * x).sum::<f64>().sqrt();
            if norm < INDEPENDENCE_TOL {
                self.rows.remove(i);
                continue;
            }
            for vi in v.iter_mut() {
                *vi /= norm;
            }
            kept += 1;
            i += 1;
        }
    }

    fn clear(&mut self) {
        self.rows.clear();
    }

    fn push_row(&mut self, r: usize) {
        if self.rows.len() <= self.max_rows {
            self.rows.push(EqRow::Row(r));
        }
    }

    fn push_sign(&mut self, j: usize) {
        if self.rows.len() <= self.max_rows {
            self.rows.push(EqRow::Sign(j));
        }
    }

    /// Whether candidate row `r` is among the equalities.
    fn has_row(&self, r: usize) -> bool {
        self.rows
            .iter()
            .any(|e| matches!(e, EqRow::Row(x) if *x == r))
    }

    /// The solution x after a successful [`EqualityQp::solve`].
    fn x(&self) -> &[f64] {
        &self.rhs[..self.n]
    }

    /// Solves; drops the row with the most negative multiplier and solves again while one is
    /// negative, [`MAX_DROPS`] times at most. False when singular, too large, or still with a
    /// negative multiplier.
    fn solve(&mut self, qp: &QpBuilder, row: &mut [f64]) -> bool {
        if self.rows.len() > self.max_rows {
            return false;
        }
        self.keep_independent(qp, row);
        for _ in 0..=MAX_DROPS {
            if !self.factor_solve(qp, row) {
                return false;
            }
            let n = self.n;
            let y = &self.rhs[n..n + self.rows.len()];
            let ymax = y.iter().fold(1.0f64, |s, v| s.max(v.abs()));
            let (worst, wv) = y
                .iter()
                .enumerate()
                .fold((0, 0.0), |a, (i, &v)| if v < a.1 { (i, v) } else { a });
            if wv >= -1e-9 * ymax {
                return true;
            }
            self.rows.remove(worst);
        }
        false
    }

    fn factor_solve(&mut self, qp: &QpBuilder, row: &mut [f64]) -> bool {
        let n = self.n;
        let d = n + self.rows.len();
        let m = &mut self.kkt[..d * d];
        m.fill(0.0);
        // Row-major d×d: P (both triangles), the rows and their transposes.
        let (p, p_nz) = qp.p_csc();
        for col in 0..p.n {
            let range = p.colptr[col]..p.colptr[col + 1];
            for (&r, &v) in p.rowval[range.clone()].iter().zip(&p_nz[range]) {
                m[r * d + col] = v;
                m[col * d + r] = v;
            }
        }
        let rhs = &mut self.rhs[..d];
        for (r, qv) in rhs.iter_mut().zip(qp.q()) {
            *r = -qv;
        }
        for j in 0..self.rows.len() {
            let b = Self::fill(qp, self.rows[j], row);
            for c in 0..n {
                m[(n + j) * d + c] = row[c];
                m[c * d + n + j] = row[c];
            }
            rhs[n + j] = b;
        }
        let scale = m.iter().fold(0.0f64, |s, v| s.max(v.abs()));
        for k in 0..d {
            let mut piv = k;
            for i in k + 1..d {
                if m[i * d + k].abs() > m[piv * d + k].abs() {
                    piv = i;
                }
            }
            if m[piv * d + k].abs() <= 1e-13 * scale {
                return false;
            }
            if piv != k {
                for c in 0..d {
                    m.swap(k * d + c, piv * d + c);
                }
                rhs.swap(k, piv);
            }
            let inv = 1.0 / m[k * d + k];
            for i in k + 1..d {
                let f = m[i * d + k] * inv;
                if f == 0.0 {
                    continue;
                }
                for c in k..d {
                    m[i * d + c] -= f * m[k * d + c];
                }
                rhs[i] -= f * rhs[k];
            }
        }
        for k in (0..d).rev() {
            let mut acc = rhs[k];
            for c in k + 1..d {
                acc -= m[k * d + c] * rhs[c];
            }
            rhs[k] = acc / m[k * d + k];
        }
        rhs.iter().all(|v| v.is_finite())
    }
}

impl Slots {
    fn new(qp: &QpBuilder, k: usize, settings: &DefaultSettings<f64>) -> Result<Self, MpcError> {
        let n = qp.n_variables();
        let n_du = qp.prediction().n_du();
        let n_slack = n - n_du;
        // Rows: the slack signs (−ε ≤ 0), then k dense slots.
        let m = n_slack + k;
        let mut colptr = vec![0];
        let mut rowval = Vec::new();
        let mut slot0 = Vec::with_capacity(n);
        for c in 0..n {
            if c >= n_du {
                rowval.push(c - n_du);
            }
            slot0.push(rowval.len());
            rowval.extend(n_slack..m);
            colptr.push(rowval.len());
        }
        let nnz = rowval.len();
        let mut a_nz = vec![0.0; nnz];
        for c in n_du..n {
            a_nz[colptr[c]] = -1.0;
        }
        let mut b = vec![1.0; m];
        b[..n_slack].fill(0.0);
        let a = CscMatrix::new(m, n, colptr, rowval, a_nz.clone());
        let (p_template, p_nz) = qp.p_csc();
        let mut p = p_template.clone();
        p.nzval.copy_from_slice(p_nz);
        let cones = [NonnegativeConeT(m)];
        let mut solver = DefaultSolver::new(&p, qp.q(), &a, &b, &cones, settings.clone())
            .map_err(|e| MpcError::Setup(e.to_string()))?;
        // clarabel sizes some internal state in a solver's first solve: done here, so that no
        // step allocates for the first use of a slot size (fast-10ms in tests/alloc.rs: one
        // allocation more than its solves once a step used a size the warm-up had not).
        solver.solve();
        Ok(Slots {
            k,
            solver,
            a_nz,
            b,
            slot0,
            pq_step: 0,
        })
    }
}
