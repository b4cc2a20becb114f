//! The CiA 301 part every emulated device shares: NMT state, boot-up, heartbeat producer and
//! consumer, SDO server (expedited and segmented, [`SdoServer`]) for the communication objects,
//! the identity strings (0x1008 / 0x1009 / 0x100A), EMCY producer, error register, and the
//! fault-injection knobs for communication (mute heartbeat, drop/delay TPDOs).
//!
//! [`crate::drive::Drive`] and [`crate::imu::Imu`] embed a `DeviceCore` and add their
//! application objects.

use crate::codec::{
    DecodeError, Emcy, NmtCommand, NmtState, encode_bootup, encode_emcy, encode_heartbeat,
};
use crate::frame::{CanFrame, FrameBuf, NodeId, cob};
use crate::mapping::{Direction, PdoParams};
use crate::od::{self, ObjAddr, error_register};
use crate::sdo::{AbortCode, SdoData, SdoRequest, SdoResponse, Segment, encode_sdo_response};

/// The NMT state of an emulated device, including "no power".
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DeviceNmt {
    Off,
    PreOperational,
    Operational,
    Stopped,
}

impl DeviceNmt {
    /// The heartbeat byte for this state (`None` when off).
    pub const fn heartbeat_state(self) -> Option<NmtState> {
        match self {
            Self::Off => None,
            Self::PreOperational => Some(NmtState::PreOperational),
            Self::Operational => Some(NmtState::Operational),
            Self::Stopped => Some(NmtState::Stopped),
        }
    }
}

/// How an emulated device mistreats its TPDOs (fault injection).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum TpdoFault {
    #[default]
    Normal,
    /// TPDOs are not sent at all.
    Drop,
    /// TPDOs go out `delay_ns` after the SYNC (on the first `on_tick` past that); a cycle still
    /// pending when the next SYNC comes is flushed first, so nothing is reordered.
    Delay { delay_ns: u64 },
}

/// Counters of an emulated device, for the simulator's status.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct DeviceCounters {
    /// Frames addressed to this device that did not decode (wrong DLC, bad SDO command, …).
    pub malformed: u32,
    pub sdo_requests: u32,
    pub sdo_aborts_sent: u32,
    pub emcy_sent: u32,
    pub heartbeats_sent: u32,
    pub tpdos_sent: u32,
    pub tpdos_dropped: u32,
    /// Frames for this device that its NMT state does not allow (PDO in pre-operational, …).
    pub ignored: u32,
}

/// What an NMT command did, so the application part can react (reset its objects, stop).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum NmtEffect {
    None,
    /// Left Operational (stop, pre-operational, reset): PDO exchange ends.
    LeftOperational,
    ResetNode,
    ResetCommunication,
}

/// Communication errors a device keeps track of, for EMCY and the error register.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub(crate) struct ActiveErrors {
    pub heartbeat: bool,
    pub rpdo: bool,
    pub pdo_length: bool,
    /// An application fault code (drive fault injection).
    pub fault: Option<u16>,
}

impl ActiveErrors {
    pub fn any(&self) -> bool {
        self.heartbeat || self.rpdo || self.pdo_length || self.fault.is_some()
    }
    pub fn register(&self) -> u8 {
        let mut r = 0;
        if self.heartbeat || self.rpdo || self.pdo_length {
            r |= error_register::COMMUNICATION | error_register::GENERIC;
        }
        if let Some(code) = self.fault {
            r |= error_register::GENERIC | register_bits_for(code);
        }
        r
    }
}

/// Error register bit of an error code class (CiA 301 table 21).
pub(crate) const fn register_bits_for(code: u16) -> u8 {
    match code >> 12 {
        0x2 => error_register::CURRENT,
        0x3 => error_register::VOLTAGE,
        0x4 => error_register::TEMPERATURE,
        0x8 => error_register::COMMUNICATION,
        0x6 | 0x7 | 0xF => error_register::PROFILE,
        0xFF => error_register::MANUFACTURER,
        _ => 0,
    }
}

