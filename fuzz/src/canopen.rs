//! The CAN side: every decoder on one frame ([`check_decoders`], target `decoders`) and the
//! master alone or on a simulated bus with the emulated devices ([`run_master`], target
//! `master`).
//!
//! Beyond "no panic" the checks hold what porter-canopen documents: a decoded frame encodes
//! back to a frame that decodes to the same value (PDOs and EMCY byte for byte), an error names
//! the frame's COB-ID, the master never overflows its output buffer and sends only frames of the
//! catalogue, the emulated devices likewise, and the master's counters add up.

use std::sync::OnceLock;

use porter_canopen::codec::{self, DecodeError, Message};
use porter_canopen::frame::{CobKind, classify, split_cob_id};
use porter_canopen::master::{BusEvent, Master, MasterConfig};
use porter_canopen::{
    ActualValues, Axis, CanFrame, Drive, DriveConfig, Imu, ImuConfig, ImuMeasurement, NodeId,
    ProtocolParams, TorqueCommand, TpdoFault, TxBuf, pdo, sdo,
};

use crate::{Reader, read_frame, read_raw_frame};

// ---------------------------------------------------------------------------------------------
// Decoders

/// The COB-ID an error says it is about (`None` for the NMT errors, which are about 0x000).
fn error_cob_id(e: &DecodeError) -> Option<u16> {
    match *e {
        DecodeError::WrongDlc { cob_id, .. }
        | DecodeError::WrongFunction { cob_id, .. }
        | DecodeError::UnknownId { cob_id }
        | DecodeError::UnexpectedFunction { cob_id, .. }
        | DecodeError::BadNmtState { cob_id, .. }
        | DecodeError::BadSdoCommand { cob_id, .. } => Some(cob_id),
        DecodeError::BadNmtCommand { .. } | DecodeError::BadNmtNode { .. } => None,
    }
}

fn check_err<T>(f: &CanFrame, r: &Result<T, DecodeError>) {
    if let Err(e) = r {
        let text = e.to_string();
        assert!(!text.is_empty());
        if let Some(id) = error_cob_id(e) {
            assert_eq!(id, f.id(), "{e} names another COB-ID than {f}");
        } else {
            assert_eq!(f.id(), 0, "{e} for {f}");
        }
    }
}

