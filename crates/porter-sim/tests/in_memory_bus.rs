//! canio's `Master` and the `SimulatedRobot` on an in-memory bus with a simulated clock (1 ms
//! steps, like the shell's interval), with the shipped configuration: boot, the plant driven
//! through the bus, each injected fault, and the drives stopping on their own.

mod common;

use common::{End, MS, Rig, T0};
use porter_canopen::cia402::State;
use porter_canopen::master::{MasterEvent, QuickStopReason};
use porter_canopen::od::emcy_code;
use porter_canopen::{Axis, DeviceNmt, NodeId, TorqueCommand};

fn n(x: u8) -> NodeId {
    NodeId::new(x).unwrap()
}

fn stopped(s: State) -> bool {
    matches!(s, State::QuickStopActive | State::SwitchOnDisabled)
}

#[test]
fn boots_to_operation_enabled_and_cycles_at_the_sync_rate() {
    let mut r = Rig::new(&[]);
    let t = r.boot();
    eprintln!("all drives Operation enabled {} ms after power-on", t / MS);
    assert!(t < 100 * MS, "enabled after {} ms", t / MS);
    for a in Axis::ALL {
        let s = r.robot.drive(a).status();
        assert_eq!(s.nmt, DeviceNmt::Operational, "{a:?}");
        assert_eq!(s.state, State::OperationEnabled, "{a:?}");
        assert_eq!(s.mode_of_operation, 10, "{a:?} in CST");
    }
    assert_eq!(r.robot.imu().nmt(), DeviceNmt::Operational);
    for node in 1..=4 {
        assert!(
            r.event_time(|e| *e == MasterEvent::Started { node: n(node) })
                .is_some()
        );
    }
    // One second of steady state: 500 complete cycles, 20 heartbeats per node (50 ms).
    // (Cycles during the boot are incomplete: a node sends TPDOs only once started.)
    let (c0, t0, inc0) = (
        r.complete_cycles,
        r.now,
        r.master.counters().incomplete_cycles,
    );
    r.run_for(1_000 * MS);
    assert_eq!(r.complete_cycles - c0, 500);
    for node in 1..=4u16 {
        let hb = r
            .frames(0x700 + node)
            .into_iter()
            .filter(|(t, _)| *t > t0)
            .count();
        assert_eq!(hb, 20, "heartbeats of node {node} in 1 s");
    }
    let c = r.master.counters();
    assert_eq!((c.malformed, c.unknown_id, c.sdo_aborts), (0, 0, 0));
    assert_eq!(c.incomplete_cycles, inc0);
    assert_eq!(r.robot.counters().malformed, 0);
    assert_eq!(r.master.quick_stop_reason(), None);
    // Standing still: the IMU reads g on z, the drives read zero.
    let cy = r.master.cycle();
    assert_eq!(cy.imu.accel_m_s2, [0.0, 0.0, 9.81]);
    assert!(
        cy.drives
            .iter()
            .all(|d| d.velocity_rad_s == 0.0 && d.torque_nm == 0.0)
    );
}

#[test]
fn wheel_torque_spins_the_wheel_to_torque_over_damping() {
    let mut r = Rig::new(&[]);
    r.boot();
    let (jw, bw) = (r.cfg.plant.wheel_inertia, r.cfg.plant.wheel_damping);
    let tau = 0.5;
    r.command = Some(TorqueCommand {
        torque_nm: [tau, tau, 0.0],
    });
    r.run_until(10 * MS, |r| {
        r.robot.drive(Axis::WheelLeft).applied_torque_nm() == tau
    })
    .expect("the drive applies the command");
    // The command reached the drive in the step at `ta`, which integrated its 1 ms with it:
    // after 999 more steps it has acted for exactly 1 s. φ̇(t) = τ/b (1 − e^(−b t / J)).
    r.run_for(999 * MS);
    let want = tau / bw * (1.0 - (-bw * 1.0 / jw).exp());
    let st = r.robot.plant().state;
    assert!(
        (st.phi_dot_left - want).abs() < 1e-9,
        "{} vs {want}",
        st.phi_dot_left
    );
    assert_eq!(st.phi_dot_left, st.phi_dot_right);
    // The master reads it through TPDO2 (sampled at the last SYNC, ≤ 2 ms ago: φ̈ ≈ 3.7 rad/s²).
    let cy = *r.master.cycle();
    assert!((cy.drives[0].velocity_rad_s - st.phi_dot_left).abs() < 0.01);
    assert!((cy.drives[0].torque_nm - tau).abs() < 1e-12);
    // Steady state τ/b = 10 rad/s (J/b = 1 s; 20 s later e^−20 is 2e-9).
    r.run_for(20_000 * MS);
    let st = r.robot.plant().state;
    assert!(
        (st.phi_dot_left - tau / bw).abs() < 1e-6,
        "{}",
        st.phi_dot_left
    );
    let cy = *r.master.cycle();
    let lsb = r.params.drive(Axis::WheelLeft).rad_per_count();
    for i in 0..2 {
        assert!(
            (cy.drives[i].velocity_rad_s - tau / bw).abs() <= lsb,
            "master reads {} rad/s",
            cy.drives[i].velocity_rad_s
        );
        // Position sampled at the SYNC, ≤ 2 ms before now, at 10 rad/s.
        assert!((cy.drives[i].position_rad - st.phi_left).abs() <= 10.0 * 2e-3 + lsb);
    }
    let (v, w) = r.robot.plant().v_omega(st.phi_dot_left, st.phi_dot_right);
    assert!((v - 1.0).abs() < 1e-6 && w == 0.0);
    assert_eq!(
        r.robot.plant().state.theta,
        0.0,
        "no turn: the roll stays upright"
    );
    assert_eq!(r.master.quick_stop_reason(), None);
}

