//! The simulated robot behind the emulated drives: the whole nonlinear robot, driven only by
//! the three commanded torques. Time is an input: [`RobotPlant::step`] advances by the given
//! dt (RK4). Sign conventions: x forward, y left, z up; ω > 0 turns left; pitch ψ > 0 leans
//! forward; φ are the ABSOLUTE wheel angles (positive rolling forward).
//!
//! # The model
//!
//! **Bodies.** Two wheels (mass m_w = `plant.wheel_mass`, inertia J_w = `plant.wheel_inertia`
//! about the axle) roll without slipping, so v = r (φ̇_L + φ̇_R)/2 and ω = r (φ̇_R − φ̇_L)/d
//! (d = `plant.track_width`). Everything above the axle pitches as one rigid body (the base and
//! the upper body are lumped for pitch and yaw; the roll θ of the upper body is left out of
//! that lumping):
//!
//! - m_p = m_b + M (base + upper body);
//! - CoG height l = (m_b l_b + M (a + h)) / m_p above the axle, where l_b =
//!   `plant.base_com_height`, a = `plant.roll_axis_height` and the upper body's CoG sits h
//!   above the roll axis (θ = 0);
//! - pitch inertia about the axle I_a = I_b + m_b l_b² + J + M (a + h)², about the lumped CoG
//!   I_p = I_a − m_p l² (I_b = `plant.base_pitch_inertia`; the upper body's pitch inertia about
//!   its CoG is taken equal to its roll inertia J of Table I, which gives no pitch value);
//! - the lumped body's roll inertia about its CoG is taken equal to I_p, its yaw inertia about
//!   the vertical through its CoG is I_z = `plant.yaw_inertia` (at ψ = 0 that vertical is the
//!   one through the axle centre, where the configuration gives it).
//!
//! **Equations** (Lagrange with the quasi-velocities v, ψ̇, ω; s = sin ψ, c = cos ψ). The drive
//! torques net of the viscous wheel friction on the wheel-vs-base rate (the stators sit on the
//! base) are τ'_i = τ_i − b_w (φ̇_i − ψ̇); each acts on its wheel and, as reaction, −τ'_i on the
//! base's pitch. Σ = τ'_L + τ'_R, Δ = τ'_R − τ'_L.
//!
//! ```text
//! m_x v̇ + m_p l c ψ̈ − m_p l s (ψ̇² + ω²)                       = Σ / r
//! m_p l c v̇ + I_a ψ̈ − m_p g l s − (I_a − I_z) ω² s c            = −Σ
//! I_ω(ψ) ω̇ + 2 (I_a − I_z) s c ψ̇ ω + m_p l s v ω                = (d / 2r) Δ
//! ```
//!
//! with m_x = m_p + 2 m_w + 2 J_w / r² and I_ω(ψ) = I_z c² + I_a s² + I_wheels, I_wheels =
//! m_w d²/2 (the wheels' mass at ±d/2) + J_w d²/(2 r²) (their spin, through no-slip) + J_w (two
//! wheels' diametral inertia, J_w/2 each as a thin disc). Free WIP (τ = 0, b_w = 0), linearised
//! at rest: ψ̈ = λ² ψ with λ² = m_p g l / (I_a − (m_p l)² / m_x) (see [`Lumped::unstable_pole`]).
//!
//! **Roll** by (27) exactly, with v, ω from the wheels:
//! (J + M h²) θ̈ = τ + h M g sin θ + h M (v ω + ω² h sin θ) cos θ − b_θ θ̇, inelastic end stops at
//! ±`plant.roll_limit`. The roll does not act back on pitch and yaw (neglected: the upper
//! body's lateral shift −h sin θ changes neither the lumped CoG height nor the yaw inertia in
//! this model, and the posture torque's reaction is taken by the ground through both wheels).
//!
//! **Tip-over** (latched, [`RobotPlant::tipped`]): |ψ| > `plant.pitch_limit` (the bumper
//! touches the ground) or |q_y| > `plant.support_half_width` with q_y by (3). After a tip-over
//! the plant is FROZEN: lying on its bumper (ψ clamped to ±pitch_limit for a pitch tip-over;
//! where it was for a sideways one, which this model cannot follow further), every rate and
//! acceleration zero, torques ignored. [`RobotPlant::set_cruise`] starts a new run.

use porter_config::{Plant, Robot};

use crate::q_y_nonlinear;

/// The three torques the drives apply [N·m].
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct PlantTorques {
    pub wheel_left: f64,
    pub wheel_right: f64,
    pub posture: f64,
}

/// The plant's state. Wheel angles are absolute (relative to the vertical), positive rolling
/// forward [rad, rad/s]; roll θ [rad], θ̇ [rad/s]; pitch ψ [rad], ψ̇ [rad/s]; heading yaw [rad];
/// distance travelled along the path (∫ v dt) [m].
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct PlantState {
    pub phi_left: f64,
    pub phi_right: f64,
    pub phi_dot_left: f64,
    pub phi_dot_right: f64,
    pub theta: f64,
    pub theta_dot: f64,
    pub pitch: f64,
    pub pitch_rate: f64,
    pub yaw: f64,
    pub distance: f64,
}

/// What an IMU on the upper body, at the roll axis, measures (its frame: world→IMU =
/// R_x(θ)ᵀ R_y(ψ)ᵀ R_z(yaw)ᵀ; x forward, y left, z up along the body).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct ImuTruth {
    /// Angular rate [rad/s].
    pub rate: [f64; 3],
    /// Specific force [m/s²] (what an accelerometer reads; +g on z when level and still).
    pub accel: [f64; 3],
}

/// Why the robot tipped over.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TipCause {
    /// |pitch| beyond `plant.pitch_limit`, forward or backward.
    Pitch,
    /// |q_y| (3) beyond `plant.support_half_width`.
    Sideways,
}

/// A latched tip-over.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TipOver {
    /// [`RobotPlant::steps`] when it was detected (the step that crossed the limit).
    pub at_step: u64,
    pub cause: TipCause,
}

