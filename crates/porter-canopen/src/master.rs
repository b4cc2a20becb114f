//! The CANopen master of canio as a pure state machine: boot (boot-up wait, SDO configuration,
//! NMT start), the CiA 402 walk to Operation enabled, the cyclic exchange (SYNC, RPDOs, TPDO
//! decode into one [`SensorCycle`] per SYNC), heartbeat production and consumption, EMCY, and
//! the quick-stop policy with its explicit reset.
//!
//! The shell calls [`Master::on_frame`] for every received frame, [`Master::on_tick`] at least
//! once per SYNC period (it emits SYNC when due), [`Master::set_command`] with each new torque
//! command, and drains [`Master::pop_event`]. Nothing here allocates after [`Master::new`].
//!
//! Quick-stop policy: a stale command, a drive in Fault, a drive that left Operation enabled
//! on its own, a lost heartbeat or TPDO stream, a node that rebooted or left Operational, bus-off,
//! or [`Master::request_quick_stop`] latch a quick stop (a lost heartbeat, TPDO stream or a
//! reboot only once the drives have been enabled: before, they hold the enable until they
//! clear, see `Master::latch_liveness`): every started drive gets the quick-stop
//! controlword (0x0002) and zero torque. The latch holds until [`Master::request_reset`], which is
//! refused while a cause remains; it resets faults with a rising edge of bit 7, checks that each
//! drive really left Fault, and only then lets the walk enable the drives again.

use crate::cia402::{State, cw};
use crate::codec::{
    DecodeError, Emcy, Message, NmtCommand, NmtState, decode_message, encode_heartbeat, encode_nmt,
    encode_sync,
};
use crate::frame::{CanFrame, FrameBuf, NodeId};
use crate::od::{self, ObjAddr};
use crate::pdo::{DriveRpdo1, DriveTpdo1, DriveTpdo2, ImuTpdo1, ImuTpdo2, encode_drive_rpdo1};
use crate::scaling::{Axis, NodeRole, ParamsError, ProtocolParams};
use crate::sdo::{AbortCode, SdoData, SdoRequest, SdoResponse, encode_sdo_request};

/// Number of nodes the master manages: three drives and the IMU.
pub const NODE_COUNT: usize = 4;
/// Index of the IMU in the node arrays (drives are at [`Axis::index`]).
pub const IMU_SLOT: usize = 3;
/// Capacity of the event queue; older events are kept, newer ones counted as dropped.
pub const EVENT_CAPACITY: usize = 64;

/// Master timing and policy (what only canio needs to know).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MasterConfig {
    /// How long a node may stay silent before it gets an NMT reset communication (and again
    /// after each reset).
    pub bootup_wait_ms: u32,
    /// SDO response timeout.
    pub sdo_timeout_ms: u32,
    /// Retries of a timed-out SDO before the node's boot starts over.
    pub sdo_retries: u8,
    /// From the first tick, the time by which every drive should be in Operation enabled;
    /// past it [`MasterEvent::BootOverdue`] is reported (the boot keeps trying).
    pub boot_timeout_ms: u32,
    /// Heartbeat consumer time for every node (their producer time is
    /// `ProtocolParams::node_heartbeat_ms`).
    pub node_heartbeat_timeout_ms: u32,
    /// SYNC cycles without a new command after which the command is stale.
    pub command_stale_cycles: u32,
    /// Consecutive SYNC cycles without a node's TPDO1 after which its PDOs count as lost.
    pub tpdo_missing_cycles: u32,
    /// Cycles a drive may stay in Fault after the rising edge of bit 7 before the reset is
    /// declared failed.
    pub fault_reset_timeout_cycles: u32,
}

impl Default for MasterConfig {
    fn default() -> Self {
        Self {
            bootup_wait_ms: 1000,
            sdo_timeout_ms: 50,
            sdo_retries: 3,
            boot_timeout_ms: 5000,
            node_heartbeat_timeout_ms: 125,
            command_stale_cycles: 10,
            tpdo_missing_cycles: 5,
            fault_reset_timeout_cycles: 50,
        }
    }
}

/// One SDO transfer of the boot configuration.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SdoStep {
    /// Expedited download.
    Write { addr: ObjAddr, data: SdoData },
    /// Upload, and require `value & mask == expected` (checks the drive matches the config).
    Check {
        addr: ObjAddr,
        expected: u32,
        mask: u32,
    },
}

impl SdoStep {
    pub const fn addr(&self) -> ObjAddr {
        match *self {
            Self::Write { addr, .. } | Self::Check { addr, .. } => addr,
        }
    }
}

fn check(index: u16, sub: u8, expected: u32) -> SdoStep {
    SdoStep::Check {
        addr: ObjAddr::new(index, sub),
        expected,
        mask: u32::MAX,
    }
}

fn write(index: u16, sub: u8, data: SdoData) -> SdoStep {
    SdoStep::Write {
        addr: ObjAddr::new(index, sub),
        data,
    }
}

fn check_map(steps: &mut Vec<SdoStep>, index: u16, map: &[u32]) {
    steps.push(check(index, 0, map.len() as u32));
    for (i, &e) in map.iter().enumerate() {
        steps.push(check(index, i as u8 + 1, e));
    }
}

/// The SDO transfers the master performs on a node after its boot-up, in order. The PDO
/// mapping is checked, not written (see docs/can-protocol.md); the safety objects are
/// written last, right before NMT start, so a drive is never started half-configured.
pub fn boot_sequence(params: &ProtocolParams, role: NodeRole) -> Vec<SdoStep> {
    let mut s = Vec::with_capacity(32);
    match role {
        NodeRole::Drive(axis) => {
            let d = params.drive(axis);
            s.push(SdoStep::Check {
                addr: ObjAddr::new(od::DEVICE_TYPE, 0),
                expected: 402,
                mask: 0xFFFF,
            });
            s.push(check(od::RATED_TORQUE, 0, d.rated_torque_mnm));
            s.push(check(od::POSITION_ENCODER_RESOLUTION, 1, d.counts_per_rev));
            s.push(check(od::POSITION_ENCODER_RESOLUTION, 2, 1));
            check_map(&mut s, od::TPDO1_MAP, &od::DRIVE_TPDO1_MAP);
            check_map(&mut s, od::TPDO2_MAP, &od::DRIVE_TPDO2_MAP);
            check_map(&mut s, od::RPDO1_MAP, &od::DRIVE_RPDO1_MAP);
            s.push(check(
                od::TPDO1_COMM,
                2,
                u32::from(od::TRANSMISSION_SYNC_EVERY),
            ));
            s.push(check(
                od::TPDO2_COMM,
                2,
                u32::from(od::TRANSMISSION_SYNC_EVERY),
            ));
            s.push(check(
                od::RPDO1_COMM,
                2,
                u32::from(od::TRANSMISSION_SYNC_EVERY),
            ));
            s.push(write(od::MODES_OF_OPERATION, 0, SdoData::i8(od::MODE_CST)));
            s.push(SdoStep::Check {
                addr: ObjAddr::new(od::MODES_OF_OPERATION_DISPLAY, 0),
                expected: od::MODE_CST as u32,
                mask: 0xFF,
            });
            s.push(write(
                od::QUICK_STOP_OPTION,
                0,
                SdoData::i16(od::QUICK_STOP_TO_DISABLED),
            ));
            s.push(write(
                od::ABORT_CONNECTION_OPTION,
                0,
                SdoData::i16(od::ABORT_CONNECTION_QUICK_STOP),
            ));
            s.push(write(
                od::ERROR_BEHAVIOUR,
                1,
                SdoData::u8(od::ERROR_BEHAVIOUR_NO_CHANGE),
            ));
            s.push(write(
                od::RPDO1_COMM,
                5,
                SdoData::u16(params.drive_rpdo_timeout_ms),
            ));
            let consumer = u32::from(params.master_node.get()) << 16
                | u32::from(params.drive_heartbeat_consumer_ms);
            s.push(write(
                od::CONSUMER_HEARTBEAT_TIME,
                1,
                SdoData::u32(consumer),
            ));
            s.push(write(
                od::PRODUCER_HEARTBEAT_TIME,
                0,
                SdoData::u16(params.node_heartbeat_ms),
            ));
        }
        NodeRole::Imu => {
            check_map(&mut s, od::TPDO1_MAP, &od::IMU_TPDO1_MAP);
            check_map(&mut s, od::TPDO2_MAP, &od::IMU_TPDO2_MAP);
            s.push(check(
                od::TPDO1_COMM,
                2,
                u32::from(od::TRANSMISSION_SYNC_EVERY),
            ));
            s.push(check(
                od::TPDO2_COMM,
                2,
                u32::from(od::TRANSMISSION_SYNC_EVERY),
            ));
            s.push(write(
                od::PRODUCER_HEARTBEAT_TIME,
                0,
                SdoData::u16(params.node_heartbeat_ms),
            ));
        }
        NodeRole::Master => {}
    }
    s
}

