//! Shared by the closed-loop tests.
#![allow(dead_code)]

use std::path::Path;

use porter_config::Config;

pub const CONFIG: &str = porter_config::SHIPPED_CONFIG;

pub fn cfg() -> Config {
    Config::load(Path::new(CONFIG)).expect("config/porter.toml")
}
