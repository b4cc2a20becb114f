//! The core against emulated drives and IMU on an in-memory bus: every mapping and reaction
//! with numbers (units, missing bits, reasons, counters, decimation, staleness, resets, link
//! loss, shutdown).

mod common;

use common::{MS, Rig, Stepped, command};
use porter_canbus::{BusErrorFrame, Rx};
use porter_canio::{CanioEvent, CoreConfig};
use porter_canopen::cia402::{State, cw};
use porter_canopen::od::emcy_code;
use porter_canopen::{Axis, CanFrame, CommandError, ImuMeasurement, TxBuf};
use porter_topics::{
    BusState, Cia402State, MasterPhase, NmtState, NodeRole, QuickStopReason, SafetyLevel,
    SafetyState, missing,
};
use rand::{Rng, SeedableRng};

/// Torque LSBs of the default bus: wheels 10 N·m rated, posture 20 N·m (‰ of rated).
const TORQUE_LSB: [f64; 3] = [0.01, 0.01, 0.02];
const RAD_PER_COUNT: f64 = core::f64::consts::TAU / 65_536.0;

fn reason(r: &Rig) -> QuickStopReason {
    r.status_now().quick_stop().unwrap()
}

#[test]
fn boots_to_operation_enabled_and_reports_every_node() {
    let mut r = Rig::new();
    r.step(); // canio starts before the nodes power on
    let took = r.boot();
    assert!(took < 200 * MS, "boot took {} ms", took / MS);
    // The NMT state is the last heartbeat's: one producer period (50 ms) after the start.
    r.run_for(60 * MS);
    let s = r.status_now();
    assert!(s.header.is_valid());
    assert_eq!(s.phase(), Some(MasterPhase::Operational));
    assert_eq!(s.quick_stop(), Some(QuickStopReason::None));
    assert_eq!(s.bus(), Some(BusState::ErrorActive));
    for (i, role) in NodeRole::ALL.iter().enumerate() {
        let n = s.node(*role);
        assert_eq!(n.node_id, i as u8 + 1, "{role}");
        assert_eq!(n.nmt(), Some(NmtState::Operational), "{role}");
        assert_eq!(n.heartbeat_lost, 0);
        assert!(
            n.heartbeat_age_ns <= 60 * MS,
            "{role}: {}",
            n.heartbeat_age_ns
        );
        if *role == NodeRole::Imu {
            assert_eq!(n.cia402(), Some(Cia402State::NotApplicable));
            assert_eq!(n.statusword, 0);
        } else {
            assert_eq!(n.cia402(), Some(Cia402State::OperationEnabled), "{role}");
            assert_eq!(n.statusword & 0x6F, 0x27, "{role}");
        }
    }
    // The phase went Booting → Configuring → Operational, each logged once.
    let phases: Vec<_> = r
        .events
        .iter()
        .filter_map(|(_, e)| match e {
            CanioEvent::PhaseChanged { to, .. } => Some(*to),
            _ => None,
        })
        .collect();
    assert_eq!(
        phases,
        [
            MasterPhase::Booting,
            MasterPhase::Configuring,
            MasterPhase::Operational
        ]
    );
    assert!(r.has_event(|e| matches!(
        e,
        CanioEvent::Master(porter_canopen::MasterEvent::AllEnabled { .. })
    )));
}

#[test]
fn nodes_powered_before_canio_boot_at_once() {
    // Their boot-ups were sent before canio listened, and an unconfigured node is silent: the
    // NMT reset communication canio sends to all at its start gets them booting right away.
    let mut r = Rig::new();
    r.link = false;
    r.power_on();
    r.link = true;
    let t0 = r.now;
    let t = r
        .run_until(1_000 * MS, |r| r.core.master().all_enabled())
        .expect("enabled");
    assert!(t - t0 < 200 * MS, "{} ms", (t - t0) / MS);
    let t1 = r.sent[0].0;
    assert!(
        r.sent
            .iter()
            .any(|(t, f)| *t == t1 && f.id() == 0x000 && f.data() == [0x82, 0]),
        "NMT reset communication to all in the first tick"
    );
}

