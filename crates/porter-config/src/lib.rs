//! porter's configuration: the TOML schema, its validation, and where the file is found.
//!
//! Every value is checked once here, at start-up, so the math crates can trust what they get.
//! An error names the key path (`mpc.bounds.q_y_min`) and the reason; unknown keys are rejected
//! (a typo must not silently fall back to a default).
//!
//! Symbols follow the paper (Hirose et al., "Reference Generation based on Model Predictive
//! Control for Robust Quick Turning"): Table I for the robot, (6) for the roll loop, (17)–(25)
//! for the MPC. SI units everywhere.

use std::collections::BTreeMap;
use std::f64::consts::FRAC_PI_2;
use std::fmt;
use std::path::{Path, PathBuf};

use serde::Deserialize;

/// Where an installed robot PC keeps its configuration.
pub const INSTALLED_CONFIG: &str = "/etc/porter/porter.toml";
/// Where a checkout keeps it, relative to the workspace root.
pub const CHECKOUT_CONFIG: &str = "config/porter.toml";
/// The shipped configuration of the checkout this crate was built from, as an absolute path:
/// the one file every test, bench and example of the workspace reads (a binary finds its
/// configuration with [`default_config_path`] instead; an installed one has no checkout).
pub const SHIPPED_CONFIG: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../../config/porter.toml");

/// Why a configuration could not be used.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("cannot read config file {path}")]
    Read {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: {key}: {reason}")]
    Parse {
        path: PathBuf,
        /// Dotted key path, or `<root>` when the error is not inside a key.
        key: String,
        reason: String,
    },
    #[error("{path}: {key}: {reason}")]
    Invalid {
        path: PathBuf,
        key: String,
        reason: String,
    },
}

impl ConfigError {
    /// The dotted key path the error is about (`<file>` for I/O errors).
    pub fn key(&self) -> &str {
        match self {
            ConfigError::Read { .. } => "<file>",
            ConfigError::Parse { key, .. } | ConfigError::Invalid { key, .. } => key,
        }
    }
}

/// The whole configuration file.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    pub robot: Robot,
    pub roll_loop: RollLoop,
    pub mpc: Mpc,
    pub scenario: Scenarios,
    pub can: Can,
    pub plant: Plant,
    pub estimator: Estimator,
    pub control: Control,
    pub watchdog: Watchdog,
    pub ipc: Ipc,
    pub realtime: Realtime,
    pub payload: Payload,
}

/// The bag in the basket (docs/payload.md): what the robot may carry, where, how it learns the
/// bag's mass and which model the MPC and control plan with.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Payload {
    /// The heaviest bag the robot turns with [kg]: the robust design plans with it.
    pub max_mass: f64,
    /// Height of a bag's centre of gravity above the roll axis [m] (the basket's).
    pub basket_height: f64,
    /// Which model the MPC and control's roll feed-forward (27) use.
    pub design: PayloadDesign,
    /// How fast the planned mass follows the estimate [kg/s] (no step in the references).
    pub slew_rate: f64,
    /// The identifier in the estimator (recursive least squares on (27)).
    pub identifier: PayloadIdentifier,
    /// The roll wiggle that excites (27) while the robot drives straight and the payload is
    /// not identified.
    pub excitation: PayloadExcitation,
}

/// The model the MPC and control plan with.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PayloadDesign {
    /// Identify, then plan with the estimate; the robust design until the estimate is
    /// confident (the shipped design).
    Adaptive,
    /// Always the heaviest bag, `payload.max_mass`.
    Robust,
    /// Always the empty upper body (Table I), whatever is carried (the paper's MPC).
    Nominal,
}

impl PayloadDesign {
    pub const fn name(self) -> &'static str {
        match self {
            PayloadDesign::Adaptive => "adaptive",
            PayloadDesign::Robust => "robust",
            PayloadDesign::Nominal => "nominal",
        }
    }
}

/// The payload identifier (porter_estimator::payload).
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PayloadIdentifier {
    /// Viscous friction of the roll joint the identifier assumes [N·m·s/rad].
    pub roll_damping: f64,
    /// Double pole of the regressor filter [Hz].
    pub filter_cutoff_hz: f64,
    /// Forgetting time constant of the least squares [s].
    pub forgetting_time: f64,
    /// A sample updates the estimate only when its regressor is at least this [N·m/kg].
    pub min_excitation: f64,
    /// Prior standard deviation of the bag's mass [kg] (the prior mean is max_mass / 2).
    pub prior_std: f64,
    /// Prior standard deviation of the bag's lateral moment m d [kg·m] (the prior mean is 0:
    /// centred).
    pub moment_prior_std: f64,
    /// Floor of the torque residual's standard deviation [N·m].
    pub noise_floor: f64,
    /// Informative samples before the estimate may be confident.
    pub min_updates: u32,
    /// The estimate is confident at a standard deviation at most this [kg].
    pub confident_std: f64,
    /// An estimate without an informative sample for this long is stale [s].
    pub max_info_age: f64,
    /// Standing still this long, the bag may have changed: the estimate is forgotten [s].
    pub standstill_forget: f64,
}

/// The identification wiggle of θ_ref (porter_mpc::node).
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PayloadExcitation {
    /// Amplitude of the θ_ref sine [rad].
    pub amplitude: f64,
    /// Its frequency [Hz].
    pub frequency_hz: f64,
    /// Whole periods at most per wiggle; it stops early, at a zero crossing, once confident.
    pub max_periods: u32,
}

/// The iceoryx2 configuration every porter process shares (porter_topics::IpcConfig).
#[derive(Debug, Clone, PartialEq, Eq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Ipc {
    /// iceoryx2 root directory (absolute); `$PORTER_IOX2_ROOT` or `--iox2-root` override it.
    /// The shared-memory name prefix is derived from it, so the root alone decides which
    /// processes see each other.
    pub root: String,
}

/// Table I of the paper: the upper body on the roll axis (Fig. 5).
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Robot {
    /// M [kg], mass of the upper body.
    #[serde(rename = "M")]
    pub m: f64,
    /// J [kg·m²], inertia of the upper body about its centre of gravity (roll).
    #[serde(rename = "J")]
    pub j: f64,
    /// h [m], distance from the centre of gravity to the roll axis.
    pub h: f64,
    /// r [m], wheel radius.
    pub r: f64,
    /// g [m/s²], gravity acceleration.
    pub g: f64,
}

impl Robot {
    /// The values of Table I as printed (what config/porter.toml ships), for the tests that
    /// check the equations against the paper.
    pub const TABLE_1: Robot = Robot {
        m: 17.76,
        j: 1.12,
        h: 0.31,
        r: 0.10,
        g: 9.81,
    };
}

/// The closed roll loop the MPC predicts with, (6): a 2nd-order pole pair times a 1st-order lag.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RollLoop {
    /// ω_r [rad/s] (the paper: 2π·2.0).
    pub omega_r: f64,
    /// ζ_r [-] (the paper: 0.95).
    pub zeta_r: f64,
}

/// The MPC reference generator, Section III and IV-A. The design (Ts, horizon, moves, the
/// constraint points and the weights) is a named preset; what every design shares (the bounds,
/// the soft-constraint penalties, the solver, the input checks) is here.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Mpc {
    /// Name of the active entry of `presets`: the MPC the robot runs.
    pub preset: String,
    /// The MPC solves from a state estimate no older than this; an older one (or none) is
    /// invalid input and the step falls back [s].
    pub estimate_max_age: f64,
    /// The MPC plans from the state of its own closed-roll-loop model (6) — the reference
    /// model the inner roll loop tracks — and re-synchronises that state to the estimate when
    /// the estimated θ departs from it by more than this [rad]. 0: always the estimate.
    pub resync_theta: f64,
    /// A step's reference reaches the roll loop only when it is published, a computation
    /// delay after the sample: the MPC plans from its model's state predicted that far ahead
    /// (the largest recent delay, at most this much) [s]. 0: plan from the sample instant.
    pub max_plan_delay: f64,
    pub bounds: Bounds,
    /// Exact penalties that make the q_y and τ bounds soft (θ_ref stays hard).
    pub soft: Soft,
    pub solver: Solver,
    /// Named designs; `preset` picks the one the robot runs.
    pub presets: BTreeMap<String, Preset>,
}

impl Mpc {
    /// The design named by `preset` (validated to exist).
    pub fn active(&self) -> &Preset {
        &self.presets[&self.preset]
    }

    /// T_s of the active design [s].
    pub fn ts(&self) -> f64 {
        self.active().ts
    }

    /// A design by name.
    pub fn preset(&self, name: &str) -> Option<&Preset> {
        self.presets.get(name)
    }
}

