//! `config/eds/*.eds` and the emulated devices cannot drift: each file is
//! `porter_canopen::eds::generate`'s output, and every object the file describes, parsed with
//! an INI parser of its own (rust-ini), is served by the emulated device by SDO as described
//! (its length, default, access, PDO mappability; the strings by segmented upload), and the
//! device serves no object the file does not list.
//!
//! Regenerate the files after a deliberate change with
//! `PORTER_UPDATE_EDS=1 cargo test -p porter-canopen --test eds`.

use ini::Ini;
use porter_canopen::eds::{self, DataType, Device};
use porter_canopen::frame::TxBuf;
use porter_canopen::mapping::COB_ID_INVALID;
use porter_canopen::od::{self, ObjAddr};
use porter_canopen::sdo::{
    AbortCode, SdoData, SdoRequest, SdoResponse, Segment, decode_sdo_response, encode_sdo_request,
};
use porter_canopen::{Axis, Drive, DriveConfig, Imu, ImuConfig, NmtCommand, ProtocolParams};

const DIR: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../../config/eds");

fn path(device: Device) -> String {
    format!("{DIR}/{}", device.file_name())
}

/// An emulated device, powered on (pre-operational), answering SDO.
enum Dev {
    Drive(Box<Drive>),
    Imu(Box<Imu>),
}

impl Dev {
    fn new(device: Device) -> Self {
        let p = ProtocolParams::default();
        let mut out = TxBuf::new();
        match device {
            Device::Drive => {
                let mut d = Drive::new(DriveConfig::from_params(&p, Axis::WheelLeft));
                d.power_on(0, &mut out);
                Dev::Drive(Box::new(d))
            }
            Device::Imu => {
                let mut i = Imu::new(ImuConfig::from_params(&p));
                i.power_on(0, &mut out);
                Dev::Imu(Box::new(i))
            }
        }
    }

    fn node(&self) -> porter_canopen::NodeId {
        match self {
            Dev::Drive(d) => d.node(),
            Dev::Imu(i) => i.node(),
        }
    }

    fn frame(&mut self, f: &porter_canopen::CanFrame) -> TxBuf {
        let mut out = TxBuf::new();
        let _ = match self {
            Dev::Drive(d) => d.on_frame(1, f, &mut out),
            Dev::Imu(i) => i.on_frame(1, f, &mut out),
        };
        out
    }

    fn sdo(&mut self, req: SdoRequest) -> SdoResponse {
        let out = self.frame(&encode_sdo_request(self.node(), &req));
        let (_, resp) = decode_sdo_response(&out.as_slice()[0]).expect("an SDO response");
        resp
    }

    fn upload(&mut self, index: u16, sub: u8) -> SdoResponse {
        self.sdo(SdoRequest::Upload {
            addr: ObjAddr::new(index, sub),
        })
    }

    /// A whole upload, expedited or segmented (toggle alternating, to the last segment).
    fn upload_bytes(&mut self, index: u16, sub: u8) -> Vec<u8> {
        let size = match self.upload(index, sub) {
            SdoResponse::Upload { data, .. } => return data.bytes().to_vec(),
            SdoResponse::UploadSegmented { size, .. } => size,
            r => panic!("{index:#06x}:{sub:02x}: upload {r:?}"),
        };
        let mut bytes = Vec::new();
        let mut toggle = false;
        loop {
            match self.sdo(SdoRequest::UploadSegment { toggle }) {
                SdoResponse::UploadSegment {
                    toggle: t,
                    last,
                    data,
                } => {
                    assert_eq!(t, toggle, "{index:#06x}: toggle");
                    bytes.extend_from_slice(data.bytes());
                    if last {
                        break;
                    }
                }
                r => panic!("{index:#06x}:{sub:02x}: segment {r:?}"),
            }
            toggle = !toggle;
        }
        assert_eq!(
            size,
            Some(bytes.len() as u32),
            "{index:#06x}: size indicated"
        );
        bytes
    }

    fn download(&mut self, index: u16, sub: u8, data: SdoData) -> SdoResponse {
        self.sdo(SdoRequest::Download {
            addr: ObjAddr::new(index, sub),
            data,
        })
    }

    /// NMT reset communication: the power-on PDO parameters again.
    fn reset_communication(&mut self) {
        let f = porter_canopen::codec::encode_nmt(NmtCommand::ResetCommunication, None);
        self.frame(&f);
    }
}

/// One sub-index as the file describes it.
#[derive(Debug)]
struct Entry {
    index: u16,
    sub: u8,
    data_type: DataType,
    access: String,
    default: Option<String>,
    pdo: bool,
}

fn hex(s: &str) -> u32 {
    let s = s.trim();
    match s.strip_prefix("0x").or_else(|| s.strip_prefix("0X")) {
        Some(h) => u32::from_str_radix(h, 16).unwrap_or_else(|e| panic!("{s:?}: {e}")),
        None => s.parse().unwrap_or_else(|e| panic!("{s:?}: {e}")),
    }
}

