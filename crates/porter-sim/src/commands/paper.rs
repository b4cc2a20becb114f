//! `porter-sim paper`: the paper's figures offline (the ideal plant, or `--plant full`: the
//! whole robot with every process's core in-process), the presets compared, the degraded run.

use std::path::PathBuf;

use anyhow::Context;

use porter_sim::report;
use porter_simrobot::paper::{self, Scenario, Summary};

use super::UsageError;
use crate::{PayloadDesignArg, Plant};

/// The command line of `porter-sim paper`.
#[derive(clap::Args)]
pub struct PaperArgs {
    /// Output directory.
    #[arg(long, default_value = "out/paper")]
    pub out: PathBuf,
    /// Scenarios to run (default: all).
    #[arg(long = "scenario", value_enum)]
    pub scenarios: Vec<Scenario>,
    /// Plant model.
    #[arg(long, value_enum, default_value = "ideal")]
    pub plant: Plant,
    /// With --plant full: also the DEGRADED run (fig7's command, the MPC dies at the turn
    /// start, control falls back to the conventional (5)); on by default when no
    /// --scenario is given.
    #[arg(long)]
    pub degraded: bool,
    /// The MPC preset of fig7 and fig8 (a name of [mpc.presets.*]; default: `paper`, the
    /// paper's MPC, on the ideal plant; the configuration's mpc.preset on the whole robot).
    #[arg(long)]
    pub preset: Option<String>,
    /// fig7 with each of these presets, side by side: presets.png, presets.json and a
    /// table (default when no --scenario is given: the plant's default preset, fast-20ms,
    /// fast-10ms; `--compare none` skips it).
    #[arg(long, value_delimiter = ',')]
    pub compare: Vec<String>,
    /// The bag the MPC and control plan with (default: payload.design of the
    /// configuration; docs/payload.md).
    #[arg(long, value_enum)]
    pub payload_design: Option<PayloadDesignArg>,
}

/// `porter-sim paper`: the figures offline, on the paper's ideal plant or the whole robot.
pub fn run(cfg: porter_config::Config, args: PaperArgs) -> anyhow::Result<()> {
    let PaperArgs {
        out,
        scenarios,
        plant,
        degraded,
        preset,
        compare,
        payload_design,
    } = args;
    let mut cfg = cfg;
    if let Some(d) = payload_design {
        cfg.payload.design = d.design();
    }
    if plant == Plant::Ideal
        && let Some(s) = scenarios.iter().find(|s| s.bag(&cfg).is_some())
    {
        return Err(UsageError(format!(
            "scenario {} carries a bag: it runs on the whole robot only (--plant full)",
            s.name()
        ))
        .into());
    }
    if degraded && plant != Plant::Full {
        return Err(UsageError("--degraded runs on --plant full only".to_owned()).into());
    }
    let default_preset = match plant {
        Plant::Ideal => paper::IDEAL_PRESET.to_owned(),
        Plant::Full => cfg.mpc.preset.clone(),
    };
    let preset = preset.unwrap_or(default_preset);
    let cfg = paper::with_preset(&cfg, &preset).map_err(|e| UsageError(e.to_string()))?;
    let compare: Vec<String> = match compare.as_slice() {
        [] if scenarios.is_empty() => {
            let mut c = vec![preset.clone()];
            for p in ["fast-20ms", "fast-10ms"] {
                if p != preset && cfg.mpc.preset(p).is_some() {
                    c.push(p.to_owned());
                }
            }
            c
        }
        [none] if none == "none" => Vec::new(),
        names => names.to_vec(),
    };
    for name in &compare {
        paper::with_preset(&cfg, name).map_err(|e| UsageError(e.to_string()))?;
    }
    let degraded = plant == Plant::Full && (degraded || scenarios.is_empty());
    let wanted = if scenarios.is_empty() {
        match plant {
            Plant::Ideal => Scenario::ALL.to_vec(),
            Plant::Full => vec![Scenario::Fig7, Scenario::Fig8, Scenario::Fig10],
        }
    } else {
        scenarios
    };
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
    let trajectories = match plant {
        Plant::Ideal => paper::run_all(&cfg, &wanted)?,
        Plant::Full => run_full(&cfg, &wanted, &out)?,
    };
    let mut summaries = Vec::new();
    for tr in &trajectories {
        report::write_scenario(&cfg, tr, &out)?;
        let s = Summary::of(&cfg, tr);
        print!("{}", report::table(&cfg, &s));
        summaries.push(s);
    }
    report::write_summary(&summaries, &out.join("summary.json"))?;
    if degraded {
        eprintln!("porter-sim: degraded (the MPC dies at the turn start) on the whole robot ...");
        let d = porter_simrobot::full::run_degraded(&cfg)?;
        porter_sim::report::write_degraded(&cfg, &d, &out)?;
        print!("{}", d.report.table(&cfg));
    }
    if !compare.is_empty() {
        run_compare(&cfg, plant, &compare, &out)?;
    }
    println!(
        "wrote {} scenario(s) to {}",
        trajectories.len() + usize::from(degraded),
        out.display()
    );
    Ok(())
}

