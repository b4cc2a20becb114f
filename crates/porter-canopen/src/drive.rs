//! An emulated CiA 402 drive (CiA 301 node + power drive state machine, cyclic synchronous
//! torque only), for the simulator. Pure: frames and time in, frames and the applied torque
//! out; the plant (physics) lives in the caller and feeds back the actual values.
//!
//! It behaves as the real drive the master is written for would:
//! - boot-up on power-on, NMT pre-operational / operational / stopped, PDOs only when
//!   operational;
//! - synchronous RPDO: a controlword / target torque received between SYNCs takes effect at
//!   the next SYNC, and the TPDOs sent on that SYNC already show its effect;
//! - heartbeat consumer of the master (0x1016) and RPDO deadline (0x1400:05): on expiry an EMCY
//!   (0x8130 / 0x8250) and the abort-connection reaction 0x6007 (quick stop once the master has
//!   configured it; a fresh drive faults);
//! - quick stop brakes (velocity damping 0x2000, limited) and stays in Quick stop active when
//!   0x605A is 5..8; a fault needs a rising edge of controlword bit 7 and a gone cause to reset;
//! - every torque it applies is limited to max torque 0x6072, and in Operation enabled the
//!   applied torque follows the target at most as fast as torque slope 0x6087 allows, advanced
//!   by the plant's steps ([`Drive::step_torque`]); interpolation time period 0x60C2 is kept
//!   (the emulator applies each target at its SYNC, whatever the period);
//! - its identity strings 0x1008 / 0x1009 / 0x100A are served by segmented upload.

use crate::cia402::{self, Command, State, cw, sw};
use crate::codec::{DecodeError, FrameKind, NmtCommand, decode_heartbeat, decode_nmt, decode_sync};
use crate::device::{
    ActiveErrors, AppObjects, DeviceCore, DeviceCounters, DeviceNmt, DeviceStrings, NmtEffect,
    PdoLayout, TpdoFault, len_is,
};
use crate::frame::{CanFrame, CobKind, FrameBuf, NodeId, classify};
use crate::mapping::Direction;
use crate::od::{self, ObjAddr, emcy_code};
use crate::scaling::{Axis, DriveParams, ProtocolParams};
use crate::sdo::{AbortCode, SdoData, SdoResponse, decode_sdo_request, encode_sdo_response};

/// Static properties of an emulated drive.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DriveConfig {
    pub node: NodeId,
    /// 0x6076, mN·m.
    pub rated_torque_mnm: u32,
    /// 0x608F:01 with 0x608F:02 = 1: counts per output revolution.
    pub counts_per_rev: u32,
    /// 0x1000.
    pub device_type: u32,
    /// 0x1008 (the hardware and software versions are the emulator's).
    pub device_name: &'static str,
    /// 0x1017 after reset (0 = no heartbeat until the master configures one, as most drives).
    pub default_heartbeat_ms: u16,
    /// Quick stop braking: torque = −damping · velocity … (0x2000 at power-on, in mN·m per
    /// rad/s, rounded)
    pub quick_stop_damping_nm_per_rad_s: f64,
    /// … limited to ± this.
    pub quick_stop_max_torque_nm: f64,
    /// Below this speed quick stop applies no torque (standstill).
    pub standstill_rad_s: f64,
    /// The PDO mapping at power-on and after reset communication.
    pub power_on_mapping: PowerOnMapping,
    /// The mapping cannot be changed (a drive configured once and locked): a master must find
    /// it as it is (`can.configure = "verify"`).
    pub locked_mapping: bool,
}

/// A drive's PDO mapping at power-on (its factory setting).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PowerOnMapping {
    pub tpdo1: &'static [u32],
    pub tpdo2: &'static [u32],
    pub rpdo1: &'static [u32],
}

impl PowerOnMapping {
    /// porter's layout (docs/can-protocol.md, "PDO mapping").
    pub const PORTER: Self = Self {
        tpdo1: &od::DRIVE_TPDO1_MAP,
        tpdo2: &od::DRIVE_TPDO2_MAP,
        rpdo1: &od::DRIVE_RPDO1_MAP,
    };
    /// Another vendor's factory mapping, as a drive comes out of its box: TPDO1 only the
    /// statusword and the mode display, TPDO2 position and torque, RPDO1 only the controlword.
    /// canio must write porter's layout before it can run such a drive.
    pub const VENDOR: Self = Self {
        tpdo1: &[
            od::map_entry(od::STATUSWORD, 0, 16),
            od::map_entry(od::MODES_OF_OPERATION_DISPLAY, 0, 8),
        ],
        tpdo2: &[
            od::map_entry(od::POSITION_ACTUAL, 0, 32),
            od::map_entry(od::TORQUE_ACTUAL, 0, 16),
        ],
        rpdo1: &[od::map_entry(od::CONTROLWORD, 0, 16)],
    };
}

impl DriveConfig {
    /// The drive the default bus expects on `axis`.
    pub fn from_params(p: &ProtocolParams, axis: Axis) -> Self {
        let d = p.drive(axis);
        Self {
            node: d.node,
            rated_torque_mnm: d.rated_torque_mnm,
            counts_per_rev: d.counts_per_rev,
            device_type: od::DEVICE_TYPE_SERVO_DRIVE,
            device_name: od::DRIVE_DEVICE_NAME,
            default_heartbeat_ms: 0,
            quick_stop_damping_nm_per_rad_s: 1.0,
            quick_stop_max_torque_nm: 0.3 * f64::from(d.rated_torque_mnm) / 1000.0,
            standstill_rad_s: 0.05,
            power_on_mapping: PowerOnMapping::PORTER,
            locked_mapping: false,
        }
    }
}

/// What the plant measured, fed back each cycle.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ActualValues {
    pub position_rad: f64,
    pub velocity_rad_s: f64,
    pub torque_nm: f64,
}

/// The emulated drive's state, for the simulator's status and for tests (what the *device*
/// holds; the master's view of the bus, published by canio, is `porter_topics::DriveStatus`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DriveSnapshot {
    pub nmt: DeviceNmt,
    pub state: State,
    pub statusword: u16,
    pub controlword: u16,
    /// 0x6071 raw, ‰.
    pub target_torque: i16,
    pub applied_torque_nm: f64,
    pub mode_of_operation: i8,
    /// 0x6072, ‰.
    pub max_torque: u16,
    /// 0x6087, ‰/s.
    pub torque_slope: u32,
    /// 0x60C2 (value, index).
    pub interpolation_period: (u8, i8),
    pub heartbeat_consumer_expired: bool,
    pub rpdo_timeout: bool,
    /// The code that caused the present Fault (or the last injected one), cleared by reset.
    pub fault_code: Option<u16>,
    pub counters: DeviceCounters,
}

/// The emulated drive.
#[derive(Debug, Clone)]
pub struct Drive {
    core: DeviceCore,
    cfg: DriveConfig,
    scale: DriveParams,
    app: DriveApp,
}

/// The objects of an RPDO received since the last SYNC (those its mapping holds).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
struct PendingRpdo {
    controlword: Option<u16>,
    target_torque: Option<i16>,
}

/// The objects a master may map into this drive's PDOs, with their lengths in bits.
fn drive_object_bits(a: ObjAddr, dir: Direction) -> Option<u8> {
    match (a.index, a.sub, dir) {
        (od::STATUSWORD | od::TORQUE_ACTUAL, 0, Direction::Transmit) => Some(16),
        (od::POSITION_ACTUAL | od::VELOCITY_ACTUAL, 0, Direction::Transmit) => Some(32),
        (od::MODES_OF_OPERATION_DISPLAY, 0, Direction::Transmit) => Some(8),
        (od::CONTROLWORD | od::TARGET_TORQUE, 0, Direction::Receive) => Some(16),
        _ => None,
    }
}

/// Application (CiA 402) part, split from the core so the SDO server can borrow both.
#[derive(Debug, Clone)]
struct DriveApp {
    state: State,
    controlword: u16,
    target_torque: i16,
    pending_rpdo: Option<PendingRpdo>,
    mode: i8,
    abort_connection: i16,
    quick_stop_option: i16,
    rated_torque_mnm: u32,
    counts_per_rev: u32,
    actual: ActualValues,
    scale: DriveParams,
    fault_code: Option<u16>,
    /// An injected fault whose cause persists until `clear_fault`.
    fault_cause_active: bool,
    /// Set by an SDO write of 0x6040 (applied by the drive after the SDO server returns).
    sdo_controlword: Option<u16>,
    /// 0x6072, ‰ of the rated torque.
    max_torque: u16,
    /// 0x6087, ‰ of the rated torque per second; [`NO_TORQUE_SLOPE`] does not ramp.
    torque_slope: u32,
    /// 0x60C2:01 / :02.
    interpolation_period: (u8, i8),
    /// 0x2000, mN·m per rad/s.
    quick_stop_damping: u16,
    /// The torque applied during the last plant step ([`Drive::step_torque`]); `None` before
    /// the first.
    ramp_nm: Option<f64>,
}

