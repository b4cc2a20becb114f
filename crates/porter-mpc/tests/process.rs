//! The reference generator as a process: its core ([`ReferenceGenerator`]) against a direct
//! `Mpc::step` rollout of the fig7 scenario, its reactions to stale and invalid inputs, the
//! conventional generator (5) by hand; then the real `porter-mpc` binary under a scratch
//! iceoryx2 root: one reference per Ts, the same values as the core for the same inputs, the
//! generator code of both flags, SIGTERM → exit 0.

mod common;

use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use nalgebra::Vector3;
use porter_config::Config;
use porter_model::{DiscreteRollLoop, RollLoopModel};
use porter_mpc::node::{MpcEvent, ReferenceGenerator};
use porter_mpc::{Mpc, MpcInput, MpcParams};
use porter_topics::testing::sigterm_and_wait;
use porter_topics::{
    FallbackKind, Generator, IpcNode, MOTION_COMMAND, MPC_REFERENCE, MotionCommand, MpcReference,
    STATE_ESTIMATE, ScratchRoot, SolverStatus, StateEstimate, estimate_valid, process,
};

const BIN: &str = env!("CARGO_BIN_EXE_porter-mpc");
const CONFIG: &str = porter_config::SHIPPED_CONFIG;
const MS: u64 = 1_000_000;
/// The rollouts start at t = 1 s on the monotonic clock (any time works; not 0).
const T0: u64 = 1_000 * MS;

fn estimate(seq: u64, stamp_ns: u64, theta_ddot: f64, theta_dot: f64, theta: f64) -> StateEstimate {
    let mut e = StateEstimate {
        theta_ddot,
        theta_dot,
        theta,
        validity: estimate_valid::REQUIRED,
        ..StateEstimate::default()
    };
    e.header.seq = seq;
    e.header.stamp_ns = stamp_ns;
    e.header.set_valid(true);
    e
}

fn motion(v_ref: f64, omega_refc: f64) -> MotionCommand {
    let mut m = MotionCommand {
        v_ref,
        omega_refc,
        ..MotionCommand::default()
    };
    m.header.set_valid(true);
    m
}

/// The shipped configuration planning with the empty upper body (`payload.design =
/// "nominal"`, the paper's MPC): these tests compare the node's mechanics with a direct rollout
/// of the same model (the bag it plans with: crates/porter-mpc/src/payload.rs).
fn nominal() -> Config {
    let mut c = common::config();
    c.payload.design = porter_config::PayloadDesign::Nominal;
    c
}

fn close(a: f64, b: f64, tol: f64) -> bool {
    (a.is_nan() && b.is_nan()) || (a - b).abs() <= tol
}

/// fig7 on the ideal plant (crates/porter-simrobot/src/paper.rs): the closed roll loop (6) on the
/// 1 ms grid, θ_ref held between samples. Estimates carry the plant's θ̈, θ̇, θ at k·Ts.
/// (6) from rest on a 1 ms grid for `until_ms`, θ_ref a staircase: `steps` holds (from ms,
/// θ_ref) in order, 0 before the first.
fn roll_from_rest(
    fine: &DiscreteRollLoop,
    steps: &[(usize, f64)],
    until_ms: usize,
) -> Vector3<f64> {
    let mut x = Vector3::<f64>::zeros();
    for i in 0..until_ms {
        let th = steps.iter().rev().find(|s| s.0 <= i).map_or(0.0, |s| s.1);
        x = fine.step(&x, th);
    }
    x
}

