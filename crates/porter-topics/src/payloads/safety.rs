//! `SafetyState` (watchdog → everyone) and `SafetyResetRequest` (status CLI → watchdog).

use iceoryx2::prelude::ZeroCopySend;

use crate::header::{code_enum, read_fixed_str, write_fixed_str};
use crate::{Header, impl_payload};

code_enum! {
    /// Safety level (DESIGN section 5), ordered by severity: `max` of two levels is the stricter.
    /// Code 0 is `Unknown` so that a zeroed sample never reads as OK; treat it as `Emergency`.
    pub enum SafetyLevel {
        /// Not decided (a zeroed sample). Consumers treat it as EMERGENCY.
        Unknown = 0 => "unknown",
        /// Everything nominal.
        Ok = 1 => "ok",
        /// MPC dead, stale or failing: control falls back to a conservative reference.
        Degraded = 2 => "degraded",
        /// Motion command stale or a recoverable fault: ramp v, ω to zero, then hold.
        SafeStop = 3 => "safe-stop",
        /// Estimator, control or canio dead/stale, drive fault, heartbeat or IMU lost,
        /// unrecoverable state: drives to quick-stop. Needs an explicit reset.
        Emergency = 4 => "emergency",
    }
}

impl SafetyLevel {
    /// The level consumers act on: `Unknown` counts as `Emergency`.
    pub const fn effective(self) -> SafetyLevel {
        match self {
            SafetyLevel::Unknown => SafetyLevel::Emergency,
            other => other,
        }
    }
}

code_enum! {
    /// Why the watchdog chose the current level. Append-only.
    pub enum SafetyReason {
        /// Nothing to report (level OK).
        None = 0 => "none",
        /// Watchdog just started and has not seen every topic yet.
        Startup = 1 => "startup",
        /// The MPC reference is stale or its process died.
        MpcStale = 2 => "mpc-stale",
        /// The MPC publishes, but the solves fail or fall back.
        MpcFailing = 3 => "mpc-failing",
        /// The motion command is stale or its process died.
        MotionCommandStale = 4 => "motion-command-stale",
        /// The state estimate is stale, invalid or its process died.
        EstimatorStale = 5 => "estimator-stale",
        /// The actuator command is stale, invalid or its process died.
        ControlStale = 6 => "control-stale",
        /// Sensor frames or drive status are stale, or canio died.
        CanioStale = 7 => "canio-stale",
        /// A drive reported a fault.
        DriveFault = 8 => "drive-fault",
        /// A node's heartbeat was lost.
        HeartbeatLost = 9 => "heartbeat-lost",
        /// The IMU stopped delivering.
        ImuLost = 10 => "imu-lost",
        /// The CAN bus is down.
        BusDown = 11 => "bus-down",
        /// A topic carried NaN / out-of-range data.
        InvalidData = 12 => "invalid-data",
        /// The state is outside what the controller can recover from.
        StateUnrecoverable = 13 => "state-unrecoverable",
        /// An iceoryx2 node of a porter process died.
        ProcessDied = 14 => "process-died",
        /// A topic's measured rate left the bounds around its nominal rate.
        RateOutOfBounds = 15 => "rate-out-of-bounds",
        /// The CAN controller is error-passive: the bus still works, but unreliably.
        BusErrors = 16 => "bus-errors",
        /// canio holds the drives in quick stop, or a drive is not in Operation enabled: the
        /// robot cannot balance (canio's reason, when it names no other cause).
        DrivesNotEnabled = 17 => "drives-not-enabled",
        /// The estimator is sure the bag is heavier than the robot may turn with
        /// (`payload.max_mass`), or so far off the centre line that standing alone needs
        /// more than the posture drive's bound (m g d > `mpc.bounds.tau_max`): no design
        /// can hold the bounds.
        PayloadOverMax = 18 => "payload-over-max",
        /// The payload identifier's estimate is implausible (outside [0, `payload.max_mass`]
        /// by more than 3 std + 0.5 kg) or diverging: the MPC plans with the robust design,
        /// control keeps following it.
        PayloadEstimateFault = 19 => "payload-estimate-fault",
    }
}

/// Length of [`SafetyState::reason_text`].
pub const REASON_TEXT_LEN: usize = 64;

