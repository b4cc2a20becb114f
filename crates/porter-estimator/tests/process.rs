//! The real binary under a scratch iceoryx2 root: this test is canio (the registered
//! publisher of porter/sensor_frame), publishes synthetic frames in bursts and checks one
//! estimate per frame, in order, equal to what the library computes from the same frames; a
//! pause is logged once when the frames stop and once when they resume; SIGTERM → exit 0.

mod common;

use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc::{Receiver, channel};
use std::time::{Duration, Instant};

use common::{CONFIG, Synth, Truth, config};
use porter_estimator::Estimator;
use porter_topics::{
    IpcNode, Publisher, SENSOR_FRAME, STATE_ESTIMATE, ScratchRoot, SensorFrame, StateEstimate,
    Subscriber, monotonic_ns, process,
};

const BIN: &str = env!("CARGO_BIN_EXE_porter-estimator");
const LONG: Duration = Duration::from_secs(20);

/// The child, its stderr lines as they come, killed on drop if still running.
struct Proc {
    child: Child,
    lines: Receiver<String>,
    seen: Vec<String>,
}

impl Proc {
    fn spawn(args: &[&str]) -> Proc {
        let mut child = Command::new(BIN)
            .args(args)
            .env("RUST_LOG", "info")
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .expect("spawn porter-estimator");
        let stderr = child.stderr.take().unwrap();
        let (tx, lines) = channel();
        std::thread::spawn(move || {
            for line in BufReader::new(stderr).lines().map_while(Result::ok) {
                if tx.send(line).is_err() {
                    break;
                }
            }
        });
        Proc {
            child,
            lines,
            seen: Vec::new(),
        }
    }

    /// The lines logged since the last call.
    fn new_lines(&mut self) -> Vec<String> {
        let fresh: Vec<String> = self.lines.try_iter().collect();
        self.seen.extend(fresh.iter().cloned());
        fresh
    }

    fn alive(&mut self) -> bool {
        self.child.try_wait().unwrap().is_none()
    }

