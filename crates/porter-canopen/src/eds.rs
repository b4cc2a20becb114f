//! The electronic data sheets (CiA 306 EDS) of porter's emulated devices: every object the
//! emulated drive and IMU serve by SDO, with its data type, access, PDO mappability and default,
//! as the tools of the field read it (CANopen configuration tools, python-canopen's
//! `import_od`, lely-core's `dcfgen`).
//!
//! `config/eds/porter-drive.eds` and `config/eds/porter-imu.eds` are [`generate`]'s output; a
//! test keeps the files equal to it (`PORTER_UPDATE_EDS=1 cargo test -p porter-canopen --test
//! eds` rewrites them), parses them with an INI parser of its own and checks every object
//! against what the emulated devices answer by SDO (and that they answer nothing else).
//! The objects below are the devices' object dictionary in one place: [`crate::drive`],
//! [`crate::imu`] and [`crate::device`] implement them; `drive_object_bits` / `imu_object_bits`
//! there say which ones map.
//!
//! The other way round, [`Dictionary::parse`] reads any device's EDS (a vendor's, named in
//! `[can.<node>] eds`), and [`Dictionary::check_boot`] tells, before canio opens the bus,
//! whether every object its boot reads, writes or maps exists there with the right length,
//! access and mappability.

use core::fmt::Write as _;
use std::collections::BTreeMap;

use crate::mapping::{Direction, MapEntry};
use crate::master::SdoStep;
/// porter's PDO layout of a node kind, what [`Dictionary::check_boot`] checks the mapping of.
pub use crate::master::porter_maps;
use crate::od::{self, ObjAddr};

/// CiA 301 data types the devices use (the EDS `DataType` codes).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DataType {
    I8,
    I16,
    I32,
    U8,
    U16,
    U32,
    /// VISIBLE_STRING: any length (longer than 4 bytes: segmented SDO).
    VisibleString,
}

impl DataType {
    /// CiA 301 table 44 index.
    pub const fn code(self) -> u16 {
        match self {
            Self::I8 => 0x0002,
            Self::I16 => 0x0003,
            Self::I32 => 0x0004,
            Self::U8 => 0x0005,
            Self::U16 => 0x0006,
            Self::U32 => 0x0007,
            Self::VisibleString => 0x0009,
        }
    }

    /// The length in bytes of an integer type; `None` for a string.
    pub const fn bytes(self) -> Option<u8> {
        match self {
            Self::I8 | Self::U8 => Some(1),
            Self::I16 | Self::U16 => Some(2),
            Self::I32 | Self::U32 => Some(4),
            Self::VisibleString => None,
        }
    }

    pub const fn from_code(code: u16) -> Option<Self> {
        Some(match code {
            0x0002 => Self::I8,
            0x0003 => Self::I16,
            0x0004 => Self::I32,
            0x0005 => Self::U8,
            0x0006 => Self::U16,
            0x0007 => Self::U32,
            0x0009 => Self::VisibleString,
            _ => return None,
        })
    }
}

/// EDS `AccessType`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Access {
    Ro,
    Rw,
    /// Read only and never changes (the identity strings).
    Const,
}

impl Access {
    pub const fn name(self) -> &'static str {
        match self {
            Self::Ro => "ro",
            Self::Rw => "rw",
            Self::Const => "const",
        }
    }
}

/// An EDS `DefaultValue`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DefaultValue {
    Value(i64),
    /// `$NODEID+value` (the predefined connection set's COB-IDs).
    NodeIdPlus(u32),
    /// A VISIBLE_STRING.
    Text(&'static str),
}

/// One sub-index (a VAR object is its sub 0).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Sub {
    pub sub: u8,
    pub name: &'static str,
    pub data_type: DataType,
    pub access: Access,
    /// The direction it maps into, if it is mappable.
    pub pdo: Option<Direction>,
    /// None where the value comes from the configuration (the rated torque, the encoder).
    pub default: Option<DefaultValue>,
}

/// EDS `ObjectType`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ObjectType {
    Var,
    Array,
    Record,
}

impl ObjectType {
    pub const fn code(self) -> u8 {
        match self {
            Self::Var => 0x7,
            Self::Array => 0x8,
            Self::Record => 0x9,
        }
    }
}

/// One object of a device's dictionary.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Object {
    pub index: u16,
    pub name: &'static str,
    pub object_type: ObjectType,
    pub subs: Vec<Sub>,
}

