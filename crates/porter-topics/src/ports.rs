//! Typed ports: a publish-subscribe service paired with an event service of the same name.
//!
//! [`Publisher::publish`] stamps the header (monotonic ns, next seq), writes the payload into a
//! loaned shared-memory sample, sends it, and notifies the event service. A [`Subscriber`] holds
//! the subscriber port and a listener; it is attachable to a WaitSet directly (its file
//! descriptor is the listener's), and [`Subscriber::drain`] / [`Subscriber::latest`] consume the
//! notifications and the samples in one call, so a WaitSet never spins on an unconsumed event.
//!
//! Steady state allocates nothing: loan, write, send, notify; try-wait, receive, copy (checked by
//! `tests/no_alloc.rs`).

use core::cell::Cell;
use core::fmt::Debug;

use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher as IoxPublisher;
use iceoryx2::port::subscriber::Subscriber as IoxSubscriber;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::{
    FileDescriptor, FileDescriptorBased, Node, PortFactory, ServiceName, SynchronousMultiplexing,
    ipc,
};
use iceoryx2::service::port_factory::event::PortFactory as EventFactory;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSubFactory;

use crate::registry::{Topic, TopicSpec, TopicVisitor, visit_topics};
use crate::{Header, Payload, TopicsError, monotonic_ns};

/// The iceoryx2 service variant porter uses (inter-process, shared memory).
pub type Service = ipc::Service;

/// Event ids on a topic's event service.
pub mod event_id {
    use iceoryx2::prelude::EventId;

    /// A sample was published (sent by the publisher after each send).
    pub const SAMPLE: EventId = EventId::new(1);
    /// The publisher's notifier was created (the publisher (re)joined).
    pub const PUBLISHER_CREATED: EventId = EventId::new(2);
    /// The publisher's notifier was dropped (clean shutdown).
    pub const PUBLISHER_DROPPED: EventId = EventId::new(3);
    /// The publisher's node was found dead and cleaned up (sent by the cleaning process).
    pub const PUBLISHER_DEAD: EventId = EventId::new(4);
    /// Highest id the services accept.
    pub const MAX: usize = 7;
}

/// Publisher ports per topic: one, the registered process.
const MAX_PUBLISHERS: usize = 1;
/// Notifiers per event service: the publisher's, plus the short-lived one iceoryx2 opens in the
/// process that cleans up a dead node to send [`event_id::PUBLISHER_DEAD`].
const MAX_NOTIFIERS: usize = 2;

fn service_name(spec: &TopicSpec) -> Result<ServiceName, TopicsError> {
    ServiceName::new(spec.name).map_err(|_| TopicsError::ServiceName { service: spec.name })
}

fn max_nodes(spec: &TopicSpec) -> usize {
    spec.qos.max_subscribers + MAX_NOTIFIERS + 2
}

fn open_pubsub<T: Payload>(
    node: &Node<Service>,
    spec: &TopicSpec,
) -> Result<PubSubFactory<Service, T, ()>, TopicsError> {
    let q = spec.qos;
    node.service_builder(&service_name(spec)?)
        .publish_subscribe::<T>()
        .history_size(q.history)
        .subscriber_max_buffer_size(q.subscriber_buffer)
        .subscriber_max_borrowed_samples(2)
        .max_subscribers(q.max_subscribers)
        .max_publishers(MAX_PUBLISHERS)
        .max_nodes(max_nodes(spec))
        .enable_safe_overflow(true)
        .open_or_create()
        .map_err(|source| TopicsError::OpenPubSub {
            service: spec.name,
            source,
        })
}

fn open_event(
    node: &Node<Service>,
    spec: &TopicSpec,
) -> Result<EventFactory<Service>, TopicsError> {
    node.service_builder(&service_name(spec)?)
        .event()
        .max_notifiers(MAX_NOTIFIERS)
        .max_listeners(spec.qos.max_subscribers)
        .max_nodes(max_nodes(spec))
        .event_id_max_value(event_id::MAX)
        .notifier_created_event(event_id::PUBLISHER_CREATED)
        .notifier_dropped_event(event_id::PUBLISHER_DROPPED)
        .notifier_dead_event(event_id::PUBLISHER_DEAD)
        .open_or_create()
        .map_err(|source| TopicsError::OpenEvent {
            service: spec.name,
            source,
        })
}