#[test]
fn posture_torque_minus_h_m_g_sin_theta_holds_the_roll_and_zero_lets_it_fall() {
    let mut r = Rig::new(&[]);
    r.boot();
    let rb = r.cfg.robot;
    let hmg = rb.h * rb.m * rb.g;
    // −3.0 N·m is exactly 150 ‰ of the posture drive's 20 N·m.
    r.command = Some(TorqueCommand {
        torque_nm: [0.0, 0.0, -3.0],
    });
    r.run_until(10 * MS, |r| {
        r.robot.drive(Axis::Posture).applied_torque_nm() == -3.0
    })
    .expect("the posture drive applies the command");
    let tau = r.robot.drive(Axis::Posture).applied_torque_nm();
    // The roll angle where τ = −h M g sin θ.
    let theta0 = (-tau / hmg).asin();
    assert!((theta0 - 0.05557).abs() < 1e-4, "{theta0}");
    {
        let p = r.robot.plant_mut();
        p.state.theta = theta0;
        p.state.theta_dot = 0.0;
    }
    r.run_for(2_000 * MS);
    let p = r.robot.plant();
    assert!(
        (p.state.theta - theta0).abs() < 1e-9,
        "θ drifted to {}",
        p.state.theta
    );
    assert!(p.theta_ddot.abs() < 1e-9, "θ̈ = {}", p.theta_ddot);
    let cy = *r.master.cycle();
    let lsb = r.params.drive(Axis::Posture).rad_per_count();
    assert!((cy.drives[2].position_rad - theta0).abs() <= lsb / 2.0 + 1e-12);
    assert!((cy.drives[2].torque_nm - tau).abs() < 1e-12);
    // The IMU sees the lean: specific force g rolled by θ (y = g sin θ, z = g cos θ).
    let imu_lsb = r.params.imu.accel_lsb_m_s2;
    assert!((cy.imu.accel_m_s2[1] - rb.g * theta0.sin()).abs() <= imu_lsb / 2.0 + 1e-12);
    assert!((cy.imu.accel_m_s2[2] - rb.g * theta0.cos()).abs() <= imu_lsb / 2.0 + 1e-12);
    assert_eq!(r.robot.counters().end_stop_hits, 0);

    // Without the torque gravity tips it onto the end stop (inelastic: it stays there).
    r.command = Some(TorqueCommand::default());
    let t_release = r.now;
    let limit = r.cfg.plant.roll_limit;
    let t_stop = r
        .run_until(2_000 * MS, |r| r.robot.plant().state.theta == limit)
        .expect("falls onto the end stop");
    let fall = (t_stop - t_release) as f64 * 1e-9;
    eprintln!("fell from {theta0:.4} rad to the {limit} rad stop in {fall:.3} s");
    // Linearised: θ ≈ θ0 cosh(λ t), λ ≈ 4.3/s: about 0.6 s; sin θ < θ makes it a bit slower.
    assert!((0.5..0.8).contains(&fall), "{fall} s");
    r.run_for(100 * MS);
    assert_eq!(r.robot.plant().state.theta, limit);
    assert_eq!(r.robot.counters().end_stop_hits, 1);
    assert!((r.master.cycle().drives[2].position_rad - limit).abs() <= lsb / 2.0 + 1e-12);
}

