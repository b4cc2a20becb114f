//! Boot: the SDO configuration each node gets ([`boot_sequence`]), its steps sent and
//! answered (expedited, and the segmented upload of the device name), NMT start, and a
//! reboot of the network.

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
    /// Upload of a VISIBLE_STRING, expedited or segmented, kept as the node's device name
    /// ([`Master::device_name`], [`MasterEvent::DeviceName`]). The node refusing it does not
    /// fail the boot (0x1008 is optional in CiA 301); a name longer than
    /// [`super::NAME_CAPACITY`] is truncated.
    ReadName { addr: ObjAddr },
}

impl SdoStep {
    pub const fn addr(&self) -> ObjAddr {
        match *self {
            Self::Write { addr, .. } | Self::Check { addr, .. } | Self::ReadName { addr } => addr,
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

/// A write, then the object read back and compared over the written bytes.
fn write_checked(steps: &mut Vec<SdoStep>, addr: ObjAddr, data: SdoData) {
    let mask = u32::MAX >> (32 - 8 * u32::from(data.len()));
    steps.push(SdoStep::Write { addr, data });
    steps.push(SdoStep::Check {
        addr,
        expected: data.as_u32() & mask,
        mask,
    });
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

/// The drive's optional CST objects of `setup`, each written then read back: 0x60C2 = the
/// SYNC period (when it has no exact 0x60C2 form, which `config::from_config` refuses, it is
/// left out), 0x6072, 0x6087.
fn cst_objects(s: &mut Vec<SdoStep>, params: &ProtocolParams, setup: &DriveSetup) {
    if setup.interpolation_period
        && let Some((value, index)) = od::interpolation_period(params.sync_period_us)
    {
        let at = |sub| ObjAddr::new(od::INTERPOLATION_TIME_PERIOD, sub);
        write_checked(s, at(1), SdoData::u8(value));
        write_checked(s, at(2), SdoData::i8(index));
    }
    if let Some(max) = setup.max_torque_permille {
        write_checked(s, ObjAddr::new(od::MAX_TORQUE, 0), SdoData::u16(max));
    }
    if let Some(slope) = setup.torque_slope_permille_s {
        write_checked(s, ObjAddr::new(od::TORQUE_SLOPE, 0), SdoData::u32(slope));
    }
}

/// The SDO transfers the master performs on a node after its boot-up, in order: the device
/// name (0x1008, so every later failure is logged with what the node says it is), the
/// identity checks, the PDO parameters ([`configure_pdos`]: written and read back, or only
/// read back in [`ConfigureMode::Verify`]), the mode, the drive's optional CST objects
/// ([`DriveSetup`]), the safety objects, and last, right before NMT start, the vendor's
/// objects, so a drive is never started half-configured.
pub fn boot_sequence(params: &ProtocolParams, cfg: &MasterConfig, kind: NodeKind) -> Vec<SdoStep> {
    let mode = cfg.configure;
    let mut s = Vec::with_capacity(64);
    if kind != NodeKind::Master {
        s.push(SdoStep::ReadName {
            addr: ObjAddr::new(od::DEVICE_NAME, 0),
        });
    }
    match kind {
        NodeKind::Drive(axis) => {
            let d = params.drive(axis);
            let setup = &cfg.drives[axis.index()];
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
            cst_objects(&mut s, params, setup);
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
            for v in &setup.vendor {
                write_checked(&mut s, v.addr, v.data);
            }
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

/// What an SDO response did to the step in progress.
enum Outcome {
    /// The step is done: on to the next.
    Done,
    /// A segmented upload goes on (the next segment request is queued).
    More,
    Failed(BootFailure),
}

impl Master {
    /// Restarts the boot of every node (NMT reset communication to all), e.g. after a
    /// configuration failure was fixed. The quick-stop latch is not touched.
    pub fn reboot(&mut self, now_ns: u64) {
        self.broadcast_reset = true;
        for n in &mut self.nodes {
            n.phase = NodePhase::WaitingBootUp;
            n.outstanding = None;
            n.upload = None;
            n.next = None;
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
        let Some(i) = self.slot_of(node) else {
            sat_inc(&mut self.counters.sdo_unexpected);
            return Err(RxError::SdoUnexpected { node, resp });
        };
        let n = &mut self.nodes[i];
        // An initiate's answer (or an abort) names its object; a segment names none and
        // belongs to the upload in progress.
        let ours = match (n.outstanding, resp.addr()) {
            (Some(addr), Some(a)) => a == addr,
            (Some(_), None) => n.upload.is_some(),
            (None, _) => false,
        };
        let step = n.steps.get(n.step).copied();
        let (true, NodePhase::Configuring, Some(step)) = (ours, n.phase, step) else {
            sat_inc(&mut self.counters.sdo_unexpected);
            return Err(RxError::SdoUnexpected { node, resp });
        };
        let addr = step.addr();
        n.outstanding = None;
        let mut name = None;
        let outcome = match (step, resp) {
            // 0x1008 is optional: a node without it (or refusing it) still boots.
            (SdoStep::ReadName { .. }, SdoResponse::Abort { code, .. }) => {
                n.upload = None;
                name = Some(Err(code));
                Outcome::Done
            }
            (_, SdoResponse::Abort { code, .. }) => {
                sat_inc(&mut n.sdo_aborts);
                sat_inc(&mut self.counters.sdo_aborts);
                Outcome::Failed(BootFailure::SdoAbort { addr, code })
            }
            (SdoStep::ReadName { .. }, r) => match (n.upload.as_mut(), r) {
                (None, SdoResponse::Upload { data, .. }) => {
                    name = Some(Ok(DeviceName::new(data.bytes())));
                    Outcome::Done
                }
                (None, SdoResponse::UploadSegmented { size, .. }) => {
                    let mut first = DeviceName::default();
                    first.announce(size);
                    n.upload = Some(Upload {
                        toggle: false,
                        received: 0,
                        name: first,
                    });
                    n.next = Some(SdoRequest::UploadSegment { toggle: false });
                    Outcome::More
                }
                (Some(up), SdoResponse::UploadSegment { toggle, last, data }) => {
                    match name_segment(up, toggle, last, data.bytes()) {
                        Ok(None) => {
                            n.next = Some(SdoRequest::UploadSegment { toggle: up.toggle });
                            Outcome::More
                        }
                        Ok(Some(done)) => {
                            if !last {
                                // No room for the rest: the name stays truncated.
                                n.next = Some(SdoRequest::Abort {
                                    addr,
                                    code: AbortCode::OUT_OF_MEMORY,
                                });
                            }
                            n.upload = None;
                            name = Some(Ok(done));
                            Outcome::Done
                        }
                        Err(code) => client_abort(n, addr, code),
                    }
                }
                // An answer that belongs to no upload (a download's, a second initiate).
                (Some(_), _) => client_abort(n, addr, AbortCode::BAD_COMMAND),
                (None, _) => Outcome::Failed(BootFailure::Protocol { addr }),
            },
            (SdoStep::Write { .. }, SdoResponse::DownloadAck { .. }) => Outcome::Done,
            (SdoStep::Check { expected, mask, .. }, SdoResponse::Upload { data, .. }) => {
                let got = data.as_u32();
                if got & mask == expected & mask {
                    Outcome::Done
                } else {
                    Outcome::Failed(BootFailure::Mismatch {
                        addr,
                        expected,
                        got,
                    })
                }
            }
            _ => Outcome::Failed(BootFailure::Protocol { addr }),
        };
        let n = &mut self.nodes[i];
        if let Some(name) = name {
            n.name = Some(name);
            self.event(MasterEvent::DeviceName { node, name });
        }
        let n = &mut self.nodes[i];
        match outcome {
            Outcome::Done => {
                n.step += 1;
                n.attempts = 0;
            }
            Outcome::More => {}
            Outcome::Failed(failure) => {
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
                    // CiA 301: a client giving a segmented transfer up aborts it, so the
                    // server is idle for the new initiate.
                    if n.upload.take().is_some() {
                        let abort = SdoRequest::Abort {
                            addr,
                            code: AbortCode::TIMEOUT,
                        };
                        let f = encode_sdo_request(node, &abort);
                        self.push(out, f);
                    }
                    let n = &mut self.nodes[i];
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
                    return;
                }
                if let Some(req) = n.next.take() {
                    let segment = matches!(req, SdoRequest::UploadSegment { .. });
                    if segment {
                        n.outstanding = n.steps.get(n.step).map(SdoStep::addr);
                        n.sdo_deadline_ns = now_ns.saturating_add(ms(self.cfg.sdo_timeout_ms));
                    }
                    let f = encode_sdo_request(node, &req);
                    self.push(out, f);
                    if segment {
                        return;
                    }
                    // An abort expects no answer: the next step goes out right behind it.
                }
                let n = &mut self.nodes[i];
                if n.step < n.steps.len() {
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
            NodePhase::Failed => {
                // The abort of a segmented transfer the node got wrong.
                if let Some(req) = self.nodes[i].next.take() {
                    self.push(out, encode_sdo_request(node, &req));
                }
            }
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
            SdoStep::Check { addr, .. } | SdoStep::ReadName { addr } => SdoRequest::Upload { addr },
        };
        n.outstanding = Some(step.addr());
        n.sdo_deadline_ns = now_ns.saturating_add(ms(self.cfg.sdo_timeout_ms));
        let f = encode_sdo_request(n.id, &req);
        self.push(out, f);
    }
}

/// One segment of the name's upload: `Ok(None)` when more must come (the toggle flipped),
/// `Ok(Some(name))` when the name is complete or the buffer full, `Err(code)` when the node
/// broke the protocol (the abort code canio sends).
fn name_segment(
    up: &mut Upload,
    toggle: bool,
    last: bool,
    data: &[u8],
) -> Result<Option<DeviceName>, AbortCode> {
    if toggle != up.toggle {
        return Err(AbortCode::TOGGLE);
    }
    up.received = up.received.saturating_add(data.len() as u32);
    let announced = up.name.announced_len();
    if announced.is_some_and(|s| up.received > s || (last && up.received != s)) {
        return Err(AbortCode::LENGTH_MISMATCH);
    }
    let fits = up.name.push(data);
    if last || !fits {
        return Ok(Some(up.name));
    }
    up.toggle = !toggle;
    Ok(None)
}

/// canio aborts the transfer (the frame goes out at the next tick) and the boot fails.
fn client_abort(n: &mut NodeCtx, addr: ObjAddr, code: AbortCode) -> Outcome {
    n.upload = None;
    n.next = Some(SdoRequest::Abort { addr, code });
    Outcome::Failed(BootFailure::ClientAbort { addr, code })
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
        let cfg = |configure| MasterConfig {
            configure,
            ..MasterConfig::default()
        };
        let count = |kind, mode| boot_sequence(&p, &cfg(mode), kind).len();
        assert_eq!(count(drive, ConfigureMode::Write), 55);
        assert_eq!(count(drive, ConfigureMode::Verify), 34);
        assert_eq!(count(NodeKind::Imu, ConfigureMode::Write), 30);
        assert_eq!(count(NodeKind::Imu, ConfigureMode::Verify), 14);
        // "verify" writes no PDO parameter; "write" writes all of them before reading any
        // back, and before the mode.
        let verify = boot_sequence(&p, &cfg(ConfigureMode::Verify), drive);
        assert!(
            !verify
                .iter()
                .any(|s| matches!(s, SdoStep::Write { addr, .. } if is_pdo_param(*addr)))
        );
        let seq = boot_sequence(&p, &cfg(ConfigureMode::Write), drive);
        let last_write = seq
            .iter()
            .rposition(|s| matches!(s, SdoStep::Write { addr, .. } if is_pdo_param(*addr)))
            .unwrap();
        let first_check = seq
            .iter()
            .position(|s| matches!(s, SdoStep::Check { addr, .. } if is_pdo_param(*addr)))
            .unwrap();
        let mode = seq
            .iter()
            .position(|s| s.addr() == ObjAddr::new(od::MODES_OF_OPERATION, 0))
            .unwrap();
        assert!(last_write < first_check && first_check < mode);
        assert_eq!((last_write, first_check, mode), (25, 26, 41));
        // The name first, the safety objects last.
        let name = SdoStep::ReadName {
            addr: ObjAddr::new(od::DEVICE_NAME, 0),
        };
        assert_eq!(seq[0], name);
        assert_eq!(
            boot_sequence(&p, &cfg(ConfigureMode::Write), NodeKind::Imu)[0],
            name
        );
        assert_eq!(seq[54].addr(), ObjAddr::new(od::PRODUCER_HEARTBEAT_TIME, 0));
        // The shipped CST objects (0x60C2 = 2 ms, 0x6072), each written then read back.
        let check = |index, sub, expected, mask| SdoStep::Check {
            addr: ObjAddr::new(index, sub),
            expected,
            mask,
        };
        assert_eq!(
            seq[43..49],
            [
                write(od::INTERPOLATION_TIME_PERIOD, 1, SdoData::u8(2)),
                check(od::INTERPOLATION_TIME_PERIOD, 1, 2, 0xFF),
                write(od::INTERPOLATION_TIME_PERIOD, 2, SdoData::i8(-3)),
                check(od::INTERPOLATION_TIME_PERIOD, 2, 0xFD, 0xFF),
                write(od::MAX_TORQUE, 0, SdoData::u16(1000)),
                check(od::MAX_TORQUE, 0, 1000, 0xFFFF),
            ]
        );
        let posture = boot_sequence(
            &p,
            &cfg(ConfigureMode::Write),
            NodeKind::Drive(Axis::Posture),
        );
        assert_eq!(posture[47], write(od::MAX_TORQUE, 0, SdoData::u16(603)));
    }

    /// Each optional object by its own key, at the SYNC period of the parameters, and the
    /// vendor writes last, each read back over its length.
    #[test]
    fn optional_objects_and_vendor_writes() {
        let p = ProtocolParams {
            sync_period_us: 4000, // 250 Hz
            ..ProtocolParams::default()
        };
        let mut cfg = MasterConfig::default();
        cfg.drives[0] = DriveSetup {
            interpolation_period: true,
            max_torque_permille: None,
            torque_slope_permille_s: Some(500_000),
            vendor: vec![
                VendorWrite {
                    addr: ObjAddr::new(0x2000, 0),
                    data: SdoData::u16(1500),
                },
                VendorWrite {
                    addr: ObjAddr::new(0x3001, 2),
                    data: SdoData::i8(-3),
                },
            ],
        };
        cfg.drives[1] = DriveSetup::default();
        let s = boot_sequence(&p, &cfg, NodeKind::Drive(Axis::WheelLeft));
        assert_eq!(s.len(), 1 + 48 + 4 + 2 + 4);
        assert_eq!(
            s[43],
            write(od::INTERPOLATION_TIME_PERIOD, 1, SdoData::u8(4))
        );
        assert_eq!(s[47], write(od::TORQUE_SLOPE, 0, SdoData::u32(500_000)));
        assert!(!s.iter().any(|x| x.addr().index == od::MAX_TORQUE));
        assert_eq!(s[54].addr(), ObjAddr::new(od::PRODUCER_HEARTBEAT_TIME, 0));
        assert_eq!(
            s[55..],
            [
                write(0x2000, 0, SdoData::u16(1500)),
                SdoStep::Check {
                    addr: ObjAddr::new(0x2000, 0),
                    expected: 1500,
                    mask: 0xFFFF
                },
                write(0x3001, 2, SdoData::i8(-3)),
                SdoStep::Check {
                    addr: ObjAddr::new(0x3001, 2),
                    expected: 0xFD,
                    mask: 0xFF
                },
            ]
        );
        // A drive without any: porter's 48 and the name.
        let s = boot_sequence(&p, &cfg, NodeKind::Drive(Axis::WheelRight));
        assert_eq!(s.len(), 49);
    }

    /// porter-config's list of porter's own objects (what a vendor write may not touch) is
    /// exactly what the boot and the PDOs use.
    #[test]
    fn porter_config_lists_the_objects_porter_uses() {
        let all = DriveSetup {
            interpolation_period: true,
            max_torque_permille: Some(1),
            torque_slope_permille_s: Some(1),
            vendor: Vec::new(),
        };
        let cfg = MasterConfig {
            drives: [all.clone(), all.clone(), all],
            ..MasterConfig::default()
        };
        let kind = NodeKind::Drive(Axis::WheelLeft);
        let mut used: Vec<u16> = boot_sequence(&ProtocolParams::default(), &cfg, kind)
            .iter()
            .map(|s| s.addr().index)
            .chain(
                porter_maps(kind)
                    .iter()
                    .flat_map(|m| m.iter())
                    .map(|&e| (e >> 16) as u16),
            )
            .filter(|i| !(0x1400..=0x1BFF).contains(i))
            .collect();
        used.sort_unstable();
        used.dedup();
        let listed: Vec<u16> = porter_config::PORTER_DRIVE_OBJECTS
            .iter()
            .map(|(i, _)| *i)
            .collect();
        assert_eq!(listed, used);
        assert!(porter_config::porter_drive_object(0x1A01).is_some());
        assert_eq!(porter_config::porter_drive_object(0x2000), None);
    }

    // --- the client side of the segmented upload, with hand-built frames ----------------

    use crate::codec::encode_bootup;
    use crate::frame::TxBuf;
    use crate::sdo::{Segment, decode_sdo_request, encode_sdo_response};

    const NAME: ObjAddr = ObjAddr::new(od::DEVICE_NAME, 0);

    /// A master whose left wheel drive (node 1) has sent its boot-up; the bench answers for it.
    struct Client {
        m: Master,
        now: u64,
    }

    impl Client {
        fn new() -> Self {
            let mut m = Master::new(ProtocolParams::default(), MasterConfig::default()).unwrap();
            m.on_tick(0, &mut TxBuf::new());
            m.on_frame(0, &encode_bootup(NodeId::must(1))).unwrap();
            Self { m, now: 0 }
        }

        /// The SDO requests to node 1 of a tick `dt_ns` later.
        fn tick_after(&mut self, dt_ns: u64) -> Vec<SdoRequest> {
            self.now += dt_ns;
            let mut out = TxBuf::new();
            self.m.on_tick(self.now, &mut out);
            out.iter()
                .filter(|f| f.id() == 0x601)
                .map(|f| decode_sdo_request(f).unwrap().1)
                .collect()
        }

        fn tick(&mut self) -> Vec<SdoRequest> {
            self.tick_after(500_000)
        }

        fn answer(&mut self, r: SdoResponse) -> Result<(), RxError> {
            self.m
                .on_frame(self.now, &encode_sdo_response(NodeId::must(1), &r))
                .map(|_| ())
        }

        fn segment(&mut self, toggle: bool, last: bool, data: &[u8]) -> Result<(), RxError> {
            self.answer(SdoResponse::UploadSegment {
                toggle,
                last,
                data: Segment::new(data),
            })
        }

        fn events(&mut self) -> Vec<MasterEvent> {
            core::iter::from_fn(|| self.m.pop_event()).collect()
        }

        fn name(&self) -> Option<Result<DeviceName, AbortCode>> {
            self.m.device_name(0).map(|r| r.copied())
        }

        fn failure(&self) -> Option<BootFailure> {
            self.m.node_report(0, self.now).unwrap().failure
        }
    }

    fn upload(addr: ObjAddr) -> SdoRequest {
        SdoRequest::Upload { addr }
    }

    fn next_request(toggle: bool) -> Vec<SdoRequest> {
        vec![SdoRequest::UploadSegment { toggle }]
    }

    const DEVICE_TYPE: ObjAddr = ObjAddr::new(od::DEVICE_TYPE, 0);

    #[test]
    fn a_segmented_name_is_read_segment_by_segment_then_the_boot_goes_on() {
        let mut c = Client::new();
        assert_eq!(c.tick(), [upload(NAME)]);
        let name = b"porter emulated CiA 402 drive";
        c.answer(SdoResponse::UploadSegmented {
            addr: NAME,
            size: Some(name.len() as u32),
        })
        .unwrap();
        let mut toggle = false;
        for (k, chunk) in name.chunks(7).enumerate() {
            assert_eq!(c.tick(), next_request(toggle), "segment {k}");
            let last = (k + 1) * 7 >= name.len();
            c.segment(toggle, last, chunk).unwrap();
            toggle = !toggle;
        }
        let got = c.name().unwrap().unwrap();
        assert_eq!(got.as_bytes(), name);
        assert_eq!(got.to_string(), "porter emulated CiA 402 drive");
        assert!(!got.truncated());
        assert_eq!(got.announced_len(), Some(29));
        assert!(c.events().contains(&MasterEvent::DeviceName {
            node: NodeId::must(1),
            name: Ok(got)
        }));
        assert_eq!(c.tick(), [upload(DEVICE_TYPE)]);
        // The size need not be indicated.
        let mut c = Client::new();
        c.tick();
        c.answer(SdoResponse::UploadSegmented {
            addr: NAME,
            size: None,
        })
        .unwrap();
        assert_eq!(c.tick(), next_request(false));
        c.segment(false, true, b"XY-1234").unwrap();
        assert_eq!(c.name().unwrap().unwrap().to_string(), "XY-1234");
    }

    #[test]
    fn a_short_name_comes_expedited_and_a_refused_one_does_not_stop_the_boot() {
        let mut c = Client::new();
        c.tick();
        c.answer(SdoResponse::Upload {
            addr: NAME,
            data: SdoData::new(b"AB\0\0"),
        })
        .unwrap();
        // Trailing NULs (a fixed field's padding) are not printed; other bytes escaped.
        assert_eq!(c.name().unwrap().unwrap().to_string(), "AB");
        assert_eq!(DeviceName::new(b"a\x01b").to_string(), "a\\x01b");
        assert_eq!(c.tick(), [upload(DEVICE_TYPE)]);

        let mut c = Client::new();
        c.tick();
        c.answer(SdoResponse::Abort {
            addr: NAME,
            code: AbortCode::NO_OBJECT,
        })
        .unwrap();
        assert_eq!(c.name(), Some(Err(AbortCode::NO_OBJECT)));
        assert_eq!(c.tick(), [upload(DEVICE_TYPE)]);
        assert_eq!(c.failure(), None);
        // An abort from the node in the middle of the segments: the same.
        let mut c = Client::new();
        c.tick();
        c.answer(SdoResponse::UploadSegmented {
            addr: NAME,
            size: Some(20),
        })
        .unwrap();
        c.tick();
        c.segment(false, false, b"1234567").unwrap();
        c.tick();
        c.answer(SdoResponse::Abort {
            addr: NAME,
            code: AbortCode::GENERAL,
        })
        .unwrap();
        assert_eq!(c.name(), Some(Err(AbortCode::GENERAL)));
        assert_eq!(c.tick(), [upload(DEVICE_TYPE)]);
    }

    #[test]
    fn a_toggle_bit_that_did_not_alternate_is_aborted_and_fails_the_boot() {
        let mut c = Client::new();
        c.tick();
        c.answer(SdoResponse::UploadSegmented {
            addr: NAME,
            size: Some(14),
        })
        .unwrap();
        c.tick();
        c.segment(false, false, b"1234567").unwrap();
        assert_eq!(c.tick(), next_request(true));
        // The second segment repeats toggle 0.
        c.segment(false, true, b"89ABCDE").unwrap();
        let failure = BootFailure::ClientAbort {
            addr: NAME,
            code: AbortCode::TOGGLE,
        };
        assert_eq!(c.failure(), Some(failure));
        assert!(c.events().contains(&MasterEvent::BootFailed {
            node: NodeId::must(1),
            failure
        }));
        assert_eq!(
            c.tick(),
            [SdoRequest::Abort {
                addr: NAME,
                code: AbortCode::TOGGLE
            }]
        );
        assert_eq!(c.tick(), []);
        assert_eq!(c.name(), None);
    }

    #[test]
    fn a_name_longer_than_the_buffer_is_truncated_and_its_upload_stopped() {
        let mut c = Client::new();
        c.tick();
        let long = b"a name of a device that is much longer than thirty-two bytes";
        c.answer(SdoResponse::UploadSegmented {
            addr: NAME,
            size: Some(long.len() as u32),
        })
        .unwrap();
        let mut toggle = false;
        // 32 bytes are 4 segments and 4 bytes of the fifth.
        for chunk in long.chunks(7).take(5) {
            assert_eq!(c.tick(), next_request(toggle));
            c.segment(toggle, false, chunk).unwrap();
            toggle = !toggle;
        }
        let got = c.name().unwrap().unwrap();
        assert!(got.truncated());
        assert_eq!(got.as_bytes(), &long[..NAME_CAPACITY]);
        assert_eq!(got.announced_len(), Some(long.len() as u32));
        // canio stops the upload (out of memory) and goes on, in the same tick.
        assert_eq!(
            c.tick(),
            [
                SdoRequest::Abort {
                    addr: NAME,
                    code: AbortCode::OUT_OF_MEMORY
                },
                upload(DEVICE_TYPE)
            ]
        );
        assert_eq!(c.failure(), None);
    }

    #[test]
    fn a_node_silent_mid_upload_gets_an_abort_and_the_upload_again() {
        let mut c = Client::new();
        c.tick();
        c.answer(SdoResponse::UploadSegmented {
            addr: NAME,
            size: Some(29),
        })
        .unwrap();
        assert_eq!(c.tick(), next_request(false));
        c.segment(false, false, b"porter ").unwrap();
        assert_eq!(c.tick(), next_request(true));
        // No answer for the SDO timeout (50 ms).
        assert_eq!(c.tick_after(49 * 1_000_000), []);
        assert_eq!(
            c.tick_after(1_000_000),
            [
                SdoRequest::Abort {
                    addr: NAME,
                    code: AbortCode::TIMEOUT
                },
                upload(NAME)
            ]
        );
        assert!(c.events().contains(&MasterEvent::SdoRetry {
            node: NodeId::must(1),
            addr: NAME,
            attempt: 1
        }));
        // The retry starts from the first segment.
        c.answer(SdoResponse::UploadSegmented {
            addr: NAME,
            size: Some(3),
        })
        .unwrap();
        assert_eq!(c.tick(), next_request(false));
        c.segment(false, true, b"abc").unwrap();
        assert_eq!(c.name().unwrap().unwrap().to_string(), "abc");
    }

    #[test]
    fn answers_that_do_not_fit_the_upload_are_aborted() {
        // More bytes than announced, fewer, and a download's answer in an upload.
        // (size announced, segments (last, data), the abort canio sends)
        type Case<'a> = (u32, &'a [(bool, &'a [u8])], AbortCode);
        let cases: [Case; 3] = [
            (5, &[(true, b"123456")], AbortCode::LENGTH_MISMATCH),
            (10, &[(true, b"1234567")], AbortCode::LENGTH_MISMATCH),
            (10, &[], AbortCode::BAD_COMMAND),
        ];
        for (size, segments, code) in cases {
            let mut c = Client::new();
            c.tick();
            c.answer(SdoResponse::UploadSegmented {
                addr: NAME,
                size: Some(size),
            })
            .unwrap();
            c.tick();
            for &(last, data) in segments {
                c.segment(false, last, data).unwrap();
            }
            if segments.is_empty() {
                c.answer(SdoResponse::DownloadSegmentAck { toggle: false })
                    .unwrap();
            }
            assert_eq!(
                c.failure(),
                Some(BootFailure::ClientAbort { addr: NAME, code }),
                "{size} {segments:?}"
            );
            assert_eq!(c.tick(), [SdoRequest::Abort { addr: NAME, code }]);
        }
        // A segment when no upload is in its segments matches nothing (counted, dropped).
        let mut c = Client::new();
        c.tick();
        assert!(matches!(
            c.segment(false, true, b"x"),
            Err(RxError::SdoUnexpected { .. })
        ));
        assert_eq!(c.m.counters().sdo_unexpected, 1);
        assert_eq!(c.failure(), None);
    }
}
