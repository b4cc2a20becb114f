//! The `porter-sim` tool's library: what its commands and the end-to-end tests run. The
//! simulated robot itself (plant, emulated devices, in-process robot, the paper's experiments)
//! is the `porter_simrobot` library; this crate puts it on a CAN interface and around a
//! running stack, and writes what it found.
//!
//! - [`report`]: the CSV / JSON / PNG artefacts and the printed table.
//! - [`plot`]: the figures.
//! - [`drives`]: the `porter-sim drives` shell (SocketCAN + WaitSet) around
//!   [`porter_simrobot::bus_sim`].
//! - [`live`]: `porter-sim scenario`, the motion source and recorder of a live run.
//! - [`up`]: `porter-sim up`, the launcher of the whole stack on a (v)can interface.

pub mod drives;
pub mod live;
pub mod plot;
pub mod report;
pub mod up;
