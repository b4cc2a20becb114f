//! `MotionCommand`: what the upper "follow the human" layer asks for.

use iceoryx2::prelude::ZeroCopySend;

use crate::{Header, impl_payload};

/// Travel speed and turn-rate target from the upper layer (or its stand-in).
///
/// Layout: 40 bytes, align 8.
#[derive(
    Debug, Clone, Copy, PartialEq, Default, ZeroCopySend, serde::Serialize, serde::Deserialize,
)]
#[repr(C)]
#[type_name("porter::MotionCommand::v1")]
pub struct MotionCommand {
    /// Header.
    pub header: Header,
    /// Travel velocity reference v_ref, m/s.
    pub v_ref: f64,
    /// Turning angular velocity target ω_refc, rad/s.
    pub omega_refc: f64,
}
impl_payload!(MotionCommand, "porter::MotionCommand::v1");
