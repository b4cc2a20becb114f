//! The cyclic path allocates nothing: after the boot, a second of 500 Hz operation (master,
//! three drives and the IMU exchanging frames through fixed buffers) makes zero heap
//! allocations, and so does a boot of the whole bus after start-up (segmented name uploads
//! included). One test in this binary, so no other test thread allocates meanwhile.

use porter_topics::testing::CountingAlloc;

use porter_canopen::master::{Master, MasterConfig, NodePhase};
use porter_canopen::{
    ActualValues, Axis, Drive, DriveConfig, FrameBuf, Imu, ImuConfig, ImuMeasurement,
    ProtocolParams, RxEvent, TorqueCommand, TxBuf,
};

#[global_allocator]
static GLOBAL: CountingAlloc = CountingAlloc::new();

struct Rig {
    master: Master,
    drives: [Drive; 3],
    imu: Imu,
    now: u64,
    complete: u32,
}

impl Rig {
    fn new(p: ProtocolParams) -> Self {
        let d = |a| Drive::new(DriveConfig::from_params(&p, a));
        Self {
            master: Master::new(p, MasterConfig::default()).unwrap(),
            drives: [d(Axis::WheelLeft), d(Axis::WheelRight), d(Axis::Posture)],
            imu: Imu::new(ImuConfig::from_params(&p)),
            now: 0,
            complete: 0,
        }
    }

    /// Delivers `first` and everything sent in reaction, breadth first, without a heap queue.
    fn deliver(&mut self, first: &TxBuf) {
        let mut cur: FrameBuf<64> = FrameBuf::new();
        for f in first {
            cur.push(*f);
        }
        while !cur.is_empty() {
            let mut next: FrameBuf<64> = FrameBuf::new();
            for f in cur.iter() {
                if let Ok(RxEvent::CycleComplete) = self.master.on_frame(self.now, f) {
                    self.complete += 1;
                }
                let mut out = TxBuf::new();
                for d in &mut self.drives {
                    let _ = d.on_frame(self.now, f, &mut out);
                }
                let _ = self.imu.on_frame(self.now, f, &mut out);
                for g in out.iter() {
                    next.push(*g);
                }
            }
            assert_eq!(next.overflowed(), 0);
            cur = next;
        }
        while self.master.pop_event().is_some() {}
    }

    fn step(&mut self, dt: u64, cmd: &TorqueCommand) {
        self.now += dt;
        for d in &mut self.drives {
            let t = d.applied_torque_nm();
            d.set_actual(ActualValues {
                position_rad: 0.1,
                velocity_rad_s: 1.0,
                torque_nm: t,
            });
        }
        self.imu.set_measurement(ImuMeasurement {
            rate_rad_s: [0.0, 0.1, 0.5],
            accel_m_s2: [0.0, 1.0, 9.81],
        });
        let _ = self.master.set_command(cmd);
        let mut out = TxBuf::new();
        let _ = self.master.on_tick(self.now, &mut out);
        for d in &mut self.drives {
            d.on_tick(self.now, &mut out);
        }
        self.imu.on_tick(self.now, &mut out);
        self.deliver(&out);
        let _ = self.master.status(self.now);
    }

    fn boot(&mut self) {
        let mut out = TxBuf::new();
        for d in &mut self.drives {
            d.power_on(0, &mut out);
        }
        self.imu.power_on(0, &mut out);
        self.deliver(&out);
        let cmd = TorqueCommand::default();
        for _ in 0..1000 {
            self.step(1_000_000, &cmd);
            if self.master.all_enabled() {
                return;
            }
        }
        panic!("no boot");
    }
}

#[test]
fn cyclic_path_does_not_allocate() {
    let mut rig = Rig::new(ProtocolParams::default());
    rig.boot();
    let cmd = TorqueCommand {
        torque_nm: [1.0, -1.0, 5.0],
    };
    let (before, complete) = (GLOBAL.allocations(), rig.complete);
    for _ in 0..1000 {
        rig.step(1_000_000, &cmd);
    }
    let allocs = GLOBAL.allocations() - before;
    assert_eq!(allocs, 0, "heap allocations in 1 s of cyclic operation");
    assert_eq!(rig.complete - complete, 500);
    assert!(rig.master.all_enabled());

    // The bus booted again (as after a bus-off): the SDO configuration, the segmented upload
    // of each node's name included, allocates nothing either.
    let before = GLOBAL.allocations();
    rig.master.reboot(rig.now);
    let configured = |rig: &Rig| {
        let st = rig.master.status(rig.now);
        st.nodes.iter().all(|n| n.phase == NodePhase::Operational)
    };
    let mut steps = 0;
    while steps < 1000 && (steps < 2 || !configured(&rig)) {
        rig.step(1_000_000, &cmd);
        steps += 1;
    }
    assert!(configured(&rig), "booted again");
    assert!(rig.master.device_name(0).unwrap().is_ok());
    assert_eq!(
        GLOBAL.allocations() - before,
        0,
        "heap allocations in a boot after start-up"
    );
}
