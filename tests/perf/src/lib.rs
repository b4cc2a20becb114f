//! porter's performance gate (`tests/perf/gate`, docs/performance.md): the instruction-count
//! benchmarks' fixed inputs and setups, and the comparison of measured figures with the
//! committed baselines.

pub mod candump;
pub mod fixture;
pub mod gate;
pub mod setups;

/// FNV-1a (64 bit) of `bytes`, hex: which configuration file a fixture or a baseline was
/// measured with (an identity, not a security hash).
pub fn fingerprint(bytes: &[u8]) -> String {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for &b in bytes {
        h ^= u64::from(b);
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    format!("{h:016x}")
}

/// The workspace's shipped configuration file.
pub fn config_path() -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/porter.toml")
}
