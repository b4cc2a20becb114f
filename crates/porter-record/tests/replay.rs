//! The replay on a run made in-process: the simulated robot's plant, the estimator, the MPC and
//! control wired like the live processes (the same libraries, the shells' stamping and
//! ordering rules, simulated CLOCK_MONOTONIC), every sample recorded as porter-record would.
//! The replay must reproduce every output bit for bit, find an input handed over late, and
//! report what it cannot reproduce (a missing frame, a run that began before the recording,
//! a tampered output) with the numbers.

mod common;

use std::cmp::Reverse;
use std::collections::BinaryHeap;
use std::io::Cursor;

use porter_control::Controller;
use porter_estimator::Estimator;
use porter_model::plant::{PlantTorques, RobotPlant};
use porter_mpc::node::ReferenceGenerator;
use porter_record::{Recorder, RecorderOptions, ReplayReport, replay};
use porter_topics::{
    ACTUATOR_COMMAND, DriveFeedback, Generator, Header, ImuFeedback, MOTION_COMMAND, MPC_REFERENCE,
    MotionCommand, MpcReference, Payload, SAFETY_STATE, SENSOR_FRAME, STATE_ESTIMATE, SafetyLevel,
    SafetyState, SensorFrame, TOPICS, Topic,
};

const BASE_NS: u64 = 10_000_000_000;
const RUN_S: f64 = 3.0;

/// What to do differently from a clean run.
#[derive(Debug, Clone, Copy, Default)]
struct Twist {
    /// Hand this MPC reference (index) to control one step late.
    delay_reference: Option<usize>,
    /// Leave this sensor frame (index) out of the recording (the recorder missed it).
    drop_frame: Option<u64>,
    /// Record only samples stamped at or after this many seconds into the run.
    record_from_s: f64,
    /// Record this actuator command (index) with its left torque changed by +1 mN·m.
    tamper_command: Option<usize>,
    /// The MPC is stalled 50 ms between measuring this step (index) and publishing it.
    mpc_publish_stall: Option<usize>,
    /// The motion layer publishes nothing from this many seconds into the run on.
    motion_stops_s: Option<f64>,
    /// This MPC step (index) takes 0.1 ms: its reference reaches control before its plan's
    /// start (the plan delay is the longest of the last steps', ~1.8 ms), with a control step
    /// between, which holds it pending and previews its θ_ref.
    quick_step: Option<usize>,
}

struct Publisher {
    seq: u64,
    topic: usize,
}

impl Publisher {
    fn new<T>(t: Topic<T>) -> Self {
        Self {
            seq: 0,
            topic: TOPICS.iter().position(|s| s.name == t.name()).unwrap(),
        }
    }