/// Opens the publisher of `topic` on `node`: the publish-subscribe port plus the notifier of the
/// paired event service. Does not check that `node` is the registered publisher (see
/// [`IpcNode::publisher`](crate::IpcNode::publisher), which does).
pub fn open_publisher<T: Payload>(
    node: &Node<Service>,
    topic: Topic<T>,
) -> Result<Publisher<T>, TopicsError> {
    let spec = topic.spec();
    let pubsub = open_pubsub::<T>(node, spec)?;
    let events = open_event(node, spec)?;
    // The publisher first: when another live publisher holds the one slot, fail before the
    // notifier announces a new publisher to every listener.
    let publisher = pubsub
        .publisher_builder()
        .max_loaned_samples(1)
        .create()
        .map_err(|source| TopicsError::CreatePublisher {
            service: spec.name,
            publisher: spec.publisher,
            source,
        })?;
    let notifier = events
        .notifier_builder()
        .default_event_id(event_id::SAMPLE)
        .create()
        .map_err(|source| TopicsError::CreateNotifier {
            service: spec.name,
            source,
        })?;
    Ok(Publisher {
        topic,
        publisher,
        notifier,
        pubsub,
        seq: Cell::new(0),
    })
}

/// Opens a subscriber of `topic` on `node`: the subscriber port plus a listener of the paired
/// event service.
pub fn open_subscriber<T: Payload>(
    node: &Node<Service>,
    topic: Topic<T>,
) -> Result<Subscriber<T>, TopicsError> {
    let spec = topic.spec();
    let pubsub = open_pubsub::<T>(node, spec)?;
    let events = open_event(node, spec)?;
    let listener =
        events
            .listener_builder()
            .create()
            .map_err(|source| TopicsError::CreateListener {
                service: spec.name,
                source,
            })?;
    let subscriber =
        pubsub
            .subscriber_builder()
            .create()
            .map_err(|source| TopicsError::CreateSubscriber {
                service: spec.name,
                source,
            })?;
    Ok(Subscriber {
        topic,
        subscriber,
        listener,
        pubsub,
        stats: Cell::new(SubscriberStats::default()),
    })
}

/// The publishing end of a topic.
#[derive(Debug)]
pub struct Publisher<T: Payload> {
    topic: Topic<T>,
    publisher: IoxPublisher<Service, T, ()>,
    notifier: Notifier<Service>,
    pubsub: PubSubFactory<Service, T, ()>,
    seq: Cell<u64>,
}

impl<T: Payload> Publisher<T> {
    /// Publishes `payload` stamped with [`monotonic_ns`] now. Returns its sequence number.
    ///
    /// The header's `stamp_ns` and `seq` are overwritten; `valid` is the caller's.
    pub fn publish(&self, payload: T) -> Result<u64, TopicsError> {
        self.publish_at(monotonic_ns(), payload)
    }

    /// Publishes `payload` with an explicit stamp (time as an input: replay, simulation).
    pub fn publish_at(&self, stamp_ns: u64, payload: T) -> Result<u64, TopicsError> {
        let seq = self.send_at(stamp_ns, payload)?;
        self.notifier
            .notify()
            .map_err(|source| TopicsError::Notify {
                service: self.topic.name(),
                source,
            })?;
        Ok(seq)
    }

    /// [`publish`](Self::publish) without the notification: what a notification lost between
    /// this notifier and a subscriber's listener looks like to the subscriber.
    #[cfg(feature = "fault-injection")]
    pub fn publish_unnotified(&self, payload: T) -> Result<u64, TopicsError> {
        self.send_at(monotonic_ns(), payload)
    }

    fn send_at(&self, stamp_ns: u64, mut payload: T) -> Result<u64, TopicsError> {
        let service = self.topic.name();
        let seq = self.seq.get() + 1;
        let header = payload.header_mut();
        header.stamp_ns = stamp_ns;
        header.seq = seq;
        header._reserved = [0; 7];
        let sample = self
            .publisher
            .loan_uninit()
            .map_err(|source| TopicsError::Loan { service, source })?;
        sample
            .write_payload(payload)
            .send()
            .map_err(|source| TopicsError::Send { service, source })?;
        self.seq.set(seq);
        Ok(seq)
    }

    /// Sequence number of the last published sample (0 before the first).
    pub fn last_seq(&self) -> u64 {
        self.seq.get()
    }

    /// Subscribers currently connected to the service.
    pub fn subscriber_count(&self) -> usize {
        self.pubsub.dynamic_config().number_of_subscribers()
    }

    /// Connects new subscribers and hands them the history now rather than at the next send.
    /// Sporadic publishers call it on an idle tick; periodic ones need not.
    pub fn update_connections(&self) -> Result<(), TopicsError> {
        self.publisher
            .update_connections()
            .map_err(|source| TopicsError::UpdateConnections {
                service: self.topic.name(),
                source,
            })
    }

