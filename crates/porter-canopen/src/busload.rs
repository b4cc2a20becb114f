//! Bus load of the cyclic catalogue, computed from frame lengths.
//!
//! A classic CAN data frame with an 11-bit id and `n` data bytes is, from start of frame to
//! end of frame plus the 3-bit intermission, SOF 1 + id 11 + RTR 1 + IDE 1 + r0 1 + DLC 4 +
//! data 8n + CRC 15 + CRC delimiter 1 + ACK 2 + EOF 7 + IFS 3 = 47 + 8n bits. Bit stuffing
//! applies from SOF to the end of the CRC (34 + 8n bits); in the worst case a stuff bit follows
//! every 4 bits after the first 5, i.e. ⌊(34 + 8n − 1) / 4⌋ extra bits.
//!
//! Sporadic traffic (SDO at boot, EMCY, NMT) is not part of the steady-state load.

use crate::frame::{cob, cob_id};
use crate::pdo;
use crate::scaling::ProtocolParams;

/// Nominal length of a frame in bits, intermission included.
pub const fn frame_bits_nominal(dlc: u8) -> u32 {
    47 + 8 * dlc as u32
}

/// Worst-case stuff bits of a frame.
pub const fn stuff_bits_worst(dlc: u8) -> u32 {
    (34 + 8 * dlc as u32 - 1) / 4
}

/// Worst-case length of a frame in bits (nominal + worst-case stuffing).
pub const fn frame_bits_worst(dlc: u8) -> u32 {
    frame_bits_nominal(dlc) + stuff_bits_worst(dlc)
}

/// One periodic frame of the catalogue.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CatalogueEntry {
    pub what: &'static str,
    pub cob_id: u16,
    pub dlc: u8,
    pub rate_hz: f64,
    /// Sent once per SYNC cycle (part of the cycle's frame budget).
    pub per_sync: bool,
}

/// The steady-state traffic of the bus: per SYNC cycle SYNC, each drive's TPDO1 + TPDO2 +
/// RPDO1, the IMU's TPDO1 + TPDO2; plus every heartbeat at its producer rate.
pub fn cyclic_catalogue(p: &ProtocolParams) -> Vec<CatalogueEntry> {
    let sync = p.sync_rate_hz();
    let cyc = |what, cob_id, dlc| CatalogueEntry {
        what,
        cob_id,
        dlc,
        rate_hz: sync,
        per_sync: true,
    };
    let mut v = vec![cyc("SYNC", cob::SYNC, 0)];
    for d in &p.drives {
        v.push(cyc(
            "drive TPDO1",
            cob_id(cob::TPDO1, d.node),
            pdo::DRIVE_TPDO1_DLC,
        ));
        v.push(cyc(
            "drive TPDO2",
            cob_id(cob::TPDO2, d.node),
            pdo::DRIVE_TPDO2_DLC,
        ));
        v.push(cyc(
            "drive RPDO1",
            cob_id(cob::RPDO1, d.node),
            pdo::DRIVE_RPDO1_DLC,
        ));
    }
    v.push(cyc(
        "IMU TPDO1",
        cob_id(cob::TPDO1, p.imu.node),
        pdo::IMU_TPDO1_DLC,
    ));
    v.push(cyc(
        "IMU TPDO2",
        cob_id(cob::TPDO2, p.imu.node),
        pdo::IMU_TPDO2_DLC,
    ));
    let hb = |what, node, period_ms: u16| CatalogueEntry {
        what,
        cob_id: cob_id(cob::HEARTBEAT, node),
        dlc: 1,
        rate_hz: 1000.0 / f64::from(period_ms.max(1)),
        per_sync: false,
    };
    v.push(hb("master heartbeat", p.master_node, p.master_heartbeat_ms));
    for d in &p.drives {
        v.push(hb("drive heartbeat", d.node, p.node_heartbeat_ms));
    }
    v.push(hb("IMU heartbeat", p.imu.node, p.node_heartbeat_ms));
    v
}

