//! The condensed prediction (32) against an explicit rollout of (12)/(13), with random data,
//! for every shipped preset (the paper's N_u moves, and move blocking at short Ts).

mod common;

use nalgebra::{SVector, Vector2};
use porter_model::{NU, OutputCoefficients};
use porter_mpc::{Mpc, MpcInput, MpcParams};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn random_input(rng: &mut ChaCha8Rng) -> MpcInput {
    MpcInput {
        x: std::array::from_fn(|_| rng.random_range(-2.0..2.0)),
        u_prev: std::array::from_fn(|_| rng.random_range(-1.0..1.0)),
        omega_ref_prev2: rng.random_range(-1.0..1.0),
        v_ref: rng.random_range(0.0..2.0),
        omega_refc: rng.random_range(-2.0..2.0),
    }
}

/// u(k+j) of the plan: u[k−1] plus every Δu_l whose move m_l ≤ j.
fn input_at(u_prev: [f64; 2], moves: &[usize], du: &[f64], j: usize) -> Vector2<f64> {
    let mut u = Vector2::new(u_prev[0], u_prev[1]);
    for (l, &m) in moves.iter().enumerate() {
        if m <= j {
            u += Vector2::new(du[NU * l], du[NU * l + 1]);
        }
    }
    u
}

#[test]
fn condensed_prediction_equals_explicit_rollout() {
    let cfg = common::config();
    for name in cfg.mpc.presets.keys() {
        let params = MpcParams::with_preset(&cfg, name).unwrap();
        let mut mpc = Mpc::new(params.clone()).unwrap();
        let model = params.model;
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let mut worst = 0.0f64;
        for _ in 0..20 {
            let input = random_input(&mut rng);
            let du: Vec<f64> = (0..NU * params.n_moves())
                .map(|_| rng.random_range(-0.5..0.5))
                .collect();
            // The QP's own matrices, with the input's coefficients.
            let _ = mpc.step(&input);
            let condensed = mpc.qp().predict(&du);

            // Explicit rollout: X ← AX + Bu(k+j), z = CX.
            let c = OutputCoefficients::new(&cfg.robot, input.v_ref, input.x[4] * input.x[4])
                .c_matrix();
            let mut x = SVector::<f64, 5>::from_column_slice(&input.x);
            for (j, zc) in condensed.iter().enumerate() {
                let u = input_at(input.u_prev, &params.moves, &du, j);
                x = model.a * x + model.b * u;
                let z = c * x;
                for o in 0..4 {
                    worst = worst.max((z[o] - zc[o]).abs() / (1.0 + z[o].abs()));
                }
            }
        }
        assert!(worst < 1e-9, "{name}: worst relative error {worst:e}");
    }
}

#[test]
fn prediction_blocks_have_the_31_structure() {
    let cfg = common::config();
    for name in ["paper", "fast-20ms"] {
        let mpc = Mpc::new(MpcParams::with_preset(&cfg, name).unwrap()).unwrap();
        let pr = mpc.qp().prediction();
        // Δu_l does not act before prediction step m_l + 1: block (i, l) = 0 for i ≤ m_l
        // (1-based i, row index i − 1).
        let th = &pr.state_rows(porter_model::state::THETA).theta;
        for i in 0..pr.np {
            for (l, &m) in pr.moves.iter().enumerate() {
                let zero = th[(i, NU * l)] == 0.0;
                assert_eq!(zero, i < m, "{name}: θ row, step {} move {l}", i + 1);
            }
        }
        // The ω_ref[k−1] row is a pure delay (10): ω(k+i) = ω_ref(k+i−1) → Υ = 1 on ω_ref.
        let w = pr.state_rows(porter_model::state::OMEGA_REF_PREV);
        for i in 0..pr.np {
            assert_eq!(w.upsilon[(i, 1)], 1.0);
            assert_eq!(w.phi[(i, 4)], 0.0);
        }
    }
}

