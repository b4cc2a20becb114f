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
//!
//! [`run_degraded`]: the safety policy's DEGRADED level on the same robot — the MPC node dies
//! at the turn start (its references stop; control holds the last one for
//! `control.reference_stale_samples` × Ts, then falls back to the conventional (5) with the
//! rate-limited ω_ref of [`porter_control::FallbackLimits`]) under fig7's motion command.

use porter_canbus::Rx;
use porter_canio::{CanioCore, TxOutcome};
use porter_config::Config;
use porter_control::{Controller, ReferenceSource};
use porter_estimator::Estimator;
use porter_mpc::node::ReferenceGenerator;
use porter_topics::{
    ActuatorCommand, Cia402State, DriveStatus, MasterPhase, MotionCommand, MpcReference, NodeRole,
    StateEstimate,
};

use crate::bus_sim::SimulatedRobot;
use crate::paper::{SampleDiag, Scenario, Trajectory};
use crate::scenario::{MotionProfile, Observation, PayloadObservation, tip_over, trajectory};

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
    /// What control did, one entry per observation (same index).
    pub control: Vec<ControlSample>,
    /// What crossed the processes' boundaries in [`Options::tap`]'s window (else empty).
    pub tap: Vec<TapEvent>,
    /// The bag's estimate and plan, one entry per observation (same index).
    pub payload: Vec<PayloadObservation>,
    /// The upper body the MPC's model carried at each of `trajectory.mpc_inputs` (the bag it
    /// planned with), so a replay of the inputs builds the same QPs.
    pub mpc_robots: Vec<porter_config::Robot>,
}

/// One message between the processes, or one frame on the bus, as a candump and
/// porter-record would see them live: the benchmarks' fixed inputs (`tests/perf`).
/// Topic stamps are the simulated `CLOCK_MONOTONIC` [ns].
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum TapEvent {
    /// A frame on the bus at `t_ns`; `from_master`: canio sent it (else a drive or the IMU).
    Frame {
        t_ns: u64,
        from_master: bool,
        id: u16,
        data: Vec<u8>,
    },
    SensorFrame(porter_topics::SensorFrame),
    StateEstimate(StateEstimate),
    ActuatorCommand(ActuatorCommand),
    MpcReference(MpcReference),
    MotionCommand(MotionCommand),
    DriveStatus(DriveStatus),
}

/// Control's side of one observation: the source and the references it used, and the posture
/// torque it asked for before its clamp to `control.posture_torque_limit`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ControlSample {
    pub source: ReferenceSource,
    pub omega_ref: f64,
    pub theta_ref: f64,
    /// τ_ff + τ_fb of the roll 2-DOF loop [N·m], unclamped.
    pub posture_demand: f64,
    /// Its feed-forward, the inverse of (27) at θ̈_d [N·m].
    pub tau_ff: f64,
    /// Its PD on θ − θ_d, θ̇ − θ̇_d [N·m].
    pub tau_fb: f64,
    /// θ_d of control's internal reference model (6) [rad].
    pub theta_d: f64,
    /// The ω its feed-forward took, previewed to where the torque acts [rad/s].
    pub omega_ff: f64,
    /// θ [rad], θ̇ [rad/s] its roll PD took (the roll observer's).
    pub theta_fb: f64,
    pub theta_dot_fb: f64,
}

/// What differs from the scenario's normal run.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Options {
    /// The MPC node dies at this time [s since the turn start]: from then on it gets nothing
    /// and publishes nothing (None: it runs throughout).
    pub mpc_dies_at: Option<f64>,
    /// Record every message and bus frame in [start, end) [s since the turn start] in
    /// [`FullRun::tap`].
    pub tap: Option<(f64, f64)>,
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
    frames: Vec<porter_canopen::CanFrame>,
    frame_seq: u64,
    status_seq: u64,
    mpc_alive: bool,
    /// Inside the tap's window.
    tapping: bool,
    tap: Vec<TapEvent>,
}

impl Stack {
    fn new(cfg: &Config, profile: &MotionProfile) -> Result<Stack, FullError> {
        Ok(Stack {
            robot: SimulatedRobot::from_config(cfg, Vec::new())?,
            canio: CanioCore::from_config(cfg, false)?,
            estimator: Estimator::new(cfg),
            control: Controller::new(cfg),
            mpc: ReferenceGenerator::new(cfg, profile.generator())
                .map_err(|e| FullError::Mpc(e.to_string()))?,
            status: DriveStatus::default(),
            estimate: StateEstimate::default(),
            reference: MpcReference::default(),
            frames: Vec::with_capacity(64),
            frame_seq: 0,
            status_seq: 0,
            mpc_alive: true,
            tapping: false,
            tap: Vec::new(),
        })
    }

