//! Arbitrary bytes as porter.toml (porter_fuzz::config::run_text).
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| porter_fuzz::config::run_text(data));
