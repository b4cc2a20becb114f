//! The estimator on frames synthesised from known motions (tests/common), with the configured
//! noise, biases and the protocol's quantisation. Each test prints what it measured
//! (`cargo test -p porter-estimator --test estimates -- --nocapture`).

mod common;

use std::f64::consts::TAU;

use common::{Sample, Synth, Truth, best_lag, config, errors, fit_sine, run};
use porter_topics::{PayloadStatus, estimate_valid};

/// Samples from `t0` on (all settled by then).
fn from(samples: &[Sample], t0: f64) -> &[Sample] {
    let i = samples.iter().position(|s| s.truth.t >= t0 - 1e-9).unwrap();
    &samples[i..]
}

#[test]
fn standing_still_with_imu_bias() {
    let cfg = config();
    let sn = cfg.plant.sensors;
    let mut synth = Synth::new(&cfg, sn.seed);
    let samples = run(&mut synth, Truth::at, 5000); // 10 s
    assert!(samples[60..].iter().all(|s| s.est.header.is_valid()));
    let tail = from(&samples, 3.0); // > 5 τ after the start
    let g = cfg.robot.g;
    let dt = 1.0 / cfg.can.control_rate_hz;
    let tau = cfg.estimator.pitch_filter_tau;

    // Hand-derived: the accelerometer's x bias tilts the gravity vector by −atan(b_x/(g+b_z));
    // the gyro's y bias b_y, integrated, sits τ·b_y above it in the complementary filter's
    // steady state (exactly e^{−dt/τ}·dt/(1 − e^{−dt/τ}) ≈ τ − dt/2).
    let k = 1.0 - (-dt / tau).exp();
    let expected = -(sn.imu_accel_bias[0] / (g + sn.imu_accel_bias[2])).atan()
        + (1.0 - k) * dt / k * sn.imu_rate_bias[1];
    let pitch = errors(tail.iter().map(|s| (s.est.pitch, 0.0)));
    println!(
        "still: pitch mean {:.5} rad (hand {:.5}), max |err| {:.5}, rms {:.5}",
        pitch.mean, expected, pitch.max, pitch.rms
    );
    assert!(
        (pitch.mean - expected).abs() < 3e-4,
        "{pitch:?} vs {expected}"
    );
    // The bound stated for a still robot with the configured biases: 7.5 mrad.
    assert!(pitch.max < 7.5e-3, "{pitch:?}");

    // The pitch rate carries the gyro bias (not estimated): −0.002 rad/s.
    let rate = errors(tail.iter().map(|s| (s.est.pitch_rate, 0.0)));
    println!(
        "still: pitch rate mean {:.5} rms {:.5}",
        rate.mean, rate.rms
    );
    assert!((rate.mean - sn.imu_rate_bias[1]).abs() < 3e-4, "{rate:?}");

    // θ̇: the gyro's x bias (0.003 rad/s) is rejected by the blend (the encoder owns DC).
    let theta_dot = errors(tail.iter().map(|s| (s.est.theta_dot, 0.0)));
    let theta_ddot = errors(tail.iter().map(|s| (s.est.theta_ddot, 0.0)));
    let theta = errors(tail.iter().map(|s| (s.est.theta, 0.0)));
    println!(
        "still: θ max {:.2e}, θ̇ mean {:.2e} rms {:.2e}, θ̈ rms {:.3} max {:.3}",
        theta.max, theta_dot.mean, theta_dot.rms, theta_ddot.rms, theta_ddot.max
    );
    assert!(theta.max < 6e-4, "{theta:?}");
    // What is left is the window mean of the encoder's own noise (0.01/√3500 = 1.7e-4 rad/s
    // per σ); the gyro's bias (3e-3) would be ten times the bound.
    assert!(theta_dot.mean.abs() < 6e-4, "{theta_dot:?}");
    assert!(theta_dot.rms < 5e-3, "{theta_dot:?}");
    assert!(theta_ddot.rms < 0.5, "{theta_ddot:?}");

    let v = errors(tail.iter().map(|s| (s.est.v, 0.0)));
    let w = errors(tail.iter().map(|s| (s.est.omega, 0.0)));
    let q = errors(tail.iter().map(|s| (s.est.q_y, 0.0)));
    println!(
        "still: v mean {:.2e} max {:.2e}, ω max {:.2e}, q_y rms {:.2e} max {:.2e}",
        v.mean, v.max, w.max, q.rms, q.max
    );
    // v carries r·b_y = −0.0002 m/s of the gyro bias.
    assert!(
        (v.mean - cfg.robot.r * sn.imu_rate_bias[1]).abs() < 1e-4,
        "{v:?}"
    );
    assert!(v.max < 3e-3 && w.max < 1e-2, "{v:?} {w:?}");
    assert!(q.max < 0.02 && q.rms < 0.006, "{q:?}");
    // Standing upright carries no information on the bag: the identifier's prior, not
    // confident.
    for s in tail {
        assert_eq!(s.est.payload_mass, 0.5 * cfg.payload.max_mass);
        assert_eq!(s.est.payload_std, cfg.payload.identifier.prior_std);
        assert!(!s.est.has(estimate_valid::PAYLOAD_MASS));
    }
}

