//! porter's simulated robot, as a library: what other crates and tests simulate with. The
//! tool around it (`porter-sim`: the offline runs' reports and plots, the emulated drives on a
//! CAN interface, the live runner, the launcher) is in `crates/porter-sim`.
//!
//! - [`paper`]: the offline, deterministic reproduction of the paper's Fig. 7, 8 and 10 on the
//!   paper's own ("ideal") plant assumptions, using the same MPC library as the live stack;
//!   its [`Trajectory`](paper::Trajectory) is what every run becomes.
//! - [`bus_sim`]: the simulated robot on the bus — the three CiA 402 drives and the IMU of
//!   `porter-canopen` and the plant of `porter-model` behind them, pure (time is an input).
//! - [`sensors`]: the noise and biases of the emulated drives and IMU (`[plant.sensors]`).
//! - [`inject`]: the `--inject AT:NODE:FAULT` fault schedule.
//! - [`scenario`]: the whole-robot scenarios (motion profile, the figures' trajectory).
//! - [`full`]: the whole robot in one process, every process's core on a simulated clock
//!   (`porter-sim paper --plant full`).

pub mod bus_sim;
pub mod full;
pub mod inject;
pub mod paper;
pub mod scenario;
pub mod sensors;