#[test]
fn sensor_frame_carries_si_values_within_one_lsb() {
    let mut r = Rig::new();
    r.boot();
    r.velocity = [2.0, -3.0, 0.25];
    r.imu_meas = ImuMeasurement {
        rate_rad_s: [0.1, -0.2, 0.3],
        accel_m_s2: [0.5, -1.0, 9.81],
    };
    let torque = [1.5, -2.25, 4.0];
    r.command = Some(command(torque, 0));
    r.run_for(40 * MS);
    let (t, f) = *r.sensors.last().unwrap();
    assert!(f.header.is_valid());
    assert_eq!(f.missing, 0);
    for (i, d) in [f.wheel_left, f.wheel_right, f.posture].iter().enumerate() {
        assert!(
            (d.position - r.position[i]).abs() <= RAD_PER_COUNT,
            "position {i}: {} vs {}",
            d.position,
            r.position[i]
        );
        assert!(
            (d.velocity - r.velocity[i]).abs() <= RAD_PER_COUNT,
            "velocity {i}"
        );
        // Torque round trip: command → RPDO ‰ → drive applies → TPDO ‰ → N·m.
        assert!(
            (d.torque - torque[i]).abs() <= TORQUE_LSB[i] * 1.0001,
            "torque {i}: {} vs {}",
            d.torque,
            torque[i]
        );
        assert_eq!(d.statusword & 0x6F, 0x27);
    }
    for k in 0..3 {
        assert!((f.imu.angular_rate[k] - r.imu_meas.rate_rad_s[k]).abs() <= 0.001 / 2.0 + 1e-12);
        assert!((f.imu.acceleration[k] - r.imu_meas.accel_m_s2[k]).abs() <= 0.002 / 2.0 + 1e-12);
    }
    // One frame per SYNC: consecutive counters, stamps one period apart, at the SYNC instant.
    let last: Vec<_> = r.sensors.iter().rev().take(10).collect();
    for w in last.windows(2) {
        assert_eq!(w[0].1.sync_counter, w[1].1.sync_counter + 1);
        assert_eq!(w[0].1.sync_stamp_ns - w[1].1.sync_stamp_ns, 2 * MS);
    }
    assert_eq!(
        f.sync_stamp_ns, t,
        "the cycle completes at its SYNC in the rig"
    );
}

#[test]
fn missing_pdos_are_flagged_and_the_imu_loss_quick_stops() {
    let mut r = Rig::new();
    r.boot();
    r.run_for(20 * MS);
    let complete_before = r.sensors.len();
    let incomplete_before = r.status_now().bus.incomplete_cycles;
    // Lose the right wheel's TPDO2 (0x282) and the IMU's TPDO1 (0x184).
    r.filter = Box::new(|f: &CanFrame| f.id() != 0x282 && f.id() != 0x184);
    r.run_for(4 * 2 * MS);
    let partial: Vec<_> = r.sensors[complete_before..]
        .iter()
        .map(|(_, f)| *f)
        .collect();
    assert!(partial.len() >= 3);
    for f in &partial[1..] {
        assert_eq!(
            f.missing,
            missing::WHEEL_RIGHT_TPDO2 | missing::IMU_TPDO1_RATE
        );
        assert!(!f.header.is_valid());
        assert!(f.drive_complete(porter_topics::Drive::WheelLeft));
    }
    assert_eq!(
        r.status_now().bus.incomplete_cycles - incomplete_before,
        partial.len() as u64 - 1 + u64::from(partial[0].missing != 0),
    );
    assert_eq!(reason(&r), QuickStopReason::None, "4 cycles: not yet lost");
    // 5 cycles without the IMU's TPDO1: TPDOs lost → quick stop, reason imu-lost.
    r.run_for(4 * MS);
    assert_eq!(reason(&r), QuickStopReason::ImuLost);
}

#[test]
fn a_stale_command_quick_stops_after_the_configured_cycles() {
    let mut r = Rig::new();
    r.boot();
    r.command = Some(command([1.0, 1.0, 1.0], 0));
    r.run_for(20 * MS);
    r.command = None;
    let since = r.now;
    for _ in 0..9 {
        r.step();
    }
    assert_eq!(
        reason(&r),
        QuickStopReason::None,
        "9 cycles without a command"
    );
    let statuses = r.statuses.len();
    r.step(); // the 10th: age 11 > command_stale_cycles = 10
    assert_eq!(reason(&r), QuickStopReason::CommandStale);
    assert_eq!(r.syncs, r.ticks, "every tick of the rig is a SYNC");
    assert_eq!(
        r.statuses.len(),
        statuses + 1,
        "a new reason is published at once"
    );
    assert_eq!(
        r.last_status().quick_stop(),
        Some(QuickStopReason::CommandStale)
    );
    r.run_for(10 * MS);
    for i in 0..3 {
        let words = r.controlwords(i, since + 10 * 2 * MS);
        assert!(!words.is_empty());
        assert!(words.iter().all(|&w| w == cw::QUICK_STOP), "{words:x?}");
        assert!(matches!(
            r.drives[i].state(),
            State::QuickStopActive | State::SwitchOnDisabled
        ));
    }
    assert!(!r.core.master().all_enabled());
}

