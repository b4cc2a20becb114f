//! The simulated robot as seen from the bus: the three emulated CiA 402 drives and the IMU of
//! `porter-canopen`, the plant of `porter-model` driven by the torques the drives apply, and a
//! schedule of injected faults. Pure: frames and monotonic time in, frames out; no clock, no
//! socket, no allocation after [`SimulatedRobot::new`]. `porter-sim drives` (the shell in
//! [`crate::drives`]) moves the frames between it and SocketCAN.
//!
//! Wiring (DESIGN.md section 4, docs of `porter_model::plant`, the shared sign conventions):
//! - wheel drives: torque τ_i on wheel i, its reaction −τ_i on the base's pitch; position /
//!   velocity actual = the wheel RELATIVE to the base, φ_i − ψ / φ̇_i − ψ̇
//!   ([`RobotPlant::encoder`]: the stators sit on the base);
//! - posture drive: torque τ → the roll joint of (27); position / velocity actual = θ / θ̇;
//! - torque actual = what the drive applies at that instant ([`Drive::applied_torque_nm`]);
//!   each plant step takes its torques from [`Drive::step_torque`], so a drive's torque slope
//!   0x6087 ramps them step by step (and its max torque 0x6072 limits them);
//! - IMU: [`RobotPlant::imu`] (body rate and specific force at the roll axis);
//! - every measurement gets the noise and biases of `[plant.sensors]` ([`SensorModel`]) before
//!   the devices quantise it into their TPDOs (counts, ‰ of the rated torque, the IMU's LSBs).
//!
//! The drives stop on their own when the master's heartbeat or RPDOs stop (their heartbeat
//! consumer 0x1016 and RPDO deadline 0x1400:05, as canio configures them): that is
//! `porter_canopen::Drive`'s behaviour; this module only keeps feeding the braking drives the
//! plant's velocities so the quick stop really brakes.

use core::ops::Range;

use porter_canopen::config::{FromConfigError, from_config};
use porter_canopen::od::emcy_code;
use porter_canopen::{
    ActualValues, Axis, CanFrame, DecodeError, Drive, DriveConfig, FrameBuf, Imu, ImuConfig,
    ImuMeasurement, PowerOnMapping, ProtocolParams, TpdoFault,
};
use porter_config::{Config, Plant, Robot};
use porter_model::plant::{PlantTorques, RobotPlant, TipCause, TipOver};
use porter_topics::PlantTruth;

use crate::inject::{Fault, ScheduledFault, Target};
use crate::sensors::SensorModel;

/// What the simulator counted since [`SimulatedRobot::new`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct SimCounters {
    /// Frames passed to [`SimulatedRobot::on_frame`].
    pub frames_rx: u64,
    /// Frames at least one device refused as malformed (counted once per frame).
    pub malformed: u64,
    /// Plant integration steps.
    pub plant_steps: u64,
    /// Plant time skipped because a tick came more than `plant.max_catch_up` late.
    pub skipped_ns: u64,
    /// Times the roll joint ran into an end stop (entries, not steps spent there).
    pub end_stop_hits: u64,
    /// Tip-overs (the plant latches one and freezes; [`SimulatedRobot::set_cruise`] may start
    /// a new run that tips again).
    pub tip_overs: u32,
    /// Scheduled faults applied.
    pub faults_fired: u32,
}

/// What one [`SimulatedRobot::tick`] did.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct TickReport {
    /// Plant steps integrated.
    pub steps: u32,
    /// Indices into [`SimulatedRobot::schedule`] of the faults applied in this tick.
    pub fired: Range<usize>,
}

/// Three drives, the IMU and the plant behind them.
#[derive(Debug, Clone)]
pub struct SimulatedRobot {
    params: ProtocolParams,
    /// Indexed by [`Axis::index`].
    drives: [Drive; 3],
    imu: Imu,
    plant: RobotPlant,
    sensors: SensorModel,
    step_ns: u64,
    step_s: f64,
    /// At most this much plant time is integrated in one tick; a longer gap (the process was
    /// stopped, a VM stalled) is skipped and counted instead of replayed open-loop.
    max_catch_up_ns: u64,
    /// The plant's tip-over is in `counters.tip_overs`.
    tip_counted: bool,
    /// Power-on time; `None` before [`SimulatedRobot::power_on`].
    start_ns: Option<u64>,
    /// The instant the plant state describes.
    plant_ns: u64,
    /// Sorted by `at_ns`.
    schedule: Vec<ScheduledFault>,
    next_fault: usize,
    counters: SimCounters,
}

