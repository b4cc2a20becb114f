//! The payload identifier against hand-derived data: θ(t), v(t), ω(t) chosen in closed form,
//! θ̈ by hand, τ from (27) with the bag's exact share m·[z², z, z²] and the roll friction —
//! the signals (27) says go together, sampled at the control rate as the estimator sees them.

use core::f64::consts::TAU;
use std::path::Path;

use porter_config::Config;
use porter_estimator::payload::{
    DIVERGE_CHANGES, DIVERGE_WINDOW_S, HELD_FOR_S, PayloadEstimate, PayloadIdentifier, RollSample,
};
use porter_model::RollParameters;
use porter_topics::PayloadStatus;

const DT: f64 = 0.002;

fn cfg() -> Config {
    let path = porter_config::SHIPPED_CONFIG;
    Config::load(Path::new(path)).unwrap()
}

/// The robot's roll motion: θ, θ̇, θ̈ and v, ω at t.
#[derive(Clone, Copy)]
struct Motion {
    /// θ = amplitude · sin(2π f t) + offset.
    amplitude: f64,
    freq: f64,
    offset: f64,
    v: f64,
    omega: f64,
}

impl Motion {
    fn wiggle(v: f64) -> Self {
        Self {
            amplitude: 0.02,
            freq: 1.0,
            offset: 0.0,
            v,
            omega: 0.0,
        }
    }

    /// The identifier's input at t with the posture torque `tau` [N·m].
    fn sample(&self, t: f64, tau: f64) -> RollSample {
        let (theta, theta_dot, _) = self.at(t);
        RollSample {
            theta,
            theta_dot,
            v: self.v,
            omega: self.omega,
            tau,
        }
    }

    fn at(&self, t: f64) -> (f64, f64, f64) {
        let w = TAU * self.freq;
        let (s, c) = (w * t).sin_cos();
        (
            self.offset + self.amplitude * s,
            self.amplitude * w * c,
            -self.amplitude * w * w * s,
        )
    }
}

/// A deterministic Gaussian (Box–Muller on a 64-bit LCG).
struct Noise(u64);

impl Noise {
    fn uniform(&mut self) -> f64 {
        self.0 = self
            .0
            .wrapping_mul(6_364_136_223_846_793_005)
            .wrapping_add(1_442_695_040_888_963_407);
        ((self.0 >> 11) as f64 + 0.5) / (1u64 << 53) as f64
    }

    fn gauss(&mut self) -> f64 {
        let (u1, u2) = (self.uniform(), self.uniform());
        (-2.0 * u1.ln()).sqrt() * (TAU * u2).cos()
    }
}

/// τ by (27) for the upper body with a bag of `mass` at `height`, plus the roll friction.
fn tau(c: &Config, mass: f64, height: f64, m: &Motion, t: f64) -> f64 {
    let p = RollParameters::of(&c.robot).with_bag(mass, height);
    let (th, thd, thdd) = m.at(t);
    let phi = RollParameters::regressor(c.robot.g, m.v, m.omega, th, thdd);
    p.dot(&phi) + c.payload.identifier.roll_damping * thd
}

/// Runs `id` over [t0, t1) and returns the estimate at the end and the first time from t0 at
/// which the estimate came within `tol` of `mass` and stayed there.
fn run(
    c: &Config,
    id: &mut PayloadIdentifier,
    (mass, height): (f64, f64),
    m: &Motion,
    (t0, t1): (f64, f64),
    noise: Option<(&mut Noise, f64)>,
    tol: f64,
) -> (PayloadEstimate, Option<f64>) {
    let mut noise = noise;
    let n = ((t1 - t0) / DT).round() as usize;
    let mut within: Option<f64> = None;
    let mut est = id.estimate();
    for k in 0..n {
        let t = t0 + k as f64 * DT;
        let mut tq = tau(c, mass, height, m, t);
        if let Some((g, sd)) = noise.as_mut() {
            tq += *sd * g.gauss();
        }
        est = id.update(DT, &m.sample(t, tq));
        if (est.mass - mass).abs() <= tol {
            within.get_or_insert(t - t0);
        } else {
            within = None;
        }
    }
    (est, within)
}

