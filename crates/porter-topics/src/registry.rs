//! The one registry of porter's IPC services (openpilot's `services.py`, in Rust).
//!
//! [`TOPICS`] lists every service once: name, payload type and size, nominal rate, the one
//! publishing process, the staleness policy and the QoS. The typed constants ([`SENSOR_FRAME`],
//! ...) open ports; [`visit_topics`] walks every entry with its payload type for code that
//! handles all topics generically (watchdog, status CLI, recorder). Nothing else repeats the list;
//! `docs/topics.md` mirrors it and a test keeps the two equal.

use core::marker::PhantomData;
use core::time::Duration;

use crate::Payload;
use crate::payloads::{
    ActuatorCommand, DriveStatus, MotionCommand, MpcReference, PlantTruth, SafetyResetRequest,
    SafetyState, SensorFrame, SimPayload, StateEstimate,
};

/// Names of the porter processes, as iceoryx2 node names and as [`TopicSpec::publisher`].
pub mod process {
    /// The only process on the CAN bus.
    pub const CANIO: &str = "canio";
    /// State estimator.
    pub const ESTIMATOR: &str = "estimator";
    /// MPC reference generator.
    pub const MPC: &str = "mpc";
    /// Inner loops.
    pub const CONTROL: &str = "control";
    /// Liveness and safety policy.
    pub const WATCHDOG: &str = "watchdog";
    /// Status CLI (publishes only the explicit safety reset).
    pub const STATUS: &str = "status";
    /// The upper "follow the human" layer, or whatever stands in for it (the simulator's
    /// scenario, a teleop tool) by opening a node of this name.
    pub const MOTION: &str = "motion";
    /// The simulator (drives and IMU on a vcan; publishes only the plant's true state).
    pub const SIM: &str = "sim";
    /// The recorder (porter-record: every topic into a file).
    pub const RECORD: &str = "record";
    /// Every process name, in the order of the process table ([`crate::PROCESSES`]).
    pub const ALL: [&str; crate::PROCESSES.len()] = {
        let mut out = [""; crate::PROCESSES.len()];
        let mut i = 0;
        while i < out.len() {
            out[i] = crate::PROCESSES[i].name;
            i += 1;
        }
        out
    };
}

/// Nominal publishing rate of a topic.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Rate {
    /// The configured control (SYNC) rate, default [`Rates::DEFAULT_CONTROL_HZ`].
    Control,
    /// The configured MPC rate 1/Ts, default [`Rates::DEFAULT_MPC_HZ`].
    Mpc,
    /// A fixed rate, Hz.
    Fixed(f64),
    /// Sent on demand (an operator action): no nominal rate, never stale.
    OnDemand,
}

/// The configured rates that [`Rate::Control`] and [`Rate::Mpc`] resolve to.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rates {
    /// Control (SYNC) rate, Hz.
    pub control_hz: f64,
    /// MPC rate 1/Ts, Hz.
    pub mpc_hz: f64,
}

impl Rates {
    /// Default control rate, Hz.
    pub const DEFAULT_CONTROL_HZ: f64 = 500.0;
    /// Default MPC rate (Ts = 80 ms), Hz.
    pub const DEFAULT_MPC_HZ: f64 = 12.5;
    /// The defaults.
    pub const DEFAULT: Rates = Rates {
        control_hz: Self::DEFAULT_CONTROL_HZ,
        mpc_hz: Self::DEFAULT_MPC_HZ,
    };

    /// From the configured control rate (Hz) and MPC sampling period Ts (s).
    pub fn new(control_hz: f64, mpc_period_s: f64) -> Self {
        Self {
            control_hz,
            mpc_hz: 1.0 / mpc_period_s,
        }
    }
}

impl Default for Rates {
    fn default() -> Self {
        Self::DEFAULT
    }
}

/// Service QoS, the same for every process that opens the topic (iceoryx2 refuses to open a
/// service whose settings are below what the opener asks for).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Qos {
    /// Samples a late subscriber receives on connecting (delivered by the publisher's next send
    /// or `update_connections`).
    pub history: usize,
    /// Samples a subscriber buffers before the oldest is overwritten (safe overflow: the
    /// publisher never blocks).
    pub subscriber_buffer: usize,
    /// Subscribers at most (status, watchdog, recorder, the consumers, tests).
    pub max_subscribers: usize,
}

impl Qos {
    /// Control-rate streams: history 1, 128 samples (256 ms at 500 Hz) of slack per subscriber:
    /// a recorder or a consumer stalled by the scheduler (stalls of 180 ms are seen in an
    /// emulated guest) loses nothing.
    pub const STREAM: Qos = Qos {
        history: 1,
        subscriber_buffer: 128,
        max_subscribers: 16,
    };
    /// Low-rate state: history 1, 8 samples buffered.
    pub const STATE: Qos = Qos {
        history: 1,
        subscriber_buffer: 8,
        max_subscribers: 16,
    };
    /// Requests: no history (a restarted consumer must not replay an old request).
    pub const REQUEST: Qos = Qos {
        history: 0,
        subscriber_buffer: 8,
        max_subscribers: 16,
    };
}

