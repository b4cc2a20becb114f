//! The master, three drives and the IMU wired together in memory with a simulated clock.

mod common;

use common::{Bench, End, MS, Stepped};
use porter_canopen::cia402::{State, cw};
use porter_canopen::master::{
    BootFailure, ConfigureMode, MasterConfig, MasterEvent, NodePhase, QuickStopCause, ResetRefused,
    VendorWrite,
};
use porter_canopen::od::{self, ObjAddr, emcy_code};
use porter_canopen::sdo::{AbortCode, SdoData, SdoRequest, decode_sdo_request};
use porter_canopen::{
    Axis, BusEvent, CanFrame, DeviceNmt, Drive, DriveConfig, NodeId, PowerOnMapping,
    ProtocolParams, TorqueCommand, TpdoFault,
};

fn n(x: u8) -> NodeId {
    NodeId::new(x).unwrap()
}

/// Quick-stopped: braking in Quick stop active, or already at standstill and disabled
/// (0x605A = 2 moves on to Switch on disabled).
fn is_stopped(d: &Drive) -> bool {
    matches!(d.state(), State::QuickStopActive | State::SwitchOnDisabled)
}

#[test]
fn boots_to_operation_enabled_within_boot_timeout() {
    let mut b = Bench::new();
    let t = b.boot();
    eprintln!(
        "all drives Operation enabled at {} µs (simulated)",
        t / 1000
    );
    let timeout = u64::from(MasterConfig::default().boot_timeout_ms) * MS;
    assert!(t < timeout, "enabled after {} ms", t / MS);
    // The whole boot is SDO-bound: ~20 transfers per drive, one per SYNC period.
    assert!(t < 100 * MS, "enabled after {} ms", t / MS);
    for d in &b.drives {
        let s = d.snapshot();
        assert_eq!(s.nmt, DeviceNmt::Operational);
        assert_eq!(s.state, State::OperationEnabled);
        assert_eq!(s.mode_of_operation, 10);
    }
    assert_eq!(b.imu.nmt(), DeviceNmt::Operational);
    for node in 1..=4 {
        assert!(b.has_event(|e| *e == MasterEvent::Started { node: n(node) }));
        assert!(b.has_event(|e| *e == MasterEvent::BootUp { node: n(node) }));
    }
    let st = b.master.status(b.now);
    assert!(st.all_enabled && st.quick_stop.is_none() && !st.boot_overdue);
    for ns in st.nodes {
        assert_eq!(ns.phase, NodePhase::Operational);
        assert_eq!(ns.failure, None);
    }
    // The walk: shutdown → switch on → enable operation, in this order, each once the drive
    // reported the previous state.
    let words: Vec<u16> = b.controlwords(0).into_iter().map(|(_, w)| w).collect();
    let first = |w| words.iter().position(|&x| x == w).unwrap();
    assert!(
        first(cw::SHUTDOWN) < first(cw::SWITCH_ON)
            && first(cw::SWITCH_ON) < first(cw::ENABLE_OPERATION)
    );
    // No malformed traffic on a healthy bus.
    let c = b.master.counters();
    assert_eq!(
        (
            c.malformed,
            c.unknown_id,
            c.unexpected,
            c.sdo_aborts,
            c.sdo_timeouts
        ),
        (0, 0, 0, 0, 0)
    );
}

#[test]
fn boots_when_ticked_only_at_the_sync_period() {
    // canio's loop may wake only for the SYNC timer: the boot then takes one SDO per period.
    let mut b = Bench::new();
    b.dt = b.params.sync_period_ns();
    let t = b.boot();
    eprintln!("ticking every 2 ms: Operation enabled at {} ms", t / MS);
    assert!(t < 200 * MS);
    b.command = Some(TorqueCommand {
        torque_nm: [1.0, 1.0, -3.0],
    });
    b.run_for(20 * MS);
    assert!((b.master.cycle().drives[2].torque_nm + 3.0).abs() <= 0.02);
    assert!(b.master.all_enabled());
}

#[test]
fn torque_command_comes_back_in_tpdo_within_one_lsb() {
    let mut b = Bench::new();
    b.boot();
    let cmd = TorqueCommand {
        torque_nm: [1.234, -2.5, 12.06],
    };
    b.command = Some(cmd);
    b.velocity = [3.0, -3.0, 0.1];
    b.imu_meas.rate_rad_s = [0.01, -0.2, 1.766];
    b.imu_meas.accel_m_s2 = [0.3, 2.94, 9.81];
    b.run_for(20 * MS);
    let cycle = *b.master.cycle();
    for axis in Axis::ALL {
        let i = axis.index();
        let lsb = b.params.drive(axis).torque_lsb_nm();
        let want = cmd.torque_nm[i];
        assert!(
            (b.drives[i].applied_torque_nm() - want).abs() <= lsb / 2.0 + 1e-12,
            "{axis:?} applied"
        );
        assert!(
            (cycle.drives[i].torque_nm - want).abs() <= lsb + 1e-12,
            "{axis:?} torque actual {}",
            cycle.drives[i].torque_nm
        );
        let rpc = b.params.drive(axis).rad_per_count();
        assert!((cycle.drives[i].velocity_rad_s - b.velocity[i]).abs() <= rpc);
        // Position is sampled at the SYNC; the plant moved on by less than a period since.
        assert!(
            (cycle.drives[i].position_rad - b.position[i]).abs()
                <= rpc + b.velocity[i].abs() * 2e-3
        );
        assert_eq!(cycle.drives[i].state, Some(State::OperationEnabled));
    }
    for k in 0..3 {
        assert!((cycle.imu.rate_rad_s[k] - b.imu_meas.rate_rad_s[k]).abs() <= 0.001);
        assert!((cycle.imu.accel_m_s2[k] - b.imu_meas.accel_m_s2[k]).abs() <= 0.002);
    }
    // One complete cycle per SYNC in steady state.
    let (before, incomplete) = (b.complete_cycles, b.master.counters().incomplete_cycles);
    b.run_for(100 * MS);
    assert_eq!(b.complete_cycles - before, 50);
    assert_eq!(b.master.counters().incomplete_cycles, incomplete);
}