/// Where a node is in the boot.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NodePhase {
    /// No boot-up seen yet (silent nodes get an NMT reset communication every
    /// `bootup_wait_ms`).
    WaitingBootUp,
    /// Boot-up seen; SDO configuration in progress.
    Configuring,
    /// Configured and NMT-started by the master.
    Operational,
    /// The configuration was refused (abort or mismatch); waits for the node's next boot-up or
    /// [`Master::reboot`].
    Failed,
}

/// Why a node's configuration failed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BootFailure {
    SdoAbort {
        addr: ObjAddr,
        code: AbortCode,
    },
    /// A checked object differs from the configuration (wrong drive, wrong mapping, …).
    Mismatch {
        addr: ObjAddr,
        expected: u32,
        got: u32,
    },
    /// A check got a download acknowledge or similar nonsense.
    Protocol {
        addr: ObjAddr,
    },
}

/// Why the master quick-stopped the drives.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum QuickStopReason {
    CommandStale,
    DriveFault(NodeId),
    /// A drive left Operation enabled without being told to (it stopped itself).
    DriveStopped(NodeId),
    HeartbeatLost(NodeId),
    TpdoLost(NodeId),
    /// A started node sent a boot-up: it reset and lost its configuration.
    NodeRebooted(NodeId),
    /// A started node reports pre-operational or stopped.
    NodeNotOperational(NodeId),
    BusOff,
    /// [`Master::request_quick_stop`] (the safety state).
    Requested,
}

impl QuickStopReason {
    /// A stable small code for publishing (one bit per kind in [`MasterStatus::quick_stop_mask`]).
    pub const fn code(self) -> u8 {
        match self {
            Self::CommandStale => 1,
            Self::DriveFault(_) => 2,
            Self::DriveStopped(_) => 3,
            Self::HeartbeatLost(_) => 4,
            Self::TpdoLost(_) => 5,
            Self::NodeRebooted(_) => 6,
            Self::NodeNotOperational(_) => 7,
            Self::BusOff => 8,
            Self::Requested => 9,
        }
    }

    pub const fn node(self) -> Option<NodeId> {
        match self {
            Self::DriveFault(n)
            | Self::DriveStopped(n)
            | Self::HeartbeatLost(n)
            | Self::TpdoLost(n)
            | Self::NodeRebooted(n)
            | Self::NodeNotOperational(n) => Some(n),
            Self::CommandStale | Self::BusOff | Self::Requested => None,
        }
    }
}

/// What happened, for canio's log and status (drained with [`Master::pop_event`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum MasterEvent {
    BootUp {
        node: NodeId,
    },
    /// NMT reset communication sent to a node that was silent or alive without a boot-up.
    ResetCommunicationSent {
        node: NodeId,
    },
    /// Configuration done, NMT start sent.
    Started {
        node: NodeId,
    },
    BootFailed {
        node: NodeId,
        failure: BootFailure,
    },
    SdoRetry {
        node: NodeId,
        addr: ObjAddr,
        attempt: u8,
    },
    /// Retries exhausted: the node's boot starts over.
    SdoTimeout {
        node: NodeId,
        addr: ObjAddr,
    },
    HeartbeatLost {
        node: NodeId,
        silent_ns: u64,
    },
    HeartbeatRestored {
        node: NodeId,
    },
    /// A boot-up from a node that was configuring or started.
    UnexpectedBootUp {
        node: NodeId,
    },
    NotOperational {
        node: NodeId,
        state: NmtState,
    },
    TpdoLost {
        node: NodeId,
    },
    TpdoRestored {
        node: NodeId,
    },
    StateChanged {
        node: NodeId,
        from: Option<State>,
        to: Option<State>,
    },
    Emcy {
        node: NodeId,
        emcy: Emcy,
    },
    /// The quick-stop latch got a new kind of reason (the first one is the latch's reason).
    QuickStop {
        reason: QuickStopReason,
    },
    /// The latch was cleared by a reset; the walk re-enables the drives.
    ResetDone,
    /// A drive stayed in Fault after the fault reset; the reset was abandoned.
    FaultResetFailed {
        node: NodeId,
    },
    /// Every drive reached Operation enabled.
    AllEnabled {
        at_ns: u64,
    },
    BootOverdue,
    BusOff,
    BusErrorPassive,
    BusRestarted,
    /// on_tick came later than a whole SYNC period; SYNC was rescheduled.
    SyncOverrun {
        late_ns: u64,
    },
}

/// Bus conditions the shell reports (from SocketCAN error frames and interface state).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BusEvent {
    ErrorFrame,
    ErrorPassive,
    BusOff,
    /// The interface is up again (re-opened or recovered from bus-off): every node is rebooted.
    Restarted,
}

