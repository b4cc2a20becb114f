//! Port semantics that need no second process: QoS, history, the one-publisher rule, type
//! checking, the WaitSet attachments (fd, interval, every topic at once).

use std::io::{Read, Write};
use std::os::fd::AsFd;
use std::os::unix::net::UnixStream;
use std::time::Duration;

use porter_topics::*;

#[test]
fn late_subscriber_gets_the_latest_sample_as_history() {
    let root = ScratchRoot::new("history");
    let canio = IpcNode::open(process::CANIO, root.config()).unwrap();
    let status = IpcNode::open(process::STATUS, root.config()).unwrap();
    let publisher = canio.publisher(DRIVE_STATUS).unwrap();
    for _ in 0..3 {
        publisher.publish(DriveStatus::default()).unwrap();
    }
    let late = status.subscriber(DRIVE_STATUS).unwrap();
    assert_eq!(
        late.latest().unwrap(),
        None,
        "history is handed over by the publisher"
    );
    publisher.update_connections().unwrap();
    let got = late
        .latest()
        .unwrap()
        .expect("history 1: the last sample before connecting");
    assert_eq!(got.header.seq, 3);
    publisher.publish(DriveStatus::default()).unwrap();
    assert_eq!(late.latest().unwrap().unwrap().header.seq, 4);

    // Requests keep no history: a late (restarted) watchdog must not replay an old reset.
    let cli = IpcNode::open(process::STATUS, root.config()).unwrap();
    let reset = cli.publisher(SAFETY_RESET_REQUEST).unwrap();
    reset
        .publish(SafetyResetRequest {
            request_id: 7,
            ..Default::default()
        })
        .unwrap();
    let watchdog = IpcNode::open(process::WATCHDOG, root.config()).unwrap();
    let requests = watchdog.subscriber(SAFETY_RESET_REQUEST).unwrap();
    reset.update_connections().unwrap();
    assert_eq!(requests.latest().unwrap(), None);
}

#[test]
fn publish_stamps_sequences_and_keeps_valid() {
    let root = ScratchRoot::new("stamp");
    let ipc = IpcNode::open(process::WATCHDOG, root.config()).unwrap();
    let publisher = ipc.publisher(SAFETY_STATE).unwrap();
    let control = IpcNode::open(process::CONTROL, root.config()).unwrap();
    let subscriber = control.subscriber(SAFETY_STATE).unwrap();
    let mut state = SafetyState::default();
    state.set_level(SafetyLevel::Degraded);
    state.set_reason(SafetyReason::MpcStale);
    state.set_reason_text("porter/mpc_reference stale 260 ms");
    state.header.set_valid(true);
    state.header.seq = 999; // overwritten
    let before = monotonic_ns();
    assert_eq!(publisher.publish(state).unwrap(), 1);
    assert_eq!(publisher.publish_at(42, state).unwrap(), 2);
    let mut got = Vec::new();
    let wake = subscriber.drain(|s| got.push(*s)).unwrap();
    assert_eq!(wake.samples, 2);
    assert_eq!(wake.notifications, 2);
    assert_eq!(got[0].header.seq, 1);
    assert!(got[0].header.stamp_ns >= before && got[0].header.stamp_ns <= monotonic_ns());
    assert_eq!(got[1].header.stamp_ns, 42, "time as an input");
    assert!(got[0].header.is_valid());
    assert_eq!(got[0].level(), SafetyLevel::Degraded);
    assert_eq!(got[0].reason(), Some(SafetyReason::MpcStale));
    assert_eq!(got[0].reason_text(), "porter/mpc_reference stale 260 ms");
    assert_eq!(publisher.last_seq(), 2);
    assert_eq!(publisher.subscriber_count(), 1);
}

#[test]
fn only_the_registered_process_may_publish_and_only_one_at_a_time() {
    let root = ScratchRoot::new("onepub");
    let control = IpcNode::open(process::CONTROL, root.config()).unwrap();
    let err = control.publisher(SENSOR_FRAME).unwrap_err();
    let text = err.to_string();
    assert!(matches!(err, TopicsError::NotThePublisher { .. }), "{text}");
    assert!(
        text.contains("porter/sensor_frame") && text.contains("canio"),
        "{text}"
    );

    let canio = IpcNode::open(process::CANIO, root.config()).unwrap();
    let _first = canio.publisher(SENSOR_FRAME).unwrap();
    let second_canio = IpcNode::open(process::CANIO, root.config()).unwrap();
    let err = second_canio.publisher(SENSOR_FRAME).unwrap_err();
    let text = err.to_string();
    assert!(matches!(err, TopicsError::CreatePublisher { .. }), "{text}");
    assert!(text.contains("porter/sensor_frame"), "{text}");
}

#[test]
fn a_process_reads_only_the_topics_the_process_table_lists() {
    let root = ScratchRoot::new("reads");
    // control reads the estimate (the table says so), not the raw sensor frame.
    let control = IpcNode::open(process::CONTROL, root.config()).unwrap();
    control.subscriber(STATE_ESTIMATE).unwrap();
    let err = control.subscriber(SENSOR_FRAME).unwrap_err();
    let text = err.to_string();
    assert!(matches!(err, TopicsError::NotAReader { .. }), "{text}");
    assert!(
        text.contains("porter/sensor_frame") && text.contains("\"control\""),
        "{text}"
    );
    // Every topic at once is for the processes that read every topic.
    let Err(err) = control.all_subscribers() else {
        panic!("control may not open every topic");
    };
    assert!(matches!(err, TopicsError::NotAReader { .. }), "{err}");
    let record = IpcNode::open(process::RECORD, root.config()).unwrap();
    assert_eq!(record.all_subscribers().unwrap().len(), TOPICS.len());
    // A node outside the table (a test's probe) reads anything.
    let probe = IpcNode::open("probe", root.config()).unwrap();
    probe.subscriber(SENSOR_FRAME).unwrap();
}

