//! `cargo bench -p porter-mpc`: the MPC step at the paper's size (Np = 30, Nu = 5, 130 rows),
//! over the inputs of the fig7 quick turn (the transient, where constraints are active, and
//! the steady turn), with percentiles. Variants are measured in the same run, so the ratios are
//! comparable on a noisy machine:
//! - reuse:  the solver built once, `update_data` each step (what the MPC does);
//! - fresh:  a new clarabel solver built every step (the baseline);
//! - build:  the QP build alone (condensing + filling P, q, A, b);
//! - settings variants of the reused solver, with their largest deviation from the default.
//!
//! `PORTER_BENCH_STEPS` sets the number of timed steps per variant (default 4000).

use std::hint::black_box;
use std::path::Path;
use std::time::Instant;

use nalgebra::{SVector, Vector2};
use porter_config::Config;
use porter_mpc::{Mpc, MpcInput, MpcParams, QpBuilder};

fn fig7_inputs(cfg: &Config) -> Vec<MpcInput> {
    // At the samples the ideal plant is the model (12) itself: X[k+1] = A X[k] + B u[k].
    let params = MpcParams::from_config(cfg);
    let model = params.model;
    let mut mpc = Mpc::new(params).unwrap();
    let mut x = SVector::<f64, 5>::zeros();
    let mut u = Vector2::zeros();
    let n = (cfg.scenario.duration / cfg.mpc.ts) as usize;
    let mut inputs = Vec::new();
    for _ in 0..n {
        let input = MpcInput {
            x: x.into(),
            u_prev: u.into(),
            v_ref: cfg.scenario.v_ref,
            omega_refc: cfg.scenario.omega_refc_fig7,
        };
        let out = mpc.step(&input);
        u = Vector2::new(out.theta_ref, out.omega_ref);
        x = model.a * x + model.b * u;
        inputs.push(input);
    }
    inputs
}

/// Changes one solver setting from the shipped default.
type SettingsTweak = fn(&mut porter_config::Solver);

struct Stats {
    p50: f64,
    p90: f64,
    p99: f64,
    max: f64,
    mean: f64,
}

fn stats(mut ns: Vec<u64>) -> Stats {
    ns.sort_unstable();
    let q = |p: f64| ns[((ns.len() - 1) as f64 * p).round() as usize] as f64 / 1e3;
    Stats {
        p50: q(0.50),
        p90: q(0.90),
        p99: q(0.99),
        max: *ns.last().unwrap() as f64 / 1e3,
        mean: ns.iter().sum::<u64>() as f64 / ns.len() as f64 / 1e3,
    }
}

fn time_steps(steps: usize, inputs: &[MpcInput], mut f: impl FnMut(&MpcInput)) -> Vec<u64> {
    for i in inputs {
        f(i); // warm-up
    }
    (0..steps)
        .map(|k| {
            let input = &inputs[k % inputs.len()];
            let t0 = Instant::now();
            f(input);
            t0.elapsed().as_nanos() as u64
        })
        .collect()
}