/// Counters canio publishes. All saturate.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Counters {
    pub rx_frames: u32,
    pub tx_frames: u32,
    /// From a known node but not decodable (wrong DLC, bad content, function not in catalogue).
    pub malformed: u32,
    /// From an unknown node or outside the pre-defined connection set.
    pub unknown_id: u32,
    /// A master's own frame seen on the bus (NMT, SYNC, RPDO, SDO request, our heartbeat id).
    pub unexpected: u32,
    /// Drive statuswords that match no CiA 402 state.
    pub bad_statusword: u32,
    pub sdo_aborts: u32,
    pub sdo_timeouts: u32,
    pub sdo_retries: u32,
    /// SDO responses that match no pending request.
    pub sdo_unexpected: u32,
    pub emcy: u32,
    pub heartbeat_losses: u32,
    pub tpdo_losses: u32,
    pub error_frames: u32,
    pub error_passive: u32,
    pub bus_off: u32,
    pub sync_sent: u64,
    pub sync_overruns: u32,
    pub incomplete_cycles: u32,
    pub quick_stops: u32,
    pub commands_rejected: u32,
    pub events_dropped: u32,
    pub tx_overflow: u32,
}

/// Per-node status canio publishes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NodeStatus {
    pub node: NodeId,
    pub role: NodeRole,
    pub phase: NodePhase,
    /// Last NMT state the node's heartbeat reported.
    pub nmt: Option<NmtState>,
    pub heartbeat_age_ns: Option<u64>,
    pub heartbeat_lost: bool,
    /// Drives: last statusword and its state (`None` before the first TPDO1 or if invalid).
    pub statusword: Option<u16>,
    pub state: Option<State>,
    pub tpdo_lost: bool,
    pub missed_cycles: u32,
    pub emcy_count: u32,
    pub last_emcy: Option<Emcy>,
    pub sdo_aborts: u32,
    pub bootup_resets: u32,
    pub malformed: u32,
    pub failure: Option<BootFailure>,
    /// SDO steps done of the boot sequence.
    pub config_step: u16,
}

/// Whole-bus status.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MasterStatus {
    pub nodes: [NodeStatus; NODE_COUNT],
    /// The first reason of the active quick-stop latch.
    pub quick_stop: Option<QuickStopReason>,
    /// One bit per [`QuickStopReason::code`] that is latched.
    pub quick_stop_mask: u16,
    pub reset_pending: bool,
    pub all_enabled: bool,
    pub enabled_at_ns: Option<u64>,
    pub boot_overdue: bool,
    pub bus_off: bool,
    /// Cycles since the last command (`None` before the first).
    pub command_age_cycles: Option<u32>,
    pub sync_seq: u64,
    pub counters: Counters,
}

/// One drive's values of a cycle, raw and in SI.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct DriveSample {
    pub tpdo1: DriveTpdo1,
    pub tpdo2: DriveTpdo2,
    pub state: Option<State>,
    pub position_rad: f64,
    pub velocity_rad_s: f64,
    pub torque_nm: f64,
}

/// The IMU's values of a cycle, raw and in SI.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ImuSample {
    pub tpdo1: ImuTpdo1,
    pub tpdo2: ImuTpdo2,
    pub rate_rad_s: [f64; 3],
    pub accel_m_s2: [f64; 3],
}

/// Everything the TPDOs answering one SYNC carried. Values not received this cycle keep the
/// previous cycle's; `received` says which arrived.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct SensorCycle {
    /// SYNC sequence number (first SYNC = 1).
    pub seq: u64,
    /// When the SYNC went out: the sampling instant of the values.
    pub sync_ns: u64,
    /// Bit 2i / 2i+1: TPDO1 / TPDO2 of node slot i (drives 0..2, IMU 3).
    pub received: u8,
    pub drives: [DriveSample; 3],
    pub imu: ImuSample,
}

impl SensorCycle {
    pub const ALL_RECEIVED: u8 = 0xFF;

    pub const fn is_complete(&self) -> bool {
        self.received == Self::ALL_RECEIVED
    }

    /// Whether TPDO `tpdo` (1 or 2) of node slot `slot` (0..=3) arrived this cycle.
    pub const fn has(&self, slot: usize, tpdo: u8) -> bool {
        if slot >= NODE_COUNT || tpdo < 1 || tpdo > 2 {
            return false;
        }
        self.received & (1 << (slot * 2 + (tpdo as usize - 1))) != 0
    }
}

/// What a received frame did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RxEvent {
    None,
    /// The last TPDO of the current cycle arrived: publish [`Master::cycle`] now.
    CycleComplete,
}

/// A received frame that was dropped (and counted).
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum RxError {
    #[error(transparent)]
    Decode(#[from] DecodeError),
    #[error(
        "COB-ID {cob_id:#05x}: a frame only a master sends was received (a second master on the bus?)"
    )]
    Unexpected { cob_id: u16 },
    #[error("SDO response from node {node} for {addr} matches no pending request")]
    SdoUnexpected { node: NodeId, addr: ObjAddr },
}

/// The result of one tick.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct TickOutput {
    /// A SYNC was emitted (a new cycle started).
    pub sync_sent: bool,
    /// The cycle this SYNC closed, when it had not completed (publish it as partial).
    pub closed_incomplete: Option<SensorCycle>,
}

/// The latest torque command, one value per drive in N·m (indexed by [`Axis::index`]).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct TorqueCommand {
    pub torque_nm: [f64; 3],
}

#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum CommandError {
    #[error(
        "torque command for {axis:?} is not finite ({value}); the previous command stays and ages"
    )]
    NonFinite { axis: Axis, value: f64 },
}

/// Why [`Master::request_reset`] refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum ResetRefused {
    #[error("bus is off")]
    BusOff,
    #[error("node {0} is not started (boot incomplete or failed)")]
    NodeNotStarted(NodeId),
    #[error("node {0} heartbeat is lost")]
    HeartbeatLost(NodeId),
    #[error("node {0} TPDOs are lost")]
    TpdoLost(NodeId),
    #[error("the torque command is stale")]
    CommandStale,
    #[error("a quick stop is still requested")]
    QuickStopRequested,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum FaultReset {
    Idle,
    /// Bit 7 low sent once.
    Low,
    /// Bit 7 high sent this many cycles ago.
    High(u32),
}

#[derive(Debug, Clone)]
struct NodeCtx {
    id: NodeId,
    role: NodeRole,
    phase: NodePhase,
    steps: Vec<SdoStep>,
    step: usize,
    attempts: u8,
    outstanding: Option<ObjAddr>,
    sdo_deadline_ns: u64,
    bootup_deadline_ns: u64,
    last_reset_ns: Option<u64>,
    send_reset: bool,
    send_start: bool,
    started_ns: u64,
    last_hb_ns: Option<u64>,
    nmt: Option<NmtState>,
    hb_lost: bool,
    statusword: Option<u16>,
    state: Option<State>,
    enabled_seen: bool,
    missed_cycles: u32,
    tpdo_lost: bool,
    emcy_count: u32,
    last_emcy: Option<Emcy>,
    sdo_aborts: u32,
    bootup_resets: u32,
    malformed: u32,
    failure: Option<BootFailure>,
    fault_reset: FaultReset,
}

