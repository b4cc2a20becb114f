//! The shipped file loads; each kind of bad file gives its key path and reason.

use std::path::{Path, PathBuf};

use porter_config::{Config, ConfigError};

fn shipped_path() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/porter.toml")
}

fn shipped_text() -> String {
    std::fs::read_to_string(shipped_path()).unwrap()
}

/// Replaces exactly one line starting with `prefix` (after trimming) by `line`.
fn with_line(prefix: &str, line: &str) -> String {
    let text = shipped_text();
    let hits = text
        .lines()
        .filter(|l| l.trim_start().starts_with(prefix))
        .count();
    assert_eq!(hits, 1, "prefix {prefix:?} must match one line");
    text.lines()
        .map(|l| {
            if l.trim_start().starts_with(prefix) {
                line
            } else {
                l
            }
        })
        .collect::<Vec<_>>()
        .join("\n")
}

fn err_of(text: &str) -> ConfigError {
    Config::from_toml_str(text, Path::new("test.toml")).expect_err("must be rejected")
}

#[test]
fn shipped_config_loads_with_table_one() {
    let cfg = Config::load(&shipped_path()).unwrap();
    assert_eq!(cfg.robot.m, 17.76);
    assert_eq!(cfg.robot.j, 1.12);
    assert_eq!(cfg.robot.h, 0.31);
    assert_eq!(cfg.robot.r, 0.10);
    assert_eq!((cfg.mpc.np, cfg.mpc.nu), (30, 5));
    assert_eq!(cfg.mpc.ts, 0.08);
    assert!((cfg.roll_loop.omega_r - 2.0 * std::f64::consts::PI * 2.0).abs() < 1e-12);
    assert_eq!(cfg.mpc.bounds.theta_ref_min, -0.24);
    assert_eq!(cfg.plant_steps_per_sample(), 80);
    // The default reproduces the paper; the printed set is kept beside it.
    let w = cfg.mpc.active_weights();
    assert_eq!((w.tau, w.omega), (0.01, 20.0));
    let p = cfg.mpc.preset("printed").unwrap();
    assert_eq!((p.q_y, p.tau, p.omega, p.jerk), (10.0, 20.0, 0.01, 30.0));
    assert_eq!(p.q_y_terminal, 1e5);
}

#[test]
fn unknown_key_is_rejected_with_its_path() {
    let text = with_line("q_y_max", "q_y_max = 0.080\nqy_maxx = 0.1");
    let e = err_of(&text);
    assert!(matches!(e, ConfigError::Parse { .. }), "{e}");
    assert!(e.key().starts_with("mpc.bounds"), "key {}", e.key());
    assert!(e.to_string().contains("unknown field `qy_maxx`"), "{e}");
}

#[test]
fn nan_is_rejected() {
    let e = err_of(&with_line("J =", "J = nan"));
    assert_eq!(e.key(), "robot.J");
    assert!(e.to_string().contains("finite"), "{e}");
}

#[test]
fn negative_mass_is_rejected() {
    let e = err_of(&with_line("M =", "M = -17.76"));
    assert_eq!(e.key(), "robot.M");
    assert!(e.to_string().contains("must be > 0, got -17.76"), "{e}");
}

#[test]
fn unordered_bounds_are_rejected() {
    let e = err_of(&with_line("q_y_min", "q_y_min = 0.09"));
    assert_eq!(e.key(), "mpc.bounds.q_y_min");
    assert!(
        e.to_string()
            .contains("must be < mpc.bounds.q_y_max = 0.08"),
        "{e}"
    );
}

#[test]
fn nu_greater_than_np_is_rejected() {
    let e = err_of(&with_line("Nu =", "Nu = 31"));
    assert_eq!(e.key(), "mpc.Np");
    assert!(
        e.to_string().contains("must be >= mpc.Nu = 31, got 30"),
        "{e}"
    );
    let e = err_of(&with_line("Nu =", "Nu = 0"));
    assert_eq!(e.key(), "mpc.Nu");
}

#[test]
fn wrong_type_and_missing_key_name_the_key() {
    let e = err_of(&with_line("Ts =", "Ts = \"fast\""));
    assert_eq!(e.key(), "mpc.Ts");
    assert!(e.to_string().contains("invalid type"), "{e}");
    let e = err_of(&with_line("zeta_r", ""));
    assert_eq!(e.key(), "roll_loop");
    assert!(e.to_string().contains("missing field `zeta_r`"), "{e}");
}

#[test]
fn unknown_preset_and_bad_weights_are_rejected() {
    let e = err_of(&with_line("weights =", "weights = \"fastest\""));
    assert_eq!(e.key(), "mpc.weights");
    assert!(e.to_string().contains("\"fastest\""), "{e}");
    let text = shipped_text().replacen("delta_omega_ref = 1.0", "delta_omega_ref = 0.0", 1);
    let e = err_of(&text);
    assert_eq!(e.key(), "mpc.weight_presets.paper.delta_omega_ref");
}

