//! `porter-sim drives`: the drives and the IMU emulated on a (v)can interface.

use std::time::Duration;

use anyhow::Context;
use porter_canopen::PowerOnMapping;
use porter_sim::drives;
use porter_simrobot::bus_sim::SimulatedRobot;
use porter_simrobot::inject::{self, InjectSpec};

use super::UsageError;

pub fn drives_args(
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

/// `--power-on-mapping`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum PowerOnMappingArg {
    /// porter's layout (docs/can-protocol.md).
    Porter,
    /// Another vendor's factory mapping (porter_canopen::PowerOnMapping::VENDOR).
    Vendor,
}

/// How the emulated devices hold their PDO mapping.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MappingOptions {
    pub power_on: PowerOnMappingArg,
    pub locked: bool,
}

pub fn run_drives(
    cfg: &porter_config::Config,
    iface: Option<String>,
    specs: &[InjectSpec],
    duration: Option<Duration>,
    mapping: MappingOptions,
) -> anyhow::Result<()> {
    let (params, _) = porter_canopen::config::from_config(cfg).context("the [can] section")?;
    let schedule = inject::schedule(specs, &params).map_err(|e| UsageError(e.to_string()))?;
    let iface = iface.unwrap_or_else(|| cfg.can.interface.clone());
    let power_on = match mapping.power_on {
        PowerOnMappingArg::Porter => PowerOnMapping::PORTER,
        PowerOnMappingArg::Vendor => PowerOnMapping::VENDOR,
    };
    let robot = SimulatedRobot::new(params, cfg.robot, cfg.plant, schedule)
        .with_mapping(power_on, mapping.locked);
    tracing::info!(
        power_on_mapping = ?mapping.power_on,
        locked_mapping = mapping.locked,
        "PDO mapping of the emulated devices"
    );
    // $PORTER_IOX2_ROOT, else ipc.root of the configuration (the installed robot PC's).
    let ipc = porter_topics::IpcConfig::resolve_or(None, Some(&cfg.ipc.root))?;
    let summary = drives::run_with_ipc(robot, &iface, duration, &ipc, &cfg.realtime.sim)?;
    tracing::info!(%summary, "porter-sim drives: done");
    println!("porter-sim drives: {summary}");
    Ok(())
}