/// Which emulated device.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Device {
    Drive,
    Imu,
}

impl Device {
    pub const fn file_name(self) -> &'static str {
        match self {
            Self::Drive => "porter-drive.eds",
            Self::Imu => "porter-imu.eds",
        }
    }
}

const fn sub(sub: u8, name: &'static str, data_type: DataType, access: Access) -> Sub {
    Sub {
        sub,
        name,
        data_type,
        access,
        pdo: None,
        default: None,
    }
}

const fn with(s: Sub, default: i64) -> Sub {
    Sub {
        default: Some(DefaultValue::Value(default)),
        ..s
    }
}

const fn mapped(s: Sub, dir: Direction) -> Sub {
    Sub {
        pdo: Some(dir),
        ..s
    }
}

fn var(index: u16, name: &'static str, s: Sub) -> Object {
    Object {
        index,
        name,
        object_type: ObjectType::Var,
        subs: vec![Sub { sub: 0, name, ..s }],
    }
}

fn compound(index: u16, name: &'static str, object_type: ObjectType, subs: Vec<Sub>) -> Object {
    Object {
        index,
        name,
        object_type,
        subs,
    }
}

fn highest(n: u8, access: Access) -> Sub {
    with(
        sub(0, "Highest sub-index supported", DataType::U8, access),
        i64::from(n),
    )
}

/// A PDO communication parameter: COB-ID and transmission type (and, for an RPDO, the event
/// timer sub 5, the deadline monitoring of CiA 301 v4.2).
fn pdo_comm(index: u16, name: &'static str, cob: u32, rpdo: bool) -> Object {
    let mut subs = vec![
        highest(if rpdo { 5 } else { 2 }, Access::Ro),
        Sub {
            default: Some(DefaultValue::NodeIdPlus(cob)),
            ..sub(1, "COB-ID", DataType::U32, Access::Rw)
        },
        with(
            sub(2, "Transmission type", DataType::U8, Access::Rw),
            i64::from(od::TRANSMISSION_SYNC_EVERY),
        ),
    ];
    if rpdo {
        subs.push(with(sub(5, "Event timer", DataType::U16, Access::Rw), 0));
    }
    compound(index, name, ObjectType::Record, subs)
}

/// A PDO mapping parameter with its power-on entries, room for 8.
fn pdo_map(index: u16, name: &'static str, entries: &[u32]) -> Object {
    const NAMES: [&str; 8] = [
        "Mapped object 1",
        "Mapped object 2",
        "Mapped object 3",
        "Mapped object 4",
        "Mapped object 5",
        "Mapped object 6",
        "Mapped object 7",
        "Mapped object 8",
    ];
    let mut subs = vec![with(
        sub(0, "Number of mapped objects", DataType::U8, Access::Rw),
        entries.len() as i64,
    )];
    for (i, name) in NAMES.iter().enumerate() {
        let e = entries.get(i).copied().unwrap_or(0);
        subs.push(with(
            sub(i as u8 + 1, name, DataType::U32, Access::Rw),
            i64::from(e),
        ));
    }
    compound(index, name, ObjectType::Record, subs)
}