/// 0x6072 at power-on: the whole range of 0x6071 (no limit beyond the target's own).
pub const POWER_ON_MAX_TORQUE: u16 = i16::MAX as u16;
/// 0x6087 at power-on, and the value that means "no ramp": the target applies at once.
pub const NO_TORQUE_SLOPE: u32 = u32::MAX;
/// 0x60C2 at power-on: 1 ms.
pub const POWER_ON_INTERPOLATION_PERIOD: (u8, i8) = (1, -3);

impl DriveApp {
    fn new(cfg: &DriveConfig, scale: DriveParams) -> Self {
        Self {
            state: State::NotReadyToSwitchOn,
            controlword: 0,
            target_torque: 0,
            pending_rpdo: None,
            mode: 0,
            abort_connection: od::ABORT_CONNECTION_FAULT,
            quick_stop_option: 2,
            rated_torque_mnm: cfg.rated_torque_mnm,
            counts_per_rev: cfg.counts_per_rev,
            actual: ActualValues::default(),
            scale,
            fault_code: None,
            fault_cause_active: false,
            sdo_controlword: None,
            max_torque: POWER_ON_MAX_TORQUE,
            torque_slope: NO_TORQUE_SLOPE,
            interpolation_period: POWER_ON_INTERPOLATION_PERIOD,
            quick_stop_damping: (cfg.quick_stop_damping_nm_per_rad_s * 1000.0)
                .round()
                .clamp(0.0, f64::from(u16::MAX)) as u16,
            ramp_nm: None,
        }
    }

    fn stays_in_quick_stop(&self) -> bool {
        (5..=8).contains(&self.quick_stop_option)
    }

    fn statusword(&self, errors: &ActiveErrors) -> u16 {
        let mut w = self.state.state_bits() | sw::REMOTE;
        if self.state != State::NotReadyToSwitchOn {
            w |= sw::VOLTAGE_ENABLED;
        }
        if errors.any() {
            w |= sw::WARNING;
        }
        w
    }
}

/// A read-only object accepts a write of its present value, refuses others.
fn ro_write(cur: SdoData, data: SdoData) -> Result<(), AbortCode> {
    if cur.len() != data.len() {
        Err(AbortCode::LENGTH_MISMATCH)
    } else if cur.as_u32() == data.as_u32() {
        Ok(())
    } else {
        Err(AbortCode::READ_ONLY)
    }
}

impl AppObjects for DriveApp {
    fn read(&self, a: ObjAddr) -> Result<SdoData, AbortCode> {
        let scale = self.scale;
        Ok(match (a.index, a.sub) {
            (od::CONTROLWORD, 0) => SdoData::u16(self.controlword),
            // Errors are not visible here; `Drive::on_sdo` patches in the full statusword.
            (od::STATUSWORD, 0) => SdoData::u16(self.statusword(&ActiveErrors::default())),
            (od::MODES_OF_OPERATION, 0) => SdoData::i8(self.mode),
            (od::MODES_OF_OPERATION_DISPLAY, 0) => SdoData::i8(self.mode),
            (od::ABORT_CONNECTION_OPTION, 0) => SdoData::i16(self.abort_connection),
            (od::QUICK_STOP_OPTION, 0) => SdoData::i16(self.quick_stop_option),
            (od::POSITION_ACTUAL, 0) => SdoData::i32(scale.rad_to_counts(self.actual.position_rad)),
            (od::VELOCITY_ACTUAL, 0) => {
                SdoData::i32(scale.rad_s_to_counts_s(self.actual.velocity_rad_s))
            }
            (od::TARGET_TORQUE, 0) => SdoData::i16(self.target_torque),
            (od::RATED_TORQUE, 0) => SdoData::u32(self.rated_torque_mnm),
            (od::TORQUE_ACTUAL, 0) => SdoData::i16(scale.nm_to_permille(self.actual.torque_nm)),
            (od::POSITION_ENCODER_RESOLUTION, 0) => SdoData::u8(2),
            (od::POSITION_ENCODER_RESOLUTION, 1) => SdoData::u32(self.counts_per_rev),
            (od::POSITION_ENCODER_RESOLUTION, 2) => SdoData::u32(1),
            (od::MAX_TORQUE, 0) => SdoData::u16(self.max_torque),
            (od::TORQUE_SLOPE, 0) => SdoData::u32(self.torque_slope),
            (od::INTERPOLATION_TIME_PERIOD, 0) => SdoData::u8(2),
            (od::INTERPOLATION_TIME_PERIOD, 1) => SdoData::u8(self.interpolation_period.0),
            (od::INTERPOLATION_TIME_PERIOD, 2) => SdoData::i8(self.interpolation_period.1),
            (od::QUICK_STOP_DAMPING, 0) => SdoData::u16(self.quick_stop_damping),
            (
                od::CONTROLWORD
                | od::STATUSWORD
                | od::MODES_OF_OPERATION
                | od::MODES_OF_OPERATION_DISPLAY
                | od::ABORT_CONNECTION_OPTION
                | od::QUICK_STOP_OPTION
                | od::POSITION_ACTUAL
                | od::VELOCITY_ACTUAL
                | od::TARGET_TORQUE
                | od::RATED_TORQUE
                | od::TORQUE_ACTUAL
                | od::POSITION_ENCODER_RESOLUTION
                | od::MAX_TORQUE
                | od::TORQUE_SLOPE
                | od::INTERPOLATION_TIME_PERIOD
                | od::QUICK_STOP_DAMPING,
                _,
            ) => return Err(AbortCode::NO_SUBINDEX),
            _ => return Err(AbortCode::NO_OBJECT),
        })
    }

    fn write(&mut self, a: ObjAddr, data: SdoData, _now_ns: u64) -> Result<(), AbortCode> {
        match (a.index, a.sub) {
            (od::CONTROLWORD, 0) => {
                len_is(data, 2)?;
                self.sdo_controlword = Some(data.as_u32() as u16);
                Ok(())
            }
            (od::MODES_OF_OPERATION, 0) => {
                len_is(data, 1)?;
                let m = data.as_i32() as i8;
                // This emulator implements only CST (and "no mode").
                if m != 0 && m != od::MODE_CST {
                    return Err(AbortCode::VALUE_RANGE);
                }
                self.mode = m;
                Ok(())
            }
            (od::ABORT_CONNECTION_OPTION, 0) => {
                len_is(data, 2)?;
                let v = data.as_i32() as i16;
                if !(0..=3).contains(&v) {
                    return Err(AbortCode::VALUE_RANGE);
                }
                self.abort_connection = v;
                Ok(())
            }
            (od::QUICK_STOP_OPTION, 0) => {
                len_is(data, 2)?;
                let v = data.as_i32() as i16;
                if !(0..=8).contains(&v) {
                    return Err(AbortCode::VALUE_RANGE);
                }
                self.quick_stop_option = v;
                Ok(())
            }
            (od::TARGET_TORQUE, 0) => {
                len_is(data, 2)?;
                self.target_torque = data.as_i32() as i16;
                Ok(())
            }
            (od::MAX_TORQUE, 0) => {
                len_is(data, 2)?;
                self.max_torque = data.as_u32() as u16;
                Ok(())
            }
            (od::TORQUE_SLOPE, 0) => {
                len_is(data, 4)?;
                // A slope of 0 would hold the torque for ever.
                if data.as_u32() == 0 {
                    return Err(AbortCode::VALUE_RANGE);
                }
                self.torque_slope = data.as_u32();
                Ok(())
            }
            (od::INTERPOLATION_TIME_PERIOD, 1) => {
                len_is(data, 1)?;
                self.interpolation_period.0 = data.as_u32() as u8;
                Ok(())
            }
            (od::INTERPOLATION_TIME_PERIOD, 2) => {
                len_is(data, 1)?;
                let index = data.as_i32() as i8;
                // CiA 402: the index is −128 … 63.
                if index > 63 {
                    return Err(AbortCode::VALUE_RANGE);
                }
                self.interpolation_period.1 = index;
                Ok(())
            }
            (od::QUICK_STOP_DAMPING, 0) => {
                len_is(data, 2)?;
                self.quick_stop_damping = data.as_u32() as u16;
                Ok(())
            }
            _ => ro_write(self.read(a)?, data),
        }
    }
}

