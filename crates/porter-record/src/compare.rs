//! Field-by-field comparison of a replayed payload with the recorded one, both as JSON values
//! (the recorded one parsed from the file, the replayed one serialised the same way), so one
//! routine serves every payload type and names fields as the file does (`imu.angular_rate[2]`).
//!
//! Numbers are compared bit for bit: integers exactly, `f64` by their bits (`-0.0` ≠ `0.0`).
//! The JSON round trip is exact: serde_json writes the shortest representation that reads back
//! to the same `f64`, and this crate reads with serde_json's `float_roundtrip`.

use std::collections::BTreeMap;

use serde::Serialize;
use serde_json::Value;

/// One field over a run of comparisons.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FieldDiff {
    /// Path in the payload (`wheel_left_torque`, `imu.angular_rate[0]`).
    pub field: String,
    /// Samples in which it differed.
    pub differing: u64,
    /// The largest |replayed − recorded| (0 when always identical; `None` for a non-numeric
    /// field that differed, or a field missing on one side).
    pub max_abs_diff: Option<f64>,
}

/// Accumulates [`FieldDiff`]s, in the order fields are first seen.
#[derive(Debug, Clone, Default)]
pub struct Comparison {
    fields: Vec<FieldDiff>,
    index: BTreeMap<String, usize>,
}

fn flatten<'a>(v: &'a Value, path: &mut String, out: &mut Vec<(String, &'a Value)>) {
    match v {
        Value::Object(m) => {
            for (k, x) in m {
                let len = path.len();
                if !path.is_empty() {
                    path.push('.');
                }
                path.push_str(k);
                flatten(x, path, out);
                path.truncate(len);
            }
        }
        Value::Array(a) => {
            for (i, x) in a.iter().enumerate() {
                let len = path.len();
                path.push_str(&format!("[{i}]"));
                flatten(x, path, out);
                path.truncate(len);
            }
        }
        leaf => out.push((path.clone(), leaf)),
    }
}

/// `None`: identical. `Some(d)`: differs by `d` (`None` inside: not a number).
fn leaf_diff(a: &Value, b: &Value) -> Option<Option<f64>> {
    match (a, b) {
        (Value::Number(x), Value::Number(y)) => {
            let int = |n: &serde_json::Number| {
                n.as_u64()
                    .map(i128::from)
                    .or_else(|| n.as_i64().map(i128::from))
            };
            match (int(x), int(y)) {
                (Some(p), Some(q)) => (p != q).then(|| Some((p - q).unsigned_abs() as f64)),
                _ => {
                    let (p, q) = (
                        x.as_f64().unwrap_or(f64::NAN),
                        y.as_f64().unwrap_or(f64::NAN),
                    );
                    (p.to_bits() != q.to_bits()).then(|| Some((p - q).abs()))
                }
            }
        }
        (a, b) if a == b => None,
        _ => Some(None),
    }
}

fn excluded(path: &str, exclude: &[&str]) -> bool {
    exclude.iter().any(|e| {
        path == *e
            || path
                .strip_prefix(e)
                .is_some_and(|rest| rest.starts_with('.') || rest.starts_with('['))
    })
}

/// The fields in which `replayed` and `recorded` differ, with the difference; `exclude` lists
/// fields (and subtrees) left out.
pub fn differences(
    replayed: &Value,
    recorded: &Value,
    exclude: &[&str],
) -> Vec<(String, Option<f64>)> {
    let (mut a, mut b) = (Vec::new(), Vec::new());
    flatten(replayed, &mut String::new(), &mut a);
    flatten(recorded, &mut String::new(), &mut b);
    let b: BTreeMap<&str, &Value> = b.iter().map(|(k, v)| (k.as_str(), *v)).collect();
    let mut out = Vec::new();
    let mut seen = 0;
    for (path, x) in &a {
        if excluded(path, exclude) {
            continue;
        }
        match b.get(path.as_str()) {
            Some(y) => {
                seen += 1;
                if let Some(d) = leaf_diff(x, y) {
                    out.push((path.clone(), d));
                }
            }
            None => out.push((path.clone(), None)),
        }
    }
    let recorded_fields = b.keys().filter(|k| !excluded(k, exclude)).count();
    if recorded_fields != seen {
        let a: BTreeMap<&str, ()> = a.iter().map(|(k, _)| (k.as_str(), ())).collect();
        for k in b.keys() {
            if !excluded(k, exclude) && !a.contains_key(k) {
                out.push(((*k).to_owned(), None));
            }
        }
    }
    out
}

