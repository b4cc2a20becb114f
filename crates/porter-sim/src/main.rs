//! `porter-sim`: the simulated robot. `porter-sim paper` reproduces the paper's figures (on the
//! paper's ideal plant, or `--plant full` on the whole robot with every process's core
//! in-process); `porter-sim drives` emulates the drives and the IMU on a (v)can interface;
//! `porter-sim scenario` plays a scenario through a running stack and records it;
//! `porter-sim up` starts the whole stack on a (v)can interface (and plays a scenario).
//!
//! Exit codes: 0 done (also on SIGTERM / SIGINT), 1 failure (configuration, CAN interface),
//! 2 bad command line (clap's own errors, a bad `--inject` spec or `--duration`).

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use anyhow::Context;
use clap::{Parser, Subcommand, ValueEnum};
use porter_sim::bus_sim::SimulatedRobot;
use porter_sim::inject::{self, InjectSpec};
use porter_sim::paper::{self, Scenario, Summary};
use porter_sim::scenario::{LiveScenario, MotionProfile};
use porter_sim::{drives, report};

#[derive(Parser)]
#[command(version, about = "porter's simulated robot")]
struct Cli {
    /// Configuration file (default: $PORTER_CONFIG, else config/porter.toml of this checkout,
    /// else /etc/porter/porter.toml).
    #[arg(long, global = true)]
    config: Option<PathBuf>,
    #[command(subcommand)]
    command: Command,
}

#[derive(Clone, Copy, PartialEq, Eq, ValueEnum)]
enum Plant {
    /// The paper's assumptions: (6) for roll, ω = ω_ref[k−1], v = v_ref.
    Ideal,
    /// The whole robot (pitch, yaw, roll (27), sensors with noise and quantisation) behind the
    /// emulated drives, with canio's, the estimator's, control's and the MPC node's cores
    /// in-process on a simulated clock (deterministic).
    Full,
}

#[derive(Clone, Copy, PartialEq, Eq, ValueEnum)]
enum PayloadDesignArg {
    /// Identify the bag, plan with it once confident, the heaviest bag until then.
    Adaptive,
    /// Always the heaviest bag allowed (payload.max_mass).
    Robust,
    /// Always the empty upper body (the paper's MPC).
    Nominal,
}

impl PayloadDesignArg {
    fn design(self) -> porter_config::PayloadDesign {
        match self {
            PayloadDesignArg::Adaptive => porter_config::PayloadDesign::Adaptive,
            PayloadDesignArg::Robust => porter_config::PayloadDesign::Robust,
            PayloadDesignArg::Nominal => porter_config::PayloadDesign::Nominal,
        }
    }
}

