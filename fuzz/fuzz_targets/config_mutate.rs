//! The shipped porter.toml with one value replaced, a key deleted or added, or cut short
//! (porter_fuzz::config::run_mutate).
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| porter_fuzz::config::run_mutate(data));