#[test]
fn fig7_references_equal_a_direct_mpc_rollout() {
    let cfg = nominal();
    let (v, w_c) = (cfg.scenario.v_ref, cfg.scenario.omega_refc_fig7);
    let ts_ns = (cfg.mpc.ts() * 1e9).round() as u64;
    let roll = RollLoopModel::new(&cfg.roll_loop).discretize(cfg.scenario.plant_dt);
    let per_sample = cfg.plant_steps_per_sample();
    // As paper.rs: the last sample k with k·Ts ≤ duration (k = 37, t = 2.96 s).
    let n = (cfg.scenario.duration / cfg.scenario.plant_dt).round() as usize / per_sample;

    // The node, driving its own plant.
    let mut node = ReferenceGenerator::new(&cfg, Generator::Mpc).unwrap();
    let mut x_node = Vector3::zeros();
    // The direct rollout, exactly as paper.rs builds the input.
    let mut mpc = Mpc::new(MpcParams::from_config(&cfg)).unwrap();
    let mut x_direct = Vector3::<f64>::zeros();
    let (mut u_prev, mut thdd_prev) = ((0.0, 0.0), 0.0);
    let mut omega_ref_prev2 = 0.0;

    let (mut max_dev, mut peak_q_y, mut max_theta) = (0.0f64, 0.0f64, 0.0f64);
    let mut last = MpcReference::default();
    for k in 0..=n {
        let t = T0 + k as u64 * ts_ns;
        node.on_estimate(&estimate(k as u64 + 1, t, x_node[0], x_node[1], x_node[2]));
        node.on_motion(t, &motion(v, w_c));
        let r = node.step(t);

        let out = mpc.step(&MpcInput {
            x: [x_direct[0], x_direct[1], x_direct[2], thdd_prev, u_prev.1],
            u_prev: [u_prev.0, u_prev.1],
            omega_ref_prev2,
            v_ref: v,
            omega_refc: w_c,
        });
        thdd_prev = x_direct[0];
        omega_ref_prev2 = u_prev.1;
        u_prev = (out.theta_ref, out.omega_ref);

        for (a, b) in [
            (r.theta_ref, out.theta_ref),
            (r.omega_ref, out.omega_ref),
            (r.q_y_peak, out.predicted_peak_q_y),
            (r.tau_peak, out.predicted_peak_tau),
        ] {
            max_dev = max_dev.max((a - b).abs());
        }
        assert!(r.header.is_valid());
        assert_eq!(r.iterations, out.iterations, "k = {k}");
        assert_eq!(r.status(), Some(SolverStatus::Solved), "k = {k}");
        assert_eq!(r.fallback(), Some(FallbackKind::None));
        assert_eq!(r.generator(), Some(Generator::Mpc));
        assert_eq!(r.estimate_seq, k as u64 + 1);
        assert_eq!(r.omega_refc, w_c);
        assert_eq!(r.step_time_ns, 0, "the shell's to fill");
        peak_q_y = peak_q_y.max(r.q_y_peak);
        max_theta = max_theta.max(r.theta_ref.abs());
        last = r;

        for _ in 0..per_sample {
            x_node = roll.step(&x_node, r.theta_ref);
            x_direct = roll.step(&x_direct, out.theta_ref);
        }
    }
    println!(
        "fig7: {} samples, max |node − direct| = {max_dev:e}, last θ_ref = {:.6} rad, ω_ref = {:.6} rad/s, \
         max predicted |q_y| = {peak_q_y:.6} m, max |θ_ref| = {max_theta:.6} rad",
        n + 1,
        last.theta_ref,
        last.omega_ref
    );
    // The node plans from its own model of (6) stepped once per Ts; the plant here steps 80 ×
    // 1 ms: the same exact ZOH up to rounding (the estimates stay within resync_theta).
    assert!(max_dev <= 1e-9, "{max_dev:e}");
    assert_eq!(node.resyncs(), 1, "synchronised once, at the start");
    assert_eq!(n, 37);
    // fig7's end state: ω_ref = 1.75599 rad/s, within 0.6 % of ω_refc = 1.766 rad/s (θ_ref sits
    // on its bound −0.24 rad, where (5) would ask for −0.351), and the predicted ZMP respected
    // q_y_max = 0.08 m throughout.
    assert!(
        (last.omega_ref - 1.755_987).abs() < 1e-5,
        "{}",
        last.omega_ref
    );
    assert!((last.theta_ref + 0.24).abs() < 1e-6, "{}", last.theta_ref);
    assert!(last.theta_ref < -0.1 && max_theta <= 0.24 + 1e-9);
    assert!(peak_q_y <= 0.08 + 1e-6, "{peak_q_y}");
}

/// The MPC plans from its model of (6) and re-synchronises to the estimate only when θ departs
/// from it by more than mpc.resync_theta: a measured θ̈ full of noise does not reach the plan,
/// a real departure does.
#[test]
fn the_model_state_resynchronises_beyond_resync_theta() {
    let cfg = common::config();
    assert_eq!(cfg.mpc.resync_theta, 0.02);
    let ts_ns = (cfg.mpc.ts() * 1e9).round() as u64;
    let mut node = ReferenceGenerator::new(&cfg, Generator::Mpc).unwrap();
    let mut plain = ReferenceGenerator::new(&cfg, Generator::Mpc).unwrap();
    // At rest, straight: the same references whatever noisy θ̈ the estimate carries.
    for k in 0..5u64 {
        let t = T0 + k * ts_ns;
        let noisy = if k % 2 == 0 { 3.0 } else { -3.0 };
        node.on_motion(t, &motion(1.0, 0.0));
        plain.on_motion(t, &motion(1.0, 0.0));
        node.on_estimate(&estimate(
            k + 1,
            t,
            if k == 0 { 0.0 } else { noisy },
            0.0,
            0.001,
        ));
        plain.on_estimate(&estimate(k + 1, t, 0.0, 0.0, 0.001));
        let (a, b) = (node.step(t), plain.step(t));
        assert!((a.theta_ref - b.theta_ref).abs() < 1e-12, "k = {k}");
    }
    assert_eq!(node.resyncs(), 1);
    // θ 0.05 rad off the model: re-synchronised, and the plan answers it.
    let t = T0 + 5 * ts_ns;
    node.on_motion(t, &motion(1.0, 0.0));
    node.on_estimate(&estimate(6, t, 0.0, 0.0, 0.05));
    let r = node.step(t);
    assert_eq!(node.resyncs(), 2);
    assert!(
        r.theta_ref > 0.01,
        "pulls θ back toward upright from 0.05: θ_ref {}",
        r.theta_ref
    );
}