#[derive(Subcommand)]
enum Command {
    /// Reproduce Fig. 7, 8, 10 (and fig7 with the printed weights) offline.
    Paper {
        /// Output directory.
        #[arg(long, default_value = "out/paper")]
        out: PathBuf,
        /// Scenarios to run (default: all).
        #[arg(long = "scenario", value_enum)]
        scenarios: Vec<Scenario>,
        /// Plant model.
        #[arg(long, value_enum, default_value = "ideal")]
        plant: Plant,
        /// With --plant full: also the DEGRADED run (fig7's command, the MPC dies at the turn
        /// start, control falls back to the conventional (5)); on by default when no
        /// --scenario is given.
        #[arg(long)]
        degraded: bool,
        /// The MPC preset of fig7 and fig8 (a name of [mpc.presets.*]; default: `paper`, the
        /// paper's MPC, on the ideal plant; the configuration's mpc.preset on the whole robot).
        #[arg(long)]
        preset: Option<String>,
        /// fig7 with each of these presets, side by side: presets.png, presets.json and a
        /// table (default when no --scenario is given: the plant's default preset, fast-20ms,
        /// fast-10ms; `--compare none` skips it).
        #[arg(long, value_delimiter = ',')]
        compare: Vec<String>,
        /// The bag the MPC and control plan with (default: payload.design of the
        /// configuration; docs/payload.md).
        #[arg(long, value_enum)]
        payload_design: Option<PayloadDesignArg>,
    },
    /// Emulate the three CiA 402 drives and the IMU on a CAN interface, with the plant
    /// (wheels + roll axis) integrated at plant.rate_hz behind them. Runs until SIGTERM /
    /// SIGINT or --duration; exits 0 with a one-line summary on stdout.
    Drives {
        /// CAN interface (default: can.interface of the configuration).
        #[arg(long)]
        iface: Option<String>,
        /// Inject a fault: AT:NODE:FAULT. AT = seconds after start; NODE = node id or
        /// wheel_left | wheel_right | posture | imu; FAULT = emcy=0xCODE | clear-fault |
        /// heartbeat-stop | heartbeat-resume | tpdo-drop | tpdo-delay=MS | tpdo-normal.
        /// Repeatable.
        #[arg(long = "inject", value_name = "SPEC")]
        inject: Vec<String>,
        /// Stop after this many seconds (default: run until SIGTERM / SIGINT).
        #[arg(long, value_name = "SECONDS")]
        duration: Option<f64>,
    },
    /// Stand in for the "follow the human" layer: publish a constant motion command (v_ref,
    /// ω_refc) at its registry rate until SIGTERM / SIGINT. `porter-sim motion` holds the
    /// robot still: what the simulated robot PC runs as its motion source.
    Motion {
        /// Travel velocity reference v_ref [m/s].
        #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
        v_ref: f64,
        /// Turning angular velocity target ω_refc [rad/s].
        #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
        omega_refc: f64,
        /// iceoryx2 root path, overriding $PORTER_IOX2_ROOT.
        #[arg(long, value_name = "DIR")]
        iox2_root: Option<String>,
    },
    /// Play a scenario through a running stack (as the motion-command source) and record every
    /// topic of the run; writes the paper's CSVs and plot from the plant's truth.
    Scenario {
        #[arg(value_enum)]
        scenario: LiveScenario,
        /// Output directory.
        #[arg(long, default_value = "out/live")]
        out: PathBuf,
        /// iceoryx2 root path, overriding $PORTER_IOX2_ROOT.
        #[arg(long, value_name = "DIR")]
        iox2_root: Option<String>,
        /// Seconds to wait for the stack to become ready.
        #[arg(long, default_value_t = 60.0)]
        ready_timeout: f64,
    },
    /// Start the simulated robot and every porter process on a (v)can interface; with
    /// --scenario play it and stop everything after, else run until SIGTERM / SIGINT. Stops
    /// cleanly (SIGTERM, reaped) and checks no iceoryx2 resource is left.
    Up {
        /// CAN interface (default: can.interface of the configuration).
        #[arg(long)]
        iface: Option<String>,
        /// Scenario to play (fig10 runs porter-mpc --generator conventional).
        #[arg(long, value_enum)]
        scenario: Option<LiveScenario>,
        /// Output directory (recordings, logs/).
        #[arg(long, default_value = "out/live")]
        out: PathBuf,
        /// iceoryx2 root path for the whole stack, overriding $PORTER_IOX2_ROOT.
        #[arg(long, value_name = "DIR")]
        iox2_root: Option<String>,
        /// Seconds to wait for the stack to become ready.
        #[arg(long, default_value_t = 60.0)]
        ready_timeout: f64,
    },
}

/// A command-line value that parsed but makes no sense: exit 2, like clap's own errors.
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
struct UsageError(String);

fn main() -> ExitCode {
    porter_proc::init_logging();
    match run(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("porter-sim: error: {e:#}");
            if e.downcast_ref::<UsageError>().is_some() {
                ExitCode::from(2)
            } else {
                ExitCode::FAILURE
            }
        }
    }
}

