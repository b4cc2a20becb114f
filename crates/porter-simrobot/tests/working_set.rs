//! The MPC's working-set path gives the complete QP's answer on every step of the paper's
//! runs and the whole robot's: each step's ΔU against clarabel's solve of the complete QP at
//! tolerances 1e-11 (1e-10 on a step where clarabel stalls at 1e-11), within 1e-6 of the
//! largest |ΔU| of the run, with the same status. The inputs are the ones each run handed its
//! MPC; a fresh MPC of the same design steps them in order (its working set carries over as in
//! the run), the reference solves each on its own. One run is recorded on the live rig
//! (tests/data): on it the working set must also never give up for the complete QP.

use porter_config::Config;
use porter_mpc::{Mpc, MpcInput, MpcParams, SolvePath};
use porter_simrobot::paper::{self, Scenario};

/// The working set must agree with the complete QP to this, relative to the run's largest
/// |ΔU| (issue 10).
const AGREEMENT: f64 = 1e-6;

fn config() -> Config {
    Config::shipped().unwrap()
}

fn tight(p: &MpcParams, tol: f64) -> MpcParams {
    p.clone().complete_qp_reference(tol)
}

struct Agreement {
    steps: usize,
    worst: f64,
    scale: f64,
    rounds_max: u32,
    complete: usize,
    stalled_reference: usize,
}

/// `robots`: the upper body (with the bag it planned with) of each input's step, or empty
/// (the configuration's, for every step).
fn agreement(
    name: &str,
    params: &MpcParams,
    inputs: &[MpcInput],
    robots: &[porter_config::Robot],
) -> Agreement {
    assert!(!inputs.is_empty(), "{name}: the run recorded no MPC input");
    assert!(
        params.solver.working_set,
        "{name}: the shipped design uses the working set"
    );
    let mut fast = Mpc::new(params.clone()).unwrap();
    let mut reference = Mpc::new(tight(params, 1e-11)).unwrap();
    let mut backup = Mpc::new(tight(params, 1e-10)).unwrap();
    let n_du = fast.qp().prediction().n_du();
    let mut a = Agreement {
        steps: 0,
        worst: 0.0,
        scale: 0.0,
        rounds_max: 0,
        complete: 0,
        stalled_reference: 0,
    };
    for (k, input) in inputs.iter().enumerate() {
        if let Some(r) = robots.get(k) {
            fast.set_robot(*r);
            reference.set_robot(*r);
            backup.set_robot(*r);
        }
        let f = fast.step(input);
        let mut r = reference.step(input);
        let b = backup.step(input);
        let mut plan = reference.plan();
        if !r.status.is_ok() {
            a.stalled_reference += 1;
            r = b;
            plan = backup.plan();
        }
        // An input the MPC refuses (no usable estimate: NaN) is refused by both alike.
        assert_eq!(
            f.status.is_ok(),
            r.status.is_ok(),
            "{name} step {k}: status {:?} vs the complete QP's {:?}",
            f.status,
            r.status
        );
        if !f.status.is_ok() {
            continue;
        }
        a.steps += 1;
        a.rounds_max = a.rounds_max.max(f.rounds);
        a.complete += usize::from(f.path != SolvePath::WorkingSet);
        for (x, y) in fast.plan()[..n_du].iter().zip(&plan[..n_du]) {
            a.worst = a.worst.max((x - y).abs());
            a.scale = a.scale.max(y.abs());
        }
    }
    a
}

const LIVE_RIG_RUN: &str = "live rig fig7 fast-20ms";

/// tests/vcan/run-tests' fig7 with the fast-20ms design (2026-12-23): the inputs of every
/// solved step, as the live MPC planned them.
const LIVE_RIG_FAST_20MS: &str = include_str!("data/live-rig-fig7-fast-20ms-mpc-inputs.csv");

/// The inputs and upper bodies of a recorded run (the CSV of tests/data: x[5], u_prev[2],
/// v_ref, ω_refc, then the body's m, j, h; `#` lines are comments).
fn recorded_inputs(cfg: &Config, csv: &str) -> (Vec<MpcInput>, Vec<porter_config::Robot>) {
    let mut inputs = Vec::new();
    let mut robots = Vec::new();
    for (n, line) in csv.lines().enumerate() {
        if line.starts_with('#') || line.trim().is_empty() {
            continue;
        }
        let v: Vec<f64> = line
            .split(',')
            .map(|f| {
                f.parse()
                    .unwrap_or_else(|e| panic!("line {}: {f:?}: {e}", n + 1))
            })
            .collect();
        assert_eq!(v.len(), 12, "line {}: {} fields", n + 1, v.len());
        inputs.push(MpcInput {
            x: [v[0], v[1], v[2], v[3], v[4]],
            u_prev: [v[5], v[6]],
            // Not recorded: fast-20ms models no yaw lag (yaw_time_constant = 0), which is
            // all ω_ref[k−2] is read for.
            omega_ref_prev2: v[6],
            v_ref: v[7],
            omega_refc: v[8],
        });
        robots.push(porter_config::Robot {
            m: v[9],
            j: v[10],
            h: v[11],
            ..cfg.robot
        });
    }
    (inputs, robots)
}