#[test]
fn plant_step_must_divide_the_sampling_period() {
    let e = err_of(&with_line("plant_dt", "plant_dt = 0.003"));
    assert_eq!(e.key(), "scenario.plant_dt");
}

#[test]
fn missing_file_and_bad_syntax_are_clear() {
    let e = Config::load(Path::new("/nonexistent/porter.toml")).unwrap_err();
    assert!(matches!(e, ConfigError::Read { .. }));
    assert!(e.to_string().contains("/nonexistent/porter.toml"), "{e}");
    let e = err_of("[robot\nM = 1");
    assert!(matches!(e, ConfigError::Parse { .. }), "{e}");
}

#[test]
fn can_section_is_checked() {
    let cfg = Config::load(&shipped_path()).unwrap();
    assert_eq!(cfg.can.wheel_left.node_id, 1);
    assert_eq!(cfg.can.imu.node_id, 4);
    assert_eq!(cfg.sync_period_us(), 2000);
    // A node id used twice names both keys.
    let text = shipped_text().replacen("node_id = 2", "node_id = 1", 1);
    let e = err_of(&text);
    assert_eq!(e.key(), "can.wheel_right.node_id");
    assert!(
        e.to_string()
            .contains("already used by can.wheel_left.node_id"),
        "{e}"
    );
    // The drives would time out between the master's heartbeats.
    let e = err_of(&with_line(
        "drive_heartbeat_consumer_ms",
        "drive_heartbeat_consumer_ms = 20",
    ));
    assert_eq!(e.key(), "can.drive_heartbeat_consumer_ms");
    // The posture drive must reach the MPC's torque bound.
    let text = shipped_text().replacen("rated_torque_nm = 20.0", "rated_torque_nm = 10.0", 1);
    let e = err_of(&text);
    assert_eq!(e.key(), "can.posture.rated_torque_nm");
    // A SYNC period that is not a whole number of µs.
    let e = err_of(&with_line("control_rate_hz", "control_rate_hz = 300.0"));
    assert_eq!(e.key(), "can.control_rate_hz");
}

#[test]
fn the_mpc_margin_and_substeps_are_checked() {
    let e = err_of(&with_line("q_y_margin =", "q_y_margin = 0.09"));
    assert_eq!(e.key(), "mpc.q_y_margin");
    assert!(e.to_string().contains("must leave room"), "{e}");
    let e = err_of(&with_line(
        "constraint_substeps =",
        "constraint_substeps = 0",
    ));
    assert_eq!(e.key(), "mpc.constraint_substeps");
    let e = err_of(&with_line(
        "support_half_width =",
        "support_half_width = 0.3",
    ));
    assert_eq!(e.key(), "plant.support_half_width");
    assert!(e.to_string().contains("plant.track_width / 2 = 0.2"), "{e}");
}

#[test]
fn realtime_settings_are_checked() {
    let cfg = Config::load(&shipped_path()).unwrap();
    let canio = cfg.realtime.of("canio").unwrap();
    assert_eq!(
        (canio.policy, canio.priority, canio.lock_memory),
        (porter_config::SchedPolicy::Fifo, 80, true)
    );
    assert!(cfg.realtime.of("status").is_none());
    // The real-time section is the last one: replace its first table's lines.
    let table = |policy: &str, priority: &str, cpus: &str| {
        let text = shipped_text();
        let start = text.find("[realtime.canio]").unwrap();
        let end = start + text[start..].find("lock_memory").unwrap();
        format!(
            "{}[realtime.canio]\npolicy = {policy}\npriority = {priority}\ncpus = {cpus}\n{}",
            &text[..start],
            &text[end..]
        )
    };
    let e = err_of(&table("\"fifo\"", "0", "[]"));
    assert_eq!(e.key(), "realtime.canio.priority");
    assert!(e.to_string().contains("1 ..= 99"), "{e}");
    let e = err_of(&table("\"fifo\"", "100", "[]"));
    assert_eq!(e.key(), "realtime.canio.priority");
    let e = err_of(&table("\"other\"", "5", "[]"));
    assert!(
        e.to_string().contains("must be 0 with policy \"other\""),
        "{e}"
    );
    let e = err_of(&table("\"deadline\"", "5", "[]"));
    assert_eq!(e.key(), "realtime.canio.policy");
    let e = err_of(&table("\"rr\"", "10", "[1, 1]"));
    assert_eq!(e.key(), "realtime.canio.cpus");
    assert!(e.to_string().contains("listed twice"), "{e}");
    let e = err_of(&table("\"rr\"", "10", "[4096]"));
    assert!(e.to_string().contains("< 1024"), "{e}");
    let ok = Config::from_toml_str(&table("\"rr\"", "10", "[0, 1]"), Path::new("t.toml")).unwrap();
    assert_eq!(ok.realtime.canio.cpus, vec![0, 1]);
}