impl SimulatedRobot {
    /// A robot with its devices unpowered. `schedule` is sorted here (stable) by time.
    /// The plant steps at `1 / plant.rate_hz`, rounded to whole nanoseconds; one tick
    /// integrates at most `plant.max_catch_up` (at least one step).
    pub fn new(
        params: ProtocolParams,
        robot: Robot,
        plant: Plant,
        mut schedule: Vec<ScheduledFault>,
    ) -> Self {
        schedule.sort_by_key(|f| f.at_ns);
        let step_ns = ((1e9 / plant.rate_hz).round() as u64).max(1);
        let d = |a| Drive::new(DriveConfig::from_params(&params, a));
        Self {
            drives: [d(Axis::WheelLeft), d(Axis::WheelRight), d(Axis::Posture)],
            imu: Imu::new(ImuConfig::from_params(&params)),
            plant: RobotPlant::new(robot, plant),
            sensors: SensorModel::new(&plant.sensors),
            params,
            step_ns,
            step_s: step_ns as f64 * 1e-9,
            max_catch_up_ns: ((plant.max_catch_up * 1e9).round() as u64).max(step_ns),
            tip_counted: false,
            start_ns: None,
            plant_ns: 0,
            schedule,
            next_fault: 0,
            counters: SimCounters::default(),
        }
    }

    /// The drives with `power_on` as their factory PDO mapping, and the drives and the IMU
    /// refusing any mapping change when `locked` (`porter-sim drives --power-on-mapping`,
    /// `--locked-mapping`). Call before powering on: the devices are rebuilt.
    pub fn with_mapping(mut self, power_on: PowerOnMapping, locked: bool) -> Self {
        let p = &self.params;
        let d = |a| {
            let mut c = DriveConfig::from_params(p, a);
            c.power_on_mapping = power_on;
            c.locked_mapping = locked;
            Drive::new(c)
        };
        self.drives = [d(Axis::WheelLeft), d(Axis::WheelRight), d(Axis::Posture)];
        let mut imu = ImuConfig::from_params(p);
        imu.locked_mapping = locked;
        self.imu = Imu::new(imu);
        self
    }

    /// The robot `[can]`, `[robot]` and `[plant]` of the configuration describe.
    pub fn from_config(
        cfg: &Config,
        schedule: Vec<ScheduledFault>,
    ) -> Result<Self, FromConfigError> {
        let (params, _) = from_config(cfg)?;
        Ok(Self::new(params, cfg.robot, cfg.plant, schedule))
    }

    /// Powers every device on (their boot-up messages go to `out`) and starts the clock of the
    /// fault schedule and of the plant at `now_ns`.
    pub fn power_on<const N: usize>(&mut self, now_ns: u64, out: &mut FrameBuf<N>) {
        self.start_ns = Some(now_ns);
        self.plant_ns = now_ns;
        self.next_fault = 0;
        self.feed_actuals();
        self.feed_imu();
        for d in &mut self.drives {
            d.power_on(now_ns, out);
        }
        self.imu.power_on(now_ns, out);
    }

    /// One frame from the bus, to every device. Frames for nobody are `Ok`; a frame some
    /// device found malformed is counted once and its error returned (the devices answer
    /// with SDO aborts / EMCY into `out` where the protocol says so).
    pub fn on_frame<const N: usize>(
        &mut self,
        now_ns: u64,
        f: &CanFrame,
        out: &mut FrameBuf<N>,
    ) -> Result<(), DecodeError> {
        self.counters.frames_rx = self.counters.frames_rx.saturating_add(1);
        let mut first_err = None;
        for d in &mut self.drives {
            if let Err(e) = d.on_frame(now_ns, f, out) {
                first_err.get_or_insert(e);
            }
        }
        if let Err(e) = self.imu.on_frame(now_ns, f, out) {
            first_err.get_or_insert(e);
        }
        match first_err {
            Some(e) => {
                self.counters.malformed = self.counters.malformed.saturating_add(1);
                Err(e)
            }
            None => Ok(()),
        }
    }