/// Noise-free data of the 1 Hz, 0.02 rad wiggle while driving straight: the estimate is the
/// bag's mass (the filters' ZOH discretisation is the only error) and it is confident.
#[test]
fn exact_regression_finds_the_mass() {
    let c = cfg();
    let z = c.payload.basket_height;
    for mass in [0.0, 5.0, 10.0, 15.0] {
        let mut id = PayloadIdentifier::from_config(&c);
        let (e, within) = run(
            &c,
            &mut id,
            (mass, z),
            &Motion::wiggle(1.0),
            (0.0, 1.0),
            None,
            0.05,
        );
        println!(
            "{mass} kg: {:.4} ± {:.4} kg, within 0.05 kg from {within:?} s",
            e.mass, e.std
        );
        assert!((e.mass - mass).abs() < 0.02, "{mass} kg: {e:?}");
        assert!(e.confident, "{e:?}");
        assert!(within.is_some_and(|t| t < 0.5), "{within:?}");
    }
}

/// The torque noise of the shipped sensors and more (0.05 N·m std): within 0.5 kg within 1 s
/// of the wiggle's start, for 5, 10 and 15 kg, and the reported std covers the error.
#[test]
fn noisy_torque_within_half_a_kilogram_in_a_second() {
    let c = cfg();
    let z = c.payload.basket_height;
    let mut g = Noise(42);
    for mass in [5.0, 10.0, 15.0] {
        let mut id = PayloadIdentifier::from_config(&c);
        let (e, within) = run(
            &c,
            &mut id,
            (mass, z),
            &Motion::wiggle(1.0),
            (0.0, 1.0),
            Some((&mut g, 0.05)),
            0.5,
        );
        println!(
            "{mass} kg: {:.3} ± {:.3} kg (σ {:.4} N·m), within 0.5 kg from {within:?} s",
            e.mass, e.std, e.residual_std
        );
        assert!(within.is_some_and(|t| t <= 1.0), "{mass} kg: {e:?}");
        assert!((e.mass - mass).abs() <= 3.0 * e.std.max(0.02), "{e:?}");
        assert!(e.confident, "{e:?}");
    }
}

/// Driving straight upright (or standing) carries no information: no update, the prior stays,
/// not confident — however noisy the torque.
#[test]
fn no_excitation_no_update() {
    let c = cfg();
    let mut g = Noise(7);
    let mut id = PayloadIdentifier::from_config(&c);
    let still = Motion {
        amplitude: 0.0,
        ..Motion::wiggle(1.667)
    };
    let (e, _) = run(
        &c,
        &mut id,
        (10.0, c.payload.basket_height),
        &still,
        (0.0, 5.0),
        Some((&mut g, 0.05)),
        0.5,
    );
    assert_eq!(e.informative_updates, 0, "{e:?}");
    assert_eq!(e.mass, 0.5 * c.payload.max_mass);
    assert_eq!(e.std, c.payload.identifier.prior_std);
    assert!(!e.confident);
    assert!(e.info_age_s.is_infinite());
}

/// A bag changed while driving (the load steps from 5 to 12 kg): the innovation test sees
/// the data stop fitting, the variance goes back to the prior's, and the estimate is within
/// 0.5 kg within 1 s of the change (0.14 s measured) and within 0.1 kg at the end.
#[test]
fn forgetting_follows_a_load_change() {
    let c = cfg();
    let z = c.payload.basket_height;
    let mut id = PayloadIdentifier::from_config(&c);
    let m = Motion::wiggle(1.0);
    let (e, _) = run(&c, &mut id, (5.0, z), &m, (0.0, 4.0), None, 0.05);
    assert!((e.mass - 5.0).abs() < 0.02 && e.confident, "{e:?}");
    let tf = c.payload.identifier.forgetting_time;
    let (e2, within) = run(&c, &mut id, (12.0, z), &m, (4.0, 4.0 + 3.0 * tf), None, 0.5);
    println!("after the change: {e2:?}, within 0.5 kg from {within:?} s");
    assert!(within.is_some_and(|t| t <= 1.0), "{within:?}");
    assert!((e2.mass - 12.0).abs() < 0.1 && e2.confident, "{e2:?}");
    assert_eq!(id.changes(), 1);
    assert_eq!(e2.status(), PayloadStatus::Confident);
}

