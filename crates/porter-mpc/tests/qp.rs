#![allow(clippy::needless_range_loop)] // index loops read like the KKT conditions they check
//! The QP's solution satisfies every constraint and the KKT conditions; reusing the solver
//! gives the same answer as building a fresh one; failures fall back without NaN.

mod common;

use porter_mpc::{Fallback, MpcInput, StepStatus};

/// A mid-turn state (from the fig7 transient) where some constraints are active.
fn mid_turn() -> MpcInput {
    MpcInput {
        x: [-1.2, -0.35, -0.12, -0.9, 1.1],
        u_prev: [-0.2, 1.1],
        v_ref: 1.667,
        omega_refc: 1.766,
    }
}

fn check_kkt(mpc: &porter_mpc::Mpc) -> (f64, f64, f64, f64, usize) {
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
        stat = stat.max(r.abs());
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
    (stat, viol, neg_dual, compl, active)
}

#[test]
fn solution_is_feasible_and_optimal() {
    let mut mpc = common::mpc();
    for input in [
        MpcInput::at_rest(1.667, 1.766),
        mid_turn(),
        MpcInput::at_rest(1.667, 0.5886),
    ] {
        let out = mpc.step(&input);
        assert_eq!(out.status, StepStatus::Solved, "{input:?}");
        let (stat, viol, neg_dual, compl, _active) = check_kkt(&mpc);
        assert!(stat < 1e-5, "stationarity {stat:e}");
        assert!(viol < 1e-7, "constraint violation {viol:e}");
        assert!(neg_dual < 1e-9, "negative dual {neg_dual:e}");
        assert!(compl < 1e-6, "complementarity {compl:e}");
        // Predicted peaks (at every constraint point) respect the bounds.
        assert!(out.predicted_peak_q_y <= 0.080 + 1e-7);
        assert!(out.predicted_peak_tau <= 12.06 + 1e-6);
        assert!(out.theta_ref.abs() <= 0.24 + 1e-9);
    }
    // At rest with a full-rate request, the q_y bound (tightened by mpc.q_y_margin) is what
    // limits the turn.
    let out = mpc.step(&MpcInput::at_rest(1.667, 1.766));
    let (.., active) = check_kkt(&mpc);
    assert!(active >= 1, "expected an active constraint, got {active}");
    let planned_bound = 0.080 - common::config().mpc.q_y_margin;
    assert!(
        (out.predicted_peak_q_y - planned_bound).abs() < 1e-6,
        "{} vs {planned_bound}",
        out.predicted_peak_q_y
    );
}

#[test]
fn reused_solver_matches_a_fresh_solver() {
    let mut reused = common::mpc();
    let mut fresh = common::mpc();
    let mut input = MpcInput::at_rest(1.667, 1.766);
    // Walk a few different steps so P and A really change between updates.
    for _ in 0..6 {
        let a = reused.step(&input);
        let b = fresh.step_with_fresh_solver(&input);
        // Both solve to the gap tolerance 1e-8; with 4·Np·S constraint rows the two solutions
        // differ by up to ~1.5e-7 rad/s (measured), far below anything the robot can follow.
        assert!((a.theta_ref - b.theta_ref).abs() < 1e-6, "{a:?} vs {b:?}");
        assert!((a.omega_ref - b.omega_ref).abs() < 1e-6, "{a:?} vs {b:?}");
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
    let mut bad = mid_turn();
    bad.u_prev = [good.theta_ref, good.omega_ref];
    bad.x[2] = f64::NAN;
    let out = mpc.step(&bad);
    assert_eq!(out.status, StepStatus::InvalidInput);
    assert_eq!(out.fallback, Some(Fallback::ShiftedPlan));
    assert!(out.theta_ref.is_finite() && out.omega_ref.is_finite());
    // The shifted plan is Δu(k+1|k) of the last good solve.
    let (x, ..) = mpc.last_solution();
    assert!((out.delta_u[0] - x[2]).abs() < 1e-12 && (out.delta_u[1] - x[3]).abs() < 1e-12);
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

#[test]
fn infeasible_state_is_reported_and_falls_back() {
    let mut mpc = common::mpc();
    // Rolled far beyond any bound and spinning: q_y(k+1|k) is out of bounds whatever ΔU is.
    let input = MpcInput {
        x: [0.0, 3.0, 1.2, 0.0, 3.0],
        u_prev: [0.2, 3.0],
        v_ref: 1.667,
        omega_refc: 1.766,
    };
    let out = mpc.step(&input);
    assert_eq!(out.status, StepStatus::PrimalInfeasible, "{out:?}");
    assert_eq!(out.fallback, Some(Fallback::Hold));
    assert_eq!((out.theta_ref, out.omega_ref), (0.2, 3.0));
    // It recovers as soon as the state is feasible again.
    let out = mpc.step(&MpcInput::at_rest(1.667, 1.766));
    assert_eq!(out.status, StepStatus::Solved);
}