impl Drive {
    /// A drive without power; call [`Drive::power_on`].
    pub fn new(cfg: DriveConfig) -> Self {
        let scale = DriveParams {
            node: cfg.node,
            rated_torque_mnm: cfg.rated_torque_mnm.max(1),
            counts_per_rev: cfg.counts_per_rev.max(1),
        };
        let m = cfg.power_on_mapping;
        let layout = PdoLayout {
            tpdo_maps: [m.tpdo1, m.tpdo2],
            rpdo1_map: Some(m.rpdo1),
            object_bits: drive_object_bits,
            locked: cfg.locked_mapping,
        };
        Self {
            core: DeviceCore::new(
                cfg.node,
                cfg.device_type,
                DeviceStrings::emulated(cfg.device_name),
                cfg.default_heartbeat_ms,
                layout,
            ),
            app: DriveApp::new(&cfg, scale),
            cfg,
            scale,
        }
    }

    pub fn node(&self) -> NodeId {
        self.cfg.node
    }

    /// Power on: initialisation, boot-up message, pre-operational, Switch on disabled.
    pub fn power_on<const N: usize>(&mut self, now_ns: u64, out: &mut FrameBuf<N>) {
        let actual = self.app.actual;
        self.app = DriveApp::new(&self.cfg, self.scale);
        self.app.actual = actual;
        self.core.errors = ActiveErrors::default();
        self.core.reset_communication(now_ns, out);
        // Transition 1 (automatic after self-test).
        self.app.state = State::SwitchOnDisabled;
    }

    /// Power off: the node goes silent and applies no torque.
    pub fn power_off(&mut self) {
        self.core.power_off();
        self.app.state = State::NotReadyToSwitchOn;
    }

    /// The plant's measurements, sampled into the next TPDOs.
    pub fn set_actual(&mut self, actual: ActualValues) {
        self.app.actual = actual;
    }

    /// The torque the drive asks of its power stage now, N·m: the target torque in Operation
    /// enabled (CST, halt bit low), braking in Quick stop active, zero otherwise; limited to
    /// max torque 0x6072. No ramp.
    fn demanded_torque_nm(&self) -> f64 {
        let a = &self.app;
        let t = match a.state {
            State::OperationEnabled
                if a.mode == od::MODE_CST && a.controlword & cw::HALT_BIT == 0 =>
            {
                self.scale.permille_to_nm(a.target_torque)
            }
            State::QuickStopActive => {
                let v = a.actual.velocity_rad_s;
                if !v.is_finite() || v.abs() < self.cfg.standstill_rad_s {
                    0.0
                } else {
                    let lim = self.cfg.quick_stop_max_torque_nm.abs();
                    let damping = f64::from(a.quick_stop_damping) / 1000.0;
                    (-damping * v).clamp(-lim, lim)
                }
            }
            _ => 0.0,
        };
        let max = self.permille_nm(f64::from(a.max_torque));
        t.clamp(-max, max)
    }

    /// `permille` of the rated torque in N·m, as `DriveParams::permille_to_nm` computes it
    /// (so a limit of the target's own value is exactly it), unsaturated.
    fn permille_nm(&self, permille: f64) -> f64 {
        permille * self.scale.torque_lsb_nm()
    }

    /// Whether torque slope 0x6087 ramps the applied torque now (Operation enabled with a
    /// slope other than [`NO_TORQUE_SLOPE`]).
    fn ramps(&self) -> bool {
        self.app.state == State::OperationEnabled && self.app.torque_slope != NO_TORQUE_SLOPE
    }

    /// The torque the plant should apply now, N·m: the target torque in Operation enabled
    /// (CST, halt bit low), braking in Quick stop active, zero otherwise, within max torque
    /// 0x6072. With a torque slope 0x6087 in Operation enabled, the torque of the last
    /// [`Drive::step_torque`] (it changes only in plant steps).
    pub fn applied_torque_nm(&self) -> f64 {
        match self.app.ramp_nm {
            Some(r) if self.ramps() => r,
            _ => self.demanded_torque_nm(),
        }
    }

    /// One plant step of `dt_s`: the torque applied during it, N·m. With a torque slope
    /// 0x6087 in Operation enabled, it moves from the last step's towards the demanded torque
    /// by at most slope × dt (the emulator's ramp is as fine as the plant's step); otherwise
    /// it is the demanded torque. The plant calls it once per step.
    pub fn step_torque(&mut self, dt_s: f64) -> f64 {
        let demand = self.demanded_torque_nm();
        let out = match self.app.ramp_nm {
            Some(prev) if self.ramps() => {
                let step = self.permille_nm(f64::from(self.app.torque_slope)) * dt_s.max(0.0);
                demand.clamp(prev - step, prev + step)
            }
            _ => demand,
        };
        self.app.ramp_nm = Some(out);
        out
    }

    pub fn state(&self) -> State {
        self.app.state
    }

    pub fn statusword(&self) -> u16 {
        self.app.statusword(&self.core.errors)
    }

    pub fn snapshot(&self) -> DriveSnapshot {
        DriveSnapshot {
            nmt: self.core.nmt,
            state: self.app.state,
            statusword: self.statusword(),
            controlword: self.app.controlword,
            target_torque: self.app.target_torque,
            applied_torque_nm: self.applied_torque_nm(),
            mode_of_operation: self.app.mode,
            max_torque: self.app.max_torque,
            torque_slope: self.app.torque_slope,
            interpolation_period: self.app.interpolation_period,
            heartbeat_consumer_expired: self.core.errors.heartbeat,
            rpdo_timeout: self.core.errors.rpdo,
            fault_code: self.app.fault_code,
            counters: self.core.counters,
        }
    }

    // --- fault injection --------------------------------------------------------------------

    /// Raises a drive fault: EMCY with `code`, Fault reaction active, then Fault. With
    /// `persistent`, a fault reset is refused until [`Drive::clear_fault`].
    pub fn inject_fault<const N: usize>(
        &mut self,
        code: u16,
        persistent: bool,
        out: &mut FrameBuf<N>,
    ) {
        if !self.core.is_on() {
            return;
        }
        self.core.errors.fault = Some(code);
        self.app.fault_code = Some(code);
        self.app.fault_cause_active = persistent;
        if self.app.state != State::Fault {
            self.app.state = State::FaultReactionActive;
        }
        self.core.emcy(code, [0; 5], out);
    }

    /// The cause of an injected fault is gone (a fault reset can now succeed).
    pub fn clear_fault(&mut self) {
        self.app.fault_cause_active = false;
    }

    /// Sends an EMCY without changing state (a warning).
    pub fn send_emcy<const N: usize>(&mut self, code: u16, vendor: [u8; 5], out: &mut FrameBuf<N>) {
        self.core.emcy(code, vendor, out);
    }

    /// Stops (or resumes) the heartbeat producer, the node otherwise working.
    pub fn set_heartbeat_muted(&mut self, muted: bool) {
        self.core.heartbeat_muted = muted;
    }

    pub fn set_tpdo_fault(&mut self, fault: TpdoFault) {
        self.core.tpdo_fault = fault;
    }

    // --- protocol ---------------------------------------------------------------------------