/// True when `replayed` and `recorded` are identical outside `exclude` (what [`differences`]
/// would find empty, without building anything: the replay's hypotheses ask it often).
pub fn identical(replayed: &Value, recorded: &Value, exclude: &[&str]) -> bool {
    fn walk(a: &Value, b: &Value, path: &mut String, exclude: &[&str]) -> bool {
        if excluded(path, exclude) {
            return true;
        }
        match (a, b) {
            (Value::Object(x), Value::Object(y)) => {
                x.len() == y.len()
                    && x.iter().all(|(k, va)| {
                        let Some(vb) = y.get(k) else { return false };
                        let len = path.len();
                        if !path.is_empty() {
                            path.push('.');
                        }
                        path.push_str(k);
                        let same = walk(va, vb, path, exclude);
                        path.truncate(len);
                        same
                    })
            }
            (Value::Array(x), Value::Array(y)) => {
                // Array elements are never excluded on their own: compare them whole.
                x.len() == y.len() && x.iter().zip(y).all(|(p, q)| leaf_or_tree_same(p, q))
            }
            (a, b) => leaf_diff(a, b).is_none(),
        }
    }
    fn leaf_or_tree_same(a: &Value, b: &Value) -> bool {
        match (a, b) {
            (Value::Object(_) | Value::Array(_), _) => walk(a, b, &mut String::new(), &[]),
            _ => leaf_diff(a, b).is_none(),
        }
    }
    walk(replayed, recorded, &mut String::new(), exclude)
}

/// Serialises a replayed payload for [`differences`] (plain data: cannot fail; a failure reads
/// as `null`, which differs from any recorded sample).
pub fn to_value<T: Serialize>(x: &T) -> Value {
    serde_json::to_value(x).unwrap_or(Value::Null)
}

impl Comparison {
    /// Counts one comparison; returns the differing fields (empty: identical).
    pub fn add(&mut self, replayed: &Value, recorded: &Value, exclude: &[&str]) -> Vec<String> {
        let mut all = Vec::new();
        flatten(recorded, &mut String::new(), &mut all);
        for (path, _) in &all {
            if !excluded(path, exclude) && !self.index.contains_key(path) {
                self.index.insert(path.clone(), self.fields.len());
                self.fields.push(FieldDiff {
                    field: path.clone(),
                    differing: 0,
                    max_abs_diff: Some(0.0),
                });
            }
        }
        let diffs = differences(replayed, recorded, exclude);
        for (path, d) in &diffs {
            let i = *self.index.entry(path.clone()).or_insert_with(|| {
                self.fields.push(FieldDiff {
                    field: path.clone(),
                    differing: 0,
                    max_abs_diff: Some(0.0),
                });
                self.fields.len() - 1
            });
            let f = &mut self.fields[i];
            f.differing += 1;
            f.max_abs_diff = match (f.max_abs_diff, d) {
                (Some(m), Some(d)) => Some(m.max(*d)),
                _ => None,
            };
        }
        diffs.into_iter().map(|(p, _)| p).collect()
    }