fn run(cli: Cli) -> anyhow::Result<()> {
    // Command-line mistakes first, before anything is loaded or opened.
    let drives_args = match &cli.command {
        Command::Drives {
            inject, duration, ..
        } => Some(drives_args(inject, *duration)?),
        _ => None,
    };
    let (cfg, path) = porter_config::load(cli.config.as_deref())?;
    tracing::info!(config = %path.display(), "configuration loaded");
    match cli.command {
        Command::Drives { iface, .. } => {
            let (specs, duration) = drives_args.unwrap_or_default();
            run_drives(&cfg, iface, &specs, duration)
        }
        Command::Paper {
            out,
            scenarios,
            plant,
            degraded,
            preset,
            compare,
            payload_design,
        } => {
            let mut cfg = cfg;
            if let Some(d) = payload_design {
                cfg.payload.design = d.design();
            }
            if plant == Plant::Ideal
                && let Some(s) = scenarios.iter().find(|s| s.bag(&cfg).is_some())
            {
                return Err(UsageError(format!(
                    "scenario {} carries a bag: it runs on the whole robot only (--plant full)",
                    s.name()
                ))
                .into());
            }
            if degraded && plant != Plant::Full {
                return Err(UsageError("--degraded runs on --plant full only".to_owned()).into());
            }
            let default_preset = match plant {
                Plant::Ideal => paper::IDEAL_PRESET.to_owned(),
                Plant::Full => cfg.mpc.preset.clone(),
            };
            let preset = preset.unwrap_or(default_preset);
            let cfg = paper::with_preset(&cfg, &preset).map_err(|e| UsageError(e.to_string()))?;
            let compare: Vec<String> = match compare.as_slice() {
                [] if scenarios.is_empty() => {
                    let mut c = vec![preset.clone()];
                    for p in ["fast-20ms", "fast-10ms"] {
                        if p != preset && cfg.mpc.preset(p).is_some() {
                            c.push(p.to_owned());
                        }
                    }
                    c
                }
                [none] if none == "none" => Vec::new(),
                names => names.to_vec(),
            };
            for name in &compare {
                paper::with_preset(&cfg, name).map_err(|e| UsageError(e.to_string()))?;
            }
            let degraded = plant == Plant::Full && (degraded || scenarios.is_empty());
            let wanted = if scenarios.is_empty() {
                match plant {
                    Plant::Ideal => Scenario::ALL.to_vec(),
                    Plant::Full => vec![Scenario::Fig7, Scenario::Fig8, Scenario::Fig10],
                }
            } else {
                scenarios
            };
            std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
            let trajectories = match plant {
                Plant::Ideal => paper::run_all(&cfg, &wanted)?,
                Plant::Full => run_full(&cfg, &wanted, &out)?,
            };
            let mut summaries = Vec::new();
            for tr in &trajectories {
                report::write_scenario(&cfg, tr, &out)?;
                let s = Summary::of(&cfg, tr);
                print!("{}", report::table(&cfg, &s));
                summaries.push(s);
            }
            report::write_summary(&summaries, &out.join("summary.json"))?;
            if degraded {
                eprintln!(
                    "porter-sim: degraded (the MPC dies at the turn start) on the whole robot ..."
                );
                let d = porter_sim::full::run_degraded(&cfg)?;
                porter_sim::full::write_degraded(&cfg, &d, &out)?;
                print!("{}", d.report.table(&cfg));
            }
            if !compare.is_empty() {
                run_compare(&cfg, plant, &compare, &out)?;
            }
            println!(
                "wrote {} scenario(s) to {}",
                trajectories.len() + usize::from(degraded),
                out.display()
            );
            Ok(())
        }
        Command::Scenario {
            scenario,
            out,
            iox2_root,
            ready_timeout,
        } => {
            let ipc =
                porter_topics::IpcConfig::resolve_or(iox2_root.as_deref(), Some(&cfg.ipc.root))?;
            let timeout = positive_seconds("--ready-timeout", ready_timeout)?;
            run_live(&cfg, &ipc, scenario, &out, timeout)
        }
        Command::Motion {
            v_ref,
            omega_refc,
            iox2_root,
        } => {
            if !(v_ref.is_finite() && omega_refc.is_finite()) {
                return Err(UsageError(format!(
                    "--v-ref {v_ref} --omega-refc {omega_refc}: must be finite"
                ))
                .into());
            }
            let ipc =
                porter_topics::IpcConfig::resolve_or(iox2_root.as_deref(), Some(&cfg.ipc.root))?;
            run_motion(&ipc, v_ref, omega_refc)
        }
        Command::Up {
            iface,
            scenario,
            out,
            iox2_root,
            ready_timeout,
        } => {
            let ipc =
                porter_topics::IpcConfig::resolve_or(iox2_root.as_deref(), Some(&cfg.ipc.root))?;
            let timeout = positive_seconds("--ready-timeout", ready_timeout)?;
            let iface = iface.unwrap_or_else(|| cfg.can.interface.clone());
            run_up(&cfg, &path, &ipc, &iface, scenario, &out, timeout)
        }
    }
}

