//! `porter-sim drives`: the thin shell around [`SimulatedRobot`] — a SocketCAN socket, a
//! WaitSet with the socket and a 1 ms interval, `CLOCK_MONOTONIC` as the clock.
//!
//! On every wake-up: read the socket until it is empty, feed each frame, tick, send what the
//! devices queued. Once per control period (`can.control_rate_hz`, decimated from the wake-ups
//! on the plant's clock) the plant's true state goes out on `porter/sim/truth`
//! ([`porter_topics::registry::SIM_TRUTH`], node [`process::SIM`]); a tip-over is logged once,
//! as a warning with its cause. A bag the scenario player puts in or takes out
//! (`porter/sim/payload`, [`porter_topics::registry::SIM_PAYLOAD`]) goes into the plant's basket
//! at the next wake-up.
//!
//! The interface going down (`ip link set vcan0 down`) does not stop the simulation: the plant
//! and the devices keep running (their frames are dropped and counted, and the drives notice
//! the master's silence as a real drive would), the socket is reopened with a back-off once the
//! interface is up again.

use core::time::Duration;
use std::os::fd::AsFd;

use anyhow::Context;
use porter_canbus::{BusIoError, CanBus, Rx, Sent};
use porter_canopen::{Axis, FrameBuf};
use porter_model::plant::TipCause;
use porter_topics::registry::{SIM_PAYLOAD, SIM_TRUTH};
use porter_topics::{
    CallbackProgression, Exit, Fd, IpcConfig, IpcNode, PlantTruth, Publisher, SimPayload,
    Subscriber, WaitSet, monotonic_ns, process,
};

use porter_simrobot::bus_sim::{SimCounters, SimulatedRobot};

/// Wake-up period of the shell (the plant's steps are fixed by `plant.rate_hz`, whatever the
/// wake-up jitter).
pub const INTERVAL: Duration = Duration::from_millis(1);
/// First reopen attempt after the interface went down; doubled per failure up to the max.
pub const REOPEN_BACKOFF_MIN: Duration = Duration::from_millis(50);
pub const REOPEN_BACKOFF_MAX: Duration = Duration::from_secs(1);

/// The output buffer of one wake-up; flushed to the socket when half full.
const OUT_CAPACITY: usize = 128;
type Out = FrameBuf<OUT_CAPACITY>;
type Guard<'ws> = porter_topics::WaitSetGuard<'ws, 'static, porter_topics::Service>;

const SIGINT: i32 = 2;
const SIGTERM: i32 = 15;

/// What the run did, for the exit line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct RunSummary {
    /// `Some(signal)` when SIGTERM / SIGINT ended the run, `None` at the end of `--duration`.
    pub signal: Option<i32>,
    pub elapsed_ns: u64,
    pub sim: SimCounters,
    pub frames_tx: u64,
    /// Frames the devices sent that could not go out (queue full, interface down).
    pub tx_dropped: u64,
    /// Extended or remote frames (not part of the protocol): ignored.
    pub foreign: u64,
    pub error_frames: u64,
    /// Times the interface went down / the socket was reopened.
    pub bus_down: u32,
    pub reopened: u32,
    pub read_errors: u64,
    /// Frames the output buffer refused (sized so that this stays 0).
    pub tx_overflow: u64,
    /// Samples published on `porter/sim/truth`, and publishes that failed.
    pub truth_published: u64,
    pub truth_errors: u64,
    /// Bags put in from `porter/sim/payload`, and samples dropped (malformed, or a read error).
    pub bags: u64,
    pub bags_dropped: u64,
}

impl core::fmt::Display for RunSummary {
    /// One line of `key=value`s, for people and for tests.
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        let why = match self.signal {
            Some(SIGTERM) => "SIGTERM".to_owned(),
            Some(SIGINT) => "SIGINT".to_owned(),
            Some(s) => format!("signal {s}"),
            None => "duration".to_owned(),
        };
        write!(
            f,
            "exit={why} elapsed_s={:.3} rx={} tx={} tx_dropped={} malformed={} foreign={} \
             error_frames={} bus_down={} reopened={} faults_fired={} end_stop_hits={} \
             plant_steps={} skipped_ms={} read_errors={} tx_overflow={} tip_overs={} \
             truth_published={} truth_errors={} bags={} bags_dropped={}",
            self.elapsed_ns as f64 * 1e-9,
            self.sim.frames_rx,
            self.frames_tx,
            self.tx_dropped,
            self.sim.malformed,
            self.foreign,
            self.error_frames,
            self.bus_down,
            self.reopened,
            self.sim.faults_fired,
            self.sim.end_stop_hits,
            self.sim.plant_steps,
            self.sim.skipped_ns / 1_000_000,
            self.read_errors,
            self.tx_overflow,
            self.sim.tip_overs,
            self.truth_published,
            self.truth_errors,
            self.bags,
            self.bags_dropped,
        )
    }
}