/// Fits the pitch estimate over whole periods; returns (amplitude ratio, phase [deg], offset).
fn pitch_fit(samples: &[Sample], a: f64, f: f64) -> (f64, f64, f64) {
    let ts: Vec<f64> = samples.iter().map(|s| s.truth.t).collect();
    let ys: Vec<f64> = samples.iter().map(|s| s.est.pitch).collect();
    let (amp, phase, offset) = fit_sine(&ts, &ys, f);
    (amp / a, phase.to_degrees(), offset)
}

#[test]
fn pitch_sinusoid_standing() {
    let cfg = config();
    let (a, f) = (0.05, 1.0);
    let mut synth = Synth::new(&cfg, 11);
    let samples = run(
        &mut synth,
        |t| Truth::at(t).with_pitch_sine(a, f, 0.0),
        5000,
    );
    let tail = from(&samples, 4.0); // 6 whole periods
    let (ratio, phase, offset) = pitch_fit(tail, a, f);
    let err = errors(tail.iter().map(|s| (s.est.pitch - offset, s.truth.psi)));
    // Without the lever-arm compensation the accelerometer tilt would swing by l·A·(2πf)²/g.
    let l = cfg.plant.roll_axis_height;
    let uncompensated = l * a * (TAU * f).powi(2) / cfg.robot.g;
    println!(
        "pitch 1 Hz ±{a}: amplitude ratio {ratio:.4}, phase {phase:+.3}°, offset {offset:.5}, \
         err rms {:.2e} max {:.2e} (lever arm uncompensated: ±{uncompensated:.4} rad of tilt)",
        err.rms, err.max
    );
    assert!((ratio - 1.0).abs() < 0.01, "{ratio}");
    assert!(phase.abs() < 0.5, "{phase}");
    assert!(offset.abs() < 7e-3, "{offset}");
    assert!(err.max < 2.5e-3, "{err:?}");
    // The wheels turn by −ψ relative to the base; v must not see it.
    let v = errors(tail.iter().map(|s| (s.est.v, 0.0)));
    println!("pitch 1 Hz: v err max {:.2e}", v.max);
    assert!(v.max < 3e-3, "{v:?}");
    assert!(tail.iter().all(|s| s.est.header.is_valid()));
}

#[test]
fn pitch_sinusoid_while_driving_back_and_forth() {
    let cfg = config();
    // v = 0.5 sin(2π 0.5 t): v̇ up to 1.57 m/s² (an uncompensated tilt error of 0.16 rad).
    let (a, f) = (0.03, 2.0);
    let mut synth = Synth::new(&cfg, 12);
    let motion = |t| {
        Truth::at(t)
            .with_pitch_sine(a, f, 0.4)
            .with_speed_sine(0.5, 0.5)
    };
    let samples = run(&mut synth, motion, 5000);
    let tail = from(&samples, 4.0);
    let (ratio, phase, offset) = pitch_fit(tail, a, f);
    let phase = phase - 0.4f64.to_degrees();
    let err = errors(tail.iter().map(|s| (s.est.pitch - offset, s.truth.psi)));
    let v = errors(tail.iter().map(|s| (s.est.v, s.truth.v)));
    let (v_lag, _) = best_lag(tail, |e| e.v, |t| motion(t).v, 0.02);
    println!(
        "pitch 2 Hz ±{a} + v 0.5 m/s at 0.5 Hz: amplitude ratio {ratio:.4}, phase {phase:+.3}°, \
         offset {offset:.5}, err rms {:.2e} max {:.2e}; v err rms {:.2e} max {:.2e}, lag {:.1} ms",
        err.rms,
        err.max,
        v.rms,
        v.max,
        v_lag * 1e3
    );
    assert!((ratio - 1.0).abs() < 0.01, "{ratio}");
    assert!(phase.abs() < 1.0, "{phase}");
    assert!(err.max < 3e-3, "{err:?}");
    assert!(v.max < 0.01, "{v:?}");
}

