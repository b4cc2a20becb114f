//! Each equation against values worked out by hand (Table I numbers, a calculator), the
//! linearisations against the nonlinear forms for small θ, and the ZOH against a fine
//! numerical integration of (7).

use nalgebra::Vector3;
use porter_model::*;

const P: Robot = Robot::TABLE_1;
const LOOP: RollLoop = RollLoop {
    omega_r: 4.0 * std::f64::consts::PI,
    zeta_r: 0.95,
};
// A turning, leaning, accelerating operating point.
const V: f64 = 1.667;
const W: f64 = 1.766;
const TH: f64 = -0.2;
const THDD: f64 = 0.5;

fn close(a: f64, b: f64, tol: f64) -> bool {
    (a - b).abs() <= tol
}

#[test]
fn coefficients_14_by_hand() {
    let k = OutputCoefficients::new(&P, V, W * W);
    // c1 = (0.31·0.41 + 1.12/17.76)/9.81 = (0.1271 + 0.0630631)/9.81
    assert!(close(k.c1, 0.019_384_614, 1e-9), "{}", k.c1);
    // c2 = −0.31 − 0.41·0.31·1.766²/9.81
    assert!(close(k.c2, -0.350_407_124, 1e-9), "{}", k.c2);
    // c3 = −0.41·1.667/9.81
    assert!(close(k.c3, -0.069_670_744, 1e-9), "{}", k.c3);
    // c4 = 1.12 + 17.76·0.31², c5 = −0.31·17.76·9.81 − 0.31²·17.76·1.766², c6 = −0.31·17.76·1.667
    assert!(close(k.c4, 2.826_736, 1e-9));
    assert!(close(k.c5, -59.332_829_140, 1e-8), "{}", k.c5);
    assert!(close(k.c6, -9.177_835_2, 1e-9));
    let c = k.c_matrix();
    assert_eq!(c[(output::OMEGA, state::OMEGA_REF_PREV)], 1.0);
    assert_eq!(c[(output::J_X, state::THETA_DDOT)], 1.0);
    assert_eq!(c[(output::J_X, state::THETA_DDOT_PREV)], -1.0);
    assert_eq!(c[(output::Q_Y, state::THETA_DOT)], 0.0);
}

#[test]
fn zmp_and_torque_by_hand() {
    // (3) at θ = −0.2 rad, θ̈ = 0.5 rad/s², v = 1.667 m/s, ω = 1.766 rad/s
    assert!(close(
        q_y_nonlinear(&P, V, W, TH, THDD),
        -0.041_897_657,
        1e-9
    ));
    // (4)/(26) at the same point
    assert!(close(
        q_y_linear(&P, V, W, W * W, TH, THDD),
        -0.043_264_802,
        1e-9
    ));
    // (27) solved for τ, and (28)
    assert!(close(
        tau_nonlinear(&P, V, W, TH, THDD),
        -2.705_072_968,
        1e-8
    ));
    assert!(close(
        tau_linear(&P, V, W, W * W, TH, THDD),
        -2.928_123_135,
        1e-8
    ));
    // (5): −1.667·1.766/(0.31/0.41·9.81 + 0.31·1.766²), outside the ±0.24 rad bound
    assert!(close(
        theta_ref_conventional(&P, V, W),
        -0.351_130_230,
        1e-9
    ));
    // Upright, still: everything is zero.
    assert_eq!(q_y_nonlinear(&P, 0.0, 0.0, 0.0, 0.0), 0.0);
    assert_eq!(tau_nonlinear(&P, 0.0, 0.0, 0.0, 0.0), 0.0);
}

#[test]
fn conventional_reference_zeroes_the_steady_zmp() {
    // (5) is (4) solved for θ with q_y = 0, θ̈ = 0.
    for w in [-1.766, -0.5, 0.3, 0.5886, 1.766, 2.5] {
        let th = theta_ref_conventional(&P, V, w);
        assert!(
            q_y_linear(&P, V, w, w * w, th, 0.0).abs() < 1e-15,
            "ω = {w}"
        );
    }
}