/// A device's PDOs at power-on and after reset communication (0x14xx/0x16xx/0x18xx/0x1Axx),
/// and which of its objects a master may map.
#[derive(Debug, Clone, Copy)]
pub(crate) struct PdoLayout {
    pub tpdo_maps: [&'static [u32]; 2],
    /// `None` for a device without RPDO (the IMU).
    pub rpdo1_map: Option<&'static [u32]>,
    /// The length in bits of an object that may be mapped in a direction, `None` otherwise.
    pub object_bits: fn(ObjAddr, Direction) -> Option<u8>,
    /// The mapping is fixed (`--locked-mapping`): writes of other values are refused as
    /// read only, as a drive configured once and locked does.
    pub locked: bool,
}

impl PdoLayout {
    fn tpdos(&self, id: NodeId) -> [PdoParams; 2] {
        [
            PdoParams::new(cob::TPDO1 + u16::from(id.get()), self.tpdo_maps[0]),
            PdoParams::new(cob::TPDO2 + u16::from(id.get()), self.tpdo_maps[1]),
        ]
    }

    fn rpdo1(&self, id: NodeId) -> Option<PdoParams> {
        self.rpdo1_map
            .map(|m| PdoParams::new(cob::RPDO1 + u16::from(id.get()), m))
    }
}

/// The identity strings of a device (VISIBLE_STRING, read-only), served by segmented upload
/// when longer than 4 bytes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DeviceStrings {
    /// 0x1008 manufacturer device name.
    pub name: &'static str,
    /// 0x1009 manufacturer hardware version.
    pub hardware: &'static str,
    /// 0x100A manufacturer software version.
    pub software: &'static str,
}

impl DeviceStrings {
    /// porter's emulated device called `name`, with the emulator's hardware and software
    /// versions.
    pub const fn emulated(name: &'static str) -> Self {
        Self {
            name,
            hardware: od::EMULATED_HARDWARE_VERSION,
            software: od::EMULATED_SOFTWARE_VERSION,
        }
    }

    /// The string object at `addr`: `None` when `addr` is not one of them.
    fn get(&self, addr: ObjAddr) -> Option<Result<&'static [u8], AbortCode>> {
        let s = match addr.index {
            od::DEVICE_NAME => self.name,
            od::HARDWARE_VERSION => self.hardware,
            od::SOFTWARE_VERSION => self.software,
            _ => return None,
        };
        Some(if addr.sub == 0 {
            Ok(s.as_bytes())
        } else {
            Err(AbortCode::NO_SUBINDEX)
        })
    }
}

/// How long the server waits for the client's next segment before it aborts with 0x05040000
/// (CANopenNode's default SDO server timeout).
pub const SDO_SERVER_TIMEOUT_NS: u64 = 1_000_000_000;

/// The SDO server's transfer in progress: one at a time (CiA 301), none for an expedited one.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Transfer {
    Idle,
    /// Uploading `bytes[pos..]`; the next upload segment request must carry `toggle`.
    Upload {
        addr: ObjAddr,
        bytes: &'static [u8],
        pos: usize,
        toggle: bool,
    },
    /// Collecting a download to `addr` (its `size`, if the client indicated it); the next
    /// segment must carry `toggle`. Every writable object has at most 4 bytes, so 4 bytes
    /// hold any download that can succeed.
    Download {
        addr: ObjAddr,
        size: Option<u32>,
        buf: [u8; 4],
        len: u8,
        toggle: bool,
    },
}

/// The segmented-transfer state of a device's SDO server (CiA 301 §7.2.4.3).
///
/// Refused with an abort, after which the server is idle again: a segment whose toggle bit
/// did not alternate (0x05030000), a segment request with no transfer of its kind in progress
/// (0x05040001), a download longer than the object or than the size its initiate indicated
/// (0x06070010), and a client silent for [`SDO_SERVER_TIMEOUT_NS`] mid-transfer (0x05040000).
/// A new initiate while a transfer is in progress starts over (the client gave the old one up);
/// a client's abort ends the transfer without an answer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct SdoServer {
    transfer: Transfer,
    deadline_ns: u64,
}

impl SdoServer {
    const fn new() -> Self {
        Self {
            transfer: Transfer::Idle,
            deadline_ns: 0,
        }
    }

    /// The object of the transfer in progress (for aborts), 0x0000:00 when idle.
    fn addr(&self) -> ObjAddr {
        match self.transfer {
            Transfer::Idle => ObjAddr::new(0, 0),
            Transfer::Upload { addr, .. } | Transfer::Download { addr, .. } => addr,
        }
    }

    fn abort(&mut self, code: AbortCode) -> SdoResponse {
        let addr = self.addr();
        self.transfer = Transfer::Idle;
        SdoResponse::Abort { addr, code }
    }

