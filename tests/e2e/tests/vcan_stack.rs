//! The whole robot through the real stack on vcan: the simulated robot (`porter-sim drives`,
//! full plant with sensor noise) → canio → estimator → (mpc, control) → canio → drives, each a
//! real process on a private iceoryx2 root, the scenario played and recorded by
//! `porter-sim scenario` (or `porter-sim up --scenario`). Judged by the plant's truth
//! (`porter/sim/truth`), not by the estimator.
//!
//! Run through `tests/vcan/run-tests` (the host's vcan or a throwaway VM). The standing and
//! start-order tests run with the suite's widened timeouts (`TEST_TIMEOUTS`) in the guest on
//! the host's clock, which stalls processes for up to ~180 ms. The quick turn is judged at the
//! spec with the shipped deadlines, on the instruction-count rig when there is no host vcan
//! (`write_spec_config`, `on_icount_rig`). In a guest the control rate is 250 Hz and the
//! plant's 500 Hz (`GUEST_RATES`, the reason is there); on a host with vcan the shipped
//! 500 Hz / 1 kHz.

use std::path::Path;
use std::time::Duration;

use porter_e2e::{
    Proc, ScratchRoot, Stack as Started, iface, keep_artifacts, logdir, poll_until,
    write_stack_config,
};
use porter_topics::{ACTUATOR_COMMAND, IpcNode, process};

/// Runs `porter-sim scenario NAME` against the root; returns its exit code and stdout+stderr.
fn play(root: &ScratchRoot, dir: &Path, cfg: &Path, scenario: &str, out: &Path) -> (i32, String) {
    let mut p = Proc::spawn_as(
        "scenario",
        "porter-sim",
        &[
            "--config",
            cfg.to_str().unwrap(),
            "scenario",
            scenario,
            "--out",
            out.to_str().unwrap(),
            "--ready-timeout",
            "60",
        ],
        root,
        dir,
    )
    .unwrap();
    let code = p.wait_exit(Duration::from_secs(180)).unwrap_or(-1);
    let log = p.log_text();
    (code, log)
}

/// Columns of a CSV by name.
fn csv(path: &Path) -> (Vec<String>, Vec<Vec<f64>>) {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let mut lines = text.lines();
    let header: Vec<String> = lines
        .next()
        .unwrap()
        .split(',')
        .map(str::to_owned)
        .collect();
    let rows = lines
        .map(|l| l.split(',').map(|x| x.parse::<f64>().unwrap()).collect())
        .collect();
    (header, rows)
}

fn col(h: &[String], name: &str) -> usize {
    h.iter()
        .position(|c| c == name)
        .unwrap_or_else(|| panic!("column {name}"))
}

/// iceoryx2 resources left under the root: nodes, files under the root, shm segments.
fn leftovers(root: &ScratchRoot) -> Vec<String> {
    porter_topics::leftover_resources(root.config()).unwrap()
}

