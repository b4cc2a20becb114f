//! The DBC description of the catalogue, generated from the protocol parameters, so that
//! `candump` logs decode with standard tools (cantools, SavvyCAN) in SI units.
//!
//! `config/porter.dbc` is `generate(&ProtocolParams::default())`; a test keeps the file equal
//! to this output, and another parses the file and checks every signal against the codecs.
//! For a bus with other node ids or scaling, canio can write its own with [`generate`].

use core::fmt::Write as _;

use crate::frame::{NodeId, cob, cob_id};
use crate::pdo;
use crate::scaling::{Axis, ProtocolParams};

const MASTER: &str = "canio";
const NODES: [&str; 4] = ["WheelL", "WheelR", "Posture", "Imu"];

struct Sig {
    name: &'static str,
    start: u8,
    len: u8,
    signed: bool,
    factor: f64,
    unit: &'static str,
}

const fn raw(name: &'static str, start: u8, len: u8) -> Sig {
    Sig {
        name,
        start,
        len,
        signed: false,
        factor: 1.0,
        unit: "",
    }
}

const fn scaled(name: &'static str, start: u8, len: u8, factor: f64, unit: &'static str) -> Sig {
    Sig {
        name,
        start,
        len,
        signed: true,
        factor,
        unit,
    }
}

struct Msg {
    id: u16,
    name: String,
    dlc: u8,
    tx: &'static str,
    rx: Vec<&'static str>,
    signals: Vec<Sig>,
    comment: String,
    cycle_ms: Option<u32>,
}

/// Shortest exact representation of a factor (DBC parsers read plain decimals).
fn num(x: f64) -> String {
    format!("{x}")
}

/// Range bounds are informative only; 9 decimals keep them readable.
fn bound(x: f64) -> String {
    let s = format!("{x:.9}");
    let s = s.trim_end_matches('0').trim_end_matches('.');
    if s == "-0" {
        "0".to_owned()
    } else {
        s.to_owned()
    }
}

fn range(s: &Sig) -> (f64, f64) {
    let len = i32::from(s.len);
    if s.signed {
        (
            -(2f64.powi(len - 1)) * s.factor,
            (2f64.powi(len - 1) - 1.0) * s.factor,
        )
    } else {
        (0.0, (2f64.powi(len) - 1.0) * s.factor)
    }
}

