//! The WaitSet a process sleeps in, and clean shutdown on SIGTERM / SIGINT.
//!
//! A porter main loop reads like iceoryx2's examples:
//!
//! ```no_run
//! # use porter_topics::*;
//! # fn main() -> Result<(), TopicsError> {
//! let ipc = IpcNode::open(process::CONTROL, &IpcConfig::from_env()?)?;
//! let estimate = ipc.subscriber(STATE_ESTIMATE)?;
//! let command = ipc.publisher(ACTUATOR_COMMAND)?;
//! let rates = Rates::default();
//!
//! let waitset = waitset()?;
//! let estimate_guard = waitset
//!     .attach_deadline(&estimate, STATE_ESTIMATE.spec().stale_after(&rates).unwrap())
//!     .map_err(estimate.attach_error())?;
//!
//! let exit = run(&waitset, |id| {
//!     if id.has_event_from(&estimate_guard) {
//!         if let Ok(Some(x)) = estimate.latest() {
//!             let _ = command.publish(ActuatorCommand { enable: 1, sensor_seq: x.sensor_seq, ..Default::default() });
//!         }
//!     } else if id.has_missed_deadline(&estimate_guard) {
//!         // stale estimate: the control law's fallback
//!     }
//!     CallbackProgression::Continue
//! })?;
//! println!("shutting down: {exit:?}");
//! # Ok(()) }
//! ```
//!
//! # Why porter catches SIGTERM itself
//!
//! iceoryx2 0.10 records signals in one slot (the *last* signal wins) and looks at it only
//! before each wait. A signal delivered to another thread does not interrupt the waiting
//! thread's `epoll_wait`, and one that lands between the check and the wait is seen only at the
//! next wake-up — never, on a WaitSet with only notification attachments (reproduced: a WaitSet
//! in a worker thread, main thread joining it, ignored SIGTERM). SIGTERM immediately followed by
//! SIGCONT (what systemd sends) did reach iceoryx2 in tests on this kernel; the single slot is
//! still a hazard for any other signal that follows. [`install_termination_handler`] therefore
//! replaces iceoryx2's handler for SIGTERM and SIGINT (after letting iceoryx2 install its own, so
//! iceoryx2 cannot overwrite it later) with one that sets a flag and writes an eventfd that
//! [`run`] keeps attached to the WaitSet: every termination request wakes the loop at once and
//! is never lost.

use core::time::Duration;
use std::os::fd::{AsRawFd, BorrowedFd};
use std::sync::Once;
use std::sync::OnceLock;
use std::sync::atomic::{AtomicI32, Ordering};

use iceoryx2::prelude::{
    CallbackProgression, FileDescriptor, FileDescriptorBased, SignalHandlingMode,
    SynchronousMultiplexing, WaitSetAttachmentId, WaitSetBuilder,
};
use iceoryx2::waitset::WaitSetRunResult;

use crate::{Service, TopicsError};

/// The WaitSet type porter processes use.
pub type WaitSet = iceoryx2::waitset::WaitSet<Service>;

/// Why [`run`] returned.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Exit {
    /// SIGTERM or SIGINT: shut down cleanly (drop the ports, then the node) and exit 0.
    Terminated {
        /// The signal number.
        signal: i32,
    },
    /// The callback returned [`CallbackProgression::Stop`].
    Stopped,
}

/// What every porter main loop does once per turn, besides its own work: installed once per
/// process by its edge (porter_proc pings systemd's watchdog here). `every` bounds the time
/// between turns: [`run`] attaches an interval of that period, so a loop whose inputs stopped
/// still turns, and only a loop that hangs (or a stopped process) stops calling `on_turn`.
#[derive(Debug, Clone, Copy)]
pub struct LoopHook {
    /// [`run`] waits at most this long between turns.
    pub every: Duration,
    /// Called after each turn; must be cheap and allocation-free (the loops run at 500 Hz).
    pub on_turn: fn(),
}

static LOOP_HOOK: OnceLock<LoopHook> = OnceLock::new();

/// Installs the process's [`LoopHook`]; the first call wins (false for any later one).
pub fn set_loop_hook(hook: LoopHook) -> bool {
    LOOP_HOOK.set(hook).is_ok()
}