    fn wait(&mut self, timeout: Duration) -> Option<i32> {
        let t = Instant::now();
        loop {
            if let Some(s) = self.child.try_wait().unwrap() {
                return s.code();
            }
            assert!(t.elapsed() < timeout, "no exit within {timeout:?}");
            std::thread::sleep(Duration::from_millis(5));
        }
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        if self.alive() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

/// The estimator running under a scratch iceoryx2 root, with this test as canio (the
/// publisher of porter/sensor_frame) and as control (reading its estimates), both connected.
struct Connected {
    proc: Proc,
    frames: Publisher<SensorFrame>,
    estimates: Subscriber<StateEstimate>,
    /// What must live as long as the ports: canio's and control's nodes, the root.
    _keep: (IpcNode, IpcNode, ScratchRoot),
}

impl Connected {
    fn start(root_name: &str) -> Connected {
        let root = ScratchRoot::new(root_name);
        let (_, root_path) = root.env();
        let mut proc = Proc::spawn(&["--config", CONFIG, "--iox2-root", root_path]);
        let canio = IpcNode::open(process::CANIO, root.config()).unwrap();
        let frames = canio.publisher(SENSOR_FRAME).unwrap();
        let control = IpcNode::open(process::CONTROL, root.config()).unwrap();
        let estimates = control.subscriber(STATE_ESTIMATE).unwrap();
        let t = Instant::now();
        while frames.subscriber_count() < 1 || estimates.publisher_count() < 1 {
            assert!(proc.alive(), "estimator exited: {:?}", proc.new_lines());
            assert!(t.elapsed() < LONG, "estimator never connected");
            std::thread::sleep(Duration::from_millis(5));
        }
        Connected {
            proc,
            frames,
            estimates,
            _keep: (canio, control, root),
        }
    }
}

fn count(lines: &[String], what: &str) -> usize {
    lines.iter().filter(|l| l.contains(what)).count()
}

#[test]
fn one_estimate_per_frame_as_the_library_computes_it_and_sigterm_exits_0() {
    let cfg = config();
    let Connected {
        mut proc,
        frames,
        estimates,
        _keep,
    } = Connected::start("estimator");

    let t_start = monotonic_ns();
    let mut synth = Synth::new(&cfg, 31);
    synth.t0_ns = t_start;
    let motion = |t: f64| {
        Truth {
            v: 1.667,
            omega: 1.766,
            ..Truth::at(t)
        }
        .with_roll_step(-0.24, 0.2, 0.4)
    };
    let mut local = Estimator::new(&cfg);
    let mut expected: Vec<StateEstimate> = Vec::new();
    let mut received: Vec<StateEstimate> = Vec::new();
    const BURST: u64 = 10;
    const BURSTS: u64 = 30;
    const PAUSE_AFTER: u64 = 15;
    // The pause shows in the SYNC stamps too: the estimator resets on the gap (so does the
    // local one).
    let pause_ns = 300_000_000;
    let mut shift_ns = 0;
    for burst in 0..BURSTS {
        if burst == PAUSE_AFTER {
            // A stall of this test's sender before the pause (a loaded machine) is a gap too,
            // and one logged less than a second before holds the pause's line back (seen
            // once with two builds beside the test).
            let before = proc.new_lines();
            let earlier_gap = count(&before, "sensor frames stopped") > 0;
            std::thread::sleep(Duration::from_nanos(pause_ns));
            shift_ns = pause_ns;
            let during = proc.new_lines();
            // 30 deadlines passed; logged once (at most once after an earlier gap).
            let stopped = count(&during, "sensor frames stopped");
            if earlier_gap {
                assert!(stopped <= 1, "{before:?} {during:?}");
            } else {
                assert_eq!(stopped, 1, "{during:?}");
            }
            assert_eq!(count(&during, "resumed"), 0, "{during:?}");
        }
        for i in burst * BURST..(burst + 1) * BURST {
            let mut frame = synth.frame(i, &motion(i as f64 * 0.002));
            frame.sync_stamp_ns += shift_ns;
            let stamp = frame.header.stamp_ns + shift_ns;
            let seq = frames.publish_at(stamp, frame).unwrap();
            let mut sent = frame;
            sent.header.seq = seq;
            sent.header.stamp_ns = stamp;
            expected.push(local.update(&sent));
        }
        let t = Instant::now();
        while received.len() < expected.len() {
            estimates.drain(|e| received.push(*e)).unwrap();
            assert!(
                t.elapsed() < LONG,
                "{} of {} estimates",
                received.len(),
                expected.len()
            );
            std::thread::sleep(Duration::from_micros(500));
        }
    }
    assert_eq!(received.len(), expected.len(), "one estimate per frame");
    let now = monotonic_ns();
    for (i, (got, want)) in received.iter().zip(&expected).enumerate() {
        assert_eq!(got.sensor_seq, i as u64 + 1, "in order, none missed");
        assert_eq!(got.header.seq, want.header.seq);
        // The publisher stamps the publish time.
        assert!((t_start..=now).contains(&got.header.stamp_ns));
        let mut got = *got;
        got.header.stamp_ns = want.header.stamp_ns;
        assert_eq!(got, *want, "estimate {}", i + 1);
    }
    // The run covered both: settling (twice: start and the gap) and valid estimates.
    let settle = cfg.estimator.settle_frames as usize;
    let pause_at = (PAUSE_AFTER * BURST) as usize;
    assert!(!received[settle - 1].header.is_valid() && received[settle].header.is_valid());
    assert!(!received[pause_at + settle - 1].header.is_valid());
    assert!(received[pause_at + settle].header.is_valid());
    assert_eq!(local.resets(), 2);

    // Frames stop before the signal: logged once more.
    std::thread::sleep(Duration::from_millis(100));
    // SAFETY: signalling our own child.
    assert_eq!(
        unsafe { libc::kill(proc.child.id() as i32, libc::SIGTERM) },
        0
    );
    assert_eq!(proc.wait(LONG), Some(0), "{:?}", proc.new_lines());
    std::thread::sleep(Duration::from_millis(50));
    proc.new_lines();
    let all = proc.seen.clone();
    println!("{}", all.join("\n"));
    assert_eq!(count(&all, "estimator started"), 1, "{all:?}");
    assert_eq!(count(&all, "first sensor frame"), 1, "{all:?}");
    assert!(count(&all, "filters reset") >= 1, "{all:?}");
    let (stops, resumes) = (
        count(&all, "sensor frames stopped"),
        count(&all, "sensor frames resumed"),
    );
    // A stop is logged at most once a second (the shell's GAP_LOG_EVERY_NS: a stalling bus
    // must not flood the journal), and each logged stop but possibly the last is followed by
    // one resume; the gaps counter still counts every missed deadline.
    assert!(
        stops >= 1 && (resumes == stops || resumes + 1 == stops),
        "{all:?}"
    );
    assert_eq!(count(&all, "estimator stopped"), 1, "{all:?}");
}

/// Frames whose notifications were lost (published without them) are estimated at the next
/// deadline wake-ups, counted and logged, instead of waiting for a notification that may never
/// come (a CI run's systemd guest: the estimator stopped estimating while canio kept publishing,
/// and the robot fell; docs/deployment.md).
#[test]
fn frames_without_their_notification_are_estimated_at_the_deadline() {
    let cfg = config();
    let Connected {
        mut proc,
        frames,
        estimates,
        _keep,
    } = Connected::start("estimator-unnotified");
    let mut synth = Synth::new(&cfg, 5);
    synth.t0_ns = monotonic_ns();
    let mut received: Vec<StateEstimate> = Vec::new();
    let wait_for = |n: usize, received: &mut Vec<StateEstimate>| {
        let t = Instant::now();
        while received.len() < n && t.elapsed() < LONG {
            estimates.drain(|e| received.push(*e)).unwrap();
            std::thread::sleep(Duration::from_micros(500));
        }
    };
    for i in 0..5 {
        frames
            .publish(synth.frame(i, &Truth::at(i as f64 * 0.002)))
            .unwrap();
    }
    wait_for(5, &mut received);
    assert_eq!(received.len(), 5, "notified frames: {:?}", proc.new_lines());
    // Two deadlines' worth, the second found with no notification between: a stream of
    // notifications that no longer arrive, not a frame that beat its notification.
    for batch in [5..10, 10..15] {
        let n = batch.end as usize;
        for i in batch {
            frames
                .publish_unnotified(synth.frame(i, &Truth::at(i as f64 * 0.002)))
                .unwrap();
        }
        wait_for(n, &mut received);
    }
    let seqs: Vec<u64> = received.iter().map(|e| e.sensor_seq).collect();
    assert_eq!(
        seqs,
        (1..=15).collect::<Vec<u64>>(),
        "{:?}",
        proc.new_lines()
    );
    std::thread::sleep(Duration::from_millis(100));
    let lines = proc.new_lines();
    let all: Vec<String> = proc.seen.clone();
    println!("{}", all.join("\n"));
    assert_eq!(
        count(&all, "sensor frames arriving without their notifications"),
        1,
        "{lines:?}"
    );
    assert!(
        all.iter()
            .any(|l| l.contains("without their notifications") && l.contains("frames=10")),
        "{all:?}"
    );
}

#[test]
fn start_up_errors_are_exit_1_and_a_bad_command_line_exit_2() {
    let out = Command::new(BIN)
        .args(["--config", "/nonexistent/porter.toml"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("porter-estimator: error:"), "{err}");
    assert!(err.contains("/nonexistent/porter.toml"), "{err}");
    let out = Command::new(BIN).args(["--bogus"]).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
}