#[test]
#[ignore = "needs vcan: run through tests/vcan/run-tests"]
fn the_robot_balances_standing_still_for_5_s_and_sigterm_leaves_nothing() {
    let root = ScratchRoot::new("stand");
    let dir = logdir("stand");
    let cfg = write_stack_config(&dir);
    // Started downstream first (watchdog, mpc, control, estimator, canio, then the robot):
    // every process waits for its inputs, so the order does not matter.
    let order = [5, 4, 3, 2, 1, 0];
    let mut st = Started::start(&root, &dir, &cfg, &order);
    let out = dir.join("out");
    let (code, log) = play(&root, &dir, &cfg, "stand", &out);
    keep_artifacts(&dir, "stand");
    assert_eq!(code, 0, "porter-sim scenario stand:\n{log}\n{}", st.logs());
    let latches = st.canio_latches_while_running();
    assert!(
        latches.is_empty(),
        "canio latched a quick stop while the stack stood:\n{}\n{}",
        latches.join("\n"),
        st.logs()
    );
    let (h, rows) = csv(&out.join("stand_whole.csv"));
    let (t, pitch, v, tipped) = (
        col(&h, "t"),
        col(&h, "pitch"),
        col(&h, "v"),
        col(&h, "tipped"),
    );
    let span = rows.last().unwrap()[t] - rows[0][t];
    let peak_pitch = rows.iter().map(|r| r[pitch].abs()).fold(0.0, f64::max);
    let peak_v = rows.iter().map(|r| r[v].abs()).fold(0.0, f64::max);
    println!(
        "stand: {:.2} s recorded ({} truth samples), peak |pitch| {peak_pitch:.4} rad, peak |v| {peak_v:.4} m/s",
        span,
        rows.len()
    );
    // 5 s of standing; a recorder stalled by the guest near the end may miss its last samples
    // (seen: 4.77 s recorded), which says nothing about the robot.
    assert!(span >= 4.5, "recorded {span} s");
    assert!(rows.iter().all(|r| r[tipped] == 0.0), "tipped over");
    // Standing still with sensor noise and IMU biases: the base stays within 0.05 rad (2.9°).
    assert!(peak_pitch < 0.05, "peak |pitch| {peak_pitch} rad");
    assert!(peak_v < 0.2, "peak |v| {peak_v} m/s");

    // SIGTERM in yet another order (the robot first, then canio, ...): each exits 0.
    let codes = st.stop_in(&[4, 3, 0, 5, 1, 2]);
    println!("stopped: {codes:?}");
    for (name, c) in &codes {
        assert_eq!(
            *c,
            Some(0),
            "{name} did not exit 0 on SIGTERM\n{}",
            st.logs()
        );
    }
    let left = leftovers(&root);
    assert!(left.is_empty(), "left behind: {left:#?}");
}

#[test]
#[ignore = "needs vcan: run through tests/vcan/run-tests"]
fn processes_started_in_a_shuffled_order_reach_enabled_commands() {
    let root = ScratchRoot::new("order");
    let dir = logdir("order");
    let cfg = write_stack_config(&dir);
    let order = [2, 0, 4, 1, 3, 5]; // estimator, sim, mpc, canio, control, watchdog
    let mut st = Started::start(&root, &dir, &cfg, &order);
    let node = IpcNode::open(process::STATUS, root.config()).unwrap();
    let sub = node.subscriber(ACTUATOR_COMMAND).unwrap();
    let enabled = poll_until(Duration::from_secs(60), || {
        let mut hit = None;
        sub.drain(|c| {
            if c.header.is_valid() && c.is_enabled() {
                hit = Some(*c);
            }
        })
        .unwrap();
        if hit.is_none() {
            std::thread::sleep(Duration::from_millis(20));
        }
        hit
    });
    assert!(
        enabled.is_some(),
        "no enabled actuator command within 60 s\n{}",
        st.logs()
    );
    let latches = st.canio_latches_while_running();
    assert!(
        latches.is_empty(),
        "canio latched a quick stop while the stack came up:\n{}\n{}",
        latches.join("\n"),
        st.logs()
    );
    drop(sub);
    drop(node);
    let codes = st.stop_in(&[5, 1, 3, 0, 4, 2]);
    for (name, c) in &codes {
        assert_eq!(
            *c,
            Some(0),
            "{name} did not exit 0 on SIGTERM\n{}",
            st.logs()
        );
    }
    let left = leftovers(&root);
    assert!(left.is_empty(), "left behind: {left:#?}");
}

/// How far θ may depart from the closed roll loop (6) driven by the recorded θ_ref [rad]. The
/// roll loop following (6) itself is asserted where time is simulated
/// (crates/porter-control/tests/roll.rs: within 3 % of a step).
const THETA_TRACK: f64 = 0.03;

/// The MPC's bound on |q_y| (the paper's 0.080 m, config mpc.bounds) [m].
const Q_Y_BOUND: f64 = 0.080;

struct Turn {
    /// The longest gap between actuator commands in the turn's first second [ms].
    command_gap_ms: f64,
    t50: Option<f64>,
    t90: Option<f64>,
    q_y_peak: f64,
    tau_peak: f64,
    theta_track_max: f64,
    tipped: bool,
    /// Safety states other than OK during the turn: "LEVEL (reason) from t to t".
    safety_in_turn: Vec<String>,
    /// The mean interval between MPC references in the turn's first second, over Ts.
    mpc_period_over_ts: f64,
    /// The MPC's step time in the turn: p50, p99, max [µs].
    mpc_step_us: (f64, f64, f64),
    /// The same scenario and configuration in simulated time (porter_simrobot::full: the same cores
    /// on the same plant, every process on time): its t90 [s].
    t90_in_process: Option<f64>,
    /// The MPC's Ts of the configuration [s].
    ts: f64,
    /// The bag as the estimator and the MPC saw it at the turn's start
    /// (porter_sim::live::PayloadAtTurn; null when the turn never started).
    payload_at_turn: serde_json::Value,
    stdout: String,
}

