//! [`CanioCore`]: canio's functional core. It owns the CANopen [`Master`] and maps between it
//! and the topic payloads; the shell only moves frames, samples and time in and out.
//!
//! Inputs (every one takes `now_ns`, `CLOCK_MONOTONIC`): received bus items
//! ([`CanioCore::on_rx`]), the SYNC timer ([`CanioCore::on_tick`]), actuator commands
//! ([`CanioCore::on_command`]), the safety state ([`CanioCore::on_safety_state`]), the
//! interface going down and coming back ([`CanioCore::on_link_down`],
//! [`CanioCore::on_reopened`]), and shutdown ([`CanioCore::begin_shutdown`]).
//! Outputs: `SensorFrame`s (returned by `on_rx` / `on_tick`), the frames to send
//! ([`CanioCore::flush`]), the `DriveStatus` ([`CanioCore::drive_status`], due per
//! [`Tick::status_due`]) and [`CanioEvent`]s for the log ([`CanioCore::pop_event`]).
//!
//! Nothing here allocates after [`CanioCore::new`] (tested).

use porter_canbus::{BusErrorFrame, Rx};
use porter_canopen::frame::{CobKind, classify};
use porter_canopen::master::{BusEvent, IMU_SLOT, MasterStatus, NODE_COUNT};
use porter_canopen::{
    CanFrame, CommandError, Counters, Master, MasterConfig, MasterEvent, ParamsError,
    ProtocolParams, ResetRefused, RxError, RxEvent, TxBuf,
};
use porter_topics::{
    ActuatorCommand, BusCounters, BusState, DriveStatus, MasterPhase, QuickStopReason, SafetyLevel,
    SafetyState, SensorFrame,
};

use crate::map;

/// What canio adds to the master's configuration.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CoreConfig {
    /// Publish a `DriveStatus` every this many SYNC cycles (and at once on a change of phase,
    /// quick-stop reason or bus state). `can.control_rate_hz / can.drive_status_rate_hz`.
    pub status_every_cycles: u32,
    /// `Some(d)`: the safety state is required. Until the first one arrives the drives get
    /// zero torque whatever the commands say (the stack is still coming up: no latch); once
    /// one arrived, none for `d` quick-stops (reason `safety-state-stale`, latched).
    /// `None`: obey a safety state when one arrives (EMERGENCY → quick stop), but run without
    /// one.
    pub safety_stale_ns: Option<u64>,
}

impl CoreConfig {
    /// Decimation from the two rates (rounded, at least 1); the safety state not required.
    pub fn from_rates(control_rate_hz: f64, status_rate_hz: f64) -> Self {
        let every = (control_rate_hz / status_rate_hz).round();
        Self {
            status_every_cycles: if every.is_finite() && every >= 1.0 {
                every.min(f64::from(u32::MAX)) as u32
            } else {
                1
            },
            safety_stale_ns: None,
        }
    }
}

/// Why the core could not be built.
#[derive(Debug, thiserror::Error)]
pub enum CoreError {
    #[error(transparent)]
    Config(#[from] porter_canopen::config::FromConfigError),
    #[error("can: {0}")]
    Params(#[from] ParamsError),
}

/// Socket-level counts the master cannot see. All monotonic over the process's life.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct SocketCounters {
    /// Extended-id or remote frames (porter never uses them).
    pub foreign: u64,
    /// Every error frame the controller reported.
    pub error_frames: u64,
    /// Error frames with the bus-off class.
    pub bus_off: u64,
    /// Controller restarts after bus-off (error frames with the restarted class).
    pub restarts: u64,
    /// Frames written to the socket.
    pub tx_ok: u64,
    /// Frames the kernel dropped because the socket's receive queue was full (`SO_RXQ_OVFL`),
    /// over every socket canio opened.
    pub rx_dropped: u64,
    /// Sends refused with a full transmit queue (ENOBUFS).
    pub tx_queue_full: u64,
    /// Frames not sent because the interface was down.
    pub tx_lost_down: u64,
    /// Sends that failed for another reason.
    pub tx_errors: u64,
    /// The interface went down (or disappeared).
    pub link_downs: u64,
    /// Successful opens after the interface was down or missing.
    pub reopens: u64,
    /// Fault-reset requests (changes of `fault_reset_request`) passed to the master.
    pub resets_requested: u64,
    /// … of which the master refused.
    pub resets_refused: u64,
}

/// Result of one send, as the shell's socket reports it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TxOutcome {
    Sent,
    /// The transmit queue is full: the frame was dropped.
    QueueFull,
    /// Another error: the frame was dropped.
    Error,
    /// The interface is down: this frame and the rest of the batch are dropped.
    Down,
}

