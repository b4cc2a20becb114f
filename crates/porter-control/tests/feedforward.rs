//! The roll loop's inputs: the feed-forward is the inverse of (27) at the state of the moment
//! the torque acts, `control.actuation_delay_periods` after the sensors sampled (θ̈_d of (6)
//! stepped on that far, θ + L θ̇, ω run toward ω_ref over L and the odometry filter's lag; the
//! crate doc), and the fallback's θ_ref takes over the MPC's lean without a step.

mod common;

use porter_control::Controller;
use porter_control::tuning::{motion_command, mpc_reference};
use porter_model::{RollLoopModel, tau_nonlinear};
use porter_topics::StateEstimate;

const MS: u64 = 1_000_000;
const T0: u64 = 10_000 * MS;

/// Mid-turn: v, ω, θ, θ̇ as a turn-in has them.
fn estimate(stamp_ns: u64, seq: u64) -> StateEstimate {
    StateEstimate {
        v: 1.667,
        omega: 0.2,
        theta: -0.03,
        theta_dot: -0.4,
        ..common::estimate(stamp_ns, seq)
    }
}

/// Mid-turn, a reference applied at once: τ_ff is (27) at θ̈_d two periods on, θ + 4 ms · θ̇,
/// and ω = ω_ref + (ω − ω_ref) e^{−(4 ms + 1/(2π 30 Hz))/30 ms}, worked out here by hand from
/// the shipped keys.
#[test]
fn the_feed_forward_is_27_where_the_torque_acts() {
    let cfg = common::cfg();
    let c = &cfg.control;
    assert_eq!(c.actuation_delay_periods, 2, "the shipped delay");
    assert_eq!(cfg.can.control_rate_hz, 500.0);
    let period = 1.0 / cfg.can.control_rate_hz;
    let mut ctl = Controller::new(&cfg);
    let (theta_ref, omega_ref) = (-0.12, 1.1);
    ctl.on_motion(T0, &motion_command(T0, 1.667, 1.766));
    ctl.on_reference(T0, &mpc_reference(T0, theta_ref, omega_ref));
    let e = estimate(T0, 1);
    let _ = ctl.on_estimate(T0, &e);
    let t = *ctl.terms();

    // (6) from the bumpless start [0, θ̇, θ], one step to now, two more to the actuation.
    let roll = RollLoopModel::new(&cfg.roll_loop).discretize(period);
    let x0 = nalgebra::Vector3::new(0.0, e.theta_dot, e.theta);
    let now = roll.step(&x0, theta_ref);
    assert!((t.theta_ddot_d - now[0]).abs() < 1e-12);
    let ahead = roll.step(&roll.step(&now, theta_ref), theta_ref);
    let l = 2.0 * period;
    let horizon = l + 1.0 / (std::f64::consts::TAU * cfg.estimator.odometry_cutoff_hz);
    let omega = omega_ref + (e.omega - omega_ref) * (-horizon / c.yaw_time_constant).exp();
    assert_eq!(t.omega_ff, omega);
    let theta = e.theta + l * e.theta_dot;
    let body = ctl.planned_robot();
    let expected = tau_nonlinear(body, e.v, omega, theta, ahead[0]);
    assert!(
        (t.tau_ff - expected).abs() < 1e-12,
        "τ_ff {} vs {expected}",
        t.tau_ff
    );
    // Not the sample's state: evaluated now, it would be this far off.
    let at_sample = tau_nonlinear(body, e.v, e.omega, e.theta, now[0]);
    eprintln!(
        "τ_ff {:.4} N·m where the torque acts, {at_sample:.4} at the sample (ω {omega:.4} vs \
         {:.4} rad/s, θ̈_d {:.3} vs {:.3} rad/s²)",
        t.tau_ff, e.omega, ahead[0], now[0]
    );
    assert!(
        (t.tau_ff - at_sample).abs() > 0.5,
        "{} vs {at_sample}",
        t.tau_ff
    );
}