#[test]
fn steady_turn() {
    let cfg = config();
    let (v, omega) = (1.667, 1.766);
    // θ at the MPC's bound (the conventional (5) would ask for −0.35), base pitched 0.01 rad.
    let theta = cfg.mpc.bounds.theta_ref_min;
    let motion = |t| Truth {
        v,
        omega,
        theta,
        psi: 0.01,
        ..Truth::at(t)
    };
    let mut synth = Synth::new(&cfg, 13);
    synth.jitter_ns = 300_000.0; // ±0.3 ms of publish jitter on the stamps
    let samples = run(&mut synth, motion, 1500);
    assert!(samples[51..].iter().all(|s| s.est.header.is_valid()));
    let tail = from(&samples, 0.5);
    let truth = motion(0.0);
    let ev = errors(tail.iter().map(|s| (s.est.v, v)));
    let ew = errors(tail.iter().map(|s| (s.est.omega, omega)));
    let ea = errors(tail.iter().map(|s| (s.est.lateral_accel, v * omega)));
    let ep = errors(tail.iter().map(|s| (s.est.pitch, 0.01)));
    let eq = errors(tail.iter().map(|s| (s.est.q_y, truth.q_y(&cfg))));
    let et = errors(tail.iter().map(|s| (s.est.tau, truth.tau(&cfg))));
    let ed = errors(tail.iter().map(|s| (s.est.theta_dot, 0.0)));
    println!(
        "turn v {v} ω {omega} θ {theta}: v err mean {:.2e} max {:.2e}; ω mean {:.2e} max {:.2e}; \
         v·ω ({:.3}) mean {:.2e} max {:.2e}; pitch mean {:.2e} max {:.2e}; θ̇ max {:.2e}; \
         q_y ({:.4}) mean {:.2e} max {:.2e}; τ max {:.3}",
        ev.mean,
        ev.max,
        ew.mean,
        ew.max,
        v * omega,
        ea.mean,
        ea.max,
        ep.mean,
        ep.max,
        ed.max,
        truth.q_y(&cfg),
        eq.mean,
        eq.max,
        et.max
    );
    // v carries r·b_y of the gyro bias; the rest is encoder noise after a 30 Hz low-pass.
    assert!(ev.max < 3e-3, "{ev:?}");
    assert!(ew.max < 0.01, "{ew:?}");
    assert!(ea.max < 0.02, "{ea:?}");
    // De-rolled by θ = −0.24: the pitch still sees only the biases (≤ 7 mrad).
    assert!(ep.max < 7.5e-3, "{ep:?}");
    assert!(eq.max < 0.02 && eq.mean.abs() < 2e-3, "{eq:?}");
    assert!(et.max < 0.1, "{et:?}");
}