/// Result of [`CanioCore::flush`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Flushed {
    Ok,
    /// A send reported the interface down; the core is now in the link-down state.
    Down,
}

/// Result of one [`CanioCore::on_tick`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Tick {
    /// A SYNC went out (a new cycle started).
    pub sync_sent: bool,
    /// The cycle that SYNC closed, when it had not completed: publish it (`valid` = 0, the
    /// `missing` bits set).
    pub partial: Option<SensorFrame>,
    /// Publish [`CanioCore::drive_status`] now.
    pub status_due: bool,
}

/// Phase, quick-stop reason and bus state: a change of any publishes a `DriveStatus` at once.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Summary {
    pub phase: MasterPhase,
    pub quick_stop: QuickStopReason,
    pub bus: BusState,
}

/// What happened, for the log (see [`crate::EventLog`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum CanioEvent {
    /// From the master.
    Master(MasterEvent),
    /// The interface went down or disappeared: reopening.
    LinkDown,
    /// The interface is open again: every node re-boots.
    LinkUp {
        reopens: u64,
    },
    PhaseChanged {
        from: MasterPhase,
        to: MasterPhase,
    },
    QuickStopChanged {
        from: QuickStopReason,
        to: QuickStopReason,
    },
    BusStateChanged {
        from: BusState,
        to: BusState,
    },
    /// A command was refused (first of a run; the count is in the master's counters).
    CommandRejected(CommandError),
    /// Commands say enable = 0 (or are not valid) / enable = 1 again.
    CommandDisabled(bool),
    /// `fault_reset_request` changed: the master's answer.
    ResetRequested(Result<(), ResetRefused>),
    /// The safety state demands EMERGENCY / no longer does.
    SafetyEmergency(bool),
    /// The required safety state is stale / fresh again.
    SafetyStale(bool),
    /// Shutdown: the quick stop goes out with the next SYNC.
    Shutdown,
}

const EVENTS: usize = 32;

/// How long a reset refused by canio's own ending demand is retried [ns].
const RESET_RETRY_NS: u64 = 500_000_000;

/// Fixed ring of canio's own events (no allocation).
#[derive(Debug, Clone)]
struct Events {
    buf: [Option<CanioEvent>; EVENTS],
    head: usize,
    len: usize,
    dropped: u64,
}

impl Events {
    fn push(&mut self, e: CanioEvent) {
        if self.len == EVENTS {
            self.dropped += 1;
            return;
        }
        self.buf[(self.head + self.len) % EVENTS] = Some(e);
        self.len += 1;
    }

    fn pop(&mut self) -> Option<CanioEvent> {
        if self.len == 0 {
            return None;
        }
        let e = self.buf[self.head].take();
        self.head = (self.head + 1) % EVENTS;
        self.len -= 1;
        e
    }
}

/// The quick-stop demands canio makes on its own (the master only knows "requested").
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
struct Causes {
    command_disabled: bool,
    safety_emergency: bool,
    safety_stale: bool,
    shutdown: bool,
}

impl Causes {
    /// The most important active demand.
    fn first(&self) -> Option<QuickStopReason> {
        if self.shutdown {
            Some(QuickStopReason::Shutdown)
        } else if self.safety_emergency {
            Some(QuickStopReason::SafetyState)
        } else if self.safety_stale {
            Some(QuickStopReason::SafetyStateStale)
        } else if self.command_disabled {
            Some(QuickStopReason::CommandDisabled)
        } else {
            None
        }
    }
}

