//! What `porter-sim paper` writes and prints.

use std::fmt::Write as _;
use std::io::Write as _;
use std::path::Path;

use anyhow::Context;
use porter_config::Config;

use crate::paper::{CSV_HEADER, Peak, Row, Summary, Trajectory};

pub fn write_csv(rows: &[Row], path: &Path) -> anyhow::Result<()> {
    let file =
        std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?;
    let mut w = std::io::BufWriter::new(file);
    writeln!(w, "{CSV_HEADER}")?;
    for r in rows {
        writeln!(w, "{}", r.csv_line())?;
    }
    w.flush()
        .with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}

/// Writes `<name>_samples.csv`, `<name>_fine.csv` and `<name>.png` into `dir`.
pub fn write_scenario(cfg: &Config, tr: &Trajectory, dir: &Path) -> anyhow::Result<()> {
    let name = tr.scenario.name();
    write_csv(&tr.samples, &dir.join(format!("{name}_samples.csv")))?;
    write_csv(&tr.fine, &dir.join(format!("{name}_fine.csv")))?;
    let png = dir.join(format!("{name}.png"));
    crate::plot::write_png(tr, &cfg.mpc.bounds, tr.scenario.title(), &png)?;
    Ok(())
}

pub fn write_summary(summaries: &[Summary], path: &Path) -> anyhow::Result<()> {
    let json = serde_json::to_string_pretty(summaries)?;
    std::fs::write(path, json + "\n").with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}

fn opt_s(t: Option<f64>) -> String {
    t.map_or_else(|| "never".to_owned(), |t| format!("{t:.2} s"))
}

fn peak(p: &Peak, unit: &str, digits: usize) -> String {
    format!(
        "{:.*} {unit} {}",
        digits,
        p.peak_abs,
        if p.held { "held" } else { "EXCEEDED" }
    )
}

/// The per-scenario table.
pub fn table(cfg: &Config, s: &Summary) -> String {
    let b = &cfg.mpc.bounds;
    let mut o = String::new();
    let _ = writeln!(
        o,
        "== {} (ω_refc = {} rad/s){} ==",
        s.scenario.name(),
        s.omega_refc,
        s.preset
            .as_deref()
            .map_or(String::new(), |p| format!(", MPC preset {p}"))
    );
    let _ = writeln!(
        o,
        "  t50 {:>8}   t90 {:>8}   ≥ 90 % from {:>8}   ω(end)/ω_refc {:.3}",
        opt_s(s.t50),
        opt_s(s.t90),
        opt_s(s.t90_stay),
        s.omega_final_ratio
    );
    let _ = writeln!(
        o,
        "  {:<22} {:>22} {:>22}   bound",
        "peak", "at samples", "1 ms grid"
    );
    let rows = [
        (
            "|q_y| linear (26)",
            &s.q_y_samples,
            &s.q_y_fine,
            "m",
            4,
            b.q_y_max,
        ),
        (
            "|q_y| nonlinear (3)",
            &s.q_y_nl_samples,
            &s.q_y_nl_fine,
            "m",
            4,
            b.q_y_max,
        ),
        (
            "|τ| linear (28)",
            &s.tau_samples,
            &s.tau_fine,
            "N·m",
            2,
            b.tau_max,
        ),
        (
            "|τ| nonlinear (27)",
            &s.tau_nl_samples,
            &s.tau_nl_fine,
            "N·m",
            2,
            b.tau_max,
        ),
    ];
    for (label, at, fine, unit, d, bound) in rows {
        let _ = writeln!(
            o,
            "  {label:<22} {:>22} {:>22}   {bound}",
            peak(at, unit, d),
            peak(fine, unit, d)
        );
    }
    let _ = writeln!(
        o,
        "  {:<22} {:>22} {:>22}   {}",
        "|θ_ref|",
        peak(&s.theta_ref, "rad", 4),
        "",
        b.theta_ref_max
    );
    if s.max_iterations > 0 {
        let _ = writeln!(
            o,
            "  MPC: max {} iterations, {} fallbacks",
            s.max_iterations, s.fallbacks
        );
    }
    o
}

/// One preset's fig7 in the comparison (`presets.json`).
#[derive(Debug, Clone, serde::Serialize)]
pub struct PresetRow {
    pub preset: String,
    /// "ideal" or "full".
    pub plant: &'static str,
    pub ts: f64,
    pub np: usize,
    pub moves: Vec<usize>,
    /// Rows of the complete QP.
    pub constraint_rows: usize,
    pub q_y_margin: f64,
    pub summary: Summary,
    /// The MPC step's wall time over the run [µs]: measured on this machine, not reproducible
    /// (`cargo bench -p porter-mpc` is the benchmark).
    pub step_p50_us: f64,
    pub step_p99_us: f64,
    pub step_max_us: f64,
}

impl PresetRow {
    pub fn of(cfg: &Config, plant: &'static str, tr: &Trajectory) -> anyhow::Result<Self> {
        let name = tr.preset.clone().unwrap_or_default();
        let p = cfg
            .mpc
            .preset(&name)
            .with_context(|| format!("preset {name:?}"))?;
        let mut t = tr.step_us.clone();
        t.sort_by(f64::total_cmp);
        let q = |f: f64| {
            t.get(((t.len().max(1) - 1) as f64 * f).round() as usize)
                .copied()
                .unwrap_or(0.0)
        };
        Ok(PresetRow {
            preset: name,
            plant,
            ts: p.ts,
            np: p.np,
            moves: p.moves.clone(),
            constraint_rows: 4 * p.n_points() + 4 * p.n_moves() + 2,
            q_y_margin: p.q_y_margin,
            summary: Summary::of(cfg, tr),
            step_p50_us: q(0.5),
            step_p99_us: q(0.99),
            step_max_us: t.last().copied().unwrap_or(0.0),
        })
    }
}

/// The comparison's table, one line per preset.
pub fn preset_table(rows: &[PresetRow]) -> String {
    let mut o = String::new();
    let _ = writeln!(
        o,
        "== fig7 by MPC preset ({} plant) ==",
        rows.first().map_or("", |r| r.plant)
    );
    let _ = writeln!(
        o,
        "  {:<11} {:>6} {:>5} {:>6} {:>6} {:>6} {:>9} {:>9} {:>9} {:>8} {:>9} {:>9}",
        "preset",
        "Ts",
        "rows",
        "t50",
        "t90",
        "≥90%",
        "|q_y| 1ms",
        "q_y (3)",
        "|τ| (27)",
        "θ_ref",
        "step p50",
        "step p99"
    );
    for r in rows {
        let s = &r.summary;
        let held = |p: &Peak| if p.held { "" } else { "!" };
        let _ = writeln!(
            o,
            "  {:<11} {:>5.0}ms {:>5} {:>6} {:>6} {:>6} {:>8.4}{} {:>8.4}{} {:>8.2}{} {:>8.4} {:>7.0}µs {:>7.0}µs",
            r.preset,
            r.ts * 1e3,
            r.constraint_rows,
            opt_s(s.t50),
            opt_s(s.t90),
            opt_s(s.t90_stay),
            s.q_y_fine.peak_abs,
            held(&s.q_y_fine),
            s.q_y_nl_fine.peak_abs,
            held(&s.q_y_nl_fine),
            s.tau_nl_fine.peak_abs,
            held(&s.tau_nl_fine),
            s.theta_ref.peak_abs,
            r.step_p50_us,
            r.step_p99_us,
        );
    }
    let _ = writeln!(
        o,
        "  (! = bound exceeded on the 1 ms grid; times from the ω_refc step)"
    );
    o
}
