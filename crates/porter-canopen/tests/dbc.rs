//! `config/porter.dbc` and the codecs cannot drift: the file is the generator's output, and
//! every message and signal of the file, parsed independently here, agrees with what the code
//! encodes and decodes (id, DLC, start bit, length, byte order, signedness, factor, offset).
//!
//! Regenerate the file after a deliberate change with
//! `PORTER_UPDATE_DBC=1 cargo test -p porter-canopen --test dbc`.

use std::collections::{BTreeMap, BTreeSet};

use porter_canopen::codec::{
    Emcy, NmtCommand, NmtState, decode_emcy, decode_heartbeat, decode_nmt, encode_emcy,
    encode_heartbeat, encode_nmt, encode_sync,
};
use porter_canopen::od::ObjAddr;
use porter_canopen::pdo::{self, DriveRpdo1, DriveTpdo1, DriveTpdo2, ImuTpdo1, ImuTpdo2};
use porter_canopen::sdo::{self, SdoData, SdoRequest, SdoResponse};
use porter_canopen::{Axis, CanFrame, NodeId, ProtocolParams, busload, dbc};

const DBC_PATH: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../../config/porter.dbc");

#[derive(Debug, Clone)]
struct Signal {
    name: String,
    start: u32,
    len: u32,
    little_endian: bool,
    signed: bool,
    factor: f64,
    offset: f64,
}

#[derive(Debug, Clone)]
struct DbcMessage {
    id: u32,
    name: String,
    dlc: u8,
    signals: Vec<Signal>,
}

/// A parser for the subset of DBC the file uses: `BO_` and ` SG_` lines.
fn parse(text: &str) -> Vec<DbcMessage> {
    let mut msgs: Vec<DbcMessage> = Vec::new();
    for (lineno, line) in text.lines().enumerate() {
        let ctx = |what: &str| format!("porter.dbc line {}: {what}: {line}", lineno + 1);
        if let Some(rest) = line.strip_prefix("BO_ ") {
            let mut it = rest.split_whitespace();
            let id = it
                .next()
                .and_then(|s| s.parse().ok())
                .unwrap_or_else(|| panic!("{}", ctx("id")));
            let name = it
                .next()
                .and_then(|s| s.strip_suffix(':'))
                .unwrap_or_else(|| panic!("{}", ctx("name")));
            let dlc = it
                .next()
                .and_then(|s| s.parse().ok())
                .unwrap_or_else(|| panic!("{}", ctx("dlc")));
            msgs.push(DbcMessage {
                id,
                name: name.to_owned(),
                dlc,
                signals: vec![],
            });
        } else if let Some(rest) = line.trim_start().strip_prefix("SG_ ") {
            // NAME : start|len@order sign (factor,offset) [min|max] "unit" receivers
            let (name, rest) = rest
                .split_once(" : ")
                .unwrap_or_else(|| panic!("{}", ctx("signal name")));
            let (layout, rest) = rest.split_once(' ').unwrap();
            let (start, rest2) = layout.split_once('|').unwrap();
            let (len, order_sign) = rest2.split_once('@').unwrap();
            let order = order_sign.as_bytes()[0];
            let sign = order_sign.as_bytes()[1];
            let scale = rest
                .trim_start()
                .strip_prefix('(')
                .and_then(|r| r.split_once(')'))
                .unwrap()
                .0;
            let (factor, offset) = scale.split_once(',').unwrap();
            let sig = Signal {
                name: name.trim().to_owned(),
                start: start.parse().unwrap(),
                len: len.parse().unwrap(),
                little_endian: order == b'1',
                signed: sign == b'-',
                factor: factor
                    .parse()
                    .unwrap_or_else(|_| panic!("{}", ctx("factor"))),
                offset: offset.parse().unwrap(),
            };
            msgs.last_mut()
                .unwrap_or_else(|| panic!("{}", ctx("signal outside a message")))
                .signals
                .push(sig);
        }
    }
    msgs
}

fn extract(sig: &Signal, data: &[u8]) -> i64 {
    assert!(
        sig.little_endian,
        "{}: only Intel byte order is used",
        sig.name
    );
    let mut b = [0u8; 8];
    b[..data.len()].copy_from_slice(data);
    let word = u64::from_le_bytes(b);
    let mask = if sig.len == 64 {
        u64::MAX
    } else {
        (1u64 << sig.len) - 1
    };
    let raw = (word >> sig.start) & mask;
    if sig.signed && raw >> (sig.len - 1) & 1 == 1 {
        (raw | !mask) as i64
    } else {
        raw as i64
    }
}