/// `porter-sim up --scenario NAME`: the launcher starts everything, plays, stops, checks.
/// `tag` names the run's directories.
fn up(scenario: &str, tag: &str) -> Turn {
    up_with(scenario, tag, None)
}

/// [`up`] with another MPC preset.
fn up_with(scenario: &str, tag: &str, preset: Option<&str>) -> Turn {
    let dir = logdir(tag);
    let cfg = porter_e2e::write_spec_config(&dir, preset);
    up_config(scenario, tag, &dir, &cfg)
}

/// [`up`] with the configuration file `cfg` (written into `dir`).
fn up_config(scenario: &str, tag: &str, dir: &Path, cfg: &Path) -> Turn {
    let root = ScratchRoot::new(tag);
    let dir = dir.to_owned();
    let out = dir.join("out");
    let mut p = Proc::spawn_as(
        "up",
        "porter-sim",
        &[
            "--config",
            cfg.to_str().unwrap(),
            "up",
            "--iface",
            &iface(),
            "--scenario",
            scenario,
            "--out",
            out.to_str().unwrap(),
        ],
        &root,
        &dir,
    )
    .unwrap();
    let code = p.wait_exit(Duration::from_secs(240)).unwrap_or(-1);
    let stdout = p.log_text();
    keep_artifacts(&dir, tag);
    let logs: String = ["sim", "canio", "estimator", "control", "mpc"]
        .iter()
        .map(|n| {
            let t = std::fs::read_to_string(out.join("logs").join(format!("{n}.log")))
                .unwrap_or_default();
            let tail: Vec<&str> = t.lines().rev().take(12).collect();
            format!(
                "--- {n} ---\n{}",
                tail.into_iter().rev().collect::<Vec<_>>().join("\n")
            )
        })
        .collect::<Vec<_>>()
        .join("\n");
    assert_eq!(
        code, 0,
        "porter-sim up --scenario {scenario}:\n{stdout}\n{logs}"
    );
    assert!(stdout.contains("no iceoryx2 resources left"), "{stdout}");
    let summary: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(out.join(format!("{scenario}_summary.json"))).unwrap(),
    )
    .unwrap();
    let s = &summary[0];
    let run: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(out.join(format!("{scenario}_run.json"))).unwrap(),
    )
    .unwrap();
    let (h, rows) = csv(&out.join(format!("{scenario}_fine.csv")));
    let (theta, theta_ref) = (col(&h, "theta"), col(&h, "theta_ref"));
    let (wh, whole) = csv(&out.join(format!("{scenario}_whole.csv")));
    let tipped = whole.iter().any(|r| r[col(&wh, "tipped")] != 0.0);
    // θ follows θ_ref as (6) does: the closed roll loop (6) driven by the recorded θ_ref
    // staircase, against the plant's θ.
    let c = porter_config::Config::load(cfg).unwrap();
    // After the live run, never beside it: the rig has one core.
    let sc = porter_simrobot::paper::Scenario::ALL
        .into_iter()
        .chain(porter_simrobot::paper::Scenario::BAGGAGE)
        .find(|s| s.name() == scenario)
        .expect("a paper scenario");
    let in_process = porter_simrobot::full::run(&c, sc)
        .unwrap_or_else(|e| panic!("{scenario} in simulated time: {e}"));
    let t90_in_process = porter_simrobot::paper::Summary::of(&c, &in_process.trajectory).t90;
    let pairs: Vec<(f64, f64, f64)> = rows
        .iter()
        .map(|r| (r[0], r[theta], r[theta_ref]))
        .collect();
    let worst = theta_track_max(&c, &pairs);
    Turn {
        command_gap_ms: run["max_command_gap_in_turn_ms"].as_f64().unwrap(),
        t50: s["t50"].as_f64(),
        t90: s["t90"].as_f64(),
        q_y_peak: s["q_y_nl_fine"]["peak_abs"].as_f64().unwrap(),
        tau_peak: s["tau_nl_fine"]["peak_abs"].as_f64().unwrap(),
        theta_track_max: worst,
        tipped,
        safety_in_turn: run["safety_in_turn"]
            .as_array()
            .unwrap()
            .iter()
            .map(|e| {
                format!(
                    "{} ({}) from {:+.2} s to {:+.2} s",
                    e["level"].as_str().unwrap(),
                    e["reason"].as_str().unwrap(),
                    e["first_t"].as_f64().unwrap(),
                    e["last_t"].as_f64().unwrap()
                )
            })
            .collect(),
        mpc_period_over_ts: run["mpc_period_in_turn_ms"]["mean"].as_f64().unwrap()
            / (c.mpc.ts() * 1e3),
        mpc_step_us: (
            run["mpc_step_in_turn"]["p50_us"].as_f64().unwrap(),
            run["mpc_step_in_turn"]["p99_us"].as_f64().unwrap(),
            run["mpc_step_in_turn"]["max_us"].as_f64().unwrap(),
        ),
        t90_in_process,
        ts: c.mpc.ts(),
        payload_at_turn: run["payload_at_turn"].clone(),
        stdout,
    }
}

