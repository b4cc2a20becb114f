//! Shared by the closed-loop tests.
#![allow(dead_code)]

use std::path::Path;

use porter_config::Config;
use porter_topics::{Header, StateEstimate, estimate_valid};

pub const CONFIG: &str = porter_config::SHIPPED_CONFIG;

pub fn cfg() -> Config {
    Config::load(Path::new(CONFIG)).expect("config/porter.toml")
}

/// A valid estimate with every required quantity (all zero), stamped `stamp_ns`, of sensor
/// frame `seq`.
pub fn estimate(stamp_ns: u64, seq: u64) -> StateEstimate {
    StateEstimate {
        header: Header {
            stamp_ns,
            seq,
            valid: 1,
            _reserved: [0; 7],
        },
        sensor_seq: seq,
        sensor_stamp_ns: stamp_ns,
        validity: estimate_valid::REQUIRED,
        ..StateEstimate::default()
    }
}