fn insert(sig: &Signal, data: &mut [u8; 8], raw: i64) {
    let mut word = u64::from_le_bytes(*data);
    let mask = if sig.len == 64 {
        u64::MAX
    } else {
        (1u64 << sig.len) - 1
    };
    word &= !(mask << sig.start);
    word |= ((raw as u64) & mask) << sig.start;
    *data = word.to_le_bytes();
}

/// Deterministic pseudo-random numbers (xorshift64*), with the extremes mixed in.
struct Rng(u64);
impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }
    fn i16(&mut self) -> i16 {
        match self.next() % 8 {
            0 => i16::MIN,
            1 => i16::MAX,
            _ => self.next() as i16,
        }
    }
    fn i32(&mut self) -> i32 {
        match self.next() % 8 {
            0 => i32::MIN,
            1 => i32::MAX,
            _ => self.next() as i32,
        }
    }
}

/// What the code put in a frame: signal name → (raw, physical value in the code's units).
type Expected = BTreeMap<&'static str, (i64, f64)>;
/// Checks that the code's decoder reads a frame back to the value it encoded.
type DecodeCheck = Box<dyn Fn(&CanFrame)>;

fn same(e: &mut Expected, name: &'static str, raw: i64) {
    e.insert(name, (raw, raw as f64));
}

