//! The real `porter-status --json --window 1` under a scratch root: two topics published from a
//! thread of this test at known rates (StateEstimate 200 Hz valid, MotionCommand 20 Hz not
//! valid), and a peer process holding a node "watchdog" killed with SIGKILL before the run.

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, mpsc};
use std::time::{Duration, Instant};

use porter_topics::{
    IpcNode, MOTION_COMMAND, MotionCommand, STATE_ESTIMATE, ScratchRoot, StateEstimate, process,
};

const STATUS: &str = env!("CARGO_BIN_EXE_porter-status");
const PEER: &str = env!("CARGO_BIN_EXE_porter-status-peer");
const CONFIG: &str = porter_config::SHIPPED_CONFIG;

const ESTIMATE_HZ: f64 = 200.0;
const MOTION_HZ: f64 = 20.0;
const Q_Y: f64 = 0.02;

/// Publishes on an absolute 5 ms grid (every 10th tick the motion command) until `stop`.
fn spawn_publishers(
    root: &ScratchRoot,
    stop: Arc<AtomicBool>,
    ready: mpsc::Sender<()>,
) -> std::thread::JoinHandle<(u64, u64)> {
    let config = root.config().clone();
    std::thread::spawn(move || {
        let est_node = IpcNode::open(process::ESTIMATOR, &config).unwrap();
        let mot_node = IpcNode::open(process::MOTION, &config).unwrap();
        let est = est_node.publisher(STATE_ESTIMATE).unwrap();
        let mot = mot_node.publisher(MOTION_COMMAND).unwrap();
        ready.send(()).unwrap();
        let period = Duration::from_secs_f64(1.0 / ESTIMATE_HZ);
        let start = Instant::now();
        let mut tick = 0u32;
        while !stop.load(Ordering::Relaxed) {
            let mut e = StateEstimate {
                q_y: Q_Y,
                ..StateEstimate::default()
            };
            e.header.set_valid(true);
            est.publish(e).unwrap();
            if tick.is_multiple_of(10) {
                // Not valid: the status must say so.
                mot.publish(MotionCommand {
                    v_ref: 1.0,
                    ..MotionCommand::default()
                })
                .unwrap();
            }
            tick += 1;
            let next = start + period * tick;
            if let Some(d) = next.checked_duration_since(Instant::now()) {
                std::thread::sleep(d);
            }
        }
        (est.last_seq(), mot.last_seq())
    })
}

/// A peer process holding a node named "watchdog" under `root`, once it says it is ready.
fn spawn_watchdog_peer(root: &ScratchRoot) -> std::process::Child {
    let (k, v) = root.env();
    let mut peer = Command::new(PEER)
        .arg(process::WATCHDOG)
        .env(k, v)
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    let mut line = String::new();
    BufReader::new(peer.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    assert!(line.starts_with("ready pid"), "{line:?}");
    peer
}

fn find<'a>(list: &'a serde_json::Value, name: &str) -> &'a serde_json::Value {
    list.as_array()
        .unwrap()
        .iter()
        .find(|x| x["name"] == name)
        .unwrap_or_else(|| panic!("no {name} in {list}"))
}

