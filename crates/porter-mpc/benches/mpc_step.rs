//! `cargo bench -p porter-mpc`: the MPC step, with percentiles, over the inputs of the fig7
//! quick turn (the transient, where constraints are active, and the steady turn). Every variant
//! is measured in the same run, so the ratios are comparable on a noisy machine:
//!
//! - `baseline`: the step as shipped before the working set — robot-80ms (490 rows), hard q_y
//!   and τ bounds, the complete QP on a reused solver, iterative refinement and equilibration
//!   on, tolerances 1e-8;
//! - each technique alone on top of it: soft bounds, the solver settings (refinement and
//!   equilibration off, tolerances 1e-7), the working set;
//! - `shipped`: the configured step (all of them); `shipped, clarabel every step`: the same
//!   without accepting a certified prediction (clarabel solves every step);
//! - the paper's QP (samples only, 130 rows), baseline and shipped;
//! - the QP build alone; the presets `fast-20ms` and `fast-10ms` as shipped.
//!
//! Each variant's largest deviation is its ΔU against the complete QP solved at tolerances
//! 1e-11 (same bounds, hard or soft), relative to the largest |ΔU| of the run. Rounds are the
//! working set's solves per step. The table also goes to `target/porter-bench/mpc_step.json`.
//!
//! `PORTER_BENCH_STEPS` sets the number of timed steps per variant (default 2000);
//! `PORTER_BENCH_VARIANTS` (names separated by `;`, e.g. `shipped;paper's QP, shipped`) runs
//! only those variants (tests/perf/gate runs two in the instruction-count guest);
//! `PORTER_BENCH_JSON` writes the table there instead.

use std::hint::black_box;
use std::path::{Path, PathBuf};
use std::time::Instant;

use porter_config::Config;
use porter_mpc::{Mpc, MpcInput, MpcParams, QpBuilder};

/// The fig7 inputs of a design, stepped as configured on the model (12) itself.
fn fig7_inputs(cfg: &Config, params: &MpcParams) -> Vec<MpcInput> {
    let n = (cfg.scenario.duration / params.ts).round() as usize;
    porter_mpc::closed_loop_on_model(params, cfg.scenario.v_ref, cfg.scenario.omega_refc_fig7, n)
        .unwrap()
}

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

/// The step as shipped before the working set (see the module doc).
fn baseline(p: &MpcParams) -> MpcParams {
    let mut p = p.clone();
    p.soft = None;
    p.solver.working_set = false;
    p.solver.iterative_refinement = true;
    p.solver.equilibrate = true;
    p.solver.tol_gap_abs = 1e-8;
    p.solver.tol_gap_rel = 1e-8;
    p.solver.tol_feas = 1e-8;
    p
}

/// The complete QP at tight tolerances (1e-11: at 1e-10 clarabel's answer was itself up to
/// 2.4e-6 off the optimum on fast-10ms's ill-conditioned rows 1 ms apart): what every
/// variant's ΔU is compared with.
fn tight(p: &MpcParams, tol: f64) -> MpcParams {
    p.clone().complete_qp_reference(tol)
}

struct Row {
    name: String,
    rows: usize,
    stats: Stats,
    iterations: f64,
    rounds_mean: f64,
    rounds_max: u32,
    complete_steps: usize,
    max_dev: Option<f64>,
}

impl Row {
    /// A row of timings alone (no solver figures).
    fn timing(name: &str, rows: usize, ns: Vec<u64>) -> Row {
        Row {
            name: name.to_owned(),
            rows,
            stats: stats(ns),
            iterations: 0.0,
            rounds_mean: 0.0,
            rounds_max: 0,
            complete_steps: 0,
            max_dev: None,
        }
    }
}

