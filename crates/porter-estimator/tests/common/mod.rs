//! Sensor frames synthesised from known motions, exactly per the shared sign conventions
//! (docs: conventions), quantised like the protocol (porter-canopen's scaling) with the
//! configured noise and biases ([plant.sensors]) from a small seeded Gaussian. Independent of
//! porter-model's plant on purpose.

#![allow(dead_code)]

use std::f64::consts::TAU;
use std::path::Path;

use porter_canopen::ProtocolParams;
use porter_config::Config;
use porter_estimator::Estimator;
use porter_topics::{DriveFeedback, ImuFeedback, SensorFrame, StateEstimate};

pub const CONFIG: &str = porter_config::SHIPPED_CONFIG;

/// The shipped configuration with `estimator.hold_periods` = 0: these tests check each
/// frame's validity on its own inputs (the hold has its own test).
pub fn config() -> Config {
    let mut c = Config::load(Path::new(CONFIG)).expect("config/porter.toml");
    c.estimator.hold_periods = 0.0;
    c
}

/// The shipped configuration as is.
pub fn shipped_config() -> Config {
    Config::load(Path::new(CONFIG)).expect("config/porter.toml")
}

/// splitmix64 + Box–Muller: a seeded standard normal.
pub struct Gauss {
    state: u64,
    spare: Option<f64>,
}

impl Gauss {
    pub fn new(seed: u64) -> Self {
        Gauss {
            state: seed,
            spare: None,
        }
    }

    pub fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.state;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    /// Uniform in (0, 1).
    pub fn uniform(&mut self) -> f64 {
        ((self.next_u64() >> 11) as f64 + 0.5) / (1u64 << 53) as f64
    }

    pub fn normal(&mut self) -> f64 {
        if let Some(s) = self.spare.take() {
            return s;
        }
        let (u1, u2) = (self.uniform(), self.uniform());
        let r = (-2.0 * u1.ln()).sqrt();
        self.spare = Some(r * (TAU * u2).sin());
        r * (TAU * u2).cos()
    }
}

/// The true motion at one instant. v, ω of the axle centre; ψ pitch of the base; θ roll of the
/// upper body relative to the base.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Truth {
    pub t: f64,
    pub v: f64,
    pub v_dot: f64,
    pub omega: f64,
    pub psi: f64,
    pub psi_dot: f64,
    pub psi_ddot: f64,
    pub theta: f64,
    pub theta_dot: f64,
    pub theta_ddot: f64,
}

impl Truth {
    pub fn at(t: f64) -> Truth {
        Truth {
            t,
            ..Truth::default()
        }
    }

    /// q_y by (3) of the true motion.
    pub fn q_y(&self, cfg: &Config) -> f64 {
        porter_model::q_y_nonlinear(&cfg.robot, self.v, self.omega, self.theta, self.theta_ddot)
    }

    /// τ that (27) needs for this roll motion (plus the joint friction).
    pub fn tau(&self, cfg: &Config) -> f64 {
        porter_model::tau_nonlinear(&cfg.robot, self.v, self.omega, self.theta, self.theta_ddot)
            + cfg.plant.roll_damping * self.theta_dot
    }

    /// ψ = A sin(2π f t + φ).
    pub fn with_pitch_sine(mut self, a: f64, f: f64, phase: f64) -> Truth {
        let w = TAU * f;
        let (s, c) = (w * self.t + phase).sin_cos();
        self.psi = a * s;
        self.psi_dot = a * w * c;
        self.psi_ddot = -a * w * w * s;
        self
    }

    /// θ = A sin(2π f t).
    pub fn with_roll_sine(mut self, a: f64, f: f64) -> Truth {
        let w = TAU * f;
        let (s, c) = (w * self.t).sin_cos();
        self.theta = a * s;
        self.theta_dot = a * w * c;
        self.theta_ddot = -a * w * w * s;
        self
    }

    /// v = V sin(2π f t).
    pub fn with_speed_sine(mut self, amp: f64, f: f64) -> Truth {
        let w = TAU * f;
        let (s, c) = (w * self.t).sin_cos();
        self.v = amp * s;
        self.v_dot = amp * w * c;
        self
    }

    /// θ from 0 to `to` along a quintic (minimum-jerk) profile over [t0, t0 + dur].
    pub fn with_roll_step(mut self, to: f64, t0: f64, dur: f64) -> Truth {
        let s = ((self.t - t0) / dur).clamp(0.0, 1.0);
        let inside = self.t > t0 && self.t < t0 + dur;
        self.theta = to * (10.0 * s.powi(3) - 15.0 * s.powi(4) + 6.0 * s.powi(5));
        if inside {
            self.theta_dot = to / dur * (30.0 * s * s - 60.0 * s.powi(3) + 30.0 * s.powi(4));
            self.theta_ddot = to / (dur * dur) * (60.0 * s - 180.0 * s * s + 120.0 * s.powi(3));
        } else {
            self.theta_dot = 0.0;
            self.theta_ddot = 0.0;
        }
        self
    }
}