/// `porter-sim motion`: a constant, valid MotionCommand at the topic's nominal rate.
fn run_motion(ipc: &porter_topics::IpcConfig, v_ref: f64, omega_refc: f64) -> anyhow::Result<()> {
    use porter_topics::{CallbackProgression, MOTION_COMMAND, MotionCommand, Rate, TopicsError};
    let node = porter_topics::IpcNode::open(porter_topics::process::MOTION, ipc)?;
    let out = node.publisher(MOTION_COMMAND)?;
    let Rate::Fixed(hz) = MOTION_COMMAND.spec().rate else {
        anyhow::bail!(
            "{} has no fixed rate in the registry",
            porter_topics::MOTION_COMMAND.name()
        );
    };
    let ws = porter_topics::waitset()?;
    let tick = ws
        .attach_interval(Duration::from_secs_f64(1.0 / hz))
        .map_err(|source| TopicsError::Attach {
            what: "the motion interval",
            source,
        })?;
    tracing::info!(v_ref, omega_refc, rate_hz = hz, root = %ipc.root(), topic = porter_topics::MOTION_COMMAND.name(), "publishing");
    let mut m = MotionCommand {
        v_ref,
        omega_refc,
        ..Default::default()
    };
    m.header.set_valid(true);
    let mut trouble = porter_proc::Throttle::default();
    porter_topics::run(&ws, |id| {
        if id.has_event_from(&tick)
            && let Err(e) = out.publish(m)
            && let Some(held) = trouble.hit_now()
        {
            tracing::error!(held_back = held, error = %e, topic = porter_topics::MOTION_COMMAND.name(), "publishing");
        }
        CallbackProgression::Continue
    })?;
    drop(tick);
    tracing::info!("motion source stopped");
    Ok(())
}

fn positive_seconds(flag: &str, s: f64) -> anyhow::Result<Duration> {
    if s.is_finite() && s > 0.0 && s <= 1e6 {
        Ok(Duration::from_secs_f64(s))
    } else {
        Err(UsageError(format!(
            "{flag} {s}: must be a finite number of seconds > 0"
        ))
        .into())
    }
}

/// `paper --compare`: fig7 with each preset on `plant`; presets.png, presets.json, a table.
fn run_compare(
    cfg: &porter_config::Config,
    plant: Plant,
    presets: &[String],
    out: &std::path::Path,
) -> anyhow::Result<()> {
    let plant_name = match plant {
        Plant::Ideal => "ideal",
        Plant::Full => "full",
    };
    let mut runs = Vec::new();
    for name in presets {
        let c = paper::with_preset(cfg, name)?;
        eprintln!("porter-sim: fig7 with preset {name} ({plant_name} plant) ...");
        let tr = match plant {
            Plant::Ideal => paper::run(&c, Scenario::Fig7, None)?,
            Plant::Full => porter_sim::full::run(&c, Scenario::Fig7)?.trajectory,
        };
        runs.push((c, tr));
    }
    let rows = runs
        .iter()
        .map(|(c, tr)| report::PresetRow::of(c, plant_name, tr))
        .collect::<anyhow::Result<Vec<_>>>()?;
    print!("{}", report::preset_table(&rows));
    let json = out.join("presets.json");
    std::fs::write(&json, serde_json::to_string_pretty(&rows)? + "\n")
        .with_context(|| format!("writing {}", json.display()))?;
    let png = out.join("presets.png");
    let named: Vec<(&str, &paper::Trajectory)> = runs
        .iter()
        .zip(presets)
        .map(|((_, tr), n)| (n.as_str(), tr))
        .collect();
    porter_sim::plot::write_compare_png(
        &named,
        &cfg.mpc.bounds,
        &format!("fig7 by MPC preset, {plant_name} plant (1 ms grid)"),
        &png,
    )?;
    println!(
        "compared {} preset(s): {}, {}",
        rows.len(),
        png.display(),
        json.display()
    );
    Ok(())
}

