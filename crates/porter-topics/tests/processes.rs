//! Real processes, real shared memory: a second process (`porter-topics-peer`) publishes,
//! waits, is signalled or killed; this test process subscribes through a WaitSet. Each test has
//! its own iceoryx2 root (and so its own /dev/shm prefix), so they run in parallel and never
//! touch the host's /tmp/iceoryx2.

mod common;

use std::time::Duration;

use common::Peer;
use porter_topics::testing::sensor_frame_for;
use porter_topics::*;

/// The peer publishes 5 frames 1 ms apart once one subscriber is there.
const PUBLISH_5: [&str; 7] = [
    "publish",
    "--count",
    "5",
    "--period-us",
    "1000",
    "--wait-subscribers",
    "1",
];

const LONG: Duration = Duration::from_secs(20);

fn node_of(nodes: &[NodeInfo], pid: i32) -> Option<&NodeInfo> {
    nodes.iter().find(|n| n.pid == Some(pid))
}

#[test]
fn subscriber_receives_every_frame_from_another_process() {
    const N: u64 = 250;
    let root = ScratchRoot::new("frames");
    let ipc = IpcNode::open("test-subscriber", root.config()).unwrap();
    let frames = ipc.subscriber(SENSOR_FRAME).unwrap();
    let waitset = waitset().unwrap();
    let guard = waitset
        .attach_deadline(&frames, Duration::from_secs(5))
        .unwrap();

    let count = N.to_string();
    let mut peer = Peer::spawn(
        &root,
        &[
            "publish",
            "--count",
            &count,
            "--period-us",
            "2000",
            "--wait-subscribers",
            "1",
        ],
    );
    let ready = peer.expect("ready", LONG);
    let nodes = ipc.list_nodes().unwrap();
    let publisher = node_of(&nodes, peer.pid()).unwrap_or_else(|| panic!("{ready}: {nodes:?}"));
    assert_eq!(publisher.name.as_deref(), Some(process::CANIO));
    assert_eq!(publisher.liveness, NodeLiveness::Alive);

    let mut received: Vec<SensorFrame> = Vec::new();
    let mut wakeups = 0;
    let exit = run_for(&waitset, LONG, |id| {
        if id.has_event_from(&guard) {
            wakeups += 1;
            frames.drain(|f| received.push(*f)).unwrap();
            if received.len() as u64 >= N {
                return CallbackProgression::Stop;
            }
        } else if id.has_missed_deadline(&guard) {
            panic!("no frame for 5 s after {} frames", received.len());
        }
        CallbackProgression::Continue
    })
    .unwrap();
    assert_eq!(exit, Some(Exit::Stopped));

    assert_eq!(received.len() as u64, N);
    for (i, frame) in received.iter().enumerate() {
        let seq = i as u64 + 1;
        assert_eq!(
            frame.header.seq, seq,
            "sequence numbers 1..=N, none missing"
        );
        let mut expected = sensor_frame_for(seq);
        expected.header.seq = seq;
        expected.header.stamp_ns = frame.header.stamp_ns;
        assert_eq!(*frame, expected, "payload of frame {seq}");
    }
    for pair in received.windows(2) {
        assert!(
            pair[1].header.stamp_ns > pair[0].header.stamp_ns,
            "stamps strictly monotonic"
        );
    }
    let first = received[0].header.stamp_ns;
    let last = received[N as usize - 1].header.stamp_ns;
    let span_ms = (last - first) as f64 / 1e6;
    assert!(
        span_ms > 0.4 * 2.0 * (N - 1) as f64,
        "paced at ~2 ms: {span_ms} ms"
    );
    assert!(
        last <= monotonic_ns(),
        "stamps are CLOCK_MONOTONIC of this machine"
    );
    let stats = frames.stats();
    assert_eq!((stats.received, stats.missed, stats.restarts), (N, 0, 0));
    assert!(
        wakeups >= 10,
        "woken by notifications, not by polling: {wakeups}"
    );

    peer.expect("published", LONG);
    assert!(peer.wait(LONG).success());
}

#[test]
fn sigterm_or_sigint_ends_the_waitset_cleanly_and_leaves_no_node() {
    let root = ScratchRoot::new("sigterm");
    let cases: [(i32, &[&str]); 4] = [
        (libc::SIGTERM, &[]),
        (libc::SIGINT, &[]),
        // The case iceoryx2's own handling misses: the WaitSet runs in a worker thread, the
        // signal lands on the main thread, and nothing else would ever wake the wait.
        (libc::SIGTERM, &["--in-thread", "--notification-only"]),
        // What systemd sends on stop: SIGTERM immediately followed by SIGCONT.
        (libc::SIGTERM, &["--notification-only"]),
    ];
    for (i, (signal, extra)) in cases.iter().enumerate() {
        let mut args = vec!["wait"];
        args.extend_from_slice(extra);
        let mut peer = Peer::spawn(&root, &args);
        peer.expect("ready", LONG);
        let pid = peer.pid();
        let before = list_nodes(root.config()).unwrap();
        assert_eq!(
            node_of(&before, pid).map(|n| n.liveness),
            Some(NodeLiveness::Alive),
            "case {i}: {before:?}"
        );

        peer.signal(*signal);
        if i == 3 {
            peer.signal(libc::SIGCONT);
        }
        let status = peer.wait(Duration::from_secs(5));
        assert_eq!(
            status.code(),
            Some(0),
            "case {i}: exit code 0, not killed by the signal"
        );
        let out = peer.output();
        let expected = format!("exit: terminated signal {signal}");
        assert!(
            out.iter().any(|l| l.starts_with(&expected)),
            "case {i}: {out:?}"
        );

        let after = list_nodes(root.config()).unwrap();
        assert!(
            node_of(&after, pid).is_none(),
            "case {i}: node left behind: {after:?}"
        );
        assert!(
            after.iter().all(|n| n.liveness != NodeLiveness::Dead),
            "case {i}: {after:?}"
        );
    }
}

