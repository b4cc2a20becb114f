//! canio's `Master` and the `SimulatedRobot` on an in-memory bus with a simulated clock (1 ms
//! steps, like the shell's interval), with the shipped configuration: boot, the plant driven
//! through the bus, each injected fault, and the drives stopping on their own.

mod common;

use common::{End, MS, Rig, Stepped, T0};
use porter_canopen::cia402::State;
use porter_canopen::master::{MasterEvent, QuickStopCause};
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
    let mut r = Rig::ideal(&[]);
    let t = r.boot();
    eprintln!("all drives Operation enabled {} ms after power-on", t / MS);
    assert!(t < 100 * MS, "enabled after {} ms", t / MS);
    for a in Axis::ALL {
        let s = r.robot.drive(a).snapshot();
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
    assert_eq!(r.master.quick_stop_cause(), None);
    // Standing still (upright: pitch 0 is an equilibrium without torque), ideal sensors: the IMU
    // reads g on z, the drives read zero.
    let cy = r.master.cycle();
    assert_eq!(cy.imu.accel_m_s2, [0.0, 0.0, 9.81]);
    assert!(
        cy.drives
            .iter()
            .all(|d| d.velocity_rad_s == 0.0 && d.torque_nm == 0.0)
    );
}

#[test]
fn differential_wheel_torque_spins_the_robot_in_place_to_torque_over_damping() {
    // The wheels carry the whole robot now (no-slip, the WIP in pitch): a common torque would
    // tip it over without a balance controller, an opposite one (Σ = 0) turns it on the spot
    // and leaves pitch and travel alone. τ_R = −τ_L = τ: I_ω ω̇ = (d/2r)(2τ − b d ω / r), so
    // each wheel goes to φ̇ = τ/b with T = I_ω · 2r² / (b d²).
    let mut r = Rig::ideal(&[]);
    r.boot();
    let (p, rb) = (r.cfg.plant, r.cfg.robot);
    let (d, bw) = (p.track_width, p.wheel_damping);
    let i_omega = p.yaw_inertia
        + p.wheel_mass * d * d / 2.0
        + p.wheel_inertia * d * d / (2.0 * rb.r * rb.r)
        + p.wheel_inertia;
    let t_yaw = i_omega * 2.0 * rb.r * rb.r / (bw * d * d);
    assert!((t_yaw - 7.775).abs() < 1e-9, "{t_yaw}");
    let tau = 0.5;
    r.command = Some(TorqueCommand {
        torque_nm: [-tau, tau, 0.0],
    });
    r.run_until(10 * MS, |r| {
        r.robot.drive(Axis::WheelRight).applied_torque_nm() == tau
            && r.robot.drive(Axis::WheelLeft).applied_torque_nm() == -tau
    })
    .expect("the drives apply the command");
    // The command reached the drives in the step at `ta`, which integrated its 1 ms with it:
    // after 999 more steps it has acted for exactly 1 s. φ̇_R(t) = τ/b (1 − e^(−t/T)).
    r.run_for(999 * MS);
    let want = tau / bw * (1.0 - (-1.0 / t_yaw).exp());
    let st = r.robot.plant().state;
    assert!(
        (st.phi_dot_right - want).abs() < 1e-9,
        "{} vs {want}",
        st.phi_dot_right
    );
    assert_eq!(st.phi_dot_left, -st.phi_dot_right);
    assert_eq!((st.pitch, st.pitch_rate, st.distance), (0.0, 0.0, 0.0));
    // The master reads it through TPDO2 (sampled at the last SYNC, ≤ 2 ms ago: φ̈ ≈ 1.1 rad/s²).
    let cy = *r.master.cycle();
    assert!((cy.drives[1].velocity_rad_s - st.phi_dot_right).abs() < 0.01);
    assert!((cy.drives[1].torque_nm - tau).abs() < 1e-12);
    assert!((cy.drives[0].torque_nm + tau).abs() < 1e-12);
    // 20 s later: e^(−21/T) = 0.067 of the way is left.
    r.run_for(20_000 * MS);
    let st = r.robot.plant().state;
    let want = tau / bw * (1.0 - (-21.0 / t_yaw).exp());
    assert!(
        (st.phi_dot_right - want).abs() < 1e-6,
        "{} vs {want}",
        st.phi_dot_right
    );
    let cy = *r.master.cycle();
    let lsb = r.params.drive(Axis::WheelLeft).rad_per_count();
    // φ̈ = (τ/b)/T e^(−21/T) = 0.087 rad/s²: the last SYNC's sample differs by < 0.2 mrad/s.
    assert!((cy.drives[1].velocity_rad_s - st.phi_dot_right).abs() <= lsb + 2e-4);
    assert!((cy.drives[0].velocity_rad_s - st.phi_dot_left).abs() <= lsb + 2e-4);
    // Position sampled at the SYNC, ≤ 2 ms before now, at ≈ 9.3 rad/s.
    assert!((cy.drives[1].position_rad - st.phi_right).abs() <= 10.0 * 2e-3 + lsb);
    let (v, w) = r.robot.plant().current_v_omega();
    assert_eq!(v, 0.0);
    assert!((w - rb.r * 2.0 * st.phi_dot_right / d).abs() < 1e-12 && w > 4.6);
    assert_eq!(
        r.robot.plant().state.theta,
        0.0,
        "turning on the spot, v·ω = 0: the roll stays upright"
    );
    assert_eq!(r.robot.truth().tipped, 0);
    assert_eq!(r.master.quick_stop_cause(), None);
}

