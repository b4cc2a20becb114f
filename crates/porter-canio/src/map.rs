//! Pure mappings between the CANopen master's view ([`porter_canopen`]) and the topic payloads
//! ([`porter_topics`]). No state, no time, no allocation: each function is a value in, value
//! out, so the tests check them number by number.

use porter_canopen::cia402::State;
use porter_canopen::master::{IMU_SLOT, NODE_COUNT as MASTER_NODES, NodePhase, NodeReport};
use porter_canopen::{NmtState as CoNmt, NodeId, NodeKind, QuickStopCause};
use porter_canopen::{SensorCycle, TorqueCommand};
use porter_topics::{
    ActuatorCommand, Cia402State, Drive, DriveFeedback, ImuFeedback, MasterPhase, NmtState,
    NodeStatus as TopicNode, QuickStopReason, SensorFrame, missing,
};

// The payload's node order (NodeRole: wheel_left, wheel_right, posture, imu) is the master's
// slot order (drives at Axis::index, the IMU at IMU_SLOT).
const _: () = assert!(MASTER_NODES == porter_topics::NODE_COUNT && IMU_SLOT == 3);

/// The `missing` bits of a cycle: one bit per expected TPDO that did not arrive
/// ([`porter_topics::missing`]).
pub fn missing_bits(cycle: &SensorCycle) -> u32 {
    let mut m = 0;
    for (slot, drive) in Drive::ALL.into_iter().enumerate() {
        if !cycle.has(slot, 1) {
            m |= missing::tpdo1(drive);
        }
        if !cycle.has(slot, 2) {
            m |= missing::tpdo2(drive);
        }
    }
    if !cycle.has(IMU_SLOT, 1) {
        m |= missing::IMU_TPDO1_RATE;
    }
    if !cycle.has(IMU_SLOT, 2) {
        m |= missing::IMU_TPDO2_ACCEL;
    }
    m
}

/// One SYNC cycle as a `SensorFrame` (SI values as the master scaled them; a missing PDO's
/// fields hold the last value received). `valid` is decided by the caller; the header's stamp
/// and seq are the publisher's.
pub fn sensor_frame(cycle: &SensorCycle, valid: bool) -> SensorFrame {
    let drive = |i: usize| {
        let d = &cycle.drives[i];
        DriveFeedback {
            position: d.position_rad,
            velocity: d.velocity_rad_s,
            torque: d.torque_nm,
            statusword: d.tpdo1.statusword,
            _reserved: [0; 6],
        }
    };
    let mut f = SensorFrame {
        sync_counter: cycle.seq,
        sync_stamp_ns: cycle.sync_ns,
        wheel_left: drive(0),
        wheel_right: drive(1),
        posture: drive(2),
        imu: ImuFeedback {
            angular_rate: cycle.imu.rate_rad_s,
            acceleration: cycle.imu.accel_m_s2,
        },
        missing: missing_bits(cycle),
        ..SensorFrame::default()
    };
    f.header.set_valid(valid);
    f
}

/// The torques of a command, N·m, in the master's axis order.
pub fn torque_command(cmd: &ActuatorCommand) -> TorqueCommand {
    TorqueCommand {
        torque_nm: [
            cmd.wheel_left_torque,
            cmd.wheel_right_torque,
            cmd.posture_torque,
        ],
    }
}

/// A command the drives may follow: `header.valid` = 1 and `enable` = 1.
pub fn command_enabled(cmd: &ActuatorCommand) -> bool {
    cmd.header.is_valid() && cmd.is_enabled()
}

pub fn nmt_state(s: Option<CoNmt>) -> NmtState {
    match s {
        None => NmtState::Unknown,
        Some(CoNmt::BootUp) => NmtState::BootUp,
        Some(CoNmt::PreOperational) => NmtState::PreOperational,
        Some(CoNmt::Operational) => NmtState::Operational,
        Some(CoNmt::Stopped) => NmtState::Stopped,
    }
}