/// A bag off the centre line: the reference's `planned_payload_moment` μ adds −μ ρ (ρ = g cos θ
/// − v ω sin θ + ω² z cos 2θ, porter_model::LateralMoment) to the feed-forward where the torque
/// acts; standing upright that is −μ g, the moment the posture drive holds (−4.905 N·m for
/// 10 kg 5 cm off). A non-finite moment is not taken (the last one holds).
#[test]
fn the_feed_forward_cancels_the_bags_lateral_moment() {
    let cfg = common::cfg();
    let run = |mu: f64, e: &StateEstimate| {
        let mut ctl = Controller::new(&cfg);
        ctl.on_motion(T0, &motion_command(T0, 1.667, 1.766));
        let mut r = mpc_reference(T0, -0.12, 1.1);
        r.planned_payload_moment = mu;
        ctl.on_reference(T0, &r);
        let _ = ctl.on_estimate(T0, e);
        *ctl.terms()
    };
    let e = estimate(T0, 1);
    let (plain, off) = (run(0.0, &e), run(0.5, &e));
    // The state where the torque acts, as the_feed_forward_is_27_where_the_torque_acts has it.
    let period = 1.0 / cfg.can.control_rate_hz;
    let l = 2.0 * period;
    let horizon = l + 1.0 / (std::f64::consts::TAU * cfg.estimator.odometry_cutoff_hz);
    let omega = 1.1 + (e.omega - 1.1) * (-horizon / cfg.control.yaw_time_constant).exp();
    let theta = e.theta + l * e.theta_dot;
    let z = cfg.payload.basket_height;
    let (sn, cs) = theta.sin_cos();
    let rho = cfg.robot.g * cs - e.v * omega * sn + omega * omega * z * (cs * cs - sn * sn);
    let d = off.tau_ff - plain.tau_ff;
    assert!((d + 0.5 * rho).abs() < 1e-12, "{d} vs {}", -0.5 * rho);
    // Standing upright: −μ g.
    let still = StateEstimate {
        v: 0.0,
        omega: 0.0,
        theta: 0.0,
        theta_dot: 0.0,
        ..common::estimate(T0, 1)
    };
    let mut ctl = Controller::new(&cfg);
    ctl.on_motion(T0, &motion_command(T0, 0.0, 0.0));
    let mut r = mpc_reference(T0, 0.0, 0.0);
    r.planned_payload_moment = 0.5;
    ctl.on_reference(T0, &r);
    let _ = ctl.on_estimate(T0, &still);
    let standing = ctl.terms().tau_ff;
    let mut r0 = r;
    r0.planned_payload_moment = 0.0;
    let mut ctl0 = Controller::new(&cfg);
    ctl0.on_motion(T0, &motion_command(T0, 0.0, 0.0));
    ctl0.on_reference(T0, &r0);
    let _ = ctl0.on_estimate(T0, &still);
    let diff = standing - ctl0.terms().tau_ff;
    assert!((diff + 4.905).abs() < 1e-12, "{diff}");
    let mut nan = r;
    nan.planned_payload_moment = f64::NAN;
    nan.header.seq += 1;
    ctl.on_reference(T0 + 2 * MS, &nan);
    let _ = ctl.on_estimate(T0 + 2 * MS, &common::estimate(T0 + 2 * MS, 2));
    assert!(ctl.terms().tau_ff.is_finite());
    assert_eq!(
        ctl.planned_lateral_moment(),
        0.5,
        "the last finite one holds"
    );
}

/// A reference that arrived before its plan starts counts in the preview from its start:
/// the steps of (6) past it run on its θ_ref, those before on the current one.
#[test]
fn the_preview_takes_the_pending_reference_from_its_start() {
    let cfg = common::cfg();
    let period = 1.0 / cfg.can.control_rate_hz;
    let period_ns = 2 * MS;
    let roll = RollLoopModel::new(&cfg.roll_loop).discretize(period);
    let (first, next) = (-0.05, -0.15);
    let run = |starts_after: u64| {
        let mut ctl = Controller::new(&cfg);
        ctl.on_motion(T0, &motion_command(T0, 1.667, 1.766));
        ctl.on_reference(T0, &mpc_reference(T0, first, 1.0));
        let _ = ctl.on_estimate(T0, &estimate(T0, 1));
        // The next sample's reference arrives now; its plan starts `starts_after` later.
        let now = T0 + period_ns;
        let mut r = mpc_reference(now, next, 1.2);
        r.sample_ns = now;
        r.plan_delay_ns = starts_after;
        ctl.on_reference(now, &r);
        let _ = ctl.on_estimate(now, &estimate(now, 2));
        (*ctl.terms(), *ctl.planned_robot())
    };
    let mut seen = Vec::new();
    for (starts_after, targets) in [
        (period_ns, [next, next]),
        (2 * period_ns, [first, next]),
        (3 * period_ns, [first, first]),
    ] {
        let (t, body) = run(starts_after);
        assert_eq!(t.theta_ref, first, "still the first reference now");
        let x_now = nalgebra::Vector3::new(t.theta_ddot_d, t.theta_dot_d, t.theta_d);
        let ahead = roll.step(&roll.step(&x_now, targets[0]), targets[1]);
        let e = estimate(0, 0);
        let l = 2.0 * period;
        let horizon = l + 1.0 / (std::f64::consts::TAU * cfg.estimator.odometry_cutoff_hz);
        let w = t.omega_ref
            + (e.omega - t.omega_ref) * (-horizon / cfg.control.yaw_time_constant).exp();
        let expected = tau_nonlinear(&body, e.v, w, e.theta + l * e.theta_dot, ahead[0]);
        assert!(
            (t.tau_ff - expected).abs() < 1e-12,
            "plan starting {starts_after} ns on: τ_ff {} vs {expected}",
            t.tau_ff
        );
        seen.push(t.tau_ff);
    }
    eprintln!("τ_ff with the plan starting 1 / 2 / 3 periods on: {seen:.4?} N·m");
    // Each start gives its own feed-forward: the pending reference is really looked at.
    assert!(
        (seen[0] - seen[1]).abs() > 0.1 && (seen[1] - seen[2]).abs() > 0.1,
        "{seen:?}"
    );
}