/// Runs every decoder of porter-canopen on `f` and checks what each says.
pub fn check_decoders(f: &CanFrame, p: &ProtocolParams) {
    let kind = classify(f.id());
    let (_, node_byte) = split_cob_id(f.id());
    match kind {
        CobKind::Emcy(n)
        | CobKind::Tpdo(_, n)
        | CobKind::Rpdo(_, n)
        | CobKind::SdoTx(n)
        | CobKind::SdoRx(n)
        | CobKind::Heartbeat(n) => assert_eq!(n.get(), node_byte),
        CobKind::Nmt => assert_eq!(f.id(), 0),
        CobKind::Sync => assert_eq!(f.id(), 0x080),
        CobKind::Time => assert_eq!(f.id(), 0x100),
        CobKind::Other => {}
    }
    let _ = format!("{f:?} {f} {kind:?}");

    let r = codec::decode_nmt(f);
    check_err(f, &r);
    if let Ok(nmt) = r {
        assert_eq!(
            codec::decode_nmt(&codec::encode_nmt(nmt.command, nmt.target)),
            Ok(nmt)
        );
    }
    let r = codec::decode_sync(f);
    check_err(f, &r);
    if r.is_ok() {
        assert_eq!(*f, codec::encode_sync());
    }
    let r = codec::decode_heartbeat(f);
    check_err(f, &r);
    if let Ok((n, s)) = r {
        let g = codec::encode_heartbeat(n, s);
        assert_eq!(g.id(), f.id());
        assert_eq!(codec::decode_heartbeat(&g), Ok((n, s)));
    }
    let r = codec::decode_emcy(f);
    check_err(f, &r);
    if let Ok((n, e)) = r {
        assert_eq!(codec::encode_emcy(n, &e), *f);
    }
    let r = sdo::decode_sdo_request(f);
    check_err(f, &r);
    if let Ok((n, req)) = r {
        let g = sdo::encode_sdo_request(n, &req);
        assert_eq!(g.id(), f.id());
        assert_eq!(sdo::decode_sdo_request(&g), Ok((n, req)));
        let _ = format!("{req:?} {:?}", req.addr());
    }
    let r = sdo::decode_sdo_response(f);
    check_err(f, &r);
    if let Ok((n, resp)) = r {
        let g = sdo::encode_sdo_response(n, &resp);
        assert_eq!(g.id(), f.id());
        assert_eq!(sdo::decode_sdo_response(&g), Ok((n, resp)));
        if let sdo::SdoResponse::Abort { code, .. } = resp {
            let _ = code.to_string();
        }
    }
    let r = pdo::decode_drive_tpdo1(f);
    check_err(f, &r);
    if let Ok((n, x)) = r {
        assert_eq!(pdo::encode_drive_tpdo1(n, &x), *f);
    }
    let r = pdo::decode_drive_tpdo2(f);
    check_err(f, &r);
    if let Ok((n, x)) = r {
        assert_eq!(pdo::encode_drive_tpdo2(n, &x), *f);
    }
    let r = pdo::decode_drive_rpdo1(f);
    check_err(f, &r);
    if let Ok((n, x)) = r {
        assert_eq!(pdo::encode_drive_rpdo1(n, &x), *f);
    }
    let r = pdo::decode_imu_tpdo1(f);
    check_err(f, &r);
    if let Ok((n, x)) = r {
        assert_eq!(pdo::encode_imu_tpdo1(n, &x), *f);
    }
    let r = pdo::decode_imu_tpdo2(f);
    check_err(f, &r);
    if let Ok((n, x)) = r {
        assert_eq!(pdo::encode_imu_tpdo2(n, &x), *f);
    }

    // The typed decode agrees with the decoder of the frame's kind.
    let r = codec::decode_message(f, p);
    check_err(f, &r);
    match r {
        Ok(Message::Nmt(n)) => assert_eq!(codec::decode_nmt(f), Ok(n)),
        Ok(Message::Sync) => assert!(codec::decode_sync(f).is_ok()),
        Ok(Message::Heartbeat { node, state }) => {
            assert_eq!(codec::decode_heartbeat(f), Ok((node, state)));
            assert!(p.kind_of(node).is_some());
        }
        Ok(Message::Emcy { node, emcy }) => assert_eq!(codec::decode_emcy(f), Ok((node, emcy))),
        Ok(Message::SdoRequest { node, req }) => {
            assert_eq!(sdo::decode_sdo_request(f), Ok((node, req)))
        }
        Ok(Message::SdoResponse { node, resp }) => {
            assert_eq!(sdo::decode_sdo_response(f), Ok((node, resp)))
        }
        Ok(Message::DriveTpdo1 { node, pdo }) => {
            assert_eq!(pdo::decode_drive_tpdo1(f), Ok((node, pdo)))
        }
        Ok(Message::DriveTpdo2 { node, pdo }) => {
            assert_eq!(pdo::decode_drive_tpdo2(f), Ok((node, pdo)))
        }
        Ok(Message::DriveRpdo1 { node, pdo }) => {
            assert_eq!(pdo::decode_drive_rpdo1(f), Ok((node, pdo)))
        }
        Ok(Message::ImuTpdo1 { node, pdo }) => {
            assert_eq!(pdo::decode_imu_tpdo1(f), Ok((node, pdo)))
        }
        Ok(Message::ImuTpdo2 { node, pdo }) => {
            assert_eq!(pdo::decode_imu_tpdo2(f), Ok((node, pdo)))
        }
        Err(DecodeError::UnknownId { .. }) => {
            // Only a node the parameters do not know, or an id outside the connection set.
            if let Some(n) = NodeId::new(node_byte)
                && !matches!(kind, CobKind::Other | CobKind::Time)
            {
                assert!(p.kind_of(n).is_none(), "{f}: node {n} is known");
            }
        }
        Err(_) => {}
    }
}

