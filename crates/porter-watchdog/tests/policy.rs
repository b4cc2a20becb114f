//! The safety policy against hand-built inputs in simulated time: every cause → its level and
//! reason at its deadline, the recovery rules, the EMERGENCY latch and the reset, the
//! watchdog's own stall, and no allocation per tick.

use porter_config::Config;
use porter_topics::testing::CountingAlloc;
use porter_topics::{
    Cia402State, DriveStatus, FallbackKind, Header, MpcReference, NodeRole, PayloadStatus,
    SafetyLevel, SafetyReason, SafetyResetRequest, SensorFrame, StateEstimate, TOPICS,
    estimate_valid, missing,
};
use porter_watchdog::{
    ESTIMATE_RULE, PROCESS_RULES, ProcessScan, RULES, ResetOutcome, Settings, UNWATCHED, Watchdog,
    rule_index,
};

#[global_allocator]
static GLOBAL: CountingAlloc = CountingAlloc::new();

const MS: u64 = 1_000_000;
const T0: u64 = 1_000 * MS;

fn cfg() -> Config {
    Config::shipped().expect("config/porter.toml")
}

fn header(seq: u64, stamp_ns: u64) -> Header {
    Header {
        stamp_ns,
        seq,
        valid: 1,
        ..Header::default()
    }
}

/// Publishes every watched topic at its nominal rate into the policy, in 1 ms steps, and ticks
/// at the safety rate; each topic can be stopped or made invalid.
struct Feed {
    wd: Watchdog,
    now: u64,
    seq: [u64; RULES.len()],
    next_ns: [u64; RULES.len()],
    period_ns: [u64; RULES.len()],
    stopped: [bool; RULES.len()],
    next_tick: u64,
    estimate: StateEstimate,
    drive: DriveStatus,
    sensor: SensorFrame,
    reference: MpcReference,
    log: Vec<(u64, SafetyLevel, SafetyReason)>,
}

impl Feed {
    fn new() -> Feed {
        Self::with(Settings::from_config(&cfg()))
    }

    fn with(s: Settings) -> Feed {
        let period_ns = s.nominal_hz.map(|hz| (1e9 / hz).round() as u64);
        let mut drive = DriveStatus::default();
        for role in [NodeRole::WheelLeft, NodeRole::WheelRight, NodeRole::Posture] {
            drive
                .node_mut(role)
                .set_cia402(Cia402State::OperationEnabled);
        }
        let mut reference = MpcReference::default();
        reference.set_fallback(FallbackKind::None);
        Feed {
            wd: Watchdog::new(s),
            now: T0,
            seq: [0; RULES.len()],
            next_ns: [T0; RULES.len()],
            period_ns,
            stopped: [false; RULES.len()],
            next_tick: T0,
            estimate: StateEstimate {
                validity: estimate_valid::REQUIRED,
                ..StateEstimate::default()
            },
            drive,
            sensor: SensorFrame::default(),
            reference,
            log: Vec::new(),
        }
    }

    fn idx(name: &str) -> usize {
        rule_index(name).unwrap()
    }

    fn stop(&mut self, name: &str, stopped: bool) {
        let i = Self::idx(name);
        self.stopped[i] = stopped;
        if !stopped {
            self.next_ns[i] = self.now;
        }
    }

