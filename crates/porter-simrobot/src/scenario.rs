//! The paper's experiments on the whole robot: what the motion-command source asks for over
//! time, and how a run (in-process or live) becomes the same [`Trajectory`] the ideal plant
//! gives, so one report, one plot and one table serve all three.
//!
//! The whole robot starts at rest, so before the paper's t = 0 it accelerates to v_ref at
//! `scenario.approach_accel` and travels straight for `scenario.approach_settle`; then ω_refc
//! steps, and the figures' time axis starts there. Pure: time in, commands out.

use porter_config::Config;
use porter_model::{q_y_linear, tau_linear};
use porter_topics::{Generator, PlantTruth};

use crate::paper::{Row, SampleDiag, Scenario, Trajectory};

/// What a live run (`porter-sim scenario`, `porter-sim up --scenario`) plays: standing still,
/// one of the paper's turns, or fig7 with a bag put in while the robot stands (docs/payload.md:
/// the player sends it to the simulated robot on `porter/sim/payload`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum LiveScenario {
    /// v_ref = 0, ω_refc = 0 for `scenario.duration`: the robot balances on the spot.
    Stand,
    /// Fig. 7 (MPC).
    Fig7,
    /// Fig. 8 (MPC).
    Fig8,
    /// Fig. 10: the conventional (5) (porter-mpc --generator conventional).
    Fig10,
    /// Fig. 7 with a 5 kg bag put in while standing.
    #[value(name = "baggage-5kg")]
    Baggage5kg,
    /// ... 10 kg.
    #[value(name = "baggage-10kg")]
    Baggage10kg,
    /// ... 15 kg.
    #[value(name = "baggage-15kg")]
    Baggage15kg,
    /// ... the heaviest bag the configuration allows (`payload.max_mass`).
    #[value(name = "baggage-max")]
    BaggageMax,
}

impl LiveScenario {
    pub fn name(self) -> &'static str {
        match self {
            LiveScenario::Stand => "stand",
            LiveScenario::Fig7 => "fig7",
            LiveScenario::Fig8 => "fig8",
            LiveScenario::Fig10 => "fig10",
            LiveScenario::Baggage5kg => "baggage-5kg",
            LiveScenario::Baggage10kg => "baggage-10kg",
            LiveScenario::Baggage15kg => "baggage-15kg",
            LiveScenario::BaggageMax => "baggage-max",
        }
    }

    /// The paper scenario it reproduces (none for `Stand`).
    pub fn paper(self) -> Option<Scenario> {
        match self {
            LiveScenario::Stand => None,
            LiveScenario::Fig7 => Some(Scenario::Fig7),
            LiveScenario::Fig8 => Some(Scenario::Fig8),
            LiveScenario::Fig10 => Some(Scenario::Fig10),
            LiveScenario::Baggage5kg => Some(Scenario::Baggage5kg),
            LiveScenario::Baggage10kg => Some(Scenario::Baggage10kg),
            LiveScenario::Baggage15kg => Some(Scenario::Baggage15kg),
            LiveScenario::BaggageMax => Some(Scenario::BaggageMax),
        }
    }

    /// The generator porter-mpc must run for it.
    pub fn generator(self) -> Generator {
        match self {
            LiveScenario::Fig10 => Generator::Conventional,
            _ => Generator::Mpc,
        }
    }
}

/// What the stand-in for the "follow the human" layer commands, in time since the stack was
/// ready (drives enabled, estimate valid).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MotionProfile {
    /// The paper scenario (None: standing still).
    pub scenario: Option<Scenario>,
    /// v_ref of the straight travel and the turn [m/s].
    pub v_ref: f64,
    /// ω_refc after the step [rad/s].
    pub omega_refc: f64,
    /// [m/s²]
    pub accel: f64,
    /// Straight travel at v_ref before the step [s].
    pub settle: f64,
    /// Length of the turn, the figures' time axis [s].
    pub duration: f64,
    /// Standing still before the approach [s] (a bag is put in meanwhile).
    pub stand: f64,
    /// A bag put in while standing: (when [s after ready], mass [kg]).
    pub bag: Option<(f64, f64)>,
}