/// canio's functional core.
#[derive(Debug, Clone)]
pub struct CanioCore {
    master: Master,
    cfg: CoreConfig,
    tx: TxBuf,
    sock: SocketCounters,
    link_up: bool,
    bus: BusState,
    /// Set by a bus failure; cleared once every node is operational again.
    recovering: bool,
    causes: Causes,
    /// Which of `causes` was first when the master latched `Requested`.
    requested_cause: Option<QuickStopReason>,
    reset_counter: Option<u32>,
    /// A reset refused because canio's own quick-stop demand stood: retried until then.
    reset_deferred_until_ns: Option<u64>,
    rejecting: bool,
    last_safety_ns: Option<u64>,
    started_ns: Option<u64>,
    cycles_since_status: u32,
    reported: Option<Summary>,
    emcy_stamp_ns: [u64; NODE_COUNT],
    /// The current socket's drop counter as last reported (a reopened socket starts at 0).
    rx_dropped_socket: u32,
    /// Master `BusOff` events that canio caused by reporting a link-down (not logged twice).
    own_bus_off: u32,
    /// SYNCs sent since [`CanioCore::begin_shutdown`].
    shutdown_syncs: u8,
    events: Events,
}

impl CanioCore {
    pub fn new(
        params: ProtocolParams,
        master_cfg: MasterConfig,
        cfg: CoreConfig,
    ) -> Result<Self, ParamsError> {
        Ok(Self {
            master: Master::new(params, master_cfg)?,
            cfg,
            tx: TxBuf::new(),
            sock: SocketCounters::default(),
            link_up: true,
            bus: BusState::ErrorActive,
            recovering: false,
            causes: Causes::default(),
            requested_cause: None,
            reset_counter: None,
            reset_deferred_until_ns: None,
            rejecting: false,
            last_safety_ns: None,
            started_ns: None,
            cycles_since_status: 0,
            reported: None,
            emcy_stamp_ns: [0; NODE_COUNT],
            rx_dropped_socket: 0,
            own_bus_off: 0,
            shutdown_syncs: 0,
            events: Events {
                buf: [None; EVENTS],
                head: 0,
                len: 0,
                dropped: 0,
            },
        })
    }

    /// From porter.toml: `[can]` for the master and the decimation; the safety state is
    /// required (stale after the registry's deadline for `porter/safety_state`) when
    /// `require_safety_state`.
    pub fn from_config(
        cfg: &porter_config::Config,
        require_safety_state: bool,
    ) -> Result<Self, CoreError> {
        let (params, master_cfg) = porter_canopen::config::from_config(cfg)?;
        let mut core_cfg =
            CoreConfig::from_rates(cfg.can.control_rate_hz, cfg.can.drive_status_rate_hz);
        if require_safety_state {
            let rates = porter_topics::Rates::new(cfg.can.control_rate_hz, cfg.mpc.ts());
            // The registry's deadline, at least `watchdog.deadline_floor` (the one the watchdog
            // applies to every other topic).
            let floor = core::time::Duration::from_secs_f64(cfg.watchdog.deadline_floor);
            core_cfg.safety_stale_ns = porter_topics::SAFETY_STATE
                .spec()
                .stale_after_at_least(&rates, floor)
                .map(|d| d.as_nanos().min(u128::from(u64::MAX)) as u64);
        }
        Ok(Self::new(params, master_cfg, core_cfg)?)
    }

    /// Start without an interface (`--wait-for-iface`): the master runs but nothing reaches
    /// the bus until [`CanioCore::on_reopened`]. Unlike [`CanioCore::on_link_down`] this
    /// latches no quick stop: nothing was ever started.
    pub fn start_without_link(&mut self) {
        self.link_up = false;
        self.bus = BusState::Down;
    }

    pub fn master(&self) -> &Master {
        &self.master
    }

    pub fn params(&self) -> &ProtocolParams {
        self.master.params()
    }

    pub fn config(&self) -> &CoreConfig {
        &self.cfg
    }

    pub fn socket_counters(&self) -> &SocketCounters {
        &self.sock
    }

    pub fn counters(&self) -> &Counters {
        self.master.counters()
    }

    pub fn link_up(&self) -> bool {
        self.link_up
    }