/// The constraint points between the samples (S per Ts on the first I intervals): the
/// condensed rows against an explicit rollout of the roll loop (6) on a fine grid (S substeps
/// of Ts/S per sample, θ_ref held, ω at its state value (10), reached between the samples
/// as the design's first-order yaw lag `yaw_time_constant`), for q_y (26) and τ (28):
/// exact to 1e-9 — the robot-80ms design on every interval, fast-20ms on a 1 ms grid over
/// its first two.
#[test]
fn points_between_samples_equal_a_fine_rollout_of_6() {
    let cfg = common::config();
    // robot-80ms also with control's yaw lag between the samples (its measured 0.03 s, which
    // the shipped file leaves off: docs/payload.md).
    for (name, yaw_lag) in [
        ("robot-80ms", None),
        ("robot-80ms", Some(0.03)),
        ("fast-20ms", None),
        ("fast-10ms", None),
    ] {
        let mut params = MpcParams::with_preset(&cfg, name).unwrap();
        if let Some(t) = yaw_lag {
            params.yaw_time_constant = t;
        }
        let (s, intervals) = (params.constraint_substeps, params.constraint_intervals);
        assert!(s > 1, "{name} constrains between samples");
        let mut mpc = Mpc::new(params.clone()).unwrap();
        let np = params.np;
        let fine =
            porter_model::RollLoopModel::new(&cfg.roll_loop).discretize(params.ts / s as f64);
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let mut worst = 0.0f64;
        let mut checked = 0;
        for _ in 0..10 {
            let input = random_input(&mut rng);
            let du: Vec<f64> = (0..NU * params.n_moves())
                .map(|_| rng.random_range(-0.5..0.5))
                .collect();
            let _ = mpc.step(&input);
            let qp = mpc.qp();
            let k = OutputCoefficients::new(&cfg.robot, input.v_ref, input.x[4] * input.x[4]);
            let (free_q, free_t, th_q, th_t) = qp.constraint_rows();
            assert_eq!(free_q.len(), np + intervals * (s - 1), "{name}: points");
            let at = |r: usize| -> (f64, f64) {
                let (mut q, mut t) = (free_q[r], free_t[r]);
                for (a, d) in du.iter().enumerate() {
                    q += th_q[(r, a)] * d;
                    t += th_t[(r, a)] * d;
                }
                (q, t)
            };
            // Fine rollout: x_r = [θ̈, θ̇, θ]; ω = the held ω state, which takes ω_ref(k+i) at
            // the end of interval i; between the samples, with the design's yaw lag T_ω, ω
            // runs from the state before (ω_ref[k−2] on the first interval) toward it as
            // e^{−t/T_ω}.
            let t_omega = params.yaw_time_constant;
            let mut xr = nalgebra::Vector3::new(input.x[0], input.x[1], input.x[2]);
            let mut omega = input.x[4];
            let mut start = input.omega_ref_prev2;
            for i in 0..np {
                let u = input_at(input.u_prev, &params.moves, &du, i);
                for j in 1..=s {
                    xr = fine.step(&xr, u[0]);
                    if j == s {
                        start = omega;
                        omega = u[1];
                    }
                    let omega = if j < s && t_omega > 0.0 {
                        let t = params.ts * j as f64 / s as f64;
                        omega + (start - omega) * (-t / t_omega).exp()
                    } else {
                        omega
                    };
                    let r = if j == s {
                        i
                    } else if i < intervals {
                        np + i * (s - 1) + (j - 1)
                    } else {
                        continue;
                    };
                    let q = k.c1 * xr[0] + k.c2 * xr[2] + k.c3 * omega;
                    let t = k.c4 * xr[0] + k.c5 * xr[2] + k.c6 * omega;
                    let (qc, tc) = at(r);
                    worst = worst
                        .max((q - qc).abs() / (1.0 + q.abs()))
                        .max((t - tc).abs() / (1.0 + t.abs()));
                    checked += 1;
                }
            }
        }
        println!(
            "{name} (yaw lag {} s): {checked} points, worst relative error {worst:e}",
            params.yaw_time_constant
        );
        assert!(worst < 1e-9, "{name}: worst relative error {worst:e}");
    }
}

