//! The pure part from synthetic samples: rates, ages, staleness, margins, step times, process
//! liveness, and the same numbers in the JSON object and the table.

use porter_status::format;
use porter_status::snapshot::{Observations, ProcessState, Snapshot, TopicLog};
use porter_topics::{
    Cia402State, DriveStatus, FallbackKind, Generator, Header, MOTION_COMMAND, MPC_REFERENCE,
    MasterPhase, MpcReference, NmtState, NodeInfo, NodeLiveness, NodeRole, QuickStopReason, Rates,
    SAFETY_STATE, STATE_ESTIMATE, SafetyLevel, SafetyReason, SafetyState, SolverStatus,
    StateEstimate, TOPICS,
};

const MS: u64 = 1_000_000;
const START: u64 = 5_000 * MS;

fn header(seq: u64, stamp_ns: u64, valid: bool) -> Header {
    let mut h = Header {
        seq,
        stamp_ns,
        ..Header::default()
    };
    h.set_valid(valid);
    h
}

fn index_of(name: &str) -> usize {
    TOPICS.iter().position(|t| t.name == name).unwrap()
}

#[test]
fn rate_counts_in_window_samples_and_the_gaps_between_them() {
    let mut log = TopicLog::new(*MOTION_COMMAND.spec(), START);
    // The history sample handed over at connect, published 400 ms before the window: not counted.
    log.note(&header(7, START - 400 * MS, true));
    // seq 8 … 27 every 50 ms from START + 10 ms; 12, 13 and 20 lost to overflow.
    for seq in 8..=27u64 {
        if [12, 13, 20].contains(&seq) {
            continue;
        }
        log.note(&header(seq, START + 10 * MS + (seq - 8) * 50 * MS, true));
    }
    assert_eq!(log.received, 18);
    assert_eq!(log.in_window, 17);
    assert_eq!(log.missed, 3);
    // (17 + 3) samples / 1.0 s = 20 Hz, the nominal rate.
    assert_eq!(log.rate_hz(1.0), 20.0);
    assert_eq!(log.rate_hz(0.5), 40.0);
    assert_eq!(log.last.unwrap().seq, 27);
}

fn observations() -> Observations {
    let rates = Rates::new(500.0, 0.08);
    let mut obs = Observations::new("/tmp/x/", rates, 0.08, START);
    obs.now_ns = START + 1_000 * MS;

    // StateEstimate every 2 ms, the last at START + 990 ms (age 10 ms: exactly the deadline).
    for seq in 1..=496u64 {
        let mut e = StateEstimate {
            q_y: -0.05,
            payload_mass: 1.2,
            payload_std: 0.3,
            payload_moment: 0.25,
            payload_moment_std: 0.004,
            ..StateEstimate::default()
        };
        e.set_payload_status(porter_topics::PayloadStatus::Diverging);
        e.header = header(seq, START + (seq - 1) * 2 * MS, true);
        obs.note(index_of(STATE_ESTIMATE.name()), &e);
    }

    // MpcReferences: one from before the window (5 ms step, excluded from the max), then three.
    let mut r = MpcReference {
        step_time_ns: 5 * MS,
        ..MpcReference::default()
    };
    r.header = header(1, START - 50 * MS, true);
    obs.note(index_of(MPC_REFERENCE.name()), &r);
    for (seq, step_ns, status, fallback) in [
        (2, 400_000, SolverStatus::Solved, FallbackKind::None),
        (
            3,
            950_000,
            SolverStatus::MaxIterations,
            FallbackKind::PreviousPlan,
        ),
        (4, 300_000, SolverStatus::Solved, FallbackKind::None),
    ] {
        let mut r = MpcReference {
            step_time_ns: step_ns,
            theta_ref: -0.12,
            omega_ref: 1.1,
            omega_refc: 1.766,
            q_y_peak: 0.0712,
            tau_peak: 9.5,
            predicted: 1,
            iterations: 11,
            estimate_seq: 480,
            ..MpcReference::default()
        };
        r.set_status(status);
        r.set_fallback(fallback);
        r.set_generator(Generator::Mpc);
        r.header = header(seq, START + seq * 80 * MS, true);
        obs.note(index_of(MPC_REFERENCE.name()), &r);
    }

    // SafetyState 30 ms old: 50 ms deadline, fresh.
    let mut s = SafetyState::default();
    s.set_level(SafetyLevel::Degraded);
    s.set_reason(SafetyReason::MpcFailing);
    s.set_reason_text("3 fallbacks in 1 s");
    s.header = header(100, START + 970 * MS, true);
    obs.note(index_of(SAFETY_STATE.name()), &s);

    // DriveStatus 120 ms old: 100 ms deadline, stale. The posture drive in Fault.
    let mut d = DriveStatus::default();
    d.set_phase(MasterPhase::Operational);
    d.set_quick_stop(QuickStopReason::DriveFault);
    for role in NodeRole::ALL {
        let n = d.node_mut(*role);
        n.node_id = *role as u8 + 1;
        n.set_nmt(NmtState::Operational);
        n.set_cia402(Cia402State::OperationEnabled);
    }
    let p = d.node_mut(NodeRole::Posture);
    p.set_cia402(Cia402State::Fault);
    p.last_emcy_code = 0x2310;
    p.emcy_error_register = 0x03;
    p.emcy_count = 2;
    d.header = header(40, START + 880 * MS, true);
    obs.note(index_of("porter/drive_status"), &d);

    let node = |name: &str, pid, liveness, id: &str| NodeInfo {
        id: id.to_owned(),
        name: Some(name.to_owned()),
        pid: Some(pid),
        executable: None,
        liveness,
    };
    obs.nodes = vec![
        node("canio", 10, NodeLiveness::Alive, "a"),
        node("watchdog", 11, NodeLiveness::Dead, "b"),
        node("mpc", 12, NodeLiveness::Dead, "c"),
        node("mpc", 13, NodeLiveness::Alive, "d"),
        node("status", 14, NodeLiveness::Alive, "me"),
        node("probe", 15, NodeLiveness::Alive, "e"),
    ];
    obs.own_node_id = Some("me".to_owned());
    obs
}

