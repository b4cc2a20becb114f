//! Shared test fixtures: the shipped configuration.
#![allow(dead_code)]

use std::path::Path;

use porter_config::Config;
use porter_mpc::{Mpc, MpcParams};

pub fn config() -> Config {
    Config::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/porter.toml")).unwrap()
}

pub fn mpc() -> Mpc {
    Mpc::new(MpcParams::from_config(&config())).unwrap()
}