fn main() {
    // `cargo bench` passes `--bench`; nothing else to parse.
    let cfg = Config::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/porter.toml"))
        .unwrap();
    let steps: usize = std::env::var("PORTER_BENCH_STEPS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(4000);
    let inputs = fig7_inputs(&cfg);
    let params = MpcParams::from_config(&cfg);

    // Reference answers of the default settings, to check the variants' accuracy.
    let mut reference = Mpc::new(params.clone()).unwrap();
    let ref_out: Vec<_> = inputs.iter().map(|i| reference.step(i)).collect();

    let mut rows: Vec<(String, Stats, Option<f64>, f64)> = Vec::new();
    let iters = |mpc: &mut Mpc| -> f64 {
        inputs
            .iter()
            .map(|i| mpc.step(i).iterations as f64)
            .sum::<f64>()
            / inputs.len() as f64
    };

    let mut mpc = Mpc::new(params.clone()).unwrap();
    let it = iters(&mut mpc);
    let reuse = time_steps(steps, &inputs, |i| {
        black_box(mpc.step(black_box(i)));
    });
    rows.push(("reuse (update_data)".into(), stats(reuse), Some(0.0), it));

    let mut mpc = Mpc::new(params.clone()).unwrap();
    let fresh = time_steps(steps, &inputs, |i| {
        black_box(mpc.step_with_fresh_solver(black_box(i)));
    });
    let dev = inputs
        .iter()
        .zip(&ref_out)
        .map(|(i, r)| {
            let o = mpc.step_with_fresh_solver(i);
            (o.theta_ref - r.theta_ref)
                .abs()
                .max((o.omega_ref - r.omega_ref).abs())
        })
        .fold(0.0, f64::max);
    rows.push(("fresh solver each step".into(), stats(fresh), Some(dev), it));

    // The paper's QP: q_y, τ at the samples only, at the bounds (4·Np + 2·Nu rows).
    let mut paper = params.clone();
    paper.constraint_substeps = 1;
    paper.q_y_margin = 0.0;
    let mut mpc = Mpc::new(paper).unwrap();
    let it_paper = iters(&mut mpc);
    let t_paper = time_steps(steps, &inputs, |i| {
        black_box(mpc.step(black_box(i)));
    });
    rows.push((
        "the paper's QP (samples only)".into(),
        stats(t_paper),
        None,
        it_paper,
    ));

    let mut qp = QpBuilder::new(params.clone());
    let build = time_steps(steps, &inputs, |i| {
        qp.build(black_box(i));
        black_box(&qp);
    });
    rows.push(("QP build only".into(), stats(build), None, 0.0));

    let variants: [(&str, SettingsTweak); 3] = [
        ("reuse, no iterative refinement", |s| {
            s.iterative_refinement = false
        }),
        ("reuse, no equilibration", |s| s.equilibrate = false),
        ("reuse, tolerances 1e-6", |s| {
            s.tol_gap_abs = 1e-6;
            s.tol_gap_rel = 1e-6;
            s.tol_feas = 1e-6;
        }),
    ];
    for (name, tweak) in variants {
        let mut p = params.clone();
        tweak(&mut p.solver);
        let mut mpc = Mpc::new(p).unwrap();
        let dev = inputs
            .iter()
            .zip(&ref_out)
            .map(|(i, r)| {
                let o = mpc.step(i);
                (o.theta_ref - r.theta_ref)
                    .abs()
                    .max((o.omega_ref - r.omega_ref).abs())
            })
            .fold(0.0, f64::max);
        let mut mpc2 = Mpc::new({
            let mut p = params.clone();
            tweak(&mut p.solver);
            p
        })
        .unwrap();
        let it = iters(&mut mpc2);
        let t = time_steps(steps, &inputs, |i| {
            black_box(mpc2.step(black_box(i)));
        });
        rows.push((name.into(), stats(t), Some(dev), it));
    }

    let base = rows[0].1.p50;
    println!(
        "MPC step, Np = {}, Nu = {}, {} rows; {} timed steps per variant over the {} fig7 inputs",
        cfg.mpc.np,
        cfg.mpc.nu,
        4 * cfg.mpc.np * cfg.mpc.constraint_substeps + 2 * cfg.mpc.nu,
        steps,
        inputs.len()
    );
    println!(
        "{:<32} {:>9} {:>9} {:>9} {:>9} {:>9} {:>8} {:>7} {:>12}",
        "variant",
        "p50 µs",
        "p90 µs",
        "p99 µs",
        "max µs",
        "mean µs",
        "p50/reuse",
        "iters",
        "max |Δu−ref|"
    );
    for (name, s, dev, it) in &rows {
        println!(
            "{:<32} {:>9.1} {:>9.1} {:>9.1} {:>9.1} {:>9.1} {:>8.2}x {:>7} {:>12}",
            name,
            s.p50,
            s.p90,
            s.p99,
            s.max,
            s.mean,
            s.p50 / base,
            if *it > 0.0 {
                format!("{it:.1}")
            } else {
                "-".into()
            },
            dev.map_or("-".into(), |d| format!("{d:.1e}")),
        );
    }
}
