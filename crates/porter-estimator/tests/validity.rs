//! Validity bits, settling, resets and robustness: missing PDOs and non-finite fields clear
//! exactly the groups that read them; a gap (or a long outage of an input) resets the filters,
//! which re-settle after `settle_frames`; garbage never panics and never comes out as NaN.

mod common;

use common::{Gauss, Synth, Truth, config};
use porter_estimator::{Estimator, ResetReason};
use porter_topics::{SensorFrame, StateEstimate, estimate_valid as ev, missing};

const V: f64 = 1.667;
const OMEGA: f64 = 1.766;

fn turn(t: f64) -> Truth {
    Truth {
        v: V,
        omega: OMEGA,
        theta: -0.2,
        ..Truth::at(t)
    }
}

/// A settled estimator after `n` frames of the steady turn, the synth and the next index.
fn settled(n: u64) -> (Estimator, Synth, u64) {
    let cfg = config();
    let mut synth = Synth::new(&cfg, 21);
    let mut est = Estimator::new(&cfg);
    for k in 0..n {
        est.update(&synth.frame(k, &turn(k as f64 * 0.002)));
    }
    (est, synth, n)
}

fn finite(e: &StateEstimate) -> bool {
    [
        e.v,
        e.omega,
        e.pitch,
        e.pitch_rate,
        e.theta,
        e.theta_dot,
        e.theta_ddot,
        e.lateral_accel,
        e.q_y,
        e.tau,
        e.payload_mass,
        e.payload_std,
    ]
    .iter()
    .all(|x| x.is_finite())
}

/// Groups left when the given inputs are lost.
const NOT_ODO: u32 = ev::ROLL | ev::TORQUE; // a wheel's velocity
const ONLY_TORQUE: u32 = ev::TORQUE; // θ or the gyro: everything but τ

#[test]
fn not_valid_until_settled_at_start() {
    let cfg = config();
    let settle = cfg.estimator.settle_frames as u64;
    assert_eq!(settle, 50);
    let mut synth = Synth::new(&cfg, 20);
    let mut est = Estimator::new(&cfg);
    for k in 0..settle + 20 {
        let f = synth.frame(k, &turn(k as f64 * 0.002));
        let e = est.update(&f);
        // The header: own counter, the frame's stamp; the source frame's seq and stamp.
        assert_eq!(e.header.seq, k + 1);
        assert_eq!(e.header.stamp_ns, f.header.stamp_ns);
        assert_eq!(
            (e.sensor_seq, e.sensor_stamp_ns),
            (f.header.seq, f.header.stamp_ns)
        );
        if k < settle {
            // τ has no filter; everything else waits.
            assert_eq!(e.validity, ev::TORQUE, "frame {}", k + 1);
            assert!(!e.header.is_valid());
        } else {
            assert_eq!(e.validity, ev::REQUIRED, "frame {}", k + 1);
            assert!(e.header.is_valid());
        }
        // 20 frames of the turn are too few for the payload identifier to be confident
        // (payload.identifier.min_updates): not in the validity above.
        // (3) and v·ω of the very numbers published.
        assert_eq!(e.lateral_accel, e.v * e.omega);
        assert_eq!(
            e.q_y,
            porter_model::q_y_nonlinear(&cfg.robot, e.v, e.omega, e.theta, e.theta_ddot)
        );
    }
    assert_eq!(est.resets(), 1);
    assert_eq!(est.last_reset(), Some(ResetReason::Start));
}