#[test]
fn sigkilled_publisher_is_cleaned_up_and_a_restart_rejoins() {
    let root = ScratchRoot::new("sigkill");
    let ipc = IpcNode::open("test-subscriber", root.config()).unwrap();
    let frames = ipc.subscriber(SENSOR_FRAME).unwrap();
    let waitset = waitset().unwrap();
    let guard = waitset.attach_notification(&frames).unwrap();

    let collect = |want: usize, received: &mut Vec<SensorFrame>, died: &mut bool| {
        let exit = run_for(&waitset, LONG, |id| {
            if id.has_event_from(&guard) {
                let wake = frames.drain(|f| received.push(*f)).unwrap();
                *died |= wake.publisher_died;
                if received.len() >= want {
                    return CallbackProgression::Stop;
                }
            }
            CallbackProgression::Continue
        })
        .unwrap();
        assert_eq!(
            exit,
            Some(Exit::Stopped),
            "got {} of {want}",
            received.len()
        );
    };

    // First life: 5 frames, then it holds, alive, in its WaitSet.
    let mut first = Peer::spawn(&root, &[&PUBLISH_5[..], &["--hold"]].concat());
    first.expect("ready", LONG);
    let mut received = Vec::new();
    let mut died = false;
    collect(5, &mut received, &mut died);
    first.expect("published 5", LONG);
    assert_eq!(frames.publisher_count(), 1);

    // kill -9: no chance to clean up.
    let pid = first.pid();
    first.signal(libc::SIGKILL);
    let status = first.wait(LONG);
    assert_eq!(status.code(), None, "killed by a signal");
    let nodes = ipc.list_nodes().unwrap();
    let dead = node_of(&nodes, pid).unwrap_or_else(|| panic!("{nodes:?}"));
    assert_eq!(dead.liveness, NodeLiveness::Dead);
    assert_eq!(dead.name.as_deref(), Some(process::CANIO));
    assert_eq!(
        frames.publisher_count(),
        1,
        "the dead publisher still holds its slot"
    );

    let report = ipc.cleanup_dead_nodes().unwrap();
    assert_eq!(report.failed, vec![]);
    assert_eq!(report.removed.len(), 1, "{report:?}");
    assert_eq!(report.removed[0].pid, Some(pid));
    assert!(node_of(&ipc.list_nodes().unwrap(), pid).is_none());
    assert_eq!(frames.publisher_count(), 0, "the slot is free again");
    let wake = frames.take_events().unwrap();
    assert!(
        wake.publisher_died,
        "listeners hear of the dead publisher: {wake:?}"
    );

    // Second life: a new publisher on the same service; our subscriber keeps receiving.
    let mut second = Peer::spawn(&root, &PUBLISH_5);
    second.expect("ready", LONG);
    collect(10, &mut received, &mut died);
    assert!(second.wait(LONG).success());
    let seqs: Vec<u64> = received.iter().map(|f| f.header.seq).collect();
    assert_eq!(seqs, [1, 2, 3, 4, 5, 1, 2, 3, 4, 5]);
    assert_eq!(
        frames.stats().restarts,
        1,
        "the sequence restart is visible"
    );
}

#[test]
fn one_root_is_shared_and_another_root_is_invisible() {
    let shared = ScratchRoot::new("share-a");
    let other = ScratchRoot::new("share-b");
    // The peer creates the services this time; the subscribers open them afterwards.
    let mut peer = Peer::spawn(
        &shared,
        &[
            "publish",
            "--count",
            "3",
            "--period-us",
            "1000",
            "--wait-subscribers",
            "1",
            "--hold",
        ],
    );
    peer.expect("ready", LONG);
    let here = IpcNode::open("test-a", shared.config()).unwrap();
    let there = IpcNode::open("test-b", other.config()).unwrap();
    let same_root = here.subscriber(SENSOR_FRAME).unwrap();
    let other_root = there.subscriber(SENSOR_FRAME).unwrap();

    peer.expect("published 3", LONG);
    assert_eq!(same_root.publisher_count(), 1);
    assert_eq!(other_root.publisher_count(), 0);
    let mut n = 0;
    same_root.drain(|_| n += 1).unwrap();
    assert_eq!(n, 3);
    assert_eq!(other_root.latest().unwrap(), None);
    assert!(
        list_nodes(other.config())
            .unwrap()
            .iter()
            .all(|n| n.pid != Some(peer.pid()))
    );

    peer.signal(libc::SIGTERM);
    assert!(peer.wait(LONG).success());
}
