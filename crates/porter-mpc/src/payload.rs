//! Which bag the MPC plans with, and the roll wiggle that identifies it (docs/payload.md).
//!
//! `payload.design`:
//! - **adaptive** (shipped): the estimator's bag once it is confident
//!   (`estimate_valid::PAYLOAD_MASS`), clamped to [0, `max_mass`]; the heaviest bag allowed
//!   (`max_mass`) until then and whenever the estimate is not confident (stale, implausible,
//!   forgotten at a stop): the bounds then hold for any bag up to it;
//! - **robust**: always `max_mass`; **nominal**: always the empty upper body (the paper's MPC).
//!
//! The planned mass moves toward its target at `slew_rate` (no step in the references when the
//! estimate moves or appears). The MPC's model is the upper body carrying it at the basket's
//! height (porter_model::with_payload).
//!
//! **The lateral moment** μ = m d of a bag off the centre line (porter_model::LateralMoment):
//! the robust and adaptive designs plan with the estimator's once it is identified
//! (`estimate_valid::PAYLOAD_MOMENT`), as 0 while within 3 std of 0, and hold the last one
//! while it is not identified (a forgotten bag
//! re-identifies it within `min_updates` samples standing; 0, centred, before the first);
//! the nominal design with 0. Not slewed: the estimate moves continuously (its RLS), and the
//! standing moment is the posture drive's whatever the plan says.
//!
//! **The wiggle** (adaptive only): while the estimate is not confident and the robot is asked
//! to go straight (ω_refc = 0 and the last ω_ref small), θ_ref is A·sin(2π f (t − t₀)) for whole
//! periods: it ends at the end of a period once the estimate is confident, after `max_periods`
//! at most (then a pause as long before the next), and at once when a turn is asked for. None
//! starts while the estimator reports a fault of its estimate (`payload_status` implausible or
//! diverging) or holds its updates (held: irregular sample steps, which no wiggle can inform;
//! a running one ends at its period's end, with its pause). Pure: time in, no clock.

use core::f64::consts::TAU;

use porter_config::{Config, PayloadDesign, Robot};
use porter_topics::{PayloadPlan, PayloadStatus, StateEstimate, estimate_valid};

/// A lateral moment within this many of its standard deviations of 0 is planned as 0.
const MOMENT_SIGMAS: f64 = 3.0;

/// |ω_ref| [rad/s] below which the robot goes straight (the wiggle may run).
const STRAIGHT_OMEGA: f64 = 0.02;

/// The planner's state.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PayloadPlanner {
    design: PayloadDesign,
    body: Robot,
    max_mass: f64,
    height: f64,
    slew_rate: f64,
    amplitude: f64,
    frequency_hz: f64,
    max_periods: u32,
    /// The planned mass [kg] and where its target came from.
    mass: f64,
    plan: PayloadPlan,
    /// The planned lateral moment μ [kg·m].
    moment: f64,
    /// The wiggle's start [ns], while it runs.
    wiggle_from_ns: Option<u64>,
    /// No new wiggle before this [ns].
    pause_until_ns: u64,
    wiggles: u64,
}

impl PayloadPlanner {
    pub fn new(cfg: &Config) -> Self {
        let p = &cfg.payload;
        let (mass, plan) = match p.design {
            PayloadDesign::Nominal => (0.0, PayloadPlan::Nominal),
            PayloadDesign::Robust | PayloadDesign::Adaptive => (p.max_mass, PayloadPlan::Robust),
        };
        Self {
            design: p.design,
            body: cfg.robot,
            max_mass: p.max_mass,
            height: p.basket_height,
            slew_rate: p.slew_rate,
            amplitude: p.excitation.amplitude,
            frequency_hz: p.excitation.frequency_hz,
            max_periods: p.excitation.max_periods,
            mass,
            plan,
            moment: 0.0,
            wiggle_from_ns: None,
            pause_until_ns: 0,
            wiggles: 0,
        }
    }

    pub fn design(&self) -> PayloadDesign {
        self.design
    }

    /// The planned bag [kg] and where it comes from.
    pub fn mass(&self) -> f64 {
        self.mass
    }

    pub fn plan(&self) -> PayloadPlan {
        self.plan
    }

