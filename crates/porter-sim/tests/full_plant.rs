//! `porter-sim paper --plant full` in small: the whole robot in-process (the emulated drives
//! and IMU with the full plant, canio's core on an in-memory bus, the estimator, the MPC node,
//! the inner loops) on a short fig7 — deterministic for a seed, different for another, and the
//! quick turn happening with the bounds held.

use std::path::Path;

use porter_config::Config;
use porter_sim::full;
use porter_sim::paper::Scenario;

/// The shipped configuration with a short approach and turn (the debug build is slow).
fn short() -> Config {
    let mut c =
        Config::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/porter.toml"))
            .unwrap();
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