/// A few solved steps into the fig7 turn, then the estimate stops: InvalidInput, the library's
/// shifted plan for Nu − 1 = 4 steps, then hold; identical to the library fed a NaN state.
#[test]
fn stale_or_invalid_estimate_is_invalid_input_with_the_library_fallback() {
    let cfg = nominal();
    let (v, w_c) = (cfg.scenario.v_ref, cfg.scenario.omega_refc_fig7);
    let mut node = ReferenceGenerator::new(&cfg, Generator::Mpc).unwrap();
    // mpc.estimate_max_age = 20 ms; MOTION_COMMAND: 5 periods at 20 Hz.
    assert_eq!(node.estimate_stale_after_ns(), 20 * MS);
    assert_eq!(node.motion_stale_after_ns(), 250 * MS);
    assert_eq!(node.period_ns(), 80 * MS);
    let mut mpc = Mpc::new(MpcParams::from_config(&cfg)).unwrap();

    // Step 0 at rest, fresh: solved. Exactly at the deadline (age = 20 ms) still fresh.
    node.on_estimate(&estimate(1, T0, 0.0, 0.0, 0.0));
    node.on_motion(T0, &motion(v, w_c));
    let r0 = node.step(T0 + 20 * MS);
    let d0 = mpc.step(&MpcInput::at_rest(v, w_c));
    assert_eq!(r0.status(), Some(SolverStatus::Solved));
    assert_eq!((r0.theta_ref, r0.omega_ref), (d0.theta_ref, d0.omega_ref));
    assert_eq!(
        node.pop_event(),
        None,
        "on the QP from the start: no change"
    );
    assert!(d0.omega_ref > 0.1, "the turn has started: {}", d0.omega_ref);

    // Steps 1 … 6: the same estimate, now older than 20 ms (1 ns over at step 1).
    let mut u = [d0.theta_ref, d0.omega_ref];
    let expected = [
        FallbackKind::PreviousPlan,
        FallbackKind::PreviousPlan,
        FallbackKind::PreviousPlan,
        FallbackKind::PreviousPlan,
        FallbackKind::Hold,
        FallbackKind::Hold,
    ];
    for (j, kind) in expected.iter().enumerate() {
        let now = if j == 0 {
            T0 + 20 * MS + 1
        } else {
            T0 + (j as u64 + 1) * 80 * MS
        };
        node.on_motion(now, &motion(v, w_c));
        let r = node.step(now);
        let d = mpc.step(&MpcInput {
            x: [f64::NAN; 5],
            u_prev: u,
            omega_ref_prev2: u[1],
            v_ref: v,
            omega_refc: w_c,
        });
        println!(
            "stale step {}: θ_ref = {:.6} ω_ref = {:.6} fallback = {}",
            j + 1,
            r.theta_ref,
            r.omega_ref,
            r.fallback().unwrap()
        );
        assert_eq!(r.status(), Some(SolverStatus::InvalidInput));
        assert_eq!(r.fallback(), Some(*kind), "step {}", j + 1);
        assert_eq!((r.theta_ref, r.omega_ref), (d.theta_ref, d.omega_ref));
        assert_eq!(r.iterations, 0);
        assert_eq!(r.estimate_seq, 0, "no estimate used");
        assert!(
            r.predicted == 0 && r.q_y_peak == 0.0 && r.tau_peak == 0.0,
            "nothing predicted, and no NaN published"
        );
        assert!(r.theta_ref.is_finite() && r.omega_ref.is_finite());
        assert!(r.header.is_valid(), "a fallback is a usable reference");
        // The core reports each change of fallback once (what the shell logs).
        let before = if j == 0 {
            FallbackKind::None
        } else {
            expected[j - 1]
        };
        let event = node.pop_event();
        if *kind == before {
            assert_eq!(event, None, "step {}", j + 1);
        } else {
            assert_eq!(
                event,
                Some(MpcEvent::FallbackChanged {
                    from: before,
                    to: *kind,
                    status: SolverStatus::InvalidInput,
                }),
                "step {}",
                j + 1
            );
        }
        u = [d.theta_ref, d.omega_ref];
    }
    // Holding: the last two steps repeat the same u.
    assert_eq!(node.u_prev(), u);

    // A fresh but not-valid estimate is refused the same way.
    let now = T0 + 800 * MS;
    let mut bad = estimate(9, now, 0.0, 0.0, 0.0);
    bad.header.set_valid(false);
    node.on_estimate(&bad);
    node.on_motion(now, &motion(v, w_c));
    let r = node.step(now);
    assert_eq!(r.status(), Some(SolverStatus::InvalidInput));
    assert_eq!(r.fallback(), Some(FallbackKind::Hold));
    assert_eq!((r.theta_ref, r.omega_ref), (u[0], u[1]));

    // A fresh valid one: solving again, from the held u.
    node.on_estimate(&estimate(10, now, 0.0, 0.0, 0.0));
    let r = node.step(now);
    assert_eq!(r.status(), Some(SolverStatus::Solved));
    assert_eq!(r.estimate_seq, 10);
    assert_eq!(
        node.pop_event(),
        Some(MpcEvent::FallbackChanged {
            from: FallbackKind::Hold,
            to: FallbackKind::None,
            status: SolverStatus::Solved,
        }),
        "back on the QP's solution"
    );
}