/// The lumped parameters of the pitching body and the wheels (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Lumped {
    /// m_p: base + upper body [kg].
    pub m_p: f64,
    /// l: their CoG above the axle [m].
    pub l: f64,
    /// I_p: their pitch inertia about that CoG [kg·m²].
    pub i_p: f64,
    /// I_a = I_p + m_p l²: about the axle [kg·m²].
    pub i_a: f64,
    /// m_x = m_p + 2 m_w + 2 J_w / r²: the mass the travel sees [kg].
    pub m_x: f64,
    /// I_z: the pitching body's yaw inertia (`plant.yaw_inertia`) [kg·m²].
    pub i_z: f64,
    /// The wheels' share of the yaw inertia: m_w d²/2 + J_w d²/(2 r²) + J_w [kg·m²].
    pub i_wheels: f64,
}

impl Lumped {
    pub fn new(robot: &Robot, p: &Plant) -> Self {
        let m_p = p.base_mass + robot.m;
        let z_upper = p.roll_axis_height + robot.h;
        let l = (p.base_mass * p.base_com_height + robot.m * z_upper) / m_p;
        let i_a = p.base_pitch_inertia
            + p.base_mass * p.base_com_height * p.base_com_height
            + robot.j
            + robot.m * z_upper * z_upper;
        let (r, d, jw) = (robot.r, p.track_width, p.wheel_inertia);
        Lumped {
            m_p,
            l,
            i_p: i_a - m_p * l * l,
            i_a,
            m_x: m_p + 2.0 * p.wheel_mass + 2.0 * jw / (r * r),
            i_z: p.yaw_inertia,
            i_wheels: p.wheel_mass * d * d / 2.0 + jw * d * d / (2.0 * r * r) + jw,
        }
    }

    /// λ [1/s] of the free WIP linearised at rest (τ = 0, no friction): ψ ∝ e^{λt},
    /// λ = sqrt(m_p g l / (I_a − (m_p l)² / m_x)).
    pub fn unstable_pole(&self, g: f64) -> f64 {
        let ml = self.m_p * self.l;
        (ml * g / (self.i_a - ml * ml / self.m_x)).sqrt()
    }

    /// The pitch linearised at rest under the common wheel torque Σ, v̇ eliminated from the
    /// first two equations: ψ̈ = a ψ − b Σ with D = I_a − (m_p l)² / m_x, a = m_p g l / D (=
    /// λ², [`Lumped::unstable_pole`]) [1/s²] and b = (1 + m_p l / (m_x r)) / D [1/(kg·m²)].
    /// The balance PD Σ = k_p ψ + k_d ψ̇ closes it to s² + b k_d s + (b k_p − a).
    pub fn pitch_linear(&self, g: f64, r: f64) -> (f64, f64) {
        let ml = self.m_p * self.l;
        let d = self.i_a - ml * ml / self.m_x;
        (ml * g / d, (1.0 + ml / (self.m_x * r)) / d)
    }

    /// I_ω(ψ) = I_z cos²ψ + I_a sin²ψ + I_wheels [kg·m²].
    pub fn yaw_inertia(&self, pitch: f64) -> f64 {
        let (s, c) = pitch.sin_cos();
        self.i_z * c * c + self.i_a * s * s + self.i_wheels
    }
}

/// Accelerations at one state under one set of torques.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
struct Accel {
    v_dot: f64,
    omega_dot: f64,
    pitch_ddot: f64,
    theta_ddot: f64,
}

#[derive(Debug, Clone)]
pub struct RobotPlant {
    /// The upper body with what it carries ([`crate::with_payload`]): what the ZMP (3) and the
    /// pitch and yaw dynamics take. Set by [`RobotPlant::new`] and [`RobotPlant::set_payload`].
    pub robot: Robot,
    /// The empty upper body ([robot], Table I).
    pub body: Robot,
    /// The bag in the basket: (mass [kg], height of its CoG above the roll axis [m]).
    pub payload: (f64, f64),
    /// ... and its CoG's lateral offset from the roll plane's centre line [m] (+y at θ = 0):
    /// its roll moments and the ZMP's shift ([`RobotPlant::bag_offset`]).
    pub payload_lateral_offset: f64,
    pub params: Plant,
    pub state: PlantState,
    /// Accelerations at the end of the last step, under that step's torques [rad/s², m/s²]
    /// (zero at an end stop the roll rests against, and after a tip-over).
    pub theta_ddot: f64,
    pub pitch_ddot: f64,
    pub v_dot: f64,
    pub omega_dot: f64,
    /// Times the roll joint ran into an end stop (entries, not steps held there).
    pub end_stop_hits: u64,
    /// Calls of [`RobotPlant::step`] since new (frozen steps included).
    pub steps: u64,
    lumped: Lumped,
    roll: RollTerms,
    tipped: Option<TipOver>,
    at_end_stop: bool,
}

/// The roll equation (27)'s parameters, as its terms use them: J + M h², M h and the arm of the
/// centrifugal term, M h² / (M h) (h itself for a rigid body; with a point-mass bag, the exact
/// sum m·z² over M h + m z, [`crate::RollParameters::with_bag`]).
#[derive(Debug, Clone, Copy, PartialEq)]
struct RollTerms {
    i_axis: f64,
    m_h: f64,
    h_c: f64,
}

impl RollTerms {
    fn new(body: &Robot, payload: (f64, f64)) -> Self {
        let (mass, height) = payload;
        if mass == 0.0 {
            // As (27) is written (bit for bit the empty robot's figures).
            return Self {
                i_axis: body.j + body.m * body.h * body.h,
                m_h: body.h * body.m,
                h_c: body.h,
            };
        }
        let p = crate::RollParameters::of(body).with_bag(mass, height);
        Self {
            i_axis: p.i_axis,
            m_h: p.m_h,
            h_c: p.m_h2 / p.m_h,
        }
    }
}

/// [φ_L, φ_R, ψ, θ, x, yaw, φ̇_L, φ̇_R, ψ̇, θ̇].
type X = [f64; 10];

