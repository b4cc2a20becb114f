//! The WaitSet loop: the sensor-frame subscriber with a deadline (its stale-after), nothing
//! else. Every number is the library's; this file moves frames in and estimates out.

use std::time::Duration;

use porter_estimator::Estimator;
use porter_proc::{Input, Throttle};
use porter_topics::{
    CallbackProgression, Exit, Publisher, STATE_ESTIMATE, SensorFrame, StateEstimate, Subscriber,
    TopicsError, monotonic_ns, run as run_waitset, waitset,
};

pub struct Ports {
    pub sensor: Subscriber<SensorFrame>,
    pub estimate: Publisher<StateEstimate>,
}

/// What the loop logs on transitions only.
#[derive(Default)]
struct Watch {
    /// Frames are arriving (false at start and after a missed deadline).
    flowing: bool,
    frames: u64,
    publish: Throttle,
    /// Missed deadlines, and their log (one "stopped" line a second at most): a bus that
    /// stalls every few frames (a loaded machine) must not flood the journal with a stopped /
    /// resumed pair each time.
    gaps: u64,
    gap_log: Throttle,
    /// The last stop was logged, so its resumption is.
    stop_logged: bool,
    /// Frames found at deadline wake-ups without their notifications.
    unnotified: porter_proc::Unnotified,
}

impl Watch {
    fn on_estimate(&mut self, est: &mut Estimator) {
        self.frames += 1;
        while let Some(ev) = est.pop_event() {
            porter_estimator::log_event(&ev);
        }
    }
}

/// Runs until SIGTERM / SIGINT; returns the number of frames processed.
pub fn run(
    mut estimator: Estimator,
    ports: &Ports,
    stale_after: Duration,
) -> Result<u64, TopicsError> {
    let ws = waitset()?;
    let mut sensor_in = Input::attach_with_deadline(&ws, &ports.sensor, stale_after)?;
    let mut watch = Watch::default();
    let exit = run_waitset(&ws, |id| {
        let missed = sensor_in.missed_deadline(&id);
        // A deadline wake-up drains too: frames whose notifications no longer arrive (lost
        // between canio's notifier and this listener) are estimated, counted and logged, not
        // left to stall the loop until a notification that may never come.
        if sensor_in.woke(&id) || missed {
            let before = watch.frames;
            let drained = sensor_in.drain(|frame| {
                let e = estimator.update(frame);
                if let Err(err) = ports.estimate.publish(e)
                    && let Some(held) = watch.publish.hit_now()
                {
                    tracing::error!(held_back = held, error = %err, topic = STATE_ESTIMATE.name(), "publishing");
                }
                watch.on_estimate(&mut estimator);
            });
            if let Some(r) = watch
                .unnotified
                .on_drain(monotonic_ns(), missed, drained.as_ref())
            {
                tracing::warn!(
                    frames = r.samples,
                    total = r.total,
                    held_back = r.held_back,
                    "sensor frames arriving without their notifications (found at the deadline)"
                );
            }
            if let Some(wake) = drained {
                if wake.publisher_died {
                    tracing::warn!("the sensor-frame publisher (canio) died");
                } else if wake.publisher_left {
                    tracing::info!("the sensor-frame publisher (canio) left");
                }
            }
            if watch.frames > before && !watch.flowing {
                watch.flowing = true;
                if before == 0 {
                    tracing::info!("first sensor frame");
                    porter_proc::sd::ready(format_args!("estimating from the sensor frames"));
                } else if watch.stop_logged {
                    watch.stop_logged = false;
                    tracing::info!(frames = watch.frames, "sensor frames resumed");
                    porter_proc::sd::status(format_args!("estimating (sensor frames resumed)"));
                }
            }
            if missed && watch.frames == before && watch.flowing {
                watch.on_stop(stale_after);
            }
        }
        CallbackProgression::Continue
    })?;
    if let Exit::Terminated { signal } = exit {
        tracing::info!(signal, "termination requested");
    }
    drop(sensor_in);
    Ok(watch.frames)
}

impl Watch {
    /// A deadline passed with no frame.
    fn on_stop(&mut self, stale_after: Duration) {
        self.flowing = false;
        self.gaps += 1;
        if self.gap_log.hit_now().is_some() {
            self.stop_logged = true;
            tracing::warn!(
                stale_after_ms = stale_after.as_secs_f64() * 1e3,
                frames = self.frames,
                gaps = self.gaps,
                "sensor frames stopped (gaps: all so far; logged at most once a second)"
            );
            porter_proc::sd::status(format_args!("waiting: sensor frames stopped"));
        }
    }
}