/// Overwrites the fields a PDO carries with garbage (they must not be read).
fn spoil(f: &mut SensorFrame, pdo: u32) {
    const JUNK: f64 = 123.0;
    fn drive(f: &mut SensorFrame, bit: u32) -> Option<&mut porter_topics::DriveFeedback> {
        match bit {
            missing::WHEEL_LEFT_TPDO1 | missing::WHEEL_LEFT_TPDO2 => Some(&mut f.wheel_left),
            missing::WHEEL_RIGHT_TPDO1 | missing::WHEEL_RIGHT_TPDO2 => Some(&mut f.wheel_right),
            missing::POSTURE_TPDO1 | missing::POSTURE_TPDO2 => Some(&mut f.posture),
            _ => None,
        }
    }
    for bit in (0..8).map(|b| 1u32 << b).filter(|b| pdo & b != 0) {
        let tpdo1 = matches!(
            bit,
            missing::WHEEL_LEFT_TPDO1 | missing::WHEEL_RIGHT_TPDO1 | missing::POSTURE_TPDO1
        );
        if let Some(d) = drive(f, bit) {
            if tpdo1 {
                d.torque = JUNK;
            } else {
                d.position = JUNK;
                d.velocity = JUNK;
            }
        } else if bit == missing::IMU_TPDO1_RATE {
            f.imu.angular_rate = [JUNK; 3];
        } else if bit == missing::IMU_TPDO2_ACCEL {
            f.imu.acceleration = [JUNK; 3];
        }
    }
    f.missing |= pdo;
    f.header.set_valid(false);
}

#[test]
fn missing_pdos_clear_the_groups_that_read_them() {
    let cases: [(u32, u32); 10] = [
        (missing::WHEEL_LEFT_TPDO1, ev::REQUIRED), // torque/statusword: not read
        (missing::WHEEL_RIGHT_TPDO1, ev::REQUIRED),
        (missing::WHEEL_LEFT_TPDO2, NOT_ODO),
        (missing::WHEEL_RIGHT_TPDO2, NOT_ODO),
        (missing::POSTURE_TPDO1, ev::REQUIRED & !ev::TORQUE),
        (missing::POSTURE_TPDO2, ONLY_TORQUE),
        (missing::IMU_TPDO1_RATE, ONLY_TORQUE),
        (missing::IMU_TPDO2_ACCEL, ev::REQUIRED & !ev::PITCH),
        (
            missing::IMU_TPDO1_RATE | missing::IMU_TPDO2_ACCEL,
            ONLY_TORQUE,
        ),
        (missing::ALL, 0),
    ];
    for (pdo, expected) in cases {
        let (mut est, mut synth, k) = settled(200);
        let truth = turn(k as f64 * 0.002);
        let mut f = synth.frame(k, &truth);
        spoil(&mut f, pdo);
        let e = est.update(&f);
        assert_eq!(e.validity, expected, "missing {pdo:#04x}");
        assert_eq!(
            e.header.is_valid(),
            expected & ev::REQUIRED == ev::REQUIRED,
            "missing {pdo:#04x}"
        );
        // The spoilt fields were not read: the held values keep the estimate on the truth.
        assert!(finite(&e));
        assert!((e.v - V).abs() < 0.01, "missing {pdo:#04x}: v {}", e.v);
        assert!(
            (e.omega - OMEGA).abs() < 0.02,
            "missing {pdo:#04x}: ω {}",
            e.omega
        );
        assert!(
            (e.theta + 0.2).abs() < 1e-3,
            "missing {pdo:#04x}: θ {}",
            e.theta
        );
        assert!(
            e.pitch.abs() < 0.01,
            "missing {pdo:#04x}: pitch {}",
            e.pitch
        );
        assert!(
            e.theta_ddot.abs() < 1.0,
            "missing {pdo:#04x}: θ̈ {}",
            e.theta_ddot
        );
        assert!((e.tau - truth.tau(&synth.cfg)).abs() < 0.1);
        // One frame missing is no outage: the next complete frame is valid again.
        let e = est.update(&synth.frame(k + 1, &turn((k + 1) as f64 * 0.002)));
        assert_eq!(e.validity, ev::REQUIRED, "after missing {pdo:#04x}");
        assert_eq!(est.resets(), 1);
    }
}

