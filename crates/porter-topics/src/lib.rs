//! porter's IPC contract over iceoryx2 0.10: the payload types, the one registry of services,
//! and the helpers a process shell opens its ports and sleeps with.
//!
//! - [`payloads`]: `#[repr(C)]`, `ZeroCopySend`, plain-data payloads with stable
//!   `#[type_name("porter::<Type>::v1")]`, each starting with a [`Header`] (monotonic stamp,
//!   sequence number, `valid`).
//! - [`registry`]: [`TOPICS`], the table of every service (name, payload type and size, nominal
//!   rate, publishing process, staleness, QoS), with typed constants ([`SENSOR_FRAME`], ...).
//! - [`IpcConfig`]: the shared iceoryx2 root path (`$PORTER_IOX2_ROOT`) and the shared-memory
//!   prefix derived from it.
//! - [`IpcNode`]: the process's node; cleans dead nodes at start; opens [`Publisher`]s (only
//!   for the registered publisher) and [`Subscriber`]s, each a publish-subscribe port paired
//!   with the event service of the same name.
//! - [`waitset`] / [`run`]: sleep in a WaitSet on data notifications, deadlines, intervals and
//!   raw fds ([`Fd`]); SIGTERM / SIGINT return [`Exit::Terminated`].
//!
//! `docs/topics.md` in the workspace describes the contract for people; a test keeps its table
//! equal to [`TOPICS`].
//!
//! A process shell (the same recipe as in `docs/topics.md`):
//!
//! ```no_run
//! use porter_topics::*;
//!
//! fn main() -> Result<(), TopicsError> {
//!     // Node named after the process; dead nodes cleaned first.
//!     let ipc = IpcNode::open(process::CONTROL, &IpcConfig::from_env()?)?;
//!     let estimate = ipc.subscriber(STATE_ESTIMATE)?;
//!     let reference = ipc.subscriber(MPC_REFERENCE)?;
//!     let command = ipc.publisher(ACTUATOR_COMMAND)?; // refused unless the registry says "control"
//!     let rates = Rates::new(500.0, 0.08); // from the config
//!
//!     let waitset = waitset()?;
//!     // An attachment error names the topic (from the registry).
//!     let estimate_guard = waitset
//!         .attach_deadline(&estimate, STATE_ESTIMATE.spec().stale_after(&rates).unwrap())
//!         .map_err(estimate.attach_error())?;
//!     let reference_guard = waitset
//!         .attach_notification(&reference)
//!         .map_err(reference.attach_error())?;
//!
//!     let exit = run(&waitset, |id| {
//!         if id.has_event_from(&estimate_guard) {
//!             if let Ok(Some(x)) = estimate.latest() {
//!                 // control law (a library) → command.publish(ActuatorCommand { .. })
//!             }
//!         } else if id.has_missed_deadline(&estimate_guard) {
//!             // the estimate is stale: the safe reaction
//!         } else if id.has_event_from(&reference_guard) {
//!             let _ = reference.latest();
//!         }
//!         CallbackProgression::Continue
//!     })?;
//!     // Exit::Terminated { signal }: drop the guards, ports and node (in that order), exit 0.
//!     Ok(())
//! }
//! ```

mod config;
mod error;
mod header;
mod node;
pub mod payloads;
mod ports;
pub mod processes;
pub mod registry;
mod wait;

pub use config::{DEFAULT_ROOT, IpcConfig, ROOT_ENV, ScratchRoot};
pub use error::TopicsError;
pub use header::{Header, Payload, monotonic_ns, read_fixed_str, write_fixed_str};
pub use node::{
    CleanupReport, IpcNode, NodeInfo, NodeLiveness, cleanup_dead_nodes, leftover_resources,
    list_nodes,
};
pub use payloads::*;
pub use ports::{
    AnySubscriber, Publisher, Service, Subscriber, SubscriberStats, Wake, event_id,
    open_all_subscribers, open_publisher, open_subscriber,
};
pub use processes::{PROCESSES, ProcessSpec, Reads, SYSTEM_UNITS, find_process};
pub use registry::{
    ACTUATOR_COMMAND, DRIVE_STATUS, MOTION_COMMAND, MPC_REFERENCE, Qos, Rate, Rates,
    SAFETY_RESET_REQUEST, SAFETY_STATE, SENSOR_FRAME, SIM_PAYLOAD, SIM_TRUTH, STATE_ESTIMATE,
    TOPICS, Topic, TopicSpec, TopicVisitor, find_topic, process, visit_topics,
};
pub use wait::{
    Exit, Fd, LoopHook, WaitSet, install_termination_handler, run, run_for, set_loop_hook,
    termination_requested, waitset,
};

/// iceoryx2 items a process shell needs next to this crate's (so it need not depend on
/// iceoryx2 directly).
pub use iceoryx2::prelude::{CallbackProgression, WaitSetAttachmentId, WaitSetGuard};

/// Fixtures for the tests of porter crates (and this crate's peer binary and bench).
#[doc(hidden)]
pub mod testing {
    pub use crate::config::ScratchRoot;

    /// A global allocator that counts the calling thread's allocations (and reallocations)
    /// and the bytes asked for, for the tests that pin "no allocation after start-up":
    /// `#[global_allocator] static GLOBAL: CountingAlloc = CountingAlloc::new();`, then compare
    /// `GLOBAL.allocations()` before and after the loop under test. Per thread, so the test
    /// harness's own threads never count.
    pub struct CountingAlloc;

    std::thread_local! {
        static ALLOCATIONS: core::cell::Cell<usize> = const { core::cell::Cell::new(0) };
        static BYTES: core::cell::Cell<usize> = const { core::cell::Cell::new(0) };
    }

