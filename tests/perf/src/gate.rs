//! Measured figures against the committed baselines (`tests/perf/baselines/<suite>.json`).
//!
//! A suite's file: what it was measured with (`meta`: toolchain, tools, configuration
//! fingerprint) and its figures, each a cost (lower is better) with its unit and the
//! regression tolerance of the suite: 3 % for instruction counts, 5 % for the guest's
//! latencies. A figure regresses when `now > baseline × (1 + tolerance)`; a figure of the
//! baseline that was not measured, or a measured one without a baseline, fails too (add it
//! with `--update`). Improvements pass and are adopted only by `tests/perf/gate --update`.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;

use anyhow::Context;
use serde::{Deserialize, Serialize};

/// The suites and their tolerances [%].
pub const SUITES: [(&str, f64); 2] = [("instructions", 3.0), ("guest", 5.0)];

/// The tolerance of `suite` [%].
pub fn tolerance_pct(suite: &str) -> Option<f64> {
    SUITES.iter().find(|(s, _)| *s == suite).map(|(_, t)| *t)
}

/// One measured figure.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Figure {
    pub value: f64,
    pub unit: String,
    /// Shown beside it, not compared (calls, per-call figures, estimated cycles, ...).
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub info: BTreeMap<String, f64>,
}

/// A suite's figures and what they were measured with.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Suite {
    pub suite: String,
    pub meta: BTreeMap<String, String>,
    pub figures: BTreeMap<String, Figure>,
}

impl Suite {
    pub fn load(path: &Path) -> anyhow::Result<Suite> {
        let text =
            std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        let s: Suite =
            serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
        anyhow::ensure!(
            tolerance_pct(&s.suite).is_some(),
            "{}: unknown suite {:?}",
            path.display(),
            s.suite
        );
        for (name, f) in &s.figures {
            anyhow::ensure!(
                f.value.is_finite() && f.value > 0.0,
                "{}: figure {name} is {} (a cost must be finite and > 0)",
                path.display(),
                f.value
            );
        }
        Ok(s)
    }

    pub fn save(&self, path: &Path) -> anyhow::Result<()> {
        if let Some(d) = path.parent() {
            std::fs::create_dir_all(d).with_context(|| format!("creating {}", d.display()))?;
        }
        std::fs::write(path, serde_json::to_string_pretty(self)? + "\n")
            .with_context(|| format!("writing {}", path.display()))
    }

    /// Every figure × (1 − `pct` / 100): the self-test's baseline that the same
    /// measurements must fail against.
    pub fn lowered(&self, pct: f64) -> Suite {
        let mut s = self.clone();
        for f in s.figures.values_mut() {
            f.value *= 1.0 - pct / 100.0;
        }
        s.meta.insert("lowered_pct".into(), format!("{pct}"));
        s
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verdict {
    Ok,
    Improved,
    Regressed,
    /// In the baseline, not measured.
    Missing,
    /// Measured, not in the baseline.
    New,
}

impl Verdict {
    pub fn fails(self) -> bool {
        matches!(self, Verdict::Regressed | Verdict::Missing | Verdict::New)
    }

    pub fn name(self) -> &'static str {
        match self {
            Verdict::Ok => "ok",
            Verdict::Improved => "improved (--update adopts it)",
            Verdict::Regressed => "REGRESSED",
            Verdict::Missing => "MISSING (not measured)",
            Verdict::New => "NEW (no baseline: --update)",
        }
    }
}

/// One row of the table.
#[derive(Debug, Clone, PartialEq)]
pub struct Row {
    pub suite: String,
    pub name: String,
    pub unit: String,
    pub baseline: Option<f64>,
    pub now: Option<f64>,
    pub change_pct: Option<f64>,
    pub verdict: Verdict,
    pub info: BTreeMap<String, f64>,
}

/// Compares `now` with `baseline` (same suite) at the suite's tolerance.
pub fn compare(baseline: &Suite, now: &Suite) -> anyhow::Result<Vec<Row>> {
    anyhow::ensure!(
        baseline.suite == now.suite,
        "comparing suite {} with {}",
        now.suite,
        baseline.suite
    );
    let tol = tolerance_pct(&now.suite).context("unknown suite")?;
    let mut names: Vec<&String> = baseline.figures.keys().chain(now.figures.keys()).collect();
    names.sort();
    names.dedup();
    Ok(names
        .into_iter()
        .map(|name| {
            let b = baseline.figures.get(name);
            let n = now.figures.get(name);
            let change = match (b, n) {
                (Some(b), Some(n)) => Some((n.value - b.value) / b.value * 100.0),
                _ => None,
            };
            let verdict = match (b, n, change) {
                (Some(_), None, _) => Verdict::Missing,
                (None, Some(_), _) => Verdict::New,
                (_, _, Some(c)) if c > tol => Verdict::Regressed,
                (_, _, Some(c)) if c < -tol => Verdict::Improved,
                _ => Verdict::Ok,
            };
            Row {
                suite: now.suite.clone(),
                name: name.clone(),
                unit: n.or(b).map(|f| f.unit.clone()).unwrap_or_default(),
                baseline: b.map(|f| f.value),
                now: n.map(|f| f.value),
                change_pct: change,
                verdict,
                info: n.or(b).map(|f| f.info.clone()).unwrap_or_default(),
            }
        })
        .collect())
}

/// What differs between the baseline's `meta` and now's (printed, not failed: a new
/// toolchain moves instruction counts, and the table shows by how much).
pub fn meta_differences(baseline: &Suite, now: &Suite) -> Vec<String> {
    let mut out = Vec::new();
    for (k, v) in &now.meta {
        match baseline.meta.get(k) {
            Some(b) if b == v => {}
            Some(b) => out.push(format!("{k}: baseline {b:?}, now {v:?}")),
            None => {}
        }
    }
    out
}

fn fmt_value(v: f64, unit: &str) -> String {
    if unit == "instructions" {
        // Thousands separated: instruction counts are read by their leading digits.
        let s = format!("{:.0}", v);
        let mut out = String::new();
        for (i, c) in s.chars().enumerate() {
            if i > 0 && (s.len() - i) % 3 == 0 {
                out.push('_');
            }
            out.push(c);
        }
        out
    } else {
        format!("{v:.1} {unit}")
    }
}

/// The table: benchmark, baseline, now, change %, verdict (and the per-call figures).
pub fn table(rows: &[Row]) -> String {
    let mut t = String::new();
    let head = ["suite", "benchmark", "baseline", "now", "change", "verdict"];
    let _ = writeln!(
        t,
        "{:<12} {:<34} {:>16} {:>16} {:>9}  {:<28} per call (now)",
        head[0], head[1], head[2], head[3], head[4], head[5]
    );
    for r in rows {
        let per_call = match (r.info.get("calls"), r.info.get("instructions_per_call")) {
            (Some(c), Some(i)) => format!(
                "{c:.0} calls, {} instr, {} est. cycles",
                fmt_value(*i, "instructions"),
                fmt_value(
                    r.info
                        .get("estimated_cycles_per_call")
                        .copied()
                        .unwrap_or(0.0),
                    "instructions"
                )
            ),
            _ => String::new(),
        };
        let _ = writeln!(
            t,
            "{:<12} {:<34} {:>16} {:>16} {:>9}  {:<28} {}",
            r.suite,
            r.name,
            r.baseline.map_or("-".into(), |v| fmt_value(v, &r.unit)),
            r.now.map_or("-".into(), |v| fmt_value(v, &r.unit)),
            r.change_pct.map_or("-".into(), |c| format!("{c:+.2} %")),
            r.verdict.name(),
            per_call
        );
    }
    t
}

#[cfg(test)]
mod tests {
    use super::*;