/// One MPC design: sampling, horizon, move blocking, constraint points, weights.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Preset {
    /// T_s [s], sampling period.
    #[serde(rename = "Ts")]
    pub ts: f64,
    /// N_p, prediction steps (the horizon is N_p·T_s; the paper: 30 × 80 ms = 2.4 s).
    #[serde(rename = "Np")]
    pub np: usize,
    /// Move blocking: the samples (from the current one, 0) at which the plan may change its
    /// input, strictly increasing, starting at 0, below N_p. `[0, 1, …, N_u−1]` is the paper's
    /// N_u moves; `[0, 1, 4, 8]` changes the input at 0, Ts, 4·Ts and 8·Ts only.
    pub moves: Vec<usize>,
    /// The q_y and τ bounds are held at this many points per sampling interval on the first
    /// `constraint_intervals` intervals of the horizon: 1 = at the samples only, as the paper;
    /// S > 1 adds the points k·Ts + j·Ts/S, j = 1 … S−1, predicted exactly (the roll loop (6)
    /// under the held θ_ref, ω at its held value (10)). At the samples they hold everywhere.
    pub constraint_substeps: usize,
    /// How many leading intervals get the points between samples (0 … N_p).
    pub constraint_intervals: usize,
    /// The plan keeps q_y this far inside its bounds on each side [m]: the inner loops'
    /// tracking error on the whole robot (sensor noise through the roll loop, the yaw loop's
    /// overshoot) and the linearisation (26) of (3) stay inside it. 0: the paper.
    pub q_y_margin: f64,
    /// The plan keeps τ this far inside its bounds [N·m]: what control's roll PD adds to the
    /// planned torque on the whole robot (the gyro's noise through its k_d, 0.33 N·m std while
    /// driving straight: 3σ ≈ 1 N·m). 0: the paper.
    pub tau_margin: f64,
    /// Control's yaw loop as the plan sees it between the samples [s]: ω reaches ω_ref[k−1]
    /// (10) as a first-order lag of this time constant from the interval's start, instead of
    /// at once (measured on the whole robot: ~30 ms). The samples keep (10). 0: the paper.
    pub yaw_time_constant: f64,
    pub weights: Weights,
}

impl Preset {
    /// N_u: the number of moves.
    pub fn n_moves(&self) -> usize {
        self.moves.len()
    }

    /// Constraint rows of the QP for q_y and τ: 4 per constraint point.
    pub fn n_points(&self) -> usize {
        self.np + self.constraint_intervals * (self.constraint_substeps - 1)
    }
}

/// The exact penalties of the soft q_y and τ bounds: the QP pays this per unit of the largest
/// planned violation. Larger than the constraints' multipliers can ever be, they leave the
/// solution unchanged whenever the bounds can hold, and give the least-violating plan when
/// they cannot (a disturbed or late state), never "infeasible".
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Soft {
    /// Cost per metre of q_y beyond its (tightened) bound.
    pub q_y: f64,
    /// Cost per N·m of τ beyond its bound.
    pub tau: f64,
}

/// Inequality bounds (18)–(20), Table I.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Bounds {
    /// q_ymin [m]
    pub q_y_min: f64,
    /// q_ymax [m]
    pub q_y_max: f64,
    /// τ_min [N·m]
    pub tau_min: f64,
    /// τ_max [N·m]
    pub tau_max: f64,
    /// θ_min [rad] (Table I prints it as a second "θ_max"; it is the lower bound).
    pub theta_ref_min: f64,
    /// θ_max [rad]
    pub theta_ref_max: f64,
    /// |ω_ref| at most [rad/s]: the turn rates the robot can have (not in the paper, whose
    /// hard q_y bound kept ω_ref in range; with the soft bounds a hopeless state would
    /// otherwise ask for any turn rate that eases its ZMP).
    pub omega_ref_max: f64,
}

/// The weights of (17) named per output of (13) `[q_y, τ, ω, j_x]` and of W, given **per
/// second** so that a design means the same at any T_s: the QP weighs prediction step i by
/// `q_y`·T_s (likewise τ and ω: Σ w·T_s·z² ≈ ∫ w z² dt), the jerk by `jerk`/T_s (j_x = θ̈[k] −
/// θ̈[k−1] is a per-step difference, ≈ T_s·dθ̈/dt), a move by `delta_*`/(its spacing·T_s)
/// (a rate: Δu²/Δt), the spacing being the samples since the previous move (1 for the
/// first). The terminal weights are point penalties on step N_p, not scaled. The paper's
/// (25) at T_s = 0.08 s, W = I: q_y 10/0.08 = 125, jerk 30·0.08 = 2.4, delta 1·0.08 = 0.08.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Weights {
    /// Q_opt weight on q_y [1/(m²·s)]
    pub q_y: f64,
    /// Q_opt weight on τ [1/((N·m)²·s)]
    pub tau: f64,
    /// Q_opt weight on ω − ω_refc [1/((rad/s)²·s)]
    pub omega: f64,
    /// Q_opt weight on the roll jerk, applied to j_x = θ̈[k] − θ̈[k−1] as `jerk`/T_s
    /// [s/(rad/s²)²]
    pub jerk: f64,
    /// Q_optf (prediction step N_p only, point penalties), same outputs.
    pub q_y_terminal: f64,
    pub tau_terminal: f64,
    pub omega_terminal: f64,
    pub jerk_terminal: f64,
    /// W diagonal on Δθ_ref, as a rate [s/rad²]
    pub delta_theta_ref: f64,
    /// W diagonal on Δω_ref, as a rate [s/(rad/s)²]
    pub delta_omega_ref: f64,
}

/// clarabel settings the MPC uses (presolve is always off: the solver is updated in place),
/// and the working-set ("lazy rows") path in front of it.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Solver {
    pub max_iter: u32,
    pub tol_gap_abs: f64,
    pub tol_gap_rel: f64,
    pub tol_feas: f64,
    /// clarabel's equilibration of the complete QP (the working-set QPs are scaled by porter:
    /// every row normalised).
    pub equilibrate: bool,
    pub iterative_refinement: bool,
    /// Solve on a working set of the constraint rows, adding the violated ones until none is
    /// (the answer is the complete QP's); false: always the complete QP.
    pub working_set: bool,
    /// Working-set solves per step at most; past it the complete QP is solved.
    pub max_rounds: u32,
    /// When the working set's prediction (equality-constrained solves on the rows the last
    /// step left active) already satisfies the complete QP's KKT conditions, that point is the
    /// answer and clarabel does not run; false: clarabel solves every step.
    pub certify_prediction: bool,
    /// Rows a working set may hold; a step that needs more solves the complete QP.
    pub working_set_rows: usize,
}

/// The paper's experiments (Section IV), used by `porter-sim paper`.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scenarios {
    /// v_ref [m/s], travel speed of Fig. 7/8.
    pub v_ref: f64,
    /// ω_refc [rad/s] of Fig. 7 (0.3 g centripetal).
    pub omega_refc_fig7: f64,
    /// ω_refc [rad/s] of Fig. 8 (0.1 g centripetal).
    pub omega_refc_fig8: f64,
    /// Simulated duration [s].
    pub duration: f64,
    /// Integration step of the plant [s] (the paper's "1 ms grid").
    pub plant_dt: f64,
    /// The whole robot starts at rest: it accelerates to v_ref at this rate before the turn
    /// (`--plant full`, `porter-sim scenario`) [m/s²].
    pub approach_accel: f64,
    /// Straight travel at v_ref after the acceleration, before ω_refc steps [s].
    pub approach_settle: f64,
}

/// The CAN bus and the CANopen nodes on it (docs/can-protocol.md).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Can {
    /// SocketCAN interface canio opens (`can0` on the robot, `vcan0` in tests).
    pub interface: String,
    /// Bus bit rate [bit/s] (for the bus-load figure; the interface itself is set up by the
    /// system, see systemd/).
    pub bitrate: u32,
    /// SYNC rate = control rate [Hz].
    pub control_rate_hz: f64,
    /// Rate of the DriveStatus topic [Hz].
    pub drive_status_rate_hz: f64,
    /// canio's own node id (NMT master; heartbeat 0x700 + id).
    pub master_node_id: u8,
    /// canio's heartbeat producer time [ms].
    pub master_heartbeat_ms: u16,
    /// Heartbeat producer time written to every node, 0x1017 [ms].
    pub node_heartbeat_ms: u16,
    /// After this long without a node's heartbeat canio reports it lost [ms].
    pub node_heartbeat_timeout_ms: u32,
    /// Consumer time of the master's heartbeat written to each drive, 0x1016:01 [ms].
    pub drive_heartbeat_consumer_ms: u16,
    /// A drive quick-stops when its RPDO stops for this long [ms].
    pub drive_rpdo_timeout_ms: u16,
    /// SYNC cycles without a new ActuatorCommand after which canio quick-stops.
    pub command_stale_cycles: u32,
    /// Consecutive cycles without a node's TPDOs after which they count as lost.
    pub tpdo_missing_cycles: u32,
    /// A silent node gets an NMT reset after this long [ms].
    pub bootup_wait_ms: u32,
    pub sdo_timeout_ms: u32,
    pub sdo_retries: u8,
    /// Every drive should be in Operation enabled this long after start [ms].
    pub boot_timeout_ms: u32,
    /// Cycles a drive may stay in Fault after a reset edge before the reset counts as failed.
    pub fault_reset_timeout_cycles: u32,
    /// What canio's boot does with each node's PDO parameters ("write" as shipped).
    pub configure: ConfigureMode,
    pub wheel_left: CanDrive,
    pub wheel_right: CanDrive,
    pub posture: CanDrive,
    pub imu: CanImu,
}