/// Runs the simulator on `iface` until SIGTERM / SIGINT or until `duration` has passed, on
/// the iceoryx2 root of `ipc`. Fails (before simulating anything) when the interface or the
/// truth topic cannot be opened. `realtime` (`[realtime.sim]`: the emulated hardware is
/// scheduled as hardware) applies once everything is open, just before power-on.
pub fn run_with_ipc(
    robot: SimulatedRobot,
    iface: &str,
    duration: Option<Duration>,
    ipc: &IpcConfig,
    realtime: &porter_config::ProcessRealtime,
) -> anyhow::Result<RunSummary> {
    let bus =
        CanBus::open(iface).with_context(|| format!("cannot open CAN interface {iface:?}"))?;
    let node = IpcNode::open(process::SIM, ipc)
        .with_context(|| format!("opening the iceoryx2 node {:?}", process::SIM))?;
    let truth = node
        .publisher(SIM_TRUTH)
        .with_context(|| format!("opening the {} publisher", SIM_TRUTH.name()))?;
    let bag = node
        .subscriber(SIM_PAYLOAD)
        .with_context(|| format!("opening the {} subscriber", SIM_PAYLOAD.name()))?;
    let ws = porter_topics::waitset().context("creating the WaitSet")?;
    let interval = ws.attach_interval(INTERVAL).map_err(|e| {
        anyhow::anyhow!("attaching the {INTERVAL:?} interval to the WaitSet: {e:?}")
    })?;

    let p = *robot.params();
    let truth_period_ns = u64::from(p.sync_period_us.max(1)) * 1_000;
    tracing::info!(
        iface = %iface,
        plant_rate_hz = 1e9 / robot.step_ns() as f64,
        wheel_left = p.drive(Axis::WheelLeft).node.get(),
        wheel_right = p.drive(Axis::WheelRight).node.get(),
        posture = p.drive(Axis::Posture).node.get(),
        imu = p.imu.node.get(),
        master = p.master_node.get(),
        faults_scheduled = robot.schedule().len(),
        truth_rate_hz = 1e9 / truth_period_ns as f64,
        iox2_root = ipc.root(),
        "porter-sim drives: simulating the drives and the IMU"
    );
    for f in robot.schedule() {
        tracing::info!(
            at_s = f.at_ns as f64 * 1e-9,
            node = f.node.get(),
            role = %f.target,
            fault = %f.fault,
            "fault scheduled"
        );
    }

    let mut sh = Shell {
        iface: iface.to_owned(),
        robot,
        start_ns: 0,
        end_ns: None,
        sum: RunSummary::default(),
        out: Out::new(),
        backoff: REOPEN_BACKOFF_MIN,
        next_reopen_ns: 0,
        down_since_ns: 0,
        dropped_at_down: 0,
        truth,
        bag,
        truth_every: Every::new(truth_period_ns, 0),
        tips_logged: 0,
    };
    // Start-up ran at the normal scheduler (see porter_proc::realtime::enter).
    porter_proc::realtime::apply(process::SIM, realtime);
    let now = monotonic_ns();
    sh.start_ns = now;
    // The plant's clock starts at power-on: samples on its control-period grid from there.
    sh.truth_every = Every::new(truth_period_ns, now);
    sh.end_ns = duration.map(|d| now.saturating_add(d.as_nanos().min(u128::from(u64::MAX)) as u64));
    sh.robot.power_on(now, &mut sh.out);
    let mut bus = Some(bus);
    if let Some(b) = &bus
        && sh.flush(b).is_err()
    {
        bus = None;
        sh.went_down(now, "write");
    }

    let exit = loop {
        let (exit, next) = match bus.take() {
            Some(b) => sh.run_up(&ws, b)?,
            None => sh.run_down(&ws, &interval)?,
        };
        bus = next;
        match exit {
            Exit::Terminated { signal } => break Some(signal),
            Exit::Stopped if sh.finished(monotonic_ns()) => break None,
            Exit::Stopped => {}
        }
    };
    sh.sum.signal = exit;
    sh.sum.elapsed_ns = monotonic_ns().saturating_sub(sh.start_ns);
    sh.sum.sim = *sh.robot.counters();
    Ok(sh.sum)
}