pub fn cia402_state(s: Option<State>) -> Cia402State {
    match s {
        None => Cia402State::Unknown,
        Some(State::NotReadyToSwitchOn) => Cia402State::NotReadyToSwitchOn,
        Some(State::SwitchOnDisabled) => Cia402State::SwitchOnDisabled,
        Some(State::ReadyToSwitchOn) => Cia402State::ReadyToSwitchOn,
        Some(State::SwitchedOn) => Cia402State::SwitchedOn,
        Some(State::OperationEnabled) => Cia402State::OperationEnabled,
        Some(State::QuickStopActive) => Cia402State::QuickStopActive,
        Some(State::FaultReactionActive) => Cia402State::FaultReactionActive,
        Some(State::Fault) => Cia402State::Fault,
    }
}

/// One node's status. `last_emcy_stamp_ns` is canio's (the master keeps no EMCY time).
pub fn node_status(n: &NodeReport, last_emcy_stamp_ns: u64) -> TopicNode {
    let drive = matches!(n.kind, NodeKind::Drive(_));
    let mut t = TopicNode {
        heartbeat_age_ns: n.heartbeat_age_ns.unwrap_or(u64::MAX),
        last_emcy_stamp_ns,
        emcy_count: n.emcy_count,
        statusword: if drive { n.statusword.unwrap_or(0) } else { 0 },
        last_emcy_code: n.last_emcy.map_or(0, |e| e.code),
        node_id: n.node.get(),
        heartbeat_lost: u8::from(n.heartbeat_lost),
        emcy_error_register: n.last_emcy.map_or(0, |e| e.register),
        ..TopicNode::default()
    };
    t.set_nmt(nmt_state(n.nmt));
    t.set_cia402(if drive {
        cia402_state(n.state)
    } else {
        Cia402State::NotApplicable
    });
    t
}

/// The master's quick-stop reason in the payload's terms. `imu` is the IMU's node id: anything
/// that concerns the IMU is [`QuickStopReason::ImuLost`]. `requested` is what canio itself
/// asked the quick stop for ([`QuickStopCause::Requested`] does not say).
///
/// - a drive in Fault, a drive that left Operation enabled by itself, a drive that rebooted or
///   reports pre-operational/stopped → `DriveFault` (the drive says it is not following);
/// - a drive's heartbeat or TPDOs lost → `HeartbeatLost` (canio lost the drive);
/// - bus-off (and the interface going down, which canio reports to the master as bus-off) →
///   `BusDown`.
pub fn quick_stop_reason(
    r: QuickStopCause,
    imu: NodeId,
    requested: Option<QuickStopReason>,
) -> QuickStopReason {
    if r.node() == Some(imu) {
        return QuickStopReason::ImuLost;
    }
    match r {
        QuickStopCause::CommandStale => QuickStopReason::CommandStale,
        QuickStopCause::DriveFault(_)
        | QuickStopCause::DriveStopped(_)
        | QuickStopCause::NodeRebooted(_)
        | QuickStopCause::NodeNotOperational(_) => QuickStopReason::DriveFault,
        QuickStopCause::HeartbeatLost(_) | QuickStopCause::TpdoLost(_) => {
            QuickStopReason::HeartbeatLost
        }
        QuickStopCause::BusOff => QuickStopReason::BusDown,
        QuickStopCause::Requested => requested.unwrap_or(QuickStopReason::SafetyState),
    }
}

/// Where the master is, from the nodes' boot phases (the bus-level phases `Recovering` and
/// `Stopped` are canio's, see [`crate::CanioCore`]).
pub fn boot_phase(nodes: &[NodeReport]) -> MasterPhase {
    if nodes.iter().any(|n| n.phase == NodePhase::WaitingBootUp) {
        MasterPhase::Booting
    } else if nodes
        .iter()
        .any(|n| matches!(n.phase, NodePhase::Configuring | NodePhase::Failed))
    {
        MasterPhase::Configuring
    } else {
        MasterPhase::Operational
    }
}

