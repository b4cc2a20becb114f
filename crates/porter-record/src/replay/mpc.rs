//! The MPC's replay: each recorded reference names every input of its step — the motion
//! command in force (`motion_seq`) and when the MPC received it (`motion_rx_ns`), the estimate
//! it planned from (`estimate_seq`; 0 = none usable), the sample time (`sample_ns`) and the
//! step's duration (`step_time_ns`). The replay hands exactly those over, then
//! `step(sample_ns)` and `on_published(sample_ns + step_time_ns)`: bit-identical, or a bug.

use porter_config::Config;
use porter_mpc::node::ReferenceGenerator;
use porter_topics::{Generator, StateEstimate};

use super::{PUBLISHER_FIELDS, ProcessReport, Replayer, Streams, last_at_or_before};
use crate::RecordError;
use crate::compare::{Comparison, to_value};

pub(super) fn replay(
    replayer: &Replayer,
    cfg: &Config,
    s: &Streams,
) -> Result<ProcessReport, RecordError> {
    let (estimates, motions, refs) = (&s.estimates.typed, &s.motions.typed, &s.references);
    let mut rep = ProcessReport::new(replayer);
    rep.excluded_fields = vec![
        "header.stamp_ns (the publish time)",
        "header.seq (the publisher's counter)",
        "step_time_ns (the step's wall time: an input of the replay, taken from the recording)",
    ];
    rep.nondeterminism = vec![
        "none known: each reference names every input of its step (estimate_seq, motion_seq \
         and motion_rx_ns, sample_ns, step_time_ns), and the solver is deterministic \
         (clarabel, no time limit, no warm start: a slow solve changes only step_time_ns). A \
         difference is a bug, or an input the recorder missed (not_replayed)",
    ];
    rep.recorded = refs.typed.len() as u64;
    let mut exclude: Vec<&str> = PUBLISHER_FIELDS.to_vec();
    exclude.push("step_time_ns");
    let build_err = |e: porter_mpc::MpcError| RecordError::Config {
        path: "the recorded configuration".into(),
        reason: format!("building the MPC: {e}"),
    };
    // The sample with `seq` among those stamped up to `t` (seq restarts with a publisher: the
    // latest such one is it).
    fn find<T>(
        xs: &[T],
        t: u64,
        seq: u64,
        header: impl Fn(&T) -> &porter_topics::Header,
    ) -> Option<usize> {
        let last = last_at_or_before(xs, t, |x| header(x).stamp_ns)?;
        (0..=last)
            .rev()
            .take(4096)
            .find(|&k| header(&xs[k]).seq == seq)
    }
    let mut cmp = Comparison::default();
    let mut generator: Option<ReferenceGenerator> = None;
    // The motion command (seq, arrival) handed to the generator last.
    let mut motion_applied = (0u64, 0u64);
    let (mut missing_estimate, mut missing_motion) = (0u64, 0u64);
    for (i, r) in refs.typed.iter().enumerate() {
        if rep.begin_output(r.header.seq) {
            let kind = r.generator().unwrap_or(Generator::Mpc);
            generator = Some(ReferenceGenerator::new(cfg, kind).map_err(build_err)?);
            motion_applied = (0, 0);
        }
        let g = generator.as_mut().expect("a run has begun");
        let mut complete = true;
        if r.motion_seq != 0 && (r.motion_seq, r.motion_rx_ns) != motion_applied {
            // Among those stamped up to the sample time, not the arrival: the shell reads the
            // clock for the arrival just before it takes the command, which may be stamped a
            // few µs after that (published in between); the sample time is read after.
            match find(motions, r.sample_ns, r.motion_seq, |m| &m.header) {
                Some(k) => g.on_motion(r.motion_rx_ns, &motions[k]),
                None => {
                    missing_motion += 1;
                    complete = false;
                }
            }
            motion_applied = (r.motion_seq, r.motion_rx_ns);
        }
        // The estimate the step planned from, or (estimate_seq 0) one it cannot use: why the
        // live step had none (stale, not valid, not delivered yet) does not change the step.
        match r.estimate_seq {
            0 => g.on_estimate(&StateEstimate::default()),
            seq => match find(estimates, r.sample_ns, seq, |e| &e.header) {
                Some(k) => g.on_estimate(&estimates[k]),
                None => {
                    missing_estimate += 1;
                    complete = false;
                    g.on_estimate(&StateEstimate::default());
                }
            },
        }
        let mut out = g.step(r.sample_ns);
        if let Some(ev) = g.pop_event() {
            porter_mpc::node::log_event(&ev);
        }
        out.step_time_ns = r.step_time_ns;
        g.on_published(r.sample_ns.saturating_add(r.step_time_ns));
        if !complete {
            rep.not_replayed += 1;
            continue;
        }
        let at = (i, r.header.stamp_ns);
        rep.judge(&mut cmp, &to_value(&out), &refs.json(i), &exclude, at);
    }
    if missing_estimate + missing_motion > 0 {
        rep.notes.push(format!(
            "{missing_estimate} steps used an estimate and {missing_motion} a motion command \
             that is not in the recording (stepped without it, not compared; the generator's \
             state may differ after them)"
        ));
    }
    for r in rep.runs.iter().filter(|r| r.started_before_recording) {
        rep.notes.push(format!(
            "a run began before the recording (first recorded reference seq {}): the MPC's \
             state (u[k-1], its roll-model state, its last plan) is unknown",
            r.first_seq
        ));
    }
    rep.fields = cmp.fields().to_vec();
    Ok(rep)
}