#[test]
fn a_reset_request_edge_resets_once_and_the_first_counter_is_a_baseline() {
    let mut r = Rig::new();
    r.boot(); // commands with counter 0 from here
    r.run_for(10 * MS);
    r.command = None;
    r.run_for(30 * MS);
    assert_eq!(reason(&r), QuickStopReason::CommandStale);
    assert_eq!(r.core.socket_counters().resets_requested, 0);
    // Same counter: no reset, the latch holds.
    r.command = Some(command([0.0; 3], 0));
    r.run_for(20 * MS);
    assert_eq!(reason(&r), QuickStopReason::CommandStale);
    // Counter 0 → 1: one reset, the drives are enabled again.
    r.command = Some(command([0.0; 3], 1));
    let t = r.run_until(500 * MS, |r| r.core.master().all_enabled());
    assert!(t.is_some(), "re-enabled after the reset");
    assert_eq!(reason(&r), QuickStopReason::None);
    assert!(r.has_event(|e| matches!(e, CanioEvent::ResetRequested(Ok(())))));
    r.run_for(100 * MS);
    assert_eq!(r.core.socket_counters().resets_requested, 1);
    assert_eq!(r.core.socket_counters().resets_refused, 0);

    // A fresh core seeing counter 7 first does not reset anything.
    let mut r = Rig::new();
    r.boot();
    r.command = Some(command([0.0; 3], 7));
    r.run_for(20 * MS);
    assert_eq!(r.core.socket_counters().resets_requested, 0);
}

#[test]
fn a_reset_while_a_cause_remains_is_refused_and_counted() {
    let mut r = Rig::new();
    r.boot();
    r.drives[1].set_heartbeat_muted(true);
    r.run_for(200 * MS);
    assert_eq!(reason(&r), QuickStopReason::HeartbeatLost);
    r.command = Some(command([0.0; 3], 1));
    r.step();
    assert_eq!(r.core.socket_counters().resets_refused, 1);
    assert!(r.has_event(|e| matches!(
        e,
        CanioEvent::ResetRequested(Err(porter_canopen::ResetRefused::HeartbeatLost(_)))
    )));
    assert_eq!(reason(&r), QuickStopReason::HeartbeatLost);
}

#[test]
fn a_non_finite_command_is_refused_counted_and_ages_into_stale() {
    let mut r = Rig::new();
    r.boot();
    r.command = Some(command([1.0, 1.0, 1.0], 0));
    r.run_for(10 * MS);
    let target = r.drives[2].snapshot().target_torque;
    assert_eq!(target, 50, "1 N·m on the 20 N·m posture drive = 50 ‰");
    r.command = Some(command([1.0, 1.0, f64::NAN], 0));
    for _ in 0..5 {
        r.step();
    }
    assert_eq!(r.core.counters().commands_rejected, 5);
    let refusals: Vec<_> = r
        .events
        .iter()
        .filter_map(|(_, e)| match e {
            CanioEvent::CommandRejected(e) => Some(*e),
            _ => None,
        })
        .collect();
    assert_eq!(refusals.len(), 1, "one event per run of refusals");
    assert!(matches!(
        refusals[0],
        CommandError::NonFinite {
            axis: Axis::Posture,
            ..
        }
    ));
    assert_eq!(
        r.drives[2].snapshot().target_torque,
        50,
        "previous command kept"
    );
    assert_eq!(reason(&r), QuickStopReason::None);
    r.run_for(12 * MS);
    assert_eq!(reason(&r), QuickStopReason::CommandStale);
    // An infinite torque is refused the same way.
    r.command = Some(command([f64::INFINITY, 0.0, 0.0], 0));
    r.step();
    assert_eq!(r.core.counters().commands_rejected, 12);
}

