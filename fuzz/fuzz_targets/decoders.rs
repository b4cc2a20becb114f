//! Every CAN frame decoder of porter-canopen on arbitrary frames (porter_fuzz::canopen).
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| porter_fuzz::canopen::run_decoders(data));
