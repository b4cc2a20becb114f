//! The one table of porter's processes, beside the topic table (openpilot's
//! `process_config.py` next to `services.py`).
//!
//! [`PROCESSES`] lists every iceoryx2 node name once: the program that runs it, its systemd
//! unit, whether it has a `[realtime.<name>]` table, what its death means to the watchdog, and
//! the topics it reads (what it publishes is [`TopicSpec::publisher`] of the topic table). What
//! uses it:
//!
//! - [`IpcNode::subscriber`](crate::IpcNode::subscriber) refuses a port the table does not list
//!   for that process, as [`IpcNode::publisher`](crate::IpcNode::publisher) refuses one the
//!   topic table does not;
//! - the watchdog's process rules (`porter_watchdog::PROCESS_RULES`) are [`ProcessSpec::on_death`];
//! - `porter-sim up` starts the processes with [`ProcessSpec::in_stack`], in table order;
//! - `porter-status` lists every table process (absent ones too);
//! - tests check the rest: every `systemd/*.service` runs a table process's program (or is one
//!   of [`SYSTEM_UNITS`]), with `LimitRTPRIO=` exactly when it is real-time, and the shipped
//!   configuration has a `[realtime.*]` table exactly for the real-time processes.

use crate::payloads::SafetyLevel;
use crate::registry::{
    ACTUATOR_COMMAND, DRIVE_STATUS, MOTION_COMMAND, MPC_REFERENCE, SAFETY_RESET_REQUEST,
    SAFETY_STATE, SENSOR_FRAME, SIM_PAYLOAD, STATE_ESTIMATE, TOPICS, TopicSpec, process,
};

/// The topics a process reads.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Reads {
    /// Exactly these.
    Topics(&'static [TopicSpec]),
    /// Any registry topic: the tools that show or record everything (status, recorder) and
    /// the motion role, whose stand-ins (the scenario players) watch the whole stack.
    Every,
}

impl Reads {
    /// Whether a subscriber of `topic` belongs to the process.
    pub fn includes(&self, topic: &TopicSpec) -> bool {
        match self {
            Reads::Topics(t) => t.iter().any(|s| s.name == topic.name),
            Reads::Every => true,
        }
    }
}

/// One porter process.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ProcessSpec {
    /// The iceoryx2 node name, and the key of its `[realtime.<name>]` table.
    pub name: &'static str,
    /// The program and the arguments every deployment gives it (`["porter-sim", "drives"]`;
    /// its unit's `ExecStart=` is this plus `--config`); `None` for a role any program may
    /// take (the motion source: the upper layer, a scenario player, a teleop tool).
    pub command: Option<&'static [&'static str]>,
    /// Its systemd unit under `systemd/` (`None`: run by hand).
    pub unit: Option<&'static str>,
    /// Scheduled from `[realtime.<name>]` (its unit then sets `LimitRTPRIO=`).
    pub realtime: bool,
    /// The watchdog's level when its node is found dead (`None`: not watched as a process —
    /// the watchdog itself, whose silence canio watches; the tools; the simulated hardware,
    /// whose death shows as the drives' own timeouts).
    pub on_death: Option<SafetyLevel>,
    /// Started by `porter-sim up` (the stack on one machine).
    pub in_stack: bool,
    /// What it subscribes to.
    pub reads: Reads,
    /// One line on what it does.
    pub description: &'static str,
}

impl ProcessSpec {
    /// The topics it publishes (those whose [`TopicSpec::publisher`] it is).
    pub fn publishes(&self) -> impl Iterator<Item = &'static TopicSpec> + '_ {
        TOPICS.iter().filter(move |t| t.publisher == self.name)
    }
}

/// Units under `systemd/` that run no porter process (no iceoryx2 node), with what they do.
pub const SYSTEM_UNITS: [(&str, &str); 1] = [(
    "porter-can.service",
    "brings the CAN interface up (systemd/porter-can-up) before canio",
)];