struct Shell {
    iface: String,
    robot: SimulatedRobot,
    start_ns: u64,
    end_ns: Option<u64>,
    sum: RunSummary,
    out: Out,
    backoff: Duration,
    next_reopen_ns: u64,
    down_since_ns: u64,
    dropped_at_down: u64,
    truth: Publisher<PlantTruth>,
    /// The scenario player's bag.
    bag: Subscriber<SimPayload>,
    /// The truth's decimation, on plant time.
    truth_every: Every,
    /// Tip-overs already logged.
    tips_logged: u32,
}

impl Shell {
    fn finished(&self, now: u64) -> bool {
        self.end_ns.is_some_and(|e| now >= e)
    }

    /// The loop while the socket works. Returns the socket back, or `None` when it went down.
    fn run_up(&mut self, ws: &WaitSet, bus: CanBus) -> anyhow::Result<(Exit, Option<CanBus>)> {
        let mut down = false;
        let exit = {
            let fd = Fd::new(bus.as_fd()).context("the CAN socket's fd")?;
            let sock = ws
                .attach_notification(&fd)
                .map_err(|e| anyhow::anyhow!("attaching the CAN socket to the WaitSet: {e:?}"))?;
            porter_topics::run(ws, |id| {
                let now = monotonic_ns();
                // Called once per ready attachment (the socket, the interval): either way the
                // frames are read first, then the devices and the plant catch up to `now`.
                let mut during = "read";
                if id.has_event_from(&sock) {
                    down = self.drain(&bus, now).is_err();
                }
                if !down {
                    self.tick(now);
                    during = "write";
                    down = self.flush(&bus).is_err();
                }
                if down {
                    self.went_down(now, during);
                    return CallbackProgression::Stop;
                }
                if self.finished(now) {
                    CallbackProgression::Stop
                } else {
                    CallbackProgression::Continue
                }
            })
            .context("the WaitSet loop")?
        };
        Ok((exit, (!down).then_some(bus)))
    }

    /// The loop while the interface is down: the simulation goes on, frames are dropped, and
    /// the socket is reopened (with back-off) once the interface is up.
    fn run_down(
        &mut self,
        ws: &WaitSet,
        interval: &Guard<'_>,
    ) -> anyhow::Result<(Exit, Option<CanBus>)> {
        let mut reopened = None;
        let iface = self.iface.clone();
        let iface = iface.as_str();
        let exit = porter_topics::run(ws, |id| {
            if !id.has_event_from(interval) {
                return CallbackProgression::Continue;
            }
            let now = monotonic_ns();
            self.tick(now);
            self.drop_out();
            if now >= self.next_reopen_ns {
                match try_reopen(iface) {
                    Ok(b) => {
                        self.sum.reopened += 1;
                        let down_s = self.t_s(now) - self.t_s(self.down_since_ns);
                        tracing::warn!(
                            iface = %iface,
                            t_s = format_args!("{:.3}", self.t_s(now)),
                            down_s = format_args!("{down_s:.3}"),
                            tx_dropped = self.sum.tx_dropped - self.dropped_at_down,
                            "CAN interface is back: socket reopened"
                        );
                        self.backoff = REOPEN_BACKOFF_MIN;
                        reopened = Some(b);
                        return CallbackProgression::Stop;
                    }
                    Err(why) => {
                        let backoff_ms = self.backoff.as_millis() as u64;
                        tracing::debug!(iface, %why, backoff_ms, "reopen failed");
                        self.next_reopen_ns = now + self.backoff.as_nanos() as u64;
                        self.backoff = (self.backoff * 2).min(REOPEN_BACKOFF_MAX);
                    }
                }
            }
            if self.finished(now) {
                CallbackProgression::Stop
            } else {
                CallbackProgression::Continue
            }
        })
        .context("the WaitSet loop")?;
        Ok((exit, reopened))
    }

    fn t_s(&self, now: u64) -> f64 {
        now.saturating_sub(self.start_ns) as f64 * 1e-9
    }

    fn went_down(&mut self, now: u64, during: &str) {
        self.sum.bus_down += 1;
        self.down_since_ns = now;
        self.dropped_at_down = self.sum.tx_dropped;
        self.backoff = REOPEN_BACKOFF_MIN;
        self.next_reopen_ns = now + REOPEN_BACKOFF_MIN.as_nanos() as u64;
        tracing::warn!(
            iface = %self.iface,
            t_s = format_args!("{:.3}", self.t_s(now)),
            during,
            "CAN interface is down: the simulation keeps running, its frames are dropped until \
             the socket is reopened"
        );
    }