/// The communication objects both devices have.
fn communication(device: Device) -> Vec<Object> {
    let device_type = match device {
        Device::Drive => od::DEVICE_TYPE_SERVO_DRIVE,
        Device::Imu => od::DEVICE_TYPE_IMU,
    };
    let name = match device {
        Device::Drive => od::DRIVE_DEVICE_NAME,
        Device::Imu => od::IMU_DEVICE_NAME,
    };
    let text = |default| Sub {
        default,
        ..sub(0, "", DataType::VisibleString, Access::Const)
    };
    let mut v = vec![
        var(
            od::DEVICE_TYPE,
            "Device type",
            with(
                sub(0, "", DataType::U32, Access::Ro),
                i64::from(device_type),
            ),
        ),
        var(
            od::ERROR_REGISTER,
            "Error register",
            with(sub(0, "", DataType::U8, Access::Ro), 0),
        ),
        var(
            od::DEVICE_NAME,
            "Manufacturer device name",
            text(Some(DefaultValue::Text(name))),
        ),
        var(
            od::HARDWARE_VERSION,
            "Manufacturer hardware version",
            text(Some(DefaultValue::Text(od::EMULATED_HARDWARE_VERSION))),
        ),
        // No default: it changes with every release of porter.
        var(
            od::SOFTWARE_VERSION,
            "Manufacturer software version",
            text(None),
        ),
        compound(
            od::CONSUMER_HEARTBEAT_TIME,
            "Consumer heartbeat time",
            ObjectType::Array,
            vec![
                highest(1, Access::Ro),
                with(
                    sub(1, "Consumer heartbeat time 1", DataType::U32, Access::Rw),
                    0,
                ),
            ],
        ),
        var(
            od::PRODUCER_HEARTBEAT_TIME,
            "Producer heartbeat time",
            with(sub(0, "", DataType::U16, Access::Rw), 0),
        ),
        compound(
            od::IDENTITY,
            "Identity object",
            ObjectType::Record,
            vec![
                highest(1, Access::Ro),
                with(sub(1, "Vendor-ID", DataType::U32, Access::Ro), 0),
            ],
        ),
        compound(
            od::ERROR_BEHAVIOUR,
            "Error behaviour",
            ObjectType::Array,
            vec![
                highest(1, Access::Ro),
                with(sub(1, "Communication error", DataType::U8, Access::Rw), 0),
            ],
        ),
    ];
    if device == Device::Drive {
        v.push(pdo_comm(
            od::RPDO1_COMM,
            "RPDO1 communication parameter",
            0x200,
            true,
        ));
        v.push(pdo_map(
            od::RPDO1_MAP,
            "RPDO1 mapping parameter",
            &od::DRIVE_RPDO1_MAP,
        ));
    }
    v.push(pdo_comm(
        od::TPDO1_COMM,
        "TPDO1 communication parameter",
        0x180,
        false,
    ));
    v.push(pdo_comm(
        od::TPDO2_COMM,
        "TPDO2 communication parameter",
        0x280,
        false,
    ));
    let (t1, t2): (&[u32], &[u32]) = match device {
        Device::Drive => (&od::DRIVE_TPDO1_MAP, &od::DRIVE_TPDO2_MAP),
        Device::Imu => (&od::IMU_TPDO1_MAP, &od::IMU_TPDO2_MAP),
    };
    v.push(pdo_map(od::TPDO1_MAP, "TPDO1 mapping parameter", t1));
    v.push(pdo_map(od::TPDO2_MAP, "TPDO2 mapping parameter", t2));
    v
}

