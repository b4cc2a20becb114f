//! An in-memory bus: the master, three emulated drives and the IMU, a simulated clock, and a
//! filter to lose frames on purpose. Every frame one participant sends is delivered to all
//! others in order, as on a CAN bus; frames sent in reaction are delivered in the same step.
#![allow(dead_code)]

use std::collections::VecDeque;

use porter_canopen::master::{Master, MasterConfig, MasterEvent};
use porter_canopen::{
    ActualValues, Axis, CanFrame, Drive, DriveConfig, Imu, ImuConfig, ImuMeasurement,
    ProtocolParams, RxEvent, TorqueCommand, TxBuf,
};

pub use porter_canopen::testing::Stepped;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum End {
    Master,
    Drive(usize),
    Imu,
}

pub type Filter = Box<dyn FnMut(u64, &CanFrame, End, End) -> bool>;

pub struct Bench {
    pub now: u64,
    pub dt: u64,
    pub params: ProtocolParams,
    pub master: Master,
    pub drives: Vec<Drive>,
    pub imu: Imu,
    /// Returns false to drop a frame from `src` to `dst`.
    pub filter: Filter,
    /// Every frame put on the bus: (time, sender, frame).
    pub log: Vec<(u64, End, CanFrame)>,
    pub events: Vec<(u64, MasterEvent)>,
    pub complete_cycles: u32,
    pub incomplete_cycles: u32,
    /// Plant velocity per drive (rad/s); position integrates it, torque actual = applied.
    pub velocity: [f64; 3],
    pub position: [f64; 3],
    pub imu_meas: ImuMeasurement,
    /// When set, the bench calls `set_command` before every master tick.
    pub command: Option<TorqueCommand>,
    pub master_powered: bool,
}

pub const MS: u64 = 1_000_000;

impl Bench {
    pub fn new() -> Self {
        Self::with(ProtocolParams::default(), MasterConfig::default())
    }

    pub fn with(params: ProtocolParams, cfg: MasterConfig) -> Self {
        let drives = Axis::ALL
            .iter()
            .map(|&a| Drive::new(DriveConfig::from_params(&params, a)))
            .collect();
        Self::with_devices(params, cfg, drives)
    }

    pub fn with_devices(params: ProtocolParams, cfg: MasterConfig, drives: Vec<Drive>) -> Self {
        Self {
            now: 0,
            dt: MS / 2,
            master: Master::new(params, cfg).expect("valid params"),
            imu: Imu::new(ImuConfig::from_params(&params)),
            params,
            drives,
            filter: Box::new(|_, _, _, _| true),
            log: Vec::new(),
            events: Vec::new(),
            complete_cycles: 0,
            incomplete_cycles: 0,
            velocity: [0.0; 3],
            position: [0.0; 3],
            imu_meas: ImuMeasurement::default(),
            command: None,
            master_powered: true,
        }
    }

    /// Powers on all devices at the current time (their boot-ups go on the bus).
    pub fn power_on(&mut self) {
        let mut q = VecDeque::new();
        for i in 0..self.drives.len() {
            let mut out = TxBuf::new();
            self.drives[i].power_on(self.now, &mut out);
            q.extend(out.iter().map(|f| (End::Drive(i), *f)));
        }
        let mut out = TxBuf::new();
        self.imu.power_on(self.now, &mut out);
        q.extend(out.iter().map(|f| (End::Imu, *f)));
        self.deliver(q);
    }

    pub fn step(&mut self) {
        self.now += self.dt;
        let now = self.now;
        let dt_s = self.dt as f64 * 1e-9;
        for i in 0..self.drives.len() {
            self.position[i] += self.velocity[i] * dt_s;
            let torque = self.drives[i].applied_torque_nm();
            self.drives[i].set_actual(ActualValues {
                position_rad: self.position[i],
                velocity_rad_s: self.velocity[i],
                torque_nm: torque,
            });
        }
        self.imu.set_measurement(self.imu_meas);
        let mut q = VecDeque::new();
        if self.master_powered {
            if let Some(c) = self.command {
                self.master.set_command(&c).expect("finite command");
            }
            let mut out = TxBuf::new();
            let t = self.master.on_tick(now, &mut out);
            if t.closed_incomplete.is_some() {
                self.incomplete_cycles += 1;
            }
            assert_eq!(out.overflowed(), 0, "master tx buffer overflow");
            q.extend(out.iter().map(|f| (End::Master, *f)));
        }
        for i in 0..self.drives.len() {
            let mut out = TxBuf::new();
            self.drives[i].on_tick(now, &mut out);
            q.extend(out.iter().map(|f| (End::Drive(i), *f)));
        }
        let mut out = TxBuf::new();
        self.imu.on_tick(now, &mut out);
        q.extend(out.iter().map(|f| (End::Imu, *f)));
        self.deliver(q);
        while let Some(e) = self.master.pop_event() {
            self.events.push((now, e));
        }
    }

    fn deliver(&mut self, mut q: VecDeque<(End, CanFrame)>) {
        let now = self.now;
        let mut budget = 10_000;
        while let Some((src, f)) = q.pop_front() {
            budget -= 1;
            assert!(budget > 0, "frame storm");
            self.log.push((now, src, f));
            let mut dsts = vec![End::Imu];
            if self.master_powered {
                dsts.push(End::Master);
            }
            dsts.extend((0..self.drives.len()).map(End::Drive));
            for dst in dsts {
                if dst == src || !(self.filter)(now, &f, src, dst) {
                    continue;
                }
                let mut out = TxBuf::new();
                match dst {
                    End::Master => {
                        if let Ok(RxEvent::CycleComplete) = self.master.on_frame(now, &f) {
                            self.complete_cycles += 1;
                        }
                    }
                    End::Drive(i) => {
                        let _ = self.drives[i].on_frame(now, &f, &mut out);
                    }
                    End::Imu => {
                        let _ = self.imu.on_frame(now, &f, &mut out);
                    }
                }
                q.extend(out.iter().map(|g| (dst, *g)));
            }
        }
    }

    /// Powers on, boots, and returns the time all drives reached Operation enabled.
    pub fn boot(&mut self) -> u64 {
        self.power_on();
        let t = self
            .run_until(5_000 * MS, |b| b.master.all_enabled())
            .expect("boot to Operation enabled");
        self.command = Some(TorqueCommand::default());
        t
    }

    pub fn has_event(&self, pred: impl Fn(&MasterEvent) -> bool) -> bool {
        self.events.iter().any(|(_, e)| pred(e))
    }

    pub fn event_time(&self, pred: impl Fn(&MasterEvent) -> bool) -> Option<u64> {
        self.events.iter().find(|(_, e)| pred(e)).map(|(t, _)| *t)
    }

    /// Controlwords the master sent to drive slot `i`, with times.
    pub fn controlwords(&self, i: usize) -> Vec<(u64, u16)> {
        let id = 0x200 + u16::from(self.params.drives[i].node.get());
        self.log
            .iter()
            .filter(|(_, src, f)| *src == End::Master && f.id() == id)
            .map(|(t, _, f)| (*t, u16::from_le_bytes([f.data()[0], f.data()[1]])))
            .collect()
    }
}

impl Stepped for Bench {
    fn now_ns(&self) -> u64 {
        self.now
    }

    fn step(&mut self) {
        Bench::step(self)
    }
}