    impl CountingAlloc {
        /// The allocator (its counters are per thread).
        pub const fn new() -> Self {
            Self
        }

        /// Allocations and reallocations of this thread so far.
        pub fn allocations(&self) -> usize {
            ALLOCATIONS.with(|c| c.get())
        }

        /// Bytes this thread's allocations asked for so far.
        pub fn bytes(&self) -> usize {
            BYTES.with(|c| c.get())
        }
    }

    impl Default for CountingAlloc {
        fn default() -> Self {
            Self::new()
        }
    }

    fn note(bytes: usize) {
        // `try_with`: the thread-locals may be gone while a thread shuts down.
        let _ = ALLOCATIONS.try_with(|c| c.set(c.get() + 1));
        let _ = BYTES.try_with(|c| c.set(c.get() + bytes));
    }

    // SAFETY: forwards every call to the system allocator unchanged; only counts (const
    // thread-locals of `Cell<usize>` never allocate).
    unsafe impl std::alloc::GlobalAlloc for CountingAlloc {
        unsafe fn alloc(&self, l: std::alloc::Layout) -> *mut u8 {
            note(l.size());
            // SAFETY: the caller's contract is the system allocator's.
            unsafe { std::alloc::System.alloc(l) }
        }
        unsafe fn dealloc(&self, p: *mut u8, l: std::alloc::Layout) {
            // SAFETY: as above.
            unsafe { std::alloc::System.dealloc(p, l) }
        }
        unsafe fn realloc(&self, p: *mut u8, l: std::alloc::Layout, n: usize) -> *mut u8 {
            note(n.saturating_sub(l.size()));
            // SAFETY: as above.
            unsafe { std::alloc::System.realloc(p, l, n) }
        }
    }

    use crate::{DriveFeedback, ImuFeedback, SensorFrame};

    /// A sensor frame whose every field is a known function of `i` (and `valid` = 1).
    pub fn sensor_frame_for(i: u64) -> SensorFrame {
        let x = i as f64;
        let drive = |k: f64| DriveFeedback {
            position: x * 0.001 + k,
            velocity: x * 0.01 - k,
            torque: k * 0.5,
            statusword: 0x0237,
            _reserved: [0; 6],
        };
        let mut frame = SensorFrame {
            sync_counter: i,
            sync_stamp_ns: 1_000 + i * 2_000_000,
            wheel_left: drive(1.0),
            wheel_right: drive(2.0),
            posture: drive(3.0),
            imu: ImuFeedback {
                angular_rate: [x, -x, 0.5 * x],
                acceleration: [0.0, 0.1 * x, 9.81],
            },
            missing: (i % 3) as u32,
            ..SensorFrame::default()
        };
        frame.header.set_valid(true);
        frame
    }

    /// Prints one benchmark line: `name`, the count and the p50 / p90 / p99 / max of
    /// `samples_ns` in µs (sorts them). The bench binaries' one format.
    pub fn print_percentiles(name: &str, samples_ns: &mut [u64]) {
        if samples_ns.is_empty() {
            println!("{name:<44} no samples");
            return;
        }
        samples_ns.sort_unstable();
        let at =
            |q: f64| samples_ns[((samples_ns.len() - 1) as f64 * q).round() as usize] as f64 / 1e3;
        println!(
            "{name:<44} n={:<6} p50 {:>8.1} µs  p90 {:>8.1} µs  p99 {:>8.1} µs  max {:>8.1} µs",
            samples_ns.len(),
            at(0.50),
            at(0.90),
            at(0.99),
            at(1.0)
        );
    }

    /// Sends SIGTERM to `child` (a process the test started, its stderr piped) and waits up to
    /// `timeout` for it to exit (panics past it): its exit code and what it wrote to stderr.
    pub fn sigterm_and_wait(
        mut child: std::process::Child,
        timeout: core::time::Duration,
    ) -> (Option<i32>, String) {
        // SAFETY: signalling our own child.
        unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
        let t = std::time::Instant::now();
        let code = loop {
            if let Some(s) = child.try_wait().expect("waiting for the child") {
                break s.code();
            }
            assert!(t.elapsed() < timeout, "no exit {timeout:?} after SIGTERM");
            std::thread::sleep(core::time::Duration::from_millis(5));
        };
        let mut err = String::new();
        if let Some(mut stderr) = child.stderr.take() {
            std::io::Read::read_to_string(&mut stderr, &mut err).expect("reading its stderr");
        }
        (code, err)
    }
}

#[cfg(test)]
mod tests {
    /// The recipe in the crate docs (compiled as a doctest) is the one in docs/topics.md.
    #[test]
    fn docs_recipe_is_the_compiled_one() {
        let doc =
            std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../../docs/topics.md"))
                .expect("docs/topics.md");
        let start = doc
            .find("```rust\nuse porter_topics::*;")
            .expect("recipe in docs")
            + 8;
        let end = start + doc[start..].find("```\n").unwrap();
        let in_doc = &doc[start..end];

        let src = include_str!("lib.rs");
        let start = src.find("//! ```no_run\n").unwrap() + "//! ```no_run\n".len();
        let end = start + src[start..].find("//! ```\n").unwrap();
        let in_lib: String = src[start..end]
            .lines()
            .map(|l| {
                l.strip_prefix("//! ")
                    .unwrap_or(l.strip_prefix("//!").unwrap_or(l))
            })
            .map(|l| format!("{l}\n"))
            .collect();
        assert_eq!(in_lib, in_doc);
    }
}
