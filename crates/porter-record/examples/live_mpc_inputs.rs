//! The MPC inputs of a live run, for a test fixture: steps porter-mpc's reference generator
//! through the estimates and motion commands a live run recorded (the `<scenario>_topics.jsonl`
//! that `porter-sim up` / the vcan tests write), as `replay` does for an MCAP recording, and
//! writes each solved step's input and the upper body it planned with as CSV. Steps whose
//! working set took more than one round are printed with the recorded and replayed rounds.
//!
//! ```text
//! cargo run --release -p porter-record --example live_mpc_inputs -- \
//!     target/e2e-artifacts/fig7-fast-20ms/porter.toml \
//!     target/e2e-artifacts/fig7-fast-20ms/out/fig7_topics.jsonl out.csv
//! ```
//!
//! Made `crates/porter-simrobot/tests/data/live-rig-fig7-fast-20ms-mpc-inputs.csv`.

use std::fmt::Write as _;
use std::path::Path;

use anyhow::{Context, bail};
use porter_mpc::node::ReferenceGenerator;
use porter_topics::{
    Generator, MOTION_COMMAND, MPC_REFERENCE, MotionCommand, MpcReference, STATE_ESTIMATE,
    SolvePath, StateEstimate,
};

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let [_, config, jsonl, out] = &args[..] else {
        bail!("usage: live_mpc_inputs <porter.toml> <topics.jsonl> <out.csv>");
    };
    let cfg = porter_config::Config::load(Path::new(config))?;
    let (mut estimates, mut motions, mut refs) = (Vec::new(), Vec::new(), Vec::new());
    let text = std::fs::read_to_string(jsonl).with_context(|| format!("reading {jsonl}"))?;
    for (n, line) in text.lines().enumerate() {
        let v: serde_json::Value =
            serde_json::from_str(line).with_context(|| format!("{jsonl}:{}", n + 1))?;
        let sample = v["sample"].clone();
        let at = || format!("{jsonl}:{}", n + 1);
        let topic = v["topic"].as_str().unwrap_or("");
        if topic == STATE_ESTIMATE.name() {
            estimates.push(serde_json::from_value::<StateEstimate>(sample).with_context(at)?);
        } else if topic == MOTION_COMMAND.name() {
            motions.push(serde_json::from_value::<MotionCommand>(sample).with_context(at)?);
        } else if topic == MPC_REFERENCE.name() {
            refs.push(serde_json::from_value::<MpcReference>(sample).with_context(at)?);
        }
    }
    refs.sort_by_key(|r| r.header.seq);
    let mut g = ReferenceGenerator::new(&cfg, Generator::Mpc)?;
    let mut applied = (0, 0);
    let mut csv = String::from("# x0,x1,x2,x3,x4,u_prev0,u_prev1,v_ref,omega_refc,m,j,h\n");
    for r in &refs {
        // The motion command and the estimate the live step named (seq, at or before its
        // sample time).
        if r.motion_seq != 0 && (r.motion_seq, r.motion_rx_ns) != applied {
            if let Some(m) = motions
                .iter()
                .rev()
                .find(|m| m.header.seq == r.motion_seq && m.header.stamp_ns <= r.sample_ns)
            {
                g.on_motion(r.motion_rx_ns, m);
            }
            applied = (r.motion_seq, r.motion_rx_ns);
        }
        let estimate = estimates
            .iter()
            .rev()
            .find(|e| e.header.seq == r.estimate_seq && e.header.stamp_ns <= r.sample_ns);
        match estimate {
            Some(e) if r.estimate_seq != 0 => g.on_estimate(e),
            _ => g.on_estimate(&StateEstimate::default()),
        }
        let replayed = g.step(r.sample_ns);
        g.on_published(r.sample_ns.saturating_add(r.step_time_ns));
        if r.rounds > 1 || replayed.rounds > 1 {
            println!(
                "reference seq {}: recorded {} rounds ({:?}), replayed {} ({:?})",
                r.header.seq,
                r.rounds,
                r.path(),
                replayed.rounds,
                replayed.path()
            );
        }
        if replayed.path() == Some(SolvePath::NotSolved) {
            continue;
        }
        if let (Some(i), Some(m)) = (g.last_input(), g.mpc()) {
            let body = m.params().robot;
            let fields = i.x.iter().chain(&i.u_prev);
            let tail = [i.v_ref, i.omega_refc, body.m, body.j, body.h];
            let line: Vec<String> = fields.chain(&tail).map(|v| format!("{v:?}")).collect();
            writeln!(csv, "{}", line.join(","))?;
        }
    }
    std::fs::write(out, csv).with_context(|| format!("writing {out}"))?;
    Ok(())
}
