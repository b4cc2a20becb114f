//! Control's replay: each recorded command names every input of its step (`ActuatorCommand`):
//! the estimate it answers (`sensor_seq`, `sensor_stamp_ns`), the last MPC reference, motion
//! command and safety state control had applied (`reference_seq`, `motion_seq`,
//! `safety_seq`), the reference it held pending (`pending_reference_seq`: received, its plan
//! not started, previewed), that safety state's arrival (`safety_rx_ns`) and the step's time
//! (`step_ns`). The replay applies each input topic's recorded samples in order up to the one
//! named, then `Controller::step(step_ns, estimate)`: bit-identical, or a bug, or an input the
//! recorder missed. The shutdown command (`step_ns` 0: no step) is `final_command`.

use std::collections::HashMap;

use porter_config::Config;
use porter_control::Controller;
use porter_topics::Header;

use super::{PUBLISHER_FIELDS, ProcessReport, Replayer, Streams};
use crate::RecordError;
use crate::compare::{Comparison, to_value};

/// One input topic's recorded samples, applied in order up to the one a command names.
#[derive(Debug, Default)]
struct Feed {
    /// The next sample not applied yet.
    next: usize,
    /// `header.seq` of the last one applied (0: none).
    applied: u64,
    /// Commands whose named sample is not in the recording.
    missing: u64,
}

impl Feed {
    /// Applies the samples from `next` up to the one with `seq` among those stamped at or
    /// before `t` (`apply` is told which is the named one). `false` when it is not in the
    /// recording: nothing is applied.
    fn up_to<T>(
        &mut self,
        xs: &[T],
        seq: u64,
        t: u64,
        header: impl Fn(&T) -> &Header,
        mut apply: impl FnMut(&T, bool),
    ) -> bool {
        if seq == 0 || seq == self.applied {
            return true;
        }
        // The first with that seq from `next` on (seq restarts with a publisher).
        let found = xs[self.next..]
            .iter()
            .take_while(|x| header(x).stamp_ns <= t)
            .position(|x| header(x).seq == seq);
        let Some(k) = found else {
            self.missing += 1;
            return false;
        };
        let named = self.next + k;
        for (j, x) in xs.iter().enumerate().take(named + 1).skip(self.next) {
            apply(x, j == named);
        }
        self.next = named + 1;
        self.applied = seq;
        true
    }
}

pub(super) fn replay(
    replayer: &Replayer,
    cfg: &Config,
    s: &Streams,
) -> Result<ProcessReport, RecordError> {
    let mut rep = ProcessReport::new(replayer);
    rep.excluded_fields = vec![
        "header.stamp_ns (the publish time)",
        "header.seq (the publisher's counter)",
    ];
    rep.nondeterminism = vec![
        "none known within a run: each command names every input of its step (the estimate, \
         the last reference, motion command and safety state applied, the reference pending, \
         the safety state's arrival, the step's time). A difference is a bug, or an input the recorder missed \
         (not_replayed)",
        "estimates before the first command are not replayed: control publishes nothing until \
         its first enabled command (Controller::step, which the replay steps too), and a \
         disabled step leaves no state behind",
        "a run that began within the recording gets every reference, motion command and \
         safety state recorded before the first ones it names; the live control got only \
         those after it subscribed (and the last before, as history). Its state depends on \
         the last two references, the last valid motion command and the last safety state; \
         only a change of the watchdog's reset count before control started could show",
    ];
    let commands = &s.commands;
    rep.recorded = commands.typed.len() as u64;
    let by_key: HashMap<(u64, u64), usize> = s
        .estimates
        .typed
        .iter()
        .enumerate()
        .map(|(i, e)| ((e.sensor_seq, e.sensor_stamp_ns), i))
        .collect();
    let mut cmp = Comparison::default();
    let mut controller: Option<Controller> = None;
    let (mut references, mut motions, mut safety) =
        (Feed::default(), Feed::default(), Feed::default());
    let mut missing_estimate = 0u64;
    for (i, c) in commands.typed.iter().enumerate() {
        if rep.begin_output(c.header.seq) {
            controller = Some(Controller::new(cfg));
            (references.applied, motions.applied, safety.applied) = (0, 0, 0);
        }
        let ctl = controller.as_mut().expect("a run has begun");
        // The shutdown command steps nothing: its inputs are those of the last step.
        let shutdown = c.step_ns == 0;
        let t = if shutdown {
            c.header.stamp_ns
        } else {
            c.step_ns
        };
        // A pending reference is the one received after the applied one: feeding up to it
        // leaves it pending in the replay too (on_reference by its stamp, before its start).
        let reference_seq = if c.pending_reference_seq != 0 {
            c.pending_reference_seq
        } else {
            c.reference_seq
        };
        let mut complete = references.up_to(
            &s.references.typed,
            reference_seq,
            t,
            |r| &r.header,
            |r, _| ctl.on_reference(r.header.stamp_ns, r),
        );
        complete &= motions.up_to(
            &s.motions.typed,
            c.motion_seq,
            t,
            |m| &m.header,
            |m, _| ctl.on_motion(m.header.stamp_ns, m),
        );
        // Control stamps a safety state with its arrival: recorded for the named one; an
        // earlier one's is overwritten by it.
        complete &= safety.up_to(
            &s.safety.typed,
            c.safety_seq,
            t,
            |x| &x.header,
            |x, named| {
                let rx = if named {
                    c.safety_rx_ns
                } else {
                    x.header.stamp_ns
                };
                ctl.on_safety(rx, x);
            },
        );
        let out = if shutdown {
            Some(ctl.final_command())
        } else {
            match by_key.get(&(c.sensor_seq, c.sensor_stamp_ns)) {
                Some(&k) => ctl.step(c.step_ns, &s.estimates.typed[k]),
                None => {
                    missing_estimate += 1;
                    rep.not_replayed += 1;
                    continue;
                }
            }
        };
        // Its transitions, logged as the process logs them.
        while let Some(ev) = ctl.pop_event() {
            porter_control::log_event(&ev);
        }
        if !complete {
            rep.not_replayed += 1;
            continue;
        }
        let at = (i, c.header.stamp_ns);
        rep.judge(
            &mut cmp,
            &to_value(&out),
            &commands.json(i),
            &PUBLISHER_FIELDS,
            at,
        );
    }
    if missing_estimate + references.missing + motions.missing + safety.missing > 0 {
        rep.notes.push(format!(
            "commands whose input is not in the recording (stepped without it where the \
             estimate was there, not compared; the controller's state may differ after them): \
             {missing_estimate} estimates, {} references, {} motion commands, {} safety states",
            references.missing, motions.missing, safety.missing
        ));
    }
    for r in rep.runs.iter().filter(|r| r.started_before_recording) {
        rep.notes.push(format!(
            "a run began before the recording (first recorded command seq {}): its integrators \
             and roll reference model are unknown",
            r.first_seq
        ));
    }
    rep.fields = cmp.fields().to_vec();
    Ok(rep)
}