impl NodeCtx {
    fn new(id: NodeId, role: NodeRole, steps: Vec<SdoStep>) -> Self {
        Self {
            id,
            role,
            phase: NodePhase::WaitingBootUp,
            steps,
            step: 0,
            attempts: 0,
            outstanding: None,
            sdo_deadline_ns: 0,
            bootup_deadline_ns: u64::MAX,
            last_reset_ns: None,
            send_reset: false,
            send_start: false,
            started_ns: 0,
            last_hb_ns: None,
            nmt: None,
            hb_lost: false,
            statusword: None,
            state: None,
            enabled_seen: false,
            missed_cycles: 0,
            tpdo_lost: false,
            emcy_count: 0,
            last_emcy: None,
            sdo_aborts: 0,
            bootup_resets: 0,
            malformed: 0,
            failure: None,
            fault_reset: FaultReset::Idle,
        }
    }

    fn is_drive(&self) -> bool {
        matches!(self.role, NodeRole::Drive(_))
    }

    fn status(&self, now_ns: u64) -> NodeStatus {
        NodeStatus {
            node: self.id,
            role: self.role,
            phase: self.phase,
            nmt: self.nmt,
            heartbeat_age_ns: self.last_hb_ns.map(|t| now_ns.saturating_sub(t)),
            heartbeat_lost: self.hb_lost,
            statusword: self.statusword,
            state: self.state,
            tpdo_lost: self.tpdo_lost,
            missed_cycles: self.missed_cycles,
            emcy_count: self.emcy_count,
            last_emcy: self.last_emcy,
            sdo_aborts: self.sdo_aborts,
            bootup_resets: self.bootup_resets,
            malformed: self.malformed,
            failure: self.failure,
            config_step: self.step.min(usize::from(u16::MAX)) as u16,
        }
    }

    /// Back to the start of configuration (after a boot-up).
    fn begin_config(&mut self) {
        self.phase = NodePhase::Configuring;
        self.step = 0;
        self.attempts = 0;
        self.outstanding = None;
        self.failure = None;
        self.send_start = false;
        self.fault_reset = FaultReset::Idle;
        self.enabled_seen = false;
        self.missed_cycles = 0;
        self.tpdo_lost = false;
        self.hb_lost = false;
    }
}

/// Fixed-capacity event ring (no allocation after construction).
#[derive(Debug, Clone)]
struct Events {
    buf: [Option<MasterEvent>; EVENT_CAPACITY],
    head: usize,
    len: usize,
}

impl Events {
    fn push(&mut self, e: MasterEvent) -> bool {
        if self.len == EVENT_CAPACITY {
            return false;
        }
        self.buf[(self.head + self.len) % EVENT_CAPACITY] = Some(e);
        self.len += 1;
        true
    }

    fn pop(&mut self) -> Option<MasterEvent> {
        if self.len == 0 {
            return None;
        }
        let e = self.buf[self.head].take();
        self.head = (self.head + 1) % EVENT_CAPACITY;
        self.len -= 1;
        e
    }
}

/// The CANopen master.
#[derive(Debug, Clone)]
pub struct Master {
    params: ProtocolParams,
    cfg: MasterConfig,
    nodes: [NodeCtx; NODE_COUNT],
    started_ns: Option<u64>,
    next_sync_ns: u64,
    next_hb_ns: u64,
    sync_seq: u64,
    cycle: SensorCycle,
    cycle_reported: bool,
    command: [i16; 3],
    command_age: Option<u32>,
    qs_first: Option<QuickStopReason>,
    qs_mask: u16,
    quick_stop_requested: bool,
    reset_pending: bool,
    all_enabled: bool,
    enabled_at_ns: Option<u64>,
    boot_overdue: bool,
    bus_off: bool,
    broadcast_reset: bool,
    counters: Counters,
    events: Events,
}

fn sat_inc(v: &mut u32) {
    *v = v.saturating_add(1);
}

const fn ms(ms: u32) -> u64 {
    ms as u64 * 1_000_000
}

impl Master {
    /// Builds the master; the boot starts at the first [`Master::on_tick`].
    pub fn new(params: ProtocolParams, cfg: MasterConfig) -> Result<Self, ParamsError> {
        params.validate()?;
        let node =
            |role: NodeRole, id: NodeId| NodeCtx::new(id, role, boot_sequence(&params, role));
        let nodes = [
            node(NodeRole::Drive(Axis::WheelLeft), params.drives[0].node),
            node(NodeRole::Drive(Axis::WheelRight), params.drives[1].node),
            node(NodeRole::Drive(Axis::Posture), params.drives[2].node),
            node(NodeRole::Imu, params.imu.node),
        ];
        Ok(Self {
            params,
            cfg,
            nodes,
            started_ns: None,
            next_sync_ns: 0,
            next_hb_ns: 0,
            sync_seq: 0,
            cycle: SensorCycle::default(),
            cycle_reported: false,
            command: [0; 3],
            command_age: None,
            qs_first: None,
            qs_mask: 0,
            quick_stop_requested: false,
            reset_pending: false,
            all_enabled: false,
            enabled_at_ns: None,
            boot_overdue: false,
            bus_off: false,
            broadcast_reset: false,
            counters: Counters::default(),
            events: Events {
                buf: [None; EVENT_CAPACITY],
                head: 0,
                len: 0,
            },
        })
    }

    pub fn params(&self) -> &ProtocolParams {
        &self.params
    }

    pub fn config(&self) -> &MasterConfig {
        &self.cfg
    }

    fn event(&mut self, e: MasterEvent) {
        if !self.events.push(e) {
            sat_inc(&mut self.counters.events_dropped);
        }
    }

    /// Next event, oldest first.
    pub fn pop_event(&mut self) -> Option<MasterEvent> {
        self.events.pop()
    }

    fn slot_of(&self, node: NodeId) -> Option<usize> {
        self.nodes.iter().position(|n| n.id == node)
    }

    /// Latches a quick stop for a node's lost liveness (heartbeat, TPDO stream, reboot), once
    /// the drives have been enabled since the master started. Before that nothing can move:
    /// the loss is reported (event, counter) and holds the enable through [`Self::all_started`]
    /// until it clears, instead of a latch that needs an operator's reset. At start-up the bus
    /// is busiest (SDO configuration) and a node's first PDOs the least regular, and a latch
    /// there left the stack never ready (seen on the instruction-count rig: the IMU's TPDOs
    /// missing for 5 cycles 44–52 ms after its start, during the drives' configuration).
    fn latch_liveness(&mut self, reason: QuickStopReason) {
        if self.enabled_at_ns.is_some() {
            self.latch(reason);
        }
    }

    fn latch(&mut self, reason: QuickStopReason) {
        let bit = 1u16 << reason.code();
        if self.qs_first.is_none() {
            self.qs_first = Some(reason);
            sat_inc(&mut self.counters.quick_stops);
            for n in &mut self.nodes {
                n.enabled_seen = false;
            }
            self.all_enabled = false;
        }
        if self.qs_mask & bit == 0 {
            self.qs_mask |= bit;
            self.event(MasterEvent::QuickStop { reason });
        }
    }

    // --- inputs from the shell -------------------------------------------------------------

