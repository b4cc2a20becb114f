//! The paper's experiments (Section IV) on the "ideal" plant: the paper's own assumptions.
//!
//! - Roll: the closed roll loop (6), integrated exactly (ZOH, θ_ref held between MPC samples)
//!   on the `plant_dt` grid (1 ms).
//! - Yaw: ω(t) = ω_ref[k−1] on [k·Ts, (k+1)·Ts) (10); v = v_ref throughout.
//! - From rest: X[0] = 0, u[−1] = 0; the step in ω_refc is seen by the MPC at k = 0.
//!
//! The same MPC library the live `porter-mpc` process runs computes the references, with the
//! configuration's active preset (`porter-sim paper` makes it `paper`: the paper's MPC, the
//! constraints at the samples only and at the bounds themselves; `--preset` picks another).

use nalgebra::Vector3;
use porter_config::Config;
use porter_model::{
    DiscreteRollLoop, Robot, RollLoopModel, q_y_linear, q_y_nonlinear, tau_linear, tau_nonlinear,
    theta_ref_conventional,
};
use porter_mpc::{Mpc, MpcError, MpcInput, MpcParams};
use serde::Serialize;

/// The preset with the weights (25) exactly as printed (scenario `printed`).
pub const PRINTED_PRESET: &str = "printed";

/// The scenarios of `porter-sim paper`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Scenario {
    /// Fig. 7: ω_refc 0 → 1.766 rad/s at 1.667 m/s, MPC.
    Fig7,
    /// Fig. 8: ω_refc 0 → 0.5886 rad/s, MPC.
    Fig8,
    /// Fig. 10: the conventional θ_ref of (5), driven by fig7's ω_ref sequence.
    Fig10,
    /// Fig. 7 with the weights (25) exactly as printed.
    Printed,
    /// Fig. 7 on the whole robot with a 5 kg bag put in while it stands (docs/payload.md).
    #[value(name = "baggage-5kg")]
    #[serde(rename = "baggage-5kg")]
    Baggage5kg,
    /// ... with 10 kg.
    #[value(name = "baggage-10kg")]
    #[serde(rename = "baggage-10kg")]
    Baggage10kg,
    /// ... with 15 kg.
    #[value(name = "baggage-15kg")]
    #[serde(rename = "baggage-15kg")]
    Baggage15kg,
    /// ... with the heaviest bag the configuration allows (`payload.max_mass`).
    #[value(name = "baggage-max")]
    #[serde(rename = "baggage-max")]
    BaggageMax,
}

impl Scenario {
    pub const ALL: [Scenario; 4] = [
        Scenario::Fig7,
        Scenario::Fig8,
        Scenario::Fig10,
        Scenario::Printed,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Scenario::Fig7 => "fig7",
            Scenario::Fig8 => "fig8",
            Scenario::Fig10 => "fig10",
            Scenario::Printed => "printed",
            Scenario::Baggage5kg => "baggage-5kg",
            Scenario::Baggage10kg => "baggage-10kg",
            Scenario::Baggage15kg => "baggage-15kg",
            Scenario::BaggageMax => "baggage-max",
        }
    }

    pub fn title(self) -> &'static str {
        match self {
            Scenario::Fig7 => "Fig. 7: MPC, v_ref = 1.667 m/s, ω_refc = 1.766 rad/s",
            Scenario::Fig8 => "Fig. 8: MPC, v_ref = 1.667 m/s, ω_refc = 0.5886 rad/s",
            Scenario::Fig10 => "Fig. 10: conventional (5), fig7's ω_ref",
            Scenario::Printed => "Fig. 7 with the weights (25) as printed",
            Scenario::Baggage5kg => "Fig. 7 carrying a 5 kg bag (whole robot)",
            Scenario::Baggage10kg => "Fig. 7 carrying a 10 kg bag (whole robot)",
            Scenario::Baggage15kg => "Fig. 7 carrying a 15 kg bag (whole robot)",
            Scenario::BaggageMax => "Fig. 7 carrying the heaviest bag allowed (whole robot)",
        }
    }

    /// The MPC preset of the scenario (None: no MPC): the configuration's active one, the
    /// paper's printed weights for `printed`.
    pub fn preset(self, cfg: &Config) -> Option<String> {
        match self {
            Scenario::Fig7 | Scenario::Fig8 => Some(cfg.mpc.preset.clone()),
            Scenario::Baggage5kg
            | Scenario::Baggage10kg
            | Scenario::Baggage15kg
            | Scenario::BaggageMax => Some(cfg.mpc.preset.clone()),
            Scenario::Printed => Some(PRINTED_PRESET.to_owned()),
            Scenario::Fig10 => None,
        }
    }

    /// The bag of a baggage scenario [kg] (None for the paper's).
    pub fn bag(self, cfg: &Config) -> Option<f64> {
        match self {
            Scenario::Baggage5kg => Some(5.0),
            Scenario::Baggage10kg => Some(10.0),
            Scenario::Baggage15kg => Some(15.0),
            Scenario::BaggageMax => Some(cfg.payload.max_mass),
            _ => None,
        }
    }

    /// The baggage scenarios.
    pub const BAGGAGE: [Scenario; 4] = [
        Scenario::Baggage5kg,
        Scenario::Baggage10kg,
        Scenario::Baggage15kg,
        Scenario::BaggageMax,
    ];

    fn omega_refc(self, cfg: &Config) -> f64 {
        match self {
            Scenario::Fig8 => cfg.scenario.omega_refc_fig8,
            _ => cfg.scenario.omega_refc_fig7,
        }
    }
}