/// The file's objects: every VAR (an object's own section, or its `<index>subN` ones).
fn entries(device: Device) -> Vec<Entry> {
    let text = std::fs::read_to_string(path(device)).unwrap();
    let file = Ini::load_from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", path(device)));
    let mut out = Vec::new();
    let mut listed = Vec::new();
    for group in ["MandatoryObjects", "OptionalObjects", "ManufacturerObjects"] {
        let g = file
            .section(Some(group))
            .unwrap_or_else(|| panic!("no [{group}]"));
        let n = hex(g.get("SupportedObjects").unwrap());
        for k in 1..=n {
            listed.push(hex(g.get(k.to_string()).unwrap()) as u16);
        }
    }
    for (name, props) in file.iter() {
        let Some(name) = name else { continue };
        let (index, sub) = match name.split_once("sub") {
            Some((i, s)) => (i, Some(s)),
            None => (name, None),
        };
        let Ok(index) = u16::from_str_radix(index, 16) else {
            continue;
        };
        assert!(listed.contains(&index), "[{name}] is in no object list");
        let object_type = hex(props.get("ObjectType").unwrap());
        if sub.is_none() && object_type != 0x7 {
            // An ARRAY / RECORD header: its SubNumber sections must follow.
            let n = hex(props.get("SubNumber").unwrap()) as usize;
            let subs = file
                .sections()
                .flatten()
                .filter(|s| s.starts_with(&format!("{index:04X}sub")))
                .count();
            assert_eq!(subs, n, "[{name}] SubNumber");
            continue;
        }
        out.push(Entry {
            index,
            sub: sub.map_or(0, |s| u8::from_str_radix(s, 16).unwrap()),
            data_type: DataType::from_code(hex(props.get("DataType").unwrap()) as u16)
                .unwrap_or_else(|| panic!("[{name}] DataType")),
            access: props.get("AccessType").unwrap().to_owned(),
            default: props.get("DefaultValue").map(str::to_owned),
            pdo: props.get("PDOMapping").unwrap() == "1",
        });
    }
    for i in &listed {
        assert!(
            out.iter().any(|e| e.index == *i),
            "{i:#06x} listed but not described"
        );
    }
    out
}

fn data(t: DataType, v: i64) -> SdoData {
    match t.bytes() {
        Some(1) => SdoData::u8(v as u8),
        Some(2) => SdoData::u16(v as u16),
        _ => SdoData::u32(v as u32),
    }
}

/// A VISIBLE_STRING object: its text is the default, it refuses an expedited and a segmented
/// download, and it maps nowhere.
fn check_string(dev: &mut Dev, e: &Entry, what: &str) {
    let got = dev.upload_bytes(e.index, e.sub);
    assert!(
        got.iter().all(|c| (0x20..0x7F).contains(c)),
        "{what}: visible"
    );
    if let Some(d) = &e.default {
        assert_eq!(
            String::from_utf8_lossy(&got),
            d.as_str(),
            "{what}: DefaultValue"
        );
    }
    assert_eq!(e.access, "const", "{what}: AccessType");
    let addr = ObjAddr::new(e.index, e.sub);
    let ro = SdoResponse::Abort {
        addr,
        code: AbortCode::READ_ONLY,
    };
    assert_eq!(
        dev.download(e.index, e.sub, SdoData::new(b"abcd")),
        ro,
        "{what}"
    );
    assert_eq!(
        dev.sdo(SdoRequest::DownloadSegmented {
            addr,
            size: Some(got.len() as u32)
        }),
        ro,
        "{what}: segmented download"
    );
    assert!(!e.pdo, "{what}: PDOMapping");
    // The server is idle after the refusal: a segment now is a command out of place.
    assert!(matches!(
        dev.sdo(SdoRequest::DownloadSegment {
            toggle: false,
            last: true,
            data: Segment::new(&got[..1]),
        }),
        SdoResponse::Abort {
            code: AbortCode::BAD_COMMAND,
            ..
        }
    ));
}

fn value(t: DataType, d: SdoData) -> i64 {
    match t {
        DataType::I8 | DataType::I16 | DataType::I32 => i64::from(d.as_i32()),
        _ => i64::from(d.as_u32()),
    }
}

#[test]
fn the_files_are_the_generators_output() {
    for device in [Device::Drive, Device::Imu] {
        let want = eds::generate(device);
        if std::env::var_os("PORTER_UPDATE_EDS").is_some() {
            std::fs::create_dir_all(DIR).unwrap();
            std::fs::write(path(device), &want).unwrap();
        }
        let got = std::fs::read_to_string(path(device)).unwrap_or_default();
        assert!(
            got == want,
            "{} differs from porter_canopen::eds::generate; after a deliberate change run \
             PORTER_UPDATE_EDS=1 cargo test -p porter-canopen --test eds",
            path(device)
        );
    }
}

