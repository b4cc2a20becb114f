//! `porter-sim paper --plant full`: the whole robot in one process, deterministically.
//!
//! The same functional cores the live processes run, wired as Fig. 4 wires them, on a
//! simulated clock in 1 ms steps (the plant's rate; SYNC every 2 ms): the emulated drives and
//! IMU with the full plant behind them ([`SimulatedRobot`]), canio's core on an in-memory bus,
//! the estimator, the MPC node (every Ts) and the inner loops; the motion profile of the
//! scenario plays the "follow the human" layer. Only the processes' shells (IPC, sockets,
//! clocks) are left out, so a difference between this and the live stack on vcan is the
//! shells' (latency, scheduling), not the control's. Same configuration (same sensor-noise
//! seed) → the same output, bit for bit.

use porter_canbus::Rx;
use porter_canio::{CanioCore, TxOutcome};
use porter_config::Config;
use porter_control::Controller;
use porter_estimator::Estimator;
use porter_mpc::node::ReferenceGenerator;
use porter_topics::{
    ActuatorCommand, Cia402State, DriveStatus, MasterPhase, MotionCommand, MpcReference, NodeRole,
    StateEstimate,
};

use crate::bus_sim::SimulatedRobot;
use crate::paper::{SampleDiag, Scenario, Trajectory};
use crate::scenario::{MotionProfile, Observation, tip_over, trajectory};

/// The simulated clock starts here (CLOCK_MONOTONIC never starts at 0).
const T0_NS: u64 = 1_000_000_000_000;
const MS: u64 = 1_000_000;
/// The stack must be ready (drives enabled, estimate valid) this long after power-on.
const READY_TIMEOUT_NS: u64 = 10_000 * MS;
/// The motion command's rate, as the registry's MOTION_COMMAND nominal rate.
const MOTION_PERIOD_NS: u64 = 50 * MS;

#[derive(Debug, thiserror::Error)]
pub enum FullError {
    #[error("{0}")]
    Scenario(String),
    #[error("the [can] section: {0}")]
    Can(#[from] porter_canio::CoreError),
    #[error("the simulated robot: {0}")]
    Robot(#[from] porter_canopen::config::FromConfigError),
    #[error("the MPC node: {0}")]
    Mpc(String),
    #[error(
        "the stack was not ready {timeout_s} s after power-on (drives enabled and the estimate \
         valid): phase {phase}, drives {drives}, estimate valid {valid}, validity 0x{validity:02x}"
    )]
    NotReady {
        timeout_s: f64,
        phase: &'static str,
        drives: String,
        valid: bool,
        validity: u32,
    },
}