#[test]
fn a_common_wheel_torque_tips_it_backward_and_the_encoders_read_relative_to_the_base() {
    let mut r = Rig::ideal(&[]);
    r.boot();
    let lim = r.cfg.plant.pitch_limit;
    r.command = Some(TorqueCommand {
        torque_nm: [0.5, 0.5, 0.0],
    });
    let t_cmd = r.now;
    // The drives' reaction pitches the base backward (ψ̈ = −0.765 rad/s² at first), and the
    // unstable WIP (λ = 5.16 /s) does the rest.
    let t_tip = r
        .run_until(3_000 * MS, |r| r.robot.plant().tipped().is_some())
        .expect("tips over");
    eprintln!(
        "tipped backward {} ms after the command",
        (t_tip - t_cmd) / MS
    );
    // ψ ≈ ψ̈0/λ² (cosh λt − 1) = 0.6 → cosh λt = 21.9: t ≈ 0.73 s (the nonlinear fall is slower).
    assert!((700..1000).contains(&((t_tip - t_cmd) / MS)));
    let p = r.robot.plant();
    assert_eq!(p.state.pitch, -lim);
    let truth = r.robot.truth();
    assert_eq!(
        (truth.tipped, truth.tip_cause),
        (1, porter_topics::PlantTruth::TIP_PITCH)
    );
    assert_eq!(r.robot.counters().tip_overs, 1);
    // Lying still on the rear bumper: the drives read φ_i − ψ = φ_i + 0.6 rad, no speed.
    r.run_for(10 * MS);
    let p = r.robot.plant();
    let cy = *r.master.cycle();
    let lsb = r.params.drive(Axis::WheelLeft).rad_per_count();
    assert!((cy.drives[0].position_rad - (p.state.phi_left + lim)).abs() <= lsb / 2.0 + 1e-12);
    assert!((cy.drives[1].position_rad - (p.state.phi_right + lim)).abs() <= lsb / 2.0 + 1e-12);
    assert_eq!(
        (cy.drives[0].velocity_rad_s, cy.drives[1].velocity_rad_s),
        (0.0, 0.0)
    );
    // The IMU reads gravity rotated by R_y(−0.6)ᵀ: [g sin 0.6, 0, g cos 0.6].
    let g = r.cfg.robot.g;
    let al = r.params.imu.accel_lsb_m_s2;
    assert!((cy.imu.accel_m_s2[0] - g * lim.sin()).abs() <= al / 2.0 + 1e-12);
    assert_eq!(cy.imu.accel_m_s2[1], 0.0);
    assert!((cy.imu.accel_m_s2[2] - g * lim.cos()).abs() <= al / 2.0 + 1e-12);
}

#[test]
fn shipped_sensor_noise_and_biases_reach_the_master() {
    // The shipped [plant.sensors], robot at rest: 1000 SYNC cycles (2 s) of what canio reads.
    let mut r = Rig::new(&[]);
    r.boot();
    let sn = r.cfg.plant.sensors;
    let g = r.cfg.robot.g;
    let mut seen = 0;
    let mut x: Vec<[f64; 5]> = Vec::new();
    while x.len() < 1000 {
        r.step();
        if r.complete_cycles != seen {
            seen = r.complete_cycles;
            let cy = r.master.cycle();
            x.push([
                cy.imu.accel_m_s2[0],
                cy.imu.accel_m_s2[2],
                cy.imu.rate_rad_s[1],
                cy.drives[0].velocity_rad_s,
                cy.drives[2].torque_nm,
            ]);
        }
    }
    let n = x.len() as f64;
    // (true value + bias, std): accel x, accel z, rate y, wheel velocity, posture torque.
    let want = [
        (sn.imu_accel_bias[0], sn.imu_accel_noise),
        (g + sn.imu_accel_bias[2], sn.imu_accel_noise),
        (sn.imu_rate_bias[1], sn.imu_rate_noise),
        (0.0, sn.velocity_noise),
        (0.0, sn.torque_noise),
    ];
    for (k, (mean_want, std_want)) in want.into_iter().enumerate() {
        let mean = x.iter().map(|s| s[k]).sum::<f64>() / n;
        let std = (x.iter().map(|s| (s[k] - mean).powi(2)).sum::<f64>() / n).sqrt();
        eprintln!("channel {k}: mean {mean:.5} (want {mean_want}), std {std:.5} (want {std_want})");
        // 1000 samples: the mean within 5 standard errors, the std within 12 % (its standard
        // error is 2.2 %; the quantisation adds LSB²/12 to the variance: ≤ 1 % for these).
        assert!(
            (mean - mean_want).abs() < 5.0 * std_want / n.sqrt(),
            "channel {k}: {mean}"
        );
        assert!((std / std_want - 1.0).abs() < 0.12, "channel {k}: {std}");
    }
    // The plant itself is untouched by the noise: still upright and still.
    assert_eq!(r.robot.plant().state.pitch, 0.0);
}