    /// When the shell must call [`CanioCore::on_tick`] next at the latest (the next SYNC or
    /// master heartbeat; "now" before the first tick).
    pub fn next_deadline_ns(&self) -> u64 {
        self.master.next_deadline_ns()
    }

    // --- inputs ---------------------------------------------------------------------------

    /// One item read from the socket. A completed cycle comes back as its `SensorFrame`.
    /// Dropped frames are counted (by the master) and returned for a DEBUG log.
    pub fn on_rx(&mut self, now_ns: u64, rx: &Rx) -> Result<Option<SensorFrame>, RxError> {
        match rx {
            Rx::Frame(f) => self.on_frame(now_ns, f),
            Rx::Error(e) => {
                self.on_error_frame(now_ns, e);
                Ok(None)
            }
            Rx::Foreign { .. } => {
                self.sock.foreign += 1;
                Ok(None)
            }
        }
    }

    fn on_frame(&mut self, now_ns: u64, f: &CanFrame) -> Result<Option<SensorFrame>, RxError> {
        let emcys = self.master.counters().emcy;
        let r = self.master.on_frame(now_ns, f);
        if self.master.counters().emcy != emcys
            && let CobKind::Emcy(node) = classify(f.id())
            && let Some(slot) = self.slot_of(node)
        {
            self.emcy_stamp_ns[slot] = now_ns;
        }
        match r? {
            RxEvent::CycleComplete => {
                let valid = self.data_trusted(now_ns);
                Ok(Some(map::sensor_frame(self.master.cycle(), valid)))
            }
            RxEvent::None => Ok(None),
        }
    }

    fn on_error_frame(&mut self, now_ns: u64, e: &BusErrorFrame) {
        self.sock.error_frames += 1;
        if e.bus_off {
            self.sock.bus_off += 1;
            self.bus = BusState::BusOff;
            self.recovering = true;
            self.master.on_bus_event(now_ns, BusEvent::BusOff);
        } else if e.restarted {
            self.sock.restarts += 1;
            self.bus = BusState::ErrorActive;
            self.master.on_bus_event(now_ns, BusEvent::Restarted);
        } else if e.error_passive {
            if self.bus != BusState::BusOff {
                self.bus = BusState::ErrorPassive;
            }
            self.master.on_bus_event(now_ns, BusEvent::ErrorPassive);
        } else {
            self.master.on_bus_event(now_ns, BusEvent::ErrorFrame);
        }
    }

    /// The latest actuator command. Enabled (`valid` and `enable` = 1): its torques go to the
    /// master (a non-finite one is refused and counted; the previous command keeps ageing).
    /// Disabled: zero torque and a quick stop (reason `command-disabled`) while it lasts; the
    /// latch then needs a reset. A change of `fault_reset_request` (against the previous
    /// command; the first command seen only sets the baseline) asks the master for a reset,
    /// after the torques are taken (so a fresh command does not count as stale).
    pub fn on_command(&mut self, now_ns: u64, cmd: &ActuatorCommand) {
        let enabled = map::command_enabled(cmd);
        let awaiting_safety = self.cfg.safety_stale_ns.is_some() && self.last_safety_ns.is_none();
        let torque = if enabled && !awaiting_safety {
            map::torque_command(cmd)
        } else {
            porter_canopen::TorqueCommand::default()
        };
        match self.master.set_command(&torque) {
            Ok(()) => self.rejecting = false,
            Err(e) => {
                if !self.rejecting {
                    self.events.push(CanioEvent::CommandRejected(e));
                }
                self.rejecting = true;
            }
        }
        if self.causes.command_disabled == enabled {
            self.causes.command_disabled = !enabled;
            self.events.push(CanioEvent::CommandDisabled(!enabled));
        }
        self.apply_causes();
        let counter = cmd.fault_reset_request;
        if self
            .reset_counter
            .replace(counter)
            .is_some_and(|c| c != counter)
        {
            self.request_reset(now_ns);
        }
    }