#[test]
fn a_different_payload_type_on_the_same_name_is_refused() {
    let root = ScratchRoot::new("types");
    let canio = IpcNode::open(process::CANIO, root.config()).unwrap();
    let _frames = canio.publisher(SENSOR_FRAME).unwrap();
    let wrong: Topic<MotionCommand> = MOTION_COMMAND.renamed("porter/sensor_frame");
    let err = open_subscriber(canio.node(), wrong).unwrap_err();
    let text = err.to_string();
    assert!(matches!(err, TopicsError::OpenPubSub { .. }), "{text}");
    assert!(
        text.contains("porter/sensor_frame") && text.contains("IncompatibleTypes"),
        "{text}"
    );
}

#[test]
fn every_topic_at_once_through_the_type_erased_subscribers() {
    let root = ScratchRoot::new("all");
    let status = IpcNode::open(process::STATUS, root.config()).unwrap();
    let subscribers = status.all_subscribers().unwrap();
    assert_eq!(subscribers.len(), TOPICS.len());
    for (sub, spec) in subscribers.iter().zip(TOPICS) {
        assert_eq!(sub.spec(), spec);
    }
    let waitset = waitset().unwrap();
    let guards: Vec<_> = subscribers
        .iter()
        .map(|s| waitset.attach_notification(&**s).unwrap())
        .collect();

    let mpc = IpcNode::open(process::MPC, root.config()).unwrap();
    let reference = mpc.publisher(MPC_REFERENCE).unwrap();
    let watchdog = IpcNode::open(process::WATCHDOG, root.config()).unwrap();
    let safety = watchdog.publisher(SAFETY_STATE).unwrap();
    reference.publish(MpcReference::default()).unwrap();
    safety.publish(SafetyState::default()).unwrap();
    safety.publish(SafetyState::default()).unwrap();

    let mut seen = vec![0usize; TOPICS.len()];
    let exit = run_for(&waitset, Duration::from_secs(5), |id| {
        for (i, guard) in guards.iter().enumerate() {
            if id.has_event_from(guard) {
                subscribers[i].drain_headers(&mut |_| seen[i] += 1).unwrap();
            }
        }
        if seen.iter().sum::<usize>() == 3 {
            CallbackProgression::Stop
        } else {
            CallbackProgression::Continue
        }
    })
    .unwrap();
    assert_eq!(exit, Some(Exit::Stopped));
    let index = |name| TOPICS.iter().position(|t| t.name == name).unwrap();
    assert_eq!(seen[index("porter/mpc_reference")], 1);
    assert_eq!(seen[index("porter/safety_state")], 2);
    assert_eq!(
        subscribers[index("porter/safety_state")].stats().last_seq,
        2
    );
}

#[test]
fn raw_fd_interval_and_deadline_wake_the_waitset() {
    let root = ScratchRoot::new("attach");
    let ipc = IpcNode::open(process::CONTROL, root.config()).unwrap();
    let estimates = ipc.subscriber(STATE_ESTIMATE).unwrap();
    let (can_like, mut peer) = UnixStream::pair().unwrap();
    can_like.set_nonblocking(true).unwrap();

    let waitset = waitset().unwrap();
    let fd = Fd::new(can_like.as_fd()).unwrap();
    let fd_guard = waitset.attach_notification(&fd).unwrap();
    let tick = waitset.attach_interval(Duration::from_millis(5)).unwrap();
    let stale = STATE_ESTIMATE
        .spec()
        .stale_after(&Rates::default())
        .unwrap();
    let deadline = waitset.attach_deadline(&estimates, stale).unwrap();

    peer.write_all(b"frame").unwrap();
    let (mut fd_events, mut ticks, mut missed) = (0, 0, 0);
    let exit = run_for(&waitset, Duration::from_secs(5), |id| {
        if id.has_event_from(&fd_guard) {
            let mut buf = [0u8; 16];
            // Read until EAGAIN, like the CAN socket.
            while let Ok(n) = (&can_like).read(&mut buf) {
                assert_eq!(&buf[..n], b"frame");
                fd_events += 1;
            }
        } else if id.has_event_from(&tick) {
            ticks += 1;
        } else if id.has_missed_deadline(&deadline) {
            missed += 1;
        }
        if fd_events >= 1 && ticks >= 3 && missed >= 1 {
            CallbackProgression::Stop
        } else {
            CallbackProgression::Continue
        }
    })
    .unwrap();
    assert_eq!(
        exit,
        Some(Exit::Stopped),
        "fd {fd_events} ticks {ticks} missed {missed}"
    );
    assert_eq!(fd_events, 1);
}

/// A node and its ports are iceoryx2 resources under the root; once dropped, nothing is left
/// but iceoryx2's persistent per-domain node counter, which `leftover_resources` ignores.
#[test]
fn leftover_resources_lists_what_a_live_node_holds_and_nothing_after_it() {
    let root = ScratchRoot::new("leftover");
    assert_eq!(
        leftover_resources(root.config()).unwrap(),
        Vec::<String>::new()
    );
    {
        let node = IpcNode::open(process::ESTIMATOR, root.config()).unwrap();
        let _p = node.publisher(STATE_ESTIMATE).unwrap();
        let left = leftover_resources(root.config()).unwrap();
        assert!(
            left.iter().any(|l| l.starts_with("node estimator")),
            "{left:#?}"
        );
        assert!(
            left.len() > 1,
            "the node and the service's resources: {left:#?}"
        );
    }
    let left = leftover_resources(root.config()).unwrap();
    assert!(left.is_empty(), "{left:#?}");
}
