//! canio's own latency, in-process (no CAN needed): from the cycle's last TPDO arriving at
//! canio (the raw frame as the socket read returns it) to its `SensorFrame` being published
//! into iceoryx2 — classify → `CanioCore::on_rx` (master decode, cycle complete, mapping) →
//! `Publisher::publish` (loan, write, send, notify one connected subscriber).
//!
//! The bus is the in-memory one of the tests: the core ticks at its SYNC deadlines, three
//! emulated drives and the IMU answer every SYNC with their eight TPDOs. Reported:
//! - `last TPDO -> SensorFrame published`: the frame that completes the cycle;
//! - `8 TPDOs -> SensorFrame published`: the whole cycle's frames, read to published;
//! - `SYNC tick (on_tick + flush)`: the timer's work per cycle (frames into a buffer).
//!
//! `cargo bench -p porter-canio --bench latency [-- CYCLES]`

use porter_topics::testing::print_percentiles;
use std::time::Instant;

use porter_canbus::{Rx, classify_frame};
use porter_canio::{CanioCore, CoreConfig, TxOutcome};
use porter_canopen::{
    ActualValues, Axis, CanFrame, Drive, DriveConfig, FrameBuf, Imu, ImuConfig, ImuMeasurement,
    MasterConfig, ProtocolParams,
};
use porter_topics::{
    ActuatorCommand, IpcNode, SENSOR_FRAME, ScratchRoot, monotonic_ns, open_publisher,
    open_subscriber, process,
};

const WARMUP: usize = 1_000;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let cycles: usize = std::env::args()
        .skip(1)
        .find_map(|a| a.parse().ok())
        .unwrap_or(20_000);
    let root = ScratchRoot::new("canio-bench");
    let ipc = IpcNode::open(process::CANIO, root.config())?;
    let publisher = open_publisher(ipc.node(), SENSOR_FRAME)?;
    let subscriber = open_subscriber(ipc.node(), SENSOR_FRAME)?;

    let p = ProtocolParams::default();
    let mut core = CanioCore::new(
        p,
        MasterConfig::default(),
        CoreConfig::from_rates(500.0, 50.0),
    )?;
    let d = |a| Drive::new(DriveConfig::from_params(&p, a));
    let mut drives = [d(Axis::WheelLeft), d(Axis::WheelRight), d(Axis::Posture)];
    let mut imu = Imu::new(ImuConfig::from_params(&p));
    let mut now = monotonic_ns();
    let mut boot: FrameBuf<16> = FrameBuf::new();
    for d in &mut drives {
        d.power_on(now, &mut boot);
    }
    imu.power_on(now, &mut boot);
    for f in boot.iter() {
        let _ = core.on_rx(now, &Rx::Frame(*f));
    }
    let mut cmd = ActuatorCommand {
        enable: 1,
        ..Default::default()
    };
    cmd.header.set_valid(true);

    let mut last_tpdo = Vec::with_capacity(cycles);
    let mut whole = Vec::with_capacity(cycles);
    let mut tick_ns = Vec::with_capacity(cycles);
    let mut published = 0usize;
    let mut k = 0usize;
    while published < WARMUP + cycles {
        k += 1;
        now = now.max(core.next_deadline_ns());
        let x = k as f64 * 1e-3;
        for (i, d) in drives.iter_mut().enumerate() {
            d.set_actual(ActualValues {
                position_rad: x + i as f64,
                velocity_rad_s: 0.5 - x,
                torque_nm: d.applied_torque_nm(),
            });
        }
        imu.set_measurement(ImuMeasurement {
            rate_rad_s: [x.sin(), 0.0, x.cos()],
            accel_m_s2: [0.1, 0.0, 9.81],
        });
        cmd.wheel_left_torque = x.sin();
        core.on_command(now, &cmd);

        let t0 = Instant::now();
        let tick = core.on_tick(now);
        let mut out: FrameBuf<64> = FrameBuf::new();
        core.flush(now, |f| {
            out.push(*f);
            TxOutcome::Sent
        });
        let tick_took = t0.elapsed().as_nanos() as u64;
        if let Some(partial) = tick.partial {
            publisher.publish(partial)?;
        }
        while core.pop_event().is_some() {}

        // The devices answer; keep only what goes back to canio, as raw socket reads.
        let mut dev: FrameBuf<64> = FrameBuf::new();
        for d in &mut drives {
            d.on_tick(now, &mut dev);
        }
        imu.on_tick(now, &mut dev);
        for f in out.iter() {
            for d in &mut drives {
                let _ = d.on_frame(now, f, &mut dev);
            }
            let _ = imu.on_frame(now, f, &mut dev);
        }
        let raw: Vec<(u32, u8, [u8; 8])> = dev
            .iter()
            .map(|f: &CanFrame| (u32::from(f.id()), f.len(), *f.raw_data()))
            .collect();

        let start = Instant::now();
        let mut done = None;
        for (id, dlc, data) in &raw {
            let t = Instant::now();
            let rx = classify_frame(*id, *dlc, data);
            if let Ok(Some(frame)) = core.on_rx(now, &rx) {
                publisher.publish(frame)?;
                done = Some((
                    t.elapsed().as_nanos() as u64,
                    start.elapsed().as_nanos() as u64,
                ));
            }
        }
        while core.pop_event().is_some() {}
        subscriber.drain(|_| {})?;
        if let Some((one, all)) = done {
            published += 1;
            if published > WARMUP {
                last_tpdo.push(one);
                whole.push(all);
                tick_ns.push(tick_took);
            }
        }
    }
    assert!(core.master().all_enabled(), "the bus ran enabled");
    println!(
        "porter-canio in-process latency ({cycles} cycles after {WARMUP} warm-up, 8 TPDOs per cycle, \
         one in-process subscriber)"
    );
    print_percentiles("last TPDO -> SensorFrame published", &mut last_tpdo);
    print_percentiles("8 TPDOs -> SensorFrame published", &mut whole);
    print_percentiles("SYNC tick (on_tick + flush)", &mut tick_ns);
    Ok(())
}