#[test]
fn drive_quick_stops_on_its_own_when_master_heartbeat_stops() {
    let mut b = Bench::new();
    b.boot();
    b.velocity = [2.0, 2.0, 0.0];
    b.run_for(10 * MS);
    let hb = 0x700 + u16::from(b.params.master_node.get());
    // The master's heartbeat stops reaching the drives; SYNC and RPDOs keep coming.
    b.filter = Box::new(move |_, f, src, dst| {
        !(src == End::Master && f.id() == hb && matches!(dst, End::Drive(_)))
    });
    let last_hb = b
        .log
        .iter()
        .rev()
        .find(|(_, s, f)| *s == End::Master && f.id() == hb)
        .unwrap()
        .0;
    let t = b
        .run_until(500 * MS, |b| b.drives[0].state() == State::QuickStopActive)
        .expect("drive 1 quick-stops");
    let consumer = u64::from(b.params.drive_heartbeat_consumer_ms) * MS;
    let silent = t - last_hb;
    assert!(
        silent > consumer && silent <= consumer + b.dt,
        "quick stop {} µs after the last heartbeat",
        silent / 1000
    );
    // It brakes, and reports why: EMCY 0x8130 reaches the master.
    assert!(b.drives[0].applied_torque_nm() < 0.0);
    b.run_for(2 * MS);
    let st = b.master.status(b.now);
    assert_eq!(
        st.nodes[0].last_emcy.map(|e| e.code),
        Some(emcy_code::HEARTBEAT)
    );
    // The master sees a drive that stopped itself and quick-stops the others.
    b.run_for(10 * MS);
    assert!(matches!(
        b.master.quick_stop_cause(),
        Some(QuickStopCause::DriveStopped(_))
    ));
    assert!(is_stopped(&b.drives[2]));
}

#[test]
fn drive_quick_stops_on_its_own_when_rpdos_stop() {
    let mut b = Bench::new();
    b.boot();
    b.velocity = [0.0, 2.0, 0.0];
    b.run_for(10 * MS);
    b.filter = Box::new(|_, f, src, _| !(src == End::Master && f.id() == 0x202));
    let last = b
        .log
        .iter()
        .rev()
        .find(|(_, s, f)| *s == End::Master && f.id() == 0x202)
        .unwrap()
        .0;
    let t = b
        .run_until(500 * MS, |b| b.drives[1].state() == State::QuickStopActive)
        .expect("drive 2 quick-stops");
    let timeout = u64::from(b.params.drive_rpdo_timeout_ms) * MS;
    assert!(
        t - last > timeout && t - last <= timeout + b.dt,
        "after {} µs",
        (t - last) / 1000
    );
    b.run_for(4 * MS);
    assert_eq!(
        b.master.status(b.now).nodes[1].last_emcy.map(|e| e.code),
        Some(emcy_code::RPDO_TIMEOUT)
    );
}

#[test]
fn lost_drive_heartbeat_is_reported_and_others_quick_stop() {
    let mut b = Bench::new();
    b.boot();
    b.run_for(200 * MS);
    b.drives[1].set_heartbeat_muted(true);
    let hb = 0x702;
    let last = b.log.iter().rev().find(|(_, _, f)| f.id() == hb).unwrap().0;
    let t = b
        .run_until(1000 * MS, |b| {
            b.has_event(|e| matches!(e, MasterEvent::HeartbeatLost { .. }))
        })
        .expect("loss reported");
    let timeout = u64::from(b.master.config().node_heartbeat_timeout_ms) * MS;
    assert!(
        t - last > timeout && t - last <= timeout + b.dt,
        "reported {} µs after the last heartbeat",
        (t - last) / 1000
    );
    assert!(b.has_event(|e| matches!(e, MasterEvent::HeartbeatLost { node, .. } if *node == n(2))));
    assert_eq!(
        b.master.quick_stop_cause(),
        Some(QuickStopCause::HeartbeatLost(n(2)))
    );
    let st = b.master.status(b.now);
    assert!(st.nodes[1].heartbeat_lost && st.nodes[1].heartbeat_age_ns.unwrap() > timeout);
    // All drives get the quick-stop controlword at the next SYNC and are stopped one cycle later.
    b.run_for(6 * MS);
    for d in &b.drives {
        assert!(is_stopped(d), "node {}", d.node());
    }
    assert_eq!(b.controlwords(0).last().unwrap().1, cw::QUICK_STOP);
    // A reset is refused while the heartbeat is still missing.
    assert_eq!(
        b.master.request_reset(),
        Err(ResetRefused::HeartbeatLost(n(2)))
    );
    // Heartbeat back: the loss clears, the latch stays until an explicit reset.
    b.drives[1].set_heartbeat_muted(false);
    b.run_for(100 * MS);
    assert!(b.has_event(|e| *e == MasterEvent::HeartbeatRestored { node: n(2) }));
    assert!(b.master.quick_stop_cause().is_some());
    assert!(is_stopped(&b.drives[0]));
    b.master.request_reset().unwrap();
    assert!(b.run_until(100 * MS, |b| b.master.all_enabled()).is_some());
}