#[test]
fn non_finite_or_absurd_fields_clear_the_groups_that_read_them() {
    type Field = fn(&mut SensorFrame) -> &mut f64;
    let cases: [(&str, Field, u32); 13] = [
        (
            "wheel_left.position",
            |f| &mut f.wheel_left.position,
            ev::REQUIRED,
        ),
        (
            "wheel_left.torque",
            |f| &mut f.wheel_left.torque,
            ev::REQUIRED,
        ),
        (
            "wheel_left.velocity",
            |f| &mut f.wheel_left.velocity,
            NOT_ODO,
        ),
        (
            "wheel_right.velocity",
            |f| &mut f.wheel_right.velocity,
            NOT_ODO,
        ),
        ("posture.position", |f| &mut f.posture.position, ONLY_TORQUE),
        (
            "posture.velocity",
            |f| &mut f.posture.velocity,
            ev::REQUIRED & !(ev::ROLL | ev::ZMP),
        ),
        (
            "posture.torque",
            |f| &mut f.posture.torque,
            ev::REQUIRED & !ev::TORQUE,
        ),
        (
            "imu.angular_rate[0]",
            |f| &mut f.imu.angular_rate[0],
            ONLY_TORQUE,
        ),
        (
            "imu.angular_rate[1]",
            |f| &mut f.imu.angular_rate[1],
            ONLY_TORQUE,
        ),
        (
            "imu.angular_rate[2]",
            |f| &mut f.imu.angular_rate[2],
            ONLY_TORQUE,
        ),
        (
            "imu.acceleration[0]",
            |f| &mut f.imu.acceleration[0],
            ev::REQUIRED & !ev::PITCH,
        ),
        (
            "imu.acceleration[1]",
            |f| &mut f.imu.acceleration[1],
            ev::REQUIRED & !ev::PITCH,
        ),
        (
            "imu.acceleration[2]",
            |f| &mut f.imu.acceleration[2],
            ev::REQUIRED & !ev::PITCH,
        ),
    ];
    for bad in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY, 1e300, -2e6] {
        for (name, field, expected) in cases {
            let (mut est, mut synth, k) = settled(120);
            let mut f = synth.frame(k, &turn(k as f64 * 0.002));
            *field(&mut f) = bad;
            let e = est.update(&f);
            assert_eq!(e.validity, expected, "{name} = {bad}");
            assert!(finite(&e), "{name} = {bad}: {e:?}");
            assert!(
                (e.v - V).abs() < 0.01 && (e.theta + 0.2).abs() < 1e-3,
                "{name} = {bad}"
            );
            let e = est.update(&synth.frame(k + 1, &turn((k + 1) as f64 * 0.002)));
            assert_eq!(e.validity, ev::REQUIRED, "after {name} = {bad}");
            assert!(finite(&e));
        }
    }
}

/// Runs `n` frames from index `k` with stamps shifted by `shift_ns`; returns the validities.
fn frames(
    est: &mut Estimator,
    synth: &mut Synth,
    k: u64,
    n: u64,
    shift_ns: i64,
) -> Vec<(u32, StateEstimate)> {
    (k..k + n)
        .map(|i| {
            let mut f = synth.frame(i, &turn(i as f64 * 0.002));
            f.header.stamp_ns = f.header.stamp_ns.wrapping_add_signed(shift_ns);
            f.sync_stamp_ns = f.sync_stamp_ns.wrapping_add_signed(shift_ns);
            let e = est.update(&f);
            (e.validity, e)
        })
        .collect()
}

