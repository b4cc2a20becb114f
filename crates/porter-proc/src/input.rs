//! A subscriber on a shell's WaitSet: attached once, then drained on its own wake-ups, with
//! read errors logged (at most once a second, [`Throttle`]) under the topic's registry name.
//! Every shell wrote this by hand before; the topic's name now comes from the port (its
//! `TopicSpec`), never from a literal.
//!
//! ```no_run
//! # use porter_topics::*;
//! # fn main() -> Result<(), TopicsError> {
//! # let ipc = IpcNode::open(process::CONTROL, &IpcConfig::from_env()?)?;
//! let estimate = ipc.subscriber(STATE_ESTIMATE)?;
//! let ws = waitset()?;
//! let mut estimate_in = porter_proc::Input::attach(&ws, &estimate)?;
//! run(&ws, |id| {
//!     if estimate_in.woke(&id) {
//!         estimate_in.drain(|e| { /* the core's step */ });
//!     }
//!     CallbackProgression::Continue
//! })?;
//! # Ok(()) }
//! ```

use core::time::Duration;

use porter_topics::{
    Payload, Service, Subscriber, TopicsError, WaitSet, WaitSetAttachmentId, WaitSetGuard, Wake,
};

use crate::Throttle;

/// One subscriber attached to a WaitSet (see the module docs).
pub struct Input<'ws, 'p, T: Payload> {
    port: &'p Subscriber<T>,
    guard: WaitSetGuard<'ws, 'p, Service>,
    trouble: Throttle,
}

impl<T: Payload> core::fmt::Debug for Input<'_, '_, T> {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("Input")
            .field("topic", &self.port.topic().name())
            .finish_non_exhaustive()
    }
}

impl<'ws, 'p, T: Payload> Input<'ws, 'p, T> {
    /// Wakes the WaitSet on each sample's notification.
    pub fn attach(ws: &'ws WaitSet, port: &'p Subscriber<T>) -> Result<Self, TopicsError> {
        let guard = ws.attach_notification(port).map_err(port.attach_error())?;
        Ok(Self::new(port, guard))
    }

    /// Wakes the WaitSet on each sample's notification, and once when none came for
    /// `deadline` ([`missed_deadline`](Self::missed_deadline)).
    pub fn attach_with_deadline(
        ws: &'ws WaitSet,
        port: &'p Subscriber<T>,
        deadline: Duration,
    ) -> Result<Self, TopicsError> {
        let guard = ws
            .attach_deadline(port, deadline)
            .map_err(port.attach_error())?;
        Ok(Self::new(port, guard))
    }

    fn new(port: &'p Subscriber<T>, guard: WaitSetGuard<'ws, 'p, Service>) -> Self {
        Self {
            port,
            guard,
            trouble: Throttle::default(),
        }
    }

    /// This wake-up is this input's: a sample (or a publisher event) is pending.
    pub fn woke(&self, id: &WaitSetAttachmentId<Service>) -> bool {
        id.has_event_from(&self.guard)
    }

    /// This wake-up is this input's deadline: nothing arrived for the deadline it was attached
    /// with (always false for [`attach`](Self::attach)).
    pub fn missed_deadline(&self, id: &WaitSetAttachmentId<Service>) -> bool {
        id.has_missed_deadline(&self.guard)
    }

    /// Every pending sample to `f`, oldest first. `None` when reading failed: the error is
    /// logged with the topic's name (at most once a second, with the count held back).
    pub fn drain(&mut self, f: impl FnMut(&T)) -> Option<Wake> {
        drain_logged(&mut self.trouble, self.port, f)
    }

    /// The newest pending sample (the older ones are consumed); `None` when nothing was
    /// pending or reading failed (logged as in [`drain`](Self::drain)).
    pub fn latest(&mut self) -> Option<T> {
        let r = self.port.latest();
        logged(&mut self.trouble, self.port, r).flatten()
    }

    /// The port.
    pub fn port(&self) -> &'p Subscriber<T> {
        self.port
    }
}

/// [`Subscriber::drain`] with its error logged as [`Input::drain`] does, for a shell that
/// drains a port without attaching it (the watchdog drains every watched topic at its tick).
pub fn drain_logged<T: Payload>(
    trouble: &mut Throttle,
    port: &Subscriber<T>,
    f: impl FnMut(&T),
) -> Option<Wake> {
    let r = port.drain(f);
    logged(trouble, port, r)
}

fn logged<T: Payload, V>(
    trouble: &mut Throttle,
    port: &Subscriber<T>,
    r: Result<V, TopicsError>,
) -> Option<V> {
    match r {
        Ok(v) => Some(v),
        Err(error) => {
            if let Some(held) = trouble.hit_now() {
                tracing::warn!(held_back = held, %error, topic = port.topic().name(), "reading");
            }
            None
        }
    }
}