/// The motion command stops: ω_refc = 0 once it is older than 250 ms; v_ref is held.
#[test]
fn stale_motion_command_means_omega_refc_zero_and_v_ref_held() {
    let cfg = nominal();
    // Conventional (5) shows v_ref directly: θ_ref = −v ω_ref / (h/(h+r) g + h ω_ref²).
    let five = |v: f64, w: f64| -v * w / (0.31 / 0.41 * 9.81 + 0.31 * w * w);
    let mut conv = ReferenceGenerator::new(&cfg, Generator::Conventional).unwrap();
    conv.on_motion(T0, &motion(1.0, 0.5));
    let r = conv.step(T0 + 250 * MS); // age 250 ms: still fresh
    assert_eq!(r.omega_refc, 0.5);
    assert!(r.omega_ref > 0.0 && r.omega_ref <= 0.5, "{}", r.omega_ref);
    assert!((r.theta_ref - five(1.0, r.omega_ref)).abs() < 1e-12);
    let r = conv.step(T0 + 250 * MS + 1);
    assert_eq!(r.omega_refc, 0.0);
    assert!(
        (r.theta_ref - five(1.0, r.omega_ref)).abs() < 1e-12,
        "v_ref 1.0 held"
    );

    // With the MPC: ω_refc 0 answered, and v_ref held at 1.667 (not 0): the first step from
    // rest with a stale command equals the library at (v_ref 1.667, ω_refc 0).
    let (v, w_c) = (cfg.scenario.v_ref, cfg.scenario.omega_refc_fig7);
    let mut node = ReferenceGenerator::new(&cfg, Generator::Mpc).unwrap();
    node.on_motion(T0, &motion(v, w_c));
    let t = T0 + 300 * MS;
    node.on_estimate(&estimate(1, t, 0.3, 0.2, -0.1));
    let r = node.step(t);
    let mut mpc = Mpc::new(MpcParams::from_config(&cfg)).unwrap();
    let d = mpc.step(&MpcInput {
        x: [0.3, 0.2, -0.1, 0.0, 0.0],
        u_prev: [0.0, 0.0],
        omega_ref_prev2: 0.0,
        v_ref: v,
        omega_refc: 0.0,
    });
    assert_eq!(r.omega_refc, 0.0);
    assert_eq!(r.status(), Some(SolverStatus::Solved));
    assert_eq!((r.theta_ref, r.omega_ref), (d.theta_ref, d.omega_ref));
    // …and not the one at v_ref = 0 (c3 and c6 differ).
    let mut mpc0 = Mpc::new(MpcParams::from_config(&cfg)).unwrap();
    let d0 = mpc0.step(&MpcInput {
        x: [0.3, 0.2, -0.1, 0.0, 0.0],
        u_prev: [0.0, 0.0],
        omega_ref_prev2: 0.0,
        v_ref: 0.0,
        omega_refc: 0.0,
    });
    assert!((d0.theta_ref - r.theta_ref).abs() > 1e-9);

    // An invalid or non-finite command does not refresh.
    let mut bad = motion(v, 1.0);
    bad.header.set_valid(false);
    node.on_motion(t, &bad);
    node.on_motion(t, &motion(f64::NAN, 1.0));
    node.on_estimate(&estimate(2, t, 0.3, 0.2, -0.1));
    assert_eq!(node.step(t).omega_refc, 0.0);
}

