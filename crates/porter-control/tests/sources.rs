//! Reference-source switching, the fallback's limits, and the enable/limit guarantees, on
//! synthetic estimates (no plant).

mod common;

use common::estimate;
use porter_control::tuning::{motion_command, mpc_reference};
use porter_control::{Controller, ReferenceSource};
use porter_model::{q_y_nonlinear, tau_nonlinear, theta_ref_conventional};
use porter_topics::{StateEstimate, estimate_valid};

const MS: u64 = 1_000_000;
const T0: u64 = 10_000 * MS;

/// Control step k of a turn at (v_ref, ω_refc), 2 ms apart from T0, the motion command
/// renewed every 80 ms: the estimate `e` stamped for it.
fn turn_step(c: &mut Controller, e: &mut StateEstimate, k: u64, (v, w_c): (f64, f64)) {
    let now = T0 + 2 * MS * k;
    if k.is_multiple_of(40) {
        c.on_motion(now, &motion_command(now, v, w_c));
    }
    e.header.stamp_ns = now;
    e.sensor_stamp_ns = now;
    e.sensor_seq = k + 1;
    let _ = c.on_estimate(now, e);
}

#[test]
fn fallback_limits_from_the_bounds() {
    let cfg = common::cfg();
    let mut c = Controller::new(&cfg);
    let f = c.fallback();
    let ramp = f.ramp();
    // (6) on a ramp: lag (2ζ_r + 1)/ω_r = 2.9/(4π) = 0.2308 s; impulse-response peak.
    let lag = (2.0 * cfg.roll_loop.zeta_r + 1.0) / cfg.roll_loop.omega_r;
    assert!((ramp.lag - lag).abs() < 1e-3, "{} vs {lag}", ramp.lag);
    let v = cfg.scenario.v_ref;
    let w_max = f.omega_max(v);
    let alpha = f.omega_rate(v);
    let (q, tau) = f.steady(v, w_max);
    eprintln!(
        "lag {:.4} s, θ̈ peak/slope {:.3} 1/s; at v = {v}: |ω_ref| ≤ {w_max:.3} rad/s \
         (steady q_y {q:.4} m, τ {tau:.3} N m), α = {alpha:.3} rad/s², v slew {:.3} m/s²",
        ramp.lag, ramp.theta_ddot_peak, f.v_accel
    );
    // The steady turn at the limit uses 80 % of a bound, not more.
    let qm = 0.8 * cfg.mpc.bounds.q_y_max;
    let tm = 0.8 * cfg.mpc.bounds.tau_max;
    assert!(q.abs() <= qm + 1e-12 && tau.abs() <= tm + 1e-12);
    assert!(
        q.abs() > qm - 0.002 || tau.abs() > tm - 0.3,
        "the limit is tight"
    );
    // Fig. 7's 0.3 g turn is reachable by the fallback, only slower.
    assert!(w_max >= cfg.scenario.omega_refc_fig7, "{w_max}");
    assert!((0.3..3.0).contains(&alpha), "{alpha}");
    // Slower travel allows a faster ω ramp (α ∝ 1/v).
    assert!(f.omega_rate(0.5 * v) > 1.9 * alpha);
}

/// The conventional fallback turning 0 → 1.766 rad/s at 1.667 m/s with ideal inner loops
/// (ω = ω_ref, θ = the (6) model the controller runs): (3) and (27) stay inside the MPC bounds.
#[test]
fn fallback_turn_stays_inside_the_bounds() {
    let cfg = common::cfg();
    let mut c = Controller::new(&cfg);
    let (v, w_c) = (cfg.scenario.v_ref, cfg.scenario.omega_refc_fig7);
    let mut e = estimate(T0, 1);
    e.v = v;
    c.on_motion(T0, &motion_command(T0, v, w_c));
    let (mut q_peak, mut tau_peak, mut t90) = (0.0f64, 0.0f64, None);
    for k in 0..2500u64 {
        turn_step(&mut c, &mut e, k, (v, w_c));
        assert_eq!(c.source(), ReferenceSource::Conventional);
        let t = c.terms();
        let q = q_y_nonlinear(&cfg.robot, v, t.omega_ref, t.theta_d, t.theta_ddot_d);
        let tau = tau_nonlinear(&cfg.robot, v, t.omega_ref, t.theta_d, t.theta_ddot_d);
        q_peak = q_peak.max(q.abs());
        tau_peak = tau_peak.max(tau.abs());
        if t90.is_none() && t.omega_ref >= 0.9 * w_c {
            t90 = Some(k as f64 * 0.002);
        }
        // The ideal loops: ω follows ω_ref, θ follows (6).
        e.omega = t.omega_ref;
        e.theta = t.theta_d;
        e.theta_dot = t.theta_dot_d;
    }
    let t = c.terms();
    eprintln!(
        "fallback turn: peak |q_y| {q_peak:.4} m, peak |τ| {tau_peak:.3} N m, t90 {t90:?} s, \
         final ω_ref {:.3}, θ_ref {:.4} (5 unclamped {:.4})",
        t.omega_ref,
        t.theta_ref,
        theta_ref_conventional(&cfg.robot, v, w_c)
    );
    assert!(q_peak <= cfg.mpc.bounds.q_y_max, "{q_peak}");
    assert!(tau_peak <= cfg.mpc.bounds.tau_max, "{tau_peak}");
    assert!((t.omega_ref - w_c).abs() < 1e-9);
    assert_eq!(
        t.theta_ref, cfg.mpc.bounds.theta_ref_min,
        "(5) clamped to (20)"
    );
}