/// The watchdog's decision, which control and canio obey.
///
/// Layout: 104 bytes, align 8.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ZeroCopySend, serde::Serialize, serde::Deserialize)]
#[repr(C)]
#[type_name("porter::SafetyState::v1")]
pub struct SafetyState {
    /// Header.
    pub header: Header,
    /// `CLOCK_MONOTONIC` when the current level was entered, ns.
    pub since_ns: u64,
    /// Explicit resets the watchdog accepted since it started.
    pub reset_count: u32,
    /// [`SafetyLevel`] code.
    pub level: u8,
    /// [`SafetyLevel`] code of the level before the last transition.
    pub previous_level: u8,
    /// [`SafetyReason`] code.
    pub reason: u8,
    /// Zero.
    #[serde(skip)]
    pub _reserved: u8,
    /// Human-readable detail, NUL-padded UTF-8 (e.g. "porter/state_estimate stale 12 ms").
    /// Use [`SafetyState::set_reason_text`] / [`SafetyState::reason_text`].
    #[serde(
        serialize_with = "crate::header::serialize_fixed_str",
        deserialize_with = "crate::header::deserialize_fixed_str"
    )]
    pub reason_text: [u8; REASON_TEXT_LEN],
}
impl_payload!(SafetyState, "porter::SafetyState::v1");

impl Default for SafetyState {
    fn default() -> Self {
        Self {
            header: Header::default(),
            since_ns: 0,
            reset_count: 0,
            level: SafetyLevel::Unknown.code(),
            previous_level: SafetyLevel::Unknown.code(),
            reason: SafetyReason::None.code(),
            _reserved: 0,
            reason_text: [0; REASON_TEXT_LEN],
        }
    }
}

impl SafetyState {
    /// The level; an unknown code reads as [`SafetyLevel::Unknown`].
    pub const fn level(&self) -> SafetyLevel {
        match SafetyLevel::from_code(self.level) {
            Some(level) => level,
            None => SafetyLevel::Unknown,
        }
    }

    /// The level to act on: unknown, or a sample that is not valid, counts as EMERGENCY.
    pub const fn effective_level(&self) -> SafetyLevel {
        if self.header.is_valid() {
            self.level().effective()
        } else {
            SafetyLevel::Emergency
        }
    }

    /// Sets the level.
    pub fn set_level(&mut self, level: SafetyLevel) {
        self.level = level.code();
    }

    /// Previous level (unknown codes read as `Unknown`).
    pub const fn previous_level(&self) -> SafetyLevel {
        match SafetyLevel::from_code(self.previous_level) {
            Some(level) => level,
            None => SafetyLevel::Unknown,
        }
    }

    /// The reason (`None` for a code this build does not know).
    pub const fn reason(&self) -> Option<SafetyReason> {
        SafetyReason::from_code(self.reason)
    }

    /// Sets the reason code.
    pub fn set_reason(&mut self, reason: SafetyReason) {
        self.reason = reason.code();
    }

    /// Sets the reason text, truncated to [`REASON_TEXT_LEN`] bytes at a character boundary.
    /// Returns `false` when it was truncated. Allocation-free.
    pub fn set_reason_text(&mut self, text: &str) -> bool {
        write_fixed_str(&mut self.reason_text, text)
    }

    /// The reason text (never panics, whatever bytes another process wrote).
    pub fn reason_text(&self) -> &str {
        read_fixed_str(&self.reason_text)
    }
}

/// The explicit reset the status CLI sends to leave EMERGENCY (the cause must be gone too).
///
/// The topic keeps no history, so a restarted watchdog never replays an old request; the
/// watchdog also ignores requests stamped before it started.
///
/// Layout: 32 bytes, align 8.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Default, ZeroCopySend, serde::Serialize, serde::Deserialize,
)]
#[repr(C)]
#[type_name("porter::SafetyResetRequest::v1")]
pub struct SafetyResetRequest {
    /// Header (`valid` = 1 for a real request).
    pub header: Header,
    /// Caller-chosen id, echoed in the watchdog's log so an operator can match request and
    /// effect.
    pub request_id: u64,
}
impl_payload!(SafetyResetRequest, "porter::SafetyResetRequest::v1");
