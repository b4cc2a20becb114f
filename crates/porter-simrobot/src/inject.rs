//! Fault injection for `porter-sim drives`: the `--inject AT:NODE:FAULT` spec, parsed, then
//! resolved against the bus's node ids into a [`ScheduledFault`] for
//! [`crate::bus_sim::SimulatedRobot`].
//!
//! - `AT`: seconds after the simulator starts (powers its devices on), a decimal ≥ 0.
//! - `NODE`: a node id (1..=127, decimal) of a simulated device, or its role: `wheel_left`,
//!   `wheel_right`, `posture`, `imu`.
//! - `FAULT`: `emcy=0xCODE` (a drive raises the fault: EMCY, Fault reaction active, Fault; the
//!   cause persists until `clear-fault`), `clear-fault`, `heartbeat-stop`, `heartbeat-resume`,
//!   `tpdo-drop`, `tpdo-delay=MS` (a decimal ≥ 0), `tpdo-normal`.
//!
//! The IMU has no fault state machine: `emcy` on it sends the EMCY only, `clear-fault` sends
//! the EMCY "error reset" (0x0000).

use core::fmt;
use std::str::FromStr;

use porter_canopen::{Axis, NodeId, NodeKind, ProtocolParams};

/// A simulated device by its role on the bus.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Target {
    Drive(Axis),
    Imu,
}

impl Target {
    pub const ALL: [Target; 4] = [
        Target::Drive(Axis::WheelLeft),
        Target::Drive(Axis::WheelRight),
        Target::Drive(Axis::Posture),
        Target::Imu,
    ];

    /// The role's name in a spec and in logs.
    pub const fn name(self) -> &'static str {
        match self {
            Target::Drive(Axis::WheelLeft) => "wheel_left",
            Target::Drive(Axis::WheelRight) => "wheel_right",
            Target::Drive(Axis::Posture) => "posture",
            Target::Imu => "imu",
        }
    }

    /// The node id of this device on the bus `p` describes.
    pub fn node(self, p: &ProtocolParams) -> NodeId {
        match self {
            Target::Drive(a) => p.drive(a).node,
            Target::Imu => p.imu.node,
        }
    }
}

impl fmt::Display for Target {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// NODE of a spec, before it is checked against the bus.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NodeRef {
    Id(NodeId),
    Role(Target),
}

/// FAULT of a spec.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Fault {
    /// A drive raises a persistent fault with this EMCY code (the IMU: the EMCY only).
    Emcy {
        code: u16,
    },
    /// The fault's cause is gone: a fault reset can succeed (the IMU: EMCY 0x0000).
    ClearFault,
    HeartbeatStop,
    HeartbeatResume,
    TpdoDrop,
    TpdoDelay {
        delay_ns: u64,
    },
    TpdoNormal,
}

impl fmt::Display for Fault {
    /// The spec syntax, so a logged fault can be pasted back into `--inject`.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match *self {
            Fault::Emcy { code } => write!(f, "emcy={code:#06x}"),
            Fault::ClearFault => f.write_str("clear-fault"),
            Fault::HeartbeatStop => f.write_str("heartbeat-stop"),
            Fault::HeartbeatResume => f.write_str("heartbeat-resume"),
            Fault::TpdoDrop => f.write_str("tpdo-drop"),
            Fault::TpdoDelay { delay_ns } => write!(f, "tpdo-delay={}", delay_ns as f64 / 1e6),
            Fault::TpdoNormal => f.write_str("tpdo-normal"),
        }
    }
}

/// One `--inject` spec, parsed but not yet checked against the bus.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct InjectSpec {
    /// Time after the simulator's start [ns].
    pub at_ns: u64,
    pub node: NodeRef,
    pub fault: Fault,
    /// The spec as given, for messages.
    pub text: String,
}

/// One fault the simulator applies when its time comes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ScheduledFault {
    /// Time after the simulator's start [ns].
    pub at_ns: u64,
    pub target: Target,
    pub node: NodeId,
    pub fault: Fault,
}

impl fmt::Display for ScheduledFault {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "{}:{}:{}",
            self.at_ns as f64 / 1e9,
            self.target,
            self.fault
        )
    }
}

/// Which field of `AT:NODE:FAULT` is wrong.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SpecPart {
    At,
    Node,
    Fault,
}

impl fmt::Display for SpecPart {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            SpecPart::At => "AT",
            SpecPart::Node => "NODE",
            SpecPart::Fault => "FAULT",
        })
    }
}

/// A bad `--inject` spec: which one, which part, why.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum SpecError {
    #[error(
        "--inject {spec:?}: expected AT:NODE:FAULT (e.g. 1.5:wheel_left:emcy=0x2310), got {fields} field(s)"
    )]
    Form { spec: String, fields: usize },
    #[error("--inject {spec:?}: {part} {value:?}: {reason}")]
    Part {
        spec: String,
        part: SpecPart,
        value: String,
        reason: String,
    },
}