    /// Power-on until the stack is ready ([`stack_ready`]); returns that time [ns].
    fn bring_up(&mut self) -> Result<u64, FullError> {
        let mut out = porter_canopen::TxBuf::new();
        self.robot.power_on(T0_NS, &mut out);
        self.robot_to_canio(T0_NS, &out);
        let mut now = T0_NS;
        loop {
            now += MS;
            self.step(now);
            if stack_ready(&self.status, &self.estimate) {
                return Ok(now);
            }
            if now - T0_NS > READY_TIMEOUT_NS {
                return Err(FullError::NotReady {
                    timeout_s: READY_TIMEOUT_NS as f64 * 1e-9,
                    phase: self.status.phase().map_or("?", |p| p.name()),
                    drives: drives_text(&self.status),
                    valid: self.estimate.header.is_valid(),
                    validity: self.estimate.validity,
                });
            }
        }
    }

    fn record(&mut self, event: impl FnOnce() -> TapEvent) {
        if self.tapping {
            self.tap.push(event());
        }
    }

    fn record_frame(&mut self, now: u64, from_master: bool, f: &porter_canopen::CanFrame) {
        self.record(|| TapEvent::Frame {
            t_ns: now,
            from_master,
            id: f.id(),
            data: f.data().to_vec(),
        });
    }

    /// One sensor frame through estimator → (mpc, control) → canio, as the live processes.
    /// Stamps and sequence numbers as the publishers would set them.
    fn on_sensor_frame(&mut self, now: u64, frame: &porter_topics::SensorFrame) {
        let mut frame = *frame;
        self.frame_seq += 1;
        frame.header.stamp_ns = now;
        frame.header.seq = self.frame_seq;
        self.record(|| TapEvent::SensorFrame(frame));
        let mut e = self.estimator.update(&frame);
        e.header.stamp_ns = now;
        e.header.seq = self.frame_seq;
        self.record(|| TapEvent::StateEstimate(e));
        if self.mpc_alive {
            self.mpc.on_estimate(&e);
        }
        // Silent until its first enabled command, as the process (Controller::step).
        if let Some(mut c) = self.control.step(now, &e) {
            c.header.stamp_ns = now;
            c.header.seq = self.frame_seq;
            self.record(|| TapEvent::ActuatorCommand(c));
            self.canio.on_command(now, &c);
        }
        self.estimate = e;
        // The cores' transitions, logged as their processes log them.
        while let Some(ev) = self.estimator.pop_event() {
            porter_estimator::log_event(&ev);
        }
        while let Some(ev) = self.control.pop_event() {
            porter_control::log_event(&ev);
        }
    }