/// Every object of `device`, in index order.
pub fn objects(device: Device) -> Vec<Object> {
    use Access::{Ro, Rw};
    use DataType::{I8, I16, I32, U8, U16, U32};
    use Direction::{Receive, Transmit};
    let mut v = communication(device);
    match device {
        Device::Drive => v.extend([
            var(
                od::ABORT_CONNECTION_OPTION,
                "Abort connection option code",
                with(sub(0, "", I16, Rw), i64::from(od::ABORT_CONNECTION_FAULT)),
            ),
            var(
                od::CONTROLWORD,
                "Controlword",
                mapped(with(sub(0, "", DataType::U16, Rw), 0), Receive),
            ),
            var(
                od::STATUSWORD,
                "Statusword",
                mapped(sub(0, "", DataType::U16, Ro), Transmit),
            ),
            var(
                od::QUICK_STOP_OPTION,
                "Quick stop option code",
                with(sub(0, "", I16, Rw), 2),
            ),
            var(
                od::MODES_OF_OPERATION,
                "Modes of operation",
                with(sub(0, "", I8, Rw), 0),
            ),
            var(
                od::MODES_OF_OPERATION_DISPLAY,
                "Modes of operation display",
                mapped(sub(0, "", I8, Ro), Transmit),
            ),
            var(
                od::POSITION_ACTUAL,
                "Position actual value",
                mapped(sub(0, "", I32, Ro), Transmit),
            ),
            var(
                od::VELOCITY_ACTUAL,
                "Velocity actual value",
                mapped(sub(0, "", I32, Ro), Transmit),
            ),
            var(
                od::TARGET_TORQUE,
                "Target torque",
                mapped(with(sub(0, "", I16, Rw), 0), Receive),
            ),
            var(od::RATED_TORQUE, "Motor rated torque", sub(0, "", U32, Ro)),
            var(
                od::TORQUE_ACTUAL,
                "Torque actual value",
                mapped(sub(0, "", I16, Ro), Transmit),
            ),
            compound(
                od::POSITION_ENCODER_RESOLUTION,
                "Position encoder resolution",
                ObjectType::Array,
                vec![
                    highest(2, Ro),
                    sub(1, "Encoder increments", U32, Ro),
                    with(sub(2, "Motor revolutions", U32, Ro), 1),
                ],
            ),
            var(
                od::MAX_TORQUE,
                "Max torque",
                with(
                    sub(0, "", U16, Rw),
                    i64::from(crate::drive::POWER_ON_MAX_TORQUE),
                ),
            ),
            var(
                od::TORQUE_SLOPE,
                "Torque slope",
                with(
                    sub(0, "", U32, Rw),
                    i64::from(crate::drive::NO_TORQUE_SLOPE),
                ),
            ),
            compound(
                od::INTERPOLATION_TIME_PERIOD,
                "Interpolation time period",
                ObjectType::Record,
                vec![
                    highest(2, Ro),
                    with(
                        sub(1, "Interpolation time period value", U8, Rw),
                        i64::from(crate::drive::POWER_ON_INTERPOLATION_PERIOD.0),
                    ),
                    with(
                        sub(2, "Interpolation time index", I8, Rw),
                        i64::from(crate::drive::POWER_ON_INTERPOLATION_PERIOD.1),
                    ),
                ],
            ),
            var(
                od::QUICK_STOP_DAMPING,
                "Quick stop damping",
                with(sub(0, "", U16, Rw), 1000),
            ),
        ]),
        Device::Imu => {
            for (index, name) in [
                (od::IMU_ANGULAR_RATE, "Angular rate"),
                (od::IMU_ACCELERATION, "Acceleration"),
            ] {
                let axis = |k: u8, n| mapped(sub(k, n, I16, Ro), Transmit);
                v.push(compound(
                    index,
                    name,
                    ObjectType::Array,
                    vec![highest(3, Ro), axis(1, "x"), axis(2, "y"), axis(3, "z")],
                ));
            }
        }
    }
    v.sort_by_key(|o| o.index);
    v
}

fn default_text(d: DefaultValue) -> String {
    match d {
        DefaultValue::Value(v) if v < 0 => v.to_string(),
        DefaultValue::Value(v) if v > 9 => format!("0x{v:X}"),
        DefaultValue::Value(v) => v.to_string(),
        DefaultValue::NodeIdPlus(base) => format!("$NODEID+0x{base:X}"),
        DefaultValue::Text(t) => t.to_owned(),
    }
}

fn write_sub(out: &mut String, section: &str, name: &str, s: &Sub) {
    let _ = writeln!(out, "[{section}]");
    let _ = writeln!(out, "ParameterName={name}");
    let _ = writeln!(out, "ObjectType=0x7");
    let _ = writeln!(out, "DataType=0x{:04X}", s.data_type.code());
    let _ = writeln!(out, "AccessType={}", s.access.name());
    if let Some(d) = s.default {
        let _ = writeln!(out, "DefaultValue={}", default_text(d));
    }
    let _ = writeln!(out, "PDOMapping={}", u8::from(s.pdo.is_some()));
    out.push('\n');
}