#[test]
fn imu_reports_the_turn_through_the_bus() {
    let mut r = Rig::new(&[]);
    r.boot();
    r.command = Some(TorqueCommand {
        torque_nm: [0.3, 0.5, 0.0],
    });
    r.run_for(3_000 * MS);
    let truth = r.robot.plant().imu();
    let st = r.robot.plant().state;
    let (_, w) = r.robot.plant().v_omega(st.phi_dot_left, st.phi_dot_right);
    assert!(w > 0.9, "turning at {w} rad/s");
    assert!((truth.rate[2] - w * st.theta.cos()).abs() < 1e-12);
    let cy = *r.master.cycle();
    let (rl, al) = (r.params.imu.rate_lsb_rad_s, r.params.imu.accel_lsb_m_s2);
    for k in 0..3 {
        assert!(
            (cy.imu.rate_rad_s[k] - truth.rate[k]).abs() <= 2.0 * rl,
            "rate[{k}] {} vs {}",
            cy.imu.rate_rad_s[k],
            truth.rate[k]
        );
        assert!(
            (cy.imu.accel_m_s2[k] - truth.accel[k]).abs() <= 2.0 * al,
            "accel[{k}] {} vs {}",
            cy.imu.accel_m_s2[k],
            truth.accel[k]
        );
    }
}

#[test]
fn injected_emcy_faults_the_drive_until_cleared_and_reset() {
    let mut r = Rig::new(&["0.2:wheel_left:emcy=0x2310", "0.5:wheel_left:clear-fault"]);
    r.boot();
    let tf = r
        .run_until(1_000 * MS, |r| r.robot.counters().faults_fired == 1)
        .unwrap();
    assert_eq!(tf - T0, 200 * MS);
    let d = r.robot.drive(Axis::WheelLeft);
    assert_eq!(d.state(), State::Fault);
    assert_eq!(d.applied_torque_nm(), 0.0);
    assert_eq!(d.status().fault_code, Some(0x2310));
    let emcy = r.frames(0x081);
    let (t, f) = emcy.last().unwrap();
    assert_eq!(*t, tf);
    // Code 0x2310, error register generic | current.
    assert_eq!(f.data(), &[0x10, 0x23, 0x03, 0, 0, 0, 0, 0]);
    r.run_for(10 * MS);
    assert_eq!(
        r.master.quick_stop_reason(),
        Some(QuickStopReason::DriveFault(n(1)))
    );
    assert_eq!(
        r.master.status(r.now).nodes[0].last_emcy.map(|e| e.code),
        Some(0x2310)
    );
    assert!(stopped(r.robot.drive(Axis::WheelRight).state()));
    assert!(stopped(r.robot.drive(Axis::Posture).state()));

    // The cause persists: a fault reset fails.
    r.run_to(0.25);
    r.master.request_reset().unwrap();
    r.run_to(0.45);
    assert!(
        r.event_time(|e| *e == MasterEvent::FaultResetFailed { node: n(1) })
            .is_some()
    );
    assert_eq!(r.robot.drive(Axis::WheelLeft).state(), State::Fault);

    // clear-fault at 0.5 s: now the reset succeeds and the walk re-enables every drive.
    r.run_to(0.55);
    assert_eq!(r.robot.counters().faults_fired, 2);
    r.master.request_reset().unwrap();
    let t_ok = r
        .run_until(200 * MS, |r| r.master.all_enabled())
        .expect("re-enabled after the reset");
    assert!(t_ok - (T0 + 550 * MS) < 50 * MS, "{} ms", (t_ok - T0) / MS);
    assert!(r.event_time(|e| *e == MasterEvent::ResetDone).is_some());
    assert_eq!(r.robot.drive(Axis::WheelLeft).status().fault_code, None);
    assert_eq!(r.master.quick_stop_reason(), None);
    // The drive said "error reset" (EMCY 0x0000) when the fault went.
    assert!(r.emcys(1).iter().any(|&(t, c)| t > T0 + 550 * MS && c == 0));
}