#[test]
fn posture_torque_minus_h_m_g_sin_theta_holds_the_roll_and_zero_lets_it_fall() {
    let mut r = Rig::ideal(&[]);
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
    // A steady level turn, set on the plant: φ̇ = 12, 16 rad/s (v = 1.4 m/s, ω = 1 rad/s), the
    // wheels' torques b φ̇ (0.6, 0.8 N·m: the friction; ψ = 0 is then an equilibrium) and the
    // roll held upright against v·ω by τ = −h M v ω = −7.7 N·m (quantised to the posture
    // drive's ‰; within its max torque 0x6072, 12.06 N·m as shipped).
    let mut r = Rig::ideal(&[]);
    r.boot();
    let rb = r.cfg.robot;
    r.command = Some(TorqueCommand {
        torque_nm: [0.6, 0.8, -rb.h * rb.m * 1.4],
    });
    r.run_until(10 * MS, |r| {
        (r.robot.drive(Axis::WheelRight).applied_torque_nm() - 0.8).abs() < 1e-9
    })
    .expect("the drives apply the command");
    {
        let p = r.robot.plant_mut();
        p.state = porter_model::plant::PlantState {
            phi_dot_left: 12.0,
            phi_dot_right: 16.0,
            ..Default::default()
        };
    }
    r.run_for(100 * MS);
    let truth = r.robot.plant().imu();
    let st = r.robot.plant().state;
    let (v, w) = r.robot.plant().current_v_omega();
    assert!(
        (w - 1.0).abs() < 1e-9 && (v - 1.4).abs() < 1e-9,
        "v {v}, ω {w}"
    );
    assert!(st.pitch.abs() < 1e-9 && st.theta.abs() < 1e-4, "{st:?}");
    // Rate R_x(θ)ᵀ [−ω sin ψ, ψ̇, ω cos ψ] + [θ̇, 0, 0]; specific force ≈ [0, vω, g].
    let (s, c) = st.theta.sin_cos();
    let want_z = -s * st.pitch_rate + c * w * st.pitch.cos();
    assert!((truth.rate[2] - want_z).abs() < 1e-12);
    assert!((truth.accel[1] - 1.4).abs() < 1e-3 && (truth.accel[2] - rb.g).abs() < 1e-3);
    assert!((r.robot.plant().lateral_accel() - 1.4).abs() < 1e-9);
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
    // The truth topic's payload: q_y by (3) = −vω (h + r)/g at θ = θ̈ ≈ 0.
    let t = r.robot.truth();
    assert!(
        (t.q_y + 1.4 * (rb.h + rb.r) / rb.g).abs() < 1e-3,
        "{}",
        t.q_y
    );
    assert!((t.wheel_torque[0] - 0.6).abs() < 1e-9 && (t.wheel_torque[1] - 0.8).abs() < 1e-9);
    assert_eq!(t.tipped, 0);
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
    assert_eq!(d.snapshot().fault_code, Some(0x2310));
    let emcy = r.frames(0x081);
    let (t, f) = emcy.last().unwrap();
    assert_eq!(*t, tf);
    // Code 0x2310, error register generic | current.
    assert_eq!(f.data(), &[0x10, 0x23, 0x03, 0, 0, 0, 0, 0]);
    r.run_for(10 * MS);
    assert_eq!(
        r.master.quick_stop_cause(),
        Some(QuickStopCause::DriveFault(n(1)))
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
    assert_eq!(r.robot.drive(Axis::WheelLeft).snapshot().fault_code, None);
    assert_eq!(r.master.quick_stop_cause(), None);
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
        Some(QuickStopCause::HeartbeatLost(x)) if x == n(2)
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
        r.robot.drive(Axis::WheelRight).snapshot().nmt,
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
        r.master.quick_stop_cause(),
        Some(QuickStopCause::TpdoLost(n(4)))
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
    assert_eq!(r.master.quick_stop_cause(), None);
    assert!(r.master.all_enabled());
}

#[test]
fn drives_quick_stop_on_their_own_when_the_master_dies() {
    // Spinning on the spot (τ_L = −τ_R: no pitch, no travel; a common torque would tip the
    // unbalanced robot over), then canio dies and the drives brake on their own.
    let mut r = Rig::ideal(&[]);
    r.boot();
    let (p, rb) = (r.cfg.plant, r.cfg.robot);
    let d = p.track_width;
    let i_omega = r.robot.plant().lumped().yaw_inertia(0.0);
    let t_yaw = i_omega * 2.0 * rb.r * rb.r / (p.wheel_damping * d * d);
    r.command = Some(TorqueCommand {
        torque_nm: [0.5, -0.5, 0.0],
    });
    r.run_for(2_000 * MS);
    let v0 = r.robot.plant().state.phi_dot_left;
    // τ/b (1 − e^(−2/7.775)) = 2.268 rad/s (less the ≤ 4 ms before the drives applied it).
    assert!((v0 - 2.268).abs() < 0.01, "{v0}");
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
    assert_eq!(
        r.robot.drive(Axis::WheelRight).state(),
        State::QuickStopActive
    );
    // It reports why: EMCY 0x8250 (RPDO timeout), at the moment it stopped.
    assert!(r.emcys(1).contains(&(t_qs, emcy_code::RPDO_TIMEOUT)));
    assert!(r.emcys(2).contains(&(t_qs, emcy_code::RPDO_TIMEOUT)));
    // Braking: −min(1 N·m·s/rad · φ̇, 3 N·m) on each wheel (φ̇ < 3 rad/s here: linear) plus
    // the friction b: the yaw decays with T = I_ω · 2r² / ((1 + b) d²) = 0.370 s, until
    // 0.05 rad/s: T ln(φ̇_qs / 0.05).
    let v_qs = r.robot.plant().state.phi_dot_left;
    let t_b = i_omega * 2.0 * rb.r * rb.r / ((1.0 + p.wheel_damping) * d * d);
    let want = t_b * (v_qs / 0.05).ln();
    let t_still = r
        .run_until(3_000 * MS, |r| {
            r.robot.plant().state.phi_dot_left.abs() < 0.05
        })
        .unwrap();
    let brake = (t_still - t_qs) as f64 * 1e-9;
    eprintln!(
        "spun up to {v0:.3} rad/s (T = {t_yaw:.3} s), braked from {v_qs:.3} in {brake:.3} s \
         (hand {want:.3} s)"
    );
    assert!(
        (brake - want).abs() < 0.01,
        "braked in {brake} s, hand {want} s"
    );
    assert_eq!(
        r.robot.plant().state.pitch,
        0.0,
        "symmetric braking: no pitch"
    );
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
    // Spinning on the spot (a common torque would tip the unbalanced robot over meanwhile).
    let mut r = Rig::ideal(&[]);
    r.boot();
    r.command = Some(TorqueCommand {
        torque_nm: [0.5, -0.5, 0.0],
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
        r.master.quick_stop_cause(),
        Some(QuickStopCause::DriveStopped(_))
    ));
}

#[test]
fn the_drives_max_torque_and_torque_slope_act_in_the_plant_step() {
    // The shipped 0x6072: a posture command beyond control's 12.06 N·m reaches the plant as
    // 12.06 N·m. With a torque slope of 1000 N·m/s (50000 ‰/s of 20 N·m) configured, a step of
    // the command reaches the plant at 1 N·m per 1 ms plant step.
    let mut cfg = common::ideal_sensors(common::config());
    cfg.can.posture.torque_slope_nm_s = Some(1000.0);
    let mut r = Rig::with_config(cfg, &[]);
    r.boot();
    assert_eq!(r.robot.drive(Axis::Posture).snapshot().torque_slope, 50_000);
    r.command = Some(TorqueCommand {
        torque_nm: [0.0, 0.0, 15.0],
    });
    let mut applied = Vec::new();
    for _ in 0..20 {
        r.step();
        applied.push(r.robot.truth().tau);
    }
    // From 0: +1 N·m a plant step once the RPDO of the new command took effect, then held at
    // the max torque.
    let first = applied.iter().position(|&t| t > 0.0).unwrap();
    for (k, t) in applied[first..].iter().enumerate() {
        let want = (k as f64 + 1.0).min(12.06);
        assert!((t - want).abs() < 1e-9, "step {k}: {t} (all {applied:?})");
    }
    assert_eq!(*applied.last().unwrap(), 12.06);
}
