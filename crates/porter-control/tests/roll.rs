//! The roll 2-DOF loop on the plant's (27): the closed loop follows (6).

mod common;

use porter_control::tuning::{overshoot_and_settling, roll_step_response};

#[test]
fn roll_step_follows_6() {
    let cfg = common::cfg();
    let step = 0.1;
    let s = roll_step_response(&cfg, step, 1.5);
    let t: Vec<f64> = s.iter().map(|x| x.t).collect();
    let theta: Vec<f64> = s.iter().map(|x| x.theta).collect();
    let model: Vec<f64> = s.iter().map(|x| x.theta_model).collect();
    let max_err = s
        .iter()
        .map(|x| (x.theta - x.theta_model).abs())
        .fold(0.0, f64::max);
    let tau_peak = s.iter().map(|x| x.tau.abs()).fold(0.0, f64::max);
    let (os, ts) = overshoot_and_settling(&t, &theta, step);
    let (os_m, ts_m) = overshoot_and_settling(&t, &model, step);
    let last = s.last().unwrap();
    eprintln!(
        "roll step {step} rad: max|θ−θ_model| = {max_err:.5} rad, overshoot {os:.4} (model {os_m:.4}), \
         settling 2% {ts:.3} s (model {ts_m:.3} s), final θ = {:.5}, peak |τ| = {tau_peak:.2} N m",
        last.theta
    );
    // (6) with ζ_r = 0.95 and the extra real pole: no overshoot, 2 % in ≈ 0.6 s.
    assert!(os_m < 1e-3, "{os_m}");
    assert!((0.4..0.8).contains(&ts_m), "{ts_m}");
    // The plant tracks it within 3 % of the step (one period of bus delay, joint friction).
    assert!(max_err < 0.03 * step, "{max_err}");
    assert!(os < 0.02, "{os}");
    assert!((ts - ts_m).abs() < 0.05, "{ts} vs {ts_m}");
    assert!((last.theta - step).abs() < 1e-3 * step, "{}", last.theta);
    // Inside the posture actuator's limit.
    assert!(tau_peak <= cfg.control.posture_torque_limit);
}
