//! `PlantTruth`: the simulated robot's true state, published by `porter-sim drives` so the
//! recorder and the end-to-end tests can judge the closed loop against the plant itself (not
//! against the estimator's view of it). A real robot has no such topic. `SimPayload`: the
//! scenario player's bag, put into the simulated robot's basket or taken out.

use iceoryx2::prelude::ZeroCopySend;

use crate::{Header, impl_payload};

/// The plant's true state at `header.stamp_ns` (the simulator's plant time on the
/// `CLOCK_MONOTONIC` axis), SI units, symbols as in the paper.
///
/// Layout: 160 bytes, align 8.
#[derive(
    Debug, Clone, Copy, PartialEq, Default, ZeroCopySend, serde::Serialize, serde::Deserialize,
)]
#[repr(C)]
#[type_name("porter::PlantTruth::v2")]
pub struct PlantTruth {
    /// Header. `valid` = 1 once the plant runs (the devices are powered).
    pub header: Header,
    /// Travel velocity v, m/s.
    pub v: f64,
    /// Turning angular velocity ω, rad/s.
    pub omega: f64,
    /// Pitch of the base (positive leaning forward), rad.
    pub pitch: f64,
    /// Pitch rate, rad/s.
    pub pitch_rate: f64,
    /// Roll θ of the upper body, rad.
    pub theta: f64,
    /// Roll rate θ̇, rad/s.
    pub theta_dot: f64,
    /// Roll acceleration θ̈, rad/s².
    pub theta_ddot: f64,
    /// Lateral (centripetal) acceleration v·ω, m/s².
    pub lateral_accel: f64,
    /// The true ZMP q_y by (3), m.
    pub q_y: f64,
    /// Posture actuator torque the drive applies, N·m.
    pub tau: f64,
    /// Wheel torques the drives apply [left, right], N·m.
    pub wheel_torque: [f64; 2],
    /// Heading (yaw angle), rad.
    pub yaw: f64,
    /// Distance travelled along the path, m.
    pub distance: f64,
    /// Mass of the bag in the basket, kg (`plant.payload`, [`SimPayload`]; absent in a v1
    /// recording, which had none: 0).
    #[serde(default)]
    pub payload_mass: f64,
    /// Plant steps integrated since power-on.
    pub plant_steps: u64,
    /// Times the roll joint ran into an end stop.
    pub end_stop_hits: u32,
    /// 1 once the robot tipped over (pitch beyond the limit or |q_y| beyond the support);
    /// latched until the simulator restarts.
    pub tipped: u8,
    /// Why: 0 none, 1 pitch forward/backward, 2 sideways (ZMP outside the support).
    pub tip_cause: u8,
    /// Zero.
    #[serde(skip)]
    pub _reserved: [u8; 2],
}
impl_payload!(PlantTruth, "porter::PlantTruth::v2");

impl PlantTruth {
    /// `tip_cause`: not tipped.
    pub const TIP_NONE: u8 = 0;
    /// `tip_cause`: the base pitched beyond `plant.pitch_limit`.
    pub const TIP_PITCH: u8 = 1;
    /// `tip_cause`: the ZMP left the support (`plant.support_half_width`).
    pub const TIP_SIDEWAYS: u8 = 2;

    /// `tipped` as a bool.
    pub const fn has_tipped(&self) -> bool {
        self.tipped != 0
    }
}

/// A bag put into the simulated robot's basket (or taken out: `mass` 0), from the scenario
/// player to `porter-sim drives` (simulation only: on a real robot a person does it).
///
/// Layout: 48 bytes, align 8.
#[derive(
    Debug, Clone, Copy, PartialEq, Default, ZeroCopySend, serde::Serialize, serde::Deserialize,
)]
#[repr(C)]
#[type_name("porter::SimPayload::v2")]
pub struct SimPayload {
    /// Header (`valid` = 1: a request to act on).
    pub header: Header,
    /// The bag's mass, kg (0: the basket is emptied).
    pub mass: f64,
    /// Its centre of gravity above the roll axis, m.
    pub height: f64,
    /// ... and off the centre line, +y at roll 0, m (absent in a v1 recording: centred).
    #[serde(default)]
    pub lateral_offset: f64,
}
impl_payload!(SimPayload, "porter::SimPayload::v2");