/// One registry entry.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TopicSpec {
    /// The registry constant's name (`SENSOR_FRAME`).
    pub key: &'static str,
    /// iceoryx2 service name of both the publish-subscribe and the event service.
    pub name: &'static str,
    /// [`Payload::TYPE_NAME`] of the payload.
    pub payload_type: &'static str,
    /// `size_of` the payload, bytes.
    pub payload_size: usize,
    /// `align_of` the payload, bytes.
    pub payload_align: usize,
    /// The one process that publishes it.
    pub publisher: &'static str,
    /// Nominal rate.
    pub rate: Rate,
    /// Stale after this many nominal periods without a sample (`None`: never stale).
    pub stale_after_periods: Option<u32>,
    /// QoS.
    pub qos: Qos,
    /// One line on what it carries.
    pub description: &'static str,
}

impl TopicSpec {
    /// Nominal rate in Hz under `rates` (`None` for on-demand topics).
    pub fn rate_hz(&self, rates: &Rates) -> Option<f64> {
        match self.rate {
            Rate::Control => Some(rates.control_hz),
            Rate::Mpc => Some(rates.mpc_hz),
            Rate::Fixed(hz) => Some(hz),
            Rate::OnDemand => None,
        }
    }

    /// Nominal period under `rates`.
    pub fn period(&self, rates: &Rates) -> Option<Duration> {
        self.rate_hz(rates)
            .map(|hz| Duration::from_secs_f64(1.0 / hz))
    }

    /// How long without a sample until the topic counts as stale: the watchdog's deadline and
    /// the WaitSet deadline a consumer attaches. `None` for topics that are never stale.
    pub fn stale_after(&self, rates: &Rates) -> Option<Duration> {
        let periods = self.stale_after_periods?;
        self.period(rates).map(|p| p * periods)
    }

    /// [`TopicSpec::stale_after`], but never shorter than `floor` (`watchdog.deadline_floor`):
    /// the deadline the watchdog judges a topic by, and canio and control the safety state.
    pub fn stale_after_at_least(&self, rates: &Rates, floor: Duration) -> Option<Duration> {
        self.stale_after(rates).map(|d| d.max(floor))
    }
}

/// A registry entry with its payload type: what the port helpers take.
pub struct Topic<T> {
    spec: TopicSpec,
    _payload: PhantomData<fn() -> T>,
}

impl<T> Clone for Topic<T> {
    fn clone(&self) -> Self {
        *self
    }
}
impl<T> Copy for Topic<T> {}

impl<T> core::fmt::Debug for Topic<T> {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_tuple("Topic").field(&self.spec.name).finish()
    }
}

impl<T: Payload> Topic<T> {
    /// A topic with an explicit spec. The registry uses it; tests and benches may build ad-hoc
    /// topics with it (they are not in [`TOPICS`] and no porter process opens them).
    pub const fn new(
        key: &'static str,
        name: &'static str,
        publisher: &'static str,
        rate: Rate,
        stale_after_periods: Option<u32>,
        qos: Qos,
        description: &'static str,
    ) -> Self {
        Self {
            spec: TopicSpec {
                key,
                name,
                payload_type: T::TYPE_NAME,
                payload_size: core::mem::size_of::<T>(),
                payload_align: core::mem::align_of::<T>(),
                publisher,
                rate,
                stale_after_periods,
                qos,
                description,
            },
            _payload: PhantomData,
        }
    }

    /// The same topic under another service name (ad-hoc topics for tests and benches).
    pub const fn renamed(self, name: &'static str) -> Self {
        let mut spec = self.spec;
        spec.name = name;
        Self {
            spec,
            _payload: PhantomData,
        }
    }
}

impl<T> Topic<T> {
    /// The registry entry.
    pub const fn spec(&self) -> &TopicSpec {
        &self.spec
    }

    /// The service name.
    pub const fn name(&self) -> &'static str {
        self.spec.name
    }
}

/// Something that wants to handle every registry topic with its payload type.
pub trait TopicVisitor {
    /// Called once per registry entry, in registry order.
    fn visit<T: Payload>(&mut self, topic: Topic<T>);
}