/// Every node started, heard and delivering: the data on the bus can be trusted.
pub fn nodes_operational(nodes: &[NodeReport]) -> bool {
    nodes
        .iter()
        .all(|n| n.phase == NodePhase::Operational && !n.heartbeat_lost && !n.tpdo_lost)
}

/// Short role name of a node for logs (`wheel_left`, …, `imu`, `master`).
pub fn role_name(role: Option<NodeKind>) -> &'static str {
    match role {
        Some(NodeKind::Drive(a)) => Drive::ALL[a.index()].name(),
        Some(NodeKind::Imu) => "imu",
        Some(NodeKind::Master) => "master",
        None => "unknown",
    }
}

/// The same reason as a short text for logs (the payload's name, e.g. `heartbeat-lost`).
pub fn master_reason_name(r: QuickStopCause) -> &'static str {
    match r {
        QuickStopCause::CommandStale => "command-stale",
        QuickStopCause::DriveFault(_) => "drive-fault",
        QuickStopCause::DriveStopped(_) => "drive-stopped",
        QuickStopCause::HeartbeatLost(_) => "heartbeat-lost",
        QuickStopCause::TpdoLost(_) => "tpdo-lost",
        QuickStopCause::NodeRebooted(_) => "node-rebooted",
        QuickStopCause::NodeNotOperational(_) => "node-not-operational",
        QuickStopCause::BusOff => "bus-off",
        QuickStopCause::Requested => "requested",
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use porter_canopen::master::{DriveSample, ImuSample};
    use porter_canopen::pdo::{DriveTpdo1, DriveTpdo2};

    #[test]
    fn missing_bits_follow_the_payload_constants() {
        let mut c = SensorCycle {
            received: SensorCycle::ALL_RECEIVED,
            ..SensorCycle::default()
        };
        assert_eq!(missing_bits(&c), 0);
        c.received = 0;
        assert_eq!(missing_bits(&c), missing::ALL);
        // Everything but the right wheel's TPDO2 (slot 1, bit 3) and the IMU's TPDO1 (slot 3,
        // bit 6).
        c.received = SensorCycle::ALL_RECEIVED & !(1 << 3) & !(1 << 6);
        assert_eq!(
            missing_bits(&c),
            missing::WHEEL_RIGHT_TPDO2 | missing::IMU_TPDO1_RATE
        );
        for bit in 0..8 {
            c.received = !(1u8 << bit);
            assert_eq!(missing_bits(&c), 1 << bit, "bit {bit}");
        }
    }

    #[test]
    fn sensor_frame_carries_the_si_values() {
        let drive = |k: f64| DriveSample {
            tpdo1: DriveTpdo1 {
                statusword: 0x0237,
                torque_actual: 0,
            },
            tpdo2: DriveTpdo2::default(),
            state: Some(State::OperationEnabled),
            position_rad: k,
            velocity_rad_s: -k,
            torque_nm: 0.5 * k,
        };
        let c = SensorCycle {
            seq: 42,
            sync_ns: 123_456_789,
            received: 0xFF,
            drives: [drive(1.0), drive(2.0), drive(3.0)],
            imu: ImuSample {
                rate_rad_s: [0.1, 0.2, 0.3],
                accel_m_s2: [1.0, 2.0, 9.81],
                ..ImuSample::default()
            },
        };
        let f = sensor_frame(&c, true);
        assert!(f.header.is_valid());
        assert_eq!(
            (f.sync_counter, f.sync_stamp_ns, f.missing),
            (42, 123_456_789, 0)
        );
        assert_eq!(f.wheel_left.position, 1.0);
        assert_eq!(f.wheel_right.velocity, -2.0);
        assert_eq!(f.posture.torque, 1.5);
        assert_eq!(f.posture.statusword, 0x0237);
        assert_eq!(f.imu.angular_rate, [0.1, 0.2, 0.3]);
        assert_eq!(f.imu.acceleration, [1.0, 2.0, 9.81]);
        assert!(!sensor_frame(&c, false).header.is_valid());
    }

    #[test]
    fn reasons_map_to_the_payload() {
        let n = NodeId::must;
        let imu = n(4);
        let m = |r| quick_stop_reason(r, imu, None);
        assert_eq!(
            m(QuickStopCause::CommandStale),
            QuickStopReason::CommandStale
        );
        assert_eq!(
            m(QuickStopCause::DriveFault(n(1))),
            QuickStopReason::DriveFault
        );
        assert_eq!(
            m(QuickStopCause::DriveStopped(n(2))),
            QuickStopReason::DriveFault
        );
        assert_eq!(
            m(QuickStopCause::NodeRebooted(n(3))),
            QuickStopReason::DriveFault
        );
        assert_eq!(
            m(QuickStopCause::NodeNotOperational(n(3))),
            QuickStopReason::DriveFault
        );
        assert_eq!(
            m(QuickStopCause::HeartbeatLost(n(2))),
            QuickStopReason::HeartbeatLost
        );
        assert_eq!(
            m(QuickStopCause::TpdoLost(n(1))),
            QuickStopReason::HeartbeatLost
        );
        assert_eq!(
            m(QuickStopCause::HeartbeatLost(imu)),
            QuickStopReason::ImuLost
        );
        assert_eq!(m(QuickStopCause::TpdoLost(imu)), QuickStopReason::ImuLost);
        assert_eq!(
            m(QuickStopCause::NodeRebooted(imu)),
            QuickStopReason::ImuLost
        );
        assert_eq!(m(QuickStopCause::BusOff), QuickStopReason::BusDown);
        assert_eq!(m(QuickStopCause::Requested), QuickStopReason::SafetyState);
        assert_eq!(
            quick_stop_reason(
                QuickStopCause::Requested,
                imu,
                Some(QuickStopReason::CommandDisabled)
            ),
            QuickStopReason::CommandDisabled
        );
    }

    #[test]
    fn states_map_one_to_one() {
        assert_eq!(nmt_state(None), NmtState::Unknown);
        assert_eq!(nmt_state(Some(CoNmt::Operational)), NmtState::Operational);
        assert_eq!(
            nmt_state(Some(CoNmt::PreOperational)),
            NmtState::PreOperational
        );
        assert_eq!(nmt_state(Some(CoNmt::Stopped)), NmtState::Stopped);
        assert_eq!(nmt_state(Some(CoNmt::BootUp)), NmtState::BootUp);
        assert_eq!(cia402_state(None), Cia402State::Unknown);
        for (s, t) in [
            (State::NotReadyToSwitchOn, Cia402State::NotReadyToSwitchOn),
            (State::SwitchOnDisabled, Cia402State::SwitchOnDisabled),
            (State::ReadyToSwitchOn, Cia402State::ReadyToSwitchOn),
            (State::SwitchedOn, Cia402State::SwitchedOn),
            (State::OperationEnabled, Cia402State::OperationEnabled),
            (State::QuickStopActive, Cia402State::QuickStopActive),
            (State::FaultReactionActive, Cia402State::FaultReactionActive),
            (State::Fault, Cia402State::Fault),
        ] {
            assert_eq!(cia402_state(Some(s)), t);
        }
    }

    #[test]
    fn command_needs_valid_and_enable() {
        let mut c = ActuatorCommand {
            enable: 1,
            ..Default::default()
        };
        assert!(!command_enabled(&c), "header not valid");
        c.header.set_valid(true);
        assert!(command_enabled(&c));
        c.enable = 0;
        assert!(!command_enabled(&c));
        c.enable = 7;
        assert!(command_enabled(&c), "any non-zero byte enables");
        c.wheel_left_torque = 1.0;
        c.wheel_right_torque = -2.0;
        c.posture_torque = 3.0;
        assert_eq!(torque_command(&c).torque_nm, [1.0, -2.0, 3.0]);
    }
}