/// Every porter process, in the stack's start order: the robot, then the bus, then the chain
/// downstream (any order works — each process waits for its inputs — and a vcan test checks
/// it), then the roles and tools.
pub const PROCESSES: [ProcessSpec; 9] = [
    ProcessSpec {
        name: process::SIM,
        command: Some(&["porter-sim", "drives"]),
        unit: Some("porter-sim-drives.service"),
        realtime: true,
        on_death: None,
        in_stack: true,
        reads: Reads::Topics(&[*SIM_PAYLOAD.spec()]),
        description: "the simulated robot: drives and IMU on a CAN interface, its true state",
    },
    ProcessSpec {
        name: process::CANIO,
        command: Some(&["porter-canio", "--wait-for-iface", "--require-safety-state"]),
        unit: Some("porter-canio.service"),
        realtime: true,
        on_death: Some(SafetyLevel::Emergency),
        in_stack: true,
        reads: Reads::Topics(&[*ACTUATOR_COMMAND.spec(), *SAFETY_STATE.spec()]),
        description: "the CANopen master: SYNC, PDOs, NMT, CiA 402 on the one CAN bus",
    },
    ProcessSpec {
        name: process::ESTIMATOR,
        command: Some(&["porter-estimator"]),
        unit: Some("porter-estimator.service"),
        realtime: true,
        on_death: Some(SafetyLevel::Emergency),
        in_stack: true,
        reads: Reads::Topics(&[*SENSOR_FRAME.spec()]),
        description: "state estimation from each SYNC cycle's feedback",
    },
    ProcessSpec {
        name: process::CONTROL,
        command: Some(&["porter-control"]),
        unit: Some("porter-control.service"),
        realtime: true,
        on_death: Some(SafetyLevel::Emergency),
        in_stack: true,
        reads: Reads::Topics(&[
            *STATE_ESTIMATE.spec(),
            *MPC_REFERENCE.spec(),
            *MOTION_COMMAND.spec(),
            *SAFETY_STATE.spec(),
        ]),
        description: "the inner loops of Fig. 4: balance and speed, yaw rate, roll",
    },
    ProcessSpec {
        name: process::MPC,
        command: Some(&["porter-mpc"]),
        unit: Some("porter-mpc.service"),
        realtime: true,
        on_death: Some(SafetyLevel::Degraded),
        in_stack: true,
        reads: Reads::Topics(&[*STATE_ESTIMATE.spec(), *MOTION_COMMAND.spec()]),
        description: "the MPC reference generator: theta_ref and omega_ref every Ts",
    },
    ProcessSpec {
        name: process::WATCHDOG,
        command: Some(&["porter-watchdog"]),
        unit: Some("porter-watchdog.service"),
        realtime: true,
        on_death: None,
        in_stack: true,
        reads: Reads::Topics(&[
            *STATE_ESTIMATE.spec(),
            *ACTUATOR_COMMAND.spec(),
            *SENSOR_FRAME.spec(),
            *DRIVE_STATUS.spec(),
            *MOTION_COMMAND.spec(),
            *MPC_REFERENCE.spec(),
            *SAFETY_RESET_REQUEST.spec(),
        ]),
        description: "liveness and the safety policy: the safety level every tick",
    },
    ProcessSpec {
        name: process::MOTION,
        command: None,
        unit: Some("porter-sim-motion.service"),
        realtime: false,
        on_death: Some(SafetyLevel::SafeStop),
        in_stack: false,
        reads: Reads::Every,
        description: "the travel speed and turn-rate source (the follow layer, a scenario player)",
    },
    ProcessSpec {
        name: process::STATUS,
        command: Some(&["porter-status"]),
        unit: None,
        realtime: false,
        on_death: None,
        in_stack: false,
        reads: Reads::Every,
        description: "the status CLI; publishes only the operator's explicit reset",
    },
    ProcessSpec {
        name: process::RECORD,
        command: Some(&["porter-record", "record"]),
        unit: None,
        realtime: false,
        on_death: None,
        in_stack: false,
        reads: Reads::Every,
        description: "the recorder: every topic into an MCAP file",
    },
];

/// The table entry of this node name.
pub fn find_process(name: &str) -> Option<&'static ProcessSpec> {
    PROCESSES.iter().find(|p| p.name == name)
}

/// The processes as the Markdown table of `docs/topics.md`; a test checks the document
/// contains it verbatim. `porter-topics-peer processes` prints it.
pub fn markdown_table() -> String {
    use core::fmt::Write;
    let mut s = String::from(
        "| process | program | systemd unit | real-time | on its death | publishes | reads |\n\
         |---|---|---|---|---|---|---|\n",
    );
    for p in &PROCESSES {
        let list = |it: &mut dyn Iterator<Item = &TopicSpec>| {
            let v: Vec<String> = it.map(|t| format!("`{}`", t.key)).collect();
            if v.is_empty() {
                "—".to_owned()
            } else {
                v.join(", ")
            }
        };
        let reads = match p.reads {
            Reads::Topics(t) => list(&mut t.iter()),
            Reads::Every => "every topic".to_owned(),
        };
        let _ = writeln!(
            s,
            "| `{}` | {} | {} | {} | {} | {} | {} |",
            p.name,
            p.command
                .map_or("any (a role)".to_owned(), |c| format!("`{}`", c.join(" "))),
            p.unit.map_or("—".to_owned(), |u| format!("`{u}`")),
            if p.realtime { "yes" } else { "no" },
            p.on_death
                .map_or("not watched".to_owned(), |l| l.name().to_owned()),
            list(&mut p.publishes()),
            reads,
        );
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::HashSet;

    #[test]
    fn names_units_and_programs_are_unique() {
        let mut names = HashSet::new();
        let mut units = HashSet::new();
        for p in &PROCESSES {
            assert!(names.insert(p.name), "{} twice", p.name);
            if let Some(u) = p.unit {
                assert!(units.insert(u), "{u} twice");
            }
            assert_eq!(find_process(p.name), Some(p));
            iceoryx2::prelude::NodeName::new(p.name).expect("a valid iceoryx2 node name");
        }
        for (u, _) in SYSTEM_UNITS {
            assert!(units.insert(u), "{u} is a process's unit too");
        }
        assert_eq!(process::ALL.len(), PROCESSES.len());
        for (a, p) in process::ALL.iter().zip(&PROCESSES) {
            assert_eq!(*a, p.name);
        }
    }

    #[test]
    fn every_topic_is_published_by_a_table_process() {
        for t in TOPICS {
            let p =
                find_process(t.publisher).unwrap_or_else(|| panic!("{}: {}", t.name, t.publisher));
            assert!(p.publishes().any(|x| x.name == t.name));
            // A process reading its own topic would be a loop through shared memory.
            assert!(
                !matches!(p.reads, Reads::Topics(l) if l.iter().any(|s| s.name == t.name)),
                "{}",
                t.name
            );
        }
    }

    #[test]
    fn docs_topics_md_lists_the_process_table() {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../../docs/topics.md");
        let doc = std::fs::read_to_string(path).expect("docs/topics.md");
        let table = markdown_table();
        assert!(
            doc.contains(&table),
            "docs/topics.md does not contain the process table; paste the output of \
             `porter-topics-peer processes`:\n{table}"
        );
    }
}