/// Steps `p` over `inputs` once for its figures (iterations, rounds, deviation from the tight
/// complete QP), then times it.
fn measure(name: &str, p: &MpcParams, inputs: &[MpcInput], steps: usize) -> Row {
    // 1e-11, or 1e-10 on a step where clarabel stalls at 1e-11 (the hard QP at short Ts).
    let mut reference = Mpc::new(tight(p, 1e-11)).unwrap();
    let mut fallback_ref = Mpc::new(tight(p, 1e-10)).unwrap();
    let mut mpc = Mpc::new(p.clone()).unwrap();
    let n_du = mpc.qp().prediction().n_du();
    let (mut it, mut rounds, mut rounds_max, mut complete) = (0.0, 0.0, 0, 0);
    let (mut dev, mut scale) = (0.0f64, 0.0f64);
    for i in inputs {
        let o = mpc.step(i);
        let mut r = reference.step(i);
        let mut ref_plan = reference.plan();
        if r.fallback.is_some() {
            r = fallback_ref.step(i);
            ref_plan = fallback_ref.plan();
        } else {
            fallback_ref.step(i);
        }
        assert!(
            o.fallback.is_none() && r.fallback.is_none(),
            "{name}: {o:?} / {r:?}"
        );
        it += o.iterations as f64;
        rounds += o.rounds as f64;
        rounds_max = rounds_max.max(o.rounds);
        complete += usize::from(o.path != porter_mpc::SolvePath::WorkingSet);
        for (a, b) in mpc.plan()[..n_du].iter().zip(&ref_plan[..n_du]) {
            dev = dev.max((a - b).abs());
            scale = scale.max(b.abs());
        }
    }
    let n = inputs.len() as f64;
    let rows = mpc.qp().n_constraints();
    let t = time_steps(steps, inputs, |i| {
        black_box(mpc.step(black_box(i)));
    });
    Row {
        name: name.to_owned(),
        rows,
        stats: stats(t),
        iterations: it / n,
        rounds_mean: rounds / n,
        rounds_max,
        complete_steps: complete,
        max_dev: Some(dev / scale.max(f64::MIN_POSITIVE)),
    }
}

