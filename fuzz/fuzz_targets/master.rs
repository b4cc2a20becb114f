//! The CANopen master, alone or on a bus with the emulated devices, fed frames, time, commands
//! and faults (porter_fuzz::canopen::run_master).
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| porter_fuzz::canopen::run_master(data));