    /// The planned lateral moment μ = m d [kg·m].
    pub fn moment(&self) -> f64 {
        self.moment
    }

    /// The lateral moment the MPC's model carries now, at the basket's height.
    pub fn lateral(&self) -> porter_model::LateralMoment {
        porter_model::LateralMoment {
            mu: self.moment,
            height: self.height,
        }
    }

    /// The upper body the MPC's model carries now.
    pub fn robot(&self) -> Robot {
        porter_model::with_payload(&self.body, self.mass, self.height)
    }

    /// Wiggles started.
    pub fn wiggles(&self) -> u64 {
        self.wiggles
    }

    /// True while θ_ref carries the wiggle.
    pub fn wiggling(&self) -> bool {
        self.wiggle_from_ns.is_some()
    }

    /// The estimate's bag when it may be planned with.
    fn confident(e: Option<&StateEstimate>) -> Option<f64> {
        e.filter(|e| e.has(estimate_valid::PAYLOAD_MASS) && e.payload_mass.is_finite())
            .map(|e| e.payload_mass)
    }

    /// The identifier's updates are held by irregular sample steps.
    fn held(e: Option<&StateEstimate>) -> bool {
        e.is_some_and(|e| e.payload_status() == Some(PayloadStatus::Held))
    }

    /// One sample `dt` [s] after the last: moves the planned mass toward the design's target
    /// for the estimate `e` (None: no usable estimate).
    pub fn update(&mut self, dt: f64, e: Option<&StateEstimate>) {
        let (target, plan) = match self.design {
            PayloadDesign::Nominal => (0.0, PayloadPlan::Nominal),
            PayloadDesign::Robust => (self.max_mass, PayloadPlan::Robust),
            PayloadDesign::Adaptive => match Self::confident(e) {
                Some(m) => (m.clamp(0.0, self.max_mass), PayloadPlan::Estimate),
                None => (self.max_mass, PayloadPlan::Robust),
            },
        };
        let step = self.slew_rate * dt;
        self.mass += (target - self.mass).clamp(-step, step);
        self.plan = plan;
        let identified =
            e.filter(|e| e.has(estimate_valid::PAYLOAD_MOMENT) && e.payload_moment.is_finite());
        match (self.design, identified) {
            (PayloadDesign::Nominal, _) => self.moment = 0.0,
            // Within 3 std of 0 it is planned as 0: the empty robot's μ̂ (±0.0002 kg·m) moved
            // fig7's references by 2·10⁻⁴ rad/s and its 1 ms peaks by the posture encoder's
            // quantisation (q_y 0.0695 → 0.0706 m); a bag's step out of it is 3 std, ~0.02 N·m.
            (_, Some(e)) => {
                self.moment = if e.payload_moment.abs() > MOMENT_SIGMAS * e.payload_moment_std {
                    e.payload_moment
                } else {
                    0.0
                }
            }
            (_, None) => {}
        }
    }