/// `paper --plant full`: each scenario on the whole robot, in-process.
fn run_full(
    cfg: &porter_config::Config,
    wanted: &[Scenario],
    out: &std::path::Path,
) -> anyhow::Result<Vec<paper::Trajectory>> {
    let mut trs = Vec::new();
    for &sc in wanted {
        eprintln!(
            "porter-sim: {} on the whole robot (in-process stack) ...",
            sc.name()
        );
        let run = porter_sim::full::run(cfg, sc)?;
        porter_sim::live::write_whole(
            &run.observations,
            &out.join(format!("{}_whole.csv", sc.name())),
        )?;
        if sc.bag(cfg).is_some() {
            porter_sim::full::write_control_csv(
                &run,
                &out.join(format!("{}_control.csv", sc.name())),
            )?;
            let p = porter_sim::report::write_payload(cfg, sc, &run, out)?;
            println!("{}", p.line);
        }
        let switches: Vec<String> = run
            .sources
            .iter()
            .map(|(t, s)| format!("{s} at {t:+.2} s"))
            .collect();
        println!(
            "{}: ready {:.2} s after power-on; control's reference source: {}; {}",
            sc.name(),
            run.ready_after_s,
            switches.join(", "),
            match run.tipped {
                Some((t, cause)) => format!("TIPPED OVER at {t:+.2} s ({cause})"),
                None => "no tip-over".to_owned(),
            }
        );
        trs.push(run.trajectory);
    }
    let steps = porter_control::tuning::roll_step_response(cfg, 0.1, 1.5);
    let rows: Vec<(f64, f64, f64, f64)> = steps
        .iter()
        .map(|s| (s.t, s.theta_ref, s.theta, s.theta_model))
        .collect();
    let png = out.join("roll_step.png");
    porter_sim::plot::write_roll_step_png(
        cfg.roll_loop.omega_r,
        cfg.roll_loop.zeta_r,
        &rows,
        &png,
    )?;
    println!(
        "roll loop step response (0.1 rad) vs (6): {}",
        png.display()
    );
    Ok(trs)
}

