//! The I/O part: a node named `status` with a subscriber per registry topic ([`Probe`]), the
//! samples of a window (taken while sleeping in a WaitSet for the one-shot [`gather`], or drained
//! at the caller's pace for `--watch`), then the node list. Everything it sees goes into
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
    /// Every pending sample, noted into each of `obs` (the overlapping windows of `--watch`).
    fn drain_into(&self, obs: &mut [Observations]) -> Result<(), TopicsError>;
}

struct Typed<T: Payload> {
    index: usize,
    sub: Subscriber<T>,
}

impl<T: Payload> Sampler for Typed<T> {
    fn attachable(&self) -> &dyn AnySubscriber {
        &self.sub
    }

    fn drain_into(&self, obs: &mut [Observations]) -> Result<(), TopicsError> {
        self.sub
            .drain(|p| {
                for o in obs.iter_mut() {
                    o.note(self.index, p);
                }
            })
            .map(|_| ())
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

/// The status tool's read-only node under a root with one subscriber per registry topic, kept
/// open for as long as it lives (`--watch` keeps one across refreshes).
pub struct Probe {
    // Dropped in this order: the ports before their node.
    samplers: Vec<Box<dyn Sampler>>,
    node: Node<Service>,
    config: IpcConfig,
}

impl core::fmt::Debug for Probe {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("Probe")
            .field("root", &self.config.root())
            .field("node", &self.node.id())
            .field("subscribers", &self.samplers.len())
            .finish()
    }
}

impl Probe {
    /// Creates the node `status` under `config`'s root (iceoryx2's automatic cleanups off, see
    /// the module docs) and a subscriber per registry topic.
    pub fn open(config: &IpcConfig) -> Result<Self, StatusError> {
        let mut iox = config.iceoryx2()?;
        // Read-only: iceoryx2 0.10 would otherwise remove dead nodes when this node is created
        // or dropped and when a service is opened, and the dead process would vanish from the
        // list.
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
        Ok(Self {
            samplers,
            node,
            config: config.clone(),
        })
    }

    /// Empty observations starting at `window_start_ns`, naming this probe's node as the tool's
    /// own.
    pub fn observations(&self, settings: &Settings, window_start_ns: u64) -> Observations {
        let mut obs = Observations::new(
            self.config.root(),
            settings.rates,
            settings.q_y_max,
            window_start_ns,
        );
        obs.own_node_id = Some(self.node.id().to_string());
        obs
    }

    /// Sleeps in a WaitSet on every topic's notifications for up to `timeout`, noting each
    /// sample into every one of `obs`. SIGTERM / SIGINT end the wait early (`Some(Terminated)`).
    pub fn wait(
        &self,
        obs: &mut [Observations],
        timeout: Duration,
    ) -> Result<Option<Exit>, StatusError> {
        let ws = waitset()?;
        let guards = self
            .samplers
            .iter()
            .map(|s| {
                ws.attach_notification(s.attachable())
                    .map_err(|source| TopicsError::Attach {
                        what: s.attachable().spec().name,
                        source,
                    })
            })
            .collect::<Result<Vec<_>, _>>()?;
        let mut failure = None;
        let exit = run_for(&ws, timeout, |id| {
            for (guard, sampler) in guards.iter().zip(&self.samplers) {
                if id.has_event_from(guard)
                    && let Err(e) = sampler.drain_into(obs)
                {
                    failure = Some(e);
                    return CallbackProgression::Stop;
                }
            }
            CallbackProgression::Continue
        })?;
        match failure {
            Some(e) => Err(e.into()),
            None => Ok(exit),
        }
    }

    /// Notes every pending sample of every topic into each of `obs`, without waiting.
    pub fn drain(&self, obs: &mut [Observations]) -> Result<(), StatusError> {
        for s in &self.samplers {
            s.drain_into(obs)?;
        }
        Ok(())
    }

    /// Closes a window: the publishers connected to each topic now, and the node list (which
    /// only reads). The caller sets `obs.now_ns`.
    pub fn conclude(&self, obs: &mut Observations) -> Result<(), StatusError> {
        for (log, s) in obs.topics.iter_mut().zip(&self.samplers) {
            log.publishers = s.attachable().publisher_count();
        }
        obs.nodes = list_nodes(&self.config)?;
        Ok(())
    }
}

/// Samples every registry topic under `config`'s root for `settings.window`, then lists the
/// nodes. SIGTERM / SIGINT end the window early (what was seen is still returned).
pub fn gather(config: &IpcConfig, settings: &Settings) -> Result<Observations, StatusError> {
    let probe = Probe::open(config)?;
    let mut obs = probe.observations(settings, monotonic_ns());
    let exit = probe.wait(core::slice::from_mut(&mut obs), settings.window)?;
    // Whatever arrived with the last wake-up.
    probe.drain(core::slice::from_mut(&mut obs))?;
    obs.now_ns = monotonic_ns();
    probe.conclude(&mut obs)?;
    if let Some(Exit::Terminated { signal }) = exit {
        tracing::warn!(signal, "interrupted: showing the shortened window");
    }
    Ok(obs)
}
