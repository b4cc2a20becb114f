//! Protocol parameters (node ids, scaling, protocol timing) and SI ↔ raw conversions.
//!
//! Rounding: every SI → raw conversion rounds to the nearest integer, halves away from zero
//! (`f64::round`), then saturates at the integer type's range (Rust's float → int `as`), so a
//! command can never wrap around; NaN maps to 0. Raw → SI is exact multiplication.

use core::f64::consts::TAU;

use crate::frame::NodeId;

/// The three drives, in the order the arrays of this crate use.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Axis {
    WheelLeft = 0,
    WheelRight = 1,
    Posture = 2,
}

impl Axis {
    pub const ALL: [Axis; 3] = [Axis::WheelLeft, Axis::WheelRight, Axis::Posture];

    pub const fn index(self) -> usize {
        self as usize
    }

    /// Short name used in the DBC and in logs.
    pub const fn name(self) -> &'static str {
        match self {
            Axis::WheelLeft => "WheelL",
            Axis::WheelRight => "WheelR",
            Axis::Posture => "Posture",
        }
    }
}

/// What a node id is on this bus (a drive of an axis, the IMU, or canio itself). The topics
/// index their four nodes by `porter_topics::NodeRole` instead, in the master's slot order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum NodeKind {
    Drive(Axis),
    Imu,
    /// canio itself (heartbeat producer only).
    Master,
}

/// Per-drive protocol parameters.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DriveParams {
    pub node: NodeId,
    /// Motor rated torque 0x6076 in mN·m, as CiA 402 stores it: 1000 ‰ of every torque object.
    pub rated_torque_mnm: u32,
    /// Encoder counts per revolution of the output (wheel / posture joint).
    pub counts_per_rev: u32,
}

/// IMU protocol parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImuParams {
    pub node: NodeId,
    /// Angular rate LSB (rad/s per count).
    pub rate_lsb_rad_s: f64,
    /// Acceleration LSB (m/s² per count).
    pub accel_lsb_m_s2: f64,
}

/// Everything both ends of the bus must agree on. `Default` is the documented default bus.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ProtocolParams {
    /// canio's own node id (its heartbeat is 0x700 + this).
    pub master_node: NodeId,
    /// Indexed by [`Axis::index`].
    pub drives: [DriveParams; 3],
    pub imu: ImuParams,
    /// Bus bit rate in bit/s (1 Mbit/s classic CAN).
    pub bitrate: u32,
    /// SYNC period = control period, µs (2000 µs = 500 Hz).
    pub sync_period_us: u32,
    /// canio's heartbeat producer time, ms.
    pub master_heartbeat_ms: u16,
    /// Heartbeat producer time written to every node (0x1017), ms.
    pub node_heartbeat_ms: u16,
    /// Consumer time of the master's heartbeat written to each drive (0x1016:01), ms.
    pub drive_heartbeat_consumer_ms: u16,
    /// RPDO1 deadline written to each drive (0x1400:05), ms.
    pub drive_rpdo_timeout_ms: u16,
}

impl Default for ProtocolParams {
    fn default() -> Self {
        let drive = |node, rated_torque_mnm| DriveParams {
            node: NodeId::must(node),
            rated_torque_mnm,
            counts_per_rev: 65_536,
        };
        Self {
            master_node: NodeId::must(127),
            // Wheels 10 N·m; posture actuator 20 N·m so the paper's ±12.06 N·m bound fits.
            drives: [drive(1, 10_000), drive(2, 10_000), drive(3, 20_000)],
            imu: ImuParams {
                node: NodeId::must(4),
                rate_lsb_rad_s: 0.001,
                accel_lsb_m_s2: 0.002,
            },
            bitrate: 1_000_000,
            sync_period_us: 2_000,
            master_heartbeat_ms: 20,
            node_heartbeat_ms: 50,
            drive_heartbeat_consumer_ms: 50,
            drive_rpdo_timeout_ms: 20,
        }
    }
}

