//! Boot: the SDO configuration each node gets ([`boot_sequence`]), its steps sent and
//! answered, NMT start, and a reboot of the network.

use super::*;
use crate::frame::cob;
use crate::mapping;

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

/// One PDO of porter's layout: its communication and mapping parameter objects, COB-ID and
/// entries.
struct Pdo<'a> {
    comm: u16,
    map: u16,
    cob_id: u16,
    entries: &'a [u32],
}

/// The CiA 301 procedure (7.3.3.3; crate::mapping has the device's side): invalidate the
/// PDO, disable its mapping, write the entries, enable the mapping with their count, set the
/// transmission type, validate the PDO on its COB-ID.
fn write_pdo(steps: &mut Vec<SdoStep>, p: &Pdo) {
    let cob = u32::from(p.cob_id);
    steps.push(write(
        p.comm,
        1,
        SdoData::u32(cob | mapping::COB_ID_INVALID),
    ));
    steps.push(write(p.map, 0, SdoData::u8(0)));
    for (i, &e) in p.entries.iter().enumerate() {
        steps.push(write(p.map, i as u8 + 1, SdoData::u32(e)));
    }
    steps.push(write(p.map, 0, SdoData::u8(p.entries.len() as u8)));
    steps.push(write(p.comm, 2, SdoData::u8(od::TRANSMISSION_SYNC_EVERY)));
    steps.push(write(p.comm, 1, SdoData::u32(cob)));
}

/// Reads a PDO's parameters back: the mapping, the transmission type "synchronous, every
/// SYNC", and the COB-ID valid on porter's id (bit 30, "no RTR", is the drive's choice).
fn check_pdo(steps: &mut Vec<SdoStep>, p: &Pdo) {
    check_map(steps, p.map, p.entries);
    steps.push(check(p.comm, 2, u32::from(od::TRANSMISSION_SYNC_EVERY)));
    steps.push(SdoStep::Check {
        addr: ObjAddr::new(p.comm, 1),
        expected: u32::from(p.cob_id),
        mask: mapping::COB_ID_INVALID | 0x7FF,
    });
}

/// The mapping entries of porter's PDOs of a node kind (what `eds::Dictionary::check_boot`
/// checks the mappability of).
pub fn porter_maps(kind: NodeKind) -> Vec<&'static [u32]> {
    // The entries do not depend on the node id.
    pdos(kind, NodeId::must(1))
        .into_iter()
        .flatten()
        .map(|p| p.entries)
        .collect()
}

/// porter's layout of a node's PDOs (docs/can-protocol.md, "PDO mapping").
fn pdos(kind: NodeKind, node: NodeId) -> [Option<Pdo<'static>>; 3] {
    let id = u16::from(node.get());
    let pdo = |comm, map, base: u16, entries| Pdo {
        comm,
        map,
        cob_id: base + id,
        entries,
    };
    match kind {
        NodeKind::Drive(_) => [
            Some(pdo(
                od::TPDO1_COMM,
                od::TPDO1_MAP,
                cob::TPDO1,
                &od::DRIVE_TPDO1_MAP,
            )),
            Some(pdo(
                od::TPDO2_COMM,
                od::TPDO2_MAP,
                cob::TPDO2,
                &od::DRIVE_TPDO2_MAP,
            )),
            Some(pdo(
                od::RPDO1_COMM,
                od::RPDO1_MAP,
                cob::RPDO1,
                &od::DRIVE_RPDO1_MAP,
            )),
        ],
        NodeKind::Imu => [
            Some(pdo(
                od::TPDO1_COMM,
                od::TPDO1_MAP,
                cob::TPDO1,
                &od::IMU_TPDO1_MAP,
            )),
            Some(pdo(
                od::TPDO2_COMM,
                od::TPDO2_MAP,
                cob::TPDO2,
                &od::IMU_TPDO2_MAP,
            )),
            None,
        ],
        NodeKind::Master => [None, None, None],
    }
}

/// The PDO part of the boot: in [`ConfigureMode::Write`] each PDO written by the CiA 301
/// procedure, then in both modes every one read back and compared.
fn configure_pdos(steps: &mut Vec<SdoStep>, kind: NodeKind, node: NodeId, mode: ConfigureMode) {
    let pdos = pdos(kind, node);
    if mode == ConfigureMode::Write {
        for p in pdos.iter().flatten() {
            write_pdo(steps, p);
        }
    }
    for p in pdos.iter().flatten() {
        check_pdo(steps, p);
    }
}

