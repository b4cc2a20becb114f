//! `porter-status reset`: the explicit reset out of EMERGENCY (DESIGN section 5). Sends one
//! `SafetyResetRequest` and waits for the watchdog's answer on its safety state: the reset count
//! grows (accepted) or the reason text says why not.

use std::time::{Duration, Instant};

use porter_topics::{
    IpcConfig, IpcNode, SAFETY_RESET_REQUEST, SAFETY_STATE, SafetyLevel, SafetyResetRequest,
    SafetyState, TopicsError, monotonic_ns, process,
};

/// What became of the request.
#[derive(Debug, Clone, PartialEq)]
pub enum ResetReport {
    /// The watchdog left EMERGENCY; its state after the reset.
    Accepted(SafetyState),
    /// Not in EMERGENCY: nothing was sent.
    NotNeeded(SafetyState),
    /// Still EMERGENCY after the wait; the state says why (its reason text).
    Refused(SafetyState),
}

/// Why a reset could not be sent or answered.
#[derive(Debug, thiserror::Error)]
pub enum ResetError {
    #[error(transparent)]
    Topics(#[from] TopicsError),
    #[error("no safety state under {root} within {waited_ms} ms: is porter-watchdog running?")]
    NoWatchdog { root: String, waited_ms: u128 },
}

fn wait_state(
    sub: &porter_topics::Subscriber<SafetyState>,
    until: Instant,
    mut done: impl FnMut(&SafetyState) -> bool,
) -> Result<Option<SafetyState>, TopicsError> {
    let mut last = None;
    loop {
        sub.drain(|s| last = Some(*s))?;
        if let Some(s) = &last
            && done(s)
        {
            return Ok(last);
        }
        // Ctrl-C (porter_proc installed the handler): stop waiting.
        if Instant::now() >= until || porter_topics::termination_requested().is_some() {
            return Ok(last);
        }
        std::thread::sleep(Duration::from_millis(5));
    }
}

/// Sends the reset and waits up to `timeout` for the answer.
pub fn reset(ipc: &IpcConfig, timeout: Duration) -> Result<ResetReport, ResetError> {
    let node = IpcNode::open(process::STATUS, ipc)?;
    let state = node.subscriber(SAFETY_STATE)?;
    let request = node.publisher(SAFETY_RESET_REQUEST)?;
    let start = Instant::now();
    let before =
        wait_state(&state, start + timeout, |_| true)?.ok_or_else(|| ResetError::NoWatchdog {
            root: ipc.root().to_owned(),
            waited_ms: timeout.as_millis(),
        })?;
    if before.level() != SafetyLevel::Emergency {
        return Ok(ResetReport::NotNeeded(before));
    }
    // The watchdog's subscriber must be connected before the send (no history on requests).
    request.update_connections()?;
    let mut req = SafetyResetRequest {
        request_id: (u64::from(std::process::id()) << 32) | (monotonic_ns() & 0xffff_ffff),
        ..Default::default()
    };
    req.header.set_valid(true);
    request.publish(req)?;
    let sent = Instant::now();
    let answered = wait_state(&state, sent + timeout, |s| {
        s.reset_count != before.reset_count || s.reason_text().starts_with("reset refused")
    })?
    .unwrap_or(before);
    Ok(if answered.reset_count != before.reset_count {
        ResetReport::Accepted(answered)
    } else {
        ResetReport::Refused(answered)
    })
}