    /// Runs for `ms` milliseconds.
    fn run(&mut self, ms: u64) {
        let end = self.now + ms * MS;
        while self.now < end {
            self.now += MS;
            let now = self.now;
            for (i, rule) in RULES.iter().enumerate() {
                if self.stopped[i] || now < self.next_ns[i] {
                    continue;
                }
                self.next_ns[i] += self.period_ns[i];
                self.seq[i] += 1;
                let h = header(self.seq[i], now);
                let name = rule.spec.name;
                match name {
                    "porter/state_estimate" => {
                        let mut e = self.estimate;
                        e.header = h;
                        self.wd.on_estimate(now, &e);
                    }
                    "porter/sensor_frame" => {
                        self.wd.on_header(now, i, &h);
                        self.wd.on_sensor_frame(now, &self.sensor);
                    }
                    "porter/drive_status" => {
                        self.wd.on_header(now, i, &h);
                        self.wd.on_drive_status(now, &self.drive);
                    }
                    "porter/mpc_reference" => {
                        let mut r = self.reference;
                        r.header = h;
                        self.wd.on_header(now, i, &h);
                        self.wd.on_mpc_reference(now, &r);
                    }
                    _ => self.wd.on_header(now, i, &h),
                }
            }
            if now >= self.next_tick {
                self.next_tick += self.wd.settings().tick_ns;
                let (s, t) = self.wd.tick(now);
                if t.is_some() {
                    self.log.push((now, s.level(), s.reason().unwrap()));
                }
            }
        }
    }

    fn level(&self) -> SafetyLevel {
        self.wd.state().level()
    }

    fn reason(&self) -> SafetyReason {
        self.wd.state().reason().unwrap()
    }

    /// Runs until the level is `level` (at most `max_ms`); the time it took [ms].
    fn until(&mut self, level: SafetyLevel, max_ms: u64) -> Option<u64> {
        let t0 = self.now;
        for _ in 0..max_ms {
            if self.level() == level {
                return Some((self.now - t0) / MS);
            }
            self.run(1);
        }
        (self.level() == level).then_some((self.now - t0) / MS)
    }

    fn reset(&mut self) -> Option<ResetOutcome> {
        let r = SafetyResetRequest {
            header: header(1, self.now),
            request_id: 7,
        };
        self.wd.on_reset(self.now, &r);
        self.run(self.wd.settings().tick_ns / MS + 1);
        self.wd.take_reset_outcome()
    }

    fn started() -> Feed {
        let mut f = Feed::new();
        f.run(1000);
        assert_eq!(f.level(), SafetyLevel::Ok, "{:?}", f.wd.state());
        f
    }
}

fn deadline_ms(name: &str) -> u64 {
    Settings::from_config(&cfg()).deadline_ns[rule_index(name).unwrap()] / MS
}

#[test]
fn every_registry_topic_is_watched_or_excused() {
    for t in TOPICS {
        let watched = RULES.iter().any(|r| r.spec.name == t.name);
        let excused = UNWATCHED.iter().any(|(n, _)| *n == t.name);
        assert!(
            watched ^ excused,
            "{}: watched {watched}, excused {excused}",
            t.name
        );
    }
    assert_eq!(RULES[ESTIMATE_RULE].spec.name, "porter/state_estimate");
    // Deadlines: the registry's (5 periods at 500 Hz = 10 ms; 3 Ts = 240 ms) plus one tick.
    assert_eq!(deadline_ms("porter/state_estimate"), 20);
    assert_eq!(deadline_ms("porter/mpc_reference"), 250);
    assert_eq!(deadline_ms("porter/motion_command"), 260);
}

#[test]
fn startup_is_safe_stop_until_every_topic_arrived() {
    let mut f = Feed::new();
    f.stop("porter/motion_command", true);
    f.run(300);
    assert_eq!(f.level(), SafetyLevel::SafeStop);
    assert_eq!(f.reason(), SafetyReason::Startup);
    assert_eq!(
        f.wd.state().reason_text(),
        "waiting for porter/motion_command"
    );
    f.stop("porter/motion_command", false);
    // Recovery waits recover_after (0.5 s) with every topic present.
    let t = f.until(SafetyLevel::Ok, 2000).expect("OK");
    assert!((500..=520).contains(&t), "{t} ms");
}

#[test]
fn before_the_first_ok_nothing_is_worse_than_safe_stop() {
    let mut f = Feed::new();
    f.run(300);
    assert!(!f.wd.armed());
    // The estimator pauses while the stack is still coming up (canio booting the nodes).
    f.stop("porter/state_estimate", true);
    f.run(200);
    assert_eq!(f.level(), SafetyLevel::SafeStop);
    assert_eq!(f.reason(), SafetyReason::EstimatorStale);
    assert!(!f.wd.latched());
    f.stop("porter/state_estimate", false);
    f.until(SafetyLevel::Ok, 2000).unwrap();
    assert!(f.wd.armed());
    f.stop("porter/state_estimate", true);
    f.until(SafetyLevel::Emergency, 1000).unwrap();
    assert!(f.wd.latched());
}

