//! An in-memory bus: canio's `Master` and the `SimulatedRobot`, a simulated clock, and a
//! filter to lose frames on purpose. Every step (1 ms, the shell's interval) the master ticks
//! and the robot ticks; every frame is delivered at once, and frames sent in reaction are
//! delivered in the same step, as on a CAN bus.
#![allow(dead_code)]

use std::collections::VecDeque;

use porter_canopen::config::from_config;
use porter_canopen::master::{Master, MasterEvent};
use porter_canopen::{CanFrame, ProtocolParams, RxEvent, TorqueCommand, TxBuf};
use porter_config::Config;
use porter_simrobot::bus_sim::SimulatedRobot;
use porter_simrobot::inject::{InjectSpec, schedule};

pub use porter_canopen::testing::Stepped;

pub const MS: u64 = 1_000_000;
/// The clock does not start at zero (CLOCK_MONOTONIC never does).
pub const T0: u64 = 1_000_000 * MS;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum End {
    Master,
    Robot,
}

pub type Filter = Box<dyn FnMut(u64, &CanFrame, End) -> bool>;

pub struct Rig {
    pub now: u64,
    pub dt: u64,
    pub cfg: Config,
    pub params: ProtocolParams,
    pub master: Master,
    pub robot: SimulatedRobot,
    /// Returns false to drop a frame sent by `src`.
    pub filter: Filter,
    /// Every frame put on the bus: (time, sender, frame).
    pub log: Vec<(u64, End, CanFrame)>,
    pub events: Vec<(u64, MasterEvent)>,
    /// When set, `set_command` before every master tick.
    pub command: Option<TorqueCommand>,
    /// Off: canio is dead (no ticks, deaf).
    pub master_on: bool,
    pub complete_cycles: u32,
}

pub fn config() -> Config {
    Config::shipped().expect("the shipped configuration")
}

/// `cfg` with ideal sensors: no noise, no bias (only the protocol's quantisation is left).
pub fn ideal_sensors(mut cfg: Config) -> Config {
    let s = &mut cfg.plant.sensors;
    s.imu_rate_noise = 0.0;
    s.imu_rate_bias = [0.0; 3];
    s.imu_accel_noise = 0.0;
    s.imu_accel_bias = [0.0; 3];
    s.encoder_noise = 0.0;
    s.velocity_noise = 0.0;
    s.torque_noise = 0.0;
    cfg
}

impl Rig {
    /// The shipped configuration (with its sensor noise), with the given `--inject` specs.
    pub fn new(specs: &[&str]) -> Self {
        Self::with_config(config(), specs)
    }

    /// The shipped configuration with ideal sensors ([`ideal_sensors`]): what the master reads
    /// is the plant's truth quantised by the protocol, exactly.
    pub fn ideal(specs: &[&str]) -> Self {
        Self::with_config(ideal_sensors(config()), specs)
    }

    pub fn with_config(cfg: Config, specs: &[&str]) -> Self {
        let (params, mcfg) = from_config(&cfg).unwrap();
        let specs: Vec<InjectSpec> = specs.iter().map(|s| s.parse().unwrap()).collect();
        let robot = SimulatedRobot::from_config(&cfg, schedule(&specs, &params).unwrap()).unwrap();
        Self {
            now: T0,
            dt: MS,
            master: Master::new(params, mcfg).unwrap(),
            robot,
            cfg,
            params,
            filter: Box::new(|_, _, _| true),
            log: Vec::new(),
            events: Vec::new(),
            command: None,
            master_on: true,
            complete_cycles: 0,
        }
    }

    /// Seconds since the robot's power-on.
    pub fn t(&self) -> f64 {
        (self.now - T0) as f64 * 1e-9
    }

    pub fn power_on(&mut self) {
        let mut out = TxBuf::new();
        self.robot.power_on(self.now, &mut out);
        self.deliver(End::Robot, &out);
    }

    pub fn step(&mut self) {
        self.now += self.dt;
        let now = self.now;
        if self.master_on {
            if let Some(c) = self.command {
                self.master.set_command(&c).unwrap();
            }
            let mut out = TxBuf::new();
            self.master.on_tick(now, &mut out);
            assert_eq!(out.overflowed(), 0);
            self.deliver(End::Master, &out);
        }
        let mut out = TxBuf::new();
        self.robot.tick(now, &mut out);
        assert_eq!(out.overflowed(), 0);
        self.deliver(End::Robot, &out);
        while let Some(e) = self.master.pop_event() {
            self.events.push((now, e));
        }
    }

    fn deliver(&mut self, src: End, first: &TxBuf) {
        let mut q: VecDeque<(End, CanFrame)> = first.iter().map(|f| (src, *f)).collect();
        let mut budget = 10_000;
        while let Some((src, f)) = q.pop_front() {
            budget -= 1;
            assert!(budget > 0, "frame storm");
            if !(self.filter)(self.now, &f, src) {
                continue;
            }
            self.log.push((self.now, src, f));
            match src {
                End::Master => {
                    let mut out = TxBuf::new();
                    let _ = self.robot.on_frame(self.now, &f, &mut out);
                    assert_eq!(out.overflowed(), 0);
                    q.extend(out.iter().map(|g| (End::Robot, *g)));
                }
                End::Robot if self.master_on => {
                    if let Ok(RxEvent::CycleComplete) = self.master.on_frame(self.now, &f) {
                        self.complete_cycles += 1;
                    }
                }
                End::Robot => {}
            }
        }
    }

    /// Runs until `t` seconds after power-on.
    pub fn run_to(&mut self, t_s: f64) {
        let end = T0 + (t_s * 1e9).round() as u64;
        while self.now < end {
            self.step();
        }
    }

    /// Powers on and runs until the master has every drive in Operation enabled; from then on
    /// the command is 0 N·m. Returns the time it took.
    pub fn boot(&mut self) -> u64 {
        self.power_on();
        let t = self
            .run_until(5_000 * MS, |r| r.master.all_enabled())
            .expect("boot to Operation enabled");
        self.command = Some(TorqueCommand::default());
        t - T0
    }

    pub fn event_time(&self, pred: impl Fn(&MasterEvent) -> bool) -> Option<u64> {
        self.events.iter().find(|(_, e)| pred(e)).map(|(t, _)| *t)
    }

    /// Frames with this id on the bus, with times.
    pub fn frames(&self, id: u16) -> Vec<(u64, CanFrame)> {
        self.log
            .iter()
            .filter(|(_, _, f)| f.id() == id)
            .map(|(t, _, f)| (*t, *f))
            .collect()
    }

    /// EMCY codes a node sent, with times.
    pub fn emcys(&self, node: u8) -> Vec<(u64, u16)> {
        self.frames(0x080 + u16::from(node))
            .into_iter()
            .map(|(t, f)| (t, u16::from_le_bytes([f.data()[0], f.data()[1]])))
            .collect()
    }
}

impl Stepped for Rig {
    fn now_ns(&self) -> u64 {
        self.now
    }

    fn step(&mut self) {
        Rig::step(self)
    }
}