    /// Advances to `now_ns`: integrates the plant in fixed steps up to `now_ns` (each step
    /// with the torques the drives apply at its start), feeds the drives' actual values and
    /// the IMU's measurement, applies the scheduled faults whose time has come, then runs the
    /// devices' timers (heartbeats, consumer / RPDO deadlines, delayed TPDOs).
    pub fn tick<const N: usize>(&mut self, now_ns: u64, out: &mut FrameBuf<N>) -> TickReport {
        let Some(start) = self.start_ns else {
            return TickReport::default();
        };
        let mut steps = 0u32;
        if now_ns.saturating_sub(self.plant_ns) > self.max_catch_up_ns {
            let skip = now_ns - self.max_catch_up_ns - self.plant_ns;
            self.counters.skipped_ns = self.counters.skipped_ns.saturating_add(skip);
            self.plant_ns += skip;
        }
        while self.plant_ns + self.step_ns <= now_ns {
            let u = self.step_torques();
            self.plant.step(&u, self.step_s);
            self.plant_ns += self.step_ns;
            steps += 1;
            // Every step, so a braking drive sees the speed it is braking.
            self.feed_actuals();
        }
        self.counters.plant_steps += u64::from(steps);
        self.counters.end_stop_hits = self.plant.end_stop_hits;
        if self.plant.tipped().is_some() && !self.tip_counted {
            self.tip_counted = true;
            self.counters.tip_overs = self.counters.tip_overs.saturating_add(1);
        }
        if steps > 0 {
            self.feed_imu();
        }
        let first = self.next_fault;
        while let Some(f) = self.schedule.get(self.next_fault).copied() {
            if start.saturating_add(f.at_ns) > now_ns {
                break;
            }
            self.apply(f, out);
            self.next_fault += 1;
            self.counters.faults_fired += 1;
        }
        for d in &mut self.drives {
            d.on_tick(now_ns, out);
        }
        self.imu.on_tick(now_ns, out);
        TickReport {
            steps,
            fired: first..self.next_fault,
        }
    }

    fn apply<const N: usize>(&mut self, f: ScheduledFault, out: &mut FrameBuf<N>) {
        let tpdo = |fault| match fault {
            Fault::TpdoDrop => Some(TpdoFault::Drop),
            Fault::TpdoDelay { delay_ns } => Some(TpdoFault::Delay { delay_ns }),
            Fault::TpdoNormal => Some(TpdoFault::Normal),
            _ => None,
        };
        match f.target {
            Target::Drive(a) => {
                let d = &mut self.drives[a.index()];
                match f.fault {
                    Fault::Emcy { code } => d.inject_fault(code, true, out),
                    Fault::ClearFault => d.clear_fault(),
                    Fault::HeartbeatStop => d.set_heartbeat_muted(true),
                    Fault::HeartbeatResume => d.set_heartbeat_muted(false),
                    t => d.set_tpdo_fault(tpdo(t).unwrap_or_default()),
                }
            }
            Target::Imu => {
                let imu = &mut self.imu;
                match f.fault {
                    Fault::Emcy { code } => imu.send_emcy(code, [0; 5], out),
                    Fault::ClearFault => imu.send_emcy(emcy_code::NO_ERROR, [0; 5], out),
                    Fault::HeartbeatStop => imu.set_heartbeat_muted(true),
                    Fault::HeartbeatResume => imu.set_heartbeat_muted(false),
                    t => imu.set_tpdo_fault(tpdo(t).unwrap_or_default()),
                }
            }
        }
    }

    /// The torques the drives apply during the next plant step (their torque ramps advance
    /// by one step).
    fn step_torques(&mut self) -> PlantTorques {
        let dt = self.step_s;
        let mut t = |a: Axis| self.drives[a.index()].step_torque(dt);
        PlantTorques {
            wheel_left: t(Axis::WheelLeft),
            wheel_right: t(Axis::WheelRight),
            posture: t(Axis::Posture),
        }
    }

