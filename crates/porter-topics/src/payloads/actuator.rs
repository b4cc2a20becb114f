//! `ActuatorCommand`: what control asks canio to send to the drives.

use iceoryx2::prelude::ZeroCopySend;

use crate::{Header, impl_payload};

/// Torque set-points for the three drives, published by control once per sensor frame.
///
/// canio sends the latest one every SYNC cycle; when it is older than canio's limit, has
/// `header.valid` = 0 or `enable` = 0, canio quick-stops the drives on its own.
///
/// Layout: 120 bytes, align 8.
///
/// It names every input of its step (as `MpcReference` does): the estimate by its sensor
/// frame, the latest MPC reference, motion command and safety state control had applied by
/// their `header.seq`, the reference it held pending (received, its plan not started yet:
/// control previews its θ_ref over the actuation delay), the safety state's arrival and the
/// step's own time, so that a replay (porter-record) feeds the controller exactly what the
/// process had.
#[derive(
    Debug, Clone, Copy, PartialEq, Default, ZeroCopySend, serde::Serialize, serde::Deserialize,
)]
#[repr(C)]
#[type_name("porter::ActuatorCommand::v3")]
pub struct ActuatorCommand {
    /// Header.
    pub header: Header,
    /// Left wheel torque, N·m.
    pub wheel_left_torque: f64,
    /// Right wheel torque, N·m.
    pub wheel_right_torque: f64,
    /// Posture (roll) actuator torque, N·m.
    pub posture_torque: f64,
    /// `header.seq` of the sensor frame this command was computed from (latency tracing).
    pub sensor_seq: u64,
    /// `header.stamp_ns` of that sensor frame, ns (sensor-to-command latency = own stamp − this).
    pub sensor_stamp_ns: u64,
    /// The time control stepped at (the `now` of its step, before the publish stamps the
    /// header), ns.
    pub step_ns: u64,
    /// `header.seq` of the last MPC reference control had applied (0: none yet).
    pub reference_seq: u64,
    /// `header.seq` of the MPC reference control held pending at this step: received before
    /// its plan's start (`sample_ns + plan_delay_ns`), applied then, its θ_ref previewed over
    /// the actuation delay meanwhile (0: none). Always the one received after
    /// `reference_seq`'s (v3).
    pub pending_reference_seq: u64,
    /// `header.seq` of the last motion command control had applied (0: none yet).
    pub motion_seq: u64,
    /// `header.seq` of the last safety state control had applied (0: none yet).
    pub safety_seq: u64,
    /// When that safety state reached control, ns (its freshness counts from its arrival).
    pub safety_rx_ns: u64,
    /// Fault-reset request counter: canio performs one fault reset (controlword bit 7 low, then
    /// high, then checks the statusword left Fault) each time this value changes.
    pub fault_reset_request: u32,
    /// 1 = drives may be enabled and follow the torques; 0 = disable.
    pub enable: u8,
    /// Zero.
    #[serde(skip)]
    pub _reserved: [u8; 3],
}
impl_payload!(ActuatorCommand, "porter::ActuatorCommand::v3");

impl ActuatorCommand {
    /// `enable` as a bool.
    pub const fn is_enabled(&self) -> bool {
        self.enable != 0
    }

    /// True when every torque is finite (canio must not send NaN or ∞ to a drive).
    pub fn torques_finite(&self) -> bool {
        self.wheel_left_torque.is_finite()
            && self.wheel_right_torque.is_finite()
            && self.posture_torque.is_finite()
    }
}
