//! `porter-perf`: the performance gate's tool (run by `tests/perf/gate`).
//!
//! - `fixture`: records the benchmarks' fixed inputs from the whole-robot simulation;
//! - `collect-instructions`: gungraun's summaries → `instructions.json` (instructions and
//!   estimated cycles, per run and per call);
//! - `collect-guest`: the instruction-count guest's `stack_latency` and `mpc_step` tables →
//!   `guest.json`;
//! - `compare`: measured suites against the baselines: the table, exit 1 on a regression;
//!   `--update` makes the measured suites the baselines;
//! - `lower`: a copy of the baselines with every figure lowered (the gate's self-test).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{Context, bail};
use clap::{Parser, Subcommand};
use porter_perf::fixture::{self, Fixture};
use porter_perf::gate::{self, Figure, SUITES, Suite};
use porter_perf::setups;
use serde_json::Value;

#[derive(Parser)]
#[command(about = "porter's performance gate (tests/perf/gate)")]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Record the fixed inputs (fig7 turn: candump + messages) from the whole-robot simulation.
    Fixture {
        #[arg(long, default_value_os_t = fixture::dir())]
        out: PathBuf,
    },
    /// gungraun's summary.json files under SUMMARIES → OUT.
    CollectInstructions {
        #[arg(long)]
        summaries: PathBuf,
        #[arg(long)]
        out: PathBuf,
    },
    /// The guest's stack_latency JSON and mpc_step JSON → OUT.
    CollectGuest {
        #[arg(long)]
        latency: PathBuf,
        #[arg(long)]
        mpc: PathBuf,
        #[arg(long)]
        out: PathBuf,
        /// How the guest ran (recorded in meta).
        #[arg(long, default_value = "")]
        rig: String,
    },
    /// RESULTS/<suite>.json against BASELINES/<suite>.json: the table; exit 1 on a regression.
    Compare {
        #[arg(long)]
        baselines: PathBuf,
        #[arg(long)]
        results: PathBuf,
        /// Only these suites (default: every suite found in RESULTS).
        #[arg(long)]
        suite: Vec<String>,
        /// Write the measured suites over the baselines (after printing the table).
        #[arg(long)]
        update: bool,
        /// The gate's self-test: exit 0 only when every figure is REGRESSED (against
        /// baselines lowered by `lower`), 1 otherwise.
        #[arg(long, conflicts_with = "update")]
        expect_all_regressed: bool,
    },
    /// BASELINES/*.json with every figure × (1 − BY/100) → INTO.
    Lower {
        #[arg(long)]
        by: f64,
        #[arg(long)]
        from: PathBuf,
        #[arg(long)]
        into: PathBuf,
    },
}

fn main() -> ExitCode {
    match run(Cli::parse()) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("porter-perf: error: {e:#}");
            ExitCode::from(2)
        }
    }
}

fn command_line(cmd: &str, args: &[&str]) -> String {
    std::process::Command::new(cmd)
        .args(args)
        .output()
        .ok()
        .and_then(|o| String::from_utf8(o.stdout).ok())
        .and_then(|s| s.lines().next().map(str::to_owned))
        .unwrap_or_else(|| format!("{cmd}: not found"))
}

fn config() -> anyhow::Result<(porter_config::Config, String)> {
    let path = porter_perf::config_path();
    let text =
        std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
    let cfg = porter_config::Config::load(&path)?;
    Ok((cfg, text))
}

fn base_meta(config_text: &str) -> BTreeMap<String, String> {
    let mut m = BTreeMap::new();
    m.insert("rustc".into(), command_line("rustc", &["-V"]));
    m.insert(
        "config_fingerprint".into(),
        porter_perf::fingerprint(config_text.as_bytes()),
    );
    m
}

fn run(cli: Cli) -> anyhow::Result<ExitCode> {
    match cli.cmd {
        Cmd::Fixture { out } => {
            let (cfg, text) = config()?;
            let f = Fixture::record(&cfg, &text)?;
            f.save(&out)?;
            println!(
                "porter-perf: {} frames, {} messages of fig7 in [{}, {}) s → {}",
                f.frames.len(),
                f.topics.len(),
                fixture::WINDOW_S.0,
                fixture::WINDOW_S.1,
                out.display()
            );
        }
        Cmd::CollectInstructions { summaries, out } => {
            let s = collect_instructions(&summaries)?;
            s.save(&out)?;
            println!(
                "porter-perf: {} benchmarks → {}",
                s.figures.len(),
                out.display()
            );
        }
        Cmd::CollectGuest {
            latency,
            mpc,
            out,
            rig,
        } => {
            let s = collect_guest(&latency, &mpc, &rig)?;
            s.save(&out)?;
            println!(
                "porter-perf: {} figures → {}",
                s.figures.len(),
                out.display()
            );
        }
        Cmd::Compare {
            baselines,
            results,
            suite,
            update,
            expect_all_regressed,
        } => return compare(&baselines, &results, &suite, update, expect_all_regressed),
        Cmd::Lower { by, from, into } => {
            for (name, _) in SUITES {
                let p = from.join(format!("{name}.json"));
                if p.exists() {
                    Suite::load(&p)?
                        .lowered(by)
                        .save(&into.join(format!("{name}.json")))?;
                }
            }
        }
    }
    Ok(ExitCode::SUCCESS)
}