/// The SDO transfers the master performs on a node after its boot-up, in order: the
/// identity checks, the PDO parameters ([`configure_pdos`]: written and read back, or only
/// read back in [`ConfigureMode::Verify`]), the mode, and the safety objects last, right
/// before NMT start, so a drive is never started half-configured.
pub fn boot_sequence(params: &ProtocolParams, kind: NodeKind, mode: ConfigureMode) -> Vec<SdoStep> {
    let mut s = Vec::with_capacity(64);
    match kind {
        NodeKind::Drive(axis) => {
            let d = params.drive(axis);
            s.push(SdoStep::Check {
                addr: ObjAddr::new(od::DEVICE_TYPE, 0),
                expected: 402,
                mask: 0xFFFF,
            });
            s.push(check(od::RATED_TORQUE, 0, d.rated_torque_mnm));
            s.push(check(od::POSITION_ENCODER_RESOLUTION, 1, d.counts_per_rev));
            s.push(check(od::POSITION_ENCODER_RESOLUTION, 2, 1));
            configure_pdos(&mut s, kind, d.node, mode);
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
        NodeKind::Imu => {
            configure_pdos(&mut s, kind, params.imu.node, mode);
            s.push(write(
                od::PRODUCER_HEARTBEAT_TIME,
                0,
                SdoData::u16(params.node_heartbeat_ms),
            ));
        }
        NodeKind::Master => {}
    }
    s
}

impl Master {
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

    pub(super) fn on_sdo_response(
        &mut self,
        node: NodeId,
        resp: SdoResponse,
    ) -> Result<(), RxError> {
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

    pub(super) fn boot_tick<const N: usize>(
        &mut self,
        i: usize,
        now_ns: u64,
        out: &mut FrameBuf<N>,
    ) {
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

    pub(super) fn send_step<const N: usize>(
        &mut self,
        i: usize,
        now_ns: u64,
        out: &mut FrameBuf<N>,
    ) {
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
}

#[cfg(test)]
mod tests {
    use super::*;

    fn is_pdo_param(a: ObjAddr) -> bool {
        matches!(
            a.index,
            od::TPDO1_COMM | od::TPDO2_COMM | od::TPDO1_MAP | od::TPDO2_MAP | od::RPDO1_MAP
        ) || (a.index == od::RPDO1_COMM && a.sub <= 2)
    }

    /// The transfer counts docs/can-protocol.md ("Boot") lists.
    #[test]
    fn the_documented_sequences() {
        let p = ProtocolParams::default();
        let drive = NodeKind::Drive(Axis::WheelLeft);
        let count = |kind, mode| boot_sequence(&p, kind, mode).len();
        assert_eq!(count(drive, ConfigureMode::Write), 48);
        assert_eq!(count(drive, ConfigureMode::Verify), 27);
        assert_eq!(count(NodeKind::Imu, ConfigureMode::Write), 29);
        assert_eq!(count(NodeKind::Imu, ConfigureMode::Verify), 13);
        // "verify" writes no PDO parameter; "write" writes all of them before reading any
        // back, and before the mode.
        let verify = boot_sequence(&p, drive, ConfigureMode::Verify);
        assert!(
            !verify
                .iter()
                .any(|s| matches!(s, SdoStep::Write { addr, .. } if is_pdo_param(*addr)))
        );
        let write = boot_sequence(&p, drive, ConfigureMode::Write);
        let last_write = write
            .iter()
            .rposition(|s| matches!(s, SdoStep::Write { addr, .. } if is_pdo_param(*addr)))
            .unwrap();
        let first_check = write
            .iter()
            .position(|s| matches!(s, SdoStep::Check { addr, .. } if is_pdo_param(*addr)))
            .unwrap();
        let mode = write
            .iter()
            .position(|s| s.addr() == ObjAddr::new(od::MODES_OF_OPERATION, 0))
            .unwrap();
        assert!(last_write < first_check && first_check < mode);
        assert_eq!((last_write, first_check, mode), (24, 25, 40));
    }
}