/// Node ids and timings from the input, if they make a valid parameter set.
fn read_params(r: &mut Reader<'_>) -> Option<ProtocolParams> {
    let mut p = ProtocolParams::default();
    let b = r.array::<16>()?;
    let id = |x: u8| NodeId::new(x % 127 + 1).expect("1..=127");
    p.master_node = id(b[0]);
    for (i, d) in p.drives.iter_mut().enumerate() {
        d.node = id(b[1 + i]);
        d.rated_torque_mnm = u32::from(u16::from_le_bytes([b[4 + i], b[7]])).max(1);
        d.counts_per_rev = 1 << (b[8] % 24);
    }
    p.imu.node = id(b[9]);
    p.sync_period_us = 100 + u32::from(u16::from_le_bytes([b[10], b[11]])) * 4;
    p.master_heartbeat_ms = u16::from(b[12]).max(1);
    p.node_heartbeat_ms = u16::from(b[13]).max(1);
    p.drive_heartbeat_consumer_ms = p.master_heartbeat_ms + u16::from(b[14]).max(1);
    p.drive_rpdo_timeout_ms = u16::from(b[15]).max(1);
    p.validate().ok().map(|()| p)
}

/// Runs `f` through [`check_decoders`] with the default parameters, and with the input's own.
pub fn run_decoders(data: &[u8]) {
    let mut r = Reader::new(data);
    let custom = match r.u8() {
        Some(b) if b & 1 == 1 => read_params(&mut r),
        _ => None,
    };
    let default = ProtocolParams::default();
    while let Some(raw) = read_raw_frame(&mut r) {
        let fits = raw.id <= 0x7FF && raw.data.len() <= 8;
        let built = CanFrame::new(raw.id, raw.data);
        assert_eq!(
            built.is_ok(),
            fits,
            "CanFrame::new({:#x}, {:?})",
            raw.id,
            raw.data
        );
        let raw_id = u32::from(raw.id) | (u32::from(raw.len_byte >> 4) << 16);
        let from_raw = CanFrame::from_raw(raw_id, raw.data);
        assert_eq!(from_raw.is_ok(), raw_id <= 0x7FF && raw.data.len() <= 8);
        if let Err(e) = built {
            let _ = e.to_string();
        }
        if let Ok(g) = from_raw {
            assert_eq!(Ok(g), built);
        }
        let n = raw.data.len().min(8);
        let f = CanFrame::new(raw.id & 0x7FF, &raw.data[..n]).expect("fits");
        assert_eq!(f.data(), &raw.data[..n]);
        assert!(f.raw_data()[n..].iter().all(|&b| b == 0));
        check_decoders(&f, &default);
        if let Some(p) = &custom {
            check_decoders(&f, p);
        }
    }
}

// ---------------------------------------------------------------------------------------------
// The master, alone or on a bus

/// One step of the simulated clock (as the in-memory bus of the crate's tests).
pub const STEP_NS: u64 = 500_000;
/// Simulated steps one input may take (2 s of bus time; a stall op passes more time cheaply):
/// bounds the time of one run.
const MAX_STEPS: u32 = 4_000;
/// Frames one step may put on the bus. Nothing a device sends makes another device send, so a
/// step carries a few dozen frames; more is a storm (a bug).
const MAX_FRAMES_PER_STEP: usize = 1_000;

/// The senders on the bus: 0 the master, 1..=3 the drives, 4 the IMU.
const ENDS: usize = 5;

/// The master and the emulated devices on an in-memory bus, with faults the input injects.
#[derive(Clone)]
pub struct Bus {
    pub now: u64,
    pub params: ProtocolParams,
    pub master: Master,
    pub drives: [Drive; 3],
    pub imu: Imu,
    /// The devices are on the bus (else the master runs alone and sees only injected frames).
    pub devices: bool,
    /// Sent before every master tick (as canio does with each fresh actuator command).
    pub command: Option<TorqueCommand>,
    /// Steps for which the frames of a sender are lost.
    pub drop_steps: [u32; ENDS],
    pub actual: [ActualValues; 3],
    pub imu_meas: ImuMeasurement,
    /// When set, every frame a device puts on the bus, with the step it was sent in (the seed
    /// writer turns a clean boot into a trace for the master alone).
    pub record: Option<Vec<(u32, CanFrame)>>,
    steps: u32,
}

fn check_master_output(out: &TxBuf, p: &ProtocolParams) {
    assert_eq!(out.overflowed(), 0, "master output overflowed");
    for f in out.iter() {
        assert!(
            codec::decode_message(f, p).is_ok(),
            "the master sent {f:?}, not a frame of the catalogue"
        );
    }
}

fn check_device_output(out: &TxBuf, p: &ProtocolParams, who: usize) {
    assert_eq!(out.overflowed(), 0, "device {who} output overflowed");
    for f in out.iter() {
        assert!(
            codec::decode_message(f, p).is_ok(),
            "device {who} sent {f:?}, not a frame of the catalogue"
        );
    }
}

