//! `DriveStatus`: canio's view of the CANopen network, per node and bus-wide.

use iceoryx2::prelude::ZeroCopySend;

use crate::header::code_enum;
use crate::{Header, impl_payload};

code_enum! {
    /// NMT state of a CANopen node (CiA 301), as last seen in its heartbeat.
    /// Codes are porter's own (0 = unknown); the heartbeat byte values are in the comments.
    pub enum NmtState {
        /// No heartbeat seen yet.
        Unknown = 0 => "unknown",
        /// Boot-up message seen (heartbeat 0x00).
        BootUp = 1 => "boot-up",
        /// Pre-operational (0x7F).
        PreOperational = 2 => "pre-operational",
        /// Operational (0x05).
        Operational = 3 => "operational",
        /// Stopped (0x04).
        Stopped = 4 => "stopped",
    }
}

code_enum! {
    /// CiA 402 power state machine state, decoded from the statusword.
    pub enum Cia402State {
        /// Not decoded yet.
        Unknown = 0 => "unknown",
        /// Not ready to switch on.
        NotReadyToSwitchOn = 1 => "not-ready-to-switch-on",
        /// Switch on disabled.
        SwitchOnDisabled = 2 => "switch-on-disabled",
        /// Ready to switch on.
        ReadyToSwitchOn = 3 => "ready-to-switch-on",
        /// Switched on.
        SwitchedOn = 4 => "switched-on",
        /// Operation enabled (torque follows the target).
        OperationEnabled = 5 => "operation-enabled",
        /// Quick stop active.
        QuickStopActive = 6 => "quick-stop-active",
        /// Fault reaction active.
        FaultReactionActive = 7 => "fault-reaction-active",
        /// Fault.
        Fault = 8 => "fault",
        /// The node is not a CiA 402 drive (the IMU).
        NotApplicable = 9 => "n/a",
    }
}

code_enum! {
    /// Why canio is holding the drives in quick stop (its own decision, before anyone asks).
    pub enum QuickStopReason {
        /// Not in quick stop.
        None = 0 => "none",
        /// The actuator command is older than canio's staleness limit.
        CommandStale = 1 => "command-stale",
        /// The actuator command has `enable` = 0.
        CommandDisabled = 2 => "command-disabled",
        /// A drive reported a fault.
        DriveFault = 3 => "drive-fault",
        /// A node's heartbeat was lost.
        HeartbeatLost = 4 => "heartbeat-lost",
        /// The safety state demands it (EMERGENCY).
        SafetyState = 5 => "safety-state",
        /// The safety state is stale or invalid.
        SafetyStateStale = 6 => "safety-state-stale",
        /// The CAN interface is down or bus-off.
        BusDown = 7 => "bus-down",
        /// The IMU stopped delivering.
        ImuLost = 8 => "imu-lost",
        /// canio is shutting down.
        Shutdown = 9 => "shutdown",
    }
}

code_enum! {
    /// Phase of canio's CANopen master.
    pub enum MasterPhase {
        /// Not reported yet.
        Unknown = 0 => "unknown",
        /// Waiting for the nodes' boot-up, NMT reset.
        Booting = 1 => "booting",
        /// Writing PDO mappings, heartbeat consumer times etc. by SDO.
        Configuring = 2 => "configuring",
        /// SYNC running, PDOs exchanged.
        Operational = 3 => "operational",
        /// Riding through a bus failure: reopening the interface, re-booting the nodes.
        Recovering = 4 => "recovering",
        /// Stopped (shutdown).
        Stopped = 5 => "stopped",
    }
}

code_enum! {
    /// State of the CAN interface as SocketCAN reports it.
    pub enum BusState {
        /// Not known yet.
        Unknown = 0 => "unknown",
        /// Error active (normal).
        ErrorActive = 1 => "error-active",
        /// Error warning.
        ErrorWarning = 2 => "error-warning",
        /// Error passive.
        ErrorPassive = 3 => "error-passive",
        /// Bus-off.
        BusOff = 4 => "bus-off",
        /// Interface down or missing.
        Down = 5 => "down",
    }
}

code_enum! {
    /// The four CANopen nodes, index into [`DriveStatus::nodes`].
    pub enum NodeRole {
        /// Left wheel drive (default node id 1).
        WheelLeft = 0 => "wheel_left",
        /// Right wheel drive (default node id 2).
        WheelRight = 1 => "wheel_right",
        /// Posture (roll) actuator drive (default node id 3).
        Posture = 2 => "posture",
        /// IMU (default node id 4).
        Imu = 3 => "imu",
    }
}

/// Number of CANopen nodes in [`DriveStatus::nodes`].
pub const NODE_COUNT: usize = 4;