/// A parameter set that the protocol cannot run with.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum ParamsError {
    #[error("node id {node} is used by both {first} and {second}")]
    DuplicateNode {
        node: NodeId,
        first: &'static str,
        second: &'static str,
    },
    #[error("{field} must be greater than zero")]
    Zero { field: &'static str },
    #[error("{field} = {value} must be finite and greater than zero")]
    BadLsb { field: &'static str, value: f64 },
    #[error(
        "drive heartbeat consumer time {consumer_ms} ms must exceed the master heartbeat producer time {producer_ms} ms"
    )]
    ConsumerTooShort { consumer_ms: u16, producer_ms: u16 },
    #[error(
        "drive RPDO timeout {timeout_ms} ms must cover at least two SYNC periods of {sync_period_us} µs"
    )]
    RpdoTimeoutTooShort {
        timeout_ms: u16,
        sync_period_us: u32,
    },
    #[error("SYNC period {sync_period_us} µs is outside 100..=1000000 µs")]
    SyncPeriod { sync_period_us: u32 },
}

impl ProtocolParams {
    /// Checks the invariants the state machines rely on.
    pub fn validate(&self) -> Result<(), ParamsError> {
        let names = [
            "master",
            "wheel left drive",
            "wheel right drive",
            "posture drive",
            "IMU",
        ];
        let ids = [
            self.master_node,
            self.drives[0].node,
            self.drives[1].node,
            self.drives[2].node,
            self.imu.node,
        ];
        for i in 0..ids.len() {
            for j in i + 1..ids.len() {
                if ids[i] == ids[j] {
                    return Err(ParamsError::DuplicateNode {
                        node: ids[i],
                        first: names[i],
                        second: names[j],
                    });
                }
            }
        }
        const RATED: [&str; 3] = [
            "drives[wheel left].rated_torque_mnm",
            "drives[wheel right].rated_torque_mnm",
            "drives[posture].rated_torque_mnm",
        ];
        const COUNTS: [&str; 3] = [
            "drives[wheel left].counts_per_rev",
            "drives[wheel right].counts_per_rev",
            "drives[posture].counts_per_rev",
        ];
        for (i, d) in self.drives.iter().enumerate() {
            if d.rated_torque_mnm == 0 {
                return Err(ParamsError::Zero { field: RATED[i] });
            }
            if d.counts_per_rev == 0 {
                return Err(ParamsError::Zero { field: COUNTS[i] });
            }
        }
        for (v, field) in [
            (self.imu.rate_lsb_rad_s, "imu.rate_lsb_rad_s"),
            (self.imu.accel_lsb_m_s2, "imu.accel_lsb_m_s2"),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(ParamsError::BadLsb { field, value: v });
            }
        }
        if self.bitrate == 0 {
            return Err(ParamsError::Zero { field: "bitrate" });
        }
        if !(100..=1_000_000).contains(&self.sync_period_us) {
            return Err(ParamsError::SyncPeriod {
                sync_period_us: self.sync_period_us,
            });
        }
        for (v, field) in [
            (self.master_heartbeat_ms, "master_heartbeat_ms"),
            (self.node_heartbeat_ms, "node_heartbeat_ms"),
            (
                self.drive_heartbeat_consumer_ms,
                "drive_heartbeat_consumer_ms",
            ),
            (self.drive_rpdo_timeout_ms, "drive_rpdo_timeout_ms"),
        ] {
            if v == 0 {
                // Zero disables the service in CANopen; the safety design needs all of them.
                return Err(ParamsError::Zero { field });
            }
        }
        if self.drive_heartbeat_consumer_ms <= self.master_heartbeat_ms {
            return Err(ParamsError::ConsumerTooShort {
                consumer_ms: self.drive_heartbeat_consumer_ms,
                producer_ms: self.master_heartbeat_ms,
            });
        }
        if u32::from(self.drive_rpdo_timeout_ms) * 1000 < 2 * self.sync_period_us {
            return Err(ParamsError::RpdoTimeoutTooShort {
                timeout_ms: self.drive_rpdo_timeout_ms,
                sync_period_us: self.sync_period_us,
            });
        }
        Ok(())
    }

    pub fn drive(&self, axis: Axis) -> &DriveParams {
        &self.drives[axis.index()]
    }

    /// What a node id is ([`NodeKind`]), `None` for a node not on this bus.
    pub fn kind_of(&self, node: NodeId) -> Option<NodeKind> {
        if node == self.master_node {
            return Some(NodeKind::Master);
        }
        if node == self.imu.node {
            return Some(NodeKind::Imu);
        }
        Axis::ALL
            .into_iter()
            .find(|a| self.drives[a.index()].node == node)
            .map(NodeKind::Drive)
    }

    /// SYNC rate in Hz.
    pub fn sync_rate_hz(&self) -> f64 {
        1e6 / f64::from(self.sync_period_us)
    }

    pub const fn sync_period_ns(&self) -> u64 {
        self.sync_period_us as u64 * 1000
    }
}

