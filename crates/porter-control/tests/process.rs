//! The real binary under a scratch iceoryx2 root: one command per estimate with the library's
//! torques for the same inputs, enable 0 for an invalid estimate, and SIGTERM → a last
//! disabled command and exit 0.

use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use porter_control::Controller;
use porter_topics::{
    ACTUATOR_COMMAND, ActuatorCommand, Header, IpcNode, MOTION_COMMAND, MotionCommand, Publisher,
    STATE_ESTIMATE, ScratchRoot, StateEstimate, Subscriber, estimate_valid, monotonic_ns, process,
};

const BIN: &str = env!("CARGO_BIN_EXE_porter-control");
const CONFIG: &str = porter_config::SHIPPED_CONFIG;
const MS: u64 = 1_000_000;

struct Kill(Child);
impl Drop for Kill {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn wait_for(what: &str, mut f: impl FnMut() -> bool) {
    let give_up = Instant::now() + Duration::from_secs(30);
    while !f() {
        assert!(Instant::now() < give_up, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(2));
    }
}

fn command_for(sub: &Subscriber<ActuatorCommand>, seq: u64) -> ActuatorCommand {
    let mut found = None;
    wait_for(&format!("the command for estimate {seq}"), || {
        while let Some(c) = sub.receive().unwrap() {
            if c.sensor_seq == seq {
                found = Some(c);
            }
        }
        found.is_some()
    });
    found.unwrap()
}

/// control under a scratch iceoryx2 root with a config of generous staleness (a slow machine
/// does not change the decisions under test), and this test as the estimator and the motion
/// source (publishing) and as canio (reading the commands), all connected.
struct Rig {
    dir: std::path::PathBuf,
    cfg: porter_config::Config,
    child: Kill,
    est_pub: Publisher<StateEstimate>,
    mot_pub: Publisher<MotionCommand>,
    cmd_sub: Subscriber<ActuatorCommand>,
    _nodes: [IpcNode; 3],
    _root: ScratchRoot,
}

impl Rig {
    fn start(name: &str) -> Rig {
        let dir = std::env::temp_dir().join(format!("porter-{name}-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("porter.toml");
        let text = std::fs::read_to_string(CONFIG)
            .unwrap()
            .replace(
                "estimate_stale_periods = 5.0",
                "estimate_stale_periods = 2500.0",
            )
            .replace("motion_stale = 0.5 ", "motion_stale = 60.0 ");
        assert!(
            text.contains("estimate_stale_periods = 2500.0")
                && text.contains("motion_stale = 60.0")
        );
        std::fs::write(&path, &text).unwrap();
        let cfg = porter_config::Config::load(&path).unwrap();

        let root = ScratchRoot::new(name);
        let (k, v) = root.env();
        let child = Command::new(BIN)
            .args(["--config", path.to_str().unwrap()])
            .env(k, v)
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        let mut child = Kill(child);
        let estimator = IpcNode::open(process::ESTIMATOR, root.config()).unwrap();
        let motion = IpcNode::open(process::MOTION, root.config()).unwrap();
        let est_pub = estimator.publisher(STATE_ESTIMATE).unwrap();
        let mot_pub = motion.publisher(MOTION_COMMAND).unwrap();
        let canio = IpcNode::open(process::CANIO, root.config()).unwrap();
        let cmd_sub = canio.subscriber(ACTUATOR_COMMAND).unwrap();
        wait_for("control's subscribers", || {
            assert!(child.0.try_wait().unwrap().is_none(), "control exited");
            est_pub.subscriber_count() >= 1 && mot_pub.subscriber_count() >= 1
        });
        Rig {
            dir,
            cfg,
            child,
            est_pub,
            mot_pub,
            cmd_sub,
            _nodes: [estimator, motion, canio],
            _root: root,
        }
    }

    /// SIGTERM: exit 0, a last disabled command; returns that command and control's stderr.
    fn stop(mut self) -> (Option<ActuatorCommand>, String) {
        // SAFETY: signalling our own child.
        unsafe { libc::kill(self.child.0.id() as i32, libc::SIGTERM) };
        let mut code = None;
        wait_for("exit after SIGTERM", || {
            code = self.child.0.try_wait().unwrap().map(|s| s.code());
            code.is_some()
        });
        assert_eq!(code.unwrap(), Some(0));
        let mut last = None;
        while let Some(c) = self.cmd_sub.receive().unwrap() {
            last = Some(c);
        }
        let mut err = String::new();
        use std::io::Read;
        self.child
            .0
            .stderr
            .take()
            .unwrap()
            .read_to_string(&mut err)
            .unwrap();
        let _ = std::fs::remove_dir_all(&self.dir);
        (last, err)
    }
}

/// The motion command both tests drive with.
fn motion() -> MotionCommand {
    MotionCommand {
        header: Header {
            valid: 1,
            ..Header::default()
        },
        v_ref: 0.5,
        omega_refc: 0.3,
    }
}

fn estimate(i: u64, base_ns: u64) -> StateEstimate {
    StateEstimate {
        header: Header {
            valid: 1,
            ..Header::default()
        },
        v: 0.1 + 0.01 * i as f64,
        omega: 0.02 * i as f64,
        pitch: 0.03 * (i as f64 * 0.3).sin(),
        pitch_rate: 0.1 * (i as f64 * 0.3).cos(),
        theta: -0.01 * i as f64 / 60.0,
        theta_dot: 0.001,
        sensor_seq: 1000 + i,
        sensor_stamp_ns: base_ns + 2 * MS * i,
        validity: estimate_valid::REQUIRED,
        ..StateEstimate::default()
    }
}

#[test]
fn one_command_per_estimate_then_a_clean_stop() {
    let rig = Rig::start("control-proc");
    let (cfg, est_pub, mot_pub, cmd_sub) = (&rig.cfg, &rig.est_pub, &rig.mot_pub, &rig.cmd_sub);
    let mut replica = Controller::new(cfg);
    let m_stamp = monotonic_ns();
    let m = motion();
    let m_seq = mot_pub.publish_at(m_stamp, m).unwrap();
    let mut m_sent = m;
    m_sent.header.stamp_ns = m_stamp;
    m_sent.header.seq = m_seq;
    replica.on_motion(m_stamp, &m_sent);
    std::thread::sleep(Duration::from_millis(300));

    let base = monotonic_ns();
    let mut last_seq = 0;
    let mut enabled = 0;
    let mut turning = 0;
    for i in 0..60u64 {
        let mut e = estimate(i, base);
        let seq = e.sensor_seq;
        // Estimate 40 is invalid: disabled, zero torque.
        if i == 40 {
            e.header.valid = 0;
        }
        let stamp = monotonic_ns();
        let s = est_pub.publish_at(stamp, e).unwrap();
        e.header.stamp_ns = stamp;
        e.header.seq = s;
        let want = replica
            .step(stamp, &e)
            .expect("control is armed from the first valid estimate");
        let got = command_for(cmd_sub, seq);
        assert_eq!(got.sensor_seq, seq);
        assert_eq!(got.sensor_stamp_ns, e.sensor_stamp_ns);
        assert_eq!(got.enable, want.enable, "estimate {i}");
        assert_eq!(got.enable, u8::from(i != 40), "estimate {i}");
        for (a, b, what) in [
            (got.wheel_left_torque, want.wheel_left_torque, "left"),
            (got.wheel_right_torque, want.wheel_right_torque, "right"),
            (got.posture_torque, want.posture_torque, "posture"),
        ] {
            assert!((a - b).abs() <= 1e-12, "estimate {i} {what}: {a} vs {b}");
        }
        if i == 40 {
            assert_eq!(
                (
                    got.wheel_left_torque,
                    got.wheel_right_torque,
                    got.posture_torque
                ),
                (0.0, 0.0, 0.0)
            );
        } else {
            enabled += 1;
            assert!(got.posture_torque != 0.0, "estimate {i}: {got:?}");
            if got.wheel_left_torque != got.wheel_right_torque {
                turning += 1;
            }
        }
        last_seq = seq;
    }
    assert_eq!(enabled, 59);
    assert!(
        turning > 10,
        "a differential torque toward ω_ref: {turning}"
    );
    assert_eq!(replica.source().name(), "conventional");

    let (last, err) = rig.stop();
    let last = last.expect("a final command");
    assert_eq!(last.enable, 0);
    assert!(last.header.is_valid());
    assert_eq!(last.sensor_seq, last_seq);
    assert_eq!(
        (
            last.wheel_left_torque,
            last.wheel_right_torque,
            last.posture_torque
        ),
        (0.0, 0.0, 0.0)
    );
    assert!(err.contains("reference source changed"), "{err}");
    assert!(
        err.contains("to=\"conventional\"") || err.contains("to=conventional"),
        "{err}"
    );
}

/// Estimates whose notifications were lost (published without them) are stepped at the next
/// deadline wake-ups, one command each in order, counted and logged once, instead of waiting for
/// a notification that may never come (the estimator's twin: docs/deployment.md).
#[test]
fn estimates_without_their_notification_are_stepped_at_the_deadline() {
    let rig = Rig::start("control-unnotified");
    let m = motion();
    rig.mot_pub.publish(m).unwrap();
    std::thread::sleep(Duration::from_millis(300));
    let base = monotonic_ns();
    for i in 0..5 {
        rig.est_pub.publish(estimate(i, base)).unwrap();
        assert_eq!(
            command_for(&rig.cmd_sub, 1000 + i).enable,
            1,
            "notified {i}"
        );
    }
    // Two deadlines' worth, the second found with no notification between: a stream of
    // notifications that no longer arrive, not an estimate that beat its notification.
    let mut seqs = Vec::new();
    for batch in [5..10, 10..15] {
        let n = seqs.len() + batch.clone().count();
        for i in batch {
            rig.est_pub.publish_unnotified(estimate(i, base)).unwrap();
        }
        wait_for("the commands for the unnotified estimates", || {
            while let Some(c) = rig.cmd_sub.receive().unwrap() {
                seqs.push((c.sensor_seq, c.enable));
            }
            seqs.len() >= n
        });
    }
    assert_eq!(
        seqs,
        (1005..1015).map(|s| (s, 1)).collect::<Vec<_>>(),
        "one enabled command per estimate, in order"
    );
    let (_, err) = rig.stop();
    let found: Vec<&str> = err
        .lines()
        .filter(|l| l.contains("state estimates arriving without their notifications"))
        .collect();
    assert_eq!(found.len(), 1, "{err}");
    assert!(found[0].contains("estimates=10"), "{err}");
}