    /// A new torque command (N·m per drive). Non-finite values are refused (counted): the
    /// previous command stays and keeps ageing toward stale.
    pub fn set_command(&mut self, cmd: &TorqueCommand) -> Result<(), CommandError> {
        for axis in Axis::ALL {
            let v = cmd.torque_nm[axis.index()];
            if !v.is_finite() {
                sat_inc(&mut self.counters.commands_rejected);
                return Err(CommandError::NonFinite { axis, value: v });
            }
        }
        for axis in Axis::ALL {
            self.command[axis.index()] = self
                .params
                .drive(axis)
                .nm_to_permille(cmd.torque_nm[axis.index()]);
        }
        self.command_age = Some(0);
        Ok(())
    }

    /// Latches a quick stop (the safety state demands it). Call it again every cycle while the
    /// demand holds; [`Master::clear_quick_stop_request`] ends the demand (the latch stays until
    /// a reset).
    pub fn request_quick_stop(&mut self) {
        self.quick_stop_requested = true;
        self.latch(QuickStopReason::Requested);
    }

    pub fn clear_quick_stop_request(&mut self) {
        self.quick_stop_requested = false;
    }

    /// Asks to clear the quick-stop latch and reset drive faults. Refused while a cause is
    /// still there; otherwise the reset runs over the next cycles (bit 7 low, then high, then
    /// the check that every drive left Fault) and ends with [`MasterEvent::ResetDone`].
    pub fn request_reset(&mut self) -> Result<(), ResetRefused> {
        if self.bus_off {
            return Err(ResetRefused::BusOff);
        }
        if self.quick_stop_requested {
            return Err(ResetRefused::QuickStopRequested);
        }
        for n in &self.nodes {
            if n.phase != NodePhase::Operational {
                return Err(ResetRefused::NodeNotStarted(n.id));
            }
            if n.hb_lost {
                return Err(ResetRefused::HeartbeatLost(n.id));
            }
            if n.tpdo_lost {
                return Err(ResetRefused::TpdoLost(n.id));
            }
        }
        if self.command_stale() {
            return Err(ResetRefused::CommandStale);
        }
        let any_fault = self
            .nodes
            .iter()
            .any(|n| n.is_drive() && n.state.is_some_and(State::is_fault));
        if self.qs_first.is_some() || any_fault {
            self.reset_pending = true;
            for n in &mut self.nodes {
                n.fault_reset = FaultReset::Idle;
            }
        }
        Ok(())
    }

    /// Restarts the boot of every node (NMT reset communication to all), e.g. after a
    /// configuration failure was fixed. The quick-stop latch is not touched.
    pub fn reboot(&mut self, now_ns: u64) {
        self.broadcast_reset = true;
        for n in &mut self.nodes {
            n.phase = NodePhase::WaitingBootUp;
            n.outstanding = None;
            n.send_reset = false;
            n.send_start = false;
            n.last_reset_ns = Some(now_ns);
            n.bootup_deadline_ns = now_ns.saturating_add(ms(self.cfg.bootup_wait_ms));
            n.last_hb_ns = None;
            n.hb_lost = false;
            n.tpdo_lost = false;
            n.missed_cycles = 0;
        }
    }

    /// Bus conditions from the shell.
    pub fn on_bus_event(&mut self, now_ns: u64, ev: BusEvent) {
        match ev {
            BusEvent::ErrorFrame => sat_inc(&mut self.counters.error_frames),
            BusEvent::ErrorPassive => {
                sat_inc(&mut self.counters.error_passive);
                self.event(MasterEvent::BusErrorPassive);
            }
            BusEvent::BusOff => {
                sat_inc(&mut self.counters.bus_off);
                self.bus_off = true;
                self.event(MasterEvent::BusOff);
                self.latch(QuickStopReason::BusOff);
            }
            BusEvent::Restarted => {
                self.bus_off = false;
                self.event(MasterEvent::BusRestarted);
                self.reboot(now_ns);
            }
        }
    }

    /// Handles one received frame. Errors are already counted; they are returned for logging.
    pub fn on_frame(&mut self, now_ns: u64, f: &CanFrame) -> Result<RxEvent, RxError> {
        sat_inc(&mut self.counters.rx_frames);
        let msg = match decode_message(f, &self.params) {
            Ok(m) => m,
            Err(e) => {
                if let DecodeError::UnknownId { .. } = e {
                    sat_inc(&mut self.counters.unknown_id);
                } else {
                    sat_inc(&mut self.counters.malformed);
                    let node = crate::frame::split_cob_id(f.id()).1;
                    if let Some(i) = NodeId::new(node).and_then(|n| self.slot_of(n)) {
                        sat_inc(&mut self.nodes[i].malformed);
                    }
                }
                return Err(e.into());
            }
        };
        let unexpected = RxError::Unexpected { cob_id: f.id() };
        match msg {
            Message::Nmt(_)
            | Message::Sync
            | Message::SdoRequest { .. }
            | Message::DriveRpdo1 { .. } => {
                sat_inc(&mut self.counters.unexpected);
                Err(unexpected)
            }
            Message::Heartbeat { node, state } => match self.slot_of(node) {
                Some(i) => {
                    self.on_heartbeat(i, state, now_ns);
                    Ok(RxEvent::None)
                }
                None => {
                    sat_inc(&mut self.counters.unexpected);
                    Err(unexpected)
                }
            },
            Message::Emcy { node, emcy } => {
                if let Some(i) = self.slot_of(node) {
                    let n = &mut self.nodes[i];
                    sat_inc(&mut n.emcy_count);
                    n.last_emcy = Some(emcy);
                }
                sat_inc(&mut self.counters.emcy);
                self.event(MasterEvent::Emcy { node, emcy });
                Ok(RxEvent::None)
            }
            Message::SdoResponse { node, resp } => {
                self.on_sdo_response(node, resp).map(|()| RxEvent::None)
            }
            Message::DriveTpdo1 { node, pdo } => Ok(self.on_drive_tpdo1(node, pdo)),
            Message::DriveTpdo2 { node, pdo } => Ok(self.on_drive_tpdo2(node, pdo)),
            Message::ImuTpdo1 { pdo, .. } => {
                let p = self.params.imu;
                self.cycle.imu.tpdo1 = pdo;
                self.cycle.imu.rate_rad_s = pdo.rate.map(|r| p.raw_to_rate(r));
                Ok(self.mark(IMU_SLOT, 1))
            }
            Message::ImuTpdo2 { pdo, .. } => {
                let p = self.params.imu;
                self.cycle.imu.tpdo2 = pdo;
                self.cycle.imu.accel_m_s2 = pdo.accel.map(|a| p.raw_to_accel(a));
                Ok(self.mark(IMU_SLOT, 2))
            }
        }
    }

    fn mark(&mut self, slot: usize, tpdo: u8) -> RxEvent {
        self.cycle.received |= 1 << (slot * 2 + usize::from(tpdo - 1));
        if tpdo == 1 {
            let n = &mut self.nodes[slot];
            n.missed_cycles = 0;
            if n.tpdo_lost {
                n.tpdo_lost = false;
                let node = n.id;
                self.event(MasterEvent::TpdoRestored { node });
            }
        }
        if self.cycle.is_complete() && !self.cycle_reported {
            self.cycle_reported = true;
            RxEvent::CycleComplete
        } else {
            RxEvent::None
        }
    }