#[test]
fn every_object_of_the_files_is_served_as_described() {
    for device in [Device::Drive, Device::Imu] {
        let list = entries(device);
        let mut dev = Dev::new(device);
        let node = i64::from(dev.node().get());
        let mut strings = 0;
        for e in &list {
            let what = format!("{device:?} {:#06x}:{:02x}", e.index, e.sub);
            if e.data_type == DataType::VisibleString {
                check_string(&mut dev, e, &what);
                strings += 1;
                continue;
            }
            let got = match dev.upload(e.index, e.sub) {
                SdoResponse::Upload { data, .. } => data,
                r => panic!("{what}: upload {r:?}"),
            };
            assert_eq!(Some(got.len()), e.data_type.bytes(), "{what}: length");
            let current = value(e.data_type, got);
            if let Some(d) = &e.default {
                let want = match d.strip_prefix("$NODEID+") {
                    Some(base) => node + i64::from(hex(base)),
                    None if d.starts_with('-') => d.parse().unwrap(),
                    None => i64::from(hex(d)),
                };
                assert_eq!(current, want, "{what}: DefaultValue {d}");
            }
            let pdo_param =
                matches!(e.index, 0x1400..=0x1BFF) && (e.index, e.sub) != (od::RPDO1_COMM, 5);
            match e.access.as_str() {
                "ro" => {
                    let other = data(e.data_type, current ^ 1);
                    assert_eq!(
                        dev.download(e.index, e.sub, other),
                        SdoResponse::Abort {
                            addr: ObjAddr::new(e.index, e.sub),
                            code: AbortCode::READ_ONLY
                        },
                        "{what}: read only"
                    );
                }
                // The PDO parameters change by the CiA 301 procedure (tests in mapping.rs,
                // drive.rs, bus.rs); every other writable object takes its present value.
                "rw" if !pdo_param => {
                    assert_eq!(
                        dev.download(e.index, e.sub, data(e.data_type, current)),
                        SdoResponse::DownloadAck {
                            addr: ObjAddr::new(e.index, e.sub)
                        },
                        "{what}: writable"
                    );
                }
                "rw" => {}
                a => panic!("{what}: AccessType {a}"),
            }
            // Mappable exactly when the file says so: read-only objects into TPDO1, writable
            // ones into RPDO1 (the drive's only RPDO; the IMU has none).
            let (comm, map, cob) = if e.access == "rw" && device == Device::Drive {
                (od::RPDO1_COMM, od::RPDO1_MAP, 0x200)
            } else {
                (od::TPDO1_COMM, od::TPDO1_MAP, 0x180)
            };
            if e.access == "rw" && device == Device::Imu {
                continue;
            }
            let cob = SdoData::u32(COB_ID_INVALID | (cob + node as u32));
            assert!(matches!(
                dev.download(comm, 1, cob),
                SdoResponse::DownloadAck { .. }
            ));
            assert!(matches!(
                dev.download(map, 0, SdoData::u8(0)),
                SdoResponse::DownloadAck { .. }
            ));
            let bits = 8 * u32::from(got.len());
            let entry = SdoData::u32(u32::from(e.index) << 16 | u32::from(e.sub) << 8 | bits);
            let r = dev.download(map, 1, entry);
            if e.pdo {
                assert!(
                    matches!(r, SdoResponse::DownloadAck { .. }),
                    "{what}: PDOMapping=1 but {r:?}"
                );
            } else {
                assert_eq!(
                    r,
                    SdoResponse::Abort {
                        addr: ObjAddr::new(map, 1),
                        code: AbortCode::CANNOT_MAP
                    },
                    "{what}: PDOMapping=0"
                );
            }
            dev.reset_communication();
        }
        println!(
            "{device:?}: {} objects of {} served as described ({strings} strings by segmented \
             upload)",
            list.len(),
            device.file_name()
        );
        assert_eq!(strings, 3, "0x1008, 0x1009, 0x100A");
    }
}

#[test]
fn the_devices_serve_no_object_the_files_do_not_list() {
    for device in [Device::Drive, Device::Imu] {
        let list = entries(device);
        let mut dev = Dev::new(device);
        let mut checked = 0;
        for index in (0x1000..=0x2FFFu16).chain(0x6000..=0x6FFF) {
            let subs: Vec<u8> = list
                .iter()
                .filter(|e| e.index == index)
                .map(|e| e.sub)
                .collect();
            for sub in 0..=9u8 {
                if subs.contains(&sub) {
                    continue;
                }
                let want = if subs.is_empty() {
                    AbortCode::NO_OBJECT
                } else {
                    AbortCode::NO_SUBINDEX
                };
                match dev.upload(index, sub) {
                    SdoResponse::Abort { code, .. } => {
                        assert_eq!(code, want, "{device:?} {index:#06x}:{sub:02x}")
                    }
                    r => panic!("{device:?} serves {index:#06x}:{sub:02x}, not in its EDS: {r:?}"),
                }
                checked += 1;
                if subs.is_empty() {
                    break; // one sub of an absent object is enough
                }
            }
        }
        println!("{device:?}: {checked} uploads of unlisted objects refused");
    }
}