    /// Every field compared so far, in first-seen order.
    pub fn fields(&self) -> &[FieldDiff] {
        &self.fields
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn bitwise_numbers_paths_and_exclusions() {
        let rec = json!({"header": {"stamp_ns": 5, "seq": 1, "valid": 1}, "x": 0.1, "v": [1.0, -0.0], "n": 18446744073709551615u64, "s": "a"});
        let same = rec.clone();
        assert!(differences(&same, &rec, &[]).is_empty());
        let mut other = rec.clone();
        other["header"]["stamp_ns"] = json!(6);
        other["v"][1] = json!(0.0);
        other["x"] = json!(f64::from_bits(0.1f64.to_bits() + 1)); // one ULP
        other["n"] = json!(18446744073709551614u64);
        other["s"] = json!("b");
        let d = differences(&other, &rec, &["header"]);
        let names: Vec<&str> = d.iter().map(|(p, _)| p.as_str()).collect();
        assert_eq!(names, ["n", "s", "v[1]", "x"]);
        assert_eq!(d[0].1, Some(1.0), "u64 compared exactly, not as f64");
        assert_eq!(d[1].1, None);
        assert_eq!(d[2].1, Some(0.0), "-0.0 and 0.0 differ in their bits");
        assert!(d[3].1.unwrap() > 0.0 && d[3].1.unwrap() < 1e-16);
        // "header" excludes its subtree, not a field merely starting with the word.
        let e = json!({"header": 1, "headers": 2});
        let f = json!({"header": 3, "headers": 4});
        assert_eq!(differences(&e, &f, &["header"]).len(), 1);
    }

    #[test]
    fn identical_agrees_with_differences() {
        let rec = json!({"header": {"stamp_ns": 5, "seq": 1}, "x": 0.1, "v": [1.0, -0.0], "n": [{"a": 1}]});
        let cases = [
            json!({"header": {"stamp_ns": 6, "seq": 2}, "x": 0.1, "v": [1.0, -0.0], "n": [{"a": 1}]}),
            json!({"header": {"stamp_ns": 5, "seq": 1}, "x": 0.1, "v": [1.0, 0.0], "n": [{"a": 1}]}),
            json!({"header": {"stamp_ns": 5, "seq": 1}, "x": 0.1, "v": [1.0, -0.0], "n": [{"a": 2}]}),
            json!({"header": {"stamp_ns": 5, "seq": 1}, "x": 0.1, "v": [1.0, -0.0]}),
            json!({"header": {"stamp_ns": 5, "seq": 1}, "x": 0.2, "v": [1.0, -0.0], "n": [{"a": 1}]}),
        ];
        for ex in [&["header.stamp_ns", "header.seq"][..], &[][..]] {
            for c in &cases {
                assert_eq!(
                    identical(c, &rec, ex),
                    differences(c, &rec, ex).is_empty(),
                    "{c} {ex:?}"
                );
            }
        }
        assert!(identical(&cases[0], &rec, &["header"]));
    }

    #[test]
    fn comparison_accumulates_per_field() {
        let mut c = Comparison::default();
        assert!(
            c.add(&json!({"a": 1.0, "b": 2}), &json!({"a": 1.0, "b": 2}), &[])
                .is_empty()
        );
        assert_eq!(
            c.add(&json!({"a": 1.5, "b": 2}), &json!({"a": 1.0, "b": 2}), &[]),
            ["a"]
        );
        assert_eq!(
            c.add(&json!({"a": 0.0, "b": 2}), &json!({"a": 1.0, "b": 2}), &[]),
            ["a"]
        );
        assert_eq!(
            c.add(&json!({"b": 2}), &json!({"a": 1.0, "b": 2}), &[]),
            ["a"]
        );
        let f = c.fields();
        assert_eq!(f[0].field, "a");
        assert_eq!(f[0].differing, 3);
        assert_eq!(
            f[0].max_abs_diff, None,
            "once missing, no number describes it"
        );
        assert_eq!(
            f[1],
            FieldDiff {
                field: "b".into(),
                differing: 0,
                max_abs_diff: Some(0.0)
            }
        );
    }
}
