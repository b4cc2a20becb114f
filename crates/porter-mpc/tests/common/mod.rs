//! Shared test fixtures: the shipped configuration.
#![allow(dead_code)]

use porter_config::Config;
use porter_mpc::{Mpc, MpcParams};

pub fn config() -> Config {
    Config::shipped().unwrap()
}

pub fn mpc() -> Mpc {
    Mpc::new(MpcParams::from_config(&config())).unwrap()
}
