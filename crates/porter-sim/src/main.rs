//! `porter-sim`: the simulated robot. `porter-sim paper` reproduces the paper's figures (on the
//! paper's ideal plant, or `--plant full` on the whole robot with every process's core
//! in-process); `porter-sim drives` emulates the drives and the IMU on a (v)can interface;
//! `porter-sim scenario` plays a scenario through a running stack and records it;
//! `porter-sim up` starts the whole stack on a (v)can interface (and plays a scenario).
//!
//! Exit codes: 0 done (also on SIGTERM / SIGINT), 1 failure (configuration, CAN interface),
//! 2 bad command line (clap's own errors, a bad `--inject` spec or `--duration`).

mod commands;

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand, ValueEnum};
use porter_simrobot::scenario::LiveScenario;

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
pub(crate) enum Plant {
    /// The paper's assumptions: (6) for roll, ω = ω_ref[k−1], v = v_ref.
    Ideal,
    /// The whole robot (pitch, yaw, roll (27), sensors with noise and quantisation) behind the
    /// emulated drives, with canio's, the estimator's, control's and the MPC node's cores
    /// in-process on a simulated clock (deterministic).
    Full,
}

#[derive(Clone, Copy, PartialEq, Eq, ValueEnum)]
pub(crate) enum PayloadDesignArg {
    /// Identify the bag, plan with it once confident, the heaviest bag until then.
    Adaptive,
    /// Always the heaviest bag allowed (payload.max_mass).
    Robust,
    /// Always the empty upper body (the paper's MPC).
    Nominal,
}

impl PayloadDesignArg {
    pub(crate) fn design(self) -> porter_config::PayloadDesign {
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
    Paper(commands::paper::PaperArgs),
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
        /// The drives' PDO mapping at power-on: porter's layout, or another vendor's factory
        /// mapping that canio must rewrite (can.configure = "write").
        #[arg(long, value_enum, default_value = "porter")]
        power_on_mapping: commands::drives::PowerOnMappingArg,
        /// The drives and the IMU refuse any change of their PDO mapping (configured once and
        /// locked; canio needs can.configure = "verify").
        #[arg(long)]
        locked_mapping: bool,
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

use commands::UsageError;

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
        } => Some(commands::drives::drives_args(inject, *duration)?),
        _ => None,
    };
    let (cfg, path) = porter_config::load(cli.config.as_deref())?;
    tracing::info!(config = %path.display(), "configuration loaded");
    match cli.command {
        Command::Drives {
            iface,
            power_on_mapping,
            locked_mapping,
            ..
        } => {
            let (specs, duration) = drives_args.unwrap_or_default();
            let mapping = commands::drives::MappingOptions {
                power_on: power_on_mapping,
                locked: locked_mapping,
            };
            commands::drives::run_drives(&cfg, iface, &specs, duration, mapping)
        }
        Command::Paper(args) => commands::paper::run(cfg, args),
        Command::Scenario {
            scenario,
            out,
            iox2_root,
            ready_timeout,
        } => {
            let ipc =
                porter_topics::IpcConfig::resolve_or(iox2_root.as_deref(), Some(&cfg.ipc.root))?;
            let timeout = commands::positive_seconds("--ready-timeout", ready_timeout)?;
            commands::live::run_live(&cfg, &ipc, scenario, &out, timeout)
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
            commands::motion::run_motion(&ipc, v_ref, omega_refc)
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
            let timeout = commands::positive_seconds("--ready-timeout", ready_timeout)?;
            let iface = iface.unwrap_or_else(|| cfg.can.interface.clone());
            commands::up::run_up(&cfg, &path, &ipc, &iface, scenario, &out, timeout)
        }
    }
}
