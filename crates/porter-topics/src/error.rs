//! Errors of the IPC layer. Each names the service (or node / root path) it is about and keeps
//! the iceoryx2 error as its source. Creating one never allocates on the hot path (service
//! names are `&'static str`).

use iceoryx2::node::{NodeCreationFailure, NodeListFailure};
use iceoryx2::port::listener::ListenerCreateError;
use iceoryx2::port::notifier::{NotifierCreateError, NotifierNotifyError};
use iceoryx2::port::publisher::PublisherCreateError;
use iceoryx2::port::subscriber::SubscriberCreateError;
use iceoryx2::port::update_connections::ConnectionFailure;
use iceoryx2::port::{LoanError, ReceiveError, SendError};
use iceoryx2::service::builder::event::EventOpenOrCreateError;
use iceoryx2::service::builder::publish_subscribe::PublishSubscribeOpenOrCreateError;
use iceoryx2::waitset::{WaitSetAttachmentError, WaitSetCreateError, WaitSetRunError};

/// Everything that can go wrong in porter-topics.
#[derive(Debug, thiserror::Error)]
pub enum TopicsError {
    /// The iceoryx2 root path / prefix is unusable.
    #[error("iceoryx2 root path {root:?}: {reason}")]
    Root {
        /// The root path as given.
        root: String,
        /// Why it was refused.
        reason: String,
    },
    /// A service name that iceoryx2 does not accept.
    #[error("service {service:?}: invalid service name")]
    ServiceName {
        /// The name.
        service: &'static str,
    },
    /// A node name that iceoryx2 does not accept.
    #[error("node {node:?}: invalid node name")]
    NodeName {
        /// The name.
        node: String,
    },
    /// The publish-subscribe service could not be opened or created.
    #[error(
        "service {service:?}: cannot open the publish-subscribe service ({source}); a type name, size or QoS mismatch means two builds disagree on the contract"
    )]
    OpenPubSub {
        /// Service name.
        service: &'static str,
        /// iceoryx2's reason.
        #[source]
        source: PublishSubscribeOpenOrCreateError,
    },
    /// The paired event service could not be opened or created.
    #[error("service {service:?}: cannot open the event service ({source})")]
    OpenEvent {
        /// Service name.
        service: &'static str,
        /// iceoryx2's reason.
        #[source]
        source: EventOpenOrCreateError,
    },
    /// The publisher port could not be created.
    #[error(
        "service {service:?}: cannot create the publisher ({source}); is another {publisher:?} process running?"
    )]
    CreatePublisher {
        /// Service name.
        service: &'static str,
        /// The registered publishing process.
        publisher: &'static str,
        /// iceoryx2's reason.
        #[source]
        source: PublisherCreateError,
    },
    /// The subscriber port could not be created.
    #[error("service {service:?}: cannot create a subscriber ({source})")]
    CreateSubscriber {
        /// Service name.
        service: &'static str,
        /// iceoryx2's reason.
        #[source]
        source: SubscriberCreateError,
    },
    /// The notifier port could not be created.
    #[error("service {service:?}: cannot create the notifier ({source})")]
    CreateNotifier {
        /// Service name.
        service: &'static str,
        /// iceoryx2's reason.
        #[source]
        source: NotifierCreateError,
    },
    /// The listener port could not be created.
    #[error("service {service:?}: cannot create a listener ({source})")]
    CreateListener {
        /// Service name.
        service: &'static str,
        /// iceoryx2's reason.
        #[source]
        source: ListenerCreateError,
    },
    /// This process is not the topic's registered publisher.
    #[error(
        "service {service:?}: process {process:?} may not publish it; the registry names {publisher:?} as its one publisher"
    )]
    NotThePublisher {
        /// Service name.
        service: &'static str,
        /// The registered publishing process.
        publisher: &'static str,
        /// The node that tried.
        process: String,
    },
    /// The process table does not list the topic among those this process reads.
    #[error(
        "service {service:?}: process {process:?} does not read it in the process table (porter_topics::PROCESSES); add it to that process's `reads` if it should"
    )]
    NotAReader {
        /// Service name.
        service: &'static str,
        /// The node that tried.
        process: String,
    },
    /// No sample memory could be loaned.
    #[error("service {service:?}: cannot loan a sample ({source})")]
    Loan {
        /// Service name.
        service: &'static str,
        /// iceoryx2's reason.
        #[source]
        source: LoanError,
    },
    /// The sample could not be delivered.
    #[error("service {service:?}: cannot send ({source})")]
    Send {
        /// Service name.
        service: &'static str,
        /// iceoryx2's reason.
        #[source]
        source: SendError,
    },
    /// The data notification could not be sent (the sample itself was delivered).
    #[error("service {service:?}: sample sent, but the event notification failed ({source})")]
    Notify {
        /// Service name.
        service: &'static str,
        /// iceoryx2's reason.
        #[source]
        source: NotifierNotifyError,
    },
    /// A sample could not be received.
    #[error("service {service:?}: cannot receive ({source})")]
    Receive {
        /// Service name.
        service: &'static str,
        /// iceoryx2's reason.
        #[source]
        source: ReceiveError,
    },
    /// Pending event notifications could not be read.
    #[error("service {service:?}: cannot read event notifications ({source})")]
    ListenerWait {
        /// Service name.
        service: &'static str,
        /// iceoryx2's reason.
        #[source]
        source: iceoryx2::port::listener::ListenerWaitError,
    },
    /// Connections to new subscribers could not be set up.
    #[error("service {service:?}: cannot update connections ({source})")]
    UpdateConnections {
        /// Service name.
        service: &'static str,
        /// iceoryx2's reason.
        #[source]
        source: ConnectionFailure,
    },
    /// The iceoryx2 node could not be created.
    #[error("node {node:?}: cannot create the iceoryx2 node under root {root:?} ({source})")]
    CreateNode {
        /// Node name.
        node: String,
        /// Root path.
        root: String,
        /// iceoryx2's reason.
        #[source]
        source: NodeCreationFailure,
    },
    /// The nodes under a root could not be listed.
    #[error("cannot list the iceoryx2 nodes under root {root:?} ({source})")]
    ListNodes {
        /// Root path.
        root: String,
        /// iceoryx2's reason.
        #[source]
        source: NodeListFailure,
    },
    /// The WaitSet could not be created.
    #[error("cannot create the WaitSet ({0})")]
    CreateWaitSet(#[source] WaitSetCreateError),
    /// Something could not be attached to the WaitSet.
    #[error("cannot attach {what} to the WaitSet ({source})")]
    Attach {
        /// What was attached (service name, "interval", "fd 7").
        what: &'static str,
        /// iceoryx2's reason.
        #[source]
        source: WaitSetAttachmentError,
    },
    /// The WaitSet failed while waiting.
    #[error("WaitSet wait failed ({0})")]
    Wait(#[source] WaitSetRunError),
    /// A negative or closed file descriptor was given to the WaitSet.
    #[error("file descriptor {0} is not open")]
    BadFd(i32),
}