    /// The topic.
    pub fn topic(&self) -> Topic<T> {
        self.topic
    }
}

/// What a subscriber has seen so far (sequence bookkeeping on the headers it received).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SubscriberStats {
    /// Samples received.
    pub received: u64,
    /// Samples skipped: the sum of sequence jumps (buffer overflow or late connect).
    pub missed: u64,
    /// Times the sequence went backwards: the publisher restarted.
    pub restarts: u64,
    /// `seq` of the last sample received (0 = none yet).
    pub last_seq: u64,
    /// `stamp_ns` of the last sample received.
    pub last_stamp_ns: u64,
}

impl SubscriberStats {
    fn note(&mut self, header: &Header) {
        self.received += 1;
        if self.last_seq != 0 {
            if header.seq > self.last_seq + 1 {
                self.missed += header.seq - self.last_seq - 1;
            } else if header.seq <= self.last_seq {
                self.restarts += 1;
            }
        }
        self.last_seq = header.seq;
        self.last_stamp_ns = header.stamp_ns;
    }
}

/// What one wake-up of a subscriber brought.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Wake {
    /// Samples handed to the caller.
    pub samples: usize,
    /// "sample published" notifications consumed.
    pub notifications: u64,
    /// The publisher (re)joined.
    pub publisher_joined: bool,
    /// The publisher left cleanly.
    pub publisher_left: bool,
    /// The publisher's node died and was cleaned up.
    pub publisher_died: bool,
}

/// The subscribing end of a topic: subscriber port + event listener.
#[derive(Debug)]
pub struct Subscriber<T: Payload> {
    topic: Topic<T>,
    subscriber: IoxSubscriber<Service, T, ()>,
    listener: Listener<Service>,
    pubsub: PubSubFactory<Service, T, ()>,
    stats: Cell<SubscriberStats>,
}

impl<T: Payload> Subscriber<T> {
    /// Consumes the pending event notifications without receiving samples.
    pub fn take_events(&self) -> Result<Wake, TopicsError> {
        let mut wake = Wake::default();
        self.listener
            .try_wait(|activation| match activation.id {
                id if id == event_id::SAMPLE => wake.notifications += activation.count,
                id if id == event_id::PUBLISHER_CREATED => wake.publisher_joined = true,
                id if id == event_id::PUBLISHER_DROPPED => wake.publisher_left = true,
                id if id == event_id::PUBLISHER_DEAD => wake.publisher_died = true,
                _ => {}
            })
            .map_err(|source| TopicsError::ListenerWait {
                service: self.topic.name(),
                source,
            })?;
        Ok(wake)
    }

    /// Receives the oldest pending sample as a copy (does not consume notifications; pair with
    /// [`take_events`](Self::take_events), or use [`drain`](Self::drain)).
    pub fn receive(&self) -> Result<Option<T>, TopicsError> {
        match self.subscriber.receive() {
            Ok(Some(sample)) => {
                let payload = *sample.payload();
                self.note(payload.header());
                Ok(Some(payload))
            }
            Ok(None) => Ok(None),
            Err(source) => Err(TopicsError::Receive {
                service: self.topic.name(),
                source,
            }),
        }
    }

    /// Consumes the notifications, then hands every pending sample, oldest first, to `f`
    /// (a reference into shared memory, valid during the call).
    pub fn drain(&self, mut f: impl FnMut(&T)) -> Result<Wake, TopicsError> {
        let mut wake = self.take_events()?;
        loop {
            match self.subscriber.receive() {
                Ok(Some(sample)) => {
                    let payload = sample.payload();
                    self.note(payload.header());
                    f(payload);
                    wake.samples += 1;
                }
                Ok(None) => return Ok(wake),
                Err(source) => {
                    return Err(TopicsError::Receive {
                        service: self.topic.name(),
                        source,
                    });
                }
            }
        }
    }

    /// Consumes the notifications and every pending sample; returns a copy of the newest
    /// (`None` when nothing was pending). What a control loop wants.
    pub fn latest(&self) -> Result<Option<T>, TopicsError> {
        let mut newest = None;
        self.drain(|p| newest = Some(*p))?;
        Ok(newest)
    }

    /// Sequence bookkeeping so far.
    pub fn stats(&self) -> SubscriberStats {
        self.stats.get()
    }

    /// Publishers currently connected (0 or 1).
    pub fn publisher_count(&self) -> usize {
        self.pubsub.dynamic_config().number_of_publishers()
    }

    /// The event listener (what the WaitSet waits on).
    pub fn listener(&self) -> &Listener<Service> {
        &self.listener
    }