/// Rounds half away from zero and saturates; NaN → 0.
pub fn round_sat_i16(x: f64) -> i16 {
    x.round() as i16
}

/// Rounds half away from zero and saturates; NaN → 0.
pub fn round_sat_i32(x: f64) -> i32 {
    x.round() as i32
}

impl DriveParams {
    /// N·m per ‰ of rated torque (0.01 N·m for a 10 N·m drive).
    pub fn torque_lsb_nm(&self) -> f64 {
        f64::from(self.rated_torque_mnm) / 1e6
    }

    /// Torque in N·m → 0x6071/0x6077 raw (‰ of rated torque), rounded, saturated.
    pub fn nm_to_permille(&self, nm: f64) -> i16 {
        round_sat_i16(nm * 1e6 / f64::from(self.rated_torque_mnm))
    }

    pub fn permille_to_nm(&self, raw: i16) -> f64 {
        f64::from(raw) * self.torque_lsb_nm()
    }

    /// Radians per encoder count.
    pub fn rad_per_count(&self) -> f64 {
        TAU / f64::from(self.counts_per_rev)
    }

    /// Position rad → 0x6064 counts, rounded, saturated (a real drive's counter would wrap;
    /// ±32768 revolutions are far beyond any run of this robot).
    pub fn rad_to_counts(&self, rad: f64) -> i32 {
        round_sat_i32(rad / self.rad_per_count())
    }

    pub fn counts_to_rad(&self, counts: i32) -> f64 {
        f64::from(counts) * self.rad_per_count()
    }

    /// Velocity rad/s → 0x606C counts/s, rounded, saturated.
    pub fn rad_s_to_counts_s(&self, rad_s: f64) -> i32 {
        round_sat_i32(rad_s / self.rad_per_count())
    }

    pub fn counts_s_to_rad_s(&self, counts_s: i32) -> f64 {
        f64::from(counts_s) * self.rad_per_count()
    }
}

