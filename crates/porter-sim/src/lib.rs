//! porter's simulated robot.
//!
//! - [`paper`]: the offline, deterministic reproduction of the paper's Fig. 7, 8 and 10 on the
//!   paper's own ("ideal") plant assumptions, using the same MPC library as the live stack.
//! - [`report`]: the CSV / JSON / PNG artefacts and the printed table.
//! - [`bus_sim`]: the simulated robot on the bus — the three CiA 402 drives and the IMU of
//!   `porter-canopen` and the plant of `porter-model` behind them, pure (time is an input).
//! - [`inject`]: the `--inject AT:NODE:FAULT` fault schedule.
//! - [`drives`]: the `porter-sim drives` shell (SocketCAN + WaitSet) around [`bus_sim`].

pub mod bus_sim;
pub mod drives;
pub mod inject;
pub mod paper;
pub mod plot;
pub mod report;
