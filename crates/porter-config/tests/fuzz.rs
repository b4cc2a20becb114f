//! Random mutations of the shipped porter.toml never panic the parser, and its errors name
//! the key: a value of the wrong type or a NaN/inf at a known key is reported at that key, a
//! deleted key at its table as `missing field` (but a drive's optional keys, [`OPTIONAL`], whose
//! absence is valid), an unknown key at its own path as
//! `unknown field`. Cut-short
//! and byte-mutated text only has to give an error that renders and names a key.
//!
//! The keys are read off the shipped file, so a new key is covered without a change here.
//! The coverage-guided counterpart is the cargo-fuzz project in fuzz/ (docs/fuzzing.md).

use std::path::{Path, PathBuf};

use porter_config::{Config, ConfigError};
use proptest::prelude::*;

/// The keys of `[can.<drive>]` that may be left out (a drive without the CST object:
/// docs/can-protocol.md, "Boot").
const OPTIONAL: [&str; 3] = ["interpolation_period", "max_torque_nm", "torque_slope_nm_s"];

fn shipped_path() -> PathBuf {
    PathBuf::from(porter_config::SHIPPED_CONFIG)
}

fn shipped() -> &'static str {
    static TEXT: std::sync::OnceLock<String> = std::sync::OnceLock::new();
    TEXT.get_or_init(|| std::fs::read_to_string(shipped_path()).unwrap())
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Kind {
    Float,
    Int,
    Bool,
    Str,
    FloatArray,
    /// A list of CPU numbers (`realtime.*.cpus`; shipped empty).
    IntArray,
}

/// One `key = value` line of the shipped file.
#[derive(Debug, Clone)]
struct Leaf {
    path: String,
    table: String,
    key: String,
    /// Byte range of the whole line (with its newline) and of the value.
    line: std::ops::Range<usize>,
    value: std::ops::Range<usize>,
    kind: Kind,
}

fn kind_of(v: &str) -> Kind {
    if v.starts_with('"') {
        Kind::Str
    } else if v == "[]" || (v.starts_with('[') && !v.contains('.')) {
        Kind::IntArray
    } else if v.starts_with('[') {
        Kind::FloatArray
    } else if v == "true" || v == "false" {
        Kind::Bool
    } else if v.parse::<i64>().is_ok() {
        Kind::Int
    } else {
        assert!(v.parse::<f64>().is_ok(), "unexpected value {v:?}");
        Kind::Float
    }
}

fn leaves() -> &'static [Leaf] {
    static LEAVES: std::sync::OnceLock<Vec<Leaf>> = std::sync::OnceLock::new();
    LEAVES.get_or_init(|| {
        let text = shipped();
        let mut out = Vec::new();
        let mut table = String::new();
        let mut offset = 0;
        for line in text.split_inclusive('\n') {
            let start = offset;
            offset += line.len();
            let t = line.trim();
            if let Some(rest) = t.strip_prefix('[') {
                table = rest[..rest.find(']').unwrap()].trim().to_owned();
                continue;
            }
            if t.is_empty() || t.starts_with('#') {
                continue;
            }
            let eq = line.find('=').unwrap();
            let body = line[eq + 1..].split('#').next().unwrap();
            let v_start = start + eq + 1 + (body.len() - body.trim_start().len());
            let value = v_start..v_start + body.trim().len();
            let key = line[..eq].trim().to_owned();
            out.push(Leaf {
                path: format!("{table}.{key}"),
                table: table.clone(),
                key,
                line: start..offset,
                kind: kind_of(&text[value.clone()]),
                value,
            });
        }
        assert!(out.len() > 100, "{} keys", out.len());
        out
    })
}

/// Every `[table]` of the shipped file, with the offset just after its header line.
fn tables() -> Vec<(String, usize)> {
    let text = shipped();
    let mut out = Vec::new();
    let mut offset = 0;
    for line in text.split_inclusive('\n') {
        offset += line.len();
        if let Some(rest) = line.trim().strip_prefix('[') {
            out.push((rest[..rest.find(']').unwrap()].trim().to_owned(), offset));
        }
    }
    out
}

fn parse(text: &str) -> Result<Config, ConfigError> {
    Config::from_toml_str(text, Path::new("fuzz.toml"))
}

fn with_value(leaf: &Leaf, value: &str) -> String {
    let t = shipped();
    format!("{}{value}{}", &t[..leaf.value.start], &t[leaf.value.end..])
}

