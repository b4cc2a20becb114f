//! The live recording loop on the host (real iceoryx2 shared memory under a scratch root, no
//! CAN): a publisher in this process, the recorder in a thread. Every sample published is in
//! the file or counted as missed; a burst beyond the subscriber's buffer is counted, not lost
//! silently.

mod common;

use std::time::{Duration, Instant};

use porter_record::capture::{CaptureOptions, capture};
use porter_record::{RecorderOptions, Recording};
use porter_topics::testing::sensor_frame_for;
use porter_topics::{IpcNode, SENSOR_FRAME, STATE_ESTIMATE, ScratchRoot, process};

#[test]
fn every_published_sample_is_recorded_or_counted_as_missed() {
    let root = ScratchRoot::new("rec-capture");
    let dir = std::env::temp_dir().join(format!("porter-record-capture-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("capture.mcap");
    let ipc = root.config().clone();
    let options = CaptureOptions {
        path: path.clone(),
        duration: Some(Duration::from_millis(2500)),
        recorder: RecorderOptions::default(),
        progress: false,
    };
    let mut info = common::info();
    info.started_monotonic_ns = porter_topics::monotonic_ns();
    let recorder = std::thread::spawn(move || capture(&ipc, info, &options));

    let node = IpcNode::open(process::CANIO, root.config()).unwrap();
    let frames = node.publisher(SENSOR_FRAME).unwrap();
    // The recorder is connected once the publisher sees a subscriber.
    let t0 = Instant::now();
    while frames.subscriber_count() == 0 {
        assert!(
            t0.elapsed() < Duration::from_secs(10),
            "the recorder never subscribed"
        );
        std::thread::sleep(Duration::from_millis(5));
    }
    // Paced at 500 Hz: all of it must arrive.
    let paced = 200;
    for i in 0..paced {
        frames.publish(sensor_frame_for(i)).unwrap();
        std::thread::sleep(Duration::from_millis(2));
    }
    // The recorder drains every 5 ms: give it a few of those (a loaded machine delays it)
    // to take the paced part's last samples before the burst overwrites its buffer.
    std::thread::sleep(Duration::from_millis(100));
    // A burst of 1000 back to back: the subscriber buffers 128, the recorder wakes every
    // 5 ms, so most of it overflows.
    let burst = 1000;
    for i in 0..burst {
        frames.publish(sensor_frame_for(paced + i)).unwrap();
    }
    drop(frames);
    drop(node);
    let done = recorder.join().unwrap().expect("the capture ran");
    assert_eq!(done.summary.stop_reason, "duration");

    let rec = Recording::read(&path).unwrap();
    let s = rec.summary.clone().unwrap();
    let ch = &s.channels[0];
    assert_eq!(ch.topic, SENSOR_FRAME.name());
    let published = paced + burst;
    assert_eq!(ch.first_seq, 1, "connected before the first sample");
    assert_eq!(
        ch.last_seq, published,
        "the burst's last sample is the last recorded"
    );
    assert_eq!(
        ch.messages + ch.missed,
        published,
        "recorded {} + missed {} of {published}",
        ch.messages,
        ch.missed
    );
    assert!(ch.missed > 0, "a burst of {burst} overflowed nothing?");
    assert!(ch.messages >= paced, "{} recorded", ch.messages);
    // The paced part is there whole: seq 1..=200 without a gap.
    let seqs: Vec<u32> = rec
        .messages_on(SENSOR_FRAME.name())
        .map(|m| m.sequence)
        .collect();
    assert_eq!(
        seqs[..paced as usize],
        (1..=paced as u32).collect::<Vec<_>>()[..]
    );
    // Each message is the frame published, stamped by the publisher.
    let decoded = rec.decode(SENSOR_FRAME).unwrap();
    for (m, f) in rec.messages_on(SENSOR_FRAME.name()).zip(&decoded) {
        assert_eq!(m.log_time, f.header.stamp_ns);
        let mut want = sensor_frame_for(f.header.seq - 1);
        want.header = f.header;
        assert_eq!(*f, want);
    }
    // The other channels exist and got nothing.
    let est = s
        .channels
        .iter()
        .find(|c| c.topic == STATE_ESTIMATE.name())
        .unwrap();
    assert_eq!(est.messages, 0);
    assert_eq!(s.missed, ch.missed);
    assert!(
        (2.4..10.0).contains(&done.duration_s),
        "{}",
        done.duration_s
    );
    std::fs::remove_dir_all(&dir).unwrap();
}
