//! A step does not touch the heap after construction, counted with a global allocator —
//! except for one known allocation inside clarabel 0.11 itself: `solve()` resets its "solve"
//! timer, which drops the nested sub-timer hash maps, so the first sub-timer started in the
//! next solve allocates a fresh table (404 bytes, freed again in the following solve). porter's
//! QP build, the data update and the fallback paths allocate nothing.

mod common;

use porter_topics::testing::CountingAlloc;

use porter_mpc::MpcInput;

#[global_allocator]
static GLOBAL: CountingAlloc = CountingAlloc::new();

/// clarabel's per-solve timer table (see the module doc).
const CLARABEL_TIMER_TABLE_BYTES: usize = 404;

#[test]
fn steps_do_not_allocate() {
    let mut mpc = common::mpc();
    let mut input = MpcInput::at_rest(1.667, 1.766);
    // Warm-up: the first solve may size internal state.
    let out = mpc.step(&input);
    input.u_prev = [out.theta_ref, out.omega_ref];
    let (a0, b0) = (GLOBAL.allocations(), GLOBAL.bytes());
    let mut solves = 0;
    for k in 0..200 {
        let out = mpc.step(&input);
        assert!(out.fallback.is_none());
        solves += 1;
        // Vary the state so P, A, q and b all change.
        input.x = [
            0.1 * (k as f64).sin(),
            0.0,
            out.theta_ref * 0.5,
            0.0,
            out.omega_ref,
        ];
        input.u_prev = [out.theta_ref, out.omega_ref];
    }
    let (a1, b1) = (GLOBAL.allocations(), GLOBAL.bytes());
    assert_eq!(
        a1 - a0,
        solves,
        "one allocation per solve, in clarabel's timers"
    );
    assert_eq!(b1 - b0, solves * CLARABEL_TIMER_TABLE_BYTES);

    // Fallback steps (no solve) allocate nothing at all.
    let mut nan = input;
    nan.x[0] = f64::NAN;
    for _ in 0..10 {
        let out = mpc.step(&nan);
        assert!(out.fallback.is_some());
    }
    assert_eq!(GLOBAL.allocations(), a1, "fallback steps allocated");
}
