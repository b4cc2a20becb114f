//! The estimator's replay: each recorded estimate's sensor frame (its `sensor_seq` and
//! `sensor_stamp_ns` name it), in order — so frames the live estimator never got (its buffer
//! overflowed) are skipped as they were. A run starts with a fresh estimator at the
//! estimator's first estimate (seq 1): its first frame initialises the filters (the `Start`
//! reset), so from there the replay is a pure function of the frame sequence and must be
//! bit-identical. A run whose first recorded estimate has seq > 1 began before the recording:
//! the filter state is unknown.

use std::collections::HashMap;

use porter_config::Config;
use porter_estimator::Estimator;

use super::{PUBLISHER_FIELDS, ProcessReport, Replayer, Streams};
use crate::RecordError;
use crate::compare::{Comparison, to_value};

pub(super) fn replay(
    replayer: &Replayer,
    cfg: &Config,
    s: &Streams,
) -> Result<ProcessReport, RecordError> {
    let (frames, estimates) = (&s.frames, &s.estimates);
    let mut rep = ProcessReport::new(replayer);
    rep.excluded_fields = vec![
        "header.stamp_ns (the publish time; the library's is the frame's stamp)",
        "header.seq (the publisher's counter)",
    ];
    rep.nondeterminism = vec![
        "none within a run that starts in the recording: the estimator is a function of the \
         sequence of frames it got, its time their stamps (dt = the stamp difference rounded to \
         whole control periods)",
        "a run that started before the recording: the filter state at its first recorded frame \
         is unknown (the filters forget it with their time constants)",
        "a frame the live estimator used but the recorder missed: the replayed run lacks it",
    ];
    rep.recorded = estimates.typed.len() as u64;
    let by_key: HashMap<(u64, u64), usize> = frames
        .typed
        .iter()
        .enumerate()
        .map(|(i, f)| ((f.header.seq, f.header.stamp_ns), i))
        .collect();
    let mut cmp = Comparison::default();
    let mut est: Option<Estimator> = None;
    for (i, e) in estimates.typed.iter().enumerate() {
        if rep.begin_output(e.header.seq) {
            est = Some(Estimator::new(cfg));
        }
        let Some(estimator) = est.as_mut() else {
            continue;
        };
        let Some(&fi) = by_key.get(&(e.sensor_seq, e.sensor_stamp_ns)) else {
            rep.not_replayed += 1;
            continue;
        };
        let out = estimator.update(&frames.typed[fi]);
        // Its transitions, logged as the process logs them.
        while let Some(ev) = estimator.pop_event() {
            porter_estimator::log_event(&ev);
        }
        let at = (i, e.header.stamp_ns);
        rep.judge(
            &mut cmp,
            &to_value(&out),
            &estimates.json(i),
            &PUBLISHER_FIELDS,
            at,
        );
    }
    if rep.not_replayed > 0 {
        rep.notes.push(format!(
            "{} estimates were computed from sensor frames the recorder missed",
            rep.not_replayed
        ));
    }
    for r in rep.runs.iter().filter(|r| r.started_before_recording) {
        rep.notes.push(format!(
            "a run began before the recording (first recorded estimate seq {})",
            r.first_seq
        ));
    }
    rep.fields = cmp.fields().to_vec();
    Ok(rep)
}
