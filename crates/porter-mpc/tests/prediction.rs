//! The condensed prediction (32) against an explicit rollout of (12)/(13), with random data.

mod common;

use nalgebra::{SVector, Vector2};
use porter_model::{NU, OutputCoefficients};
use porter_mpc::MpcInput;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

#[test]
fn condensed_prediction_equals_explicit_rollout() {
    let cfg = common::config();
    let mut mpc = common::mpc();
    let (np, nu) = (cfg.mpc.np, cfg.mpc.nu);
    let model = mpc.params().model;
    let robot = cfg.robot;
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let mut worst = 0.0f64;
    for _ in 0..50 {
        let input = MpcInput {
            x: std::array::from_fn(|_| rng.random_range(-2.0..2.0)),
            u_prev: std::array::from_fn(|_| rng.random_range(-1.0..1.0)),
            v_ref: rng.random_range(0.0..2.0),
            omega_refc: rng.random_range(-2.0..2.0),
        };
        let du: Vec<f64> = (0..NU * nu).map(|_| rng.random_range(-0.5..0.5)).collect();
        // The QP's own matrices, with the input's coefficients.
        let _ = mpc.step(&input);
        let condensed = mpc.qp().predict(&du);

        // Explicit rollout: u(k+j) = u[k−1] + Σ_{l ≤ min(j, Nu−1)} Δu(k+l), X ← AX + Bu, z = CX.
        let c = OutputCoefficients::new(&robot, input.v_ref, input.x[4] * input.x[4]).c_matrix();
        let mut x = SVector::<f64, 5>::from_column_slice(&input.x);
        let mut u = Vector2::new(input.u_prev[0], input.u_prev[1]);
        for (i, zc) in condensed.iter().enumerate().take(np) {
            if i < nu {
                u += Vector2::new(du[NU * i], du[NU * i + 1]);
            }
            x = model.a * x + model.b * u;
            let z = c * x;
            for o in 0..4 {
                let err = (z[o] - zc[o]).abs() / (1.0 + z[o].abs());
                worst = worst.max(err);
            }
        }
    }
    assert!(worst < 1e-10, "worst relative error {worst:e}");
}

#[test]
fn prediction_blocks_have_the_31_structure() {
    let mpc = common::mpc();
    let pr = mpc.qp().prediction();
    // Δu(k+l) does not act before prediction step l+1: block (i, l) = 0 for i ≤ l (1-based i).
    let th = &pr.state_rows(porter_model::state::THETA).theta;
    for i in 0..pr.np {
        for l in 0..pr.nu {
            let zero = th[(i, NU * l)] == 0.0;
            assert_eq!(zero, i < l, "θ row, step {} move {l}", i + 1);
        }
    }
    // The ω_ref[k−1] row is a pure delay (10): ω(k+i) = ω_ref(k+i−1) → Υ = 1 on ω_ref for all i.
    let w = pr.state_rows(porter_model::state::OMEGA_REF_PREV);
    for i in 0..pr.np {
        assert_eq!(w.upsilon[(i, 1)], 1.0);
        assert_eq!(w.phi[(i, 4)], 0.0);
    }
}

/// The constraint points between the samples (mpc.constraint_substeps = S): the condensed rows
/// against an explicit rollout of the roll loop (6) on a fine grid (S substeps of Ts/S per
/// sample, θ_ref held, ω held at its state value (10)), for q_y (26) and τ (28).
#[test]
fn points_between_samples_equal_a_fine_rollout_of_6() {
    let cfg = common::config();
    let s = cfg.mpc.constraint_substeps;
    assert!(
        s > 1,
        "the shipped configuration constrains between samples"
    );
    let mut mpc = common::mpc();
    let (np, nu) = (cfg.mpc.np, cfg.mpc.nu);
    let fine = porter_model::RollLoopModel::new(&cfg.roll_loop).discretize(cfg.mpc.ts / s as f64);
    let robot = cfg.robot;
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let mut worst = 0.0f64;
    for _ in 0..30 {
        let input = MpcInput {
            x: std::array::from_fn(|_| rng.random_range(-2.0..2.0)),
            u_prev: std::array::from_fn(|_| rng.random_range(-1.0..1.0)),
            v_ref: rng.random_range(0.0..2.0),
            omega_refc: rng.random_range(-2.0..2.0),
        };
        let du: Vec<f64> = (0..NU * nu).map(|_| rng.random_range(-0.5..0.5)).collect();
        let _ = mpc.step(&input);
        let qp = mpc.qp();
        let k = OutputCoefficients::new(&robot, input.v_ref, input.x[4] * input.x[4]);
        // The condensed value at constraint row r, for q_y and τ.
        let (free_q, free_t, th_q, th_t) = qp.constraint_rows();
        let at = |r: usize| -> (f64, f64) {
            let (mut q, mut t) = (free_q[r], free_t[r]);
            for (a, d) in du.iter().enumerate() {
                q += th_q[(r, a)] * d;
                t += th_t[(r, a)] * d;
            }
            (q, t)
        };
        // Fine rollout: x_r = [θ̈, θ̇, θ]; ω = the held ω state, which takes ω_ref at each sample.
        let mut xr = nalgebra::Vector3::new(input.x[0], input.x[1], input.x[2]);
        let mut omega = input.x[4];
        let mut u = Vector2::new(input.u_prev[0], input.u_prev[1]);
        for i in 0..np {
            if i < nu {
                u += Vector2::new(du[NU * i], du[NU * i + 1]);
            }
            for j in 1..=s {
                xr = fine.step(&xr, u[0]);
                if j == s {
                    omega = u[1];
                }
                let q = k.c1 * xr[0] + k.c2 * xr[2] + k.c3 * omega;
                let t = k.c4 * xr[0] + k.c5 * xr[2] + k.c6 * omega;
                let r = if j == s {
                    i
                } else {
                    np + i * (s - 1) + (j - 1)
                };
                let (qc, tc) = at(r);
                worst = worst
                    .max((q - qc).abs() / (1.0 + q.abs()))
                    .max((t - tc).abs() / (1.0 + t.abs()));
            }
        }
    }
    println!("points between samples: worst relative error {worst:e}");
    assert!(worst < 1e-9, "worst relative error {worst:e}");
}