    /// The next upload segment (toggle checked).
    fn upload_segment(&mut self, toggle: bool, now_ns: u64) -> SdoResponse {
        let Transfer::Upload {
            addr,
            bytes,
            pos,
            toggle: want,
        } = self.transfer
        else {
            return self.abort(AbortCode::BAD_COMMAND);
        };
        if toggle != want {
            return self.abort(AbortCode::TOGGLE);
        }
        let end = (pos + Segment::CAPACITY).min(bytes.len());
        let last = end == bytes.len();
        self.transfer = if last {
            Transfer::Idle
        } else {
            Transfer::Upload {
                addr,
                bytes,
                pos: end,
                toggle: !toggle,
            }
        };
        self.deadline_ns = now_ns.saturating_add(SDO_SERVER_TIMEOUT_NS);
        SdoResponse::UploadSegment {
            toggle,
            last,
            data: Segment::new(&bytes[pos..end]),
        }
    }

    /// A download segment (toggle and length checked). `Ok(Some(..))` is the whole download,
    /// to be written; `Ok(None)` means more segments come.
    fn download_segment(
        &mut self,
        toggle: bool,
        last: bool,
        data: Segment,
        now_ns: u64,
    ) -> Result<Option<(ObjAddr, SdoData)>, SdoResponse> {
        let Transfer::Download {
            addr,
            size,
            mut buf,
            len,
            toggle: want,
        } = self.transfer
        else {
            return Err(self.abort(AbortCode::BAD_COMMAND));
        };
        if toggle != want {
            return Err(self.abort(AbortCode::TOGGLE));
        }
        let n = usize::from(len) + data.bytes().len();
        if n > buf.len() || size.is_some_and(|s| n as u64 > u64::from(s)) {
            return Err(self.abort(AbortCode::LENGTH_MISMATCH));
        }
        buf[usize::from(len)..n].copy_from_slice(data.bytes());
        self.deadline_ns = now_ns.saturating_add(SDO_SERVER_TIMEOUT_NS);
        if !last {
            self.transfer = Transfer::Download {
                addr,
                size,
                buf,
                len: n as u8,
                toggle: !toggle,
            };
            return Ok(None);
        }
        if n == 0 || size.is_some_and(|s| n as u64 != u64::from(s)) {
            return Err(self.abort(AbortCode::LENGTH_MISMATCH));
        }
        self.transfer = Transfer::Idle;
        Ok(Some((addr, SdoData::new(&buf[..n]))))
    }
}

/// Communication-profile part of a device.
#[derive(Debug, Clone)]
pub(crate) struct DeviceCore {
    pub id: NodeId,
    pub nmt: DeviceNmt,
    pub device_type: u32,
    pub vendor_id: u32,
    pub strings: DeviceStrings,
    pub layout: PdoLayout,
    /// TPDO1, TPDO2 as they are now (the layout's after reset communication, then as the
    /// master configured them).
    pub tpdo: [PdoParams; 2],
    /// RPDO1 as it is now; `None` for a device without RPDO.
    pub rpdo1: Option<PdoParams>,
    /// 0x1017 value after reset communication.
    pub default_heartbeat_ms: u16,
    pub hb_producer_ms: u16,
    next_hb_ns: u64,
    /// 0x1016:01 raw value (node << 16 | ms).
    pub consumer_entry: u32,
    /// Last heartbeat of the consumed node; `None` = monitoring not armed yet (CiA 301: it
    /// starts with the first heartbeat received after configuration).
    consumer_last_ns: Option<u64>,
    /// 0x1029:01.
    pub error_behaviour: u8,
    /// 0x1400:05 (RPDO1 deadline, ms; 0 = off).
    pub rpdo_timer_ms: u16,
    rpdo_last_ns: Option<u64>,
    pub errors: ActiveErrors,
    pub heartbeat_muted: bool,
    pub tpdo_fault: TpdoFault,
    pending: FrameBuf<4>,
    pending_release_ns: u64,
    sdo: SdoServer,
    pub counters: DeviceCounters,
}

impl DeviceCore {
    pub fn new(
        id: NodeId,
        device_type: u32,
        strings: DeviceStrings,
        default_heartbeat_ms: u16,
        layout: PdoLayout,
    ) -> Self {
        Self {
            id,
            nmt: DeviceNmt::Off,
            device_type,
            vendor_id: 0,
            strings,
            tpdo: layout.tpdos(id),
            rpdo1: layout.rpdo1(id),
            layout,
            default_heartbeat_ms,
            hb_producer_ms: default_heartbeat_ms,
            next_hb_ns: 0,
            consumer_entry: 0,
            consumer_last_ns: None,
            error_behaviour: 0,
            rpdo_timer_ms: 0,
            rpdo_last_ns: None,
            errors: ActiveErrors::default(),
            heartbeat_muted: false,
            tpdo_fault: TpdoFault::Normal,
            pending: FrameBuf::new(),
            pending_release_ns: 0,
            sdo: SdoServer::new(),
            counters: DeviceCounters::default(),
        }
    }

