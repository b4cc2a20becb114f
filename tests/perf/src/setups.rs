//! What each instruction-count benchmark runs: a process core brought to the state of a
//! robot about to turn (unmeasured setup), then a fixed sequence of calls (measured). The
//! benchmark binary (`benches/instructions.rs`) and the gate's call counts use the same code.
//!
//! | benchmark | calls |
//! |---|---|
//! | `mpc_step.<design>` | `Mpc::step` over the fig7 turn on the model (12), `scenario.duration / Ts` steps |
//! | `qp_build.shipped` | `QpBuilder::build` over the shipped design's fig7 inputs |
//! | `estimator_update.fig7_turn` | `Estimator::update` on each recorded sensor frame of the turn |
//! | `control_on_estimate.fig7_turn` | `Controller::on_estimate` on each recorded estimate (motion commands and references in between) |
//! | `canio_cycle.fig7_turn` | one SYNC cycle of canio's core: `on_tick` (SYNC, RPDOs), the cycle's recorded TPDOs decoded, the actuator command taken, the frames flushed |
//! | `watchdog_tick.fig7_turn` | one watchdog tick: the tick's recorded messages, then `Watchdog::tick` |

use anyhow::{Context, bail, ensure};
use porter_canbus::Rx;
use porter_canio::{CanioCore, TxOutcome};
use porter_canopen::CanFrame;
use porter_config::Config;
use porter_control::Controller;
use porter_estimator::Estimator;
use porter_mpc::{Mpc, MpcInput, MpcParams, QpBuilder};
use porter_simrobot::full::TapEvent;
use porter_topics::{ActuatorCommand, MasterPhase, SafetyLevel, SensorFrame};
use porter_watchdog::{PROCESS_RULES, ProcessScan, Settings, Watchdog, rule_index};

use crate::candump;
use crate::fixture::{Fixture, stamp};

/// The MPC designs measured: the configured one, the paper's QP (its constraints at the
/// samples only) and each other preset.
pub const MPC_DESIGNS: [(&str, Design); 6] = [
    ("shipped", Design::Shipped),
    ("paper_qp", Design::PaperQp),
    ("preset_paper", Design::Preset("paper")),
    ("preset_printed", Design::Preset("printed")),
    ("preset_fast_20ms", Design::Preset("fast-20ms")),
    ("preset_fast_10ms", Design::Preset("fast-10ms")),
];

/// Every benchmark's key (`<function>.<id>` of gungraun's output), in report order.
pub fn keys() -> Vec<String> {
    let mut k: Vec<String> = MPC_DESIGNS
        .iter()
        .map(|(id, _)| format!("mpc_step.{id}"))
        .collect();
    k.extend(
        [
            "qp_build.shipped",
            "estimator_update.fig7_turn",
            "control_on_estimate.fig7_turn",
            "canio_cycle.fig7_turn",
            "watchdog_tick.fig7_turn",
        ]
        .map(String::from),
    );
    k
}