#[test]
fn roll_step_in_a_turn() {
    let cfg = config();
    let (v, omega) = (1.667, 1.766);
    let (to, t0, dur) = (cfg.mpc.bounds.theta_ref_min, 1.0, 0.4);
    let motion = move |t| {
        Truth {
            v,
            omega,
            ..Truth::at(t)
        }
        .with_roll_step(to, t0, dur)
    };
    let mut synth = Synth::new(&cfg, 14);
    let samples = run(&mut synth, motion, 1500);
    let window = &from(&samples, 0.8)[..500]; // 0.8 .. 1.8 s
    let th = errors(window.iter().map(|s| (s.est.theta, s.truth.theta)));
    let thd = errors(window.iter().map(|s| (s.est.theta_dot, s.truth.theta_dot)));
    let thdd = errors(
        window
            .iter()
            .map(|s| (s.est.theta_ddot, s.truth.theta_ddot)),
    );
    let (thd_lag, thd_rms) = best_lag(window, |e| e.theta_dot, |t| motion(t).theta_dot, 0.03);
    let (thdd_lag, thdd_rms) = best_lag(window, |e| e.theta_ddot, |t| motion(t).theta_ddot, 0.03);
    let q = errors(window.iter().map(|s| (s.est.q_y, s.truth.q_y(&cfg))));
    let peak_q = window
        .iter()
        .map(|s| s.truth.q_y(&cfg).abs())
        .fold(0.0, f64::max);
    let peak_thdd = window
        .iter()
        .map(|s| s.truth.theta_ddot.abs())
        .fold(0.0, f64::max);
    let pitch = errors(window.iter().map(|s| (s.est.pitch, 0.0)));
    println!(
        "roll step 0 → {to} in {dur} s at v {v} ω {omega}: θ err max {:.2e}; \
         θ̇ err rms {:.2e} max {:.2e}, best lag {:.1} ms (rms {:.2e}); \
         θ̈ (peak {peak_thdd:.2}) err rms {:.3} max {:.3}, best lag {:.1} ms (rms {:.3}); \
         q_y (peak {peak_q:.4}) err rms {:.2e} max {:.2e}; pitch max {:.2e}",
        th.max,
        thd.rms,
        thd.max,
        thd_lag * 1e3,
        thd_rms,
        thdd.rms,
        thdd.max,
        thdd_lag * 1e3,
        thdd_rms,
        q.rms,
        q.max,
        pitch.max
    );
    assert!(th.max < 6e-4, "{th:?}");
    assert!(thd.max < 0.02 && thd_lag <= 1.5e-3, "{thd:?} {thd_lag}");
    // θ̈: the two 20 Hz-cascade stages delay by 2·(1 − k)/k·dt = 8.4 ms, the backward
    // difference by dt/2: 9.4 ms. Shifted by it, what is left is noise.
    assert!((0.008..=0.011).contains(&thdd_lag), "{thdd_lag}");
    assert!(thdd_rms < 0.2, "{thdd_rms}");
    // The error itself is that delay times the profile's jerk (60·Θ/T³ = 225 rad/s³ at the
    // ends): ≈ 2.1 rad/s², and q_y's share of it by (3), ∂q_y/∂θ̈ ≈ 0.019 m per rad/s².
    assert!(thdd.max < 2.3, "{thdd:?}");
    assert!(q.max < 0.045 && q.rms < 0.015, "{q:?}");
    assert!(pitch.max < 7.5e-3, "{pitch:?}");
}

#[test]
fn roll_sinusoid() {
    let cfg = config();
    let (a, f) = (0.1, 1.5);
    let motion = move |t| Truth::at(t).with_roll_sine(a, f);
    let mut synth = Synth::new(&cfg, 15);
    let samples = run(&mut synth, motion, 3000);
    let tail = from(&samples, 2.0); // 6 whole periods
    let ts: Vec<f64> = tail.iter().map(|s| s.truth.t).collect();
    let w = TAU * f;
    let fit = |get: fn(&Sample) -> f64, amp: f64, phase0: f64| {
        let ys: Vec<f64> = tail.iter().map(get).collect();
        let (amp_fit, phase, _) = fit_sine(&ts, &ys, f);
        // Wrapped into (−π, π]: the lag is a fraction of a period.
        let lag = -(phase - phase0 + TAU / 2.0).rem_euclid(TAU) + TAU / 2.0;
        let lag = lag / w; // s
        (amp_fit / amp, lag)
    };
    let (r_th, lag_th) = fit(|s| s.est.theta, a, 0.0);
    let (r_thd, lag_thd) = fit(|s| s.est.theta_dot, a * w, TAU / 4.0);
    let (r_thdd, lag_thdd) = fit(|s| s.est.theta_ddot, a * w * w, TAU / 2.0);
    let pitch = errors(tail.iter().map(|s| (s.est.pitch, 0.0)));
    let q = errors(tail.iter().map(|s| (s.est.q_y, s.truth.q_y(&cfg))));
    println!(
        "roll 1.5 Hz ±{a}: θ ratio {r_th:.4} lag {:.2} ms; θ̇ ratio {r_thd:.4} lag {:.2} ms; \
         θ̈ ratio {r_thdd:.4} lag {:.2} ms; q_y err rms {:.2e} max {:.2e}; pitch max {:.2e}",
        lag_th * 1e3,
        lag_thd * 1e3,
        lag_thdd * 1e3,
        q.rms,
        q.max,
        pitch.max
    );
    assert!((r_th - 1.0).abs() < 2e-3 && lag_th.abs() < 2e-4);
    assert!((r_thd - 1.0).abs() < 5e-3 && lag_thd.abs() < 1e-3);
    // Two stages with T = 0.644/(2π·20 Hz) at 1.5 Hz: |H| = 1/(1 + (ωT)²) = 0.9977; delay
    // 2·(1 − k)/k·dt + dt/2 = 9.4 ms.
    assert!((r_thdd - 0.9977).abs() < 0.005, "{r_thdd}");
    assert!((0.0085..0.0100).contains(&lag_thdd), "{lag_thdd}");
    // The roll does not leak into the pitch (de-rolled IMU): the biases' 6 mrad only.
    assert!(pitch.max < 7.5e-3, "{pitch:?}");
    // q_y: θ̈'s 9.4 ms delay at 1.5 Hz is 5.1° of an 8.9 rad/s² swing: ±0.78 rad/s², ±15 mm.
    assert!(q.max < 0.025, "{q:?}");
}