#[test]
fn a_disabled_or_invalid_command_quick_stops_with_its_reason() {
    let mut r = Rig::new();
    r.boot();
    let mut c = command([2.0; 3], 0);
    c.enable = 0;
    r.command = Some(c);
    let since = r.now;
    r.run_for(10 * MS);
    assert_eq!(reason(&r), QuickStopReason::CommandDisabled);
    let words = r.controlwords(0, since + 2 * MS);
    assert!(words.iter().all(|&w| w == cw::QUICK_STOP), "{words:x?}");
    // Enabled again with a reset: drives come back.
    r.command = Some(command([0.0; 3], 1));
    assert!(
        r.run_until(500 * MS, |r| r.core.master().all_enabled())
            .is_some()
    );
    assert_eq!(reason(&r), QuickStopReason::None);
    // A command whose header is not valid counts as disabled.
    let mut c = command([0.0; 3], 1);
    c.header.set_valid(false);
    r.command = Some(c);
    r.step();
    assert_eq!(reason(&r), QuickStopReason::CommandDisabled);
}

#[test]
fn drive_status_is_decimated_to_its_rate_and_sent_at_once_on_a_change() {
    assert_eq!(CoreConfig::from_rates(500.0, 50.0).status_every_cycles, 10);
    assert_eq!(CoreConfig::from_rates(500.0, 30.0).status_every_cycles, 17);
    assert_eq!(CoreConfig::from_rates(500.0, 500.0).status_every_cycles, 1);
    assert_eq!(CoreConfig::from_rates(100.0, 1000.0).status_every_cycles, 1);
    let mut r = Rig::new();
    r.boot();
    r.run_for(100 * MS);
    let first = r.statuses.len();
    let syncs = r.syncs;
    r.run_for(1_000 * MS);
    let steady = &r.statuses[first..];
    assert_eq!(r.syncs - syncs, 500);
    assert_eq!(steady.len(), 50, "500 Hz SYNC, 50 Hz status");
    for w in steady.windows(2) {
        assert_eq!(w[1].0 - w[0].0, 20 * MS, "every 10th cycle");
    }
    // A change (quick stop) is published in the tick it happens, off the grid.
    let n = r.statuses.len();
    while r.statuses.len() == n {
        r.step();
    }
    let n = r.statuses.len();
    let last = r.statuses[n - 1].0;
    for _ in 0..3 {
        r.step();
    }
    assert_eq!(r.statuses.len(), n);
    r.core.begin_shutdown();
    r.step();
    assert_eq!(r.statuses.len(), n + 1);
    let (t, s) = r.statuses.last().unwrap();
    assert_eq!(*t - last, 8 * MS);
    assert_eq!(s.quick_stop(), Some(QuickStopReason::Shutdown));
    assert_eq!(s.phase(), Some(MasterPhase::Stopped));
}

#[test]
fn heartbeat_loss_is_reported_per_node() {
    let mut r = Rig::new();
    r.boot();
    r.drives[1].set_heartbeat_muted(true);
    r.run_for(200 * MS);
    let s = r.status_now();
    assert_eq!(s.quick_stop(), Some(QuickStopReason::HeartbeatLost));
    let n = s.node(NodeRole::WheelRight);
    assert_eq!(n.heartbeat_lost, 1);
    assert!(n.heartbeat_age_ns > 125 * MS);
    assert_eq!(s.node(NodeRole::WheelLeft).heartbeat_lost, 0);
    // The data is no longer trusted while a node is lost.
    assert!(!r.last_sensor().header.is_valid());
}

#[test]
fn a_drive_fault_quick_stops_with_its_emcy_and_a_reset_clears_it() {
    let mut r = Rig::new();
    r.boot();
    r.run_for(10 * MS);
    let mut out = TxBuf::new();
    r.drives[2].inject_fault(emcy_code::OVER_CURRENT, false, &mut out);
    let t_emcy = r.now;
    r.deliver(out.as_slice());
    r.run_for(10 * MS);
    let s = r.status_now();
    assert_eq!(s.quick_stop(), Some(QuickStopReason::DriveFault));
    let n = s.node(NodeRole::Posture);
    assert_eq!(n.last_emcy_code, emcy_code::OVER_CURRENT);
    assert_eq!(n.emcy_count, 1);
    assert_eq!(n.last_emcy_stamp_ns, t_emcy);
    assert_ne!(n.emcy_error_register, 0);
    assert_eq!(n.cia402(), Some(Cia402State::Fault));
    assert_eq!(s.bus.emcys, 1);
    // The other drives are quick-stopped, the faulted one gets disable voltage.
    assert_eq!(
        *r.controlwords(0, r.now - 2 * MS).last().unwrap(),
        cw::QUICK_STOP
    );
    r.command = Some(command([0.0; 3], 1));
    assert!(
        r.run_until(1_000 * MS, |r| r.core.master().all_enabled())
            .is_some()
    );
    let s = r.status_now();
    assert_eq!(s.quick_stop(), Some(QuickStopReason::None));
    assert_eq!(
        s.node(NodeRole::Posture).cia402(),
        Some(Cia402State::OperationEnabled)
    );
}

