//! The sensor models of `[plant.sensors]`: what the emulated drives and the IMU add to the
//! plant's true values before the protocol quantises them (the devices of `porter-canopen`
//! quantise when they encode their TPDOs).
//!
//! White Gaussian noise (standard deviations from the configuration; Box–Muller on a
//! [`ChaCha8Rng`] seeded from `seed`) plus constant biases (the IMU's rate and acceleration
//! biases; the drives' position, velocity and torque have none in the configuration, so they
//! are zero-mean). Deterministic: the same seed and the same sequence of calls give the same
//! noise. Allocation-free. A channel whose standard deviation is 0 returns its true value
//! plus its bias exactly, without drawing.

use porter_config::PlantSensors;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// White Gaussian noise N(0, 1) by Box–Muller, two values per pair of uniforms.
#[derive(Debug, Clone)]
pub struct Gaussian {
    rng: ChaCha8Rng,
    spare: Option<f64>,
}

impl Gaussian {
    pub fn new(seed: u64) -> Self {
        Self {
            rng: ChaCha8Rng::seed_from_u64(seed),
            spare: None,
        }
    }

    /// One standard normal sample.
    pub fn sample(&mut self) -> f64 {
        if let Some(z) = self.spare.take() {
            return z;
        }
        // u1 in (0, 1] so that ln u1 is finite; u2 in [0, 1).
        let u1 = 1.0 - self.rng.random::<f64>();
        let u2 = self.rng.random::<f64>();
        let rho = (-2.0 * u1.ln()).sqrt();
        let (s, c) = (core::f64::consts::TAU * u2).sin_cos();
        self.spare = Some(rho * s);
        rho * c
    }
}

/// The noise and biases of the emulated drives and IMU.
#[derive(Debug, Clone)]
pub struct SensorModel {
    cfg: PlantSensors,
    noise: Gaussian,
}

impl SensorModel {
    pub fn new(cfg: &PlantSensors) -> Self {
        Self {
            cfg: *cfg,
            noise: Gaussian::new(cfg.seed),
        }
    }

    /// The configuration it models.
    pub fn config(&self) -> &PlantSensors {
        &self.cfg
    }

    /// `x + bias + std · N(0, 1)` (no draw when `std` is 0).
    fn add(&mut self, x: f64, bias: f64, std: f64) -> f64 {
        if std == 0.0 {
            x + bias
        } else {
            x + bias + std * self.noise.sample()
        }
    }

    /// The IMU's measured (angular rate [rad/s], specific force [m/s²]) from the true ones.
    pub fn imu(&mut self, rate: [f64; 3], accel: [f64; 3]) -> ([f64; 3], [f64; 3]) {
        let c = self.cfg;
        let mut r = [0.0; 3];
        let mut a = [0.0; 3];
        for k in 0..3 {
            r[k] = self.add(rate[k], c.imu_rate_bias[k], c.imu_rate_noise);
        }
        for k in 0..3 {
            a[k] = self.add(accel[k], c.imu_accel_bias[k], c.imu_accel_noise);
        }
        (r, a)
    }

    /// A drive's measured (position [rad], velocity [rad/s]) from the true joint values.
    pub fn encoder(&mut self, position: f64, velocity: f64) -> (f64, f64) {
        let c = self.cfg;
        (
            self.add(position, 0.0, c.encoder_noise),
            self.add(velocity, 0.0, c.velocity_noise),
        )
    }