/// `porter-sim scenario`: play and record against a running stack.
fn run_live(
    cfg: &porter_config::Config,
    ipc: &porter_topics::IpcConfig,
    scenario: LiveScenario,
    out: &std::path::Path,
    ready_timeout: Duration,
) -> anyhow::Result<()> {
    MotionProfile::live(cfg, scenario).map_err(|e| UsageError(e.to_string()))?;
    let run = porter_sim::live::run(
        cfg,
        ipc,
        &porter_sim::live::LiveOptions {
            scenario,
            out: out.to_owned(),
            ready_timeout,
        },
    )?;
    if run.interrupted {
        anyhow::bail!("interrupted before the scenario ended (partial recording kept)");
    }
    if let Some(tr) = &run.trajectory {
        report::write_scenario(cfg, tr, out)?;
        let s = Summary::of(cfg, tr);
        print!("{}", report::table(cfg, &s));
        report::write_summary(
            std::slice::from_ref(&s),
            &out.join(format!("{}_summary.json", scenario.name())),
        )?;
    }
    let peak_pitch = run
        .observations
        .iter()
        .map(|o| o.truth.pitch.abs())
        .fold(0.0, f64::max);
    println!(
        "{}: peak |pitch| {:.4} rad over {} truth samples",
        scenario.name(),
        peak_pitch,
        run.observations.len()
    );
    let missed: u64 = run.recorded.iter().map(|(_, _, m)| m).sum();
    let run_json = serde_json::json!({
        "scenario": scenario.name(),
        "ready_after_s": run.ready_after_s,
        "max_command_gap_in_turn_ms": run.max_command_gap_in_turn_ms,
        "peak_abs_pitch": peak_pitch,
        "tipped": run.tipped.map(|(t, c)| serde_json::json!({"t": t, "cause": c})),
        "generators": run.generators,
        "safety_in_turn": run.safety_in_turn,
        "mpc_period_in_turn_ms": {"mean": run.mpc_period_in_turn_ms.0, "max": run.mpc_period_in_turn_ms.1},
        "mpc_preset": cfg.mpc.preset,
        "mpc_step_in_turn": run.mpc_step_in_turn,
        "payload_at_turn": run.payload_at_turn,
        "recorded": run.recorded.iter().map(|(t, n, m)| serde_json::json!({"topic": t, "samples": n, "missed": m})).collect::<Vec<_>>(),
    });
    let run_path = out.join(format!("{}_run.json", scenario.name()));
    std::fs::write(&run_path, serde_json::to_string_pretty(&run_json)? + "\n")
        .with_context(|| format!("writing {}", run_path.display()))?;
    println!(
        "{}: longest gap between actuator commands in the turn's first second: {:.1} ms",
        scenario.name(),
        run.max_command_gap_in_turn_ms
    );
    println!(
        "{}: MPC references in the turn's first second every {:.1} ms on average, {:.1} ms at most (Ts {:.0} ms)",
        scenario.name(),
        run.mpc_period_in_turn_ms.0,
        run.mpc_period_in_turn_ms.1,
        cfg.mpc.ts() * 1e3
    );
    let st = run.mpc_step_in_turn;
    println!(
        "{}: MPC preset {} step time in the turn {:.0} µs p50, {:.0} µs p99, {:.0} µs max over {} steps ({} working-set solves at most)",
        scenario.name(),
        cfg.mpc.preset,
        st.p50_us,
        st.p99_us,
        st.max_us,
        st.steps,
        st.rounds_max
    );
    if let Some(p) = run.payload_at_turn {
        println!(
            "{}: at the turn the bag ({} kg) was estimated {:.2} ± {:.2} kg ({}), the MPC planning with {:.2} kg ({})",
            scenario.name(),
            p.bag,
            p.estimate,
            p.std,
            if p.confident {
                "confident"
            } else {
                "not confident"
            },
            p.planned,
            p.plan
        );
    }
    if run.safety_in_turn.is_empty() {
        println!("{}: safety OK throughout the turn", scenario.name());
    }
    for e in &run.safety_in_turn {
        println!(
            "{}: safety {} ({}) during the turn, {} states from {:+.2} s to {:+.2} s",
            scenario.name(),
            e.level,
            e.reason,
            e.samples,
            e.first_t,
            e.last_t
        );
    }
    println!(
        "{}: ready {:.2} s after start; generator {}; {} topic samples recorded ({} missed); {}",
        scenario.name(),
        run.ready_after_s,
        run.generators.join("+"),
        run.recorded.iter().map(|(_, n, _)| n).sum::<u64>(),
        missed,
        match run.tipped {
            Some((t, cause)) => format!("TIPPED OVER at {t:+.2} s ({cause})"),
            None => "no tip-over".to_owned(),
        }
    );
    Ok(())
}