/// The largest |θ − θ of (6)|: the closed roll loop (6) driven by the recorded θ_ref staircase,
/// from the first θ, against the plant's θ; `rows` are (t, θ, θ_ref) on a uniform grid [rad].
fn theta_track_max(c: &porter_config::Config, rows: &[(f64, f64, f64)]) -> f64 {
    let dt = rows[1].0 - rows[0].0;
    let model = porter_model::RollLoopModel::new(&c.roll_loop).discretize(dt);
    let mut x = nalgebra::Vector3::new(0.0, 0.0, rows[0].1);
    let mut worst: f64 = 0.0;
    for &(_, theta, theta_ref) in rows {
        worst = worst.max((theta - x[2]).abs());
        x = model.step(&x, theta_ref);
    }
    worst
}

/// [`THETA_TRACK`] tells a working roll loop from a broken one: fig7 on the whole robot in
/// simulated time (the same cores, every process on time) stays well inside it, and the same
/// run with θ one MPC sample late (a reference applied a Ts late) or the roll loop a quarter
/// slower falls outside. Runs on the host.
#[test]
fn theta_track_passes_the_working_roll_loop_and_fails_a_late_or_slow_one() {
    let c = porter_config::Config::load(&porter_e2e::config_path()).unwrap();
    let run = porter_simrobot::full::run(&c, porter_simrobot::paper::Scenario::Fig7).unwrap();
    let rows: Vec<(f64, f64, f64)> = run
        .trajectory
        .fine
        .iter()
        .map(|r| (r.t, r.theta, r.theta_ref))
        .collect();
    let working = theta_track_max(&c, &rows);
    let dt = rows[1].0 - rows[0].0;
    let lag = (c.mpc.ts() / dt).round() as usize;
    let late: Vec<(f64, f64, f64)> = (0..rows.len())
        .map(|i| (rows[i].0, rows[i.saturating_sub(lag)].1, rows[i].2))
        .collect();
    let late = theta_track_max(&c, &late);
    // The roll loop 25 % slower: its natural frequency scaled by 0.75, the same θ.
    let mut slow = c.clone();
    slow.roll_loop.omega_r *= 0.75;
    let slow = theta_track_max(&slow, &rows);
    println!(
        "max |θ − θ of (6)|: working {working:.4} rad, θ one Ts late {late:.4} rad, (6) 25 % slower {slow:.4} rad (bound {THETA_TRACK} rad)"
    );
    assert!(working < THETA_TRACK / 3.0, "working: {working}");
    assert!(late > THETA_TRACK, "late: {late}");
    assert!(slow > THETA_TRACK, "slow: {slow}");
}

/// The rig a live test runs on, for its output.
fn rig_name() -> &'static str {
    if porter_e2e::on_icount_rig() {
        "qemu's instruction-count guest (1 GIPS, one core)"
    } else if porter_e2e::in_guest() {
        "the emulated guest on the host's clock (its stalls are the host's: the spec may not hold)"
    } else {
        "the host"
    }
}

