//! The closed loop on the ideal plant against the paper's figures, and the artefacts the
//! `porter-sim paper` command writes.

use std::process::Command;

use porter_config::Config;
use porter_simrobot::paper::{self, CSV_HEADER, Scenario, Summary};

/// The shipped configuration with the paper's MPC active, as `porter-sim paper` runs it.
fn cfg() -> Config {
    let c = Config::shipped().unwrap();
    paper::with_preset(&c, paper::IDEAL_PRESET).unwrap()
}

fn summaries() -> Vec<Summary> {
    let cfg = cfg();
    paper::run_all(&cfg, &Scenario::ALL)
        .unwrap()
        .iter()
        .map(|t| Summary::of(&cfg, t))
        .collect()
}

#[test]
fn fig7_reaches_the_papers_times_within_the_bounds() {
    let s = &summaries()[0];
    assert_eq!(s.scenario, Scenario::Fig7);
    // Paper, Section IV-B: 0.16 s and 0.46 s.
    assert!(s.t50.unwrap() <= 0.16 + 1e-9, "t50 {:?}", s.t50);
    assert!(s.t90.unwrap() <= 0.46 + 1e-9, "t90 {:?}", s.t90);
    // Every bound holds at the samples (where the MPC imposes them) ...
    assert!(s.q_y_samples.held, "{:?}", s.q_y_samples);
    assert!(s.tau_samples.held, "{:?}", s.tau_samples);
    assert!(s.theta_ref.held, "{:?}", s.theta_ref);
    // ... and the q_y bound is what limits the turn: it is reached.
    assert!(s.q_y_samples.peak_abs > 0.0799, "{:?}", s.q_y_samples);
    assert_eq!(s.fallbacks, 0);
    // ω settles within 1 % of ω_refc.
    assert!(
        (s.omega_final_ratio - 1.0).abs() < 0.01,
        "{}",
        s.omega_final_ratio
    );
}

#[test]
fn fig8_is_faster_than_fig7_with_margin() {
    let all = summaries();
    let (f7, f8) = (&all[0], &all[1]);
    assert!(
        f8.t90.unwrap() < f7.t90.unwrap(),
        "fig8 {:?} fig7 {:?}",
        f8.t90,
        f7.t90
    );
    // Fig. 8: "the ZMP and the actuator torque have some margin against the boundaries".
    assert!(
        f8.q_y_fine.held && f8.q_y_fine.peak_abs < 0.07,
        "{:?}",
        f8.q_y_fine
    );
    assert!(
        f8.tau_fine.held && f8.tau_fine.peak_abs < 10.0,
        "{:?}",
        f8.tau_fine
    );
}

#[test]
fn fig10_conventional_violates_the_bounds() {
    let all = summaries();
    let (f7, f10) = (&all[0], &all[2]);
    assert_eq!(f10.scenario, Scenario::Fig10);
    // Same turning performance as fig7 (it replays fig7's ω_ref) ...
    assert_eq!(f10.t50, f7.t50);
    assert_eq!(f10.t90, f7.t90);
    // ... but q_y, τ and θ_ref exceed their bounds, at the samples already.
    assert!(
        !f10.q_y_samples.held && f10.q_y_samples.peak_abs > 0.12,
        "{:?}",
        f10.q_y_samples
    );
    assert!(
        !f10.tau_samples.held && f10.tau_samples.peak_abs > 15.0,
        "{:?}",
        f10.tau_samples
    );
    assert!(!f10.theta_ref.held, "{:?}", f10.theta_ref);
    assert!(!f10.q_y_nl_samples.held && !f10.tau_nl_samples.held);
}

#[test]
fn printed_weights_do_not_track() {
    let s = &summaries()[3];
    assert_eq!(s.scenario, Scenario::Printed);
    assert!(
        s.omega_final_ratio < 0.05,
        "ω/ω_refc = {}",
        s.omega_final_ratio
    );
    assert_eq!(s.t50, None);
}

#[test]
fn runs_are_deterministic_and_samples_match_the_fine_grid() {
    let cfg = cfg();
    let a = paper::run(&cfg, Scenario::Fig7, None).unwrap();
    let b = paper::run(&cfg, Scenario::Fig7, None).unwrap();
    assert_eq!(a.samples, b.samples);
    assert_eq!(a.fine, b.fine);
    // 3 s: samples k = 0 … 37 (t ≤ 2.96 s), fine rows 0 … 3000 ms.
    assert_eq!(a.samples.len(), 38);
    assert_eq!(a.fine.len(), 3001);
    for (k, s) in a.samples.iter().enumerate() {
        let f = &a.fine[k * 80];
        assert!((s.t - f.t).abs() < 1e-12);
        assert_eq!(
            (s.theta, s.q_y, s.omega, s.omega_ref),
            (f.theta, f.q_y, f.omega, f.omega_ref)
        );
    }
    // (10): ω at sample k is ω_ref[k−1], from rest.
    assert_eq!(a.samples[0].omega, 0.0);
    for k in 1..a.samples.len() {
        assert_eq!(a.samples[k].omega, a.samples[k - 1].omega_ref);
    }
}

#[test]
fn fig10_needs_fig7() {
    assert!(matches!(
        paper::run(&cfg(), Scenario::Fig10, None),
        Err(paper::SimError::NeedsFig7)
    ));
}

#[test]
fn the_command_writes_csv_png_and_summary() {
    let dir = std::env::temp_dir().join(format!("porter-sim-paper-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let out = Command::new(env!("CARGO_BIN_EXE_porter-sim"))
        .args(["paper", "--out"])
        .arg(&dir)
        .args(["--scenario", "fig7", "--scenario", "fig10"])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        stdout.contains("== fig7") && stdout.contains("== fig10"),
        "{stdout}"
    );
    assert!(stdout.contains("t50   0.16 s"), "{stdout}");
    for name in ["fig7", "fig10"] {
        for kind in ["samples", "fine"] {
            let text = std::fs::read_to_string(dir.join(format!("{name}_{kind}.csv"))).unwrap();
            let mut lines = text.lines();
            assert_eq!(lines.next(), Some(CSV_HEADER));
            let rows = lines.count();
            assert_eq!(rows, if kind == "samples" { 38 } else { 3001 });
        }
        let png = std::fs::read(dir.join(format!("{name}.png"))).unwrap();
        assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
        assert!(png.len() > 20_000, "{name}.png is {} bytes", png.len());
    }
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json")).unwrap()).unwrap();
    assert_eq!(json[0]["scenario"], "fig7");
    assert_eq!(json[0]["t50"], 0.16);
    assert_eq!(json[1]["q_y_samples"]["held"], false);
    // Scenarios not asked for are not written.
    assert!(!dir.join("fig8_samples.csv").exists());
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_bad_config_stops_the_command_with_the_key() {
    let dir = std::env::temp_dir().join(format!("porter-sim-badcfg-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let bad = dir.join("bad.toml");
    let text = std::fs::read_to_string(porter_config::SHIPPED_CONFIG)
        .unwrap()
        .replacen("moves = [0, 1, 2, 3, 4]", "moves = [0, 1, 2, 3, 30]", 1);
    std::fs::write(&bad, text).unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_porter-sim"))
        .arg("--config")
        .arg(&bad)
        .args(["paper", "--out"])
        .arg(dir.join("out"))
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains(
            "mpc.presets.paper.moves: every move must be below mpc.presets.paper.Np = 30, got [0, 1, 2, 3, 30]"
        ),
        "{stderr}"
    );
    assert!(
        !dir.join("out").exists(),
        "nothing is written on a bad config"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}
