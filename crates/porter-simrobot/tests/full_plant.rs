//! `porter-sim paper --plant full` in small: the whole robot in-process (the emulated drives
//! and IMU with the full plant, canio's core on an in-memory bus, the estimator, the MPC node,
//! the inner loops) on a short fig7 — deterministic for a seed, different for another, and the
//! quick turn happening with the bounds held.

use porter_config::Config;
use porter_simrobot::full;
use porter_simrobot::paper::Scenario;

/// The shipped configuration with a short approach and turn (the debug build is slow).
fn short() -> Config {
    let mut c = Config::shipped().unwrap();
    c.scenario.approach_accel = 2.0; // 1.667 m/s in 0.83 s
    c.scenario.approach_settle = 1.0;
    c.scenario.duration = 1.0;
    c
}

#[test]
fn the_whole_robot_is_deterministic_and_turns_inside_the_bounds() {
    let cfg = short();
    let a = full::run(&cfg, Scenario::Fig7).unwrap();
    let b = full::run(&cfg, Scenario::Fig7).unwrap();
    assert_eq!(a.observations.len(), b.observations.len());
    assert!(
        a.observations == b.observations,
        "same configuration, same seed: the same run, bit for bit"
    );
    let mut other = cfg.clone();
    other.plant.sensors.seed += 1;
    let c = full::run(&other, Scenario::Fig7).unwrap();
    assert!(
        a.observations != c.observations,
        "another seed, other noise"
    );

    let tr = &a.trajectory;
    let reach = |frac: f64| {
        tr.samples
            .iter()
            .find(|r| r.omega >= frac * 1.766)
            .map(|r| r.t)
    };
    let peak_q_y = tr.fine.iter().map(|r| r.q_y_nl.abs()).fold(0.0, f64::max);
    let peak_tau = tr.fine.iter().map(|r| r.tau_nl.abs()).fold(0.0, f64::max);
    println!(
        "short fig7 on the whole robot: ready {:.2} s, t50 {:?}, t90 {:?}, peak |q_y| {peak_q_y:.4} m, peak |τ| {peak_tau:.2} N·m, sources {:?}",
        a.ready_after_s,
        reach(0.5),
        reach(0.9),
        a.sources
    );
    assert!(a.tipped.is_none(), "{:?}", a.tipped);
    assert!(
        a.ready_after_s < 1.0,
        "drives enabled and estimate valid within 1 s"
    );
    assert!(reach(0.9).is_some_and(|t| t <= 0.6), "t90 {:?}", reach(0.9));
    assert!(peak_q_y <= 0.080, "true |q_y| {peak_q_y} m");
    assert!(peak_tau <= 12.06 + 1e-9, "|τ| {peak_tau} N·m");
    // The MPC drove the turn (not a fallback).
    assert!(
        a.sources.iter().any(|(_, s)| *s == "mpc"),
        "{:?}",
        a.sources
    );
    assert!(tr.diag.iter().all(|d| !d.fallback));
}

/// The DEGRADED level on the whole robot: fig7's command (v_ref, ω_refc = 1.766 rad/s), the MPC
/// node dying at the turn start. Control holds its last reference for
/// reference_stale_samples × Ts, then turns on the conventional (5) with the rate-limited ω_ref
/// — and the true ZMP (3) and the posture torque stay inside the MPC's bounds.
#[test]
fn the_mpc_dying_at_the_turn_start_falls_back_inside_the_bounds() {
    let cfg = Config::shipped().unwrap();
    let started = std::time::Instant::now();
    let d = full::run_degraded(&cfg).unwrap();
    let r = &d.report;
    eprintln!(
        "degraded on the whole robot ({:.2} s wall): {r:#?}",
        started.elapsed().as_secs_f64()
    );
    eprint!("{}", r.table(&cfg));
    let b = &cfg.mpc.bounds;

    assert!(r.tipped.is_none(), "{:?}", r.tipped);
    assert!(r.peak_pitch < 0.2, "peak |pitch| {}", r.peak_pitch);
    // The bounds over the whole run (ready → end), the plant's truth.
    assert!(r.peak_q_y <= b.q_y_max, "true |q_y| {} m", r.peak_q_y);
    assert!(r.peak_tau <= b.tau_max, "|τ| {} N·m", r.peak_tau);
    // ... and not by the posture drive's clamp: what control asked for is inside too.
    assert!(
        r.peak_tau_demand <= b.tau_max,
        "asked |τ| {} N·m",
        r.peak_tau_demand
    );

    // The source: the last MPC reference (held, stale-limited), then the conventional (5) to
    // the end. The MPC's last sample came less than one Ts before its death.
    let hold = cfg.control.reference_stale_samples * cfg.mpc.ts();
    let t_conv = r.conventional_from.expect("never conventional");
    assert!(
        t_conv > hold - cfg.mpc.ts() && t_conv <= hold + 0.004,
        "conventional from {t_conv} s"
    );
    assert!(r.conventional_to_end, "{:?}", r.sources_in_turn);
    assert_eq!(
        r.sources_in_turn
            .iter()
            .map(|(_, s)| *s)
            .collect::<Vec<_>>(),
        ["mpc", "conventional"],
        "{:?}",
        r.sources_in_turn
    );
    assert!(
        d.run.trajectory.diag.is_empty(),
        "no MPC sample in the turn"
    );

    // The turn: ω_refc is inside the fallback's |ω_ref| limit, so ω gets there, at the
    // rate limit α (not faster) after the hold. Measured t90 2.12 s (t50 1.27 s).
    assert!(
        r.fallback_omega_max >= r.omega_refc,
        "{}",
        r.fallback_omega_max
    );
    assert_eq!(r.omega_target, r.omega_refc);
    let t90 = r.t90.expect("ω never reached 90 % of ω_refc");
    let t50 = r.t50.unwrap();
    let ramp90 = 0.9 * r.omega_target / r.fallback_omega_rate;
    assert!(
        t90 >= ramp90,
        "t90 {t90} s: faster than α allows ({ramp90} s)"
    );
    assert!(t90 <= 2.3, "t90 {t90} s");
    assert!(t50 <= 1.4, "t50 {t50} s");
    assert!(
        (r.omega_end - r.omega_refc).abs() <= 0.02 * r.omega_refc,
        "ω(end) {}",
        r.omega_end
    );
    // (5) at 1.766 rad/s is past θ_ref's bound (20): clamped there, and θ followed.
    assert_eq!(r.theta_ref_end, b.theta_ref_min);
    assert!(
        (r.theta_end - b.theta_ref_min).abs() < 0.01,
        "θ(end) {}",
        r.theta_end
    );
}