fn find_summaries(dir: &Path, out: &mut Vec<PathBuf>) -> anyhow::Result<()> {
    for e in std::fs::read_dir(dir).with_context(|| format!("reading {}", dir.display()))? {
        let p = e?.path();
        if p.is_dir() {
            find_summaries(&p, out)?;
        } else if p.file_name().is_some_and(|n| n == "summary.json") {
            out.push(p);
        }
    }
    Ok(())
}

fn metric(total: &Value, name: &str) -> Option<f64> {
    total["metrics"][name]["values"]["new"].as_f64()
}

fn collect_instructions(dir: &Path) -> anyhow::Result<Suite> {
    let (cfg, text) = config()?;
    let fx = Fixture::load(&fixture::dir())?;
    let mut files = Vec::new();
    find_summaries(dir, &mut files)?;
    let mut figures = BTreeMap::new();
    for p in files {
        let v: Value = serde_json::from_str(
            &std::fs::read_to_string(&p).with_context(|| format!("reading {}", p.display()))?,
        )
        .with_context(|| format!("parsing {}", p.display()))?;
        let key = format!(
            "{}.{}",
            v["function_name"].as_str().unwrap_or("?"),
            v["id"].as_str().unwrap_or("?")
        );
        let profile = v["profiles"]
            .as_array()
            .and_then(|ps| ps.iter().find(|p| p["tool"] == "Callgrind"))
            .with_context(|| format!("{}: no Callgrind profile", p.display()))?;
        let total = &profile["data"]["total"];
        let ir = metric(total, "Ir").with_context(|| format!("{}: no Ir", p.display()))?;
        let cycles = metric(total, "EstimatedCycles")
            .with_context(|| format!("{}: no EstimatedCycles", p.display()))?;
        let calls = setups::calls(&key, &cfg, &fx)? as f64;
        let mut info = BTreeMap::new();
        info.insert("calls".into(), calls);
        info.insert("instructions_per_call".into(), ir / calls);
        info.insert("estimated_cycles".into(), cycles);
        info.insert("estimated_cycles_per_call".into(), cycles / calls);
        figures.insert(
            key,
            Figure {
                value: ir,
                unit: "instructions".into(),
                info,
            },
        );
    }
    let missing: Vec<String> = setups::keys()
        .into_iter()
        .filter(|k| !figures.contains_key(k))
        .collect();
    if !missing.is_empty() {
        bail!(
            "{}: no summary for {} (did every benchmark run?)",
            dir.display(),
            missing.join(", ")
        );
    }
    let mut meta = base_meta(&text);
    meta.insert("valgrind".into(), command_line("valgrind", &["--version"]));
    meta.insert(
        "gungraun".into(),
        command_line("gungraun-runner", &["--version"]),
    );
    let mut fx_bytes = Vec::new();
    for ext in ["candump", "topics.jsonl", "meta.json"] {
        let p = fixture::dir().join(format!("{}.{ext}", fixture::NAME));
        fx_bytes.extend(std::fs::read(&p).with_context(|| format!("reading {}", p.display()))?);
    }
    meta.insert(
        "fixture_fingerprint".into(),
        porter_perf::fingerprint(&fx_bytes),
    );
    Ok(Suite {
        suite: "instructions".into(),
        meta,
        figures,
    })
}

fn us(v: &Value, key: &str, path: &Path) -> anyhow::Result<f64> {
    v[key]
        .as_f64()
        .with_context(|| format!("{}: no number {key}", path.display()))
}