/// Any result: an error renders as `file: key: reason` and names a key.
fn check_any(r: &Result<Config, ConfigError>) -> Result<(), TestCaseError> {
    if let Err(e) = r {
        let msg = e.to_string();
        prop_assert!(!e.key().is_empty(), "{}", msg);
        prop_assert!(msg.starts_with("fuzz.toml: "), "{}", msg);
        prop_assert!(
            msg.contains(e.key()),
            "{} does not contain {}",
            msg,
            e.key()
        );
    }
    Ok(())
}

/// Checks that compare two keys and are reported at the other key without naming the first
/// (`Config::validate`): `(changed key, key the error is reported at)`. A NaN bound fails
/// the q_y margin check before its own finiteness check, hence the first two.
const CROSS_CHECKS: &[(&str, &str)] = &[
    ("mpc.bounds.q_y_min", "mpc.presets.fast-10ms.q_y_margin"),
    ("mpc.bounds.q_y_max", "mpc.presets.fast-10ms.q_y_margin"),
    ("mpc.bounds.q_y_max", "mpc.bounds.q_y_min"),
    ("mpc.bounds.tau_max", "mpc.bounds.tau_min"),
    ("mpc.bounds.theta_ref_max", "mpc.bounds.theta_ref_min"),
    ("mpc.bounds.tau_min", "can.posture.rated_torque_nm"),
    ("mpc.bounds.tau_max", "can.posture.rated_torque_nm"),
    ("can.control_rate_hz", "can.drive_rpdo_timeout_ms"),
];

/// Float keys whose validation lets a non-finite value through (empty: `hold_periods` and the
/// `>= 1` counts, found by the fuzzer, are checked now). Add a key here only with a reason.
const NON_FINITE_ACCEPTED: &[(&str, &str)] = &[];

/// Does the error point at `path` (the key itself, an element of it, or the other key of a
/// comparison, whose message names `path` or which is listed in [`CROSS_CHECKS`])?
fn names(e: &ConfigError, path: &str) -> bool {
    let key = e.key();
    key == path
        || key.starts_with(&format!("{path}["))
        || (matches!(e, ConfigError::Invalid { .. }) && e.to_string().contains(path))
        || CROSS_CHECKS.contains(&(path, key))
}

/// Values of another type than `kind` (each a single TOML value).
fn wrong_types(kind: Kind) -> &'static [&'static str] {
    match kind {
        Kind::Float => &["\"1.0\"", "true", "[1.0]", "{ x = 1.0 }", "1979-05-27"],
        Kind::Int => &[
            "1.5",
            "\"7\"",
            "true",
            "[7]",
            "-1",
            "1e3",
            "18446744073709551616",
        ],
        Kind::Bool => &["1", "\"true\"", "1.0", "[true]"],
        Kind::Str => &["7", "true", "[\"a\"]", "{ a = \"b\" }"],
        // Not `[1.0, 2.0, 3.0, 4.0]`: a longer array loads today, its extra elements dropped
        // (the `[f64; 3]` of serde via toml; reported, not fixed here).
        Kind::FloatArray => &["1.0", "[1.0, 2.0]", "[\"a\", 1.0, 2.0]", "[]"],
        Kind::IntArray => &["1", "[1.5]", "[\"a\"]", "[-1]", "true"],
    }
}

const NON_FINITE: [&str; 6] = ["nan", "+nan", "-nan", "inf", "+inf", "-inf"];