/// A WaitSet for a porter main loop. iceoryx2's own signal check is disabled on it: [`run`]
/// handles termination (see the module docs).
pub fn waitset() -> Result<WaitSet, TopicsError> {
    install_termination_handler();
    WaitSetBuilder::new()
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<Service>()
        .map_err(TopicsError::CreateWaitSet)
}

/// Waits and dispatches until SIGTERM / SIGINT or until `on_event` returns `Stop`.
///
/// `on_event` is called once per ready attachment, like `WaitSet::wait_and_process`; it must
/// consume what woke it ([`Subscriber::drain`](crate::Subscriber::drain) /
/// [`latest`](crate::Subscriber::latest), reading the CAN socket until `EAGAIN`), or the WaitSet
/// wakes again at once.
pub fn run<F>(waitset: &WaitSet, mut on_event: F) -> Result<Exit, TopicsError>
where
    F: FnMut(WaitSetAttachmentId<Service>) -> CallbackProgression,
{
    install_termination_handler();
    let term = termination_fd();
    let term_guard = waitset
        .attach_notification(term)
        .map_err(|source| TopicsError::Attach {
            what: "the termination eventfd",
            source,
        })?;
    let hook = LOOP_HOOK.get().copied();
    let hook_tick = match hook {
        Some(h) => {
            Some(
                waitset
                    .attach_interval(h.every)
                    .map_err(|source| TopicsError::Attach {
                        what: "the loop hook's interval",
                        source,
                    })?,
            )
        }
        None => None,
    };
    loop {
        if let Some(signal) = termination_requested() {
            return Ok(Exit::Terminated { signal });
        }
        if let Some(h) = hook {
            (h.on_turn)();
        }
        let mut stopped = false;
        let result = waitset.wait_and_process_once(|id| {
            if id.has_event_from(&term_guard) {
                return CallbackProgression::Stop;
            }
            if hook_tick.as_ref().is_some_and(|t| id.has_event_from(t)) {
                return CallbackProgression::Continue;
            }
            let progression = on_event(id);
            if progression == CallbackProgression::Stop {
                stopped = true;
            }
            progression
        });
        match result {
            Ok(WaitSetRunResult::StopRequest) if stopped => return Ok(Exit::Stopped),
            // The termination fd fired, or iceoryx2 saw a signal: the check at the loop top
            // reports it. EINTR from any other signal (SIGCONT, SIGUSR1 ...) just loops.
            Ok(_) => {}
            Err(e) => return Err(TopicsError::Wait(e)),
        }
    }
}

/// Like [`run`], but returns after at most `timeout` even when nothing happened
/// (`Ok(None)`); for tests and one-shot tools.
pub fn run_for<F>(
    waitset: &WaitSet,
    timeout: Duration,
    mut on_event: F,
) -> Result<Option<Exit>, TopicsError>
where
    F: FnMut(WaitSetAttachmentId<Service>) -> CallbackProgression,
{
    install_termination_handler();
    let term_guard = waitset
        .attach_notification(termination_fd())
        .map_err(|source| TopicsError::Attach {
            what: "the termination eventfd",
            source,
        })?;
    let deadline = std::time::Instant::now() + timeout;
    loop {
        if let Some(signal) = termination_requested() {
            return Ok(Some(Exit::Terminated { signal }));
        }
        let now = std::time::Instant::now();
        if now >= deadline {
            return Ok(None);
        }
        let mut stopped = false;
        let result = waitset.wait_and_process_once_with_timeout(
            |id| {
                if id.has_event_from(&term_guard) {
                    return CallbackProgression::Stop;
                }
                let progression = on_event(id);
                if progression == CallbackProgression::Stop {
                    stopped = true;
                }
                progression
            },
            deadline - now,
        );
        match result {
            Ok(WaitSetRunResult::StopRequest) if stopped => return Ok(Some(Exit::Stopped)),
            Ok(_) => {}
            Err(e) => return Err(TopicsError::Wait(e)),
        }
    }
}

/// A file descriptor to attach to a WaitSet (the CAN socket): readable = ready.
///
/// Borrowed, so it cannot outlive the socket; after reopening the socket, drop the old guard
/// and this, and attach the new one.
#[derive(Debug)]
pub struct Fd<'fd> {
    fd: FileDescriptor,
    _borrow: core::marker::PhantomData<BorrowedFd<'fd>>,
}

