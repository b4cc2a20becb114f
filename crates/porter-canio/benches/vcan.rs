//! The real `porter-canio` binary on a SocketCAN interface (vcan0) against emulated drives and
//! IMU in this process: canio's latency from the cycle's last TPDO being written to the bus to
//! its `SensorFrame` being published, plus what the vcan end-to-end checks look at (boot time,
//! SYNC period, torque round trip, link down/up ride-through, SIGTERM quick stop).
//!
//! This process plays the other side: porter-canopen's emulated `Drive`s and `Imu` on their
//! own socket, and `control` (publishes an `ActuatorCommand` for every `SensorFrame`).
//! Latencies use `CLOCK_MONOTONIC` in both processes:
//! - `last TPDO -> SensorFrame published`: canio's publish stamp − the time just before this
//!   process wrote the cycle's last TPDO (kernel vcan path + canio's wake-up + decode + map +
//!   publish);
//! - `... -> received here`: the same to this process's receive (one IPC hop more).
//!
//! Needs vcan: build on the host, run inside the runner —
//! `cargo bench -p porter-canio --bench vcan --no-run`, then
//! `tests/vcan/with-vcan -- <bench binary> [CYCLES] [--flap]` (`--flap`: also `ip link set
//! vcan0 down` / `up` for 0.5 s, needs root). Without vcan0 it prints "skipped" and exits 0.

use porter_topics::testing::print_percentiles;
use std::io::{BufRead, BufReader};
use std::os::fd::AsFd;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use porter_canbus::{BusIoError, CanBus, Rx};
use porter_canio::sys::iface_is_up;
use porter_canopen::cia402::{State, cw};
use porter_canopen::{
    ActualValues, Axis, CanFrame, Drive, DriveConfig, FrameBuf, Imu, ImuConfig, ImuMeasurement,
    ProtocolParams,
};
use porter_topics::{
    ACTUATOR_COMMAND, ActuatorCommand, CallbackProgression, Cia402State, DRIVE_STATUS, DriveStatus,
    Exit, Fd, IpcNode, MasterPhase, NodeRole, Publisher, QuickStopReason, SENSOR_FRAME,
    ScratchRoot, SensorFrame, Subscriber, WaitSet, monotonic_ns, process, run_for, waitset,
};

const MS: u64 = 1_000_000;
const IFACE: &str = "vcan0";
const TORQUE: [f64; 3] = [1.23, -0.77, 2.46];
const TORQUE_LSB: [f64; 3] = [0.01, 0.01, 0.02];

struct Canio(Child);

impl Drop for Canio {
    fn drop(&mut self) {
        if let Ok(None) = self.0.try_wait() {
            // SAFETY: signalling our own child.
            unsafe { libc::kill(self.0.id() as i32, libc::SIGKILL) };
            let _ = self.0.wait();
        }
    }
}

struct Ports {
    command: Publisher<ActuatorCommand>,
    sensor: Subscriber<SensorFrame>,
    status: Subscriber<DriveStatus>,
}

struct Side {
    drives: [Drive; 3],
    imu: Imu,
    /// The bus went down under this side (reopen it).
    down: bool,
    cmd: ActuatorCommand,
    /// Time just before the last TPDO answering the latest SYNC was written.
    last_tpdo_ns: u64,
    syncs: Vec<u64>,
    lat_publish: Vec<u64>,
    lat_receive: Vec<u64>,
    /// canio's SYNC stamps of consecutive cycles (from the frames).
    canio_periods: Vec<u64>,
    last_sync_stamp: Option<(u64, u64)>,
    /// Frames with every drive in Operation enabled, and of those with the torque within 1 LSB.
    enabled_frames: u64,
    torque_ok: u64,
    /// Gaps between this side's 1 ms ticks (how the environment schedules us).
    tick_gaps: Vec<u64>,
    last_tick: u64,
    resets: u64,
    last_reset_ns: u64,
    frames: u64,
    valid_frames: u64,
    last_frame: Option<SensorFrame>,
    last_status: Option<DriveStatus>,
    recording: bool,
}

impl Side {
    fn send_all(&mut self, bus: Option<&CanBus>, frames: &[CanFrame], tpdo_batch: bool) {
        let Some(bus) = bus else { return };
        for (i, f) in frames.iter().enumerate() {
            if tpdo_batch && i + 1 == frames.len() {
                self.last_tpdo_ns = monotonic_ns();
            }
            if let Err(BusIoError::Down { .. }) = bus.send(f) {
                self.down = true;
                return;
            }
        }
    }