    /// Resets the communication objects to their defaults and sends the boot-up message.
    pub fn reset_communication<const N: usize>(&mut self, now_ns: u64, out: &mut FrameBuf<N>) {
        self.tpdo = self.layout.tpdos(self.id);
        self.rpdo1 = self.layout.rpdo1(self.id);
        self.hb_producer_ms = self.default_heartbeat_ms;
        self.consumer_entry = 0;
        self.consumer_last_ns = None;
        self.error_behaviour = 0;
        self.rpdo_timer_ms = 0;
        self.rpdo_last_ns = None;
        self.errors.heartbeat = false;
        self.errors.rpdo = false;
        self.errors.pdo_length = false;
        self.pending.clear();
        self.sdo = SdoServer::new();
        self.nmt = DeviceNmt::PreOperational;
        out.push(encode_bootup(self.id));
        self.next_hb_ns = now_ns.saturating_add(ms_to_ns(self.hb_producer_ms));
    }

    pub fn power_off(&mut self) {
        self.nmt = DeviceNmt::Off;
        self.pending.clear();
        self.sdo = SdoServer::new();
    }

    pub fn is_on(&self) -> bool {
        self.nmt != DeviceNmt::Off
    }

    /// Applies an NMT command addressed to this node.
    pub fn on_nmt<const N: usize>(
        &mut self,
        cmd: NmtCommand,
        now_ns: u64,
        out: &mut FrameBuf<N>,
    ) -> NmtEffect {
        let was_op = self.nmt == DeviceNmt::Operational;
        match cmd {
            NmtCommand::Start => {
                self.nmt = DeviceNmt::Operational;
                NmtEffect::None
            }
            NmtCommand::Stop => {
                self.nmt = DeviceNmt::Stopped;
                if was_op {
                    NmtEffect::LeftOperational
                } else {
                    NmtEffect::None
                }
            }
            NmtCommand::EnterPreOperational => {
                self.nmt = DeviceNmt::PreOperational;
                if was_op {
                    NmtEffect::LeftOperational
                } else {
                    NmtEffect::None
                }
            }
            NmtCommand::ResetNode => {
                self.reset_communication(now_ns, out);
                NmtEffect::ResetNode
            }
            NmtCommand::ResetCommunication => {
                self.reset_communication(now_ns, out);
                NmtEffect::ResetCommunication
            }
        }
    }

    /// Heartbeat producer: emits when due (unless muted by fault injection).
    pub fn tick_heartbeat<const N: usize>(&mut self, now_ns: u64, out: &mut FrameBuf<N>) {
        let Some(state) = self.nmt.heartbeat_state() else {
            return;
        };
        if self.hb_producer_ms == 0 || now_ns < self.next_hb_ns {
            return;
        }
        let period = ms_to_ns(self.hb_producer_ms);
        // Catch up without a burst if the caller ticked late.
        self.next_hb_ns = self
            .next_hb_ns
            .saturating_add(period)
            .max(now_ns.saturating_add(period / 2));
        if !self.heartbeat_muted {
            out.push(encode_heartbeat(self.id, state));
            self.counters.heartbeats_sent = self.counters.heartbeats_sent.saturating_add(1);
        }
    }

    /// The consumed node and its time, if configured (0x1016:01 with node ≠ 0 and time ≠ 0).
    pub fn consumer(&self) -> Option<(u8, u16)> {
        let node = ((self.consumer_entry >> 16) & 0xFF) as u8;
        let ms = (self.consumer_entry & 0xFFFF) as u16;
        (node != 0 && ms != 0).then_some((node, ms))
    }

    /// A heartbeat (any state) of `node` was seen. Returns true when it ends a consumer error.
    pub fn on_heartbeat(&mut self, node: NodeId, now_ns: u64) -> bool {
        match self.consumer() {
            Some((n, _)) if n == node.get() => {
                self.consumer_last_ns = Some(now_ns);
                core::mem::take(&mut self.errors.heartbeat)
            }
            _ => false,
        }
    }

