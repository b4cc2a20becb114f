//! canio's log lines: one fixed message per kind of event, with the node id and role as fields,
//! so tests and people can grep for them ("all drives operation enabled", "phase changed" …).
//! INFO and WARN are for users (what happened to the robot), DEBUG for developers.

use porter_canopen::master::{BootFailure, MasterEvent};
use porter_canopen::{NodeId, ProtocolParams};

use porter_proc::Throttle;

use crate::core::CanioEvent;
use crate::map::{master_reason_name, role_name};

/// `0x8130`-style display of an EMCY code (no allocation).
struct Hex16(u16);

impl core::fmt::Display for Hex16 {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(f, "{:#06x}", self.0)
    }
}

fn role(params: &ProtocolParams, node: NodeId) -> &'static str {
    role_name(params.kind_of(node))
}

/// canio's log of its events: one fixed line per event, SYNC overruns at most once a second
/// with how many there were and the worst (on a loaded machine they come in bursts, and a line
/// per SYNC would add to the load that causes them; the counter in DriveStatus has every one).
#[derive(Debug, Default)]
pub struct EventLog {
    overruns: Throttle,
    overruns_pending: u64,
    worst_late_ns: u64,
}

impl EventLog {
    /// Logs one event.
    pub fn log(&mut self, ev: &CanioEvent, params: &ProtocolParams) {
        match *ev {
            CanioEvent::Master(MasterEvent::SyncOverrun { late_ns }) => {
                self.sync_overrun(late_ns, porter_topics::monotonic_ns())
            }
            _ => log_event(ev, params),
        }
    }

    fn sync_overrun(&mut self, late_ns: u64, now_ns: u64) {
        self.overruns_pending += 1;
        self.worst_late_ns = self.worst_late_ns.max(late_ns);
        if self.overruns.hit(now_ns).is_some() {
            tracing::warn!(
                overruns = self.overruns_pending,
                worst_late_us = self.worst_late_ns / 1_000,
                "SYNC overrun: ticks came later than a whole period (logged at most once a second)"
            );
            self.overruns_pending = 0;
            self.worst_late_ns = 0;
        }
    }
}

/// One event's line ([`EventLog::log`] takes the SYNC overruns).
fn log_event(ev: &CanioEvent, params: &ProtocolParams) {
    match *ev {
        CanioEvent::Master(e) => log_master_event(&e, params),
        CanioEvent::LinkDown => {
            tracing::warn!(
                "CAN interface down: drives quick-stopped by their own timeouts, reopening"
            );
            porter_proc::sd::status(format_args!("CAN interface down: reopening"));
        }
        CanioEvent::LinkUp { reopens } => {
            tracing::info!(reopens, "CAN interface reopened: rebooting every node")
        }
        CanioEvent::PhaseChanged { from, to } => {
            tracing::info!(from = from.name(), to = to.name(), "phase changed");
            porter_proc::sd::status(format_args!("bus phase {}", to.name()));
        }
        CanioEvent::QuickStopChanged { from, to } => {
            if to == porter_topics::QuickStopReason::None {
                tracing::info!(from = from.name(), "quick stop cleared");
                porter_proc::sd::status(format_args!("drives released (quick stop cleared)"));
            } else {
                tracing::warn!(reason = to.name(), "drives held in quick stop");
                porter_proc::sd::status(format_args!("drives in quick stop: {}", to.name()));
            }
        }
        CanioEvent::BusStateChanged { from, to } => {
            tracing::info!(from = from.name(), to = to.name(), "bus state changed")
        }
        CanioEvent::CommandRejected(e) => {
            tracing::warn!(error = %e, "actuator command refused (counted; further refusals are only counted)")
        }
        CanioEvent::CommandDisabled(true) => {
            tracing::warn!("actuator command disabled (enable = 0 or not valid): quick stop")
        }
        CanioEvent::CommandDisabled(false) => tracing::info!("actuator command enabled again"),
        CanioEvent::ResetRequested(Ok(())) => {
            tracing::info!("fault reset requested: resetting the drives")
        }
        CanioEvent::ResetRequested(Err(e)) => {
            tracing::warn!(refused = %e, "fault reset requested but refused")
        }
        CanioEvent::SafetyEmergency(true) => {
            tracing::warn!("safety state EMERGENCY: quick stop")
        }
        CanioEvent::SafetyEmergency(false) => tracing::info!("safety state no longer EMERGENCY"),
        CanioEvent::SafetyStale(true) => {
            tracing::warn!("safety state missing or stale: quick stop")
        }
        CanioEvent::SafetyStale(false) => tracing::info!("safety state fresh again"),
        CanioEvent::Shutdown => tracing::info!("shutdown: quick stop to the drives"),
    }
}