/// canio killed: its frames and status stop, and the estimate with them (the estimator runs on
/// the frames), so both are past their deadline in one tick. The report names the cause
/// upstream, not the estimate it starved (measured on the rig: the estimate was named).
#[test]
fn a_starved_chain_reports_its_upstream_cause() {
    let mut f = Feed::started();
    for name in [
        "porter/sensor_frame",
        "porter/drive_status",
        "porter/state_estimate",
        "porter/actuator_command",
    ] {
        f.stop(name, true);
    }
    f.until(SafetyLevel::Emergency, 1000).expect("EMERGENCY");
    assert_eq!(f.reason(), SafetyReason::CanioStale);
    assert!(
        f.wd.state()
            .reason_text()
            .starts_with("porter/sensor_frame: no sample for"),
        "{}",
        f.wd.state().reason_text()
    );
    // The estimator dead and control with it: the estimate is named.
    let mut f = Feed::started();
    f.stop("porter/state_estimate", true);
    f.stop("porter/actuator_command", true);
    f.until(SafetyLevel::Emergency, 1000).expect("EMERGENCY");
    assert_eq!(f.reason(), SafetyReason::EstimatorStale);
}

#[test]
fn estimator_loss_is_emergency_at_its_deadline_and_latched_until_reset() {
    let mut f = Feed::started();
    f.stop("porter/state_estimate", true);
    let t = f.until(SafetyLevel::Emergency, 1000).expect("EMERGENCY");
    // Deadline 20 ms, ticks every 10 ms.
    assert!((20..=32).contains(&t), "{t} ms");
    assert_eq!(f.reason(), SafetyReason::EstimatorStale);
    assert!(
        f.wd.state()
            .reason_text()
            .starts_with("porter/state_estimate: no sample for"),
        "{}",
        f.wd.state().reason_text()
    );
    // Refused while the cause lasts.
    assert_eq!(f.reset(), Some(ResetOutcome::Refused));
    assert!(
        f.wd.refusal_text()
            .starts_with("porter/state_estimate: no sample for")
    );
    assert_eq!(f.level(), SafetyLevel::Emergency);
    // The cause gone: still latched.
    f.stop("porter/state_estimate", false);
    f.run(2000);
    assert_eq!(f.level(), SafetyLevel::Emergency);
    assert_eq!(f.wd.state().reset_count, 0);
    assert_eq!(f.reset(), Some(ResetOutcome::Accepted { reset_count: 1 }));
    assert_eq!(f.level(), SafetyLevel::Ok);
    assert_eq!(f.wd.state().reset_count, 1);
    assert_eq!(f.wd.state().previous_level(), SafetyLevel::Emergency);
    // Not in EMERGENCY: nothing to reset.
    assert_eq!(f.reset(), Some(ResetOutcome::NotNeeded));
}

#[test]
fn an_invalid_or_non_finite_estimate_counts_as_lost() {
    let mut f = Feed::started();
    f.estimate.pitch = f64::NAN;
    let t = f.until(SafetyLevel::Emergency, 1000).expect("EMERGENCY");
    assert!((20..=32).contains(&t), "{t} ms");
    assert_eq!(f.reason(), SafetyReason::InvalidData);
    assert!(f.wd.state().reason_text().contains("no valid sample"));
}