/// The MPC dying in the middle of the turn, with the robot already leaning as it planned:
/// the switch to the conventional fallback keeps the bounds too.
#[test]
fn the_mpc_dying_mid_turn_falls_back_inside_the_bounds() {
    let cfg = porter_config::Config::shipped().unwrap();
    for at in [0.1, 0.3, 1.0] {
        let d = full::run_degraded_at(&cfg, at).unwrap();
        let r = &d.report;
        eprintln!(
            "MPC dies {at} s into the turn: peak |q_y| {:.4} m, peak |τ| {:.2} N m",
            r.peak_q_y, r.peak_tau
        );
        assert!(r.peak_q_y <= cfg.mpc.bounds.q_y_max, "{at}: {}", r.peak_q_y);
        assert!(
            r.peak_tau <= cfg.mpc.bounds.tau_max + 1e-9,
            "{at}: {}",
            r.peak_tau
        );
        assert!(r.tipped.is_none(), "{at}: tipped {:?}", r.tipped);
    }
}

/// The paper's first future work, to its goal: with the `fast-10ms` design (Ts = 10 ms) fig7
/// reaches 90 % of ω_refc within 0.35 s and holds every bound on the 1 ms grid — q_y and τ,
/// the linearised (26)/(28) and the nonlinear (3)/(27), θ_ref — on the paper's ideal plant and
/// on the whole robot (the true ZMP and torque of the plant, the inner loops at 500 Hz).
#[test]
fn fast_10ms_turns_within_0_35_s_inside_every_bound_on_both_plants() {
    let base = Config::shipped().unwrap();
    let cfg = porter_simrobot::paper::with_preset(&base, "fast-10ms").unwrap();
    assert_eq!(cfg.mpc.ts(), 0.01);
    let ideal = porter_simrobot::paper::run(&cfg, Scenario::Fig7, None).unwrap();
    let whole = full::run(&cfg, Scenario::Fig7).unwrap();
    assert!(whole.tipped.is_none(), "{:?}", whole.tipped);
    for (plant, tr) in [("ideal", &ideal), ("whole robot", &whole.trajectory)] {
        let s = porter_simrobot::paper::Summary::of(&cfg, tr);
        println!(
            "fast-10ms fig7, {plant}: t50 {:?} t90 {:?} (≥ 90 % from {:?}), q_y {:.4} / {:.4} m, τ {:.2} / {:.2} N·m, θ_ref {:.4} rad",
            s.t50,
            s.t90,
            s.t90_stay,
            s.q_y_fine.peak_abs,
            s.q_y_nl_fine.peak_abs,
            s.tau_fine.peak_abs,
            s.tau_nl_fine.peak_abs,
            s.theta_ref.peak_abs
        );
        assert!(s.t90.is_some_and(|t| t <= 0.35), "{plant}: t90 {:?}", s.t90);
        assert!(
            s.t90_stay.is_some_and(|t| t <= 0.35),
            "{plant}: ω above 90 % only from {:?}",
            s.t90_stay
        );
        for (what, p) in [
            ("q_y (26)", &s.q_y_fine),
            ("q_y (3)", &s.q_y_nl_fine),
            ("τ (28)", &s.tau_fine),
            ("τ (27)", &s.tau_nl_fine),
            ("θ_ref", &s.theta_ref),
        ] {
            assert!(p.held, "{plant}: {what} {p:?}");
        }
        assert_eq!(s.fallbacks, 0, "{plant}");
    }
}
