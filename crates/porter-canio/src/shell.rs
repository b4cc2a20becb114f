//! The WaitSet loop: one thread, one WaitSet over the SYNC timer, the CAN socket, the
//! actuator-command and safety-state subscribers, and (while the interface is down) the reopen
//! interval. Every decision is the core's; this file moves items and time in and out.
//!
//! The socket's guard borrows the socket, so a reopen ends the `run` call (the callback
//! returns `Stop`), swaps the socket and attaches again; the timer and subscribers stay
//! attached throughout.

use std::os::fd::AsFd;
use std::time::Duration;

use anyhow::Context;
use iceoryx2::waitset::WaitSetAttachmentError;
use porter_canbus::{BusIoError, CanBus, Sent};
use porter_canio::sys::{SyncTimer, iface_is_up};
use porter_canio::{CanioCore, EventLog, Flushed, TxOutcome};
use porter_proc::{Input, Throttle};
use porter_topics::{
    ActuatorCommand, CallbackProgression, DriveStatus, Exit, Fd, Payload, Publisher, SafetyState,
    SensorFrame, Subscriber, TopicsError, monotonic_ns, run as run_waitset, waitset,
};

/// Reopen attempts while the interface is down (DESIGN: 100–200 ms).
const REOPEN_EVERY: Duration = Duration::from_millis(150);
/// Frames read per wake-up before the other attachments get their turn.
const MAX_FRAMES_PER_WAKE: usize = 512;

pub struct Ports {
    pub sensor: Publisher<SensorFrame>,
    pub status: Publisher<DriveStatus>,
    pub command: Subscriber<ActuatorCommand>,
    pub safety: Subscriber<SafetyState>,
}

#[derive(Default)]
struct Trouble {
    publish: Throttle,
    receive: Throttle,
    send: Throttle,
    events: EventLog,
}

fn attach(what: &'static str) -> impl Fn(WaitSetAttachmentError) -> TopicsError {
    move |source| TopicsError::Attach { what, source }
}

pub fn run(
    mut core: CanioCore,
    ports: &Ports,
    mut bus: Option<CanBus>,
    iface: &str,
) -> anyhow::Result<()> {
    let timer = SyncTimer::new().context("creating the SYNC timerfd")?;
    let ws = waitset()?;
    let timer_fd = Fd::new(timer.as_fd())?;
    let timer_guard = ws
        .attach_notification(&timer_fd)
        .map_err(attach("the SYNC timer"))?;
    let mut command_in = Input::attach(&ws, &ports.command)?;
    let mut safety_in = Input::attach(&ws, &ports.safety)?;

    if let Some(b) = &bus
        && !iface_is_up(b.as_fd(), iface).unwrap_or(true)
    {
        bus = None;
    }
    if bus.is_none() {
        core.start_without_link();
        tracing::warn!(
            iface,
            "CAN interface missing or down at start: waiting for it"
        );
    }
    timer.arm_at(0)?;
    let mut trouble = Trouble::default();
    let mut fatal: Option<anyhow::Error> = None;

    loop {
        let mut next_bus: Option<CanBus> = None;
        let mut down = false;
        let exit = {
            let bus_ref = bus.as_ref();
            let bus_fd = bus_ref.map(|b| Fd::new(b.as_fd())).transpose()?;
            let bus_guard = bus_fd
                .as_ref()
                .map(|fd| ws.attach_notification(fd))
                .transpose()
                .map_err(attach("the CAN socket"))?;
            let reopen_guard = match bus_ref {
                None => Some(
                    ws.attach_interval(REOPEN_EVERY)
                        .map_err(attach("the reopen interval"))?,
                ),
                Some(_) => None,
            };
            run_waitset(&ws, |id| {
                let now = monotonic_ns();
                let mut stop = false;
                if id.has_event_from(&timer_guard) {
                    match on_timer(&mut core, ports, &timer, bus_ref, now, &mut trouble) {
                        Ok(Flushed::Ok) => {}
                        Ok(Flushed::Down) => (down, stop) = (true, true),
                        Err(e) => (fatal, stop) = (Some(e), true),
                    }
                } else if let (Some(g), Some(b)) = (&bus_guard, bus_ref)
                    && id.has_event_from(g)
                {
                    if on_readable(&mut core, ports, b, now, &mut trouble) == Flushed::Down {
                        (down, stop) = (true, true);
                    }
                } else if command_in.woke(&id) {
                    if let Some(cmd) = command_in.latest() {
                        core.on_command(now, &cmd);
                    }
                } else if safety_in.woke(&id) {
                    if let Some(s) = safety_in.latest() {
                        core.on_safety_state(now, &s);
                    }
                } else if let Some(g) = &reopen_guard
                    && id.has_event_from(g)
                    && let Some(b) = try_open(iface)
                {
                    core.on_reopened(now);
                    next_bus = Some(b);
                    stop = true;
                }
                drain_events(&mut core, &mut trouble.events);
                if stop {
                    CallbackProgression::Stop
                } else {
                    CallbackProgression::Continue
                }
            })?
        };
        if let Some(e) = fatal {
            return Err(e);
        }
        match exit {
            Exit::Terminated { signal } => {
                tracing::info!(signal, "termination requested");
                return shutdown(core, ports, bus.or(next_bus));
            }
            Exit::Stopped if down => bus = None,
            Exit::Stopped => bus = next_bus.or(bus),
        }
    }
}