    /// Reads until the socket is empty. `Err` when the interface is down.
    fn drain(&mut self, bus: &CanBus, now: u64) -> Result<(), ()> {
        loop {
            match bus.recv() {
                Ok(None) => return Ok(()),
                Ok(Some(Rx::Frame(f))) => {
                    if let Err(e) = self.robot.on_frame(now, &f, &mut self.out) {
                        tracing::debug!(frame = %f, error = %e, "malformed frame");
                    }
                    if self.out.len() >= OUT_CAPACITY / 2 {
                        self.flush(bus)?;
                    }
                }
                Ok(Some(Rx::Error(e))) => {
                    self.sum.error_frames += 1;
                    tracing::debug!(class = e.class, bus_off = e.bus_off, "error frame");
                }
                Ok(Some(Rx::Foreign { raw_id })) => {
                    self.sum.foreign += 1;
                    tracing::debug!(raw_id, "extended or remote frame ignored");
                }
                Err(BusIoError::Down { source, .. }) => {
                    tracing::debug!(%source, "read: interface down");
                    return Err(());
                }
                Err(e @ BusIoError::Other { .. }) => {
                    // Not fatal (e.g. a receive queue overrun); read again at the next wake.
                    self.sum.read_errors += 1;
                    tracing::warn!(error = %e, "CAN read failed");
                    return Ok(());
                }
            }
        }
    }

    fn tick(&mut self, now: u64) {
        self.take_bag(now);
        let rep = self.robot.tick(now, &mut self.out);
        self.publish_truth();
        self.log_tip_over(now);
        for f in &self.robot.schedule()[rep.fired] {
            tracing::info!(
                t_s = format_args!("{:.3}", self.t_s(now)),
                at_s = f.at_ns as f64 * 1e-9,
                node = f.node.get(),
                role = %f.target,
                fault = %f.fault,
                "injected fault"
            );
        }
    }

    /// A bag from `porter/sim/payload` into the basket (a malformed one counted and dropped).
    fn take_bag(&mut self, now: u64) {
        let mut bags: [Option<SimPayload>; 1] = [None];
        let r = self.bag.drain(|b| {
            if b.header.is_valid()
                && b.mass.is_finite()
                && b.mass >= 0.0
                && b.height.is_finite()
                && b.lateral_offset.is_finite()
            {
                bags[0] = Some(*b);
            } else {
                self.sum.bags_dropped += 1;
            }
        });
        if let Err(e) = r {
            self.sum.bags_dropped += 1;
            tracing::warn!(error = %e, topic = SIM_PAYLOAD.name(), "reading failed");
        }
        if let Some(b) = bags[0] {
            self.robot
                .plant_mut()
                .set_payload(b.mass, b.height, b.lateral_offset);
            self.sum.bags += 1;
            tracing::info!(
                t_s = format_args!("{:.3}", self.t_s(now)),
                mass_kg = b.mass,
                height_m = b.height,
                lateral_offset_m = b.lateral_offset,
                "a bag into the basket"
            );
        }
    }

    /// The truth sample, once per control period of plant time (a stall skips the missed ones).
    fn publish_truth(&mut self) {
        let t = self.robot.truth();
        let at = t.header.stamp_ns;
        if !self.truth_every.due(at) {
            return;
        }
        match self.truth.publish_at(at, t) {
            Ok(_) => self.sum.truth_published += 1,
            Err(e) => {
                self.sum.truth_errors += 1;
                if self.sum.truth_errors == 1 {
                    tracing::warn!(error = %e, topic = SIM_TRUTH.name(), "publishing failed");
                }
            }
        }
    }

    fn log_tip_over(&mut self, now: u64) {
        let tips = self.robot.counters().tip_overs;
        if tips == self.tips_logged {
            return;
        }
        self.tips_logged = tips;
        let p = self.robot.plant();
        let Some(tip) = p.tipped() else { return };
        let cause = match tip.cause {
            TipCause::Pitch => "pitch beyond plant.pitch_limit",
            TipCause::Sideways => "ZMP q_y beyond plant.support_half_width",
        };
        tracing::warn!(
            t_s = format_args!("{:.3}", self.t_s(now)),
            cause,
            pitch = p.state.pitch,
            q_y = p.q_y(),
            plant_step = tip.at_step,
            "the robot tipped over: the plant is frozen from here on"
        );
    }

    /// Sends what the devices queued. `Err` when the interface is down (the rest is dropped).
    fn flush(&mut self, bus: &CanBus) -> Result<(), ()> {
        self.sum.tx_overflow += u64::from(self.out.take_overflowed());
        let mut res = Ok(());
        for f in self.out.iter() {
            if res.is_err() {
                self.sum.tx_dropped += 1;
                continue;
            }
            match bus.send(f) {
                Ok(Sent::Ok) => self.sum.frames_tx += 1,
                Ok(Sent::QueueFull) => self.sum.tx_dropped += 1,
                Err(BusIoError::Down { .. }) => {
                    self.sum.tx_dropped += 1;
                    res = Err(());
                }
                Err(e @ BusIoError::Other { .. }) => {
                    self.sum.tx_dropped += 1;
                    tracing::warn!(frame = %f, error = %e, "CAN write failed");
                }
            }
        }
        self.out.clear();
        res
    }