#[test]
fn source_switches_at_the_staleness_limits() {
    let cfg = common::cfg();
    let mut c = Controller::new(&cfg);
    let ref_stale = (cfg.control.reference_stale_samples * cfg.mpc.ts() * 1e9) as u64;
    let motion_stale = (cfg.control.motion_stale * 1e9) as u64;
    let mut seq = 0;
    let mut at = |c: &mut Controller, now: u64| {
        seq += 1;
        let cmd = c.on_estimate(now, &estimate(now, seq));
        assert_eq!(cmd.enable, 1);
        assert_eq!(cmd.sensor_seq, seq);
        c.source()
    };
    assert_eq!(at(&mut c, T0), ReferenceSource::Stopping);
    assert_eq!(c.reason(), "no motion command");
    c.on_motion(T0, &motion_command(T0, 1.0, 0.5));
    assert_eq!(at(&mut c, T0 + 2 * MS), ReferenceSource::Conventional);
    assert_eq!(c.reason(), "no MPC reference");
    let r0 = T0 + 4 * MS;
    c.on_reference(r0, &mpc_reference(r0, -0.05, 0.3));
    assert_eq!(at(&mut c, r0), ReferenceSource::Mpc);
    assert_eq!(c.terms().omega_ref, 0.3);
    assert_eq!(c.terms().theta_ref, -0.05);
    // Held between samples, up to reference_stale_samples × Ts (240 ms) ...
    assert_eq!(at(&mut c, r0 + ref_stale), ReferenceSource::Mpc);
    assert_eq!(c.terms().omega_ref, 0.3);
    // ... and one nanosecond later: the conventional (5), ω_ref ramping from where it was.
    c.on_motion(r0 + ref_stale, &motion_command(r0 + ref_stale, 1.0, 0.5));
    assert_eq!(
        at(&mut c, r0 + ref_stale + 1),
        ReferenceSource::Conventional
    );
    assert_eq!(c.reason(), "MPC reference stale");
    let w = c.terms().omega_ref;
    assert!(w > 0.3 && w < 0.31, "rate-limited from 0.3 toward 0.5: {w}");
    // An invalid reference switches at once.
    let r1 = r0 + ref_stale + 2 * MS;
    c.on_reference(r1, &mpc_reference(r1, -0.05, 0.3));
    assert_eq!(at(&mut c, r1), ReferenceSource::Mpc);
    let mut bad = mpc_reference(r1 + MS, -0.05, 0.3);
    bad.header.valid = 0;
    c.on_reference(r1 + MS, &bad);
    assert_eq!(at(&mut c, r1 + 2 * MS), ReferenceSource::Conventional);
    assert_eq!(c.reason(), "MPC reference invalid");
    let mut nan = mpc_reference(r1 + 3 * MS, f64::NAN, 0.3);
    c.on_reference(r1 + 3 * MS, &mpc_reference(r1 + 3 * MS, -0.05, 0.3));
    assert_eq!(at(&mut c, r1 + 3 * MS), ReferenceSource::Mpc);
    nan.header.stamp_ns = r1 + 4 * MS;
    c.on_reference(r1 + 4 * MS, &nan);
    assert_eq!(at(&mut c, r1 + 4 * MS), ReferenceSource::Conventional);
    // The motion command ages: fresh up to motion_stale, then stopping, even with a fresh MPC.
    let m0 = r1 + 5 * MS;
    c.on_motion(m0, &motion_command(m0, 1.0, 0.5));
    c.on_reference(m0, &mpc_reference(m0, -0.05, 0.3));
    assert_eq!(at(&mut c, m0), ReferenceSource::Mpc);
    c.on_reference(
        m0 + motion_stale,
        &mpc_reference(m0 + motion_stale, -0.05, 0.3),
    );
    assert_eq!(at(&mut c, m0 + motion_stale), ReferenceSource::Mpc);
    assert_eq!(at(&mut c, m0 + motion_stale + 1), ReferenceSource::Stopping);
    assert_eq!(c.reason(), "motion command stale");
    // A fresh motion command brings the MPC back.
    let m1 = m0 + motion_stale + 2 * MS;
    c.on_motion(m1, &motion_command(m1, 1.0, 0.5));
    assert_eq!(at(&mut c, m1), ReferenceSource::Mpc);
}