    /// `Publisher::publish_at`: stamp and seq overwritten.
    fn publish<T: Payload>(&mut self, stamp_ns: u64, mut x: T) -> T {
        self.seq += 1;
        let h = x.header_mut();
        h.stamp_ns = stamp_ns;
        h.seq = self.seq;
        x
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
enum Event {
    /// canio closes SYNC cycle k; the estimator and control follow.
    Frame(u64),
    /// The MPC's interval fires.
    MpcTick(u64),
    /// The motion layer publishes.
    Motion(u64),
    /// The watchdog publishes.
    Safety(u64),
}

struct Run {
    bytes: Vec<u8>,
    commands: usize,
    enabled: usize,
    references: usize,
    /// The references as published.
    refs: Vec<MpcReference>,
    /// The commands' `pending_reference_seq`, where set.
    pending_named: Vec<u64>,
    upright: bool,
}

fn live_run(twist: Twist) -> Run {
    let cfg = common::config();
    let period_ns = (1e9 / cfg.can.control_rate_hz).round() as u64;
    let periods = (RUN_S * cfg.can.control_rate_hz) as u64;
    let plant_steps = (cfg.plant.rate_hz / cfg.can.control_rate_hz)
        .round()
        .max(1.0) as u32;
    let plant_dt = 1.0 / cfg.can.control_rate_hz / f64::from(plant_steps);
    let mut plant = RobotPlant::new(cfg.robot, cfg.plant);
    let mut estimator = Estimator::new(&cfg);
    let mut mpc = ReferenceGenerator::new(&cfg, Generator::Mpc).unwrap();
    let mut control = Controller::new(&cfg);
    let mut rec = Recorder::new(
        Cursor::new(Vec::new()),
        &common::info(),
        RecorderOptions::default(),
    )
    .unwrap();
    let record_from = BASE_NS + (twist.record_from_s * 1e9) as u64;
    let write = |rec: &mut Recorder<Cursor<Vec<u8>>>, topic: usize, json: String, h: &Header| {
        if h.stamp_ns >= record_from {
            rec.write(topic, h, json.as_bytes()).unwrap();
        }
    };
    let (mut p_frame, mut p_est, mut p_ref, mut p_motion, mut p_safety, mut p_cmd) = (
        Publisher::new(SENSOR_FRAME),
        Publisher::new(STATE_ESTIMATE),
        Publisher::new(MPC_REFERENCE),
        Publisher::new(MOTION_COMMAND),
        Publisher::new(SAFETY_STATE),
        Publisher::new(ACTUATOR_COMMAND),
    );

    let mut queue = BinaryHeap::new();
    let frame_at = |k: u64| BASE_NS + k * period_ns + 600_000;
    for k in 0..periods {
        queue.push(Reverse((frame_at(k), Event::Frame(k))));
    }
    let end = frame_at(periods);
    let mut t = BASE_NS + 500_000;
    let mut j = 0;
    while t < end {
        queue.push(Reverse((t, Event::MpcTick(j))));
        t += (cfg.mpc.ts() * 1e9).round() as u64;
        j += 1;
    }
    for m in 0..(RUN_S * 20.0) as u64 {
        queue.push(Reverse((
            BASE_NS + m * 50_000_000 + 17_000,
            Event::Motion(m),
        )));
    }
    for s in 0..(RUN_S * 100.0) as u64 {
        queue.push(Reverse((
            BASE_NS + s * 10_000_000 + 333_000,
            Event::Safety(s),
        )));
    }

    // What has been published, for the consumers to take by stamp.
    let mut estimates: Vec<porter_topics::StateEstimate> = Vec::new();
    let mut motions: Vec<MotionCommand> = Vec::new();
    let mut references: Vec<MpcReference> = Vec::new();
    let mut safeties: Vec<SafetyState> = Vec::new();
    // Control's cursors (next sample to hand over) per topic.
    let (mut c_ref, mut c_motion, mut c_safety) = (0, 0, 0);
    let mut mpc_motion = 0;
    let mut applied = PlantTorques::default();
    let (mut commands, mut enabled) = (0, 0);
    let mut pending_named = Vec::new();

    while let Some(Reverse((now, ev))) = queue.pop() {
        match ev {
            Event::Frame(k) => {
                for _ in 0..plant_steps {
                    plant.step(&applied, plant_dt);
                }
                let enc = plant.encoder();
                let imu = plant.imu();
                let drive = |(position, velocity): (f64, f64), torque: f64| DriveFeedback {
                    position,
                    velocity,
                    torque,
                    statusword: 0x0237,
                    _reserved: [0; 6],
                };
                let mut frame = SensorFrame {
                    sync_counter: k + 1,
                    sync_stamp_ns: now - 600_000,
                    wheel_left: drive(enc[0], applied.wheel_left),
                    wheel_right: drive(enc[1], applied.wheel_right),
                    posture: drive(enc[2], applied.posture),
                    imu: ImuFeedback {
                        angular_rate: imu.rate,
                        acceleration: imu.accel,
                    },
                    ..SensorFrame::default()
                };
                frame.header.set_valid(true);
                let frame = p_frame.publish(now, frame);
                if twist.drop_frame != Some(k) {
                    write(
                        &mut rec,
                        p_frame.topic,
                        serde_json::to_string(&frame).unwrap(),
                        &frame.header,
                    );
                }
                // The estimator: one estimate per frame, published 80 µs later.
                let e = estimator.update(&frame);
                let e = p_est.publish(now + 80_000, e);
                write(
                    &mut rec,
                    p_est.topic,
                    serde_json::to_string(&e).unwrap(),
                    &e.header,
                );
                estimates.push(e);
                // Control, 40 µs after: what it was handed since its last step, then the step.
                let tc = e.header.stamp_ns + 40_000;
                while c_motion < motions.len() && motions[c_motion].header.stamp_ns <= tc {
                    control.on_motion(tc, &motions[c_motion]);
                    c_motion += 1;
                }
                while c_safety < safeties.len() && safeties[c_safety].header.stamp_ns <= tc {
                    control.on_safety(tc, &safeties[c_safety]);
                    c_safety += 1;
                }
                while c_ref < references.len() && references[c_ref].header.stamp_ns <= tc {
                    // The delayed one waits for the next step (the WaitSet handed the
                    // estimate over first).
                    if twist.delay_reference == Some(c_ref)
                        && tc < references[c_ref].header.stamp_ns + period_ns
                    {
                        break;
                    }
                    control.on_reference(tc, &references[c_ref]);
                    c_ref += 1;
                }
                // Silent until the first enabled command, as the process.
                let cmd = control.step(tc, &e);
                applied = cmd.as_ref().map_or_else(
                    PlantTorques::default,
                    porter_control::tuning::applied_torques,
                );
                if let Some(cmd) = cmd {
                    let cmd = p_cmd.publish(tc + 1_000, cmd);
                    let mut json = serde_json::to_value(cmd).unwrap();
                    if twist.tamper_command == Some(commands) {
                        json["wheel_left_torque"] = serde_json::json!(cmd.wheel_left_torque + 1e-3);
                    }
                    write(&mut rec, p_cmd.topic, json.to_string(), &cmd.header);
                    commands += 1;
                    enabled += usize::from(cmd.is_enabled());
                    if cmd.pending_reference_seq != 0 {
                        pending_named.push(cmd.pending_reference_seq);
                    }
                }
            }
            Event::MpcTick(_) => {
                // The shell: the latest estimate and motion command at the tick (received at
                // the tick: up to Ts after its stamp), t0 a few µs later, the step's wall time
                // measured, the reference published right after.
                let latest = motions.partition_point(|m| m.header.stamp_ns <= now);
                if latest > mpc_motion {
                    mpc.on_motion(now, &motions[latest - 1]);
                    mpc_motion = latest;
                }
                if let Some(e) = estimates.last() {
                    mpc.on_estimate(e);
                }
                let t0 = now + 5_000;
                let mut r = mpc.step(t0);
                r.step_time_ns = if twist.quick_step == Some(references.len()) {
                    100_000
                } else {
                    1_500_000 + (references.len() as u64 * 7_919) % 300_000
                };
                let stall = if twist.mpc_publish_stall == Some(references.len()) {
                    50_000_000
                } else {
                    0
                };
                let r = p_ref.publish(t0 + r.step_time_ns + stall, r);
                mpc.on_published(t0 + r.step_time_ns);
                write(
                    &mut rec,
                    p_ref.topic,
                    serde_json::to_string(&r).unwrap(),
                    &r.header,
                );
                // Published later than now: the queue's order is by publish time.
                references.push(r);
            }
            Event::Motion(m) => {
                let t = (now - BASE_NS) as f64 * 1e-9;
                if twist.motion_stops_s.is_some_and(|s| t >= s) {
                    continue;
                }
                let mut c = MotionCommand {
                    v_ref: (0.5 * (t - 0.3).max(0.0)).min(0.5),
                    omega_refc: if t >= 1.5 { 0.5 } else { 0.0 },
                    ..MotionCommand::default()
                };
                c.header.set_valid(true);
                let c = p_motion.publish(now, c);
                write(
                    &mut rec,
                    p_motion.topic,
                    serde_json::to_string(&c).unwrap(),
                    &c.header,
                );
                motions.push(c);
                let _ = m;
            }
            Event::Safety(_) => {
                let mut s = SafetyState::default();
                s.set_level(SafetyLevel::Ok);
                s.header.set_valid(true);
                let s = p_safety.publish(now, s);
                write(
                    &mut rec,
                    p_safety.topic,
                    serde_json::to_string(&s).unwrap(),
                    &s.header,
                );
                safeties.push(s);
            }
        }
    }
    let (_, w) = rec.finish(end + 1_000_000, "test").unwrap();
    Run {
        bytes: w.into_inner(),
        commands,
        enabled,
        references: references.len(),
        refs: references,
        pending_named,
        upright: plant.tipped().is_none(),
    }
}

fn replayed(run: &Run) -> ReplayReport {
    replay(&common::read(&run.bytes), None).unwrap()
}

#[test]
fn a_clean_run_replays_bit_for_bit() {
    let run = live_run(Twist::default());
    // The run is a real one: the robot balanced and turned, the MPC solved.
    assert!(run.upright, "the simulated robot tipped over");
    assert!(
        run.enabled * 10 >= run.commands * 9,
        "{} of {}",
        run.enabled,
        run.commands
    );
    let r = replayed(&run);
    let frames = (RUN_S * common::config().can.control_rate_hz) as u64;
    let est = r.process("estimator").unwrap();
    assert_eq!(est.recorded, frames);
    assert_eq!((est.compared, est.identical), (frames, frames), "{est:#?}");
    assert_eq!(est.not_replayed, 0);
    assert_eq!(est.runs.len(), 1);
    assert!(!est.runs[0].started_before_recording);
    assert!(est.fields.iter().any(|f| f.field == "theta_ddot"));
    assert!(
        est.fields
            .iter()
            .all(|f| f.differing == 0 && f.max_abs_diff == Some(0.0))
    );

    let mpc = r.process("mpc").unwrap();
    assert_eq!(mpc.recorded as usize, run.references);
    assert_eq!(
        (mpc.compared, mpc.identical),
        (mpc.recorded, mpc.recorded),
        "{mpc:#?}"
    );

    let ctl = r.process("control").unwrap();
    assert_eq!(ctl.recorded as usize, run.commands);
    assert_eq!(ctl.compared, ctl.recorded);
    assert_eq!(ctl.identical, ctl.recorded, "{:#?}", ctl.first_difference);
    assert!(
        r.recording
            .channels
            .iter()
            .all(|c| c.schema_mismatches == 0 && c.log_time_reversals == 0 && c.sequence_gaps == 0)
    );
    let text = porter_record::render(&r);
    assert!(text.contains("every compared field"), "{text}");
}

#[test]
fn a_reference_handed_over_late_replays_identically_by_the_seq_the_command_names() {
    // Reference 25 lands in the turn (ω_refc steps at 1.5 s, Ts = 80 ms): θ_ref moves. Control
    // gets it one step after its stamp order says (the WaitSet handed the estimate over first);
    // the command of that step names the reference before it (reference_seq), so the replay
    // applies what control had, not what the stamps suggest.
    let run = live_run(Twist {
        delay_reference: Some(25),
        ..Twist::default()
    });
    let r = replayed(&run);
    let ctl = r.process("control").unwrap();
    assert_eq!(ctl.compared, ctl.recorded);
    assert_eq!(ctl.differing, 0, "{:#?}", ctl.first_difference);
    assert_eq!(ctl.identical, ctl.compared, "{ctl:#?}");
    // The other processes did not see it.
    let est = r.process("estimator").unwrap();
    assert_eq!(est.identical, est.recorded);
}

#[test]
fn a_reference_received_before_its_start_replays_identically_by_the_pending_seq() {
    // Reference 25 (in the turn: θ_ref moves) is published 0.1 ms after its sample, its plan
    // starts ~1.8 ms after it, and control steps 0.215 ms after it: that step holds it
    // pending and previews its θ_ref over the actuation delay. Its command names the applied
    // reference (24) and the pending one (25); without the latter the replay previews 24's.
    let run = live_run(Twist {
        quick_step: Some(25),
        ..Twist::default()
    });
    let seq = run.refs[25].header.seq;
    assert!(
        run.refs[25].plan_delay_ns > 1_000_000,
        "{}",
        run.refs[25].plan_delay_ns
    );
    assert_eq!(run.pending_named, vec![seq], "no step held it pending");
    let r = replayed(&run);
    let ctl = r.process("control").unwrap();
    assert_eq!(ctl.compared, ctl.recorded);
    assert_eq!(ctl.differing, 0, "{:#?}", ctl.first_difference);
    assert_eq!(ctl.identical, ctl.compared, "{ctl:#?}");
}

#[test]
fn an_mpc_step_published_late_replays_all_the_same() {
    // Step 20 plans from an estimate 0.5 ms old, but its stamp − step_time is 50 ms later
    // than its sample time: past the estimate's age limit (mpc.estimate_max_age 20 ms).
    let run = live_run(Twist {
        mpc_publish_stall: Some(20),
        ..Twist::default()
    });
    let r = replayed(&run);
    let mpc = r.process("mpc").unwrap();
    assert_eq!(mpc.identical, mpc.recorded, "{:#?}", mpc.first_difference);
    let ctl = r.process("control").unwrap();
    assert_eq!(ctl.identical, ctl.recorded, "{:#?}", ctl.first_difference);
}

#[test]
fn motion_commands_that_stop_go_stale_by_their_arrival_and_replay_all_the_same() {
    // The last motion command is stamped at 1.950 s and reaches the MPC at its next tick
    // (2.0005 s). The tick at 2.2405 s finds it 240 ms old by its arrival — fresh (the limit is
    // 250 ms) — but 290 ms old by its stamp: only the recorded arrival replays that step.
    let run = live_run(Twist {
        motion_stops_s: Some(2.0),
        ..Twist::default()
    });
    let r = replayed(&run);
    let mpc = r.process("mpc").unwrap();
    assert_eq!(
        (mpc.compared, mpc.identical),
        (mpc.recorded, mpc.recorded),
        "{:#?}",
        mpc.first_difference
    );
    let refs = &run.refs;
    let answered = |k: usize| refs[k].omega_refc;
    // Tick j is at 0.5 ms + 80 ms·j: j = 28 still answers ω_refc, j = 29 finds it stale.
    assert_eq!((answered(27), answered(28), answered(29)), (0.5, 0.5, 0.0));
    assert_eq!(refs[28].motion_rx_ns, BASE_NS + 2_000_500_000);
    assert_eq!(refs[28].sample_ns, BASE_NS + 2_240_500_000 + 5_000);
    assert_eq!(refs[29].motion_seq, refs[28].motion_seq);
}

#[test]
fn a_frame_the_recorder_missed_is_reported() {
    let run = live_run(Twist {
        drop_frame: Some(700),
        ..Twist::default()
    });
    let r = replayed(&run);
    let est = r.process("estimator").unwrap();
    assert_eq!(est.not_replayed, 1);
    assert_eq!(est.compared, est.recorded - 1);
    assert!(est.notes.iter().any(|n| n.contains("1 estimates were computed from sensor frames the recorder missed")));
    // Before the hole: identical; after it the filters lack a frame.
    let first = est
        .first_difference
        .as_ref()
        .expect("a difference after the hole");
    assert!(first.index > 700, "{first:?}");
    assert_eq!(est.identical, 700 + (first.index as u64 - 701));
    let sensor = r
        .recording
        .channels
        .iter()
        .find(|c| c.topic == "porter/sensor_frame")
        .unwrap();
    assert_eq!(sensor.sequence_gaps, 1);
    assert_eq!(sensor.missed, Some(1));
    // Control consumes estimates, which are all there.
    let ctl = r.process("control").unwrap();
    assert_eq!(ctl.identical, ctl.recorded);
}

#[test]
fn a_tampered_output_is_one_difference_of_its_size() {
    let run = live_run(Twist {
        tamper_command: Some(800),
        ..Twist::default()
    });
    let r = replayed(&run);
    let ctl = r.process("control").unwrap();
    assert_eq!(ctl.differing, 1, "{ctl:#?}");
    assert_eq!(ctl.identical + 1, ctl.compared);
    let d = ctl.first_difference.as_ref().unwrap();
    assert_eq!(d.index, 800);
    assert_eq!(d.fields, ["wheel_left_torque"]);
    let m = ctl.max_abs_diff("wheel_left_torque").unwrap();
    assert!((m - 1e-3).abs() < 1e-12, "{m}");
    assert_eq!(ctl.max_abs_diff("wheel_right_torque"), Some(0.0));
}

#[test]
fn a_recording_that_starts_mid_run_says_so() {
    let run = live_run(Twist {
        record_from_s: 1.0,
        ..Twist::default()
    });
    let r = replayed(&run);
    for p in ["estimator", "mpc", "control"] {
        let rep = r.process(p).unwrap();
        assert_eq!(rep.runs.len(), 1, "{p}");
        assert!(rep.runs[0].started_before_recording, "{p}");
        assert!(rep.runs[0].first_seq > 1, "{p}");
        assert!(
            rep.notes
                .iter()
                .any(|n| n.contains("began before the recording")),
            "{p}: {:?}",
            rep.notes
        );
    }
}

#[test]
#[ignore = "prints the reports"]
fn print_reports() {
    for twist in [
        Twist::default(),
        Twist {
            record_from_s: 1.0,
            ..Twist::default()
        },
    ] {
        let run = live_run(twist);
        println!("{}", porter_record::render(&replayed(&run)));
    }
}
