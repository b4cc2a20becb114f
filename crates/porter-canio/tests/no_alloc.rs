//! The core allocates nothing after construction: after the boot, two seconds of 500 Hz
//! operation (commands, SYNC ticks, TPDOs in, SensorFrames and DriveStatus out, events), a
//! link loss with its reopen and re-boot, a fault reset and a shutdown make zero heap
//! allocations. One test in this binary, so no other test thread allocates meanwhile.

use porter_topics::testing::CountingAlloc;

use porter_canbus::Rx;
use porter_canio::{CanioCore, CoreConfig, TxOutcome};
use porter_canopen::{
    Axis, Drive, DriveConfig, FrameBuf, Imu, ImuConfig, MasterConfig, ProtocolParams,
};
use porter_topics::{ActuatorCommand, SafetyLevel, SafetyState};

#[global_allocator]
static GLOBAL: CountingAlloc = CountingAlloc::new();

const MS: u64 = 1_000_000;

struct Rig {
    core: CanioCore,
    drives: [Drive; 3],
    imu: Imu,
    now: u64,
    link: bool,
    sensors: u64,
    statuses: u64,
    events: u64,
    checksum: f64,
}

impl Rig {
    fn step(&mut self, cmd: &ActuatorCommand) {
        self.now = self.now.max(self.core.next_deadline_ns());
        let now = self.now;
        self.core.on_command(now, cmd);
        let tick = self.core.on_tick(now);
        let mut out: FrameBuf<64> = FrameBuf::new();
        let link = self.link;
        self.core.flush(now, |f| {
            if link {
                out.push(*f);
                TxOutcome::Sent
            } else {
                TxOutcome::Down
            }
        });
        if let Some(p) = tick.partial {
            self.sensors += 1;
            self.checksum += p.wheel_left.position;
        }
        if tick.status_due {
            let s = self.core.drive_status(now);
            self.statuses += 1;
            self.checksum += s.bus.frames_rx as f64;
        }
        let mut dev: FrameBuf<64> = FrameBuf::new();
        for d in &mut self.drives {
            d.on_tick(now, &mut dev);
        }
        self.imu.on_tick(now, &mut dev);
        if link {
            for f in out.iter() {
                for d in &mut self.drives {
                    let _ = d.on_frame(now, f, &mut dev);
                }
                let _ = self.imu.on_frame(now, f, &mut dev);
            }
            for f in dev.iter() {
                if let Ok(Some(frame)) = self.core.on_rx(now, &Rx::Frame(*f)) {
                    self.sensors += 1;
                    self.checksum += frame.imu.acceleration[2];
                }
            }
        }
        while self.core.pop_event().is_some() {
            self.events += 1;
        }
    }
}

#[test]
fn the_core_does_not_allocate_after_construction() {
    let p = ProtocolParams::default();
    let d = |a| Drive::new(DriveConfig::from_params(&p, a));
    let mut r = Rig {
        core: CanioCore::new(
            p,
            MasterConfig::default(),
            CoreConfig::from_rates(500.0, 50.0),
        )
        .unwrap(),
        drives: [d(Axis::WheelLeft), d(Axis::WheelRight), d(Axis::Posture)],
        imu: Imu::new(ImuConfig::from_params(&p)),
        now: 1_000 * MS,
        link: true,
        sensors: 0,
        statuses: 0,
        events: 0,
        checksum: 0.0,
    };
    let mut boot: FrameBuf<16> = FrameBuf::new();
    for d in &mut r.drives {
        d.power_on(r.now, &mut boot);
    }
    r.imu.power_on(r.now, &mut boot);
    for f in boot.iter() {
        let _ = r.core.on_rx(r.now, &Rx::Frame(*f));
    }
    let mut cmd = ActuatorCommand {
        wheel_left_torque: 0.5,
        wheel_right_torque: -0.5,
        posture_torque: 1.0,
        enable: 1,
        ..Default::default()
    };
    cmd.header.set_valid(true);
    let mut safety = SafetyState::default();
    safety.set_level(SafetyLevel::Ok);
    safety.header.set_valid(true);
    for _ in 0..100 {
        r.step(&cmd);
    }
    assert!(r.core.master().all_enabled(), "booted");

    let before = GLOBAL.allocations();
    for i in 0..1_000 {
        if i % 5 == 0 {
            r.core.on_safety_state(r.now, &safety);
        }
        match i {
            // The link goes away for 200 ms, comes back; the nodes re-boot; a reset enables.
            300 => r.link = false,
            400 => {
                r.link = true;
                r.core.on_reopened(r.now);
            }
            700 => cmd.fault_reset_request += 1,
            _ => {}
        }
        r.step(&cmd);
    }
    let enabled_again = r.core.master().all_enabled();
    r.core.begin_shutdown();
    r.step(&cmd);
    let allocs = GLOBAL.allocations() - before;

    assert_eq!(allocs, 0, "heap allocations in 2 s of operation");
    assert!(enabled_again, "re-booted and reset after the link loss");
    assert_eq!(r.core.socket_counters().reopens, 1);
    assert_eq!(r.core.socket_counters().resets_requested, 1);
    assert!(r.sensors >= 990, "{}", r.sensors);
    assert!(r.statuses >= 100, "{}", r.statuses);
    assert!(r.events > 0 && r.checksum.is_finite());
}