macro_rules! registry {
    ($(
        $(#[$doc:meta])*
        $key:ident: $ty:ty {
            name: $name:literal,
            publisher: $publisher:expr,
            rate: $rate:expr,
            stale_after_periods: $stale:expr,
            qos: $qos:expr,
            description: $description:literal $(,)?
        }
    )+) => {
        $(
            $(#[$doc])*
            pub const $key: Topic<$ty> = Topic::new(
                stringify!($key), $name, $publisher, $rate, $stale, $qos, $description,
            );
        )+

        /// Every porter service, in registry order.
        pub const TOPICS: &[TopicSpec] = &[ $( *$key.spec(), )+ ];

        /// Calls `visitor` for every registry entry, in registry order, with its payload type.
        pub fn visit_topics<V: TopicVisitor>(visitor: &mut V) {
            $( visitor.visit($key); )+
        }
    };
}

registry! {
    /// Everything canio received in one SYNC cycle.
    SENSOR_FRAME: SensorFrame {
        name: "porter/sensor_frame",
        publisher: process::CANIO,
        rate: Rate::Control,
        stale_after_periods: Some(5),
        qos: Qos::STREAM,
        description: "drive feedback, IMU, missing-PDO mask of one SYNC cycle",
    }
    /// canio's view of the CANopen network.
    DRIVE_STATUS: DriveStatus {
        name: "porter/drive_status",
        publisher: process::CANIO,
        rate: Rate::Fixed(50.0),
        stale_after_periods: Some(5),
        qos: Qos::STATE,
        description: "NMT / CiA 402 state, EMCY, heartbeat per node; bus counters, phase",
    }
    /// Torque set-points for the drives.
    ACTUATOR_COMMAND: ActuatorCommand {
        name: "porter/actuator_command",
        publisher: process::CONTROL,
        rate: Rate::Control,
        stale_after_periods: Some(5),
        qos: Qos::STREAM,
        description: "wheel L/R and posture torque, enable, fault-reset request",
    }
    /// The estimator's state.
    STATE_ESTIMATE: StateEstimate {
        name: "porter/state_estimate",
        publisher: process::ESTIMATOR,
        rate: Rate::Control,
        stale_after_periods: Some(5),
        qos: Qos::STREAM,
        description: "v, omega, pitch, roll, q_y, tau, payload mass, validity",
    }
    /// The MPC's references.
    MPC_REFERENCE: MpcReference {
        name: "porter/mpc_reference",
        publisher: process::MPC,
        rate: Rate::Mpc,
        stale_after_periods: Some(3),
        qos: Qos::STATE,
        description: "theta_ref, omega_ref, predicted peaks, solver status, fallback",
    }
    /// The upper layer's travel speed and turn-rate target.
    MOTION_COMMAND: MotionCommand {
        name: "porter/motion_command",
        publisher: process::MOTION,
        rate: Rate::Fixed(20.0),
        stale_after_periods: Some(5),
        qos: Qos::STATE,
        description: "v_ref, omega_refc",
    }
    /// The watchdog's safety level.
    SAFETY_STATE: SafetyState {
        name: "porter/safety_state",
        publisher: process::WATCHDOG,
        rate: Rate::Fixed(100.0),
        stale_after_periods: Some(5),
        qos: Qos::STATE,
        description: "level, reason code and text, since, reset count",
    }
    /// The operator's explicit reset.
    SAFETY_RESET_REQUEST: SafetyResetRequest {
        name: "porter/safety_reset_request",
        publisher: process::STATUS,
        rate: Rate::OnDemand,
        stale_after_periods: None,
        qos: Qos::REQUEST,
        description: "explicit reset out of EMERGENCY",
    }
    /// The simulated robot's true state (simulation only; a real robot has no such topic).
    SIM_TRUTH: PlantTruth {
        name: "porter/sim/truth",
        publisher: process::SIM,
        rate: Rate::Control,
        stale_after_periods: Some(5),
        qos: Qos::STREAM,
        description: "true v, omega, pitch, roll, q_y by (3), torques, bag, tip-over (simulation only)",
    }
    /// The scenario player's bag for the simulated robot (simulation only).
    SIM_PAYLOAD: SimPayload {
        name: "porter/sim/payload",
        publisher: process::MOTION,
        rate: Rate::OnDemand,
        stale_after_periods: None,
        qos: Qos::REQUEST,
        description: "a bag put into the simulated robot's basket or taken out (simulation only)",
    }
}

/// The registry as the Markdown table of `docs/topics.md` (default rates); a test checks the
/// document contains it verbatim. `porter-topics-peer topics` prints it.
pub fn markdown_table() -> String {
    use core::fmt::Write;
    let rates = Rates::DEFAULT;
    let mut s = String::from(
        "| service | payload type | size B | rate | stale after | publisher | history / buffer |\n\
         |---|---|---|---|---|---|---|\n",
    );
    for t in TOPICS {
        let rate = match t.rate {
            Rate::Control => format!("control ({} Hz)", rates.control_hz),
            Rate::Mpc => format!("1/Ts ({} Hz)", rates.mpc_hz),
            Rate::Fixed(hz) => format!("{hz} Hz"),
            Rate::OnDemand => "on demand".to_owned(),
        };
        let stale = match (t.stale_after_periods, t.stale_after(&rates)) {
            (Some(n), Some(d)) => format!("{n} periods ({} ms)", d.as_millis()),
            _ => "never".to_owned(),
        };
        let _ = writeln!(
            s,
            "| `{}` | `{}` | {} | {} | {} | {} | {} / {} |",
            t.name,
            t.payload_type,
            t.payload_size,
            rate,
            stale,
            t.publisher,
            t.qos.history,
            t.qos.subscriber_buffer
        );
    }
    s
}

/// The registry entry with this service name.
pub fn find_topic(name: &str) -> Option<&'static TopicSpec> {
    TOPICS.iter().find(|t| t.name == name)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::HashSet;

    #[test]
    fn names_unique_and_valid() {
        let mut names = HashSet::new();
        let mut keys = HashSet::new();
        for t in TOPICS {
            assert!(names.insert(t.name), "duplicate service name {}", t.name);
            assert!(keys.insert(t.key), "duplicate key {}", t.key);
            assert!(t.name.starts_with("porter/"), "{}", t.name);
            assert!(
                t.name[7..]
                    .bytes()
                    .all(|b| b.is_ascii_lowercase() || b == b'_' || b == b'/'),
                "{}",
                t.name
            );
            iceoryx2::prelude::ServiceName::new(t.name).expect("valid iceoryx2 service name");
            assert_eq!(find_topic(t.name), Some(t));
        }
    }

    #[test]
    fn every_payload_type_appears_once() {
        let mut types = HashSet::new();
        for t in TOPICS {
            assert!(
                types.insert(t.payload_type),
                "{} used twice",
                t.payload_type
            );
            assert!(t.payload_size > 0 && t.payload_size.is_multiple_of(t.payload_align));
        }
        assert_eq!(types.len(), 10);
    }

    #[test]
    fn rates_positive_and_deadlines_sane() {
        for rates in [Rates::DEFAULT, Rates::new(1000.0, 0.04)] {
            for t in TOPICS {
                match t.rate_hz(&rates) {
                    Some(hz) => {
                        assert!(hz.is_finite() && hz > 0.0, "{}: {hz}", t.name);
                        let stale = t.stale_after(&rates).expect("periodic topics go stale");
                        assert!(stale > t.period(&rates).unwrap(), "{}", t.name);
                        assert!(stale <= Duration::from_millis(500), "{}: {stale:?}", t.name);
                    }
                    None => {
                        assert_eq!(t.rate, Rate::OnDemand);
                        assert_eq!(t.stale_after(&rates), None);
                        assert_eq!(t.qos.history, 0, "requests keep no history");
                    }
                }
            }
        }
        assert_eq!(
            SENSOR_FRAME.spec().stale_after(&Rates::DEFAULT),
            Some(Duration::from_millis(10))
        );
        assert_eq!(
            MPC_REFERENCE.spec().stale_after(&Rates::DEFAULT),
            Some(Duration::from_millis(240))
        );
    }

    #[test]
    fn publishers_are_known_processes_and_qos_fits() {
        for t in TOPICS {
            assert!(
                process::ALL.contains(&t.publisher),
                "{}: {}",
                t.name,
                t.publisher
            );
            assert!(t.qos.subscriber_buffer >= 1 && t.qos.max_subscribers >= 4);
        }
    }

    #[test]
    fn docs_topics_md_lists_the_registry() {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../../docs/topics.md");
        let doc = std::fs::read_to_string(path).expect("docs/topics.md");
        let table = markdown_table();
        assert!(
            doc.contains(&table),
            "docs/topics.md does not contain the registry table; paste the output of \
             `porter-topics-peer topics`:\n{table}"
        );
        for t in TOPICS {
            assert_eq!(
                doc.matches(&format!("| `{}` |", t.name)).count(),
                1,
                "{}",
                t.name
            );
        }
    }

    #[test]
    fn visitor_sees_the_table_in_order() {
        struct Collect(Vec<(&'static str, &'static str)>);
        impl TopicVisitor for Collect {
            fn visit<T: Payload>(&mut self, topic: Topic<T>) {
                assert_eq!(topic.spec().payload_type, T::TYPE_NAME);
                self.0.push((topic.name(), T::TYPE_NAME));
            }
        }
        let mut c = Collect(Vec::new());
        visit_topics(&mut c);
        let table: Vec<_> = TOPICS.iter().map(|t| (t.name, t.payload_type)).collect();
        assert_eq!(c.0, table);
    }
}