#[test]
fn emcy_reaches_master_and_fault_quick_stops_the_rest() {
    let mut b = Bench::new();
    b.boot();
    b.run_for(10 * MS);
    let mut out = porter_canopen::TxBuf::new();
    b.drives[0].inject_fault(emcy_code::OVER_CURRENT, false, &mut out);
    let frames: Vec<CanFrame> = out.iter().copied().collect();
    assert_eq!(frames[0].id(), 0x081);
    for f in &frames {
        let _ = b.master.on_frame(b.now, f);
    }
    b.run_for(10 * MS);
    let st = b.master.status(b.now);
    let e = st.nodes[0].last_emcy.expect("EMCY recorded");
    assert_eq!((e.code, e.register & 0x03), (emcy_code::OVER_CURRENT, 0x03));
    assert_eq!(st.nodes[0].emcy_count, 1);
    assert_eq!(st.nodes[0].state, Some(State::Fault));
    assert!(b.has_event(
        |e| matches!(e, MasterEvent::Emcy { node, emcy } if *node == n(1) && emcy.code == 0x2310)
    ));
    assert_eq!(
        b.master.quick_stop_cause(),
        Some(QuickStopCause::DriveFault(n(1)))
    );
    assert!(is_stopped(&b.drives[1]) && is_stopped(&b.drives[2]));
}

#[test]
fn fault_reset_uses_rising_edge_and_waits_for_fault_to_clear() {
    let mut b = Bench::new();
    b.boot();
    b.run_for(10 * MS);
    let mut out = porter_canopen::TxBuf::new();
    b.drives[2].inject_fault(emcy_code::DRIVE_TEMPERATURE, true, &mut out);
    b.run_for(10 * MS);
    assert_eq!(b.drives[2].state(), State::Fault);

    // Cause still present: the edge is sent, the drive stays in Fault, the master gives up
    // and never tries to enable it.
    let from = b.log.len();
    b.master.request_reset().unwrap();
    b.run_for(200 * MS);
    assert_eq!(b.drives[2].state(), State::Fault);
    assert!(b.has_event(|e| *e == MasterEvent::FaultResetFailed { node: n(3) }));
    let words: Vec<u16> = b.log[from..]
        .iter()
        .filter(|(_, s, f)| *s == End::Master && f.id() == 0x203)
        .map(|(_, _, f)| u16::from_le_bytes([f.data()[0], f.data()[1]]))
        .collect();
    let hi = words
        .iter()
        .position(|&w| w == cw::FAULT_RESET)
        .expect("bit 7 high sent");
    assert!(
        hi > 0 && words[hi - 1] & cw::FAULT_RESET_BIT == 0,
        "bit 7 low right before it"
    );
    assert!(
        !words
            .iter()
            .any(|&w| w == cw::SHUTDOWN || w == cw::ENABLE_OPERATION),
        "no enable of a faulted drive"
    );

    // Cause gone: the reset succeeds; enabling starts only after the drive reported it left Fault.
    b.drives[2].clear_fault();
    let from = b.log.len();
    b.master.request_reset().unwrap();
    let t = b
        .run_until(200 * MS, |b| b.master.all_enabled())
        .expect("re-enabled");
    let left_fault = b
        .events
        .iter()
        .find(|(at, e)| {
            *at >= b.log[from].0
                && matches!(e, MasterEvent::StateChanged { node, from: Some(State::Fault), to: Some(State::SwitchOnDisabled) } if *node == n(3))
        })
        .expect("statusword left Fault")
        .0;
    let first_shutdown = b.log[from..]
        .iter()
        .find(|(_, s, f)| {
            *s == End::Master && f.id() == 0x203 && f.data()[..2] == cw::SHUTDOWN.to_le_bytes()
        })
        .unwrap()
        .0;
    assert!(first_shutdown >= left_fault);
    assert!(t > first_shutdown);
    assert!(b.has_event(|e| *e == MasterEvent::ResetDone));
    assert_eq!(b.drives[2].snapshot().fault_code, None);
}

#[test]
fn stale_command_quick_stops_and_blocks_reset() {
    let mut b = Bench::new();
    b.boot();
    b.command = Some(TorqueCommand {
        torque_nm: [0.5, 0.5, 0.0],
    });
    b.run_for(20 * MS);
    b.command = None;
    let t0 = b.now;
    let t = b
        .run_until(100 * MS, |b| b.master.quick_stop_cause().is_some())
        .unwrap();
    let cycles = (t - t0) / b.params.sync_period_ns();
    assert_eq!(
        b.master.quick_stop_cause(),
        Some(QuickStopCause::CommandStale)
    );
    assert!((10..=12).contains(&cycles), "stale after {cycles} cycles");
    b.run_for(6 * MS);
    for d in &b.drives {
        assert!(is_stopped(d));
        assert_eq!(d.applied_torque_nm(), 0.0);
    }
    assert_eq!(b.master.request_reset(), Err(ResetRefused::CommandStale));
    b.command = Some(TorqueCommand::default());
    b.run_for(4 * MS);
    b.master.request_reset().unwrap();
    assert!(b.run_until(100 * MS, |b| b.master.all_enabled()).is_some());
}