/// R_x(θ)ᵀ f.
fn rx_t(theta: f64, f: [f64; 3]) -> [f64; 3] {
    let (s, c) = theta.sin_cos();
    [f[0], c * f[1] + s * f[2], -s * f[1] + c * f[2]]
}

/// R_y(ψ)ᵀ f.
fn ry_t(psi: f64, f: [f64; 3]) -> [f64; 3] {
    let (s, c) = psi.sin_cos();
    [c * f[0] - s * f[2], f[1], s * f[0] + c * f[2]]
}

/// What an ideal IMU reads for `x` (conventions: angular rate and specific force).
pub fn imu_truth(cfg: &Config, x: &Truth) -> ([f64; 3], [f64; 3]) {
    let (sp, cp) = x.psi.sin_cos();
    let r = rx_t(x.theta, [-x.omega * sp, x.psi_dot, x.omega * cp]);
    let rate = [r[0] + x.theta_dot, r[1], r[2]];
    // The roll-axis point, l above the axle on the pitching base: forward v̇ plus the lever
    // arm, lateral v·ω, vertical from the lever arm.
    let l = cfg.plant.roll_axis_height;
    let a = [
        x.v_dot + l * (x.psi_ddot * cp - x.psi_dot * x.psi_dot * sp),
        x.v * x.omega,
        -l * (x.psi_ddot * sp + x.psi_dot * x.psi_dot * cp),
    ];
    let accel = rx_t(x.theta, ry_t(x.psi, [a[0], a[1], a[2] + cfg.robot.g]));
    (rate, accel)
}

/// Turns truths into sensor frames.
pub struct Synth {
    pub cfg: Config,
    proto: ProtocolParams,
    rng: Gauss,
    /// Add the configured white noise.
    pub noise: bool,
    /// Add the configured IMU biases.
    pub bias: bool,
    /// Stamps are t0 + k·period ± uniform jitter.
    pub t0_ns: u64,
    pub jitter_ns: f64,
    phi: [f64; 2],
    phi_dot: [f64; 2],
    last_t: Option<f64>,
}

impl Synth {
    /// With the configured noise and biases.
    pub fn new(cfg: &Config, seed: u64) -> Synth {
        let (proto, _) = porter_canopen::config::from_config(cfg).expect("protocol params");
        Synth {
            cfg: cfg.clone(),
            proto,
            rng: Gauss::new(seed),
            noise: true,
            bias: true,
            t0_ns: 1_000_000_000,
            jitter_ns: 0.0,
            phi: [0.0; 2],
            phi_dot: [0.0; 2],
            last_t: None,
        }
    }

    /// Quantisation only.
    pub fn ideal(cfg: &Config) -> Synth {
        let mut s = Synth::new(cfg, 1);
        s.noise = false;
        s.bias = false;
        s
    }

    pub fn period_s(&self) -> f64 {
        1.0 / self.cfg.can.control_rate_hz
    }

    fn n(&mut self, sigma: f64) -> f64 {
        if self.noise {
            sigma * self.rng.normal()
        } else {
            0.0
        }
    }

    /// Frame `k` (sampled at t = k·period) of the motion `x`.
    pub fn frame(&mut self, k: u64, x: &Truth) -> SensorFrame {
        let cfg = &self.cfg;
        let sn = cfg.plant.sensors;
        let (r, d) = (cfg.robot.r, cfg.plant.track_width);
        let phi_dot = [(x.v - x.omega * d / 2.0) / r, (x.v + x.omega * d / 2.0) / r];
        if let Some(t) = self.last_t {
            for (i, p) in self.phi.iter_mut().enumerate() {
                *p += 0.5 * (x.t - t) * (phi_dot[i] + self.phi_dot[i]);
            }
        }
        self.phi_dot = phi_dot;
        self.last_t = Some(x.t);
        let tau = x.tau(cfg);
        let (rate, accel) = imu_truth(cfg, x);
        let (rate_bias, accel_bias) = if self.bias {
            (sn.imu_rate_bias, sn.imu_accel_bias)
        } else {
            ([0.0; 3], [0.0; 3])
        };

        let drive = |this: &mut Synth, axis: usize, pos: f64, vel: f64, torque: f64| {
            let p = this.proto.drives[axis];
            let pos = pos + this.n(sn.encoder_noise);
            let vel = vel + this.n(sn.velocity_noise);
            let torque = torque + this.n(sn.torque_noise);
            DriveFeedback {
                position: p.counts_to_rad(p.rad_to_counts(pos)),
                velocity: p.counts_s_to_rad_s(p.rad_s_to_counts_s(vel)),
                torque: p.permille_to_nm(p.nm_to_permille(torque)),
                statusword: 0x0237,
                _reserved: [0; 6],
            }
        };
        // The wheel drives measure the wheel relative to the base: φ − ψ, φ̇ − ψ̇.
        let (phi, psi, psi_dot) = (self.phi, x.psi, x.psi_dot);
        let wheel_left = drive(self, 0, phi[0] - psi, phi_dot[0] - psi_dot, 0.0);
        let wheel_right = drive(self, 1, phi[1] - psi, phi_dot[1] - psi_dot, 0.0);
        let posture = drive(self, 2, x.theta, x.theta_dot, tau);
        let imu = self.proto.imu;
        let mut angular_rate = [0.0; 3];
        let mut acceleration = [0.0; 3];
        for i in 0..3 {
            let w = rate[i] + rate_bias[i] + self.n(sn.imu_rate_noise);
            angular_rate[i] = imu.raw_to_rate(imu.rate_to_raw(w));
            let a = accel[i] + accel_bias[i] + self.n(sn.imu_accel_noise);
            acceleration[i] = imu.raw_to_accel(imu.accel_to_raw(a));
        }
        let period_ns = 1e9 * self.period_s();
        let jitter = if self.jitter_ns > 0.0 {
            (2.0 * self.rng.uniform() - 1.0) * self.jitter_ns
        } else {
            0.0
        };
        let stamp = self.t0_ns as f64 + k as f64 * period_ns + jitter;
        let mut f = SensorFrame {
            sync_counter: k,
            sync_stamp_ns: stamp as u64,
            wheel_left,
            wheel_right,
            posture,
            imu: ImuFeedback {
                angular_rate,
                acceleration,
            },
            missing: 0,
            ..SensorFrame::default()
        };
        f.header.seq = k + 1;
        f.header.stamp_ns = stamp as u64;
        f.header.set_valid(true);
        f
    }
}