/// The MPC's reference goes stale mid-turn: the conventional θ_ref starts from the MPC's last
/// one and moves toward (5) at S α per second (the rate the fallback's limits are derived for),
/// instead of stepping to (5) while (6) is mid-transient.
#[test]
fn the_fallback_takes_over_the_lean_without_a_step() {
    let cfg = common::cfg();
    let mut ctl = Controller::new(&cfg);
    let (v, w) = (1.667, 0.62);
    let mpc_theta = -0.16;
    let stale_ns = (cfg.control.reference_stale_samples * cfg.mpc.ts() * 1e9) as u64;
    let mut e = estimate(T0, 1);
    e.v = v;
    e.omega = w;
    ctl.on_motion(T0, &motion_command(T0, v, 1.766));
    ctl.on_reference(T0, &mpc_reference(T0, mpc_theta, w));
    let mut now = T0;
    let mut seq = 1;
    let mut thetas = Vec::new();
    while now <= T0 + stale_ns + 40 * MS {
        e.header.stamp_ns = now;
        e.sensor_stamp_ns = now;
        e.sensor_seq = seq;
        if now.is_multiple_of(50 * MS) {
            ctl.on_motion(now, &motion_command(now, v, 1.766));
        }
        let _ = ctl.on_estimate(now, &e);
        thetas.push((ctl.source(), ctl.terms().theta_ref, ctl.terms().omega_ref));
        now += 2 * MS;
        seq += 1;
    }
    let first = thetas
        .iter()
        .position(|(s, _, _)| *s == porter_control::ReferenceSource::Conventional)
        .expect("the fallback took over");
    assert_eq!(thetas[first - 1].1, mpc_theta, "the MPC's θ_ref until then");
    let f = ctl.fallback();
    let alpha = f.omega_rate(v);
    let step = f.theta_ref_slope(v) * alpha * 0.002;
    let (_, theta, omega) = thetas[first];
    let conventional = f.theta_ref(v, omega);
    eprintln!(
        "switch: MPC θ_ref {mpc_theta}, (5) {conventional:.4}, first fallback θ_ref {theta:.5} \
         (S α dt = {step:.2e} rad)"
    );
    assert!(
        (conventional - mpc_theta).abs() > 10.0 * step,
        "a real difference"
    );
    let expected = mpc_theta + step * (conventional - mpc_theta).signum();
    assert!((theta - expected).abs() < 1e-12, "{theta} vs {expected}");
    // And on toward (5), one S α dt per step.
    for k in first + 1..thetas.len() {
        let d = (thetas[k].1 - thetas[k - 1].1).abs();
        assert!(d <= step * 1.0000001, "step {k}: {d:e} > {step:e}");
    }
}

/// The speed feedback's L (v + L ψ̇, blind to the common torque) of the body control plans
/// with, by hand with 15 kg at 0.46 m: `with_payload` gives M' 32.76 kg, h' 0.378681 m, J'
/// 1.302967 kg·m²; the pitching body m_p = 15 + 32.76 = 47.76 kg, m_p l = 15 · 0.20 + 32.76 ·
/// (0.35 + h') = 26.8716 kg·m, I_a = 0.6 + 15 · 0.04 + J' + 32.76 (0.35 + h')² = 19.897756
/// kg·m², m_x = 61.76 kg: L = (I_a + m_p l r)/(m_x r + m_p l) = 22.584916 / 33.0476 = 0.683406
/// m (the empty body's 0.594322 m). Control starts on the robust design's (the heaviest bag)
/// and takes each reference's planned mass.
#[test]
fn the_speed_feedback_takes_the_planned_bodys_length() {
    use porter_control::{speed_feedback_length, speed_feedback_length_of};
    let cfg = common::cfg();
    assert_eq!(
        (cfg.payload.max_mass, cfg.payload.basket_height),
        (15.0, 0.46)
    );
    let loaded = porter_model::with_payload(&cfg.robot, 15.0, 0.46);
    let l15 = speed_feedback_length_of(&loaded, &cfg.plant);
    assert!((l15 - 0.683406).abs() < 1e-6, "{l15}");
    let l0 = speed_feedback_length(&cfg);
    assert!((l0 - 0.594322).abs() < 1e-6, "{l0}");
    let mut c = Controller::new(&cfg);
    assert_eq!(c.gains().speed_pitch_rate_length, l15, "robust until told");
    let mut r = mpc_reference(T0, 0.0, 0.0);
    c.on_reference(T0, &r);
    assert_eq!(
        c.gains().speed_pitch_rate_length,
        l0,
        "the empty body planned"
    );
    r.planned_payload_mass = 15.0;
    c.on_reference(T0 + 80 * MS, &r);
    assert_eq!(c.gains().speed_pitch_rate_length, l15);
    // A planned mass outside [0, max_payload] is not taken (the body stays).
    r.planned_payload_mass = 40.0;
    c.on_reference(T0 + 160 * MS, &r);
    assert_eq!(c.gains().speed_pitch_rate_length, l15);
}

