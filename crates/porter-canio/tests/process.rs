//! The binary without CAN: start-up errors are exit 1 with a clear message; with
//! `--wait-for-iface` on a missing interface it runs, reports the bus down and publishes at its
//! rates, and SIGTERM ends it with exit 0 and a last DriveStatus.

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use porter_topics::testing::sigterm_and_wait;
use porter_topics::{
    BusState, DRIVE_STATUS, DriveStatus, IpcNode, MasterPhase, QuickStopReason, SENSOR_FRAME,
    ScratchRoot, missing,
};

const BIN: &str = env!("CARGO_BIN_EXE_porter-canio");
const CONFIG: &str = porter_config::SHIPPED_CONFIG;

#[test]
fn a_missing_interface_is_exit_1_with_a_clear_error() {
    let root = ScratchRoot::new("canio-noif");
    let (k, v) = root.env();
    let out = Command::new(BIN)
        .args(["--config", CONFIG, "--iface", "nocan7"])
        .env(k, v)
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("porter-canio: error:"), "{err}");
    // A kernel without AF_CAN says so instead.
    assert!(
        err.contains("\"nocan7\"") || err.contains("SocketCAN"),
        "{err}"
    );
}

#[test]
fn a_bad_config_is_exit_1_with_the_key() {
    let dir = std::env::temp_dir().join(format!("porter-canio-cfg-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("porter.toml");
    let text = std::fs::read_to_string(CONFIG)
        .unwrap()
        .replace("control_rate_hz = 500.0", "control_rate_hz = -5.0");
    std::fs::write(&path, text).unwrap();
    let out = Command::new(BIN)
        .args(["--config", path.to_str().unwrap(), "--iface", "nocan7"])
        .output()
        .unwrap();
    let _ = std::fs::remove_dir_all(&dir);
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("can.control_rate_hz"), "{err}");
    let out = Command::new(BIN).args(["--bogus"]).output().unwrap();
    assert_eq!(out.status.code(), Some(2), "bad command line");
}

#[test]
fn waiting_for_the_interface_it_reports_down_and_stops_on_sigterm() {
    let root = ScratchRoot::new("canio-wait");
    let (k, v) = root.env();
    let mut child = Command::new(BIN)
        .args(["--config", CONFIG, "--iface", "nocan8", "--wait-for-iface"])
        .env(k, v)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let ipc = IpcNode::open("canio-probe", root.config()).unwrap();
    let status = ipc.subscriber(DRIVE_STATUS).unwrap();
    let sensor = ipc.subscriber(SENSOR_FRAME).unwrap();

    let mut last: Option<DriveStatus> = None;
    let give_up = Instant::now() + Duration::from_secs(20);
    while last.is_none() {
        assert!(Instant::now() < give_up, "no DriveStatus from canio");
        assert!(child.try_wait().unwrap().is_none(), "canio exited");
        last = status.latest().unwrap();
        std::thread::sleep(Duration::from_millis(5));
    }
    let s = last.unwrap();
    assert!(s.header.is_valid());
    assert_eq!(s.bus(), Some(BusState::Down));
    assert_eq!(s.phase(), Some(MasterPhase::Recovering));
    assert_eq!(
        s.quick_stop(),
        Some(QuickStopReason::None),
        "nothing ever started"
    );

    // One SensorFrame per SYNC (500 Hz) even without a bus: nothing arrived, not valid.
    let _ = sensor.drain(|_| {});
    let t0 = Instant::now();
    std::thread::sleep(Duration::from_millis(500));
    let mut n = 0u32;
    let mut all_missing = true;
    sensor
        .drain(|f| {
            n += 1;
            all_missing &= f.missing == missing::ALL && !f.header.is_valid();
        })
        .unwrap();
    let hz = f64::from(n) / t0.elapsed().as_secs_f64();
    assert!(all_missing);
    // The subscriber buffers 32 samples; count what fits, at least: the rest were overwritten.
    assert!(n >= 30, "{n} frames ({hz:.0} Hz)");

    let (code, err) = sigterm_and_wait(child, Duration::from_secs(5));
    assert_eq!(code, Some(0));
    let mut final_status = None;
    status.drain(|s| final_status = Some(*s)).unwrap();
    let s = final_status.expect("a last DriveStatus");
    assert_eq!(s.phase(), Some(MasterPhase::Stopped));
    assert_eq!(s.quick_stop(), Some(QuickStopReason::Shutdown));
    assert!(err.contains("canio started"), "{err}");
    assert!(err.contains("waiting for it"), "{err}");
    assert!(err.contains("canio stopped"), "{err}");
}

/// A config with `eds` set in `[can.wheel_left]` and `[can.imu]`, written to a directory of
/// its own, with the drive's EDS (porter's, `edit` applied) beside it.
fn with_eds(tag: &str, edit: impl Fn(String) -> String) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("porter-canio-eds-{tag}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let eds_dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/eds");
    let drive = std::fs::read_to_string(eds_dir.join("porter-drive.eds")).unwrap();
    std::fs::write(dir.join("drive.eds"), edit(drive)).unwrap();
    let imu = eds_dir.join("porter-imu.eds").canonicalize().unwrap();
    let text = std::fs::read_to_string(CONFIG)
        .unwrap()
        .replacen(
            "[can.wheel_left]\n",
            "[can.wheel_left]\neds = \"drive.eds\"\n",
            1,
        )
        .replacen(
            "[can.imu]\n",
            &format!("[can.imu]\neds = {:?}\n", imu.to_str().unwrap()),
            1,
        );
    let path = dir.join("porter.toml");
    std::fs::write(&path, text).unwrap();
    path
}

#[test]
fn a_node_whose_eds_the_boot_cannot_use_is_refused_before_the_bus_opens() {
    // porter's own EDS: checked, then canio goes on to the (missing) interface.
    let good = with_eds("good", |t| t);
    let out = Command::new(BIN)
        .args(["--config", good.to_str().unwrap(), "--iface", "nocan7"])
        .env("RUST_LOG", "info")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(err.contains("EDS checked against the boot"), "{err}");
    assert!(
        err.contains("\"nocan7\"") || err.contains("SocketCAN"),
        "{err}"
    );
    // The mode of operation read-only in the vendor's file: refused, naming the key, the file,
    // the object and why.
    let bad = with_eds("ro", |t| {
        t.replacen(
            "[6060]\nParameterName=Modes of operation\nObjectType=0x7\nDataType=0x0002\nAccessType=rw",
            "[6060]\nParameterName=Modes of operation\nObjectType=0x7\nDataType=0x0002\nAccessType=ro",
            1,
        )
    });
    let out = Command::new(BIN)
        .args(["--config", bad.to_str().unwrap(), "--iface", "nocan7"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    for part in [
        "can.wheel_left.eds",
        "drive.eds",
        "0x6060:00",
        "AccessType=ro",
        "write",
    ] {
        assert!(err.contains(part), "{part:?} in {err}");
    }
    assert!(
        !err.contains("nocan7"),
        "refused before the interface: {err}"
    );
    // A file that is not there.
    let missing = with_eds("missing", |t| t);
    std::fs::remove_file(missing.with_file_name("drive.eds")).unwrap();
    let out = Command::new(BIN)
        .args(["--config", missing.to_str().unwrap(), "--iface", "nocan7"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(
        err.contains("can.wheel_left.eds") && err.contains("cannot read"),
        "{err}"
    );
}
