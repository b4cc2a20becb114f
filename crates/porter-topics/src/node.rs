//! A process's iceoryx2 node, and the node monitoring every process runs at start.
//!
//! iceoryx2 0.10 monitors nodes with a file lock per node under `<root>nodes/`: a process that
//! dies (even by SIGKILL) releases its lock, and [`Node::list`] then reports the node as
//! `NodeState::Dead`. Its ports stay registered in the services (a dead publisher still holds
//! the one publisher slot) until someone calls `DeadNodeView::{try,blocking}_remove_stale_resources`,
//! which also sends the topic's `PUBLISHER_DEAD` event. [`IpcNode::open`] does that for every
//! dead node before it creates its own, so a restarted process rejoins its services.

use core::time::Duration;

use iceoryx2::config::Config;
use iceoryx2::node::{NodeCleanupFailure, NodeView};
use iceoryx2::prelude::{CallbackProgression, Node, NodeBuilder, NodeName, NodeState};

use crate::ports::{AnySubscriber, Publisher, Service, Subscriber};
use crate::registry::Topic;
use crate::{IpcConfig, Payload, TopicsError};

/// How long [`cleanup_dead_nodes`] waits for another process already cleaning the same node.
const CLEANUP_WAIT: Duration = Duration::from_millis(500);

/// Liveness of a node as iceoryx2's monitoring sees it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NodeLiveness {
    /// Its process holds the monitor lock.
    Alive,
    /// Its process is gone and left resources behind.
    Dead,
    /// This process may not read its monitor (another user).
    Inaccessible,
    /// Its resources are inconsistent (a crash during creation, or tampering).
    Undefined,
}

/// One iceoryx2 node under a root.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct NodeInfo {
    /// iceoryx2's unique node id (hex).
    pub id: String,
    /// Node name (porter: the process name), when readable.
    pub name: Option<String>,
    /// Process id, when readable.
    pub pid: Option<i32>,
    /// Executable file name, when readable.
    pub executable: Option<String>,
    /// Liveness.
    pub liveness: NodeLiveness,
}

impl NodeInfo {
    fn from_state(state: &NodeState<Service>) -> Self {
        let (liveness, details) = match state {
            NodeState::Alive(view) => (NodeLiveness::Alive, view.details().clone()),
            NodeState::Dead(view) => (NodeLiveness::Dead, view.details().clone()),
            NodeState::Inaccessible(_) => (NodeLiveness::Inaccessible, None),
            NodeState::Undefined(_) => (NodeLiveness::Undefined, None),
        };
        Self {
            id: state.node_id().to_string(),
            name: details.as_ref().map(|d| d.name().as_str().to_owned()),
            pid: details.as_ref().map(|d| d.process_id().value()),
            executable: details.as_ref().map(|d| d.executable().to_string()),
            liveness,
        }
    }
}

/// What a dead-node cleanup did.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct CleanupReport {
    /// Dead nodes whose resources were removed (by this call or, concurrently, by another).
    pub removed: Vec<NodeInfo>,
    /// Dead nodes that could not be removed, with iceoryx2's reason.
    pub failed: Vec<(NodeInfo, String)>,
}

/// Every node under `config`'s root.
pub fn list_nodes(config: &IpcConfig) -> Result<Vec<NodeInfo>, TopicsError> {
    list_nodes_with(config, &config.iceoryx2()?)
}

fn list_nodes_with(config: &IpcConfig, iox: &Config) -> Result<Vec<NodeInfo>, TopicsError> {
    let mut nodes = Vec::new();
    Node::<Service>::list(iox, |state| {
        nodes.push(NodeInfo::from_state(&state));
        CallbackProgression::Continue
    })
    .map_err(|source| TopicsError::ListNodes {
        root: config.root().to_owned(),
        source,
    })?;
    Ok(nodes)
}

/// Removes the stale resources of every dead node under `config`'s root and reports which.
pub fn cleanup_dead_nodes(config: &IpcConfig) -> Result<CleanupReport, TopicsError> {
    cleanup_dead_nodes_with(config, &config.iceoryx2()?)
}

fn cleanup_dead_nodes_with(config: &IpcConfig, iox: &Config) -> Result<CleanupReport, TopicsError> {
    let mut dead = Vec::new();
    Node::<Service>::list(iox, |state| {
        if let NodeState::Dead(view) = state {
            dead.push((NodeInfo::from_state(&NodeState::Dead(view.clone())), view));
        }
        CallbackProgression::Continue
    })
    .map_err(|source| TopicsError::ListNodes {
        root: config.root().to_owned(),
        source,
    })?;
    let mut report = CleanupReport::default();
    for (info, view) in dead {
        match view.blocking_remove_stale_resources(CLEANUP_WAIT) {
            Ok(()) | Err(NodeCleanupFailure::ResourcesAlreadyCleanedUp) => {
                tracing::warn!(
                    node = info.name.as_deref().unwrap_or("?"),
                    pid = info.pid,
                    id = %info.id,
                    root = config.root(),
                    "removed the stale iceoryx2 resources of a dead node"
                );
                report.removed.push(info);
            }
            Err(e) => {
                tracing::error!(
                    node = info.name.as_deref().unwrap_or("?"),
                    pid = info.pid,
                    error = %e,
                    "cannot remove the stale iceoryx2 resources of a dead node"
                );
                report.failed.push((info, e.to_string()));
            }
        }
    }
    Ok(report)
}