    fn on_readable(&mut self, bus: &CanBus) {
        loop {
            let rx = match bus.recv() {
                Ok(Some(rx)) => rx,
                Ok(None) => return,
                Err(BusIoError::Down { .. }) => {
                    self.down = true;
                    return;
                }
                Err(e) => panic!("bench socket: {e}"),
            };
            let Rx::Frame(f) = rx else { continue };
            let now = monotonic_ns();
            let sync = f.id() == 0x080;
            if sync && self.recording {
                self.syncs.push(now);
            }
            let mut out: FrameBuf<64> = FrameBuf::new();
            for d in &mut self.drives {
                let _ = d.on_frame(now, &f, &mut out);
            }
            let _ = self.imu.on_frame(now, &f, &mut out);
            let frames: Vec<CanFrame> = out.iter().copied().collect();
            self.send_all(Some(bus), &frames, sync);
            if self.down {
                return;
            }
        }
    }

    fn on_tick(&mut self, bus: Option<&CanBus>) {
        let now = monotonic_ns();
        if self.recording && self.last_tick != 0 {
            self.tick_gaps.push(now - self.last_tick);
        }
        self.last_tick = now;
        let mut out: FrameBuf<64> = FrameBuf::new();
        for d in &mut self.drives {
            let torque_nm = d.applied_torque_nm();
            d.set_actual(ActualValues {
                position_rad: 0.0,
                velocity_rad_s: 0.0,
                torque_nm,
            });
            d.on_tick(now, &mut out);
        }
        self.imu.on_tick(now, &mut out);
        let frames: Vec<CanFrame> = out.iter().copied().collect();
        self.send_all(bus, &frames, false);
    }

    fn on_sensor(&mut self, ports: &Ports) {
        let mut got = Vec::new();
        ports.sensor.drain(|f| got.push(*f)).expect("sensor drain");
        let now = monotonic_ns();
        for f in got {
            self.frames += 1;
            if f.header.is_valid() {
                self.valid_frames += 1;
            }
            let age = f.header.stamp_ns.wrapping_sub(self.last_tpdo_ns);
            if self.recording && f.missing == 0 && f.header.stamp_ns > self.last_tpdo_ns && age < MS
            {
                self.lat_publish.push(age);
                self.lat_receive.push(now - self.last_tpdo_ns);
            }
            if self.recording {
                if let Some((seq, stamp)) = self.last_sync_stamp
                    && f.sync_counter == seq + 1
                {
                    self.canio_periods.push(f.sync_stamp_ns - stamp);
                }
                let drives = [f.wheel_left, f.wheel_right, f.posture];
                if f.missing == 0 && drives.iter().all(|d| d.statusword & 0x6F == 0x27) {
                    self.enabled_frames += 1;
                    if drives
                        .iter()
                        .zip(TORQUE.iter().zip(TORQUE_LSB))
                        .all(|(d, (t, lsb))| (d.torque - t).abs() <= lsb * 1.0001)
                    {
                        self.torque_ok += 1;
                    }
                }
            }
            self.last_sync_stamp = Some((f.sync_counter, f.sync_stamp_ns));
            self.cmd.sensor_seq = f.header.seq;
            self.cmd.sensor_stamp_ns = f.header.stamp_ns;
            ports.command.publish(self.cmd).expect("publish command");
            self.last_frame = Some(f);
        }
    }

    fn on_status(&mut self, ports: &Ports) {
        if let Some(s) = ports.status.latest().expect("status") {
            // While measuring, play the operator: a quick stop (the emulated environment's
            // scheduling stalls trip the 20 ms RPDO / 50 ms heartbeat timeouts) is reset.
            let now = monotonic_ns();
            if self.recording
                && s.quick_stop() != Some(QuickStopReason::None)
                && now - self.last_reset_ns > 100 * MS
            {
                self.cmd.fault_reset_request += 1;
                self.resets += 1;
                self.last_reset_ns = now;
            }
            self.last_status = Some(s);
        }
    }

    fn drives_enabled(&self) -> bool {
        self.last_status.is_some_and(|s| {
            [NodeRole::WheelLeft, NodeRole::WheelRight, NodeRole::Posture]
                .iter()
                .all(|&r| s.node(r).cia402() == Some(Cia402State::OperationEnabled))
                && s.quick_stop() == Some(QuickStopReason::None)
        })
    }

    fn phase(&self) -> Option<MasterPhase> {
        self.last_status.and_then(|s| s.phase())
    }
}