/// The baggage scenarios stand this long before the approach [s]: the bag goes in after
/// [`BAG_IN_AT`], the estimator forgets what it knew after `payload.identifier.standstill_forget`
/// and the wiggle (at most `payload.excitation.max_periods` periods) identifies it.
pub const BAGGAGE_STAND: f64 = 3.0;
/// ... and the bag is put in at this time after ready [s].
pub const BAG_IN_AT: f64 = 0.2;

impl MotionProfile {
    /// The profile of a scenario. `Printed` needs other MPC weights than the configured ones,
    /// which a live mpc process does not switch: refused (run it with `--plant ideal`).
    pub fn new(cfg: &Config, scenario: Scenario) -> Result<Self, String> {
        let omega_refc = match scenario {
            Scenario::Fig7
            | Scenario::Fig10
            | Scenario::Baggage5kg
            | Scenario::Baggage10kg
            | Scenario::Baggage15kg
            | Scenario::BaggageMax => cfg.scenario.omega_refc_fig7,
            Scenario::Fig8 => cfg.scenario.omega_refc_fig8,
            Scenario::Printed => {
                return Err(
                    "scenario printed runs on the ideal plant only (the whole robot runs the \
                     configured mpc.preset)"
                        .to_owned(),
                );
            }
        };
        Ok(Self {
            scenario: Some(scenario),
            v_ref: cfg.scenario.v_ref,
            omega_refc,
            accel: cfg.scenario.approach_accel,
            settle: cfg.scenario.approach_settle,
            duration: cfg.scenario.duration,
            stand: if scenario.bag(cfg).is_some() {
                BAGGAGE_STAND
            } else {
                0.0
            },
            bag: scenario.bag(cfg).map(|m| (BAG_IN_AT, m)),
        })
    }

    /// Standing still for `duration` seconds.
    pub fn stand(duration: f64) -> Self {
        Self {
            scenario: None,
            v_ref: 0.0,
            omega_refc: 0.0,
            accel: 1.0,
            settle: 0.0,
            duration,
            stand: 0.0,
            bag: None,
        }
    }

    /// The profile of a live scenario.
    pub fn live(cfg: &Config, s: LiveScenario) -> Result<Self, String> {
        match s.paper() {
            Some(p) => Self::new(cfg, p),
            None => Ok(Self::stand(cfg.scenario.duration.max(5.0))),
        }
    }

    /// Which reference generator the scenario needs: Fig. 10 is the conventional (5).
    pub fn generator(&self) -> Generator {
        match self.scenario {
            Some(Scenario::Fig10) => Generator::Conventional,
            _ => Generator::Mpc,
        }
    }

    /// When ω_refc steps, seconds after ready (the figures' t = 0).
    pub fn turn_start(&self) -> f64 {
        self.stand + self.v_ref.abs() / self.accel + self.settle
    }

    /// When the run is over, seconds after ready.
    pub fn end(&self) -> f64 {
        self.turn_start() + self.duration
    }

    /// (v_ref, ω_refc) at `t` seconds after ready.
    pub fn command(&self, t: f64) -> (f64, f64) {
        let t = (t - self.stand).max(0.0);
        let v = (self.accel * t).min(self.v_ref.abs()).copysign(self.v_ref);
        let w = if t + self.stand >= self.turn_start() {
            self.omega_refc
        } else {
            0.0
        };
        (v, w)
    }
}

/// One row of a whole-robot run: the plant's truth and the references in force.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Observation {
    /// Seconds since the turn started (negative during the approach).
    pub t: f64,
    pub omega_refc: f64,
    pub omega_ref: f64,
    pub theta_ref: f64,
    pub truth: PlantTruth,
    /// The bag in the basket [kg], true (what the plant carries at that instant).
    pub bag: f64,
}