#[test]
fn silent_node_gets_reset_communication() {
    let mut b = Bench::new();
    // The IMU's boot-up is lost (it powered up before canio listened).
    b.filter = Box::new(|_, f, _, _| f.id() != 0x704 || f.data() != [0]);
    b.power_on();
    b.run_for(500 * MS);
    assert!(!b.master.all_enabled());
    assert_eq!(
        b.master.status(b.now).nodes[3].phase,
        NodePhase::WaitingBootUp
    );
    b.filter = Box::new(|_, _, _, _| true);
    let t = b
        .run_until(2000 * MS, |b| b.master.all_enabled())
        .expect("boots after reset");
    let reset = b
        .event_time(|e| *e == MasterEvent::ResetCommunicationSent { node: n(4) })
        .unwrap();
    assert_eq!(
        reset,
        u64::from(b.master.config().bootup_wait_ms) * MS + b.dt
    );
    assert!(t > reset);
}

#[test]
fn canio_restart_rides_through() {
    let mut b = Bench::new();
    b.boot();
    b.velocity = [1.0, 1.0, 0.0];
    b.run_for(100 * MS);
    // canio dies: the drives stop on their own.
    b.master_powered = false;
    b.run_for(100 * MS);
    for d in &b.drives {
        assert!(is_stopped(d));
        assert!(d.snapshot().heartbeat_consumer_expired);
    }
    // A new canio finds nodes that are alive but sends no boot-up: it resets and reconfigures them.
    b.master = porter_canopen::Master::new(b.params, MasterConfig::default()).unwrap();
    b.master_powered = true;
    b.events.clear();
    let t0 = b.now;
    let t = b
        .run_until(2000 * MS, |b| b.master.all_enabled())
        .expect("re-enabled");
    assert!(t - t0 < 300 * MS, "took {} ms", (t - t0) / MS);
    assert!(b.has_event(|e| *e == MasterEvent::ResetCommunicationSent { node: n(1) }));
}

#[test]
fn bus_off_latches_and_restart_reboots_the_nodes() {
    let mut b = Bench::new();
    b.boot();
    b.run_for(10 * MS);
    b.master.on_bus_event(b.now, BusEvent::BusOff);
    b.filter = Box::new(|_, _, _, _| false);
    b.run_for(200 * MS);
    assert_eq!(b.master.quick_stop_cause(), Some(QuickStopCause::BusOff));
    assert!(b.master.status(b.now).bus_off);
    assert_eq!(b.master.request_reset(), Err(ResetRefused::BusOff));
    for d in &b.drives {
        assert!(is_stopped(d));
    }
    b.filter = Box::new(|_, _, _, _| true);
    b.master.on_bus_event(b.now, BusEvent::Restarted);
    let up = b
        .run_until(500 * MS, |b| {
            b.master
                .status(b.now)
                .nodes
                .iter()
                .all(|n| n.phase == NodePhase::Operational)
        })
        .expect("nodes rebooted");
    assert!(!b.master.all_enabled(), "the latch holds after the restart");
    let _ = up;
    b.run_for(10 * MS);
    b.master.request_reset().unwrap();
    assert!(b.run_until(200 * MS, |b| b.master.all_enabled()).is_some());
    assert_eq!(b.master.counters().bus_off, 1);
}

#[test]
fn sdo_timeouts_are_retried() {
    let mut b = Bench::new();
    let mut dropped = 0;
    b.filter = Box::new(move |_, f, _, dst| {
        if dst == End::Master && f.id() == 0x581 && dropped < 2 {
            dropped += 1;
            return false;
        }
        true
    });
    b.boot();
    assert_eq!(b.master.counters().sdo_retries, 2);
    assert!(b.has_event(
        |e| matches!(e, MasterEvent::SdoRetry { node, attempt: 2, .. } if *node == n(1))
    ));
}

#[test]
fn wrong_drive_is_refused_at_boot() {
    let p = ProtocolParams::default();
    let mut drives: Vec<Drive> = Axis::ALL
        .iter()
        .map(|&a| Drive::new(DriveConfig::from_params(&p, a)))
        .collect();
    let mut wrong = DriveConfig::from_params(&p, Axis::Posture);
    wrong.rated_torque_mnm = 5_000;
    drives[2] = Drive::new(wrong);
    let mut b = Bench::with_devices(p, MasterConfig::default(), drives);
    b.power_on();
    b.run_for(300 * MS);
    let st = b.master.status(b.now);
    assert_eq!(st.nodes[2].phase, NodePhase::Failed);
    assert_eq!(
        st.nodes[2].failure,
        Some(BootFailure::Mismatch {
            addr: ObjAddr::new(0x6076, 0),
            expected: 20_000,
            got: 5_000
        })
    );
    // Nothing is enabled on an incomplete bus.
    assert!(!st.all_enabled);
    for d in &b.drives {
        assert_ne!(d.state(), State::OperationEnabled);
    }
}

/// Three drives out of their box: another vendor's factory mapping (PowerOnMapping::VENDOR),
/// remappable, or locked.
fn drives_with(mapping: PowerOnMapping, locked: bool) -> Vec<Drive> {
    let p = ProtocolParams::default();
    Axis::ALL
        .iter()
        .map(|&a| {
            let mut c = DriveConfig::from_params(&p, a);
            c.power_on_mapping = mapping;
            c.locked_mapping = locked;
            Drive::new(c)
        })
        .collect()
}