#[test]
fn each_topic_demands_its_level() {
    for (name, level, reason) in [
        (
            "porter/actuator_command",
            SafetyLevel::Emergency,
            SafetyReason::ControlStale,
        ),
        (
            "porter/sensor_frame",
            SafetyLevel::Emergency,
            SafetyReason::CanioStale,
        ),
        (
            "porter/drive_status",
            SafetyLevel::Emergency,
            SafetyReason::CanioStale,
        ),
        (
            "porter/motion_command",
            SafetyLevel::SafeStop,
            SafetyReason::MotionCommandStale,
        ),
        (
            "porter/mpc_reference",
            SafetyLevel::Degraded,
            SafetyReason::MpcStale,
        ),
    ] {
        let mut f = Feed::started();
        f.stop(name, true);
        let d = deadline_ms(name);
        let period = f.period_ns[Feed::idx(name)] / MS;
        let t = f
            .until(level, 2000)
            .unwrap_or_else(|| panic!("{name}: {:?}", f.wd.state()));
        // The deadline counts from the last sample (up to a period before the stop).
        assert!(
            t + period >= d && t <= d + 12,
            "{name}: {t} ms, deadline {d} ms, period {period} ms"
        );
        assert_eq!(f.reason(), reason, "{name}");
        if level != SafetyLevel::Emergency {
            // Recovers without a reset, recover_after after the cause is gone.
            f.stop(name, false);
            let t = f.until(SafetyLevel::Ok, 2000).expect("recovers");
            assert!((500..=520).contains(&t), "{name}: recovery {t} ms");
        }
    }
}

#[test]
fn the_strictest_cause_wins_and_a_lower_one_waits() {
    let mut f = Feed::started();
    f.stop("porter/mpc_reference", true);
    f.until(SafetyLevel::Degraded, 1000).unwrap();
    f.stop("porter/motion_command", true);
    f.until(SafetyLevel::SafeStop, 1000).unwrap();
    assert_eq!(f.reason(), SafetyReason::MotionCommandStale);
    f.stop("porter/motion_command", false);
    // Back to DEGRADED (the MPC is still gone) after recover_after.
    let t = f.until(SafetyLevel::Degraded, 2000).unwrap();
    assert!((500..=520).contains(&t), "{t} ms");
    assert_eq!(f.reason(), SafetyReason::MpcStale);
}

#[test]
fn the_watchdogs_own_stall_is_not_held_against_the_others() {
    let mut f = Feed::started();
    // Nothing is delivered and no tick runs for 200 ms (the watchdog was not scheduled):
    // then the buffered samples and the next tick arrive together.
    let stall_end = f.now + 200 * MS;
    let (s, _) = f.wd.tick(stall_end);
    assert_eq!(s.level(), SafetyLevel::Ok, "{:?}", s);
    // A real loss after the stall is still caught at its deadline.
    f.now = stall_end;
    f.next_tick = stall_end + f.wd.settings().tick_ns;
    f.next_ns = [stall_end; RULES.len()];
    f.run(100);
    assert_eq!(f.level(), SafetyLevel::Ok);
    f.stop("porter/actuator_command", true);
    let t = f.until(SafetyLevel::Emergency, 1000).unwrap();
    assert!((20..=32).contains(&t), "{t} ms");
}

#[test]
fn a_stall_gives_no_grace_to_a_topic_already_dead() {
    let mut f = Feed::started();
    f.stop("porter/motion_command", true);
    f.until(SafetyLevel::SafeStop, 1000).unwrap();
    // The watchdog stalls for 200 ms; the motion command was dead before: still SAFE_STOP,
    // and it stays there (no 0.5 s of apparent life that would let the level recover).
    let stall_end = f.now + 200 * MS;
    let (s, _) = f.wd.tick(stall_end);
    assert_eq!(s.level(), SafetyLevel::SafeStop);
    f.now = stall_end;
    f.next_tick = stall_end + f.wd.settings().tick_ns;
    f.next_ns = [stall_end; RULES.len()];
    f.stop("porter/motion_command", true);
    f.run(1500);
    assert_eq!(f.level(), SafetyLevel::SafeStop, "{:?}", f.log);
}