/// The payload's side of one whole-robot observation: the estimator's estimate and what the
/// MPC planned with (docs/payload.md).
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize)]
pub struct PayloadObservation {
    /// Seconds since the turn started.
    pub t: f64,
    /// The true bag [kg].
    pub bag: f64,
    /// The estimate and its standard deviation [kg], and whether it is confident.
    pub estimate: f64,
    pub std: f64,
    pub confident: bool,
    /// The identifier's `payload_status` (its name).
    pub status: &'static str,
    /// ... implausible or diverging: the watchdog would go DEGRADED on it.
    pub fault: bool,
    /// The bag the MPC's model carries [kg], where it came from, and the wiggle.
    pub planned: f64,
    pub plan: &'static str,
    pub excitation: bool,
    /// The estimated lateral moment m d and its std, and the planned one [kg·m].
    pub moment: f64,
    pub moment_std: f64,
    pub planned_moment: f64,
}

/// A run's row in the paper's columns. On the whole robot: `q_y` = (4) and `tau` = (28) from
/// the true v, ω, θ, θ̈ (the MPC's linearised outputs, with the true bag's lateral moment's
/// share as the MPC models it: porter_model::LateralMoment), `q_y_nl` = (3) the true ZMP,
/// `tau_nl` = the torque the posture drive applies.
pub fn row(cfg: &Config, o: &Observation) -> Row {
    // The upper body with what it really carries.
    let p = &porter_model::with_payload(&cfg.robot, o.bag, cfg.plant.payload.height);
    let tr = &o.truth;
    let (tau_mu, q_mu) = porter_model::LateralMoment {
        mu: o.bag * cfg.plant.payload.lateral_offset,
        height: cfg.plant.payload.height,
    }
    .linear_shares(p, tr.omega * tr.omega);
    Row {
        t: o.t,
        omega_refc: o.omega_refc,
        omega_ref: o.omega_ref,
        omega: tr.omega,
        theta_ref: o.theta_ref,
        theta: tr.theta,
        theta_ddot: tr.theta_ddot,
        q_y: q_y_linear(
            p,
            tr.v,
            tr.omega,
            tr.omega * tr.omega,
            tr.theta,
            tr.theta_ddot,
        ) + q_mu,
        // The plant's own (3), which also has the bag's lateral offset (BagOffset).
        q_y_nl: tr.q_y,
        tau: tau_linear(
            p,
            tr.v,
            tr.omega,
            tr.omega * tr.omega,
            tr.theta,
            tr.theta_ddot,
        ) + tau_mu,
        tau_nl: tr.tau,
    }
}

/// The figures' trajectory from a run's observations (any order-preserving rate): `fine` =
/// every observation from the turn start to its end, `samples` = the observation nearest to
/// each k·Ts. `diag` = one entry per MPC reference seen in the turn.
pub fn trajectory(
    cfg: &Config,
    scenario: Scenario,
    obs: &[Observation],
    diag: Vec<SampleDiag>,
) -> Trajectory {
    let duration = cfg.scenario.duration;
    let fine: Vec<Row> = obs
        .iter()
        .filter(|o| o.t >= -1e-9 && o.t <= duration + 1e-9)
        .map(|o| row(cfg, o))
        .collect();
    let ts = cfg.mpc.ts();
    let n = (duration / ts + 1e-9).floor() as usize;
    let mut samples = Vec::with_capacity(n + 1);
    for k in 0..=n {
        let t = k as f64 * ts;
        if let Some(r) = fine
            .iter()
            .min_by(|a, b| (a.t - t).abs().total_cmp(&(b.t - t).abs()))
        {
            samples.push(Row { t, ..*r });
        }
    }
    let preset = (scenario != Scenario::Fig10).then(|| cfg.mpc.preset.clone());
    Trajectory {
        scenario,
        samples,
        fine,
        diag,
        preset,
        mpc_inputs: Vec::new(),
        step_us: Vec::new(),
    }
}