#[test]
fn link_down_is_ridden_through_reopened_and_rebooted() {
    let mut r = Rig::new();
    r.boot();
    r.run_for(20 * MS);
    let before = r.sensors.len();
    r.link = false;
    r.step();
    assert!(!r.core.link_up());
    let s = r.status_now();
    assert_eq!(s.bus(), Some(BusState::Down));
    assert_eq!(s.phase(), Some(MasterPhase::Recovering));
    assert_eq!(s.quick_stop(), Some(QuickStopReason::BusDown));
    assert!(r.has_event(|e| matches!(e, CanioEvent::LinkDown)));
    // No "bus-off" from the master for a link-down canio reported itself.
    assert!(!r.has_event(|e| matches!(e, CanioEvent::Master(porter_canopen::MasterEvent::BusOff))));
    let statuses = r.statuses.len();
    r.run_for(300 * MS);
    // Sensor frames keep coming (one per cycle, nothing received), and the status at its rate.
    let down: Vec<_> = r.sensors[before..].iter().map(|(_, f)| *f).collect();
    assert!(down.len() >= 150);
    assert!(
        down[2..]
            .iter()
            .all(|f| f.missing == missing::ALL && !f.header.is_valid())
    );
    assert!(r.statuses.len() - statuses >= 15);
    assert!(r.status_now().bus.tx_dropped >= 1);
    // The drives stopped by themselves (master heartbeat consumer): quick stop, then standstill.
    for d in &r.drives {
        assert_ne!(d.state(), State::OperationEnabled);
    }
    // Back up: reopen, every node re-boots; the latch holds until a reset.
    r.link = true;
    r.core.on_reopened(r.now);
    let t = r
        .run_until(1_000 * MS, |r| {
            r.status_now().phase() == Some(MasterPhase::Operational)
        })
        .expect("nodes operational again");
    let s = r.status_now();
    assert_eq!(s.bus.reopens, 1);
    assert_eq!(s.bus(), Some(BusState::ErrorActive));
    assert_eq!(s.quick_stop(), Some(QuickStopReason::BusDown));
    assert!(t > 0);
    r.run_for(10 * MS);
    assert!(r.last_sensor().header.is_valid(), "data trusted again");
    r.command = Some(command([0.0; 3], 1));
    assert!(
        r.run_until(1_000 * MS, |r| r.core.master().all_enabled())
            .is_some()
    );
    assert_eq!(reason(&r), QuickStopReason::None);
}

#[test]
fn error_frames_bus_off_and_restart() {
    let mut r = Rig::new();
    r.boot();
    let passive = BusErrorFrame {
        class: 0x04,
        bus_off: false,
        error_passive: true,
        restarted: false,
    };
    r.rx(&Rx::Error(passive));
    assert_eq!(r.status_now().bus(), Some(BusState::ErrorPassive));
    let off = BusErrorFrame {
        class: 0x40,
        bus_off: true,
        error_passive: false,
        restarted: false,
    };
    r.rx(&Rx::Error(off));
    let s = r.status_now();
    assert_eq!(s.bus(), Some(BusState::BusOff));
    assert_eq!(s.bus.bus_off_events, 1);
    assert_eq!(s.quick_stop(), Some(QuickStopReason::BusDown));
    let sent = r.sent.len();
    r.run_for(20 * MS);
    assert_eq!(r.sent.len(), sent, "nothing is sent while bus-off");
    assert_eq!(r.status_now().phase(), Some(MasterPhase::Recovering));
    let restarted = BusErrorFrame {
        class: 0x100,
        bus_off: false,
        error_passive: false,
        restarted: true,
    };
    r.rx(&Rx::Error(restarted));
    assert!(
        r.run_until(1_000 * MS, |r| {
            r.status_now().phase() == Some(MasterPhase::Operational)
        })
        .is_some()
    );
    let s = r.status_now();
    assert_eq!(s.bus(), Some(BusState::ErrorActive));
    assert_eq!(s.bus.error_frames, 3);
    assert_eq!(
        s.bus.reopens, 1,
        "a controller restart counts as a recovery"
    );
}

