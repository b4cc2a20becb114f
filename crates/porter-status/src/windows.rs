//! The sampling windows of `--watch`: a window of `--window` seconds refreshed every
//! `--interval` seconds, as overlapping [`Observations`] — a new one opens at each refresh and
//! the oldest, once it has lived `per_view` intervals, is the one shown and retired. Every
//! sample is noted into each open window (at most `per_view` of them). Pure: time comes in as
//! stamps.

use std::collections::VecDeque;

use crate::snapshot::Observations;

/// The open windows, oldest first.
#[derive(Debug, Clone, PartialEq)]
pub struct Windows {
    per_view: usize,
    open: VecDeque<Observations>,
}

/// Intervals a window of `window_s` spans: `ceil(window_s / interval_s)`, at least 1.
pub fn intervals_per_window(window_s: f64, interval_s: f64) -> usize {
    let n = (window_s / interval_s - 1e-9).ceil();
    if n.is_finite() && n >= 1.0 {
        n as usize
    } else {
        1
    }
}

impl Windows {
    /// Starts with `first` open; a view spans `per_view` refresh intervals (at least 1).
    pub fn new(first: Observations, per_view: usize) -> Self {
        let mut open = VecDeque::with_capacity(per_view.max(1) + 1);
        open.push_back(first);
        Self {
            per_view: per_view.max(1),
            open,
        }
    }

    /// The open windows, for a drain that notes each sample into all of them.
    pub fn open_mut(&mut self) -> &mut [Observations] {
        self.open.make_contiguous()
    }

    /// The open windows, oldest first.
    pub fn open(&self) -> impl Iterator<Item = &Observations> {
        self.open.iter()
    }

    /// A refresh at `now_ns` (after the last drain): returns the window to show — the oldest,
    /// ended at `now_ns`; retired if it spans `per_view` intervals, else a copy (a partial window
    /// right after the start) — and opens the next window at `now_ns`, carrying the newest
    /// samples over ([`Observations::next_window`]).
    pub fn refresh(&mut self, now_ns: u64) -> Observations {
        let newest = self
            .open
            .back()
            .expect("a window is always open")
            .next_window(now_ns);
        let mut shown = if self.open.len() >= self.per_view {
            self.open.pop_front().expect("a window is always open")
        } else {
            self.open.front().expect("a window is always open").clone()
        };
        shown.now_ns = now_ns;
        self.open.push_back(newest);
        shown
    }
}

#[cfg(test)]
mod tests {
    use porter_topics::{Header, Rates, STATE_ESTIMATE, StateEstimate, TOPICS};

    use super::*;
    use crate::Snapshot;

    const MS: u64 = 1_000_000;

    fn estimate(seq: u64, stamp_ns: u64) -> StateEstimate {
        let mut e = StateEstimate {
            q_y: 0.01,
            ..StateEstimate::default()
        };
        e.header = Header {
            seq,
            stamp_ns,
            ..Header::default()
        };
        e.header.set_valid(true);
        e
    }

    #[test]
    fn per_window_rounds_up_to_whole_intervals() {
        assert_eq!(intervals_per_window(1.0, 0.5), 2);
        assert_eq!(intervals_per_window(0.5, 0.5), 1);
        assert_eq!(intervals_per_window(1.0, 0.3), 4);
        assert_eq!(intervals_per_window(0.2, 1.0), 1);
        assert_eq!(intervals_per_window(f64::NAN, 1.0), 1);
    }

    /// A 1 s window refreshed every 0.5 s, the estimate at 500 Hz: the first view shows the
    /// first half second, every later one the last whole second; the estimate stopping shows
    /// as a falling rate and a growing age, its newest sample kept.
    #[test]
    fn overlapping_windows_measure_the_last_window() {
        let index = TOPICS
            .iter()
            .position(|t| t.name == STATE_ESTIMATE.name())
            .unwrap();
        let start = 10_000 * MS;
        let first = Observations::new("/r/", Rates::new(500.0, 0.08), 0.08, start);
        let mut w = Windows::new(first, intervals_per_window(1.0, 0.5));
        let mut seq = 0;
        let mut views = Vec::new();
        for k in 1..=4u64 {
            // The estimate publishes during the first 1.5 s only.
            for t in ((k - 1) * 500..k * 500).step_by(2) {
                if t < 1500 {
                    seq += 1;
                    let e = estimate(seq, start + t * MS);
                    for o in w.open_mut() {
                        o.note(index, &e);
                    }
                }
            }
            views.push(Snapshot::build(&w.refresh(start + k * 500 * MS)));
            assert!(w.open().count() <= 2, "at most per_view windows stay open");
        }
        let est = |s: &Snapshot| s.topics[index].clone();
        assert_eq!(views[0].window_s, 0.5);
        assert_eq!(est(&views[0]).measured_hz, 500.0);
        assert_eq!(est(&views[0]).samples, 250);
        for v in &views[1..] {
            assert_eq!(v.window_s, 1.0);
        }
        assert_eq!(est(&views[1]).measured_hz, 500.0);
        // Window [0.5, 1.5] s: all 500 samples; [1.0, 2.0] s: 250.
        assert_eq!(est(&views[2]).measured_hz, 500.0);
        assert_eq!(est(&views[3]).measured_hz, 250.0);
        // The newest sample (t = 1.498 s) stays: age 2.0 − 1.498 = 0.502 s, stale.
        let last = est(&views[3]);
        assert!((last.age_s.unwrap() - 0.502).abs() < 1e-9, "{last:?}");
        assert!(last.stale);
        assert_eq!(views[3].values.q_y, Some(0.01));
    }
}