/// Status of one CANopen node.
///
/// Layout: 32 bytes, align 8.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Default, ZeroCopySend, serde::Serialize, serde::Deserialize,
)]
#[repr(C)]
#[type_name("porter::NodeStatus::v1")]
pub struct NodeStatus {
    /// Time since the last heartbeat, ns (`u64::MAX` = never seen).
    pub heartbeat_age_ns: u64,
    /// `CLOCK_MONOTONIC` of the last EMCY, ns (0 = none).
    pub last_emcy_stamp_ns: u64,
    /// EMCY frames received from this node.
    pub emcy_count: u32,
    /// Last statusword (drives; 0 for the IMU).
    pub statusword: u16,
    /// Last EMCY error code (0 = none / error reset).
    pub last_emcy_code: u16,
    /// CANopen node id.
    pub node_id: u8,
    /// [`NmtState`] code.
    pub nmt_state: u8,
    /// [`Cia402State`] code.
    pub cia402_state: u8,
    /// 1 = the heartbeat consumer declared the node lost.
    pub heartbeat_lost: u8,
    /// Error register (0x1001) of the last EMCY.
    pub emcy_error_register: u8,
    /// Zero.
    #[serde(skip)]
    pub _reserved: [u8; 3],
}

impl NodeStatus {
    /// NMT state (`None` for a code this build does not know).
    pub const fn nmt(&self) -> Option<NmtState> {
        NmtState::from_code(self.nmt_state)
    }

    /// Sets the NMT state.
    pub fn set_nmt(&mut self, state: NmtState) {
        self.nmt_state = state.code();
    }

    /// CiA 402 state (`None` for a code this build does not know).
    pub const fn cia402(&self) -> Option<Cia402State> {
        Cia402State::from_code(self.cia402_state)
    }

    /// Sets the CiA 402 state.
    pub fn set_cia402(&mut self, state: Cia402State) {
        self.cia402_state = state.code();
    }

    /// The heartbeat consumer declared the node lost.
    pub const fn is_lost(&self) -> bool {
        self.heartbeat_lost != 0
    }
}

/// Bus-wide counters since canio started (monotonic; they survive interface re-opens).
///
/// Layout: 96 bytes, align 8.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Default, ZeroCopySend, serde::Serialize, serde::Deserialize,
)]
#[repr(C)]
#[type_name("porter::BusCounters::v2")]
pub struct BusCounters {
    /// Frames received.
    pub frames_rx: u64,
    /// Frames sent.
    pub frames_tx: u64,
    /// Frames with a known id but a wrong length or content.
    pub malformed: u64,
    /// Frames with an id canio does not expect.
    pub unknown_id: u64,
    /// SocketCAN error frames.
    pub error_frames: u64,
    /// Bus-off events.
    pub bus_off_events: u64,
    /// SDO transfers aborted (by either side).
    pub sdo_aborts: u64,
    /// EMCY frames, all nodes.
    pub emcys: u64,
    /// Frames canio could not send (socket buffer full, interface down).
    pub tx_dropped: u64,
    /// Times the interface was reopened after a failure.
    pub reopens: u64,
    /// SYNC cycles that closed with at least one expected PDO missing.
    pub incomplete_cycles: u64,
    /// Frames the kernel dropped before canio read them (its socket's receive queue was full).
    pub rx_dropped: u64,
}

/// canio's view of the CANopen network. Published at a fixed low rate (and on change of
/// phase or quick-stop reason).
///
/// Layout: 256 bytes, align 8.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Default, ZeroCopySend, serde::Serialize, serde::Deserialize,
)]
#[repr(C)]
#[type_name("porter::DriveStatus::v2")]
pub struct DriveStatus {
    /// Header.
    pub header: Header,
    /// Per node, indexed by [`NodeRole`].
    pub nodes: [NodeStatus; NODE_COUNT],
    /// Bus-wide counters.
    pub bus: BusCounters,
    /// [`MasterPhase`] code.
    pub master_phase: u8,
    /// [`QuickStopReason`] code (0 = not in quick stop).
    pub quick_stop_reason: u8,
    /// [`BusState`] code.
    pub bus_state: u8,
    /// Zero.
    #[serde(skip)]
    pub _reserved: [u8; 5],
}
impl_payload!(DriveStatus, "porter::DriveStatus::v2");

impl DriveStatus {
    /// Status of one node.
    pub const fn node(&self, role: NodeRole) -> &NodeStatus {
        &self.nodes[role as usize]
    }

    /// Status of one node, mutable.
    pub fn node_mut(&mut self, role: NodeRole) -> &mut NodeStatus {
        &mut self.nodes[role as usize]
    }

    /// Master phase (`None` for an unknown code).
    pub const fn phase(&self) -> Option<MasterPhase> {
        MasterPhase::from_code(self.master_phase)
    }

    /// Sets the master phase.
    pub fn set_phase(&mut self, phase: MasterPhase) {
        self.master_phase = phase.code();
    }

    /// Quick-stop reason (`None` for an unknown code).
    pub const fn quick_stop(&self) -> Option<QuickStopReason> {
        QuickStopReason::from_code(self.quick_stop_reason)
    }

    /// Sets the quick-stop reason.
    pub fn set_quick_stop(&mut self, reason: QuickStopReason) {
        self.quick_stop_reason = reason.code();
    }

    /// Bus state (`None` for an unknown code).
    pub const fn bus(&self) -> Option<BusState> {
        BusState::from_code(self.bus_state)
    }

    /// Sets the bus state.
    pub fn set_bus(&mut self, state: BusState) {
        self.bus_state = state.code();
    }
}
