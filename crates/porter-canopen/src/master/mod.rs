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
//!
//! One file per concern, each an `impl Master` block: `boot.rs` (SDO configuration, NMT, the
//! boot sequence), `receive.rs` (frames and bus events in), `heartbeat.rs` (production and
//! consumption), `cycle.rs` (SYNC, the RPDOs, the CiA 402 walk and the torque command),
//! `quick_stop.rs` (the latch, its causes and the explicit reset); the public types in
//! `types.rs`.

use crate::cia402::{State, cw};
use crate::codec::{
    DecodeError, Emcy, Message, NmtCommand, NmtState, decode_message, encode_heartbeat, encode_nmt,
    encode_sync,
};
use crate::frame::{CanFrame, FrameBuf, NodeId};
use crate::od::{self, ObjAddr};
use crate::pdo::{DriveRpdo1, DriveTpdo1, DriveTpdo2, ImuTpdo1, ImuTpdo2, encode_drive_rpdo1};
use crate::scaling::{Axis, NodeKind, ParamsError, ProtocolParams};
use crate::sdo::{AbortCode, SdoData, SdoRequest, SdoResponse, encode_sdo_request};

mod boot;
mod cycle;
mod heartbeat;
mod quick_stop;
mod receive;
mod types;

pub use boot::{SdoStep, boot_sequence, porter_maps};
pub use porter_config::ConfigureMode;
pub use types::*;

/// Number of nodes the master manages: three drives and the IMU.
pub const NODE_COUNT: usize = 4;
/// Index of the IMU in the node arrays (drives are at [`Axis::index`]).
pub const IMU_SLOT: usize = 3;
/// Capacity of the event queue; older events are kept, newer ones counted as dropped.
pub const EVENT_CAPACITY: usize = 64;

/// What canio's boot writes to a drive beyond porter's PDO layout, mode and safety objects
/// (`[can.wheel_left]` … of porter.toml): the optional CST objects, each written then read
/// back, and the vendor's objects.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct DriveSetup {
    /// Write 0x60C2 interpolation time period = the SYNC period
    /// (`ProtocolParams::sync_period_us`, [`od::interpolation_period`]).
    pub interpolation_period: bool,
    /// 0x6072 max torque, ‰ of the rated torque.
    pub max_torque_permille: Option<u16>,
    /// 0x6087 torque slope, ‰ of the rated torque per second.
    pub torque_slope_permille_s: Option<u32>,
    /// Vendor objects, written in this order after porter's own objects (before NMT start),
    /// each read back.
    pub vendor: Vec<VendorWrite>,
}

/// One write of a vendor's object (`[[can.<drive>.sdo]]`): the value with its type's length.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct VendorWrite {
    pub addr: ObjAddr,
    pub data: SdoData,
}

/// The shipped drives' setup (config/porter.toml): 0x60C2 = the SYNC period and 0x6072 =
/// control's own torque limits (10 N·m of the wheels' 10 N·m, 12.06 N·m of the posture
/// drive's 20 N·m), no torque slope, no vendor objects.
fn shipped_drive_setup(max_torque_permille: u16) -> DriveSetup {
    DriveSetup {
        interpolation_period: true,
        max_torque_permille: Some(max_torque_permille),
        torque_slope_permille_s: None,
        vendor: Vec::new(),
    }
}

/// Master timing and policy (what only canio needs to know).
#[derive(Debug, Clone, PartialEq, Eq)]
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
    /// Whether the boot writes each node's PDO parameters or only verifies them.
    pub configure: ConfigureMode,
    /// What the boot writes to each drive besides (indexed by [`Axis::index`]).
    pub drives: [DriveSetup; 3],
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
            configure: ConfigureMode::Write,
            drives: [
                shipped_drive_setup(1000),
                shipped_drive_setup(1000),
                shipped_drive_setup(603),
            ],
        }
    }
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
    kind: NodeKind,
    phase: NodePhase,
    steps: Vec<SdoStep>,
    step: usize,
    attempts: u8,
    /// The object of the request in flight (an initiate, or a segment of its upload).
    outstanding: Option<ObjAddr>,
    /// A segmented upload past its initiate: the toggle of the next segment, the bytes so far.
    upload: Option<Upload>,
    /// A request to send at the next tick: the next segment request, or an abort.
    next: Option<SdoRequest>,
    /// 0x1008 as this boot read it (`None` before).
    name: Option<Result<DeviceName, AbortCode>>,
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
    fn new(id: NodeId, kind: NodeKind, steps: Vec<SdoStep>) -> Self {
        Self {
            id,
            kind,
            phase: NodePhase::WaitingBootUp,
            steps,
            step: 0,
            attempts: 0,
            outstanding: None,
            upload: None,
            next: None,
            name: None,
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
        matches!(self.kind, NodeKind::Drive(_))
    }

    fn status(&self, now_ns: u64) -> NodeReport {
        NodeReport {
            node: self.id,
            kind: self.kind,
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
        self.upload = None;
        self.next = None;
        self.name = None;
        self.failure = None;
        self.send_start = false;
        self.fault_reset = FaultReset::Idle;
        self.enabled_seen = false;
        self.missed_cycles = 0;
        self.tpdo_lost = false;
        self.hb_lost = false;
    }
}

/// A segmented upload in progress (the name read of the boot).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Upload {
    /// The toggle bit the next segment must carry.
    toggle: bool,
    /// Bytes received so far.
    received: u32,
    name: DeviceName,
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
    qs_first: Option<QuickStopCause>,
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
            |kind: NodeKind, id: NodeId| NodeCtx::new(id, kind, boot_sequence(&params, &cfg, kind));
        let nodes = [
            node(NodeKind::Drive(Axis::WheelLeft), params.drives[0].node),
            node(NodeKind::Drive(Axis::WheelRight), params.drives[1].node),
            node(NodeKind::Drive(Axis::Posture), params.drives[2].node),
            node(NodeKind::Imu, params.imu.node),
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

    /// The cycle being filled (complete when [`RxEvent::CycleComplete`] was returned).
    pub fn cycle(&self) -> &SensorCycle {
        &self.cycle
    }

    pub fn counters(&self) -> &Counters {
        &self.counters
    }

    pub fn quick_stop_cause(&self) -> Option<QuickStopCause> {
        self.qs_first
    }

    /// Every drive in Operation enabled and no quick stop latched.
    pub fn all_enabled(&self) -> bool {
        self.all_enabled
    }

    pub fn node_report(&self, slot: usize, now_ns: u64) -> Option<NodeReport> {
        self.nodes.get(slot).map(|n| n.status(now_ns))
    }

    /// The device name (0x1008) node slot `slot` gave at its last boot, or the abort code it
    /// refused it with; `None` before its boot read it.
    pub fn device_name(&self, slot: usize) -> Option<Result<&DeviceName, AbortCode>> {
        self.nodes
            .get(slot)?
            .name
            .as_ref()
            .map(|r| r.as_ref().map_err(|&c| c))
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