    /// The wiggle's θ_ref at the sample `now_ns` (None: no wiggle). `omega_refc` is what is
    /// asked for, `omega_ref_prev` the last reference, `e` the estimate.
    pub fn wiggle(
        &mut self,
        now_ns: u64,
        omega_refc: f64,
        omega_ref_prev: f64,
        e: Option<&StateEstimate>,
    ) -> Option<f64> {
        let confident = Self::confident(e).is_some();
        let straight = omega_refc == 0.0 && omega_ref_prev.abs() < STRAIGHT_OMEGA;
        let period_ns = (1e9 / self.frequency_hz).round() as u64;
        if let Some(t0) = self.wiggle_from_ns {
            let elapsed = now_ns.saturating_sub(t0);
            let periods = elapsed / period_ns;
            let at_period_end = periods >= 1 && elapsed % period_ns < period_ns / 8;
            // Held (irregular sample steps): the rest of the wiggle cannot inform the estimate.
            let done = periods >= u64::from(self.max_periods)
                || ((confident || Self::held(e)) && at_period_end);
            if !straight || done {
                self.wiggle_from_ns = None;
                if !confident {
                    self.pause_until_ns = now_ns + elapsed;
                }
                return None;
            }
            let t = elapsed as f64 * 1e-9;
            return Some(self.amplitude * (TAU * self.frequency_hz * t).sin());
        }
        // Not while the identifier reports a fault: a diverging estimate cannot become
        // confident before the bag is forgotten, an implausible one is the data's, not the
        // wiggle's, to settle.
        let fault = e.is_some_and(|e| e.payload_status().is_some_and(|s| s.is_fault()));
        let wanted = self.design == PayloadDesign::Adaptive
            && !confident
            && straight
            && !fault
            && !Self::held(e);
        if wanted && e.is_some() && now_ns >= self.pause_until_ns {
            self.wiggle_from_ns = Some(now_ns);
            self.wiggles += 1;
            return Some(0.0);
        }
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg() -> Config {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../../config/porter.toml");
        Config::load(std::path::Path::new(path)).unwrap()
    }

    fn estimate(mass: f64, confident: bool) -> StateEstimate {
        StateEstimate {
            payload_mass: mass,
            validity: if confident {
                estimate_valid::PAYLOAD_MASS
            } else {
                0
            },
            ..StateEstimate::default()
        }
    }

    /// Robust until confident, then the estimate, reached at `slew_rate` (20 kg/s: 0.40 s
    /// from 15 kg to 7 kg at Ts = 80 ms, 1.6 kg per step), back to robust when the confidence
    /// goes; the nominal and robust designs ignore the estimate.
    #[test]
    fn the_planned_mass_follows_the_design() {
        let c = cfg();
        let ts = 0.08;
        let mut p = PayloadPlanner::new(&c);
        assert_eq!((p.mass(), p.plan()), (15.0, PayloadPlan::Robust));
        p.update(ts, Some(&estimate(7.0, false)));
        assert_eq!((p.mass(), p.plan()), (15.0, PayloadPlan::Robust));
        let mut steps = 0;
        while (p.mass() - 7.0).abs() > 1e-9 {
            p.update(ts, Some(&estimate(7.0, true)));
            steps += 1;
            assert!(steps <= 5, "{}", p.mass());
        }
        assert_eq!(steps, 5);
        assert_eq!(p.plan(), PayloadPlan::Estimate);
        // Not confident (stale, forgotten): back toward the heaviest bag.
        p.update(ts, Some(&estimate(7.0, false)));
        assert!((p.mass() - 8.6).abs() < 1e-12, "{}", p.mass());
        assert_eq!(p.plan(), PayloadPlan::Robust);
        // An estimate beyond the maximum is clamped to it.
        let mut q = PayloadPlanner::new(&c);
        q.update(ts, Some(&estimate(40.0, true)));
        assert_eq!(q.mass(), 15.0);
        // The model carries it.
        assert_eq!(q.robot(), porter_model::with_payload(&c.robot, 15.0, 0.46));
        // The lateral moment: the identified one at once, held while not identified.
        assert_eq!(q.moment(), 0.0);
        let mut off = estimate(7.0, false);
        off.payload_moment = 0.3;
        q.update(ts, Some(&off));
        assert_eq!(q.moment(), 0.0, "not identified: held");
        off.validity |= estimate_valid::PAYLOAD_MOMENT;
        q.update(ts, Some(&off));
        assert_eq!(
            q.lateral(),
            porter_model::LateralMoment {
                mu: 0.3,
                height: 0.46
            }
        );
        off.validity = 0;
        off.payload_moment = 0.0;
        q.update(ts, Some(&off));
        assert_eq!(q.moment(), 0.3);
        // Within 3 std of 0: planned as 0.
        off.validity = estimate_valid::PAYLOAD_MOMENT;
        off.payload_moment = 0.0029;
        off.payload_moment_std = 0.001;
        q.update(ts, Some(&off));
        assert_eq!(q.moment(), 0.0);
        off.payload_moment = 0.0031;
        q.update(ts, Some(&off));
        assert_eq!(q.moment(), 0.0031);
        for (d, m, plan) in [
            (PayloadDesign::Nominal, 0.0, PayloadPlan::Nominal),
            (PayloadDesign::Robust, 15.0, PayloadPlan::Robust),
        ] {
            let mut c2 = c.clone();
            c2.payload.design = d;
            let mut p = PayloadPlanner::new(&c2);
            let mut off = estimate(7.0, true);
            off.payload_moment = 0.3;
            off.validity |= estimate_valid::PAYLOAD_MOMENT;
            for _ in 0..10 {
                p.update(ts, Some(&off));
            }
            assert_eq!((p.mass(), p.plan()), (m, plan));
            assert_eq!(p.moment(), if m == 0.0 { 0.0 } else { 0.3 });
            assert_eq!(p.wiggle(0, 0.0, 0.0, Some(&estimate(7.0, false))), None);
        }
    }

    /// The wiggle: A sin(2π f t) from its start while straight and not confident; at most
    /// max_periods periods, then a pause as long; stopped at a period's end once confident or
    /// held; at once by a turn; none started on a faulty or held estimate.
    #[test]
    fn the_wiggle_runs_whole_periods_while_straight() {
        let c = cfg();
        let ts_ns = 80_000_000u64;
        let (a, f) = (
            c.payload.excitation.amplitude,
            c.payload.excitation.frequency_hz,
        );
        let unsure = estimate(7.5, false);
        let mut p = PayloadPlanner::new(&c);
        assert_eq!(
            p.wiggle(0, 0.0, 0.0, None),
            None,
            "no estimate: nothing to learn from"
        );
        for s in [
            PayloadStatus::Diverging,
            PayloadStatus::Implausible,
            PayloadStatus::Held,
        ] {
            let mut faulty = unsure;
            faulty.set_payload_status(s);
            assert_eq!(p.wiggle(0, 0.0, 0.0, Some(&faulty)), None, "{s}");
        }
        let t0 = 1_000_000_000u64;
        let mut last = None;
        let mut n = 0;
        for k in 0..40u64 {
            let now = t0 + k * ts_ns;
            match p.wiggle(now, 0.0, 0.0, Some(&unsure)) {
                Some(th) => {
                    let t = (k * ts_ns) as f64 * 1e-9;
                    assert!((th - a * (TAU * f * t).sin()).abs() < 1e-12);
                    n += 1;
                    last = Some(k);
                }
                None => break,
            }
        }
        // 2 periods of 1 s at 80 ms: samples 0 … 24 (1.92 s); the one at 2.00 s ends it.
        assert_eq!((n, last), (25, Some(24)));
        assert_eq!(p.wiggles(), 1);
        // The pause: as long as the wiggle.
        assert_eq!(p.wiggle(t0 + 26 * ts_ns, 0.0, 0.0, Some(&unsure)), None);
        assert!(p.wiggle(t0 + 51 * ts_ns, 0.0, 0.0, Some(&unsure)).is_some());
        // Confident: it ends at the end of the current period.
        let sure = estimate(7.5, true);
        let start = t0 + 51 * ts_ns;
        let mut ended = None;
        for k in 1..30u64 {
            if p.wiggle(start + k * ts_ns, 0.0, 0.0, Some(&sure)).is_none() {
                ended = Some(k);
                break;
            }
        }
        assert_eq!(ended, Some(13), "the first sample past 1 s");
        // Held by irregular steps: it ends at the end of the current period too, then pauses
        // as long as it ran.
        let mut held = unsure;
        held.set_payload_status(PayloadStatus::Held);
        let mut h = PayloadPlanner::new(&c);
        assert!(h.wiggle(t0, 0.0, 0.0, Some(&unsure)).is_some());
        let ended = (1..30u64).find(|&k| h.wiggle(t0 + k * ts_ns, 0.0, 0.0, Some(&held)).is_none());
        assert_eq!(ended, Some(13), "the first sample past 1 s");
        assert_eq!(h.wiggle(t0 + 25 * ts_ns, 0.0, 0.0, Some(&unsure)), None);
        assert!(h.wiggle(t0 + 26 * ts_ns, 0.0, 0.0, Some(&unsure)).is_some());
        assert_eq!(h.wiggles(), 2);
        // A turn ends it at once.
        let mut q = PayloadPlanner::new(&c);
        assert!(q.wiggle(t0, 0.0, 0.0, Some(&unsure)).is_some());
        assert_eq!(q.wiggle(t0 + ts_ns, 1.766, 0.0, Some(&unsure)), None);
        assert!(!q.wiggling());
    }
}