/// Encodes a random value of the message with the codec and says what each signal must be,
/// then gives back a check that the decoder reads a DBC-built frame the same way.
fn code_case(name: &str, p: &ProtocolParams, rng: &mut Rng) -> (CanFrame, Expected, DecodeCheck) {
    let (kind, who) = name.split_once('_').map_or((name, ""), |(k, w)| (k, w));
    let node_of = |w: &str| -> NodeId {
        match w {
            "WheelL" => p.drives[0].node,
            "WheelR" => p.drives[1].node,
            "Posture" => p.drives[2].node,
            "Imu" => p.imu.node,
            "canio" => p.master_node,
            other => panic!("unknown DBC node {other}"),
        }
    };
    let axis_of = |w: &str| Axis::ALL.into_iter().find(|a| a.name() == w);
    let mut e = Expected::new();
    match kind {
        "NMT" => {
            let cmds = [
                NmtCommand::Start,
                NmtCommand::Stop,
                NmtCommand::EnterPreOperational,
                NmtCommand::ResetNode,
                NmtCommand::ResetCommunication,
            ];
            let cmd = cmds[(rng.next() % 5) as usize];
            let target = NodeId::new((rng.next() % 128) as u8);
            same(&mut e, "NMT_Command", cmd as i64);
            same(
                &mut e,
                "NMT_NodeId",
                i64::from(target.map_or(0, NodeId::get)),
            );
            (
                encode_nmt(cmd, target),
                e,
                Box::new(move |f| {
                    assert_eq!(
                        decode_nmt(f).map(|n| (n.command, n.target)),
                        Ok((cmd, target))
                    )
                }),
            )
        }
        "SYNC" => (
            encode_sync(),
            e,
            Box::new(|f| assert_eq!(porter_canopen::codec::decode_sync(f), Ok(()))),
        ),
        "EMCY" => {
            let node = node_of(who);
            let v = rng.next();
            let emcy = Emcy {
                code: v as u16,
                register: (v >> 16) as u8,
                vendor: [
                    (v >> 24) as u8,
                    (v >> 32) as u8,
                    (v >> 40) as u8,
                    (v >> 48) as u8,
                    (v >> 56) as u8,
                ],
            };
            same(&mut e, "EMCY_ErrorCode", i64::from(emcy.code));
            same(&mut e, "EMCY_ErrorRegister", i64::from(emcy.register));
            same(&mut e, "EMCY_Vendor", ((v >> 24) & 0xFF_FFFF_FFFF) as i64);
            (
                encode_emcy(node, &emcy),
                e,
                Box::new(move |f| assert_eq!(decode_emcy(f), Ok((node, emcy)))),
            )
        }
        "HB" => {
            let node = node_of(who);
            let states = [
                NmtState::BootUp,
                NmtState::Stopped,
                NmtState::Operational,
                NmtState::PreOperational,
            ];
            let s = states[(rng.next() % 4) as usize];
            same(&mut e, "NMT_State", s as i64);
            (
                encode_heartbeat(node, s),
                e,
                Box::new(move |f| assert_eq!(decode_heartbeat(f), Ok((node, s)))),
            )
        }
        "SDO" => {
            let (dir, who) = who.split_once('_').unwrap();
            let node = node_of(who);
            let addr = ObjAddr::new(rng.next() as u16, rng.next() as u8);
            let data = SdoData::u32(rng.next() as u32);
            let (f, check): (CanFrame, DecodeCheck) = if dir == "Req" {
                let r = SdoRequest::Download { addr, data };
                (
                    sdo::encode_sdo_request(node, &r),
                    Box::new(move |f| assert_eq!(sdo::decode_sdo_request(f), Ok((node, r)))),
                )
            } else {
                let r = SdoResponse::Upload { addr, data };
                (
                    sdo::encode_sdo_response(node, &r),
                    Box::new(move |f| assert_eq!(sdo::decode_sdo_response(f), Ok((node, r)))),
                )
            };
            same(&mut e, "SDO_Command", i64::from(f.data()[0]));
            same(&mut e, "SDO_Index", i64::from(addr.index));
            same(&mut e, "SDO_SubIndex", i64::from(addr.sub));
            same(&mut e, "SDO_Data", i64::from(data.as_u32()));
            (f, e, check)
        }
        "TPDO1" | "TPDO2" if who == "Imu" => {
            let node = p.imu.node;
            let v = [rng.i16(), rng.i16(), rng.i16()];
            if kind == "TPDO1" {
                for (k, n) in ["AngularRateX", "AngularRateY", "AngularRateZ"]
                    .into_iter()
                    .enumerate()
                {
                    e.insert(n, (i64::from(v[k]), p.imu.raw_to_rate(v[k])));
                }
                let pdo = ImuTpdo1 { rate: v };
                (
                    pdo::encode_imu_tpdo1(node, &pdo),
                    e,
                    Box::new(move |f| assert_eq!(pdo::decode_imu_tpdo1(f), Ok((node, pdo)))),
                )
            } else {
                for (k, n) in ["AccelX", "AccelY", "AccelZ"].into_iter().enumerate() {
                    e.insert(n, (i64::from(v[k]), p.imu.raw_to_accel(v[k])));
                }
                let pdo = ImuTpdo2 { accel: v };
                (
                    pdo::encode_imu_tpdo2(node, &pdo),
                    e,
                    Box::new(move |f| assert_eq!(pdo::decode_imu_tpdo2(f), Ok((node, pdo)))),
                )
            }
        }
        "TPDO1" | "TPDO2" | "RPDO1" => {
            let axis = axis_of(who).unwrap_or_else(|| panic!("{name}: not a drive"));
            let d = *p.drive(axis);
            let node = d.node;
            match kind {
                "TPDO1" => {
                    let pdo = DriveTpdo1 {
                        statusword: rng.next() as u16,
                        torque_actual: rng.i16(),
                    };
                    same(&mut e, "Statusword", i64::from(pdo.statusword));
                    e.insert(
                        "TorqueActual",
                        (
                            i64::from(pdo.torque_actual),
                            d.permille_to_nm(pdo.torque_actual),
                        ),
                    );
                    (
                        pdo::encode_drive_tpdo1(node, &pdo),
                        e,
                        Box::new(move |f| assert_eq!(pdo::decode_drive_tpdo1(f), Ok((node, pdo)))),
                    )
                }
                "TPDO2" => {
                    let pdo = DriveTpdo2 {
                        position_actual: rng.i32(),
                        velocity_actual: rng.i32(),
                    };
                    e.insert(
                        "PositionActual",
                        (
                            i64::from(pdo.position_actual),
                            d.counts_to_rad(pdo.position_actual),
                        ),
                    );
                    e.insert(
                        "VelocityActual",
                        (
                            i64::from(pdo.velocity_actual),
                            d.counts_s_to_rad_s(pdo.velocity_actual),
                        ),
                    );
                    (
                        pdo::encode_drive_tpdo2(node, &pdo),
                        e,
                        Box::new(move |f| assert_eq!(pdo::decode_drive_tpdo2(f), Ok((node, pdo)))),
                    )
                }
                _ => {
                    let pdo = DriveRpdo1 {
                        controlword: rng.next() as u16,
                        target_torque: rng.i16(),
                    };
                    same(&mut e, "Controlword", i64::from(pdo.controlword));
                    e.insert(
                        "TargetTorque",
                        (
                            i64::from(pdo.target_torque),
                            d.permille_to_nm(pdo.target_torque),
                        ),
                    );
                    (
                        pdo::encode_drive_rpdo1(node, &pdo),
                        e,
                        Box::new(move |f| assert_eq!(pdo::decode_drive_rpdo1(f), Ok((node, pdo)))),
                    )
                }
            }
        }
        other => panic!("DBC message {name}: kind {other} has no codec"),
    }
}

