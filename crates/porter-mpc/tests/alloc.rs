//! A step does not touch the heap after construction, counted with a global allocator —
//! except for one known allocation inside clarabel 0.11 itself: `solve()` resets its "solve"
//! timer, which drops the nested sub-timer hash maps, so the first sub-timer started in the
//! next solve allocates a fresh table (404 bytes, freed again in the following solve). porter's
//! QP build, the working set (its prediction, slots, check and polish), the complete QP's data
//! update and the fallback paths allocate nothing: the count equals the clarabel solves, and a
//! step its certified prediction answers (no clarabel solve) allocates nothing at all.

mod common;

use porter_topics::testing::CountingAlloc;

use porter_mpc::{Mpc, MpcInput, MpcParams};

#[global_allocator]
static GLOBAL: CountingAlloc = CountingAlloc::new();

/// clarabel's per-solve timer table (see the module doc).
const CLARABEL_TIMER_TABLE_BYTES: usize = 404;

/// Steps `mpc` over a varied sequence; returns the clarabel solves it made.
fn walk(mpc: &mut Mpc, steps: usize) -> (usize, usize) {
    let mut input = MpcInput::at_rest(1.667, 1.766);
    let (mut solves, mut rounds) = (0, 0);
    for k in 0..steps {
        let out = mpc.step(&input);
        assert!(out.fallback.is_none(), "step {k}: {out:?}");
        // The working set's rounds are its clarabel solves; the complete QP is one more.
        let complete = usize::from(out.path != porter_mpc::SolvePath::WorkingSet);
        solves += out.rounds as usize + complete;
        rounds += out.rounds as usize;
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
    (solves, rounds)
}

#[test]
fn steps_do_not_allocate() {
    let cfg = common::config();
    // (preset, working set, certified predictions accepted)
    for (name, working_set, certify) in [
        ("robot-80ms", true, true),
        ("robot-80ms", true, false),
        ("robot-80ms", false, false),
        ("fast-10ms", true, true),
        ("fast-10ms", true, false),
    ] {
        let mut p = MpcParams::with_preset(&cfg, name).unwrap();
        p.solver.working_set = working_set;
        p.solver.certify_prediction = certify;
        let mut mpc = Mpc::new(p).unwrap();
        // Warm-up: the first solves may size internal state.
        walk(&mut mpc, 3);
        let (a0, b0) = (GLOBAL.allocations(), GLOBAL.bytes());
        let (solves, rounds) = walk(&mut mpc, 120);
        let (a1, b1) = (GLOBAL.allocations(), GLOBAL.bytes());
        // clarabel solves every step unless a certified prediction answers it (robot-80ms:
        // every step of this walk, so it allocates nothing at all; fast-10ms: none of this
        // walk's jumping states).
        if !certify {
            assert!(solves >= 120, "{name}: {solves} solves");
        }
        assert_eq!(
            a1 - a0,
            solves,
            "{name} (working set {working_set}, certify {certify}): one allocation per clarabel \
             solve, in its timers ({rounds} working-set solves)"
        );
        assert_eq!(b1 - b0, solves * CLARABEL_TIMER_TABLE_BYTES);

        // Fallback steps (no solve) allocate nothing at all.
        let mut nan = MpcInput::at_rest(1.667, 1.766);
        nan.x[0] = f64::NAN;
        for _ in 0..10 {
            let out = mpc.step(&nan);
            assert!(out.fallback.is_some());
        }
        assert_eq!(GLOBAL.allocations(), a1, "{name}: fallback steps allocated");
    }
}
