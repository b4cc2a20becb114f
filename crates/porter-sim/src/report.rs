//! What `porter-sim paper` writes and prints.

use std::fmt::Write as _;
use std::io::Write as _;
use std::path::Path;

use anyhow::Context;
use porter_config::Config;
use porter_simrobot::full::{DEGRADED_NAME, DEGRADED_TITLE, DegradedRun, FullRun};

use porter_simrobot::paper::{CSV_HEADER, Peak, Row, Summary, Trajectory};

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
    if s.mpc_samples > 0 {
        let _ = writeln!(
            o,
            "  MPC: {} of {} samples answered by the certified prediction (no clarabel solve), \
             max {} clarabel iterations, {} fallbacks",
            s.certified_samples, s.mpc_samples, s.max_iterations, s.fallbacks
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

/// What a baggage run identified (docs/payload.md). Times in seconds since the turn start.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct PayloadReport {
    pub scenario: &'static str,
    pub design: &'static str,
    /// The true bag [kg] and when it was put in.
    pub bag: f64,
    pub bag_in_at: Option<f64>,
    /// The first wiggle after the bag went in started here.
    pub wiggle_from: Option<f64>,
    /// The estimate within 0.5 kg of the bag from here to the end of the run.
    pub within_half_kg_at: Option<f64>,
    /// ... that many seconds after the bag went in.
    pub within_half_kg_after_s: Option<f64>,
    /// The estimate first confident after the bag went in.
    pub confident_at: Option<f64>,
    /// Observations whose estimate was at fault (implausible or diverging: the watchdog's
    /// DEGRADED), and the first of them.
    pub fault_samples: usize,
    pub first_fault_at: Option<f64>,
    /// At the turn start: the estimate, its std, what the MPC planned with and from where.
    pub estimate_at_turn: f64,
    pub std_at_turn: f64,
    pub planned_at_turn: f64,
    pub plan_at_turn: &'static str,
    /// At the turn start: the estimated lateral moment m d [kg·m] and the planned one.
    pub moment_at_turn: f64,
    pub planned_moment_at_turn: f64,
    /// The peak |τ| control asked of the posture drive in the turn, before its clamp to
    /// `control.posture_torque_limit` [N·m] (the applied τ cannot exceed the clamp).
    pub peak_tau_demand_turn: f64,
    /// One line for the terminal.
    #[serde(skip)]
    pub line: String,
}

/// `<scenario>_payload.csv` (every observation: the true bag, the estimate, its std, whether
/// it is confident, what the MPC planned with) and `<scenario>_payload.json`.
pub fn write_payload(
    cfg: &Config,
    sc: porter_simrobot::paper::Scenario,
    run: &FullRun,
    dir: &Path,
) -> anyhow::Result<PayloadReport> {
    let path = dir.join(format!("{}_payload.csv", sc.name()));
    let mut w = std::io::BufWriter::new(
        std::fs::File::create(&path).with_context(|| format!("creating {}", path.display()))?,
    );
    writeln!(
        w,
        "t,bag,estimate,std,confident,planned,plan,excitation,status,moment,moment_std,planned_moment"
    )?;
    for p in &run.payload {
        writeln!(
            w,
            "{},{},{},{},{},{},{},{},{},{},{},{}",
            p.t,
            p.bag,
            p.estimate,
            p.std,
            u8::from(p.confident),
            p.planned,
            p.plan,
            u8::from(p.excitation),
            p.status,
            p.moment,
            p.moment_std,
            p.planned_moment
        )?;
    }
    w.flush()?;
    let mut r = payload_report(cfg, sc, &run.payload);
    let peak = tau_demand_peak(cfg, run);
    r.peak_tau_demand_turn = peak.demand.abs();
    r.line += &format!(
        "; peak τ demand in the turn {peak} (bound {})",
        cfg.mpc.bounds.tau_max
    );
    let json = dir.join(format!("{}_payload.json", sc.name()));
    std::fs::write(&json, serde_json::to_string_pretty(&r)? + "\n")
        .with_context(|| format!("writing {}", json.display()))?;
    crate::plot::write_payload_png(
        cfg,
        sc,
        &run.trajectory,
        &run.payload,
        &dir.join(format!("{}_payload.png", sc.name())),
    )?;
    Ok(r)
}

/// The peak |τ| control asked for over the turn (t in [0, duration]) [N·m].
pub fn peak_tau_demand_turn(cfg: &Config, run: &FullRun) -> f64 {
    tau_demand_peak(cfg, run).demand.abs()
}

/// Control's largest posture-torque demand in the turn and what it is made of.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct TauDemandPeak {
    /// When [s since the turn start].
    pub t: f64,
    /// τ_ff + τ_fb [N·m].
    pub demand: f64,
    /// The feed-forward, the inverse of (27) at θ̈_d with the measured θ, v, ω [N·m].
    pub tau_ff: f64,
    /// The PD on the roll tracking error (mostly the gyro's noise through k_d) [N·m].
    pub tau_fb: f64,
    /// The part of τ_ff from ω lagging ω_ref: −(M h)·v·(ω − ω_ref)·cos θ with the planned body
    /// and the plant's ω, v, θ [N·m]. (28) with `yaw_time_constant` 0 takes ω = ω_ref[k−1] and
    /// has none of it; robot-80ms plans with the lag.
    pub yaw_lag: f64,
}