    /// True exactly once when the consumed heartbeat has been silent for longer than its time.
    pub fn check_consumer(&mut self, now_ns: u64) -> bool {
        let (Some((_, ms)), Some(last)) = (self.consumer(), self.consumer_last_ns) else {
            return false;
        };
        if !self.errors.heartbeat && now_ns.saturating_sub(last) > ms_to_ns(ms) {
            self.errors.heartbeat = true;
            return true;
        }
        false
    }

    /// An RPDO arrived. Returns true when it ends an RPDO-timeout error.
    pub fn on_rpdo(&mut self, now_ns: u64) -> bool {
        self.rpdo_last_ns = Some(now_ns);
        self.errors.pdo_length = false;
        core::mem::take(&mut self.errors.rpdo)
    }

    /// True exactly once when RPDO1 has been missing for longer than 0x1400:05.
    pub fn check_rpdo(&mut self, now_ns: u64) -> bool {
        let Some(last) = self.rpdo_last_ns else {
            return false;
        };
        if self.rpdo_timer_ms != 0
            && !self.errors.rpdo
            && now_ns.saturating_sub(last) > ms_to_ns(self.rpdo_timer_ms)
        {
            self.errors.rpdo = true;
            return true;
        }
        false
    }

    /// CiA 301 error behaviour (0x1029:01) on a communication error.
    pub fn apply_error_behaviour(&mut self) -> NmtEffect {
        let was_op = self.nmt == DeviceNmt::Operational;
        match self.error_behaviour {
            1 => return NmtEffect::None,
            2 => self.nmt = DeviceNmt::Stopped,
            _ if was_op => self.nmt = DeviceNmt::PreOperational,
            _ => {}
        }
        if was_op {
            NmtEffect::LeftOperational
        } else {
            NmtEffect::None
        }
    }

    /// Sends an EMCY (not in Stopped, as CiA 301 has it) with the current error register.
    pub fn emcy<const N: usize>(&mut self, code: u16, vendor: [u8; 5], out: &mut FrameBuf<N>) {
        if matches!(self.nmt, DeviceNmt::PreOperational | DeviceNmt::Operational) {
            out.push(encode_emcy(
                self.id,
                &Emcy {
                    code,
                    register: self.errors.register(),
                    vendor,
                },
            ));
            self.counters.emcy_sent = self.counters.emcy_sent.saturating_add(1);
        }
    }

    /// Sends "error reset" when the last active error went away.
    pub fn emcy_if_clear<const N: usize>(&mut self, out: &mut FrameBuf<N>) {
        if !self.errors.any() {
            self.emcy(od::emcy_code::NO_ERROR, [0; 5], out);
        }
    }

    /// This SYNC's TPDOs: each valid one packed from its mapping, the objects read by
    /// `value`.
    pub fn tpdo_frames(&self, value: impl Fn(ObjAddr) -> Option<SdoData>) -> FrameBuf<2> {
        let mut frames = FrameBuf::new();
        for p in self.tpdo.iter().filter(|p| p.valid()) {
            let mut buf = [0; 8];
            let n = p.pack(&mut buf, &value);
            // The mapping holds at most 64 bits, so the frame always builds.
            if let Ok(f) = CanFrame::new(p.can_id(), &buf[..n]) {
                frames.push(f);
            }
        }
        frames
    }

    /// Sends one cycle's TPDOs, subject to fault injection.
    pub fn send_tpdos<const N: usize>(
        &mut self,
        now_ns: u64,
        frames: &[CanFrame],
        out: &mut FrameBuf<N>,
    ) {
        // A delayed cycle still pending goes out first so the order is kept.
        self.flush_pending(out);
        match self.tpdo_fault {
            TpdoFault::Normal => {
                for f in frames {
                    out.push(*f);
                }
                self.counters.tpdos_sent =
                    self.counters.tpdos_sent.saturating_add(frames.len() as u32);
            }
            TpdoFault::Drop => {
                self.counters.tpdos_dropped = self
                    .counters
                    .tpdos_dropped
                    .saturating_add(frames.len() as u32);
            }
            TpdoFault::Delay { delay_ns } => {
                for f in frames {
                    self.pending.push(*f);
                }
                self.pending_release_ns = now_ns.saturating_add(delay_ns);
            }
        }
    }

    /// Releases delayed TPDOs whose time has come.
    pub fn tick_pending<const N: usize>(&mut self, now_ns: u64, out: &mut FrameBuf<N>) {
        if !self.pending.is_empty() && now_ns >= self.pending_release_ns {
            self.flush_pending(out);
        }
    }