#[test]
fn malformed_unknown_and_foreign_frames_are_counted_and_dropped() {
    let mut r = Rig::new();
    r.boot();
    let c0 = r.status_now().bus;
    let f = |id, data: &[u8]| Rx::Frame(CanFrame::new(id, data).unwrap());
    r.rx(&f(0x181, &[0x37, 0x02])); // drive TPDO1 with DLC 2
    r.rx(&f(0x701, &[0x05, 0x00])); // heartbeat with DLC 2
    r.rx(&f(0x185, &[0; 4])); // TPDO1 of node 5: nobody we know
    r.rx(&f(0x080, &[])); // a SYNC: a second master
    r.rx(&Rx::Foreign {
        raw_id: 0x8000_1234,
    });
    let c = r.status_now().bus;
    assert_eq!(c.malformed - c0.malformed, 2);
    assert_eq!(c.unknown_id - c0.unknown_id, 3);
    assert_eq!(c.frames_rx - c0.frames_rx, 5);
    assert_eq!(
        reason(&r),
        QuickStopReason::None,
        "dropped frames change nothing"
    );
}

#[test]
fn ten_thousand_random_frames_never_panic_and_are_all_counted() {
    let mut r = Rig::new();
    r.boot();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0x5EED);
    let c0 = r.status_now().bus;
    let mut injected = 0u64;
    for _ in 0..1_000 {
        for _ in 0..10 {
            let id = rng.random_range(0..0x800u16);
            let len = rng.random_range(0..=8usize);
            let mut data = [0u8; 8];
            rng.fill(&mut data[..]);
            let rx = match rng.random_range(0..20) {
                0 => Rx::Foreign {
                    raw_id: 0x8000_0000 | rng.random_range(0..0x2000_0000u32),
                },
                1 => Rx::Error(BusErrorFrame {
                    class: 0x08,
                    bus_off: false,
                    error_passive: false,
                    restarted: false,
                }),
                _ => Rx::Frame(CanFrame::new(id, &data[..len]).unwrap()),
            };
            if !matches!(rx, Rx::Error(_)) {
                injected += 1;
            }
            r.rx(&rx);
        }
        r.step();
    }
    let c = r.status_now().bus;
    assert!(c.frames_rx - c0.frames_rx >= injected);
    assert!(c.malformed > c0.malformed && c.unknown_id > c0.unknown_id);
    assert!(r.status_now().header.is_valid());
}

#[test]
fn shutdown_sends_the_quick_stop_with_the_next_sync() {
    let mut r = Rig::new();
    r.boot();
    r.run_for(10 * MS);
    r.core.begin_shutdown();
    let t = r.now;
    r.step();
    assert!(!r.core.shutdown_done());
    let at: Vec<_> = r.sent.iter().filter(|(s, _)| *s > t).collect();
    assert_eq!(at[0].1.id(), 0x080, "SYNC first");
    for i in 0..3 {
        assert_eq!(r.controlwords(i, t + 1), [cw::QUICK_STOP]);
        assert_eq!(
            r.drives[i].state(),
            State::OperationEnabled,
            "RPDOs are synchronous"
        );
    }
    // The next SYNC applies it: the drives brake.
    r.step();
    assert!(r.core.shutdown_done());
    for i in 0..3 {
        assert_eq!(r.drives[i].snapshot().controlword, cw::QUICK_STOP);
        assert!(matches!(
            r.drives[i].state(),
            State::QuickStopActive | State::SwitchOnDisabled
        ));
    }
    let s = r.status_now();
    assert_eq!(s.phase(), Some(MasterPhase::Stopped));
    assert_eq!(s.quick_stop(), Some(QuickStopReason::Shutdown));
}

fn safety(level: SafetyLevel) -> SafetyState {
    let mut s = SafetyState::default();
    s.set_level(level);
    s.header.set_valid(true);
    s
}