/// Calls per run of benchmark `key`.
pub fn calls(key: &str, cfg: &Config, fixture: &Fixture) -> anyhow::Result<u64> {
    let n = match key.split_once('.') {
        Some(("mpc_step", id)) => {
            let (_, d) = MPC_DESIGNS
                .iter()
                .find(|(i, _)| *i == id)
                .with_context(|| format!("no MPC design {id}"))?;
            MpcBench::new(cfg, *d)?.inputs.len()
        }
        Some(("qp_build", _)) => QpBuildBench::new(cfg)?.inputs.len(),
        Some(("estimator_update", _)) => EstimatorBench::new(cfg, fixture)?.frames.len(),
        Some(("control_on_estimate", _)) => ControlBench::new(cfg, fixture)?.estimates,
        Some(("canio_cycle", _)) => CanioBench::new(cfg, fixture)?.cycles.len(),
        Some(("watchdog_tick", _)) => WatchdogBench::new(cfg, fixture)?.ticks.len(),
        _ => bail!("unknown benchmark {key}"),
    };
    Ok(n as u64)
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Design {
    Shipped,
    PaperQp,
    Preset(&'static str),
}

fn params(cfg: &Config, d: Design) -> anyhow::Result<MpcParams> {
    let shipped = MpcParams::from_config(cfg);
    Ok(match d {
        Design::Shipped => shipped,
        Design::PaperQp => shipped.at_samples_only(),
        Design::Preset(p) => MpcParams::with_preset(cfg, p)?,
    })
}

fn fig7_inputs(cfg: &Config, p: &MpcParams) -> anyhow::Result<Vec<MpcInput>> {
    let n = (cfg.scenario.duration / p.ts).round() as usize;
    Ok(porter_mpc::closed_loop_on_model(
        p,
        cfg.scenario.v_ref,
        cfg.scenario.omega_refc_fig7,
        n,
    )?)
}

/// A fresh MPC (as the process starts) and the fig7 turn's inputs.
pub struct MpcBench {
    pub mpc: Mpc,
    pub inputs: Vec<MpcInput>,
}

impl MpcBench {
    pub fn new(cfg: &Config, d: Design) -> anyhow::Result<MpcBench> {
        let p = params(cfg, d)?;
        Ok(MpcBench {
            inputs: fig7_inputs(cfg, &p)?,
            mpc: Mpc::new(p)?,
        })
    }

    /// Every step; the sum of the θ_ref (so nothing is optimised away).
    pub fn run(&mut self) -> f64 {
        let mut acc = 0.0;
        for i in &self.inputs {
            acc += self.mpc.step(i).theta_ref;
        }
        acc
    }
}

pub struct QpBuildBench {
    pub qp: QpBuilder,
    pub inputs: Vec<MpcInput>,
}

impl QpBuildBench {
    pub fn new(cfg: &Config) -> anyhow::Result<QpBuildBench> {
        let p = params(cfg, Design::Shipped)?;
        Ok(QpBuildBench {
            inputs: fig7_inputs(cfg, &p)?,
            qp: QpBuilder::new(p),
        })
    }

    pub fn run(&mut self) -> usize {
        for i in &self.inputs {
            self.qp.build(i);
        }
        self.qp.n_constraints()
    }
}

/// The estimator after the frames before the turn, and the turn's frames.
pub struct EstimatorBench {
    pub estimator: Estimator,
    pub frames: Vec<SensorFrame>,
}

fn sensor_frames(events: &[TapEvent]) -> Vec<SensorFrame> {
    events
        .iter()
        .filter_map(|e| match e {
            TapEvent::SensorFrame(f) => Some(*f),
            _ => None,
        })
        .collect()
}

impl EstimatorBench {
    pub fn new(cfg: &Config, fixture: &Fixture) -> anyhow::Result<EstimatorBench> {
        let (warm, turn) = fixture.split_topics();
        let mut estimator = Estimator::new(cfg);
        let mut valid = false;
        for f in sensor_frames(warm) {
            valid = estimator.update(&f).header.is_valid();
        }
        ensure!(
            valid,
            "the estimator is not valid after the fixture's warm-up"
        );
        Ok(EstimatorBench {
            estimator,
            frames: sensor_frames(turn),
        })
    }

    pub fn run(&mut self) -> f64 {
        let mut acc = 0.0;
        for f in &self.frames {
            acc += self.estimator.update(f).q_y;
        }
        acc
    }
}

/// Control after the messages before the turn, and the turn's messages.
pub struct ControlBench {
    pub control: Controller,
    pub events: Vec<TapEvent>,
    pub estimates: usize,
}

fn feed_control(c: &mut Controller, e: &TapEvent) -> Option<ActuatorCommand> {
    match e {
        TapEvent::MotionCommand(m) => c.on_motion(m.header.stamp_ns, m),
        TapEvent::MpcReference(r) => c.on_reference(r.header.stamp_ns, r),
        TapEvent::StateEstimate(s) => return Some(c.on_estimate(s.header.stamp_ns, s)),
        _ => {}
    }
    None
}

impl ControlBench {
    pub fn new(cfg: &Config, fixture: &Fixture) -> anyhow::Result<ControlBench> {
        let (warm, turn) = fixture.split_topics();
        let mut control = Controller::new(cfg);
        let mut enabled = false;
        for e in warm {
            if let Some(c) = feed_control(&mut control, e) {
                enabled = c.is_enabled();
            }
        }
        ensure!(
            enabled,
            "control does not command the drives after the warm-up"
        );
        let events: Vec<TapEvent> = turn
            .iter()
            .filter(|e| {
                matches!(
                    e,
                    TapEvent::MotionCommand(_)
                        | TapEvent::MpcReference(_)
                        | TapEvent::StateEstimate(_)
                )
            })
            .cloned()
            .collect();
        let estimates = events
            .iter()
            .filter(|e| matches!(e, TapEvent::StateEstimate(_)))
            .count();
        Ok(ControlBench {
            control,
            events,
            estimates,
        })
    }

    pub fn run(&mut self) -> f64 {
        let mut acc = 0.0;
        for e in &self.events {
            if let Some(c) = feed_control(&mut self.control, e) {
                acc += c.posture_torque;
            }
        }
        acc
    }
}

/// One recorded SYNC cycle, shifted onto canio's clock.
pub struct Cycle {
    pub sync_ns: u64,
    /// The nodes' frames of the cycle, with their times.
    pub rx: Vec<(u64, CanFrame)>,
    /// The actuator commands control published in the cycle.
    pub commands: Vec<(u64, ActuatorCommand)>,
}

/// canio's core right after the whole robot came up (drives enabled), the recorded cycles
/// before the turn replayed into it, and the turn's cycles.
pub struct CanioBench {
    pub core: CanioCore,
    pub cycles: Vec<Cycle>,
}

fn run_cycle(core: &mut CanioCore, c: &Cycle) -> u32 {
    let _ = core.on_tick(c.sync_ns);
    let mut frames = 0;
    core.flush(c.sync_ns, |_| {
        frames += 1;
        TxOutcome::Sent
    });
    let mut cmds = c.commands.iter().peekable();
    for (t, f) in &c.rx {
        while let Some((tc, cmd)) = cmds.next_if(|(tc, _)| tc <= t) {
            core.on_command(*tc, cmd);
        }
        if let Ok(Some(_)) = core.on_rx(*t, &Rx::Frame(*f)) {
            frames += 1;
        }
    }
    for (tc, cmd) in cmds {
        core.on_command(*tc, cmd);
    }
    frames
}

impl CanioBench {
    pub fn new(cfg: &Config, fixture: &Fixture) -> anyhow::Result<CanioBench> {
        let (mut core, _ready_ns) = porter_simrobot::full::ready_canio(cfg)?;
        let master = cfg.can.master_node_id;
        let syncs: Vec<u64> = fixture
            .frames
            .iter()
            .filter(|(_, f)| f.id() == 0x080)
            .map(|(t, _)| *t)
            .collect();
        ensure!(syncs.len() > 2, "the fixture's candump has no SYNC cycles");
        // The recorded cycles start at canio's next SYNC.
        let shift = |t: u64| t - syncs[0] + core.next_deadline_ns();
        let commands: Vec<(u64, ActuatorCommand)> = fixture
            .topics
            .iter()
            .filter_map(|e| match e {
                TapEvent::ActuatorCommand(c) if c.is_enabled() => Some((stamp(e)?, *c)),
                _ => None,
            })
            .collect();
        let mut cycles = Vec::with_capacity(syncs.len());
        for (k, &s0) in syncs.iter().enumerate() {
            let s1 = syncs.get(k + 1).copied().unwrap_or(u64::MAX);
            cycles.push(Cycle {
                sync_ns: shift(s0),
                rx: fixture
                    .frames
                    .iter()
                    .filter(|(t, f)| *t >= s0 && *t < s1 && !candump::from_master(f.id(), master))
                    .map(|(t, f)| (shift(*t), *f))
                    .collect(),
                commands: commands
                    .iter()
                    .filter(|(t, _)| *t >= s0 && *t < s1)
                    .map(|(t, c)| (shift(*t), *c))
                    .collect(),
            });
        }
        let turn = shift(fixture.turn_ns().context("the fixture has no turn")?);
        let first_turn_cycle = cycles.iter().position(|c| c.sync_ns >= turn).unwrap_or(0);
        let turn_cycles = cycles.split_off(first_turn_cycle);
        for c in &cycles {
            run_cycle(&mut core, c);
        }
        let s = core.summary(cycles.last().map_or(0, |c| c.sync_ns));
        ensure!(
            s.phase == MasterPhase::Operational
                && s.quick_stop == porter_topics::QuickStopReason::None,
            "canio is not operational without a quick stop after the warm-up: {s:?}"
        );
        Ok(CanioBench {
            core,
            cycles: turn_cycles,
        })
    }

    pub fn run(&mut self) -> u32 {
        let mut acc = 0;
        for c in &self.cycles {
            acc += run_cycle(&mut self.core, c);
        }
        acc
    }
}

/// How many messages of `e`'s kind `events` holds.
fn per_kind(events: &[TapEvent], e: &TapEvent) -> u64 {
    let kind = std::mem::discriminant(e);
    events
        .iter()
        .filter(|x| std::mem::discriminant(*x) == kind)
        .count() as u64
}

/// `e` published `dt_ns` earlier, `dseq` samples earlier.
fn shifted(e: &TapEvent, dt_ns: u64, dseq: u64) -> anyhow::Result<TapEvent> {
    let mut e = e.clone();
    let h = match &mut e {
        TapEvent::SensorFrame(m) => &mut m.header,
        TapEvent::StateEstimate(m) => &mut m.header,
        TapEvent::ActuatorCommand(m) => &mut m.header,
        TapEvent::MpcReference(m) => &mut m.header,
        TapEvent::MotionCommand(m) => &mut m.header,
        TapEvent::DriveStatus(m) => &mut m.header,
        TapEvent::Frame { .. } => bail!("a frame among the messages"),
    };
    h.stamp_ns = h
        .stamp_ns
        .checked_sub(dt_ns)
        .context("the warm-up history would start before t = 0")?;
    h.seq = h
        .seq
        .checked_sub(dseq)
        .context("the warm-up history would start before seq 0")?;
    Ok(e)
}

/// The messages the watchdog's shell drains at one tick (in its order), and the tick's time.
pub struct Tick {
    pub now_ns: u64,
    pub events: Vec<TapEvent>,
}

/// The watchdog after the ticks before the turn (every process alive), and the turn's ticks.
pub struct WatchdogBench {
    pub watchdog: Watchdog,
    pub ticks: Vec<Tick>,
    idx: [usize; 5],
}

fn all_alive() -> ProcessScan {
    let mut scan = ProcessScan::default();
    for (name, _) in PROCESS_RULES {
        scan.count(name, true, None);
    }
    scan
}

impl WatchdogBench {
    pub fn new(cfg: &Config, fixture: &Fixture) -> anyhow::Result<WatchdogBench> {
        let settings = Settings::from_config(cfg);
        let idx = |name: &str| rule_index(name).context("a watched topic");
        let idx = [
            idx(porter_topics::ACTUATOR_COMMAND.name())?,
            idx(porter_topics::SENSOR_FRAME.name())?,
            idx(porter_topics::DRIVE_STATUS.name())?,
            idx(porter_topics::MOTION_COMMAND.name())?,
            idx(porter_topics::MPC_REFERENCE.name())?,
        ];
        // The watchdog judges rates over `rate_window` and lowers a level only after
        // `recover_after`: the warm-up part of the fixture, repeated back in time (stamps and
        // sequence numbers shifted as a publisher would have set them), gives it that history.
        let (warm, _) = fixture.split_topics();
        let first = warm.iter().find_map(stamp).context("no messages")?;
        let turn = fixture.turn_ns().context("the fixture has no turn")?;
        let span = turn - first;
        let repeats = (settings.rate_window_ns + settings.recover_after_ns) / span + 2;
        let mut history = Vec::new();
        for k in (1..=repeats).rev() {
            for e in warm {
                history.push(shifted(e, k * span, k * per_kind(warm, e))?);
            }
        }
        history.extend(fixture.topics.iter().cloned());
        let mut ticks = Vec::new();
        let mut now = history.iter().find_map(stamp).context("no messages")? + settings.tick_ns;
        let mut i = 0;
        while i < history.len() {
            let j = i + history[i..]
                .iter()
                .take_while(|e| stamp(e).is_some_and(|t| t <= now))
                .count();
            // The shell's drain order: estimates, commands, sensor frames, drive status,
            // motion commands, references.
            let mut events = history[i..j].to_vec();
            events.sort_by_key(|e| match e {
                TapEvent::StateEstimate(_) => 0,
                TapEvent::ActuatorCommand(_) => 1,
                TapEvent::SensorFrame(_) => 2,
                TapEvent::DriveStatus(_) => 3,
                TapEvent::MotionCommand(_) => 4,
                _ => 5,
            });
            ticks.push(Tick {
                now_ns: now,
                events,
            });
            i = j;
            now += settings.tick_ns;
        }
        // The ticks after the ω_refc step (the one at it drains what came before).
        let first_turn_tick = ticks.iter().position(|t| t.now_ns > turn).unwrap_or(0);
        let turn_ticks = ticks.split_off(first_turn_tick);
        let mut b = WatchdogBench {
            watchdog: Watchdog::new(settings),
            ticks: Vec::new(),
            idx,
        };
        let mut level = SafetyLevel::Unknown;
        for t in &ticks {
            level = b.tick(t);
        }
        ensure!(
            level == SafetyLevel::Ok,
            "the watchdog is {} after the warm-up: {:?}",
            level.name(),
            b.watchdog.state()
        );
        b.ticks = turn_ticks;
        Ok(b)
    }

    fn tick(&mut self, t: &Tick) -> SafetyLevel {
        let [i_cmd, i_sensor, i_drive, i_motion, i_ref] = self.idx;
        let now = t.now_ns;
        let w = &mut self.watchdog;
        for e in &t.events {
            match e {
                TapEvent::StateEstimate(s) => w.on_estimate(now, s),
                TapEvent::ActuatorCommand(c) => w.on_header(now, i_cmd, &c.header),
                TapEvent::SensorFrame(f) => {
                    w.on_header(now, i_sensor, &f.header);
                    w.on_sensor_frame(now, f);
                }
                TapEvent::DriveStatus(d) => {
                    w.on_header(now, i_drive, &d.header);
                    w.on_drive_status(now, d);
                }
                TapEvent::MotionCommand(m) => w.on_header(now, i_motion, &m.header),
                TapEvent::MpcReference(r) => {
                    w.on_header(now, i_ref, &r.header);
                    w.on_mpc_reference(now, r);
                }
                TapEvent::Frame { .. } => {}
            }
        }
        w.on_processes(now, &all_alive());
        let (state, _) = w.tick(now);
        state.level()
    }

    /// Every tick; the sum of the levels' codes.
    pub fn run(&mut self) -> u32 {
        let ticks = std::mem::take(&mut self.ticks);
        let mut acc = 0;
        for t in &ticks {
            acc += self.tick(t) as u32;
        }
        self.ticks = ticks;
        acc
    }
}
