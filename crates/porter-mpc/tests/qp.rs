#![allow(clippy::needless_range_loop)] // index loops read like the KKT conditions they check
//! The complete QP's solution satisfies every constraint and the KKT conditions; the working
//! set gives the complete QP's answer; reusing the solver gives the same answer as building a
//! fresh one; the soft bounds change nothing where the hard ones hold and give the
//! least-violating plan where they cannot; failures fall back without NaN.

mod common;

use porter_mpc::{Fallback, Mpc, MpcInput, MpcParams, SolvePath, StepStatus};

/// A mid-turn state (from the fig7 transient) where some constraints are active.
fn mid_turn() -> MpcInput {
    MpcInput {
        x: [-1.2, -0.35, -0.12, -0.9, 1.1],
        u_prev: [-0.2, 1.1],
        omega_ref_prev2: 1.1,
        v_ref: 1.667,
        omega_refc: 1.766,
    }
}

/// Rolled far beyond any bound and spinning: q_y(k+1|k) is out of bounds whatever ΔU is.
fn hopeless() -> MpcInput {
    MpcInput {
        x: [0.0, 3.0, 1.2, 0.0, 2.4],
        u_prev: [0.2, 2.4],
        omega_ref_prev2: 2.4,
        v_ref: 1.667,
        omega_refc: 1.766,
    }
}

/// The shipped parameters on the complete QP only.
fn complete() -> MpcParams {
    let mut p = MpcParams::from_config(&common::config());
    p.solver.working_set = false;
    p
}

/// clarabel as a reference: the complete QP at tolerances 1e-12. At 1e-10 its answer on the
/// mid-turn state is itself 7e-9 off the answer at 1e-13 (measured), more than the 1e-9 the
/// working set is held to (whose equality-constrained solve is within 7e-13 of it); at 1e-13
/// clarabel stops short (AlmostSolved) on a step of the soft-against-hard walk.
fn tight(mut p: MpcParams) -> MpcParams {
    p.solver.working_set = false;
    p.solver.iterative_refinement = true;
    p.solver.max_iter = 400;
    p.solver.tol_gap_abs = 1e-12;
    p.solver.tol_gap_rel = 1e-12;
    p.solver.tol_feas = 1e-12;
    p
}

struct Kkt {
    stationarity: f64,
    violation: f64,
    negative_dual: f64,
    complementarity: f64,
    active: usize,
}

fn check_kkt(mpc: &Mpc) -> Kkt {
    let qp = mpc.qp().dense();
    let (x, z, _s) = mpc.last_solution();
    let n = x.len();
    let m = qp.b.len();
    // Stationarity: P x + q + Aᵀ z = 0
    let mut stat = 0.0f64;
    for i in 0..n {
        let mut r = qp.q[i];
        for j in 0..n {
            r += qp.p[(i, j)] * x[j];
        }
        for k in 0..m {
            r += qp.a[(k, i)] * z[k];
        }
        // Relative to the entry's scale (the slacks' costs are 1e3-1e6).
        stat = stat.max(r.abs() / (1.0 + qp.q[i].abs()));
    }
    // Primal feasibility A x ≤ b, dual z ≥ 0, complementarity z_k (b − A x)_k = 0.
    let (mut viol, mut neg_dual, mut compl) = (0.0f64, 0.0f64, 0.0f64);
    let mut active = 0;
    for k in 0..m {
        let ax: f64 = (0..n).map(|j| qp.a[(k, j)] * x[j]).sum();
        let slack = qp.b[k] - ax;
        viol = viol.max(-slack);
        neg_dual = neg_dual.max(-z[k]);
        compl = compl.max((z[k] * slack).abs());
        if slack.abs() < 1e-6 {
            active += 1;
        }
    }
    Kkt {
        stationarity: stat,
        violation: viol,
        negative_dual: neg_dual,
        complementarity: compl,
        active,
    }
}