#[test]
fn a_gap_resets_and_the_filters_resettle() {
    let settle = config().estimator.settle_frames as usize;
    let period = 2_000_000i64;

    // Exactly max_gap_periods (10) between two frames: no reset, still valid.
    let (mut est, mut synth, k) = settled(120);
    let out = frames(&mut est, &mut synth, k + 9, 5, 0);
    assert!(out.iter().all(|(v, _)| *v == ev::REQUIRED));
    assert_eq!(est.resets(), 1);

    // 11 periods: a reset; frames 1..=settle after it invalid, the next valid.
    let (mut est, mut synth, k) = settled(120);
    let out = frames(&mut est, &mut synth, k + 10, settle as u64 + 5, 0);
    assert_eq!(est.resets(), 2);
    assert_eq!(est.last_reset(), Some(ResetReason::Gap));
    for (i, (v, _)) in out.iter().enumerate() {
        let expected = if i < settle { ev::TORQUE } else { ev::REQUIRED };
        assert_eq!(*v, expected, "frame {} after the gap", i + 1);
    }
    // Re-initialised from the frames after the gap: on the truth again.
    let e = out.last().unwrap().1;
    assert!(
        (e.v - V).abs() < 0.01 && (e.omega - OMEGA).abs() < 0.02,
        "{e:?}"
    );
    // Pitch 55 frames after the reset: the biases' −6 mrad plus the fast start's average of
    // a_x = (u_n − u_0)/(n·dt), ≈ 1.5 mrad of velocity noise at n = 55 (it fades with τ).
    assert!(e.pitch.abs() < 0.01 && e.theta_ddot.abs() < 0.6, "{e:?}");

    // A stamp that goes backwards (or repeats) resets too.
    for back in [-period, -3 * period] {
        let (mut est, mut synth, k) = settled(120);
        let out = frames(&mut est, &mut synth, k, 3, back);
        assert_eq!(est.last_reset(), Some(ResetReason::StampNotIncreasing));
        assert_eq!(est.resets(), 2, "{back}");
        assert!(out.iter().all(|(v, _)| *v == ev::TORQUE));
    }

    // An explicit reset.
    let (mut est, mut synth, k) = settled(120);
    est.reset();
    let out = frames(&mut est, &mut synth, k, settle as u64 + 1, 0);
    assert_eq!(est.last_reset(), Some(ResetReason::Requested));
    assert_eq!(out[settle - 1].0, ev::TORQUE);
    assert_eq!(out[settle].0, ev::REQUIRED);
}

#[test]
fn a_long_input_outage_resets_when_the_input_returns() {
    let settle = config().estimator.settle_frames as usize;
    for (outage, resets) in [(10u64, false), (11, true)] {
        let (mut est, mut synth, mut k) = settled(120);
        for _ in 0..outage {
            let mut f = synth.frame(k, &turn(k as f64 * 0.002));
            spoil(&mut f, missing::IMU_TPDO2_ACCEL);
            assert_eq!(est.update(&f).validity, ev::REQUIRED & !ev::PITCH);
            k += 1;
        }
        let out = frames(&mut est, &mut synth, k, settle as u64 + 1, 0);
        if resets {
            assert_eq!(est.last_reset(), Some(ResetReason::InputOutage));
            assert_eq!(out[0].0, ev::TORQUE);
            assert_eq!(out[settle - 1].0, ev::TORQUE);
            assert_eq!(out[settle].0, ev::REQUIRED);
        } else {
            assert_eq!(est.resets(), 1, "an outage of {outage} periods is no reset");
            assert!(out.iter().all(|(v, _)| *v == ev::REQUIRED));
        }
    }
}