impl Bus {
    pub fn new(params: ProtocolParams, cfg: MasterConfig, devices: bool) -> Self {
        let drive = |a| Drive::new(DriveConfig::from_params(&params, a));
        Self {
            now: 0,
            master: Master::new(params, cfg).expect("validated parameters"),
            drives: [
                drive(Axis::WheelLeft),
                drive(Axis::WheelRight),
                drive(Axis::Posture),
            ],
            imu: Imu::new(ImuConfig::from_params(&params)),
            params,
            devices,
            command: None,
            drop_steps: [0; ENDS],
            actual: [ActualValues::default(); 3],
            imu_meas: ImuMeasurement::default(),
            record: None,
            steps: 0,
        }
    }

    /// The default bus powered on and booted until every drive is in Operation enabled, with a
    /// zero torque command (built once; every input that asks for it starts from a copy).
    pub fn booted() -> &'static Bus {
        static BOOTED: OnceLock<Bus> = OnceLock::new();
        BOOTED.get_or_init(|| {
            let mut b = Bus::new(ProtocolParams::default(), MasterConfig::default(), true);
            b.power_on();
            b.command = Some(TorqueCommand::default());
            for _ in 0..20_000 {
                b.step(STEP_NS);
                if b.master.all_enabled() {
                    break;
                }
            }
            assert!(b.master.all_enabled(), "the clean bus boots");
            b.steps = 0;
            b
        })
    }

    /// Steps taken so far.
    pub fn steps(&self) -> u32 {
        self.steps
    }

    pub fn power_on(&mut self) {
        let mut q = Vec::new();
        for i in 0..3 {
            let mut out = TxBuf::new();
            self.drives[i].power_on(self.now, &mut out);
            check_device_output(&out, &self.params, 1 + i);
            q.extend(out.iter().map(|f| (1 + i, *f)));
        }
        let mut out = TxBuf::new();
        self.imu.power_on(self.now, &mut out);
        check_device_output(&out, &self.params, 4);
        q.extend(out.iter().map(|f| (4, *f)));
        self.deliver(q);
    }

    /// Advances the clock by `dt` and ticks everyone once (a long `dt` is a stalled process).
    pub fn step(&mut self, dt: u64) {
        self.steps += 1;
        self.now = self.now.saturating_add(dt);
        let now = self.now;
        let mut q = Vec::new();
        if let Some(c) = self.command {
            let _ = self.master.set_command(&c);
        }
        let mut out = TxBuf::new();
        let _ = self.master.on_tick(now, &mut out);
        check_master_output(&out, &self.params);
        q.extend(out.iter().map(|f| (0, *f)));
        if self.devices {
            for i in 0..3 {
                self.drives[i].set_actual(self.actual[i]);
                let _ = self.drives[i].applied_torque_nm();
                let mut out = TxBuf::new();
                self.drives[i].on_tick(now, &mut out);
                check_device_output(&out, &self.params, 1 + i);
                q.extend(out.iter().map(|f| (1 + i, *f)));
            }
            self.imu.set_measurement(self.imu_meas);
            let mut out = TxBuf::new();
            self.imu.on_tick(now, &mut out);
            check_device_output(&out, &self.params, 4);
            q.extend(out.iter().map(|f| (4, *f)));
        }
        self.deliver(q);
        for d in &mut self.drop_steps {
            *d = d.saturating_sub(1);
        }
        self.drain();
    }

    /// Puts frames on the bus: each reaches every other participant, and what they send in
    /// reaction goes out in the same step. `src` 0..ENDS, or `ENDS` for a foreign node.
    fn deliver(&mut self, mut q: Vec<(usize, CanFrame)>) {
        let now = self.now;
        let mut sent = 0;
        let mut next = 0;
        while next < q.len() {
            let (src, f) = q[next];
            next += 1;
            sent += 1;
            assert!(sent <= MAX_FRAMES_PER_STEP, "frame storm on the bus");
            if src < ENDS && self.drop_steps[src] > 0 {
                continue;
            }
            if let Some(rec) = &mut self.record
                && (1..ENDS).contains(&src)
            {
                rec.push((self.steps, f));
            }
            if src != 0
                && let Err(e) = self.master.on_frame(now, &f)
            {
                let _ = e.to_string();
            }
            if !self.devices {
                continue;
            }
            for i in 0..3 {
                if src == 1 + i {
                    continue;
                }
                let mut out = TxBuf::new();
                let _ = self.drives[i].on_frame(now, &f, &mut out);
                check_device_output(&out, &self.params, 1 + i);
                q.extend(out.iter().map(|g| (1 + i, *g)));
            }
            if src != 4 {
                let mut out = TxBuf::new();
                let _ = self.imu.on_frame(now, &f, &mut out);
                check_device_output(&out, &self.params, 4);
                q.extend(out.iter().map(|g| (4, *g)));
            }
        }
    }

    /// Events, counters and status: all readable, and the counters add up (the status is
    /// rendered once per input, at the end: rendering it every step would be most of the time).
    fn drain(&mut self) {
        while let Some(e) = self.master.pop_event() {
            let _ = format!("{e:?}");
        }
        let c = *self.master.counters();
        assert!(
            u64::from(c.malformed)
                + u64::from(c.unknown_id)
                + u64::from(c.unexpected)
                + u64::from(c.sdo_unexpected)
                <= u64::from(c.rx_frames),
            "{c:?}"
        );
        let _ = self.master.status(self.now);
        let _ = self.master.next_deadline_ns();
        let _ = self.master.quick_stop_cause();
    }

    fn inject(&mut self, f: CanFrame) {
        self.deliver(vec![(ENDS, f)]);
        self.drain();
    }

    fn device_op(&mut self, r: &mut Reader<'_>) -> Option<()> {
        let b = r.u8()?;
        let arg = r.u16()?;
        let which = usize::from(b % 4);
        let mut out = TxBuf::new();
        let src = 1 + which;
        match (b / 4) % 8 {
            0 if which < 3 => self.drives[which].inject_fault(arg, arg & 1 == 1, &mut out),
            0 => self.imu.power_off(),
            1 if which < 3 => self.drives[which].clear_fault(),
            1 => self.imu.power_on(self.now, &mut out),
            2 if which < 3 => self.drives[which].send_emcy(arg, [b; 5], &mut out),
            2 => self.imu.send_emcy(arg, [b; 5], &mut out),
            3 if which < 3 => self.drives[which].set_heartbeat_muted(arg & 1 == 1),
            3 => self.imu.set_heartbeat_muted(arg & 1 == 1),
            4 | 5 => {
                let fault = match arg % 3 {
                    0 => TpdoFault::Normal,
                    1 => TpdoFault::Drop,
                    _ => TpdoFault::Delay {
                        delay_ns: u64::from(arg) * 1_000,
                    },
                };
                if which < 3 {
                    self.drives[which].set_tpdo_fault(fault);
                } else {
                    self.imu.set_tpdo_fault(fault);
                }
            }
            6 if which < 3 => self.drives[which].power_off(),
            6 => self.imu.power_off(),
            _ if which < 3 => self.drives[which].power_on(self.now, &mut out),
            _ => self.imu.power_on(self.now, &mut out),
        }
        if !self.devices {
            return Some(());
        }
        check_device_output(&out, &self.params, src);
        self.deliver(out.iter().map(|f| (src, *f)).collect());
        self.drain();
        Some(())
    }

    /// One operation of the input; `None` at its end.
    fn op(&mut self, r: &mut Reader<'_>) -> Option<()> {
        if self.steps >= MAX_STEPS {
            return None;
        }
        match r.u8()? % 8 {
            // A frame from a foreign node (or a forged one from a known node).
            0 => {
                let f = read_frame(r)?;
                self.inject(f);
            }
            // Regular steps.
            1 => {
                let k = u32::from(r.u8()?) + 1;
                for _ in 0..k.min(MAX_STEPS - self.steps) {
                    self.step(STEP_NS);
                }
            }
            // A stall: one step after up to 655 ms.
            2 => {
                let dt = u64::from(r.u16()?) * 10_000;
                self.step(dt);
            }
            // A torque command, kept (sent before every tick) or sent once; any f64 bits.
            3 => {
                let mode = r.u8()?;
                let mut t = [0.0; 3];
                for x in &mut t {
                    *x = if mode & 2 == 0 {
                        f64::from(r.u16()? as i16) / 100.0
                    } else {
                        f64::from_bits(r.u64()?)
                    };
                }
                let cmd = TorqueCommand { torque_nm: t };
                if mode & 1 == 1 {
                    self.command = Some(cmd);
                } else {
                    self.command = None;
                    let _ = self.master.set_command(&cmd);
                }
            }
            // The shell's other inputs.
            4 => {
                match r.u8()? % 9 {
                    0 => self.master.request_quick_stop(),
                    1 => self.master.clear_quick_stop_request(),
                    2 => {
                        let _ = self.master.request_reset().map_err(|e| e.to_string());
                    }
                    3 => self.master.reboot(self.now),
                    4 => self.master.on_bus_event(self.now, BusEvent::ErrorFrame),
                    5 => self.master.on_bus_event(self.now, BusEvent::ErrorPassive),
                    6 => self.master.on_bus_event(self.now, BusEvent::BusOff),
                    7 => self.master.on_bus_event(self.now, BusEvent::Restarted),
                    _ => self.command = None,
                }
                self.drain();
            }
            5 => self.device_op(r)?,
            // Lose a sender's frames for a while.
            6 => {
                let b = r.u8()?;
                self.drop_steps[usize::from(b % 5)] = u32::from(b / 5) * 4;
            }
            // What the devices measure (any f64 bits: the protocol saturates).
            _ => {
                let which = usize::from(r.u8()? % 4);
                let a = f64::from_bits(r.u64()?);
                let b = f64::from_bits(r.u64()?);
                if which < 3 {
                    self.actual[which] = ActualValues {
                        position_rad: a,
                        velocity_rad_s: b,
                        torque_nm: a - b,
                    };
                } else {
                    self.imu_meas = ImuMeasurement {
                        rate_rad_s: [a, b, a * b],
                        accel_m_s2: [b, a, a + b],
                    };
                }
            }
        }
        Some(())
    }
}

