//! A bag in the basket: a point mass on the upper body, and what it does to the paper's model.
//!
//! The upper body of Table I is a rigid body (M, its inertia J about its centre of gravity, h
//! above the roll axis). A bag of mass m whose centre of gravity is z above the roll axis
//! (on the roll plane's centre line) makes a heavier body:
//!
//! - M' = M + m, M'h' = M h + m z (the first moment), and J' + M'h'² = J + M h² + m z² (the
//!   inertia about the roll axis): [`with_payload`], what the MPC's c1 … c6 (14) and the
//!   ZMP (3) take.
//! - The roll equation (27) is linear in three parameters, p = [J + M h², M h, M h²]: the
//!   inertia about the axis, the gravity / lateral-acceleration moment and the yaw centrifugal
//!   moment. A point mass adds exactly m·[z², z, z²] ([`RollParameters::with_bag`]), which the
//!   combined rigid body of [`with_payload`] gets right in the first two and not in the third
//!   (M'h'² = (M h + m z)² / (M + m) falls short by M m (z − h)² / (M + m): 0.14 kg·m² of 3.8
//!   for 10 kg at z = 0.46 m). The simulated robot integrates the exact one.
//! - A bag off the centre line, d to the side (+y at θ = 0), adds to (27) what the model above
//!   leaves out: the moment m g d cos θ of its weight, the lateral and centrifugal ones through
//!   its lever z cos θ − d sin θ, and m d² of inertia ([`BagOffset`]), and moves the ZMP
//!   ([`BagOffset::q_y`]). Standing upright it needs τ = −m g d from the posture drive.
//!   To first order in d it is the bag's lateral moment μ = m d times one regressor
//!   ([`LateralMoment`]): what the identifier estimates, the MPC budgets and control's
//!   feed-forward cancels (docs/payload.md).

use porter_config::Robot;

/// The upper body of `p` carrying a bag of `mass` [kg] whose centre of gravity is `height` [m]
/// above the roll axis: the same first moment and inertia about the roll axis. `p` itself, bit
/// for bit, when `mass` is 0.
pub fn with_payload(p: &Robot, mass: f64, height: f64) -> Robot {
    if mass == 0.0 {
        return *p;
    }
    let m = p.m + mass;
    let mh = p.m * p.h + mass * height;
    let h = mh / m;
    // J' = (J + M h² + m z²) − M' h'².
    let j = p.j + p.m * p.h * p.h + mass * height * height - m * h * h;
    Robot { m, j, h, ..*p }
}

/// A bag of `mass` [kg] at `height` z [m] above the roll axis and `lateral` d [m] to the side:
/// what its offset adds to the centred bag's share of the roll equation and of the ZMP. Every
/// term is 0 when d = 0 (the centred bag, bit for bit).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct BagOffset {
    pub mass: f64,
    pub height: f64,
    pub lateral: f64,
}

impl BagOffset {
    /// The bag's lateral and vertical place about the roll axis at roll θ: y = z sin θ + d
    /// cos θ, and its lever for a lateral force, ∂y/∂θ = z cos θ − d sin θ.
    fn place(&self, s: f64, c: f64) -> (f64, f64) {
        let (z, d) = (self.height, self.lateral);
        (z * s + d * c, z * c - d * s)
    }

    /// m d²: the inertia about the roll axis the offset adds [kg·m²].
    pub fn inertia(&self) -> f64 {
        self.mass * self.lateral * self.lateral
    }

    /// The moment about the roll axis the offset adds to the right-hand side of (27) [N·m]:
    /// the point mass's m g y + m (v ω + ω² y) ∂y/∂θ at (z, d) less the same at (z, 0).
    pub fn torque(&self, g: f64, v: f64, omega: f64, theta: f64) -> f64 {
        if self.lateral == 0.0 || self.mass == 0.0 {
            return 0.0;
        }
        let (s, c) = theta.sin_cos();
        let z = self.height;
        let (y, lever) = self.place(s, c);
        let (y0, lever0) = (z * s, z * c);
        self.mass
            * (g * (y - y0) + (v * omega + omega * omega * y) * lever
                - (v * omega + omega * omega * y0) * lever0)
    }

