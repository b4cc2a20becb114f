//! The master's public types: node phases, quick-stop reasons, events, counters, status, the
//! sensor cycle, the torque command, a node's device name and the errors.

use super::*;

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
    /// canio aborted a segmented transfer the node got wrong (its toggle bit did not
    /// alternate, an answer that does not fit the transfer, more or fewer bytes than it
    /// announced), with the abort code it sent.
    ClientAbort {
        addr: ObjAddr,
        code: AbortCode,
    },
}

/// How many bytes of a node's device name (0x1008) the master keeps: a longer name is
/// truncated, [`DeviceName::truncated`] says so, and canio stops the upload there (abort
/// 0x05040005, out of memory) instead of reading the rest.
pub const NAME_CAPACITY: usize = 32;

/// A node's manufacturer device name (0x1008, VISIBLE_STRING) as its boot read it: at most
/// [`NAME_CAPACITY`] bytes, no allocation.
#[derive(Clone, Copy, PartialEq, Eq, Default)]
pub struct DeviceName {
    bytes: [u8; NAME_CAPACITY],
    len: u8,
    truncated: bool,
    announced: Option<u32>,
}

impl DeviceName {
    /// A name from `bytes`, truncated to [`NAME_CAPACITY`] (e.g. for tests).
    pub fn new(bytes: &[u8]) -> Self {
        let mut n = Self::default();
        n.push(bytes);
        n
    }

    /// The bytes kept, as the node sent them.
    pub fn as_bytes(&self) -> &[u8] {
        &self.bytes[..usize::from(self.len)]
    }

    /// The node's name was longer than [`NAME_CAPACITY`]: only its first bytes are kept.
    pub const fn truncated(&self) -> bool {
        self.truncated
    }

    /// The length the node announced for the whole name (a segmented upload with its size
    /// indicated), `None` otherwise.
    pub const fn announced_len(&self) -> Option<u32> {
        self.announced
    }

    /// Appends what fits; returns false (and marks the name truncated) when `b` did not.
    pub(super) fn push(&mut self, b: &[u8]) -> bool {
        let len = usize::from(self.len);
        let n = b.len().min(NAME_CAPACITY - len);
        self.bytes[len..len + n].copy_from_slice(&b[..n]);
        self.len = (len + n) as u8;
        if n < b.len() {
            self.truncated = true;
        }
        !self.truncated
    }

    pub(super) fn announce(&mut self, size: Option<u32>) {
        self.announced = size;
    }
}

/// The name as text: printable ASCII as it is, other bytes as `\xNN`, trailing NULs (a
/// fixed-size field's padding) dropped.
impl core::fmt::Display for DeviceName {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        let b = self.as_bytes();
        let end = b.iter().rposition(|&c| c != 0).map_or(0, |i| i + 1);
        for &c in &b[..end] {
            if (0x20..0x7F).contains(&c) {
                core::fmt::Write::write_char(f, char::from(c))?;
            } else {
                write!(f, "\\x{c:02X}")?;
            }
        }
        Ok(())
    }
}

impl core::fmt::Debug for DeviceName {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(f, "DeviceName(\"{self}\"")?;
        if self.truncated {
            write!(f, ", truncated")?;
        }
        write!(f, ")")
    }
}

/// Why the master quick-stopped the drives, with the node concerned: the protocol core's own
/// cause. canio publishes it in `DriveStatus` as `porter_topics::QuickStopReason`, a one-byte
/// code beside its own reasons (the safety state, a disabled command, shutdown); the one
/// conversion is `porter_canio::map::quick_stop_reason`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum QuickStopCause {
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

impl QuickStopCause {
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
    /// The node's device name (0x1008) was read, or the node refused it (the object is
    /// optional: the boot goes on).
    DeviceName {
        node: NodeId,
        name: Result<DeviceName, AbortCode>,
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
        reason: QuickStopCause,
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

/// What the master knows of one node (its boot, heartbeat, statusword, EMCYs). canio publishes
/// a part of it as `porter_topics::NodeStatus` (`porter_canio::map::node_status`, the one
/// conversion).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NodeReport {
    pub node: NodeId,
    pub kind: NodeKind,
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
    pub nodes: [NodeReport; NODE_COUNT],
    /// The first reason of the active quick-stop latch.
    pub quick_stop: Option<QuickStopCause>,
    /// One bit per [`QuickStopCause::code`] that is latched.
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
    #[error("SDO response from node {node} matches no pending request: {resp:?}")]
    SdoUnexpected { node: NodeId, resp: SdoResponse },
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
