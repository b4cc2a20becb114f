//! porter's simulated robot.
//!
//! - [`paper`]: the offline, deterministic reproduction of the paper's Fig. 7, 8 and 10 on the
//!   paper's own ("ideal") plant assumptions, using the same MPC library as the live stack.
//! - [`report`]: the CSV / JSON / PNG artefacts and the printed table.
//! - [`bus_sim`]: the simulated robot on the bus — the three CiA 402 drives and the IMU of
//!   `porter-canopen` and the plant of `porter-model` behind them, pure (time is an input).
//! - [`inject`]: the `--inject AT:NODE:FAULT` fault schedule.
//! - [`sensors`]: the noise and biases of the emulated drives and IMU (`[plant.sensors]`).
//! - [`drives`]: the `porter-sim drives` shell (SocketCAN + WaitSet) around [`bus_sim`].
//! - [`scenario`]: the whole-robot scenarios (motion profile, the figures' trajectory).
//! - [`full`]: `paper --plant full`, every process's core in one process on a simulated clock.
//! - [`live`]: `porter-sim scenario`, the motion source and recorder of a live run.
//! - [`up`]: `porter-sim up`, the launcher of the whole stack on a (v)can interface.

pub mod bus_sim;
pub mod drives;
pub mod full;
pub mod inject;
pub mod live;
pub mod paper;
pub mod plot;
pub mod report;
pub mod scenario;
pub mod sensors;
pub mod up;