#[test]
fn snapshot_numbers() {
    let s = Snapshot::build(&observations());
    assert_eq!(s.window_s, 1.0);

    let topic = |name: &str| s.topics.iter().find(|t| t.name == name).unwrap();
    let est = topic("porter/state_estimate");
    assert_eq!(est.nominal_hz, Some(500.0));
    assert_eq!(est.measured_hz, 496.0);
    assert_eq!(est.samples, 496);
    assert!((est.age_s.unwrap() - 0.010).abs() < 1e-12);
    assert_eq!(est.stale_after_s, Some(0.010));
    assert!(!est.stale, "age = deadline is not stale yet");
    assert_eq!(est.valid, Some(true));
    let mpc = topic("porter/mpc_reference");
    assert_eq!((mpc.samples, mpc.measured_hz), (3, 3.0));
    assert!((mpc.age_s.unwrap() - 0.680).abs() < 1e-12);
    assert!(mpc.stale, "680 ms > 3 · 80 ms");
    let safety = topic("porter/safety_state");
    assert!((safety.age_s.unwrap() - 0.030).abs() < 1e-12 && !safety.stale);
    let drive = topic("porter/drive_status");
    assert!((drive.age_s.unwrap() - 0.120).abs() < 1e-12 && drive.stale);
    let frames = topic("porter/sensor_frame");
    assert_eq!(
        (frames.samples, frames.age_s, frames.valid),
        (0, None, None)
    );
    assert!(frames.stale, "never received: stale");
    let reset = topic("porter/safety_reset_request");
    assert_eq!(
        (reset.nominal_hz, reset.stale_after_s, reset.stale),
        (None, None, false)
    );

    let v = &s.values;
    // q_y_max − |q_y| = 0.08 − 0.05 = 0.03 m; predicted 0.08 − 0.0712 = 0.0088 m.
    assert!((v.q_y_margin.unwrap() - 0.03).abs() < 1e-12);
    assert!((v.predicted_q_y_margin.unwrap() - 0.0088).abs() < 1e-12);
    let m = v.mpc.as_ref().unwrap();
    assert_eq!(m.step_time_last_ns, 300_000);
    assert_eq!(
        m.step_time_max_ns,
        Some(950_000),
        "the 5 ms step predates the window"
    );
    assert_eq!(m.unusable_in_window, 1);
    assert_eq!(
        (
            m.solver_status.as_str(),
            m.fallback.as_str(),
            m.generator.as_str()
        ),
        ("solved", "none", "mpc")
    );
    let sv = v.safety.as_ref().unwrap();
    assert_eq!(
        (
            sv.level.as_str(),
            sv.reason.as_str(),
            sv.reason_text.as_str()
        ),
        ("degraded", "mpc-failing", "3 fallbacks in 1 s")
    );
    let c = v.canio.as_ref().unwrap();
    assert_eq!(
        (c.phase.as_str(), c.quick_stop_reason.as_str()),
        ("operational", "drive-fault")
    );
    let posture = c.drives.iter().find(|d| d.role == "posture").unwrap();
    assert_eq!(
        (
            posture.cia402.as_str(),
            posture.last_emcy_code,
            posture.emcy_count
        ),
        ("fault", 0x2310, 2)
    );
    assert_eq!(c.drives.len(), 4);

    let p = |name: &str| s.processes.iter().find(|p| p.name == name).unwrap();
    assert_eq!(
        (p("canio").state, p("canio").pids.clone()),
        (ProcessState::Alive, vec![10])
    );
    assert_eq!(p("watchdog").state, ProcessState::Dead);
    assert_eq!(p("watchdog").pids, vec![11]);
    // Restarted: alive, the dead node listed after the live one.
    assert_eq!(p("mpc").state, ProcessState::Alive);
    assert_eq!(
        (p("mpc").pids.clone(), p("mpc").dead_nodes),
        (vec![13, 12], 1)
    );
    assert!(p("status").this_tool);
    assert_eq!(p("estimator").state, ProcessState::Absent);
    assert!(!p("probe").registered);
    // Every process of the table is listed, absent ones too (the recorder is not running).
    assert!(p("record").registered);
    assert_eq!(p("record").state, ProcessState::Absent);
    assert_eq!(
        s.processes.len(),
        porter_topics::PROCESSES.len() + 1,
        "the table's processes + the probe"
    );
}