fn log_master_event(e: &MasterEvent, p: &ProtocolParams) {
    match *e {
        MasterEvent::BootUp { node } => {
            tracing::info!(node = node.get(), role = role(p, node), "node boot-up")
        }
        MasterEvent::ResetCommunicationSent { node } => tracing::info!(
            node = node.get(),
            role = role(p, node),
            "NMT reset communication sent (no boot-up seen)"
        ),
        MasterEvent::Started { node } => tracing::info!(
            node = node.get(),
            role = role(p, node),
            "node configured and started"
        ),
        MasterEvent::DeviceName {
            node,
            name: Ok(name),
        } => tracing::info!(
            node = node.get(),
            role = role(p, node),
            name = %name,
            truncated = name.truncated(),
            announced_len = name.announced_len(),
            "device name (0x1008)"
        ),
        MasterEvent::DeviceName {
            node,
            name: Err(code),
        } => tracing::info!(
            node = node.get(),
            role = role(p, node),
            refused = %code,
            "no device name (0x1008 refused)"
        ),
        MasterEvent::BootFailed { node, failure } => {
            let detail = match failure {
                BootFailure::SdoAbort { addr, code } => format!("SDO abort {code} at {addr}"),
                BootFailure::Mismatch {
                    addr,
                    expected,
                    got,
                } => format!("{addr} is {got:#x}, expected {expected:#x}"),
                BootFailure::Protocol { addr } => format!("protocol error at {addr}"),
                BootFailure::ClientAbort { addr, code } => {
                    format!("canio aborted the transfer of {addr}: {code}")
                }
            };
            tracing::error!(
                node = node.get(),
                role = role(p, node),
                %detail,
                "node configuration failed (waits for its next boot-up)"
            )
        }
        MasterEvent::SdoRetry {
            node,
            addr,
            attempt,
        } => tracing::warn!(
            node = node.get(),
            role = role(p, node),
            %addr,
            attempt,
            "SDO timeout, retrying"
        ),
        MasterEvent::SdoTimeout { node, addr } => tracing::warn!(
            node = node.get(),
            role = role(p, node),
            %addr,
            "SDO retries exhausted: booting the node again"
        ),
        MasterEvent::HeartbeatLost { node, silent_ns } => tracing::warn!(
            node = node.get(),
            role = role(p, node),
            silent_ms = silent_ns / 1_000_000,
            "node heartbeat lost"
        ),
        MasterEvent::HeartbeatRestored { node } => tracing::info!(
            node = node.get(),
            role = role(p, node),
            "node heartbeat restored"
        ),
        MasterEvent::UnexpectedBootUp { node } => tracing::warn!(
            node = node.get(),
            role = role(p, node),
            "unexpected boot-up: the node reset"
        ),
        MasterEvent::NotOperational { node, state } => tracing::warn!(
            node = node.get(),
            role = role(p, node),
            state = ?state,
            "started node is not operational"
        ),
        MasterEvent::TpdoLost { node } => {
            tracing::warn!(node = node.get(), role = role(p, node), "node TPDOs lost")
        }
        MasterEvent::TpdoRestored { node } => tracing::info!(
            node = node.get(),
            role = role(p, node),
            "node TPDOs restored"
        ),
        MasterEvent::StateChanged { node, from, to } => tracing::info!(
            node = node.get(),
            role = role(p, node),
            from = from.map_or("unknown", |s| s.name()),
            to = to.map_or("invalid statusword", |s| s.name()),
            "drive state changed"
        ),
        MasterEvent::Emcy { node, emcy } => {
            let code = Hex16(emcy.code);
            if emcy.is_reset() {
                tracing::info!(node = node.get(), role = role(p, node), "EMCY error reset")
            } else {
                tracing::warn!(
                    node = node.get(),
                    role = role(p, node),
                    %code,
                    register = emcy.register,
                    "EMCY"
                )
            }
        }
        MasterEvent::QuickStop { reason } => tracing::warn!(
            reason = master_reason_name(reason),
            node = reason.node().map(NodeId::get),
            "quick stop latched"
        ),
        MasterEvent::ResetDone => {
            tracing::info!("quick stop reset done: enabling the drives again")
        }
        MasterEvent::FaultResetFailed { node } => tracing::error!(
            node = node.get(),
            role = role(p, node),
            "fault reset failed: the drive stays in Fault"
        ),
        MasterEvent::AllEnabled { at_ns } => {
            tracing::info!(sync_ns = at_ns, "all drives operation enabled")
        }
        MasterEvent::BootOverdue => {
            tracing::warn!("boot overdue: not every drive in Operation enabled yet (still trying)")
        }
        MasterEvent::BusOff => tracing::error!("bus-off: nothing is sent until the bus restarts"),
        MasterEvent::BusErrorPassive => tracing::warn!("CAN controller error passive"),
        MasterEvent::BusRestarted => tracing::info!("bus restarted: rebooting every node"),
        // Counted and logged once a second by EventLog::log.
        MasterEvent::SyncOverrun { .. } => {}
    }
}