fn collect_guest(latency: &Path, mpc: &Path, rig: &str) -> anyhow::Result<Suite> {
    let (_, text) = config()?;
    let read = |p: &Path| -> anyhow::Result<Value> {
        serde_json::from_str(
            &std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?,
        )
        .with_context(|| format!("parsing {}", p.display()))
    };
    let lat = read(latency)?;
    let mut figures = BTreeMap::new();
    let mut info = BTreeMap::new();
    info.insert("rate_hz".into(), us(&lat, "rate_hz", latency)?);
    info.insert("matched".into(), us(&lat, "matched", latency)?);
    let fig = |value: f64, info: &BTreeMap<String, f64>| Figure {
        value,
        unit: "µs".into(),
        info: info.clone(),
    };
    for key in [
        "processing_p50",
        "processing_p99",
        "canio_p50",
        "estimator_p50",
        "control_p50",
    ] {
        figures.insert(
            format!("stack_latency.{key}"),
            fig(us(&lat, &format!("{key}_us"), latency)?, &info),
        );
    }
    let rows = read(mpc)?;
    let rows = rows
        .as_array()
        .with_context(|| format!("{}: not a table", mpc.display()))?;
    for (name, key) in [("shipped", "shipped"), ("paper's QP, shipped", "paper_qp")] {
        let r = rows
            .iter()
            .find(|r| r["name"] == name)
            .with_context(|| format!("{}: no variant {name:?}", mpc.display()))?;
        let mut info = BTreeMap::new();
        info.insert("rows".into(), us(r, "rows", mpc)?);
        info.insert("iterations".into(), us(r, "iterations", mpc)?);
        for p in ["p50", "p99"] {
            figures.insert(
                format!("mpc_step.{key}_{p}"),
                fig(us(r, &format!("{p}_us"), mpc)?, &info),
            );
        }
    }
    let mut meta = base_meta(&text);
    meta.insert(
        "qemu".into(),
        command_line("qemu-system-x86_64", &["--version"]),
    );
    meta.insert("rig".into(), rig.to_owned());
    Ok(Suite {
        suite: "guest".into(),
        meta,
        figures,
    })
}

fn compare(
    baselines: &Path,
    results: &Path,
    only: &[String],
    update: bool,
    expect_all_regressed: bool,
) -> anyhow::Result<ExitCode> {
    let mut rows = Vec::new();
    let mut notes = Vec::new();
    let mut compared = Vec::new();
    for (name, tol) in SUITES {
        if !only.is_empty() && !only.iter().any(|s| s == name) {
            continue;
        }
        let now_path = results.join(format!("{name}.json"));
        if !now_path.exists() {
            if only.is_empty() {
                continue;
            }
            bail!("{}: not measured", now_path.display());
        }
        let now = Suite::load(&now_path)?;
        let base_path = baselines.join(format!("{name}.json"));
        if update {
            now.save(&base_path)?;
            println!(
                "porter-perf: {} → {}",
                now_path.display(),
                base_path.display()
            );
            continue;
        }
        let base = Suite::load(&base_path)
            .with_context(|| format!("no baseline for suite {name} (tests/perf/gate --update)"))?;
        for d in gate::meta_differences(&base, &now) {
            notes.push(format!("{name}: {d}"));
        }
        rows.extend(gate::compare(&base, &now)?);
        compared.push(format!("{name} (±{tol} %)"));
    }
    if update {
        return Ok(ExitCode::SUCCESS);
    }
    if compared.is_empty() {
        bail!("{}: no measured suite", results.display());
    }
    print!("{}", gate::table(&rows));
    for n in &notes {
        println!("note: measured with another setup than the baseline: {n}");
    }
    if expect_all_regressed {
        let not: Vec<String> = rows
            .iter()
            .filter(|r| r.verdict != gate::Verdict::Regressed)
            .map(|r| format!("{}/{} {}", r.suite, r.name, r.verdict.name()))
            .collect();
        return Ok(if not.is_empty() {
            println!(
                "perf gate self-test: passed: all {} figures REGRESSED against the lowered baselines",
                rows.len()
            );
            ExitCode::SUCCESS
        } else {
            println!(
                "perf gate self-test: FAILED: {} of {} figures not flagged: {}",
                not.len(),
                rows.len(),
                not.join("; ")
            );
            ExitCode::from(1)
        });
    }
    let failed: Vec<&gate::Row> = rows.iter().filter(|r| r.verdict.fails()).collect();
    if failed.is_empty() {
        println!(
            "perf gate: passed ({} figures; {})",
            rows.len(),
            compared.join(", ")
        );
        Ok(ExitCode::SUCCESS)
    } else {
        println!(
            "perf gate: FAILED: {} of {} figures ({}): {}",
            failed.len(),
            rows.len(),
            compared.join(", "),
            failed
                .iter()
                .map(|r| format!("{}/{} {}", r.suite, r.name, r.verdict.name()))
                .collect::<Vec<_>>()
                .join("; ")
        );
        Ok(ExitCode::from(1))
    }
}