/// `paper --compare`: fig7 with each preset on `plant`; presets.png, presets.json, a table.
fn run_compare(
    cfg: &porter_config::Config,
    plant: Plant,
    presets: &[String],
    out: &std::path::Path,
) -> anyhow::Result<()> {
    let plant_name = match plant {
        Plant::Ideal => "ideal",
        Plant::Full => "full",
    };
    let mut runs = Vec::new();
    for name in presets {
        let c = paper::with_preset(cfg, name)?;
        eprintln!("porter-sim: fig7 with preset {name} ({plant_name} plant) ...");
        let tr = match plant {
            Plant::Ideal => paper::run(&c, Scenario::Fig7, None)?,
            Plant::Full => porter_simrobot::full::run(&c, Scenario::Fig7)?.trajectory,
        };
        runs.push((c, tr));
    }
    let rows = runs
        .iter()
        .map(|(c, tr)| report::PresetRow::of(c, plant_name, tr))
        .collect::<anyhow::Result<Vec<_>>>()?;
    print!("{}", report::preset_table(&rows));
    let json = out.join("presets.json");
    std::fs::write(&json, serde_json::to_string_pretty(&rows)? + "\n")
        .with_context(|| format!("writing {}", json.display()))?;
    let png = out.join("presets.png");
    let named: Vec<(&str, &paper::Trajectory)> = runs
        .iter()
        .zip(presets)
        .map(|((_, tr), n)| (n.as_str(), tr))
        .collect();
    porter_sim::plot::write_compare_png(
        &named,
        &cfg.mpc.bounds,
        &format!("fig7 by MPC preset, {plant_name} plant (1 ms grid)"),
        &png,
    )?;
    println!(
        "compared {} preset(s): {}, {}",
        rows.len(),
        png.display(),
        json.display()
    );
    Ok(())
}

/// `paper --plant full`: each scenario on the whole robot, in-process.
fn run_full(
    cfg: &porter_config::Config,
    wanted: &[Scenario],
    out: &std::path::Path,
) -> anyhow::Result<Vec<paper::Trajectory>> {
    let mut trs = Vec::new();
    for &sc in wanted {
        eprintln!(
            "porter-sim: {} on the whole robot (in-process stack) ...",
            sc.name()
        );
        let run = porter_simrobot::full::run(cfg, sc)?;
        porter_sim::live::write_whole(
            &run.observations,
            &out.join(format!("{}_whole.csv", sc.name())),
        )?;
        if sc.bag(cfg).is_some() {
            porter_sim::report::write_control_csv(
                &run,
                &out.join(format!("{}_control.csv", sc.name())),
            )?;
            porter_sim::report::write_roll_feedback_png(
                cfg,
                &run,
                &format!("{}: control's roll feedback (whole robot, 1 ms)", sc.name()),
                &out.join(format!("{}_roll.png", sc.name())),
            )?;
            let p = porter_sim::report::write_payload(cfg, sc, &run, out)?;
            println!("{}", p.line);
        }
        let switches: Vec<String> = run
            .sources
            .iter()
            .map(|(t, s)| format!("{s} at {t:+.2} s"))
            .collect();
        println!(
            "{}: ready {:.2} s after power-on; control's reference source: {}; {}",
            sc.name(),
            run.ready_after_s,
            switches.join(", "),
            match run.tipped {
                Some((t, cause)) => format!("TIPPED OVER at {t:+.2} s ({cause})"),
                None => "no tip-over".to_owned(),
            }
        );
        trs.push(run.trajectory);
    }
    let steps = porter_control::tuning::roll_step_response(cfg, 0.1, 1.5);
    let rows: Vec<(f64, f64, f64, f64)> = steps
        .iter()
        .map(|s| (s.t, s.theta_ref, s.theta, s.theta_model))
        .collect();
    let png = out.join("roll_step.png");
    porter_sim::plot::write_roll_step_png(
        cfg.roll_loop.omega_r,
        cfg.roll_loop.zeta_r,
        &rows,
        &png,
    )?;
    println!(
        "roll loop step response (0.1 rad) vs (6): {}",
        png.display()
    );
    Ok(trs)
}
