//! `porter-sim scenario`: a scenario played through a running stack, recorded and judged.

use std::time::Duration;

use anyhow::Context;
use porter_sim::report;
use porter_simrobot::paper::Summary;
use porter_simrobot::scenario::{LiveScenario, MotionProfile};

use super::UsageError;

/// `porter-sim scenario`: play and record against a running stack.
pub fn run_live(
    cfg: &porter_config::Config,
    ipc: &porter_topics::IpcConfig,
    scenario: LiveScenario,
    out: &std::path::Path,
    ready_timeout: Duration,
) -> anyhow::Result<()> {
    MotionProfile::live(cfg, scenario).map_err(|e| UsageError(e.to_string()))?;
    let run = porter_sim::live::run(
        cfg,
        ipc,
        &porter_sim::live::LiveOptions {
            scenario,
            out: out.to_owned(),
            ready_timeout,
        },
    )?;
    if run.interrupted {
        anyhow::bail!("interrupted before the scenario ended (partial recording kept)");
    }
    if let Some(tr) = &run.trajectory {
        report::write_scenario(cfg, tr, out)?;
        let s = Summary::of(cfg, tr);
        print!("{}", report::table(cfg, &s));
        report::write_summary(
            std::slice::from_ref(&s),
            &out.join(format!("{}_summary.json", scenario.name())),
        )?;
    }
    let peak_pitch = run
        .observations
        .iter()
        .map(|o| o.truth.pitch.abs())
        .fold(0.0, f64::max);
    println!(
        "{}: peak |pitch| {:.4} rad over {} truth samples",
        scenario.name(),
        peak_pitch,
        run.observations.len()
    );
    let missed: u64 = run.recorded.iter().map(|(_, _, m)| m).sum();
    let run_json = serde_json::json!({
        "scenario": scenario.name(),
        "ready_after_s": run.ready_after_s,
        "max_command_gap_in_turn_ms": run.max_command_gap_in_turn_ms,
        "peak_abs_pitch": peak_pitch,
        "tipped": run.tipped.map(|(t, c)| serde_json::json!({"t": t, "cause": c})),
        "generators": run.generators,
        "safety_in_turn": run.safety_in_turn,
        "mpc_period_in_turn_ms": {"mean": run.mpc_period_in_turn_ms.0, "max": run.mpc_period_in_turn_ms.1},
        "mpc_preset": cfg.mpc.preset,
        "mpc_step_in_turn": run.mpc_step_in_turn,
        "payload_at_turn": run.payload_at_turn,
        "recorded": run.recorded.iter().map(|(t, n, m)| serde_json::json!({"topic": t, "samples": n, "missed": m})).collect::<Vec<_>>(),
    });
    let run_path = out.join(format!("{}_run.json", scenario.name()));
    std::fs::write(&run_path, serde_json::to_string_pretty(&run_json)? + "\n")
        .with_context(|| format!("writing {}", run_path.display()))?;
    println!(
        "{}: longest gap between actuator commands in the turn's first second: {:.1} ms",
        scenario.name(),
        run.max_command_gap_in_turn_ms
    );
    println!(
        "{}: MPC references in the turn's first second every {:.1} ms on average, {:.1} ms at most (Ts {:.0} ms)",
        scenario.name(),
        run.mpc_period_in_turn_ms.0,
        run.mpc_period_in_turn_ms.1,
        cfg.mpc.ts() * 1e3
    );
    let st = run.mpc_step_in_turn;
    println!(
        "{}: MPC preset {} step time in the turn {:.0} µs p50, {:.0} µs p99, {:.0} µs max over {} steps ({} working-set solves at most)",
        scenario.name(),
        cfg.mpc.preset,
        st.p50_us,
        st.p99_us,
        st.max_us,
        st.steps,
        st.rounds_max
    );
    if let Some(p) = run.payload_at_turn {
        println!(
            "{}: at the turn the bag ({} kg) was estimated {:.2} ± {:.2} kg ({}), the MPC planning with {:.2} kg ({})",
            scenario.name(),
            p.bag,
            p.estimate,
            p.std,
            if p.confident {
                "confident"
            } else {
                "not confident"
            },
            p.planned,
            p.plan
        );
    }
    if run.safety_in_turn.is_empty() {
        println!("{}: safety OK throughout the turn", scenario.name());
    }
    for e in &run.safety_in_turn {
        println!(
            "{}: safety {} ({}) during the turn, {} states from {:+.2} s to {:+.2} s",
            scenario.name(),
            e.level,
            e.reason,
            e.samples,
            e.first_t,
            e.last_t
        );
    }
    println!(
        "{}: ready {:.2} s after start; generator {}; {} topic samples recorded ({} missed); {}",
        scenario.name(),
        run.ready_after_s,
        run.generators.join("+"),
        run.recorded.iter().map(|(_, n, _)| n).sum::<u64>(),
        missed,
        match run.tipped {
            Some((t, cause)) => format!("TIPPED OVER at {t:+.2} s ({cause})"),
            None => "no tip-over".to_owned(),
        }
    );
    Ok(())
}