/// A tip-over in the run, as (seconds since the turn start, cause).
pub fn tip_over(obs: &[Observation]) -> Option<(f64, &'static str)> {
    obs.iter().find(|o| o.truth.has_tipped()).map(|o| {
        let cause = match o.truth.tip_cause {
            PlantTruth::TIP_PITCH => "pitch",
            PlantTruth::TIP_SIDEWAYS => "sideways (ZMP outside the support)",
            _ => "unknown",
        };
        (o.t, cause)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg() -> Config {
        Config::load(
            &std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/porter.toml"),
        )
        .unwrap()
    }

    #[test]
    fn fig7_profile_accelerates_settles_then_steps() {
        let c = cfg();
        let p = MotionProfile::new(&c, Scenario::Fig7).unwrap();
        // 1.667 m/s at 0.5 m/s² = 3.334 s, plus 2 s straight.
        assert!((p.turn_start() - (1.667 / 0.5 + 2.0)).abs() < 1e-12);
        assert!((p.end() - p.turn_start() - 3.0).abs() < 1e-12);
        assert_eq!(p.command(-1.0), (0.0, 0.0));
        assert!((p.command(1.0).0 - 0.5).abs() < 1e-12);
        assert_eq!(p.command(4.0), (1.667, 0.0));
        assert_eq!(p.command(p.turn_start()), (1.667, 1.766));
        assert_eq!(p.generator(), Generator::Mpc);
        let p10 = MotionProfile::new(&c, Scenario::Fig10).unwrap();
        assert_eq!(p10.generator(), Generator::Conventional);
        assert_eq!(p10.omega_refc, 1.766);
        assert_eq!(
            MotionProfile::new(&c, Scenario::Fig8).unwrap().omega_refc,
            0.5886
        );
        assert!(MotionProfile::new(&c, Scenario::Printed).is_err());
        let st = MotionProfile::live(&c, LiveScenario::Stand).unwrap();
        assert_eq!((st.turn_start(), st.end()), (0.0, 5.0));
        assert_eq!(st.command(3.0), (0.0, 0.0));
    }

    #[test]
    fn trajectory_takes_the_turn_and_samples_at_ts() {
        let c = cfg();
        // Observations every 2 ms from −1 s to 3.5 s; ω ramps 1 rad/s² from t = 0.
        let obs: Vec<Observation> = (-500..1750)
            .map(|i| {
                let t = i as f64 * 0.002;
                Observation {
                    t,
                    omega_refc: 1.766,
                    omega_ref: 1.766,
                    theta_ref: 0.0,
                    bag: 0.0,
                    truth: PlantTruth {
                        v: 1.667,
                        omega: t.max(0.0),
                        q_y: porter_model::q_y_nonlinear(&c.robot, 1.667, t.max(0.0), 0.0, 0.0),
                        ..Default::default()
                    },
                }
            })
            .collect();
        let tr = trajectory(&c, Scenario::Fig7, &obs, vec![]);
        assert_eq!(tr.fine.len(), 1501, "0 … 3 s every 2 ms");
        assert_eq!(tr.samples.len(), 38, "k·0.08 for k = 0 … 37");
        for (k, s) in tr.samples.iter().enumerate() {
            assert!((s.t - k as f64 * 0.08).abs() < 1e-12);
            assert!(
                (s.omega - k as f64 * 0.08).abs() < 1.001e-3,
                "nearest of the 2 ms grid"
            );
        }
        // q_y_nl is the plant's own (3) of the true state.
        let r = &tr.samples[10];
        let expect = porter_model::q_y_nonlinear(&c.robot, 1.667, r.omega, 0.0, 0.0);
        assert_eq!(r.q_y_nl, expect);
        assert!(tip_over(&obs).is_none());
    }
}