/// The IMU lost: canio's quick stop that follows (control disables on the invalid estimate,
/// canio quick-stops on the disabled command) does not name the fault; the IMU's own rule does
/// (measured on the rig before the hold: `drives-not-enabled` won the race once in three).
#[test]
fn the_quick_stop_a_fault_causes_does_not_hide_the_fault() {
    use porter_topics::QuickStopReason;
    let mut f = Feed::started();
    f.sensor.missing = missing::IMU_TPDO1_RATE | missing::IMU_TPDO2_ACCEL;
    f.run(8);
    f.drive.set_quick_stop(QuickStopReason::CommandDisabled);
    f.until(SafetyLevel::Emergency, 1000).unwrap();
    assert_eq!(f.reason(), SafetyReason::ImuLost, "{:?}", f.log);
}

/// canio's own quick stop, and a drive out of Operation enabled: the robot cannot balance, so
/// never OK (found on the rig: canio latched a quick stop just after the first enable, its
/// cause gone a cycle later, and the level went OK with every drive disabled).
#[test]
fn a_quick_stop_held_by_canio_or_a_disabled_drive_is_never_ok() {
    use porter_topics::QuickStopReason;
    // Before the first OK: held at SAFE_STOP, never OK.
    let mut f = Feed::new();
    f.drive.set_quick_stop(QuickStopReason::HeartbeatLost);
    f.run(3000);
    assert_eq!(f.level(), SafetyLevel::SafeStop);
    assert_eq!(f.reason(), SafetyReason::HeartbeatLost);
    assert_eq!(
        f.wd.state().reason_text(),
        "canio holds the drives in quick stop (heartbeat-lost)"
    );
    assert!(!f.wd.armed());
    // After it: EMERGENCY with canio's reason once it has held for unrecoverable_after
    // (50 ms), within a drive-status period and a tick more.
    let mut f = Feed::started();
    f.drive.set_quick_stop(QuickStopReason::CommandStale);
    let t = f.until(SafetyLevel::Emergency, 1000).unwrap();
    assert!(
        (50..=82).contains(&t),
        "{t} ms (held 50 ms; drive status every 20 ms, ticks every 10 ms)"
    );
    assert_eq!(f.reason(), SafetyReason::ControlStale);
    // canio's latch does not refuse the reset (canio clears it then, or refuses it itself);
    // the grace lets canio release and re-enable the drives.
    assert_eq!(f.reset(), Some(ResetOutcome::Accepted { reset_count: 1 }));
    f.drive.set_quick_stop(QuickStopReason::None);
    f.run(1500);
    assert_eq!(f.level(), SafetyLevel::Ok, "{:?}", f.log);
    // A quick stop whose cause canio does not name (here its own shutdown): drives-not-enabled.
    f.drive.set_quick_stop(QuickStopReason::Shutdown);
    f.until(SafetyLevel::Emergency, 1000).unwrap();
    assert_eq!(f.reason(), SafetyReason::DrivesNotEnabled);
    // A wheel dropped out of Operation enabled without a fault or a quick stop.
    let mut f = Feed::started();
    f.drive
        .node_mut(NodeRole::WheelLeft)
        .set_cia402(Cia402State::SwitchOnDisabled);
    f.until(SafetyLevel::Emergency, 1000).unwrap();
    assert_eq!(f.reason(), SafetyReason::DrivesNotEnabled);
    assert_eq!(f.wd.state().reason_text(), "wheel_left switch-on-disabled");
}

