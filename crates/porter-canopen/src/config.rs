//! The protocol's parameters from porter's configuration (`[can]` of porter.toml).

use porter_config::{CanDrive, Config};

use crate::frame::NodeId;
use crate::master::MasterConfig;
use crate::scaling::{Axis, DriveParams, ImuParams, ParamsError, ProtocolParams};

/// Why the configuration does not make a runnable protocol.
#[derive(Debug, thiserror::Error)]
pub enum FromConfigError {
    #[error("{key}: {reason}")]
    Invalid { key: &'static str, reason: String },
    #[error("can: {0}")]
    Params(#[from] ParamsError),
}

fn node(key: &'static str, id: u8) -> Result<NodeId, FromConfigError> {
    NodeId::new(id).ok_or(FromConfigError::Invalid {
        key,
        reason: format!("a CANopen node id is 1..=127, got {id}"),
    })
}

fn drive(key: &'static str, d: &CanDrive) -> Result<DriveParams, FromConfigError> {
    Ok(DriveParams {
        node: node(key, d.node_id)?,
        // 0x6076 is in mN·m.
        rated_torque_mnm: (d.rated_torque_nm * 1000.0).round() as u32,
        counts_per_rev: d.counts_per_rev,
    })
}

/// [`ProtocolParams`] and [`MasterConfig`] from a validated configuration.
pub fn from_config(cfg: &Config) -> Result<(ProtocolParams, MasterConfig), FromConfigError> {
    let c = &cfg.can;
    let p = ProtocolParams {
        master_node: node("can.master_node_id", c.master_node_id)?,
        drives: [
            drive("can.wheel_left.node_id", &c.wheel_left)?,
            drive("can.wheel_right.node_id", &c.wheel_right)?,
            drive("can.posture.node_id", &c.posture)?,
        ],
        imu: ImuParams {
            node: node("can.imu.node_id", c.imu.node_id)?,
            rate_lsb_rad_s: c.imu.rate_lsb_rad_s,
            accel_lsb_m_s2: c.imu.accel_lsb_m_s2,
        },
        bitrate: c.bitrate,
        sync_period_us: cfg.sync_period_us(),
        master_heartbeat_ms: c.master_heartbeat_ms,
        node_heartbeat_ms: c.node_heartbeat_ms,
        drive_heartbeat_consumer_ms: c.drive_heartbeat_consumer_ms,
        drive_rpdo_timeout_ms: c.drive_rpdo_timeout_ms,
    };
    p.validate()?;
    let m = MasterConfig {
        bootup_wait_ms: c.bootup_wait_ms,
        sdo_timeout_ms: c.sdo_timeout_ms,
        sdo_retries: c.sdo_retries,
        boot_timeout_ms: c.boot_timeout_ms,
        node_heartbeat_timeout_ms: c.node_heartbeat_timeout_ms,
        command_stale_cycles: c.command_stale_cycles,
        tpdo_missing_cycles: c.tpdo_missing_cycles,
        fault_reset_timeout_cycles: c.fault_reset_timeout_cycles,
        configure: c.configure,
    };
    Ok((p, m))
}

/// A `[can.<node>] eds` the boot cannot work with, or cannot be read.
#[derive(Debug, thiserror::Error)]
#[error("{key} = {path:?}: {reason}")]
pub struct EdsCheckError {
    pub key: &'static str,
    pub path: std::path::PathBuf,
    pub reason: String,
}

/// Each node's EDS named in `[can.*]` (relative to `config_dir`) against what canio's boot
/// reads, writes and maps on it (`eds::Dictionary::check_boot`). Returns the nodes checked:
/// (key, file, objects in the file).
pub fn check_eds(
    cfg: &Config,
    config_dir: &std::path::Path,
) -> Result<Vec<(&'static str, std::path::PathBuf, usize)>, EdsCheckError> {
    use crate::eds::{Dictionary, porter_maps};
    use crate::master::boot_sequence;
    use crate::scaling::NodeKind;
    let (params, master) = from_config(cfg).map_err(|e| EdsCheckError {
        key: "can",
        path: config_dir.to_owned(),
        reason: e.to_string(),
    })?;
    let c = &cfg.can;
    let nodes = [
        (
            "can.wheel_left.eds",
            c.wheel_left.eds.as_ref(),
            NodeKind::Drive(Axis::WheelLeft),
        ),
        (
            "can.wheel_right.eds",
            c.wheel_right.eds.as_ref(),
            NodeKind::Drive(Axis::WheelRight),
        ),
        (
            "can.posture.eds",
            c.posture.eds.as_ref(),
            NodeKind::Drive(Axis::Posture),
        ),
        ("can.imu.eds", c.imu.eds.as_ref(), NodeKind::Imu),
    ];
    let mut checked = Vec::new();
    for (key, file, kind) in nodes {
        let Some(file) = file else { continue };
        let path = config_dir.join(file);
        let fail = |reason: String| EdsCheckError {
            key,
            path: path.clone(),
            reason,
        };
        let text = std::fs::read_to_string(&path).map_err(|e| fail(format!("cannot read: {e}")))?;
        let dict = Dictionary::parse(&text).map_err(|e| fail(format!("not an EDS: {e}")))?;
        let steps = boot_sequence(&params, kind, master.configure);
        dict.check_boot(&steps, &porter_maps(kind)).map_err(|e| {
            fail(format!(
                "{e} (can.configure = \"{}\")",
                master.configure.name()
            ))
        })?;
        checked.push((key, path, dict.len()));
    }
    Ok(checked)
}

#[cfg(test)]
mod tests {
    use std::path::Path;

    #[test]
    fn shipped_config_is_the_protocol_default() {
        let cfg = porter_config::Config::load(
            &Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/porter.toml"),
        )
        .unwrap();
        let (p, m) = super::from_config(&cfg).unwrap();
        assert_eq!(p, crate::ProtocolParams::default());
        assert_eq!(m, crate::MasterConfig::default());
    }
}