#[test]
fn heartbeat_stop_is_seen_by_the_master_and_resume_restores_it() {
    let mut r = Rig::new(&["0.2:wheel_right:heartbeat-stop", "0.6:2:heartbeat-resume"]);
    r.boot();
    r.run_to(0.7);
    let hb = r.frames(0x702);
    let t_last = hb
        .iter()
        .map(|(t, _)| *t)
        .filter(|&t| t <= T0 + 200 * MS)
        .max()
        .unwrap();
    assert!(
        !hb.iter()
            .any(|(t, _)| (T0 + 200 * MS..T0 + 600 * MS).contains(t)),
        "no heartbeat of node 2 while stopped"
    );
    let t_lost = r
        .event_time(|e| matches!(e, MasterEvent::HeartbeatLost { node, .. } if *node == n(2)))
        .expect("the master reports the lost heartbeat");
    let silent = t_lost - t_last;
    let timeout = u64::from(r.cfg.can.node_heartbeat_timeout_ms) * MS;
    assert!(
        silent > timeout && silent <= timeout + MS,
        "lost after {} µs",
        silent / 1000
    );
    assert!(matches!(
        r.master.status(t_lost).quick_stop,
        Some(QuickStopReason::HeartbeatLost(x)) if x == n(2)
    ));
    // Heartbeats again within one producer period of the resume.
    let t_back = hb
        .iter()
        .map(|(t, _)| *t)
        .find(|&t| t >= T0 + 600 * MS)
        .unwrap();
    assert!(t_back - (T0 + 600 * MS) <= 50 * MS);
    assert!(
        r.event_time(|e| *e == MasterEvent::HeartbeatRestored { node: n(2) })
            .is_some()
    );
    // The drive itself kept working.
    assert_eq!(
        r.robot.drive(Axis::WheelRight).status().nmt,
        DeviceNmt::Operational
    );
}

#[test]
fn tpdo_drop_starves_the_master_of_that_node() {
    let mut r = Rig::new(&["0.2:imu:tpdo-drop", "0.3:imu:tpdo-normal"]);
    r.boot();
    r.run_to(0.4);
    let window = T0 + 200 * MS + 1..=T0 + 300 * MS;
    // The SYNC at 200 ms came before the fault (the master ticks first), the one at 300 ms
    // before tpdo-normal: every SYNC in (200, 300] ms lost its two IMU TPDOs.
    let syncs = r
        .frames(0x080)
        .into_iter()
        .filter(|(t, _)| window.contains(t))
        .count();
    assert_eq!(syncs, 50);
    assert_eq!(r.robot.imu().counters().tpdos_dropped, 2 * syncs as u32);
    for id in [0x184, 0x284] {
        assert!(!r.frames(id).iter().any(|(t, _)| window.contains(t)));
    }
    let t_lost = r
        .event_time(|e| *e == MasterEvent::TpdoLost { node: n(4) })
        .expect("the master reports the lost TPDOs");
    let after = t_lost - (T0 + 200 * MS);
    let cycles = u64::from(r.cfg.can.tpdo_missing_cycles);
    assert!(
        after >= cycles * 2 * MS && after <= (cycles + 1) * 2 * MS,
        "TpdoLost {} ms after the drop",
        after / MS
    );
    assert_eq!(
        r.master.quick_stop_reason(),
        Some(QuickStopReason::TpdoLost(n(4)))
    );
    // Back after tpdo-normal.
    let back = r
        .frames(0x184)
        .into_iter()
        .find(|(t, _)| *t > T0 + 300 * MS)
        .unwrap()
        .0;
    assert!(back - (T0 + 300 * MS) <= 2 * MS);
    assert!(
        r.event_time(|e| *e == MasterEvent::TpdoRestored { node: n(4) })
            .is_some()
    );
}

#[test]
fn tpdo_delay_shifts_the_tpdos_behind_the_sync() {
    let mut r = Rig::new(&["0.2:posture:tpdo-delay=1", "0.4:posture:tpdo-normal"]);
    r.boot();
    r.run_to(0.2);
    let (c0, inc0) = (r.complete_cycles, r.master.counters().incomplete_cycles);
    r.run_to(0.6);
    // Time from each SYNC to the posture drive's next TPDO1.
    let tpdo = r.frames(0x183);
    let lag = |t_sync: u64| {
        tpdo.iter()
            .map(|(t, _)| *t)
            .find(|&t| t >= t_sync)
            .map(|t| t - t_sync)
            .unwrap()
    };
    for (t, _) in r.frames(0x080) {
        if !(T0 + 100 * MS..=T0 + 590 * MS).contains(&t) {
            continue;
        }
        let want = if t > T0 + 200 * MS && t <= T0 + 400 * MS {
            MS
        } else {
            0
        };
        assert_eq!(lag(t), want, "SYNC at {} ms", (t - T0) / MS);
    }
    // 1 ms late still completes every 2 ms cycle: nothing lost, no quick stop.
    assert_eq!(r.complete_cycles - c0, 200);
    assert_eq!(r.master.counters().incomplete_cycles, inc0);
    assert_eq!(r.master.quick_stop_reason(), None);
    assert!(r.master.all_enabled());
}