/// Load figures of a catalogue at a bit rate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BusLoad {
    /// Bits of the frames sent once per SYNC cycle.
    pub cycle_bits_nominal: u32,
    pub cycle_bits_worst: u32,
    /// All periodic traffic, bit/s.
    pub bits_per_s_nominal: f64,
    pub bits_per_s_worst: f64,
    /// Load in percent of the bit rate.
    pub percent_nominal: f64,
    pub percent_worst: f64,
}

pub fn bus_load(entries: &[CatalogueEntry], bitrate: u32) -> BusLoad {
    let mut l = BusLoad {
        cycle_bits_nominal: 0,
        cycle_bits_worst: 0,
        bits_per_s_nominal: 0.0,
        bits_per_s_worst: 0.0,
        percent_nominal: 0.0,
        percent_worst: 0.0,
    };
    for e in entries {
        let (n, w) = (frame_bits_nominal(e.dlc), frame_bits_worst(e.dlc));
        if e.per_sync {
            l.cycle_bits_nominal += n;
            l.cycle_bits_worst += w;
        }
        l.bits_per_s_nominal += f64::from(n) * e.rate_hz;
        l.bits_per_s_worst += f64::from(w) * e.rate_hz;
    }
    let rate = f64::from(bitrate.max(1));
    l.percent_nominal = 100.0 * l.bits_per_s_nominal / rate;
    l.percent_worst = 100.0 * l.bits_per_s_worst / rate;
    l
}

/// The bus load of the protocol as configured.
pub fn protocol_bus_load(p: &ProtocolParams) -> BusLoad {
    bus_load(&cyclic_catalogue(p), p.bitrate)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-9 * b.abs().max(1.0)
    }

    #[test]
    fn frame_lengths_by_hand() {
        // (dlc, nominal, worst): 47 + 8n, + ⌊(33 + 8n)/4⌋
        for (dlc, n, w) in [
            (0, 47, 55),
            (1, 55, 65),
            (2, 63, 75),
            (4, 79, 95),
            (6, 95, 115),
            (8, 111, 135),
        ] {
            assert_eq!(frame_bits_nominal(dlc), n, "dlc {dlc}");
            assert_eq!(frame_bits_worst(dlc), w, "dlc {dlc}");
        }
    }

    #[test]
    fn default_bus_load_at_500_hz() {
        let p = ProtocolParams::default();
        let l = protocol_bus_load(&p);
        // SYNC 47 + 3 × (79 + 111 + 79) + 2 × 95 = 1044; worst 55 + 3 × (95 + 135 + 95) + 2 × 115 = 1260.
        assert_eq!(l.cycle_bits_nominal, 1044);
        assert_eq!(l.cycle_bits_worst, 1260);
        // Heartbeats: master 50 Hz + 4 nodes × 20 Hz = 130 frames/s × 55 (65) bits.
        assert!(close(l.bits_per_s_nominal, 1044.0 * 500.0 + 130.0 * 55.0));
        assert!(close(l.bits_per_s_worst, 1260.0 * 500.0 + 130.0 * 65.0));
        assert!(close(l.percent_nominal, 52.915), "{}", l.percent_nominal);
        assert!(close(l.percent_worst, 63.845), "{}", l.percent_worst);
        assert!(l.percent_nominal < 60.0);
        // One cycle fits in the SYNC period even with worst-case stuffing: 1260 µs < 2000 µs.
        assert!(
            f64::from(l.cycle_bits_worst) / f64::from(p.bitrate)
                < 1e-6 * f64::from(p.sync_period_us)
        );
    }

    #[test]
    fn load_scales_with_rate() {
        // 1 kHz: 104.4 % + heartbeats, does not fit.
        let mut p = ProtocolParams {
            sync_period_us: 1000,
            ..Default::default()
        };
        let l = protocol_bus_load(&p);
        assert!(close(l.percent_nominal, 104.4 + 0.715));
        p.sync_period_us = 4000; // 250 Hz
        let l = protocol_bus_load(&p);
        assert!(close(l.percent_nominal, 26.1 + 0.715));
    }
}