#[test]
fn complete_solution_is_feasible_and_optimal() {
    let mut mpc = Mpc::new(complete()).unwrap();
    for input in [
        MpcInput::at_rest(1.667, 1.766),
        mid_turn(),
        MpcInput::at_rest(1.667, 0.5886),
    ] {
        let out = mpc.step(&input);
        assert_eq!(out.status, StepStatus::Solved, "{input:?}");
        assert_eq!(out.path, SolvePath::Complete);
        let k = check_kkt(&mpc);
        assert!(k.stationarity < 1e-5, "stationarity {:e}", k.stationarity);
        assert!(k.violation < 1e-6, "constraint violation {:e}", k.violation);
        assert!(
            k.negative_dual < 1e-9,
            "negative dual {:e}",
            k.negative_dual
        );
        assert!(
            k.complementarity < 1e-5,
            "complementarity {:e}",
            k.complementarity
        );
        // Predicted peaks (at every constraint point) respect the bounds: the slacks are 0.
        assert!(out.slack_q_y < 1e-9 && out.slack_tau < 1e-9, "{out:?}");
        assert!(out.predicted_peak_q_y <= 0.080 + 1e-7);
        assert!(out.predicted_peak_tau <= 12.06 + 1e-6);
        assert!(out.theta_ref.abs() <= 0.24 + 1e-9);
    }
    // At rest with a full-rate request, the q_y bound (tightened by the preset's q_y_margin) is
    // what limits the turn.
    let out = mpc.step(&MpcInput::at_rest(1.667, 1.766));
    assert!(check_kkt(&mpc).active >= 1, "expected an active constraint");
    let planned_bound = 0.080 - common::config().mpc.active().q_y_margin;
    assert!(
        (out.predicted_peak_q_y - planned_bound).abs() < 1e-6,
        "{} vs {planned_bound}",
        out.predicted_peak_q_y
    );
}

/// The working set's answer is the complete QP's (solved at tolerances 1e-12), within 1e-9
/// of the largest |ΔU|, on states where rows are active and where none is, in one solve —
/// with clarabel on every step, and as shipped, where a prediction that passes the KKT test
/// is the answer without clarabel (rounds 0). The states follow each other, so the later
/// ones start from the rows the earlier left active.
#[test]
fn working_set_answer_is_the_complete_qps() {
    let cfg = common::config();
    let mut reference = Mpc::new(tight(MpcParams::from_config(&cfg))).unwrap();
    let inputs = [
        MpcInput::at_rest(1.667, 1.766),
        mid_turn(),
        mid_turn(),
        MpcInput::at_rest(1.667, 0.5886),
        MpcInput::at_rest(0.0, 0.0),
    ];
    let mut certified = 0;
    for certify in [false, true] {
        let mut p = MpcParams::from_config(&cfg);
        p.solver.certify_prediction = certify;
        let mut fast = Mpc::new(p).unwrap();
        let n_du = fast.qp().prediction().n_du();
        for input in &inputs {
            let a = fast.step(input);
            let b = reference.step(input);
            assert_eq!(a.path, SolvePath::WorkingSet, "{input:?}");
            assert_eq!(a.status, b.status);
            let scale = reference.plan()[..n_du]
                .iter()
                .fold(1e-3f64, |m, v| m.max(v.abs()));
            let dev = fast.plan()[..n_du]
                .iter()
                .zip(&reference.plan()[..n_du])
                .fold(0.0f64, |m, (x, y)| m.max((x - y).abs()));
            assert!(
                dev <= 1e-9 * scale,
                "certify {certify}, {input:?}: deviation {dev:e} of {scale:e}"
            );
            if certify {
                assert!(a.rounds <= 1, "{a:?}");
                certified += usize::from(a.rounds == 0);
            } else {
                assert_eq!(a.rounds, 1, "{a:?}");
            }
        }
    }
    // The repeated mid-turn state starts from its own active rows: certified at least there.
    assert!(certified >= 1, "no step was certified from its prediction");
}

/// Updating clarabel's data in place gives what a solver built from scratch gives. Both at the
/// reference tolerances: at the shipped ones (gap 1e-7) each is up to 6e-5 rad/s off the exact
/// answer on this walk (measured), which would hide an update that is wrong by as much.
#[test]
fn reused_solver_matches_a_fresh_solver() {
    let mut reused = Mpc::new(tight(complete())).unwrap();
    let mut fresh = Mpc::new(tight(complete())).unwrap();
    let mut input = MpcInput::at_rest(1.667, 1.766);
    // Walk a few different steps so P and A really change between updates.
    for _ in 0..6 {
        let a = reused.step(&input);
        let b = fresh.step_with_fresh_solver(&input);
        assert!((a.theta_ref - b.theta_ref).abs() < 1e-9, "{a:?} vs {b:?}");
        assert!((a.omega_ref - b.omega_ref).abs() < 1e-9, "{a:?} vs {b:?}");
        input.x[4] = a.omega_ref;
        input.x[2] = 0.5 * a.theta_ref;
        input.u_prev = [a.theta_ref, a.omega_ref];
    }
}