/// A porter process's iceoryx2 node: named after the process, under the shared root, with the
/// dead nodes cleaned before it was created.
#[derive(Debug)]
pub struct IpcNode {
    node: Node<Service>,
    name: String,
    config: IpcConfig,
    startup_cleanup: CleanupReport,
}

impl IpcNode {
    /// Cleans up dead nodes, then creates the node `process` (a [`process`](crate::process)
    /// name). The SIGTERM / SIGINT handler comes with [`waitset`](crate::waitset) /
    /// [`run`](crate::run); until then the signals keep their default action (a one-shot CLI
    /// stays interruptible, a process killed during start-up is cleaned up at the next start).
    pub fn open(process: &str, config: &IpcConfig) -> Result<Self, TopicsError> {
        let iox = config.iceoryx2()?;
        let startup_cleanup = cleanup_dead_nodes_with(config, &iox)?;
        let node_name = NodeName::new(process).map_err(|_| TopicsError::NodeName {
            node: process.to_owned(),
        })?;
        let node = NodeBuilder::new()
            .name(&node_name)
            .config(&iox)
            .create::<Service>()
            .map_err(|source| TopicsError::CreateNode {
                node: process.to_owned(),
                root: config.root().to_owned(),
                source,
            })?;
        Ok(Self {
            node,
            name: process.to_owned(),
            config: config.clone(),
            startup_cleanup,
        })
    }

    /// The publisher of `topic`; refused unless this node is the topic's registered publisher.
    pub fn publisher<T: Payload>(&self, topic: Topic<T>) -> Result<Publisher<T>, TopicsError> {
        let spec = topic.spec();
        if spec.publisher != self.name {
            return Err(TopicsError::NotThePublisher {
                service: spec.name,
                publisher: spec.publisher,
                process: self.name.clone(),
            });
        }
        crate::open_publisher(&self.node, topic)
    }

    /// A subscriber of `topic`; refused when this node is a process of the table
    /// ([`crate::PROCESSES`]) that does not list the topic in its `reads`. A node outside the
    /// table (a test's probe, a diagnostic peer) may read any topic.
    pub fn subscriber<T: Payload>(&self, topic: Topic<T>) -> Result<Subscriber<T>, TopicsError> {
        self.may_read(topic.spec())?;
        crate::open_subscriber(&self.node, topic)
    }

    /// A subscriber of every registry topic (status CLI, recorder, the scenario players);
    /// refused, naming the first topic, for a table process that does not read them all.
    pub fn all_subscribers(&self) -> Result<Vec<Box<dyn AnySubscriber>>, TopicsError> {
        for t in crate::TOPICS {
            self.may_read(t)?;
        }
        crate::open_all_subscribers(&self.node)
    }

    fn may_read(&self, topic: &crate::TopicSpec) -> Result<(), TopicsError> {
        match crate::find_process(&self.name) {
            Some(p) if !p.reads.includes(topic) => Err(TopicsError::NotAReader {
                service: topic.name,
                process: self.name.clone(),
            }),
            _ => Ok(()),
        }
    }

    /// Every node under this root.
    pub fn list_nodes(&self) -> Result<Vec<NodeInfo>, TopicsError> {
        list_nodes_with(&self.config, self.node.config())
    }

    /// Cleans up dead nodes now (the watchdog calls it when a topic goes stale).
    pub fn cleanup_dead_nodes(&self) -> Result<CleanupReport, TopicsError> {
        cleanup_dead_nodes_with(&self.config, self.node.config())
    }

    /// What the cleanup before this node's creation removed.
    pub fn startup_cleanup(&self) -> &CleanupReport {
        &self.startup_cleanup
    }

    /// The node name (= process name).
    pub fn name(&self) -> &str {
        &self.name
    }

    /// The root / prefix config.
    pub fn config(&self) -> &IpcConfig {
        &self.config
    }

    /// The iceoryx2 node, for anything this crate does not wrap.
    pub fn node(&self) -> &Node<Service> {
        &self.node
    }
}

/// iceoryx2 0.10's per-domain node counter (`<prefix>node.<version>.global_mgmt`): persistent by
/// design (created without ownership, never removed while the domain may be in use), so it is
/// not a leftover of a process.
const GLOBAL_MGMT_SUFFIX: &str = ".global_mgmt";

/// iceoryx2 resources left under the root after everything stopped: nodes (dead or alive),
/// files under the root directory, and `/dev/shm` segments with the root's prefix. A clean
/// shutdown leaves none.
pub fn leftover_resources(ipc: &IpcConfig) -> Result<Vec<String>, TopicsError> {
    let mut left: Vec<String> = list_nodes(ipc)?
        .into_iter()
        .map(|n| {
            format!(
                "node {} (pid {:?}, {:?})",
                n.name.as_deref().unwrap_or("?"),
                n.pid,
                n.liveness
            )
        })
        .collect();
    fn walk(dir: &std::path::Path, out: &mut Vec<String>) {
        let Ok(rd) = std::fs::read_dir(dir) else {
            return;
        };
        for e in rd.flatten() {
            let p = e.path();
            if p.is_dir() {
                walk(&p, out);
            } else {
                out.push(format!("file {}", p.display()));
            }
        }
    }
    walk(std::path::Path::new(ipc.root()), &mut left);
    if let Ok(rd) = std::fs::read_dir("/dev/shm") {
        for e in rd.flatten() {
            let n = e.file_name().to_string_lossy().into_owned();
            if !n.ends_with(GLOBAL_MGMT_SUFFIX) && n.starts_with(ipc.prefix()) {
                left.push(format!("shm /dev/shm/{n}"));
            }
        }
    }
    Ok(left)
}
