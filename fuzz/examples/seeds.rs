//! Writes the committed seed corpus, `fuzz/corpus/<target>/seed-*`, from the protocol's own
//! encoders, a clean boot on the in-memory bus, and the shipped porter.toml:
//!
//!     cd fuzz && cargo run --example seeds
//!
//! The files are deterministic; re-run after a change of the input formats (porter_fuzz).

use std::fs;
use std::path::{Path, PathBuf};

use porter_canopen::codec::{self, Emcy, NmtCommand, NmtState};
use porter_canopen::master::MasterConfig;
use porter_canopen::od::ObjAddr;
use porter_canopen::pdo::{self, DriveRpdo1, DriveTpdo1, DriveTpdo2, ImuTpdo1, ImuTpdo2};
use porter_canopen::sdo::{self, AbortCode, SdoData, SdoRequest, SdoResponse, Segment};
use porter_canopen::{CanFrame, NodeId, ProtocolParams, TorqueCommand};
use porter_fuzz::canopen::{Bus, STEP_NS, ops};
use porter_fuzz::config::{SHIPPED, leaves};
use porter_fuzz::write_frame;

fn dir(target: &str) -> PathBuf {
    let d = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("corpus")
        .join(target);
    fs::create_dir_all(&d).unwrap();
    // Only our own seeds are replaced; anything else in the directory is left alone.
    for e in fs::read_dir(&d).unwrap() {
        let p = e.unwrap().path();
        if p.file_name()
            .unwrap()
            .to_string_lossy()
            .starts_with("seed-")
        {
            fs::remove_file(p).unwrap();
        }
    }
    d
}

fn write(d: &Path, name: &str, bytes: &[u8]) {
    fs::write(d.join(format!("seed-{name}")), bytes).unwrap();
}

fn n(x: u8) -> NodeId {
    NodeId::new(x).unwrap()
}

/// One frame of each kind of the catalogue.
fn catalogue() -> Vec<(&'static str, CanFrame)> {
    let addr = ObjAddr::new(0x6060, 0);
    vec![
        ("nmt-start-all", codec::encode_nmt(NmtCommand::Start, None)),
        (
            "nmt-reset-comm-3",
            codec::encode_nmt(NmtCommand::ResetCommunication, Some(n(3))),
        ),
        ("sync", codec::encode_sync()),
        ("bootup-1", codec::encode_bootup(n(1))),
        (
            "heartbeat-4-operational",
            codec::encode_heartbeat(n(4), NmtState::Operational),
        ),
        (
            "emcy-2",
            codec::encode_emcy(
                n(2),
                &Emcy {
                    code: 0x2310,
                    register: 0x03,
                    vendor: [1, 2, 3, 4, 5],
                },
            ),
        ),
        (
            "sdo-download-1",
            sdo::encode_sdo_request(
                n(1),
                &SdoRequest::Download {
                    addr,
                    data: SdoData::i8(10),
                },
            ),
        ),
        (
            "sdo-upload-resp-3",
            sdo::encode_sdo_response(
                n(3),
                &SdoResponse::Upload {
                    addr: ObjAddr::new(0x1000, 0),
                    data: SdoData::u32(0x0002_0192),
                },
            ),
        ),
        (
            "sdo-upload-segmented-resp-1",
            sdo::encode_sdo_response(
                n(1),
                &SdoResponse::UploadSegmented {
                    addr: ObjAddr::new(0x1008, 0),
                    size: Some(29),
                },
            ),
        ),
        (
            "sdo-upload-segment-req-1",
            sdo::encode_sdo_request(n(1), &SdoRequest::UploadSegment { toggle: true }),
        ),
        (
            "sdo-upload-segment-resp-1",
            sdo::encode_sdo_response(
                n(1),
                &SdoResponse::UploadSegment {
                    toggle: false,
                    last: false,
                    data: Segment::new(b"porter "),
                },
            ),
        ),
        (
            "sdo-download-segment-req-2",
            sdo::encode_sdo_request(
                n(2),
                &SdoRequest::DownloadSegment {
                    toggle: true,
                    last: true,
                    data: Segment::new(&[1, 2, 3]),
                },
            ),
        ),
        (
            "sdo-abort-2",
            sdo::encode_sdo_response(
                n(2),
                &SdoResponse::Abort {
                    addr,
                    code: AbortCode(0x0609_0011),
                },
            ),
        ),
        (
            "drive-tpdo1-1",
            pdo::encode_drive_tpdo1(
                n(1),
                &DriveTpdo1 {
                    statusword: 0x0637,
                    torque_actual: -120,
                },
            ),
        ),
        (
            "drive-tpdo2-2",
            pdo::encode_drive_tpdo2(
                n(2),
                &DriveTpdo2 {
                    position_actual: 123_456,
                    velocity_actual: -7_890,
                },
            ),
        ),
        (
            "drive-rpdo1-3",
            pdo::encode_drive_rpdo1(
                n(3),
                &DriveRpdo1 {
                    controlword: 0x000F,
                    target_torque: 250,
                },
            ),
        ),
        (
            "imu-tpdo1-4",
            pdo::encode_imu_tpdo1(n(4), &ImuTpdo1 { rate: [12, -3, 7] }),
        ),
        (
            "imu-tpdo2-4",
            pdo::encode_imu_tpdo2(
                n(4),
                &ImuTpdo2 {
                    accel: [0, 4905, -98],
                },
            ),
        ),
    ]
}

