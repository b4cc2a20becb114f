//! The quick stop: its latch and causes, the per-cycle policy, and the explicit reset (fault
//! reset with a rising edge of bit 7, checked before the walk enables again).

use super::*;

impl Master {
    /// Latches a quick stop for a node's lost liveness (heartbeat, TPDO stream, reboot), once
    /// the drives have been enabled since the master started. Before that nothing can move:
    /// the loss is reported (event, counter) and holds the enable through [`Self::all_started`]
    /// until it clears, instead of a latch that needs an operator's reset. At start-up the bus
    /// is busiest (SDO configuration) and a node's first PDOs the least regular, and a latch
    /// there left the stack never ready (seen on the instruction-count rig: the IMU's TPDOs
    /// missing for 5 cycles 44–52 ms after its start, during the drives' configuration).
    pub(super) fn latch_liveness(&mut self, reason: QuickStopCause) {
        if self.enabled_at_ns.is_some() {
            self.latch(reason);
        }
    }

    pub(super) fn latch(&mut self, reason: QuickStopCause) {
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

    /// Latches a quick stop (the safety state demands it). Call it again every cycle while the
    /// demand holds; [`Master::clear_quick_stop_request`] ends the demand (the latch stays until
    /// a reset).
    pub fn request_quick_stop(&mut self) {
        self.quick_stop_requested = true;
        self.latch(QuickStopCause::Requested);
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

    pub(super) fn cycle_policy(&mut self) {
        if let Some(age) = &mut self.command_age {
            *age = age.saturating_add(1);
        }
        if self.command_stale() {
            self.latch(QuickStopCause::CommandStale);
        }
        if self.quick_stop_requested {
            self.latch(QuickStopCause::Requested);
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
                    self.latch_liveness(QuickStopCause::TpdoLost(node));
                }
            }
            let n = &self.nodes[i];
            if !n.is_drive() {
                continue;
            }
            match n.state {
                Some(s) if s.is_fault() => self.latch(QuickStopCause::DriveFault(node)),
                Some(s)
                    if n.enabled_seen
                        && s != State::OperationEnabled
                        && self.qs_first.is_none() =>
                {
                    self.latch(QuickStopCause::DriveStopped(node));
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
    pub(super) fn reset_progress(&mut self) {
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
}
