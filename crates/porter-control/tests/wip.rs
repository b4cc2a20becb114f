//! The WIP and yaw loops on the full nonlinear plant (porter_model::plant), the plant's true
//! state as the estimate, 1 kHz plant, 500 Hz control, one period of bus delay.

mod common;

use porter_control::ReferenceSource;
use porter_control::tuning::{ClosedLoop, overshoot_and_settling, reach_time};

/// Keeps the motion command (and an MPC reference, if given) fresh: re-sent every 40 ms.
fn feed(cl: &mut ClosedLoop, k: u64, v_ref: f64, omega_refc: f64, mpc: Option<(f64, f64)>) {
    if k.is_multiple_of(20) {
        cl.motion(v_ref, omega_refc);
        if let Some((theta_ref, omega_ref)) = mpc {
            cl.reference(theta_ref, omega_ref);
        }
    }
}

#[test]
fn released_at_5_degrees_it_balances() {
    let cfg = common::cfg();
    let mut cl = ClosedLoop::new(&cfg);
    cl.plant.state.pitch = 0.05;
    let (mut peak, mut t_settle, mut wheel_peak) = (0.0f64, 0.0, 0.0f64);
    for k in 0..2500u64 {
        feed(&mut cl, k, 0.0, 0.0, None);
        let cmd = cl.step();
        assert_eq!(cmd.enable, 1);
        assert!(cl.plant.tipped().is_none());
        let p = cl.plant.state.pitch;
        peak = peak.max(p.abs());
        wheel_peak = wheel_peak.max(cmd.wheel_left_torque.abs());
        if p.abs() > 0.005 {
            t_settle = cl.t();
        }
    }
    let s = cl.plant.state;
    let (v, _) = cl.plant.current_v_omega();
    eprintln!(
        "balance from 0.05 rad: peak |pitch| {peak:.4} rad, |pitch| < 0.005 after {t_settle:.3} s, \
         final pitch {:.2e} rad, final v {v:.2e} m/s, drift {:.3} m, peak wheel torque {wheel_peak:.2} N m",
        s.pitch, s.distance
    );
    assert_eq!(cl.controller.source(), ReferenceSource::Conventional);
    assert!(peak <= 0.0501, "never leans further than released: {peak}");
    assert!(t_settle < 1.5, "{t_settle}");
    assert!(s.pitch.abs() < 2e-4 && v.abs() < 2e-3, "{} {v}", s.pitch);
    assert!(s.distance.abs() < 0.1, "{}", s.distance);
}

#[test]
fn speed_step_to_1_667() {
    let cfg = common::cfg();
    let mut cl = ClosedLoop::new(&cfg);
    let v_ref = cfg.scenario.v_ref;
    let (mut t, mut vs) = (vec![], vec![]);
    let (mut pitch_peak, mut wheel_peak) = (0.0f64, 0.0f64);
    for k in 0..6000u64 {
        feed(&mut cl, k, v_ref, 0.0, Some((0.0, 0.0)));
        let cmd = cl.step();
        assert!(cl.plant.tipped().is_none());
        pitch_peak = pitch_peak.max(cl.plant.state.pitch.abs());
        wheel_peak = wheel_peak.max(cmd.wheel_left_torque.abs());
        t.push(cl.t());
        vs.push(cl.plant.current_v_omega().0);
    }
    let t10 = reach_time(&t, &vs, v_ref, 0.1).unwrap();
    let t90 = reach_time(&t, &vs, v_ref, 0.9).unwrap();
    let (os, ts) = overshoot_and_settling(&t, &vs, v_ref);
    let err = v_ref - vs.last().unwrap();
    eprintln!(
        "speed step 0 → {v_ref}: rise 10–90 % {:.3} s (t90 {t90:.3} s), overshoot {:.2} %, 2 % settling {ts:.3} s, \
         peak |pitch| {pitch_peak:.4} rad, peak wheel torque {wheel_peak:.2} N m, final error {err:.2e} m/s",
        t90 - t10,
        os * 100.0
    );
    assert_eq!(cl.controller.source(), ReferenceSource::Mpc);
    // v_ref is slew-limited to 0.5 g tan(pitch_ref_limit) = 0.74 m/s²: 2.25 s of ramp.
    assert!((1.9..2.4).contains(&t90), "{t90}");
    // The wheels overshoot while the base un-leans at the ramp's end (the CoG does not).
    assert!(os < 0.25, "{os}");
    assert!(ts < 6.0, "{ts}");
    assert!(pitch_peak < 0.15, "{pitch_peak}");
    assert!(wheel_peak < cfg.control.wheel_torque_limit);
    assert!(err.abs() < 2e-3, "{err}");
}

#[test]
fn yaw_rate_step_at_1_667() {
    let cfg = common::cfg();
    let mut cl = ClosedLoop::new(&cfg);
    let v = cfg.scenario.v_ref;
    let w = cfg.scenario.omega_refc_fig7;
    cl.plant.set_cruise(v);
    // Lean in a little first (straight, θ_ref = −0.1 for 1 s), then step ω_ref and θ_ref to
    // the MPC's steady values for Fig. 7 (θ_ref at its bound −0.24).
    for k in 0..500u64 {
        feed(&mut cl, k, v, 0.0, Some((-0.1, 0.0)));
        cl.step();
    }
    let (mut t, mut ws) = (vec![], vec![]);
    let mut q_peak = 0.0f64;
    for k in 0..1500u64 {
        feed(&mut cl, k, v, w, Some((-0.24, w)));
        cl.step();
        assert!(cl.plant.tipped().is_none(), "{:?}", cl.plant.tipped());
        q_peak = q_peak.max(cl.plant.q_y().abs());
        t.push(k as f64 * 0.002 + 0.002);
        ws.push(cl.plant.current_v_omega().1);
    }
    let t50 = reach_time(&t, &ws, w, 0.5).unwrap();
    let t90 = reach_time(&t, &ws, w, 0.9).unwrap();
    let (os, ts) = overshoot_and_settling(&t, &ws, w);
    let (vf, wf) = cl.plant.current_v_omega();
    eprintln!(
        "yaw step 0 → {w} at {v}: t50 {t50:.3} s, t90 {t90:.3} s, overshoot {:.2} %, 2 % settling {ts:.3} s, \
         final ω error {:.2e}, v {vf:.4}, θ {:.4}, peak |q_y| {q_peak:.4} m",
        os * 100.0,
        w - wf,
        cl.plant.state.theta
    );
    // Torque-limited at first (τ_d at what the wheel limit leaves), then the small-signal
    // bandwidth 2 k_p / I_ω ≈ 26 rad/s: about the one-step delay (10) of the MPC's model.
    assert!(t90 < 0.2, "{t90}");
    assert!(os < 0.03, "{os}");
    assert!(ts < 0.3, "{ts}");
    assert!((w - wf).abs() < 1e-3);
    assert!((vf - v).abs() < 0.01, "{vf}");
    assert!(q_peak < cfg.plant.support_half_width, "{q_peak}");
}