/// One whole-robot run.
#[derive(Debug, Clone)]
pub struct FullRun {
    /// The figures' trajectory (the turn, t = 0 at the ω_refc step).
    pub trajectory: Trajectory,
    /// Every control period from ready to the end (t < 0 during the approach).
    pub observations: Vec<Observation>,
    /// Power-on to ready [s].
    pub ready_after_s: f64,
    /// (t, cause) of a tip-over, if any.
    pub tipped: Option<(f64, &'static str)>,
    /// Reference sources control used, with the time it switched to each [s since the turn].
    pub sources: Vec<(f64, &'static str)>,
}

/// True when every drive is in Operation enabled under an operational master, and the
/// estimate is valid: the motion source may start (in-process and live alike).
pub fn stack_ready(status: &DriveStatus, estimate: &StateEstimate) -> bool {
    status.phase() == Some(MasterPhase::Operational)
        && [NodeRole::WheelLeft, NodeRole::WheelRight, NodeRole::Posture]
            .iter()
            .all(|&r| status.node(r).cia402() == Some(Cia402State::OperationEnabled))
        && estimate.header.is_valid()
}

pub fn drives_text(status: &DriveStatus) -> String {
    [NodeRole::WheelLeft, NodeRole::WheelRight, NodeRole::Posture]
        .iter()
        .map(|&r| {
            format!(
                "{}={}",
                r.name(),
                status.node(r).cia402().map_or("?", |s| s.name())
            )
        })
        .collect::<Vec<_>>()
        .join(" ")
}

struct Stack {
    robot: SimulatedRobot,
    canio: CanioCore,
    estimator: Estimator,
    control: Controller,
    mpc: ReferenceGenerator,
    status: DriveStatus,
    estimate: StateEstimate,
    reference: MpcReference,
    command: ActuatorCommand,
    frames: Vec<porter_canopen::CanFrame>,
    frame_seq: u64,
    armed: bool,
}

impl Stack {
    /// One sensor frame through estimator → (mpc, control) → canio, as the live processes.
    /// Stamps and sequence numbers as the publishers would set them.
    fn on_sensor_frame(&mut self, now: u64, frame: &porter_topics::SensorFrame) {
        let mut frame = *frame;
        self.frame_seq += 1;
        frame.header.stamp_ns = now;
        frame.header.seq = self.frame_seq;
        let mut e = self.estimator.update(&frame);
        e.header.stamp_ns = now;
        e.header.seq = self.frame_seq;
        self.mpc.on_estimate(&e);
        let mut c = self.control.on_estimate(now, &e);
        c.header.stamp_ns = now;
        c.header.seq = self.frame_seq;
        // Control stays silent until its first enabled command (see porter-control's shell):
        // a disabled command at start-up would latch canio's quick stop.
        self.armed |= c.is_enabled();
        if self.armed {
            self.canio.on_command(now, &c);
        }
        self.estimate = e;
        self.command = c;
    }

    /// Frames from the robot to canio (and canio's sensor frames onward).
    fn robot_to_canio(&mut self, now: u64, out: &porter_canopen::TxBuf) {
        for f in out.iter() {
            if let Ok(Some(frame)) = self.canio.on_rx(now, &Rx::Frame(*f)) {
                self.on_sensor_frame(now, &frame);
            }
        }
    }

    /// One 1 ms step of the simulated clock.
    fn step(&mut self, now: u64) {
        if now >= self.canio.next_deadline_ns() {
            let tick = self.canio.on_tick(now);
            if let Some(partial) = tick.partial {
                self.on_sensor_frame(now, &partial);
            }
            if tick.status_due {
                self.status = self.canio.drive_status(now);
            }
            self.frames.clear();
            self.frames.extend_from_slice(self.canio.pending_tx());
            self.canio.flush(now, |_| TxOutcome::Sent);
            for i in 0..self.frames.len() {
                let f = self.frames[i];
                let mut out = porter_canopen::TxBuf::new();
                let _ = self.robot.on_frame(now, &f, &mut out);
                self.robot_to_canio(now, &out);
            }
        }
        let mut out = porter_canopen::TxBuf::new();
        self.robot.tick(now, &mut out);
        self.robot_to_canio(now, &out);
    }
}

/// Runs `scenario` on the whole robot.
pub fn run(cfg: &Config, scenario: Scenario) -> Result<FullRun, FullError> {
    let profile = MotionProfile::new(cfg, scenario).map_err(FullError::Scenario)?;
    let mut st = Stack {
        robot: SimulatedRobot::from_config(cfg, Vec::new())?,
        canio: CanioCore::from_config(cfg, false)?,
        estimator: Estimator::new(cfg),
        control: Controller::new(cfg),
        mpc: ReferenceGenerator::new(cfg, profile.generator())
            .map_err(|e| FullError::Mpc(e.to_string()))?,
        status: DriveStatus::default(),
        estimate: StateEstimate::default(),
        reference: MpcReference::default(),
        command: ActuatorCommand::default(),
        frames: Vec::with_capacity(64),
        frame_seq: 0,
        armed: false,
    };
    let mut out = porter_canopen::TxBuf::new();
    st.robot.power_on(T0_NS, &mut out);
    st.robot_to_canio(T0_NS, &out);

    let mut now = T0_NS;
    let ready_ns = loop {
        now += MS;
        st.step(now);
        if stack_ready(&st.status, &st.estimate) {
            break now;
        }
        if now - T0_NS > READY_TIMEOUT_NS {
            return Err(FullError::NotReady {
                timeout_s: READY_TIMEOUT_NS as f64 * 1e-9,
                phase: st.status.phase().map_or("?", |p| p.name()),
                drives: drives_text(&st.status),
                valid: st.estimate.header.is_valid(),
                validity: st.estimate.validity,
            });
        }
    };

    let ts_ns = (cfg.mpc.ts * 1e9).round() as u64;
    let turn_ns = ready_ns + (profile.turn_start() * 1e9).round() as u64;
    let end_ns = ready_ns + (profile.end() * 1e9).round() as u64;
    let t_of = |ns: u64| (ns as f64 - turn_ns as f64) * 1e-9;
    let mut next_mpc = ready_ns;
    let mut next_motion = ready_ns;
    let mut motion_seq = 0u64;
    let mut mpc_seq = 0u64;
    let mut omega_refc = 0.0;
    let mut last_frame_seq = st.estimate.sensor_seq;
    let mut observations = Vec::new();
    let mut diag = Vec::new();
    let mut sources: Vec<(f64, &'static str)> = Vec::new();

    while now < end_ns {
        now += MS;
        let (v_ref, w) = profile.command((now - ready_ns) as f64 * 1e-9);
        // At the motion rate, and at once when ω_refc steps (the upper layer's new request).
        if now >= next_motion || w != omega_refc {
            omega_refc = w;
            let mut m = MotionCommand {
                v_ref,
                omega_refc: w,
                ..Default::default()
            };
            m.header.stamp_ns = now;
            m.header.seq = motion_seq;
            m.header.set_valid(true);
            motion_seq += 1;
            st.mpc.on_motion(now, &m);
            st.control.on_motion(now, &m);
            next_motion = now + MOTION_PERIOD_NS;
        }
        if now >= next_mpc {
            let mut r = st.mpc.step(now);
            r.header.stamp_ns = now;
            r.header.seq = mpc_seq;
            mpc_seq += 1;
            st.control.on_reference(now, &r);
            if now >= turn_ns {
                diag.push(SampleDiag {
                    status: r.status().map_or("?", |s| s.name()),
                    iterations: r.iterations,
                    fallback: r.fallback_used(),
                });
            }
            st.reference = r;
            next_mpc += ts_ns;
        }
        st.step(now);
        let source = st.control.source().name();
        if sources.last().is_none_or(|(_, s)| *s != source) {
            sources.push((t_of(now), source));
        }
        if st.estimate.sensor_seq != last_frame_seq {
            last_frame_seq = st.estimate.sensor_seq;
            observations.push(Observation {
                t: t_of(now),
                omega_refc,
                omega_ref: st.reference.omega_ref,
                theta_ref: st.reference.theta_ref,
                truth: st.robot.truth(),
            });
        }
    }
    let tr = trajectory(cfg, scenario, &observations, diag);
    Ok(FullRun {
        trajectory: tr,
        tipped: tip_over(&observations),
        observations,
        ready_after_s: (ready_ns - T0_NS) as f64 * 1e-9,
        sources,
    })
}