impl ImuParams {
    pub fn rate_to_raw(&self, rad_s: f64) -> i16 {
        round_sat_i16(rad_s / self.rate_lsb_rad_s)
    }
    pub fn raw_to_rate(&self, raw: i16) -> f64 {
        f64::from(raw) * self.rate_lsb_rad_s
    }
    pub fn accel_to_raw(&self, m_s2: f64) -> i16 {
        round_sat_i16(m_s2 / self.accel_lsb_m_s2)
    }
    pub fn raw_to_accel(&self, raw: i16) -> f64 {
        f64::from(raw) * self.accel_lsb_m_s2
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_valid() {
        let p = ProtocolParams::default();
        assert_eq!(p.validate(), Ok(()));
        assert_eq!(p.sync_rate_hz(), 500.0);
        assert_eq!(
            p.kind_of(NodeId::must(3)),
            Some(NodeKind::Drive(Axis::Posture))
        );
        assert_eq!(p.kind_of(NodeId::must(4)), Some(NodeKind::Imu));
        assert_eq!(p.kind_of(NodeId::must(127)), Some(NodeKind::Master));
        assert_eq!(p.kind_of(NodeId::must(5)), None);
        // The paper's τ bound fits the posture drive's range.
        assert!(p.drive(Axis::Posture).rated_torque_mnm as f64 / 1000.0 >= 12.06);
    }

    #[test]
    fn validation_catches_mistakes() {
        let mut p = ProtocolParams::default();
        p.imu.node = NodeId::must(2);
        assert!(matches!(
            p.validate(),
            Err(ParamsError::DuplicateNode {
                first: "wheel right drive",
                second: "IMU",
                ..
            })
        ));
        let mut p = ProtocolParams::default();
        p.drives[2].rated_torque_mnm = 0;
        assert_eq!(
            p.validate(),
            Err(ParamsError::Zero {
                field: "drives[posture].rated_torque_mnm"
            })
        );
        let p = ProtocolParams {
            drive_heartbeat_consumer_ms: 20,
            ..Default::default()
        };
        assert!(matches!(
            p.validate(),
            Err(ParamsError::ConsumerTooShort { .. })
        ));
        let p = ProtocolParams {
            drive_rpdo_timeout_ms: 3,
            ..Default::default()
        };
        assert!(matches!(
            p.validate(),
            Err(ParamsError::RpdoTimeoutTooShort { .. })
        ));
        let mut p = ProtocolParams::default();
        p.imu.rate_lsb_rad_s = f64::NAN;
        assert!(matches!(p.validate(), Err(ParamsError::BadLsb { .. })));
    }

    #[test]
    fn torque_scaling() {
        let p = ProtocolParams::default();
        let w = p.drive(Axis::WheelLeft);
        assert_eq!(w.torque_lsb_nm(), 0.01);
        assert_eq!(w.nm_to_permille(1.0), 100);
        assert_eq!(w.nm_to_permille(10.0), 1000);
        assert_eq!(w.nm_to_permille(-0.005), -1); // half away from zero
        assert_eq!(w.nm_to_permille(0.004_9), 0);
        assert_eq!(w.nm_to_permille(1e9), i16::MAX);
        assert_eq!(w.nm_to_permille(-1e9), i16::MIN);
        assert_eq!(w.nm_to_permille(f64::NAN), 0);
        assert_eq!(w.permille_to_nm(-250), -2.5);
        let q = p.drive(Axis::Posture);
        assert_eq!(q.nm_to_permille(12.06), 603);
        assert!((q.permille_to_nm(603) - 12.06).abs() < 1e-12);
    }

    #[test]
    fn position_scaling() {
        let w = ProtocolParams::default().drives[0];
        assert_eq!(w.rad_to_counts(TAU), 65_536);
        assert_eq!(w.rad_to_counts(-TAU / 4.0), -16_384);
        assert_eq!(w.rad_s_to_counts_s(TAU * 10.0), 655_360);
        assert_eq!(w.counts_to_rad(32_768), core::f64::consts::PI);
        assert_eq!(w.rad_to_counts(f64::INFINITY), i32::MAX);
        assert!(
            (w.counts_s_to_rad_s(w.rad_s_to_counts_s(3.3)) - 3.3).abs() <= w.rad_per_count() / 2.0
        );
    }

    #[test]
    fn imu_scaling() {
        let i = ProtocolParams::default().imu;
        assert_eq!(i.rate_to_raw(1.766), 1766);
        assert_eq!(i.accel_to_raw(9.81), 4905);
        assert_eq!(i.accel_to_raw(100.0), i16::MAX);
        assert!((i.raw_to_accel(4905) - 9.81).abs() < 1e-12);
        assert!((i.raw_to_rate(-1766) + 1.766).abs() < 1e-12);
    }
}