    fn on_drive_tpdo1(&mut self, node: NodeId, pdo: DriveTpdo1) -> RxEvent {
        let Some(NodeRole::Drive(axis)) = self.params.role_of(node) else {
            return RxEvent::None;
        };
        let i = axis.index();
        let state = State::from_statusword(pdo.statusword);
        if state.is_none() {
            sat_inc(&mut self.counters.bad_statusword);
        }
        let n = &mut self.nodes[i];
        let from = n.state;
        n.statusword = Some(pdo.statusword);
        n.state = state;
        if state == Some(State::OperationEnabled) && self.qs_first.is_none() {
            n.enabled_seen = true;
        }
        if from != state {
            self.event(MasterEvent::StateChanged {
                node,
                from,
                to: state,
            });
        }
        let s = &mut self.cycle.drives[i];
        s.tpdo1 = pdo;
        s.state = state;
        s.torque_nm = self.params.drives[i].permille_to_nm(pdo.torque_actual);
        self.mark(i, 1)
    }

    fn on_drive_tpdo2(&mut self, node: NodeId, pdo: DriveTpdo2) -> RxEvent {
        let Some(NodeRole::Drive(axis)) = self.params.role_of(node) else {
            return RxEvent::None;
        };
        let i = axis.index();
        let d = self.params.drives[i];
        let s = &mut self.cycle.drives[i];
        s.tpdo2 = pdo;
        s.position_rad = d.counts_to_rad(pdo.position_actual);
        s.velocity_rad_s = d.counts_s_to_rad_s(pdo.velocity_actual);
        self.mark(i, 2)
    }

    fn on_heartbeat(&mut self, i: usize, state: NmtState, now_ns: u64) {
        let grace = ms(self.cfg.node_heartbeat_timeout_ms);
        let bootup_wait = ms(self.cfg.bootup_wait_ms);
        let n = &mut self.nodes[i];
        let node = n.id;
        n.last_hb_ns = Some(now_ns);
        n.nmt = Some(state);
        let restored = core::mem::take(&mut n.hb_lost);
        if restored {
            self.event(MasterEvent::HeartbeatRestored { node });
        }
        let n = &mut self.nodes[i];
        if state == NmtState::BootUp {
            let prev = n.phase;
            n.begin_config();
            n.statusword = None;
            n.state = None;
            self.event(MasterEvent::BootUp { node });
            match prev {
                NodePhase::Operational => {
                    self.event(MasterEvent::UnexpectedBootUp { node });
                    self.latch_liveness(QuickStopReason::NodeRebooted(node));
                }
                NodePhase::Configuring => self.event(MasterEvent::UnexpectedBootUp { node }),
                NodePhase::WaitingBootUp | NodePhase::Failed => {}
            }
            return;
        }
        match n.phase {
            // Alive but its boot-up was missed (canio restarted): reset it to get a clean boot.
            NodePhase::WaitingBootUp
                if n.last_reset_ns
                    .is_none_or(|t| now_ns.saturating_sub(t) >= bootup_wait) =>
            {
                n.send_reset = true;
            }
            NodePhase::Operational
                if state != NmtState::Operational
                    && now_ns.saturating_sub(n.started_ns) > grace =>
            {
                n.send_start = true;
                self.event(MasterEvent::NotOperational { node, state });
                self.latch(QuickStopReason::NodeNotOperational(node));
            }
            _ => {}
        }
    }

    fn on_sdo_response(&mut self, node: NodeId, resp: SdoResponse) -> Result<(), RxError> {
        let addr = resp.addr();
        let Some(i) = self.slot_of(node) else {
            sat_inc(&mut self.counters.sdo_unexpected);
            return Err(RxError::SdoUnexpected { node, addr });
        };
        let n = &mut self.nodes[i];
        if n.phase != NodePhase::Configuring || n.outstanding != Some(addr) {
            sat_inc(&mut self.counters.sdo_unexpected);
            return Err(RxError::SdoUnexpected { node, addr });
        }
        let Some(&step) = n.steps.get(n.step) else {
            sat_inc(&mut self.counters.sdo_unexpected);
            return Err(RxError::SdoUnexpected { node, addr });
        };
        n.outstanding = None;
        let failure = match (step, resp) {
            (_, SdoResponse::Abort { code, .. }) => {
                sat_inc(&mut n.sdo_aborts);
                sat_inc(&mut self.counters.sdo_aborts);
                Some(BootFailure::SdoAbort { addr, code })
            }
            (SdoStep::Write { .. }, SdoResponse::DownloadAck { .. }) => None,
            (SdoStep::Check { expected, mask, .. }, SdoResponse::Upload { data, .. }) => {
                let got = data.as_u32();
                (got & mask != expected & mask).then_some(BootFailure::Mismatch {
                    addr,
                    expected,
                    got,
                })
            }
            _ => Some(BootFailure::Protocol { addr }),
        };
        let n = &mut self.nodes[i];
        match failure {
            None => {
                n.step += 1;
                n.attempts = 0;
            }
            Some(failure) => {
                n.phase = NodePhase::Failed;
                n.failure = Some(failure);
                self.event(MasterEvent::BootFailed { node, failure });
            }
        }
        Ok(())
    }

    // --- time ------------------------------------------------------------------------------

    fn push<const N: usize>(&mut self, out: &mut FrameBuf<N>, f: CanFrame) {
        if self.bus_off {
            return;
        }
        if out.push(f) {
            sat_inc(&mut self.counters.tx_frames);
        } else {
            sat_inc(&mut self.counters.tx_overflow);
        }
    }

    /// When the shell should call [`Master::on_tick`] next at the latest.
    pub fn next_deadline_ns(&self) -> u64 {
        if self.started_ns.is_none() {
            return 0;
        }
        self.next_sync_ns.min(self.next_hb_ns)
    }

    /// Advances time: emits SYNC + RPDOs when due, boot traffic, the master heartbeat; checks
    /// heartbeat and SDO timeouts. Frames go into `out` (size it ≥ 16; [`crate::TxBuf`] is 32).
    pub fn on_tick<const N: usize>(&mut self, now_ns: u64, out: &mut FrameBuf<N>) -> TickOutput {
        let mut result = TickOutput::default();
        if self.started_ns.is_none() {
            self.started_ns = Some(now_ns);
            self.next_sync_ns = now_ns;
            self.next_hb_ns = now_ns;
            for n in &mut self.nodes {
                n.bootup_deadline_ns = now_ns.saturating_add(ms(self.cfg.bootup_wait_ms));
            }
        }
        if now_ns >= self.next_sync_ns {
            result = self.cycle_tick(now_ns, out);
        }
        if core::mem::take(&mut self.broadcast_reset) {
            self.push(out, encode_nmt(NmtCommand::ResetCommunication, None));
        }
        for i in 0..NODE_COUNT {
            self.boot_tick(i, now_ns, out);
        }
        self.heartbeat_check(now_ns);
        if now_ns >= self.next_hb_ns {
            let period = ms(u32::from(self.params.master_heartbeat_ms));
            self.next_hb_ns = self
                .next_hb_ns
                .saturating_add(period)
                .max(now_ns.saturating_add(period / 2));
            self.push(
                out,
                encode_heartbeat(self.params.master_node, NmtState::Operational),
            );
        }
        if !self.boot_overdue
            && self.enabled_at_ns.is_none()
            && self
                .started_ns
                .is_some_and(|t| now_ns.saturating_sub(t) > ms(self.cfg.boot_timeout_ms))
        {
            self.boot_overdue = true;
            self.event(MasterEvent::BootOverdue);
        }
        result
    }

