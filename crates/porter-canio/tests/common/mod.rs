//! An in-memory bus for the core: [`CanioCore`] and the emulated drives and IMU of
//! porter-canopen, ticked at the core's own deadlines as the shell does, with a clock that is
//! only an input. Frames the core sends reach every device; frames a device sends reach the
//! core through a filter (to lose PDOs on purpose) — the same path the shell takes, minus the
//! socket.
#![allow(dead_code)]

use porter_canbus::Rx;
use porter_canio::{CanioCore, CanioEvent, CoreConfig, TxOutcome};
use porter_canopen::{
    ActualValues, Axis, CanFrame, Drive, DriveConfig, FrameBuf, Imu, ImuConfig, ImuMeasurement,
    MasterConfig, ProtocolParams, TxBuf,
};
use porter_topics::{ActuatorCommand, DriveStatus, SensorFrame};

pub use porter_canopen::testing::Stepped;

pub const MS: u64 = 1_000_000;

pub type Filter = Box<dyn FnMut(&CanFrame) -> bool>;

pub struct Rig {
    pub now: u64,
    pub core: CanioCore,
    pub drives: [Drive; 3],
    pub imu: Imu,
    /// Returns false to lose a device's frame on its way to the core.
    pub filter: Filter,
    /// The interface is up (false: the core's sends fail with Down, nothing is delivered).
    pub link: bool,
    /// Every SensorFrame the core produced, with the time.
    pub sensors: Vec<(u64, SensorFrame)>,
    /// Every DriveStatus the core said was due, with the time.
    pub statuses: Vec<(u64, DriveStatus)>,
    /// Every frame the core sent, with the time.
    pub sent: Vec<(u64, CanFrame)>,
    pub events: Vec<(u64, CanioEvent)>,
    /// Sent to the core before each tick when set.
    pub command: Option<ActuatorCommand>,
    /// Plant: per drive position and velocity; torque actual = applied torque.
    pub position: [f64; 3],
    pub velocity: [f64; 3],
    pub imu_meas: ImuMeasurement,
    /// Ticks so far and those that sent SYNC.
    pub ticks: u64,
    pub syncs: u64,
}

pub fn drives(p: &ProtocolParams) -> [Drive; 3] {
    let d = |a| Drive::new(DriveConfig::from_params(p, a));
    [d(Axis::WheelLeft), d(Axis::WheelRight), d(Axis::Posture)]
}

/// An enabled command with these torques and reset counter (header valid).
pub fn command(torque: [f64; 3], fault_reset_request: u32) -> ActuatorCommand {
    let mut c = ActuatorCommand {
        wheel_left_torque: torque[0],
        wheel_right_torque: torque[1],
        posture_torque: torque[2],
        fault_reset_request,
        enable: 1,
        ..Default::default()
    };
    c.header.set_valid(true);
    c
}

impl Rig {
    pub fn new() -> Self {
        Self::with(CoreConfig::from_rates(500.0, 50.0))
    }

    pub fn with(cfg: CoreConfig) -> Self {
        let p = ProtocolParams::default();
        Self {
            now: 1_000 * MS,
            core: CanioCore::new(p, MasterConfig::default(), cfg).unwrap(),
            drives: drives(&p),
            imu: Imu::new(ImuConfig::from_params(&p)),
            filter: Box::new(|_| true),
            link: true,
            sensors: Vec::new(),
            statuses: Vec::new(),
            sent: Vec::new(),
            events: Vec::new(),
            command: None,
            position: [0.0; 3],
            velocity: [0.0; 3],
            imu_meas: ImuMeasurement::default(),
            ticks: 0,
            syncs: 0,
        }
    }

    pub fn power_on(&mut self) {
        let mut out = TxBuf::new();
        for d in &mut self.drives {
            d.power_on(self.now, &mut out);
        }
        self.imu.power_on(self.now, &mut out);
        self.deliver(out.as_slice());
    }