impl RobotPlant {
    /// The robot `robot` (the empty upper body) carrying `params.payload`.
    pub fn new(body: Robot, params: Plant) -> Self {
        let payload = (params.payload.mass, params.payload.height);
        let robot = crate::with_payload(&body, payload.0, payload.1);
        RobotPlant {
            lumped: Lumped::new(&robot, &params),
            roll: RollTerms::new(&body, payload),
            robot,
            body,
            payload,
            payload_lateral_offset: params.payload.lateral_offset,
            params,
            state: PlantState::default(),
            theta_ddot: 0.0,
            pitch_ddot: 0.0,
            v_dot: 0.0,
            omega_dot: 0.0,
            end_stop_hits: 0,
            steps: 0,
            tipped: None,
            at_end_stop: false,
        }
    }

    /// A bag of `mass` [kg] at `height` [m] above the roll axis, `lateral_offset` [m] to the
    /// side, is put in (0: taken out), the state unchanged: from the next step the dynamics,
    /// the ZMP and the tip-over use it.
    pub fn set_payload(&mut self, mass: f64, height: f64, lateral_offset: f64) {
        self.payload = (mass, height);
        self.payload_lateral_offset = lateral_offset;
        self.robot = crate::with_payload(&self.body, mass, height);
        self.lumped = Lumped::new(&self.robot, &self.params);
        self.roll = RollTerms::new(&self.body, self.payload);
    }

    /// The bag's lateral offset as the roll equation and the ZMP take it.
    pub fn bag_offset(&self) -> crate::BagOffset {
        crate::BagOffset {
            mass: self.payload.0,
            height: self.payload.1,
            lateral: self.payload_lateral_offset,
        }
    }

    /// The lumped parameters the equations use.
    pub fn lumped(&self) -> &Lumped {
        &self.lumped
    }

    /// Travel speed v [m/s] and turning rate ω [rad/s] from the (absolute) wheel rates.
    pub fn v_omega(&self, phi_dot_left: f64, phi_dot_right: f64) -> (f64, f64) {
        let r = self.robot.r;
        (
            r * (phi_dot_left + phi_dot_right) / 2.0,
            r * (phi_dot_right - phi_dot_left) / self.params.track_width,
        )
    }

    /// v and ω now.
    pub fn current_v_omega(&self) -> (f64, f64) {
        self.v_omega(self.state.phi_dot_left, self.state.phi_dot_right)
    }

    /// Lateral (centripetal) acceleration v·ω now [m/s²].
    pub fn lateral_accel(&self) -> f64 {
        let (v, w) = self.current_v_omega();
        v * w
    }

    /// The true ZMP q_y [m] by (3), from v, ω, θ and the last step's θ̈.
    pub fn q_y(&self) -> f64 {
        let (v, w) = self.current_v_omega();
        let (th, thdd) = (self.state.theta, self.theta_ddot);
        let centred = q_y_nonlinear(&self.robot, v, w, th, thdd);
        self.bag_offset().q_y(&self.robot, centred, v, w, th, thdd)
    }

    /// The latched tip-over, if the robot fell.
    pub fn tipped(&self) -> Option<TipOver> {
        self.tipped
    }

    /// What the three drives measure, `(position, velocity)` in joint units: the wheels
    /// RELATIVE to the base (φ_i − ψ, φ̇_i − ψ̇; their stators sit on the base), then the
    /// posture joint (θ, θ̇).
    pub fn encoder(&self) -> [(f64, f64); 3] {
        let s = &self.state;
        [
            (s.phi_left - s.pitch, s.phi_dot_left - s.pitch_rate),
            (s.phi_right - s.pitch, s.phi_dot_right - s.pitch_rate),
            (s.theta, s.theta_dot),
        ]
    }

    /// Steady straight travel at `v` [m/s]: both wheels at φ̇ = v / r, pitch 0, every other
    /// state, acceleration and the tip-over latch 0 (for runs that start mid-motion, like the
    /// paper's Fig. 7). It stays steady under τ_i = b_w φ̇_i (the friction), ψ = 0 being the
    /// equilibrium then.
    pub fn set_cruise(&mut self, v: f64) {
        let phi_dot = v / self.robot.r;
        self.state = PlantState {
            phi_dot_left: phi_dot,
            phi_dot_right: phi_dot,
            ..PlantState::default()
        };
        self.theta_ddot = 0.0;
        self.pitch_ddot = 0.0;
        self.v_dot = 0.0;
        self.omega_dot = 0.0;
        self.tipped = None;
        self.at_end_stop = false;
    }

    fn accel(&self, x: &X, u: &PlantTorques) -> Accel {
        let k = &self.lumped;
        let p = &self.robot;
        let (r, d) = (p.r, self.params.track_width);
        let bw = self.params.wheel_damping;
        let (phi_dot_l, phi_dot_r, psi_dot, theta_dot) = (x[6], x[7], x[8], x[9]);
        let (v, w) = self.v_omega(phi_dot_l, phi_dot_r);
        let (sp, cp) = x[2].sin_cos();
        // Drive torques net of the friction on the wheel-vs-base rate.
        let tl = u.wheel_left - bw * (phi_dot_l - psi_dot);
        let tr = u.wheel_right - bw * (phi_dot_r - psi_dot);
        let (sum, diff) = (tl + tr, tr - tl);
        let ml = k.m_p * k.l;
        let di = k.i_a - k.i_z;
        // [m_x, m_p l c; m_p l c, I_a] [v̇; ψ̈] = [f1; f2].
        let m12 = ml * cp;
        let f1 = sum / r + ml * sp * (psi_dot * psi_dot + w * w);
        let f2 = -sum + ml * p.g * sp + di * w * w * sp * cp;
        let det = k.m_x * k.i_a - m12 * m12;
        let v_dot = (k.i_a * f1 - m12 * f2) / det;
        let pitch_ddot = (k.m_x * f2 - m12 * f1) / det;
        let omega_dot = (d / (2.0 * r) * diff - 2.0 * di * sp * cp * psi_dot * w - ml * sp * v * w)
            / k.yaw_inertia(x[2]);
        let (s, c) = x[3].sin_cos();
        // (27): (J + M h²) θ̈ = τ + h M g sin θ + h M (v ω + ω² h sin θ) cos θ − b_θ θ̇.
        // The bag's share exact (RollTerms), its lateral offset's on top (BagOffset).
        let rt = &self.roll;
        let off = self.bag_offset();
        let theta_ddot = (u.posture
            + rt.m_h * p.g * s
            + rt.m_h * (v * w + w * w * rt.h_c * s) * c
            + off.torque(p.g, v, w, x[3])
            - self.params.roll_damping * theta_dot)
            / (rt.i_axis + off.inertia());
        Accel {
            v_dot,
            omega_dot,
            pitch_ddot,
            theta_ddot,
        }
    }