    fn drop_out(&mut self) {
        self.sum.tx_overflow += u64::from(self.out.take_overflowed());
        self.sum.tx_dropped += self.out.len() as u64;
        self.out.clear();
    }
}

/// Once per period of a monotonic time, on the grid `first + k · period`; a gap of several
/// periods gives one sample and skips the missed ones (back on the grid after it).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Every {
    period_ns: u64,
    next_ns: u64,
}

impl Every {
    fn new(period_ns: u64, first_ns: u64) -> Self {
        Self {
            period_ns: period_ns.max(1),
            next_ns: first_ns,
        }
    }

    /// True when a sample is due at `at_ns` (and books the next one).
    fn due(&mut self, at_ns: u64) -> bool {
        if at_ns < self.next_ns {
            return false;
        }
        let behind = (at_ns - self.next_ns) / self.period_ns;
        self.next_ns += (behind + 1) * self.period_ns;
        true
    }
}

/// Reopens the socket if the interface is up again. Binding a raw CAN socket succeeds on an
/// interface that is down, so the interface's IFF_UP flag is looked at first (sysfs; when
/// sysfs cannot tell, the open decides).
fn try_reopen(iface: &str) -> Result<CanBus, String> {
    if iface_is_up(iface) == Some(false) {
        return Err(format!("{iface} is not up"));
    }
    CanBus::open(iface).map_err(|e| e.to_string())
}

/// `Some(up)` from /sys/class/net/IFACE/flags; `None` when sysfs cannot tell.
fn iface_is_up(iface: &str) -> Option<bool> {
    const IFF_UP: u32 = 0x1;
    if iface.contains('/') || iface.starts_with('.') {
        return None;
    }
    let path = format!("/sys/class/net/{iface}/flags");
    match std::fs::read_to_string(path) {
        Ok(s) => {
            let hex = s.trim().trim_start_matches("0x");
            u32::from_str_radix(hex, 16).ok().map(|f| f & IFF_UP != 0)
        }
        // The interface is gone (ENOENT): not up.
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Some(false),
        Err(_) => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn iface_state_from_sysfs() {
        // Loopback is up wherever these tests run; a missing interface is not.
        if std::path::Path::new("/sys/class/net/lo/flags").exists() {
            assert_eq!(iface_is_up("lo"), Some(true));
        }
        assert_eq!(iface_is_up("porter-nosuch0"), Some(false));
        assert_eq!(iface_is_up("../lo"), None, "not a path into sysfs");
    }

    #[test]
    fn truth_is_decimated_to_the_control_period_on_plant_time() {
        const MS: u64 = 1_000_000;
        let t0 = 7_000 * MS;
        let mut e = Every::new(2 * MS, t0);
        // Plant time advancing in 1 ms steps: every other one, starting at power-on.
        let due: Vec<u64> = (0..10)
            .map(|k| t0 + k * MS)
            .filter(|&t| e.due(t))
            .map(|t| (t - t0) / MS)
            .collect();
        assert_eq!(due, [0, 2, 4, 6, 8]);
        // The same plant time twice (a wake-up without a step): once.
        assert!(e.due(t0 + 10 * MS));
        assert!(!e.due(t0 + 10 * MS));
        // A 20 ms stall: one sample, then back on the 2 ms grid (no burst of the missed ones).
        assert!(e.due(t0 + 31 * MS));
        assert!(!e.due(t0 + 31 * MS + MS / 2));
        assert!(e.due(t0 + 32 * MS));
        assert!(!e.due(t0 + 33 * MS));
        assert!(e.due(t0 + 34 * MS));
    }

    #[test]
    fn summary_is_one_line_of_key_values() {
        let s = RunSummary {
            signal: Some(SIGTERM),
            elapsed_ns: 2_000_400_000,
            frames_tx: 7,
            ..Default::default()
        };
        let line = s.to_string();
        assert!(!line.contains('\n'));
        assert!(
            line.starts_with("exit=SIGTERM elapsed_s=2.000 rx=0 tx=7 tx_dropped=0 malformed=0")
        );
        assert!(
            RunSummary::default()
                .to_string()
                .starts_with("exit=duration ")
        );
    }
}