#[test]
fn stopping_ramps_v_and_omega_to_zero() {
    let cfg = common::cfg();
    let mut c = Controller::new(&cfg);
    let mut e = estimate(T0, 1);
    c.on_motion(T0, &motion_command(T0, 1.667, 1.0));
    // Start moving (the estimate says so) in the conventional mode.
    e.v = 1.667;
    e.omega = 1.0;
    let _ = c.on_estimate(T0, &e);
    assert_eq!(c.source(), ReferenceSource::Conventional);
    assert!((c.terms().v_ref - 1.667).abs() < 1e-12, "bumpless start");
    let stale = (cfg.control.motion_stale * 1e9) as u64;
    let a_v = c.fallback().v_accel;
    let alpha = c.fallback().omega_rate(1.667);
    let mut k = 0u64;
    let mut stop_v = None;
    let mut stop_w = None;
    let mut prev = (1.667f64, 1.0f64);
    let mut stopping_since = None;
    while k < 5000 {
        k += 1;
        let now = T0 + 2 * MS * k;
        e.header.stamp_ns = now;
        e.sensor_stamp_ns = now;
        e.sensor_seq = k + 1;
        let cmd = c.on_estimate(now, &e);
        assert_eq!(cmd.enable, 1, "balancing while it stops");
        if now <= T0 + stale {
            assert_eq!(c.source(), ReferenceSource::Conventional);
            prev = (c.terms().v_ref, c.terms().omega_ref);
            continue;
        }
        assert_eq!(c.source(), ReferenceSource::Stopping);
        let since = *stopping_since.get_or_insert(k);
        let k = k - since + 1;
        let t = *c.terms();
        // Never faster than the limits.
        assert!(prev.0 - t.v_ref <= a_v * 0.002 + 1e-12);
        // α grows as v falls (∝ 1/v): check against the rate at this step's v_ref.
        let alpha_now = c.fallback().omega_rate(t.v_ref);
        assert!(alpha_now >= alpha);
        assert!(prev.1 - t.omega_ref <= alpha_now * 0.002 + 1e-12);
        prev = (t.v_ref, t.omega_ref);
        if stop_v.is_none() && t.v_ref == 0.0 {
            stop_v = Some(k as f64 * 0.002);
        }
        if stop_w.is_none() && t.omega_ref == 0.0 {
            stop_w = Some(k as f64 * 0.002);
        }
    }
    let (tv, tw) = (stop_v.unwrap(), stop_w.unwrap());
    eprintln!("stopping: v_ref 0 after {tv:.3} s (a = {a_v:.3} m/s²), ω_ref 0 after {tw:.3} s");
    assert!((tv - 1.667 / a_v).abs() < 0.01, "{tv}");
    assert!(tw <= 1.0 / alpha + 0.01, "{tw}");
    assert_eq!(c.terms().theta_ref, 0.0);
}

/// Silent until the first enabled command, then a command for every estimate: the disabled
/// ones at start-up would latch canio's quick stop (Controller::step).
#[test]
fn control_is_silent_until_its_first_enabled_command() {
    let cfg = common::cfg();
    let mut c = Controller::new(&cfg);
    c.on_motion(T0, &motion_command(T0, 0.0, 0.0));
    let mut invalid = estimate(T0, 1);
    invalid.header.valid = 0;
    for k in 0..3 {
        let now = T0 + 2 * MS * k;
        let mut e = invalid;
        e.sensor_seq = 1 + k;
        assert_eq!(
            c.step(now, &e),
            None,
            "estimate {k} (invalid) before arming"
        );
        assert!(!c.armed());
    }
    let now = T0 + 6 * MS;
    let mut good = estimate(now, 4);
    good.theta = 0.05;
    let first = c
        .step(now, &good)
        .expect("the first enabled command goes out");
    assert_eq!((first.enable, first.sensor_seq), (1, 4));
    assert!(c.armed());
    // From then on the disabled ones go out too: zero torque, not silence.
    let now = now + 2 * MS;
    let mut e = invalid;
    e.sensor_seq = 5;
    let cmd = c
        .step(now, &e)
        .expect("armed: every estimate gets a command");
    assert_eq!(
        (cmd.enable, cmd.posture_torque, cmd.sensor_seq),
        (0, 0.0, 5)
    );
    assert!(c.armed());
}