    fn boot_tick<const N: usize>(&mut self, i: usize, now_ns: u64, out: &mut FrameBuf<N>) {
        let node = self.nodes[i].id;
        match self.nodes[i].phase {
            NodePhase::WaitingBootUp => {
                let n = &mut self.nodes[i];
                if n.send_reset || now_ns >= n.bootup_deadline_ns {
                    n.send_reset = false;
                    n.last_reset_ns = Some(now_ns);
                    n.bootup_deadline_ns = now_ns.saturating_add(ms(self.cfg.bootup_wait_ms));
                    sat_inc(&mut n.bootup_resets);
                    self.push(out, encode_nmt(NmtCommand::ResetCommunication, Some(node)));
                    self.event(MasterEvent::ResetCommunicationSent { node });
                }
            }
            NodePhase::Configuring => {
                let n = &mut self.nodes[i];
                if let Some(addr) = n.outstanding {
                    if now_ns < n.sdo_deadline_ns {
                        return;
                    }
                    sat_inc(&mut self.counters.sdo_timeouts);
                    if n.attempts < self.cfg.sdo_retries {
                        n.attempts += 1;
                        let attempt = n.attempts;
                        sat_inc(&mut self.counters.sdo_retries);
                        self.event(MasterEvent::SdoRetry {
                            node,
                            addr,
                            attempt,
                        });
                        self.send_step(i, now_ns, out);
                    } else {
                        // The node went away mid-configuration: start its boot over.
                        n.phase = NodePhase::WaitingBootUp;
                        n.outstanding = None;
                        n.send_reset = true;
                        self.event(MasterEvent::SdoTimeout { node, addr });
                    }
                } else if n.step < n.steps.len() {
                    self.send_step(i, now_ns, out);
                } else {
                    n.phase = NodePhase::Operational;
                    n.started_ns = now_ns;
                    // Heartbeat monitoring starts with the start: the producer was just configured.
                    n.last_hb_ns = Some(now_ns);
                    n.missed_cycles = 0;
                    self.push(out, encode_nmt(NmtCommand::Start, Some(node)));
                    self.event(MasterEvent::Started { node });
                }
            }
            NodePhase::Operational => {
                if core::mem::take(&mut self.nodes[i].send_start) {
                    self.push(out, encode_nmt(NmtCommand::Start, Some(node)));
                }
            }
            NodePhase::Failed => {}
        }
    }

    fn send_step<const N: usize>(&mut self, i: usize, now_ns: u64, out: &mut FrameBuf<N>) {
        let n = &mut self.nodes[i];
        let Some(&step) = n.steps.get(n.step) else {
            return;
        };
        let req = match step {
            SdoStep::Write { addr, data } => SdoRequest::Download { addr, data },
            SdoStep::Check { addr, .. } => SdoRequest::Upload { addr },
        };
        n.outstanding = Some(step.addr());
        n.sdo_deadline_ns = now_ns.saturating_add(ms(self.cfg.sdo_timeout_ms));
        let f = encode_sdo_request(n.id, &req);
        self.push(out, f);
    }

    fn heartbeat_check(&mut self, now_ns: u64) {
        let timeout = ms(self.cfg.node_heartbeat_timeout_ms);
        let give_up = timeout.saturating_add(ms(self.cfg.bootup_wait_ms));
        for i in 0..NODE_COUNT {
            let n = &mut self.nodes[i];
            if n.phase != NodePhase::Operational {
                continue;
            }
            let Some(last) = n.last_hb_ns else { continue };
            let silent_ns = now_ns.saturating_sub(last);
            if n.hb_lost {
                // Still silent a boot-up wait later: boot it again (a node alive with its
                // heartbeat switched off comes back configured; a dead one just stays waiting).
                if silent_ns > give_up {
                    n.phase = NodePhase::WaitingBootUp;
                    n.send_reset = true;
                }
                continue;
            }
            if silent_ns > timeout {
                n.hb_lost = true;
                let node = n.id;
                sat_inc(&mut self.counters.heartbeat_losses);
                self.event(MasterEvent::HeartbeatLost { node, silent_ns });
                self.latch_liveness(QuickStopReason::HeartbeatLost(node));
            }
        }
    }

    fn command_stale(&self) -> bool {
        self.command_age
            .is_some_and(|a| a > self.cfg.command_stale_cycles)
    }

    fn all_started(&self) -> bool {
        !self.bus_off
            && self
                .nodes
                .iter()
                .all(|n| n.phase == NodePhase::Operational && !n.hb_lost && !n.tpdo_lost)
    }

    /// Closes the running cycle, applies the per-cycle policy, sends SYNC and the RPDOs.
    fn cycle_tick<const N: usize>(&mut self, now_ns: u64, out: &mut FrameBuf<N>) -> TickOutput {
        let period = self.params.sync_period_ns();
        self.next_sync_ns = self.next_sync_ns.saturating_add(period);
        if now_ns >= self.next_sync_ns {
            let late_ns = now_ns - self.next_sync_ns + period;
            sat_inc(&mut self.counters.sync_overruns);
            self.event(MasterEvent::SyncOverrun { late_ns });
            // Skip the missed cycles but stay on the SYNC grid: a late wake-up must not shift
            // the phase of every later SYNC (the drives' clocks follow it).
            let missed = (now_ns - self.next_sync_ns) / period + 1;
            self.next_sync_ns = self
                .next_sync_ns
                .saturating_add(missed.saturating_mul(period));
        }

        // Close the cycle answered since the previous SYNC.
        let mut closed_incomplete = None;
        if self.sync_seq > 0 && !self.cycle.is_complete() {
            sat_inc(&mut self.counters.incomplete_cycles);
            closed_incomplete = Some(self.cycle);
        }
        self.cycle_policy();

        self.sync_seq += 1;
        self.cycle.seq = self.sync_seq;
        self.cycle.sync_ns = now_ns;
        self.cycle.received = 0;
        self.cycle_reported = false;
        self.push(out, encode_sync());
        self.counters.sync_sent = self.counters.sync_sent.saturating_add(1);

        for axis in Axis::ALL {
            let i = axis.index();
            if self.nodes[i].phase != NodePhase::Operational {
                continue;
            }
            let (controlword, target_torque) = self.drive_output(i);
            let id = self.nodes[i].id;
            self.push(
                out,
                encode_drive_rpdo1(
                    id,
                    &DriveRpdo1 {
                        controlword,
                        target_torque,
                    },
                ),
            );
        }
        TickOutput {
            sync_sent: true,
            closed_incomplete,
        }
    }

