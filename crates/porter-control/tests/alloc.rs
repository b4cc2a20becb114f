//! A control step, the reference and motion inputs and every source path allocate nothing after
//! `Controller::new` (counted with a global allocator).

mod common;

use porter_topics::testing::CountingAlloc;

use porter_control::tuning::{motion_command, mpc_reference};
use porter_control::{Controller, ReferenceSource};
use porter_topics::{Header, StateEstimate, estimate_valid};

#[global_allocator]
static GLOBAL: CountingAlloc = CountingAlloc::new();

#[test]
fn control_steps_do_not_allocate() {
    let cfg = common::cfg();
    let mut c = Controller::new(&cfg);
    let ms = 1_000_000u64;
    let mut e = StateEstimate {
        header: Header {
            valid: 1,
            ..Header::default()
        },
        validity: estimate_valid::REQUIRED,
        v: 1.0,
        omega: 0.3,
        pitch: 0.02,
        theta: -0.05,
        ..StateEstimate::default()
    };
    let mut seen = [false; 4];
    let a0 = GLOBAL.allocations();
    for k in 0..3000u64 {
        let now = 1_000 * ms + 2 * ms * k;
        // 0–1 s MPC, 1–2 s conventional (no reference), 2–4 s stopping (no motion), then
        // a few invalid estimates.
        if k < 1000 && k % 40 == 0 {
            c.on_reference(now, &mpc_reference(now, -0.1, 0.5));
        }
        if k < 1000 && k % 20 == 0 || (500..1000).contains(&k) {
            c.on_motion(now, &motion_command(now, 1.5, 1.0 + 0.001 * k as f64));
        }
        e.header.stamp_ns = now;
        e.sensor_stamp_ns = now;
        e.sensor_seq = k;
        e.pitch = 0.02 * (k as f64 * 0.01).sin();
        e.header.valid = u8::from(k < 2900);
        let cmd = c.on_estimate(now, &e);
        assert!(cmd.torques_finite());
        seen[c.source() as usize] = true;
    }
    let _ = c.final_command();
    let a1 = GLOBAL.allocations();
    assert_eq!(a1 - a0, 0, "allocations in the control path");
    assert_eq!(seen, [true; 4], "every source ran");
    assert_eq!(c.source(), ReferenceSource::Disabled);
}