#[test]
fn a_bad_estimate_disables_with_zero_torque() {
    let cfg = common::cfg();
    let mut c = Controller::new(&cfg);
    c.on_motion(T0, &motion_command(T0, 0.0, 0.0));
    let mut e = estimate(T0, 1);
    e.pitch = 0.1;
    e.theta = 0.05;
    let ok = c.on_estimate(T0, &e);
    assert_eq!(ok.enable, 1);
    assert!(
        ok.wheel_left_torque.abs() > 1.0,
        "a leaning robot gets torque"
    );
    let stale_ns = (cfg.control.estimate_stale_periods / cfg.can.control_rate_hz * 1e9) as u64;
    type Spoil = Box<dyn Fn(&mut StateEstimate)>;
    let cases: [(&str, Spoil, u64); 6] = [
        ("header invalid", Box::new(|e| e.header.valid = 0), 0),
        (
            "validity bit missing",
            Box::new(|e| e.validity &= !estimate_valid::PITCH),
            0,
        ),
        ("NaN pitch", Box::new(|e| e.pitch = f64::NAN), 0),
        (
            "inf theta_dot",
            Box::new(|e| e.theta_dot = f64::INFINITY),
            0,
        ),
        ("stale", Box::new(|_| {}), stale_ns + 1),
        ("NaN v", Box::new(|e| e.v = f64::NAN), 0),
    ];
    for (i, (what, spoil, age)) in cases.iter().enumerate() {
        let now = T0 + 2 * MS * (2 * i as u64 + 1);
        let mut bad = e;
        bad.header.stamp_ns = now - age;
        bad.sensor_seq = 100 + i as u64;
        spoil(&mut bad);
        let cmd = c.on_estimate(now, &bad);
        assert_eq!(cmd.enable, 0, "{what}");
        assert_eq!(
            (
                cmd.wheel_left_torque,
                cmd.wheel_right_torque,
                cmd.posture_torque
            ),
            (0.0, 0.0, 0.0),
            "{what}"
        );
        assert_eq!(cmd.sensor_seq, 100 + i as u64, "{what}");
        assert_eq!(c.source(), ReferenceSource::Disabled, "{what}");
        // Exactly at the limit it is still fresh; a good estimate re-enables.
        let now = now + 2 * MS;
        let mut good = e;
        good.header.stamp_ns = now - stale_ns;
        let cmd = c.on_estimate(now, &good);
        assert_eq!(cmd.enable, 1, "after {what}");
    }
}