    fn flush_pending<const N: usize>(&mut self, out: &mut FrameBuf<N>) {
        for f in self.pending.iter() {
            out.push(*f);
        }
        self.counters.tpdos_sent = self
            .counters
            .tpdos_sent
            .saturating_add(self.pending.len() as u32);
        self.pending.clear();
    }

    /// Serves the communication-profile objects; `None` when the object is not one of them.
    pub fn read_comm(&self, addr: ObjAddr) -> Option<Result<SdoData, AbortCode>> {
        let r = match (addr.index, addr.sub) {
            (od::DEVICE_TYPE, 0) => Ok(SdoData::u32(self.device_type)),
            (od::ERROR_REGISTER, 0) => Ok(SdoData::u8(self.errors.register())),
            (od::CONSUMER_HEARTBEAT_TIME, 0) => Ok(SdoData::u8(1)),
            (od::CONSUMER_HEARTBEAT_TIME, 1) => Ok(SdoData::u32(self.consumer_entry)),
            (od::PRODUCER_HEARTBEAT_TIME, 0) => Ok(SdoData::u16(self.hb_producer_ms)),
            (od::IDENTITY, 0) => Ok(SdoData::u8(1)),
            (od::IDENTITY, 1) => Ok(SdoData::u32(self.vendor_id)),
            (od::ERROR_BEHAVIOUR, 0) => Ok(SdoData::u8(1)),
            (od::ERROR_BEHAVIOUR, 1) => Ok(SdoData::u8(self.error_behaviour)),
            (od::RPDO1_COMM, s) if self.rpdo1.is_some() => match s {
                0 => Ok(SdoData::u8(5)),
                5 => Ok(SdoData::u16(self.rpdo_timer_ms)),
                s => self
                    .rpdo1
                    .and_then(|p| p.read_comm(s))
                    .ok_or(AbortCode::NO_SUBINDEX),
            },
            (od::TPDO1_COMM | od::TPDO2_COMM, s) => match s {
                0 => Ok(SdoData::u8(2)),
                s => self.tpdo[usize::from(addr.index - od::TPDO1_COMM)]
                    .read_comm(s)
                    .ok_or(AbortCode::NO_SUBINDEX),
            },
            (od::RPDO1_MAP, s) => match &self.rpdo1 {
                Some(p) => p.read_map(s),
                None => return None,
            },
            (od::TPDO1_MAP | od::TPDO2_MAP, s) => {
                self.tpdo[usize::from(addr.index - od::TPDO1_MAP)].read_map(s)
            }
            (od::DEVICE_TYPE | od::ERROR_REGISTER | od::PRODUCER_HEARTBEAT_TIME, _)
            | (od::CONSUMER_HEARTBEAT_TIME | od::IDENTITY | od::ERROR_BEHAVIOUR, _) => {
                Err(AbortCode::NO_SUBINDEX)
            }
            _ => return None,
        };
        Some(r)
    }