/// One step of a run: the truth and the estimate of its frame.
#[derive(Debug, Clone, Copy)]
pub struct Sample {
    pub truth: Truth,
    pub est: StateEstimate,
}

/// Runs `frames` frames of `motion` through a fresh estimator.
pub fn run(synth: &mut Synth, motion: impl Fn(f64) -> Truth, frames: u64) -> Vec<Sample> {
    let mut est = Estimator::new(&synth.cfg);
    let dt = synth.period_s();
    (0..frames)
        .map(|k| {
            let truth = motion(k as f64 * dt);
            let frame = synth.frame(k, &truth);
            Sample {
                truth,
                est: est.update(&frame),
            }
        })
        .collect()
}

/// Error statistics of `est − truth`.
#[derive(Debug, Clone, Copy)]
pub struct Errors {
    pub mean: f64,
    pub rms: f64,
    pub max: f64,
    pub n: usize,
}

pub fn errors(pairs: impl IntoIterator<Item = (f64, f64)>) -> Errors {
    let (mut sum, mut sq, mut max, mut n) = (0.0, 0.0, 0.0f64, 0);
    for (est, truth) in pairs {
        let e = est - truth;
        sum += e;
        sq += e * e;
        max = max.max(e.abs());
        n += 1;
    }
    Errors {
        mean: sum / n as f64,
        rms: (sq / n as f64).sqrt(),
        max,
        n,
    }
}

/// Least-squares fit y ≈ A sin(2π f t + φ) + c; returns (A, φ, c).
pub fn fit_sine(ts: &[f64], ys: &[f64], f: f64) -> (f64, f64, f64) {
    let w = TAU * f;
    // Normal equations for y = a sin + b cos + c.
    let mut m = [[0.0f64; 3]; 3];
    let mut rhs = [0.0f64; 3];
    for (&t, &y) in ts.iter().zip(ys) {
        let basis = [(w * t).sin(), (w * t).cos(), 1.0];
        for i in 0..3 {
            for j in 0..3 {
                m[i][j] += basis[i] * basis[j];
            }
            rhs[i] += basis[i] * y;
        }
    }
    let det = |m: &[[f64; 3]; 3]| {
        m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
            - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
            + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
    };
    let d = det(&m);
    let mut sol = [0.0; 3];
    for (k, s) in sol.iter_mut().enumerate() {
        let mut mk = m;
        for i in 0..3 {
            mk[i][k] = rhs[i];
        }
        *s = det(&mk) / d;
    }
    let (a, b, c) = (sol[0], sol[1], sol[2]);
    // a sin + b cos = A sin(wt + φ), A = √(a² + b²), φ = atan2(b, a).
    ((a * a + b * b).sqrt(), b.atan2(a), c)
}

/// The delay (searched in 0.1 ms steps up to `max_lag`) that minimises the RMS of
/// est(t) − truth(t − lag) over `samples`; returns (lag, rms at that lag).
pub fn best_lag(
    samples: &[Sample],
    est: impl Fn(&StateEstimate) -> f64,
    truth: impl Fn(f64) -> f64,
    max_lag: f64,
) -> (f64, f64) {
    let mut best = (0.0, f64::INFINITY);
    let steps = (max_lag / 1e-4).round() as usize;
    for i in 0..=steps {
        let lag = i as f64 * 1e-4;
        let e = errors(
            samples
                .iter()
                .map(|s| (est(&s.est), truth(s.truth.t - lag))),
        );
        if e.rms < best.1 {
            best = (lag, e.rms);
        }
    }
    best
}