/// A bench whose master boots in `mode` and whose drives are [`drives_with`].
fn bench(mode: ConfigureMode, mapping: PowerOnMapping, locked: bool) -> Bench {
    let cfg = MasterConfig {
        configure: mode,
        ..MasterConfig::default()
    };
    Bench::with_devices(ProtocolParams::default(), cfg, drives_with(mapping, locked))
}

/// The SDO downloads the master sent to `node`, in order: (index, sub, value).
fn downloads(b: &Bench, node: u8) -> Vec<(u16, u8, u32)> {
    b.log
        .iter()
        .filter(|(_, src, f)| *src == End::Master && f.id() == 0x600 + u16::from(node))
        .filter_map(|(_, _, f)| match decode_sdo_request(f) {
            Ok((_, SdoRequest::Download { addr, data })) => {
                Some((addr.index, addr.sub, data.as_u32()))
            }
            _ => None,
        })
        .collect()
}

#[test]
fn write_mode_configures_a_vendor_mapping_by_the_cia301_procedure() {
    assert_eq!(MasterConfig::default().configure, ConfigureMode::Write);
    let mut b = bench(ConfigureMode::Write, PowerOnMapping::VENDOR, false);
    let t = b.boot();
    eprintln!(
        "vendor-mapped drives configured and enabled at {} µs",
        t / 1000
    );
    // Running: every cycle complete (the TPDOs decode with porter's layout).
    let (complete, incomplete) = (b.complete_cycles, b.incomplete_cycles);
    b.run_for(20 * MS);
    assert_eq!(b.incomplete_cycles, incomplete);
    assert_eq!(b.complete_cycles - complete, 10);
    assert_eq!(b.master.counters().malformed, 0);
    // TPDO1 of wheel_left, exactly the procedure, in order.
    let w = downloads(&b, 1);
    let tpdo1: Vec<_> = w
        .iter()
        .copied()
        .filter(|&(i, _, _)| i == od::TPDO1_COMM || i == od::TPDO1_MAP)
        .collect();
    assert_eq!(
        tpdo1,
        [
            (od::TPDO1_COMM, 1, 0x8000_0181),
            (od::TPDO1_MAP, 0, 0),
            (od::TPDO1_MAP, 1, od::DRIVE_TPDO1_MAP[0]),
            (od::TPDO1_MAP, 2, od::DRIVE_TPDO1_MAP[1]),
            (od::TPDO1_MAP, 0, 2),
            (od::TPDO1_COMM, 2, u32::from(od::TRANSMISSION_SYNC_EVERY)),
            (od::TPDO1_COMM, 1, 0x181),
        ]
    );
    // The PDOs are written before the mode and the safety objects.
    let at = |index| w.iter().position(|&(i, _, _)| i == index).unwrap();
    assert!(at(od::RPDO1_MAP) < at(od::MODES_OF_OPERATION));
    assert!(at(od::MODES_OF_OPERATION) < at(od::PRODUCER_HEARTBEAT_TIME));
    assert_eq!(b.master.counters().sdo_aborts, 0);
}

#[test]
fn verify_mode_refuses_a_vendor_mapping_with_the_object_and_both_values() {
    let mut b = bench(ConfigureMode::Verify, PowerOnMapping::VENDOR, false);
    b.power_on();
    b.run_for(300 * MS);
    let st = b.master.status(b.now);
    // TPDO1's second entry: the mode display (8 bits) where porter maps the torque actual.
    assert_eq!(
        st.nodes[0].failure,
        Some(BootFailure::Mismatch {
            addr: ObjAddr::new(od::TPDO1_MAP, 2),
            expected: od::DRIVE_TPDO1_MAP[1],
            got: od::map_entry(od::MODES_OF_OPERATION_DISPLAY, 0, 8),
        })
    );
    assert!(downloads(&b, 1).iter().all(|&(i, _, _)| i != od::TPDO1_MAP));
    assert!(!st.all_enabled);
}

#[test]
fn a_locked_drive_boots_in_verify_mode_and_is_refused_in_write_mode() {
    bench(ConfigureMode::Verify, PowerOnMapping::PORTER, true).boot();
    // Write mode: the first write, invalidating TPDO1, is refused as read only, and the boot
    // says which object.
    let mut b = bench(ConfigureMode::Write, PowerOnMapping::PORTER, true);
    b.power_on();
    b.run_for(300 * MS);
    let st = b.master.status(b.now);
    assert_eq!(
        st.nodes[0].failure,
        Some(BootFailure::SdoAbort {
            addr: ObjAddr::new(od::TPDO1_COMM, 1),
            code: AbortCode::READ_ONLY,
        })
    );
}

#[test]
fn lost_or_late_tpdos() {
    let mut b = Bench::new();
    b.boot();
    b.run_for(10 * MS);
    // Late by more than a period: cycles close incomplete, and the missing-TPDO count trips.
    b.imu.set_tpdo_fault(TpdoFault::Delay { delay_ns: 3 * MS });
    b.run_for(20 * MS);
    assert!(b.incomplete_cycles > 0);
    assert!(b.master.counters().incomplete_cycles > 0);
    b.imu.set_tpdo_fault(TpdoFault::Normal);
    b.run_for(10 * MS);
    b.master.request_reset().ok();
    b.run_for(20 * MS);
    b.drives[0].set_tpdo_fault(TpdoFault::Drop);
    let t0 = b.now;
    let t = b
        .run_until(100 * MS, |b| {
            b.has_event(|e| *e == MasterEvent::TpdoLost { node: n(1) })
        })
        .unwrap();
    assert!(t - t0 <= 6 * b.params.sync_period_ns());
    assert!(matches!(
        b.master.quick_stop_cause(),
        Some(QuickStopCause::TpdoLost(_))
    ));
}