    /// Writes the communication-profile objects; `None` when the object is not one of them.
    /// The PDO parameters follow the rules of [`crate::mapping`] (unless the layout is
    /// locked). Read-only objects accept a write of their current value (a master that
    /// "configures" a locked mapping succeeds), anything else is refused with 0x06010002.
    pub fn write_comm(
        &mut self,
        addr: ObjAddr,
        data: SdoData,
        now_ns: u64,
    ) -> Option<Result<(), AbortCode>> {
        let r = match (addr.index, addr.sub) {
            (od::CONSUMER_HEARTBEAT_TIME, 1) => len_is(data, 4).and_then(|()| {
                let v = data.as_u32();
                if v >> 24 != 0 || ((v >> 16) & 0xFF) > 127 {
                    return Err(AbortCode::VALUE_RANGE);
                }
                self.consumer_entry = v;
                self.consumer_last_ns = None;
                self.errors.heartbeat = false;
                Ok(())
            }),
            (od::PRODUCER_HEARTBEAT_TIME, 0) => len_is(data, 2).map(|()| {
                self.hb_producer_ms = data.as_u32() as u16;
                self.next_hb_ns = now_ns.saturating_add(ms_to_ns(self.hb_producer_ms));
            }),
            (od::ERROR_BEHAVIOUR, 1) => len_is(data, 1).and_then(|()| {
                let v = data.as_u32() as u8;
                if v > 2 {
                    return Err(AbortCode::VALUE_RANGE);
                }
                self.error_behaviour = v;
                Ok(())
            }),
            (od::RPDO1_COMM, 5) if self.rpdo1.is_some() => len_is(data, 2).map(|()| {
                self.rpdo_timer_ms = data.as_u32() as u16;
                self.rpdo_last_ns = None;
                self.errors.rpdo = false;
            }),
            (od::RPDO1_COMM, s @ (1 | 2)) if !self.layout.locked => {
                self.rpdo1.as_mut()?.write_comm(s, data)
            }
            (od::TPDO1_COMM | od::TPDO2_COMM, s @ (1 | 2)) if !self.layout.locked => {
                self.tpdo[usize::from(addr.index - od::TPDO1_COMM)].write_comm(s, data)
            }
            (od::RPDO1_MAP, s) if !self.layout.locked => {
                let bits = self.layout.object_bits;
                self.rpdo1
                    .as_mut()?
                    .write_map(s, data, Direction::Receive, bits)
            }
            (od::TPDO1_MAP | od::TPDO2_MAP, s) if !self.layout.locked => {
                let bits = self.layout.object_bits;
                self.tpdo[usize::from(addr.index - od::TPDO1_MAP)].write_map(
                    s,
                    data,
                    Direction::Transmit,
                    bits,
                )
            }
            _ => match self.read_comm(addr)? {
                Err(e) => Err(e),
                Ok(cur) if cur.len() == data.len() && cur.as_u32() == data.as_u32() => Ok(()),
                Ok(cur) if cur.len() != data.len() => Err(AbortCode::LENGTH_MISMATCH),
                Ok(_) => Err(AbortCode::READ_ONLY),
            },
        };
        Some(r)
    }

    /// Reads an object of at most 4 bytes: the communication objects, then the application's.
    fn read_small<A: AppObjects + ?Sized>(
        &self,
        app: &A,
        addr: ObjAddr,
    ) -> Result<SdoData, AbortCode> {
        self.read_comm(addr).unwrap_or_else(|| app.read(addr))
    }

    /// Writes an object: the identity strings are read only, then the communication objects,
    /// then the application's.
    fn write_any<A: AppObjects + ?Sized>(
        &mut self,
        app: &mut A,
        addr: ObjAddr,
        data: SdoData,
        now_ns: u64,
    ) -> Result<(), AbortCode> {
        if let Some(r) = self.strings.get(addr) {
            return r.and(Err(AbortCode::READ_ONLY));
        }
        self.write_comm(addr, data, now_ns)
            .unwrap_or_else(|| app.write(addr, data, now_ns))
    }

