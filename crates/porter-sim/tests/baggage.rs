//! Issue 12 on the whole robot in-process (`porter-sim paper --plant full --scenario
//! baggage-*`): a bag put in while the robot stands, identified by the estimator during the
//! wiggle, then fig7's quick turn planned with it (docs/payload.md).
//!
//! Spec: with the shipped (adaptive) design, the bag's mass within 0.5 kg within 1 s of the bag
//! going in (the wiggle runs from then) for 5, 10 and 15 kg; q_y by (3) ≤ 0.080 m and the
//! posture torque control asks for ≤ 12.06 N·m on the 1 ms grid of the turn for every bag up to
//! `payload.max_mass`; fig7's t90 within 20 % of the empty robot's for 10 kg. The robust design
//! alone also holds the bounds; the nominal design (the paper's MPC) breaks them.
//!
//! The torque bound is checked on what control asks for before its clamp to
//! `control.posture_torque_limit` (= the bound): the applied torque cannot exceed the clamp, so
//! a bound on it could not fail.
//!
//! The heaviest bag (15 kg) was the expected failure until 2026-12-24 (13.18 N·m): the plan
//! took ω = ω_ref[k−1] at once while control's yaw loop lags it (robot-80ms now plans with that
//! lag, `yaw_time_constant` 0.03 s), and control evaluated the feed-forward (27) at the state of
//! the sensors' sample while the torque acts two SYNC periods later (it now looks that far
//! ahead, `control.actuation_delay_periods`); docs/payload.md.

use porter_config::{Config, PayloadDesign};
use porter_sim::report;
use porter_simrobot::full;
use porter_simrobot::paper::{Scenario, Summary};

fn cfg() -> Config {
    Config::shipped().unwrap()
}

/// What the spec looks at in one run.
#[derive(Debug)]
struct Figures {
    within_s: Option<f64>,
    q_y_nl_fine: f64,
    tau_demand: f64,
    tau_peak: report::TauDemandPeak,
    t90: Option<f64>,
    tipped: bool,
    /// The bag the scenario puts in [kg].
    bag: f64,
    estimate_at_turn: f64,
    moment_at_turn: f64,
    plan_at_turn: &'static str,
    /// Observations with the estimate at fault (the watchdog's DEGRADED), the first one.
    fault_samples: usize,
    first_fault_at: Option<f64>,
    /// The identifier's status and the MPC's plan at the end of the run.
    status_at_end: &'static str,
    plan_at_end: &'static str,
    /// The speed's standard deviation over the steady turn, from t90 to the scenario's end
    /// [m/s]: how much the balance and speed loops ring with the bag.
    v_std_turn: f64,
}

/// [`Figures::v_std_turn`] of a run with its t90.
fn v_std_turn(c: &Config, run: &full::FullRun, t90: Option<f64>) -> f64 {
    let from = t90.unwrap_or(c.scenario.duration);
    let v: Vec<f64> = run
        .observations
        .iter()
        .filter(|o| o.t >= from && o.t <= c.scenario.duration)
        .map(|o| o.truth.v)
        .collect();
    let n = v.len() as f64;
    let mean = v.iter().sum::<f64>() / n;
    (v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n).sqrt()
}

fn figures(c: &Config, sc: Scenario) -> Figures {
    let run = full::run(c, sc).unwrap();
    let rep = report::payload_report(c, sc, &run.payload);
    let s = Summary::of(c, &run.trajectory);
    let f = Figures {
        within_s: rep.within_half_kg_after_s,
        q_y_nl_fine: s.q_y_nl_fine.peak_abs,
        tau_demand: report::peak_tau_demand_turn(c, &run),
        tau_peak: report::tau_demand_peak(c, &run),
        t90: s.t90,
        tipped: run.tipped.is_some(),
        bag: rep.bag,
        estimate_at_turn: rep.estimate_at_turn,
        moment_at_turn: rep.moment_at_turn,
        plan_at_turn: rep.plan_at_turn,
        fault_samples: rep.fault_samples,
        first_fault_at: rep.first_fault_at,
        status_at_end: run.payload.last().map_or("?", |p| p.status),
        plan_at_end: run.payload.last().map_or("?", |p| p.plan),
        v_std_turn: v_std_turn(c, &run, s.t90),
    };
    println!("{} ({}): {f:?}", sc.name(), c.payload.design.name());
    f
}