/// One row of the CSVs: `t,omega_refc,omega_ref,omega,theta_ref,theta,theta_ddot,q_y,q_y_nl,tau,tau_nl`.
/// omega_ref and theta_ref are the values computed at the latest sample ≤ t; the rest is the
/// plant at time t.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Row {
    pub t: f64,
    pub omega_refc: f64,
    pub omega_ref: f64,
    pub omega: f64,
    pub theta_ref: f64,
    pub theta: f64,
    pub theta_ddot: f64,
    pub q_y: f64,
    pub q_y_nl: f64,
    pub tau: f64,
    pub tau_nl: f64,
}

pub const CSV_HEADER: &str =
    "t,omega_refc,omega_ref,omega,theta_ref,theta,theta_ddot,q_y,q_y_nl,tau,tau_nl";

impl Row {
    pub fn csv_line(&self) -> String {
        let v = [
            self.t,
            self.omega_refc,
            self.omega_ref,
            self.omega,
            self.theta_ref,
            self.theta,
            self.theta_ddot,
            self.q_y,
            self.q_y_nl,
            self.tau,
            self.tau_nl,
        ];
        v.iter()
            .map(|x| format!("{x:.9}"))
            .collect::<Vec<_>>()
            .join(",")
    }
}

/// What the MPC reported at one sample.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct SampleDiag {
    pub status: &'static str,
    /// clarabel's iterations (0 on a solved sample: the certified prediction answered).
    pub iterations: u32,
    pub fallback: bool,
}

/// A simulated run.
#[derive(Debug, Clone)]
pub struct Trajectory {
    pub scenario: Scenario,
    /// One row per MPC sample t = k·Ts.
    pub samples: Vec<Row>,
    /// One row per plant step (1 ms).
    pub fine: Vec<Row>,
    /// MPC diagnostics per sample (empty without an MPC).
    pub diag: Vec<SampleDiag>,
    /// The MPC preset that planned it (None: no MPC).
    pub preset: Option<String>,
    /// What the MPC was handed at each of its steps (the turn's and, on the whole robot, the
    /// approach's), for checks of its answers; empty without an MPC.
    pub mpc_inputs: Vec<porter_mpc::MpcInput>,
    /// Wall time of each of those steps [µs] (measured here, not reproducible).
    pub step_us: Vec<f64>,
}

/// Where θ_ref[k], ω_ref[k] come from.
enum References {
    Mpc(Box<Mpc>),
    /// (5) applied to a given ω_ref sequence.
    Conventional {
        omega_ref: Vec<f64>,
    },
}

