//! An emulated IMU: a CiA 301 node (no device profile) that answers every SYNC with angular
//! rate and acceleration, for the simulator.
//!
//! Objects: 0x1000/0x1001/0x1017/0x1018/0x1029, the identity strings 0x1008/0x1009/0x100A
//! (segmented upload), the TPDO parameters (0x1800/0x1801,
//! 0x1A00/0x1A01: remappable per CiA 301 with the measurements, [`crate::mapping`], unless
//! locked), and the measurements 0x2100:01..03 (rate) and 0x2101:01..03 (acceleration),
//! read-only. It has no heartbeat consumer: it drives nothing, so it needs no safe stop.

use crate::codec::{DecodeError, decode_nmt, decode_sync};
use crate::device::{
    AppObjects, DeviceCore, DeviceCounters, DeviceNmt, DeviceStrings, PdoLayout, TpdoFault,
};
use crate::frame::{CanFrame, CobKind, FrameBuf, NodeId, classify};
use crate::mapping::Direction;
use crate::od::{self, ObjAddr};
use crate::scaling::{ImuParams, ProtocolParams};
use crate::sdo::{AbortCode, SdoData, decode_sdo_request, encode_sdo_response};

/// Static properties of the emulated IMU.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImuConfig {
    pub params: ImuParams,
    pub device_type: u32,
    /// 0x1008.
    pub device_name: &'static str,
    /// 0x1017 after reset.
    pub default_heartbeat_ms: u16,
    /// The mapping cannot be changed (see [`crate::drive::DriveConfig::locked_mapping`]).
    pub locked_mapping: bool,
}

impl ImuConfig {
    pub fn from_params(p: &ProtocolParams) -> Self {
        Self {
            params: p.imu,
            device_type: od::DEVICE_TYPE_IMU,
            device_name: od::IMU_DEVICE_NAME,
            default_heartbeat_ms: 0,
            locked_mapping: false,
        }
    }
}

/// One measurement in SI units, body frame.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ImuMeasurement {
    pub rate_rad_s: [f64; 3],
    pub accel_m_s2: [f64; 3],
}

#[derive(Debug, Clone)]
struct ImuApp {
    params: ImuParams,
    meas: ImuMeasurement,
}

impl ImuApp {
    fn raw(&self) -> ([i16; 3], [i16; 3]) {
        (
            self.meas.rate_rad_s.map(|v| self.params.rate_to_raw(v)),
            self.meas.accel_m_s2.map(|v| self.params.accel_to_raw(v)),
        )
    }
}

/// The objects a master may map into the IMU's TPDOs: the measurements, 16 bits each.
fn imu_object_bits(a: ObjAddr, dir: Direction) -> Option<u8> {
    match (a.index, a.sub, dir) {
        (od::IMU_ANGULAR_RATE | od::IMU_ACCELERATION, 1..=3, Direction::Transmit) => Some(16),
        _ => None,
    }
}

impl AppObjects for ImuApp {
    fn read(&self, a: ObjAddr) -> Result<SdoData, AbortCode> {
        let (rate, accel) = self.raw();
        let v = match a.index {
            od::IMU_ANGULAR_RATE => rate,
            od::IMU_ACCELERATION => accel,
            _ => return Err(AbortCode::NO_OBJECT),
        };
        match a.sub {
            0 => Ok(SdoData::u8(3)),
            s @ 1..=3 => Ok(SdoData::i16(v[usize::from(s) - 1])),
            _ => Err(AbortCode::NO_SUBINDEX),
        }
    }

    fn write(&mut self, a: ObjAddr, _data: SdoData, _now_ns: u64) -> Result<(), AbortCode> {
        self.read(a).and(Err(AbortCode::READ_ONLY))
    }
}

/// The emulated IMU.
#[derive(Debug, Clone)]
pub struct Imu {
    core: DeviceCore,
    app: ImuApp,
}

impl Imu {
    pub fn new(cfg: ImuConfig) -> Self {
        let layout = PdoLayout {
            tpdo_maps: [&od::IMU_TPDO1_MAP, &od::IMU_TPDO2_MAP],
            rpdo1_map: None,
            object_bits: imu_object_bits,
            locked: cfg.locked_mapping,
        };
        Self {
            core: DeviceCore::new(
                cfg.params.node,
                cfg.device_type,
                DeviceStrings::emulated(cfg.device_name),
                cfg.default_heartbeat_ms,
                layout,
            ),
            app: ImuApp {
                params: cfg.params,
                meas: ImuMeasurement::default(),
            },
        }
    }

    pub fn node(&self) -> NodeId {
        self.core.id
    }

    pub fn power_on<const N: usize>(&mut self, now_ns: u64, out: &mut FrameBuf<N>) {
        self.core.errors = Default::default();
        self.core.reset_communication(now_ns, out);
    }

    pub fn power_off(&mut self) {
        self.core.power_off();
    }

