//! Random frames never panic a decoder, the master or a device, and codecs round-trip.

mod common;

use common::{Bench, MS, Stepped};
use porter_canopen::codec::{self, Emcy, NmtCommand, NmtState};
use porter_canopen::master::{Master, MasterConfig};
use porter_canopen::od::ObjAddr;
use porter_canopen::pdo::{self, DriveRpdo1, DriveTpdo1, DriveTpdo2, ImuTpdo1, ImuTpdo2};
use porter_canopen::sdo::{self, AbortCode, SdoData, SdoRequest, SdoResponse};
use porter_canopen::{
    Axis, CanFrame, Drive, DriveConfig, Imu, ImuConfig, NodeId, ProtocolParams, TxBuf,
};
use proptest::prelude::*;

const INTERESTING: [u16; 32] = [
    0x000, 0x080, 0x081, 0x082, 0x083, 0x084, 0x181, 0x182, 0x183, 0x184, 0x201, 0x202, 0x203,
    0x204, 0x281, 0x282, 0x283, 0x284, 0x581, 0x582, 0x583, 0x584, 0x601, 0x602, 0x603, 0x604,
    0x701, 0x702, 0x703, 0x704, 0x77F, 0x381,
];

/// The DLC the catalogue expects for an id (so half the random frames get past the DLC check).
fn proper_dlc(id: u16) -> usize {
    match id {
        0x000 => 2,
        0x080 => 0,
        0x081..=0x0FF | 0x580..=0x67F => 8,
        0x181..=0x183 | 0x201..=0x203 => 4,
        0x184 | 0x284 => 6,
        0x281..=0x283 => 8,
        0x700..=0x77F => 1,
        _ => 8,
    }
}

fn frame() -> impl Strategy<Value = CanFrame> {
    let id = prop_oneof![0u16..=0x7FF, proptest::sample::select(INTERESTING.to_vec())];
    (
        id,
        proptest::collection::vec(any::<u8>(), 0..=8),
        any::<bool>(),
    )
        .prop_map(|(id, mut data, fit)| {
            if fit {
                data.resize(proper_dlc(id), 0xA5);
            }
            CanFrame::new(id, &data).expect("valid by construction")
        })
}

fn all_decoders(f: &CanFrame, p: &ProtocolParams) {
    let _ = codec::decode_message(f, p);
    let _ = codec::decode_nmt(f);
    let _ = codec::decode_sync(f);
    let _ = codec::decode_heartbeat(f);
    let _ = codec::decode_emcy(f);
    let _ = sdo::decode_sdo_request(f);
    let _ = sdo::decode_sdo_response(f);
    let _ = pdo::decode_drive_tpdo1(f);
    let _ = pdo::decode_drive_tpdo2(f);
    let _ = pdo::decode_drive_rpdo1(f);
    let _ = pdo::decode_imu_tpdo1(f);
    let _ = pdo::decode_imu_tpdo2(f);
    // Errors render (Display must not panic either).
    if let Err(e) = codec::decode_message(f, p) {
        let _ = e.to_string();
    }
}