/// Fig. 10: (5) for the ω_ref of fig7. The conventional generator needs no estimate: its
/// shadow MPC plans on the ideal roll loop (6), so its ω_ref equals a direct fig7 rollout on the
/// ideal plant, and θ_ref is (5) of that ω_ref.
#[test]
fn conventional_generator_is_5_on_fig7s_omega_ref() {
    let cfg = common::config();
    let (v, w_c) = (cfg.scenario.v_ref, cfg.scenario.omega_refc_fig7);
    let ts_ns = (cfg.mpc.ts() * 1e9).round() as u64;
    let roll = RollLoopModel::new(&cfg.roll_loop).discretize(cfg.scenario.plant_dt);
    let per_sample = cfg.plant_steps_per_sample();
    let mut conv = ReferenceGenerator::new(&cfg, Generator::Conventional).unwrap();
    // The paper's MPC: constraints at the samples, at the bounds themselves.
    let mut params = MpcParams::from_config(&cfg);
    params.constraint_substeps = 1;
    params.q_y_margin = 0.0;
    let mut mpc = Mpc::new(params).unwrap();
    let mut x = Vector3::<f64>::zeros();
    let (mut u_prev, mut thdd_prev) = ((0.0, 0.0), 0.0);
    let mut omega_ref_prev2 = 0.0;
    let (mut max_dev_w, mut max_dev_theta) = (0.0f64, 0.0f64);
    let mut last = MpcReference::default();
    for k in 0..=37u64 {
        let t = T0 + k * ts_ns;
        conv.on_motion(t, &motion(v, w_c));
        let r = conv.step(t);
        let out = mpc.step(&MpcInput {
            x: [x[0], x[1], x[2], thdd_prev, u_prev.1],
            u_prev: [u_prev.0, u_prev.1],
            omega_ref_prev2,
            v_ref: v,
            omega_refc: w_c,
        });
        thdd_prev = x[0];
        omega_ref_prev2 = u_prev.1;
        u_prev = (out.theta_ref, out.omega_ref);
        for _ in 0..per_sample {
            x = roll.step(&x, out.theta_ref);
        }
        let h = cfg.robot.h;
        let five = -v * out.omega_ref
            / (h / (h + cfg.robot.r) * cfg.robot.g + h * out.omega_ref * out.omega_ref);
        max_dev_w = max_dev_w.max((r.omega_ref - out.omega_ref).abs());
        max_dev_theta = max_dev_theta.max((r.theta_ref - five).abs());
        assert_eq!(r.generator(), Some(Generator::Conventional));
        assert_eq!(r.status(), Some(SolverStatus::Solved), "k = {k}");
        assert_eq!(r.fallback(), Some(FallbackKind::None));
        assert_eq!(r.estimate_seq, 0, "no estimate used");
        assert!(r.predicted == 0 && r.q_y_peak == 0.0 && r.tau_peak == 0.0);
        assert!(r.header.is_valid());
        last = r;
    }
    println!(
        "conventional: max |ω_ref − fig7's| = {max_dev_w:e}, max |θ_ref − (5)| = {max_dev_theta:e}, last θ_ref = {:.8}",
        last.theta_ref
    );
    // The shadow steps the roll loop once per Ts, the rollout 80 × 1 ms: the same exact ZOH.
    assert!(max_dev_w <= 1e-9 && max_dev_theta <= 1e-9);
    // Hand value at the end: ω_ref = 1.755987, (5) = −1.667 · 1.755987 / (7.4173171 + 0.31 ·
    // 1.755987²) = −0.3495952 rad, beyond θ_max = 0.24 rad: what Fig. 10 shows.
    assert!((last.omega_ref - 1.755_987).abs() < 1e-5);
    assert!(
        (last.theta_ref - (-0.349_595_2)).abs() < 2e-5,
        "{}",
        last.theta_ref
    );
}

// ---------------------------------------------------------------------------------------------
// The real binary.

/// The estimate the publisher thread sends as `seq`: a slow, small roll oscillation.
fn estimate_for(seq: u64) -> StateEstimate {
    let s = seq as f64 * 0.002; // the publisher's 2 ms grid
    let mut e = estimate(
        seq,
        0,
        -0.2 * (3.0 * s).sin(),
        0.05 * (3.0 * s).cos(),
        -0.02 * (3.0 * s).sin(),
    );
    e.v = 1.0;
    e
}

const V_REF: f64 = 1.2;
const OMEGA_REFC: f64 = 0.9;

/// Publishes estimates every 2 ms (as "estimator") and the motion command every 20 ms (as
/// "motion") until `stop`.
fn spawn_publishers(root: &ScratchRoot, stop: Arc<AtomicBool>) -> std::thread::JoinHandle<u64> {
    let config = root.config().clone();
    std::thread::spawn(move || {
        let est_node = IpcNode::open(process::ESTIMATOR, &config).unwrap();
        let mot_node = IpcNode::open(process::MOTION, &config).unwrap();
        let est = est_node.publisher(STATE_ESTIMATE).unwrap();
        let mot = mot_node.publisher(MOTION_COMMAND).unwrap();
        let mut seq = 0u64;
        while !stop.load(Ordering::Relaxed) {
            seq = est.publish(estimate_for(est.last_seq() + 1)).unwrap();
            if seq % 10 == 1 {
                mot.publish(motion(V_REF, OMEGA_REFC)).unwrap();
            }
            std::thread::sleep(Duration::from_millis(2));
        }
        seq
    })
}

