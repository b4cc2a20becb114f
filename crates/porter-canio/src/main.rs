//! porter-canio: the only process on the CAN bus. CANopen master (NMT, SYNC at the control
//! rate, RPDOs, TPDO decode, heartbeats, EMCY); publishes one `SensorFrame` per SYNC cycle and
//! a `DriveStatus` at a lower rate; sends the latest `ActuatorCommand`; quick-stops the drives
//! on its own when that command is stale or disabled, a drive faults, a node is lost, the bus
//! fails or the safety state says EMERGENCY. See docs/canio.md.
//!
//! Exit codes: 0 after SIGTERM / SIGINT (quick stop sent, last DriveStatus published);
//! 1 on a start-up or fatal error (bad config, missing interface, IPC), with the reason on
//! stderr; 2 on a bad command line.

mod shell;

use std::process::ExitCode;

use anyhow::Context;
use clap::Parser;
use porter_canbus::{CanBus, OpenError};
use porter_canio::CanioCore;
use porter_topics::{ACTUATOR_COMMAND, DRIVE_STATUS, IpcNode, SAFETY_STATE, SENSOR_FRAME, process};

/// porter's CAN bus process (CANopen master, SYNC producer, sensor frames, drive status).
#[derive(Debug, Parser)]
#[command(name = "porter-canio", version)]
struct Cli {
    #[command(flatten)]
    common: porter_proc::ProcessArgs,
    /// CAN interface to open, overriding `can.interface` (e.g. vcan0).
    #[arg(long, value_name = "IFACE")]
    iface: Option<String>,
    /// Start even when the interface does not exist yet, and open it when it appears
    /// (default: exit 1 at once).
    #[arg(long)]
    wait_for_iface: bool,
    /// Quick-stop while no fresh porter/safety_state arrives (from start-up on). Without it a
    /// safety state is obeyed when present (EMERGENCY → quick stop) but not required.
    #[arg(long)]
    require_safety_state: bool,
    /// Print the interface it would open (`--iface`, else `can.interface`) and `can.bitrate`
    /// after validating the configuration, and exit 0: the CAN bring-up unit asks this, so the
    /// link is configured in one place.
    #[arg(long)]
    print_link: bool,
}

fn main() -> ExitCode {
    porter_proc::main("porter-canio", || run(Cli::parse()))
}

fn run(cli: Cli) -> anyhow::Result<()> {
    if cli.print_link {
        let (cfg, _) = cli.common.load_config()?;
        let iface = cli.iface.unwrap_or(cfg.can.interface);
        println!("{iface} {}", cfg.can.bitrate);
        return Ok(());
    }
    let (cfg, path) = cli.common.load_config()?;
    let iface = cli.iface.unwrap_or_else(|| cfg.can.interface.clone());
    let core = CanioCore::from_config(&cfg, cli.require_safety_state)
        .with_context(|| format!("{}", path.display()))?;
    // The nodes' EDS named in [can.*]: a device the boot cannot configure is a configuration
    // error, before the bus is opened.
    let config_dir = path.parent().unwrap_or(std::path::Path::new("."));
    for (key, file, objects) in porter_canopen::config::check_eds(&cfg, config_dir)
        .with_context(|| format!("{}", path.display()))?
    {
        tracing::info!(key, file = %file.display(), objects, "EDS checked against the boot");
    }
    let bus = match CanBus::open_counting_drops(&iface) {
        Ok(bus) => Some(bus),
        Err(OpenError::NoSuchInterface { .. }) if cli.wait_for_iface => None,
        Err(e) => return Err(e.into()),
    };
    let ipc = IpcNode::open(process::CANIO, &cli.common.ipc()?)?;
    let ports = shell::Ports {
        sensor: ipc.publisher(SENSOR_FRAME)?,
        status: ipc.publisher(DRIVE_STATUS)?,
        command: ipc.subscriber(ACTUATOR_COMMAND)?,
        safety: ipc.subscriber(SAFETY_STATE)?,
    };
    // Real-time from here on: the start-up above ran at the normal scheduler.
    porter_proc::realtime::enter(process::CANIO, &cfg);
    tracing::info!(
        iface = %iface,
        config = %path.display(),
        sync_hz = cfg.can.control_rate_hz,
        status_every_cycles = core.config().status_every_cycles,
        require_safety_state = cli.require_safety_state,
        configure = cfg.can.configure.name(),
        "canio started"
    );
    shell::run(core, &ports, bus, &iface)
}
