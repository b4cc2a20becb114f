//! `porter-sim scenario`: a scenario run live, through the real processes. This process plays
//! the "follow the human" layer (it publishes `porter/motion_command` as `process::MOTION`)
//! and records every topic of the run.
//!
//! It waits until the stack is ready (every drive in Operation enabled, the estimate valid:
//! [`porter_simrobot::full::stack_ready`]), then plays the scenario's [`MotionProfile`], and writes:
//! - `<name>_topics.jsonl`: every sample of every registry topic, one JSON object per line
//!   (`{"topic", "rx_ns", "sample"}`), in the order received;
//! - `<name>_samples.csv`, `<name>_fine.csv`, `<name>.png`: the paper's columns and plot, from
//!   the plant's truth (`porter/sim/truth`) and the references in force (as `porter-sim paper`);
//! - `<name>_whole.csv`: the whole run from ready on (approach included), truth and references.
//!
//! Sleeps in a WaitSet (a 5 ms interval drains every subscriber; the streams buffer 256 ms, so a
//! stalled recorder loses nothing — and what a subscriber did miss is counted and reported).

use std::collections::VecDeque;
use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::time::Duration;

use anyhow::{Context, bail};
use porter_config::Config;
use porter_topics::{
    ACTUATOR_COMMAND, CallbackProgression, DRIVE_STATUS, DriveStatus, Exit, IpcConfig, IpcNode,
    MOTION_COMMAND, MPC_REFERENCE, MotionCommand, MpcReference, PlantTruth, SAFETY_STATE,
    SIM_PAYLOAD, SIM_TRUTH, STATE_ESTIMATE, SafetyLevel, SimPayload, StateEstimate, monotonic_ns,
    process, run as run_waitset, waitset,
};

use porter_simrobot::paper::{SampleDiag, Trajectory};
use porter_simrobot::scenario::{LiveScenario, MotionProfile, Observation, tip_over, trajectory};

/// How `porter-sim scenario` runs.
#[derive(Debug, Clone)]
pub struct LiveOptions {
    pub scenario: LiveScenario,
    pub out: PathBuf,
    /// How long to wait for the stack to become ready.
    pub ready_timeout: Duration,
}