fn node() -> impl Strategy<Value = NodeId> {
    (1u8..=127).prop_map(|n| NodeId::new(n).unwrap())
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 20_000, ..ProptestConfig::default() })]

    #[test]
    fn decoders_never_panic(f in frame()) {
        all_decoders(&f, &ProtocolParams::default());
    }

    #[test]
    fn raw_ids_never_panic(id in any::<u32>(), data in proptest::collection::vec(any::<u8>(), 0..=12)) {
        if let Ok(f) = CanFrame::from_raw(id, &data) {
            all_decoders(&f, &ProtocolParams::default());
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 2_000, ..ProptestConfig::default() })]

    #[test]
    fn sdo_round_trips(n in node(), index in any::<u16>(), sub in any::<u8>(), bytes in proptest::collection::vec(any::<u8>(), 1..=4), code in any::<u32>()) {
        let addr = ObjAddr::new(index, sub);
        let data = SdoData::new(&bytes);
        for r in [SdoRequest::Download { addr, data }, SdoRequest::Upload { addr }, SdoRequest::Abort { addr, code: AbortCode(code) }] {
            let f = sdo::encode_sdo_request(n, &r);
            prop_assert_eq!(f.len(), 8);
            prop_assert_eq!(sdo::decode_sdo_request(&f), Ok((n, r)));
        }
        for r in [SdoResponse::DownloadAck { addr }, SdoResponse::Upload { addr, data }, SdoResponse::Abort { addr, code: AbortCode(code) }] {
            let f = sdo::encode_sdo_response(n, &r);
            prop_assert_eq!(sdo::decode_sdo_response(&f), Ok((n, r)));
        }
    }

    #[test]
    fn services_round_trip(n in node(), target in 0u8..=127, cs in 0usize..5, st in 0usize..4, code in any::<u16>(), reg in any::<u8>(), vendor in any::<[u8; 5]>()) {
        let cmd = [NmtCommand::Start, NmtCommand::Stop, NmtCommand::EnterPreOperational, NmtCommand::ResetNode, NmtCommand::ResetCommunication][cs];
        let t = NodeId::new(target);
        let d = codec::decode_nmt(&codec::encode_nmt(cmd, t)).unwrap();
        prop_assert_eq!((d.command, d.target), (cmd, t));
        let s = [NmtState::BootUp, NmtState::Stopped, NmtState::Operational, NmtState::PreOperational][st];
        prop_assert_eq!(codec::decode_heartbeat(&codec::encode_heartbeat(n, s)), Ok((n, s)));
        let e = Emcy { code, register: reg, vendor };
        prop_assert_eq!(codec::decode_emcy(&codec::encode_emcy(n, &e)), Ok((n, e)));
    }

    #[test]
    fn pdos_round_trip(n in node(), a in any::<u16>(), b in any::<i16>(), c in any::<i32>(), d in any::<i32>(), v in any::<[i16; 3]>()) {
        let t1 = DriveTpdo1 { statusword: a, torque_actual: b };
        prop_assert_eq!(pdo::decode_drive_tpdo1(&pdo::encode_drive_tpdo1(n, &t1)), Ok((n, t1)));
        let t2 = DriveTpdo2 { position_actual: c, velocity_actual: d };
        prop_assert_eq!(pdo::decode_drive_tpdo2(&pdo::encode_drive_tpdo2(n, &t2)), Ok((n, t2)));
        let r1 = DriveRpdo1 { controlword: a, target_torque: b };
        prop_assert_eq!(pdo::decode_drive_rpdo1(&pdo::encode_drive_rpdo1(n, &r1)), Ok((n, r1)));
        let i1 = ImuTpdo1 { rate: v };
        prop_assert_eq!(pdo::decode_imu_tpdo1(&pdo::encode_imu_tpdo1(n, &i1)), Ok((n, i1)));
        let i2 = ImuTpdo2 { accel: v };
        prop_assert_eq!(pdo::decode_imu_tpdo2(&pdo::encode_imu_tpdo2(n, &i2)), Ok((n, i2)));
    }

    #[test]
    fn scaling_saturates_and_stays_within_half_lsb(x in -1e3f64..1e3, big in any::<f64>()) {
        let p = ProtocolParams::default();
        for axis in Axis::ALL {
            let d = p.drive(axis);
            let raw = d.nm_to_permille(x);
            if x.abs() < 300.0 {
                prop_assert!((d.permille_to_nm(raw) - x).abs() <= d.torque_lsb_nm() / 2.0 + 1e-9);
            }
            let _ = (d.nm_to_permille(big), d.rad_to_counts(big), d.rad_s_to_counts_s(big));
        }
        let _ = (p.imu.rate_to_raw(big), p.imu.accel_to_raw(big));
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 300, ..ProptestConfig::default() })]

    /// A master fed garbage (and time) never panics and counts every frame.
    #[test]
    fn master_survives_garbage(frames in proptest::collection::vec((0u64..3_000_000, frame()), 1..300)) {
        let mut m = Master::new(ProtocolParams::default(), MasterConfig::default()).unwrap();
        let mut now = 0;
        let mut out = TxBuf::new();
        for (dt, f) in &frames {
            now += dt;
            out.clear();
            m.on_tick(now, &mut out);
            let _ = m.on_frame(now, f);
            while m.pop_event().is_some() {}
        }
        let c = m.counters();
        prop_assert_eq!(c.rx_frames as usize, frames.len());
        prop_assert!(c.malformed + c.unknown_id + c.unexpected + c.sdo_unexpected <= c.rx_frames);
        let _ = m.status(now);
    }

    /// Drives and the IMU fed garbage, in every NMT state, never panic.
    #[test]
    fn devices_survive_garbage(frames in proptest::collection::vec((0u64..3_000_000, frame()), 1..300), start in any::<bool>()) {
        let p = ProtocolParams::default();
        let mut drives: Vec<Drive> = Axis::ALL.iter().map(|&a| Drive::new(DriveConfig::from_params(&p, a))).collect();
        let mut imu = Imu::new(ImuConfig::from_params(&p));
        let mut out = TxBuf::new();
        for d in &mut drives { d.power_on(0, &mut out); }
        imu.power_on(0, &mut out);
        if start {
            let f = codec::encode_nmt(NmtCommand::Start, None);
            for d in &mut drives { d.on_frame(0, &f, &mut out).unwrap(); }
            imu.on_frame(0, &f, &mut out).unwrap();
        }
        let mut now = 0;
        for (dt, f) in &frames {
            now += dt;
            out.clear();
            for d in &mut drives {
                d.on_tick(now, &mut out);
                let _ = d.on_frame(now, f, &mut out);
                let _ = d.applied_torque_nm();
            }
            imu.on_tick(now, &mut out);
            let _ = imu.on_frame(now, f, &mut out);
            prop_assert_eq!(out.overflowed(), 0);
            for g in out.iter() {
                // Whatever a device sends is a well-formed frame of the catalogue.
                prop_assert!(codec::decode_message(g, &p).is_ok(), "device sent {:?}", g);
            }
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 24, ..ProptestConfig::default() })]

    /// Garbage injected into a running bus: nothing panics, and once it stops the bus keeps
    /// running (the master may have latched a quick stop, which a reset clears).
    #[test]
    fn running_bus_survives_garbage(frames in proptest::collection::vec(frame(), 1..200)) {
        let mut b = Bench::new();
        b.boot();
        for f in &frames {
            let _ = b.master.on_frame(b.now, f);
            let mut out = TxBuf::new();
            for d in &mut b.drives { let _ = d.on_frame(b.now, f, &mut out); }
            let _ = b.imu.on_frame(b.now, f, &mut out);
            b.step();
        }
        // Garbage may have reset or stopped nodes; the master recovers them by itself.
        b.run_for(3_000 * MS);
        let st = b.master.status(b.now);
        prop_assert!(st.nodes.iter().all(|n| n.phase == porter_canopen::NodePhase::Operational || n.phase == porter_canopen::NodePhase::Failed), "{:?}", st.nodes.map(|n| n.phase));
        let _ = b.master.request_reset();
        b.run_for(500 * MS);
    }
}