impl<'fd> Fd<'fd> {
    /// Wraps a borrowed descriptor (e.g. `can_socket.as_fd()`).
    pub fn new(fd: BorrowedFd<'fd>) -> Result<Self, TopicsError> {
        let raw = fd.as_raw_fd();
        let fd = FileDescriptor::non_owning_new(raw).ok_or(TopicsError::BadFd(raw))?;
        Ok(Self {
            fd,
            _borrow: core::marker::PhantomData,
        })
    }
}

impl FileDescriptorBased for Fd<'_> {
    fn file_descriptor(&self) -> &FileDescriptor {
        &self.fd
    }
}

impl SynchronousMultiplexing for Fd<'_> {}

/// Installs porter's SIGTERM / SIGINT handler (idempotent; [`waitset`] and [`run`] call it).
/// Until it runs, the signals keep their default action. A process with a long start-up phase
/// that wants to finish it cleanly calls this first and polls [`termination_requested`].
pub fn install_termination_handler() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        force_iceoryx2_signal_handler_init();
        let fd = termination_fd();
        // SAFETY: the fd stays open for the process lifetime (a static).
        TERM_RAW_FD.store(unsafe { fd.fd.native_handle() }, Ordering::SeqCst);
        for signal in [libc::SIGTERM, libc::SIGINT] {
            // SAFETY: a zeroed sigaction with a valid handler and an empty mask; `on_signal` is
            // async-signal-safe (atomics and write(2) only).
            unsafe {
                let mut action: libc::sigaction = core::mem::zeroed();
                action.sa_sigaction = on_signal as *const () as libc::sighandler_t;
                libc::sigemptyset(&mut action.sa_mask);
                action.sa_flags = 0;
                let rc = libc::sigaction(signal, &action, core::ptr::null_mut());
                debug_assert_eq!(rc, 0, "sigaction({signal}) failed");
            }
        }
    });
}

/// The signal that requested termination, if one did.
pub fn termination_requested() -> Option<i32> {
    match TERM_SIGNAL.load(Ordering::SeqCst) {
        0 => None,
        signal => Some(signal),
    }
}

static TERM_SIGNAL: AtomicI32 = AtomicI32::new(0);
static TERM_RAW_FD: AtomicI32 = AtomicI32::new(-1);

extern "C" fn on_signal(signal: libc::c_int) {
    // SAFETY: errno is thread-local; saved and restored so the interrupted code sees its own.
    let errno = unsafe { *libc::__errno_location() };
    TERM_SIGNAL.store(signal, Ordering::SeqCst);
    let fd = TERM_RAW_FD.load(Ordering::SeqCst);
    if fd >= 0 {
        let one: u64 = 1;
        // SAFETY: writing 8 bytes from a valid u64 to an eventfd; async-signal-safe.
        unsafe { libc::write(fd, (&one as *const u64).cast(), 8) };
    }
    unsafe { *libc::__errno_location() = errno };
}

/// The eventfd [`run`] attaches; readable once termination was requested (never drained).
#[derive(Debug)]
struct TermFd {
    fd: FileDescriptor,
}

impl FileDescriptorBased for TermFd {
    fn file_descriptor(&self) -> &FileDescriptor {
        &self.fd
    }
}

impl SynchronousMultiplexing for TermFd {}

fn termination_fd() -> &'static TermFd {
    static FD: OnceLock<TermFd> = OnceLock::new();
    FD.get_or_init(|| {
        // SAFETY: plain syscall; the result is checked.
        let raw = unsafe { libc::eventfd(0, libc::EFD_CLOEXEC | libc::EFD_NONBLOCK) };
        assert!(
            raw >= 0,
            "eventfd failed: {}",
            std::io::Error::last_os_error()
        );
        TermFd {
            fd: FileDescriptor::new(raw).expect("a fresh eventfd is a valid descriptor"),
        }
    })
}

/// iceoryx2 installs its signal handlers lazily, on the first termination check or shared-memory
/// creation; if that came after ours it would replace ours. Trigger it now: a WaitSet with
/// signal handling checks for termination before it notices it has no attachments.
fn force_iceoryx2_signal_handler_init() {
    if let Ok(probe) = WaitSetBuilder::new().create::<Service>() {
        let _ =
            probe.wait_and_process_once_with_timeout(|_| CallbackProgression::Stop, Duration::ZERO);
    }
}