    /// A drive's torque actual [N·m] from the torque it applies.
    pub fn torque(&mut self, torque: f64) -> f64 {
        let std = self.cfg.torque_noise;
        self.add(torque, 0.0, std)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn shipped() -> PlantSensors {
        PlantSensors {
            seed: 7,
            imu_rate_noise: 0.002,
            imu_rate_bias: [0.003, -0.002, 0.001],
            imu_accel_noise: 0.02,
            imu_accel_bias: [0.05, -0.03, 0.02],
            encoder_noise: 0.0001,
            velocity_noise: 0.01,
            torque_noise: 0.02,
        }
    }

    /// Mean and (population) standard deviation.
    fn stats(x: &[f64]) -> (f64, f64) {
        let n = x.len() as f64;
        let mean = x.iter().sum::<f64>() / n;
        let var = x.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / n;
        (mean, var.sqrt())
    }

    #[test]
    fn same_seed_same_sequence_other_seed_other_sequence() {
        let run = |seed| {
            let mut m = SensorModel::new(&PlantSensors { seed, ..shipped() });
            let mut out = Vec::new();
            for i in 0..1000 {
                let (r, a) = m.imu([0.1 * i as f64, 0.0, 1.0], [0.0, 0.0, 9.81]);
                let (p, v) = m.encoder(1.0, -2.0);
                out.extend_from_slice(&[r[0], r[2], a[1], p, v, m.torque(0.5)]);
            }
            out
        };
        let a = run(7);
        assert_eq!(a, run(7), "bit for bit");
        let b = run(8);
        assert_eq!(a.len(), b.len());
        assert!(a.iter().zip(&b).all(|(x, y)| x != y));
    }

    #[test]
    fn gaussian_has_zero_mean_unit_std_and_normal_tails() {
        let mut g = Gaussian::new(42);
        let x: Vec<f64> = (0..100_000).map(|_| g.sample()).collect();
        let (mean, std) = stats(&x);
        eprintln!("N(0,1) over 100k: mean {mean:.5}, std {std:.5}");
        // Standard error of the mean 1/sqrt(1e5) = 0.0032.
        assert!(mean.abs() < 0.015, "{mean}");
        assert!((std - 1.0).abs() < 0.01, "{std}");
        // P(|z| > 2) = 4.55 %, P(|z| > 3) = 0.27 %.
        let beyond = |k: f64| x.iter().filter(|z| z.abs() > k).count() as f64 / x.len() as f64;
        assert!((beyond(2.0) - 0.0455).abs() < 0.003, "{}", beyond(2.0));
        assert!((beyond(3.0) - 0.0027).abs() < 0.0006, "{}", beyond(3.0));
    }

    #[test]
    fn each_channel_has_its_configured_std_and_bias() {
        let cfg = shipped();
        let mut m = SensorModel::new(&cfg);
        let n = 100_000;
        let mut ch: Vec<Vec<f64>> = (0..9).map(|_| Vec::with_capacity(n)).collect();
        for _ in 0..n {
            let (r, a) = m.imu([0.5, -1.0, 2.0], [0.0, 3.2, 9.81]);
            let (p, v) = m.encoder(10.0, 16.67);
            let t = m.torque(-1.5);
            for (k, x) in [r[0], r[1], r[2], a[0], a[1], a[2], p, v, t]
                .into_iter()
                .enumerate()
            {
                ch[k].push(x);
            }
        }
        let want = [
            (0.5 + 0.003, 0.002),
            (-1.0 - 0.002, 0.002),
            (2.0 + 0.001, 0.002),
            (0.05, 0.02),
            (3.2 - 0.03, 0.02),
            (9.81 + 0.02, 0.02),
            (10.0, 0.0001),
            (16.67, 0.01),
            (-1.5, 0.02),
        ];
        for (k, (mean_want, std_want)) in want.into_iter().enumerate() {
            let (mean, std) = stats(&ch[k]);
            eprintln!(
                "channel {k}: mean {mean:.6} (want {mean_want}), std {std:.6} (want {std_want})"
            );
            // Within 2 % of the std, and the mean within 2 % of a std of the true value + bias.
            assert!(
                (std / std_want - 1.0).abs() < 0.02,
                "channel {k}: std {std}"
            );
            assert!(
                (mean - mean_want).abs() < 0.02 * std_want,
                "channel {k}: mean {mean}"
            );
        }
    }

    #[test]
    fn zero_noise_is_exact() {
        let cfg = PlantSensors {
            imu_rate_noise: 0.0,
            imu_accel_noise: 0.0,
            encoder_noise: 0.0,
            velocity_noise: 0.0,
            torque_noise: 0.0,
            imu_rate_bias: [0.0; 3],
            imu_accel_bias: [0.0; 3],
            ..shipped()
        };
        let mut m = SensorModel::new(&cfg);
        for _ in 0..100 {
            assert_eq!(
                m.imu([0.1, 0.2, 0.3], [1.0, 2.0, 9.81]),
                ([0.1, 0.2, 0.3], [1.0, 2.0, 9.81])
            );
            assert_eq!(m.encoder(1.234_567, -7.5), (1.234_567, -7.5));
            assert_eq!(m.torque(0.333), 0.333);
        }
        // Bias only: exactly true + bias.
        let mut m = SensorModel::new(&PlantSensors {
            imu_rate_bias: [0.003, -0.002, 0.001],
            ..cfg
        });
        let (r, _) = m.imu([0.0; 3], [0.0; 3]);
        assert_eq!(r, [0.003, -0.002, 0.001]);
    }
}