/// What canio's boot does with each node's PDO communication and mapping parameters.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ConfigureMode {
    /// Write porter's layout by the CiA 301 procedure, then read every object back (a drive
    /// out of its box, with its vendor's mapping, works).
    Write,
    /// Only read and compare (a drive configured once and locked): a node whose mapping
    /// differs is refused at boot with the object and both values.
    Verify,
}

impl ConfigureMode {
    pub const fn name(self) -> &'static str {
        match self {
            ConfigureMode::Write => "write",
            ConfigureMode::Verify => "verify",
        }
    }
}

/// A CiA 402 drive on the bus.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CanDrive {
    pub node_id: u8,
    /// Rated torque 0x6076 [N·m]; torques travel in per mille of it.
    pub rated_torque_nm: f64,
    /// Encoder counts per output revolution.
    pub counts_per_rev: u32,
    /// The drive's EDS (CiA 306; relative to this file's directory): canio checks at start-up
    /// that every object its boot reads, writes or maps is there as it uses it. Not set: no
    /// such check.
    #[serde(default)]
    pub eds: Option<PathBuf>,
    /// Write 0x60C2 interpolation time period = the SYNC period (1 / `can.control_rate_hz`),
    /// and read it back. Absent or false: not written (a drive without the object).
    #[serde(default)]
    pub interpolation_period: bool,
    /// Write 0x6072 max torque [N·m] (sent in per mille of `rated_torque_nm`), and read it
    /// back. Absent: not written.
    #[serde(default)]
    pub max_torque_nm: Option<f64>,
    /// Write 0x6087 torque slope [N·m/s] (sent in per mille of `rated_torque_nm` per second),
    /// and read it back. Absent: not written.
    #[serde(default)]
    pub torque_slope_nm_s: Option<f64>,
    /// The vendor's objects canio writes, in this order, after porter's own and before NMT
    /// start, each read back (`[[can.wheel_left.sdo]]`, docs/can-protocol.md).
    #[serde(default)]
    pub sdo: Vec<SdoWrite>,
}

/// One SDO write of a vendor's object at boot.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SdoWrite {
    /// Object index, 0x1000 … 0x9FFF.
    pub index: u16,
    pub sub: u8,
    /// The object's data type, as the drive's manual or EDS gives it.
    #[serde(rename = "type")]
    pub data_type: SdoType,
    /// Within the type's range (TOML integers: `500`, `-3`, `0x1F`).
    pub value: i64,
}

/// The data types a vendor write may have (CiA 301's basic integer types).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SdoType {
    U8,
    U16,
    U32,
    I8,
    I16,
    I32,
}

impl SdoType {
    pub const fn name(self) -> &'static str {
        match self {
            SdoType::U8 => "u8",
            SdoType::U16 => "u16",
            SdoType::U32 => "u32",
            SdoType::I8 => "i8",
            SdoType::I16 => "i16",
            SdoType::I32 => "i32",
        }
    }

    /// Length in bytes.
    pub const fn bytes(self) -> u8 {
        match self {
            SdoType::U8 | SdoType::I8 => 1,
            SdoType::U16 | SdoType::I16 => 2,
            SdoType::U32 | SdoType::I32 => 4,
        }
    }

    /// The values of the type, inclusive.
    pub const fn range(self) -> (i64, i64) {
        match self {
            SdoType::U8 => (0, u8::MAX as i64),
            SdoType::U16 => (0, u16::MAX as i64),
            SdoType::U32 => (0, u32::MAX as i64),
            SdoType::I8 => (i8::MIN as i64, i8::MAX as i64),
            SdoType::I16 => (i16::MIN as i64, i16::MAX as i64),
            SdoType::I32 => (i32::MIN as i64, i32::MAX as i64),
        }
    }
}

/// The objects of a drive porter itself configures, checks or exchanges (docs/can-protocol.md,
/// "Boot", "PDO mapping"), which a vendor write (`[[can.<drive>.sdo]]`) must not touch, and
/// what porter does with each; besides, the PDO parameters 0x1400 … 0x1BFF. porter-canopen's
/// tests keep the list equal to what its boot sequence and PDOs use.
pub const PORTER_DRIVE_OBJECTS: &[(u16, &str)] = &[
    (0x1000, "device type: canio's boot checks it"),
    (0x1008, "manufacturer device name: canio's boot reads it"),
    (0x1016, "consumer heartbeat time: canio's boot writes it"),
    (0x1017, "producer heartbeat time: canio's boot writes it"),
    (0x1029, "error behaviour: canio's boot writes it"),
    (
        0x6007,
        "abort connection option code: canio's boot writes it",
    ),
    (0x6040, "controlword: porter's RPDO carries it"),
    (0x6041, "statusword: porter's TPDO carries it"),
    (0x605A, "quick stop option code: canio's boot writes it"),
    (0x6060, "modes of operation: canio's boot writes it"),
    (0x6061, "modes of operation display: canio's boot checks it"),
    (0x6064, "position actual value: porter's TPDO carries it"),
    (0x606C, "velocity actual value: porter's TPDO carries it"),
    (0x6071, "target torque: porter's RPDO carries it"),
    (
        0x6072,
        "max torque: set it with max_torque_nm of the same table",
    ),
    (0x6076, "motor rated torque: canio's boot checks it"),
    (0x6077, "torque actual value: porter's TPDO carries it"),
    (
        0x6087,
        "torque slope: set it with torque_slope_nm_s of the same table",
    ),
    (
        0x608F,
        "position encoder resolution: canio's boot checks it",
    ),
    (
        0x60C2,
        "interpolation time period: set it with interpolation_period of the same table",
    ),
];

/// Why a vendor write may not touch object `index` of a drive (see [`PORTER_DRIVE_OBJECTS`]);
/// `None` for an object porter leaves alone.
pub fn porter_drive_object(index: u16) -> Option<&'static str> {
    if (0x1400..=0x1BFF).contains(&index) {
        return Some("a PDO parameter: canio owns the PDO layout");
    }
    PORTER_DRIVE_OBJECTS
        .iter()
        .find(|(i, _)| *i == index)
        .map(|(_, why)| *why)
}

/// A period of `period_us` µs as CiA 402's interpolation time period 0x60C2 holds it: (value,
/// index) with period = value × 10^index s and value ≤ 255; in ms (index −3) when the period is
/// whole milliseconds, else the finest unit down to µs (−4 … −6), else coarser (−2 … 0).
/// `None` when no unit represents it exactly (e.g. 3003 µs).
pub const fn interpolation_time_period(period_us: u32) -> Option<(u8, i8)> {
    // (index, µs per unit)
    const UNITS: [(i8, u32); 7] = [
        (-3, 1_000),
        (-4, 100),
        (-5, 10),
        (-6, 1),
        (-2, 10_000),
        (-1, 100_000),
        (0, 1_000_000),
    ];
    let mut i = 0;
    while i < UNITS.len() {
        let (index, unit) = UNITS[i];
        if period_us > 0 && period_us.is_multiple_of(unit) && period_us / unit <= 255 {
            return Some(((period_us / unit) as u8, index));
        }
        i += 1;
    }
    None
}

/// The IMU node.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CanImu {
    pub node_id: u8,
    /// LSB of the angular rate [rad/s].
    pub rate_lsb_rad_s: f64,
    /// LSB of the acceleration [m/s²].
    pub accel_lsb_m_s2: f64,
    /// The IMU's EDS (see [`CanDrive::eds`]).
    #[serde(default)]
    pub eds: Option<PathBuf>,
}

