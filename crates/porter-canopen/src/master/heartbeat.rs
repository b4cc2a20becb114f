//! Heartbeats: each node's consumed (its NMT state, its timeout), the master's produced.

use super::*;

impl Master {
    pub(super) fn on_heartbeat(&mut self, i: usize, state: NmtState, now_ns: u64) {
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
                    self.latch_liveness(QuickStopCause::NodeRebooted(node));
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
                self.latch(QuickStopCause::NodeNotOperational(node));
            }
            _ => {}
        }
    }

    pub(super) fn heartbeat_check(&mut self, now_ns: u64) {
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
                self.latch_liveness(QuickStopCause::HeartbeatLost(node));
            }
        }
    }
}