/// The EDS text of `device` (CiA 306 v1.3 layout, DOS-free: `\n` line ends).
pub fn generate(device: Device) -> String {
    let objs = objects(device);
    let mut out = String::new();
    let (product, rx, tx) = match device {
        Device::Drive => (
            "porter emulated CiA 402 drive (cyclic synchronous torque)",
            1,
            2,
        ),
        Device::Imu => ("porter emulated IMU (angular rate, acceleration)", 0, 2),
    };
    let _ = writeln!(
        out,
        "; {product}: the device `porter-sim drives` emulates on the bus.\n\
         ; Generated by porter_canopen::eds::generate; do not edit (PORTER_UPDATE_EDS=1 cargo test\n\
         ; -p porter-canopen --test eds rewrites it). docs/can-protocol.md describes the protocol.\n"
    );
    let _ = writeln!(
        out,
        "[FileInfo]\nFileName={}\nFileVersion=1\nFileRevision=0\nEDSVersion=4.0\n\
         Description={product}\nCreatedBy=porter_canopen::eds\n",
        device.file_name()
    );
    let _ = writeln!(
        out,
        "[DeviceInfo]\nVendorName=porter\nVendorNumber=0x0\nProductName={product}\n\
         BaudRate_10=0\nBaudRate_20=0\nBaudRate_50=0\nBaudRate_125=0\nBaudRate_250=0\n\
         BaudRate_500=0\nBaudRate_800=0\nBaudRate_1000=1\nSimpleBootUpMaster=0\n\
         SimpleBootUpSlave=1\nGranularity=8\nDynamicChannelsSupported=0\nGroupMessaging=0\n\
         NrOfRXPDO={rx}\nNrOfTXPDO={tx}\nLSS_Supported=0\n"
    );
    let _ = writeln!(
        out,
        "[DummyUsage]\nDummy0001=0\nDummy0002=0\nDummy0003=0\nDummy0004=0\nDummy0005=0\n\
         Dummy0006=0\nDummy0007=0\n"
    );
    let mandatory = [od::DEVICE_TYPE, od::ERROR_REGISTER, od::IDENTITY];
    let manufacturer = |i: u16| (0x2000..0x6000).contains(&i);
    let groups: [(&str, Vec<u16>); 3] = [
        ("MandatoryObjects", mandatory.to_vec()),
        (
            "OptionalObjects",
            objs.iter()
                .map(|o| o.index)
                .filter(|i| !mandatory.contains(i) && !manufacturer(*i))
                .collect(),
        ),
        (
            "ManufacturerObjects",
            objs.iter()
                .map(|o| o.index)
                .filter(|i| manufacturer(*i))
                .collect(),
        ),
    ];
    for (name, list) in &groups {
        let _ = writeln!(out, "[{name}]\nSupportedObjects={}", list.len());
        for (k, i) in list.iter().enumerate() {
            let _ = writeln!(out, "{}=0x{i:04X}", k + 1);
        }
        out.push('\n');
    }
    for o in &objs {
        let section = format!("{:04X}", o.index);
        if o.object_type == ObjectType::Var {
            write_sub(&mut out, &section, o.name, &o.subs[0]);
            continue;
        }
        let _ = writeln!(out, "[{section}]");
        let _ = writeln!(out, "ParameterName={}", o.name);
        let _ = writeln!(out, "ObjectType=0x{:X}", o.object_type.code());
        let _ = writeln!(out, "SubNumber={}", o.subs.len());
        out.push('\n');
        for s in &o.subs {
            write_sub(&mut out, &format!("{section}sub{:X}", s.sub), s.name, s);
        }
    }
    out
}

/// One sub-index of a parsed EDS.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct EdsEntry {
    pub name: String,
    /// CiA 301 data type index (`DataType`).
    pub data_type: u16,
    /// `AccessType` in lower case (ro, wo, rw, rwr, rww, const).
    pub access: String,
    pub pdo_mapping: bool,
}

impl EdsEntry {
    /// The length in bytes of the basic data types the boot uses, `None` for others.
    pub fn bytes(&self) -> Option<u8> {
        DataType::from_code(self.data_type).and_then(DataType::bytes)
    }

    pub fn readable(&self) -> bool {
        self.access != "wo"
    }

    pub fn writable(&self) -> bool {
        matches!(self.access.as_str(), "wo" | "rw" | "rwr" | "rww")
    }
}

/// Why an EDS does not parse.
#[derive(Debug, thiserror::Error)]
pub enum EdsError {
    #[error("not an INI file: {0}")]
    Ini(String),
    #[error("[{section}]: {reason}")]
    Section { section: String, reason: String },
}

/// Why the boot cannot work with a device as its EDS describes it.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{addr}: {reason}")]
pub struct BootMismatch {
    pub addr: ObjAddr,
    pub reason: String,
}

/// A device's object dictionary as its EDS describes it: every VAR, by (index, sub).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Dictionary {
    entries: BTreeMap<(u16, u8), EdsEntry>,
}

fn number(section: &str, key: &str, v: &str) -> Result<u32, EdsError> {
    let v = v.trim();
    let parsed = match v.strip_prefix("0x").or_else(|| v.strip_prefix("0X")) {
        Some(h) => u32::from_str_radix(h, 16),
        None => v.parse(),
    };
    parsed.map_err(|e| EdsError::Section {
        section: section.to_owned(),
        reason: format!("{key}={v}: {e}"),
    })
}