    /// Frames from the robot to canio (and canio's sensor frames onward).
    fn robot_to_canio(&mut self, now: u64, out: &porter_canopen::TxBuf) {
        for f in out.iter() {
            self.record_frame(now, false, f);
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
                // Stamped and numbered as canio's publisher would.
                self.status_seq += 1;
                self.status.header.stamp_ns = now;
                self.status.header.seq = self.status_seq;
                let s = self.status;
                self.record(|| TapEvent::DriveStatus(s));
            }
            self.frames.clear();
            self.frames.extend_from_slice(self.canio.pending_tx());
            self.canio.flush(now, |_| TxOutcome::Sent);
            for i in 0..self.frames.len() {
                let f = self.frames[i];
                self.record_frame(now, true, &f);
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

/// canio's core after the whole robot's power-on, the drives enabled and the estimate valid
/// (where every scenario starts), and that time [ns]: what a benchmark of canio's cycle
/// starts from.
pub fn ready_canio(cfg: &Config) -> Result<(CanioCore, u64), FullError> {
    let profile = MotionProfile::new(cfg, Scenario::Fig7).map_err(FullError::Scenario)?;
    let mut st = Stack::new(cfg, &profile)?;
    let ready_ns = st.bring_up()?;
    Ok((st.canio, ready_ns))
}

/// Runs `scenario` on the whole robot.
pub fn run(cfg: &Config, scenario: Scenario) -> Result<FullRun, FullError> {
    run_with(cfg, scenario, &Options::default())
}

/// Runs `scenario` on the whole robot, with `opts`' differences.
pub fn run_with(cfg: &Config, scenario: Scenario, opts: &Options) -> Result<FullRun, FullError> {
    let profile = MotionProfile::new(cfg, scenario).map_err(FullError::Scenario)?;
    let mut st = Stack::new(cfg, &profile)?;
    let ready_ns = st.bring_up()?;
    let mut now = ready_ns;

    let ts_ns = (cfg.mpc.ts() * 1e9).round() as u64;
    let turn_ns = ready_ns + (profile.turn_start() * 1e9).round() as u64;
    let end_ns = ready_ns + (profile.end() * 1e9).round() as u64;
    let tap_ns = opts.tap.map(|(a, b)| {
        let at = |t: f64| (turn_ns as f64 + t * 1e9).round().max(ready_ns as f64) as u64;
        (at(a), at(b))
    });
    let death_ns = opts
        .mpc_dies_at
        .map(|t| (turn_ns as f64 + t * 1e9).round().max(ready_ns as f64) as u64);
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
    let mut control = Vec::new();
    let mut mpc_inputs = Vec::new();
    let mut step_us = Vec::new();
    let mut payload = Vec::new();
    let mut mpc_robots = Vec::new();
    let bag_ns = profile
        .bag
        .map(|(at, m)| (ready_ns + (at * 1e9).round() as u64, m));
    let mut bag_in = false;

    while now < end_ns {
        now += MS;
        st.tapping = tap_ns.is_some_and(|(a, b)| now >= a && now < b);
        if let Some((at, m)) = bag_ns
            && !bag_in
            && now >= at
        {
            // Put in the basket (at the basket's height).
            st.robot.plant_mut().set_payload(
                m,
                cfg.plant.payload.height,
                cfg.plant.payload.lateral_offset,
            );
            bag_in = true;
        }
        if death_ns.is_some_and(|d| now >= d) {
            st.mpc_alive = false;
        }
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
            st.record(|| TapEvent::MotionCommand(m));
            if st.mpc_alive {
                st.mpc.on_motion(now, &m);
            }
            st.control.on_motion(now, &m);
            next_motion = now + MOTION_PERIOD_NS;
        }
        if st.mpc_alive && now >= next_mpc {
            let t0 = std::time::Instant::now();
            let mut r = st.mpc.step(now);
            step_us.push(t0.elapsed().as_secs_f64() * 1e6);
            if let Some(ev) = st.mpc.pop_event() {
                porter_mpc::node::log_event(&ev);
            }
            if let Some(i) = st.mpc.last_input() {
                mpc_inputs.push(*i);
                if let Some(m) = st.mpc.mpc() {
                    mpc_robots.push(m.params().robot);
                }
            }
            r.header.stamp_ns = now;
            r.header.seq = mpc_seq;
            mpc_seq += 1;
            st.record(|| TapEvent::MpcReference(r));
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
            let t = st.control.terms();
            // The MPC's latest reference; once it is dead, the references control uses.
            let (omega_ref, theta_ref) = if st.mpc_alive {
                (st.reference.omega_ref, st.reference.theta_ref)
            } else {
                (t.omega_ref, t.theta_ref)
            };
            observations.push(Observation {
                t: t_of(now),
                omega_refc,
                omega_ref,
                theta_ref,
                truth: st.robot.truth(),
                bag: st.robot.plant().payload.0,
            });
            payload.push(PayloadObservation {
                t: t_of(now),
                bag: st.robot.plant().payload.0,
                estimate: st.estimate.payload_mass,
                std: st.estimate.payload_std,
                confident: st.estimate.has(porter_topics::estimate_valid::PAYLOAD_MASS),
                status: st.estimate.payload_status().map_or("?", |s| s.name()),
                fault: st.estimate.payload_status().is_some_and(|s| s.is_fault()),
                planned: st.reference.planned_payload_mass,
                plan: st.reference.payload_plan().map_or("?", |p| p.name()),
                excitation: st.reference.excitation != 0,
                moment: st.estimate.payload_moment,
                moment_std: st.estimate.payload_moment_std,
                planned_moment: st.reference.planned_payload_moment,
            });
            control.push(ControlSample {
                source: st.control.source(),
                omega_ref: t.omega_ref,
                theta_ref: t.theta_ref,
                posture_demand: t.tau_ff + t.tau_fb,
                tau_ff: t.tau_ff,
                tau_fb: t.tau_fb,
                theta_d: t.theta_d,
                omega_ff: t.omega_ff,
                theta_fb: t.theta_fb,
                theta_dot_fb: t.theta_dot_fb,
            });
        }
    }
    let mut tr = trajectory(cfg, scenario, &observations, diag);
    tr.mpc_inputs = mpc_inputs;
    tr.step_us = step_us;
    Ok(FullRun {
        trajectory: tr,
        tipped: tip_over(&observations),
        observations,
        ready_after_s: (ready_ns - T0_NS) as f64 * 1e-9,
        sources,
        control,
        tap: st.tap,
        payload,
        mpc_robots,
    })
}

/// The DEGRADED run: fig7's motion command, the MPC node dead from the turn start.
pub const DEGRADED_NAME: &str = "degraded";
pub const DEGRADED_TITLE: &str =
    "DEGRADED: the MPC dies at t = 0; conventional (5), rate-limited ω_ref (fig7's command)";

/// What [`run_degraded`] measured. Times in seconds since the turn start (the ω_refc step).
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct DegradedReport {
    pub mpc_dies_at: f64,
    pub v_ref: f64,
    pub omega_refc: f64,
    /// The fallback's largest |ω_ref| at v_ref and its rate limit α [rad/s, rad/s²].
    pub fallback_omega_max: f64,
    pub fallback_omega_rate: f64,
    /// What control's ω_ref heads for: min(ω_refc, fallback_omega_max).
    pub omega_target: f64,
    /// When control first used the conventional (5) after the MPC died.
    pub conventional_from: Option<f64>,
    /// Conventional from `conventional_from` to the end of the run, without a break.
    pub conventional_to_end: bool,
    /// Control's sources in the turn (t ≥ 0), with the time it switched to each.
    pub sources_in_turn: Vec<(f64, &'static str)>,
    /// Peak |q_y| by (3) of the plant's truth, over the whole run (ready to end) and the turn [m].
    pub peak_q_y: f64,
    pub peak_q_y_turn: f64,
    /// Peak |τ| the posture drive applied, whole run and turn [N·m].
    pub peak_tau: f64,
    pub peak_tau_turn: f64,
    /// Peak |τ| control asked for before its clamp (posture_torque_limit), whole run [N·m].
    pub peak_tau_demand: f64,
    /// First time the true ω ≥ 50 % / 90 % of ω_refc (every control period) [s].
    pub t50: Option<f64>,
    pub t90: Option<f64>,
    /// First time the true ω ≥ 90 % of `omega_target`.
    pub t90_target: Option<f64>,
    /// At the end of the run: true ω, θ and control's θ_ref.
    pub omega_end: f64,
    pub theta_end: f64,
    pub theta_ref_end: f64,
    /// Peak |pitch| of the truth, whole run [rad].
    pub peak_pitch: f64,
    pub tipped: Option<(f64, &'static str)>,
    pub ready_after_s: f64,
}

/// The DEGRADED run and what it measured.
#[derive(Debug, Clone)]
pub struct DegradedRun {
    pub run: FullRun,
    pub report: DegradedReport,
}

/// Fig7's motion command on the whole robot with the MPC node dying at the turn start.
pub fn run_degraded(cfg: &Config) -> Result<DegradedRun, FullError> {
    run_degraded_at(cfg, 0.0)
}

/// [`run_degraded`] with the MPC dying `mpc_dies_at` seconds after the turn start (later: the
/// robot already leans as the MPC planned when control falls back).
pub fn run_degraded_at(cfg: &Config, mpc_dies_at: f64) -> Result<DegradedRun, FullError> {
    let run = run_with(
        cfg,
        Scenario::Fig7,
        &Options {
            mpc_dies_at: Some(mpc_dies_at),
            ..Options::default()
        },
    )?;
    let v_ref = cfg.scenario.v_ref;
    let omega_refc = cfg.scenario.omega_refc_fig7;
    let mut control = Controller::new(cfg);
    let fallback = control.fallback();
    let fallback_omega_max = fallback.omega_max(v_ref);
    let fallback_omega_rate = fallback.omega_rate(v_ref);
    let omega_target = omega_refc.min(fallback_omega_max);

    let obs = &run.observations;
    let in_turn = |i: &usize| obs[*i].t >= 0.0;
    let peak = |f: &dyn Fn(usize) -> f64, turn_only: bool| {
        (0..obs.len())
            .filter(|i| !turn_only || in_turn(i))
            .map(|i| f(i).abs())
            .fold(0.0, f64::max)
    };
    let after_death: Vec<usize> = (0..obs.len())
        .filter(|&i| obs[i].t >= mpc_dies_at)
        .collect();
    let first_conv = after_death
        .iter()
        .copied()
        .find(|&i| run.control[i].source == ReferenceSource::Conventional);
    let conventional_to_end = first_conv.is_some_and(|k| {
        run.control[k..]
            .iter()
            .all(|c| c.source == ReferenceSource::Conventional)
    });
    let mut sources_in_turn: Vec<(f64, &'static str)> = Vec::new();
    for i in (0..obs.len()).filter(in_turn) {
        let name = run.control[i].source.name();
        if sources_in_turn.last().is_none_or(|(_, s)| *s != name) {
            sources_in_turn.push((obs[i].t, name));
        }
    }
    let reach = |w: f64| {
        obs.iter()
            .find(|o| o.t >= 0.0 && o.truth.omega >= w)
            .map(|o| o.t)
    };
    let last = obs.last();
    let report = DegradedReport {
        mpc_dies_at,
        v_ref,
        omega_refc,
        fallback_omega_max,
        fallback_omega_rate,
        omega_target,
        conventional_from: first_conv.map(|i| obs[i].t),
        conventional_to_end,
        sources_in_turn,
        peak_q_y: peak(&|i| obs[i].truth.q_y, false),
        peak_q_y_turn: peak(&|i| obs[i].truth.q_y, true),
        peak_tau: peak(&|i| obs[i].truth.tau, false),
        peak_tau_turn: peak(&|i| obs[i].truth.tau, true),
        peak_tau_demand: peak(&|i| run.control[i].posture_demand, false),
        t50: reach(0.5 * omega_refc),
        t90: reach(0.9 * omega_refc),
        t90_target: reach(0.9 * omega_target),
        omega_end: last.map_or(0.0, |o| o.truth.omega),
        theta_end: last.map_or(0.0, |o| o.truth.theta),
        theta_ref_end: run.control.last().map_or(0.0, |c| c.theta_ref),
        peak_pitch: peak(&|i| obs[i].truth.pitch, false),
        tipped: run.tipped,
        ready_after_s: run.ready_after_s,
    };
    Ok(DegradedRun { run, report })
}

fn opt_s(t: Option<f64>) -> String {
    t.map_or_else(|| "never".to_owned(), |t| format!("{t:.3} s"))
}

impl DegradedReport {
    /// The printed block (like the figures' tables).
    pub fn table(&self, cfg: &Config) -> String {
        let b = &cfg.mpc.bounds;
        let held = |x: f64, bound: f64| if x <= bound { "held" } else { "EXCEEDED" };
        let q_bound = b.q_y_max.min(-b.q_y_min);
        let t_bound = b.tau_max.min(-b.tau_min);
        let sources: Vec<String> = self
            .sources_in_turn
            .iter()
            .map(|(t, s)| format!("{s} from {t:+.3} s"))
            .collect();
        let mut o = String::new();
        o += &format!(
            "== {DEGRADED_NAME} (MPC dies at t = {:+.2} s; v_ref = {} m/s, ω_refc = {} rad/s) ==\n",
            self.mpc_dies_at, self.v_ref, self.omega_refc
        );
        o += &format!(
            "  fallback: |ω_ref| ≤ {:.3} rad/s, α = {:.3} rad/s² at v_ref\n",
            self.fallback_omega_max, self.fallback_omega_rate
        );
        o += &format!(
            "  control's source in the turn: {}; conventional to the end: {}\n",
            sources.join(", "),
            if self.conventional_to_end {
                "yes"
            } else {
                "NO"
            }
        );
        o += &format!(
            "  t50 {}   t90 {}   ω(end) {:.3} rad/s   θ(end) {:.4} rad (θ_ref {:.4})\n",
            opt_s(self.t50),
            opt_s(self.t90),
            self.omega_end,
            self.theta_end,
            self.theta_ref_end
        );
        o += &format!(
            "  peak |q_y| true (3)      {:.4} m {} (turn {:.4})   bound {q_bound}\n",
            self.peak_q_y,
            held(self.peak_q_y, q_bound),
            self.peak_q_y_turn
        );
        o += &format!(
            "  peak |τ| applied         {:.2} N·m {} (turn {:.2})   bound {t_bound}\n",
            self.peak_tau,
            held(self.peak_tau, t_bound),
            self.peak_tau_turn
        );
        o += &format!(
            "  peak |τ| asked (unclamped) {:.2} N·m {}\n",
            self.peak_tau_demand,
            held(self.peak_tau_demand, t_bound)
        );
        o += &format!(
            "  peak |pitch| {:.4} rad; {}\n",
            self.peak_pitch,
            match self.tipped {
                Some((t, cause)) => format!("TIPPED OVER at {t:+.2} s ({cause})"),
                None => "no tip-over".to_owned(),
            }
        );
        o
    }
}
