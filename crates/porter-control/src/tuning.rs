//! Closed-loop helpers: the [`Controller`] on the simulated robot
//! ([`porter_model::plant::RobotPlant`]) with the plant's true state as the estimate.
//!
//! The grid is the real one: the plant steps at `plant.rate_hz` (1 kHz), the controller runs at
//! `can.control_rate_hz` (500 Hz) and its command reaches the drives one control period later
//! (the bus), held in between (zero-order hold). These helpers allocate (they record); the
//! controller inside does not.

use nalgebra::Vector3;
use porter_config::Config;
use porter_model::RollLoopModel;
use porter_model::plant::{PlantTorques, RobotPlant};
use porter_topics::{
    ActuatorCommand, Header, MotionCommand, MpcReference, StateEstimate, estimate_valid,
};

use crate::Controller;

fn header(stamp_ns: u64, seq: u64, valid: bool) -> Header {
    Header {
        stamp_ns,
        seq,
        valid: u8::from(valid),
        _reserved: [0; 7],
    }
}

/// A valid motion command stamped `stamp_ns`.
pub fn motion_command(stamp_ns: u64, v_ref: f64, omega_refc: f64) -> MotionCommand {
    MotionCommand {
        header: header(stamp_ns, 1, true),
        v_ref,
        omega_refc,
    }
}

/// A valid MPC reference stamped `stamp_ns`, sampled then (no plan delay).
pub fn mpc_reference(stamp_ns: u64, theta_ref: f64, omega_ref: f64) -> MpcReference {
    MpcReference {
        header: header(stamp_ns, 1, true),
        theta_ref,
        omega_ref,
        sample_ns: stamp_ns,
        ..MpcReference::default()
    }
}

/// The plant's true state as a valid estimate (what a perfect estimator would publish).
pub fn estimate_of(plant: &RobotPlant, seq: u64, stamp_ns: u64, tau: f64) -> StateEstimate {
    let s = &plant.state;
    let (v, omega) = plant.v_omega(s.phi_dot_left, s.phi_dot_right);
    StateEstimate {
        header: header(stamp_ns, seq, true),
        v,
        omega,
        pitch: s.pitch,
        pitch_rate: s.pitch_rate,
        theta: s.theta,
        theta_dot: s.theta_dot,
        theta_ddot: plant.theta_ddot,
        lateral_accel: v * omega,
        q_y: plant.q_y(),
        tau,
        payload_mass: 0.0,
        payload_std: 0.0,
        sensor_seq: seq,
        sensor_stamp_ns: stamp_ns,
        validity: estimate_valid::REQUIRED,
        // A perfect estimator of the empty robot, which plans with no bag.
        payload_status: porter_topics::PayloadStatus::Identifying.code(),
        _reserved: [0; 3],
        payload_moment: 0.0,
        payload_moment_std: 0.0,
    }
}

/// The controller on the plant.
#[derive(Debug, Clone)]
pub struct ClosedLoop {
    pub plant: RobotPlant,
    pub controller: Controller,
    /// Simulated CLOCK_MONOTONIC [ns] (starts at 1 s, so stamps are never 0).
    pub now_ns: u64,
    plant_dt: f64,
    plant_steps: u32,
    control_ns: u64,
    seq: u64,
    /// Applied to the drives now (the previous period's command).
    pub applied: PlantTorques,
    /// The command computed in the last period (applied from the next one).
    pub last_command: ActuatorCommand,
}

/// The torques a command puts on the plant: its three torques when it is enabled, none when it
/// is not (the drives are disabled).
pub fn applied_torques(c: &ActuatorCommand) -> PlantTorques {
    if c.is_enabled() {
        PlantTorques {
            wheel_left: c.wheel_left_torque,
            wheel_right: c.wheel_right_torque,
            posture: c.posture_torque,
        }
    } else {
        PlantTorques::default()
    }
}

impl ClosedLoop {
    pub fn new(cfg: &Config) -> ClosedLoop {
        let control_dt = 1.0 / cfg.can.control_rate_hz;
        let plant_steps = (control_dt * cfg.plant.rate_hz).round().max(1.0) as u32;
        ClosedLoop {
            plant: RobotPlant::new(cfg.robot, cfg.plant),
            controller: Controller::new(cfg),
            now_ns: 1_000_000_000,
            plant_dt: control_dt / f64::from(plant_steps),
            plant_steps,
            control_ns: (control_dt * 1e9).round() as u64,
            seq: 0,
            applied: PlantTorques::default(),
            last_command: ActuatorCommand::default(),
        }
    }

