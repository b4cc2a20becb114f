//! porter-status: a one-shot or live view of a running porter stack (docs/status.md).
//!
//! - [`gather`]: the I/O — a node named `status`, a subscriber per registry topic (opened
//!   generically with [`porter_topics::visit_topics`]), one window of samples while sleeping in
//!   a WaitSet, then iceoryx2's node list.
//! - [`snapshot`]: the pure part — [`Observations`] fed sample by sample with time as an input,
//!   and the [`Snapshot`] built from them: process liveness, per-topic measured rate vs nominal,
//!   age, valid flag and staleness, and the safety-relevant values (q_y margins, MPC step time,
//!   solver status and fallback, safety level, drive states, canio's phase).
//! - [`format`]: the table and the JSON object.
//! - [`reset`]: `porter-status reset`, the explicit reset out of EMERGENCY.
//! - [`windows`]: the overlapping sampling windows of `--watch` (pure).
//! - [`view`]: the live screen of `--watch`, a snapshot drawn into a ratatui buffer (pure; the
//!   terminal is the binary's `watch` module).

pub mod format;
pub mod gather;
pub mod reset;
pub mod snapshot;
pub mod view;
pub mod windows;

pub use gather::{Probe, Settings, StatusError, gather};
pub use snapshot::{Observations, Snapshot};