#[test]
fn malformed_frames_are_counted_and_dropped() {
    let mut b = Bench::new();
    b.boot();
    let frames = [
        CanFrame::new(0x181, &[1, 2, 3]).unwrap(), // wrong DLC, known node
        CanFrame::new(0x381, &[0; 4]).unwrap(),    // TPDO3 of a known node: not in catalogue
        CanFrame::new(0x701, &[0x42]).unwrap(),    // bad NMT state
        CanFrame::new(0x185, &[0; 4]).unwrap(),    // unknown node
        CanFrame::new(0x7E5, &[0; 8]).unwrap(),    // LSS: outside the set
        CanFrame::new(0x080, &[]).unwrap(),        // a second SYNC producer
        CanFrame::new(0x581, &[0x60, 0x17, 0x10, 0, 0, 0, 0, 0]).unwrap(), // SDO response nobody asked for
    ];
    for f in &frames {
        assert!(b.master.on_frame(b.now, f).is_err(), "{f:?}");
    }
    let c = b.master.counters();
    assert_eq!(
        (c.malformed, c.unknown_id, c.unexpected, c.sdo_unexpected),
        (3, 2, 1, 1)
    );
    assert_eq!(b.master.status(b.now).nodes[0].malformed, 3);
    // The drives are unaffected.
    b.run_for(10 * MS);
    assert!(b.master.all_enabled());
}

#[test]
fn non_finite_command_is_refused_and_ages() {
    let mut b = Bench::new();
    b.boot();
    b.command = None;
    assert!(
        b.master
            .set_command(&TorqueCommand {
                torque_nm: [0.0, f64::NAN, 0.0]
            })
            .is_err()
    );
    assert_eq!(b.master.counters().commands_rejected, 1);
}

#[test]
fn other_node_ids_and_scaling_work() {
    let mut p = ProtocolParams {
        master_node: n(1),
        ..Default::default()
    };
    p.drives[0].node = n(10);
    p.drives[1].node = n(11);
    p.drives[2].node = n(12);
    p.imu.node = n(20);
    p.drives[2].rated_torque_mnm = 15_000;
    // 0x6072 is in ‰ of the rated torque: control's 12.06 N·m of 15 N·m.
    let mut cfg = MasterConfig::default();
    cfg.drives[2].max_torque_permille = Some(804);
    let mut b = Bench::with(p, cfg);
    b.boot();
    b.command = Some(TorqueCommand {
        torque_nm: [0.5, 0.25, -12.06],
    });
    b.run_for(20 * MS);
    let c = b.master.cycle();
    assert!((c.drives[2].torque_nm + 12.06).abs() <= 0.015);
    assert_eq!(c.drives[2].tpdo1.torque_actual, -804);
    assert_eq!(
        b.controlwords(2).last().map(|(_, w)| *w),
        Some(cw::ENABLE_OPERATION)
    );
    let counters = b.master.counters();
    assert_eq!(
        (counters.malformed, counters.unknown_id, counters.unexpected),
        (0, 0, 0)
    );
    // A drive frame at an old default id is now from an unknown node.
    assert!(
        b.master
            .on_frame(b.now, &CanFrame::new(0x182, &[0; 4]).unwrap())
            .is_err()
    );
    assert_eq!(b.master.counters().unknown_id, 1);
}

#[test]
fn a_tpdo_loss_before_the_first_enable_holds_the_enable_without_a_latch() {
    // Start-up: the IMU is started while the drives are still being configured by SDO. Its
    // TPDOs missing then must not latch a quick stop that only an operator's reset clears
    // (the stack was never ready on the instruction-count rig): the loss is reported and
    // holds the enable, and the boot completes by itself once the TPDOs are back.
    let mut b = Bench::new();
    b.power_on();
    let imu = n(4);
    b.run_until(1000 * MS, |b| {
        b.has_event(|e| *e == MasterEvent::Started { node: imu })
    })
    .expect("the IMU is started");
    assert!(
        !b.master.all_enabled(),
        "the IMU starts before the drives are enabled"
    );
    b.imu.set_tpdo_fault(TpdoFault::Drop);
    let t0 = b.now;
    let lost = b
        .run_until(100 * MS, |b| {
            b.has_event(|e| *e == MasterEvent::TpdoLost { node: imu })
        })
        .expect("the loss is reported");
    let cycles = u64::from(b.master.config().tpdo_missing_cycles);
    assert!(lost - t0 <= (cycles + 1) * b.params.sync_period_ns());
    assert_eq!(b.master.counters().tpdo_losses, 1);
    // Long enough for every drive's configuration to finish: still no latch, nothing enabled.
    b.run_for(300 * MS);
    assert_eq!(b.master.quick_stop_cause(), None);
    assert!(b.master.status(b.now).nodes[3].tpdo_lost);
    for d in &b.drives {
        assert_ne!(d.state(), State::OperationEnabled, "node {}", d.node());
    }
    assert!(!b.master.all_enabled());
    // TPDOs back: restored, and the drives are enabled without a reset.
    b.imu.set_tpdo_fault(TpdoFault::Normal);
    let back = b.now;
    let enabled = b
        .run_until(100 * MS, |b| b.master.all_enabled())
        .expect("enabled once the TPDOs are back");
    assert!(b.has_event(|e| *e == MasterEvent::TpdoRestored { node: imu }));
    // One cycle to see a TPDO again, then the walk's three steps (shutdown, switch on,
    // enable) at two cycles each (the controlword goes with the RPDO after a SYNC, the drive's
    // new state comes back with the next SYNC's TPDO), then the cycle that shows all enabled.
    eprintln!(
        "enabled {} µs after the TPDOs were back",
        (enabled - back) / 1000
    );
    assert!(enabled - back <= 8 * b.params.sync_period_ns());
    assert_eq!(b.master.quick_stop_cause(), None);
    // Once the drives have been enabled, the same loss latches as before.
    b.command = Some(TorqueCommand::default());
    b.run_for(20 * MS);
    b.imu.set_tpdo_fault(TpdoFault::Drop);
    b.run_until(100 * MS, |b| b.master.quick_stop_cause().is_some())
        .expect("latched after the first enable");
    assert_eq!(
        b.master.quick_stop_cause(),
        Some(QuickStopCause::TpdoLost(imu))
    );
}