    /// The torques the drives apply now, as the plant takes them.
    pub fn applied_torques(&self) -> PlantTorques {
        let t = |a: Axis| self.drives[a.index()].applied_torque_nm();
        PlantTorques {
            wheel_left: t(Axis::WheelLeft),
            wheel_right: t(Axis::WheelRight),
            posture: t(Axis::Posture),
        }
    }

    /// The drives' measurements: [`RobotPlant::encoder`] (wheels relative to the base) and the
    /// applied torques, with the sensor noise.
    fn feed_actuals(&mut self) {
        let joints = self.plant.encoder();
        for (d, (position, velocity)) in self.drives.iter_mut().zip(joints) {
            let (position_rad, velocity_rad_s) = self.sensors.encoder(position, velocity);
            let mut a = ActualValues {
                position_rad,
                velocity_rad_s,
                torque_nm: 0.0,
            };
            d.set_actual(a);
            // The quick-stop torque depends on the velocity just fed (the drive brakes on its
            // own measurement).
            a.torque_nm = self.sensors.torque(d.applied_torque_nm());
            d.set_actual(a);
        }
    }

    fn feed_imu(&mut self) {
        let m = self.plant.imu();
        let (rate_rad_s, accel_m_s2) = self.sensors.imu(m.rate, m.accel);
        self.imu.set_measurement(ImuMeasurement {
            rate_rad_s,
            accel_m_s2,
        });
    }

    /// The plant's true state now, for the `porter/sim/truth` topic: every field of
    /// [`PlantTruth`]; `header.valid` = 1 once powered, `header.stamp_ns` = the plant time
    /// (the instant the state describes); `header.seq` is the publisher's.
    pub fn truth(&self) -> PlantTruth {
        let p = &self.plant;
        let s = &p.state;
        let (v, omega) = p.current_v_omega();
        let u = self.applied_torques();
        let (tipped, tip_cause) = match p.tipped() {
            None => (0, PlantTruth::TIP_NONE),
            Some(TipOver {
                cause: TipCause::Pitch,
                ..
            }) => (1, PlantTruth::TIP_PITCH),
            Some(TipOver {
                cause: TipCause::Sideways,
                ..
            }) => (1, PlantTruth::TIP_SIDEWAYS),
        };
        let mut t = PlantTruth {
            v,
            omega,
            pitch: s.pitch,
            pitch_rate: s.pitch_rate,
            theta: s.theta,
            theta_dot: s.theta_dot,
            theta_ddot: p.theta_ddot,
            lateral_accel: p.lateral_accel(),
            q_y: p.q_y(),
            tau: u.posture,
            wheel_torque: [u.wheel_left, u.wheel_right],
            yaw: s.yaw,
            distance: s.distance,
            payload_mass: p.payload.0,
            plant_steps: self.counters.plant_steps,
            end_stop_hits: u32::try_from(p.end_stop_hits).unwrap_or(u32::MAX),
            tipped,
            tip_cause,
            ..PlantTruth::default()
        };
        t.header.stamp_ns = self.plant_ns;
        t.header.set_valid(self.start_ns.is_some());
        t
    }

    /// Puts the plant at steady straight travel at `v` [m/s] ([`RobotPlant::set_cruise`]: wheel
    /// rates v/r, pitch 0, the rest 0, the tip-over latch cleared) and feeds the devices the
    /// new measurements. For runs that start mid-motion, like the paper's Fig. 7.
    pub fn set_cruise(&mut self, v: f64) {
        self.plant.set_cruise(v);
        self.tip_counted = false;
        self.feed_actuals();
        self.feed_imu();
    }

    pub fn params(&self) -> &ProtocolParams {
        &self.params
    }

    pub fn drive(&self, axis: Axis) -> &Drive {
        &self.drives[axis.index()]
    }

    pub fn imu(&self) -> &Imu {
        &self.imu
    }

    pub fn plant(&self) -> &RobotPlant {
        &self.plant
    }

    /// For tests and scenarios: set the plant's state (call [`SimulatedRobot::tick`] after, so
    /// the devices see it).
    pub fn plant_mut(&mut self) -> &mut RobotPlant {
        &mut self.plant
    }

