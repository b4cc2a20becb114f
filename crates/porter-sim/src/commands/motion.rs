//! `porter-sim motion`: the motion source of the simulated deployment (holds the robot still,
//! or a constant v_ref / ω_refc).

/// `porter-sim motion`: a constant, valid MotionCommand at the topic's nominal rate.
use std::time::Duration;

pub fn run_motion(
    ipc: &porter_topics::IpcConfig,
    v_ref: f64,
    omega_refc: f64,
) -> anyhow::Result<()> {
    use porter_topics::{CallbackProgression, MOTION_COMMAND, MotionCommand, Rate, TopicsError};
    let node = porter_topics::IpcNode::open(porter_topics::process::MOTION, ipc)?;
    let out = node.publisher(MOTION_COMMAND)?;
    let Rate::Fixed(hz) = MOTION_COMMAND.spec().rate else {
        anyhow::bail!(
            "{} has no fixed rate in the registry",
            porter_topics::MOTION_COMMAND.name()
        );
    };
    let ws = porter_topics::waitset()?;
    let tick = ws
        .attach_interval(Duration::from_secs_f64(1.0 / hz))
        .map_err(|source| TopicsError::Attach {
            what: "the motion interval",
            source,
        })?;
    tracing::info!(v_ref, omega_refc, rate_hz = hz, root = %ipc.root(), topic = porter_topics::MOTION_COMMAND.name(), "publishing");
    let mut m = MotionCommand {
        v_ref,
        omega_refc,
        ..Default::default()
    };
    m.header.set_valid(true);
    let mut trouble = porter_proc::Throttle::default();
    porter_topics::run(&ws, |id| {
        if id.has_event_from(&tick)
            && let Err(e) = out.publish(m)
            && let Some(held) = trouble.hit_now()
        {
            tracing::error!(held_back = held, error = %e, topic = porter_topics::MOTION_COMMAND.name(), "publishing");
        }
        CallbackProgression::Continue
    })?;
    drop(tick);
    tracing::info!("motion source stopped");
    Ok(())
}
