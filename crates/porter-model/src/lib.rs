//! The paper's model of the personal robot on its roll axis.
//!
//! Equation numbers refer to Hirose et al., "Personal Robot Assisting Transportation to Support
//! Active Human Life — Reference Generation based on Model Predictive Control for Robust Quick
//! Turning". Symbols are the paper's: θ roll angle [rad] (positive as in Fig. 5, where the
//! centre of gravity is at p_y = −h·sin θ), ω turning rate [rad/s], v travel speed [m/s],
//! q_y ZMP [m], τ posture-actuator torque [N·m]. Pure functions, no clock, no I/O.

pub mod payload;
pub mod plant;

pub use payload::{BagOffset, LateralMoment, RollParameters, with_payload};

use nalgebra::{Matrix3, Matrix4, SMatrix, Vector3};
pub use porter_config::{Robot, RollLoop};

/// 5×5 state matrix of the augmented model (11).
pub type Matrix5 = SMatrix<f64, 5, 5>;
/// 5×2 input matrix of the augmented model (11).
pub type Matrix5x2 = SMatrix<f64, 5, 2>;
/// 4×5 output matrix of (13).
pub type Matrix4x5 = SMatrix<f64, 4, 5>;

/// Number of states of X[k] in (11): [θ̈, θ̇, θ, θ̈[k−1], ω_ref[k−1]].
pub const NX: usize = 5;
/// Number of inputs u[k] = [θ_ref, ω_ref].
pub const NU: usize = 2;
/// Number of outputs z[k] = [q_y, τ, ω, j_x] of (13).
pub const NZ: usize = 4;

/// Indices into X[k] (11).
pub mod state {
    pub const THETA_DDOT: usize = 0;
    pub const THETA_DOT: usize = 1;
    pub const THETA: usize = 2;
    pub const THETA_DDOT_PREV: usize = 3;
    pub const OMEGA_REF_PREV: usize = 4;
}

/// Indices into u[k].
pub mod input {
    pub const THETA_REF: usize = 0;
    pub const OMEGA_REF: usize = 1;
}

/// Indices into z[k] (13).
pub mod output {
    pub const Q_Y: usize = 0;
    pub const TAU: usize = 1;
    pub const OMEGA: usize = 2;
    pub const J_X: usize = 3;
}

/// ZMP q_y [m] without approximation, (3) (from (1) and (2)).
pub fn q_y_nonlinear(p: &Robot, v: f64, omega: f64, theta: f64, theta_ddot: f64) -> f64 {
    let (s, c) = theta.sin_cos();
    let f_z_per_m = p.g - p.h * theta_ddot * s;
    -(v * omega + p.h * omega * omega * s - p.h * theta_ddot * c) * (p.h * c + p.r) / f_z_per_m
        - p.h * s
        + p.j * theta_ddot / (p.m * f_z_per_m)
}

/// Linearised ZMP q_y [m], (4) for θ ≪ 1; with `omega_sq` = ω_ref² and v = v_ref this is (26).
///
/// `omega_sq` is separate from `omega` because (26) freezes ω² at ω_ref² over the horizon while
/// the linear term keeps ω.
pub fn q_y_linear(
    p: &Robot,
    v: f64,
    omega: f64,
    omega_sq: f64,
    theta: f64,
    theta_ddot: f64,
) -> f64 {
    let k = OutputCoefficients::new(p, v, omega_sq);
    k.c3 * omega + k.c1 * theta_ddot + k.c2 * theta
}

/// Posture-actuator torque τ [N·m] from the roll equation of motion (27), solved for τ.
pub fn tau_nonlinear(p: &Robot, v: f64, omega: f64, theta: f64, theta_ddot: f64) -> f64 {
    let (s, c) = theta.sin_cos();
    (p.j + p.m * p.h * p.h) * theta_ddot
        - p.h * p.m * p.g * s
        - p.h * p.m * (v * omega + omega * omega * p.h * s) * c
}

/// Linearised torque τ [N·m], (28) (sin θ = θ, cos θ = 1, ω² = `omega_sq`, v = `v`).
pub fn tau_linear(
    p: &Robot,
    v: f64,
    omega: f64,
    omega_sq: f64,
    theta: f64,
    theta_ddot: f64,
) -> f64 {
    let k = OutputCoefficients::new(p, v, omega_sq);
    k.c6 * omega + k.c4 * theta_ddot + k.c5 * theta
}

/// The conventional roll reference (5): q_y = 0 in steady turning, θ̈ ignored.
pub fn theta_ref_conventional(p: &Robot, v_ref: f64, omega_ref: f64) -> f64 {
    -v_ref * omega_ref / (p.h / (p.h + p.r) * p.g + p.h * omega_ref * omega_ref)
}

/// The coefficients c_1 … c_6 of (14), for given v_ref and ω_ref².
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OutputCoefficients {
    pub c1: f64,
    pub c2: f64,
    pub c3: f64,
    pub c4: f64,
    pub c5: f64,
    pub c6: f64,
}