/// Runs the bus side until `until` holds (true) or `timeout` passes (false).
fn pump(
    ws: &WaitSet,
    ports: &Ports,
    bus: &mut Option<CanBus>,
    side: &mut Side,
    timeout: Duration,
    mut until: impl FnMut(&Side) -> bool,
) -> bool {
    let deadline = Instant::now() + timeout;
    loop {
        if until(side) {
            return true;
        }
        let left = deadline.saturating_duration_since(Instant::now());
        if left.is_zero() {
            return false;
        }
        if side.down {
            *bus = None;
            side.down = false;
        }
        if bus.is_none() {
            *bus = CanBus::open(IFACE)
                .ok()
                .filter(|b| iface_is_up(b.as_fd(), IFACE).unwrap_or(false));
        }
        let chunk = if bus.is_some() { 200 } else { 20 };
        let bus_ref = bus.as_ref();
        let fd = bus_ref.map(|b| Fd::new(b.as_fd()).unwrap());
        let bus_guard = fd.as_ref().map(|fd| ws.attach_notification(fd).unwrap());
        let tick = ws.attach_interval(Duration::from_millis(1)).unwrap();
        let sensor_guard = ws.attach_notification(&ports.sensor).unwrap();
        let status_guard = ws.attach_notification(&ports.status).unwrap();
        let exit = run_for(ws, left.min(Duration::from_millis(chunk)), |id| {
            if let (Some(g), Some(b)) = (&bus_guard, bus_ref)
                && id.has_event_from(g)
            {
                side.on_readable(b);
            } else if id.has_event_from(&tick) {
                side.on_tick(bus_ref);
            } else if id.has_event_from(&sensor_guard) {
                side.on_sensor(ports);
            } else if id.has_event_from(&status_guard) {
                side.on_status(ports);
            }
            if side.down || until(side) {
                CallbackProgression::Stop
            } else {
                CallbackProgression::Continue
            }
        })
        .unwrap();
        if let Some(Exit::Terminated { .. }) = exit {
            std::process::exit(130);
        }
    }
}