/// Target `master`. The first byte: bit 0 puts the emulated devices on the bus (powered on at
/// t = 0), bit 1 starts from the [`Bus::booted`] bus instead, bit 2 reads custom parameters
/// (16 bytes, ignored unless they validate). Then operations until the input ends (see
/// [`Bus::op`]: 0 inject a frame, 1 run steps, 2 stall, 3 command, 4 shell input, 5 device
/// fault, 6 lose frames, 7 measurements).
pub fn run_master(data: &[u8]) {
    let mut r = Reader::new(data);
    let Some(mode) = r.u8() else { return };
    let mut bus = if mode & 2 != 0 {
        Bus::booted().clone()
    } else {
        let params = if mode & 4 != 0 {
            read_params(&mut r).unwrap_or_default()
        } else {
            ProtocolParams::default()
        };
        let mut bus = Bus::new(params, MasterConfig::default(), mode & 1 != 0);
        if bus.devices {
            bus.power_on();
        }
        bus
    };
    while bus.op(&mut r).is_some() {}
    let _ = format!("{:?}", bus.master.status(bus.now));
}

/// Seed helpers (`examples/seeds.rs`): the ops of [`Bus::op`] as bytes.
pub mod ops {
    use porter_canopen::CanFrame;

    pub fn frame(out: &mut Vec<u8>, f: &CanFrame) {
        out.push(0);
        crate::write_frame(out, f);
    }
    pub fn steps(out: &mut Vec<u8>, mut n: u32) {
        while n > 0 {
            let k = n.min(256);
            out.extend_from_slice(&[1, (k - 1) as u8]);
            n -= k;
        }
    }
    pub fn stall(out: &mut Vec<u8>, ms: u16) {
        out.push(2);
        out.extend_from_slice(&(ms * 100).to_le_bytes());
    }
    pub fn command(out: &mut Vec<u8>, keep: bool, centi_nm: [i16; 3]) {
        out.extend_from_slice(&[3, u8::from(keep)]);
        for t in centi_nm {
            out.extend_from_slice(&t.to_le_bytes());
        }
    }
    pub fn shell(out: &mut Vec<u8>, what: u8) {
        out.extend_from_slice(&[4, what]);
    }
    pub fn device(out: &mut Vec<u8>, which: u8, action: u8, arg: u16) {
        out.extend_from_slice(&[5, action * 4 + which]);
        out.extend_from_slice(&arg.to_le_bytes());
    }
    pub fn lose(out: &mut Vec<u8>, sender: u8, steps_div4: u8) {
        out.extend_from_slice(&[6, steps_div4 * 5 + sender]);
    }
}