    fn request_reset(&mut self, now_ns: u64) {
        let r = self.master.request_reset();
        self.sock.resets_requested += 1;
        if r.is_err() {
            self.sock.resets_refused += 1;
        }
        // The watchdog's reset reaches canio twice: its safety state (no longer EMERGENCY) and
        // control's command (a new reset counter). When the command comes first, canio's own
        // demand from the old safety state still stands: retry once that demand ends.
        self.reset_deferred_until_ns = (r == Err(ResetRefused::QuickStopRequested))
            .then_some(now_ns.saturating_add(RESET_RETRY_NS));
        self.events.push(CanioEvent::ResetRequested(r));
    }

    /// A deferred reset whose blocking demand just ended.
    fn retry_deferred_reset(&mut self, now_ns: u64) {
        if let Some(until) = self.reset_deferred_until_ns
            && self.causes.first().is_none()
        {
            self.reset_deferred_until_ns = None;
            if now_ns <= until {
                self.request_reset(now_ns);
            }
        }
    }

    /// The watchdog's safety state: EMERGENCY (or a sample that is not valid / an unknown
    /// level) quick-stops the drives while it lasts (reason `safety-state`).
    pub fn on_safety_state(&mut self, now_ns: u64, s: &SafetyState) {
        self.last_safety_ns = Some(now_ns);
        let emergency = s.effective_level() == SafetyLevel::Emergency;
        if emergency != self.causes.safety_emergency {
            self.causes.safety_emergency = emergency;
            self.events.push(CanioEvent::SafetyEmergency(emergency));
        }
        self.update_safety_stale(now_ns);
        self.apply_causes();
        self.retry_deferred_reset(now_ns);
    }

    /// The interface went down or disappeared (a read or send said so). The master is told
    /// "bus-off": it latches a quick stop (reason `bus-down`) and sends nothing until
    /// [`CanioCore::on_reopened`]. Idempotent.
    pub fn on_link_down(&mut self, now_ns: u64) {
        if !self.link_up {
            return;
        }
        self.link_up = false;
        self.bus = BusState::Down;
        self.recovering = true;
        self.sock.link_downs += 1;
        self.own_bus_off += 1;
        self.master.on_bus_event(now_ns, BusEvent::BusOff);
        self.tx.clear();
        self.events.push(CanioEvent::LinkDown);
    }

    /// The socket's drop counter (`CanBus::rx_dropped`): frames the kernel discarded because
    /// canio did not read them in time. Counted into `rx_dropped`.
    pub fn on_rx_dropped(&mut self, socket_total: u32) {
        let delta = socket_total.wrapping_sub(self.rx_dropped_socket);
        self.rx_dropped_socket = socket_total;
        self.sock.rx_dropped += u64::from(delta);
    }

    /// The interface is open and up again: the master re-boots every node (NMT reset
    /// communication to all). The quick-stop latch stays until a reset.
    pub fn on_reopened(&mut self, now_ns: u64) {
        self.link_up = true;
        self.rx_dropped_socket = 0;
        self.bus = BusState::ErrorActive;
        self.sock.reopens += 1;
        self.master.on_bus_event(now_ns, BusEvent::Restarted);
        self.events.push(CanioEvent::LinkUp {
            reopens: self.sock.reopens,
        });
    }

    /// SIGTERM: latch a quick stop (reason `shutdown`). The next [`CanioCore::on_tick`] that
    /// sends SYNC carries the quick-stop controlword to every started drive; the RPDOs are
    /// synchronous, so the drives apply it at the SYNC after that: keep ticking until
    /// [`CanioCore::shutdown_done`].
    pub fn begin_shutdown(&mut self) {
        if !self.causes.shutdown {
            self.causes.shutdown = true;
            self.events.push(CanioEvent::Shutdown);
        }
        self.apply_causes();
    }

    pub fn shutting_down(&self) -> bool {
        self.causes.shutdown
    }

    /// The quick stop has reached the drives: two SYNCs went out since
    /// [`CanioCore::begin_shutdown`] (the first carries the controlword, the second applies it),
    /// or there is no bus to send on.
    pub fn shutdown_done(&self) -> bool {
        self.causes.shutdown && (self.shutdown_syncs >= 2 || !self.link_up)
    }