    /// Delivers device frames to the core (the core answers only at its ticks).
    pub fn deliver(&mut self, frames: &[CanFrame]) {
        if !self.link {
            return;
        }
        for f in frames {
            if (self.filter)(f) {
                self.rx(&Rx::Frame(*f));
            }
        }
    }

    /// One received item into the core, as the shell does (a completed cycle is published).
    pub fn rx(&mut self, rx: &Rx) {
        if let Ok(Some(frame)) = self.core.on_rx(self.now, rx) {
            self.sensors.push((self.now, frame));
        }
        self.drain_events();
    }

    pub fn drain_events(&mut self) {
        while let Some(e) = self.core.pop_event() {
            self.events.push((self.now, e));
        }
    }

    /// Advances to the core's next deadline and runs one tick of everything.
    pub fn step(&mut self) {
        let deadline = self.core.next_deadline_ns();
        self.now = self.now.max(deadline);
        let now = self.now;
        let dt_s = 2e-3;
        for i in 0..3 {
            self.position[i] += self.velocity[i] * dt_s;
            let torque_nm = self.drives[i].applied_torque_nm();
            self.drives[i].set_actual(ActualValues {
                position_rad: self.position[i],
                velocity_rad_s: self.velocity[i],
                torque_nm,
            });
        }
        self.imu.set_measurement(self.imu_meas);
        if let Some(c) = self.command {
            self.core.on_command(now, &c);
        }
        let tick = self.core.on_tick(now);
        self.ticks += 1;
        if tick.sync_sent {
            self.syncs += 1;
        }
        let mut out: Vec<CanFrame> = Vec::new();
        let link = self.link;
        self.core.flush(now, |f| {
            if link {
                out.push(*f);
                TxOutcome::Sent
            } else {
                TxOutcome::Down
            }
        });
        if let Some(p) = tick.partial {
            self.sensors.push((now, p));
        }
        if tick.status_due {
            self.statuses.push((now, self.core.drive_status(now)));
        }
        self.sent.extend(out.iter().map(|f| (now, *f)));
        // Devices tick, then see the core's frames; their answers go to the core.
        let mut dev: FrameBuf<64> = FrameBuf::new();
        for d in &mut self.drives {
            d.on_tick(now, &mut dev);
        }
        self.imu.on_tick(now, &mut dev);
        if link {
            for f in &out {
                for d in &mut self.drives {
                    let _ = d.on_frame(now, f, &mut dev);
                }
                let _ = self.imu.on_frame(now, f, &mut dev);
            }
        }
        assert_eq!(dev.overflowed(), 0, "device tx overflow");
        let frames: Vec<CanFrame> = dev.iter().copied().collect();
        self.deliver(&frames);
        self.drain_events();
    }

    /// Powers on, runs until every drive is in Operation enabled (returns how long it took),
    /// then sends zero-torque enabled commands every tick.
    pub fn boot(&mut self) -> u64 {
        let t0 = self.now;
        self.power_on();
        let t = self
            .run_until(2_000 * MS, |r| r.core.master().all_enabled())
            .expect("boot to Operation enabled");
        self.command = Some(command([0.0; 3], 0));
        t - t0
    }

    pub fn last_status(&self) -> &DriveStatus {
        &self.statuses.last().expect("a status").1
    }

    pub fn last_sensor(&self) -> &SensorFrame {
        &self.sensors.last().expect("a sensor frame").1
    }

    /// The core's current DriveStatus.
    pub fn status_now(&self) -> DriveStatus {
        self.core.drive_status(self.now)
    }

    /// Controlwords sent to drive slot `i` since `since`.
    pub fn controlwords(&self, i: usize, since: u64) -> Vec<u16> {
        let id = 0x200 + u16::from(self.core.params().drives[i].node.get());
        self.sent
            .iter()
            .filter(|(t, f)| *t >= since && f.id() == id)
            .map(|(_, f)| u16::from_le_bytes([f.data()[0], f.data()[1]]))
            .collect()
    }

    pub fn has_event(&self, pred: impl Fn(&CanioEvent) -> bool) -> bool {
        self.events.iter().any(|(_, e)| pred(e))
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