impl Dictionary {
    /// Parses a CiA 306 EDS: the object sections `[XXXX]` (a VAR) and `[XXXXsubN]` (the subs
    /// of an ARRAY / RECORD); every other section is ignored.
    pub fn parse(text: &str) -> Result<Self, EdsError> {
        let file = ini::Ini::load_from_str(text).map_err(|e| EdsError::Ini(e.to_string()))?;
        let mut entries = BTreeMap::new();
        for (name, props) in file.iter() {
            let Some(name) = name else { continue };
            let (index, sub) = match name.to_ascii_lowercase().split_once("sub") {
                Some((i, s)) => (i.to_owned(), Some(s.to_owned())),
                None => (name.to_owned(), None),
            };
            if index.len() != 4 {
                continue;
            }
            let Ok(index) = u16::from_str_radix(&index, 16) else {
                continue;
            };
            let get = |key: &str| {
                props.get(key).ok_or_else(|| EdsError::Section {
                    section: name.to_owned(),
                    reason: format!("no {key}"),
                })
            };
            let object_type = match props.get("ObjectType") {
                Some(t) => number(name, "ObjectType", t)?,
                None => 0x7,
            };
            if sub.is_none() && object_type != 0x7 {
                continue; // an ARRAY / RECORD header: its subs are their own sections
            }
            let sub = match sub {
                Some(s) => u8::from_str_radix(&s, 16).map_err(|e| EdsError::Section {
                    section: name.to_owned(),
                    reason: format!("sub-index {s}: {e}"),
                })?,
                None => 0,
            };
            entries.insert(
                (index, sub),
                EdsEntry {
                    name: props.get("ParameterName").unwrap_or("").to_owned(),
                    data_type: number(name, "DataType", get("DataType")?)? as u16,
                    access: get("AccessType")?.trim().to_ascii_lowercase(),
                    pdo_mapping: props.get("PDOMapping").is_some_and(|v| v.trim() == "1"),
                },
            );
        }
        Ok(Self { entries })
    }

    pub fn get(&self, addr: ObjAddr) -> Option<&EdsEntry> {
        self.entries.get(&(addr.index, addr.sub))
    }

