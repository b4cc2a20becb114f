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
        "== {} (ω_refc = {} rad/s) ==",
        s.scenario.name(),
        s.omega_refc
    );
    let _ = writeln!(
        o,
        "  t50 {:>8}   t90 {:>8}   ω(end)/ω_refc {:.3}",
        opt_s(s.t50),
        opt_s(s.t90),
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