/// Data that keep failing to fit (the load jumping between 2 and 12 kg every 0.5 s, as a
/// bag sliding in the basket would look to (27)): every jump is a change reset, the second
/// within `DIVERGE_WINDOW_S` makes the estimate diverging (a fault, not confident) and sends
/// it back to the prior; it stays so, latched, while the load holds, until the bag is
/// forgotten (the standstill) and identified again.
#[test]
fn data_that_keep_failing_to_fit_are_diverging() {
    let c = cfg();
    let z = c.payload.basket_height;
    let mut id = PayloadIdentifier::from_config(&c);
    let m = Motion::wiggle(1.0);
    let (e, _) = run(&c, &mut id, (5.0, z), &m, (0.0, 4.0), None, 0.05);
    assert_eq!(e.status(), PayloadStatus::Confident, "{e:?}");
    let mut first_diverging = None;
    for k in 0..6usize {
        let t0 = 4.0 + 0.5 * k as f64;
        let mass = if k % 2 == 0 { 12.0 } else { 2.0 };
        let (e, _) = run(&c, &mut id, (mass, z), &m, (t0, t0 + 0.5), None, 0.05);
        println!("{t0:.1} s, load {mass} kg: {e:?}, changes {}", id.changes());
        if e.diverging {
            first_diverging.get_or_insert((k, id.changes()));
            assert!(!e.confident && e.status() == PayloadStatus::Diverging);
        }
    }
    // Diverging from the DIVERGE_CHANGES-th jump, and back to the prior at it.
    assert!(id.divergences() >= 1);
    assert_eq!(
        first_diverging,
        Some((DIVERGE_CHANGES - 1, DIVERGE_CHANGES as u64)),
        "{first_diverging:?}"
    );
    let (e, _) = run(
        &c,
        &mut id,
        (2.0, z),
        &m,
        (7.0, 7.0 + DIVERGE_WINDOW_S + 1.0),
        None,
        0.05,
    );
    println!("the load held at 2 kg: {e:?}, changes {}", id.changes());
    // The load holds: the estimate fits again, but stays diverging (latched) ...
    assert!((e.mass - 2.0).abs() < 0.1);
    assert_eq!(e.status(), PayloadStatus::Diverging, "{e:?}");
    // ... until the bag is forgotten (the standstill), then it is identified again.
    id.forget();
    let (e, _) = run(&c, &mut id, (2.0, z), &m, (10.0, 12.0), None, 0.05);
    assert_eq!(e.status(), PayloadStatus::Confident, "{e:?}");
    assert!((e.mass - 2.0).abs() < 0.1);
}

/// An upper body lighter than Table I says (the data of a "bag" of −0.3 kg: a model error the
/// identification's `PLAUSIBLE_MARGIN_KG` covers) is plausible and confident, though 3 std
/// alone would call it a fault; −2 kg is implausible, a fault, not confident.
#[test]
fn implausible_is_beyond_three_std_and_the_margin() {
    let c = cfg();
    let z = c.payload.basket_height;
    for (mass, status) in [
        (-0.3, PayloadStatus::Confident),
        (-2.0, PayloadStatus::Implausible),
        (c.payload.max_mass + 2.0, PayloadStatus::Implausible),
    ] {
        let mut id = PayloadIdentifier::from_config(&c);
        let (e, _) = run(
            &c,
            &mut id,
            (mass, z),
            &Motion::wiggle(1.0),
            (0.0, 3.0),
            None,
            0.05,
        );
        println!("{mass} kg: {e:?}");
        assert!((e.mass - mass).abs() < 0.05 && e.std < 0.1, "{e:?}");
        assert_eq!(e.status(), status, "{mass} kg: {e:?}");
        assert_eq!(e.status().is_fault(), status != PayloadStatus::Confident);
    }
}

/// Standing still for `standstill_forget`, the bag may change: back to the prior.
#[test]
fn standing_still_forgets_the_bag() {
    let c = cfg();
    let z = c.payload.basket_height;
    let mut id = PayloadIdentifier::from_config(&c);
    // The wiggle ends where θ̇ = 0 (θ = its amplitude); the robot then stands leaning by it.
    let (e, _) = run(
        &c,
        &mut id,
        (8.0, z),
        &Motion::wiggle(1.0),
        (0.0, 2.25),
        None,
        0.05,
    );
    assert!(e.confident, "{e:?}");
    let stand = Motion {
        amplitude: 0.0,
        offset: 0.02,
        ..Motion::wiggle(0.0)
    };
    let forget = c.payload.identifier.standstill_forget;
    let (e, _) = run(
        &c,
        &mut id,
        (8.0, z),
        &stand,
        (2.25, 2.25 + 0.9 * forget),
        None,
        0.05,
    );
    assert!(e.confident, "not yet: {e:?}");
    let (e, _) = run(
        &c,
        &mut id,
        (8.0, z),
        &stand,
        (0.0, 0.2 * forget),
        None,
        0.05,
    );
    assert!(!e.confident, "{e:?}");
    assert_eq!(id.forgets(), 1);
    // Leaning by 0.02 rad, the static torque m z g sin θ is informative (|ψ| = 0.09 N·m/kg):
    // it learns again at once, but is not confident before min_updates samples.
    assert!(
        e.informative_updates < c.payload.identifier.min_updates,
        "{e:?}"
    );
    // A wiggle while standing identifies it again (the forgetting is latched per standstill);
    // it starts where the lean is (θ = amplitude, θ̇ = 0 at a quarter period).
    let (e, _) = run(
        &c,
        &mut id,
        (8.0, z),
        &Motion::wiggle(0.0),
        (0.25, 1.75),
        None,
        0.05,
    );
    assert!((e.mass - 8.0).abs() < 0.05 && e.confident, "{e:?}");
    assert_eq!(id.forgets(), 1);
}