    fn cycle_policy(&mut self) {
        if let Some(age) = &mut self.command_age {
            *age = age.saturating_add(1);
        }
        if self.command_stale() {
            self.latch(QuickStopReason::CommandStale);
        }
        if self.quick_stop_requested {
            self.latch(QuickStopReason::Requested);
        }
        for i in 0..NODE_COUNT {
            let n = &mut self.nodes[i];
            if n.phase != NodePhase::Operational {
                continue;
            }
            let node = n.id;
            if self.sync_seq > 0 && self.cycle.received & (1 << (i * 2)) == 0 {
                n.missed_cycles = n.missed_cycles.saturating_add(1);
                if n.missed_cycles >= self.cfg.tpdo_missing_cycles && !n.tpdo_lost {
                    n.tpdo_lost = true;
                    sat_inc(&mut self.counters.tpdo_losses);
                    self.event(MasterEvent::TpdoLost { node });
                    self.latch_liveness(QuickStopReason::TpdoLost(node));
                }
            }
            let n = &self.nodes[i];
            if !n.is_drive() {
                continue;
            }
            match n.state {
                Some(s) if s.is_fault() => self.latch(QuickStopReason::DriveFault(node)),
                Some(s)
                    if n.enabled_seen
                        && s != State::OperationEnabled
                        && self.qs_first.is_none() =>
                {
                    self.latch(QuickStopReason::DriveStopped(node));
                }
                _ => {}
            }
        }
        if self.reset_pending {
            self.reset_progress();
        }
        let enabled = self.qs_first.is_none()
            && self.all_started()
            && self
                .nodes
                .iter()
                .filter(|n| n.is_drive())
                .all(|n| n.state == Some(State::OperationEnabled));
        if enabled && !self.all_enabled {
            let at_ns = self.cycle.sync_ns;
            self.enabled_at_ns.get_or_insert(at_ns);
            self.event(MasterEvent::AllEnabled { at_ns });
        }
        self.all_enabled = enabled;
    }

    /// Completes a pending reset once every drive is out of Fault and no cause remains.
    fn reset_progress(&mut self) {
        let blocked = self.bus_off
            || self.quick_stop_requested
            || self.command_stale()
            || self
                .nodes
                .iter()
                .any(|n| n.phase != NodePhase::Operational || n.hb_lost || n.tpdo_lost);
        for i in 0..NODE_COUNT {
            let n = &mut self.nodes[i];
            if let FaultReset::High(c) = n.fault_reset
                && n.state.is_some_and(State::is_fault)
                && c >= self.cfg.fault_reset_timeout_cycles
            {
                let node = n.id;
                n.fault_reset = FaultReset::Idle;
                self.reset_pending = false;
                self.event(MasterEvent::FaultResetFailed { node });
                return;
            }
        }
        // The check that each drive really left Fault: all report Switch on disabled.
        let settled = self
            .nodes
            .iter()
            .filter(|n| n.is_drive())
            .all(|n| n.state == Some(State::SwitchOnDisabled));
        if settled && !blocked {
            self.reset_pending = false;
            self.qs_first = None;
            self.qs_mask = 0;
            for n in &mut self.nodes {
                n.fault_reset = FaultReset::Idle;
            }
            self.event(MasterEvent::ResetDone);
        }
    }

    /// Controlword and target torque for drive slot `i` this cycle.
    fn drive_output(&mut self, i: usize) -> (u16, i16) {
        let latched = self.qs_first.is_some();
        let ready = self.all_started();
        let reset = self.reset_pending;
        let n = &mut self.nodes[i];
        let state = n.state;
        if reset {
            // Fault reset: bit 7 low for one cycle, then high until the drive leaves Fault.
            return match (state, n.fault_reset) {
                (Some(State::Fault), FaultReset::Idle) => {
                    n.fault_reset = FaultReset::Low;
                    (cw::DISABLE_VOLTAGE, 0)
                }
                (Some(State::Fault), FaultReset::Low) => {
                    n.fault_reset = FaultReset::High(0);
                    (cw::FAULT_RESET, 0)
                }
                (Some(State::Fault), FaultReset::High(c)) => {
                    n.fault_reset = FaultReset::High(c.saturating_add(1));
                    (cw::FAULT_RESET, 0)
                }
                _ => {
                    n.fault_reset = FaultReset::Idle;
                    (cw::DISABLE_VOLTAGE, 0)
                }
            };
        }
        if latched {
            return match state {
                Some(s) if s.is_fault() => (cw::DISABLE_VOLTAGE, 0),
                _ => (cw::QUICK_STOP, 0),
            };
        }
        if !ready {
            return (cw::DISABLE_VOLTAGE, 0);
        }
        match state {
            Some(State::SwitchOnDisabled) => (cw::SHUTDOWN, 0),
            Some(State::ReadyToSwitchOn) => (cw::SWITCH_ON, 0),
            Some(State::SwitchedOn) => (cw::ENABLE_OPERATION, 0),
            Some(State::OperationEnabled) => (cw::ENABLE_OPERATION, self.command[i]),
            _ => (cw::DISABLE_VOLTAGE, 0),
        }
    }

    // --- outputs ---------------------------------------------------------------------------

    /// The cycle being filled (complete when [`RxEvent::CycleComplete`] was returned).
    pub fn cycle(&self) -> &SensorCycle {
        &self.cycle
    }

    pub fn counters(&self) -> &Counters {
        &self.counters
    }

    pub fn quick_stop_reason(&self) -> Option<QuickStopReason> {
        self.qs_first
    }

    /// Every drive in Operation enabled and no quick stop latched.
    pub fn all_enabled(&self) -> bool {
        self.all_enabled
    }

    pub fn node_status(&self, slot: usize, now_ns: u64) -> Option<NodeStatus> {
        self.nodes.get(slot).map(|n| n.status(now_ns))
    }

    pub fn status(&self, now_ns: u64) -> MasterStatus {
        MasterStatus {
            nodes: self.nodes.each_ref().map(|n| n.status(now_ns)),
            quick_stop: self.qs_first,
            quick_stop_mask: self.qs_mask,
            reset_pending: self.reset_pending,
            all_enabled: self.all_enabled,
            enabled_at_ns: self.enabled_at_ns,
            boot_overdue: self.boot_overdue,
            bus_off: self.bus_off,
            command_age_cycles: self.command_age,
            sync_seq: self.sync_seq,
            counters: self.counters,
        }
    }
}

#[cfg(test)]
mod sync_grid_tests {
    use super::*;

    #[test]
    fn a_late_tick_skips_cycles_but_keeps_the_sync_grid() {
        let mut m = Master::new(ProtocolParams::default(), MasterConfig::default()).unwrap();
        let mut out = crate::TxBuf::new();
        let ms = 1_000_000u64;
        m.on_tick(0, &mut out);
        assert_eq!(m.next_sync_ns, 2 * ms);
        // Woken 8.3 ms late: the SYNCs due at 2, 4, 6, 8 and 10 ms collapse into one, and the
        // next stays on the 2 ms grid (12 ms), not 10.3 + 2 ms.
        out.clear();
        m.on_tick(10 * ms + 300_000, &mut out);
        assert_eq!(m.next_sync_ns, 12 * ms);
        assert_eq!(m.counters().sync_overruns, 1);
    }
}