/// Prints a live turn's figures.
fn report(name: &str, m: &Turn) {
    println!("{}", m.stdout);
    println!(
        "{name} live: t50 {:?} s, t90 {:?} s (in simulated time {:?} s, Ts {} s), peak |q_y| (3) {:.4} m (bound {Q_Y_BOUND}, margin {:+.4} m), peak |τ| {:.2} N·m, max |θ − θ of (6)| {:.4} rad (bound {THETA_TRACK}), tipped {}, longest command gap in the turn {:.1} ms, MPC period {:.2} Ts, MPC step {:.0} / {:.0} / {:.0} µs (p50 / p99 / max), safety in the turn: {}",
        m.t50,
        m.t90,
        m.t90_in_process,
        m.ts,
        m.q_y_peak,
        Q_Y_BOUND - m.q_y_peak,
        m.tau_peak,
        m.theta_track_max,
        m.tipped,
        m.command_gap_ms,
        m.mpc_period_over_ts,
        m.mpc_step_us.0,
        m.mpc_step_us.1,
        m.mpc_step_us.2,
        if m.safety_in_turn.is_empty() {
            "OK throughout".to_owned()
        } else {
            m.safety_in_turn.join(", ")
        }
    );
}

/// The live fig7 judged at the spec: the shipped deadlines and real-time scheduling
/// ([`porter_e2e::write_spec_config`]), one run each, no repeat. tests/vcan/run-tests runs it
/// on the instruction-count rig ([`porter_e2e::on_icount_rig`]), where the host's load cannot
/// stall the stack: a late process there is the product's fault.
#[test]
#[ignore = "needs vcan: run through tests/vcan/run-tests"]
fn fig7_quick_turn_through_the_live_stack_and_conventional_5_exceeds_the_bound() {
    println!("rig: {}", rig_name());
    let mpc = up("fig7", "fig7");
    report("fig7 (MPC)", &mpc);
    let conventional = up("fig10", "fig10");
    report("fig10 (conventional (5))", &conventional);
    assert_turn_at_spec("fig7", &mpc);
    assert!(
        conventional.q_y_peak > Q_Y_BOUND,
        "conventional (5): peak |q_y| {} m within the bound",
        conventional.q_y_peak
    );
}

/// The paper's first future work through the real stack: fig7 at Ts = 20 ms (the fast-20ms
/// preset, issue 10), judged as [`fig7_quick_turn_through_the_live_stack_and_conventional_5_exceeds_the_bound`].
/// An expected failure on the instruction-count rig (tests/vcan/run-tests lists it with its
/// reason): there the working set gives up at the turn's first steps and the complete QP takes
/// up to ~60 ms of the 1-GIPS core (Ts 20 ms): the references go stale, DEGRADED for ~0.5 s of
/// the turn, and t90 is late. (With the simulated robot at the normal scheduler the MPC's
/// SCHED_FIFO 50 also starved the plant: its IMU PDOs stopped, imu-lost, a tip-over.)
#[test]
#[ignore = "needs vcan: run through tests/vcan/run-tests"]
fn fig7_fast_20ms_through_the_live_stack() {
    println!("rig: {}", rig_name());
    let fast = up_with("fig7", "fig7-fast-20ms", Some("fast-20ms"));
    report("fig7 (MPC, fast-20ms)", &fast);
    assert_turn_at_spec("fig7 fast-20ms", &fast);
}

/// Issue 12 through the real stack: fig7 carrying a 10 kg bag (`plant.payload.mass`, in the
/// basket from power-on), the shipped adaptive design. The robot stands ready, the estimator
/// forgets what it knew, the MPC wiggles θ_ref while the estimate is not confident (standing
/// and in the approach), then plans the turn with the estimate. Judged as the live fig7
/// ([`assert_turn_at_spec`], against the same configuration in simulated time), and the
/// estimate at the turn within 0.5 kg of the bag with the MPC planning with it. (The bag put
/// in while standing is the in-process baggage scenarios' event, crates/porter-sim/tests/
/// baggage.rs: the simulated drives take the bag from the configuration only.)
#[test]
#[ignore = "needs vcan: run through tests/vcan/run-tests"]
fn fig7_carrying_a_10kg_bag_through_the_live_stack() {
    println!("rig: {}", rig_name());
    let tag = "fig7-bag-10kg";
    let dir = logdir(tag);
    let cfg = porter_e2e::write_spec_config_with(
        &dir,
        None,
        &[("mass", "10.0")],
        "plant.payload: a 10 kg bag in the basket (issue 12)",
    );
    let c = porter_config::Config::load(&cfg).unwrap();
    assert_eq!(
        c.plant.payload.mass, 10.0,
        "the key set is [plant.payload] mass"
    );
    let bag = up_config("fig7", tag, &dir, &cfg);
    report("fig7 carrying 10 kg (MPC, adaptive)", &bag);
    assert_bag_identified_and_planned(&bag, 10.0);
    assert_turn_at_spec("fig7 carrying 10 kg", &bag);
}