#[test]
fn garbage_never_panics_and_never_comes_out_non_finite() {
    let cfg = config();
    let mut est = Estimator::new(&cfg);
    let mut rng = Gauss::new(99);
    let mut stamp = 0u64;
    let special = [
        f64::NAN,
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::MAX,
        f64::MIN_POSITIVE,
        -0.0,
        1e6,
        -1e6,
    ];
    for i in 0..20_000u64 {
        let any = |rng: &mut Gauss| match rng.next_u64() % 4 {
            0 => f64::from_bits(rng.next_u64()),
            1 => special[(rng.next_u64() % special.len() as u64) as usize],
            2 => (rng.uniform() - 0.5) * 2e6,
            _ => rng.normal(),
        };
        let mut f = SensorFrame::default();
        for d in [&mut f.wheel_left, &mut f.wheel_right, &mut f.posture] {
            d.position = any(&mut rng);
            d.velocity = any(&mut rng);
            d.torque = any(&mut rng);
        }
        for j in 0..3 {
            f.imu.angular_rate[j] = any(&mut rng);
            f.imu.acceleration[j] = any(&mut rng);
        }
        f.missing = (rng.next_u64() & 0xffff_ffff) as u32;
        stamp = match rng.next_u64() % 8 {
            0 => rng.next_u64(),
            1 => stamp.saturating_sub(1_000_000),
            2 => u64::MAX,
            3 => stamp.wrapping_add(30_000_000),
            _ => stamp.wrapping_add(2_000_000),
        };
        f.header.stamp_ns = stamp;
        f.sync_stamp_ns = stamp;
        f.header.seq = i;
        let e = est.update(&f);
        assert!(finite(&e), "frame {i}: {e:?} from {f:?}");
        assert_eq!(e.validity & !ev::REQUIRED, 0);
        assert_eq!(
            e.header.is_valid(),
            e.validity & ev::REQUIRED == ev::REQUIRED
        );
        assert_eq!(e.header.seq, i + 1);
    }
    // And it still works afterwards: a gap-free run settles on the truth.
    let mut synth = Synth::new(&cfg, 5);
    synth.t0_ns = stamp.saturating_add(1_000_000_000).min(u64::MAX / 2);
    let mut last = StateEstimate::default();
    for k in 0..200 {
        last = est.update(&synth.frame(k, &turn(k as f64 * 0.002)));
    }
    assert_eq!(last.validity, ev::REQUIRED);
    assert!((last.v - V).abs() < 0.01 && (last.theta + 0.2).abs() < 1e-3);
}

/// With the shipped `estimator.hold_periods` = 3: a PDO lost for up to 3 cycles keeps its
/// groups valid on the held value (one late or lost frame must not disable the drives); the
/// 4th cycle without it clears them, and the next good frame restores them.
#[test]
fn a_short_outage_is_held_and_a_longer_one_clears() {
    let cfg = common::shipped_config();
    assert_eq!(cfg.estimator.hold_periods, 3.0);
    let mut synth = Synth::new(&cfg, 23);
    let mut est = Estimator::new(&cfg);
    let mut k = 0;
    while k < 200 {
        est.update(&synth.frame(k, &turn(k as f64 * 0.002)));
        k += 1;
    }
    let mut seen = Vec::new();
    for _ in 0..4 {
        let mut f = synth.frame(k, &turn(k as f64 * 0.002));
        spoil(&mut f, missing::IMU_TPDO1_RATE);
        seen.push(est.update(&f).validity);
        k += 1;
    }
    assert_eq!(seen[..3], [ev::REQUIRED; 3], "held for 3 periods");
    assert_eq!(
        seen[3], ONLY_TORQUE,
        "the 4th clears everything that reads the gyro"
    );
    let e = est.update(&synth.frame(k, &turn(k as f64 * 0.002)));
    assert_eq!(e.validity, ev::REQUIRED, "back at once");
    assert_eq!(
        est.resets(),
        1,
        "a 4-period outage is no reset (max_gap_periods 10)"
    );
}

/// While the posture PDO is missing, θ is carried on with θ̇ (not frozen): a consumer that
/// compares θ with a trajectory in time (the roll loop's PD) sees no false tracking error.
#[test]
fn a_held_theta_is_carried_on_with_theta_dot() {
    let cfg = common::shipped_config();
    let mut synth = Synth::new(&cfg, 29);
    let mut est = Estimator::new(&cfg);
    // Leaning steadily at 0.3 rad/s.
    let ramp = |t: f64| Truth {
        theta: -0.1 + 0.3 * t,
        theta_dot: 0.3,
        ..Truth::at(t)
    };
    let mut k = 0u64;
    while k < 300 {
        est.update(&synth.frame(k, &ramp(k as f64 * 0.002)));
        k += 1;
    }
    let mut worst: f64 = 0.0;
    for _ in 0..3 {
        let truth = ramp(k as f64 * 0.002);
        let mut f = synth.frame(k, &truth);
        spoil(&mut f, missing::POSTURE_TPDO2);
        let e = est.update(&f);
        assert!(e.has(ev::ROLL), "held within hold_periods");
        worst = worst.max((e.theta - truth.theta).abs());
        k += 1;
    }
    println!("θ over 3 missing posture PDOs: worst error {worst:.2e} rad (frozen: 1.8e-3)");
    // Frozen, the error would grow 0.3 rad/s × 2 ms per frame: 0.6, 1.2, 1.8 mrad.
    assert!(worst < 3e-4, "{worst}");
}

