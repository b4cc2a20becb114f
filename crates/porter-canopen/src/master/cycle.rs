//! The cycle: SYNC on its grid, the RPDOs with the torque command and the CiA 402
//! controlword, the deadlines the shell ticks at.

use super::*;

impl Master {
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

    pub(super) fn push<const N: usize>(&mut self, out: &mut FrameBuf<N>, f: CanFrame) {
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

    pub(super) fn command_stale(&self) -> bool {
        self.command_age
            .is_some_and(|a| a > self.cfg.command_stale_cycles)
    }

    pub(super) fn all_started(&self) -> bool {
        !self.bus_off
            && self
                .nodes
                .iter()
                .all(|n| n.phase == NodePhase::Operational && !n.hb_lost && !n.tpdo_lost)
    }

    /// Closes the running cycle, applies the per-cycle policy, sends SYNC and the RPDOs.
    pub(super) fn cycle_tick<const N: usize>(
        &mut self,
        now_ns: u64,
        out: &mut FrameBuf<N>,
    ) -> TickOutput {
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

    /// Controlword and target torque for drive slot `i` this cycle.
    pub(super) fn drive_output(&mut self, i: usize) -> (u16, i16) {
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
}