/// The balance PD of the body control plans with, by hand with 15 kg at 0.46 m (the pitching
/// body of the_speed_feedback_takes_the_planned_bodys_length: m_p l = 26.8716 kg·m, I_a =
/// 19.897756 kg·m², m_x = 61.76 kg): D = I_a − (m_p l)²/m_x = 8.205999, a = m_p l g / D =
/// 32.124106 1/s², b = (1 + m_p l/(m_x r))/D = 0.652080; the empty body's a₀ = 26.638634, b₀ =
/// 0.765176 with k_p₀ 150, k_d₀ 20 close the pitch to s² + 15.3035 s + 88.1378 (9.39 rad/s,
/// ζ 0.815). k_p = (88.1378 + a)/b = 184.428014, k_d = 15.3035/b = 23.468767: the same poles.
/// Control starts on the robust design's body and takes each reference's planned mass.
#[test]
fn the_balance_pd_keeps_the_empty_robots_pitch_poles_with_the_planned_bag() {
    use porter_control::balance_gains_of;
    let cfg = common::cfg();
    let c = &cfg.control;
    assert_eq!((c.pitch_kp, c.pitch_kd), (150.0, 20.0));
    let loaded = porter_model::with_payload(&cfg.robot, 15.0, 0.46);
    let (kp, kd) = balance_gains_of(&cfg.robot, &loaded, &cfg.plant, (150.0, 20.0));
    assert!((kp - 184.428_014).abs() < 1e-6, "{kp}");
    assert!((kd - 23.468_767).abs() < 1e-6, "{kd}");
    let (a, b) = porter_model::plant::Lumped::new(&loaded, &cfg.plant)
        .pitch_linear(cfg.robot.g, cfg.robot.r);
    assert!((b * kp - a - 88.137_789).abs() < 1e-5 && (b * kd - 15.303_523).abs() < 1e-6);
    // The empty body: the configured gains.
    let (kp0, kd0) = balance_gains_of(&cfg.robot, &cfg.robot, &cfg.plant, (150.0, 20.0));
    assert!((kp0 - 150.0).abs() < 1e-12 && (kd0 - 20.0).abs() < 1e-12);

    let mut ctl = Controller::new(&cfg);
    let g = *ctl.gains();
    assert_eq!((g.pitch_kp, g.pitch_kd), (kp, kd), "robust until told");
    let mut r = mpc_reference(T0, 0.0, 0.0);
    ctl.on_reference(T0, &r);
    let g = *ctl.gains();
    assert_eq!(
        (g.pitch_kp, g.pitch_kd),
        (kp0, kd0),
        "the empty body planned"
    );
    r.planned_payload_mass = 15.0;
    ctl.on_reference(T0 + 80 * MS, &r);
    let g = *ctl.gains();
    assert_eq!((g.pitch_kp, g.pitch_kd), (kp, kd));
    // The balance torque of a pitch error is the scheduled PD's.
    let e = StateEstimate {
        v: 0.0,
        pitch: 0.01,
        pitch_rate: 0.1,
        ..common::estimate(T0 + 80 * MS, 1)
    };
    ctl.on_motion(T0 + 80 * MS, &motion_command(T0 + 80 * MS, 0.0, 0.0));
    let _ = ctl.on_estimate(T0 + 80 * MS, &e);
    let t = *ctl.terms();
    let expected = kp * (0.01 - t.pitch_ref) + kd * 0.1;
    assert!(
        (t.tau_common - expected).abs() < 1e-12,
        "{} vs {expected}",
        t.tau_common
    );
}