    /// The ZMP q_y (3) [m] with the offset, from `q_y_centred`, (3) of `p`, the upper body
    /// carrying the centred bag ([`with_payload`]): (3) is q_y = −N / F, N the moment about
    /// the ground line of the bodies' lateral inertial forces and weights (less J θ̈), F their
    /// vertical force; the point mass's share of N and F at (z, d) replaces its share at
    /// (z, 0), with the θ̇² terms left out as (3) leaves them; the roll axis r above the
    /// ground line, as (3)'s h cos θ + r has it. `q_y_centred` itself when d = 0.
    pub fn q_y(
        &self,
        p: &Robot,
        q_y_centred: f64,
        v: f64,
        omega: f64,
        theta: f64,
        theta_ddot: f64,
    ) -> f64 {
        if self.lateral == 0.0 || self.mass == 0.0 {
            return q_y_centred;
        }
        let (s, c) = theta.sin_cos();
        let z = self.height;
        // The point mass's (N, F) at lateral place y with lever ∂y/∂θ, which is also its height
        // above the roll axis: lateral acceleration v ω + ω² y − θ̈ ∂y/∂θ at r + ∂y/∂θ above
        // the ground line, vertical force m (g + Z̈) = m (g − θ̈ y).
        let share = |y: f64, lever: f64| {
            let a_y = v * omega + omega * omega * y - theta_ddot * lever;
            let f = p.g - theta_ddot * y;
            (self.mass * (a_y * (p.r + lever) + f * y), self.mass * f)
        };
        let (y, lever) = self.place(s, c);
        let (n_d, f_d) = share(y, lever);
        let (n_0, f_0) = share(z * s, z * c);
        // The centred body's N and F by (3): F = M'(g − h' θ̈ sin θ), N = −q_y F.
        let f_body = p.m * (p.g - p.h * theta_ddot * s);
        let n_body = -q_y_centred * f_body;
        -(n_body - n_0 + n_d) / (f_body - f_0 + f_d)
    }
}

/// A bag's lateral moment μ = m d [kg·m] (d to the side, +y at θ = 0) at the basket's height z
/// [m]: [`BagOffset`]'s moment to first order in d, μ·ρ with
///
/// ```text
/// ρ = g cos θ − v ω sin θ + ω² z cos 2θ   [m/s²]
/// ```
///
/// ([`BagOffset::torque`] is exactly μ ρ − m d² ω² sin θ cos θ). Linear in μ: the identifier's
/// second parameter. 0 when μ = 0.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct LateralMoment {
    /// μ = m d [kg·m].
    pub mu: f64,
    /// z [m], the basket's height above the roll axis.
    pub height: f64,
}

impl LateralMoment {
    /// ρ [m/s²], the regressor of μ in the roll moment.
    pub fn regressor(g: f64, height: f64, v: f64, omega: f64, theta: f64) -> f64 {
        let (s, c) = theta.sin_cos();
        g * c - v * omega * s + omega * omega * height * (c * c - s * s)
    }

    /// The moment μ ρ it adds to the right-hand side of (27) [N·m]: the posture drive gives
    /// −μ ρ more than (27) asks for.
    pub fn torque(&self, g: f64, v: f64, omega: f64, theta: f64) -> f64 {
        if self.mu == 0.0 {
            return 0.0;
        }
        self.mu * Self::regressor(g, self.height, v, omega, theta)
    }