#[test]
fn drive_faults_heartbeats_bus_and_imu() {
    // EMCY: EMERGENCY; refused while the EMCY code is active; the error reset (code 0)
    // with the drive still in Fault: accepted, the Fault state given reset_grace to clear.
    let mut f = Feed::started();
    f.drive.node_mut(NodeRole::Posture).last_emcy_code = 0x2310;
    f.drive
        .node_mut(NodeRole::Posture)
        .set_cia402(Cia402State::Fault);
    let t = f.until(SafetyLevel::Emergency, 1000).unwrap();
    assert!(t <= 32, "{t} ms (drive status every 20 ms)");
    assert_eq!(f.reason(), SafetyReason::DriveFault);
    assert_eq!(f.wd.state().reason_text(), "posture EMCY 0x2310");
    assert_eq!(f.reset(), Some(ResetOutcome::Refused));
    f.drive.node_mut(NodeRole::Posture).last_emcy_code = 0;
    f.run(50);
    assert_eq!(f.reset(), Some(ResetOutcome::Accepted { reset_count: 1 }));
    assert_eq!(f.level(), SafetyLevel::Ok);
    // The drive never leaves Fault: EMERGENCY again once the grace (1 s) is over.
    let t = f.until(SafetyLevel::Emergency, 3000).unwrap();
    assert!((950..=1050).contains(&t), "{t} ms");
    assert_eq!(f.wd.state().reason_text(), "posture in fault");

    let mut f = Feed::started();
    f.drive.node_mut(NodeRole::WheelRight).heartbeat_lost = 1;
    f.until(SafetyLevel::Emergency, 1000).unwrap();
    assert_eq!(f.reason(), SafetyReason::HeartbeatLost);
    assert_eq!(f.wd.state().reason_text(), "wheel_right heartbeat lost");

    let mut f = Feed::started();
    f.drive.set_bus(porter_topics::BusState::ErrorPassive);
    f.until(SafetyLevel::SafeStop, 1000).unwrap();
    assert_eq!(f.reason(), SafetyReason::BusErrors);
    f.drive.set_bus(porter_topics::BusState::ErrorActive);
    f.until(SafetyLevel::Ok, 2000).unwrap();

    let mut f = Feed::started();
    f.drive.set_bus(porter_topics::BusState::BusOff);
    f.until(SafetyLevel::Emergency, 1000).unwrap();
    assert_eq!(f.reason(), SafetyReason::BusDown);

    let mut f = Feed::started();
    f.sensor.missing = missing::IMU_TPDO1_RATE;
    let t = f.until(SafetyLevel::Emergency, 1000).unwrap();
    // imu_lost_after 10 ms, then the next tick.
    assert!((10..=22).contains(&t), "{t} ms");
    assert_eq!(f.reason(), SafetyReason::ImuLost);
}

#[test]
fn an_unrecoverable_state_is_emergency() {
    let mut f = Feed::started();
    f.estimate.pitch = 0.3;
    f.run(500);
    assert_eq!(f.level(), SafetyLevel::Ok, "0.3 rad is recoverable");
    f.estimate.pitch = 0.4;
    let t = f.until(SafetyLevel::Emergency, 1000).unwrap();
    // unrecoverable_after 50 ms, then the next tick.
    assert!((50..=62).contains(&t), "{t} ms");
    assert_eq!(f.reason(), SafetyReason::StateUnrecoverable);
    f.estimate.pitch = 0.0;
    f.estimate.q_y = 0.19;
    f.run(100);
    assert_eq!(f.reset(), Some(ResetOutcome::Refused), "q_y beyond 0.18 m");
    assert_eq!(
        f.wd.refusal_text(),
        "pitch 0.00 rad, roll 0.00 rad, q_y 0.190 m"
    );
}

/// A bag the estimator is sure is over payload.max_mass (15 kg): SAFE_STOP (no design holds
/// the bounds with it); an unsure estimate over it, or one within 3 std of it, is not.
#[test]
fn a_bag_over_the_maximum_is_safe_stop() {
    let mut f = Feed::started();
    f.estimate.payload_mass = 16.0;
    f.estimate.payload_std = 2.0;
    f.run(500);
    assert_eq!(
        f.level(),
        SafetyLevel::Ok,
        "not sure: the robust design holds"
    );
    f.estimate.payload_std = 0.2;
    f.estimate.payload_mass = 15.5;
    f.run(500);
    assert_eq!(f.level(), SafetyLevel::Ok, "within 3 std of the maximum");
    f.estimate.payload_mass = 16.0;
    f.until(SafetyLevel::SafeStop, 100).unwrap();
    assert_eq!(f.reason(), SafetyReason::PayloadOverMax);
    assert_eq!(
        f.wd.state().reason_text(),
        "bag 16.0 +- 0.2 kg over the maximum 15 kg"
    );
    // Taken out: the stop lifts after recover_after.
    f.estimate.payload_mass = 0.0;
    f.until(SafetyLevel::Ok, 3000).unwrap();
}