    fn suite(name: &str, figs: &[(&str, f64)]) -> Suite {
        Suite {
            suite: name.into(),
            meta: BTreeMap::new(),
            figures: figs
                .iter()
                .map(|(n, v)| {
                    (
                        n.to_string(),
                        Figure {
                            value: *v,
                            unit: "instructions".into(),
                            info: BTreeMap::new(),
                        },
                    )
                })
                .collect(),
        }
    }

    #[test]
    fn a_figure_regresses_beyond_the_suite_s_tolerance_only() {
        let base = suite(
            "instructions",
            &[("a", 1000.0), ("b", 1000.0), ("c", 1000.0)],
        );
        let now = suite(
            "instructions",
            &[("a", 1030.0), ("b", 1030.5), ("c", 960.0)],
        );
        let rows = compare(&base, &now).unwrap();
        let v: Vec<Verdict> = rows.iter().map(|r| r.verdict).collect();
        // +3.00 % is within 3 %, +3.05 % is not, −4 % is an improvement.
        assert_eq!(v, [Verdict::Ok, Verdict::Regressed, Verdict::Improved]);
        assert!((rows[1].change_pct.unwrap() - 3.05).abs() < 1e-9);
        let guest = suite("guest", &[("a", 100.0)]);
        let rows = compare(&guest, &suite("guest", &[("a", 104.9)])).unwrap();
        assert_eq!(rows[0].verdict, Verdict::Ok);
        let rows = compare(&guest, &suite("guest", &[("a", 105.1)])).unwrap();
        assert_eq!(rows[0].verdict, Verdict::Regressed);
    }

    #[test]
    fn a_missing_or_unbaselined_figure_fails() {
        let base = suite("instructions", &[("a", 1.0), ("b", 1.0)]);
        let now = suite("instructions", &[("b", 1.0), ("c", 1.0)]);
        let v: Vec<(String, Verdict)> = compare(&base, &now)
            .unwrap()
            .into_iter()
            .map(|r| (r.name, r.verdict))
            .collect();
        assert_eq!(
            v,
            [
                ("a".into(), Verdict::Missing),
                ("b".into(), Verdict::Ok),
                ("c".into(), Verdict::New)
            ]
        );
        assert!(v.iter().filter(|(_, v)| v.fails()).count() == 2);
    }

    #[test]
    fn the_same_figures_fail_against_a_baseline_lowered_by_10_percent() {
        let now = suite("instructions", &[("a", 1234.0), ("b", 99.0)]);
        let rows = compare(&now.lowered(10.0), &now).unwrap();
        for r in &rows {
            assert_eq!(r.verdict, Verdict::Regressed);
            assert!((r.change_pct.unwrap() - 100.0 / 9.0).abs() < 1e-9);
        }
    }

    #[test]
    fn instruction_counts_print_with_separators() {
        assert_eq!(fmt_value(31_623_456.0, "instructions"), "31_623_456");
        assert_eq!(fmt_value(999.0, "instructions"), "999");
        assert_eq!(fmt_value(62.04, "µs"), "62.0 µs");
    }
}
