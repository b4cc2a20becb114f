//! Every payload type that travels between porter processes.
//!
//! Rules, all checked by the layout tests:
//! - `#[repr(C)]`, `ZeroCopySend`, plain data (no pointers, no heap, no `bool` or Rust enums in
//!   shared memory: flags are `u8` 0/1, enums are `u8` codes with typed accessors);
//! - a stable, versioned `#[type_name("porter::<Type>::vN")]`;
//! - first field `header: Header`;
//! - explicit `_reserved` fields instead of implicit padding, so the size is the sum of the
//!   fields and every byte is initialised; sizes and alignments are pinned by tests;
//! - SI units (rad, rad/s, m, m/s, N·m, kg, ns), documented per field.

mod actuator;
mod drive;
mod estimate;
mod motion;
mod mpc;
mod safety;
mod sensor;
mod truth;

pub use actuator::ActuatorCommand;
pub use drive::{
    BusCounters, BusState, Cia402State, DriveStatus, MasterPhase, NODE_COUNT, NmtState, NodeRole,
    NodeStatus, QuickStopReason,
};
pub use estimate::{PayloadStatus, StateEstimate, estimate_valid};
pub use motion::MotionCommand;
pub use mpc::{FallbackKind, Generator, MpcReference, PayloadPlan, SolvePath, SolverStatus};
pub use safety::{REASON_TEXT_LEN, SafetyLevel, SafetyReason, SafetyResetRequest, SafetyState};
pub use sensor::{Drive, DriveFeedback, ImuFeedback, SensorFrame, missing};
pub use truth::{PlantTruth, SimPayload};

#[cfg(test)]
mod tests {
    use core::mem::{align_of, offset_of, size_of};

    use iceoryx2::prelude::ZeroCopySend;

    use super::*;
    use crate::{Header, Payload};

