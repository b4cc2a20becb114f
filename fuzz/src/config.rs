//! The config side: arbitrary text as porter.toml ([`run_text`], target `config_text`) and the
//! shipped file with one value replaced, one key deleted or added, or the text cut short
//! ([`run_mutate`], target `config_mutate`).
//!
//! What porter-config promises (its crate doc): every value is checked at start-up, so the
//! crates that use it can trust it, and an error names the key path. So: parsing never panics;
//! an error renders and names a key; a file that loads also builds the CAN protocol's
//! parameters ([`porter_canopen::config::from_config`]) and holds no NaN or infinity; and a
//! mutation at a known key is reported at that key (or, for a check that compares two keys,
//! at the other one, see [`CROSS_CHECKS`]).
//!
//! [`KNOWN_GAPS`] lists what validation lets through today (found by these targets, reported,
//! not fixed here): the checks skip exactly those cases, so a fix only needs the list shortened.

use std::path::Path;

use porter_config::{Config, ConfigError};

use crate::Reader;

/// The keys of `[can.<drive>]` that may be left out (a drive without the CST object:
/// docs/can-protocol.md, "Boot"); every other key is required.
pub const OPTIONAL: [&str; 3] = ["interpolation_period", "max_torque_nm", "torque_slope_nm_s"];

/// The shipped configuration (the seed of every mutation).
pub const SHIPPED: &str = include_str!("../../config/porter.toml");

/// A `key = value` line of a TOML text (in its top-level tables, as porter.toml is written).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Leaf {
    /// Dotted key path as porter-config names it (`mpc.presets.paper.Ts`, `mpc.bounds.q_y_min`).
    pub path: String,
    /// The table it is in (`mpc.bounds`) and its key (`q_y_min`).
    pub table: String,
    pub key: String,
    /// Index of the line.
    pub line: usize,
    /// Byte range of the value in the whole text (the value without its comment).
    pub value: std::ops::Range<usize>,
}

/// The leaves of a text written like porter.toml: `[table]` headers, `key = value  # comment`,
/// comment lines. Values span one line.
pub fn leaves(text: &str) -> Vec<Leaf> {
    let mut out = Vec::new();
    let mut table = String::new();
    let mut offset = 0;
    for (line_no, line) in text.split_inclusive('\n').enumerate() {
        let start = offset;
        offset += line.len();
        let t = line.trim();
        if t.starts_with('[') {
            if let Some(end) = t.find(']') {
                table = t[1..end].trim().to_owned();
            }
            continue;
        }
        if t.is_empty() || t.starts_with('#') {
            continue;
        }
        let Some(eq) = line.find('=') else { continue };
        let key = line[..eq].trim().to_owned();
        let after = &line[eq + 1..];
        let body = after.split('#').next().unwrap_or("");
        let lead = body.len() - body.trim_start().len();
        let v_start = start + eq + 1 + lead;
        let v_end = v_start + body.trim().len();
        out.push(Leaf {
            path: format!("{table}.{key}"),
            table: table.clone(),
            key,
            line: line_no,
            value: v_start..v_end,
        });
    }
    out
}

/// Checks that compare two keys and are reported at the other key without naming the first
/// (porter-config's `Config::validate`): `(changed key, key the error names)`.
pub const CROSS_CHECKS: &[(&str, &str)] = &[
    // "mpc.presets.<name>.q_y_margin: must leave room between the q_y bounds" (the largest
    // margin, fast-10ms's, fails first)
    ("mpc.bounds.q_y_min", "mpc.presets.fast-10ms.q_y_margin"),
    ("mpc.bounds.q_y_max", "mpc.presets.fast-10ms.q_y_margin"),
    // "mpc.bounds.q_y_min: the q_y bounds must contain 0" (and tau, theta_ref)
    ("mpc.bounds.q_y_max", "mpc.bounds.q_y_min"),
    ("mpc.bounds.tau_max", "mpc.bounds.tau_min"),
    ("mpc.bounds.theta_ref_max", "mpc.bounds.theta_ref_min"),
    // "can.posture.rated_torque_nm: must cover the MPC's torque bound ... (mpc.bounds)"
    ("mpc.bounds.tau_min", "can.posture.rated_torque_nm"),
    ("mpc.bounds.tau_max", "can.posture.rated_torque_nm"),
    // "can.drive_rpdo_timeout_ms: must cover at least two SYNC periods"
    ("can.control_rate_hz", "can.drive_rpdo_timeout_ms"),
];