#[test]
fn json_and_table_carry_the_same_numbers() {
    let mut obs = observations();
    // A fallback reference last: peaks not predicted (`predicted` = 0) → null, no predicted
    // margin.
    let mut r = obs.mpc.last.unwrap();
    r.predicted = 0;
    r.q_y_peak = 0.0;
    r.header.seq = 5;
    obs.note(index_of(MPC_REFERENCE.name()), &r);
    let s = Snapshot::build(&obs);
    let j: serde_json::Value = serde_json::from_str(&format::json(&s)).unwrap();
    assert_eq!(j["window_s"], 1.0);
    let est = j["topics"]
        .as_array()
        .unwrap()
        .iter()
        .find(|t| t["name"] == "porter/state_estimate")
        .unwrap();
    assert_eq!(est["measured_hz"], 496.0);
    assert_eq!(est["valid"], true);
    assert_eq!(est["stale"], false);
    assert_eq!(j["values"]["q_y_max"], 0.08);
    assert!((j["values"]["q_y_margin"].as_f64().unwrap() - 0.03).abs() < 1e-12);
    assert!(j["values"]["predicted_q_y_margin"].is_null());
    assert!(j["values"]["mpc"]["predicted_q_y_peak"].is_null());
    assert_eq!(j["values"]["mpc"]["step_time_max_ns"], 950_000);
    assert_eq!(j["values"]["safety"]["level"], "degraded");
    assert_eq!(j["values"]["payload"]["status"], "diverging");
    assert_eq!(j["values"]["payload"]["fault"], true);
    assert_eq!(j["values"]["payload"]["confident"], false);
    let watchdog = j["processes"]
        .as_array()
        .unwrap()
        .iter()
        .find(|p| p["name"] == "watchdog")
        .unwrap();
    assert_eq!(watchdog["state"], "dead");

    let t = format::table(&s);
    println!("{t}");
    for needle in [
        "watchdog    dead",
        "porter/state_estimate        estimator  500.0 Hz  496.0 Hz     496",
        "10.0 ms yes   no",
        "q_y margin (estimate)  +0.0300 m",
        "last 300 µs, max 950 µs",
        "degraded (effective degraded), reason mpc-failing \"3 fallbacks in 1 s\"",
        "CiA 402 fault, statusword 0x0000, last EMCY 0x2310 (reg 0x03, 2 total)",
        "payload                estimate 1.20 ± 0.30 kg, diverging (FAULT), lateral moment +0.250 ± 0.004 kg·m (identifying)",
        "(this tool)",
    ] {
        assert!(t.contains(needle), "missing {needle:?} in\n{t}");
    }
}

#[test]
fn next_window_keeps_the_newest_samples_and_restarts_the_counts() {
    let obs = observations();
    let next = obs.next_window(obs.now_ns);
    let s = Snapshot::build(&Observations {
        now_ns: obs.now_ns + 500 * MS,
        ..next
    });
    assert_eq!(s.window_s, 0.5);
    let est = s
        .topics
        .iter()
        .find(|t| t.name == "porter/state_estimate")
        .unwrap();
    // Nothing new in the half second: no samples, the newest (stamped START + 990 ms) now
    // 510 ms old and stale.
    assert_eq!((est.samples, est.measured_hz, est.missed), (0, 0.0, 0));
    assert!((est.age_s.unwrap() - 0.510).abs() < 1e-12 && est.stale);
    let v = &s.values;
    assert!(
        (v.q_y_margin.unwrap() - 0.03).abs() < 1e-12,
        "the estimate carries over"
    );
    let m = v.mpc.as_ref().unwrap();
    assert_eq!(
        m.step_time_last_ns, 300_000,
        "the newest reference carries over"
    );
    assert_eq!(
        (m.step_time_max_ns, m.unusable_in_window),
        (None, 0),
        "window statistics restart"
    );
    assert_eq!(v.safety.as_ref().unwrap().level, "degraded");
    assert_eq!(v.canio.as_ref().unwrap().drives.len(), 4);
    assert_eq!(
        s.processes,
        Snapshot::build(&obs).processes,
        "the node list carries over"
    );
}