/// The simulated robot behind the emulated drives (`porter-sim drives`).
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Plant {
    /// Integration rate [Hz].
    pub rate_hz: f64,
    /// Inertia of one wheel with its drive train, about the axle [kg·m²].
    pub wheel_inertia: f64,
    /// Viscous friction of one wheel [N·m·s/rad].
    pub wheel_damping: f64,
    /// Distance between the wheels' contact points [m].
    pub track_width: f64,
    /// Viscous friction of the roll joint [N·m·s/rad].
    pub roll_damping: f64,
    /// Mechanical end stops of the roll joint, ± [rad].
    pub roll_limit: f64,
    /// Mass of one wheel [kg].
    pub wheel_mass: f64,
    /// Mass of the base: everything that pitches, without the upper body and the wheels [kg].
    pub base_mass: f64,
    /// Height of the base's centre of gravity above the wheel axle [m].
    pub base_com_height: f64,
    /// Pitch inertia of the base about its own centre of gravity [kg·m²].
    pub base_pitch_inertia: f64,
    /// Height of the roll axis above the wheel axle [m] (the upper body's CoG is h above it).
    pub roll_axis_height: f64,
    /// Yaw inertia of the whole robot about the vertical through the axle centre, wheels
    /// excluded [kg·m²].
    pub yaw_inertia: f64,
    /// |pitch| at which the base touches the ground: tipped over, forward or backward [rad].
    pub pitch_limit: f64,
    /// Half the lateral support width: |q_y| beyond this is a tip-over sideways [m].
    pub support_half_width: f64,
    /// The longest gap of wall time one tick integrates; a longer one (the simulator process
    /// was stalled) freezes the plant for the excess instead of replaying it open-loop [s].
    pub max_catch_up: f64,
    /// The sensor models of the emulated drives and IMU.
    pub sensors: PlantSensors,
    /// The bag the simulated robot carries from power-on.
    pub payload: PlantPayload,
}

/// A bag in the simulated robot's basket: a point mass on the upper body.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlantPayload {
    /// [kg] (0: the basket is empty).
    pub mass: f64,
    /// Its centre of gravity above the roll axis [m].
    pub height: f64,
    /// ... and off the roll plane's centre line, to the side +y at θ = 0 [m] (0: centred).
    /// The estimator identifies its lateral moment m d, the MPC and control plan with it
    /// (docs/payload.md).
    pub lateral_offset: f64,
}

/// Sensor models behind the emulated drives and IMU: white Gaussian noise (standard
/// deviations) plus constant biases, added to the true value before the protocol quantises
/// it. Deterministic: the same `seed` gives the same noise.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlantSensors {
    /// Seed of the noise generator.
    pub seed: u64,
    /// IMU angular rate noise, per axis [rad/s].
    pub imu_rate_noise: f64,
    /// IMU angular rate bias [x, y, z] [rad/s].
    pub imu_rate_bias: [f64; 3],
    /// IMU acceleration noise, per axis [m/s²].
    pub imu_accel_noise: f64,
    /// IMU acceleration bias [x, y, z] [m/s²].
    pub imu_accel_bias: [f64; 3],
    /// Drive position (encoder) noise [rad].
    pub encoder_noise: f64,
    /// Drive velocity noise [rad/s].
    pub velocity_noise: f64,
    /// Drive torque-actual noise [N·m].
    pub torque_noise: f64,
}

/// The estimator's filters (`porter-estimator`).
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Estimator {
    /// Time constant of the complementary pitch filter (gyro integrated, accelerometer tilt
    /// trusted beyond it) [s].
    pub pitch_filter_tau: f64,
    /// Crossover of the roll-rate blend: the posture encoder's velocity below, the gyro above [Hz].
    pub roll_rate_cutoff_hz: f64,
    /// Cut-off of the roll-acceleration filter (θ̈ from differentiated θ̇) [Hz].
    pub roll_accel_cutoff_hz: f64,
    /// Cut-off of the odometry (v, ω) and lateral-acceleration filters [Hz].
    pub odometry_cutoff_hz: f64,
    /// A sensor frame more than this many control periods after the previous one resets the
    /// filters and marks the estimate invalid for `settle_frames` frames.
    pub max_gap_periods: f64,
    /// Frames after start or a reset before the estimate is valid.
    pub settle_frames: u32,
    /// An input whose PDO is missing (lost, late, not finite) for up to this many control
    /// periods keeps its groups valid on its last value; longer clears them.
    pub hold_periods: f64,
}

/// The longest actuation delay `control.actuation_delay_periods` may give [periods].
pub const MAX_ACTUATION_DELAY_PERIODS: u32 = 10;

/// The inner loops of Fig. 4 (`porter-control`). The roll loop's target behaviour is
/// `[roll_loop]` (6); these are the WIP and yaw gains and the limits.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Control {
    /// Balance PD: wheel torque (sum of both) per rad of pitch error [N·m/rad].
    pub pitch_kp: f64,
    /// Balance PD: per rad/s of pitch rate [N·m·s/rad].
    pub pitch_kd: f64,
    /// Speed PI → pitch set-point: rad per m/s of speed error.
    pub speed_kp: f64,
    /// Speed PI integral gain [rad/(m/s)/s].
    pub speed_ki: f64,
    /// Limit of the pitch set-point the speed loop may ask for, ± [rad].
    pub pitch_ref_limit: f64,
    /// Turn PI → differential wheel torque: N·m per rad/s of yaw-rate error.
    pub yaw_kp: f64,
    /// Turn PI integral gain [N·m/rad].
    pub yaw_ki: f64,
    /// Per-wheel torque limit [N·m].
    pub wheel_torque_limit: f64,
    /// Posture actuator torque limit [N·m].
    pub posture_torque_limit: f64,
    /// A state estimate older than this many control periods disables the drives [periods].
    pub estimate_stale_periods: f64,
    /// An MPC reference older than this many Ts falls back to the conventional (5) [samples].
    pub reference_stale_samples: f64,
    /// A motion command older than this ramps v_ref and ω_refc to zero [s].
    pub motion_stale: f64,
    /// Control periods from the sensors' sample to the torque the drives apply: the roll
    /// feed-forward (27) is evaluated that far ahead [periods].
    pub actuation_delay_periods: u32,
    /// The yaw loop's closed-loop response to a step of ω_ref, first order [s]: how the
    /// feed-forward predicts ω over the actuation delay.
    pub yaw_time_constant: f64,
    /// The roll observer's cut-off for θ̇ [Hz]: (27) run forward with the measured posture
    /// torque, pulled toward the estimate's θ̇ this fast (porter_control::RollObserver). 0:
    /// the roll PD on the estimate's θ, θ̇.
    pub roll_observer_rate_hz: f64,
    /// Its cut-off for θ [Hz], toward the estimate's (the posture encoder's) θ.
    pub roll_observer_angle_hz: f64,
}

/// The safety policy of DESIGN section 5 (`porter-watchdog`, docs/safety.md): how long each
/// cause must last before the watchdog acts on it, and the state it calls unrecoverable.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Watchdog {
    /// A topic counts as dead after max(its registry deadline, this) without a (valid) sample
    /// [s]. 0 on a real-time robot PC; a machine that stalls processes needs more.
    pub deadline_floor: f64,
    /// Each topic's rate is measured over windows of this length [s].
    pub rate_window: f64,
    /// A window whose rate is outside nominal × (1 ± this) → SAFE_STOP (reason rate) [share].
    pub rate_tolerance: f64,
    /// This many MPC references in a row that fell back or are not valid → DEGRADED.
    pub mpc_failing_samples: u32,
    /// A plan beyond the (tightened) q_y bound by more than this counts as a failing MPC
    /// step, like a fallback [m]: the soft bounds let the MPC plan from any state, and a plan
    /// this far out says the state is one it cannot bring back.
    pub mpc_excess_q_y: f64,
    /// ... beyond the τ bound by more than this [N·m].
    pub mpc_excess_tau: f64,
    /// Sensor frames without the IMU's data for this long → EMERGENCY (imu-lost) [s].
    pub imu_lost_after: f64,
    /// |pitch| beyond this is unrecoverable → EMERGENCY [rad].
    pub pitch_unrecoverable: f64,
    /// |θ| (roll) beyond this is unrecoverable → EMERGENCY [rad].
    pub roll_unrecoverable: f64,
    /// |q_y| (the estimated ZMP) beyond this is unrecoverable (the support's edge) [m].
    pub zmp_unrecoverable: f64,
    /// The state must stay beyond those limits this long [s].
    pub unrecoverable_after: f64,
    /// A DEGRADED / SAFE_STOP level drops only after its cause was gone this long [s].
    pub recover_after: f64,
    /// After an accepted reset a drive still in its Fault state is given this long to leave
    /// it (the reset is what clears it) before it counts as a fault again [s].
    pub reset_grace: f64,
    /// Period of the iceoryx2 node scan (process deaths, stale-resource cleanup) [s].
    pub node_scan_period: f64,
}