#[derive(Debug, thiserror::Error)]
pub enum SimError {
    #[error(transparent)]
    Mpc(#[from] MpcError),
    #[error("scenario fig10 needs the ω_ref sequence of fig7, which was not run")]
    NeedsFig7,
    #[error("scenario {0} carries a bag: it runs on the whole robot only (--plant full)")]
    NeedsWholeRobot(&'static str),
    #[error("no MPC preset named {name:?} in mpc.presets (have: {have})")]
    UnknownPreset { name: String, have: String },
}

/// The preset `porter-sim paper` plans with on the ideal plant: the paper's MPC.
pub const IDEAL_PRESET: &str = "paper";

/// `cfg` with `name` as its active MPC preset (every process reads its Ts from there).
pub fn with_preset(cfg: &Config, name: &str) -> Result<Config, SimError> {
    if cfg.mpc.preset(name).is_none() {
        return Err(SimError::UnknownPreset {
            name: name.to_owned(),
            have: cfg
                .mpc
                .presets
                .keys()
                .map(String::as_str)
                .collect::<Vec<_>>()
                .join(", "),
        });
    }
    let mut c = cfg.clone();
    c.mpc.preset = name.to_owned();
    Ok(c)
}

/// The ideal plant: (6) discretised exactly at `plant_dt`, ω a delayed copy of ω_ref (10).
struct IdealPlant {
    roll: DiscreteRollLoop,
    /// x_r = [θ̈, θ̇, θ]
    x_r: Vector3<f64>,
    omega: f64,
}

fn plant_row(p: &Robot, t: f64, v: f64, omega_refc: f64, u: (f64, f64), plant: &IdealPlant) -> Row {
    let (theta_ref, omega_ref) = u;
    let (thdd, th, w) = (plant.x_r[0], plant.x_r[2], plant.omega);
    Row {
        t,
        omega_refc,
        omega_ref,
        omega: w,
        theta_ref,
        theta: th,
        theta_ddot: thdd,
        // (4): the actual ω; ω² = ω_ref[k−1]² = ω², so (4) and (26) coincide on this plant.
        q_y: q_y_linear(p, v, w, w * w, th, thdd),
        q_y_nl: q_y_nonlinear(p, v, w, th, thdd),
        tau: tau_linear(p, v, w, w * w, th, thdd),
        tau_nl: tau_nonlinear(p, v, w, th, thdd),
    }
}

/// Runs one scenario. `fig7_omega_ref` is required for `Fig10`.
pub fn run(
    cfg: &Config,
    scenario: Scenario,
    fig7_omega_ref: Option<&[f64]>,
) -> Result<Trajectory, SimError> {
    if scenario.bag(cfg).is_some() {
        return Err(SimError::NeedsWholeRobot(scenario.name()));
    }
    let preset = scenario.preset(cfg);
    let (mut refs, ts) = match &preset {
        Some(preset) => {
            let params = MpcParams::with_preset(cfg, preset)?;
            let ts = params.ts;
            (References::Mpc(Box::new(Mpc::new(params)?)), ts)
        }
        None => (
            References::Conventional {
                omega_ref: fig7_omega_ref.ok_or(SimError::NeedsFig7)?.to_vec(),
            },
            cfg.mpc.ts(),
        ),
    };
    let p = cfg.robot;
    let v = cfg.scenario.v_ref;
    let omega_refc = scenario.omega_refc(cfg);
    let dt = cfg.scenario.plant_dt;
    // Whole (validated for every preset).
    let per_sample = (ts / dt).round() as usize;
    let n_fine = (cfg.scenario.duration / dt).round() as usize; // last fine index
    let n_samples = n_fine / per_sample; // last sample index with k·Ts ≤ duration

    let mut plant = IdealPlant {
        roll: RollLoopModel::new(&cfg.roll_loop).discretize(dt),
        x_r: Vector3::zeros(),
        omega: 0.0,
    };
    let mut u_prev = (0.0, 0.0); // u[−1] = 0
    let mut omega_ref_prev2 = 0.0; // ω_ref[−2] = 0
    let mut theta_ddot_prev_sample = 0.0; // θ̈[−1] = 0
    let mut samples = Vec::with_capacity(n_samples + 1);
    let mut fine = Vec::with_capacity(n_fine + 1);
    let mut diag = Vec::new();
    let mut mpc_inputs = Vec::new();
    let mut step_us = Vec::new();

    for k in 0..=n_samples {
        let t_k = k as f64 * ts;
        // (10): over [k·Ts, (k+1)·Ts) the yaw loop delivers ω_ref[k−1].
        plant.omega = u_prev.1;
        let u = match &mut refs {
            References::Mpc(mpc) => {
                let input = MpcInput {
                    x: [
                        plant.x_r[0],
                        plant.x_r[1],
                        plant.x_r[2],
                        theta_ddot_prev_sample,
                        plant.omega,
                    ],
                    u_prev: [u_prev.0, u_prev.1],
                    omega_ref_prev2,
                    v_ref: v,
                    omega_refc,
                };
                let t0 = std::time::Instant::now();
                let out = mpc.step(&input);
                step_us.push(t0.elapsed().as_secs_f64() * 1e6);
                mpc_inputs.push(input);
                diag.push(SampleDiag {
                    status: out.status.name(),
                    iterations: out.iterations,
                    fallback: out.fallback.is_some(),
                });
                (out.theta_ref, out.omega_ref)
            }
            References::Conventional { omega_ref } => {
                let w = omega_ref.get(k).copied().unwrap_or(omega_refc);
                (theta_ref_conventional(&p, v, w), w)
            }
        };
        samples.push(plant_row(&p, t_k, v, omega_refc, u, &plant));
        theta_ddot_prev_sample = plant.x_r[0];
        for j in 0..per_sample {
            let i = k * per_sample + j;
            if i > n_fine {
                break;
            }
            fine.push(plant_row(&p, i as f64 * dt, v, omega_refc, u, &plant));
            plant.x_r = plant.roll.step(&plant.x_r, u.0);
        }
        omega_ref_prev2 = u_prev.1;
        u_prev = u;
    }
    Ok(Trajectory {
        scenario,
        samples,
        fine,
        diag,
        preset,
        mpc_inputs,
        step_us,
    })
}

/// A bound counts as held when exceeded by no more than this (solver tolerance), in the
/// bound's unit relative to its magnitude.
pub const BOUND_TOLERANCE: f64 = 1e-6;

/// Peak and whether the bounds [lo, hi] held.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Peak {
    /// max |x|
    pub peak_abs: f64,
    pub min: f64,
    pub max: f64,
    pub held: bool,
}

impl Peak {
    fn of(values: impl Iterator<Item = f64>, lo: f64, hi: f64) -> Self {
        let (mut min, mut max) = (f64::INFINITY, f64::NEG_INFINITY);
        for x in values {
            min = min.min(x);
            max = max.max(x);
        }
        let tol = BOUND_TOLERANCE * hi.abs().max(lo.abs());
        Peak {
            peak_abs: min.abs().max(max.abs()),
            min,
            max,
            held: min >= lo - tol && max <= hi + tol,
        }
    }
}

/// The table `porter-sim paper` prints and writes to summary.json.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Summary {
    pub scenario: Scenario,
    pub omega_refc: f64,
    /// First sample time at which ω ≥ 50 % of ω_refc [s] (None: never).
    pub t50: Option<f64>,
    pub t90: Option<f64>,
    /// The time on the 1 ms grid from which ω stays ≥ 90 % of ω_refc to the end [s] (None: it
    /// does not end there). At short Ts the first move takes ω to about half at once and ω
    /// dips while the body leans: the first crossings flatter.
    pub t90_stay: Option<f64>,
    /// The MPC preset that planned the run (None: no MPC).
    pub preset: Option<String>,
    /// ω at the end of the run / ω_refc.
    pub omega_final_ratio: f64,
    pub q_y_samples: Peak,
    pub q_y_fine: Peak,
    pub q_y_nl_samples: Peak,
    pub q_y_nl_fine: Peak,
    pub tau_samples: Peak,
    pub tau_fine: Peak,
    pub tau_nl_samples: Peak,
    pub tau_nl_fine: Peak,
    pub theta_ref: Peak,
    /// Samples where the MPC fell back (0 without an MPC).
    pub fallbacks: usize,
    /// MPC samples (0 without an MPC).
    pub mpc_samples: usize,
    /// The most clarabel iterations of a sample.
    pub max_iterations: u32,
    /// Samples the working set's certified prediction answered without a clarabel solve.
    pub certified_samples: usize,
}