#[test]
fn linearisations_agree_for_small_theta() {
    // The error of (4)/(28) against (3)/(27) is second order in (θ, θ̈·θ): halving θ quarters it.
    let err = |th: f64| {
        let thdd = 2.0 * th;
        (
            (q_y_linear(&P, V, W, W * W, th, thdd) - q_y_nonlinear(&P, V, W, th, thdd)).abs(),
            (tau_linear(&P, V, W, W * W, th, thdd) - tau_nonlinear(&P, V, W, th, thdd)).abs(),
        )
    };
    let (q1, t1) = err(0.02);
    let (q2, t2) = err(0.01);
    assert!(q1 < 2e-4 && t1 < 0.03, "q {q1} t {t1}");
    assert!((q1 / q2 - 4.0).abs() < 0.3, "ratio {}", q1 / q2);
    assert!((t1 / t2 - 4.0).abs() < 0.3, "ratio {}", t1 / t2);
    // With θ = θ̈ = 0 they agree to rounding (only the vω term is left).
    assert!(close(
        q_y_linear(&P, V, W, W * W, 0.0, 0.0),
        q_y_nonlinear(&P, V, W, 0.0, 0.0),
        1e-15
    ));
}

#[test]
fn roll_loop_7_coefficients() {
    let m = RollLoopModel::new(&LOOP);
    let w = LOOP.omega_r;
    assert!(close(m.a_c[(0, 0)], -(2.0 * 0.95 + 1.0) * w, 1e-12));
    assert!(close(m.a_c[(0, 1)], -(1.0 + 2.0 * 0.95) * w * w, 1e-9));
    assert!(close(m.a_c[(0, 2)], -w * w * w, 1e-9));
    assert_eq!(m.b_c[0], w * w * w);
    // The characteristic polynomial of (7) is (s² + 2ζωs + ω²)(s + ω): −ω is an eigenvalue.
    let ev = m.a_c.complex_eigenvalues();
    assert!(
        ev.iter()
            .any(|e| (e.re + w).abs() < 1e-9 && e.im.abs() < 1e-9),
        "{ev}"
    );
}

/// Classic RK4 of (7) with θ_ref held, `n` substeps over `dt`.
fn rk4(m: &RollLoopModel, x0: Vector3<f64>, theta_ref: f64, dt: f64, n: usize) -> Vector3<f64> {
    let f = |x: &Vector3<f64>| m.a_c * x + m.b_c * theta_ref;
    let h = dt / n as f64;
    let mut x = x0;
    for _ in 0..n {
        let k1 = f(&x);
        let k2 = f(&(x + k1 * (h / 2.0)));
        let k3 = f(&(x + k2 * (h / 2.0)));
        let k4 = f(&(x + k3 * h));
        x += (k1 + k2 * 2.0 + k3 * 2.0 + k4) * (h / 6.0);
    }
    x
}

#[test]
fn zoh_matches_fine_integration() {
    let m = RollLoopModel::new(&LOOP);
    let d = m.discretize(0.08);
    let x0 = Vector3::new(0.7, -0.3, 0.05);
    let zoh = d.step(&x0, -0.24);
    let fine = rk4(&m, x0, -0.24, 0.08, 8000);
    assert!((zoh - fine).amax() < 1e-10, "zoh {zoh} fine {fine}");
    // Unit DC gain of (6): θ settles at θ_ref with θ̇ = θ̈ = 0.
    let mut x = Vector3::zeros();
    for _ in 0..200 {
        x = d.step(&x, 0.1);
    }
    assert!((x - Vector3::new(0.0, 0.0, 0.1)).amax() < 1e-12, "{x}");
    // 80 steps of 1 ms are one step of 80 ms (the simulator relies on it).
    let d1 = m.discretize(0.001);
    let mut y = x0;
    for _ in 0..80 {
        y = d1.step(&y, -0.24);
    }
    assert!((y - zoh).amax() < 1e-11);
}

#[test]
fn augmented_model_11() {
    let aug = AugmentedModel::from_config(&LOOP, 0.08);
    let x = nalgebra::SVector::<f64, 5>::new(0.7, -0.3, 0.05, 0.2, 0.9);
    let u = nalgebra::Vector2::new(-0.1, 1.2);
    let next = aug.a * x + aug.b * u;
    let xr = aug.roll.step(&Vector3::new(0.7, -0.3, 0.05), -0.1);
    assert!((next.fixed_rows::<3>(0) - xr).amax() < 1e-15);
    assert_eq!(next[state::THETA_DDOT_PREV], 0.7); // θ̈[k] carried to θ̈[k−1]
    assert_eq!(next[state::OMEGA_REF_PREV], 1.2); // (10)
}