    pub fn len(&self) -> usize {
        self.entries.len()
    }

    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    /// Whether the boot `steps` (`master::boot_sequence`) and porter's PDO layout `maps` can
    /// work with this device: every object read exists and is readable, every object written
    /// exists, is writable and has the written length, every mapped object exists, is mappable
    /// and has the mapped length. The first problem, in boot order.
    pub fn check_boot(&self, steps: &[SdoStep], maps: &[&[u32]]) -> Result<(), BootMismatch> {
        let miss = |addr: ObjAddr, reason: String| Err(BootMismatch { addr, reason });
        for step in steps {
            let addr = step.addr();
            let Some(e) = self.get(addr) else {
                // The device name is optional (CiA 301): the boot goes on without it.
                if matches!(step, SdoStep::ReadName { .. }) {
                    continue;
                }
                return miss(addr, "canio's boot uses it; it is not in the EDS".into());
            };
            match step {
                SdoStep::Write { data, .. } => {
                    if !e.writable() {
                        return miss(
                            addr,
                            format!("canio writes it; the EDS has AccessType={}", e.access),
                        );
                    }
                    if e.bytes() != Some(data.len()) {
                        return miss(
                            addr,
                            format!(
                                "canio writes {} bytes; the EDS has DataType=0x{:04X}",
                                data.len(),
                                e.data_type
                            ),
                        );
                    }
                }
                SdoStep::Check { .. } | SdoStep::ReadName { .. } if !e.readable() => {
                    return miss(
                        addr,
                        format!("canio reads it; the EDS has AccessType={}", e.access),
                    );
                }
                SdoStep::Check { .. } | SdoStep::ReadName { .. } => {}
            }
        }
        for &raw in maps.iter().flat_map(|m| m.iter()) {
            let m = MapEntry::from_raw(raw);
            let Some(e) = self.get(m.addr) else {
                return miss(m.addr, "porter's PDOs map it; it is not in the EDS".into());
            };
            if !e.pdo_mapping {
                return miss(
                    m.addr,
                    "porter's PDOs map it; the EDS has PDOMapping=0".into(),
                );
            }
            if e.bytes().map(|b| 8 * b) != Some(m.bits) {
                return miss(
                    m.addr,
                    format!(
                        "porter's PDOs map {} bits; the EDS has DataType=0x{:04X}",
                        m.bits, e.data_type
                    ),
                );
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::master::{ConfigureMode, MasterConfig, boot_sequence};
    use crate::scaling::{Axis, NodeKind, ProtocolParams};

    fn steps(kind: NodeKind, mode: ConfigureMode) -> Vec<SdoStep> {
        let cfg = MasterConfig {
            configure: mode,
            ..MasterConfig::default()
        };
        boot_sequence(&ProtocolParams::default(), &cfg, kind)
    }

    #[test]
    fn porters_own_devices_pass_in_both_modes() {
        for mode in [ConfigureMode::Write, ConfigureMode::Verify] {
            let d = Dictionary::parse(&generate(Device::Drive)).unwrap();
            assert_eq!(d.len(), 69);
            d.check_boot(
                &steps(NodeKind::Drive(Axis::Posture), mode),
                &porter_maps(NodeKind::Drive(Axis::WheelLeft)),
            )
            .unwrap();
            let i = Dictionary::parse(&generate(Device::Imu)).unwrap();
            i.check_boot(&steps(NodeKind::Imu, mode), &porter_maps(NodeKind::Imu))
                .unwrap();
        }
    }

    /// The drive's EDS with `section`'s `key` set to `value` (or the section removed).
    fn edited(section: &str, key: &str, value: Option<&str>) -> Dictionary {
        let text = generate(Device::Drive);
        let mut out = String::new();
        let mut inside = false;
        for line in text.lines() {
            if line.starts_with('[') {
                inside = line == format!("[{section}]");
            }
            match (inside, value) {
                (true, None) => continue,
                (true, Some(v)) if line.starts_with(&format!("{key}=")) => {
                    out.push_str(&format!("{key}={v}\n"))
                }
                _ => {
                    out.push_str(line);
                    out.push('\n');
                }
            }
        }
        Dictionary::parse(&out).unwrap()
    }

    #[test]
    fn each_kind_of_mismatch_names_the_object_and_why() {
        let s = steps(NodeKind::Drive(Axis::WheelLeft), ConfigureMode::Write);
        let maps = porter_maps(NodeKind::Drive(Axis::WheelLeft));
        let cases = [
            (edited("6060", "", None), 0x6060, 0, "not in the EDS"),
            (
                edited("6060", "AccessType", Some("ro")),
                0x6060,
                0,
                "AccessType=ro",
            ),
            (
                edited("6060", "DataType", Some("0x0006")),
                0x6060,
                0,
                "canio writes 1 bytes",
            ),
            (
                edited("6076", "AccessType", Some("wo")),
                0x6076,
                0,
                "canio reads it",
            ),
            (
                edited("6077", "PDOMapping", Some("0")),
                0x6077,
                0,
                "PDOMapping=0",
            ),
            (
                edited("1A00sub1", "AccessType", Some("ro")),
                0x1A00,
                1,
                "AccessType=ro",
            ),
        ];
        for (d, index, sub, why) in cases {
            let e = d.check_boot(&s, &maps).unwrap_err();
            assert_eq!(e.addr, ObjAddr::new(index, sub), "{e}");
            assert!(e.to_string().contains(why), "{e}");
        }
        // Verify mode writes no PDO parameter: a read-only mapping is fine there.
        let v = steps(NodeKind::Drive(Axis::WheelLeft), ConfigureMode::Verify);
        edited("1A00sub1", "AccessType", Some("ro"))
            .check_boot(&v, &maps)
            .unwrap();
        // The statusword mapped as 32 bits by a (hypothetical) layout: the length is checked.
        let d = Dictionary::parse(&generate(Device::Drive)).unwrap();
        let wrong = [od::map_entry(od::STATUSWORD, 0, 32)];
        let e = d.check_boot(&[], &[&wrong]).unwrap_err();
        assert!(e.to_string().contains("map 32 bits"), "{e}");
        // A malformed file: the section and what is wrong.
        let e = Dictionary::parse("[6041]\nParameterName=Statusword\nAccessType=ro\n").unwrap_err();
        assert_eq!(e.to_string(), "[6041]: no DataType");
        let e = Dictionary::parse("[6041]\nDataType=0xZZ\nAccessType=ro\n").unwrap_err();
        assert!(e.to_string().starts_with("[6041]: DataType=0xZZ"), "{e}");
    }
}
