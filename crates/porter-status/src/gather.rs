//! The I/O part: a node named `status`, a subscriber per registry topic, one window of samples
//! taken while sleeping in a WaitSet, then the node list. Everything it sees goes into
//! [`Observations`]; the numbers are made by [`Snapshot::build`](crate::Snapshot::build).
//!
//! The node is created directly, **without** the dead-node cleanup `IpcNode::open` runs, and
//! with iceoryx2's own automatic cleanups (on node creation and destruction, on opening a
//! service) switched off for it: the status tool only reports a dead process, it never removes
//! what the process left behind (the next porter process to start or stop does, and the
//! watchdog may).

use core::time::Duration;

use iceoryx2::prelude::{Node, NodeBuilder, NodeName};
use porter_topics::{
    AnySubscriber, CallbackProgression, Exit, IpcConfig, Payload, Rates, Service, Subscriber,
    Topic, TopicVisitor, TopicsError, list_nodes, monotonic_ns, open_subscriber, process, run_for,
    visit_topics, waitset,
};

use crate::snapshot::Observations;

/// Why the status could not be gathered.
#[derive(Debug, thiserror::Error)]
pub enum StatusError {
    #[error(transparent)]
    Topics(#[from] TopicsError),
    #[error("cannot create the iceoryx2 node \"status\" under {root}: {reason}")]
    Node { root: String, reason: String },
}

/// What to gather with.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Settings {
    /// The configured rates (nominal rates and staleness deadlines).
    pub rates: Rates,
    /// mpc.bounds q_y_max, m.
    pub q_y_max: f64,
    /// How long to sample.
    pub window: Duration,
}

/// A registry topic's subscriber with its payload type erased, feeding [`Observations`].
trait Sampler {
    fn attachable(&self) -> &dyn AnySubscriber;
    fn drain_into(&self, obs: &mut Observations) -> Result<(), TopicsError>;
}

struct Typed<T: Payload> {
    index: usize,
    sub: Subscriber<T>,
}

impl<T: Payload> Sampler for Typed<T> {
    fn attachable(&self) -> &dyn AnySubscriber {
        &self.sub
    }

    fn drain_into(&self, obs: &mut Observations) -> Result<(), TopicsError> {
        self.sub.drain(|p| obs.note(self.index, p)).map(|_| ())
    }
}

struct Open<'a> {
    node: &'a Node<Service>,
    out: Result<Vec<Box<dyn Sampler>>, TopicsError>,
}

impl TopicVisitor for Open<'_> {
    fn visit<T: Payload>(&mut self, topic: Topic<T>) {
        if let Ok(list) = &mut self.out {
            match open_subscriber(self.node, topic) {
                Ok(sub) => list.push(Box::new(Typed {
                    index: list.len(),
                    sub,
                })),
                Err(e) => self.out = Err(e),
            }
        }
    }
}

/// Samples every registry topic under `config`'s root for `settings.window`, then lists the
/// nodes. SIGTERM / SIGINT end the window early (what was seen is still returned).
pub fn gather(config: &IpcConfig, settings: &Settings) -> Result<Observations, StatusError> {
    let mut iox = config.iceoryx2()?;
    // Read-only: iceoryx2 0.10 would otherwise remove dead nodes when this node is created or
    // dropped and when a service is opened, and the dead process would vanish from the list.
    iox.global.node.cleanup_dead_nodes_on_creation = false;
    iox.global.node.cleanup_dead_nodes_on_destruction = false;
    iox.global.service.cleanup_dead_nodes_on_open = false;
    let node_error = |reason: String| StatusError::Node {
        root: config.root().to_owned(),
        reason,
    };
    let name = NodeName::new(process::STATUS).map_err(|e| node_error(format!("{e:?}")))?;
    let node = NodeBuilder::new()
        .name(&name)
        .config(&iox)
        .create::<Service>()
        .map_err(|e| node_error(e.to_string()))?;
    let mut open = Open {
        node: &node,
        out: Ok(Vec::new()),
    };
    visit_topics(&mut open);
    let samplers = open.out?;

    let ws = waitset()?;
    let guards = samplers
        .iter()
        .map(|s| {
            ws.attach_notification(s.attachable())
                .map_err(|source| TopicsError::Attach {
                    what: s.attachable().spec().name,
                    source,
                })
        })
        .collect::<Result<Vec<_>, _>>()?;

    let mut obs = Observations::new(
        config.root(),
        settings.rates,
        settings.q_y_max,
        monotonic_ns(),
    );
    obs.own_node_id = Some(node.id().to_string());
    let mut failure = None;
    let exit = run_for(&ws, settings.window, |id| {
        for (guard, sampler) in guards.iter().zip(&samplers) {
            if id.has_event_from(guard)
                && let Err(e) = sampler.drain_into(&mut obs)
            {
                failure = Some(e);
                return CallbackProgression::Stop;
            }
        }
        CallbackProgression::Continue
    })?;
    if let Some(e) = failure {
        return Err(e.into());
    }
    // Whatever arrived with the last wake-up.
    for s in &samplers {
        s.drain_into(&mut obs)?;
    }
    obs.now_ns = monotonic_ns();
    for (log, s) in obs.topics.iter_mut().zip(&samplers) {
        log.publishers = s.attachable().publisher_count();
    }
    if let Some(Exit::Terminated { signal }) = exit {
        tracing::warn!(signal, "interrupted: showing the shortened window");
    }
    obs.nodes = list_nodes(config)?; // list_nodes only reads
    drop(guards);
    drop(samplers);
    drop(node);
    Ok(obs)
}