/// Real-time scheduling of each porter process (`porter_proc::realtime`), applied by the
/// process itself at start: what the kernel or the missing privilege refuses is a warning in
/// its log, never a crash.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Realtime {
    pub canio: ProcessRealtime,
    pub estimator: ProcessRealtime,
    pub mpc: ProcessRealtime,
    pub control: ProcessRealtime,
    pub watchdog: ProcessRealtime,
    /// The simulated robot (`porter-sim drives`): it stands for the drives and the IMU,
    /// hardware that the robot PC's load never delays.
    pub sim: ProcessRealtime,
}

impl Realtime {
    /// The settings of a process by its name (`porter_topics::process`), if it has any.
    pub fn of(&self, process: &str) -> Option<&ProcessRealtime> {
        match process {
            "canio" => Some(&self.canio),
            "estimator" => Some(&self.estimator),
            "mpc" => Some(&self.mpc),
            "control" => Some(&self.control),
            "watchdog" => Some(&self.watchdog),
            "sim" => Some(&self.sim),
            _ => None,
        }
    }

    fn each(&self) -> [(&'static str, &ProcessRealtime); 6] {
        [
            ("canio", &self.canio),
            ("estimator", &self.estimator),
            ("mpc", &self.mpc),
            ("control", &self.control),
            ("watchdog", &self.watchdog),
            ("sim", &self.sim),
        ]
    }
}

/// sched(7) policy.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SchedPolicy {
    /// SCHED_OTHER: the normal time-sharing scheduler.
    Other,
    /// SCHED_FIFO: real-time, runs until it blocks or a higher priority preempts it.
    Fifo,
    /// SCHED_RR: real-time, round-robin among equal priorities.
    Rr,
}

/// One process's scheduling.
#[derive(Debug, Clone, PartialEq, Eq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ProcessRealtime {
    pub policy: SchedPolicy,
    /// 1 … 99 for fifo / rr (higher preempts lower); 0 for other.
    pub priority: u32,
    /// CPUs the process may run on (sched_setaffinity); empty = any.
    pub cpus: Vec<u32>,
    /// mlockall(MCL_CURRENT | MCL_FUTURE): no page fault in the loop after start-up.
    pub lock_memory: bool,
}

impl Config {
    /// The checkout's shipped configuration ([`SHIPPED_CONFIG`]): for tests, benches and
    /// examples.
    pub fn shipped() -> Result<Config, ConfigError> {
        Config::load(Path::new(SHIPPED_CONFIG))
    }

