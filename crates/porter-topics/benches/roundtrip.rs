//! IPC hop latency for `SensorFrame` (192 B): publish → event notification → WaitSet wake-up →
//! receive (a copy out of shared memory), between two processes.
//!
//! The bench process publishes on `porter/bench/ping`; `porter-topics-peer echo` sleeps in its
//! WaitSet, receives each frame and republishes it on `porter/bench/pong`; the bench sleeps in
//! its WaitSet until the echo arrives. Reported per sample:
//! - round trip: two hops, both wake-ups included;
//! - one hop: the echo's publish stamp − the ping's publish stamp (same CLOCK_MONOTONIC), i.e.
//!   ping publish → echo wake-up → receive → echo stamps its reply.
//!
//! `cargo bench -p porter-topics --bench roundtrip [-- SAMPLES]`

use porter_topics::testing::print_percentiles;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use porter_topics::testing::sensor_frame_for;
use porter_topics::*;

const PING: Topic<SensorFrame> = SENSOR_FRAME.renamed("porter/bench/ping");
const PONG: Topic<SensorFrame> = SENSOR_FRAME.renamed("porter/bench/pong");
const WARMUP: usize = 1_000;

struct Echo(Child);

impl Drop for Echo {
    fn drop(&mut self) {
        // SAFETY: signalling our own child.
        unsafe { libc::kill(self.0.id() as i32, libc::SIGTERM) };
        let _ = self.0.wait();
    }
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let samples: usize = std::env::args()
        .skip(1)
        .find_map(|a| a.parse().ok())
        .unwrap_or(10_000);
    let root = ScratchRoot::new("bench");
    let (key, value) = root.env();
    let echo = Echo(
        Command::new(env!("CARGO_BIN_EXE_porter-topics-peer"))
            .args(["echo", "--ping", PING.name(), "--pong", PONG.name()])
            .env(key, value)
            .stdout(Stdio::null())
            .spawn()?,
    );

    let ipc = IpcNode::open("bench", root.config())?;
    let ping = open_publisher(ipc.node(), PING)?;
    let pong = open_subscriber(ipc.node(), PONG)?;
    let waitset = waitset()?;
    let guard = waitset
        .attach_notification(&pong)
        .map_err(|source| TopicsError::Attach {
            what: "pong",
            source,
        })?;

    let give_up = Instant::now() + Duration::from_secs(20);
    while ping.subscriber_count() == 0 || pong.publisher_count() == 0 {
        if Instant::now() > give_up {
            return Err("the echo process did not connect".into());
        }
        std::thread::sleep(Duration::from_millis(1));
    }

    let mut round_trip = Vec::with_capacity(samples);
    let mut one_hop = Vec::with_capacity(samples);
    let frame = sensor_frame_for(1);
    for i in 0..WARMUP + samples {
        let t0 = monotonic_ns();
        let seq = ping.publish_at(t0, frame)?;
        let mut reply = None;
        while reply.is_none() {
            let result = waitset.wait_and_process_once_with_timeout(
                |id| {
                    if id.has_event_from(&guard) {
                        let _ = pong.drain(|f| reply = Some(*f));
                    }
                    CallbackProgression::Continue
                },
                Duration::from_secs(1),
            );
            result?;
            if reply.is_none() && monotonic_ns() - t0 > 1_000_000_000 {
                return Err(format!("no echo for ping {seq} within 1 s").into());
            }
        }
        let t1 = monotonic_ns();
        let reply = reply.unwrap();
        assert_eq!(reply.sync_counter, frame.sync_counter);
        if i >= WARMUP {
            round_trip.push(t1 - t0);
            one_hop.push(reply.header.stamp_ns - t0);
        }
    }

    // Same process, for comparison: publish, then wake the same thread's WaitSet.
    let local = IpcNode::open("bench-local", root.config())?;
    let local_pub = open_publisher(local.node(), SENSOR_FRAME.renamed("porter/bench/local"))?;
    let local_sub = open_subscriber(local.node(), SENSOR_FRAME.renamed("porter/bench/local"))?;
    let local_ws = porter_topics::waitset()?;
    let local_guard =
        local_ws
            .attach_notification(&local_sub)
            .map_err(|source| TopicsError::Attach {
                what: "local",
                source,
            })?;
    let mut same_process = Vec::with_capacity(samples);
    for i in 0..WARMUP + samples {
        let t0 = monotonic_ns();
        local_pub.publish_at(t0, frame)?;
        let mut got = false;
        local_ws.wait_and_process_once_with_timeout(
            |id| {
                if id.has_event_from(&local_guard) {
                    got = matches!(local_sub.latest(), Ok(Some(_)));
                }
                CallbackProgression::Continue
            },
            Duration::from_secs(1),
        )?;
        assert!(got);
        if i >= WARMUP {
            same_process.push(monotonic_ns() - t0);
        }
    }

    println!(
        "porter-topics IPC latency, SensorFrame ({} B), {} cores, iceoryx2 0.10",
        core::mem::size_of::<SensorFrame>(),
        std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(0)
    );
    print_percentiles("one hop (publish → peer receive)", &mut one_hop);
    print_percentiles("round trip (two processes)", &mut round_trip);
    print_percentiles("same process (publish → wake)", &mut same_process);
    drop(echo);
    Ok(())
}
