//! The protocol's parameters from porter's configuration (`[can]` of porter.toml).

use porter_config::{CanDrive, Config, SdoType};

use crate::frame::NodeId;
use crate::master::{DriveSetup, MasterConfig, VendorWrite};
use crate::od::ObjAddr;
use crate::scaling::{Axis, DriveParams, ImuParams, ParamsError, ProtocolParams};
use crate::sdo::SdoData;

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

/// What canio's boot writes to a drive besides porter's layout (the configuration validated
/// the ranges: `Config::validate`).
fn drive_setup(d: &CanDrive) -> DriveSetup {
    // Per mille of the rated torque, as the drive's objects hold it.
    let permille = |x: f64| (x / d.rated_torque_nm * 1000.0).round();
    DriveSetup {
        interpolation_period: d.interpolation_period,
        max_torque_permille: d.max_torque_nm.map(|t| permille(t) as u16),
        torque_slope_permille_s: d.torque_slope_nm_s.map(|t| permille(t) as u32),
        vendor: d
            .sdo
            .iter()
            .map(|w| VendorWrite {
                addr: ObjAddr::new(w.index, w.sub),
                data: match w.data_type {
                    SdoType::U8 | SdoType::I8 => SdoData::u8(w.value as u8),
                    SdoType::U16 | SdoType::I16 => SdoData::u16(w.value as u16),
                    SdoType::U32 | SdoType::I32 => SdoData::u32(w.value as u32),
                },
            })
            .collect(),
    }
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
        drives: [
            drive_setup(&c.wheel_left),
            drive_setup(&c.wheel_right),
            drive_setup(&c.posture),
        ],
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
/// reads, writes and maps on it (`eds::Dictionary::check_boot`), the drive's vendor writes
/// (`[[can.<drive>.sdo]]`) included. Returns the nodes checked: (key, file, objects in the
/// file).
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
        let steps = boot_sequence(&params, &master, kind);
        dict.check_boot(&steps, &porter_maps(kind)).map_err(|e| {
            // A vendor write's object: name its entry of the table.
            let vendor = match kind {
                NodeKind::Drive(axis) => master.drives[axis.index()]
                    .vendor
                    .iter()
                    .position(|v| v.addr == e.addr)
                    .map(|k| {
                        let table = key.trim_end_matches(".eds");
                        format!(" ({table}.sdo[{k}])")
                    }),
                _ => None,
            };
            fail(format!(
                "{e}{} (can.configure = \"{}\")",
                vendor.unwrap_or_default(),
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

    fn shipped() -> porter_config::Config {
        porter_config::Config::load(Path::new(porter_config::SHIPPED_CONFIG)).unwrap()
    }

    #[test]
    fn vendor_writes_and_cst_objects_convert_to_the_drives_objects() {
        use porter_config::{SdoType, SdoWrite};
        let mut cfg = shipped();
        cfg.can.posture.torque_slope_nm_s = Some(40.0);
        cfg.can.wheel_left.sdo = vec![
            SdoWrite {
                index: 0x2000,
                sub: 0,
                data_type: SdoType::U16,
                value: 2500,
            },
            SdoWrite {
                index: 0x3000,
                sub: 7,
                data_type: SdoType::I16,
                value: -2,
            },
        ];
        let (_, m) = super::from_config(&cfg).unwrap();
        assert_eq!(m.drives[2].torque_slope_permille_s, Some(2000));
        assert_eq!(m.drives[2].max_torque_permille, Some(603));
        let v = &m.drives[0].vendor;
        assert_eq!(v[0].addr, crate::od::ObjAddr::new(0x2000, 0));
        assert_eq!(v[0].data, crate::sdo::SdoData::u16(2500));
        assert_eq!(v[1].data, crate::sdo::SdoData::i16(-2));
        assert!(m.drives[1].vendor.is_empty());
    }

    /// porter's drive EDS without the sections whose names start with one of `drop`, in a
    /// scratch directory; returns the directory.
    fn eds_without(name: &str, drop: &[&str]) -> std::path::PathBuf {
        let dir = std::env::temp_dir().join(format!("porter-eds-{name}-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let mut out = String::new();
        let mut keep = true;
        for line in crate::eds::generate(crate::eds::Device::Drive).lines() {
            if line.starts_with('[') {
                keep = !drop.iter().any(|d| line[1..].starts_with(d));
            }
            if keep {
                out.push_str(line);
                out.push('\n');
            }
        }
        std::fs::write(dir.join("drive.eds"), out).unwrap();
        dir
    }

    #[test]
    fn the_eds_check_covers_the_vendor_writes_and_not_an_absent_name() {
        use porter_config::{SdoType, SdoWrite};
        let dir = eds_without("vendor", &["1008]", "2000]"]);
        let mut cfg = shipped();
        cfg.can.wheel_left.eds = Some("drive.eds".into());
        // 0x1008 is optional: a drive without it passes.
        let checked = super::check_eds(&cfg, &dir).unwrap();
        assert_eq!(checked.len(), 1);
        cfg.can.wheel_left.sdo = vec![SdoWrite {
            index: 0x2000,
            sub: 0,
            data_type: SdoType::U16,
            value: 1,
        }];
        let e = super::check_eds(&cfg, &dir).unwrap_err().to_string();
        assert!(
            e.contains(
                "0x2000:00: canio's boot uses it; it is not in the EDS (can.wheel_left.sdo[0])"
            ),
            "{e}"
        );
        // Written with the length of its type.
        let dir = eds_without("length", &[]);
        cfg.can.wheel_left.sdo[0].data_type = SdoType::U32;
        let e = super::check_eds(&cfg, &dir).unwrap_err().to_string();
        assert!(
            e.contains("canio writes 4 bytes; the EDS has DataType=0x0006"),
            "{e}"
        );
        // The CST objects are checked like porter's others.
        let dir = eds_without("cst", &["6072]"]);
        cfg.can.wheel_left.sdo.clear();
        let e = super::check_eds(&cfg, &dir).unwrap_err().to_string();
        assert!(e.contains("0x6072:00: canio's boot uses it"), "{e}");
        for name in ["vendor", "length", "cst"] {
            let dir =
                std::env::temp_dir().join(format!("porter-eds-{name}-{}", std::process::id()));
            let _ = std::fs::remove_dir_all(dir);
        }
    }
}
