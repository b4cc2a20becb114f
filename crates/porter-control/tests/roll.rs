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

/// The roll observer against hand-derived figures, on a body held still at θ₀ = 0.05 rad by
/// exactly the torque (27) asks for there (the empty robot of the config, c the configured
/// roll friction): it stays put; white noise on the estimate's θ̇ comes out as k σ / √(1 − a²)
/// (a = (1 − k)(1 − c dt / I)); a torque the model misses gives the fixed point of the two
/// first-order corrections; off, it passes the estimate through.
mod observer {
    use porter_control::RollObserver;
    use porter_model::{LateralMoment, tau_nonlinear};
    use porter_topics::StateEstimate;

    use super::common;

    const DT: f64 = 0.002;
    const THETA0: f64 = 0.05;

    struct Held {
        robot: porter_config::Robot,
        lateral: LateralMoment,
        observer: RollObserver,
        /// The torque that holds the body at θ₀ [N·m].
        tau_hold: f64,
        k_rate: f64,
        k_angle: f64,
        damping: f64,
    }

    fn held() -> Held {
        let cfg = common::cfg();
        let c = &cfg.control;
        let damping = cfg.payload.identifier.roll_damping;
        let lateral = LateralMoment {
            mu: 0.0,
            height: cfg.payload.basket_height,
        };
        Held {
            robot: cfg.robot,
            lateral,
            observer: RollObserver::from_config(&cfg),
            tau_hold: tau_nonlinear(&cfg.robot, 0.0, 0.0, THETA0, 0.0),
            k_rate: 1.0 - (-DT * std::f64::consts::TAU * c.roll_observer_rate_hz).exp(),
            k_angle: 1.0 - (-DT * std::f64::consts::TAU * c.roll_observer_angle_hz).exp(),
            damping,
        }
    }

    fn at(theta_dot: f64, tau: f64) -> StateEstimate {
        StateEstimate {
            theta: THETA0,
            theta_dot,
            tau,
            ..StateEstimate::default()
        }
    }

    #[test]
    fn a_body_held_still_stays_put() {
        let mut h = held();
        for _ in 0..5000 {
            let (th, thd) = h
                .observer
                .step(DT, &h.robot, &h.lateral, &at(0.0, h.tau_hold));
            assert!(
                (th - THETA0).abs() < 1e-12 && thd.abs() < 1e-12,
                "{th} {thd}"
            );
        }
    }

    #[test]
    fn the_gyros_white_noise_is_cut_as_derived() {
        let mut h = held();
        let inertia = h.robot.j + h.robot.m * h.robot.h * h.robot.h;
        let a = (1.0 - h.k_rate) * (1.0 - h.damping * DT / inertia);
        let sigma = 0.01;
        let want = h.k_rate * sigma / (1.0 - a * a).sqrt();
        // xorshift64* and Box–Muller: a fixed sequence.
        let mut x = 0x9E37_79B9_7F4A_7C15u64;
        let mut uniform = move || {
            x ^= x >> 12;
            x ^= x << 25;
            x ^= x >> 27;
            ((x.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 11) as f64 + 0.5) / (1u64 << 53) as f64
        };
        let n = 200_000;
        let (mut sum, mut sum_sq, mut raw_sq) = (0.0, 0.0, 0.0);
        for i in 0..n + 1000 {
            let noise =
                sigma * (-2.0 * uniform().ln()).sqrt() * (std::f64::consts::TAU * uniform()).cos();
            let (_, thd) = h
                .observer
                .step(DT, &h.robot, &h.lateral, &at(noise, h.tau_hold));
            if i >= 1000 {
                sum += thd;
                sum_sq += thd * thd;
                raw_sq += noise * noise;
            }
        }
        let got = (sum_sq / n as f64 - (sum / n as f64).powi(2)).sqrt();
        let raw = (raw_sq / n as f64).sqrt();
        println!(
            "θ̇ noise: in {raw:.5} rad/s, out {got:.6} (derived {want:.6}; {:.3} of the input)",
            got / raw
        );
        assert!((raw / sigma - 1.0).abs() < 0.01, "{raw}");
        assert!((got / want - 1.0).abs() < 0.03, "{got} vs {want}");
        assert!(got < 0.26 * sigma, "{got}");
    }

    #[test]
    fn a_torque_the_model_misses_settles_at_the_derived_error() {
        let mut h = held();
        let delta_tau = 1.0;
        let inertia = h.robot.j + h.robot.m * h.robot.h * h.robot.h;
        // Linearised at θ₀: ∂/∂θ of (27)'s right-hand side at v = ω = 0 is h M g cos θ₀.
        let g_theta = h.robot.h * h.robot.m * h.robot.g * THETA0.cos();
        let (kr, ka) = (h.k_rate, h.k_angle);
        // x = (1 − k_r)(x + dt (δτ + G' e − c x)/I), e = (1 − k_a)(e + dt x): e = (1 − k_a) dt x / k_a.
        let e_per_x = (1.0 - ka) * DT / ka;
        let x = (1.0 - kr) * DT * delta_tau
            / inertia
            / (1.0
                - (1.0 - kr) * (1.0 - h.damping * DT / inertia)
                - (1.0 - kr) * DT * g_theta * e_per_x / inertia);
        let mut last = (0.0, 0.0);
        for _ in 0..20_000 {
            last = h
                .observer
                .step(DT, &h.robot, &h.lateral, &at(0.0, h.tau_hold + delta_tau));
        }
        let (th, thd) = last;
        println!(
            "1 N·m unmodelled: θ̇ {thd:.6} rad/s (derived {x:.6}), θ − θ₀ {:.3e} rad (derived {:.3e})",
            th - THETA0,
            e_per_x * x
        );
        assert!((thd / x - 1.0).abs() < 1e-6, "{thd} vs {x}");
        assert!(((th - THETA0) / (e_per_x * x) - 1.0).abs() < 1e-6);
        // The empty body: ~5 mrad/s per N·m, 0.7 N·m through the PD's k_d.
        assert!((0.004..0.006).contains(&thd), "{thd}");
    }

    #[test]
    fn off_it_passes_the_estimate_and_a_reset_starts_from_it() {
        let h = held();
        let mut off = RollObserver::new(0.0, 0.0, h.damping, DT);
        let e = at(0.3, 5.0);
        assert_eq!(off.step(DT, &h.robot, &h.lateral, &e), (THETA0, 0.3));
        let mut on = h.observer;
        on.step(DT, &h.robot, &h.lateral, &at(0.0, h.tau_hold + 3.0));
        on.reset();
        // From the estimate: one step of (27) from (θ₀, 0) with the holding torque stays put.
        assert_eq!(
            on.step(DT, &h.robot, &h.lateral, &at(0.0, h.tau_hold)),
            (THETA0, 0.0)
        );
    }
}