    /// Reads, parses and validates a file.
    pub fn load(path: &Path) -> Result<Config, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            path: path.to_owned(),
            source,
        })?;
        Self::from_toml_str(&text, path)
    }

    /// Parses and validates TOML text; `path` only labels errors.
    pub fn from_toml_str(text: &str, path: &Path) -> Result<Config, ConfigError> {
        let parse_err = |key: String, reason: String| ConfigError::Parse {
            path: path.to_owned(),
            key,
            reason,
        };
        let de = toml::Deserializer::parse(text)
            .map_err(|e| parse_err("<root>".into(), one_line(&e.to_string())))?;
        let cfg: Config = serde_path_to_error::deserialize(de).map_err(|e| {
            let key = e.path().to_string();
            let key = if key == "." || key.is_empty() {
                "<root>".into()
            } else {
                key
            };
            parse_err(key, one_line(&e.into_inner().to_string()))
        })?;
        cfg.validate()
            .map_err(|(key, reason)| ConfigError::Invalid {
                path: path.to_owned(),
                key,
                reason,
            })?;
        Ok(cfg)
    }

    /// Semantic checks; returns the first failing key path and why.
    pub fn validate(&self) -> Result<(), (String, String)> {
        let mut v = Validator::default();
        let r = &self.robot;
        v.positive("robot.M", r.m);
        v.positive("robot.J", r.j);
        v.positive("robot.h", r.h);
        v.positive("robot.r", r.r);
        v.positive("robot.g", r.g);
        v.positive("roll_loop.omega_r", self.roll_loop.omega_r);
        v.positive("roll_loop.zeta_r", self.roll_loop.zeta_r);

        let m = &self.mpc;
        v.positive("mpc.estimate_max_age", m.estimate_max_age);
        v.non_negative("mpc.resync_theta", m.resync_theta);
        v.non_negative("mpc.max_plan_delay", m.max_plan_delay);
        let b = &m.bounds;
        v.ordered("mpc.bounds", "q_y_min", b.q_y_min, "q_y_max", b.q_y_max);
        v.ordered("mpc.bounds", "tau_min", b.tau_min, "tau_max", b.tau_max);
        v.ordered(
            "mpc.bounds",
            "theta_ref_min",
            b.theta_ref_min,
            "theta_ref_max",
            b.theta_ref_max,
        );
        // The MPC starts from rest (q_y = τ = θ_ref = 0); bounds that exclude it are infeasible.
        v.check(
            "mpc.bounds.q_y_min",
            b.q_y_min < 0.0 && b.q_y_max > 0.0,
            || "the q_y bounds must contain 0 (standing still)".into(),
        );
        v.check(
            "mpc.bounds.tau_min",
            b.tau_min < 0.0 && b.tau_max > 0.0,
            || "the tau bounds must contain 0 (standing still)".into(),
        );
        v.check(
            "mpc.bounds.theta_ref_min",
            b.theta_ref_min < 0.0 && b.theta_ref_max > 0.0,
            || "the theta_ref bounds must contain 0 (upright)".into(),
        );
        v.positive("mpc.bounds.omega_ref_max", b.omega_ref_max);
        for (key, w) in [
            ("scenario.omega_refc_fig7", self.scenario.omega_refc_fig7),
            ("scenario.omega_refc_fig8", self.scenario.omega_refc_fig8),
        ] {
            v.check(key, w.abs() <= b.omega_ref_max, || {
                format!(
                    "must be within mpc.bounds.omega_ref_max = {}, got {w}",
                    b.omega_ref_max
                )
            });
        }
        v.positive("mpc.soft.q_y", m.soft.q_y);
        v.positive("mpc.soft.tau", m.soft.tau);
        let s = &m.solver;
        v.check("mpc.solver.max_iter", s.max_iter >= 1, || {
            "must be >= 1".into()
        });
        v.positive("mpc.solver.tol_gap_abs", s.tol_gap_abs);
        v.positive("mpc.solver.tol_gap_rel", s.tol_gap_rel);
        v.positive("mpc.solver.tol_feas", s.tol_feas);
        v.check("mpc.solver.max_rounds", s.max_rounds >= 1, || {
            "must be >= 1".into()
        });
        v.check(
            "mpc.solver.working_set_rows",
            (1..=1024).contains(&s.working_set_rows),
            || format!("must be 1 … 1024, got {}", s.working_set_rows),
        );
        v.check("mpc.preset", m.presets.contains_key(&m.preset), || {
            let names: Vec<&str> = m.presets.keys().map(String::as_str).collect();
            format!(
                "no preset named {:?} in mpc.presets (have: {names:?})",
                m.preset
            )
        });
        for (name, p) in &m.presets {
            self.validate_preset(&mut v, &format!("mpc.presets.{name}"), p);
        }
        if let Some(p) = m.presets.get(&m.preset) {
            v.check("mpc.max_plan_delay", m.max_plan_delay < p.ts, || {
                format!(
                    "must be < the active preset's mpc.presets.{}.Ts = {} s, got {}",
                    m.preset, p.ts, m.max_plan_delay
                )
            });
        }

        let sc = &self.scenario;
        v.finite("scenario.v_ref", sc.v_ref);
        v.finite("scenario.omega_refc_fig7", sc.omega_refc_fig7);
        v.finite("scenario.omega_refc_fig8", sc.omega_refc_fig8);
        v.positive("scenario.duration", sc.duration);
        v.positive("scenario.plant_dt", sc.plant_dt);
        v.positive("scenario.approach_accel", sc.approach_accel);
        v.non_negative("scenario.approach_settle", sc.approach_settle);
        for (name, p) in &m.presets {
            v.check("scenario.plant_dt", sc.plant_dt <= p.ts, || {
                format!(
                    "must be <= mpc.presets.{name}.Ts = {}, got {}",
                    p.ts, sc.plant_dt
                )
            });
            let ratio = p.ts / sc.plant_dt;
            v.check(
                "scenario.plant_dt",
                (ratio - ratio.round()).abs() < 1e-9 * ratio,
                || {
                    format!(
                        "mpc.presets.{name}.Ts = {} must be a whole multiple of it, got {}",
                        p.ts, sc.plant_dt
                    )
                },
            );
        }
        self.validate_can(&mut v);
        let pl = &self.plant;
        v.positive("plant.rate_hz", pl.rate_hz);
        v.positive("plant.wheel_inertia", pl.wheel_inertia);
        v.non_negative("plant.wheel_damping", pl.wheel_damping);
        v.positive("plant.track_width", pl.track_width);
        v.non_negative("plant.roll_damping", pl.roll_damping);
        v.positive("plant.roll_limit", pl.roll_limit);
        v.positive("plant.wheel_mass", pl.wheel_mass);
        v.positive("plant.base_mass", pl.base_mass);
        v.non_negative("plant.base_com_height", pl.base_com_height);
        v.positive("plant.base_pitch_inertia", pl.base_pitch_inertia);
        v.non_negative("plant.roll_axis_height", pl.roll_axis_height);
        v.positive("plant.yaw_inertia", pl.yaw_inertia);
        v.positive("plant.pitch_limit", pl.pitch_limit);
        v.check("plant.pitch_limit", pl.pitch_limit < FRAC_PI_2, || {
            format!("must be < pi/2, got {}", pl.pitch_limit)
        });
        v.positive("plant.support_half_width", pl.support_half_width);
        v.check(
            "plant.support_half_width",
            pl.support_half_width <= pl.track_width / 2.0,
            || {
                format!(
                    "must be <= plant.track_width / 2 = {}, got {}",
                    pl.track_width / 2.0,
                    pl.support_half_width
                )
            },
        );
        v.positive("plant.max_catch_up", pl.max_catch_up);
        let sn = &pl.sensors;
        v.non_negative("plant.sensors.imu_rate_noise", sn.imu_rate_noise);
        v.non_negative("plant.sensors.imu_accel_noise", sn.imu_accel_noise);
        v.non_negative("plant.sensors.encoder_noise", sn.encoder_noise);
        v.non_negative("plant.sensors.velocity_noise", sn.velocity_noise);
        v.non_negative("plant.sensors.torque_noise", sn.torque_noise);
        for (i, b) in sn.imu_rate_bias.iter().enumerate() {
            v.finite(&format!("plant.sensors.imu_rate_bias[{i}]"), *b);
        }
        for (i, b) in sn.imu_accel_bias.iter().enumerate() {
            v.finite(&format!("plant.sensors.imu_accel_bias[{i}]"), *b);
        }
        let pp = &self.plant.payload;
        v.non_negative("plant.payload.mass", pp.mass);
        v.positive("plant.payload.height", pp.height);
        v.finite("plant.payload.lateral_offset", pp.lateral_offset);
        v.check(
            "plant.payload.lateral_offset",
            pp.lateral_offset.abs() <= pp.height,
            || "must be within ±plant.payload.height (a bag on the upper body)".to_owned(),
        );
        let py = &self.payload;
        v.non_negative("payload.max_mass", py.max_mass);
        v.positive("payload.basket_height", py.basket_height);
        v.positive("payload.slew_rate", py.slew_rate);
        let id = &py.identifier;
        v.non_negative("payload.identifier.roll_damping", id.roll_damping);
        v.positive("payload.identifier.filter_cutoff_hz", id.filter_cutoff_hz);
        v.check(
            "payload.identifier.filter_cutoff_hz",
            id.filter_cutoff_hz < 0.5 * self.can.control_rate_hz,
            || {
                format!(
                    "must be below the Nyquist frequency {} Hz of can.control_rate_hz, got {}",
                    0.5 * self.can.control_rate_hz,
                    id.filter_cutoff_hz
                )
            },
        );
        v.positive("payload.identifier.forgetting_time", id.forgetting_time);
        v.positive("payload.identifier.min_excitation", id.min_excitation);
        v.positive("payload.identifier.prior_std", id.prior_std);
        v.positive("payload.identifier.moment_prior_std", id.moment_prior_std);
        v.positive("payload.identifier.noise_floor", id.noise_floor);
        v.check(
            "payload.identifier.min_updates",
            id.min_updates >= 1,
            || "must be >= 1".into(),
        );
        v.positive("payload.identifier.confident_std", id.confident_std);
        v.positive("payload.identifier.max_info_age", id.max_info_age);
        v.positive("payload.identifier.standstill_forget", id.standstill_forget);
        let ex = &py.excitation;
        v.positive("payload.excitation.amplitude", ex.amplitude);
        v.check(
            "payload.excitation.amplitude",
            ex.amplitude < m.bounds.theta_ref_max.min(-m.bounds.theta_ref_min),
            || {
                format!(
                    "must be inside the theta_ref bounds (mpc.bounds), got {}",
                    ex.amplitude
                )
            },
        );
        v.positive("payload.excitation.frequency_hz", ex.frequency_hz);
        v.check(
            "payload.excitation.max_periods",
            ex.max_periods >= 1,
            || "must be >= 1".into(),
        );
        let e = &self.estimator;
        v.positive("estimator.pitch_filter_tau", e.pitch_filter_tau);
        v.positive("estimator.roll_rate_cutoff_hz", e.roll_rate_cutoff_hz);
        v.positive("estimator.roll_accel_cutoff_hz", e.roll_accel_cutoff_hz);
        v.positive("estimator.odometry_cutoff_hz", e.odometry_cutoff_hz);
        let nyquist = self.can.control_rate_hz / 2.0;
        for (key, f) in [
            ("estimator.roll_rate_cutoff_hz", e.roll_rate_cutoff_hz),
            ("estimator.roll_accel_cutoff_hz", e.roll_accel_cutoff_hz),
            ("estimator.odometry_cutoff_hz", e.odometry_cutoff_hz),
        ] {
            v.check(key, f < nyquist, || {
                format!(
                    "must be below the Nyquist rate can.control_rate_hz / 2 = {nyquist} Hz, got {f}"
                )
            });
        }
        v.at_least_one("estimator.max_gap_periods", e.max_gap_periods);
        v.non_negative("estimator.hold_periods", e.hold_periods);
        let c = &self.control;
        v.positive("control.pitch_kp", c.pitch_kp);
        v.non_negative("control.pitch_kd", c.pitch_kd);
        v.non_negative("control.speed_kp", c.speed_kp);
        v.non_negative("control.speed_ki", c.speed_ki);
        v.positive("control.pitch_ref_limit", c.pitch_ref_limit);
        v.non_negative("control.yaw_kp", c.yaw_kp);
        v.non_negative("control.yaw_ki", c.yaw_ki);
        v.positive("control.wheel_torque_limit", c.wheel_torque_limit);
        v.positive("control.posture_torque_limit", c.posture_torque_limit);
        v.at_least_one("control.estimate_stale_periods", c.estimate_stale_periods);
        v.at_least_one("control.reference_stale_samples", c.reference_stale_samples);
        v.positive("control.motion_stale", c.motion_stale);
        v.check(
            "control.actuation_delay_periods",
            c.actuation_delay_periods <= MAX_ACTUATION_DELAY_PERIODS,
            || {
                format!(
                    "must be at most {MAX_ACTUATION_DELAY_PERIODS} (a longer delay is a broken \
                     bus, not one to compensate), got {}",
                    c.actuation_delay_periods
                )
            },
        );
        v.positive("control.yaw_time_constant", c.yaw_time_constant);
        let nyquist = self.can.control_rate_hz / 2.0;
        for (key, hz) in [
            ("control.roll_observer_rate_hz", c.roll_observer_rate_hz),
            ("control.roll_observer_angle_hz", c.roll_observer_angle_hz),
        ] {
            v.non_negative(key, hz);
            v.check(key, hz < nyquist, || {
                format!("must be below half the control rate ({nyquist} Hz), got {hz}")
            });
        }
        v.check(
            "control.roll_observer_angle_hz",
            c.roll_observer_rate_hz == 0.0 || c.roll_observer_angle_hz > 0.0,
            || "must be positive when roll_observer_rate_hz is (0 only with it)".to_string(),
        );
        let w = &self.watchdog;
        v.non_negative("watchdog.deadline_floor", w.deadline_floor);
        v.positive("watchdog.rate_window", w.rate_window);
        v.positive("watchdog.rate_tolerance", w.rate_tolerance);
        v.check("watchdog.rate_tolerance", w.rate_tolerance < 1.0, || {
            format!("must be < 1, got {}", w.rate_tolerance)
        });
        v.check(
            "watchdog.mpc_failing_samples",
            w.mpc_failing_samples >= 1,
            || "must be >= 1, got 0".to_owned(),
        );
        v.non_negative("watchdog.mpc_excess_q_y", w.mpc_excess_q_y);
        v.non_negative("watchdog.mpc_excess_tau", w.mpc_excess_tau);
        v.positive("watchdog.imu_lost_after", w.imu_lost_after);
        v.positive("watchdog.pitch_unrecoverable", w.pitch_unrecoverable);
        v.positive("watchdog.roll_unrecoverable", w.roll_unrecoverable);
        v.positive("watchdog.zmp_unrecoverable", w.zmp_unrecoverable);
        v.non_negative("watchdog.unrecoverable_after", w.unrecoverable_after);
        v.non_negative("watchdog.recover_after", w.recover_after);
        v.non_negative("watchdog.reset_grace", w.reset_grace);
        v.positive("watchdog.node_scan_period", w.node_scan_period);
        let root = &self.ipc.root;
        v.check(
            "ipc.root",
            root.starts_with('/') && !root.chars().any(|c| c.is_whitespace() || c.is_control()),
            || format!("must be an absolute path without whitespace, got {root:?}"),
        );
        for (name, rt) in self.realtime.each() {
            let key = format!("realtime.{name}.priority");
            match rt.policy {
                SchedPolicy::Other => v.check(&key, rt.priority == 0, || {
                    format!("must be 0 with policy \"other\", got {}", rt.priority)
                }),
                SchedPolicy::Fifo | SchedPolicy::Rr => {
                    v.check(&key, (1..=99).contains(&rt.priority), || {
                        format!(
                            "must be in 1 ..= 99 for a real-time policy, got {}",
                            rt.priority
                        )
                    })
                }
            }
            let key = format!("realtime.{name}.cpus");
            for (i, &cpu) in rt.cpus.iter().enumerate() {
                v.check(&key, cpu < 1024, || {
                    format!("CPU numbers must be < 1024 (CPU_SETSIZE), got {cpu}")
                });
                v.check(&key, !rt.cpus[..i].contains(&cpu), || {
                    format!("CPU {cpu} is listed twice")
                });
            }
        }
        v.finish()
    }

    fn validate_preset(&self, v: &mut Validator, key: &str, p: &Preset) {
        let b = &self.mpc.bounds;
        v.positive(&format!("{key}.Ts"), p.ts);
        v.check(&format!("{key}.Ts"), p.ts <= 10.0, || {
            format!("must be <= 10 s, got {}", p.ts)
        });
        v.check(&format!("{key}.Np"), (1..=2000).contains(&p.np), || {
            format!(
                "must be 1 … 2000 (a dense QP beyond that will not run in real time), got {}",
                p.np
            )
        });
        let mk = format!("{key}.moves");
        v.check(&mk, !p.moves.is_empty(), || {
            "must list at least one move".into()
        });
        v.check(&mk, p.moves.len() <= 32, || {
            format!("at most 32 moves, got {}", p.moves.len())
        });
        v.check(&mk, p.moves.first().is_none_or(|&m| m == 0), || {
            format!("the first move is at sample 0, got {:?}", p.moves)
        });
        v.check(&mk, p.moves.windows(2).all(|w| w[0] < w[1]), || {
            format!("must be strictly increasing, got {:?}", p.moves)
        });
        v.check(&mk, p.moves.last().is_none_or(|&m| m < p.np), || {
            format!(
                "every move must be below {key}.Np = {}, got {:?}",
                p.np, p.moves
            )
        });
        v.check(
            &format!("{key}.constraint_substeps"),
            (1..=200).contains(&p.constraint_substeps),
            || format!("must be 1 … 200, got {}", p.constraint_substeps),
        );
        v.check(
            &format!("{key}.constraint_intervals"),
            p.constraint_intervals <= p.np,
            || {
                format!(
                    "must be <= {key}.Np = {}, got {}",
                    p.np, p.constraint_intervals
                )
            },
        );
        v.check(
            &format!("{key}.constraint_intervals"),
            // Saturating: the other checks do not stop this one, and a value near usize::MAX
            // overflowed the product (found by the config_mutate fuzz target).
            p.constraint_intervals
                .saturating_mul(p.constraint_substeps.saturating_sub(1))
                .saturating_add(p.np)
                <= 5000,
            || "more than 5000 constraint points per output".into(),
        );
        let mkey = format!("{key}.q_y_margin");
        v.non_negative(&mkey, p.q_y_margin);
        v.check(
            &mkey,
            // (Unordered bounds are reported as such.)
            b.q_y_min >= b.q_y_max || p.q_y_margin < (b.q_y_max - b.q_y_min) / 2.0,
            || {
                format!(
                    "must leave room between the q_y bounds, got {}",
                    p.q_y_margin
                )
            },
        );
        let tkey = format!("{key}.tau_margin");
        v.non_negative(&tkey, p.tau_margin);
        v.check(
            &tkey,
            b.tau_min >= b.tau_max || p.tau_margin < (b.tau_max - b.tau_min) / 2.0,
            || {
                format!(
                    "must leave room between the tau bounds, got {}",
                    p.tau_margin
                )
            },
        );
        let ykey = format!("{key}.yaw_time_constant");
        v.non_negative(&ykey, p.yaw_time_constant);
        v.check(&ykey, p.yaw_time_constant <= 1.0, || {
            format!(
                "a yaw loop slower than 1 s cannot follow a quick turn, got {}",
                p.yaw_time_constant
            )
        });
        let w = &p.weights;
        let wk = format!("{key}.weights");
        for (k, value) in [
            ("q_y", w.q_y),
            ("tau", w.tau),
            ("omega", w.omega),
            ("jerk", w.jerk),
            ("q_y_terminal", w.q_y_terminal),
            ("tau_terminal", w.tau_terminal),
            ("omega_terminal", w.omega_terminal),
            ("jerk_terminal", w.jerk_terminal),
        ] {
            v.non_negative(&format!("{wk}.{k}"), value);
        }
        // W must be positive definite for the QP's Hessian to be.
        v.positive(&format!("{wk}.delta_theta_ref"), w.delta_theta_ref);
        v.positive(&format!("{wk}.delta_omega_ref"), w.delta_omega_ref);
    }

    /// The optional CST objects and the vendor writes of `[can.<name>]`.
    fn validate_drive_setup(&self, v: &mut Validator, name: &str, d: &CanDrive) {
        if d.interpolation_period {
            let us = self.sync_period_us();
            v.check(
                &format!("can.{name}.interpolation_period"),
                interpolation_time_period(us).is_some(),
                || {
                    format!(
                        "the SYNC period {us} µs (can.control_rate_hz = {}) has no exact form \
                         value × 10^index s with value <= 255 for 0x60C2",
                        self.can.control_rate_hz
                    )
                },
            );
        }
        // Per mille of the rated torque, as the drive takes them.
        let permille = |x: f64| x / d.rated_torque_nm * 1000.0;
        if let Some(t) = d.max_torque_nm {
            let key = format!("can.{name}.max_torque_nm");
            v.positive(&key, t);
            v.check(&key, permille(t).round() <= f64::from(u16::MAX), || {
                format!(
                    "0x6072 holds at most 65535 per mille of can.{name}.rated_torque_nm = {} N·m, \
                     got {t} N·m",
                    d.rated_torque_nm
                )
            });
        }
        if let Some(t) = d.torque_slope_nm_s {
            let key = format!("can.{name}.torque_slope_nm_s");
            v.positive(&key, t);
            v.check(
                &key,
                permille(t).round() >= 1.0 && permille(t).round() <= f64::from(u32::MAX),
                || {
                    format!(
                        "0x6087 holds 1 … 4294967295 per mille of can.{name}.rated_torque_nm = {} \
                         N·m per second, got {t} N·m/s",
                        d.rated_torque_nm
                    )
                },
            );
        }
        for (k, w) in d.sdo.iter().enumerate() {
            let key = format!("can.{name}.sdo[{k}]");
            v.check(
                &format!("{key}.index"),
                (0x1000..=0x9FFF).contains(&w.index),
                || {
                    format!(
                        "must be an object of the communication (0x1000 … 0x1FFF), manufacturer \
                         (0x2000 … 0x5FFF) or device profile (0x6000 … 0x9FFF) area, got {:#06x}",
                        w.index
                    )
                },
            );
            if let Some(why) = porter_drive_object(w.index) {
                v.check(&format!("{key}.index"), false, || {
                    format!("{:#06x} is porter's own: {why}", w.index)
                });
            }
            let (lo, hi) = w.data_type.range();
            v.check(
                &format!("{key}.value"),
                (lo..=hi).contains(&w.value),
                || {
                    format!(
                        "must fit type = \"{}\" ({lo} … {hi}), got {}",
                        w.data_type.name(),
                        w.value
                    )
                },
            );
        }
    }

    fn validate_can(&self, v: &mut Validator) {
        let c = &self.can;
        v.check(
            "can.interface",
            !c.interface.is_empty() && c.interface.len() < 16,
            || {
                format!(
                    "must be an interface name of 1..15 bytes, got {:?}",
                    c.interface
                )
            },
        );
        v.check("can.bitrate", c.bitrate > 0, || "must be > 0".into());
        v.positive("can.control_rate_hz", c.control_rate_hz);
        v.check("can.control_rate_hz", c.control_rate_hz <= 10_000.0, || {
            format!("must be <= 10000, got {}", c.control_rate_hz)
        });
        let period_us = 1e6 / c.control_rate_hz;
        v.check(
            "can.control_rate_hz",
            (period_us - period_us.round()).abs() < 1e-6,
            || {
                format!(
                    "the SYNC period 1/{} s must be a whole number of µs",
                    c.control_rate_hz
                )
            },
        );
        v.positive("can.drive_status_rate_hz", c.drive_status_rate_hz);
        v.check(
            "can.drive_status_rate_hz",
            c.drive_status_rate_hz <= c.control_rate_hz,
            || format!("must be <= can.control_rate_hz = {}", c.control_rate_hz),
        );
        let nodes = [
            ("can.master_node_id", c.master_node_id),
            ("can.wheel_left.node_id", c.wheel_left.node_id),
            ("can.wheel_right.node_id", c.wheel_right.node_id),
            ("can.posture.node_id", c.posture.node_id),
            ("can.imu.node_id", c.imu.node_id),
        ];
        for (i, (key, id)) in nodes.iter().enumerate() {
            v.check(key, (1..=127).contains(id), || {
                format!("a CANopen node id is 1..=127, got {id}")
            });
            if let Some((other, _)) = nodes[..i].iter().find(|(_, o)| o == id) {
                v.check(key, false, || {
                    format!("node id {id} is already used by {other}")
                });
            }
        }
        for (name, d) in [
            ("wheel_left", &c.wheel_left),
            ("wheel_right", &c.wheel_right),
            ("posture", &c.posture),
        ] {
            v.positive(&format!("can.{name}.rated_torque_nm"), d.rated_torque_nm);
            v.check(
                &format!("can.{name}.rated_torque_nm"),
                d.rated_torque_nm * 1000.0 <= u32::MAX as f64,
                || "too large for 0x6076 (mN·m in 32 bits)".into(),
            );
            v.check(
                &format!("can.{name}.counts_per_rev"),
                d.counts_per_rev > 0,
                || "must be > 0".into(),
            );
            self.validate_drive_setup(v, name, d);
        }
        // The MPC's torque bound must be reachable by the posture drive.
        v.check(
            "can.posture.rated_torque_nm",
            c.posture.rated_torque_nm
                >= self
                    .mpc
                    .bounds
                    .tau_max
                    .abs()
                    .max(self.mpc.bounds.tau_min.abs()),
            || {
                format!(
                    "must cover the MPC's torque bound ±{} N·m (mpc.bounds), got {}",
                    self.mpc.bounds.tau_max, c.posture.rated_torque_nm
                )
            },
        );
        v.positive("can.imu.rate_lsb_rad_s", c.imu.rate_lsb_rad_s);
        v.positive("can.imu.accel_lsb_m_s2", c.imu.accel_lsb_m_s2);
        for (key, x) in [
            ("can.master_heartbeat_ms", c.master_heartbeat_ms as u32),
            ("can.node_heartbeat_ms", c.node_heartbeat_ms as u32),
            ("can.node_heartbeat_timeout_ms", c.node_heartbeat_timeout_ms),
            (
                "can.drive_heartbeat_consumer_ms",
                c.drive_heartbeat_consumer_ms as u32,
            ),
            ("can.drive_rpdo_timeout_ms", c.drive_rpdo_timeout_ms as u32),
            ("can.command_stale_cycles", c.command_stale_cycles),
            ("can.tpdo_missing_cycles", c.tpdo_missing_cycles),
            ("can.bootup_wait_ms", c.bootup_wait_ms),
            ("can.sdo_timeout_ms", c.sdo_timeout_ms),
            ("can.boot_timeout_ms", c.boot_timeout_ms),
            (
                "can.fault_reset_timeout_cycles",
                c.fault_reset_timeout_cycles,
            ),
        ] {
            v.check(key, x > 0, || "must be > 0".into());
        }
        v.check(
            "can.drive_heartbeat_consumer_ms",
            c.drive_heartbeat_consumer_ms > c.master_heartbeat_ms,
            || {
                format!(
                    "must exceed can.master_heartbeat_ms = {} (the drives would time out between heartbeats)",
                    c.master_heartbeat_ms
                )
            },
        );
        v.check(
            "can.node_heartbeat_timeout_ms",
            c.node_heartbeat_timeout_ms > c.node_heartbeat_ms as u32,
            || {
                format!(
                    "must exceed can.node_heartbeat_ms = {}",
                    c.node_heartbeat_ms
                )
            },
        );
        v.check(
            "can.drive_rpdo_timeout_ms",
            c.drive_rpdo_timeout_ms as f64 * 1e3 >= 2.0 * period_us,
            || {
                format!(
                    "must cover at least two SYNC periods ({} µs each)",
                    period_us
                )
            },
        );
    }

    /// SYNC period [µs] (validated to be whole).
    pub fn sync_period_us(&self) -> u32 {
        (1e6 / self.can.control_rate_hz).round() as u32
    }

    /// Samples of plant integration per MPC period of the active preset (validated to be
    /// whole).
    pub fn plant_steps_per_sample(&self) -> usize {
        (self.mpc.ts() / self.scenario.plant_dt).round() as usize
    }
}

