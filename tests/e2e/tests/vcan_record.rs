//! A live run recorded with `porter-record record` and replayed with `porter-record replay`:
//! the whole stack on vcan (the simulated robot, canio, estimator, mpc, control, watchdog),
//! Fig. 8's gentle turn played by `porter-sim scenario fig8` (accelerate to v_ref, travel
//! straight, turn for 3 s), the recorder started before everything else and stopped (SIGTERM)
//! before the stack, so every process's first output is in the file.
//!
//! Asserted with numbers (whether or not the stack managed the scenario: the recorder and the
//! replay are under test here, the stack in vcan_stack.rs): every registry topic is a channel
//! with a message count fitting its rate, the timestamps are monotonic per channel, the
//! recorder's missed counts agree with the sequence numbers, every message matches its schema,
//! the estimator's replay is bit-identical, the MPC's and control's are identical but for the
//! stated sources of non-determinism within the stated bounds. Prints the recording's size per
//! minute.
//!
//! Run through `tests/vcan/run-tests vcan_record`: on the instruction-count rig
//! ([`porter_e2e::on_icount_rig`]), with the shipped deadlines and real-time scheduling, the
//! stack and the recorder keep their rates, so there the checks are the spec's: the scenario
//! completes, the recorder misses nothing, every periodic topic holds [`RIG_SHARE`] of its
//! rate, and every replayed output of the three processes is reproduced. Elsewhere (a host's
//! vcan, whose clock stalls processes) the looser shares below apply.

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use porter_e2e::{
    Proc, ScratchRoot, Stack, bin, in_guest, keep_artifacts, logdir, on_icount_rig,
    write_stack_config,
};
use porter_topics::{Rates, SENSOR_FRAME, STATE_ESTIMATE, TOPICS};

/// The scenario played: Fig. 8's turn (0.1 g), about 8.3 s after the stack is ready.
const SCENARIO: &str = "fig8";

/// Share of a topic's nominal rate the file must hold over the channel's span, on a host with
/// vcan: canio keeps SYNC on its grid and skips the cycles a stall swallows (up to ~15 %).
const SENSOR_SHARE: f64 = 0.8;
/// The same for the other periodic topics, whose publishers stall too.
const OTHER_SHARE: f64 = 0.6;
/// On the instruction-count rig, every periodic topic: its publishers run on time there
/// (measured: 100.0–100.4 % of every rate over 9 s; the scenario player's motion commands
/// 95 % until they were put on their rate's grid).
const RIG_SHARE: f64 = 0.99;
/// In the emulated guest on the host's clock, whatever the topic. The rates are the stack's, not the recorder's
/// (which the sequence numbers judge): with other VMs on the 2-core host the whole stack ran
/// at 57 % of its rates in one run (sensor frames 141.6 of 250 Hz, drive status 28 of 50 Hz,
/// the MPC 8.4 of 12.5 Hz with steps of 60–240 ms) and at 38–43 % in another (the plant's
/// truth 93.8 of 250 Hz: the simulator skipped 21.6 s of its 97 s), every topic consistent
/// with the others.
const GUEST_SHARE: f64 = 0.25;

/// The MPC's outputs that must be reproduced bit for bit when the recorder missed one of its
/// inputs (up to the first missed one they are identical; after it the MPC's state may
/// differ). Without a missed input every output of the MPC and of control is reproduced
/// (asserted): their outputs name every input of their step. Before the MPC's references did,
/// one CI run reproduced only 99 of 113: a motion command the MPC received a tick after its
/// stamp, at the 250 ms staleness limit.
const REPRODUCED_SHARE: f64 = 0.9;
/// Largest difference allowed where a replayed MPC output differs (an input missed): the MPC
/// is discontinuous in its inputs where the QP's active set changes (one CI run differed by
/// 0.145 rad), but a replayed reference stays inside the MPC's bounds, θ_ref ∈ [−0.24, 0.24]
/// rad, so the difference is bounded by their range.
const MPC_THETA_REF_BOUND: f64 = 0.48;
const MPC_OMEGA_REF_BOUND: f64 = 2.0 * 1.766;
/// Control's torques: one step with another reference or motion target moves a wheel torque
/// by the PI's proportional gains × the difference; bounded here by half the wheel limit.
const CONTROL_TORQUE_SHARE_OF_LIMIT: f64 = 0.5;