/// The identifier is told which steps were irregular: a SYNC 1.5 ms late makes two (its own
/// interval off by 1.5 ms, the next), a lost frame one (2 periods); SYNCs on their period
/// (the quantised, jittered frames of the shipped sensors) none. Logged at most once a second
/// of frame time, with the irregular steps since the last line; the status reads held (when
/// not confident) for HELD_FOR_S after each.
#[test]
fn the_identifier_is_told_of_irregular_sync_intervals() {
    use porter_estimator::EstimatorEvent;
    let cfg = config();
    let mut synth = Synth::new(&cfg, 7);
    let mut est = porter_estimator::Estimator::new(&cfg);
    let dt = synth.period_s();
    let motion = |t: f64| Truth::at(t).with_roll_sine(0.02, 1.0);
    let second = (1.0 / dt).round() as u64;
    let (late_1, lost, late_2) = (300, 400, 300 + 2 * second);
    let mut held = Vec::new();
    let mut statuses = Vec::new();
    for k in 0..late_2 + 100 {
        if k == lost {
            continue;
        }
        let mut frame = synth.frame(k, &motion(k as f64 * dt));
        if k == late_1 || k == late_2 {
            frame.sync_stamp_ns += 1_500_000;
        }
        let out = est.update(&frame);
        statuses.push((k, out.payload_status().unwrap()));
        while let Some(e) = est.pop_event() {
            if let EstimatorEvent::IdentifierHeld {
                irregular_steps, ..
            } = e
            {
                held.push((k, irregular_steps));
            }
        }
        let want = match k {
            _ if k < late_1 => 0,
            _ if k == late_1 => 1,
            _ if k <= lost => 2,
            _ if k < late_2 => 3,
            _ if k == late_2 => 4,
            _ => 5,
        };
        assert_eq!(est.payload().irregular_steps(), want, "frame {k}");
    }
    assert_eq!(held, [(late_1, 1), (late_2, 3)]);
    // The published status: held (unless confident) for HELD_FOR_S after each irregular step
    // (the last of the burst: the step after the lost frame), never before the first or in
    // the regular second before the next.
    let held_frames = (porter_estimator::payload::HELD_FOR_S / dt).round() as u64;
    let held_at = |k: u64| {
        statuses
            .iter()
            .find(|(j, _)| *j == k)
            .map(|(_, s)| *s == PayloadStatus::Held)
            .unwrap()
    };
    // At late_1 the bag is not identified (forgotten standing still at that frame); by late_2
    // it is again, and a confident estimate stays confident while held.
    assert!(held_at(late_1), "{statuses:?}");
    for &(k, s) in &statuses {
        // Held from the step after the lost frame (k = lost + 1) until HELD_FOR_S later: the
        // last frame or two at that edge go either way by the sum of the steps' rounding.
        let window = (late_1..lost + held_frames - 1).contains(&k) || k >= late_2;
        let edge = (lost + held_frames - 1..=lost + held_frames).contains(&k);
        match s {
            PayloadStatus::Held => assert!(window || edge, "frame {k}: held"),
            PayloadStatus::Confident => {}
            other => assert!(!window, "frame {k}: {other}"),
        }
    }
    let count = |s| statuses.iter().filter(|(_, x)| *x == s).count();
    println!(
        "statuses: {} identifying, {} held, {} confident of {} frames",
        count(PayloadStatus::Identifying),
        count(PayloadStatus::Held),
        count(PayloadStatus::Confident),
        statuses.len()
    );
}