fn spawn_mpc(root: &ScratchRoot, generator: &str) -> Child {
    let (k, v) = root.env();
    Command::new(BIN)
        .args(["--config", CONFIG, "--generator", generator])
        .env(k, v)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

/// Every reference from seq 1 on, until `window` after the first one arrived: (references in
/// order, how many arrived within the window, the window's measured length).
fn collect(
    refs: &porter_topics::Subscriber<MpcReference>,
    child: &mut Child,
    window: Duration,
) -> (Vec<MpcReference>, usize, Duration) {
    let mut all = Vec::new();
    let give_up = Instant::now() + Duration::from_secs(30);
    while all.is_empty() {
        assert!(Instant::now() < give_up, "no MpcReference from porter-mpc");
        assert!(child.try_wait().unwrap().is_none(), "porter-mpc exited");
        refs.drain(|r| all.push(*r)).unwrap();
        std::thread::sleep(Duration::from_millis(10));
    }
    let t0 = Instant::now();
    let before = all.len();
    while t0.elapsed() < window {
        std::thread::sleep(Duration::from_millis(50));
        refs.drain(|r| all.push(*r)).unwrap();
    }
    let elapsed = t0.elapsed();
    let in_window = all.len() - before;
    (all, in_window, elapsed)
}

#[test]
fn the_binary_publishes_one_reference_per_ts_equal_to_the_core() {
    let cfg: Config = common::config();
    let root = ScratchRoot::new("mpc-proc");
    // Subscribe before the child starts, so every reference from seq 1 arrives.
    let probe = IpcNode::open(process::CONTROL, root.config()).unwrap();
    let refs = probe.subscriber(MPC_REFERENCE).unwrap();
    let stop = Arc::new(AtomicBool::new(false));
    let publishers = spawn_publishers(&root, stop.clone());
    let mut child = spawn_mpc(&root, "mpc");

    let (all, in_window, elapsed) = collect(&refs, &mut child, Duration::from_secs(3));
    let rate = in_window as f64 / elapsed.as_secs_f64();
    let stats = refs.stats();
    let (code, err) = sigterm_and_wait(child, Duration::from_secs(10));
    stop.store(true, Ordering::Relaxed);
    let published = publishers.join().unwrap();

    // Replay through a core: each reference's inputs are the estimate it names (estimate_seq,
    // 0 = none fresh) and the motion command when it answered a non-zero ω_refc. The replay
    // clock moves 1 s per step, so whatever is not fed again is stale, as it was in the process.
    let mut core = ReferenceGenerator::new(&cfg, Generator::Mpc).unwrap();
    let (mut now, mut max_dev, mut solved, mut turning) = (T0, 0.0f64, 0, 0);
    for (i, r) in all.iter().enumerate() {
        assert_eq!(r.header.seq, i as u64 + 1, "every reference from seq 1");
        now += 1_000 * MS;
        if r.estimate_seq != 0 {
            let mut e = estimate_for(r.estimate_seq);
            e.header.stamp_ns = now;
            core.on_estimate(&e);
        }
        if r.omega_refc != 0.0 {
            core.on_motion(now, &motion(V_REF, OMEGA_REFC));
        }
        let c = core.step(now);
        // The shell tells its core when each reference went out: its step time after the sample.
        core.on_published(now + r.step_time_ns);
        for (a, b) in [
            (r.theta_ref, c.theta_ref),
            (r.omega_ref, c.omega_ref),
            (r.q_y_peak, c.q_y_peak),
            (r.tau_peak, c.tau_peak),
        ] {
            assert!(close(a, b, 1e-12), "reference {}: {a} vs {b}", i + 1);
            if !a.is_nan() {
                max_dev = max_dev.max((a - b).abs());
            }
        }
        assert_eq!(r.omega_refc, c.omega_refc);
        // The inputs it names: sampled before the solve and the publish; a motion command in
        // force received before the sample, within its staleness limit when answered.
        assert!(
            r.sample_ns + r.step_time_ns <= r.header.stamp_ns,
            "reference {}",
            i + 1
        );
        if r.omega_refc != 0.0 {
            assert!(r.motion_seq != 0, "reference {}", i + 1);
            assert!(r.motion_rx_ns <= r.sample_ns, "reference {}", i + 1);
            assert!(
                r.sample_ns - r.motion_rx_ns <= 250 * MS,
                "reference {}",
                i + 1
            );
        }
        assert_eq!(
            (r.status(), r.fallback(), r.iterations),
            (c.status(), c.fallback(), c.iterations)
        );
        assert_eq!(r.generator(), Some(Generator::Mpc));
        assert!(r.header.is_valid());
        solved += usize::from(r.status() == Some(SolverStatus::Solved));
        turning += usize::from(r.omega_refc == OMEGA_REFC);
    }
    println!(
        "porter-mpc: {} references, {in_window} in {:.2} s = {rate:.2} Hz (1/Ts = 12.5 Hz), \
         {solved} solved, {turning} answering ω_refc = {OMEGA_REFC}, max |process − core| = \
         {max_dev:e}, last θ_ref = {:.6}, ω_ref = {:.6}; {published} estimates published; \
         subscriber missed {}",
        all.len(),
        elapsed.as_secs_f64(),
        all.last().unwrap().theta_ref,
        all.last().unwrap().omega_ref,
        stats.missed
    );
    assert!((9.0..=16.0).contains(&rate), "{rate} Hz");
    // The machine is noisy: an estimate may go stale now and then, but most steps solve.
    assert!(solved * 2 > all.len(), "{solved} of {}", all.len());
    assert!(turning * 2 > all.len(), "{turning} of {}", all.len());
    assert!(all.last().unwrap().omega_ref > 0.3, "the turn has begun");
    assert!(
        all.iter().all(|r| r.step_time_ns > 0),
        "the shell times each step"
    );
    assert_eq!(code, Some(0), "{err}");
    assert!(
        err.contains("mpc started") && err.contains("mpc stopped"),
        "{err}"
    );
}

#[test]
fn the_conventional_flag_publishes_equation_5() {
    let root = ScratchRoot::new("mpc-conv");
    let probe = IpcNode::open(process::CONTROL, root.config()).unwrap();
    let refs = probe.subscriber(MPC_REFERENCE).unwrap();
    let stop = Arc::new(AtomicBool::new(false));
    let publishers = spawn_publishers(&root, stop.clone());
    let mut child = spawn_mpc(&root, "conventional");
    let (all, in_window, elapsed) = collect(&refs, &mut child, Duration::from_secs(1));
    let (code, err) = sigterm_and_wait(child, Duration::from_secs(10));
    stop.store(true, Ordering::Relaxed);
    publishers.join().unwrap();

    // Replay the same motion commands through a conventional core: ω_ref is the shadow MPC's,
    // θ_ref is (5) of it, e.g. at v_ref = 1.2, ω = 0.9: −1.08 / (7.4173171 + 0.31 · 0.81)
    // = −0.14083741 rad.
    let theta: f64 = -1.2 * 0.9 / (0.31 / 0.41 * 9.81 + 0.31 * 0.81);
    assert!((theta - (-0.140_837_41)).abs() < 1e-8, "{theta}");
    let answered: Vec<_> = all.iter().filter(|r| r.omega_refc != 0.0).collect();
    println!(
        "conventional: {} references ({in_window} in {:.2} s), {} answering ω_refc, last ω_ref = {:.6}, θ_ref = {:.8}",
        all.len(),
        elapsed.as_secs_f64(),
        answered.len(),
        answered.last().map_or(f64::NAN, |r| r.omega_ref),
        answered.last().map_or(f64::NAN, |r| r.theta_ref)
    );
    assert!(
        answered.len() >= 5,
        "{} references answered ω_refc",
        answered.len()
    );
    for r in &all {
        assert_eq!(r.generator(), Some(Generator::Conventional));
        assert!(r.predicted == 0 && r.q_y_peak == 0.0);
        assert_eq!(r.estimate_seq, 0);
    }
    let h = 0.31;
    for r in &answered {
        assert_eq!(r.omega_refc, OMEGA_REFC);
        let five = -V_REF * r.omega_ref / (h / 0.41 * 9.81 + h * r.omega_ref * r.omega_ref);
        assert!(
            (r.theta_ref - five).abs() < 1e-12,
            "θ_ref {} vs (5) {five}",
            r.theta_ref
        );
    }
    // The shadow MPC shapes ω_ref toward ω_refc: it rises over the turn, never past ω_refc.
    let w: Vec<f64> = answered.iter().map(|r| r.omega_ref).collect();
    assert!(w.last().unwrap() > &w[0] && w.iter().all(|&x| x <= OMEGA_REFC * 1.01));
    assert_eq!(code, Some(0), "{err}");
}

/// The model the MPC plans from keeps θ_ref[k−1] until the reference was published: with the
/// publish 26 ms after the sample, the next sample's model state equals a 1 ms rollout of (6)
/// whose θ_ref switches 26 ms late (and differs from one that switches at the sample). And the
/// plan starts where its reference will apply: `mpc.max_plan_delay` (26 ms is more) after the
/// sample, θ_ref[k−1] held until then.
#[test]
fn the_model_holds_the_previous_reference_until_it_was_published() {
    let cfg = nominal();
    let ts_ns = (cfg.mpc.ts() * 1e9).round() as u64;
    let max_delay_ms = (cfg.mpc.max_plan_delay * 1e3).round() as usize;
    assert!((1..26).contains(&max_delay_ms), "{max_delay_ms} ms");
    let fine = RollLoopModel::new(&cfg.roll_loop).discretize(0.001);
    let run = |late_ms: u64| -> (MpcReference, MpcReference) {
        let mut node = ReferenceGenerator::new(&cfg, Generator::Mpc).unwrap();
        node.on_motion(T0, &motion(1.667, 1.766));
        node.on_estimate(&estimate(1, T0, 0.0, 0.0, 0.0));
        let r0 = node.step(T0);
        node.on_published(T0 + late_ms * MS);
        let t1 = T0 + ts_ns;
        node.on_motion(t1, &motion(1.667, 1.766));
        // An estimate on the model's own trajectory (within resync_theta): no resync.
        node.on_estimate(&estimate(2, t1, 0.0, 0.0, 0.0));
        (r0, node.step(t1))
    };
    let (r0, at_once) = run(0);
    let (_, late) = run(26);
    assert_eq!(
        r0.plan_delay_ns, 0,
        "no step was published before the first"
    );
    assert_eq!(at_once.plan_delay_ns, 0);
    assert_eq!(
        late.plan_delay_ns,
        max_delay_ms as u64 * MS,
        "bounded by mpc.max_plan_delay"
    );
    // The explicit rollouts of the roll loop from rest, to the sample and on to the plan's
    // start (θ_ref[k−1] = r0's still applies).
    let (x_once, x_late) = (
        roll_from_rest(&fine, &[(0, r0.theta_ref)], 80),
        roll_from_rest(&fine, &[(26, r0.theta_ref)], 80 + max_delay_ms),
    );
    println!(
        "θ at the plan's start: θ_ref at once {:.6} rad, 26 ms late (+{max_delay_ms} ms) {:.6} rad; θ_ref[1] {:.6} vs {:.6}",
        x_once[2], x_late[2], at_once.theta_ref, late.theta_ref
    );
    // The plans differ because the model differs; each equals a direct solve from its rollout.
    let direct = |x: Vector3<f64>| {
        let mut m = Mpc::new(MpcParams::from_config(&cfg)).unwrap();
        m.step(&MpcInput {
            x: [x[0], x[1], x[2], 0.0, r0.omega_ref],
            u_prev: [r0.theta_ref, r0.omega_ref],
            // The step before r0 planned from rest.
            omega_ref_prev2: 0.0,
            v_ref: 1.667,
            omega_refc: 1.766,
        })
    };
    let (d_once, d_late) = (direct(x_once), direct(x_late));
    // (Solver tolerance: two solves of one QP agree to ~1e-7.)
    assert!((at_once.theta_ref - d_once.theta_ref).abs() < 1e-6);
    assert!((late.theta_ref - d_late.theta_ref).abs() < 1e-6);
    assert!(
        (at_once.theta_ref - late.theta_ref).abs() > 1e-4,
        "and so do the plans"
    );
    assert!((x_once[2] - x_late[2]).abs() > 1e-4, "the delay matters");
}

/// A reference published before its plan starts is held by control until then
/// (porter-control's `on_reference`), so the model switches θ_ref there, not at the publish:
/// published 1 ms after its sample with a plan for 4 ms, the next plan starts from a 1 ms
/// rollout of (6) whose θ_ref switches 4 ms after the sample.
#[test]
fn the_model_switches_an_early_reference_where_its_plan_starts() {
    let cfg = nominal();
    let ts_ms = (cfg.mpc.ts() * 1e3).round() as usize;
    let ts_ns = ts_ms as u64 * MS;
    let d_ms = (cfg.mpc.max_plan_delay * 1e3).round() as usize;
    let fine = RollLoopModel::new(&cfg.roll_loop).discretize(0.001);
    let mut node = ReferenceGenerator::new(&cfg, Generator::Mpc).unwrap();
    let step = |node: &mut ReferenceGenerator, k: u64| {
        let t = T0 + k * ts_ns;
        node.on_motion(t, &motion(1.667, 1.766));
        node.on_estimate(&estimate(k + 1, t, 0.0, 0.0, 0.0));
        node.step(t)
    };
    let r0 = step(&mut node, 0);
    node.on_published(T0 + 26 * MS);
    let r1 = step(&mut node, 1);
    assert_eq!(r1.plan_delay_ns, d_ms as u64 * MS);
    node.on_published(T0 + ts_ns + MS);
    let r2 = step(&mut node, 2);
    assert_eq!(
        r2.plan_delay_ns,
        d_ms as u64 * MS,
        "26 ms is still the window's largest"
    );
    // The roll loop from rest: 0 for 26 ms, r0's θ_ref until r1's plan starts, r1's after.
    let r1_start = roll_from_rest(&fine, &[(26, r0.theta_ref)], ts_ms + d_ms);
    let direct = |r1_from_ms: usize| {
        let x = roll_from_rest(
            &fine,
            &[(26, r0.theta_ref), (r1_from_ms, r1.theta_ref)],
            2 * ts_ms + d_ms,
        );
        let mut m = Mpc::new(MpcParams::from_config(&cfg)).unwrap();
        m.step(&MpcInput {
            x: [x[0], x[1], x[2], r1_start[0], r1.omega_ref],
            u_prev: [r1.theta_ref, r1.omega_ref],
            omega_ref_prev2: r0.omega_ref,
            v_ref: 1.667,
            omega_refc: 1.766,
        })
    };
    let (held, at_publish) = (direct(ts_ms + d_ms), direct(ts_ms + 1));
    println!(
        "θ_ref[2]: node {:.9}, switched at the plan's start {:.9}, at the publish {:.9}",
        r2.theta_ref, held.theta_ref, at_publish.theta_ref
    );
    assert!((r2.theta_ref - held.theta_ref).abs() < 1e-6);
    assert!(
        (held.theta_ref - at_publish.theta_ref).abs() > 1e-4,
        "the switch time matters"
    );
}

/// A valid, fresh estimate with a NaN in what the MPC reads is refused like a stale one
/// (InvalidInput, the fallback), not planned from: NaN > resync_theta is false, so the resync
/// test alone would let it through.
#[test]
fn a_non_finite_estimate_is_invalid_input() {
    let cfg = common::config();
    let (v, w_c) = (cfg.scenario.v_ref, cfg.scenario.omega_refc_fig7);
    let mut node = ReferenceGenerator::new(&cfg, Generator::Mpc).unwrap();
    node.on_estimate(&estimate(1, T0, 0.0, 0.0, 0.0));
    node.on_motion(T0, &motion(v, w_c));
    assert_eq!(node.step(T0).status(), Some(SolverStatus::Solved));
    for (k, bad) in [
        (f64::NAN, 0.0, 0.0),
        (0.0, f64::INFINITY, 0.0),
        (0.0, 0.0, f64::NAN),
    ]
    .into_iter()
    .enumerate()
    {
        let now = T0 + (k as u64 + 1) * 80 * MS;
        node.on_estimate(&estimate(k as u64 + 2, now, bad.0, bad.1, bad.2));
        node.on_motion(now, &motion(v, w_c));
        let r = node.step(now);
        assert_eq!(r.status(), Some(SolverStatus::InvalidInput), "{bad:?}");
        assert!(r.fallback_used());
        assert!(r.theta_ref.is_finite() && r.omega_ref.is_finite());
        assert_eq!(r.estimate_seq, 0, "not used");
    }
}