    fn type_name_of<T: ZeroCopySend>() -> &'static str {
        // SAFETY: reading the name has no preconditions; it is `unsafe` in iceoryx2 because an
        // implementor promises layout equality across processes.
        unsafe { <T as ZeroCopySend>::type_name() }
    }

    fn check<T: Payload>(size: usize) {
        assert_eq!(size_of::<T>(), size, "size of {}", T::TYPE_NAME);
        assert_eq!(align_of::<T>(), 8, "align of {}", T::TYPE_NAME);
        assert_eq!(
            type_name_of::<T>(),
            T::TYPE_NAME,
            "#[type_name] vs impl_payload!"
        );
        // porter::<Type>::v<N>: bumped on every layout change (docs/topics.md).
        let version = T::TYPE_NAME.rsplit("::v").next().unwrap_or("");
        assert!(
            T::TYPE_NAME.starts_with("porter::")
                && T::TYPE_NAME.contains("::v")
                && !version.is_empty()
                && version.bytes().all(|b| b.is_ascii_digit()),
            "{}",
            T::TYPE_NAME
        );
        let d = T::default();
        assert_eq!(*d.header(), Header::default());
        assert!(!d.header().is_valid(), "a default sample must not be valid");
    }

    #[test]
    fn payload_sizes_and_alignment_are_pinned() {
        assert_eq!(size_of::<Header>(), 24);
        assert_eq!(size_of::<DriveFeedback>(), 32);
        assert_eq!(size_of::<ImuFeedback>(), 48);
        assert_eq!(size_of::<NodeStatus>(), 32);
        assert_eq!(size_of::<BusCounters>(), 96);
        check::<SensorFrame>(192);
        check::<DriveStatus>(256);
        check::<ActuatorCommand>(120);
        check::<StateEstimate>(160);
        check::<MpcReference>(160);
        check::<MotionCommand>(40);
        check::<SafetyState>(104);
        check::<SafetyResetRequest>(32);
        check::<PlantTruth>(160);
        check::<SimPayload>(48);
    }

    #[test]
    fn header_is_first_and_offsets_are_pinned() {
        assert_eq!(offset_of!(Header, stamp_ns), 0);
        assert_eq!(offset_of!(Header, seq), 8);
        assert_eq!(offset_of!(Header, valid), 16);
        assert_eq!(offset_of!(SensorFrame, header), 0);
        assert_eq!(offset_of!(DriveStatus, header), 0);
        assert_eq!(offset_of!(ActuatorCommand, header), 0);
        assert_eq!(offset_of!(StateEstimate, header), 0);
        assert_eq!(offset_of!(MpcReference, header), 0);
        assert_eq!(offset_of!(MotionCommand, header), 0);
        assert_eq!(offset_of!(SafetyState, header), 0);
        assert_eq!(offset_of!(SafetyResetRequest, header), 0);
        assert_eq!(offset_of!(PlantTruth, header), 0);
        assert_eq!(offset_of!(SimPayload, header), 0);
        // A few inner offsets other languages (the DBC tooling, a recorder) would rely on.
        assert_eq!(offset_of!(SensorFrame, sync_counter), 24);
        assert_eq!(offset_of!(SensorFrame, wheel_left), 40);
        assert_eq!(offset_of!(SensorFrame, imu), 136);
        assert_eq!(offset_of!(SensorFrame, missing), 184);
        assert_eq!(offset_of!(DriveStatus, bus), 152);
        assert_eq!(offset_of!(DriveStatus, master_phase), 248);
        assert_eq!(offset_of!(SafetyState, reason_text), 40);
        assert_eq!(offset_of!(StateEstimate, validity), 136);
        assert_eq!(offset_of!(StateEstimate, payload_status), 140);
        assert_eq!(offset_of!(StateEstimate, payload_moment), 144);
        assert_eq!(offset_of!(SimPayload, lateral_offset), 40);
    }

    #[test]
    fn codes_round_trip() {
        fn round_trip<E: Copy + PartialEq + core::fmt::Debug>(
            all: &[E],
            code: fn(E) -> u8,
            from: fn(u8) -> Option<E>,
        ) {
            for (i, &e) in all.iter().enumerate() {
                assert_eq!(from(code(e)), Some(e));
                assert_eq!(code(e) as usize, i, "codes are dense and in order: {e:?}");
            }
            assert_eq!(from(200), None);
        }
        round_trip(NmtState::ALL, NmtState::code, NmtState::from_code);
        round_trip(Cia402State::ALL, Cia402State::code, Cia402State::from_code);
        round_trip(
            QuickStopReason::ALL,
            QuickStopReason::code,
            QuickStopReason::from_code,
        );
        round_trip(MasterPhase::ALL, MasterPhase::code, MasterPhase::from_code);
        round_trip(BusState::ALL, BusState::code, BusState::from_code);
        round_trip(NodeRole::ALL, NodeRole::code, NodeRole::from_code);
        round_trip(
            SolverStatus::ALL,
            SolverStatus::code,
            SolverStatus::from_code,
        );
        round_trip(
            FallbackKind::ALL,
            FallbackKind::code,
            FallbackKind::from_code,
        );
        round_trip(Generator::ALL, Generator::code, Generator::from_code);
        round_trip(SafetyLevel::ALL, SafetyLevel::code, SafetyLevel::from_code);
        round_trip(
            SafetyReason::ALL,
            SafetyReason::code,
            SafetyReason::from_code,
        );
        round_trip(
            PayloadStatus::ALL,
            PayloadStatus::code,
            PayloadStatus::from_code,
        );
        assert_eq!(NodeRole::ALL.len(), NODE_COUNT);
    }

    #[test]
    fn safety_level_orders_by_severity_and_defaults_to_emergency() {
        assert!(SafetyLevel::Emergency > SafetyLevel::SafeStop);
        assert!(SafetyLevel::SafeStop > SafetyLevel::Degraded);
        assert!(SafetyLevel::Degraded > SafetyLevel::Ok);
        let mut s = SafetyState::default();
        assert_eq!(s.level(), SafetyLevel::Unknown);
        assert_eq!(s.effective_level(), SafetyLevel::Emergency);
        s.set_level(SafetyLevel::Ok);
        assert_eq!(s.effective_level(), SafetyLevel::Emergency, "not valid yet");
        s.header.set_valid(true);
        assert_eq!(s.effective_level(), SafetyLevel::Ok);
        s.level = 77;
        assert_eq!(s.effective_level(), SafetyLevel::Emergency, "unknown code");
    }

    #[test]
    fn reason_text_helpers() {
        let mut s = SafetyState::default();
        assert!(s.set_reason_text("porter/state_estimate stale 12 ms"));
        assert_eq!(s.reason_text(), "porter/state_estimate stale 12 ms");
        assert!(!s.set_reason_text(&"x".repeat(100)));
        assert_eq!(s.reason_text().len(), REASON_TEXT_LEN);
        assert!(s.set_reason_text(""));
        assert_eq!(s.reason_text(), "");
    }

    #[test]
    fn sensor_frame_missing_bits() {
        let mut f = SensorFrame::default();
        assert!(f.complete());
        f.missing = missing::tpdo2(Drive::Posture) | missing::IMU_TPDO1_RATE;
        assert!(!f.complete());
        assert!(f.drive_complete(Drive::WheelLeft));
        assert!(!f.drive_complete(Drive::Posture));
        assert!(!f.imu_complete());
        let names: Vec<_> = f.missing_names().collect();
        assert_eq!(names, ["posture.tpdo2", "imu.tpdo1_rate"]);
        // Every named bit is inside ALL, and the bits are distinct.
        let mut seen = 0u32;
        for d in Drive::ALL {
            for bit in [missing::tpdo1(d), missing::tpdo2(d)] {
                assert_eq!(seen & bit, 0);
                seen |= bit;
            }
        }
        seen |= missing::IMU_TPDO1_RATE | missing::IMU_TPDO2_ACCEL;
        assert_eq!(seen, missing::ALL);
        f.drive_mut(Drive::WheelRight).velocity = 2.0;
        assert_eq!(f.drive(Drive::WheelRight).velocity, 2.0);
    }

    #[test]
    fn typed_accessors() {
        let mut d = DriveStatus::default();
        d.node_mut(NodeRole::Imu)
            .set_cia402(Cia402State::NotApplicable);
        d.node_mut(NodeRole::WheelLeft)
            .set_nmt(NmtState::Operational);
        d.set_phase(MasterPhase::Recovering);
        d.set_quick_stop(QuickStopReason::BusDown);
        d.set_bus(BusState::BusOff);
        assert_eq!(d.nodes[3].cia402(), Some(Cia402State::NotApplicable));
        assert_eq!(
            d.node(NodeRole::WheelLeft).nmt(),
            Some(NmtState::Operational)
        );
        assert_eq!(d.phase(), Some(MasterPhase::Recovering));
        assert_eq!(d.quick_stop(), Some(QuickStopReason::BusDown));
        assert_eq!(d.bus(), Some(BusState::BusOff));
        let mut m = MpcReference::default();
        assert!(!m.fallback_used());
        m.set_fallback(FallbackKind::Conventional);
        m.set_status(SolverStatus::PrimalInfeasible);
        assert!(m.fallback_used());
        assert!(!m.status().unwrap().is_usable());
        let mut e = StateEstimate {
            validity: estimate_valid::REQUIRED,
            ..Default::default()
        };
        assert!(e.has(estimate_valid::ZMP | estimate_valid::ROLL));
        assert!(!e.has(estimate_valid::PAYLOAD_MASS));
        e.validity |= estimate_valid::PAYLOAD_MASS;
        assert!(e.has(estimate_valid::PAYLOAD_MASS));
        let c = ActuatorCommand {
            posture_torque: f64::NAN,
            ..Default::default()
        };
        assert!(!c.torques_finite());
    }

    /// A v1 recording's estimate (no `payload_std`, `payload_mass` = the upper body's 17.76 kg)
    /// reads with an unknown std, so the watchdog's over-maximum rule cannot take it for a bag;
    /// a v4 estimate round-trips, a v3 one (no `payload_moment`) reads centred with an unknown
    /// std, and a v2 one (no `payload_status`) reads as unknown.
    #[test]
    fn a_v1_estimate_reads_with_an_unknown_payload_std() {
        let mut e = StateEstimate {
            payload_mass: 17.76,
            payload_std: 0.25,
            payload_moment: 0.5,
            payload_moment_std: 0.01,
            ..StateEstimate::default()
        };
        e.set_payload_status(PayloadStatus::Diverging);
        let v4 = serde_json::to_string(&e).unwrap();
        assert_eq!(serde_json::from_str::<StateEstimate>(&v4).unwrap(), e);
        let mut v1: serde_json::Value = serde_json::from_str(&v4).unwrap();
        v1.as_object_mut().unwrap().remove("payload_moment");
        v1.as_object_mut().unwrap().remove("payload_moment_std");
        let v3: StateEstimate = serde_json::from_value(v1.clone()).unwrap();
        e.payload_moment = 0.0;
        e.payload_moment_std = f64::INFINITY;
        assert_eq!(v3, e);
        v1.as_object_mut().unwrap().remove("payload_status");
        let read: StateEstimate = serde_json::from_value(v1.clone()).unwrap();
        assert_eq!(read.payload_status(), Some(PayloadStatus::Unknown));
        v1.as_object_mut().unwrap().remove("payload_std");
        let read: StateEstimate = serde_json::from_value(v1).unwrap();
        e.payload_std = f64::INFINITY;
        e.payload_status = PayloadStatus::Unknown.code();
        assert_eq!(read, e);
    }
}
