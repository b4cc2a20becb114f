//! The simulated robot behind the emulated drives, driven only by the three commanded torques.
//!
//! This version has the wheels (each a driven inertia with viscous friction, spinning freely:
//! the ground contact and the pitch dynamics of the wheeled inverted pendulum come with the
//! closed-loop plant) and the roll axis by its equation of motion (27), with the posture torque,
//! the lateral (centripetal) acceleration v·ω from the wheels, viscous joint friction and end
//! stops. Time is an input: [`RobotPlant::step`] advances by the given dt (RK4).

use porter_config::{Plant, Robot};

/// The three torques the drives apply [N·m].
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct PlantTorques {
    pub wheel_left: f64,
    pub wheel_right: f64,
    pub posture: f64,
}

/// The plant's state: wheel angles/rates [rad, rad/s], roll θ [rad] and θ̇ [rad/s].
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct PlantState {
    pub phi_left: f64,
    pub phi_right: f64,
    pub phi_dot_left: f64,
    pub phi_dot_right: f64,
    pub theta: f64,
    pub theta_dot: f64,
}

/// What an IMU on the upper body measures (body frame: x forward, y left along the body,
/// z up along the body).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct ImuTruth {
    /// Angular rate [rad/s]: roll θ̇ about x, pitch about y (0 here), yaw ω about z.
    pub rate: [f64; 3],
    /// Specific force [m/s²] (what an accelerometer reads; +g on z when level and still).
    pub accel: [f64; 3],
}

#[derive(Debug, Clone)]
pub struct RobotPlant {
    pub robot: Robot,
    pub params: Plant,
    pub state: PlantState,
    /// θ̈ of the last step [rad/s²] and v̇ [m/s²] (for the IMU).
    pub theta_ddot: f64,
    pub v_dot: f64,
    /// Times the roll joint ran into an end stop (entries, not steps held there).
    pub end_stop_hits: u64,
    at_end_stop: bool,
}

type X = [f64; 6];

impl RobotPlant {
    pub fn new(robot: Robot, params: Plant) -> Self {
        RobotPlant {
            robot,
            params,
            state: PlantState::default(),
            theta_ddot: 0.0,
            v_dot: 0.0,
            end_stop_hits: 0,
            at_end_stop: false,
        }
    }

    /// Travel speed v [m/s] and turning rate ω [rad/s] from the wheel rates.
    pub fn v_omega(&self, phi_dot_left: f64, phi_dot_right: f64) -> (f64, f64) {
        let r = self.robot.r;
        (
            r * (phi_dot_left + phi_dot_right) / 2.0,
            r * (phi_dot_right - phi_dot_left) / self.params.track_width,
        )
    }

    /// d/dt of [φ_L, φ_R, φ̇_L, φ̇_R, θ, θ̇].
    fn deriv(&self, x: &X, u: &PlantTorques) -> X {
        let p = &self.robot;
        let jw = self.params.wheel_inertia;
        let bw = self.params.wheel_damping;
        let phi_ddot_l = (u.wheel_left - bw * x[2]) / jw;
        let phi_ddot_r = (u.wheel_right - bw * x[3]) / jw;
        let (v, w) = self.v_omega(x[2], x[3]);
        let (s, c) = x[4].sin_cos();
        // (27): (J + M h²) θ̈ = τ + h M g sin θ + h M (v ω + ω² h sin θ) cos θ, plus joint friction.
        let theta_ddot =
            (u.posture + p.h * p.m * p.g * s + p.h * p.m * (v * w + w * w * p.h * s) * c
                - self.params.roll_damping * x[5])
                / (p.j + p.m * p.h * p.h);
        [x[2], x[3], phi_ddot_l, phi_ddot_r, x[5], theta_ddot]
    }