/// `porter-sim up`.
fn run_up(
    cfg: &porter_config::Config,
    config_path: &std::path::Path,
    ipc: &porter_topics::IpcConfig,
    iface: &str,
    scenario: Option<LiveScenario>,
    out: &std::path::Path,
    ready_timeout: Duration,
) -> anyhow::Result<()> {
    use porter_sim::up;
    if let Some(sc) = scenario {
        MotionProfile::live(cfg, sc).map_err(|e| UsageError(e.to_string()))?;
    }
    let generator = scenario.map_or("mpc", |s| s.generator().name());
    let log_dir = out.join("logs");
    std::fs::create_dir_all(&log_dir).with_context(|| format!("creating {}", log_dir.display()))?;
    let bin_dir = up::bin_dir()?;
    let config_path = std::fs::canonicalize(config_path)
        .with_context(|| format!("resolving {}", config_path.display()))?;
    let mut procs = Vec::new();
    let mut result = (|| -> anyhow::Result<()> {
        for spec in up::stack(iface, generator) {
            procs.push(up::spawn(
                &spec,
                &bin_dir,
                &config_path,
                ipc.root(),
                &log_dir,
            )?);
        }
        match scenario {
            Some(sc) => {
                std::thread::sleep(Duration::from_millis(300));
                up::check_alive(&mut procs)?;
                run_live(cfg, ipc, sc, out, ready_timeout)?;
                up::check_alive(&mut procs)
            }
            None => {
                println!("porter-sim up: the stack runs on {iface}; SIGINT / SIGTERM stops it");
                up::wait_for_signal(&mut procs)
            }
        }
    })();
    let stopped = up::stop_all(procs, Duration::from_secs(5));
    for s in &stopped {
        println!(
            "stopped {:<10} exit {:>4}  after {:>5.0} ms{}",
            s.name,
            s.code.map_or("sig".to_owned(), |c| c.to_string()),
            s.after.as_secs_f64() * 1e3,
            if s.killed {
                "  (SIGKILL: did not stop on SIGTERM)"
            } else {
                ""
            }
        );
    }
    let unclean: Vec<&str> = stopped
        .iter()
        .filter(|s| s.killed || s.code != Some(0))
        .map(|s| s.name)
        .collect();
    // Nodes, files under the root, /dev/shm segments: none after a clean stop.
    let left = porter_topics::leftover_resources(ipc)?;
    if left.is_empty() {
        println!("no iceoryx2 resources left under {}", ipc.root());
    } else {
        println!("iceoryx2 resources left under {}:", ipc.root());
        for l in &left {
            println!("  {l}");
        }
    }
    if result.is_ok() && !unclean.is_empty() {
        result = Err(anyhow::anyhow!(
            "not stopped cleanly: {} (see {})",
            unclean.join(", "),
            log_dir.display()
        ));
    }
    if result.is_ok() && !left.is_empty() {
        result = Err(anyhow::anyhow!("{} iceoryx2 resource(s) left", left.len()));
    }
    result
}

fn drives_args(
    inject: &[String],
    duration: Option<f64>,
) -> anyhow::Result<(Vec<InjectSpec>, Option<Duration>)> {
    let specs = inject
        .iter()
        .map(|s| s.parse::<InjectSpec>())
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| UsageError(e.to_string()))?;
    let duration = match duration {
        None => None,
        Some(d) if d.is_finite() && d > 0.0 && d <= 1e9 => Some(Duration::from_secs_f64(d)),
        Some(d) => {
            return Err(UsageError(format!(
                "--duration {d}: must be a finite number of seconds > 0"
            ))
            .into());
        }
    };
    Ok((specs, duration))
}

fn run_drives(
    cfg: &porter_config::Config,
    iface: Option<String>,
    specs: &[InjectSpec],
    duration: Option<Duration>,
) -> anyhow::Result<()> {
    let (params, _) = porter_canopen::config::from_config(cfg).context("the [can] section")?;
    let schedule = inject::schedule(specs, &params).map_err(|e| UsageError(e.to_string()))?;
    let iface = iface.unwrap_or_else(|| cfg.can.interface.clone());
    let robot = SimulatedRobot::new(params, cfg.robot, cfg.plant, schedule);
    // $PORTER_IOX2_ROOT, else ipc.root of the configuration (the installed robot PC's).
    let ipc = porter_topics::IpcConfig::resolve_or(None, Some(&cfg.ipc.root))?;
    let summary = drives::run_with_ipc(robot, &iface, duration, &ipc, Some(&cfg.realtime.sim))?;
    tracing::info!(%summary, "porter-sim drives: done");
    println!("porter-sim drives: {summary}");
    Ok(())
}