#[test]
fn dbc_file_is_the_generated_catalogue() {
    let want = dbc::generate(&ProtocolParams::default());
    if std::env::var_os("PORTER_UPDATE_DBC").is_some() {
        std::fs::write(DBC_PATH, &want).expect("write config/porter.dbc");
    }
    let have = std::fs::read_to_string(DBC_PATH).expect("config/porter.dbc exists");
    assert!(
        have == want,
        "config/porter.dbc differs from dbc::generate(default); regenerate with PORTER_UPDATE_DBC=1"
    );
}

#[test]
fn every_dbc_signal_agrees_with_the_codecs() {
    let p = ProtocolParams::default();
    let text = std::fs::read_to_string(DBC_PATH).expect("config/porter.dbc exists");
    let msgs = parse(&text);
    let mut rng = Rng(0x9E37_79B9_7F4A_7C15);
    let mut signals = 0;
    for m in &msgs {
        for round in 0..200 {
            let (frame, expected, check_decode) = code_case(&m.name, &p, &mut rng);
            assert_eq!(m.id, u32::from(frame.id()), "{}: id", m.name);
            assert_eq!(m.dlc, frame.len(), "{}: DLC", m.name);
            let names: BTreeSet<&str> = m.signals.iter().map(|s| s.name.as_str()).collect();
            let code_names: BTreeSet<&str> = expected.keys().copied().collect();
            assert_eq!(names, code_names, "{}: signal set", m.name);
            let mut built = [0u8; 8];
            for s in &m.signals {
                assert!(
                    s.start + s.len <= 8 * u32::from(m.dlc),
                    "{}.{} outside the DLC",
                    m.name,
                    s.name
                );
                let (raw, phys) = expected[s.name.as_str()];
                assert_eq!(
                    extract(s, frame.data()),
                    raw,
                    "{}.{}: raw (start {}, len {}, signed {})",
                    m.name,
                    s.name,
                    s.start,
                    s.len,
                    s.signed
                );
                let dbc_phys = raw as f64 * s.factor + s.offset;
                assert!(
                    (dbc_phys - phys).abs() <= 1e-12 * phys.abs().max(1.0),
                    "{}.{}: DBC {dbc_phys} vs code {phys}",
                    m.name,
                    s.name
                );
                insert(s, &mut built, raw);
                if round == 0 {
                    signals += 1;
                }
            }
            // Built from the DBC's layout alone, the frame decodes to the same value.
            let f = CanFrame::new(frame.id(), &built[..usize::from(m.dlc)]).unwrap();
            assert_eq!(f, frame, "{}: DBC-built frame", m.name);
            check_decode(&f);
        }
    }
    assert_eq!(msgs.len(), 30, "messages in the DBC");
    assert_eq!(signals, 75, "signals in the DBC");
}

#[test]
fn dbc_covers_the_whole_catalogue() {
    let p = ProtocolParams::default();
    let msgs = parse(&std::fs::read_to_string(DBC_PATH).unwrap());
    let ids: BTreeMap<u32, u8> = msgs.iter().map(|m| (m.id, m.dlc)).collect();
    for e in busload::cyclic_catalogue(&p) {
        assert_eq!(
            ids.get(&u32::from(e.cob_id)),
            Some(&e.dlc),
            "{} {:#05x}",
            e.what,
            e.cob_id
        );
    }
    let nodes = [
        p.drives[0].node,
        p.drives[1].node,
        p.drives[2].node,
        p.imu.node,
    ];
    for n in nodes {
        let n = u32::from(n.get());
        for (base, dlc) in [(0x080, 8), (0x580, 8), (0x600, 8), (0x700, 1)] {
            assert_eq!(ids.get(&(base + n)), Some(&dlc), "{:#05x}", base + n);
        }
    }
    assert_eq!(ids.get(&0), Some(&2), "NMT");
}