    /// Runs one SDO request through the server: an expedited transfer at once, a segmented
    /// one step by step ([`SdoServer`]). `None` when no answer is due (a client's abort).
    pub fn serve_sdo<A: AppObjects + ?Sized>(
        &mut self,
        app: &mut A,
        req: SdoRequest,
        now_ns: u64,
    ) -> Option<SdoResponse> {
        self.counters.sdo_requests = self.counters.sdo_requests.saturating_add(1);
        let deadline = now_ns.saturating_add(SDO_SERVER_TIMEOUT_NS);
        let resp = match req {
            SdoRequest::Upload { addr } => {
                // A new initiate ends whatever transfer was in progress.
                self.sdo.transfer = Transfer::Idle;
                match self.strings.get(addr) {
                    Some(Ok(bytes)) if bytes.len() > 4 => {
                        self.sdo.transfer = Transfer::Upload {
                            addr,
                            bytes,
                            pos: 0,
                            toggle: false,
                        };
                        self.sdo.deadline_ns = deadline;
                        SdoResponse::UploadSegmented {
                            addr,
                            size: Some(bytes.len() as u32),
                        }
                    }
                    Some(Ok(bytes)) => SdoResponse::Upload {
                        addr,
                        data: SdoData::new(bytes),
                    },
                    Some(Err(code)) => SdoResponse::Abort { addr, code },
                    None => match self.read_small(app, addr) {
                        Ok(data) => SdoResponse::Upload { addr, data },
                        Err(code) => SdoResponse::Abort { addr, code },
                    },
                }
            }
            SdoRequest::UploadSegment { toggle } => self.sdo.upload_segment(toggle, now_ns),
            SdoRequest::Download { addr, data } => {
                self.sdo.transfer = Transfer::Idle;
                match self.write_any(app, addr, data, now_ns) {
                    Ok(()) => SdoResponse::DownloadAck { addr },
                    Err(code) => SdoResponse::Abort { addr, code },
                }
            }
            SdoRequest::DownloadSegmented { addr, size } => {
                self.sdo.transfer = Transfer::Idle;
                // The object must exist, and a size indicated must be its length; a
                // read-only one is refused when the data has come (as an expedited write).
                let cur = match self.strings.get(addr) {
                    Some(r) => r.and(Err(AbortCode::READ_ONLY)),
                    None => self.read_small(app, addr).map(|d| d.len()),
                };
                match cur {
                    Err(code) => SdoResponse::Abort { addr, code },
                    Ok(len) if size.is_some_and(|s| s != u32::from(len)) => SdoResponse::Abort {
                        addr,
                        code: AbortCode::LENGTH_MISMATCH,
                    },
                    Ok(_) => {
                        self.sdo.transfer = Transfer::Download {
                            addr,
                            size,
                            buf: [0; 4],
                            len: 0,
                            toggle: false,
                        };
                        self.sdo.deadline_ns = deadline;
                        SdoResponse::DownloadAck { addr }
                    }
                }
            }
            SdoRequest::DownloadSegment { toggle, last, data } => {
                match self.sdo.download_segment(toggle, last, data, now_ns) {
                    Err(abort) => abort,
                    Ok(None) => SdoResponse::DownloadSegmentAck { toggle },
                    Ok(Some((addr, data))) => match self.write_any(app, addr, data, now_ns) {
                        Ok(()) => SdoResponse::DownloadSegmentAck { toggle },
                        Err(code) => SdoResponse::Abort { addr, code },
                    },
                }
            }
            SdoRequest::Abort { .. } => {
                self.sdo.transfer = Transfer::Idle;
                return None;
            }
        };
        if matches!(resp, SdoResponse::Abort { .. }) {
            self.counters.sdo_aborts_sent = self.counters.sdo_aborts_sent.saturating_add(1);
        }
        Some(resp)
    }

    /// The SDO server's timeout: a segmented transfer whose client went silent is aborted
    /// (0x05040000).
    pub fn tick_sdo<const N: usize>(&mut self, now_ns: u64, out: &mut FrameBuf<N>) {
        if self.sdo.transfer != Transfer::Idle && now_ns >= self.sdo.deadline_ns {
            let resp = self.sdo.abort(AbortCode::TIMEOUT);
            out.push(encode_sdo_response(self.id, &resp));
            self.counters.sdo_aborts_sent = self.counters.sdo_aborts_sent.saturating_add(1);
        }
    }

    /// An SDO server answers a command it does not understand (a block transfer) with an
    /// abort, which also ends a transfer in progress; the other decode errors get no answer.
    pub fn abort_malformed_sdo<const N: usize>(
        &mut self,
        e: &DecodeError,
        f: &CanFrame,
        out: &mut FrameBuf<N>,
    ) {
        if !matches!(e, DecodeError::BadSdoCommand { .. }) {
            return;
        }
        self.sdo.transfer = Transfer::Idle;
        let d = f.raw_data();
        let addr = ObjAddr::new(u16::from_le_bytes([d[1], d[2]]), d[3]);
        out.push(encode_sdo_response(
            self.id,
            &SdoResponse::Abort {
                addr,
                code: AbortCode::BAD_COMMAND,
            },
        ));
        self.counters.sdo_aborts_sent = self.counters.sdo_aborts_sent.saturating_add(1);
    }

    pub fn count_malformed(&mut self) {
        self.counters.malformed = self.counters.malformed.saturating_add(1);
    }

    pub fn count_ignored(&mut self) {
        self.counters.ignored = self.counters.ignored.saturating_add(1);
    }
}

/// Application objects of a device (the 0x2000.. and 0x6000.. areas).
pub(crate) trait AppObjects {
    fn read(&self, addr: ObjAddr) -> Result<SdoData, AbortCode>;
    fn write(&mut self, addr: ObjAddr, data: SdoData, now_ns: u64) -> Result<(), AbortCode>;
}

/// An expedited write must carry exactly the object's size.
pub(crate) fn len_is(data: SdoData, n: u8) -> Result<(), AbortCode> {
    if data.len() == n {
        Ok(())
    } else {
        Err(AbortCode::LENGTH_MISMATCH)
    }
}

pub(crate) const fn ms_to_ns(ms: u16) -> u64 {
    ms as u64 * 1_000_000
}