    /// The SYNC timer (call it at [`CanioCore::next_deadline_ns`], at least once per SYNC
    /// period): the master's cycle (SYNC + RPDOs when due, boot, heartbeats, timeouts) into
    /// the transmit buffer ([`CanioCore::flush`] sends it), the closed cycle if it was
    /// incomplete, and whether a `DriveStatus` is due.
    pub fn on_tick(&mut self, now_ns: u64) -> Tick {
        if self.started_ns.is_none() {
            self.started_ns = Some(now_ns);
            // A clean boot of every node whatever it did before canio started (powered earlier,
            // configured by a previous canio): NMT reset communication to all at once, instead
            // of waiting `bootup_wait_ms` for nodes that are silent.
            if self.link_up {
                self.master.reboot(now_ns);
            }
        }
        self.update_safety_stale(now_ns);
        self.apply_causes();
        self.tx.clear();
        let out = self.master.on_tick(now_ns, &mut self.tx);
        let partial = out.closed_incomplete.map(|c| map::sensor_frame(&c, false));
        if out.sync_sent {
            self.cycles_since_status = self.cycles_since_status.saturating_add(1);
            if self.causes.shutdown {
                self.shutdown_syncs = self.shutdown_syncs.saturating_add(1);
            }
        }
        let summary = self.summary(now_ns);
        let changed = self.reported != Some(summary);
        if changed {
            let before = self.reported.unwrap_or(Summary {
                phase: MasterPhase::Unknown,
                quick_stop: QuickStopReason::None,
                bus: BusState::Unknown,
            });
            if before.phase != summary.phase {
                self.events.push(CanioEvent::PhaseChanged {
                    from: before.phase,
                    to: summary.phase,
                });
            }
            if before.quick_stop != summary.quick_stop {
                self.events.push(CanioEvent::QuickStopChanged {
                    from: before.quick_stop,
                    to: summary.quick_stop,
                });
            }
            if before.bus != summary.bus {
                self.events.push(CanioEvent::BusStateChanged {
                    from: before.bus,
                    to: summary.bus,
                });
            }
        }
        let status_due = changed || self.cycles_since_status >= self.cfg.status_every_cycles;
        if status_due {
            self.cycles_since_status = 0;
            self.reported = Some(summary);
        }
        Tick {
            sync_sent: out.sync_sent,
            partial,
            status_due,
        }
    }

    /// The frames of the last tick, not yet sent.
    pub fn pending_tx(&self) -> &[CanFrame] {
        self.tx.as_slice()
    }

    /// Sends the frames of the last tick through `send`, in order, and counts the outcomes.
    /// A `Down` drops the rest and puts the core in the link-down state.
    pub fn flush(&mut self, now_ns: u64, mut send: impl FnMut(&CanFrame) -> TxOutcome) -> Flushed {
        let mut down = false;
        for f in self.tx.iter() {
            if down {
                self.sock.tx_lost_down += 1;
                continue;
            }
            match send(f) {
                TxOutcome::Sent => self.sock.tx_ok += 1,
                TxOutcome::QueueFull => self.sock.tx_queue_full += 1,
                TxOutcome::Error => self.sock.tx_errors += 1,
                TxOutcome::Down => {
                    down = true;
                    self.sock.tx_lost_down += 1;
                }
            }
        }
        self.tx.clear();
        if down {
            self.on_link_down(now_ns);
            Flushed::Down
        } else {
            Flushed::Ok
        }
    }

    /// Next event for the log, oldest first (canio's own, then the master's).
    pub fn pop_event(&mut self) -> Option<CanioEvent> {
        if let Some(e) = self.events.pop() {
            return Some(e);
        }
        while let Some(e) = self.master.pop_event() {
            if matches!(e, MasterEvent::BusOff) && self.own_bus_off > 0 {
                self.own_bus_off -= 1;
                continue;
            }
            return Some(CanioEvent::Master(e));
        }
        None
    }

    /// Events dropped because canio's own queue was full (the master counts its own).
    pub fn events_dropped(&self) -> u64 {
        self.events.dropped
    }

    // --- outputs --------------------------------------------------------------------------

