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

/// Samples a deadline wake-up found with no notification consumed, told apart from a sample
/// that merely beat its notification. One such wake-up is also what a sample published just as
/// the deadline passed looks like: its notification still on its way (the first notify on a
/// new connection takes ~0.6 ms, measured; a control process test caught it once in 16 runs).
/// Two in a row, with no notification between them, are notifications that no longer arrive
/// while the samples do: a stall a loop draining only on its notifications never leaves (the
/// estimator in a CI run's systemd guest, docs/deployment.md). Time is an input.
#[derive(Debug, Clone, Copy, Default)]
pub struct Unnotified {
    /// Deadline wake-ups in a row that found samples and no notification.
    streak: u32,
    /// Samples of the streak not yet reported.
    pending: u64,
    /// Samples reported so far.
    total: u64,
    log: Throttle,
}

/// What [`Unnotified::on_drain`] found worth a log line.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct UnnotifiedReport {
    /// Samples found without their notification since the last line.
    pub samples: u64,
    /// All so far.
    pub total: u64,
    /// Lines held back since the last one ([`Throttle`]).
    pub held_back: u64,
}

impl Unnotified {
    /// One drain at `now_ns`: `missed` when the wake-up was the deadline's, `wake` what the
    /// drain brought (`None`: reading failed). `Some` when a line should be logged now.
    pub fn on_drain(
        &mut self,
        now_ns: u64,
        missed: bool,
        wake: Option<&Wake>,
    ) -> Option<UnnotifiedReport> {
        let w = wake?;
        if w.notifications > 0 {
            *self = Self {
                total: self.total,
                log: self.log,
                ..Self::default()
            };
            return None;
        }
        if !missed || w.samples == 0 {
            return None;
        }
        self.streak = self.streak.saturating_add(1);
        self.pending += w.samples as u64;
        if self.streak < 2 {
            return None;
        }
        let held_back = self.log.hit(now_ns)?;
        let samples = core::mem::take(&mut self.pending);
        self.total += samples;
        Some(UnnotifiedReport {
            samples,
            total: self.total,
            held_back,
        })
    }

    /// Samples reported so far.
    pub fn total(&self) -> u64 {
        self.total
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    fn wake(samples: usize, notifications: u64) -> Wake {
        Wake {
            samples,
            notifications,
            ..Wake::default()
        }
    }

    #[test]
    fn a_sample_that_beat_its_notification_once_is_not_reported() {
        let mut u = Unnotified::default();
        // The deadline wake-up finds the sample, its notification comes 0.6 ms later.
        assert_eq!(u.on_drain(10 * MS, true, Some(&wake(1, 0))), None);
        assert_eq!(
            u.on_drain(10 * MS + 600_000, false, Some(&wake(0, 1))),
            None
        );
        // Later, another one: a streak starts again from one.
        assert_eq!(u.on_drain(500 * MS, true, Some(&wake(1, 0))), None);
        assert_eq!(u.on_drain(501 * MS, false, Some(&wake(1, 1))), None);
        assert_eq!(u.total(), 0);
    }

    #[test]
    fn samples_found_at_two_deadlines_in_a_row_are_reported_and_counted() {
        let mut u = Unnotified::default();
        assert_eq!(u.on_drain(10 * MS, true, Some(&wake(5, 0))), None);
        // No samples at a deadline: the streak is neither broken nor extended.
        assert_eq!(u.on_drain(20 * MS, true, Some(&wake(0, 0))), None);
        assert_eq!(
            u.on_drain(30 * MS, true, Some(&wake(5, 0))),
            Some(UnnotifiedReport {
                samples: 10,
                total: 10,
                held_back: 0
            })
        );
        // Throttled: one line a second; the samples wait for the next line.
        assert_eq!(u.on_drain(40 * MS, true, Some(&wake(4, 0))), None);
        assert_eq!(u.on_drain(50 * MS, true, Some(&wake(4, 0))), None);
        assert_eq!(
            u.on_drain(1030 * MS, true, Some(&wake(2, 0))),
            Some(UnnotifiedReport {
                samples: 10,
                total: 20,
                held_back: 2
            })
        );
        // A notification ends the streak; the total stays.
        assert_eq!(u.on_drain(1040 * MS, false, Some(&wake(1, 1))), None);
        assert_eq!(u.on_drain(2100 * MS, true, Some(&wake(3, 0))), None);
        assert_eq!(u.total(), 20);
        // A failed read changes nothing.
        assert_eq!(u.on_drain(2110 * MS, true, None), None);
        assert_eq!(
            u.on_drain(2120 * MS, true, Some(&wake(1, 0))),
            Some(UnnotifiedReport {
                samples: 4,
                total: 24,
                held_back: 0
            })
        );
    }
}