/// Where the spec is not met: one line per figure (empty: it holds).
fn misses(c: &Config, f: &Figures, identify: bool) -> Vec<String> {
    let b = &c.mpc.bounds;
    let mut m = Vec::new();
    if identify && !f.within_s.is_some_and(|t| t <= 1.0) {
        m.push(format!(
            "within 0.5 kg after {:?} s (spec ≤ 1 s)",
            f.within_s
        ));
    }
    if f.q_y_nl_fine > b.q_y_max {
        m.push(format!("q_y {:.4} m > {}", f.q_y_nl_fine, b.q_y_max));
    }
    if f.tau_demand > b.tau_max {
        m.push(format!("τ demand {} > {}", f.tau_peak, b.tau_max));
    }
    if f.tipped {
        m.push("tipped over".to_owned());
    }
    m
}

/// The identifier's fault (implausible, diverging: the watchdog's DEGRADED), where none is due.
fn fault_miss(f: &Figures) -> Vec<String> {
    let mut m = Vec::new();
    if f.fault_samples > 0 {
        m.push(format!(
            "the bag's estimate at fault (implausible or diverging) {} samples from {:?} s",
            f.fault_samples, f.first_fault_at
        ));
    }
    m
}

#[test]
fn adaptive_identifies_the_bag_and_holds_the_bounds() {
    let c = cfg();
    assert_eq!(
        c.payload.design,
        PayloadDesign::Adaptive,
        "the shipped design"
    );
    let empty_run = full::run(&c, Scenario::Fig7).unwrap();
    let empty = Summary::of(&c, &empty_run.trajectory);
    let empty_v_std = v_std_turn(&c, &empty_run, empty.t90);
    println!("fig7, the empty robot: v std over the turn {empty_v_std:.5} m/s");
    for sc in Scenario::BAGGAGE {
        let bag = sc.bag(&c).unwrap();
        let f = figures(&c, sc);
        assert!((f.estimate_at_turn - bag).abs() <= 0.5, "{f:?}");
        assert_eq!(f.plan_at_turn, "estimate", "{f:?}");
        if sc == Scenario::Baggage10kg {
            let (t, t0) = (f.t90.unwrap(), empty.t90.unwrap());
            assert!(t <= 1.2 * t0, "t90 {t} s against the empty robot's {t0} s");
        }
        let mut miss = misses(&c, &f, true);
        miss.extend(fault_miss(&f));
        // The balance PD scheduled with the planned bag keeps the empty robot's pitch poles:
        // the speed rings in the turn (t90 to the end) no more than a quarter over the empty
        // robot's: 0.99 / 1.00 / 0.91 times with 5 / 10 / 15 kg; with the empty robot's gains
        // 1.14 / 1.55 / ~2.5 times (docs/payload.md).
        if f.v_std_turn > 1.25 * empty_v_std {
            miss.push(format!(
                "v std over the turn {:.5} m/s > 1.25 × the empty robot's {empty_v_std:.5}",
                f.v_std_turn
            ));
        }
        assert!(miss.is_empty(), "{}: {miss:?}", sc.name());
    }
}

#[test]
fn the_robust_design_holds_the_bounds_and_the_nominal_one_breaks_them() {
    let mut c = cfg();
    c.payload.design = PayloadDesign::Robust;
    for sc in Scenario::BAGGAGE {
        let f = figures(&c, sc);
        assert_eq!(f.plan_at_turn, "robust");
        let mut miss = misses(&c, &f, false);
        miss.extend(fault_miss(&f));
        assert!(miss.is_empty(), "{}: {miss:?}", sc.name());
    }
    c.payload.design = PayloadDesign::Nominal;
    for sc in [Scenario::Baggage5kg, Scenario::Baggage10kg] {
        let f = figures(&c, sc);
        assert_eq!(f.plan_at_turn, "nominal");
        assert!(f.tau_demand > c.mpc.bounds.tau_max, "{}: {f:?}", sc.name());
    }
}