fn one_line(s: &str) -> String {
    s.split_whitespace().collect::<Vec<_>>().join(" ")
}

/// Collects the first failure with its key path.
#[derive(Default)]
struct Validator {
    first: Option<(String, String)>,
}

impl Validator {
    fn check(&mut self, key: &str, ok: bool, reason: impl FnOnce() -> String) {
        if !ok && self.first.is_none() {
            self.first = Some((key.to_owned(), reason()));
        }
    }
    fn finite(&mut self, key: &str, x: f64) {
        self.check(key, x.is_finite(), || {
            format!("must be a finite number, got {x}")
        });
    }
    fn positive(&mut self, key: &str, x: f64) {
        self.finite(key, x);
        self.check(key, x > 0.0, || format!("must be > 0, got {x}"));
    }
    /// Finite and >= 1 (a count of periods or samples).
    fn at_least_one(&mut self, key: &str, x: f64) {
        self.finite(key, x);
        self.check(key, x >= 1.0, || format!("must be >= 1, got {x}"));
    }
    fn non_negative(&mut self, key: &str, x: f64) {
        self.finite(key, x);
        self.check(key, x >= 0.0, || format!("must be >= 0, got {x}"));
    }
    fn ordered(&mut self, table: &str, lo_key: &str, lo: f64, hi_key: &str, hi: f64) {
        self.finite(&format!("{table}.{lo_key}"), lo);
        self.finite(&format!("{table}.{hi_key}"), hi);
        self.check(&format!("{table}.{lo_key}"), lo < hi, || {
            format!("must be < {table}.{hi_key} = {hi}, got {lo}")
        });
    }
    fn finish(self) -> Result<(), (String, String)> {
        match self.first {
            None => Ok(()),
            Some(e) => Err(e),
        }
    }
}