impl Summary {
    pub fn of(cfg: &Config, tr: &Trajectory) -> Self {
        let b = &cfg.mpc.bounds;
        let omega_refc = tr.samples.first().map_or(0.0, |r| r.omega_refc);
        let reach = |frac: f64| {
            tr.samples
                .iter()
                .find(|r| r.omega >= frac * omega_refc)
                .map(|r| r.t)
        };
        let s = &tr.samples;
        let f = &tr.fine;
        let t90_stay = match f.iter().rposition(|r| r.omega < 0.9 * omega_refc) {
            None => f.first().map(|r| r.t),
            Some(i) => f.get(i + 1).map(|r| r.t),
        };
        Summary {
            scenario: tr.scenario,
            omega_refc,
            t50: reach(0.5),
            t90: reach(0.9),
            t90_stay,
            preset: tr.preset.clone(),
            omega_final_ratio: s.last().map_or(0.0, |r| r.omega / omega_refc),
            q_y_samples: Peak::of(s.iter().map(|r| r.q_y), b.q_y_min, b.q_y_max),
            q_y_fine: Peak::of(f.iter().map(|r| r.q_y), b.q_y_min, b.q_y_max),
            q_y_nl_samples: Peak::of(s.iter().map(|r| r.q_y_nl), b.q_y_min, b.q_y_max),
            q_y_nl_fine: Peak::of(f.iter().map(|r| r.q_y_nl), b.q_y_min, b.q_y_max),
            tau_samples: Peak::of(s.iter().map(|r| r.tau), b.tau_min, b.tau_max),
            tau_fine: Peak::of(f.iter().map(|r| r.tau), b.tau_min, b.tau_max),
            tau_nl_samples: Peak::of(s.iter().map(|r| r.tau_nl), b.tau_min, b.tau_max),
            tau_nl_fine: Peak::of(f.iter().map(|r| r.tau_nl), b.tau_min, b.tau_max),
            theta_ref: Peak::of(
                s.iter().map(|r| r.theta_ref),
                b.theta_ref_min,
                b.theta_ref_max,
            ),
            fallbacks: tr.diag.iter().filter(|d| d.fallback).count(),
            mpc_samples: tr.diag.len(),
            max_iterations: tr.diag.iter().map(|d| d.iterations).max().unwrap_or(0),
            certified_samples: tr
                .diag
                .iter()
                .filter(|d| !d.fallback && d.iterations == 0)
                .count(),
        }
    }
}

/// Runs the requested scenarios in order (fig7 first when fig10 needs it, without reporting
/// it unless asked).
pub fn run_all(cfg: &Config, wanted: &[Scenario]) -> Result<Vec<Trajectory>, SimError> {
    let mut fig7: Option<Trajectory> = None;
    let mut out = Vec::new();
    for &sc in wanted {
        let tr = match sc {
            Scenario::Fig10 => {
                if fig7.is_none() {
                    fig7 = Some(run(cfg, Scenario::Fig7, None)?);
                }
                let w: Vec<f64> = fig7
                    .as_ref()
                    .unwrap()
                    .samples
                    .iter()
                    .map(|r| r.omega_ref)
                    .collect();
                run(cfg, sc, Some(&w))?
            }
            Scenario::Fig7 => {
                let tr = run(cfg, sc, None)?;
                fig7 = Some(tr.clone());
                tr
            }
            _ => run(cfg, sc, None)?,
        };
        out.push(tr);
    }
    Ok(out)
}