/// The filters step by the SYNC that sampled each frame, not by its publication stamp. The
/// pattern is the one recorded on the instruction-count rig: a cycle closed incomplete (every
/// PDO missing) is published at the next SYNC, a period late, and its successor 0.7 ms after
/// it. Counted from the publication stamps, that was two periods and then one.
#[test]
fn a_late_published_frame_steps_the_filters_by_its_sync() {
    let (mut regular, mut synth, k) = settled(300);
    let mut late = regular.clone();
    let period = (synth.period_s() * 1e9) as u64;
    for i in k..k + 40 {
        let mut f = synth.frame(i, &turn(i as f64 * 0.002));
        if i == k + 10 {
            f.missing = 0xff;
        }
        let a = regular.update(&f);
        // The same frames, published as on the rig.
        if i == k + 10 {
            f.header.stamp_ns += period;
        } else if i == k + 11 {
            f.header.stamp_ns += 700_000;
        }
        let mut b = late.update(&f);
        b.header = a.header;
        b.sensor_stamp_ns = a.sensor_stamp_ns;
        assert_eq!(b, a, "frame {i}");
    }
}

/// The estimator's transitions come out of the core as events (what its shell logs): none for
/// the first frame's start, the settling and the validity it brings, a reset with its reason
/// and frame, the estimate's loss of validity and its return once settled again.
#[test]
fn the_core_reports_resets_settling_and_validity_as_events() {
    use porter_estimator::EstimatorEvent as Ev;
    let settle = config().estimator.settle_frames as u64;
    let (mut est, mut synth, k) = settled(120);
    let drain = |est: &mut Estimator| std::iter::from_fn(|| est.pop_event()).collect::<Vec<_>>();
    let at_start = drain(&mut est);
    let settled_seq = settle + 1;
    assert_eq!(
        at_start,
        [
            Ev::Settled {
                sensor_seq: settled_seq,
                valid: true,
                validity: ev::REQUIRED,
            },
            Ev::Validity {
                valid: true,
                sensor_seq: settled_seq,
                lost: 0,
            },
        ],
        "the start (frame 1) is no reset to report"
    );
    // 11 periods without a frame: a gap, the filters reset, the estimate not valid.
    let out = frames(&mut est, &mut synth, k + 10, 1, 0);
    let seq = out[0].1.sensor_seq;
    assert_eq!(
        drain(&mut est),
        [
            Ev::FiltersReset {
                reason: ResetReason::Gap,
                sensor_seq: seq,
            },
            Ev::Validity {
                valid: false,
                sensor_seq: seq,
                lost: ev::REQUIRED & !ev::TORQUE,
            },
        ]
    );
    // Settled again `settle` frames later: valid again, nothing in between.
    let out = frames(&mut est, &mut synth, k + 11, settle - 1, 0);
    assert!(out.iter().all(|(v, _)| *v == ev::TORQUE));
    assert_eq!(drain(&mut est), []);
    let out = frames(&mut est, &mut synth, k + 10 + settle, 1, 0);
    let seq = out[0].1.sensor_seq;
    assert_eq!(
        drain(&mut est),
        [
            Ev::Settled {
                sensor_seq: seq,
                valid: true,
                validity: ev::REQUIRED,
            },
            Ev::Validity {
                valid: true,
                sensor_seq: seq,
                lost: 0,
            },
        ]
    );
}
