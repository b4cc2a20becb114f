//! `StateEstimate`: the estimator's output, one per sensor frame.

use iceoryx2::prelude::ZeroCopySend;

use crate::header::code_enum;
use crate::{Header, impl_payload};

code_enum! {
    /// What the payload identifier says of its estimate (`porter_estimator::payload`).
    pub enum PayloadStatus {
        /// Not reported: a zeroed sample, or a recording made before StateEstimate v3.
        Unknown = 0 => "unknown",
        /// Not enough information yet (or the bag forgotten): the MPC plans robust.
        Identifying = 1 => "identifying",
        /// Confident: the [`estimate_valid::PAYLOAD_MASS`] bit is set with it.
        Confident = 2 => "confident",
        /// Outside [0, `payload.max_mass`] by more than 3 std + 0.5 kg: a fault (watchdog
        /// DEGRADED).
        Implausible = 3 => "implausible",
        /// The data keep failing to fit the estimate (repeated change resets): a fault
        /// (watchdog DEGRADED).
        Diverging = 4 => "diverging",
        /// Not confident, and its updates held by irregular sample steps (late SYNCs, lost
        /// frames: porter_estimator::payload::HELD_FOR_S): not a fault of the estimate, but
        /// nothing can identify the bag meanwhile, so the MPC plans robust and starts no
        /// identification wiggle. Added within StateEstimate v4 (same layout: a reader that
        /// does not know the code reads it as unknown).
        Held = 5 => "held",
    }
}

impl PayloadStatus {
    /// The identifier reports a fault in its estimate.
    pub const fn is_fault(self) -> bool {
        matches!(self, PayloadStatus::Implausible | PayloadStatus::Diverging)
    }
}

/// Bits of [`StateEstimate::validity`]: which groups of quantities the estimator vouches for.
/// `header.valid` = 1 only when every bit of [`estimate_valid::REQUIRED`] is set.
pub mod estimate_valid {
    /// `v`, `omega` (wheel odometry).
    pub const ODOMETRY: u32 = 1 << 0;
    /// `pitch`, `pitch_rate` (IMU).
    pub const PITCH: u32 = 1 << 1;
    /// `theta`, `theta_dot`, `theta_ddot` (posture encoder + IMU, filtered).
    pub const ROLL: u32 = 1 << 2;
    /// `lateral_accel`.
    pub const LATERAL_ACCEL: u32 = 1 << 3;
    /// `q_y` (measured ZMP, eq. (3)).
    pub const ZMP: u32 = 1 << 4;
    /// `tau` (posture actuator torque).
    pub const TORQUE: u32 = 1 << 5;
    /// The payload identifier is confident of `payload_mass` (porter_estimator::payload):
    /// enough informative samples, `payload_std` small, recent, plausible.
    pub const PAYLOAD_MASS: u32 = 1 << 6;
    /// The identifier has identified `payload_moment` (enough samples since its reset, recent).
    pub const PAYLOAD_MOMENT: u32 = 1 << 7;
    /// What control needs to balance: everything but the payload mass.
    pub const REQUIRED: u32 = ODOMETRY | PITCH | ROLL | LATERAL_ACCEL | ZMP | TORQUE;
    /// Name of each bit, index = bit number.
    pub const NAMES: [&str; 8] = [
        "odometry",
        "pitch",
        "roll",
        "lateral_accel",
        "zmp",
        "torque",
        "payload_mass",
        "payload_moment",
    ];
}

/// The robot's state as the estimator sees it, symbols as in the paper, SI units.
///
/// Layout: 160 bytes, align 8.
#[derive(
    Debug, Clone, Copy, PartialEq, Default, ZeroCopySend, serde::Serialize, serde::Deserialize,
)]
#[repr(C)]
#[type_name("porter::StateEstimate::v4")]
pub struct StateEstimate {
    /// Header.
    pub header: Header,
    /// Travel velocity v, m/s.
    pub v: f64,
    /// Turning angular velocity (yaw rate) ω, rad/s.
    pub omega: f64,
    /// Pitch angle of the body, rad.
    pub pitch: f64,
    /// Pitch rate, rad/s.
    pub pitch_rate: f64,
    /// Roll angle θ of the upper body, rad.
    pub theta: f64,
    /// Roll rate θ̇, rad/s.
    pub theta_dot: f64,
    /// Roll acceleration θ̈, rad/s².
    pub theta_ddot: f64,
    /// Lateral acceleration, m/s².
    pub lateral_accel: f64,
    /// Measured ZMP q_y by (3), m.
    pub q_y: f64,
    /// Posture actuator torque τ, N·m.
    pub tau: f64,
    /// Estimated mass of the bag in the basket, kg (0: empty; the identifier's prior mean,
    /// `payload.max_mass` / 2, until it has seen the roll move).
    pub payload_mass: f64,
    /// Its standard deviation, kg. Absent in a v1 recording, whose `payload_mass` was the
    /// upper body's nominal mass: read as unknown (∞), so no reader takes it for a bag.
    #[serde(default = "unknown_std")]
    pub payload_std: f64,
    /// `header.seq` of the sensor frame this estimate was computed from.
    pub sensor_seq: u64,
    /// `header.stamp_ns` of that sensor frame, ns.
    pub sensor_stamp_ns: u64,
    /// Bitmask, see [`estimate_valid`].
    pub validity: u32,
    /// [`PayloadStatus`] code (absent in a v1 / v2 recording: unknown).
    #[serde(default)]
    pub payload_status: u8,
    /// Zero.
    #[serde(skip)]
    pub _reserved: [u8; 3],
    /// The bag's lateral moment μ = m d, kg·m (d its offset from the centre line, +y at θ =
    /// 0; porter_model::LateralMoment). Absent before v4: 0, centred.
    #[serde(default)]
    pub payload_moment: f64,
    /// Its standard deviation, kg·m (absent before v4: unknown, ∞).
    #[serde(default = "unknown_std")]
    pub payload_moment_std: f64,
}
impl_payload!(StateEstimate, "porter::StateEstimate::v4");

/// `payload_std` of a recording made before it existed.
fn unknown_std() -> f64 {
    f64::INFINITY
}

impl StateEstimate {
    /// True when every bit of `mask` is set in `validity`.
    pub const fn has(&self, mask: u32) -> bool {
        self.validity & mask == mask
    }

    /// The payload identifier's status; `None` for a code this build does not know.
    pub const fn payload_status(&self) -> Option<PayloadStatus> {
        PayloadStatus::from_code(self.payload_status)
    }

    /// Sets the payload identifier's status.
    pub fn set_payload_status(&mut self, status: PayloadStatus) {
        self.payload_status = status.code();
    }
}