    /// What it adds to (28)'s τ and to (14)'s q_y at θ = 0 with ω² = `omega_sq` held (the
    /// MPC's linearisation, Appendix A): a constant over the horizon, −μ (g + ω² z) [N·m] and
    /// −μ (g + ω² (r + z)) / (M' g) [m] for the upper body `p` carrying the bag
    /// ([`with_payload`]), from [`BagOffset::q_y`]'s shares at θ = θ̈ = 0.
    pub fn linear_shares(&self, p: &Robot, omega_sq: f64) -> (f64, f64) {
        if self.mu == 0.0 {
            return (0.0, 0.0);
        }
        let tau = -self.mu * (p.g + omega_sq * self.height);
        let q_y = -self.mu * (p.g + omega_sq * (p.r + self.height)) / (p.m * p.g);
        (tau, q_y)
    }
}

/// The three parameters the roll equation (27) is linear in.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RollParameters {
    /// J + M h², the inertia about the roll axis [kg·m²].
    pub i_axis: f64,
    /// M h, the moment of gravity and the lateral acceleration [kg·m].
    pub m_h: f64,
    /// M h², the moment of the yaw centrifugal acceleration ω² h sin θ [kg·m²].
    pub m_h2: f64,
}

impl RollParameters {
    /// Of a rigid upper body, as (27) writes them.
    pub fn of(p: &Robot) -> Self {
        Self {
            i_axis: p.j + p.m * p.h * p.h,
            m_h: p.m * p.h,
            m_h2: p.m * p.h * p.h,
        }
    }

    /// With a point mass `mass` [kg] at `height` [m] above the roll axis added: + m·[z², z, z²].
    pub fn with_bag(self, mass: f64, height: f64) -> Self {
        Self {
            i_axis: self.i_axis + mass * height * height,
            m_h: self.m_h + mass * height,
            m_h2: self.m_h2 + mass * height * height,
        }
    }

    /// The regressor of (27) at one instant, φ = [θ̈, −(g sin θ + v ω cos θ), −ω² sin θ cos θ],
    /// so that p·φ = τ − (roll friction) [N·m].
    pub fn regressor(g: f64, v: f64, omega: f64, theta: f64, theta_ddot: f64) -> [f64; 3] {
        let (s, c) = theta.sin_cos();
        [theta_ddot, -(g * s + v * omega * c), -omega * omega * s * c]
    }

    /// p·φ.
    pub fn dot(&self, phi: &[f64; 3]) -> f64 {
        self.i_axis * phi[0] + self.m_h * phi[1] + self.m_h2 * phi[2]
    }