#[test]
fn torques_never_exceed_the_limits() {
    let cfg = common::cfg();
    let mut c = Controller::new(&cfg);
    let (wl, pl) = (
        cfg.control.wheel_torque_limit,
        cfg.control.posture_torque_limit,
    );
    // A deterministic sweep of wild states and references (xorshift).
    let mut s = 0x9e37_79b9_7f4a_7c15u64;
    let mut rnd = move |scale: f64| {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        ((s >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0) * scale
    };
    let mut e = estimate(T0, 1);
    let mut max = (0.0f64, 0.0f64);
    for k in 0..20_000u64 {
        let now = T0 + 2 * MS * k;
        if k % 40 == 0 {
            c.on_motion(now, &motion_command(now, rnd(3.0), rnd(4.0)));
            if k % 80 == 0 {
                c.on_reference(now, &mpc_reference(now, rnd(0.5), rnd(4.0)));
            }
        }
        e.header.stamp_ns = now;
        e.sensor_stamp_ns = now;
        e.sensor_seq = k + 1;
        e.v = rnd(3.0);
        e.omega = rnd(4.0);
        e.pitch = rnd(0.6);
        e.pitch_rate = rnd(5.0);
        e.theta = rnd(0.35);
        e.theta_dot = rnd(5.0);
        let cmd = c.on_estimate(now, &e);
        assert!(cmd.torques_finite());
        assert_eq!(cmd.enable, 1);
        max.0 = max.0.max(
            cmd.wheel_left_torque
                .abs()
                .max(cmd.wheel_right_torque.abs()),
        );
        max.1 = max.1.max(cmd.posture_torque.abs());
    }
    assert!(max.0 <= wl && max.1 <= pl, "{max:?}");
    assert_eq!(max.0, wl, "the sweep reaches the wheel limit");
    assert_eq!(max.1, pl, "and the posture limit");
}

fn safety(level: porter_topics::SafetyLevel, reset_count: u32) -> porter_topics::SafetyState {
    let mut s = porter_topics::SafetyState {
        reset_count,
        ..Default::default()
    };
    s.set_level(level);
    s.header.set_valid(true);
    s
}

/// The watchdog's level narrows the source while fresh; a stale one adds nothing; an accepted
/// reset bumps `fault_reset_request` once.
#[test]
fn the_safety_state_narrows_the_source_and_a_reset_bumps_the_counter() {
    use porter_topics::SafetyLevel as L;
    let cfg = common::cfg();
    let mut c = Controller::new(&cfg);
    let k = core::cell::Cell::new(0u64);
    let step = |c: &mut Controller, level: Option<L>, resets: u32| {
        k.set(k.get() + 1);
        let k = k.get();
        let now = T0 + 2 * MS * k;
        c.on_motion(now, &motion_command(now, 1.0, 0.5));
        c.on_reference(now, &mpc_reference(now, -0.05, 0.5));
        if let Some(l) = level {
            c.on_safety(now, &safety(l, resets));
        }
        c.on_estimate(now, &estimate(now, k))
    };
    let cmd = step(&mut c, Some(L::Ok), 0);
    assert_eq!(c.source(), ReferenceSource::Mpc);
    assert_eq!(cmd.fault_reset_request, 0);
    step(&mut c, Some(L::Degraded), 0);
    assert_eq!(c.source(), ReferenceSource::Conventional);
    assert_eq!(c.reason(), "safety state DEGRADED");
    // DEGRADED for the bag's estimate: the MPC plans robust, control keeps it; for the MPC,
    // (5).
    let now = T0 + 2 * MS * (k.get() + 1);
    let mut s = safety(L::Degraded, 0);
    s.set_reason(porter_topics::SafetyReason::PayloadEstimateFault);
    c.on_safety(now, &s);
    c.on_motion(now, &motion_command(now, 1.0, 0.5));
    c.on_reference(now, &mpc_reference(now, -0.05, 0.5));
    c.on_estimate(now, &estimate(now, k.get() + 1));
    assert_eq!(c.source(), ReferenceSource::Mpc);
    assert_eq!(
        c.reason(),
        "safety state DEGRADED for the bag estimate: the MPC plans robust"
    );
    let now = T0 + 2 * MS * (k.get() + 2);
    s.set_reason(porter_topics::SafetyReason::MpcFailing);
    c.on_safety(now, &s);
    c.on_estimate(now, &estimate(now, k.get() + 2));
    assert_eq!(c.source(), ReferenceSource::Conventional);
    k.set(k.get() + 2);
    step(&mut c, Some(L::SafeStop), 0);
    assert_eq!(c.source(), ReferenceSource::Stopping);
    let cmd = step(&mut c, Some(L::Emergency), 0);
    assert_eq!(c.source(), ReferenceSource::Disabled);
    assert_eq!(c.reason(), "safety state EMERGENCY");
    assert!(!cmd.is_enabled());
    assert_eq!(cmd.wheel_left_torque, 0.0);
    // The reset: the count grows by one, the commands carry a new request counter.
    let cmd = step(&mut c, Some(L::Ok), 1);
    assert_eq!(c.source(), ReferenceSource::Mpc);
    assert!(cmd.is_enabled());
    assert_eq!(cmd.fault_reset_request, 1);
    let cmd = step(&mut c, Some(L::Ok), 1);
    assert_eq!(cmd.fault_reset_request, 1, "once per accepted reset");
    // EMERGENCY, then no safety state for longer than its deadline (50 ms): control keeps
    // its own choice (canio quick-stops on a stale safety state by itself).
    step(&mut c, Some(L::Emergency), 1);
    assert_eq!(c.source(), ReferenceSource::Disabled);
    for _ in 0..30 {
        step(&mut c, None, 1);
    }
    assert_eq!(c.source(), ReferenceSource::Mpc);
}

/// The roll reference model (6) advances by the SYNC periods the sensor frames count, not by
/// their publication stamps. The pattern is the one recorded on the instruction-count rig: a
/// cycle closed incomplete is published at the next SYNC (a period late) and its successor
/// 0.7 ms after it. Rounding the stamps stepped (6) twice, then once: one step ahead for good,
/// a 4.6 N·m posture-torque kick 44 ms after a θ_ref step.
#[test]
fn a_late_published_frame_does_not_advance_the_roll_reference_model() {
    let cfg = common::cfg();
    let period = (1e9 / cfg.can.control_rate_hz) as u64;
    let (v, w) = (cfg.scenario.v_ref, 1.5);
    let mut regular = Controller::new(&cfg);
    let mut jittered = Controller::new(&cfg);
    for c in [&mut regular, &mut jittered] {
        c.on_motion(T0, &motion_command(T0, v, w));
        c.on_reference(T0, &mpc_reference(T0, -0.19, w));
    }
    let late = 20u64;
    let mut worst = 0.0f64;
    for k in 1..=60u64 {
        let sync = T0 + k * period;
        let stamp = match k {
            _ if k == late => sync + period,
            _ if k == late + 1 => sync + period + 700_000,
            _ => sync + 200_000,
        };
        if k == 11 {
            // A θ_ref step, as when a new MPC sample arrives.
            for c in [&mut regular, &mut jittered] {
                c.on_reference(sync, &mpc_reference(sync, -0.2111, w));
            }
        }
        let mut e = estimate(sync + 200_000, k);
        e.v = v;
        let a = regular.on_estimate(sync + 200_000, &e);
        e.header.stamp_ns = stamp;
        e.sensor_stamp_ns = stamp;
        let b = jittered.on_estimate(stamp, &e);
        let (ta, tb) = (regular.terms(), jittered.terms());
        assert_eq!(
            (ta.theta_d, ta.theta_dot_d, ta.theta_ddot_d),
            (tb.theta_d, tb.theta_dot_d, tb.theta_ddot_d),
            "frame {k}: (6) advanced differently"
        );
        worst = worst.max((a.posture_torque - b.posture_torque).abs());
    }
    eprintln!("largest posture-torque difference: {worst:.3e} N·m");
    assert!(worst < 1e-9, "{worst}");
}

/// The transitions come out of the core as events, once each and in order: armed at the first
/// enabled command with the source it took, a source change per change, an accepted reset
/// with its new counter, and the shutdown's change to disabled (what the shell logs).
#[test]
fn the_core_reports_its_transitions_as_events() {
    use porter_control::ControlEvent as Ev;
    use porter_topics::SafetyLevel as L;
    let cfg = common::cfg();
    let mut c = Controller::new(&cfg);
    let mut invalid = estimate(T0, 1);
    invalid.header.valid = 0;
    assert_eq!(c.step(T0, &invalid), None);
    assert_eq!(c.pop_event(), None, "disabled from the start: no change");
    let now = T0 + 2 * MS;
    c.on_motion(now, &motion_command(now, 1.0, 0.5));
    c.on_reference(now, &mpc_reference(now, -0.05, 0.5));
    c.on_safety(now, &safety(L::Ok, 0));
    assert!(c.step(now, &estimate(now, 2)).is_some());
    assert_eq!(c.pop_event(), Some(Ev::Armed));
    assert_eq!(
        c.pop_event(),
        Some(Ev::SourceChanged {
            from: ReferenceSource::Disabled,
            to: ReferenceSource::Mpc,
            reason: c.reason(),
        })
    );
    assert_eq!(c.pop_event(), None);
    // The same source again: nothing.
    let now = now + 2 * MS;
    c.on_reference(now, &mpc_reference(now, -0.05, 0.5));
    c.step(now, &estimate(now, 3));
    assert_eq!(c.pop_event(), None);
    // DEGRADED, then the watchdog's reset (its count grows): one event each.
    let now = now + 2 * MS;
    c.on_safety(now, &safety(L::Degraded, 0));
    c.step(now, &estimate(now, 4));
    assert_eq!(
        c.pop_event(),
        Some(Ev::SourceChanged {
            from: ReferenceSource::Mpc,
            to: ReferenceSource::Conventional,
            reason: "safety state DEGRADED",
        })
    );
    c.on_safety(now, &safety(L::Degraded, 1));
    assert_eq!(
        c.pop_event(),
        Some(Ev::ResetRequested {
            fault_reset_request: 1
        })
    );
    // Two changes between pops are one, from the first source to the last; a change and its
    // undoing are none.
    let now = now + 2 * MS;
    c.on_safety(now, &safety(L::SafeStop, 1));
    c.step(now, &estimate(now, 5));
    let now = now + 2 * MS;
    c.on_safety(now, &safety(L::Emergency, 1));
    c.step(now, &estimate(now, 6));
    assert_eq!(
        c.pop_event(),
        Some(Ev::SourceChanged {
            from: ReferenceSource::Conventional,
            to: ReferenceSource::Disabled,
            reason: "safety state EMERGENCY",
        })
    );
    let now = now + 2 * MS;
    c.on_safety(now, &safety(L::Degraded, 1));
    c.step(now, &estimate(now, 7));
    c.on_safety(now, &safety(L::Emergency, 1));
    c.step(now, &estimate(now, 8));
    assert_eq!(c.pop_event(), None);
    // Shutdown from a running source: the change to disabled.
    let now = now + 2 * MS;
    c.on_safety(now, &safety(L::Ok, 1));
    c.step(now, &estimate(now, 9));
    assert!(matches!(
        c.pop_event(),
        Some(Ev::SourceChanged {
            to: ReferenceSource::Mpc,
            ..
        })
    ));
    c.final_command();
    assert_eq!(
        c.pop_event(),
        Some(Ev::SourceChanged {
            from: ReferenceSource::Mpc,
            to: ReferenceSource::Disabled,
            reason: "shutdown",
        })
    );
}

/// A reference applies when its plan starts (`sample_ns + plan_delay_ns`): one that arrives
/// early waits, θ_ref[k−1] and ω_ref[k−1] held until then; one that arrives after it applies
/// at once; an invalid one never waits.
#[test]
fn a_reference_applies_when_its_plan_starts() {
    // Published at `stamp`, sampled at `sample`, planned for a 4 ms computation delay.
    let planned = |stamp: u64, sample: u64, theta_ref: f64, omega_ref: f64| {
        let mut r = mpc_reference(stamp, theta_ref, omega_ref);
        r.sample_ns = sample;
        r.plan_delay_ns = 4 * MS;
        r
    };
    let cfg = common::cfg();
    let mut c = Controller::new(&cfg);
    c.on_motion(T0, &motion_command(T0, 1.0, 0.5));
    c.on_reference(T0, &mpc_reference(T0, -0.05, 0.3));
    let mut seq = 0;
    let mut theta_ref_at = |c: &mut Controller, now: u64| {
        seq += 1;
        c.on_estimate(now, &estimate(now, seq));
        assert_eq!(c.source(), ReferenceSource::Mpc, "{}", c.reason());
        c.terms().theta_ref
    };
    assert_eq!(theta_ref_at(&mut c, T0), -0.05);
    // Sampled at 20 ms, planned for a 4 ms delay, published after 1 ms.
    let sample = T0 + 20 * MS;
    let r = planned(sample + MS, sample, -0.10, 0.6);
    c.on_reference(sample + MS, &r);
    assert_eq!(
        theta_ref_at(&mut c, sample + 2 * MS),
        -0.05,
        "before its plan starts"
    );
    assert_eq!(theta_ref_at(&mut c, sample + 4 * MS - 1), -0.05);
    assert_eq!(
        theta_ref_at(&mut c, sample + 4 * MS),
        -0.10,
        "at its plan's start"
    );
    // The yaw loop tracks ω_ref[k−1] from then on: the first reference's.
    assert_eq!(c.terms().omega_ref, 0.3);
    // Published 6 ms after its sample, 2 ms after its plan should have started: at once.
    let sample = sample + 20 * MS;
    let r = planned(sample + 6 * MS, sample, -0.15, 0.9);
    c.on_reference(sample + 6 * MS, &r);
    assert_eq!(theta_ref_at(&mut c, sample + 6 * MS), -0.15);
    assert_eq!(c.terms().omega_ref, 0.6);
    // A reference waiting when the next arrives applies first (ω_ref[k−1] is its ω_ref).
    let sample = sample + 20 * MS;
    let r = planned(sample + MS, sample, -0.18, 1.2);
    c.on_reference(sample + MS, &r);
    let mut next = mpc_reference(sample + 2 * MS, -0.22, 1.5);
    next.sample_ns = sample + MS;
    c.on_reference(sample + 2 * MS, &next);
    assert_eq!(theta_ref_at(&mut c, sample + 2 * MS), -0.22);
    assert_eq!(c.terms().omega_ref, 1.2);
    // An invalid reference switches to the fallback at once, whatever its plan delay.
    let sample = sample + 20 * MS;
    let bad = planned(sample + MS, sample, f64::NAN, 1.5);
    c.on_reference(sample + MS, &bad);
    seq += 1;
    c.on_estimate(sample + MS, &estimate(sample + MS, seq));
    assert_eq!(c.source(), ReferenceSource::Conventional);
    assert_eq!(c.reason(), "MPC reference invalid");
}

/// A held reference is the plan's u[k] held: the yaw loop tracks ω_ref[k−1] over the sample
/// after it (10), and its own ω_ref[k] once no successor has applied by the next sample with
/// the longest plan delay (Ts + mpc.max_plan_delay after its sample). Held on ω_ref[k−1] for
/// all 3 Ts, a dying MPC left the robot leaning for a turn rate it never got (docs/payload.md).
#[test]
fn a_held_reference_turns_at_its_own_omega_ref_after_one_sample() {
    let cfg = common::cfg();
    let mut c = Controller::new(&cfg);
    let ts = (cfg.mpc.ts() * 1e9).round() as u64;
    let after = ts + (cfg.mpc.max_plan_delay * 1e9).round() as u64;
    let stale = (cfg.control.reference_stale_samples * cfg.mpc.ts() * 1e9) as u64;
    let mut seq = 0;
    let mut omega_at = |c: &mut Controller, now: u64| {
        seq += 1;
        let _ = c.on_estimate(now, &estimate(now, seq));
        assert_eq!(c.source(), ReferenceSource::Mpc, "at {now}");
        c.terms().omega_ref
    };
    c.on_motion(T0, &motion_command(T0, 1.667, 1.766));
    c.on_reference(T0, &mpc_reference(T0, -0.05, 0.3));
    assert_eq!(omega_at(&mut c, T0), 0.3, "the first reference: its own");
    let r1 = T0 + ts;
    c.on_motion(r1, &motion_command(r1, 1.667, 1.766));
    c.on_reference(r1, &mpc_reference(r1, -0.10, 0.6));
    // Over the sample after it: ω_ref[k−1] ...
    assert_eq!(omega_at(&mut c, r1), 0.3);
    assert_eq!(omega_at(&mut c, r1 + after - 2 * MS), 0.3);
    // ... and, no successor by then, its own, until it is stale.
    c.on_motion(r1 + after, &motion_command(r1 + after, 1.667, 1.766));
    assert_eq!(omega_at(&mut c, r1 + after), 0.6);
    assert_eq!(omega_at(&mut c, r1 + stale), 0.6);
    // A successor in time keeps the (10) order: ω_ref[k−1] = 0.6 again, not its own 0.9.
    let r2 = r1 + stale + 2 * MS;
    c.on_motion(r2, &motion_command(r2, 1.667, 1.766));
    c.on_reference(r2, &mpc_reference(r2, -0.12, 0.9));
    assert_eq!(omega_at(&mut c, r2), 0.6);
    let r3 = r2 + ts;
    c.on_reference(r3, &mpc_reference(r3, -0.14, 1.2));
    assert_eq!(omega_at(&mut c, r3 + after - 2 * MS), 0.9);
}

/// (5) solved for the turn rate, hand-derived at v = 1.667 m/s (a = h g/(h + r) = 0.31 · 9.81
/// / 0.41 = 7.41732 m/s²): a lean of −0.1 rad is the steady turn of 0.448694 rad/s, the root
/// of θ h ω² + v ω + θ a = 0 nearest zero (the other, 53.3 rad/s, lies past (5)'s largest
/// lean, 0.549669 rad at √(a/h) = 4.891506 rad/s, which a lean beyond it gets).
#[test]
fn a_lean_gives_the_turn_rate_it_is_the_steady_lean_of() {
    let cfg = common::cfg();
    let mut c = Controller::new(&cfg);
    let f = c.fallback();
    let v = 1.667;
    let w = |v: f64, th: f64| f.omega_for_lean(v, th).unwrap();
    assert!((w(v, -0.1) - 0.448694).abs() < 1e-6, "{}", w(v, -0.1));
    assert!((w(v, 0.1) + 0.448694).abs() < 1e-6);
    assert!((w(-v, -0.1) + 0.448694).abs() < 1e-6, "backwards");
    assert_eq!(w(v, 0.0), 0.0);
    for th in [-0.549, -0.24, -0.01, 0.03, 0.3] {
        let back = theta_ref_conventional(&cfg.robot, v, w(v, th));
        assert!((back - th).abs() < 1e-12, "{th}: {back}");
    }
    assert!(
        (w(v, -0.6) - 4.891506).abs() < 1e-6,
        "past the largest lean"
    );
    assert_eq!(f.omega_for_lean(0.0, -0.1), None, "standing, no turn leans");
}

/// The MPC's reference goes stale mid-turn-in (fig7's turn with the body leaning into it,
/// −0.1 rad, while the last ω_ref is the plan's counter-steer, −0.15 rad/s): the conventional
/// fallback's ω_ref goes at once to the turn whose (5) is the lean (6) holds a yaw lag ahead
/// (θ_d + L θ̇_d, L = the actuation delay + `control.yaw_time_constant`), far past one step
/// of its rate limit, and from there on the fallback keeps (3) and (27) inside the MPC
/// bounds with ideal inner loops (ω = ω_ref, θ = θ_d) and turns at the target.
#[test]
fn a_lean_handed_over_mid_turn_in_sets_the_fallbacks_turn_rate() {
    let cfg = common::cfg();
    let mut c = Controller::new(&cfg);
    let (v, w_c) = (cfg.scenario.v_ref, cfg.scenario.omega_refc_fig7);
    let period = 1.0 / cfg.can.control_rate_hz;
    let lag =
        f64::from(cfg.control.actuation_delay_periods) * period + cfg.control.yaw_time_constant;
    let mut e = estimate(T0, 1);
    e.v = v;
    c.on_motion(T0, &motion_command(T0, v, w_c));
    c.on_reference(T0, &mpc_reference(T0, -0.1, -0.15));
    let alpha = c.fallback().omega_rate(v);
    let (mut q_peak, mut tau_peak) = (0.0f64, 0.0f64);
    let mut handover = None;
    let mut prev = *c.terms();
    for k in 0..2500u64 {
        turn_step(&mut c, &mut e, k, (v, w_c));
        let t = *c.terms();
        if c.source() == ReferenceSource::Conventional && handover.is_none() {
            let lean = prev.theta_d + lag * prev.theta_dot_d;
            let want = c.fallback().omega_for_lean(t.v_ref, lean).unwrap();
            eprintln!(
                "handover at {:.3} s: θ_d {:.4} rad, θ̇_d {:.4} rad/s, ω_ref {:.4} → {:.4} \
                 rad/s (one step of α: {:.4})",
                k as f64 * period,
                prev.theta_d,
                prev.theta_dot_d,
                prev.omega_ref,
                t.omega_ref,
                alpha * period
            );
            assert!(lean < -0.05, "the body leans into the turn: {lean}");
            assert!(
                (t.omega_ref - want).abs() < 1e-12,
                "{} vs {want}",
                t.omega_ref
            );
            assert!(t.omega_ref - prev.omega_ref > 100.0 * alpha * period);
            handover = Some(k);
        }
        if handover.is_some() {
            let q = q_y_nonlinear(&cfg.robot, v, t.omega_ref, t.theta_d, t.theta_ddot_d);
            let tau = tau_nonlinear(&cfg.robot, v, t.omega_ref, t.theta_d, t.theta_ddot_d);
            q_peak = q_peak.max(q.abs());
            tau_peak = tau_peak.max(tau.abs());
        }
        e.omega = t.omega_ref;
        e.theta = t.theta_d;
        e.theta_dot = t.theta_dot_d;
        prev = t;
    }
    eprintln!("after the handover: peak |q_y| {q_peak:.4} m, peak |τ| {tau_peak:.3} N m");
    assert!(handover.is_some());
    assert!(q_peak <= cfg.mpc.bounds.q_y_max, "{q_peak}");
    assert!(tau_peak <= cfg.mpc.bounds.tau_max, "{tau_peak}");
    assert!((prev.omega_ref - w_c).abs() < 1e-9, "{}", prev.omega_ref);
}