    /// Handles one received frame. Frames for other nodes are ignored (`Ok`); a malformed frame
    /// addressed to this drive is counted and returned as the error.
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
                    self.on_nmt(nmt.command, now_ns, out);
                }
            }),
            CobKind::Sync => decode_sync(f).map(|()| {
                if self.core.nmt == DeviceNmt::Operational {
                    self.on_sync(now_ns, out);
                }
            }),
            CobKind::Heartbeat(node)
                if self.core.consumer().is_some_and(|(n, _)| n == node.get()) =>
            {
                decode_heartbeat(f).map(|(node, _)| {
                    if self.core.on_heartbeat(node, now_ns) {
                        self.core.emcy_if_clear(out);
                    }
                })
            }
            CobKind::SdoRx(node) if node == me => self.on_sdo(f, now_ns, out),
            CobKind::Rpdo(1, node) if node == me => self.on_rpdo(f, now_ns, out),
            _ => Ok(()),
        };
        if r.is_err() {
            self.core.count_malformed();
        }
        r
    }

    /// Advances time: heartbeat producer, consumer and RPDO deadlines, automatic transitions,
    /// delayed TPDOs. Call at least once per SYNC period.
    pub fn on_tick<const N: usize>(&mut self, now_ns: u64, out: &mut FrameBuf<N>) {
        if !self.core.is_on() {
            return;
        }
        self.core.tick_pending(now_ns, out);
        self.core.tick_heartbeat(now_ns, out);
        self.core.tick_sdo(now_ns, out);
        if self.core.check_consumer(now_ns) {
            self.core.emcy(emcy_code::HEARTBEAT, [0; 5], out);
            self.connection_lost(emcy_code::HEARTBEAT);
            if self.core.apply_error_behaviour() == NmtEffect::LeftOperational {
                self.app.pending_rpdo = None;
            }
        }
        if self.core.check_rpdo(now_ns) {
            self.core.emcy(emcy_code::RPDO_TIMEOUT, [0; 5], out);
            self.connection_lost(emcy_code::RPDO_TIMEOUT);
            if self.core.apply_error_behaviour() == NmtEffect::LeftOperational {
                self.app.pending_rpdo = None;
            }
        }
        match self.app.state {
            // Transition 14: the fault reaction (immediate here) is complete.
            State::FaultReactionActive => self.app.state = State::Fault,
            // Transition 12 (automatic) for quick stop option codes 0..4 once standing still.
            State::QuickStopActive
                if !self.app.stays_in_quick_stop() && self.applied_torque_nm() == 0.0 =>
            {
                self.app.state = State::SwitchOnDisabled;
            }
            _ => {}
        }
    }

    /// CiA 402 0x6007: what the drive does when the master's heartbeat or its RPDOs stop (or
    /// NMT takes it out of Operational) while the power stage is enabled.
    fn connection_lost(&mut self, code: u16) {
        // A command received before the loss must not be applied by a later SYNC (a restarted
        // master's first SYNC would otherwise re-enable with the dead master's last command).
        self.app.pending_rpdo = None;
        if self.app.state != State::OperationEnabled {
            return;
        }
        match self.app.abort_connection {
            1 => {
                self.app.state = State::FaultReactionActive;
                self.app.fault_code = Some(code);
            }
            2 => self.app.state = State::SwitchOnDisabled,
            3 => self.app.state = State::QuickStopActive,
            _ => {}
        }
    }

    fn on_nmt<const N: usize>(&mut self, cmd: NmtCommand, now_ns: u64, out: &mut FrameBuf<N>) {
        if matches!(
            cmd,
            NmtCommand::ResetNode
                | NmtCommand::ResetCommunication
                | NmtCommand::Stop
                | NmtCommand::EnterPreOperational
        ) && self.core.nmt == DeviceNmt::Operational
        {
            self.connection_lost(emcy_code::GENERIC);
        }
        match self.core.on_nmt(cmd, now_ns, out) {
            NmtEffect::ResetNode => {
                let actual = self.app.actual;
                self.app = DriveApp::new(&self.cfg, self.scale);
                self.app.actual = actual;
                self.core.errors = ActiveErrors::default();
                self.app.state = State::SwitchOnDisabled;
            }
            NmtEffect::ResetCommunication | NmtEffect::LeftOperational => {
                self.app.pending_rpdo = None
            }
            NmtEffect::None => {}
        }
    }

    fn on_sync<const N: usize>(&mut self, now_ns: u64, out: &mut FrameBuf<N>) {
        if let Some(r) = self.app.pending_rpdo.take() {
            if let Some(word) = r.controlword {
                self.apply_controlword(word, out);
            }
            if let Some(t) = r.target_torque {
                self.app.target_torque = t;
            }
        }
        // The statusword with the communication errors (the warning bit), which the
        // application part cannot see.
        let statusword = self.statusword();
        let frames = self.core.tpdo_frames(|a| match a.index {
            od::STATUSWORD => Some(SdoData::u16(statusword)),
            _ => self.app.read(a).ok(),
        });
        self.core.send_tpdos(now_ns, frames.as_slice(), out);
    }

    fn apply_controlword<const N: usize>(&mut self, word: u16, out: &mut FrameBuf<N>) {
        let prev = core::mem::replace(&mut self.app.controlword, word);
        if self.app.state == State::Fault {
            // Transition 15: only a rising edge of bit 7, and only with the cause gone.
            if cia402::fault_reset_edge(prev, word) && !self.app.fault_cause_active {
                self.app.state = State::SwitchOnDisabled;
                self.app.fault_code = None;
                self.core.errors.fault = None;
                self.core.emcy_if_clear(out);
            }
            return;
        }
        if let Some(cmd) = cia402::decode_controlword(word) {
            let next = cia402::transition(self.app.state, cmd, self.app.stays_in_quick_stop());
            if next == State::OperationEnabled
                && self.app.state != State::OperationEnabled
                && cmd == Command::EnableOperation
            {
                // Entering Operation enabled: start from zero torque until the next RPDO says
                // otherwise (no stale command from before the disable).
                self.app.target_torque = 0;
            }
            self.app.state = next;
        }
    }

    fn on_rpdo<const N: usize>(
        &mut self,
        f: &CanFrame,
        now_ns: u64,
        out: &mut FrameBuf<N>,
    ) -> Result<(), DecodeError> {
        if self.core.nmt != DeviceNmt::Operational {
            self.core.count_ignored();
            return Ok(());
        }
        let Some(rpdo1) = self.core.rpdo1.filter(|p| p.valid()) else {
            self.core.count_ignored();
            return Ok(());
        };
        match rpdo1.unpack(f.data()) {
            Some(objects) => {
                let mut pdo = PendingRpdo::default();
                for (a, d) in objects {
                    match a.index {
                        od::CONTROLWORD => pdo.controlword = Some(d.as_u32() as u16),
                        od::TARGET_TORQUE => pdo.target_torque = Some(d.as_i32() as i16),
                        _ => {}
                    }
                }
                self.app.pending_rpdo = Some(pdo);
                if self.core.on_rpdo(now_ns) {
                    self.core.emcy_if_clear(out);
                }
                Ok(())
            }
            None => {
                let e = DecodeError::WrongDlc {
                    kind: FrameKind::DriveRpdo1,
                    cob_id: f.id(),
                    expected: rpdo1.len() as u8,
                    got: f.len(),
                };
                // CiA 301: a PDO of the wrong length is not processed, and EMCY 0x8210 tells why
                // (once, until a good one arrives).
                if !self.core.errors.pdo_length {
                    self.core.errors.pdo_length = true;
                    self.core.emcy(emcy_code::PDO_LENGTH, [0; 5], out);
                }
                Err(e)
            }
        }
    }

    fn on_sdo<const N: usize>(
        &mut self,
        f: &CanFrame,
        now_ns: u64,
        out: &mut FrameBuf<N>,
    ) -> Result<(), DecodeError> {
        if !matches!(
            self.core.nmt,
            DeviceNmt::PreOperational | DeviceNmt::Operational
        ) {
            self.core.count_ignored();
            return Ok(());
        }
        match decode_sdo_request(f) {
            Ok((_, req)) => {
                // The application part cannot see the communication errors, so a read of 0x6041
                // gets the full statusword (warning bit included) here.
                if let Some(resp) = self.core.serve_sdo(&mut self.app, req, now_ns) {
                    let resp = match resp {
                        SdoResponse::Upload { addr, .. }
                            if addr == ObjAddr::new(od::STATUSWORD, 0) =>
                        {
                            SdoResponse::Upload {
                                addr,
                                data: SdoData::u16(self.statusword()),
                            }
                        }
                        r => r,
                    };
                    out.push(encode_sdo_response(self.core.id, &resp));
                }
                // A controlword written by SDO acts at once: SDO is not synchronous.
                if let Some(word) = self.app.sdo_controlword.take() {
                    self.apply_controlword(word, out);
                }
                Ok(())
            }
            Err(e) => {
                self.core.abort_malformed_sdo(&e, f, out);
                Err(e)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::codec::{
        Message, NmtState, decode_message, encode_heartbeat, encode_nmt, encode_sync,
    };
    use crate::frame::TxBuf;
    use crate::pdo::DriveRpdo1;
    use crate::pdo::encode_drive_rpdo1;
    use crate::sdo::{SdoRequest, encode_sdo_request};

    fn drive() -> (Drive, ProtocolParams) {
        let p = ProtocolParams::default();
        (Drive::new(DriveConfig::from_params(&p, Axis::WheelLeft)), p)
    }

    fn sdo(d: &mut Drive, now: u64, req: SdoRequest) -> SdoResponse {
        let mut out = TxBuf::new();
        d.on_frame(now, &encode_sdo_request(d.node(), &req), &mut out)
            .unwrap();
        let p = ProtocolParams::default();
        match decode_message(&out.as_slice()[0], &p).unwrap() {
            Message::SdoResponse { resp, .. } => resp,
            m => panic!("not an SDO response: {m:?}"),
        }
    }

    fn rpdo(d: &mut Drive, now: u64, controlword: u16, target_torque: i16) {
        let mut out = TxBuf::new();
        d.on_frame(
            now,
            &encode_drive_rpdo1(
                d.node(),
                &DriveRpdo1 {
                    controlword,
                    target_torque,
                },
            ),
            &mut out,
        )
        .unwrap();
        d.on_frame(now, &encode_sync(), &mut out).unwrap();
    }

    #[test]
    fn boots_and_serves_sdo() {
        let (mut d, _) = drive();
        let mut out = TxBuf::new();
        d.power_on(0, &mut out);
        assert_eq!(
            out.as_slice(),
            &[encode_heartbeat(d.node(), NmtState::BootUp)]
        );
        assert_eq!(d.state(), State::SwitchOnDisabled);
        let r = sdo(
            &mut d,
            1,
            SdoRequest::Upload {
                addr: ObjAddr::new(od::DEVICE_TYPE, 0),
            },
        );
        assert_eq!(
            r,
            SdoResponse::Upload {
                addr: ObjAddr::new(0x1000, 0),
                data: SdoData::u32(0x0002_0192)
            }
        );
        let r = sdo(
            &mut d,
            1,
            SdoRequest::Upload {
                addr: ObjAddr::new(od::RATED_TORQUE, 0),
            },
        );
        assert_eq!(
            r,
            SdoResponse::Upload {
                addr: ObjAddr::new(0x6076, 0),
                data: SdoData::u32(10_000)
            }
        );
        let r = sdo(
            &mut d,
            1,
            SdoRequest::Upload {
                addr: ObjAddr::new(0x1A01, 2),
            },
        );
        assert_eq!(
            r,
            SdoResponse::Upload {
                addr: ObjAddr::new(0x1A01, 2),
                data: SdoData::u32(0x606C_0020)
            }
        );
        let r = sdo(
            &mut d,
            1,
            SdoRequest::Upload {
                addr: ObjAddr::new(0x2345, 0),
            },
        );
        assert_eq!(
            r,
            SdoResponse::Abort {
                addr: ObjAddr::new(0x2345, 0),
                code: AbortCode::NO_OBJECT
            }
        );
        let r = sdo(
            &mut d,
            1,
            SdoRequest::Download {
                addr: ObjAddr::new(0x6060, 0),
                data: SdoData::u16(10),
            },
        );
        assert_eq!(
            r,
            SdoResponse::Abort {
                addr: ObjAddr::new(0x6060, 0),
                code: AbortCode::LENGTH_MISMATCH
            }
        );
        let r = sdo(
            &mut d,
            1,
            SdoRequest::Download {
                addr: ObjAddr::new(0x6041, 0),
                data: SdoData::u16(0),
            },
        );
        assert_eq!(
            r,
            SdoResponse::Abort {
                addr: ObjAddr::new(0x6041, 0),
                code: AbortCode::READ_ONLY
            }
        );
        // A mapping entry while the PDO is valid (CiA 301: invalidate it first).
        let r = sdo(
            &mut d,
            1,
            SdoRequest::Download {
                addr: ObjAddr::new(0x1600, 1),
                data: SdoData::u32(0x6040_0010),
            },
        );
        assert_eq!(
            r,
            SdoResponse::Abort {
                addr: ObjAddr::new(0x1600, 1),
                code: AbortCode::UNSUPPORTED_ACCESS
            }
        );
        // 402 walk by SDO.
        for word in [cw::SHUTDOWN, cw::SWITCH_ON, cw::ENABLE_OPERATION] {
            sdo(
                &mut d,
                1,
                SdoRequest::Download {
                    addr: ObjAddr::new(od::CONTROLWORD, 0),
                    data: SdoData::u16(word),
                },
            );
        }
        assert_eq!(d.state(), State::OperationEnabled);
        let r = sdo(
            &mut d,
            1,
            SdoRequest::Upload {
                addr: ObjAddr::new(od::STATUSWORD, 0),
            },
        );
        assert_eq!(
            r,
            SdoResponse::Upload {
                addr: ObjAddr::new(0x6041, 0),
                data: SdoData::u16(0x0237)
            }
        );
    }

    fn download(d: &mut Drive, index: u16, sub: u8, data: SdoData) -> SdoResponse {
        sdo(
            d,
            0,
            SdoRequest::Download {
                addr: ObjAddr::new(index, sub),
                data,
            },
        )
    }

    fn ack(d: &mut Drive, index: u16, sub: u8, data: SdoData) {
        assert_eq!(
            download(d, index, sub, data),
            SdoResponse::DownloadAck {
                addr: ObjAddr::new(index, sub)
            },
            "{index:#06x}:{sub}"
        );
    }

    /// The CiA 301 procedure canio's boot follows (crate::mapping).
    fn remap(d: &mut Drive, comm: u16, map: u16, cob: u32, entries: &[u32]) {
        ack(
            d,
            comm,
            1,
            SdoData::u32(cob | crate::mapping::COB_ID_INVALID),
        );
        ack(d, map, 0, SdoData::u8(0));
        for (i, &e) in entries.iter().enumerate() {
            ack(d, map, i as u8 + 1, SdoData::u32(e));
        }
        ack(d, map, 0, SdoData::u8(entries.len() as u8));
        ack(d, comm, 2, SdoData::u8(od::TRANSMISSION_SYNC_EVERY));
        ack(d, comm, 1, SdoData::u32(cob));
    }

    fn sync_frames(d: &mut Drive, now: u64) -> Vec<CanFrame> {
        let mut out = TxBuf::new();
        d.on_frame(now, &encode_sync(), &mut out).unwrap();
        out.as_slice().to_vec()
    }

    #[test]
    fn a_vendor_mapping_is_remapped_to_porters_and_the_pdos_follow_it() {
        let p = ProtocolParams::default();
        let mut cfg = DriveConfig::from_params(&p, Axis::WheelLeft);
        cfg.power_on_mapping = PowerOnMapping::VENDOR;
        let mut d = Drive::new(cfg);
        let mut out = TxBuf::new();
        d.power_on(0, &mut out);
        d.on_frame(1, &encode_nmt(NmtCommand::Start, None), &mut out)
            .unwrap();
        // The factory mapping: TPDO1 = statusword (0x0250, Switch on disabled, voltage
        // enabled) + mode display (0).
        let f = sync_frames(&mut d, 2);
        assert_eq!(f[0].id(), 0x181);
        assert_eq!(f[0].data(), &[0x50, 0x02, 0x00]);
        assert_eq!(f[1].data().len(), 6);
        // porter's 4-byte RPDO1 is the wrong length for a controlword-only mapping.
        let mut out = TxBuf::new();
        let porter_rpdo = encode_drive_rpdo1(
            d.node(),
            &DriveRpdo1 {
                controlword: cw::SHUTDOWN,
                target_torque: 0,
            },
        );
        assert!(d.on_frame(3, &porter_rpdo, &mut out).is_err());
        // A mapping change needs the PDO invalid; then porter's layout goes in.
        d.on_frame(
            4,
            &encode_nmt(NmtCommand::EnterPreOperational, None),
            &mut out,
        )
        .unwrap();
        remap(
            &mut d,
            od::TPDO1_COMM,
            od::TPDO1_MAP,
            0x181,
            &od::DRIVE_TPDO1_MAP,
        );
        remap(
            &mut d,
            od::TPDO2_COMM,
            od::TPDO2_MAP,
            0x281,
            &od::DRIVE_TPDO2_MAP,
        );
        remap(
            &mut d,
            od::RPDO1_COMM,
            od::RPDO1_MAP,
            0x201,
            &od::DRIVE_RPDO1_MAP,
        );
        ack(&mut d, od::MODES_OF_OPERATION, 0, SdoData::i8(od::MODE_CST));
        d.on_frame(5, &encode_nmt(NmtCommand::Start, None), &mut out)
            .unwrap();
        rpdo(&mut d, 6, cw::SHUTDOWN, 0);
        rpdo(&mut d, 7, cw::SWITCH_ON, 0);
        rpdo(&mut d, 8, cw::ENABLE_OPERATION, 250);
        assert_eq!(d.state(), State::OperationEnabled);
        assert_eq!(d.applied_torque_nm(), 2.5);
        d.set_actual(ActualValues {
            position_rad: 0.0,
            velocity_rad_s: 0.0,
            torque_nm: 2.5,
        });
        let f = sync_frames(&mut d, 9);
        let (_, t1) = crate::pdo::decode_drive_tpdo1(&f[0]).unwrap();
        assert_eq!((t1.statusword & 0x6F, t1.torque_actual), (0x27, 250));
        crate::pdo::decode_drive_tpdo2(&f[1]).unwrap();
        // Reset communication brings the factory mapping back (CiA 301: not stored).
        d.on_frame(
            10,
            &encode_nmt(NmtCommand::ResetCommunication, None),
            &mut out,
        )
        .unwrap();
        let r = sdo(
            &mut d,
            11,
            SdoRequest::Upload {
                addr: ObjAddr::new(od::RPDO1_MAP, 0),
            },
        );
        assert_eq!(
            r,
            SdoResponse::Upload {
                addr: ObjAddr::new(od::RPDO1_MAP, 0),
                data: SdoData::u8(1)
            }
        );
    }

    #[test]
    fn a_locked_mapping_takes_only_its_own_values() {
        let p = ProtocolParams::default();
        let mut cfg = DriveConfig::from_params(&p, Axis::WheelLeft);
        cfg.locked_mapping = true;
        let mut d = Drive::new(cfg);
        let mut out = TxBuf::new();
        d.power_on(0, &mut out);
        ack(
            &mut d,
            od::RPDO1_MAP,
            1,
            SdoData::u32(od::DRIVE_RPDO1_MAP[0]),
        );
        ack(&mut d, od::TPDO1_COMM, 1, SdoData::u32(0x181));
        for (index, sub, data) in [
            (
                od::TPDO1_COMM,
                1,
                SdoData::u32(0x181 | crate::mapping::COB_ID_INVALID),
            ),
            (od::TPDO1_MAP, 0, SdoData::u8(0)),
            (od::RPDO1_MAP, 1, SdoData::u32(od::DRIVE_RPDO1_MAP[1])),
        ] {
            assert_eq!(
                download(&mut d, index, sub, data),
                SdoResponse::Abort {
                    addr: ObjAddr::new(index, sub),
                    code: AbortCode::READ_ONLY
                }
            );
        }
    }

    #[test]
    fn pdos_only_when_operational_and_synchronous() {
        let (mut d, _) = drive();
        let mut out = TxBuf::new();
        d.power_on(0, &mut out);
        sdo(
            &mut d,
            0,
            SdoRequest::Download {
                addr: ObjAddr::new(od::MODES_OF_OPERATION, 0),
                data: SdoData::i8(10),
            },
        );
        out.clear();
        d.on_frame(1, &encode_sync(), &mut out).unwrap();
        assert!(out.is_empty(), "no TPDO in pre-operational");
        d.on_frame(1, &encode_nmt(NmtCommand::Start, None), &mut out)
            .unwrap();
        d.on_frame(2, &encode_sync(), &mut out).unwrap();
        assert_eq!(
            out.iter().map(CanFrame::id).collect::<Vec<_>>(),
            vec![0x181, 0x281]
        );
        // RPDO takes effect at the next SYNC, and that SYNC's TPDO shows it.
        rpdo(&mut d, 3, cw::SHUTDOWN, 0);
        assert_eq!(d.state(), State::ReadyToSwitchOn);
        rpdo(&mut d, 4, cw::SWITCH_ON, 0);
        rpdo(&mut d, 5, cw::ENABLE_OPERATION, 250);
        assert_eq!(d.state(), State::OperationEnabled);
        assert_eq!(d.applied_torque_nm(), 2.5);
        // Halt bit → no torque.
        rpdo(&mut d, 6, cw::ENABLE_OPERATION | cw::HALT_BIT, 250);
        assert_eq!(d.applied_torque_nm(), 0.0);
        // Wrong DLC RPDO: not processed, EMCY 0x8210.
        out.clear();
        let bad = CanFrame::new(0x201, &[0x0F, 0, 0]).unwrap();
        assert!(d.on_frame(7, &bad, &mut out).is_err());
        assert_eq!(out.as_slice()[0].id(), 0x081);
        assert_eq!(&out.as_slice()[0].data()[..2], &[0x10, 0x82]);
        assert_eq!(d.snapshot().counters.malformed, 1);
    }

    #[test]
    fn quick_stop_brakes_and_fault_reset_needs_edge() {
        let (mut d, _) = drive();
        let mut out = TxBuf::new();
        d.power_on(0, &mut out);
        sdo(
            &mut d,
            0,
            SdoRequest::Download {
                addr: ObjAddr::new(od::MODES_OF_OPERATION, 0),
                data: SdoData::i8(10),
            },
        );
        sdo(
            &mut d,
            0,
            SdoRequest::Download {
                addr: ObjAddr::new(od::QUICK_STOP_OPTION, 0),
                data: SdoData::i16(6),
            },
        );
        d.on_frame(0, &encode_nmt(NmtCommand::Start, Some(d.node())), &mut out)
            .unwrap();
        for word in [cw::SHUTDOWN, cw::SWITCH_ON, cw::ENABLE_OPERATION] {
            rpdo(&mut d, 1, word, 100);
        }
        d.set_actual(ActualValues {
            velocity_rad_s: 2.0,
            ..Default::default()
        });
        rpdo(&mut d, 2, cw::QUICK_STOP, 100);
        assert_eq!(d.state(), State::QuickStopActive);
        assert_eq!(d.applied_torque_nm(), -2.0);
        d.set_actual(ActualValues {
            velocity_rad_s: -50.0,
            ..Default::default()
        });
        assert_eq!(d.applied_torque_nm(), 3.0); // limited to 0.3 × rated
        d.on_tick(3, &mut out);
        assert_eq!(d.state(), State::QuickStopActive, "0x605A = 6 stays");

        // Fault: FRA then Fault; bit 7 held high does nothing, the edge resets.
        out.clear();
        d.inject_fault(od::emcy_code::OVER_CURRENT, true, &mut out);
        assert_eq!(out.as_slice()[0].data()[..3], [0x10, 0x23, 0x03]);
        assert_eq!(d.state(), State::FaultReactionActive);
        d.on_tick(4, &mut out);
        assert_eq!(d.state(), State::Fault);
        assert_eq!(d.applied_torque_nm(), 0.0);
        rpdo(&mut d, 5, cw::FAULT_RESET, 0);
        assert_eq!(
            d.state(),
            State::Fault,
            "no edge: the previous word had bit 7 low but the cause persists"
        );
        d.clear_fault();
        rpdo(&mut d, 6, cw::FAULT_RESET, 0);
        assert_eq!(d.state(), State::Fault, "bit 7 still high: no rising edge");
        rpdo(&mut d, 7, cw::DISABLE_VOLTAGE, 0);
        rpdo(&mut d, 8, cw::FAULT_RESET, 0);
        assert_eq!(d.state(), State::SwitchOnDisabled);
        assert_eq!(d.snapshot().fault_code, None);
    }

    // --- the SDO server's segmented transfers, with hand-built frames ---------------------

    fn req(d: &mut Drive, now: u64, bytes: [u8; 8]) -> Vec<[u8; 8]> {
        let mut out = TxBuf::new();
        let _ = d.on_frame(now, &CanFrame::new(0x601, &bytes).unwrap(), &mut out);
        out.iter()
            .filter(|f| f.id() == 0x581)
            .map(|f| f.data().try_into().unwrap())
            .collect()
    }

    fn powered() -> Drive {
        let (mut d, _) = drive();
        d.power_on(0, &mut TxBuf::new());
        d
    }

    #[test]
    fn the_device_name_is_uploaded_in_segments_with_the_toggle_bit() {
        let mut d = powered();
        // Initiate upload of 0x1008: segmented, 29 bytes indicated.
        assert_eq!(
            req(&mut d, 1, [0x40, 0x08, 0x10, 0, 0, 0, 0, 0]),
            [[0x41, 0x08, 0x10, 0, 29, 0, 0, 0]]
        );
        let mut name = Vec::new();
        for (k, cs) in [0x60u8, 0x70, 0x60, 0x70, 0x60].into_iter().enumerate() {
            let r = req(&mut d, 2, [cs, 0, 0, 0, 0, 0, 0, 0])[0];
            // Toggle as requested; 7 bytes but in the last (29 = 4 × 7 + 1: n = 6, c = 1).
            assert_eq!(r[0] & 0x10, cs & 0x10, "segment {k}");
            if k < 4 {
                assert_eq!(r[0] & 0x0F, 0, "segment {k}");
                name.extend_from_slice(&r[1..8]);
            } else {
                assert_eq!(r[0], 0x0D);
                name.push(r[1]);
            }
        }
        assert_eq!(name, od::DRIVE_DEVICE_NAME.as_bytes());
        // The transfer is over: one more segment request is out of place.
        assert_eq!(
            req(&mut d, 3, [0x70, 0, 0, 0, 0, 0, 0, 0]),
            [[0x80, 0, 0, 0, 0x01, 0x00, 0x04, 0x05]]
        );
        // A name of any length, e.g. 100 bytes: 15 segments.
        let p = ProtocolParams::default();
        let mut cfg = DriveConfig::from_params(&p, Axis::WheelLeft);
        cfg.device_name = Box::leak("0123456789".repeat(10).into_boxed_str());
        let mut d = Drive::new(cfg);
        d.power_on(0, &mut TxBuf::new());
        assert_eq!(req(&mut d, 1, [0x40, 0x08, 0x10, 0, 0, 0, 0, 0])[0][4], 100);
        let mut got = Vec::new();
        let mut toggle = 0u8;
        loop {
            let r = req(&mut d, 1, [0x60 | toggle, 0, 0, 0, 0, 0, 0, 0])[0];
            let n = usize::from((r[0] >> 1) & 7);
            got.extend_from_slice(&r[1..8 - n]);
            if r[0] & 1 == 1 {
                break;
            }
            toggle ^= 0x10;
        }
        assert_eq!(got, cfg.device_name.as_bytes());
        // 0x1009 is segmented too ("emulated", 8 bytes); a sub of 0x1008 other than 0 is not.
        assert_eq!(
            req(&mut d, 1, [0x40, 0x09, 0x10, 0, 0, 0, 0, 0])[0][..5],
            [0x41, 0x09, 0x10, 0, 8]
        );
        assert_eq!(
            req(&mut d, 1, [0x40, 0x08, 0x10, 1, 0, 0, 0, 0]),
            [[0x80, 0x08, 0x10, 1, 0x11, 0x00, 0x09, 0x06]]
        );
    }

    #[test]
    fn segment_errors_abort_with_their_codes_and_leave_the_server_idle() {
        let toggle = [0x80, 0x08, 0x10, 0, 0x00, 0x00, 0x03, 0x05];
        let bad_command_idle = [0x80, 0, 0, 0, 0x01, 0x00, 0x04, 0x05];
        let mut d = powered();
        // A segment request with no transfer: 0x05040001 for object 0000:00.
        assert_eq!(
            req(&mut d, 1, [0x60, 0, 0, 0, 0, 0, 0, 0]),
            [bad_command_idle]
        );
        // The first segment request must have toggle 0.
        req(&mut d, 1, [0x40, 0x08, 0x10, 0, 0, 0, 0, 0]);
        assert_eq!(req(&mut d, 1, [0x70, 0, 0, 0, 0, 0, 0, 0]), [toggle]);
        assert_eq!(
            req(&mut d, 1, [0x60, 0, 0, 0, 0, 0, 0, 0]),
            [bad_command_idle]
        );
        // A repeated toggle mid-transfer.
        req(&mut d, 1, [0x40, 0x08, 0x10, 0, 0, 0, 0, 0]);
        req(&mut d, 1, [0x60, 0, 0, 0, 0, 0, 0, 0]);
        assert_eq!(req(&mut d, 1, [0x60, 0, 0, 0, 0, 0, 0, 0]), [toggle]);
        // A client's abort ends the transfer without an answer.
        req(&mut d, 1, [0x40, 0x08, 0x10, 0, 0, 0, 0, 0]);
        req(&mut d, 1, [0x60, 0, 0, 0, 0, 0, 0, 0]);
        assert_eq!(
            req(&mut d, 1, [0x80, 0x08, 0x10, 0, 0, 0, 0x04, 0x05]),
            Vec::<[u8; 8]>::new()
        );
        assert_eq!(
            req(&mut d, 1, [0x70, 0, 0, 0, 0, 0, 0, 0]),
            [bad_command_idle]
        );
        // A new initiate mid-transfer starts over: its first segment has toggle 0 again.
        req(&mut d, 1, [0x40, 0x08, 0x10, 0, 0, 0, 0, 0]);
        req(&mut d, 1, [0x60, 0, 0, 0, 0, 0, 0, 0]);
        req(&mut d, 1, [0x40, 0x08, 0x10, 0, 0, 0, 0, 0]);
        assert_eq!(
            &req(&mut d, 1, [0x60, 0, 0, 0, 0, 0, 0, 0])[0][1..8],
            b"porter "
        );
        // A download segment during an upload: 0x05040001 for the upload's object.
        assert_eq!(
            req(&mut d, 1, [0x01, 1, 0, 0, 0, 0, 0, 0]),
            [[0x80, 0x08, 0x10, 0, 0x01, 0x00, 0x04, 0x05]]
        );
        // Silent mid-transfer for a second: the server aborts with 0x05040000.
        req(&mut d, 1_000, [0x40, 0x08, 0x10, 0, 0, 0, 0, 0]);
        let mut out = TxBuf::new();
        d.on_tick(1_000 + crate::device::SDO_SERVER_TIMEOUT_NS - 1, &mut out);
        assert!(out.iter().all(|f| f.id() != 0x581));
        d.on_tick(1_000 + crate::device::SDO_SERVER_TIMEOUT_NS, &mut out);
        let aborts: Vec<_> = out.iter().filter(|f| f.id() == 0x581).collect();
        assert_eq!(aborts.len(), 1);
        assert_eq!(
            aborts[0].data(),
            &[0x80, 0x08, 0x10, 0, 0x00, 0x00, 0x04, 0x05]
        );
        assert_eq!(
            req(&mut d, 1, [0x60, 0, 0, 0, 0, 0, 0, 0]),
            [bad_command_idle]
        );
    }

    #[test]
    fn a_segmented_download_writes_as_an_expedited_one_would() {
        let mut d = powered();
        // 0x6060 = 10 in one segment, size 1 indicated: ack, segment ack (toggle 0), written.
        assert_eq!(
            req(&mut d, 1, [0x21, 0x60, 0x60, 0, 1, 0, 0, 0]),
            [[0x60, 0x60, 0x60, 0, 0, 0, 0, 0]]
        );
        assert_eq!(
            req(&mut d, 1, [0x0D, 10, 0, 0, 0, 0, 0, 0]),
            [[0x20, 0, 0, 0, 0, 0, 0, 0]]
        );
        assert_eq!(d.snapshot().mode_of_operation, 10);
        // 0x6087 (4 bytes) in two segments without a size: 3 bytes, then 1 (toggle 1, last).
        req(&mut d, 1, [0x20, 0x87, 0x60, 0, 0, 0, 0, 0]);
        assert_eq!(
            req(&mut d, 1, [0x08, 0x20, 0xA1, 0x07, 0, 0, 0, 0]),
            [[0x20, 0, 0, 0, 0, 0, 0, 0]]
        );
        assert_eq!(
            req(&mut d, 1, [0x1D, 0x00, 0, 0, 0, 0, 0, 0]),
            [[0x30, 0, 0, 0, 0, 0, 0, 0]]
        );
        assert_eq!(d.snapshot().torque_slope, 500_000);
        let length = |a: [u8; 3]| [0x80, a[0], a[1], a[2], 0x10, 0x00, 0x07, 0x06];
        // A size that is not the object's: refused at once (0x06070010).
        assert_eq!(
            req(&mut d, 1, [0x21, 0x60, 0x60, 0, 5, 0, 0, 0]),
            [length([0x60, 0x60, 0])]
        );
        // More bytes than the object holds (no size indicated): refused at the segment.
        req(&mut d, 1, [0x20, 0x72, 0x60, 0, 0, 0, 0, 0]);
        assert_eq!(
            req(&mut d, 1, [0x04, 1, 2, 3, 4, 5, 0, 0]),
            [length([0x72, 0x60, 0])]
        );
        // Fewer than indicated, and an expedited-length mismatch at the end (2 bytes of 1).
        req(&mut d, 1, [0x21, 0x72, 0x60, 0, 2, 0, 0, 0]);
        assert_eq!(
            req(&mut d, 1, [0x0D, 1, 0, 0, 0, 0, 0, 0]),
            [length([0x72, 0x60, 0])]
        );
        req(&mut d, 1, [0x20, 0x60, 0x60, 0, 0, 0, 0, 0]);
        assert_eq!(
            req(&mut d, 1, [0x0B, 10, 0, 0, 0, 0, 0, 0]),
            [length([0x60, 0x60, 0])]
        );
        // A toggle that did not alternate.
        req(&mut d, 1, [0x20, 0x87, 0x60, 0, 0, 0, 0, 0]);
        req(&mut d, 1, [0x0A, 1, 2, 0, 0, 0, 0, 0]);
        assert_eq!(
            req(&mut d, 1, [0x0B, 3, 4, 0, 0, 0, 0, 0]),
            [[0x80, 0x87, 0x60, 0, 0x00, 0x00, 0x03, 0x05]]
        );
        // An object that does not exist, the read-only name, a read-only value.
        assert_eq!(
            req(&mut d, 1, [0x21, 0xFF, 0x5F, 0, 1, 0, 0, 0]),
            [[0x80, 0xFF, 0x5F, 0, 0x00, 0x00, 0x02, 0x06]]
        );
        assert_eq!(
            req(&mut d, 1, [0x21, 0x08, 0x10, 0, 29, 0, 0, 0]),
            [[0x80, 0x08, 0x10, 0, 0x02, 0x00, 0x01, 0x06]]
        );
        req(&mut d, 1, [0x21, 0x41, 0x60, 0, 2, 0, 0, 0]);
        assert_eq!(
            req(&mut d, 1, [0x0B, 0xFF, 0xFF, 0, 0, 0, 0, 0]),
            [[0x80, 0x41, 0x60, 0, 0x02, 0x00, 0x01, 0x06]]
        );
    }

    // --- the CST objects --------------------------------------------------------------------

    /// A drive in Operation enabled (CST) applying `target` ‰.
    fn enabled(target: i16) -> Drive {
        let mut d = powered();
        ack(&mut d, od::MODES_OF_OPERATION, 0, SdoData::i8(od::MODE_CST));
        d.on_frame(0, &encode_nmt(NmtCommand::Start, None), &mut TxBuf::new())
            .unwrap();
        for word in [cw::SHUTDOWN, cw::SWITCH_ON, cw::ENABLE_OPERATION] {
            rpdo(&mut d, 1, word, target);
        }
        rpdo(&mut d, 2, cw::ENABLE_OPERATION, target);
        assert_eq!(d.state(), State::OperationEnabled);
        d
    }

    #[test]
    fn max_torque_limits_what_the_drive_applies() {
        let mut d = enabled(800);
        assert_eq!(d.applied_torque_nm(), 8.0);
        ack(&mut d, od::MAX_TORQUE, 0, SdoData::u16(500));
        assert_eq!(d.applied_torque_nm(), 5.0);
        rpdo(&mut d, 3, cw::ENABLE_OPERATION, -900);
        assert_eq!(d.applied_torque_nm(), -5.0);
        // The quick stop's braking too (0.3 × rated = 3 N·m, limited to 2).
        ack(&mut d, od::MAX_TORQUE, 0, SdoData::u16(200));
        d.set_actual(ActualValues {
            velocity_rad_s: 10.0,
            ..Default::default()
        });
        rpdo(&mut d, 4, cw::QUICK_STOP, 0);
        assert_eq!(d.applied_torque_nm(), -2.0);
        assert_eq!(d.snapshot().max_torque, 200);
        assert_eq!(
            download(&mut d, od::MAX_TORQUE, 0, SdoData::u32(1)),
            SdoResponse::Abort {
                addr: ObjAddr::new(od::MAX_TORQUE, 0),
                code: AbortCode::LENGTH_MISMATCH
            }
        );
    }

    #[test]
    fn torque_slope_ramps_the_applied_torque_in_plant_steps() {
        let mut d = enabled(0);
        // Not written (the power-on value): the target applies at once.
        rpdo(&mut d, 3, cw::ENABLE_OPERATION, 500);
        assert_eq!(d.step_torque(1e-3), 5.0);
        // 1000 ‰/s = 10 N·m/s: 0.01 N·m per 1 ms step, both ways.
        ack(&mut d, od::TORQUE_SLOPE, 0, SdoData::u32(1000));
        rpdo(&mut d, 4, cw::ENABLE_OPERATION, 510);
        assert_eq!(d.applied_torque_nm(), 5.0, "changes only in a plant step");
        let steps: Vec<f64> = (0..3).map(|_| d.step_torque(1e-3)).collect();
        let want = [5.01, 5.02, 5.03];
        for (got, want) in steps.iter().zip(want) {
            assert!((got - want).abs() < 1e-12, "{steps:?}");
        }
        assert_eq!(d.applied_torque_nm(), steps[2]);
        rpdo(&mut d, 5, cw::ENABLE_OPERATION, 505);
        let t = (0..100).map(|_| d.step_torque(1e-3)).last().unwrap();
        assert!((t - 5.05).abs() < 1e-12, "{t}");
        // Leaving Operation enabled cuts the torque at once (no ramp down to zero).
        rpdo(&mut d, 6, cw::DISABLE_VOLTAGE, 0);
        assert_eq!(d.step_torque(1e-3), 0.0);
        // 0 would hold the torque for ever: refused.
        assert_eq!(
            download(&mut d, od::TORQUE_SLOPE, 0, SdoData::u32(0)),
            SdoResponse::Abort {
                addr: ObjAddr::new(od::TORQUE_SLOPE, 0),
                code: AbortCode::VALUE_RANGE
            }
        );
    }

    #[test]
    fn interpolation_period_and_quick_stop_damping_are_kept() {
        let mut d = powered();
        assert_eq!(d.snapshot().interpolation_period, (1, -3));
        ack(&mut d, od::INTERPOLATION_TIME_PERIOD, 1, SdoData::u8(2));
        ack(&mut d, od::INTERPOLATION_TIME_PERIOD, 2, SdoData::i8(-3));
        assert_eq!(d.snapshot().interpolation_period, (2, -3));
        assert_eq!(
            download(&mut d, od::INTERPOLATION_TIME_PERIOD, 2, SdoData::i8(64)),
            SdoResponse::Abort {
                addr: ObjAddr::new(od::INTERPOLATION_TIME_PERIOD, 2),
                code: AbortCode::VALUE_RANGE
            }
        );
        assert_eq!(
            download(&mut d, od::INTERPOLATION_TIME_PERIOD, 0, SdoData::u8(3)),
            SdoResponse::Abort {
                addr: ObjAddr::new(od::INTERPOLATION_TIME_PERIOD, 0),
                code: AbortCode::READ_ONLY
            }
        );
        // 0x2000: braking 2 N·m per rad/s instead of 1.
        let mut d = enabled(0);
        ack(&mut d, od::QUICK_STOP_DAMPING, 0, SdoData::u16(2000));
        d.set_actual(ActualValues {
            velocity_rad_s: 1.0,
            ..Default::default()
        });
        rpdo(&mut d, 3, cw::QUICK_STOP, 0);
        assert_eq!(d.applied_torque_nm(), -2.0);
        // Reset node: everything at its power-on value again.
        d.on_frame(
            4,
            &encode_nmt(NmtCommand::ResetNode, None),
            &mut TxBuf::new(),
        )
        .unwrap();
        let snap = d.snapshot();
        assert_eq!(
            (
                snap.max_torque,
                snap.torque_slope,
                snap.interpolation_period
            ),
            (
                POWER_ON_MAX_TORQUE,
                NO_TORQUE_SLOPE,
                POWER_ON_INTERPOLATION_PERIOD
            )
        );
    }
}