/// The peak of [`peak_tau_demand_turn`] with its parts.
pub fn tau_demand_peak(cfg: &Config, run: &FullRun) -> TauDemandPeak {
    let mut best: Option<TauDemandPeak> = None;
    for (i, (o, c)) in run.observations.iter().zip(&run.control).enumerate() {
        if o.t < -1e-9 || o.t > cfg.scenario.duration + 1e-9 {
            continue;
        }
        if best.is_some_and(|b| b.demand.abs() >= c.posture_demand.abs()) {
            continue;
        }
        let planned = run.payload.get(i).map_or(0.0, |p| p.planned);
        let body = porter_model::with_payload(&cfg.robot, planned, cfg.payload.basket_height);
        let w = &o.truth;
        best = Some(TauDemandPeak {
            t: o.t,
            demand: c.posture_demand,
            tau_ff: c.tau_ff,
            tau_fb: c.tau_fb,
            yaw_lag: -body.m * body.h * w.v * (w.omega - c.omega_ref) * w.theta.cos(),
        });
    }
    best.unwrap_or(TauDemandPeak {
        t: f64::NAN,
        demand: 0.0,
        tau_ff: 0.0,
        tau_fb: 0.0,
        yaw_lag: 0.0,
    })
}

impl std::fmt::Display for TauDemandPeak {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{:.2} N·m at {:+.3} s = τ_ff {:.2} (of which the yaw loop's lag behind ω_ref {:.2}) \
             + τ_fb {:.2}",
            self.demand, self.t, self.tau_ff, self.yaw_lag, self.tau_fb
        )
    }
}

/// The figures of [`PayloadReport`] from a run's payload observations.
pub fn payload_report(
    cfg: &Config,
    sc: porter_simrobot::paper::Scenario,
    obs: &[porter_simrobot::scenario::PayloadObservation],
) -> PayloadReport {
    let bag = sc.bag(cfg).unwrap_or(cfg.plant.payload.mass);
    let bag_in = obs.iter().position(|p| p.bag == bag && bag > 0.0);
    let after = bag_in.unwrap_or(0);
    let wiggle = obs[after..]
        .iter()
        .position(|p| p.excitation)
        .map(|i| i + after);
    let mut within = None;
    for p in &obs[after..] {
        if (p.estimate - bag).abs() <= 0.5 {
            within.get_or_insert(p.t);
        } else {
            within = None;
        }
    }
    let confident_at = obs[after..]
        .iter()
        .find(|p| p.confident && p.t > obs[after].t + 1e-9)
        .map(|p| p.t);
    let at_turn = obs
        .iter()
        .find(|p| p.t >= -1e-9)
        .copied()
        .unwrap_or_default();
    let opt = |t: Option<f64>| t.map_or("never".to_owned(), |t| format!("{t:+.3} s"));
    let fault_samples = obs.iter().filter(|p| p.fault).count();
    let first_fault_at = obs.iter().find(|p| p.fault).map(|p| p.t);
    let mut line = format!(
        "{}: bag {bag} kg in at {}, wiggle from {}, estimate within 0.5 kg from {} ({} after \
         the bag; confident from {}); at the turn: {:.2} ± {:.2} kg, the MPC plans with {:.2} kg \
         ({})",
        sc.name(),
        opt(bag_in.map(|i| obs[i].t)),
        opt(wiggle.map(|i| obs[i].t)),
        opt(within),
        within.map_or("never".to_owned(), |t| format!("{:.3} s", t - obs[after].t)),
        opt(confident_at),
        at_turn.estimate,
        at_turn.std,
        at_turn.planned,
        at_turn.plan
    );
    if at_turn.moment != 0.0 || at_turn.planned_moment != 0.0 {
        line.push_str(&format!(
            "; lateral moment {:.4} ± {:.4} kg·m, planned {:.4}",
            at_turn.moment, at_turn.moment_std, at_turn.planned_moment
        ));
    }
    if fault_samples > 0 {
        line.push_str(&format!(
            "; the estimate AT FAULT (implausible or diverging) {fault_samples} samples from {}",
            opt(first_fault_at)
        ));
    }
    PayloadReport {
        scenario: sc.name(),
        design: cfg.payload.design.name(),
        bag,
        bag_in_at: bag_in.map(|i| obs[i].t),
        wiggle_from: wiggle.map(|i| obs[i].t),
        within_half_kg_at: within,
        within_half_kg_after_s: within.map(|t| t - obs[after].t),
        confident_at,
        fault_samples,
        first_fault_at,
        estimate_at_turn: at_turn.estimate,
        std_at_turn: at_turn.std,
        planned_at_turn: at_turn.planned,
        plan_at_turn: at_turn.plan,
        moment_at_turn: at_turn.moment,
        planned_moment_at_turn: at_turn.planned_moment,
        peak_tau_demand_turn: f64::NAN,
        line,
    }
}