#[test]
fn drives_quick_stop_on_their_own_when_the_master_dies() {
    let mut r = Rig::new(&[]);
    r.boot();
    r.command = Some(TorqueCommand {
        torque_nm: [0.5, 0.5, 0.0],
    });
    r.run_for(2_000 * MS);
    let v0 = r.robot.plant().state.phi_dot_left;
    assert!((v0 - 8.647).abs() < 0.01, "{v0}");
    // canio dies: no SYNC, RPDO or heartbeat any more.
    r.master_on = false;
    let last_rpdo = r.frames(0x201).last().unwrap().0;
    let last_hb = r.frames(0x77F).last().unwrap().0;
    let t_qs = r
        .run_until(500 * MS, |r| {
            r.robot.drive(Axis::WheelLeft).state() == State::QuickStopActive
        })
        .expect("quick stop");
    let deadline = u64::from(r.cfg.can.drive_rpdo_timeout_ms) * MS;
    assert!(t_qs - last_rpdo > deadline && t_qs - last_rpdo <= deadline + MS);
    // It reports why: EMCY 0x8250 (RPDO timeout), at the moment it stopped.
    assert!(r.emcys(1).contains(&(t_qs, emcy_code::RPDO_TIMEOUT)));
    assert!(r.emcys(2).contains(&(t_qs, emcy_code::RPDO_TIMEOUT)));
    // Braking: −min(1 N·m·s/rad · φ̇, 3 N·m) until 0.05 rad/s; analytically
    // ln(68.6/63) + ln(3/0.05)/21 = 0.086 + 0.195 s.
    let t_still = r
        .run_until(1_000 * MS, |r| {
            r.robot.plant().state.phi_dot_left.abs() < 0.05
        })
        .unwrap();
    let brake = (t_still - t_qs) as f64 * 1e-9;
    assert!((brake - 0.281).abs() < 0.01, "braked in {brake} s");
    r.run_for(5 * MS);
    for a in Axis::ALL {
        assert_eq!(r.robot.drive(a).state(), State::SwitchOnDisabled, "{a:?}");
        assert_eq!(r.robot.drive(a).applied_torque_nm(), 0.0);
    }
    // The heartbeat consumer expired too: EMCY 0x8130, 50 ms after the last heartbeat.
    let consumer = u64::from(r.cfg.can.drive_heartbeat_consumer_ms) * MS;
    let (t_hb, _) = *r
        .emcys(3)
        .iter()
        .find(|(_, c)| *c == emcy_code::HEARTBEAT)
        .expect("EMCY 0x8130");
    assert!(t_hb - last_hb > consumer && t_hb - last_hb <= consumer + MS);
}

#[test]
fn drives_quick_stop_on_their_own_when_only_the_master_heartbeat_stops() {
    let mut r = Rig::new(&[]);
    r.boot();
    r.command = Some(TorqueCommand {
        torque_nm: [0.5, 0.5, 0.0],
    });
    r.run_for(500 * MS);
    let hb = 0x700 + u16::from(r.params.master_node.get());
    r.filter = Box::new(move |_, f, src| !(src == End::Master && f.id() == hb));
    let last_hb = r.frames(hb).last().unwrap().0;
    let t = r
        .run_until(500 * MS, |r| {
            r.robot.drive(Axis::WheelLeft).state() == State::QuickStopActive
        })
        .expect("quick stop");
    let consumer = u64::from(r.cfg.can.drive_heartbeat_consumer_ms) * MS;
    assert!(t - last_hb > consumer && t - last_hb <= consumer + MS);
    assert!(r.emcys(1).contains(&(t, emcy_code::HEARTBEAT)));
    assert!(
        r.robot.drive(Axis::WheelLeft).applied_torque_nm() < 0.0,
        "braking"
    );
    r.run_for(10 * MS);
    assert!(matches!(
        r.master.quick_stop_reason(),
        Some(QuickStopReason::DriveStopped(_))
    ));
}