impl SpecError {
    /// The part at fault (`None` for a spec without three fields).
    pub fn part(&self) -> Option<SpecPart> {
        match self {
            SpecError::Form { .. } => None,
            SpecError::Part { part, .. } => Some(*part),
        }
    }
}

const ROLES: &str = "wheel_left, wheel_right, posture, imu";
const FAULTS: &str = "emcy=0xCODE, clear-fault, heartbeat-stop, heartbeat-resume, tpdo-drop, \
                      tpdo-delay=MS, tpdo-normal";

impl FromStr for InjectSpec {
    type Err = SpecError;

    fn from_str(s: &str) -> Result<Self, SpecError> {
        let fields: Vec<&str> = s.split(':').collect();
        let [at, node, fault] = fields[..] else {
            return Err(SpecError::Form {
                spec: s.to_owned(),
                fields: fields.len(),
            });
        };
        let bad = |part, value: &str, reason: String| SpecError::Part {
            spec: s.to_owned(),
            part,
            value: value.to_owned(),
            reason,
        };
        let at_ns = parse_seconds(at.trim()).map_err(|r| bad(SpecPart::At, at, r))?;
        let node_ref = parse_node(node.trim()).map_err(|r| bad(SpecPart::Node, node, r))?;
        let fault_v = parse_fault(fault.trim()).map_err(|r| bad(SpecPart::Fault, fault, r))?;
        Ok(InjectSpec {
            at_ns,
            node: node_ref,
            fault: fault_v,
            text: s.to_owned(),
        })
    }
}

impl InjectSpec {
    /// Checks NODE against the bus: it must be one of the simulated devices.
    pub fn resolve(&self, p: &ProtocolParams) -> Result<ScheduledFault, SpecError> {
        let target = match self.node {
            NodeRef::Role(t) => t,
            NodeRef::Id(id) => match p.kind_of(id) {
                Some(NodeKind::Drive(a)) => Target::Drive(a),
                Some(NodeKind::Imu) => Target::Imu,
                Some(NodeKind::Master) => {
                    return Err(self.node_error(
                        id,
                        format!("node {id} is the master (canio), not a simulated device"),
                    ));
                }
                None => {
                    let list = Target::ALL.map(|t| format!("{t}={}", t.node(p))).join(", ");
                    return Err(self.node_error(
                        id,
                        format!("no simulated device has node id {id} on this bus ({list})"),
                    ));
                }
            },
        };
        Ok(ScheduledFault {
            at_ns: self.at_ns,
            target,
            node: target.node(p),
            fault: self.fault,
        })
    }

    fn node_error(&self, id: NodeId, reason: String) -> SpecError {
        SpecError::Part {
            spec: self.text.clone(),
            part: SpecPart::Node,
            value: id.to_string(),
            reason,
        }
    }
}

/// Parses and resolves every spec; the schedule comes out sorted by time (stable, so specs at
/// the same time apply in the order given).
pub fn schedule(
    specs: &[InjectSpec],
    p: &ProtocolParams,
) -> Result<Vec<ScheduledFault>, SpecError> {
    let mut v = specs
        .iter()
        .map(|s| s.resolve(p))
        .collect::<Result<Vec<_>, _>>()?;
    v.sort_by_key(|f| f.at_ns);
    Ok(v)
}

fn parse_number(s: &str, unit: &str) -> Result<f64, String> {
    let v: f64 = s
        .parse()
        .map_err(|_| format!("not a number of {unit} (a decimal like 1.5)"))?;
    if !v.is_finite() || v < 0.0 {
        return Err(format!("must be a finite number of {unit} >= 0"));
    }
    Ok(v)
}

/// Largest time a spec may name, so every conversion to ns stays exact enough and in range.
const MAX_SECONDS: f64 = 1e6;

fn parse_seconds(s: &str) -> Result<u64, String> {
    let v = parse_number(s, "seconds")?;
    if v > MAX_SECONDS {
        return Err(format!("more than {MAX_SECONDS} s"));
    }
    Ok((v * 1e9).round() as u64)
}

fn parse_node(s: &str) -> Result<NodeRef, String> {
    if let Some(t) = Target::ALL.into_iter().find(|t| t.name() == s) {
        return Ok(NodeRef::Role(t));
    }
    if !s.is_empty() && s.bytes().all(|b| b.is_ascii_digit()) {
        return s
            .parse::<u8>()
            .ok()
            .and_then(NodeId::new)
            .map(NodeRef::Id)
            .ok_or_else(|| "a CANopen node id is 1..=127".to_owned());
    }
    Err(format!("expected a node id 1..=127 or one of {ROLES}"))
}

