//! `Estimator::update` never touches the heap, counted with a global allocator: steady frames,
//! missing PDOs, NaN fields, gaps and resets alike. The frames are synthesised up front.

mod common;

use porter_topics::testing::CountingAlloc;

use common::{Synth, Truth, config};
use porter_estimator::Estimator;
use porter_topics::missing;

#[global_allocator]
static GLOBAL: CountingAlloc = CountingAlloc::new();

#[test]
fn updates_do_not_allocate() {
    let cfg = config();
    let mut synth = Synth::new(&cfg, 3);
    let motion = |t: f64| {
        Truth {
            v: 1.667,
            omega: 1.766,
            ..Truth::at(t)
        }
        .with_roll_step(-0.24, 1.0, 0.4)
        .with_pitch_sine(0.02, 1.0, 0.0)
    };
    let mut frames: Vec<_> = (0..10_000u64)
        .map(|k| synth.frame(k, &motion(k as f64 * 0.002)))
        .collect();
    for k in 1..frames.len() {
        if k % 1_000 == 500 {
            // A repeated stamp: not increasing, a reset.
            frames[k].header.stamp_ns = frames[k - 1].header.stamp_ns;
            frames[k].sync_stamp_ns = frames[k - 1].sync_stamp_ns;
        }
    }
    for (k, f) in frames.iter_mut().enumerate() {
        match k % 97 {
            13 => f.missing = missing::IMU_TPDO1_RATE | missing::WHEEL_LEFT_TPDO2,
            29 => f.posture.position = f64::NAN,
            41 => f.imu.acceleration[2] = f64::INFINITY,
            _ => {}
        }
        if k % 1_000 == 700 {
            for g in 0..3 {
                f.missing |= 1 << g;
            }
        }
    }
    // Gaps: shift the second half by 50 ms.
    for f in frames[5_000..].iter_mut() {
        f.header.stamp_ns += 50_000_000;
        f.sync_stamp_ns += 50_000_000;
    }
    let mut est = Estimator::new(&cfg);
    let mut valid = 0usize;
    let before = GLOBAL.allocations();
    for f in &frames {
        let e = est.update(f);
        valid += usize::from(e.header.is_valid());
    }
    let after = GLOBAL.allocations();
    assert_eq!(after - before, 0, "update allocated");
    // The run exercised both sides: mostly valid, some not, several resets.
    assert!(valid > 8_000 && valid < 10_000, "{valid}");
    assert!(est.resets() >= 10, "{}", est.resets());
}