    /// The measurement the next TPDOs carry.
    pub fn set_measurement(&mut self, m: ImuMeasurement) {
        self.app.meas = m;
    }

    pub fn nmt(&self) -> DeviceNmt {
        self.core.nmt
    }

    pub fn counters(&self) -> DeviceCounters {
        self.core.counters
    }

    pub fn set_heartbeat_muted(&mut self, muted: bool) {
        self.core.heartbeat_muted = muted;
    }

    pub fn set_tpdo_fault(&mut self, fault: TpdoFault) {
        self.core.tpdo_fault = fault;
    }

    pub fn send_emcy<const N: usize>(&mut self, code: u16, vendor: [u8; 5], out: &mut FrameBuf<N>) {
        self.core.emcy(code, vendor, out);
    }

    /// Handles one received frame (see [`crate::drive::Drive::on_frame`]).
    pub fn on_frame<const N: usize>(
        &mut self,
        now_ns: u64,
        f: &CanFrame,
        out: &mut FrameBuf<N>,
    ) -> Result<(), DecodeError> {
        if !self.core.is_on() {
            return Ok(());
        }
        let me = self.core.id;
        let r = match classify(f.id()) {
            CobKind::Nmt => decode_nmt(f).map(|nmt| {
                if nmt.addresses(me) {
                    self.core.on_nmt(nmt.command, now_ns, out);
                }
            }),
            CobKind::Sync => decode_sync(f).map(|()| {
                if self.core.nmt == DeviceNmt::Operational {
                    let frames = self.core.tpdo_frames(|a| self.app.read(a).ok());
                    self.core.send_tpdos(now_ns, frames.as_slice(), out);
                }
            }),
            CobKind::SdoRx(node) if node == me => {
                if !matches!(
                    self.core.nmt,
                    DeviceNmt::PreOperational | DeviceNmt::Operational
                ) {
                    self.core.count_ignored();
                    return Ok(());
                }
                decode_sdo_request(f).map(|(_, req)| {
                    if let Some(resp) = self.core.serve_sdo(&mut self.app, req, now_ns) {
                        out.push(encode_sdo_response(me, &resp));
                    }
                })
            }
            _ => Ok(()),
        };
        if let Err(e) = &r {
            self.core.count_malformed();
            self.core.abort_malformed_sdo(e, f, out);
        }
        r
    }

    /// Advances time: heartbeat producer, delayed TPDOs, the SDO server's timeout.
    pub fn on_tick<const N: usize>(&mut self, now_ns: u64, out: &mut FrameBuf<N>) {
        if self.core.is_on() {
            self.core.tick_pending(now_ns, out);
            self.core.tick_heartbeat(now_ns, out);
            self.core.tick_sdo(now_ns, out);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::codec::{NmtCommand, encode_nmt, encode_sync};
    use crate::frame::TxBuf;
    use crate::sdo::{SdoRequest, encode_sdo_request};

    #[test]
    fn imu_answers_sync_with_scaled_values() {
        let p = ProtocolParams::default();
        let mut imu = Imu::new(ImuConfig::from_params(&p));
        let mut out = TxBuf::new();
        imu.power_on(0, &mut out);
        assert_eq!(out.as_slice()[0].id(), 0x704);
        imu.set_measurement(ImuMeasurement {
            rate_rad_s: [0.0, 0.5, -1.766],
            accel_m_s2: [0.0, 2.944, 9.81],
        });
        let req = SdoRequest::Download {
            addr: ObjAddr::new(od::PRODUCER_HEARTBEAT_TIME, 0),
            data: SdoData::u16(50),
        };
        imu.on_frame(0, &encode_sdo_request(imu.node(), &req), &mut out)
            .unwrap();
        imu.on_frame(0, &encode_nmt(NmtCommand::Start, None), &mut out)
            .unwrap();
        out.clear();
        imu.on_frame(1, &encode_sync(), &mut out).unwrap();
        let f = out.as_slice();
        assert_eq!(f[0].id(), 0x184);
        assert_eq!(f[0].data(), &[0, 0, 0xF4, 0x01, 0x1A, 0xF9]); // 0, 500, -1766
        assert_eq!(f[1].id(), 0x284);
        assert_eq!(f[1].data(), &[0, 0, 0xC0, 0x05, 0x29, 0x13]); // 0, 1472, 4905
        out.clear();
        imu.on_tick(50_000_000, &mut out);
        assert_eq!(out.as_slice()[0].id(), 0x704);
        assert_eq!(out.as_slice()[0].data(), &[0x05]);
        let req = SdoRequest::Download {
            addr: ObjAddr::new(od::IMU_ANGULAR_RATE, 1),
            data: SdoData::i16(0),
        };
        out.clear();
        imu.on_frame(0, &encode_sdo_request(imu.node(), &req), &mut out)
            .unwrap();
        assert_eq!(out.as_slice()[0].data()[0], 0x80);
    }
}