fn parse_fault(s: &str) -> Result<Fault, String> {
    let (name, value) = match s.split_once('=') {
        Some((n, v)) => (n, Some(v)),
        None => (s, None),
    };
    let no_value = |f: Fault| match value {
        None => Ok(f),
        Some(_) => Err(format!("{name} takes no value")),
    };
    match name {
        "emcy" => {
            let v = value.ok_or("emcy needs a code: emcy=0xCODE")?;
            let hex = v
                .strip_prefix("0x")
                .or_else(|| v.strip_prefix("0X"))
                .ok_or("the EMCY code is hexadecimal with 0x, e.g. emcy=0x2310")?;
            if hex.is_empty() || hex.len() > 4 {
                return Err("the EMCY code is 1 to 4 hex digits (u16)".to_owned());
            }
            let code =
                u16::from_str_radix(hex, 16).map_err(|_| format!("{hex:?} is not hexadecimal"))?;
            if code == 0 {
                return Err("0x0000 is \"error reset\", not a fault (use clear-fault)".to_owned());
            }
            Ok(Fault::Emcy { code })
        }
        "tpdo-delay" => {
            let v = value.ok_or("tpdo-delay needs a delay: tpdo-delay=MS")?;
            let ms = parse_number(v, "milliseconds")?;
            if ms > MAX_SECONDS * 1e3 {
                return Err(format!("more than {} ms", MAX_SECONDS * 1e3));
            }
            Ok(Fault::TpdoDelay {
                delay_ns: (ms * 1e6).round() as u64,
            })
        }
        "clear-fault" => no_value(Fault::ClearFault),
        "heartbeat-stop" => no_value(Fault::HeartbeatStop),
        "heartbeat-resume" => no_value(Fault::HeartbeatResume),
        "tpdo-drop" => no_value(Fault::TpdoDrop),
        "tpdo-normal" => no_value(Fault::TpdoNormal),
        _ => Err(format!("unknown fault; one of {FAULTS}")),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(s: &str) -> Result<InjectSpec, SpecError> {
        s.parse()
    }

    fn part_reason(s: &str) -> (Option<SpecPart>, String) {
        let e = parse(s).unwrap_err();
        (e.part(), e.to_string())
    }

    #[test]
    fn good_specs() {
        let s = parse("1.5:wheel_left:emcy=0x2310").unwrap();
        assert_eq!(s.at_ns, 1_500_000_000);
        assert_eq!(s.node, NodeRef::Role(Target::Drive(Axis::WheelLeft)));
        assert_eq!(s.fault, Fault::Emcy { code: 0x2310 });
        let s = parse("0:3:heartbeat-stop").unwrap();
        assert_eq!(
            (s.at_ns, s.node, s.fault),
            (0, NodeRef::Id(NodeId::must(3)), Fault::HeartbeatStop)
        );
        let s = parse("2:imu:tpdo-delay=1.5").unwrap();
        assert_eq!(s.at_ns, 2_000_000_000);
        assert_eq!(
            s.fault,
            Fault::TpdoDelay {
                delay_ns: 1_500_000
            }
        );
        assert_eq!(
            parse("0.001:wheel_right:tpdo-drop").unwrap().at_ns,
            1_000_000
        );
        assert_eq!(
            parse("3:posture:tpdo-normal").unwrap().fault,
            Fault::TpdoNormal
        );
        assert_eq!(
            parse("3:posture:heartbeat-resume").unwrap().fault,
            Fault::HeartbeatResume
        );
        assert_eq!(parse("3:2:clear-fault").unwrap().fault, Fault::ClearFault);
        assert_eq!(
            parse("1:1:emcy=0XfF01").unwrap().fault,
            Fault::Emcy { code: 0xFF01 }
        );
        assert_eq!(
            parse("1:127:tpdo-drop").unwrap().node,
            NodeRef::Id(NodeId::must(127))
        );
        // Display is the spec syntax again.
        for text in [
            "1.5:wheel_left:emcy=0x2310",
            "0.25:imu:tpdo-delay=1.5",
            "2:posture:clear-fault",
        ] {
            let p = ProtocolParams::default();
            let f = parse(text).unwrap().resolve(&p).unwrap();
            assert_eq!(f.to_string(), text);
            assert_eq!(parse(&f.to_string()).unwrap().resolve(&p).unwrap(), f);
        }
    }

    #[test]
    fn bad_form() {
        for (s, n) in [
            ("1:imu", 2),
            ("", 1),
            ("1:2:3:4", 4),
            ("1:imu:tpdo-delay=1:2", 4),
        ] {
            assert_eq!(
                parse(s),
                Err(SpecError::Form {
                    spec: s.to_owned(),
                    fields: n
                }),
                "{s}"
            );
        }
        assert!(
            parse("1:imu")
                .unwrap_err()
                .to_string()
                .contains("expected AT:NODE:FAULT")
        );
    }

    #[test]
    fn bad_at() {
        for s in ["x:imu:tpdo-drop", ":imu:tpdo-drop", "1s:imu:tpdo-drop"] {
            let (part, msg) = part_reason(s);
            assert_eq!(part, Some(SpecPart::At), "{s}");
            assert!(msg.contains("not a number of seconds"), "{msg}");
        }
        for s in ["-1:imu:tpdo-drop", "nan:imu:tpdo-drop", "inf:imu:tpdo-drop"] {
            let (part, msg) = part_reason(s);
            assert_eq!(part, Some(SpecPart::At), "{s}");
            assert!(msg.contains(">= 0"), "{msg}");
        }
        let (part, msg) = part_reason("1e7:imu:tpdo-drop");
        assert_eq!(part, Some(SpecPart::At));
        assert!(msg.contains("more than"), "{msg}");
    }

    #[test]
    fn bad_node() {
        for s in ["1:0:tpdo-drop", "1:128:tpdo-drop", "1:999:tpdo-drop"] {
            let (part, msg) = part_reason(s);
            assert_eq!(part, Some(SpecPart::Node), "{s}");
            assert!(msg.contains("1..=127"), "{msg}");
        }
        for s in [
            "1:wheel:tpdo-drop",
            "1::tpdo-drop",
            "1:-1:tpdo-drop",
            "1:WHEEL_LEFT:tpdo-drop",
        ] {
            let (part, msg) = part_reason(s);
            assert_eq!(part, Some(SpecPart::Node), "{s}");
            assert!(
                msg.contains("wheel_left, wheel_right, posture, imu"),
                "{msg}"
            );
        }
        // Syntactically fine, but not a simulated device on this bus.
        let p = ProtocolParams::default();
        let e = parse("1:9:tpdo-drop").unwrap().resolve(&p).unwrap_err();
        assert_eq!(e.part(), Some(SpecPart::Node));
        assert!(
            e.to_string().contains(
                "no simulated device has node id 9 on this bus (wheel_left=1, wheel_right=2, posture=3, imu=4)"
            ),
            "{e}"
        );
        let e = parse("1:127:tpdo-drop").unwrap().resolve(&p).unwrap_err();
        assert!(e.to_string().contains("is the master (canio)"), "{e}");
    }

    #[test]
    fn bad_fault() {
        let cases = [
            ("1:imu:explode", "unknown fault; one of emcy=0xCODE"),
            ("1:imu:", "unknown fault"),
            ("1:1:emcy", "emcy needs a code"),
            ("1:1:emcy=2310", "hexadecimal with 0x"),
            ("1:1:emcy=0x", "1 to 4 hex digits"),
            ("1:1:emcy=0x12345", "1 to 4 hex digits"),
            ("1:1:emcy=0xzz", "not hexadecimal"),
            ("1:1:emcy=0x0000", "not a fault"),
            ("1:1:tpdo-delay", "tpdo-delay needs a delay"),
            ("1:1:tpdo-delay=abc", "not a number of milliseconds"),
            ("1:1:tpdo-delay=-1", ">= 0"),
            ("1:1:tpdo-delay=1e12", "more than"),
            ("1:1:heartbeat-stop=1", "heartbeat-stop takes no value"),
            ("1:1:tpdo-drop=", "tpdo-drop takes no value"),
        ];
        for (s, want) in cases {
            let (part, msg) = part_reason(s);
            assert_eq!(part, Some(SpecPart::Fault), "{s}");
            assert!(msg.contains(want), "{s}: {msg}");
            assert!(msg.starts_with(&format!("--inject {s:?}: FAULT")), "{msg}");
        }
    }

    #[test]
    fn schedule_is_sorted_and_stable() {
        let p = ProtocolParams::default();
        let specs: Vec<InjectSpec> = ["2:imu:tpdo-drop", "1:1:emcy=0x2310", "1:posture:tpdo-drop"]
            .iter()
            .map(|s| s.parse().unwrap())
            .collect();
        let s = schedule(&specs, &p).unwrap();
        let order: Vec<String> = s.iter().map(ToString::to_string).collect();
        assert_eq!(
            order,
            [
                "1:wheel_left:emcy=0x2310",
                "1:posture:tpdo-drop",
                "2:imu:tpdo-drop"
            ]
        );
        assert_eq!(s[0].node, NodeId::must(1));
        assert_eq!(s[2].node, NodeId::must(4));
    }
}