/// A bag so far off the centre line that its standing moment m g d alone is over the posture
/// drive's bound (|μ| > 12.06 / 9.81 = 1.229 kg·m by 3 std, the moment identified): SAFE_STOP,
/// no design holds the bounds even standing; within 3 std of it, or not identified, is not.
#[test]
fn a_bag_too_far_off_the_centre_line_is_safe_stop() {
    let mut f = Feed::started();
    f.estimate.payload_moment = -1.3;
    f.estimate.payload_moment_std = 0.01;
    f.run(500);
    assert_eq!(f.level(), SafetyLevel::Ok, "not identified: not judged");
    f.estimate.validity |= porter_topics::estimate_valid::PAYLOAD_MOMENT;
    f.estimate.payload_moment = -1.25;
    f.run(500);
    assert_eq!(f.level(), SafetyLevel::Ok, "within 3 std of the maximum");
    f.estimate.payload_moment = -1.3;
    f.until(SafetyLevel::SafeStop, 100).unwrap();
    assert_eq!(f.reason(), SafetyReason::PayloadOverMax);
    assert_eq!(
        f.wd.state().reason_text(),
        "bag off centre -1.30 +- 0.01 kg m: 12.8 Nm to stand (max 12.06)"
    );
    f.estimate.payload_moment = 0.0;
    f.until(SafetyLevel::Ok, 3000).unwrap();
}

/// The identifier reporting its estimate implausible or diverging: DEGRADED for the bag
/// (control keeps the MPC, which plans robust); an MPC cause at the same time names the level
/// instead (control then takes (5)); a confident estimate again lifts it after recover_after.
#[test]
fn a_faulty_bag_estimate_is_degraded() {
    let mut f = Feed::started();
    f.estimate.payload_mass = -4.0;
    f.estimate.payload_std = 1.0;
    f.estimate.set_payload_status(PayloadStatus::Identifying);
    f.run(500);
    assert_eq!(f.level(), SafetyLevel::Ok, "the estimator's status decides");
    f.estimate.set_payload_status(PayloadStatus::Implausible);
    let t = f.until(SafetyLevel::Degraded, 100).unwrap();
    assert!(t <= 10, "{t} ms: the next tick");
    assert_eq!(f.reason(), SafetyReason::PayloadEstimateFault);
    assert_eq!(
        f.wd.state().reason_text(),
        "bag estimate implausible: -4.0 +- 1.0 kg (max 15 kg)"
    );
    f.estimate.payload_mass = 9.0;
    f.estimate.payload_std = 0.3;
    f.estimate.set_payload_status(PayloadStatus::Diverging);
    f.run(100);
    assert_eq!(f.level(), SafetyLevel::Degraded);
    assert_eq!(
        f.wd.state().reason_text(),
        "bag estimate diverging: 9.0 +- 0.3 kg (max 15 kg)"
    );
    // With the MPC failing too, the MPC's cause names the level.
    f.reference.set_fallback(FallbackKind::PreviousPlan);
    f.run(400);
    assert_eq!(
        (f.level(), f.reason()),
        (SafetyLevel::Degraded, SafetyReason::MpcFailing)
    );
    f.reference.set_fallback(FallbackKind::None);
    f.run(100);
    assert_eq!(f.reason(), SafetyReason::PayloadEstimateFault);
    f.estimate.set_payload_status(PayloadStatus::Confident);
    let t = f.until(SafetyLevel::Ok, 3000).unwrap();
    println!("OK {t} ms after the estimate is confident again");
    assert!(t >= 500, "{t} ms: not before recover_after");
}

