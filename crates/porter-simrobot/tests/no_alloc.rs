//! The simulator's cyclic path allocates nothing: after the boot, a second of operation at
//! the shell's 1 ms tick (frames in, plant steps, TPDOs, heartbeats, and injected faults firing
//! meanwhile) makes zero heap allocations. One test in this binary, so no other test thread
//! allocates meanwhile.

use porter_topics::testing::CountingAlloc;

use porter_canopen::config::from_config;
use porter_canopen::master::Master;
use porter_canopen::{FrameBuf, TorqueCommand};
use porter_config::Config;
use porter_simrobot::bus_sim::SimulatedRobot;
use porter_simrobot::inject::{InjectSpec, schedule};

#[global_allocator]
static GLOBAL: CountingAlloc = CountingAlloc::new();

const MS: u64 = 1_000_000;

fn step(master: &mut Master, robot: &mut SimulatedRobot, now: u64, cmd: &TorqueCommand) {
    let mut from_master: FrameBuf<32> = FrameBuf::new();
    let mut from_robot: FrameBuf<64> = FrameBuf::new();
    master.set_command(cmd).unwrap();
    master.on_tick(now, &mut from_master);
    for f in from_master.iter() {
        let _ = robot.on_frame(now, f, &mut from_robot);
    }
    robot.tick(now, &mut from_robot);
    for f in from_robot.iter() {
        let _ = master.on_frame(now, f);
    }
    assert_eq!(from_robot.overflowed(), 0);
    while master.pop_event().is_some() {}
}

#[test]
fn one_second_of_simulation_allocates_nothing() {
    let cfg = Config::shipped().unwrap();
    let (params, mcfg) = from_config(&cfg).unwrap();
    let specs: Vec<InjectSpec> = [
        "1.2:posture:tpdo-delay=1",
        "1.4:imu:tpdo-drop",
        "1.5:imu:heartbeat-stop",
        "1.6:wheel_left:emcy=0x2310",
        "1.7:wheel_left:clear-fault",
        "1.8:imu:emcy=0x5000",
    ]
    .iter()
    .map(|s| s.parse().unwrap())
    .collect();
    let mut robot = SimulatedRobot::from_config(&cfg, schedule(&specs, &params).unwrap()).unwrap();
    let mut master = Master::new(params, mcfg).unwrap();
    let mut now = 1_000_000 * MS;
    let mut boot: FrameBuf<8> = FrameBuf::new();
    robot.power_on(now, &mut boot);
    for f in boot.iter() {
        let _ = master.on_frame(now, f);
    }
    let cmd = TorqueCommand {
        torque_nm: [0.5, -0.5, 1.0],
    };
    for _ in 0..1_000 {
        now += MS;
        step(&mut master, &mut robot, now, &cmd);
    }
    assert!(master.all_enabled(), "booted within the first second");

    let before = GLOBAL.allocations();
    assert!(
        before > 0,
        "the counting allocator counts (set-up allocated)"
    );
    for _ in 0..1_000 {
        now += MS;
        step(&mut master, &mut robot, now, &cmd);
    }
    let allocs = GLOBAL.allocations() - before;
    assert_eq!(robot.counters().faults_fired, 6);
    assert_eq!(robot.counters().plant_steps, 2_000);
    assert_eq!(allocs, 0, "{allocs} allocations in 1 s of simulation");
}