/// What validation lets through today: `(key, what)`. Each is skipped by exactly one check
/// below ([`gap_non_finite`], [`gap_from_config`]).
pub const KNOWN_GAPS: &[(&str, &str)] = &[
    (
        "can.control_rate_hz",
        "no lower bound: below 1 Hz the SYNC period exceeds the protocol's 1 s (from_config fails)",
    ),
    (
        "can.*.rated_torque_nm",
        "`> 0` only: below 0.0005 N·m it rounds to 0 mN·m (from_config fails)",
    ),
];

fn gap_non_finite(_path: &str) -> bool {
    // Fixed: estimator.hold_periods is validated, and the `>= 1` counts must be finite.
    false
}

fn gap_from_config(cfg: &Config) -> bool {
    let c = &cfg.can;
    c.control_rate_hz < 1.0
        || [&c.wheel_left, &c.wheel_right, &c.posture]
            .iter()
            .any(|d| (d.rated_torque_nm * 1000.0).round() < 1.0)
}

fn parse(text: &str) -> Result<Config, ConfigError> {
    Config::from_toml_str(text, Path::new("fuzz.toml"))
}

/// Every float of a TOML table, with its key path (arrays as `key[i]`).
fn floats(prefix: &str, t: &toml::Table, out: &mut Vec<(String, f64)>) {
    fn walk(path: String, v: &toml::Value, out: &mut Vec<(String, f64)>) {
        match v {
            toml::Value::Float(x) => out.push((path, *x)),
            toml::Value::Array(a) => {
                for (i, v) in a.iter().enumerate() {
                    walk(format!("{path}[{i}]"), v, out);
                }
            }
            toml::Value::Table(t) => floats(&path, t, out),
            _ => {}
        }
    }
    for (k, v) in t {
        let path = if prefix.is_empty() {
            k.clone()
        } else {
            format!("{prefix}.{k}")
        };
        walk(path, v, out);
    }
}

/// What must hold of a text that loaded.
fn check_loaded(cfg: &Config, text: &str) {
    assert_eq!(cfg.validate(), Ok(()));
    let _ = cfg.mpc.active();
    assert!(cfg.sync_period_us() >= 1);
    assert!(cfg.plant_steps_per_sample() >= 1);
    if !gap_from_config(cfg)
        && let Err(e) = porter_canopen::config::from_config(cfg)
    {
        panic!("a config that loads does not make the CAN parameters: {e}");
    }
    // A TOML integer above i64::MAX (`0xFFFFFFFFFFFFFFFF`) loads into an f64 key but has no
    // `toml::Value`: then there is nothing to walk (integers are finite anyway).
    let table: toml::Table = match text.parse() {
        Ok(t) => t,
        Err(e) => {
            assert!(
                e.to_string().contains("too large"),
                "it loaded, so it is TOML: {e}"
            );
            return;
        }
    };
    let mut all = Vec::new();
    floats("", &table, &mut all);
    for (path, x) in all {
        assert!(
            x.is_finite() || gap_non_finite(&path),
            "{path} = {x} loaded: every number must be finite"
        );
    }
}

/// What must hold of any result: an error renders, and names a key (or `<root>`).
fn check_any(text: &str, r: &Result<Config, ConfigError>) {
    match r {
        Ok(cfg) => check_loaded(cfg, text),
        Err(e) => {
            let key = e.key();
            assert!(!key.is_empty(), "{e}");
            let msg = e.to_string();
            assert!(
                msg.contains(key),
                "{msg:?} does not contain its key {key:?}"
            );
            assert!(!matches!(e, ConfigError::Read { .. }));
        }
    }
}

/// Does the error point at `path`?
pub fn names(e: &ConfigError, path: &str) -> bool {
    let key = e.key();
    key == path
        || key.starts_with(&format!("{path}["))
        || key.starts_with(&format!("{path}."))
        || (matches!(e, ConfigError::Invalid { .. }) && e.to_string().contains(path))
        || CROSS_CHECKS.contains(&(path, key))
}

/// Is `s`, followed by `rest` (what follows the value on its line: spaces, a comment, the
/// newline), exactly one TOML value, so that `key = s` changes one value and nothing else?
/// (`rest` matters: `"1\r"` is a value before a newline, not before a comment.)
pub fn is_one_value(s: &str, rest: &str) -> bool {
    match format!("v = {s}{rest}").parse::<toml::Table>() {
        Ok(t) => t.len() == 1 && t.contains_key("v"),
        Err(_) => false,
    }
}