    /// The fault schedule, sorted by time.
    pub fn schedule(&self) -> &[ScheduledFault] {
        &self.schedule
    }

    pub fn counters(&self) -> &SimCounters {
        &self.counters
    }

    /// Power-on time (`None` before [`SimulatedRobot::power_on`]).
    pub fn start_ns(&self) -> Option<u64> {
        self.start_ns
    }

    /// Plant integration step [ns].
    pub fn step_ns(&self) -> u64 {
        self.step_ns
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::inject::{InjectSpec, schedule};
    use porter_canopen::cia402::State;
    use porter_canopen::codec::{NmtCommand, encode_nmt};
    use porter_canopen::{DeviceNmt, TxBuf};

    fn config() -> Config {
        let path =
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/porter.toml");
        Config::load(&path).unwrap()
    }

    fn robot(specs: &[&str]) -> SimulatedRobot {
        let cfg = config();
        let (p, _) = from_config(&cfg).unwrap();
        let specs: Vec<InjectSpec> = specs.iter().map(|s| s.parse().unwrap()).collect();
        SimulatedRobot::from_config(&cfg, schedule(&specs, &p).unwrap()).unwrap()
    }

    const MS: u64 = 1_000_000;
    const T0: u64 = 5_000 * MS;

    #[test]
    fn power_on_boots_every_device() {
        let mut r = robot(&[]);
        let mut out = TxBuf::new();
        assert_eq!(
            r.tick(T0, &mut out),
            TickReport::default(),
            "unpowered: nothing"
        );
        r.power_on(T0, &mut out);
        let ids: Vec<u16> = out.iter().map(CanFrame::id).collect();
        assert_eq!(ids, [0x701, 0x702, 0x703, 0x704]);
        assert!(out.iter().all(|f| f.data() == [0x00]));
        for a in Axis::ALL {
            assert_eq!(r.drive(a).state(), State::SwitchOnDisabled);
            assert_eq!(r.drive(a).snapshot().nmt, DeviceNmt::PreOperational);
        }
        assert_eq!(r.imu().nmt(), DeviceNmt::PreOperational);
        assert_eq!(r.step_ns(), MS);
    }

    #[test]
    fn tick_steps_the_plant_by_elapsed_time_in_fixed_steps() {
        let mut r = robot(&[]);
        let mut out = TxBuf::new();
        r.power_on(T0, &mut out);
        assert_eq!(r.tick(T0 + 10 * MS + MS / 2, &mut out).steps, 10);
        assert_eq!(r.tick(T0 + 11 * MS, &mut out).steps, 1);
        assert_eq!(r.tick(T0 + 11 * MS, &mut out).steps, 0);
        assert_eq!(r.counters().plant_steps, 11);
        // A 5 s gap integrates only plant.max_catch_up = 20 ms of it.
        assert_eq!(r.tick(T0 + 5_011 * MS, &mut out).steps, 20);
        assert_eq!(r.counters().skipped_ns, 4_980 * MS);
        assert_eq!(r.truth().header.stamp_ns, T0 + 5_011 * MS);
    }

    #[test]
    fn truth_reports_the_plant_and_each_tip_over_is_counted_once() {
        let mut r = robot(&[]);
        let mut out = TxBuf::new();
        assert!(!r.truth().header.is_valid(), "unpowered");
        r.power_on(T0, &mut out);
        r.set_cruise(1.0);
        r.tick(T0 + 10 * MS, &mut out);
        let t = r.truth();
        assert!(t.header.is_valid());
        assert_eq!(t.header.stamp_ns, T0 + 10 * MS);
        assert_eq!(t.plant_steps, 10);
        // The drives are not enabled (no torque): the wheel friction b φ̇ = 0.5 N·m per wheel
        // brakes the wheels and, as reaction, pitches the base forward: Σ = −1 N·m, the
        // mirror image of porter-model's hand values, v̇ = −0.454761 m/s², ψ̈ = +0.765176.
        assert!((t.v - (1.0 - 0.454_761e-2)).abs() < 2e-5, "{}", t.v);
        let d = 0.01 - 0.5 * 0.454_761e-4;
        assert!((t.distance - d).abs() < 1e-7, "{}", t.distance);
        assert!(t.pitch > 0.0 && t.pitch_rate > 0.0);
        assert_eq!(
            (t.omega, t.yaw, t.theta, t.lateral_accel),
            (0.0, 0.0, 0.0, 0.0)
        );
        assert_eq!((t.tau, t.wheel_torque), (0.0, [0.0, 0.0]));
        assert_eq!((t.tipped, t.tip_cause), (0, PlantTruth::TIP_NONE));
        // Nobody balances it: it falls forward onto its bumper, once.
        let mut now = T0 + 10 * MS;
        while r.counters().tip_overs == 0 {
            now += MS;
            r.tick(now, &mut out);
            out.clear();
            assert!(now < T0 + 3_000 * MS, "never tipped");
        }
        let t = r.truth();
        eprintln!("fell at {} ms", (now - T0) / MS);
        assert_eq!((t.tipped, t.tip_cause), (1, PlantTruth::TIP_PITCH));
        assert!(t.has_tipped());
        assert_eq!(t.pitch, r.plant().params.pitch_limit);
        for _ in 0..100 {
            now += MS;
            r.tick(now, &mut out);
            out.clear();
        }
        assert_eq!(r.counters().tip_overs, 1, "latched: counted once");
        assert_eq!(r.truth().plant_steps, (now - T0) / MS);
        // A new run mid-motion, and a second fall.
        r.set_cruise(0.5);
        assert_eq!(r.truth().tipped, 0);
        while r.counters().tip_overs == 1 {
            now += MS;
            r.tick(now, &mut out);
            out.clear();
            assert!(now < T0 + 10_000 * MS, "never tipped again");
        }
        assert_eq!(r.counters().tip_overs, 2);
    }

    #[test]
    fn scheduled_faults_fire_in_time_order_relative_to_power_on() {
        let mut r = robot(&[
            "0.010:imu:tpdo-drop",
            "0.005:wheel_left:heartbeat-stop",
            "0.010:2:tpdo-normal",
        ]);
        let mut out = TxBuf::new();
        r.power_on(T0, &mut out);
        assert_eq!(r.tick(T0 + 4 * MS, &mut out).fired, 0..0);
        let rep = r.tick(T0 + 5 * MS, &mut out);
        assert_eq!(rep.fired, 0..1);
        assert_eq!(r.schedule()[0].fault, Fault::HeartbeatStop);
        let rep = r.tick(T0 + 30 * MS, &mut out);
        assert_eq!(rep.fired, 1..3);
        assert_eq!(r.counters().faults_fired, 3);
        assert_eq!(r.tick(T0 + 40 * MS, &mut out).fired, 3..3);
    }

    #[test]
    fn malformed_frames_are_counted_once() {
        let mut r = robot(&[]);
        let mut out = TxBuf::new();
        r.power_on(T0, &mut out);
        r.on_frame(T0, &encode_nmt(NmtCommand::Start, None), &mut out)
            .unwrap();
        out.clear();
        // RPDO1 of drive 1 with 3 bytes: refused, EMCY 0x8210 (PDO length).
        let bad_rpdo = CanFrame::new(0x201, &[0x0F, 0, 0]).unwrap();
        assert!(r.on_frame(T0, &bad_rpdo, &mut out).is_err());
        assert_eq!(out.as_slice()[0].id(), 0x081);
        assert_eq!(&out.as_slice()[0].data()[..2], &[0x10, 0x82]);
        // An NMT frame of 1 byte reaches all four devices, and is one malformed frame.
        let bad_nmt = CanFrame::new(0x000, &[0x01]).unwrap();
        assert!(r.on_frame(T0, &bad_nmt, &mut out).is_err());
        // LSS (outside the pre-defined set) is nobody's business.
        let lss = CanFrame::new(0x7E5, &[0; 8]).unwrap();
        assert!(r.on_frame(T0, &lss, &mut out).is_ok());
        assert_eq!(r.counters().frames_rx, 4);
        assert_eq!(r.counters().malformed, 2);
    }
}
