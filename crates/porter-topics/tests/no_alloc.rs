//! Allocations on the steady-state paths, counted by a global allocator (only on this thread,
//! so libtest's own threads don't interfere), after a warm-up:
//! - receive (`take_events`, `receive`, `drain`, `latest`): none;
//! - publish: exactly one, inside iceoryx2 0.10 — `Publisher::loan_uninit` wraps every loaned
//!   sample's state in an `Rc` (48 bytes, `ChunkMutSharedState::new`); every loan API goes
//!   through it. porter's own part (stamp, write, send, notify) adds none. Pinned here so a
//!   regression on our side, or a fix in a later iceoryx2, shows up;
//! - a WaitSet wake-up: measured and printed (iceoryx2 collects the ready fds into `Vec`s).

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::time::Duration;

use porter_topics::testing::sensor_frame_for;
use porter_topics::*;

struct Counting;

thread_local! {
    static COUNTING: Cell<bool> = const { Cell::new(false) };
    static COUNT: Cell<u64> = const { Cell::new(0) };
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        let _ = COUNTING.try_with(|on| {
            if on.get() {
                COUNT.with(|c| c.set(c.get() + 1));
            }
        });
        unsafe { System.alloc(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        let _ = COUNTING.try_with(|on| {
            if on.get() {
                COUNT.with(|c| c.set(c.get() + 1));
            }
        });
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

fn allocations_in(f: impl FnOnce()) -> u64 {
    COUNT.with(|c| c.set(0));
    COUNTING.with(|on| on.set(true));
    f();
    COUNTING.with(|on| on.set(false));
    COUNT.with(|c| c.get())
}

#[test]
fn receive_allocates_nothing_and_publish_only_iceoryx2s_one() {
    let root = ScratchRoot::new("noalloc");
    let canio = IpcNode::open(process::CANIO, root.config()).unwrap();
    let estimator = IpcNode::open(process::ESTIMATOR, root.config()).unwrap();
    let publisher = canio.publisher(SENSOR_FRAME).unwrap();
    let subscriber = estimator.subscriber(SENSOR_FRAME).unwrap();
    let frame = sensor_frame_for(7);

    // Warm-up: connections are set up on the first sends.
    for _ in 0..10 {
        publisher.publish(frame).unwrap();
        subscriber.latest().unwrap().unwrap();
    }

    let receive = allocations_in(|| {
        for i in 0..1000u64 {
            // Not counted: the publish (below, separately).
            COUNTING.with(|on| on.set(false));
            publisher.publish(frame).unwrap();
            COUNTING.with(|on| on.set(true));
            match i % 3 {
                0 => {
                    subscriber.latest().unwrap().unwrap();
                }
                1 => {
                    let mut got = 0;
                    subscriber.drain(|f| got += f.sync_counter).unwrap();
                    assert_eq!(got, 7);
                }
                _ => {
                    subscriber.take_events().unwrap();
                    subscriber.receive().unwrap().unwrap();
                }
            }
            let _ = monotonic_ns();
        }
    });
    assert_eq!(receive, 0, "allocations in 1000 receive cycles");

    let publish = allocations_in(|| {
        for _ in 0..1000u64 {
            publisher.publish(frame).unwrap();
            COUNTING.with(|on| on.set(false));
            subscriber.latest().unwrap().unwrap();
            COUNTING.with(|on| on.set(true));
        }
    });
    assert_eq!(
        publish, 1000,
        "one allocation per publish, iceoryx2's loan_uninit Rc"
    );
    assert_eq!(subscriber.stats().missed, 0);
}

/// Not an assertion on iceoryx2: a measurement, printed for docs/topics.md. iceoryx2 0.10's
/// `WaitSet::wait_and_process_once` collects the ready fds into a fresh `Vec` on every wake-up.
#[test]
fn waitset_wakeup_allocations_are_measured() {
    let root = ScratchRoot::new("noalloc-ws");
    let canio = IpcNode::open(process::CANIO, root.config()).unwrap();
    let publisher = canio.publisher(SENSOR_FRAME).unwrap();
    let estimator = IpcNode::open(process::ESTIMATOR, root.config()).unwrap();
    let subscriber = estimator.subscriber(SENSOR_FRAME).unwrap();
    let waitset = waitset().unwrap();
    let guard = waitset.attach_notification(&subscriber).unwrap();
    let wake = || {
        publisher.publish(sensor_frame_for(1)).unwrap();
        let mut got = false;
        waitset
            .wait_and_process_once_with_timeout(
                |id| {
                    if id.has_event_from(&guard) {
                        got = subscriber.latest().unwrap().is_some();
                    }
                    CallbackProgression::Continue
                },
                Duration::from_secs(1),
            )
            .unwrap();
        assert!(got);
    };
    for _ in 0..10 {
        wake();
    }
    let n = allocations_in(|| {
        for _ in 0..100 {
            wake();
        }
    });
    println!(
        "iceoryx2 WaitSet: {} allocations per wake-up",
        n as f64 / 100.0
    );
    assert!(
        n <= 100 * 4,
        "more allocations per wake-up than expected: {n}"
    );
}
