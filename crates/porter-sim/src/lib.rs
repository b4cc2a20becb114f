//! porter's simulated robot.
//!
//! - [`paper`]: the offline, deterministic reproduction of the paper's Fig. 7, 8 and 10 on the
//!   paper's own ("ideal") plant assumptions, using the same MPC library as the live stack.
//! - [`report`]: the CSV / JSON / PNG artefacts and the printed table.

pub mod paper;
pub mod plot;
pub mod report;