    /// Simulated time since the start [s].
    pub fn t(&self) -> f64 {
        (self.now_ns - 1_000_000_000) as f64 * 1e-9
    }

    /// A motion command arrives now.
    pub fn motion(&mut self, v_ref: f64, omega_refc: f64) {
        let m = motion_command(self.now_ns, v_ref, omega_refc);
        self.controller.on_motion(self.now_ns, &m);
    }

    /// An MPC reference arrives now.
    pub fn reference(&mut self, theta_ref: f64, omega_ref: f64) {
        let r = mpc_reference(self.now_ns, theta_ref, omega_ref);
        self.controller.on_reference(self.now_ns, &r);
    }

    /// The estimate the controller gets now.
    pub fn estimate(&mut self) -> StateEstimate {
        self.seq += 1;
        estimate_of(&self.plant, self.seq, self.now_ns, self.applied.posture)
    }

    /// One control period: the controller sees the plant now; its command is applied one
    /// period later; the plant advances by one period under the previous command.
    pub fn step(&mut self) -> ActuatorCommand {
        let e = self.estimate();
        let cmd = self.controller.on_estimate(self.now_ns, &e);
        self.step_with(cmd);
        cmd
    }

    /// Like [`ClosedLoop::step`] with the given estimate (to inject faults).
    pub fn step_estimate(&mut self, e: &StateEstimate) -> ActuatorCommand {
        let cmd = self.controller.on_estimate(self.now_ns, e);
        self.step_with(cmd);
        cmd
    }

    fn step_with(&mut self, cmd: ActuatorCommand) {
        for _ in 0..self.plant_steps {
            self.plant.step(&self.applied, self.plant_dt);
        }
        self.applied = applied_torques(&cmd);
        self.last_command = cmd;
        self.now_ns += self.control_ns;
    }
}

/// One sample of [`roll_step_response`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RollSample {
    /// [s] since the step.
    pub t: f64,
    pub theta_ref: f64,
    /// The plant's θ under the controller.
    pub theta: f64,
    /// The ideal closed roll loop (6) driven by the same θ_ref.
    pub theta_model: f64,
    /// The posture torque applied [N·m].
    pub tau: f64,
}

/// A roll step at standstill: the robot balances (v_ref = 0) and an MPC reference steps θ_ref
/// from 0 to `step_rad` at t = 0 (re-sent every Ts so it stays fresh). One sample per control
/// period.
pub fn roll_step_response(cfg: &Config, step_rad: f64, duration_s: f64) -> Vec<RollSample> {
    let mut cl = ClosedLoop::new(cfg);
    let dt = cl.controller.period();
    let model = RollLoopModel::new(&cfg.roll_loop).discretize(dt);
    let mut x = Vector3::zeros();
    let ts_periods = (cfg.mpc.ts() / dt).round().max(1.0) as u64;
    let n = (duration_s / dt).round() as u64;
    let mut out = Vec::with_capacity(n as usize + 1);
    cl.motion(0.0, 0.0);
    for k in 0..=n {
        if k % ts_periods == 0 {
            cl.reference(step_rad, 0.0);
            cl.motion(0.0, 0.0);
        }
        out.push(RollSample {
            t: k as f64 * dt,
            theta_ref: step_rad,
            theta: cl.plant.state.theta,
            theta_model: x[2],
            tau: cl.applied.posture,
        });
        cl.step();
        x = model.step(&x, step_rad);
    }
    out
}

/// Peak overshoot of a step response beyond `target` [fraction of target] and the 2 % settling
/// time [s] (the last time it was outside ±2 % of the target).
pub fn overshoot_and_settling(t: &[f64], y: &[f64], target: f64) -> (f64, f64) {
    let peak = y
        .iter()
        .map(|v| v / target)
        .fold(f64::NEG_INFINITY, f64::max);
    let mut settle = 0.0;
    for (ti, yi) in t.iter().zip(y) {
        if ((yi - target) / target).abs() > 0.02 {
            settle = *ti;
        }
    }
    ((peak - 1.0).max(0.0), settle)
}

/// The first time y reaches `fraction` of `target` [s], if it does.
pub fn reach_time(t: &[f64], y: &[f64], target: f64, fraction: f64) -> Option<f64> {
    t.iter()
        .zip(y)
        .find(|(_, yi)| *yi / target >= fraction)
        .map(|(ti, _)| *ti)
}