    /// d/dt of [φ_L, φ_R, ψ, θ, x, yaw, φ̇_L, φ̇_R, ψ̇, θ̇].
    fn deriv(&self, x: &X, u: &PlantTorques) -> X {
        let a = self.accel(x, u);
        let (r, d) = (self.robot.r, self.params.track_width);
        let (v, w) = self.v_omega(x[6], x[7]);
        // No slip: φ̈_L,R = (v̇ ∓ ω̇ d/2) / r.
        let half = d / 2.0 * a.omega_dot;
        [
            x[6],
            x[7],
            x[8],
            x[9],
            v,
            w,
            (a.v_dot - half) / r,
            (a.v_dot + half) / r,
            a.pitch_ddot,
            a.theta_ddot,
        ]
    }

    fn pack(&self) -> X {
        let s = &self.state;
        [
            s.phi_left,
            s.phi_right,
            s.pitch,
            s.theta,
            s.distance,
            s.yaw,
            s.phi_dot_left,
            s.phi_dot_right,
            s.pitch_rate,
            s.theta_dot,
        ]
    }

    /// Advances by `dt` seconds with the torques held (RK4), then applies the roll end stops
    /// and checks for a tip-over (after which the plant stays frozen).
    pub fn step(&mut self, u: &PlantTorques, dt: f64) {
        self.steps += 1;
        if self.tipped.is_some() {
            return;
        }
        let x0 = self.pack();
        let add = |a: &X, k: &X, h: f64| -> X { std::array::from_fn(|i| a[i] + h * k[i]) };
        let k1 = self.deriv(&x0, u);
        let k2 = self.deriv(&add(&x0, &k1, dt / 2.0), u);
        let k3 = self.deriv(&add(&x0, &k2, dt / 2.0), u);
        let k4 = self.deriv(&add(&x0, &k3, dt), u);
        let mut x: X =
            std::array::from_fn(|i| x0[i] + dt / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]));
        let lim = self.params.roll_limit;
        let at_stop = x[3].abs() > lim;
        if at_stop {
            // An inelastic end stop.
            x[3] = lim.copysign(x[3]);
            x[9] = 0.0;
            if !self.at_end_stop {
                self.end_stop_hits += 1;
            }
        }
        self.at_end_stop = at_stop;
        self.state = PlantState {
            phi_left: x[0],
            phi_right: x[1],
            pitch: x[2],
            theta: x[3],
            distance: x[4],
            yaw: x[5],
            phi_dot_left: x[6],
            phi_dot_right: x[7],
            pitch_rate: x[8],
            theta_dot: x[9],
        };
        let a = self.accel(&x, u);
        self.v_dot = a.v_dot;
        self.omega_dot = a.omega_dot;
        self.pitch_ddot = a.pitch_ddot;
        // Resting against a stop, the stop takes what pushes into it.
        self.theta_ddot = if at_stop && a.theta_ddot * x[3] > 0.0 {
            0.0
        } else {
            a.theta_ddot
        };
        self.check_tip_over();
    }

    fn check_tip_over(&mut self) {
        let cause = if self.state.pitch.abs() > self.params.pitch_limit {
            TipCause::Pitch
        } else if self.q_y().abs() > self.params.support_half_width {
            TipCause::Sideways
        } else {
            return;
        };
        self.tipped = Some(TipOver {
            at_step: self.steps,
            cause,
        });
        let s = &mut self.state;
        if cause == TipCause::Pitch {
            s.pitch = self.params.pitch_limit.copysign(s.pitch);
        }
        s.phi_dot_left = 0.0;
        s.phi_dot_right = 0.0;
        s.pitch_rate = 0.0;
        s.theta_dot = 0.0;
        self.theta_ddot = 0.0;
        self.pitch_ddot = 0.0;
        self.v_dot = 0.0;
        self.omega_dot = 0.0;
    }

    /// What the IMU on the upper body (at the roll axis) measures now, from the state and the
    /// last step's accelerations.
    ///
    /// Rate = R_x(θ)ᵀ [−ω sin ψ, ψ̇, ω cos ψ] + [θ̇, 0, 0]. Specific force = R_x(θ)ᵀ R_y(ψ)ᵀ
    /// (a + [0, 0, g]) with a the acceleration of the roll-axis point (a above the axle) in
    /// the heading frame: the axle's [v̇, v ω, 0] plus the lever arm of the pitching base,
    /// [a (c ψ̈ − s ψ̇²) − ω² a s, 2 ω a c ψ̇ + ω̇ a s, −a (s ψ̈ + c ψ̇²)].
    pub fn imu(&self) -> ImuTruth {
        let s = &self.state;
        let (v, w) = self.current_v_omega();
        let la = self.params.roll_axis_height;
        let (sp, cp) = s.pitch.sin_cos();
        let (st, ct) = s.theta.sin_cos();
        let (pd, pdd) = (s.pitch_rate, self.pitch_ddot);
        // Heading-frame specific force a − g, g = [0, 0, −g].
        let fx = self.v_dot + la * (cp * pdd - sp * pd * pd) - w * w * la * sp;
        let fy = v * w + 2.0 * w * la * cp * pd + self.omega_dot * la * sp;
        let fz = -la * (sp * pdd + cp * pd * pd) + self.robot.g;
        // R_y(ψ)ᵀ, then R_x(θ)ᵀ.
        let (bx, by, bz) = (cp * fx - sp * fz, fy, sp * fx + cp * fz);
        let (ox, oy, oz) = (-w * sp, pd, w * cp);
        ImuTruth {
            rate: [ox + s.theta_dot, ct * oy + st * oz, -st * oy + ct * oz],
            accel: [bx, ct * by + st * bz, -st * by + ct * bz],
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const DT: f64 = 0.001;

    /// The shipped [robot] and [plant] values (config/porter.toml), roll friction off.
    fn plant() -> RobotPlant {
        RobotPlant::new(
            Robot::TABLE_1,
            Plant {
                rate_hz: 1000.0,
                wheel_inertia: 0.05,
                wheel_damping: 0.05,
                track_width: 0.4,
                roll_damping: 0.0,
                roll_limit: 0.35,
                wheel_mass: 2.0,
                base_mass: 15.0,
                base_com_height: 0.20,
                base_pitch_inertia: 0.6,
                roll_axis_height: 0.35,
                yaw_inertia: 2.5,
                pitch_limit: 0.6,
                support_half_width: 0.20,
                max_catch_up: 0.02,
                payload: porter_config::PlantPayload {
                    mass: 0.0,
                    height: 0.46,
                    lateral_offset: 0.0,
                },
                sensors: porter_config::PlantSensors {
                    seed: 7,
                    imu_rate_noise: 0.0,
                    imu_rate_bias: [0.0; 3],
                    imu_accel_noise: 0.0,
                    imu_accel_bias: [0.0; 3],
                    encoder_noise: 0.0,
                    velocity_noise: 0.0,
                    torque_noise: 0.0,
                },
            },
        )
    }

    fn frictionless() -> RobotPlant {
        let mut p = plant();
        p.params.wheel_damping = 0.0;
        p
    }

    fn close(a: f64, b: f64, tol: f64) -> bool {
        (a - b).abs() <= tol
    }

    #[test]
    fn lumped_parameters_by_hand() {
        let k = *plant().lumped();
        // m_p = 15 + 17.76; l = (15·0.20 + 17.76·0.66) / 32.76 = 14.7216 / 32.76.
        assert!(close(k.m_p, 32.76, 1e-12));
        assert!(close(k.l, 0.449_377_289, 1e-9), "{}", k.l);
        // I_a = 0.6 + 15·0.04 + 1.12 + 17.76·0.4356 = 10.056256; I_p = I_a − m_p l².
        assert!(close(k.i_a, 10.056_256, 1e-9), "{}", k.i_a);
        assert!(close(k.i_p, 3.440_703_297, 1e-8), "{}", k.i_p);
        // m_x = 32.76 + 4 + 2·0.05/0.01 = 46.76; I_wheels = 0.16 + 0.4 + 0.05.
        assert!(close(k.m_x, 46.76, 1e-12));
        assert!(close(k.i_wheels, 0.61, 1e-12));
        assert!(close(k.yaw_inertia(0.0), 3.11, 1e-12));
    }

    #[test]
    fn free_wip_diverges_at_the_hand_derived_unstable_pole() {
        // λ² = m_p g l / (I_a − (m_p l)²/m_x) = 144.418896 / (10.056256 − 216.72551/46.76)
        //    = 144.418896 / 5.4214077 = 26.638634 → λ = 5.161263 /s.
        let mut p = frictionless();
        let lambda = p.lumped().unstable_pole(9.81);
        assert!(close(lambda, 5.161_263, 1e-6), "{lambda}");
        // ψ(0) = 10 nrad at rest (small enough to stay linear): ψ = ψ0 cosh(λ t).
        p.state.pitch = 1e-8;
        let mut at = [0.0; 2];
        for i in 1..=2000 {
            p.step(&PlantTorques::default(), DT);
            if i == 1000 {
                at[0] = p.state.pitch;
            }
        }
        at[1] = p.state.pitch;
        // ln(ψ(2)/ψ(1)) = λ + ln((1 + e^{−4λ}) / (1 + e^{−2λ})) (the decaying mode's share).
        let measured = (at[1] / at[0]).ln();
        let share = ((1.0 + (-4.0 * lambda).exp()) / (1.0 + (-2.0 * lambda).exp())).ln();
        eprintln!(
            "unstable pole: measured {measured:.7} /s (minus the decaying mode's {share:.1e}), \
             hand {lambda:.7} /s"
        );
        assert!(
            close(measured - share, lambda, 1e-6),
            "{measured} vs {lambda}"
        );
        assert!(at[1] > 1e-4 && at[1] < 2e-4, "still small: {}", at[1]);
        // τ = 0: m_x v̇ = −m_p l ψ̈ (linearised): the axle rolls backward while the top falls
        // forward.
        let (v, _) = p.current_v_omega();
        assert!(v < 0.0, "{v}");
        let ratio = p.v_dot / p.pitch_ddot;
        assert!(close(ratio, -14.7216 / 46.76, 1e-3), "{ratio}");
    }

    #[test]
    fn the_pitch_linearised_under_the_common_torque_by_hand() {
        // D = 10.056256 − 14.7216² / 46.76 = 5.4214077; a = λ² = 144.418896 / D = 26.638634;
        // b = (1 + 14.7216 / (46.76 · 0.1)) / D = 4.1483319 / 5.4214077 = 0.7651762.
        let mut p = frictionless();
        let (a, b) = p.lumped().pitch_linear(9.81, 0.1);
        assert!(close(a, 26.638_634, 1e-6), "{a}");
        assert!(close(b, 0.765_176_2, 1e-7), "{b}");
        // At rest, Σ = 2 × 0.1 N·m: ψ̈ = −b Σ, and the axle's m_x v̇ = Σ / r − m_p l ψ̈.
        let tau = PlantTorques {
            wheel_left: 0.1,
            wheel_right: 0.1,
            posture: 0.0,
        };
        p.step(&tau, 1e-7);
        assert!(
            close(p.pitch_ddot, -b * 0.2, 1e-6),
            "{} vs {}",
            p.pitch_ddot,
            -b * 0.2
        );
    }

    /// Kinetic + potential energy of the wheels and the pitching body (the roll excluded).
    fn wip_energy(p: &RobotPlant) -> f64 {
        let k = p.lumped();
        let s = &p.state;
        let (v, w) = p.current_v_omega();
        let cp = s.pitch.cos();
        0.5 * k.m_x * v * v
            + k.m_p * k.l * cp * v * s.pitch_rate
            + 0.5 * k.i_a * s.pitch_rate * s.pitch_rate
            + 0.5 * k.yaw_inertia(s.pitch) * w * w
            + k.m_p * p.robot.g * k.l * cp
    }

    fn roll_energy(p: &RobotPlant) -> f64 {
        let r = &p.robot;
        0.5 * (r.j + r.m * r.h * r.h) * p.state.theta_dot.powi(2)
            + r.m * r.g * r.h * p.state.theta.cos()
    }

    #[test]
    fn energy_is_conserved_without_friction_and_torque_until_the_limit() {
        // Falling forward from 0.05 rad while turning and rolling: pitch, travel and yaw
        // exchange energy (the ω² and vω terms), the total stays.
        let mut p = frictionless();
        p.state.pitch = 0.05;
        p.state.phi_dot_left = 2.0;
        p.state.phi_dot_right = 6.0; // v = 0.4 m/s, ω = 1 rad/s
        let e0 = wip_energy(&p);
        let mut n = 0;
        let mut worst = 0.0f64;
        while p.tipped().is_none() {
            p.step(&PlantTorques::default(), DT);
            if p.tipped().is_none() {
                worst = worst.max((wip_energy(&p) - e0).abs());
                n += 1;
            }
        }
        let (_, w) = p.current_v_omega();
        eprintln!("energy: {n} steps to the pitch limit, worst |ΔE| = {worst:.3e} J of {e0:.3} J");
        assert!(n > 300, "{n}");
        assert!(worst < 1e-9 * e0, "{worst}");
        assert_eq!(w, 0.0, "frozen after the tip-over");
        // No turn: the roll is conservative too (27) and the sum of both is conserved.
        let mut p = frictionless();
        p.state.pitch = -0.02;
        p.state.theta = 0.05;
        let e0 = wip_energy(&p) + roll_energy(&p);
        for _ in 0..500 {
            p.step(&PlantTorques::default(), DT);
        }
        assert!(p.state.theta > 0.1 && p.state.pitch < -0.1 && p.tipped().is_none());
        let e1 = wip_energy(&p) + roll_energy(&p);
        assert!((e1 - e0).abs() < 1e-9 * e0, "{e0} → {e1}");
    }

    #[test]
    fn common_wheel_torque_accelerates_forward_and_pitches_the_base_backward() {
        // Σ = 1 N·m from rest: [46.76, 14.7216; 14.7216, 10.056256] [v̇; ψ̈] = [10; −1]:
        // det = 253.5031, v̇ = (10.056256·10 + 14.7216) / det = 0.454761 m/s²,
        // ψ̈ = (−46.76 − 147.216) / det = −0.765176 rad/s² (the reaction tips the base back).
        let mut p = frictionless();
        let u = PlantTorques {
            wheel_left: 0.5,
            wheel_right: 0.5,
            posture: 0.0,
        };
        p.step(&u, DT);
        eprintln!(
            "first step: v̇ = {:.6} m/s², ψ̈ = {:.6} rad/s²",
            p.v_dot, p.pitch_ddot
        );
        // After 1 ms: ψ = −0.38 µrad, ψ̇ = −0.77 mrad/s; m_p g l ψ and m_p l ψ̇² change it ~1e-4.
        assert!(close(p.v_dot, 0.454_761, 2e-4), "{}", p.v_dot);
        assert!(close(p.pitch_ddot, -0.765_176, 2e-4), "{}", p.pitch_ddot);
        assert!(p.state.pitch < 0.0 && p.state.pitch_rate < 0.0);
        // φ̈ = v̇/r = 4.55 rad/s² (the free wheel would spin up at τ/J_w = 10 rad/s²).
        let phi_ddot = p.state.phi_dot_left / DT;
        assert!(close(phi_ddot, 4.547_61, 3e-3), "{phi_ddot}");
        assert_eq!(p.state.phi_dot_left, p.state.phi_dot_right);
        assert_eq!(p.state.yaw, 0.0);
        // The drives see the wheel turn faster relative to the pitching-back base.
        let [(_, vl), _, _] = p.encoder();
        assert!(close(vl, p.state.phi_dot_left - p.state.pitch_rate, 1e-15));
        assert!(vl > p.state.phi_dot_left);
    }

    #[test]
    fn differential_torque_gives_the_hand_derived_yaw_acceleration() {
        // τ_R = −τ_L = 0.5: Δ = 1 N·m, (d/2r) Δ = 2 N·m on I_ω(0) = 2.5 + 0.61 = 3.11 kg·m²:
        // ω̇ = 0.643087 rad/s²; Σ = 0: no travel, no pitch.
        let mut p = plant();
        let u = PlantTorques {
            wheel_left: -0.5,
            wheel_right: 0.5,
            posture: 0.0,
        };
        p.step(&u, DT);
        assert!(close(p.omega_dot, 0.643_087, 1e-4), "{}", p.omega_dot);
        assert_eq!((p.v_dot, p.pitch_ddot, p.state.pitch), (0.0, 0.0, 0.0));
        // Spinning in place under friction: ω → 2 τ r / (b d) = 5 rad/s (φ̇ = τ/b = 10 rad/s)
        // with T = I_ω · 2 r² / (b d²) = 7.775 s; after 1 s ω = 5 (1 − e^{−1/7.775}).
        for _ in 1..1000 {
            p.step(&u, DT);
        }
        let (v, w) = p.current_v_omega();
        let want = 5.0 * (1.0 - (-1.0 / 7.775f64).exp());
        assert!(close(w, want, 1e-6), "{w} vs {want}");
        assert_eq!(v, 0.0);
        assert!(close(
            p.state.yaw,
            5.0 * (1.0 - 7.775 * (1.0 - (-1.0 / 7.775f64).exp())),
            1e-6
        ));
    }

    #[test]
    fn imu_at_rest_reads_g_and_no_rate() {
        let mut p = plant();
        for _ in 0..100 {
            p.step(&PlantTorques::default(), DT);
        }
        let m = p.imu();
        assert_eq!(m.rate, [0.0; 3]);
        assert_eq!(m.accel, [0.0, 0.0, 9.81]);
        assert_eq!(p.encoder(), [(0.0, 0.0); 3]);
    }

    #[test]
    fn imu_in_a_steady_level_turn() {
        // φ̇ = 12, 20 rad/s: v = 1.6 m/s, ω = 2 rad/s, centripetal 3.2 m/s². Steady with the
        // wheels' torques b φ̇ (the friction) and the roll held at θ = −0.2 rad by
        // τ = −h M g sin θ − h M (vω + ω² h sin θ) cos θ.
        let mut p = plant();
        p.state.phi_dot_left = 12.0;
        p.state.phi_dot_right = 20.0;
        let th = -0.2f64;
        p.state.theta = th;
        let (hm, h, g) = (0.31 * 17.76, 0.31, 9.81);
        let u = PlantTorques {
            wheel_left: 0.05 * 12.0,
            wheel_right: 0.05 * 20.0,
            posture: -hm * g * th.sin() - hm * (3.2 + 4.0 * h * th.sin()) * th.cos(),
        };
        for _ in 0..500 {
            p.step(&u, DT);
        }
        assert!(p.v_dot.abs() < 1e-12 && p.omega_dot.abs() < 1e-12);
        assert_eq!((p.state.pitch, p.pitch_ddot), (0.0, 0.0));
        assert!(close(p.state.theta, th, 1e-12) && p.theta_ddot.abs() < 1e-9);
        assert!(close(p.lateral_accel(), 3.2, 1e-12));
        assert!(close(p.state.yaw, 1.0, 1e-12) && close(p.state.distance, 0.8, 1e-12));
        let m = p.imu();
        // Rate R_x(θ)ᵀ [0, 0, ω] = [0, ω sin θ, ω cos θ] = [0, −0.397339, 1.960133].
        let (s, c) = th.sin_cos();
        assert!(close(m.rate[0], 0.0, 1e-12));
        assert!(close(m.rate[1], -0.397_339, 1e-6), "{:?}", m.rate);
        assert!(close(m.rate[2], 1.960_133, 1e-6), "{:?}", m.rate);
        // Specific force R_x(θ)ᵀ [0, 3.2, 9.81] = [0, 3.2c + 9.81s, −3.2s + 9.81c]
        //   = [0, 1.187267, 10.250195].
        assert!(close(m.accel[0], 0.0, 1e-12));
        assert!(close(m.accel[1], 3.2 * c + 9.81 * s, 1e-12));
        assert!(close(m.accel[1], 1.187_267, 1e-6), "{:?}", m.accel);
        assert!(close(m.accel[2], 10.250_195, 1e-6), "{:?}", m.accel);
        // The ZMP by (3) with θ̈ = 0: −(vω + h ω² sin θ)(h cos θ + r)/g − h sin θ.
        let want = -(3.2 + h * 4.0 * s) * (h * c + 0.1) / g - h * s;
        assert!(close(p.q_y(), want, 1e-9), "{} vs {want}", p.q_y());
        assert!(p.tipped().is_none());
    }

    #[test]
    fn tipped_forward_it_lies_still_and_the_imu_reads_gravity_rotated_by_the_limit() {
        let mut p = frictionless();
        p.state.pitch = 0.01;
        let mut n = 0u64;
        while p.tipped().is_none() {
            p.step(&PlantTorques::default(), DT);
            n += 1;
            assert!(n < 5000, "never tipped");
        }
        let t = p.tipped().unwrap();
        assert_eq!(
            t,
            TipOver {
                at_step: n,
                cause: TipCause::Pitch
            }
        );
        eprintln!("tipped forward after {n} ms");
        // Linearised ψ0 cosh(λt) = 0.6 at t = acosh(60)/λ = 0.928 s; sin ψ < ψ and the
        // growing I_a − (m_p l cos ψ)²/m_x make the nonlinear fall a little slower.
        assert!((928..1100).contains(&n), "{n}");
        // Latched and frozen, whatever the torques.
        let frozen = p.state;
        p.step(
            &PlantTorques {
                wheel_left: -5.0,
                wheel_right: -5.0,
                posture: 3.0,
            },
            DT,
        );
        assert_eq!(p.state, frozen);
        assert_eq!(p.tipped(), Some(t));
        assert_eq!(p.state.pitch, 0.6);
        // Gravity rotated by R_y(0.6)ᵀ: [−g sin 0.6, 0, g cos 0.6] = [−5.539143, 0, 8.096542].
        let m = p.imu();
        assert_eq!(m.rate, [0.0; 3]);
        assert!(close(m.accel[0], -5.539_143, 1e-6), "{:?}", m.accel);
        assert_eq!(m.accel[1], 0.0);
        assert!(close(m.accel[2], 8.096_542, 1e-6), "{:?}", m.accel);
        // The drives read the wheels relative to the base lying forward.
        let [(pl, vl), (pr, _), _] = p.encoder();
        assert_eq!((pl, vl), (p.state.phi_left - 0.6, 0.0));
        assert_eq!(pr, p.state.phi_right - 0.6);
    }

    #[test]
    fn a_zmp_outside_the_support_tips_it_sideways() {
        // v = 2 m/s, ω = 3 rad/s (φ̇ = 14, 26), roll held upright: q_y = −vω (h + r)/g =
        // −6·0.41/9.81 = −0.2508 m beyond the 0.20 m support on the first step.
        let mut p = plant();
        p.state.phi_dot_left = 14.0;
        p.state.phi_dot_right = 26.0;
        let u = PlantTorques {
            wheel_left: 0.05 * 14.0,
            wheel_right: 0.05 * 26.0,
            posture: -0.31 * 17.76 * 6.0,
        };
        p.step(&u, DT);
        assert_eq!(
            p.tipped(),
            Some(TipOver {
                at_step: 1,
                cause: TipCause::Sideways
            })
        );
        let (v, w) = p.current_v_omega();
        assert_eq!((v, w), (0.0, 0.0), "frozen");
        // A slower turn stays up: q_y = −(1.6·2)(0.41)/9.81 = −0.1337 m.
        let mut p = plant();
        p.state.phi_dot_left = 12.0;
        p.state.phi_dot_right = 20.0;
        p.step(
            &PlantTorques {
                wheel_left: 0.6,
                wheel_right: 1.0,
                posture: -0.31 * 17.76 * 3.2,
            },
            DT,
        );
        assert!(close(p.q_y(), -3.2 * 0.41 / 9.81, 1e-6), "{}", p.q_y());
        assert_eq!(p.tipped(), None);
    }

    #[test]
    fn roll_holds_where_27_balances() {
        // Upright, still: τ = 0 keeps θ = 0 (an unstable equilibrium), and the pitch at 0.
        let mut p = plant();
        for _ in 0..1000 {
            p.step(&PlantTorques::default(), DT);
        }
        assert_eq!((p.state.theta, p.state.pitch), (0.0, 0.0));
        // At θ = 0.1 rad, τ = −h M g sin θ holds it: θ̈ = 0.
        let mut p = plant();
        p.state.theta = 0.1;
        let tau = -0.31 * 17.76 * 9.81 * 0.1f64.sin();
        p.step(
            &PlantTorques {
                posture: tau,
                ..Default::default()
            },
            DT,
        );
        assert!(p.theta_ddot.abs() < 1e-9, "{}", p.theta_ddot);
        // Without it, gravity tips it further until the end stop (the ZMP stays inside).
        let mut p = plant();
        p.state.theta = 0.1;
        for _ in 0..3000 {
            p.step(&PlantTorques::default(), DT);
        }
        assert_eq!(p.state.theta, 0.35);
        assert_eq!(p.end_stop_hits, 1, "one entry, however long it rests there");
        assert_eq!(p.theta_ddot, 0.0, "the stop holds it");
        // Resting there: q_y = −h sin 0.35 = −0.106 m, inside the support.
        assert!(close(p.q_y(), -0.31 * 0.35f64.sin(), 1e-12));
        assert!(p.tipped().is_none());
        // The IMU reads gravity rolled by θ: [0, g sin θ, g cos θ].
        let m = p.imu();
        assert!(close(m.accel[1], 9.81 * 0.35f64.sin(), 1e-12));
        assert!(close(m.accel[2], 9.81 * 0.35f64.cos(), 1e-12));
    }

    /// A 10 kg bag 0.46 m up and 0.05 m to the side, by hand: standing upright it needs
    /// τ = −m g d = −4.905 N·m (then θ̈ = 0), its inertia about the axis grows by m d² =
    /// 0.025 kg·m², and the ZMP moves by −m d / M' = −0.5 / 27.76 = −18.0 mm (q_y = −y of the
    /// centre of gravity, as (3) at rest). Centred, the plant is the centred one bit for bit.
    #[test]
    fn a_bag_off_the_centre_line_by_hand() {
        let (m, z, d, g) = (10.0, 0.46, 0.05, 9.81);
        let mut centred = plant();
        centred.set_payload(m, z, 0.0);
        let mut p = plant();
        p.set_payload(m, z, d);
        assert_eq!(p.bag_offset().inertia(), m * d * d);
        let tau = -m * g * d;
        assert!(close(tau, -4.905, 1e-12));
        p.step(
            &PlantTorques {
                posture: tau,
                ..Default::default()
            },
            DT,
        );
        assert!(p.theta_ddot.abs() < 1e-12, "{}", p.theta_ddot);
        assert!(p.state.theta.abs() < 1e-18, "{}", p.state.theta);
        assert!(close(p.q_y(), -m * d / 27.76, 1e-12), "{}", p.q_y());
        // Without the torque it rolls toward the bag: θ̈ = (m g d cos θ + (M h + m z) g sin θ)
        // / (J + M h² + m z² + m d²), at the step's end (θ ≈ 5e-7 rad).
        let mut p = plant();
        p.set_payload(m, z, d);
        p.step(&PlantTorques::default(), DT);
        let i_axis = 1.12 + 17.76 * 0.31 * 0.31 + m * z * z + m * d * d;
        let (s, c) = p.state.theta.sin_cos();
        let expected = (m * g * d * c + (17.76 * 0.31 + m * z) * g * s) / i_axis;
        assert!(s > 0.0 && s < 1e-6, "{s}");
        assert!(close(p.theta_ddot, expected, 1e-12), "{}", p.theta_ddot);
        // In a steady turn at θ = 0 the centrifugal part adds m ω² d z (v ω cancels at θ = 0).
        let off = crate::BagOffset {
            mass: m,
            height: z,
            lateral: d,
        };
        assert!(close(
            off.torque(g, 1.667, 1.766, 0.0),
            m * (g * d + 1.766 * 1.766 * d * z),
            1e-12
        ));
        // d = 0: nothing added.
        let zero = crate::BagOffset {
            lateral: 0.0,
            ..off
        };
        assert_eq!(zero.torque(g, 1.667, 1.766, -0.2), 0.0);
        assert_eq!(
            zero.q_y(&centred.robot, 0.0123, 1.667, 1.766, -0.2, 0.5),
            0.0123
        );
        let mut q = plant();
        q.set_payload(m, z, 0.0);
        for _ in 0..100 {
            q.step(
                &PlantTorques {
                    posture: 1.0,
                    ..Default::default()
                },
                DT,
            );
            centred.step(
                &PlantTorques {
                    posture: 1.0,
                    ..Default::default()
                },
                DT,
            );
        }
        assert_eq!(q.state, centred.state);
    }

    #[test]
    fn cruise_is_steady_under_the_friction_torque() {
        let mut p = plant();
        p.state.pitch = 0.3;
        p.set_cruise(1.667);
        let phi_dot = 16.67;
        assert!(close(p.state.phi_dot_left, phi_dot, 1e-12));
        assert_eq!(p.state.phi_dot_left, p.state.phi_dot_right);
        assert_eq!(p.state.pitch, 0.0);
        let u = PlantTorques {
            wheel_left: 0.05 * p.state.phi_dot_left,
            wheel_right: 0.05 * p.state.phi_dot_right,
            posture: 0.0,
        };
        for _ in 0..1000 {
            p.step(&u, DT);
        }
        let (v, w) = p.current_v_omega();
        assert!(close(v, 1.667, 1e-12) && w == 0.0);
        assert_eq!((p.state.pitch, p.state.theta), (0.0, 0.0));
        assert!(close(p.state.distance, 1.667, 1e-9), "{}", p.state.distance);
        // The drives read the wheel rate (the base does not pitch).
        assert!(close(p.encoder()[0].1, phi_dot, 1e-12));
        // Without the torque, the friction brakes the wheels and pitches the base forward.
        p.step(&PlantTorques::default(), DT);
        assert!(p.v_dot < 0.0 && p.pitch_ddot > 0.0);
    }
}