#[test]
fn the_safety_state_is_obeyed() {
    let mut r = Rig::new();
    r.boot();
    r.core.on_safety_state(r.now, &safety(SafetyLevel::Ok));
    r.run_for(10 * MS);
    assert_eq!(reason(&r), QuickStopReason::None);
    r.core
        .on_safety_state(r.now, &safety(SafetyLevel::SafeStop));
    r.step();
    assert_eq!(
        reason(&r),
        QuickStopReason::None,
        "SAFE_STOP is control's job"
    );
    r.core
        .on_safety_state(r.now, &safety(SafetyLevel::Emergency));
    r.step();
    assert_eq!(reason(&r), QuickStopReason::SafetyState);
    // An unknown level or a sample that is not valid counts as EMERGENCY.
    let mut s = safety(SafetyLevel::Ok);
    s.header.set_valid(false);
    r.core.on_safety_state(r.now, &s);
    r.step();
    r.command = Some(command([0.0; 3], 1));
    r.run_for(20 * MS);
    assert_eq!(reason(&r), QuickStopReason::SafetyState, "reset refused");
    r.core.on_safety_state(r.now, &safety(SafetyLevel::Ok));
    r.command = Some(command([0.0; 3], 2));
    assert!(
        r.run_until(500 * MS, |r| r.core.master().all_enabled())
            .is_some()
    );
    // Not required: no safety state for a long time changes nothing.
    r.run_for(500 * MS);
    assert_eq!(reason(&r), QuickStopReason::None);
}

#[test]
fn a_required_safety_state_holds_zero_torque_until_it_arrives_and_quick_stops_when_stale() {
    let mut cfg = CoreConfig::from_rates(500.0, 50.0);
    cfg.safety_stale_ns = Some(50 * MS);
    let mut r = Rig::with(cfg);
    r.power_on();
    // No safety state yet: the stack is coming up. The drives enable, but the commands'
    // torques are held at zero, with no latch to reset later.
    r.command = Some(command([1.5, -2.0, 3.0], 0));
    r.run_for(400 * MS);
    assert!(r.core.master().all_enabled());
    assert_eq!(reason(&r), QuickStopReason::None);
    for d in &r.drives {
        assert_eq!(d.snapshot().target_torque, 0, "held at zero");
    }
    // The first safety state (OK): the torques pass.
    let ok = safety(SafetyLevel::Ok);
    for _ in 0..50 {
        r.core.on_safety_state(r.now, &ok);
        r.command = Some(command([1.5, -2.0, 3.0], 0));
        r.step();
    }
    assert!(r.drives[0].snapshot().target_torque > 0, "torque passes");
    assert_eq!(reason(&r), QuickStopReason::None);
    // It goes stale: latched quick stop.
    r.run_for(60 * MS);
    assert_eq!(reason(&r), QuickStopReason::SafetyStateStale);
    assert!(!r.core.master().all_enabled());
}

#[test]
fn a_reset_sent_before_the_safety_state_leaves_emergency_is_retried() {
    // The watchdog's reset reaches canio twice: control's command with a new reset counter
    // and the safety state leaving EMERGENCY. The command first: refused (canio's own demand
    // still stands), then retried when the safety state arrives.
    let mut r = Rig::new();
    r.boot();
    r.core
        .on_safety_state(r.now, &safety(SafetyLevel::Emergency));
    r.run_for(40 * MS);
    assert_eq!(reason(&r), QuickStopReason::SafetyState);
    r.command = Some(command([0.0; 3], 1));
    r.step();
    assert_eq!(r.core.socket_counters().resets_refused, 1);
    r.core.on_safety_state(r.now, &safety(SafetyLevel::Ok));
    assert_eq!(r.core.socket_counters().resets_requested, 2, "retried");
    let t = r.run_until(500 * MS, |r| {
        r.core.master().all_enabled() && r.status_now().quick_stop() == Some(QuickStopReason::None)
    });
    assert!(t.is_some(), "enabled again after the retried reset");
}

#[test]
fn frames_stay_valid_during_a_quick_stop() {
    // `valid` says the data can be trusted (every PDO, every node operational), not that the
    // drives are enabled: the estimator keeps working while the drives are stopped.
    let mut r = Rig::new();
    r.boot();
    r.run_for(10 * MS);
    r.command = None;
    r.run_for(40 * MS);
    assert_eq!(reason(&r), QuickStopReason::CommandStale);
    let f = r.last_sensor();
    assert_eq!(f.missing, 0);
    assert!(f.header.is_valid());
}