/// A non-finite sample or step is ignored and counted; the estimate does not move.
#[test]
fn non_finite_input_is_ignored() {
    let c = cfg();
    let mut id = PayloadIdentifier::from_config(&c);
    let (e, _) = run(
        &c,
        &mut id,
        (6.0, c.payload.basket_height),
        &Motion::wiggle(1.0),
        (0.0, 1.0),
        None,
        0.05,
    );
    for (dt, s) in [
        (
            DT,
            RollSample {
                tau: f64::NAN,
                ..RollSample::default()
            },
        ),
        (
            DT,
            RollSample {
                theta: f64::INFINITY,
                ..RollSample::default()
            },
        ),
        (f64::NAN, RollSample::default()),
        (0.0, RollSample::default()),
    ] {
        assert_eq!(id.update(dt, &s), e);
    }
    assert_eq!(id.ignored(), 4);
}

/// An irregular step (a late SYNC, a lost frame) holds the fit for the filters' settling time
/// 6/a = 0.191 s (a = 2π · 5 Hz) from that step on, then it updates again; counted. The
/// estimate is reported held for HELD_FOR_S = 1 s after it (status held until confident).
#[test]
fn an_irregular_step_holds_the_fit_while_the_filters_settle() {
    let c = cfg();
    let z = c.payload.basket_height;
    let m = Motion::wiggle(1.0);
    let mut id = PayloadIdentifier::from_config(&c);
    let (before, _) = run(&c, &mut id, (10.0, z), &m, (0.0, 0.5), None, 0.05);
    assert!(before.informative_updates > 0, "{before:?}");
    let settle = 6.0 / (TAU * c.payload.identifier.filter_cutoff_hz);
    assert!((settle - 0.190986).abs() < 1e-6, "{settle}");
    id.irregular_step();
    assert_eq!(id.irregular_steps(), 1);
    let mut held_until = None;
    let mut reported_held = None;
    let mut statuses = std::collections::BTreeSet::new();
    for k in 0..600 {
        let t = 0.5 + k as f64 * DT;
        let e = id.update(DT, &m.sample(t, tau(&c, 10.0, z, &m, t)));
        let since = (k + 1) as f64 * DT;
        // Reported held for HELD_FOR_S (a confident estimate stays confident).
        if e.held {
            reported_held = Some(since);
        }
        let want = match (e.confident, e.held) {
            (true, _) => PayloadStatus::Confident,
            (false, true) => PayloadStatus::Held,
            (false, false) => PayloadStatus::Identifying,
        };
        assert_eq!(e.status(), want, "{since} s: {e:?}");
        statuses.insert(e.status().name());
        if e.informative_updates == before.informative_updates {
            held_until = Some(since);
        } else if held_until.is_none() {
            panic!("updated at once after the irregular step: {e:?}");
        }
    }
    // The samples over (0, 6/a] after it are held (the one whose time reaches it included),
    // the next ones update (the wiggle excites most of them).
    let held = held_until.unwrap();
    println!("irregular step: held {held:.3} s (6/a = {settle:.4} s)");
    assert!(held >= settle && held < settle + 10.0 * DT, "{held}");
    let reported = reported_held.unwrap();
    println!("reported held {reported:.3} s (HELD_FOR_S {HELD_FOR_S} s), statuses {statuses:?}");
    assert!(
        (HELD_FOR_S - 1.5 * DT..HELD_FOR_S).contains(&reported),
        "{reported}"
    );
    assert_eq!(statuses.into_iter().collect::<Vec<_>>(), ["confident"]);
    // Not yet confident (0.3 s of the wiggle: fewer than min_updates informative samples):
    // held, then identifying again.
    let mut young = PayloadIdentifier::from_config(&c);
    let (e, _) = run(&c, &mut young, (10.0, z), &m, (0.0, 0.3), None, 0.05);
    assert!(!e.confident && e.informative_updates > 0, "{e:?}");
    assert_eq!(e.status(), PayloadStatus::Identifying);
    young.irregular_step();
    let t = 0.3 + DT;
    let e = young.update(DT, &m.sample(t, tau(&c, 10.0, z, &m, t)));
    assert_eq!(e.status(), PayloadStatus::Held, "{e:?}");
    assert!(id.estimate().informative_updates > before.informative_updates + 100);
    assert!(
        (id.estimate().mass - 10.0).abs() < 0.02,
        "{:?}",
        id.estimate()
    );
}