/// Issue 12's live baggage scenario: `porter-sim up --scenario baggage-10kg` with the shipped
/// configuration (an empty basket at power-on). The player puts a 10 kg bag in 0.2 s after the
/// stack is ready (`porter/sim/payload` to the simulated drives), the robot stands 3 s (the
/// estimator forgets what it knew, the MPC wiggles θ_ref until the estimate is confident), then
/// fig7's approach and turn. Judged as the live fig7 against the same scenario in simulated
/// time, and the estimate at the turn within 0.5 kg of the bag, the MPC planning with it.
#[test]
#[ignore = "needs vcan: run through tests/vcan/run-tests"]
fn baggage_10kg_put_in_while_standing_through_the_live_stack() {
    println!("rig: {}", rig_name());
    let bag = up("baggage-10kg", "baggage-10kg");
    report("baggage-10kg (MPC, adaptive)", &bag);
    assert_bag_identified_and_planned(&bag, 10.0);
    assert_turn_at_spec("baggage-10kg", &bag);
}

/// Issue 12 at the turn's start: the plant carried `mass` [kg], the estimator was confident of
/// it within 0.5 kg (the in-process spec), and the MPC planned with the estimate.
fn assert_bag_identified_and_planned(m: &Turn, mass: f64) {
    let p = &m.payload_at_turn;
    println!("payload at the turn: {p}");
    assert_eq!(p["bag"].as_f64(), Some(mass), "the bag in the plant: {p}");
    let estimate = p["estimate"].as_f64().unwrap_or(f64::NAN);
    assert!(
        (estimate - mass).abs() <= 0.5,
        "the estimate at the turn {estimate} kg against the bag's {mass} kg: {p}"
    );
    assert_eq!(p["confident"].as_bool(), Some(true), "{p}");
    assert_eq!(p["plan"].as_str(), Some("estimate"), "{p}");
}

/// The spec of a live MPC turn: no tip-over, safety OK throughout the turn, t90 at most one
/// sample after the same run in simulated time, the true |q_y| within the MPC's bound, θ
/// within [`THETA_TRACK`] of (6) driven by the recorded θ_ref.
fn assert_turn_at_spec(name: &str, m: &Turn) {
    assert!(
        !m.tipped,
        "{name}: tipped over (peak |q_y| {:.4} m, MPC step p99 {:.0} µs, safety in the turn: {:?})",
        m.q_y_peak, m.mpc_step_us.1, m.safety_in_turn
    );
    assert!(
        m.safety_in_turn.is_empty(),
        "{name}: safety in the turn: {:?}",
        m.safety_in_turn
    );
    let t90_in_process = m
        .t90_in_process
        .unwrap_or_else(|| panic!("{name}: ω never reached 90 % in simulated time"));
    // t90 is a sample time (the grid of Ts): compared in samples.
    let late_samples = m.t90.map(|t| ((t - t90_in_process) / m.ts).round() as i64);
    assert!(
        late_samples.is_some_and(|k| k <= 1),
        "{name}: t90 {:?} s, in simulated time {t90_in_process} s: {late_samples:?} samples of Ts {} s later (at most 1)",
        m.t90,
        m.ts
    );
    assert!(
        m.q_y_peak <= Q_Y_BOUND,
        "{name}: peak |q_y| {} m > {Q_Y_BOUND} m",
        m.q_y_peak
    );
    assert!(
        m.theta_track_max < THETA_TRACK,
        "{name}: θ vs (6): {} rad, bound {THETA_TRACK} rad",
        m.theta_track_max
    );
}