fn play(root: &ScratchRoot, dir: &Path, cfg: &Path) -> (i32, String) {
    let out = dir.join("scenario");
    let mut p = Proc::spawn_as(
        "scenario",
        "porter-sim",
        &[
            "--config",
            cfg.to_str().unwrap(),
            "scenario",
            SCENARIO,
            "--out",
            out.to_str().unwrap(),
            "--ready-timeout",
            "90",
        ],
        root,
        dir,
    )
    .unwrap();
    let code = p.wait_exit(Duration::from_secs(240)).unwrap_or(-1);
    (code, p.log_text())
}

/// `porter-record replay FILE [--json]`, stdout to `out`; bounded in time.
fn replay(file: &Path, json: bool, out: &Path, dir: &Path) -> (i32, String) {
    let mut args = vec!["replay", file.to_str().unwrap()];
    if json {
        args.push("--json");
    }
    let mut child = Command::new(bin("porter-record"))
        .args(&args)
        .stdin(Stdio::null())
        .stdout(std::fs::File::create(out).unwrap())
        .stderr(std::fs::File::create(dir.join("replay.log")).unwrap())
        .spawn()
        .expect("starting porter-record replay");
    let t0 = Instant::now();
    let code = loop {
        if let Some(st) = child.try_wait().unwrap() {
            break st.code().unwrap_or(-1);
        }
        if t0.elapsed() > Duration::from_secs(600) {
            let _ = child.kill();
            let _ = child.wait();
            break -1;
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    let log = std::fs::read_to_string(dir.join("replay.log")).unwrap_or_default();
    (code, log)
}

fn f(v: &serde_json::Value) -> f64 {
    v.as_f64().unwrap_or(f64::NAN)
}

#[test]
#[ignore = "needs vcan: run through tests/vcan/run-tests"]
fn vcan_record_a_live_turn_and_replay_it_through_the_libraries() {
    let root = ScratchRoot::new("record");
    let dir = logdir("record");
    let cfg_path = write_stack_config(&dir);
    let cfg = porter_config::Config::load(&cfg_path).unwrap();
    let file = dir.join("run.mcap");

    // The recorder first: subscribed before any publisher exists, it gets every first sample.
    let mut recorder = Proc::spawn(
        "porter-record",
        &[
            "record",
            file.to_str().unwrap(),
            "--config",
            cfg_path.to_str().unwrap(),
            // A bound, should the test die before its SIGTERM.
            "--duration",
            "600",
        ],
        &root,
        &dir,
    )
    .unwrap();
    recorder
        .wait_log("recording", Duration::from_secs(60))
        .unwrap();
    let mut stack = Stack::start_all(&root, &dir, &cfg_path);
    let (code, log) = play(&root, &dir, &cfg_path);
    // The recorder stops first: the file ends with the stack still running (no shutdown).
    let rec_code = recorder.stop();
    let stopped = stack.stop_all();
    keep_artifacts(&dir, "record");
    // The recorder and the replay are judged whatever the stack did: a guest starved by other
    // VMs on the host has had the robot tip over before the scenario could start (the stack is
    // judged in vcan_stack.rs; the recording of such a run replays just the same).
    assert!(
        code == 0 || !on_icount_rig(),
        "porter-sim scenario {SCENARIO} on the rig (exit {code}):\n{log}\n{}",
        stack.logs()
    );
    if code != 0 {
        println!(
            "porter-sim scenario {SCENARIO} did not complete (exit {code}): judging the recording of what the stack did\n{}\n{}",
            log.lines().rev().take(3).collect::<Vec<_>>().join("\n"),
            stack.logs()
        );
    }
    let rec_log = recorder.log_text();
    assert_eq!(rec_code, Some(0), "porter-record record:\n{rec_log}");
    assert!(
        rec_log.contains("(SIGTERM)"),
        "the recorder says why it stopped:\n{rec_log}"
    );
    assert!(
        rec_log
            .lines()
            .filter(|l| l.contains(" bytes written, missed "))
            .count()
            >= 5,
        "a progress line each second:\n{rec_log}"
    );
    println!("stack stopped: {stopped:?}");

    // The file itself, read with the library.
    let rec = porter_record::Recording::read(&file).expect("the recording reads back");
    let summary = rec.summary.clone().expect("the summary metadata");
    assert_eq!(summary.stop_reason, "SIGTERM");
    assert_eq!(rec.info["porter_version"], porter_record::PORTER_VERSION);
    assert_eq!(
        rec.info["config_toml"],
        std::fs::read_to_string(&cfg_path).unwrap()
    );
    assert_eq!(rec.channels.len(), TOPICS.len());
    let rates = Rates::new(cfg.can.control_rate_hz, cfg.mpc.ts());
    for spec in TOPICS {
        let ch = rec
            .channel(spec.name)
            .unwrap_or_else(|| panic!("{}", spec.name));
        let c = &rec.channels[ch];
        assert_eq!(c.message_encoding, "json");
        assert_eq!(c.schema_encoding, "jsonschema");
        assert_eq!(c.schema_name, spec.payload_type);
    }

    // The replay, through the binary.
    let json_out = dir.join("replay.json");
    let (rc, rlog) = replay(&file, true, &json_out, &dir);
    assert_eq!(rc, 0, "porter-record replay --json:\n{rlog}");
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json_out).unwrap()).unwrap();
    let text_out = dir.join("replay.txt");
    let (rc, rlog) = replay(&file, false, &text_out, &dir);
    assert_eq!(rc, 0, "porter-record replay:\n{rlog}");
    let text = std::fs::read_to_string(&text_out).unwrap();
    println!("{text}");
    keep_artifacts(&dir, "record");

    // The recording: size per minute (the lead reports it), counts, stamps, schemas.
    let r = &report["recording"];
    let duration_s = f(&r["duration_s"]);
    let bytes = r["file_bytes"].as_u64().unwrap();
    let json_bytes = r["json_bytes"].as_u64().unwrap();
    let sensor_span = r["channels"]
        .as_array()
        .unwrap()
        .iter()
        .find(|c| c["topic"] == "porter/sensor_frame")
        .map_or(0.0, |c| f(&c["span_s"]));
    println!(
        "recording size: {bytes} bytes over {duration_s:.1} s = {:.0} bytes/min ({:.0} bytes/min of JSON, compressed {:.1}x by zstd); {} messages; control rate {} Hz{}",
        f(&r["bytes_per_minute"]),
        json_bytes as f64 * 60.0 / duration_s,
        json_bytes as f64 / bytes as f64,
        r["messages"],
        cfg.can.control_rate_hz,
        if in_guest() {
            " (the guest's GUEST_RATES: the shipped 500 Hz doubles the stream topics)"
        } else {
            ""
        }
    );
    // The scenario ran ≥ 8.3 s (or waited 90 s for the stack) with SYNC going: the sensor
    // frames span it.
    assert!(sensor_span >= 8.0, "sensor frames over {sensor_span} s");
    let missed_total = r["missed"].as_u64().unwrap();
    let messages = r["messages"].as_u64().unwrap();
    println!("recorder missed {missed_total} of {messages} samples");
    if on_icount_rig() {
        assert_eq!(missed_total, 0, "the recorder missed samples on the rig");
    }
    assert!(
        missed_total * 100 <= messages,
        "the recorder missed {missed_total} of {messages} samples"
    );
    for c in r["channels"].as_array().unwrap() {
        let topic = c["topic"].as_str().unwrap();
        let n = c["messages"].as_u64().unwrap();
        let span = f(&c["span_s"]);
        let spec = porter_topics::find_topic(topic).unwrap();
        assert_eq!(c["log_time_reversals"], 0, "{topic}: stamps not monotonic");
        assert_eq!(c["publish_time_mismatches"], 0, "{topic}");
        assert_eq!(
            c["schema_mismatches"], 0,
            "{topic}: {}",
            c["first_schema_mismatch"]
        );
        // The recorder's own count of what it missed is what the sequence numbers show.
        assert_eq!(c["missed"], c["sequence_gaps"], "{topic}");
        match spec.rate_hz(&rates) {
            Some(hz) => {
                let share = if on_icount_rig() {
                    RIG_SHARE
                } else if in_guest() {
                    GUEST_SHARE
                } else if topic == "porter/sensor_frame" {
                    SENSOR_SHARE
                } else {
                    OTHER_SHARE
                };
                let expected = hz * span;
                println!(
                    "{topic}: {n} messages over {span:.2} s, {:.1} Hz of {hz:.1} nominal ({:.0} %)",
                    f(&c["rate_hz"]),
                    100.0 * n as f64 / expected.max(1.0)
                );
                assert!(span >= 5.0, "{topic}: only {span} s");
                assert!(
                    n as f64 >= share * expected,
                    "{topic}: {n} messages over {span:.2} s, {share} × {hz} Hz expected"
                );
                assert!(
                    n as f64 <= 1.1 * expected + 5.0,
                    "{topic}: {n} messages over {span:.2} s at {hz} Hz: duplicates?"
                );
            }
            // The operator's reset: nobody asked for one.
            None => assert_eq!(n, 0, "{topic}"),
        }
    }

    let channel = |topic: &str| -> &serde_json::Value {
        r["channels"]
            .as_array()
            .unwrap()
            .iter()
            .find(|c| c["topic"] == topic)
            .unwrap()
    };
    let process = |name: &str| -> &serde_json::Value {
        report["processes"]
            .as_array()
            .unwrap()
            .iter()
            .find(|p| p["process"] == name)
            .unwrap()
    };
    let count = |p: &serde_json::Value, k: &str| p[k].as_u64().unwrap();
    let max_diff = |p: &serde_json::Value, field: &str| -> f64 {
        p["fields"]
            .as_array()
            .unwrap()
            .iter()
            .find(|x| x["field"] == field)
            .map_or(f64::NAN, |x| {
                x["max_abs_diff"].as_f64().unwrap_or(f64::INFINITY)
            })
    };

    // The estimator: one run from its first estimate, bit-identical, an estimate per frame.
    let est = process("estimator");
    let runs = est["runs"].as_array().unwrap();
    assert_eq!(runs.len(), 1, "{est:#}");
    assert_eq!(
        runs[0]["first_seq"], 1,
        "the recorder started before the estimator"
    );
    // An estimate per frame while the estimator ran: canio publishes frames before the
    // estimator starts and after it stops (the stop order), for as long as the guest takes.
    let frames = rec.decode(SENSOR_FRAME).expect("the sensor frames decode");
    let estimates = rec.decode(STATE_ESTIMATE).expect("the estimates decode");
    let (first, last) = (
        estimates.first().expect("estimates").sensor_seq,
        estimates.last().expect("estimates").sensor_seq,
    );
    let while_running = frames
        .iter()
        .filter(|f| (first..=last).contains(&f.header.seq))
        .count();
    println!(
        "{} estimates for {while_running} sensor frames while the estimator ran ({} before, {} after)",
        estimates.len(),
        frames.iter().filter(|f| f.header.seq < first).count(),
        frames.iter().filter(|f| f.header.seq > last).count()
    );
    assert_eq!(count(est, "recorded"), estimates.len() as u64);
    let frames_missed = channel("porter/sensor_frame")["missed"].as_u64().unwrap()
        + channel("porter/state_estimate")["missed"].as_u64().unwrap();
    if frames_missed == 0 {
        assert_eq!(
            estimates.len(),
            while_running,
            "an estimate for every frame from the estimator's first to its last"
        );
    }
    if frames_missed == 0 {
        assert_eq!(count(est, "not_replayed"), 0, "{est:#}");
        assert_eq!(count(est, "compared"), count(est, "recorded"));
        assert_eq!(
            count(est, "identical"),
            count(est, "compared"),
            "the estimator replay is not bit-identical: {:#}",
            est["first_difference"]
        );
    } else {
        // The stated reason: frames the recorder missed. Up to the first one it is identical.
        assert!(
            count(est, "not_replayed") > 0 || count(est, "differing") == 0,
            "{est:#}"
        );
    }

    // The MPC: one run from its first step. Each reference names every input of its step, so
    // every step whose inputs were recorded is reproduced bit for bit.
    let mpc = process("mpc");
    assert_eq!(mpc["runs"].as_array().unwrap().len(), 1, "{mpc:#}");
    assert_eq!(mpc["runs"][0]["first_seq"], 1);
    let compared = count(mpc, "compared");
    assert_eq!(
        compared + count(mpc, "not_replayed"),
        count(mpc, "recorded")
    );
    assert_eq!(
        count(mpc, "recorded"),
        channel("porter/mpc_reference")["messages"]
            .as_u64()
            .unwrap()
    );
    if count(mpc, "not_replayed") == 0 {
        assert_eq!(
            count(mpc, "identical"),
            compared,
            "the MPC replay is not bit-identical: {:#}",
            mpc["first_difference"]
        );
    } else {
        // The stated reason: an input the recorder missed. Up to the first one it is identical.
        println!(
            "MPC: {} steps had an input the recorder missed",
            count(mpc, "not_replayed")
        );
        let identical = count(mpc, "identical");
        assert!(
            identical as f64 >= REPRODUCED_SHARE * compared as f64,
            "MPC: {identical} of {compared} reproduced: {:#}",
            mpc["first_difference"]
        );
        for (field, bound) in [
            ("theta_ref", MPC_THETA_REF_BOUND),
            ("omega_ref", MPC_OMEGA_REF_BOUND),
        ] {
            let d = max_diff(mpc, field);
            assert!(d <= bound, "MPC {field}: max |diff| {d} > {bound}");
        }
    }

    // Control: every command names every input of its step (ActuatorCommand v3), so without
    // one the recorder missed every compared command is reproduced bit for bit.
    let ctl = process("control");
    let compared = count(ctl, "compared");
    assert!(
        compared as f64 >= 0.5 * count(est, "recorded") as f64,
        "{ctl:#}"
    );
    assert_eq!(
        compared + count(ctl, "not_replayed"),
        count(ctl, "recorded"),
        "{ctl:#}"
    );
    if count(ctl, "not_replayed") == 0 {
        assert_eq!(
            count(ctl, "identical"),
            compared,
            "the control replay is not bit-identical: {:#}",
            ctl["first_difference"]
        );
    } else {
        // An input the recorder missed (never on the rig: asserted above): the controller's
        // state may differ after it.
        let identical = count(ctl, "identical");
        assert!(
            identical as f64 >= REPRODUCED_SHARE * compared as f64,
            "control: {identical} of {compared} reproduced: {:#}",
            ctl["first_difference"]
        );
    }
    let torque_bound = CONTROL_TORQUE_SHARE_OF_LIMIT * cfg.control.wheel_torque_limit;
    for field in ["wheel_left_torque", "wheel_right_torque"] {
        let d = max_diff(ctl, field);
        assert!(
            d <= torque_bound,
            "control {field}: max |diff| {d} > {torque_bound}"
        );
    }
    let d = max_diff(ctl, "posture_torque");
    let posture_bound = CONTROL_TORQUE_SHARE_OF_LIMIT * cfg.control.posture_torque_limit;
    assert!(
        d <= posture_bound,
        "control posture_torque: max |diff| {d} > {posture_bound}"
    );
    println!(
        "replay: estimator {}/{} identical; mpc {}/{} identical; control {}/{} identical ({} not replayed)",
        count(est, "identical"),
        count(est, "compared"),
        count(mpc, "identical"),
        count(mpc, "compared"),
        count(ctl, "identical"),
        count(ctl, "compared"),
        count(ctl, "not_replayed"),
    );
}