    /// The topic.
    pub fn topic(&self) -> Topic<T> {
        self.topic
    }

    /// The error of attaching this subscriber to a WaitSet, naming its topic (from the
    /// registry, never retyped): `ws.attach_notification(&sub).map_err(sub.attach_error())?`.
    pub fn attach_error(
        &self,
    ) -> impl Fn(iceoryx2::waitset::WaitSetAttachmentError) -> TopicsError + use<T> {
        let what = self.topic.name();
        move |source| TopicsError::Attach { what, source }
    }

    fn note(&self, header: &Header) {
        let mut stats = self.stats.get();
        stats.note(header);
        self.stats.set(stats);
    }
}

impl<T: Payload> FileDescriptorBased for Subscriber<T> {
    fn file_descriptor(&self) -> &FileDescriptor {
        self.listener.file_descriptor()
    }
}

/// A subscriber is attached to a WaitSet like a listener: `waitset.attach_notification(&sub)`
/// or `waitset.attach_deadline(&sub, topic.spec().stale_after(&rates).unwrap())`.
impl<T: Payload> SynchronousMultiplexing for Subscriber<T> {}

/// A subscriber with its payload type erased: what code handling every topic holds
/// (watchdog deadlines, status rows, a recorder's headers). Attachable to a WaitSet as
/// `&dyn AnySubscriber`.
pub trait AnySubscriber: SynchronousMultiplexing + Debug {
    /// The registry entry.
    fn spec(&self) -> &TopicSpec;
    /// [`Subscriber::drain`], handing out only the headers.
    fn drain_headers(&self, f: &mut dyn FnMut(&Header)) -> Result<Wake, TopicsError>;
    /// [`Subscriber::stats`].
    fn stats(&self) -> SubscriberStats;
    /// [`Subscriber::publisher_count`].
    fn publisher_count(&self) -> usize;
    /// [`Subscriber::drain`], handing out each sample's header and the sample as one line of
    /// JSON (the recorder).
    fn drain_json(&self, f: &mut dyn FnMut(&Header, &str)) -> Result<Wake, TopicsError>;
}

impl<T: Payload> AnySubscriber for Subscriber<T> {
    fn spec(&self) -> &TopicSpec {
        self.topic.spec()
    }

    fn drain_headers(&self, f: &mut dyn FnMut(&Header)) -> Result<Wake, TopicsError> {
        self.drain(|p| f(p.header()))
    }

    fn stats(&self) -> SubscriberStats {
        Subscriber::stats(self)
    }

    fn publisher_count(&self) -> usize {
        Subscriber::publisher_count(self)
    }

    fn drain_json(&self, f: &mut dyn FnMut(&Header, &str)) -> Result<Wake, TopicsError> {
        let mut line = String::new();
        self.drain(|p| {
            line.clear();
            // Plain data of numbers and fixed strings: serialising cannot fail.
            if let Ok(s) = serde_json::to_string(p) {
                line.push_str(&s);
            }
            f(p.header(), &line)
        })
    }
}

/// A subscriber for every registry topic, in registry order.
pub fn open_all_subscribers(
    node: &Node<Service>,
) -> Result<Vec<Box<dyn AnySubscriber>>, TopicsError> {
    struct Open<'a> {
        node: &'a Node<Service>,
        out: Result<Vec<Box<dyn AnySubscriber>>, TopicsError>,
    }
    impl TopicVisitor for Open<'_> {
        fn visit<T: Payload>(&mut self, topic: Topic<T>) {
            if let Ok(list) = &mut self.out {
                match open_subscriber(self.node, topic) {
                    Ok(sub) => list.push(Box::new(sub)),
                    Err(e) => self.out = Err(e),
                }
            }
        }
    }
    let mut open = Open {
        node,
        out: Ok(Vec::new()),
    };
    visit_topics(&mut open);
    open.out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn h(seq: u64) -> Header {
        Header {
            seq,
            stamp_ns: seq * 10,
            ..Header::default()
        }
    }

    #[test]
    fn stats_count_gaps_and_restarts() {
        let mut s = SubscriberStats::default();
        s.note(&h(5)); // late connect: no gap counted
        s.note(&h(6));
        s.note(&h(9)); // 7, 8 missed
        s.note(&h(1)); // publisher restarted
        s.note(&h(2));
        assert_eq!(s.received, 5);
        assert_eq!(s.missed, 2);
        assert_eq!(s.restarts, 1);
        assert_eq!(s.last_seq, 2);
        assert_eq!(s.last_stamp_ns, 20);
    }
}