fn main() {
    // `cargo bench` passes `--bench`; nothing else to parse.
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let cfg = Config::shipped().unwrap();
    let steps: usize = std::env::var("PORTER_BENCH_STEPS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(2000);
    let variants: Option<Vec<String>> = std::env::var("PORTER_BENCH_VARIANTS")
        .ok()
        .map(|v| v.split(';').map(|s| s.trim().to_owned()).collect());
    let known = std::cell::RefCell::new(Vec::<String>::new());
    let want = |name: &str| {
        known.borrow_mut().push(name.to_owned());
        variants
            .as_ref()
            .is_none_or(|v| v.iter().any(|n| n == name))
    };
    let shipped = MpcParams::with_preset(&cfg, "robot-80ms").unwrap();
    let inputs = fig7_inputs(&cfg, &baseline(&shipped));
    let base = baseline(&shipped);

    let mut rows = Vec::new();
    if want("baseline") {
        rows.push(measure("baseline", &base, &inputs, steps));
    }
    let mut p = base.clone();
    p.soft = shipped.soft;
    if want("soft bounds alone") {
        rows.push(measure("soft bounds alone", &p, &inputs, steps));
    }
    let mut p = base.clone();
    p.solver = shipped.solver;
    p.solver.working_set = false;
    if want("solver settings alone") {
        rows.push(measure("solver settings alone", &p, &inputs, steps));
    }
    let mut p = base.clone();
    p.solver.working_set = true;
    if want("working set alone") {
        rows.push(measure("working set alone", &p, &inputs, steps));
    }
    if want("shipped") {
        rows.push(measure("shipped", &shipped, &inputs, steps));
    }
    let mut p = shipped.clone();
    p.solver.certify_prediction = false;
    if want("shipped, clarabel every step") {
        rows.push(measure("shipped, clarabel every step", &p, &inputs, steps));
    }

    let paper_base = baseline(&shipped.clone().at_samples_only());
    let paper_inputs = fig7_inputs(&cfg, &paper_base);
    if want("paper's QP, baseline") {
        rows.push(measure(
            "paper's QP, baseline",
            &paper_base,
            &paper_inputs,
            steps,
        ));
    }
    if want("paper's QP, shipped") {
        rows.push(measure(
            "paper's QP, shipped",
            &shipped.clone().at_samples_only(),
            &paper_inputs,
            steps,
        ));
    }

    let mut qp = QpBuilder::new(shipped.clone());
    if want("QP build") {
        let build = time_steps(steps, &inputs, |i| {
            qp.build(black_box(i));
            black_box(&qp);
        });
        rows.push(Row::timing("QP build", qp.n_constraints(), build));
    }
    if want("QP build + complete A") {
        let build = time_steps(steps, &inputs, |i| {
            qp.build(black_box(i));
            qp.fill_a();
            black_box(&qp);
        });
        rows.push(Row::timing(
            "QP build + complete A",
            qp.n_constraints(),
            build,
        ));
    }
    for preset in ["fast-20ms", "fast-10ms"] {
        let (ship, base) = (format!("{preset}, shipped"), format!("{preset}, baseline"));
        if !(want(&ship) | want(&base)) {
            continue;
        }
        let p = MpcParams::with_preset(&cfg, preset).unwrap();
        let inputs = fig7_inputs(&cfg, &p);
        if want(&ship) {
            rows.push(measure(&ship, &p, &inputs, steps));
        }
        if want(&base) {
            rows.push(measure(&base, &baseline(&p), &inputs, (steps / 4).max(1)));
        }
    }
    if let Some(v) = &variants {
        let known = known.borrow();
        for n in v {
            assert!(
                known.contains(n),
                "PORTER_BENCH_VARIANTS: no variant {n:?} (have: {})",
                known.join("; ")
            );
        }
    }
    assert!(!rows.is_empty(), "PORTER_BENCH_VARIANTS selected nothing");

    // Ratios against the baseline when it ran, else against the first row.
    let base_p50 = rows[0].stats.p50;
    println!(
        "MPC step over the fig7 inputs ({} for robot-80ms, Ts {} s); {} timed steps per variant",
        inputs.len(),
        shipped.ts,
        steps
    );
    println!(
        "{:<28} {:>5} {:>8} {:>8} {:>8} {:>8} {:>8} {:>9} {:>6} {:>7} {:>9} {:>9}",
        "variant",
        "rows",
        "p50 µs",
        "p90 µs",
        "p99 µs",
        "max µs",
        "mean µs",
        "base/p50",
        "iters",
        "rounds",
        "complete",
        "max dev"
    );
    for r in &rows {
        let s = &r.stats;
        println!(
            "{:<28} {:>5} {:>8.1} {:>8.1} {:>8.1} {:>8.1} {:>8.1} {:>8.1}x {:>6} {:>7} {:>9} {:>9}",
            r.name,
            r.rows,
            s.p50,
            s.p90,
            s.p99,
            s.max,
            s.mean,
            base_p50 / s.p50,
            if r.max_dev.is_some() {
                format!("{:.1}", r.iterations)
            } else {
                "-".into()
            },
            if r.max_dev.is_some() && (r.rounds_max > 0 || r.complete_steps == 0) {
                format!("{:.2}/{}", r.rounds_mean, r.rounds_max)
            } else {
                "-".into()
            },
            r.complete_steps,
            r.max_dev.map_or("-".into(), |d| format!("{d:.1e}")),
        );
    }
    let json: Vec<String> = rows
        .iter()
        .map(|r| {
            format!(
                "  {{\"name\": \"{}\", \"rows\": {}, \"p50_us\": {:.3}, \"p90_us\": {:.3}, \
                 \"p99_us\": {:.3}, \"max_us\": {:.3}, \"mean_us\": {:.3}, \"iterations\": {:.2}, \
                 \"rounds_mean\": {:.3}, \"rounds_max\": {}, \"complete_steps\": {}, \"max_dev\": {}}}",
                r.name,
                r.rows,
                r.stats.p50,
                r.stats.p90,
                r.stats.p99,
                r.stats.max,
                r.stats.mean,
                r.iterations,
                r.rounds_mean,
                r.rounds_max,
                r.complete_steps,
                r.max_dev.map_or("null".into(), |d| format!("{d:e}")),
            )
        })
        .collect();
    let path = match std::env::var_os("PORTER_BENCH_JSON") {
        Some(p) => PathBuf::from(p),
        None => std::env::var_os("CARGO_TARGET_DIR")
            .map_or_else(|| root.join("target"), PathBuf::from)
            .join("porter-bench/mpc_step.json"),
    };
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).unwrap();
    }
    std::fs::write(&path, format!("[\n{}\n]\n", json.join(",\n"))).unwrap();
    println!("wrote {}", path.display());
}