fn messages(p: &ProtocolParams) -> Vec<Msg> {
    let all_nodes = NODES.to_vec();
    let node_ids: [NodeId; 4] = [
        p.drives[0].node,
        p.drives[1].node,
        p.drives[2].node,
        p.imu.node,
    ];
    let cycle = (p.sync_period_us / 1000).max(1);
    let mut v = vec![
        Msg {
            id: cob::NMT,
            name: "NMT".into(),
            dlc: 2,
            tx: MASTER,
            rx: all_nodes.clone(),
            signals: vec![raw("NMT_Command", 0, 8), raw("NMT_NodeId", 8, 8)],
            comment: "CiA 301 NMT node control; NodeId 0 addresses all nodes".into(),
            cycle_ms: None,
        },
        Msg {
            id: cob::SYNC,
            name: "SYNC".into(),
            dlc: 0,
            tx: MASTER,
            rx: all_nodes.clone(),
            signals: vec![],
            comment: format!(
                "CiA 301 SYNC without counter, every {} us",
                p.sync_period_us
            ),
            cycle_ms: Some(cycle),
        },
    ];
    for (i, &node) in node_ids.iter().enumerate() {
        let name = NODES[i];
        v.push(Msg {
            id: cob_id(cob::EMCY, node),
            name: format!("EMCY_{name}"),
            dlc: 8,
            tx: name,
            rx: vec![MASTER],
            signals: vec![
                raw("EMCY_ErrorCode", 0, 16),
                raw("EMCY_ErrorRegister", 16, 8),
                raw("EMCY_Vendor", 24, 40),
            ],
            comment: format!(
                "CiA 301 EMCY of node {node}: error code, error register 0x1001, vendor bytes"
            ),
            cycle_ms: None,
        });
    }
    for axis in Axis::ALL {
        let d = p.drive(axis);
        let name = axis.name();
        let t = d.torque_lsb_nm();
        let r = d.rad_per_count();
        v.push(Msg {
            id: cob_id(cob::TPDO1, d.node),
            name: format!("TPDO1_{name}"),
            dlc: pdo::DRIVE_TPDO1_DLC,
            tx: name,
            rx: vec![MASTER],
            signals: vec![raw("Statusword", 0, 16), scaled("TorqueActual", 16, 16, t, "Nm")],
            comment: format!(
                "Drive node {}: statusword 0x6041, torque actual 0x6077 in per mille of rated torque 0x6076 = {} mNm",
                d.node, d.rated_torque_mnm
            ),
            cycle_ms: Some(cycle),
        });
        v.push(Msg {
            id: cob_id(cob::TPDO2, d.node),
            name: format!("TPDO2_{name}"),
            dlc: pdo::DRIVE_TPDO2_DLC,
            tx: name,
            rx: vec![MASTER],
            signals: vec![scaled("PositionActual", 0, 32, r, "rad"), scaled("VelocityActual", 32, 32, r, "rad/s")],
            comment: format!(
                "Drive node {}: position actual 0x6064 and velocity actual 0x606C, {} counts per revolution",
                d.node, d.counts_per_rev
            ),
            cycle_ms: Some(cycle),
        });
        v.push(Msg {
            id: cob_id(cob::RPDO1, d.node),
            name: format!("RPDO1_{name}"),
            dlc: pdo::DRIVE_RPDO1_DLC,
            tx: MASTER,
            rx: vec![name],
            signals: vec![raw("Controlword", 0, 16), scaled("TargetTorque", 16, 16, t, "Nm")],
            comment: format!(
                "Drive node {}: controlword 0x6040, target torque 0x6071 in per mille of rated torque {} mNm",
                d.node, d.rated_torque_mnm
            ),
            cycle_ms: Some(cycle),
        });
    }
    let imu = p.imu;
    v.push(Msg {
        id: cob_id(cob::TPDO1, imu.node),
        name: "TPDO1_Imu".into(),
        dlc: pdo::IMU_TPDO1_DLC,
        tx: "Imu",
        rx: vec![MASTER],
        signals: vec![
            scaled("AngularRateX", 0, 16, imu.rate_lsb_rad_s, "rad/s"),
            scaled("AngularRateY", 16, 16, imu.rate_lsb_rad_s, "rad/s"),
            scaled("AngularRateZ", 32, 16, imu.rate_lsb_rad_s, "rad/s"),
        ],
        comment: format!(
            "IMU node {}: angular rate 0x2100 sub 1..3, body frame",
            imu.node
        ),
        cycle_ms: Some(cycle),
    });
    v.push(Msg {
        id: cob_id(cob::TPDO2, imu.node),
        name: "TPDO2_Imu".into(),
        dlc: pdo::IMU_TPDO2_DLC,
        tx: "Imu",
        rx: vec![MASTER],
        signals: vec![
            scaled("AccelX", 0, 16, imu.accel_lsb_m_s2, "m/s^2"),
            scaled("AccelY", 16, 16, imu.accel_lsb_m_s2, "m/s^2"),
            scaled("AccelZ", 32, 16, imu.accel_lsb_m_s2, "m/s^2"),
        ],
        comment: format!(
            "IMU node {}: acceleration 0x2101 sub 1..3, body frame",
            imu.node
        ),
        cycle_ms: Some(cycle),
    });
    let sdo_signals = || {
        vec![
            raw("SDO_Command", 0, 8),
            raw("SDO_Index", 8, 16),
            raw("SDO_SubIndex", 24, 8),
            raw("SDO_Data", 32, 32),
        ]
    };
    for (i, &node) in node_ids.iter().enumerate() {
        let name = NODES[i];
        v.push(Msg {
            id: cob_id(cob::SDO_TX, node),
            name: format!("SDO_Resp_{name}"),
            dlc: 8,
            tx: name,
            rx: vec![MASTER],
            signals: sdo_signals(),
            comment: format!(
                "SDO server to client of node {node}: the layout of an expedited or initiate \
                 frame; a segment's bytes 1..7 are data"
            ),
            cycle_ms: None,
        });
        v.push(Msg {
            id: cob_id(cob::SDO_RX, node),
            name: format!("SDO_Req_{name}"),
            dlc: 8,
            tx: MASTER,
            rx: vec![name],
            signals: sdo_signals(),
            comment: format!(
                "SDO client to server of node {node}: the layout of an expedited or initiate \
                 frame; a segment's bytes 1..7 are data"
            ),
            cycle_ms: None,
        });
    }
    for (i, &node) in node_ids.iter().enumerate() {
        v.push(Msg {
            id: cob_id(cob::HEARTBEAT, node),
            name: format!("HB_{}", NODES[i]),
            dlc: 1,
            tx: NODES[i],
            rx: vec![MASTER],
            signals: vec![raw("NMT_State", 0, 8)],
            comment: format!(
                "Heartbeat / boot-up of node {node}, every {} ms",
                p.node_heartbeat_ms
            ),
            cycle_ms: Some(u32::from(p.node_heartbeat_ms)),
        });
    }
    v.push(Msg {
        id: cob_id(cob::HEARTBEAT, p.master_node),
        name: "HB_canio".into(),
        dlc: 1,
        tx: MASTER,
        rx: all_nodes,
        signals: vec![raw("NMT_State", 0, 8)],
        comment: format!(
            "Heartbeat of the master, node {}, every {} ms; drives consume it with {} ms",
            p.master_node, p.master_heartbeat_ms, p.drive_heartbeat_consumer_ms
        ),
        cycle_ms: Some(u32::from(p.master_heartbeat_ms)),
    });
    v.sort_by_key(|m| m.id);
    v
}