impl OutputCoefficients {
    /// (14). `omega_ref_sq` is ω_ref² [rad²/s²].
    pub fn new(p: &Robot, v_ref: f64, omega_ref_sq: f64) -> Self {
        let (h, r, g, m, j) = (p.h, p.r, p.g, p.m, p.j);
        OutputCoefficients {
            c1: (h * (h + r) + j / m) / g,
            c2: -h - (h + r) * h * omega_ref_sq / g,
            c3: -(h + r) * v_ref / g,
            c4: j + m * h * h,
            c5: -h * m * g - h * h * m * omega_ref_sq,
            c6: -h * m * v_ref,
        }
    }

    /// The output matrix C of (13)/(15), z = C·X with X as in (11).
    pub fn c_matrix(&self) -> Matrix4x5 {
        #[rustfmt::skip]
        let c = Matrix4x5::new(
            self.c1, 0.0, self.c2, 0.0, self.c3,
            self.c4, 0.0, self.c5, 0.0, self.c6,
            0.0,     0.0, 0.0,     0.0, 1.0,
            1.0,     0.0, 0.0,    -1.0, 0.0,
        );
        c
    }
}

/// The continuous closed roll loop (6) in the state-space form (7), state x_r = [θ̈, θ̇, θ].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RollLoopModel {
    /// The matrix of (7).
    pub a_c: Matrix3<f64>,
    /// The input vector of (7).
    pub b_c: Vector3<f64>,
}

impl RollLoopModel {
    /// (7): a_r1 = −2ζω − ω, a_r2 = −ω² − 2ζω², a_r3 = −ω³, b_r = ω³.
    pub fn new(l: &RollLoop) -> Self {
        let (w, z) = (l.omega_r, l.zeta_r);
        #[rustfmt::skip]
        let a_c = Matrix3::new(
            -2.0 * z * w - w, -w * w - 2.0 * z * w * w, -w * w * w,
            1.0, 0.0, 0.0,
            0.0, 1.0, 0.0,
        );
        RollLoopModel {
            a_c,
            b_c: Vector3::new(w * w * w, 0.0, 0.0),
        }
    }

    /// Exact zero-order-hold discretisation (8) over `dt` seconds:
    /// A_r = e^{A_c dt}, B_r = ∫₀^dt e^{A_c s} ds · b_c, from one 4×4 matrix exponential.
    pub fn discretize(&self, dt: f64) -> DiscreteRollLoop {
        let mut m = Matrix4::<f64>::zeros();
        m.fixed_view_mut::<3, 3>(0, 0).copy_from(&(self.a_c * dt));
        m.fixed_view_mut::<3, 1>(0, 3).copy_from(&(self.b_c * dt));
        let e = m.exp();
        DiscreteRollLoop {
            a_r: e.fixed_view::<3, 3>(0, 0).into_owned(),
            b_r: e.fixed_view::<3, 1>(0, 3).into_owned(),
            dt,
        }
    }
}

/// (8): x_r[k+1] = A_r x_r[k] + B_r θ_ref[k].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DiscreteRollLoop {
    pub a_r: Matrix3<f64>,
    pub b_r: Vector3<f64>,
    /// The step [s] it was discretised for.
    pub dt: f64,
}

impl DiscreteRollLoop {
    /// One step of (8) with θ_ref held over it.
    pub fn step(&self, x_r: &Vector3<f64>, theta_ref: f64) -> Vector3<f64> {
        self.a_r * x_r + self.b_r * theta_ref
    }
}

/// The augmented model (11)/(12): X[k+1] = A X[k] + B u[k].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AugmentedModel {
    pub a: Matrix5,
    pub b: Matrix5x2,
    pub roll: DiscreteRollLoop,
}

impl AugmentedModel {
    /// Builds (11) from the roll loop discretised at T_s.
    pub fn new(roll: DiscreteRollLoop) -> Self {
        let mut a = Matrix5::zeros();
        a.fixed_view_mut::<3, 3>(0, 0).copy_from(&roll.a_r);
        // A_r1 = [1 0 0]: θ̈[k] becomes θ̈[k−1] of the next step (for j_x, (29)).
        a[(state::THETA_DDOT_PREV, state::THETA_DDOT)] = 1.0;
        let mut b = Matrix5x2::zeros();
        b.fixed_view_mut::<3, 1>(0, input::THETA_REF)
            .copy_from(&roll.b_r);
        // (10): ω[k+1] = ω_ref[k], carried as the last state.
        b[(state::OMEGA_REF_PREV, input::OMEGA_REF)] = 1.0;
        AugmentedModel { a, b, roll }
    }

    /// From the configuration: (7) at ω_r, ζ_r, discretised at `ts`.
    pub fn from_config(l: &RollLoop, ts: f64) -> Self {
        Self::new(RollLoopModel::new(l).discretize(ts))
    }
}
