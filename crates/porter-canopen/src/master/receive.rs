//! Frames and bus events in: each frame classified and decoded, TPDOs filed into the current
//! SYNC cycle.

use super::*;

impl Master {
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
                self.latch(QuickStopCause::BusOff);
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

    pub(super) fn mark(&mut self, slot: usize, tpdo: u8) -> RxEvent {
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

    pub(super) fn on_drive_tpdo1(&mut self, node: NodeId, pdo: DriveTpdo1) -> RxEvent {
        let Some(NodeKind::Drive(axis)) = self.params.kind_of(node) else {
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

    pub(super) fn on_drive_tpdo2(&mut self, node: NodeId, pdo: DriveTpdo2) -> RxEvent {
        let Some(NodeKind::Drive(axis)) = self.params.kind_of(node) else {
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
}