/// Target `config_text`: the input as porter.toml.
pub fn run_text(data: &[u8]) {
    let text = String::from_utf8_lossy(data);
    let r = parse(&text);
    check_any(&text, &r);
}

fn shipped_leaves() -> &'static [Leaf] {
    static LEAVES: std::sync::OnceLock<Vec<Leaf>> = std::sync::OnceLock::new();
    LEAVES.get_or_init(|| {
        let l = leaves(SHIPPED);
        assert!(l.len() > 100, "porter.toml has {} leaves", l.len());
        l
    })
}

/// Target `config_mutate`. Input: leaf index (u16, modulo the number of leaves), a mode byte,
/// then the mode's argument. Modes: 0 replace the value by the rest of the input (text),
/// 1 delete the line, 2 add the key named by the rest of the input after it, 3 cut the text
/// short inside or after the value (u16 offset).
pub fn run_mutate(data: &[u8]) {
    let leaves = shipped_leaves();
    let mut r = Reader::new(data);
    let Some(i) = r.u16() else { return };
    let leaf = &leaves[usize::from(i) % leaves.len()];
    let Some(mode) = r.u8() else { return };
    let line_start = SHIPPED[..leaf.value.start].rfind('\n').map_or(0, |p| p + 1);
    let line_end = SHIPPED[leaf.value.end..]
        .find('\n')
        .map_or(SHIPPED.len(), |p| leaf.value.end + p + 1);
    match mode % 4 {
        0 => {
            let repl = String::from_utf8_lossy(r.rest());
            let text = format!(
                "{}{}{}",
                &SHIPPED[..leaf.value.start],
                repl,
                &SHIPPED[leaf.value.end..]
            );
            let res = parse(&text);
            check_any(&text, &res);
            if is_one_value(&repl, &SHIPPED[leaf.value.end..line_end])
                && let Err(e) = &res
            {
                assert!(
                    names(e, &leaf.path),
                    "{} = {repl:?}: the error does not name {}: {e}",
                    leaf.path,
                    leaf.path
                );
            }
            if *repl == SHIPPED[leaf.value.clone()] {
                assert!(res.is_ok(), "the shipped text must load: {res:?}");
            }
        }
        1 => {
            let text = format!("{}{}", &SHIPPED[..line_start], &SHIPPED[line_end..]);
            let res = parse(&text);
            check_any(&text, &res);
            if leaf.table.starts_with("can.") && OPTIONAL.contains(&leaf.key.as_str()) {
                assert!(res.is_ok(), "{} is optional: {res:?}", leaf.path);
                return;
            }
            let e = res.expect_err("a required key deleted");
            assert_eq!(e.key(), leaf.table, "{e}");
            assert!(
                e.to_string()
                    .contains(&format!("missing field `{}`", leaf.key)),
                "{e}"
            );
        }
        2 => {
            let name: String = String::from_utf8_lossy(r.rest())
                .chars()
                .filter(|c| c.is_ascii_alphanumeric() || *c == '_' || *c == '-')
                .take(40)
                .collect();
            if name.is_empty() {
                return;
            }
            let text = format!(
                "{}{name} = 1\n{}",
                &SHIPPED[..line_end],
                &SHIPPED[line_end..]
            );
            let res = parse(&text);
            check_any(&text, &res);
            let existing = leaves
                .iter()
                .any(|l| l.table == leaf.table && l.key == name);
            let sub = format!("[{}.{name}", leaf.table);
            let subtable =
                SHIPPED.contains(&format!("{sub}]")) || SHIPPED.contains(&format!("{sub}."));
            if !existing && !subtable {
                let e = res.expect_err("an unknown key");
                assert_eq!(e.key(), format!("{}.{name}", leaf.table), "{e}");
                assert!(
                    e.to_string().contains(&format!("unknown field `{name}`")),
                    "{e}"
                );
            }
        }
        _ => {
            let cut = leaf.value.start + usize::from(r.u16().unwrap_or(0));
            let mut cut = cut.min(SHIPPED.len());
            while !SHIPPED.is_char_boundary(cut) {
                cut -= 1;
            }
            let text = &SHIPPED[..cut];
            let res = parse(text);
            check_any(text, &res);
        }
    }
}
