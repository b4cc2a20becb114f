//! porter-canio, the only process that touches the CAN bus: its testable part.
//!
//! - [`CanioCore`] (module [`core`]): owns the CANopen [`porter_canopen::Master`] and maps
//!   between it and the topic payloads — `SensorCycle` → `SensorFrame`, master status and
//!   counters → `DriveStatus`, `ActuatorCommand` → torque command / quick stop / fault reset,
//!   the safety state → quick stop. Time is an input; nothing allocates after construction.
//! - [`map`]: the pure value mappings (units, missing-PDO bits, states, reasons).
//! - [`EventLog`]: one fixed log line per event.
//! - [`sys`]: the SYNC timerfd and the interface's up flag.
//!
//! The process shell (`src/main.rs`, `src/shell.rs`) opens the ports and the socket and runs
//! one WaitSet over the socket, the SYNC timer and the subscribers. `docs/canio.md` describes
//! the process: CLI, mapping decisions, failure handling, measurements.

pub mod core;
mod log;
pub mod map;
pub mod sys;

pub use crate::core::{
    CanioCore, CanioEvent, CoreConfig, CoreError, Flushed, SocketCounters, Summary, Tick, TxOutcome,
};
pub use crate::log::EventLog;