/// 1e-11 solves of the complete QP on every step take 12 min in a debug build and 1 min
/// optimised: tests/run-all runs this test with `--release`.
#[test]
#[cfg_attr(
    debug_assertions,
    ignore = "optimised only: tests/run-all runs it with cargo test --release"
)]
fn the_working_set_answers_as_the_complete_qp_on_every_step() {
    let base = config();
    let mut runs: Vec<(String, MpcParams, Vec<MpcInput>, Vec<porter_config::Robot>)> = Vec::new();
    // The ideal plant: the paper's MPC and each design.
    for preset in ["paper", "robot-80ms", "fast-20ms", "fast-10ms"] {
        let cfg = paper::with_preset(&base, preset).unwrap();
        for tr in paper::run_all(&cfg, &[Scenario::Fig7, Scenario::Fig8]).unwrap() {
            let name = format!("ideal {} {preset}", tr.scenario.name());
            runs.push((
                name,
                MpcParams::from_config(&cfg),
                tr.mpc_inputs,
                Vec::new(),
            ));
        }
    }
    let tr = paper::run(&base, Scenario::Printed, None).unwrap();
    runs.push((
        "ideal printed".into(),
        MpcParams::with_preset(&base, paper::PRINTED_PRESET).unwrap(),
        tr.mpc_inputs,
        Vec::new(),
    ));
    // The whole robot: the approach and the turn, every MPC step.
    for (preset, scenarios) in [
        (
            "robot-80ms",
            &[
                Scenario::Fig7,
                Scenario::Fig8,
                Scenario::Fig10,
                // The model rebuilt for the bag it plans with, step by step.
                Scenario::Baggage10kg,
            ][..],
        ),
        ("fast-20ms", &[Scenario::Fig7][..]),
        ("fast-10ms", &[Scenario::Fig7][..]),
    ] {
        let cfg = paper::with_preset(&base, preset).unwrap();
        for &sc in scenarios {
            let run = porter_simrobot::full::run(&cfg, sc).unwrap();
            let mut params = MpcParams::from_config(&cfg);
            if sc == Scenario::Fig10 {
                // The conventional generator's ω_ref: its shadow MPC, the paper's QP.
                params = params.at_samples_only();
            }
            runs.push((
                format!("whole robot {} {preset}", sc.name()),
                params,
                run.trajectory.mpc_inputs,
                if sc == Scenario::Fig10 {
                    // The shadow plans with the empty body.
                    Vec::new()
                } else {
                    run.mpc_robots
                },
            ));
        }
    }
    // The live rig's fig7 with fast-20ms, as its MPC planned it (a step there took the working
    // set 6 rounds, then the complete QP: 56 ms of the 20 ms period).
    let cfg = paper::with_preset(&base, "fast-20ms").unwrap();
    let (inputs, robots) = recorded_inputs(&cfg, LIVE_RIG_FAST_20MS);
    runs.push((
        LIVE_RIG_RUN.into(),
        MpcParams::from_config(&cfg),
        inputs,
        robots,
    ));
    println!(
        "{:<32} {:>5} {:>10} {:>8} {:>7} {:>9} {:>9}",
        "run", "steps", "max dev", "of |ΔU|", "rounds", "complete", "ref 1e-10"
    );
    let mut failed = Vec::new();
    for (name, params, inputs, robots) in &runs {
        let a = agreement(name, params, inputs, robots);
        let rel = a.worst / a.scale.max(f64::MIN_POSITIVE);
        println!(
            "{name:<32} {:>5} {:>10.2e} {:>8.2e} {:>7} {:>9} {:>9}",
            a.steps, a.worst, rel, a.rounds_max, a.complete, a.stalled_reference
        );
        assert!(a.steps > 20, "{name}: {} solved steps", a.steps);
        if rel > AGREEMENT {
            failed.push(format!("{name}: {rel:.2e}"));
        }
        // Giving up costs the complete QP: on the rig a step of 56 ms, late by two periods.
        if name == LIVE_RIG_RUN && a.complete > 0 {
            failed.push(format!(
                "{name}: {} steps gave the working set up for the complete QP",
                a.complete
            ));
        }
    }
    assert!(
        failed.is_empty(),
        "the working set differs from the complete QP by more than {AGREEMENT:e} of the \
         largest |ΔU|, or gave up on the recorded live run: {failed:?}"
    );
}
