//! The shipped file loads; each kind of bad file gives its key path and reason.

use std::path::{Path, PathBuf};

use porter_config::{Config, ConfigError};

fn shipped_path() -> PathBuf {
    PathBuf::from(porter_config::SHIPPED_CONFIG)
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
    let paper = cfg.mpc.preset("paper").unwrap();
    assert_eq!((paper.np, paper.moves.clone()), (30, vec![0, 1, 2, 3, 4]));
    assert_eq!(paper.ts, 0.08);
    assert_eq!((paper.constraint_substeps, paper.q_y_margin), (1, 0.0));
    // The robot runs the paper's MPC with its bounds held between the samples.
    assert_eq!(cfg.mpc.preset, "robot-80ms");
    assert_eq!(cfg.mpc.ts(), 0.08);
    assert_eq!(cfg.mpc.active().constraint_substeps, 4);
    assert!((cfg.roll_loop.omega_r - 2.0 * std::f64::consts::PI * 2.0).abs() < 1e-12);
    assert_eq!(cfg.mpc.bounds.theta_ref_min, -0.24);
    assert_eq!(cfg.plant_steps_per_sample(), 80);
    // Weights per second: × Ts (÷ Ts for the jerk) they are the paper's per-step (25), with the
    // τ and ω weights swapped in `paper`; the printed set is kept beside it.
    let w = paper.weights;
    let ts = paper.ts;
    let per_step = |x: f64| (x * ts * 1e9).round() / 1e9;
    assert_eq!(
        (per_step(w.q_y), per_step(w.tau), per_step(w.omega)),
        (10.0, 0.01, 20.0)
    );
    assert!((w.jerk / ts - 30.0).abs() < 1e-12);
    let p = cfg.mpc.preset("printed").unwrap().weights;
    assert_eq!(
        (per_step(p.q_y), per_step(p.tau), per_step(p.omega)),
        (10.0, 20.0, 0.01)
    );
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

/// `text` with the first line starting with `prefix` after the line `table` replaced.
fn in_table(text: &str, table: &str, prefix: &str, line: &str) -> String {
    let start = text
        .find(table)
        .unwrap_or_else(|| panic!("{table} in the config"));
    let at = start
        + text[start..]
            .lines()
            .scan(0, |off, l| {
                let here = *off;
                *off += l.len() + 1;
                Some((here, l))
            })
            .find(|(_, l)| l.trim_start().starts_with(prefix))
            .unwrap_or_else(|| panic!("{prefix} in {table}"))
            .0;
    let end = at + text[at..].find('\n').unwrap();
    format!("{}{}{}", &text[..at], line, &text[end..])
}

#[test]
fn moves_must_increase_from_zero_below_np() {
    let t = "[mpc.presets.fast-20ms]";
    let cases = [
        ("moves = [1, 2]", "the first move is at sample 0"),
        ("moves = [0, 4, 4]", "strictly increasing"),
        ("moves = [0, 8, 4]", "strictly increasing"),
        (
            "moves = [0, 1, 120]",
            "every move must be below mpc.presets.fast-20ms.Np = 120",
        ),
        ("moves = []", "at least one move"),
    ];
    for (line, reason) in cases {
        let e = err_of(&in_table(&shipped_text(), t, "moves =", line));
        assert_eq!(e.key(), "mpc.presets.fast-20ms.moves", "{line}");
        assert!(e.to_string().contains(reason), "{line}: {e}");
    }
    let e = err_of(&in_table(&shipped_text(), t, "Np =", "Np = 0"));
    assert_eq!(e.key(), "mpc.presets.fast-20ms.Np");
    let e = err_of(&in_table(
        &shipped_text(),
        t,
        "constraint_intervals =",
        "constraint_intervals = 121",
    ));
    assert_eq!(e.key(), "mpc.presets.fast-20ms.constraint_intervals");
    assert!(
        e.to_string()
            .contains("must be <= mpc.presets.fast-20ms.Np = 120"),
        "{e}"
    );
}

#[test]
fn every_preset_ts_must_be_a_multiple_of_the_plant_step() {
    let e = err_of(&in_table(
        &shipped_text(),
        "[mpc.presets.fast-10ms]",
        "Ts =",
        "Ts = 0.0105",
    ));
    assert_eq!(e.key(), "scenario.plant_dt");
    assert!(
        e.to_string().contains("mpc.presets.fast-10ms.Ts = 0.0105"),
        "{e}"
    );
}

#[test]
fn the_plan_delay_must_stay_below_ts() {
    let e = err_of(&with_line("max_plan_delay =", "max_plan_delay = 0.08"));
    assert_eq!(e.key(), "mpc.max_plan_delay");
    assert!(
        e.to_string()
            .contains("active preset's mpc.presets.robot-80ms.Ts = 0.08"),
        "{e}"
    );
}

#[test]
fn soft_penalties_and_the_working_set_are_checked() {
    let e = err_of(&in_table(
        &shipped_text(),
        "[mpc.soft]",
        "q_y =",
        "q_y = 0.0",
    ));
    assert_eq!(e.key(), "mpc.soft.q_y");
    let e = err_of(&with_line("working_set_rows =", "working_set_rows = 0"));
    assert_eq!(e.key(), "mpc.solver.working_set_rows");
    let e = err_of(&with_line("max_rounds =", "max_rounds = 0"));
    assert_eq!(e.key(), "mpc.solver.max_rounds");
}

#[test]
fn wrong_type_and_missing_key_name_the_key() {
    let e = err_of(&in_table(
        &shipped_text(),
        "[mpc.presets.paper]",
        "Ts =",
        "Ts = \"fast\"",
    ));
    assert_eq!(e.key(), "mpc.presets.paper.Ts");
    assert!(e.to_string().contains("invalid type"), "{e}");
    let e = err_of(&with_line("zeta_r", ""));
    assert_eq!(e.key(), "roll_loop");
    assert!(e.to_string().contains("missing field `zeta_r`"), "{e}");
}

#[test]
fn unknown_preset_and_bad_weights_are_rejected() {
    let e = err_of(&with_line("preset =", "preset = \"fastest\""));
    assert_eq!(e.key(), "mpc.preset");
    assert!(e.to_string().contains("\"fastest\""), "{e}");
    let text = shipped_text().replacen("delta_omega_ref = 0.08", "delta_omega_ref = 0.0", 1);
    let e = err_of(&text);
    assert_eq!(e.key(), "mpc.presets.paper.weights.delta_omega_ref");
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
    let t = "[mpc.presets.robot-80ms]";
    let e = err_of(&in_table(
        &shipped_text(),
        t,
        "q_y_margin =",
        "q_y_margin = 0.09",
    ));
    assert_eq!(e.key(), "mpc.presets.robot-80ms.q_y_margin");
    assert!(e.to_string().contains("must leave room"), "{e}");
    let e = err_of(&in_table(
        &shipped_text(),
        t,
        "constraint_substeps =",
        "constraint_substeps = 0",
    ));
    assert_eq!(e.key(), "mpc.presets.robot-80ms.constraint_substeps");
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

/// A constraint-point count that overflows usize is a config error with its key, not a panic
/// (the config_mutate fuzz target found the overflow: fuzz/corpus/config_mutate/
/// regress-constraint-points-overflow).
#[test]
fn a_huge_constraint_interval_count_is_an_error_not_an_overflow() {
    let text = shipped_text().replacen(
        "constraint_intervals = 30",
        &format!("constraint_intervals = {}", i64::MAX),
        1,
    );
    assert_ne!(
        text,
        shipped_text(),
        "robot-80ms has constraint_intervals = 30"
    );
    let e = err_of(&text);
    assert!(
        e.to_string()
            .contains("mpc.presets.robot-80ms.constraint_intervals"),
        "{e}"
    );
}

#[test]
fn can_configure_is_write_or_verify() {
    let cfg = Config::load(&shipped_path()).unwrap();
    assert_eq!(cfg.can.configure, porter_config::ConfigureMode::Write);
    let verify = Config::from_toml_str(
        &with_line("configure =", "configure = \"verify\""),
        Path::new("test.toml"),
    )
    .unwrap();
    assert_eq!(verify.can.configure, porter_config::ConfigureMode::Verify);
    // Required, like every key: no silent default.
    let e = err_of(&with_line("configure =", ""));
    assert_eq!(e.key(), "can");
    assert!(e.to_string().contains("missing field `configure`"), "{e}");
    let e = err_of(&with_line("configure =", "configure = \"check\""));
    assert_eq!(e.key(), "can.configure");
    assert!(e.to_string().contains("unknown variant `check`"), "{e}");
}

/// The shipped text with `extra` inserted right before the `[can.wheel_right]` table (so it
/// belongs to `[can.wheel_left]`, or is a `[[can.wheel_left.sdo]]` table of its own).
fn with_wheel_left(extra: &str) -> String {
    let text = shipped_text();
    let at = text.find("[can.wheel_right]").unwrap();
    format!("{}{extra}\n{}", &text[..at], &text[at..])
}

#[test]
fn the_drives_cst_objects_are_optional_keys() {
    let cfg = Config::load(&shipped_path()).unwrap();
    let c = &cfg.can;
    assert!(c.wheel_left.interpolation_period && c.posture.interpolation_period);
    assert_eq!(c.wheel_left.max_torque_nm, Some(10.0));
    assert_eq!(c.posture.max_torque_nm, Some(12.06));
    assert_eq!(c.wheel_left.torque_slope_nm_s, None);
    assert!(c.wheel_left.sdo.is_empty());
    // A drive without them: nothing written.
    let text = in_table(
        &shipped_text(),
        "[can.wheel_right]",
        "interpolation_period",
        "",
    );
    let text = in_table(&text, "[can.wheel_right]", "max_torque_nm", "");
    let cfg = Config::from_toml_str(&text, Path::new("test.toml")).unwrap();
    assert!(!cfg.can.wheel_right.interpolation_period);
    assert_eq!(cfg.can.wheel_right.max_torque_nm, None);
    let slope = in_table(
        &shipped_text(),
        "[can.posture]",
        "max_torque_nm",
        "torque_slope_nm_s = 400.0",
    );
    let cfg = Config::from_toml_str(&slope, Path::new("test.toml")).unwrap();
    assert_eq!(cfg.can.posture.torque_slope_nm_s, Some(400.0));
    for (line, key, why) in [
        ("max_torque_nm = 0.0", "max_torque_nm", "must be > 0"),
        (
            "max_torque_nm = 700.0",
            "max_torque_nm",
            "at most 65535 per mille",
        ),
        (
            "torque_slope_nm_s = -5.0",
            "torque_slope_nm_s",
            "must be > 0",
        ),
        (
            "torque_slope_nm_s = 0.0001",
            "torque_slope_nm_s",
            "1 … 4294967295",
        ),
    ] {
        let e = err_of(&in_table(
            &shipped_text(),
            "[can.wheel_left]",
            "max_torque_nm",
            line,
        ));
        assert_eq!(e.key(), format!("can.wheel_left.{key}"), "{line}");
        assert!(e.to_string().contains(why), "{e}");
    }
    let e = err_of(&in_table(
        &shipped_text(),
        "[can.posture]",
        "interpolation_period",
        "interpolation_period = 1",
    ));
    assert_eq!(e.key(), "can.posture.interpolation_period");
    // A SYNC period of 3003 µs has no exact 0x60C2 form.
    let e = err_of(&with_line(
        "control_rate_hz",
        &format!("control_rate_hz = {}", 1e6 / 3003.0),
    ));
    assert_eq!(e.key(), "can.wheel_left.interpolation_period", "{e}");
    assert!(e.to_string().contains("the SYNC period 3003 µs"), "{e}");
}

#[test]
fn vendor_writes_are_a_table_per_write_checked_with_their_key_paths() {
    let two = "[[can.wheel_left.sdo]]\nindex = 0x2000\nsub = 0\ntype = \"u16\"\nvalue = 1500\n\
               [[can.wheel_left.sdo]]\nindex = 0x3001\nsub = 2\ntype = \"i8\"\nvalue = -3\n";
    let cfg = Config::from_toml_str(&with_wheel_left(two), Path::new("test.toml")).unwrap();
    let sdo = &cfg.can.wheel_left.sdo;
    assert_eq!(sdo.len(), 2);
    assert_eq!(
        (sdo[0].index, sdo[0].sub, sdo[0].data_type, sdo[0].value),
        (0x2000, 0, porter_config::SdoType::U16, 1500)
    );
    assert_eq!((sdo[1].index, sdo[1].value), (0x3001, -3));
    assert!(cfg.can.wheel_right.sdo.is_empty());
    // The same as an inline array in the drive's table.
    let inline = in_table(
        &shipped_text(),
        "[can.wheel_left]",
        "max_torque_nm",
        "max_torque_nm = 10.0\nsdo = [{ index = 0x2000, sub = 0, type = \"u16\", value = 1500 }]",
    );
    let cfg = Config::from_toml_str(&inline, Path::new("test.toml")).unwrap();
    assert_eq!(cfg.can.wheel_left.sdo[0].value, 1500);

    let one = |index: &str, sub: &str, ty: &str, value: &str| {
        with_wheel_left(&format!(
            "[[can.wheel_left.sdo]]\nindex = {index}\nsub = {sub}\ntype = {ty}\nvalue = {value}\n"
        ))
    };
    for (text, key, why) in [
        (
            one("0x2000", "0", "\"u8\"", "300"),
            "can.wheel_left.sdo[0].value",
            "must fit type = \"u8\" (0 … 255), got 300",
        ),
        (
            one("0x2000", "0", "\"u16\"", "-1"),
            "can.wheel_left.sdo[0].value",
            "(0 … 65535), got -1",
        ),
        (
            one("0x2000", "0", "\"i8\"", "-129"),
            "can.wheel_left.sdo[0].value",
            "(-128 … 127)",
        ),
        (
            one("0x2000", "0", "\"i32\"", "0x80000000"),
            "can.wheel_left.sdo[0].value",
            "got 2147483648",
        ),
        (
            one("0x0005", "0", "\"u8\"", "1"),
            "can.wheel_left.sdo[0].index",
            "got 0x0005",
        ),
        (
            one("0xA000", "0", "\"u8\"", "1"),
            "can.wheel_left.sdo[0].index",
            "device profile (0x6000 … 0x9FFF) area, got 0xa000",
        ),
        (
            one("0x6060", "0", "\"i8\"", "10"),
            "can.wheel_left.sdo[0].index",
            "0x6060 is porter's own: modes of operation: canio's boot writes it",
        ),
        (
            one("0x6072", "0", "\"u16\"", "500"),
            "can.wheel_left.sdo[0].index",
            "set it with max_torque_nm of the same table",
        ),
        (
            one("0x1A03", "1", "\"u32\"", "0"),
            "can.wheel_left.sdo[0].index",
            "a PDO parameter",
        ),
        (
            one("0x2000", "256", "\"u8\"", "1"),
            "can.wheel_left.sdo[0].sub",
            "u8",
        ),
        (
            one("0x2000", "0", "\"u64\"", "1"),
            "can.wheel_left.sdo[0].type",
            "unknown variant `u64`",
        ),
        (
            with_wheel_left("[[can.wheel_left.sdo]]\nindex = 0x2000\nsub = 0\ntype = \"u8\"\n"),
            "can.wheel_left.sdo[0]",
            "missing field `value`",
        ),
        (
            with_wheel_left(
                "[[can.wheel_left.sdo]]\nindex = 0x2000\nsubindex = 0\nsub = 0\ntype = \"u8\"\nvalue = 1\n",
            ),
            "can.wheel_left.sdo[0].subindex",
            "unknown field `subindex`",
        ),
    ] {
        let e = err_of(&text);
        assert_eq!(e.key(), key, "{e}");
        assert!(e.to_string().contains(why), "{e}");
    }
    // The second entry is named by its position.
    let e = err_of(&with_wheel_left(&format!(
        "{two}[[can.wheel_left.sdo]]\nindex = 0x2001\nsub = 0\ntype = \"u8\"\nvalue = 256\n"
    )));
    assert_eq!(e.key(), "can.wheel_left.sdo[2].value");
}

#[test]
fn the_feed_forwards_delay_and_yaw_lag_are_checked() {
    let text = shipped_text();
    let e = err_of(&in_table(
        &text,
        "[control]",
        "actuation_delay_periods",
        "actuation_delay_periods = 11",
    ));
    assert_eq!(e.key(), "control.actuation_delay_periods");
    assert!(e.to_string().contains("must be at most 10"), "{e}");
    let e = err_of(&in_table(
        &text,
        "[control]",
        "actuation_delay_periods",
        "actuation_delay_periods = -1",
    ));
    assert_eq!(e.key(), "control.actuation_delay_periods", "{e}");
    let e = err_of(&in_table(
        &text,
        "[control]",
        "yaw_time_constant",
        "yaw_time_constant = 0.0",
    ));
    assert_eq!(e.key(), "control.yaw_time_constant");
    assert!(e.to_string().contains("must be > 0, got 0"), "{e}");
}

#[test]
fn the_bags_lateral_offset_is_checked() {
    let text = shipped_text();
    let e = err_of(&in_table(
        &text,
        "[plant.payload]",
        "lateral_offset",
        "lateral_offset = 0.5",
    ));
    assert_eq!(e.key(), "plant.payload.lateral_offset");
    assert!(
        e.to_string()
            .contains("must be within ±plant.payload.height"),
        "{e}"
    );
    let e = err_of(&in_table(
        &text,
        "[plant.payload]",
        "lateral_offset",
        "lateral_offset = nan",
    ));
    assert_eq!(e.key(), "plant.payload.lateral_offset", "{e}");
    let ok = in_table(
        &text,
        "[plant.payload]",
        "lateral_offset",
        "lateral_offset = -0.05",
    );
    let c = Config::from_toml_str(&ok, Path::new("t.toml")).unwrap();
    assert_eq!(c.plant.payload.lateral_offset, -0.05);
}

#[test]
fn the_lateral_moments_prior_is_checked() {
    let text = shipped_text();
    for (line, reason) in [
        ("moment_prior_std = 0.0", "must be > 0, got 0"),
        ("moment_prior_std = -1.0", "must be > 0"),
    ] {
        let e = err_of(&in_table(
            &text,
            "[payload.identifier]",
            "moment_prior_std",
            line,
        ));
        assert_eq!(e.key(), "payload.identifier.moment_prior_std", "{e}");
        assert!(e.to_string().contains(reason), "{e}");
    }
    let without: String = text
        .lines()
        .filter(|l| !l.starts_with("moment_prior_std"))
        .map(|l| format!("{l}\n"))
        .collect();
    let e = err_of(&without);
    assert!(e.to_string().contains("moment_prior_std"), "{e}");
}