proptest! {
    #![proptest_config(ProptestConfig { cases: 512, ..ProptestConfig::default() })]

    /// A value of the wrong type is a parse error at exactly that key.
    #[test]
    fn wrong_type_names_the_key(i in any::<prop::sample::Index>(), j in any::<prop::sample::Index>()) {
        let leaf = i.get(leaves());
        let value = *j.get(wrong_types(leaf.kind));
        let r = parse(&with_value(leaf, value));
        check_any(&r)?;
        let e = r.expect_err("a value of the wrong type must be rejected");
        prop_assert!(matches!(e, ConfigError::Parse { .. }), "{}", e);
        prop_assert!(
            e.key() == leaf.path || e.key().starts_with(&format!("{}[", leaf.path)),
            "{} = {}: reported at {} ({})", leaf.path, value, e.key(), e
        );
    }

    /// NaN and ±inf at a float key (or in a float array) are rejected, naming the key.
    #[test]
    fn non_finite_names_the_key(i in any::<prop::sample::Index>(), n in 0..NON_FINITE.len(), slot in 0usize..3) {
        let floats: Vec<&Leaf> = leaves()
            .iter()
            .filter(|l| matches!(l.kind, Kind::Float | Kind::FloatArray))
            .collect();
        let leaf = *i.get(&floats);
        let x = NON_FINITE[n];
        let value = if leaf.kind == Kind::FloatArray {
            let mut v = ["0.0"; 3];
            v[slot] = x;
            format!("[{}]", v.join(", "))
        } else {
            x.to_owned()
        };
        let r = parse(&with_value(leaf, &value));
        check_any(&r)?;
        if NON_FINITE_ACCEPTED.contains(&(leaf.path.as_str(), x)) {
            return Ok(());
        }
        let e = r.expect_err("a non-finite number must be rejected");
        prop_assert!(names(&e, &leaf.path), "{} = {}: reported at {} ({})", leaf.path, value, e.key(), e);
        if e.key() == leaf.path || e.key().starts_with(&format!("{}[", leaf.path)) {
            prop_assert!(matches!(e, ConfigError::Invalid { .. }), "{}", e);
        }
    }

    /// A deleted key is a `missing field` at its table.
    #[test]
    fn deleted_key_is_named(i in any::<prop::sample::Index>()) {
        let leaf = i.get(leaves());
        let t = shipped();
        let text = format!("{}{}", &t[..leaf.line.start], &t[leaf.line.end..]);
        let r = parse(&text);
        check_any(&r)?;
        if leaf.table.starts_with("can.") && OPTIONAL.contains(&leaf.key.as_str()) {
            prop_assert!(r.is_ok(), "{} is optional: {:?}", leaf.path, r.err());
            return Ok(());
        }
        let e = r.expect_err("every key is required");
        prop_assert_eq!(e.key(), leaf.table.as_str(), "{}", e);
        let missing = format!("missing field `{}`", leaf.key);
        prop_assert!(e.to_string().contains(&missing), "{}", e);
    }

    /// An unknown key in any table, or an unknown table, is reported at its own path.
    #[test]
    fn unknown_key_is_named(i in any::<prop::sample::Index>(), name in "[a-z][a-z0-9_]{0,12}", value in prop::sample::select(vec!["1", "1.0", "\"x\"", "true", "[1]"]), top in any::<bool>()) {
        let t = shipped();
        let tables = tables();
        let (table, at) = i.get(&tables).clone();
        let taken = leaves().iter().any(|l| l.table == table && l.key == name)
            || tables.iter().any(|(other, _)| {
                other.starts_with(&format!("{table}.{name}.")) || *other == format!("{table}.{name}")
            })
            || (top && tables.iter().any(|(other, _)| other.split('.').next() == Some(name.as_str())));
        prop_assume!(!taken);
        let (text, expect_key) = if top {
            (format!("{t}\n[{name}]\nx = {value}\n"), name.clone())
        } else {
            (format!("{}{name} = {value}\n{}", &t[..at], &t[at..]), format!("{table}.{name}"))
        };
        let r = parse(&text);
        check_any(&r)?;
        let e = r.expect_err("unknown keys are rejected");
        prop_assert_eq!(e.key(), expect_key.as_str(), "{}", e);
        let unknown = format!("unknown field `{name}`");
        prop_assert!(e.to_string().contains(&unknown), "{}", e);
    }

    /// Text cut short never panics; cut before the last key's line, it is an error.
    #[test]
    fn truncated_text_never_panics(cut in 0usize..20_000) {
        let t = shipped();
        let mut cut = cut.min(t.len());
        while !t.is_char_boundary(cut) {
            cut -= 1;
        }
        let r = parse(&t[..cut]);
        check_any(&r)?;
        if cut <= leaves().last().unwrap().line.start {
            prop_assert!(r.is_err(), "cut at {} loaded", cut);
        }
    }

    /// Random bytes overwritten or inserted anywhere never panic the parser.
    #[test]
    fn mutated_bytes_never_panic(edits in prop::collection::vec((0usize..20_000, any::<u8>(), any::<bool>()), 1..8)) {
        let mut bytes = shipped().as_bytes().to_vec();
        for (at, b, insert) in edits {
            let at = at % (bytes.len() + 1);
            if insert || at == bytes.len() {
                bytes.insert(at, b);
            } else {
                bytes[at] = b;
            }
        }
        // The loader reads text: invalid UTF-8 is an I/O error before the parser.
        let text = String::from_utf8_lossy(&bytes);
        let r = parse(&text);
        check_any(&r)?;
    }
}

/// The mutations start from a file that loads, with a key of every kind.
#[test]
fn shipped_file_loads_and_has_every_kind() {
    parse(shipped()).unwrap();
    for kind in [
        Kind::Float,
        Kind::Int,
        Kind::Bool,
        Kind::Str,
        Kind::FloatArray,
        Kind::IntArray,
    ] {
        assert!(leaves().iter().any(|l| l.kind == kind), "{kind:?}");
    }
}