#[test]
fn a_heartbeat_loss_before_the_first_enable_holds_the_enable_without_a_latch() {
    // The drives are enabled ~100 ms after power-on, before a heartbeat timeout can pass; the
    // IMU's missing TPDOs hold the enable here so that the heartbeat loss comes first.
    let mut b = Bench::new();
    b.power_on();
    let imu = n(4);
    let drive = n(2);
    b.run_until(1000 * MS, |b| {
        b.has_event(|e| *e == MasterEvent::Started { node: imu })
    })
    .expect("the IMU is started");
    b.imu.set_tpdo_fault(TpdoFault::Drop);
    b.run_until(1000 * MS, |b| {
        b.has_event(|e| *e == MasterEvent::Started { node: drive })
    })
    .expect("drive 2 is started");
    b.drives[1].set_heartbeat_muted(true);
    b.run_until(2000 * MS, |b| {
        b.has_event(|e| matches!(e, MasterEvent::HeartbeatLost { node, .. } if *node == drive))
    })
    .expect("the loss is reported");
    assert_eq!(b.master.quick_stop_cause(), None);
    assert!(b.master.status(b.now).nodes[1].heartbeat_lost);
    b.imu.set_tpdo_fault(TpdoFault::Normal);
    b.run_for(50 * MS);
    assert!(
        !b.master.all_enabled(),
        "the lost heartbeat holds the enable"
    );
    b.drives[1].set_heartbeat_muted(false);
    b.run_until(2000 * MS, |b| b.master.all_enabled())
        .expect("enabled once the heartbeat is back");
    assert!(b.has_event(|e| *e == MasterEvent::HeartbeatRestored { node: drive }));
    assert_eq!(b.master.quick_stop_cause(), None);
}

/// The SDO requests the master sent to `node`, in order.
fn requests(b: &Bench, node: u8) -> Vec<SdoRequest> {
    b.log
        .iter()
        .filter(|(_, src, f)| *src == End::Master && f.id() == 0x600 + u16::from(node))
        .filter_map(|(_, _, f)| decode_sdo_request(f).ok().map(|(_, r)| r))
        .collect()
}

#[test]
fn the_master_reads_every_emulated_devices_name_by_segmented_upload() {
    let mut b = Bench::new();
    b.boot();
    let name = |slot| b.master.device_name(slot).unwrap().unwrap().to_string();
    for slot in 0..3 {
        assert_eq!(name(slot), od::DRIVE_DEVICE_NAME);
    }
    assert_eq!(name(3), od::IMU_DEVICE_NAME);
    for node in 1..=4 {
        assert!(
            b.has_event(|e| matches!(e,
            MasterEvent::DeviceName { node: x, name: Ok(nm) } if *x == n(node) && !nm.truncated()))
        );
        // The first request of each boot: the initiate of 0x1008, then its segments with the
        // toggle alternating (29 bytes: 5 segments; the IMU's 19: 3), then 0x1000 or the PDOs.
        let r = requests(&b, node);
        let segments = if node == 4 { 3 } else { 5 };
        assert_eq!(
            r[0],
            SdoRequest::Upload {
                addr: ObjAddr::new(od::DEVICE_NAME, 0)
            }
        );
        for (k, req) in r[1..=segments].iter().enumerate() {
            assert_eq!(*req, SdoRequest::UploadSegment { toggle: k % 2 == 1 });
        }
        assert!(
            matches!(r[segments + 1], SdoRequest::Upload { addr } | SdoRequest::Download { addr, .. } if addr.index != od::DEVICE_NAME)
        );
    }
    assert_eq!(b.master.counters().sdo_aborts, 0);
}