    /// Advances by `dt` seconds with the torques held (RK4), then applies the roll end stops.
    pub fn step(&mut self, u: &PlantTorques, dt: f64) {
        let s = self.state;
        let x0: X = [
            s.phi_left,
            s.phi_right,
            s.phi_dot_left,
            s.phi_dot_right,
            s.theta,
            s.theta_dot,
        ];
        let add = |a: &X, k: &X, h: f64| -> X { std::array::from_fn(|i| a[i] + h * k[i]) };
        let k1 = self.deriv(&x0, u);
        let k2 = self.deriv(&add(&x0, &k1, dt / 2.0), u);
        let k3 = self.deriv(&add(&x0, &k2, dt / 2.0), u);
        let k4 = self.deriv(&add(&x0, &k3, dt), u);
        let x: X =
            std::array::from_fn(|i| x0[i] + dt / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]));
        let (v0, _) = self.v_omega(x0[2], x0[3]);
        let (v1, _) = self.v_omega(x[2], x[3]);
        self.v_dot = (v1 - v0) / dt;
        self.theta_ddot = (x[5] - x0[5]) / dt;
        self.state = PlantState {
            phi_left: x[0],
            phi_right: x[1],
            phi_dot_left: x[2],
            phi_dot_right: x[3],
            theta: x[4],
            theta_dot: x[5],
        };
        let lim = self.params.roll_limit;
        let at_stop = self.state.theta.abs() > lim;
        if at_stop {
            // An inelastic end stop.
            self.state.theta = lim.copysign(self.state.theta);
            self.state.theta_dot = 0.0;
            if !self.at_end_stop {
                self.end_stop_hits += 1;
            }
        }
        self.at_end_stop = at_stop;
    }

    /// What the IMU on the upper body measures now.
    pub fn imu(&self) -> ImuTruth {
        let s = &self.state;
        let (v, w) = self.v_omega(s.phi_dot_left, s.phi_dot_right);
        let (sin, cos) = s.theta.sin_cos();
        // World specific force (level frame): forward v̇, lateral (centripetal) v ω, up g.
        let (fx, fy, fz) = (self.v_dot, v * w, self.robot.g);
        // The body's y and z axes in the level frame, rolled by θ (CoG at p_y = −h sin θ).
        ImuTruth {
            rate: [s.theta_dot, 0.0, w * cos],
            accel: [fx, cos * fy + sin * fz, -sin * fy + cos * fz],
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn plant() -> RobotPlant {
        RobotPlant::new(
            Robot {
                m: 17.76,
                j: 1.12,
                h: 0.31,
                r: 0.10,
                g: 9.81,
            },
            Plant {
                rate_hz: 1000.0,
                wheel_inertia: 0.05,
                wheel_damping: 0.05,
                track_width: 0.4,
                roll_damping: 0.0,
                roll_limit: 0.35,
            },
        )
    }

    #[test]
    fn wheel_spins_up_to_torque_over_damping() {
        let mut p = plant();
        let u = PlantTorques {
            wheel_left: 0.5,
            wheel_right: 0.5,
            posture: 0.0,
        };
        for _ in 0..20_000 {
            p.step(&u, 0.001);
        }
        // Steady state φ̇ = τ / b = 10 rad/s; time constant J/b = 1 s, 20 s ≫ it.
        assert!(
            (p.state.phi_dot_left - 10.0).abs() < 1e-6,
            "{}",
            p.state.phi_dot_left
        );
        let (v, w) = p.v_omega(p.state.phi_dot_left, p.state.phi_dot_right);
        assert!((v - 1.0).abs() < 1e-6 && w.abs() < 1e-12);
    }

    #[test]
    fn roll_holds_where_27_balances() {
        // Upright, still: τ = 0 keeps θ = 0 (an unstable equilibrium).
        let mut p = plant();
        for _ in 0..1000 {
            p.step(&PlantTorques::default(), 0.001);
        }
        assert_eq!(p.state.theta, 0.0);
        // At θ = 0.1 rad, τ = −h M g sin θ holds it: θ̈ = 0.
        let mut p = plant();
        p.state.theta = 0.1;
        let tau = -0.31 * 17.76 * 9.81 * 0.1f64.sin();
        p.step(
            &PlantTorques {
                posture: tau,
                ..Default::default()
            },
            0.001,
        );
        assert!(p.theta_ddot.abs() < 1e-9, "{}", p.theta_ddot);
        // Without it, gravity tips it further until the end stop.
        let mut p = plant();
        p.state.theta = 0.1;
        for _ in 0..3000 {
            p.step(&PlantTorques::default(), 0.001);
        }
        assert_eq!(p.state.theta, 0.35);
        assert_eq!(p.end_stop_hits, 1, "one entry, however long it rests there");
    }

    #[test]
    fn imu_reads_gravity_and_the_turn() {
        let mut p = plant();
        p.state.phi_dot_left = 12.0;
        p.state.phi_dot_right = 20.0;
        let m = p.imu();
        // v = 1.6 m/s, ω = 0.1·8/0.4 = 2 rad/s, centripetal 3.2 m/s²; level: z reads g.
        assert!((m.rate[2] - 2.0).abs() < 1e-12);
        assert!((m.accel[1] - 3.2).abs() < 1e-12 && (m.accel[2] - 9.81).abs() < 1e-12);
    }
}