/// The bag 0.10 m higher than the basket the identifier assumes: the estimate is the mass
/// whose (27) torque at the basket's height matches the wiggle's (heavier than the bag), and
/// the turn still holds the bounds with it. In the turn the data stop fitting (the lateral and
/// the gravity terms weigh a bag at the wrong height differently): after the turn's peak the
/// identifier finds its estimate diverging (the watchdog's DEGRADED) and the MPC plans robust
/// to the end of the run.
#[test]
fn a_higher_bag_is_over_estimated_and_the_turn_holds() {
    let mut c = cfg();
    c.plant.payload.height = c.payload.basket_height + 0.10;
    let f = figures(&c, Scenario::Baggage5kg);
    assert!(
        f.estimate_at_turn > 5.5 && f.estimate_at_turn < 5.0 * 1.45,
        "{f:?}"
    );
    let miss = misses(&c, &f, false);
    assert!(miss.is_empty(), "{miss:?}");
    let fault = f.first_fault_at.expect("the misfit found");
    assert!(
        fault > f.tau_peak.t,
        "{fault} s: after the turn's peak demand"
    );
    assert_eq!(
        (f.status_at_end, f.plan_at_end),
        ("diverging", "robust"),
        "{f:?}"
    );
}

/// DEGRADED with a bag: the MPC node dies at several points of fig7's turn with the bag in the
/// basket from power-on (`[plant.payload]`), and control's conventional fallback takes over;
/// the bounds (q_y by (3), the torque control asks for) hold as without a bag (issue 11's
/// spec). The heaviest bag with the MPC dying 0.1 s into the turn, on its one-sample
/// counter-steer, was this test's expected failure (14.45 N·m) until the fallback's ω_ref
/// went at once to the turn rate whose (5) is the body's lean (`FallbackLimits::
/// omega_for_lean`): 10.87 N·m then (its peak at 0.262 s, while the dead MPC's counter-steer
/// was still held), 10.49 since the speed feedback takes the planned body's L
/// (docs/payload.md).
#[test]
fn the_mpc_dying_with_a_bag_falls_back_inside_the_bounds() {
    let mut misses = Vec::new();
    for bag in [10.0, 15.0] {
        let mut c = cfg();
        c.plant.payload.mass = bag;
        for at in [0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 1.0] {
            let r = full::run_degraded_at(&c, at).unwrap().report;
            println!(
                "bag {bag} kg, MPC dies {at} s into the turn: peak q_y {:.4} m, τ asked {:.2} \
                 N·m, tipped {:?}",
                r.peak_q_y, r.peak_tau_demand, r.tipped
            );
            assert!(r.tipped.is_none(), "{bag} kg, {at} s: tipped");
            assert!(
                r.peak_q_y <= c.mpc.bounds.q_y_max,
                "{bag} kg, {at} s: {r:?}"
            );
            if r.peak_tau_demand > c.mpc.bounds.tau_max {
                misses.push((bag, at, r.peak_tau_demand));
            }
        }
    }
    assert!(
        misses.is_empty(),
        "τ asked over {} N·m (bag kg, s, N·m): {misses:?}",
        cfg().mpc.bounds.tau_max
    );
}