#[test]
fn a_failing_mpc_is_degraded() {
    let mut f = Feed::started();
    f.reference.set_fallback(FallbackKind::PreviousPlan);
    let t = f.until(SafetyLevel::Degraded, 1000).unwrap();
    // The third failed reference (12.5 Hz: the first within 80 ms, then 2 periods), and
    // the next tick.
    assert!((160..=250).contains(&t), "{t} ms");
    assert_eq!(f.reason(), SafetyReason::MpcFailing);
    assert!(
        f.wd.state()
            .reason_text()
            .contains("fallback previous-plan"),
        "{}",
        f.wd.state().reason_text()
    );
    f.reference.set_fallback(FallbackKind::None);
    f.until(SafetyLevel::Ok, 2000).unwrap();
}

#[test]
fn a_rate_out_of_bounds_is_safe_stop() {
    let mut f = Feed::started();
    // The estimator at 40 % of 500 Hz: alive (every 5 ms < the 20 ms deadline), too slow.
    let i = rule_index("porter/state_estimate").unwrap();
    f.period_ns[i] = 5 * MS;
    let t = f.until(SafetyLevel::SafeStop, 3000).unwrap();
    assert!(t <= 2010, "{t} ms: judged per 1 s window");
    assert_eq!(f.reason(), SafetyReason::RateOutOfBounds);
    assert!(
        f.wd.state()
            .reason_text()
            .starts_with("porter/state_estimate at 200.0 Hz"),
        "{}",
        f.wd.state().reason_text()
    );
    f.period_ns[i] = 2 * MS;
    f.until(SafetyLevel::Ok, 3000).unwrap();
}

#[test]
fn process_deaths() {
    let mpc = PROCESS_RULES.iter().position(|(p, _)| *p == "mpc").unwrap();
    let mut f = Feed::started();
    let mut scan = ProcessScan::default();
    scan.count("mpc", false, Some(4242));
    f.wd.on_processes(f.now, &scan);
    f.run(20);
    assert_eq!(f.level(), SafetyLevel::Degraded);
    assert_eq!(f.reason(), SafetyReason::ProcessDied);
    assert_eq!(f.wd.state().reason_text(), "process mpc (pid 4242) died");
    // Cleaned up and not restarted: still died.
    f.wd.on_processes(f.now, &ProcessScan::default());
    f.run(1000);
    assert_eq!(f.level(), SafetyLevel::Degraded);
    // Restarted.
    let mut scan = ProcessScan::default();
    scan.count("mpc", true, Some(4243));
    assert_eq!(scan.alive[mpc], 1);
    f.wd.on_processes(f.now, &scan);
    f.until(SafetyLevel::Ok, 1000).unwrap();

    let mut scan = ProcessScan::default();
    scan.count("canio", false, Some(1));
    f.wd.on_processes(f.now, &scan);
    f.run(20);
    assert_eq!(f.level(), SafetyLevel::Emergency);
}

#[test]
fn an_old_reset_request_is_ignored() {
    let mut f = Feed::started();
    let r = SafetyResetRequest {
        header: header(1, T0 - MS),
        request_id: 1,
    };
    f.wd.on_reset(f.now, &r);
    assert_eq!(f.wd.take_reset_outcome(), Some(ResetOutcome::Stale));
}

#[test]
fn ticks_and_inputs_do_not_allocate() {
    let mut f = Feed::started();
    f.log.reserve(1000);
    let a0 = GLOBAL.allocations();
    // Through every level and reason text path.
    f.stop("porter/mpc_reference", true);
    f.run(400);
    f.stop("porter/motion_command", true);
    f.run(400);
    f.stop("porter/state_estimate", true);
    f.run(400);
    f.stop("porter/state_estimate", false);
    f.stop("porter/motion_command", false);
    f.stop("porter/mpc_reference", false);
    f.run(400);
    let _ = f.reset();
    f.run(1000);
    assert_eq!(f.level(), SafetyLevel::Ok);
    assert!(f.log.len() >= 4, "{:?}", f.log);
    assert_eq!(GLOBAL.allocations() - a0, 0);
}