fn ip_link(state: &str) -> bool {
    Command::new("ip")
        .args(["link", "set", "dev", IFACE, state])
        .status()
        .is_ok_and(|s| s.success())
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let cycles: usize = args.iter().find_map(|a| a.parse().ok()).unwrap_or(5_000);
    let flap = args.iter().any(|a| a == "--flap");
    let bus = match CanBus::open(IFACE) {
        Ok(b) => b,
        Err(e) => {
            println!("skipped: {e} (run it through tests/vcan/with-vcan)");
            return Ok(());
        }
    };

    let root = ScratchRoot::new("canio-vcan");
    // In the runner's guest /tmp is the host's (virtiofs): keep canio's log in guest memory.
    let log_path = format!(
        "/dev/shm/porter-canio-vcan-bench.{}.log",
        std::process::id()
    );
    let log = std::fs::File::create(&log_path)?;
    let (key, value) = root.env();
    let config = porter_config::SHIPPED_CONFIG;
    let t_spawn = Instant::now();
    let mut canio = Canio(
        Command::new(env!("CARGO_BIN_EXE_porter-canio"))
            .args(["--iface", IFACE, "--config", config])
            .env(key, value)
            .env("RUST_LOG", "info")
            .stdout(Stdio::null())
            .stderr(log)
            .spawn()?,
    );

    let ipc = IpcNode::open(process::CONTROL, root.config())?;
    let p = ProtocolParams::default();
    let d = |a| Drive::new(DriveConfig::from_params(&p, a));
    let mut cmd = ActuatorCommand {
        wheel_left_torque: TORQUE[0],
        wheel_right_torque: TORQUE[1],
        posture_torque: TORQUE[2],
        enable: 1,
        ..Default::default()
    };
    cmd.header.set_valid(true);
    let mut bus = Some(bus);
    let ports = Ports {
        command: ipc.publisher(ACTUATOR_COMMAND)?,
        sensor: ipc.subscriber(SENSOR_FRAME)?,
        status: ipc.subscriber(DRIVE_STATUS)?,
    };
    let mut side = Side {
        drives: [d(Axis::WheelLeft), d(Axis::WheelRight), d(Axis::Posture)],
        imu: Imu::new(ImuConfig::from_params(&p)),
        down: false,
        cmd,
        last_tpdo_ns: 0,
        syncs: Vec::with_capacity(cycles + 16),
        lat_publish: Vec::with_capacity(cycles),
        lat_receive: Vec::with_capacity(cycles),
        canio_periods: Vec::with_capacity(cycles),
        last_sync_stamp: None,
        enabled_frames: 0,
        torque_ok: 0,
        tick_gaps: Vec::with_capacity(2 * cycles + 100),
        last_tick: 0,
        resets: 0,
        last_reset_ns: 0,
        frames: 0,
        valid_frames: 0,
        last_frame: None,
        last_status: None,
        recording: false,
    };
    side.imu.set_measurement(ImuMeasurement {
        rate_rad_s: [0.0, 0.01, 0.0],
        accel_m_s2: [0.0, 0.0, 9.81],
    });
    let ws = waitset()?;

    // canio is up when its DriveStatus arrives; then the nodes power on.
    if !pump(
        &ws,
        &ports,
        &mut bus,
        &mut side,
        Duration::from_secs(20),
        |s| s.last_status.is_some(),
    ) {
        return Err(format!("canio did not start; see {log_path}").into());
    }
    let started_ms = t_spawn.elapsed().as_secs_f64() * 1e3;
    let t_power = Instant::now();
    let mut out: FrameBuf<16> = FrameBuf::new();
    let now = monotonic_ns();
    for d in &mut side.drives {
        d.power_on(now, &mut out);
    }
    side.imu.power_on(now, &mut out);
    let boot: Vec<CanFrame> = out.iter().copied().collect();
    side.send_all(bus.as_ref(), &boot, false);
    if !pump(
        &ws,
        &ports,
        &mut bus,
        &mut side,
        Duration::from_secs(5),
        Side::drives_enabled,
    ) {
        return Err(format!("drives not enabled within 5 s; see {log_path}").into());
    }
    let enabled_ms = t_power.elapsed().as_secs_f64() * 1e3;

    // Steady state: latencies, SYNC period, torque round trip.
    side.recording = true;
    let frames0 = side.frames;
    pump(
        &ws,
        &ports,
        &mut bus,
        &mut side,
        Duration::from_secs(60),
        |s| s.lat_publish.len() >= cycles,
    );
    side.recording = false;
    let periods: Vec<f64> = side.canio_periods.iter().map(|&p| p as f64 / 1e3).collect();
    let mean = periods.iter().sum::<f64>() / periods.len().max(1) as f64;
    let within_1pct = periods
        .iter()
        .filter(|&&p| (p - 2000.0).abs() <= 20.0)
        .count();
    let mut period_ns: Vec<u64> = side.syncs.windows(2).map(|w| w[1] - w[0]).collect();
    let mut canio_period_ns = side.canio_periods.clone();

    println!(
        "porter-canio on {IFACE} (emulated drives + IMU and the command publisher in the bench process)"
    );
    println!(
        "canio up (first DriveStatus) {started_ms:.0} ms after spawn; drives enabled {enabled_ms:.0} ms after power-on"
    );
    print_percentiles("last TPDO -> SensorFrame published", &mut side.lat_publish);
    print_percentiles(
        "last TPDO -> SensorFrame received here",
        &mut side.lat_receive,
    );
    print_percentiles("SYNC period (canio's SYNC stamps)", &mut canio_period_ns);
    print_percentiles("SYNC period (arrival at the drives)", &mut period_ns);
    print_percentiles("this side's 1 ms ticks (environment)", &mut side.tick_gaps);
    println!(
        "SYNC period mean {mean:.2} µs over {} consecutive cycles; {:.2} % within 1 % of 2000 µs",
        periods.len(),
        100.0 * within_1pct as f64 / periods.len().max(1) as f64
    );
    let torque_pct = 100.0 * side.torque_ok as f64 / side.enabled_frames.max(1) as f64;
    println!(
        "torque round trip: {:.2} % of {} frames with every drive enabled within 1 LSB ({:?} N·m commanded); {} frames, {} valid",
        torque_pct,
        side.enabled_frames,
        TORQUE,
        side.frames - frames0,
        side.valid_frames
    );
    let mut failed: Vec<String> = Vec::new();
    let mut check = |ok: bool, what: &str| {
        if !ok {
            failed.push(what.to_owned());
        }
    };
    check(
        side.enabled_frames > 0 && torque_pct >= 99.0,
        "torque round trip within 1 LSB",
    );
    check(enabled_ms < 1000.0, "drives enabled within 1 s of power-on");
    if let Some(s) = side.last_status {
        println!(
            "at the end of the run: quick stop {:?} (fault resets requested during the run: {}), incomplete cycles {}, EMCYs {}, frames rx {} tx {}",
            s.quick_stop().map(|r| r.name()),
            side.resets,
            s.bus.incomplete_cycles,
            s.bus.emcys,
            s.bus.frames_rx,
            s.bus.frames_tx
        );
    }

    if flap {
        let t_cmd = Instant::now();
        let ok = ip_link("down");
        let ip_ms = t_cmd.elapsed().as_secs_f64() * 1e3;
        let t_down = Instant::now();
        if !ok {
            println!("link flap skipped: `ip link set {IFACE} down` failed (root needed)");
        } else {
            let seen_down = pump(
                &ws,
                &ports,
                &mut bus,
                &mut side,
                Duration::from_secs(2),
                |s| {
                    s.last_status
                        .is_some_and(|st| st.bus() == Some(porter_topics::BusState::Down))
                },
            );
            let down_ms = t_down.elapsed().as_secs_f64() * 1e3;
            std::thread::sleep(Duration::from_millis(500));
            assert!(ip_link("up"), "ip link set up");
            let t_up = Instant::now();
            bus = None;
            let back = pump(
                &ws,
                &ports,
                &mut bus,
                &mut side,
                Duration::from_secs(5),
                |s| {
                    s.phase() == Some(MasterPhase::Operational)
                        && s.last_status.is_some_and(|st| st.bus.reopens >= 1)
                },
            );
            let back_ms = t_up.elapsed().as_secs_f64() * 1e3;
            let reason = side.last_status.and_then(|s| s.quick_stop());
            side.cmd.fault_reset_request += 1;
            let t_reset = Instant::now();
            let enabled = pump(
                &ws,
                &ports,
                &mut bus,
                &mut side,
                Duration::from_secs(5),
                Side::drives_enabled,
            );
            println!(
                "link flap (`ip link` took {ip_ms:.0} ms to run): bus reported down {} ({down_ms:.0} ms after `ip` returned); after `up`: nodes operational again {} ({back_ms:.0} ms, reason held: {:?}); after a reset request drives enabled {} ({:.0} ms)",
                seen_down,
                back,
                reason.map(|r| r.name()),
                enabled,
                t_reset.elapsed().as_secs_f64() * 1e3
            );
            check(seen_down, "link down reported in DriveStatus");
            check(back, "nodes operational again after `ip link set up`");
            check(enabled, "drives enabled after the reset request");
        }
    }

    // SIGTERM: quick stop to the drives, a last DriveStatus, exit 0.
    // SAFETY: signalling our own child.
    unsafe { libc::kill(canio.0.id() as i32, libc::SIGTERM) };
    let t_term = Instant::now();
    let mut code = None;
    while code.is_none() && t_term.elapsed() < Duration::from_secs(5) {
        pump(
            &ws,
            &ports,
            &mut bus,
            &mut side,
            Duration::from_millis(20),
            |_| false,
        );
        code = canio.0.try_wait()?.map(|s| s.code());
    }
    pump(
        &ws,
        &ports,
        &mut bus,
        &mut side,
        Duration::from_millis(20),
        |_| false,
    );
    let last = side.last_status.expect("status");
    let words: Vec<u16> = side
        .drives
        .iter()
        .map(|d| d.snapshot().controlword)
        .collect();
    let states: Vec<State> = side.drives.iter().map(|d| d.state()).collect();
    println!(
        "SIGTERM: exit {:?} after {:.0} ms; last DriveStatus phase {:?} reason {:?}; drives' last controlword {:x?}, states {:?}",
        code.flatten(),
        t_term.elapsed().as_secs_f64() * 1e3,
        last.phase().map(|p| p.name()),
        last.quick_stop().map(|r| r.name()),
        words,
        states
    );
    check(code.flatten() == Some(0), "exit 0 after SIGTERM");
    check(
        words.iter().all(|&w| w == cw::QUICK_STOP),
        "quick-stop controlword to every drive at SIGTERM",
    );
    check(
        last.quick_stop() == Some(QuickStopReason::Shutdown),
        "last DriveStatus says shutdown",
    );

    println!("canio log ({log_path}), INFO/WARN lines:");
    for line in BufReader::new(std::fs::File::open(&log_path)?).lines() {
        let line = line?;
        if !line.contains("drive state changed") && !line.contains("node boot-up") {
            println!("  {line}");
        }
    }
    let _ = std::fs::remove_file(&log_path);
    if failed.is_empty() {
        println!("all checks passed");
        Ok(())
    } else {
        Err(format!("failed: {}", failed.join("; ")).into())
    }
}