fn decoders() {
    let d = dir("decoders");
    let mut all = vec![0u8];
    for (name, f) in catalogue() {
        let mut b = vec![0u8];
        write_frame(&mut b, &f);
        write(&d, name, &b);
        write_frame(&mut all, &f);
    }
    write(&d, "all-kinds", &all);
}

/// The devices' frames of a clean boot, replayed to the master alone at the steps they came.
fn boot_trace() -> Vec<u8> {
    let mut b = Bus::new(ProtocolParams::default(), MasterConfig::default(), true);
    b.record = Some(Vec::new());
    b.command = Some(TorqueCommand::default());
    b.power_on();
    while !b.master.all_enabled() {
        b.step(STEP_NS);
        assert!(b.steps() < 20_000, "boot");
    }
    let boot_steps = b.steps();
    // A few cycles of normal operation after the boot.
    for _ in 0..8 {
        b.step(STEP_NS);
    }
    let rec = b.record.take().unwrap();
    eprintln!(
        "clean boot: {boot_steps} steps ({} ms), {} device frames",
        u64::from(boot_steps) * STEP_NS / 1_000_000,
        rec.len()
    );
    let mut out = vec![0u8];
    ops::command(&mut out, true, [0; 3]);
    let mut at = 0;
    for (step, f) in rec {
        if step > at {
            ops::steps(&mut out, step - at);
            at = step;
        }
        ops::frame(&mut out, &f);
    }
    out
}

fn master() {
    let d = dir("master");
    write(&d, "raw-boot-trace", &boot_trace());

    // Power-on with the devices on the bus, boot, then a command.
    let mut b = vec![1u8];
    ops::command(&mut b, true, [0; 3]);
    ops::steps(&mut b, 1200);
    ops::command(&mut b, true, [150, -150, 300]);
    ops::steps(&mut b, 40);
    write(&d, "bus-boot", &b);

    // From the booted bus: a drive fault, the reset, recovery.
    let mut b = vec![2u8];
    ops::steps(&mut b, 10);
    ops::device(&mut b, 1, 0, 0x2310);
    ops::steps(&mut b, 20);
    ops::shell(&mut b, 2);
    ops::steps(&mut b, 60);
    write(&d, "booted-fault-reset", &b);

    // From the booted bus: lost heartbeats and TPDOs, a stall, bus-off and restart.
    let mut b = vec![2u8];
    ops::lose(&mut b, 4, 50);
    ops::steps(&mut b, 220);
    ops::stall(&mut b, 300);
    ops::shell(&mut b, 6);
    ops::steps(&mut b, 4);
    ops::shell(&mut b, 7);
    ops::steps(&mut b, 600);
    write(&d, "booted-losses", &b);

    // From the booted bus: forged frames of every kind, a stale command.
    let mut b = vec![2u8];
    for (_, f) in catalogue() {
        ops::frame(&mut b, &f);
        ops::steps(&mut b, 1);
    }
    ops::shell(&mut b, 8);
    ops::steps(&mut b, 40);
    write(&d, "booted-forged", &b);
}

fn config_text() {
    let d = dir("config_text");
    write(&d, "shipped", SHIPPED.as_bytes());
    write(
        &d,
        "robot-only",
        b"[robot]\nM = 17.76\nJ = 1.12\nh = 0.31\nr = 0.10\ng = 9.81\n",
    );
    write(
        &d,
        "bad-syntax",
        b"[mpc]\nTs = 0.08\nNp = \n[mpc.bounds\nq_y_min = -0.08\n",
    );
}

fn config_mutate() {
    let d = dir("config_mutate");
    let l = leaves(SHIPPED);
    let at = |path: &str| -> [u8; 2] {
        let i = l.iter().position(|x| x.path == path).unwrap_or(0);
        (i as u16).to_le_bytes()
    };
    let seed = |name: &str, path: &str, mode: u8, arg: &[u8]| {
        let mut b = at(path).to_vec();
        b.push(mode);
        b.extend_from_slice(arg);
        write(&d, name, &b);
    };
    seed("ts-nan", "mpc.Ts", 0, b"nan");
    seed("np-float", "mpc.Np", 0, b"30.5");
    seed("interface-int", "can.interface", 0, b"7");
    seed(
        "bias-short",
        "plant.sensors.imu_rate_bias",
        0,
        b"[0.1, 0.2]",
    );
    seed("tau-max-neg", "mpc.bounds.tau_max", 0, b"-1.0");
    seed("node-dup", "can.imu.node_id", 0, b"3");
    seed("delete-m", "robot.M", 1, b"");
    seed("unknown-key", "mpc.bounds.q_y_max", 2, b"qy_maxx");
    seed("cut", "control.pitch_kp", 3, &[3, 0]);
}

fn main() {
    decoders();
    master();
    config_text();
    config_mutate();
}