/// The DBC text for a parameter set.
pub fn generate(p: &ProtocolParams) -> String {
    let msgs = messages(p);
    let mut s = String::with_capacity(16 * 1024);
    s.push_str("VERSION \"porter-canopen\"\n\n\n");
    s.push_str("NS_ :\n\tNS_DESC_\n\tCM_\n\tBA_DEF_\n\tBA_\n\tVAL_\n\tBA_DEF_DEF_\n\tVAL_TABLE_\n\tSIG_VALTYPE_\n\n");
    s.push_str("BS_:\n\n");
    let _ = writeln!(s, "BU_: {MASTER} {}\n\n", NODES.join(" "));
    for m in &msgs {
        let _ = writeln!(s, "BO_ {} {}: {} {}", m.id, m.name, m.dlc, m.tx);
        for g in &m.signals {
            let (lo, hi) = range(g);
            let _ = writeln!(
                s,
                " SG_ {} : {}|{}@1{} ({},0) [{}|{}] \"{}\" {}",
                g.name,
                g.start,
                g.len,
                if g.signed { '-' } else { '+' },
                num(g.factor),
                bound(lo),
                bound(hi),
                g.unit,
                m.rx.join(",")
            );
        }
        s.push('\n');
    }
    s.push('\n');
    let _ = writeln!(
        s,
        "CM_ \"porter CANopen catalogue (CiA 301 + CiA 402 CST). Generated by porter_canopen::dbc::generate; see docs/can-protocol.md\";"
    );
    for m in &msgs {
        let _ = writeln!(s, "CM_ BO_ {} \"{}\";", m.id, m.comment);
    }
    s.push_str("BA_DEF_ BO_ \"GenMsgCycleTime\" INT 0 65535;\n");
    s.push_str("BA_DEF_ \"BusType\" STRING ;\n");
    s.push_str("BA_DEF_DEF_ \"GenMsgCycleTime\" 0;\n");
    s.push_str("BA_DEF_DEF_ \"BusType\" \"CAN\";\n");
    s.push_str("BA_ \"BusType\" \"CAN\";\n");
    for m in &msgs {
        if let Some(c) = m.cycle_ms {
            let _ = writeln!(s, "BA_ \"GenMsgCycleTime\" BO_ {} {};", m.id, c);
        }
    }
    for m in &msgs {
        for g in &m.signals {
            let vals = match g.name {
                "NMT_Command" => {
                    "1 \"Start\" 2 \"Stop\" 128 \"EnterPreOperational\" 129 \"ResetNode\" 130 \"ResetCommunication\""
                }
                "NMT_State" => {
                    "0 \"BootUp\" 4 \"Stopped\" 5 \"Operational\" 127 \"PreOperational\""
                }
                "SDO_Command" if m.name.starts_with("SDO_Req") => {
                    "32 \"DownloadSegmented\" 33 \"DownloadSegmentedSize\" 35 \"Download4\" 39 \"Download3\" 43 \"Download2\" 47 \"Download1\" 64 \"Upload\" 96 \"UploadSegment0\" 112 \"UploadSegment1\" 128 \"Abort\""
                }
                "SDO_Command" => {
                    "32 \"DownloadSegmentAck0\" 48 \"DownloadSegmentAck1\" 64 \"UploadSegmented\" 65 \"UploadSegmentedSize\" 67 \"Upload4\" 71 \"Upload3\" 75 \"Upload2\" 79 \"Upload1\" 96 \"DownloadAck\" 128 \"Abort\""
                }
                _ => continue,
            };
            let _ = writeln!(s, "VAL_ {} {} {} ;", m.id, g.name, vals);
        }
    }
    s
}