fn publish<T: Payload>(p: &Publisher<T>, sample: T, trouble: &mut Throttle) {
    if let Err(e) = p.publish(sample)
        && let Some(held) = trouble.hit_now()
    {
        tracing::error!(held_back = held, error = %e, topic = p.topic().name(), "publishing");
    }
}

fn send(bus: &CanBus, f: &porter_canopen::CanFrame, trouble: &mut Throttle) -> TxOutcome {
    match bus.send(f) {
        Ok(Sent::Ok) => TxOutcome::Sent,
        Ok(Sent::QueueFull) => TxOutcome::QueueFull,
        Err(BusIoError::Down { .. }) => TxOutcome::Down,
        Err(e) => {
            if let Some(held) = trouble.hit_now() {
                tracing::warn!(held_back = held, error = %e, frame = %f, "CAN send failed");
            }
            TxOutcome::Error
        }
    }
}

/// The SYNC clock: tick the master, send its frames, publish what is due, re-arm.
fn on_timer(
    core: &mut CanioCore,
    ports: &Ports,
    timer: &SyncTimer,
    bus: Option<&CanBus>,
    now: u64,
    trouble: &mut Trouble,
) -> anyhow::Result<Flushed> {
    if !timer.consume().context("reading the SYNC timerfd")? {
        return Ok(Flushed::Ok);
    }
    let tick = core.on_tick(now);
    let flushed = match bus {
        Some(b) => core.flush(now, |f| send(b, f, &mut trouble.send)),
        None => {
            core.flush(now, |_| TxOutcome::Down);
            Flushed::Ok
        }
    };
    if let Some(partial) = tick.partial {
        publish(&ports.sensor, partial, &mut trouble.publish);
        sensor_frames_flow();
    }
    if tick.status_due {
        publish(&ports.status, core.drive_status(now), &mut trouble.publish);
    }
    timer
        .arm_at(core.next_deadline_ns())
        .context("arming the SYNC timerfd")?;
    Ok(flushed)
}

/// The socket is readable: read until EAGAIN (or the per-wake budget). The frames of one
/// wake-up share its time (one clock read per wake: cheap on a TSC, a syscall and an HPET read
/// on the test VM).
fn on_readable(
    core: &mut CanioCore,
    ports: &Ports,
    bus: &CanBus,
    now: u64,
    trouble: &mut Trouble,
) -> Flushed {
    for _ in 0..MAX_FRAMES_PER_WAKE {
        match bus.recv() {
            Ok(Some(rx)) => match core.on_rx(now, &rx) {
                Ok(Some(frame)) => {
                    publish(&ports.sensor, frame, &mut trouble.publish);
                    sensor_frames_flow();
                }
                Ok(None) => {}
                Err(e) => tracing::debug!(error = %e, "dropped a frame (counted)"),
            },
            Ok(None) => break,
            Err(BusIoError::Down { .. }) => {
                core.on_rx_dropped(bus.rx_dropped());
                core.on_link_down(now);
                return Flushed::Down;
            }
            Err(e) => {
                if let Some(held) = trouble.receive.hit_now() {
                    tracing::warn!(held_back = held, error = %e, "CAN receive failed");
                }
                break;
            }
        }
    }
    core.on_rx_dropped(bus.rx_dropped());
    Flushed::Ok
}

/// The bus is open and the drives answer: ready (systemd; only the first call sends).
fn sensor_frames_flow() {
    porter_proc::sd::ready(format_args!(
        "bus up, drives answering: sensor frames published"
    ));
}

/// One reopen attempt: the interface exists and is up.
fn try_open(iface: &str) -> Option<CanBus> {
    match CanBus::open_counting_drops(iface) {
        Ok(b) if iface_is_up(b.as_fd(), iface).unwrap_or(false) => Some(b),
        Ok(_) => None,
        Err(e) => {
            tracing::debug!(error = %e, "reopen attempt");
            None
        }
    }
}

fn drain_events(core: &mut CanioCore, log: &mut EventLog) {
    while let Some(ev) = core.pop_event() {
        log.log(&ev, core.params());
    }
}

/// SIGTERM: the quick stop goes out with the next SYNC and is applied by the one after (at
/// most two periods from now, the master's own timing), then the last DriveStatus.
fn shutdown(mut core: CanioCore, ports: &Ports, bus: Option<CanBus>) -> anyhow::Result<()> {
    core.begin_shutdown();
    let mut trouble = Trouble::default();
    if let Some(b) = &bus {
        // A few ticks at the master's deadlines (SYNC and heartbeat share its grid). The
        // termination request stays pending, so no WaitSet here: sleep (never returns early).
        for _ in 0..6 {
            if core.shutdown_done() {
                break;
            }
            let wait = core.next_deadline_ns().saturating_sub(monotonic_ns());
            std::thread::sleep(Duration::from_nanos(wait));
            let now = monotonic_ns();
            core.on_tick(now);
            core.flush(now, |f| send(b, f, &mut trouble.send));
        }
    }
    let now = monotonic_ns();
    publish(&ports.status, core.drive_status(now), &mut trouble.publish);
    drain_events(&mut core, &mut trouble.events);
    tracing::info!("canio stopped");
    Ok(())
}