    /// The `DriveStatus` now (header `valid` = 1; stamp and seq are the publisher's).
    pub fn drive_status(&self, now_ns: u64) -> DriveStatus {
        let st = self.master.status(now_ns);
        let mut d = DriveStatus::default();
        for (i, n) in st.nodes.iter().enumerate() {
            d.nodes[i] = map::node_status(n, self.emcy_stamp_ns[i]);
        }
        d.bus = self.bus_counters(&st.counters);
        let s = self.summary_of(&st);
        d.set_phase(s.phase);
        d.set_quick_stop(s.quick_stop);
        d.set_bus(s.bus);
        d.header.set_valid(true);
        d
    }

    /// Phase, quick-stop reason and bus state now.
    pub fn summary(&mut self, now_ns: u64) -> Summary {
        let st = self.master.status(now_ns);
        if self.recovering && self.link_up && !st.bus_off && map::nodes_operational(&st.nodes) {
            self.recovering = false;
        }
        self.summary_of(&st)
    }

    fn summary_of(&self, st: &MasterStatus) -> Summary {
        let phase = if self.causes.shutdown {
            MasterPhase::Stopped
        } else if self.recovering || !self.link_up || st.bus_off {
            MasterPhase::Recovering
        } else {
            map::boot_phase(&st.nodes)
        };
        let quick_stop = if self.causes.shutdown {
            QuickStopReason::Shutdown
        } else {
            match st.quick_stop {
                None => QuickStopReason::None,
                Some(r) => map::quick_stop_reason(r, self.params().imu.node, self.requested_cause),
            }
        };
        Summary {
            phase,
            quick_stop,
            bus: self.bus,
        }
    }

    /// The payload's bus counters: the master's plus the socket's (see docs/canio.md).
    pub fn bus_counters(&self, c: &Counters) -> BusCounters {
        let s = &self.sock;
        let w = u64::from;
        BusCounters {
            frames_rx: w(c.rx_frames) + s.foreign,
            frames_tx: s.tx_ok,
            malformed: w(c.malformed) + w(c.bad_statusword) + w(c.sdo_unexpected),
            unknown_id: w(c.unknown_id) + w(c.unexpected) + s.foreign,
            error_frames: s.error_frames,
            bus_off_events: s.bus_off,
            sdo_aborts: w(c.sdo_aborts),
            emcys: w(c.emcy),
            tx_dropped: s.tx_queue_full + s.tx_lost_down + s.tx_errors + w(c.tx_overflow),
            rx_dropped: s.rx_dropped,
            reopens: s.reopens + s.restarts,
            incomplete_cycles: w(c.incomplete_cycles),
        }
    }

    // --- internals ------------------------------------------------------------------------

    fn slot_of(&self, node: porter_canopen::NodeId) -> Option<usize> {
        let p = self.params();
        (0..3)
            .find(|&i| p.drives[i].node == node)
            .or((p.imu.node == node).then_some(IMU_SLOT))
    }

    /// The bus is up and every node started, heard and delivering.
    fn data_trusted(&self, now_ns: u64) -> bool {
        if !self.link_up || matches!(self.bus, BusState::BusOff | BusState::Down) {
            return false;
        }
        (0..NODE_COUNT).all(|i| {
            self.master
                .node_report(i, now_ns)
                .is_some_and(|n| map::nodes_operational(core::slice::from_ref(&n)))
        })
    }

    fn update_safety_stale(&mut self, now_ns: u64) {
        let Some(limit) = self.cfg.safety_stale_ns else {
            return;
        };
        // Before the first safety state the commands are held at zero instead (on_command).
        let stale = self
            .last_safety_ns
            .is_some_and(|t| now_ns.saturating_sub(t) > limit);
        if stale != self.causes.safety_stale {
            self.causes.safety_stale = stale;
            self.events.push(CanioEvent::SafetyStale(stale));
        }
    }

    /// Tells the master whether canio itself demands a quick stop (every call while it lasts,
    /// as the master asks).
    fn apply_causes(&mut self) {
        match self.causes.first() {
            Some(cause) => {
                if self.master.quick_stop_cause().is_none() {
                    self.requested_cause = Some(cause);
                }
                self.master.request_quick_stop();
            }
            None => self.master.clear_quick_stop_request(),
        }
    }
}