/// Which file a binary reads when `--config` is not given, and why (logged by the binaries).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DefaultConfigPath {
    pub path: PathBuf,
    pub source: DefaultSource,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DefaultSource {
    /// `PORTER_CONFIG` environment variable.
    Env,
    /// A checkout: `config/porter.toml` found above the current directory or the executable.
    Checkout,
    /// An installed robot PC.
    Installed,
}

impl fmt::Display for DefaultSource {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            DefaultSource::Env => "PORTER_CONFIG",
            DefaultSource::Checkout => "checkout",
            DefaultSource::Installed => "installed",
        })
    }
}

/// `PORTER_CONFIG` if set; else `config/porter.toml` of the checkout this runs in (searched
/// upwards from the current directory, then from the executable); else [`INSTALLED_CONFIG`].
pub fn default_config_path() -> DefaultConfigPath {
    if let Some(p) = std::env::var_os("PORTER_CONFIG") {
        return DefaultConfigPath {
            path: PathBuf::from(p),
            source: DefaultSource::Env,
        };
    }
    let starts = [
        std::env::current_dir().ok(),
        std::env::current_exe()
            .ok()
            .and_then(|e| e.parent().map(Path::to_owned)),
    ];
    for start in starts.into_iter().flatten() {
        for dir in start.ancestors() {
            let candidate = dir.join(CHECKOUT_CONFIG);
            if candidate.is_file() && dir.join("Cargo.toml").is_file() {
                return DefaultConfigPath {
                    path: candidate,
                    source: DefaultSource::Checkout,
                };
            }
        }
    }
    DefaultConfigPath {
        path: PathBuf::from(INSTALLED_CONFIG),
        source: DefaultSource::Installed,
    }
}

/// Loads `explicit` if given, else the [`default_config_path`].
pub fn load(explicit: Option<&Path>) -> Result<(Config, PathBuf), ConfigError> {
    let path = match explicit {
        Some(p) => p.to_owned(),
        None => default_config_path().path,
    };
    Config::load(&path).map(|c| (c, path))
}