/// Writes `path`, control's roll feedback from 0.5 s before the turn to 1.5 s into it
/// ([`crate::plot::write_roll_feedback_png`]).
pub fn write_roll_feedback_png(
    cfg: &Config,
    run: &FullRun,
    title: &str,
    path: &Path,
) -> anyhow::Result<()> {
    let rows: Vec<_> = run
        .observations
        .iter()
        .zip(&run.control)
        .map(|(o, c)| (o.t, o.truth.theta_dot, c.theta_dot_fb, c.tau_ff, c.tau_fb))
        .collect();
    crate::plot::write_roll_feedback_png(&rows, &cfg.mpc.bounds, (-0.5, 1.5), title, path)?;
    Ok(())
}

/// Writes control's side of every period of `run` to `path`: its source, references, the
/// posture torque it asked for (τ_ff + τ_fb, before the clamp) and its two parts, θ_d, the ω
/// its feed-forward took (previewed to where the torque acts), the θ and θ̇ its roll PD took
/// (the roll observer's), and the plant's true ω, θ, θ̇, q_y and τ.
pub fn write_control_csv(run: &FullRun, path: &Path) -> anyhow::Result<()> {
    let mut text = String::from(
        "t,source,omega_ref,theta_ref,posture_demand,omega,q_y_nl,tau_nl,tau_ff,tau_fb,theta_d,theta,omega_ff,theta_fb,theta_dot,theta_dot_fb\n",
    );
    for (o, c) in run.observations.iter().zip(&run.control) {
        text += &format!(
            "{:.6},{},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6}\n",
            o.t,
            c.source.name(),
            c.omega_ref,
            c.theta_ref,
            c.posture_demand,
            o.truth.omega,
            o.truth.q_y,
            o.truth.tau,
            c.tau_ff,
            c.tau_fb,
            c.theta_d,
            o.truth.theta,
            c.omega_ff,
            c.theta_fb,
            o.truth.theta_dot,
            c.theta_dot_fb
        );
    }
    std::fs::write(path, text).with_context(|| format!("writing {}", path.display()))
}

/// Writes `degraded_samples.csv`, `degraded_fine.csv`, `degraded.png` (the figures' columns and
/// panels; ω_ref, θ_ref are control's), `degraded_whole.csv` (the whole run),
/// `degraded_control.csv` (control's side every period: [`write_control_csv`]) and `degraded.json`.
pub fn write_degraded(cfg: &Config, d: &DegradedRun, dir: &Path) -> anyhow::Result<()> {
    let tr = &d.run.trajectory;
    let name = DEGRADED_NAME;
    write_csv(&tr.samples, &dir.join(format!("{name}_samples.csv")))?;
    write_csv(&tr.fine, &dir.join(format!("{name}_fine.csv")))?;
    crate::plot::write_png(
        tr,
        &cfg.mpc.bounds,
        DEGRADED_TITLE,
        &dir.join(format!("{name}.png")),
    )?;
    crate::live::write_whole(&d.run.observations, &dir.join(format!("{name}_whole.csv")))?;
    write_control_csv(&d.run, &dir.join(format!("{name}_control.csv")))?;
    let path = dir.join(format!("{name}.json"));
    std::fs::write(&path, serde_json::to_string_pretty(&d.report)? + "\n")
        .with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}