#[test]
fn a_name_longer_than_the_masters_buffer_is_kept_truncated_and_the_drive_boots() {
    let p = ProtocolParams::default();
    let mut drives: Vec<Drive> = Axis::ALL
        .iter()
        .map(|&a| Drive::new(DriveConfig::from_params(&p, a)))
        .collect();
    let mut long = DriveConfig::from_params(&p, Axis::Posture);
    long.device_name = "a vendor's drive with a name far longer than thirty-two bytes";
    drives[2] = Drive::new(long);
    let mut b = Bench::with_devices(p, MasterConfig::default(), drives);
    b.boot();
    let got = *b.master.device_name(2).unwrap().unwrap();
    assert!(got.truncated());
    assert_eq!(got.as_bytes(), &long.device_name.as_bytes()[..32]);
    assert_eq!(got.announced_len(), Some(long.device_name.len() as u32));
    // canio read 5 segments (35 bytes ≥ 32), then aborted the upload and went on.
    let r = requests(&b, 3);
    assert_eq!(
        r[6],
        SdoRequest::Abort {
            addr: ObjAddr::new(od::DEVICE_NAME, 0),
            code: AbortCode::OUT_OF_MEMORY
        }
    );
    assert_eq!(
        r[7],
        SdoRequest::Upload {
            addr: ObjAddr::new(od::DEVICE_TYPE, 0)
        }
    );
    assert_eq!(b.drives[2].state(), State::OperationEnabled);
}

#[test]
fn the_cst_objects_are_written_and_read_back() {
    let mut b = Bench::new();
    b.boot();
    for (d, max) in b.drives.iter().zip([1000, 1000, 603]) {
        let s = d.snapshot();
        assert_eq!(s.interpolation_period, (2, -3), "2 ms SYNC");
        assert_eq!(s.max_torque, max);
        assert_eq!(s.torque_slope, porter_canopen::drive::NO_TORQUE_SLOPE);
    }
    // Written after the mode and before the safety objects.
    let w = downloads(&b, 3);
    let at = |index| w.iter().position(|&(i, _, _)| i == index).unwrap();
    assert!(at(od::MODES_OF_OPERATION) < at(od::INTERPOLATION_TIME_PERIOD));
    assert!(at(od::MAX_TORQUE) < at(od::QUICK_STOP_OPTION));
    assert!(w.contains(&(od::MAX_TORQUE, 0, 603)));
    // A drive asked for more than control's limit applies the limit.
    b.command = Some(TorqueCommand {
        torque_nm: [12.0, -11.0, 15.0],
    });
    b.run_for(10 * MS);
    let applied: Vec<f64> = b.drives.iter().map(|d| d.applied_torque_nm()).collect();
    assert_eq!(applied, [10.0, -10.0, 12.06]);
    // A slope written and read back too, when configured.
    let mut cfg = MasterConfig::default();
    cfg.drives[1].torque_slope_permille_s = Some(250_000);
    let mut b = Bench::with(ProtocolParams::default(), cfg);
    b.boot();
    assert_eq!(b.drives[1].snapshot().torque_slope, 250_000);
}

#[test]
fn vendor_writes_go_last_and_a_missing_object_fails_the_boot_naming_it() {
    let mut cfg = MasterConfig::default();
    cfg.drives[0].vendor = vec![VendorWrite {
        addr: ObjAddr::new(od::QUICK_STOP_DAMPING, 0),
        data: SdoData::u16(2500),
    }];
    let mut b = Bench::with(ProtocolParams::default(), cfg.clone());
    b.boot();
    // Written after porter's objects (0x1017 is their last), then read back, then NMT start.
    let r = requests(&b, 1);
    let last = r.len() - 1;
    assert_eq!(
        r[last - 1..],
        [
            SdoRequest::Download {
                addr: ObjAddr::new(od::QUICK_STOP_DAMPING, 0),
                data: SdoData::u16(2500)
            },
            SdoRequest::Upload {
                addr: ObjAddr::new(od::QUICK_STOP_DAMPING, 0)
            }
        ]
    );
    assert_eq!(
        r[last - 2].addr(),
        Some(ObjAddr::new(od::PRODUCER_HEARTBEAT_TIME, 0))
    );
    // The drive brakes with it: 2.5 N·m per rad/s.
    b.velocity = [1.0, 0.0, 0.0];
    b.master.request_quick_stop();
    b.run_for(6 * MS);
    assert_eq!(b.drives[0].applied_torque_nm(), -2.5);

    // An object the drive does not have: 0x06020000, the boot of that drive fails with it.
    cfg.drives[0].vendor.push(VendorWrite {
        addr: ObjAddr::new(0x2345, 1),
        data: SdoData::i8(-3),
    });
    let mut b = Bench::with(ProtocolParams::default(), cfg);
    b.power_on();
    b.run_for(300 * MS);
    let st = b.master.status(b.now);
    assert_eq!(st.nodes[0].phase, NodePhase::Failed);
    let failure = BootFailure::SdoAbort {
        addr: ObjAddr::new(0x2345, 1),
        code: AbortCode::NO_OBJECT,
    };
    assert_eq!(st.nodes[0].failure, Some(failure));
    assert!(b.has_event(|e| *e
        == MasterEvent::BootFailed {
            node: n(1),
            failure
        }));
    assert_eq!(b.drives[0].snapshot().nmt, DeviceNmt::PreOperational);
    assert!(!st.all_enabled);
}

#[test]
fn boots_in_verify_mode() {
    let cfg = MasterConfig {
        configure: ConfigureMode::Verify,
        ..MasterConfig::default()
    };
    let mut b = Bench::with(ProtocolParams::default(), cfg.clone());
    let t = b.boot();
    let mut b = Bench::with(ProtocolParams::default(), cfg);
    b.dt = b.params.sync_period_ns();
    let t_sync = b.boot();
    eprintln!(
        "verify mode: Operation enabled at {} µs, ticking every 2 ms at {} ms",
        t / 1000,
        t_sync / MS
    );
    assert!(t < 100 * MS && t_sync < 200 * MS);
}