#[test]
fn status_measures_rates_ages_validity_and_a_killed_process() {
    let root = ScratchRoot::new("status-proc");
    let (k, v) = root.env();
    let stop = Arc::new(AtomicBool::new(false));
    let (ready_tx, ready_rx) = mpsc::channel();
    let publishers = spawn_publishers(&root, stop.clone(), ready_tx);
    ready_rx.recv_timeout(Duration::from_secs(20)).unwrap();

    // A peer holding the node "watchdog", killed: its node stays behind, dead (opened after the
    // publishers, whose IpcNode::open would have cleaned it up).
    let mut peer = spawn_watchdog_peer(&root);
    let peer_pid = peer.id() as i64;
    peer.kill().unwrap(); // SIGKILL
    peer.wait().unwrap();

    // Let the publishers run a while, so the whole window sees them.
    std::thread::sleep(Duration::from_millis(300));
    let out = Command::new(STATUS)
        .args(["--json", "--window", "1", "--config", CONFIG])
        .env(k, v)
        .output()
        .unwrap();
    // The table of the same root (the watchdog still dead: porter-status cleaned nothing up;
    // dropping the publishers' nodes below would, iceoryx2 cleans dead nodes on node drop).
    let table_out = Command::new(STATUS)
        .args(["--window", "0.2", "--config", CONFIG])
        .env(k, v)
        .output()
        .unwrap();
    stop.store(true, Ordering::Relaxed);
    let (n_est, n_mot) = publishers.join().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(0), "{stderr}");
    let j: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();

    let window = j["window_s"].as_f64().unwrap();
    let est = find(&j["topics"], "porter/state_estimate");
    let mot = find(&j["topics"], "porter/motion_command");
    let frames = find(&j["topics"], "porter/sensor_frame");
    let (est_hz, mot_hz) = (
        est["measured_hz"].as_f64().unwrap(),
        mot["measured_hz"].as_f64().unwrap(),
    );
    println!(
        "window {window:.3} s; state_estimate {est_hz:.1} Hz (published {ESTIMATE_HZ}), age {:.2} ms, \
         {} samples; motion_command {mot_hz:.1} Hz (published {MOTION_HZ}), age {:.1} ms; \
         {n_est} / {n_mot} published in all",
        est["age_s"].as_f64().unwrap() * 1e3,
        est["samples"],
        mot["age_s"].as_f64().unwrap() * 1e3,
    );
    assert!((0.99..1.5).contains(&window), "{window}");
    assert!(
        (est_hz - ESTIMATE_HZ).abs() <= 0.25 * ESTIMATE_HZ,
        "{est_hz}"
    );
    assert!((mot_hz - MOTION_HZ).abs() <= 0.25 * MOTION_HZ, "{mot_hz}");
    assert_eq!(est["valid"], true);
    assert_eq!(mot["valid"], false);
    assert_eq!(est["nominal_hz"], 500.0);
    assert_eq!(mot["nominal_hz"], 20.0);
    // The publishers ran until after the window: the newest samples are young. (The estimate's
    // 10 ms deadline is too tight to assert on a noisy machine; the command's 250 ms is not.)
    let (est_age, mot_age) = (
        est["age_s"].as_f64().unwrap(),
        mot["age_s"].as_f64().unwrap(),
    );
    assert!((0.0..0.2).contains(&est_age), "{est_age}");
    assert!((0.0..0.25).contains(&mot_age), "{mot_age}");
    assert_eq!(mot["stale"], false);
    assert_eq!(est["publishers"], 1);
    // Nobody publishes sensor frames.
    assert_eq!(frames["samples"], 0);
    assert!(frames["age_s"].is_null() && frames["valid"].is_null());
    assert_eq!(frames["stale"], true);

    // q_y margin = q_y_max − |q_y| = 0.08 − 0.02 = 0.06 m.
    let values = &j["values"];
    assert_eq!(values["q_y"], Q_Y);
    assert!((values["q_y_margin"].as_f64().unwrap() - 0.06).abs() < 1e-12);
    assert_eq!(values["estimate_valid"], true);
    assert!(values["mpc"].is_null() && values["safety"].is_null() && values["canio"].is_null());

    let procs = &j["processes"];
    let watchdog = find(procs, "watchdog");
    assert_eq!(watchdog["state"], "dead", "{procs}");
    assert_eq!(watchdog["pids"][0], peer_pid);
    assert_eq!(find(procs, "estimator")["state"], "alive");
    assert_eq!(find(procs, "motion")["state"], "alive");
    assert_eq!(find(procs, "mpc")["state"], "absent");
    let status = find(procs, "status");
    assert_eq!(
        (&status["state"], &status["this_tool"]),
        (&"alive".into(), &true.into())
    );

    let out = table_out;
    let table = String::from_utf8_lossy(&out.stdout);
    println!("{table}");
    assert_eq!(out.status.code(), Some(0));
    assert!(table.contains("watchdog    dead"), "{table}");
}

#[test]
fn errors_are_exit_1_with_the_reason() {
    let out = Command::new(STATUS)
        .args(["--iox2-root", "relative/root", "--config", CONFIG])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("porter-status: error:") && err.contains("absolute"),
        "{err}"
    );
    let out = Command::new(STATUS)
        .args(["--window", "0", "--config", CONFIG])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("--window"));
    let out = Command::new(STATUS).arg("--bogus").output().unwrap();
    assert_eq!(out.status.code(), Some(2), "bad command line");
}

/// `porter-status iox2-config --dir D`: the file iceoryx2's tools read (D/config/iceoryx2.toml)
/// loads with iceoryx2's own loader to exactly the processes' config, and with it iceoryx2's
/// node list shows porter's running node, which iceoryx2's default config does not.
#[test]
fn iox2_config_makes_iceoryx2_see_porters_nodes() {
    use iceoryx2::node::NodeView;
    use iceoryx2::prelude::{
        CallbackProgression, Config, FilePath, Node, NodeState, SemanticString,
    };
    let root = ScratchRoot::new("status-iox2");
    let (k, v) = root.env();
    let mut peer = spawn_watchdog_peer(&root);

    let dir = format!("{}iox2-cwd", root.config().root());
    let out = Command::new(STATUS)
        .args(["--config", CONFIG, "iox2-config", "--dir", &dir])
        .env(k, v)
        .output()
        .unwrap();
    assert_eq!(
        out.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let file = format!("{dir}/config/iceoryx2.toml");
    assert_eq!(
        std::fs::read_to_string(&file).unwrap(),
        root.config().iceoryx2_toml()
    );
    // Printed to stdout without --dir: the same text.
    let printed = Command::new(STATUS)
        .args(["--config", CONFIG, "iox2-config"])
        .env(k, v)
        .output()
        .unwrap();
    assert_eq!(
        String::from_utf8_lossy(&printed.stdout),
        root.config().iceoryx2_toml()
    );

    let loaded = Config::from_file(&FilePath::new(file.as_bytes()).unwrap()).unwrap();
    assert_eq!(loaded, root.config().iceoryx2().unwrap());
    let names = |config: &Config| {
        let mut names = Vec::new();
        Node::<iceoryx2::service::ipc::Service>::list(config, |state| {
            if let NodeState::Alive(view) = &state
                && let Some(d) = view.details()
            {
                names.push(d.name().as_str().to_owned());
            }
            CallbackProgression::Continue
        })
        .unwrap();
        names
    };
    let seen = names(&loaded);
    assert!(seen.iter().any(|n| n == process::WATCHDOG), "{seen:?}");
    assert!(
        !names(&Config::default())
            .iter()
            .any(|n| n == process::WATCHDOG),
        "iceoryx2's default root must not see porter's nodes"
    );
    peer.kill().unwrap();
    peer.wait().unwrap();
}