/// The bag 0.10 m higher than the basket the identifier assumes: the one-parameter fit makes
/// the configured height's bag produce the same torque for the motion it saw, so the mass is
/// over-estimated by the ratio of the regressors, here (z'² ω₀² + z' g) / (z² ω₀² + z g) at the
/// wiggle's ω₀ = 2π rad/s (the gravity and inertia terms of a standing wiggle).
#[test]
fn a_higher_bag_is_over_estimated_by_the_regressor_ratio() {
    let c = cfg();
    let z = c.payload.basket_height;
    let zt = z + 0.10;
    let mut id = PayloadIdentifier::from_config(&c);
    let (e, _) = run(
        &c,
        &mut id,
        (10.0, zt),
        &Motion::wiggle(0.0),
        (0.0, 2.0),
        None,
        0.05,
    );
    let (w2, g) = (TAU * TAU, c.robot.g);
    let ratio = (zt * zt * w2 + zt * g) / (z * z * w2 + z * g);
    println!(
        "bag at {zt} m, assumed {z} m: {:.3} kg (ratio {:.4})",
        e.mass, ratio
    );
    assert!((e.mass - 10.0 * ratio).abs() < 0.02 * 10.0 * ratio, "{e:?}");
}

/// A bag off the centre line (10 kg, 5 cm and −3 cm; 15 kg, 2 cm): (27) with the offset's
/// exact moment and inertia ([`porter_model::BagOffset`]), the robot standing 1 s, then the
/// wiggle while driving straight. Standing carries no mass information (the prior stays, bit
/// for bit) but the lateral moment μ = m d (the posture drive's −μ g): identified within 1 %
/// in the standstill; the wiggle then finds the mass with μ's moment taken out (the
/// identifier without μ read 86 kg for the first bag, docs/payload.md).
#[test]
fn an_offset_bag_is_its_mass_and_lateral_moment() {
    let c = cfg();
    let z = c.payload.basket_height;
    let g = c.robot.g;
    for (mass, d) in [(10.0, 0.05), (10.0, -0.03), (15.0, 0.02)] {
        let off = porter_model::BagOffset {
            mass,
            height: z,
            lateral: d,
        };
        let mu = mass * d;
        let mut id = PayloadIdentifier::from_config(&c);
        let mut est = id.estimate();
        let still = Motion {
            amplitude: 0.0,
            ..Motion::wiggle(0.0)
        };
        let wiggle = Motion::wiggle(1.0);
        let mut after_standing = None;
        for k in 0..1500usize {
            let t = k as f64 * DT;
            let m = if t < 1.0 { &still } else { &wiggle };
            if t >= 1.0 && after_standing.is_none() {
                after_standing = Some(est);
            }
            let (th, _, thdd) = m.at(t);
            let tq =
                tau(&c, mass, z, m, t) + off.inertia() * thdd - off.torque(g, m.v, m.omega, th);
            est = id.update(DT, &m.sample(t, tq));
        }
        let s = after_standing.unwrap();
        println!(
            "{mass} kg at {d} m (μ {mu:.3} kg·m): standing μ {:.5} ± {:.5}, mass {}; after the \
             wiggle {:.3} ± {:.3} kg, μ {:.5}",
            s.moment, s.moment_std, s.mass, est.mass, est.std, est.moment
        );
        assert!((s.moment - mu).abs() < 0.01 * mu.abs(), "{s:?}");
        assert!(s.moment_identified, "{s:?}");
        assert_eq!(s.mass, 0.5 * c.payload.max_mass, "{s:?}");
        assert_eq!(s.informative_updates, 0);
        assert!((est.mass - mass).abs() < 0.1, "{est:?}");
        assert!((est.moment - mu).abs() < 0.01 * mu.abs(), "{est:?}");
        assert_eq!(est.status(), PayloadStatus::Confident, "{est:?}");
    }
}