/// A bag off the centre line (`plant.payload.lateral_offset`): the identifier's second
/// parameter, its lateral moment μ = m d (docs/payload.md), is identified standing, the mass
/// in the wiggle with μ's moment taken out, and the MPC budgets μ's standing moment −μ g in
/// its τ and q_y: no fault, the estimate planned with, the bounds held (fig7's turn asks for
/// a negative τ, so the bag's −m g d adds to it for d > 0: that turn is slower, the one
/// toward d < 0 faster). Without μ, each of these read as an implausible mass (tens of kg)
/// and the robust design asked the drive for 19.37 N·m (10 kg at +5 cm) and 16.32 N·m (15 kg
/// at +2 cm). Expected failure: the τ demand of 15 kg at +5 cm, at the turn-in's
/// counter-steer. 10 kg at +5 cm and 15 kg at +2 cm failed on it too (12.40, 12.23 N·m) until
/// the roll PD acted on control's roll observer instead of the sensors' θ, θ̇ (11.98, 11.69:
/// the gyro's and the encoder's noise through the PD was what the plan's 1 N·m margin did not
/// cover at its bound).
#[test]
fn a_bag_off_the_centre_line_is_identified_and_budgeted() {
    let mut failed = Vec::new();
    for (sc, d) in [
        (Scenario::Baggage10kg, 0.02),
        (Scenario::Baggage10kg, -0.02),
        (Scenario::Baggage10kg, 0.05),
        (Scenario::Baggage10kg, -0.05),
        (Scenario::Baggage15kg, 0.02),
        (Scenario::Baggage15kg, -0.02),
        (Scenario::Baggage15kg, 0.05),
        (Scenario::Baggage15kg, -0.05),
    ] {
        let mut c = cfg();
        c.plant.payload.lateral_offset = d;
        let f = figures(&c, sc);
        let mut miss = misses(&c, &f, true);
        miss.extend(fault_miss(&f));
        if f.plan_at_turn != "estimate" {
            miss.push(format!("planned {} at the turn", f.plan_at_turn));
        }
        let mu = f.bag * d;
        if !(f.moment_at_turn - mu).abs().le(&(0.02 * mu.abs())) {
            miss.push(format!(
                "lateral moment {:.4} kg·m at the turn, {mu:.4} in the basket (spec 2 %)",
                f.moment_at_turn
            ));
        }
        println!(
            "{} {d:+} m: t90 {:?} s, τ asked {:.2} N·m, q_y {:.4} m, μ {:.4} of {mu:.4} kg·m",
            sc.name(),
            f.t90,
            f.tau_demand,
            f.q_y_nl_fine,
            f.moment_at_turn
        );
        if !miss.is_empty() {
            failed.push((sc.name(), d, miss));
        }
    }
    // Everything but the τ demand holds in every case; it misses in this one.
    let cases: Vec<(&str, f64)> = failed.iter().map(|(s, d, _)| (*s, *d)).collect();
    assert_eq!(cases, [("baggage-15kg", 0.05)], "{failed:#?}");
    assert!(
        failed
            .iter()
            .all(|(_, _, m)| m.len() == 1 && m[0].starts_with("τ demand")),
        "{failed:#?}"
    );
    let measured = failed
        .iter()
        .map(|(s, d, m)| format!("{s} {:+.0} cm: {}", d * 100.0, m[0]))
        .collect::<Vec<_>>()
        .join("; ");
    expected_failure(
        "baggage::a_bag_off_the_centre_line_is_identified_and_budgeted",
        "issue 12: with the bag's lateral moment budgeted the MPC rides its τ bound (12.06 \
         less the preset's 1 N·m margin) through the turn-in, and at its counter-steer's \
         ω_ref step control's yaw loop lags the 0.03 s first-order response robot-80ms plans \
         with: the step saturates the left wheel at its 10 N·m (ω then rises at ~11 rad/s²), and each rad/s of the lag weighs h M v (20.7 \
         N·m per rad/s with 15 kg) in (27). The feed-forward's share of that lag reads −10.7 \
         N·m at the peak, and the PD makes up what the plan did not count on (τ_fb −2.20 \
         N·m). Measured and not taken (docs/payload.md): the yaw loop's fitted dead time in \
         the plan, a bound on each ω_ref step (it removes the saturation, and the other cases \
         lose what it gains), both yaw responses at once, more constraint points, a \
         feed-forward ω previewed on the torques acting then",
        &format!("{measured} (bound 12.06)"),
    );
}

/// Records an expected failure for the suite's summary (tests/run-all prints the file).
fn expected_failure(test: &str, why: &str, measured: &str) {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../target/host-expected-failures");
    let _ = std::fs::create_dir_all(&dir);
    let line = format!("EXPECTED FAILURE {test}: {why}; measured: {measured}\n");
    eprint!("{line}");
    let _ = std::fs::write(dir.join(format!("{test}.txt")), line);
}