/// The weights per step from the per-second ones: the paper's (25) at 80 ms, W = I; the jerk
/// per step grows as 1/Ts, a move's W shrinks with its spacing.
#[test]
fn per_second_weights_give_the_papers_per_step_weights() {
    let cfg = common::config();
    let w = MpcParams::with_preset(&cfg, "paper")
        .unwrap()
        .step_weights();
    let close = |a: f64, b: f64| (a - b).abs() <= 1e-12 * b.abs().max(1.0);
    let stage = w.q_diag[0];
    for (got, want) in stage.iter().zip([10.0, 0.01, 20.0, 30.0]) {
        assert!(close(*got, want), "stage {stage:?}");
    }
    assert_eq!(w.q_diag[29], [1e5, 0.01, 20.0, 30.0]);
    for m in &w.w_diag {
        assert!(close(m[0], 1.0) && close(m[1], 1.0), "{m:?}");
    }
    // fast-20ms: 20 ms steps, moves at 0, 4, 8, 12, 16 samples: the first changes u[k−1]
    // held one sample, the others the input held 4.
    let p = MpcParams::with_preset(&cfg, "fast-20ms").unwrap();
    assert_eq!(p.moves, [0, 4, 8, 12, 16]);
    let w = p.weights;
    let f = p.step_weights();
    assert!(close(f.q_diag[0][0], w.q_y * 0.02) && close(f.q_diag[0][3], w.jerk / 0.02));
    assert!(close(f.q_diag[0][2], w.omega * 0.02));
    let spacings = [1.0, 4.0, 4.0, 4.0, 4.0];
    for (m, sp) in f.w_diag.iter().zip(spacings) {
        assert!(
            close(m[0], w.delta_theta_ref / (sp * 0.02)),
            "{m:?} at spacing {sp}"
        );
        assert!(
            close(m[1], w.delta_omega_ref / (sp * 0.02)),
            "{m:?} at spacing {sp}"
        );
    }
}

/// A bag's lateral moment (`Mpc::set_lateral_moment`) shifts every constraint point's free
/// response of τ by −μ (g + ω_ref[k−1]² z) and of q_y by −μ (g + ω_ref[k−1]² (r + z)) / (M g),
/// and changes nothing else of the QP: by hand for 10 kg 5 cm off at z = 0.46 m, the upper
/// body carrying it; standing (X = 0), the free response is τ = −μ g = −4.905 N·m.
#[test]
fn a_lateral_moment_shifts_the_free_responses_by_its_share() {
    let cfg = common::config();
    let mut params = MpcParams::with_preset(&cfg, "robot-80ms").unwrap();
    params.robot = porter_model::with_payload(&cfg.robot, 10.0, 0.46);
    let body = params.robot;
    let mut plain = Mpc::new(params.clone()).unwrap();
    let mut offset = Mpc::new(params).unwrap();
    let lm = porter_model::LateralMoment {
        mu: 0.5,
        height: 0.46,
    };
    offset.set_lateral_moment(lm);
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let mut inputs: Vec<MpcInput> = (0..5).map(|_| random_input(&mut rng)).collect();
    inputs.push(MpcInput::at_rest(0.0, 0.0));
    for input in &inputs {
        let _ = plain.step(input);
        let _ = offset.step(input);
        let w2 = input.x[4] * input.x[4];
        let tau_share = -0.5 * (body.g + w2 * 0.46);
        let q_share = -0.5 * (body.g + w2 * (body.r + 0.46)) / (body.m * body.g);
        let (fq0, ft0, thq0, tht0) = plain.qp().constraint_rows();
        let (fq1, ft1, thq1, tht1) = offset.qp().constraint_rows();
        assert_eq!(
            (thq0, tht0),
            (thq1, tht1),
            "the condensed rows do not change"
        );
        for i in 0..fq0.len() {
            assert!((ft1[i] - ft0[i] - tau_share).abs() < 1e-12, "τ at {i}");
            assert!((fq1[i] - fq0[i] - q_share).abs() < 1e-12, "q_y at {i}");
        }
    }
    let (_, ft, _, _) = offset.qp().constraint_rows();
    assert!(ft.iter().all(|t| (t + 4.905).abs() < 1e-12), "{ft:?}");
}