    /// θ̈ by (27) under the posture torque `tau` and the roll friction torque `friction`
    /// (both [N·m]).
    pub fn theta_ddot(
        &self,
        g: f64,
        v: f64,
        omega: f64,
        theta: f64,
        tau: f64,
        friction: f64,
    ) -> f64 {
        let (s, c) = theta.sin_cos();
        (tau - friction + self.m_h * (g * s + v * omega * c) + self.m_h2 * omega * omega * s * c)
            / self.i_axis
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn table1() -> Robot {
        Robot::TABLE_1
    }

    #[test]
    fn no_bag_is_the_robot_bit_for_bit() {
        assert_eq!(with_payload(&table1(), 0.0, 0.46), table1());
    }

    /// 10 kg at 0.46 m, by hand: M' = 27.76; M'h' = 5.5056 + 4.6 = 10.1056, h' = 0.364 035 73;
    /// J + M h² + m z² = 1.12 + 1.706 736 + 2.116 = 4.942 736; J' = that − 10.1056² / 27.76 = 1.263 948.
    #[test]
    fn ten_kilograms_by_hand() {
        let r = with_payload(&table1(), 10.0, 0.46);
        assert!((r.m - 27.76).abs() < 1e-12);
        assert!((r.h - 10.1056 / 27.76).abs() < 1e-12, "{}", r.h);
        let j = 4.942_736 - 10.1056 * 10.1056 / 27.76;
        assert!((r.j - j).abs() < 1e-12, "{}", r.j);
        assert!((r.j - 1.263_948).abs() < 1e-6, "{}", r.j);
        let (a, b) = (
            RollParameters::of(&r),
            RollParameters::of(&table1()).with_bag(10.0, 0.46),
        );
        // Exact in the inertia about the axis and the first moment ...
        assert!((a.i_axis - b.i_axis).abs() < 1e-12);
        assert!((a.m_h - b.m_h).abs() < 1e-12);
        // ... short by M m (z − h)² / (M + m) in the centrifugal one.
        let short = 17.76 * 10.0 * 0.15 * 0.15 / 27.76;
        assert!(
            (b.m_h2 - a.m_h2 - short).abs() < 1e-12,
            "{}",
            b.m_h2 - a.m_h2
        );
    }

    #[test]
    fn the_regressor_reproduces_27() {
        let p = RollParameters::of(&table1()).with_bag(7.0, 0.5);
        let (g, v, w, th, tau, fr) = (9.81, 1.667, 1.2, -0.17, 3.4, 0.05);
        let dd = p.theta_ddot(g, v, w, th, tau, fr);
        let phi = RollParameters::regressor(g, v, w, th, dd);
        assert!((p.dot(&phi) - (tau - fr)).abs() < 1e-12);
        // And (27) of porter_model::tau_nonlinear for the rigid body.
        let r = table1();
        let pr = RollParameters::of(&r);
        let dd = pr.theta_ddot(g, v, w, th, tau, 0.0);
        assert!((crate::tau_nonlinear(&r, v, w, th, dd) - tau).abs() < 1e-12);
    }

    /// μ ρ is the offset's moment less its second-order m d² ω² sin θ cos θ, at any state;
    /// the linear shares are the exact τ of (28) and q_y of [`BagOffset::q_y`] at θ = θ̈ = 0:
    /// 10 kg 5 cm off at z = 0.46 m standing, −μ g = −4.905 N·m and −μ g / (M' g) =
    /// −0.5 / 27.76 = −18.01 mm; at ω² = 3, −μ (g + 3 z) = −5.595 N·m.
    #[test]
    fn the_lateral_moment_is_the_offset_to_first_order() {
        let (m, z, d) = (10.0, 0.46, 0.05);
        let off = BagOffset {
            mass: m,
            height: z,
            lateral: d,
        };
        let lm = LateralMoment {
            mu: m * d,
            height: z,
        };
        for (v, w, th) in [(0.0, 0.0, 0.0), (1.667, 1.2, -0.17), (-0.4, 1.9, 0.3)] {
            let (s, c) = f64::sin_cos(th);
            let exact = off.torque(9.81, v, w, th);
            let first = lm.torque(9.81, v, w, th);
            assert!(
                (exact - (first - m * d * d * w * w * s * c)).abs() < 1e-12,
                "{exact} {first}"
            );
        }
        let body = with_payload(&table1(), m, z);
        let (tau0, q0) = lm.linear_shares(&body, 0.0);
        assert!((tau0 + 4.905).abs() < 1e-12, "{tau0}");
        assert!((q0 + 0.5 / 27.76).abs() < 1e-12, "{q0}");
        let (tau3, _) = lm.linear_shares(&body, 3.0);
        assert!((tau3 + 0.5 * (9.81 + 3.0 * 0.46)).abs() < 1e-12, "{tau3}");
        // The ZMP share against the plant's q_y at θ = θ̈ = 0, any v and ω.
        for (v, w) in [(0.0, 0.0), (1.667, 1.766), (-0.5, -1.0)] {
            let q_c = 0.0123;
            let q = off.q_y(&body, q_c, v, w, 0.0, 0.0);
            let (_, share) = lm.linear_shares(&body, w * w);
            assert!((q - (q_c + share)).abs() < 1e-12, "{q} {}", q_c + share);
        }
        assert_eq!(
            LateralMoment::default().linear_shares(&body, 3.0),
            (0.0, 0.0)
        );
    }
}