#[test]
fn nan_input_falls_back_without_nan() {
    let mut mpc = common::mpc();
    let good = mpc.step(&MpcInput::at_rest(1.667, 1.766));
    assert!(good.fallback.is_none());
    let plan: Vec<f64> = mpc.plan().to_vec();
    let mut bad = mid_turn();
    bad.u_prev = [good.theta_ref, good.omega_ref];
    bad.x[2] = f64::NAN;
    let out = mpc.step(&bad);
    assert_eq!(out.status, StepStatus::InvalidInput);
    assert_eq!(out.path, SolvePath::NotSolved);
    assert_eq!(out.fallback, Some(Fallback::ShiftedPlan));
    assert!(out.theta_ref.is_finite() && out.omega_ref.is_finite());
    // The shifted plan is the last good plan's move at sample 1: Δu_1.
    assert!((out.delta_u[0] - plan[2]).abs() < 1e-12 && (out.delta_u[1] - plan[3]).abs() < 1e-12);
    // NaN everywhere, repeatedly: the plan runs out, then u is held; never NaN.
    bad.u_prev = [f64::NAN, f64::NAN];
    for k in 0..6 {
        let out = mpc.step(&bad);
        assert!(
            out.theta_ref.is_finite() && out.omega_ref.is_finite(),
            "step {k}"
        );
        if k >= 3 {
            assert_eq!(out.fallback, Some(Fallback::Hold), "step {k}");
        }
    }
}

/// With the soft bounds no state is infeasible: the plan is the least-violating one (its ε is
/// the planned excess), it still respects θ_ref, and the bounds are back as soon as they can
/// hold. With hard bounds (the paper's QP) the same state is infeasible and the step falls
/// back.
#[test]
fn a_hopeless_state_gets_the_least_violating_plan_not_infeasible() {
    for working_set in [true, false] {
        let mut p = MpcParams::from_config(&common::config());
        p.solver.working_set = working_set;
        let mut mpc = Mpc::new(p).unwrap();
        let out = mpc.step(&hopeless());
        assert!(out.status.is_ok(), "{out:?}");
        assert!(out.fallback.is_none());
        assert!(out.slack_q_y > 0.01, "{out:?}");
        assert!(out.theta_ref.abs() <= 0.24 + 1e-9);
        // ω_ref stays a turn rate the robot has, however much a faster turn would ease the ZMP.
        assert!(out.omega_ref.abs() <= 2.5 + 1e-9, "{out:?}");
        // The excess ε is the plan's own: its peak is the tightened bound plus ε.
        let bound = 0.080 - common::config().mpc.active().q_y_margin;
        assert!(
            (out.predicted_peak_q_y - (bound + out.slack_q_y)).abs() < 1e-6,
            "{out:?}"
        );
        let out = mpc.step(&MpcInput::at_rest(1.667, 1.766));
        assert_eq!(out.status, StepStatus::Solved);
        assert!(out.slack_q_y < 1e-9 && out.slack_tau < 1e-9);
    }
    let mut hard = MpcParams::from_config(&common::config());
    hard.soft = None;
    let mut mpc = Mpc::new(hard).unwrap();
    let out = mpc.step(&hopeless());
    assert_eq!(out.status, StepStatus::PrimalInfeasible, "{out:?}");
    assert_eq!(out.fallback, Some(Fallback::Hold));
    assert_eq!((out.theta_ref, out.omega_ref), (0.2, 2.4));
}

/// The exact penalty: wherever the hard QP is feasible the soft one gives its answer (ε = 0),
/// over the fig7 quick turn on the model itself (where the bounds are active).
#[test]
fn soft_bounds_change_nothing_where_the_hard_ones_hold() {
    let cfg = common::config();
    let p = MpcParams::from_config(&cfg);
    let mut hard_p = tight(p.clone());
    hard_p.soft = None;
    let mut soft = Mpc::new(tight(p.clone())).unwrap();
    let mut hard = Mpc::new(hard_p).unwrap();
    let n_du = soft.qp().prediction().n_du();
    let model = p.model;
    let mut x = nalgebra::SVector::<f64, 5>::zeros();
    let mut u = nalgebra::Vector2::zeros();
    let (mut dev, mut scale) = (0.0f64, 0.0f64);
    let mut active = 0;
    for _ in 0..38 {
        let input = MpcInput {
            x: x.into(),
            u_prev: u.into(),
            omega_ref_prev2: u[1],
            v_ref: 1.667,
            omega_refc: 1.766,
        };
        let h = hard.step(&input);
        let s = soft.step(&input);
        assert_eq!(h.status, StepStatus::Solved);
        assert_eq!(s.status, StepStatus::Solved);
        assert!(s.slack_q_y < 1e-9 && s.slack_tau < 1e-9, "{s:?}");
        active += usize::from(h.predicted_peak_q_y > 0.080 - p.q_y_margin - 1e-6);
        for (a, b) in soft.plan()[..n_du].iter().zip(&hard.plan()[..n_du]) {
            dev = dev.max((a - b).abs());
            scale = scale.max(b.abs());
        }
        u = nalgebra::Vector2::new(h.theta_ref, h.omega_ref);
        x = model.a * x + model.b * u;
    }
    assert!(
        active >= 5,
        "the q_y bound was active in {active} steps only"
    );
    assert!(dev <= 1e-7 * scale, "soft vs hard: {dev:e} of {scale:e}");
}