/// What a live run gave.
#[derive(Debug, Clone)]
pub struct LiveRun {
    /// The figures' trajectory (None for `stand`).
    pub trajectory: Option<Trajectory>,
    pub observations: Vec<Observation>,
    /// Scenario start (the first motion command) to ready [s].
    pub ready_after_s: f64,
    pub tipped: Option<(f64, &'static str)>,
    /// Samples recorded per topic, and samples a subscriber missed (overflow), per topic.
    pub recorded: Vec<(&'static str, u64, u64)>,
    /// Generator codes seen on porter/mpc_reference during the turn.
    pub generators: Vec<&'static str>,
    /// Terminated by a signal before the end.
    pub interrupted: bool,
    /// The longest gap between two actuator commands (their stamps) in the first second of
    /// the turn [ms]: far beyond a control period, the machine stalled the stack during the
    /// transient (an emulated guest does; a real-time robot PC must not).
    pub max_command_gap_in_turn_ms: f64,
    /// Safety states other than OK the watchdog published during the turn (its stamps from
    /// the turn's start to its end), one entry per level and reason: why control may have left
    /// the MPC's reference (DEGRADED means the conventional fallback).
    pub safety_in_turn: Vec<SafetyEpisode>,
    /// The mean and the longest interval between MPC references (their stamps) in the first
    /// second of the turn [ms]: above Ts the MPC did not keep its period (its steps took longer
    /// than Ts), and the plan, made in steps of Ts, stretched out in time.
    pub mpc_period_in_turn_ms: (f64, f64),
    /// The MPC's step time over the turn (its references' `step_time_ns`).
    pub mpc_step_in_turn: StepTimes,
    /// What the robot knew of its bag when ω_refc stepped (None: the turn never started).
    pub payload_at_turn: Option<PayloadAtTurn>,
}

/// The bag as the estimator and the MPC saw it at the turn's start (docs/payload.md).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct PayloadAtTurn {
    /// In the plant's basket (`plant.payload.mass`) [kg].
    pub bag: f64,
    /// The estimator's `payload_mass`, `payload_std` [kg], and whether it was confident.
    pub estimate: f64,
    pub std: f64,
    pub confident: bool,
    /// The reference in force: which design the MPC planned with, and the mass [kg].
    pub plan: &'static str,
    pub planned: f64,
}

/// A stretch of safety states of one level and reason during the turn.
#[derive(Debug, Clone, serde::Serialize)]
pub struct SafetyEpisode {
    pub level: &'static str,
    pub reason: String,
    /// The first and the last such state's stamp, from the turn's start [s].
    pub first_t: f64,
    pub last_t: f64,
    pub samples: u64,
}

const WAKE: Duration = Duration::from_millis(5);
const MOTION_PERIOD_NS: u64 = 50_000_000;
/// Record a little past the end, so the last truth samples are in.
const TAIL_NS: u64 = 100_000_000;

enum Phase {
    WaitingReady,
    Running { ready_ns: u64, turn_ns: u64 },
    Done,
}

/// Runs the scenario against whatever stack runs under `ipc`.
pub fn run(cfg: &Config, ipc: &IpcConfig, opt: &LiveOptions) -> anyhow::Result<LiveRun> {
    let profile = MotionProfile::live(cfg, opt.scenario).map_err(anyhow::Error::msg)?;
    let name = opt.scenario.name();
    std::fs::create_dir_all(&opt.out).with_context(|| format!("creating {}", opt.out.display()))?;
    let node = IpcNode::open(process::MOTION, ipc)?;
    let motion = node.publisher(MOTION_COMMAND)?;
    // The bag of a baggage scenario, put in once, `profile.bag.0` after ready.
    let bag_publisher = match profile.bag {
        Some(_) => Some(node.publisher(SIM_PAYLOAD)?),
        None => None,
    };
    let mut bag_sent = false;
    let status_sub = node.subscriber(DRIVE_STATUS)?;
    let estimate_sub = node.subscriber(STATE_ESTIMATE)?;
    let reference_sub = node.subscriber(MPC_REFERENCE)?;
    let truth_sub = node.subscriber(SIM_TRUTH)?;
    let command_sub = node.subscriber(ACTUATOR_COMMAND)?;
    let safety_sub = node.subscriber(SAFETY_STATE)?;
    let mut safety_in_turn: Vec<SafetyEpisode> = Vec::new();
    let mut command_stamps: Vec<u64> = Vec::new();
    let mut reference_stamps: Vec<u64> = Vec::new();
    // (stamp, step time [ns], working-set rounds) of every MPC reference.
    let mut reference_steps: Vec<(u64, u64, u8)> = Vec::new();
    let all = node.all_subscribers()?;
    let jsonl_path = opt.out.join(format!("{name}_topics.jsonl"));
    let mut jsonl = std::io::BufWriter::new(
        std::fs::File::create(&jsonl_path)
            .with_context(|| format!("creating {}", jsonl_path.display()))?,
    );
    let mut counts = vec![0u64; all.len()];

    let ws = waitset()?;
    let tick = ws
        .attach_interval(WAKE)
        .map_err(|source| porter_topics::TopicsError::Attach {
            what: "the scenario interval",
            source,
        })?;

    let started_ns = monotonic_ns();
    let mut phase = Phase::WaitingReady;
    let mut status = DriveStatus::default();
    let mut estimate = StateEstimate::default();
    let mut next_motion = started_ns;
    let mut refs: VecDeque<MpcReference> = VecDeque::new();
    let mut in_force = MpcReference::default();
    let mut truths: Vec<PlantTruth> = Vec::new();
    let mut observations = Vec::new();
    let mut diag = Vec::new();
    let mut generators: Vec<&'static str> = Vec::new();
    let mut ready_after_s = 0.0;
    let mut fault: Option<anyhow::Error> = None;
    let mut last_progress_s = -1i64;
    let mut last_w = 0.0;
    let mut turn_start_ns: Option<u64> = None;
    let mut payload_at_turn: Option<PayloadAtTurn> = None;

    let exit = run_waitset(&ws, |id| {
        if !id.has_event_from(&tick) {
            return CallbackProgression::Continue;
        }
        let now = monotonic_ns();
        let r = (|| -> anyhow::Result<bool> {
            // Every topic to the file, in the order received.
            for (i, sub) in all.iter().enumerate() {
                let topic = sub.spec().name;
                let mut io_err = None;
                sub.drain_json(&mut |_, line| {
                    counts[i] += 1;
                    if let Err(e) = writeln!(
                        jsonl,
                        "{{\"topic\":\"{topic}\",\"rx_ns\":{now},\"sample\":{line}}}"
                    ) {
                        io_err.get_or_insert(e);
                    }
                })?;
                if let Some(e) = io_err {
                    return Err(e).with_context(|| format!("writing {}", jsonl_path.display()));
                }
            }
            if let Some(s) = status_sub.latest()? {
                status = s;
            }
            if let Some(e) = estimate_sub.latest()? {
                estimate = e;
            }
            reference_sub.drain(|r| {
                reference_stamps.push(r.header.stamp_ns);
                reference_steps.push((r.header.stamp_ns, r.step_time_ns, r.rounds));
                refs.push_back(*r);
            })?;
            truth_sub.drain(|t| truths.push(*t))?;
            command_sub.drain(|c| command_stamps.push(c.header.stamp_ns))?;
            if let Phase::Running { turn_ns, .. } = phase {
                let end_ns = turn_ns + (profile.duration * 1e9) as u64;
                safety_sub.drain(|st| {
                    let stamp = st.header.stamp_ns;
                    let level = st.effective_level();
                    if stamp < turn_ns || stamp > end_ns || level == SafetyLevel::Ok {
                        return;
                    }
                    let t = (stamp - turn_ns) as f64 * 1e-9;
                    let reason = st.reason().map_or("?", |r| r.name());
                    match safety_in_turn
                        .iter_mut()
                        .find(|e| e.level == level.name() && e.reason == reason)
                    {
                        Some(e) => {
                            e.last_t = t;
                            e.samples += 1;
                        }
                        None => safety_in_turn.push(SafetyEpisode {
                            level: level.name(),
                            reason: reason.to_owned(),
                            first_t: t,
                            last_t: t,
                            samples: 1,
                        }),
                    }
                })?;
            } else {
                safety_sub.drain(|_| {})?;
            }

            match phase {
                Phase::WaitingReady => {
                    if porter_simrobot::full::stack_ready(&status, &estimate) {
                        let turn_ns = now + (profile.turn_start() * 1e9).round() as u64;
                        ready_after_s = (now - started_ns) as f64 * 1e-9;
                        tracing::info!(
                            after_s = format!("{ready_after_s:.2}"),
                            turn_in_s = profile.turn_start(),
                            "stack ready: drives enabled, estimate valid; approaching"
                        );
                        phase = Phase::Running {
                            ready_ns: now,
                            turn_ns,
                        };
                        turn_start_ns = Some(turn_ns);
                        next_motion = now;
                    } else if now - started_ns > opt.ready_timeout.as_nanos() as u64 {
                        bail!(
                            "the stack was not ready after {:.1} s: master phase {}, drives {}, \
                             estimate valid {} (validity 0x{:02x}); are porter-sim drives, \
                             porter-canio and porter-estimator running on this root?",
                            opt.ready_timeout.as_secs_f64(),
                            status.phase().map_or("?", |p| p.name()),
                            porter_simrobot::full::drives_text(&status),
                            estimate.header.is_valid(),
                            estimate.validity
                        );
                    }
                    truths.clear();
                    command_stamps.clear();
                    reference_stamps.clear();
                }
                Phase::Running { ready_ns, turn_ns } => {
                    // References and ω_refc in force at each truth sample's stamp.
                    for t in truths.drain(..) {
                        while let Some(r) = refs.front() {
                            if r.header.stamp_ns <= t.header.stamp_ns {
                                let r = refs.pop_front().unwrap();
                                if r.header.stamp_ns >= turn_ns {
                                    diag.push(SampleDiag {
                                        status: r.status().map_or("?", |s| s.name()),
                                        iterations: r.iterations,
                                        fallback: r.fallback_used(),
                                    });
                                    let g = r.generator().map_or("?", |g| g.name());
                                    if !generators.contains(&g) {
                                        generators.push(g);
                                    }
                                }
                                in_force = r;
                            } else {
                                break;
                            }
                        }
                        if t.header.stamp_ns >= ready_ns {
                            let since_ready = (t.header.stamp_ns - ready_ns) as f64 * 1e-9;
                            observations.push(Observation {
                                t: (t.header.stamp_ns as f64 - turn_ns as f64) * 1e-9,
                                // What the upper layer asks for at that instant (the figures'
                                // ω_refc), not the last command this process happened to send.
                                omega_refc: profile.command(since_ready).1,
                                omega_ref: in_force.omega_ref,
                                theta_ref: in_force.theta_ref,
                                truth: t,
                                bag: t.payload_mass,
                            });
                        }
                    }
                    let since_turn = (now as f64 - turn_ns as f64) * 1e-9;
                    if since_turn >= 0.0 && payload_at_turn.is_none() {
                        payload_at_turn = Some(PayloadAtTurn {
                            bag: observations
                                .last()
                                .map_or(cfg.plant.payload.mass, |o| o.bag),
                            estimate: estimate.payload_mass,
                            std: estimate.payload_std,
                            confident: estimate.has(porter_topics::estimate_valid::PAYLOAD_MASS),
                            plan: in_force.payload_plan().map_or("?", |p| p.name()),
                            planned: in_force.planned_payload_mass,
                        });
                    }
                    let s = since_turn.floor() as i64;
                    if s != last_progress_s {
                        last_progress_s = s;
                        let (v, w) = profile.command((now - ready_ns) as f64 * 1e-9);
                        tracing::info!(
                            t_s = s,
                            v_ref = v,
                            omega_refc = w,
                            v = estimate.v,
                            omega = estimate.omega,
                            pitch = estimate.pitch,
                            theta = estimate.theta,
                            "scenario {name}: {}",
                            if since_turn < 0.0 { "approach" } else { "turn" }
                        );
                    }
                    if now >= turn_ns + (profile.duration * 1e9) as u64 + TAIL_NS {
                        phase = Phase::Done;
                        return Ok(false);
                    }
                }
                Phase::Done => return Ok(false),
            }
            let (v_ref, w) = match phase {
                Phase::Running { ready_ns, .. } => profile.command((now - ready_ns) as f64 * 1e-9),
                _ => (0.0, 0.0),
            };
            if let (Phase::Running { ready_ns, .. }, Some((at, mass)), Some(p)) =
                (&phase, profile.bag, &bag_publisher)
                && !bag_sent
                && (now - ready_ns) as f64 * 1e-9 >= at
            {
                let mut b = SimPayload {
                    mass,
                    height: cfg.plant.payload.height,
                    lateral_offset: cfg.plant.payload.lateral_offset,
                    ..Default::default()
                };
                b.header.set_valid(true);
                p.publish_at(now, b)?;
                bag_sent = true;
                tracing::info!(
                    mass_kg = mass,
                    "scenario {name}: the bag goes into the basket"
                );
            }
            // At the motion rate, and at once when ω_refc steps.
            if now >= next_motion || w != last_w {
                last_w = w;
                let mut m = MotionCommand {
                    v_ref,
                    omega_refc: w,
                    ..Default::default()
                };
                m.header.set_valid(true);
                motion.publish_at(now, m)?;
                // On the motion rate's grid: counted from each wake-up (every WAKE), a period
                // grew by up to WAKE (measured on the rig: 18.9 of 20 Hz).
                while next_motion <= now {
                    next_motion += MOTION_PERIOD_NS;
                }
            }
            Ok(true)
        })();
        match r {
            Ok(true) => CallbackProgression::Continue,
            Ok(false) => CallbackProgression::Stop,
            Err(e) => {
                fault = Some(e);
                CallbackProgression::Stop
            }
        }
    })?;
    jsonl
        .flush()
        .with_context(|| format!("writing {}", jsonl_path.display()))?;
    if let Some(e) = fault {
        return Err(e);
    }
    let interrupted = matches!(exit, Exit::Terminated { .. }) && !matches!(phase, Phase::Done);
    let recorded = all
        .iter()
        .zip(&counts)
        .map(|(s, &n)| (s.spec().name, n, s.stats().missed))
        .collect();
    // The turn's start is known once the stack was ready.
    let max_command_gap_in_turn_ms = turn_start_ns.map_or(0.0, |turn_ns| {
        command_stamps
            .windows(2)
            .filter(|w| w[1] >= turn_ns && w[0] <= turn_ns + 1_000_000_000)
            .map(|w| w[1].saturating_sub(w[0]) as f64 * 1e-6)
            .fold(0.0, f64::max)
    });
    let mpc_period_in_turn_ms = turn_start_ns.map_or((0.0, 0.0), |turn_ns| {
        let gaps: Vec<f64> = reference_stamps
            .windows(2)
            .filter(|w| w[0] >= turn_ns && w[1] <= turn_ns + 1_000_000_000)
            .map(|w| w[1].saturating_sub(w[0]) as f64 * 1e-6)
            .collect();
        if gaps.is_empty() {
            (0.0, 0.0)
        } else {
            (
                gaps.iter().sum::<f64>() / gaps.len() as f64,
                gaps.iter().copied().fold(0.0, f64::max),
            )
        }
    });
    let mpc_step_in_turn = turn_start_ns.map_or_else(StepTimes::default, |turn_ns| {
        StepTimes::of(
            reference_steps
                .iter()
                .filter(|(t, _, _)| *t >= turn_ns)
                .map(|&(_, ns, rounds)| (ns, rounds)),
        )
    });
    let tr = opt
        .scenario
        .paper()
        .map(|sc| trajectory(cfg, sc, &observations, diag));
    write_whole(&observations, &opt.out.join(format!("{name}_whole.csv")))?;
    Ok(LiveRun {
        trajectory: tr,
        tipped: tip_over(&observations),
        observations,
        ready_after_s,
        recorded,
        generators,
        interrupted,
        max_command_gap_in_turn_ms,
        safety_in_turn,
        mpc_period_in_turn_ms,
        mpc_step_in_turn,
        payload_at_turn,
    })
}

/// The MPC's step times over the turn, from its references' `step_time_ns` [µs].
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct StepTimes {
    pub steps: usize,
    pub p50_us: f64,
    pub p99_us: f64,
    pub max_us: f64,
    /// The most working-set solves one step took.
    pub rounds_max: u8,
}

impl StepTimes {
    fn of(steps: impl Iterator<Item = (u64, u8)>) -> Self {
        let (mut t, mut rounds_max) = (Vec::new(), 0u8);
        for (ns, r) in steps {
            t.push(ns as f64 * 1e-3);
            rounds_max = rounds_max.max(r);
        }
        t.sort_by(f64::total_cmp);
        let q = |f: f64| {
            t.get(((t.len().max(1) - 1) as f64 * f).round() as usize)
                .copied()
                .unwrap_or(0.0)
        };
        StepTimes {
            steps: t.len(),
            p50_us: q(0.5),
            p99_us: q(0.99),
            max_us: t.last().copied().unwrap_or(0.0),
            rounds_max,
        }
    }
}

/// The whole run (approach and turn): truth and references, one row per truth sample.
pub fn write_whole(obs: &[Observation], path: &Path) -> anyhow::Result<()> {
    let file =
        std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?;
    let mut w = std::io::BufWriter::new(file);
    writeln!(
        w,
        "t,v,omega,omega_refc,omega_ref,pitch,pitch_rate,theta_ref,theta,theta_dot,theta_ddot,q_y_nl,tau_nl,wheel_left_torque,wheel_right_torque,tipped"
    )?;
    for o in obs {
        let t = &o.truth;
        writeln!(
            w,
            "{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{}",
            o.t,
            t.v,
            t.omega,
            o.omega_refc,
            o.omega_ref,
            t.pitch,
            t.pitch_rate,
            o.theta_ref,
            t.theta,
            t.theta_dot,
            t.theta_ddot,
            t.q_y,
            t.tau,
            t.wheel_torque[0],
            t.wheel_torque[1],
            t.tipped
        )?;
    }
    w.flush()
        .with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}
