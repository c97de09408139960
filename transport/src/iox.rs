//! iceoryx2 backend: zero-copy shared memory between processes of one machine.
//!
//! Each topic is a publish-subscribe service of `[u8]` slices with the
//! [`Header`] as user header, plus an event service of the same name that the
//! publisher notifies after every send, so receivers sleep in a WaitSet
//! instead of polling. QoS is sized to the topology: the caller states how
//! many subscribers and how deep their buffers are, history is off, and safe
//! overflow is off with retry-until-delivered backpressure, so a slow
//! receiver slows the sender down instead of silently losing samples. The
//! shared memory a publisher reserves is therefore bounded and known
//! ([`IoxPublisher::reserved_bytes`]).

use crate::{Publisher, Subscriber, TransportError};
use iceoryx2::port::backpressure_strategy::BackpressureStrategy;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher as RawPublisher;
use iceoryx2::port::subscriber::Subscriber as RawSubscriber;
use iceoryx2::prelude::*;
use std::time::Duration;
use wire::Header;
use wire::auth::Sealer;

const BACKEND: &str = "iceoryx2";

/// The wire header as iceoryx2's user header. The format crate knows no
/// transport, so the shared-memory marker lives on this wrapper.
#[derive(Debug, Clone, Copy, Default)]
#[repr(transparent)]
pub struct IoxHeader(pub Header);

// SAFETY: `Header` is `#[repr(C)]`, `Copy`, holds only integers, floats and
// arrays of them (no pointers, references or heap data), and every process
// of a run is built from the same code, so the layout matches on both sides
// of the shared memory. `repr(transparent)` gives the wrapper that layout.
#[allow(unsafe_code)]
unsafe impl ZeroCopySend for IoxHeader {
    unsafe fn type_name() -> &'static str {
        "v2x::wire::Header"
    }
}

fn setup_err(what: &'static str, topic: &str, e: impl std::fmt::Debug) -> TransportError {
    TransportError::Setup {
        backend: BACKEND,
        what,
        topic: topic.to_string(),
        message: format!("{e:?}"),
    }
}

/// How a topic's ports are sized.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TopicQos {
    /// Publishers that may open the topic.
    pub publishers: usize,
    /// Subscribers that may open the topic.
    pub subscribers: usize,
    /// Samples each subscriber can hold unread before the publisher waits.
    pub buffer: usize,
    /// Expected largest payload, bytes (larger loans grow the pool).
    pub max_payload: usize,
}

impl TopicQos {
    /// Samples a publisher keeps in shared memory: subscribers x (buffer +
    /// borrowed) + one loaned.
    pub fn samples(&self) -> usize {
        self.subscribers * (self.buffer + 1) + 1
    }
}

/// One iceoryx2 node per process. Creating it also removes the shared-memory
/// leftovers of nodes of crashed processes (iceoryx2's dead-node cleanup).
pub struct IoxNode {
    node: Node<ipc::Service>,
}

impl IoxNode {
    /// A node named `name` (for diagnostics). Signal handling is left to the
    /// process, so Ctrl-C reaches our own handlers.
    pub fn new(name: &str) -> Result<IoxNode, TransportError> {
        // iceoryx2 warns on stderr that it runs on its default config; only errors matter to us.
        set_log_level(LogLevel::Error);
        let node_name: NodeName = name.try_into().map_err(|e| setup_err("name node", name, e))?;
        let node = NodeBuilder::new()
            .name(&node_name)
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<ipc::Service>()
            .map_err(|e| setup_err("create node", name, e))?;
        Ok(IoxNode { node })
    }

    fn pubsub(
        &self,
        topic: &str,
        qos: &TopicQos,
    ) -> Result<
        iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, [u8], IoxHeader>,
        TransportError,
    > {
        let name: ServiceName = topic.try_into().map_err(|e| setup_err("name service", topic, e))?;
        // Racing another process's creation or a dead-node cleanup can fail transiently: retry.
        let mut last = None;
        for _ in 0..50 {
            match self
                .node
                .service_builder(&name)
                .publish_subscribe::<[u8]>()
                .user_header::<IoxHeader>()
                .max_publishers(qos.publishers)
                .max_subscribers(qos.subscribers)
                .subscriber_max_buffer_size(qos.buffer)
                .subscriber_max_borrowed_samples(1)
                .history_size(0)
                .enable_safe_overflow(false)
                .open_or_create()
            {
                Ok(s) => return Ok(s),
                Err(e) => {
                    last = Some(format!("{e:?}"));
                    std::thread::sleep(Duration::from_millis(20));
                }
            }
        }
        Err(setup_err("open service", topic, last.unwrap_or_default()))
    }

    fn event(
        &self,
        topic: &str,
        notifiers: usize,
    ) -> Result<iceoryx2::service::port_factory::event::PortFactory<ipc::Service>, TransportError> {
        let name: ServiceName = format!("{topic}/event")
            .as_str()
            .try_into()
            .map_err(|e| setup_err("name event", topic, e))?;
        let mut last = None;
        for _ in 0..50 {
            match self
                .node
                .service_builder(&name)
                .event()
                .max_notifiers(notifiers.max(1))
                .max_listeners(4)
                .open_or_create()
            {
                Ok(s) => return Ok(s),
                Err(e) => {
                    last = Some(format!("{e:?}"));
                    std::thread::sleep(Duration::from_millis(20));
                }
            }
        }
        Err(setup_err("open event service", topic, last.unwrap_or_default()))
    }

    /// A publisher on `topic`, sealing with `sealer`.
    pub fn publisher(&self, topic: &str, qos: TopicQos, sealer: Sealer) -> Result<IoxPublisher, TransportError> {
        let service = self.pubsub(topic, &qos)?;
        let publisher = service
            .publisher_builder()
            .initial_max_slice_len(qos.max_payload.max(1))
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .max_loaned_samples(1)
            .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
            .create()
            .map_err(|e| setup_err("create publisher", topic, e))?;
        let notifier = self
            .event(topic, qos.publishers)?
            .notifier_builder()
            .create()
            .map_err(|e| setup_err("create notifier", topic, e))?;
        Ok(IoxPublisher {
            publisher,
            notifier,
            topic: topic.to_string(),
            qos,
            sealer,
        })
    }

    /// A subscriber receiving from every topic in `topics`.
    pub fn subscriber(&self, topics: &[(String, TopicQos)]) -> Result<IoxSubscriber, TransportError> {
        let mut subs = Vec::new();
        let mut listeners = Vec::new();
        for (topic, qos) in topics {
            let service = self.pubsub(topic, qos)?;
            subs.push((
                topic.clone(),
                service
                    .subscriber_builder()
                    .buffer_size(qos.buffer)
                    .create()
                    .map_err(|e| setup_err("create subscriber", topic, e))?,
            ));
            listeners.push(
                self.event(topic, qos.publishers)?
                    .listener_builder()
                    .create()
                    .map_err(|e| setup_err("create listener", topic, e))?,
            );
        }
        let waitset = WaitSetBuilder::new()
            .create::<ipc::Service>()
            .map_err(|e| setup_err("create waitset", "-", e))?;
        Ok(IoxSubscriber {
            subs,
            listeners,
            waitset,
            next: 0,
        })
    }
}

/// Publishes on one topic.
pub struct IoxPublisher {
    publisher: RawPublisher<ipc::Service, [u8], IoxHeader>,
    notifier: Notifier<ipc::Service>,
    topic: String,
    qos: TopicQos,
    sealer: Sealer,
}

impl Publisher for IoxPublisher {
    /// Shared memory this publisher reserves for its samples, bytes:
    /// subscribers x (buffer + borrowed) + loaned samples, each of the
    /// expected largest payload.
    fn reserved_bytes(&self) -> u64 {
        self.qos.samples() as u64 * self.qos.max_payload as u64
    }

    fn publish_stamped(
        &mut self,
        mut header: Header,
        payload_len: usize,
        fill: &mut dyn FnMut(&mut [u8]),
        after_seal: &mut dyn FnMut(&mut [u8]),
    ) -> Result<(), TransportError> {
        // Zeroing the loan first keeps this safe Rust; the producer then writes in place.
        let sample = self
            .publisher
            .loan_slice_uninit(payload_len.max(1))
            .map_err(|e| self.send_err(&e))?;
        let mut sample = sample.write_from_fn(|_| 0u8);
        let payload = &mut sample.payload_mut()[..payload_len];
        fill(payload);
        self.sealer.seal(&mut header, payload);
        after_seal(payload);
        self.send(sample, header)
    }

    /// A payload that exists already is written once, straight into the
    /// uninitialised loan (no zeroing pass), and authenticated while it is
    /// copied (`auth::copy_and_mac`: two threads for large payloads).
    fn publish(&mut self, mut header: Header, payload: &[u8]) -> Result<(), TransportError> {
        // A loan is never empty: an empty payload travels in a one-byte slice.
        let mut sample = self
            .publisher
            .loan_slice_uninit(payload.len().max(1))
            .map_err(|e| self.send_err(&e))?;
        let slots = sample.payload_mut();
        if payload.is_empty() {
            slots[0].write(0);
        }
        self.sealer
            .seal_copying(&mut header, payload, &mut slots[..payload.len()]);
        // SAFETY: the loan holds `payload.len().max(1)` bytes; `seal_copying`
        // wrote every one of the first `payload.len()` (`copy_and_mac`
        // copies the whole payload, asserting the sizes match) and the
        // one-byte slice of an empty payload was written above, so every
        // byte of the sample is initialised.
        #[allow(unsafe_code)]
        let sample = unsafe { sample.assume_init() };
        self.send(sample, header)
    }
}

impl IoxPublisher {
    fn send_err(&self, e: &dyn std::fmt::Debug) -> TransportError {
        TransportError::Send {
            backend: BACKEND,
            topic: self.topic.clone(),
            message: format!("{e:?}"),
        }
    }

    /// Puts the sealed `header` on a written sample, sends it and wakes the receivers.
    fn send(
        &self,
        mut sample: iceoryx2::sample_mut::SampleMut<ipc::Service, [u8], IoxHeader>,
        header: Header,
    ) -> Result<(), TransportError> {
        *sample.user_header_mut() = IoxHeader(header);
        sample.send().map_err(|e| self.send_err(&e))?;
        self.notifier.notify().map_err(|e| self.send_err(&e))?;
        Ok(())
    }
}

/// An iceoryx2 subscriber of framed messages: a slice of bytes behind our header.
type FramedSubscriber = RawSubscriber<ipc::Service, [u8], IoxHeader>;

/// Receives from one or more topics, woken by their event services.
pub struct IoxSubscriber {
    subs: Vec<(String, FramedSubscriber)>,
    listeners: Vec<Listener<ipc::Service>>,
    waitset: WaitSet<ipc::Service>,
    next: usize,
}

impl IoxSubscriber {
    /// Takes one waiting sample, visiting topics round robin.
    fn take_one(&mut self, on_message: &mut dyn FnMut(usize, &Header, &[u8])) -> Result<bool, TransportError> {
        let n = self.subs.len();
        for k in 0..n {
            let i = (self.next + k) % n;
            let (topic, sub) = &self.subs[i];
            let sample = sub.receive().map_err(|e| TransportError::Receive {
                backend: BACKEND,
                topic: topic.clone(),
                message: format!("{e:?}"),
            })?;
            if let Some(sample) = sample {
                // A slice of one byte carries an empty payload (loans are never empty).
                let header = sample.user_header().0;
                let len = (header.payload_len as usize).min(sample.payload().len());
                let payload = if header.payload_len == 0 {
                    &sample.payload()[..0]
                } else {
                    &sample.payload()[..len]
                };
                on_message(i, &header, payload);
                self.next = (i + 1) % n;
                return Ok(true);
            }
        }
        Ok(false)
    }
}

impl Subscriber for IoxSubscriber {
    fn receive_with(
        &mut self,
        timeout: Duration,
        on_message: &mut dyn FnMut(usize, &Header, &[u8]),
    ) -> Result<bool, TransportError> {
        if self.take_one(on_message)? {
            return Ok(true);
        }
        let deadline = std::time::Instant::now() + timeout;
        loop {
            let left = deadline.saturating_duration_since(std::time::Instant::now());
            if left.is_zero() {
                return Ok(false);
            }
            {
                let guards: Vec<_> = self
                    .listeners
                    .iter()
                    .map(|l| self.waitset.attach_notification(l))
                    .collect::<Result<_, _>>()
                    .map_err(|e| setup_err("attach listener", "-", e))?;
                let listeners = &self.listeners;
                self.waitset
                    .wait_and_process_once_with_timeout(
                        |id| {
                            for (g, l) in guards.iter().zip(listeners) {
                                if id.has_event_from(g) {
                                    let _ = l.try_wait(|_| {});
                                }
                            }
                            CallbackProgression::Continue
                        },
                        left,
                    )
                    .map_err(|e| TransportError::Receive {
                        backend: BACKEND,
                        topic: "waitset".into(),
                        message: format!("{e:?}"),
                    })?;
            }
            if self.take_one(on_message)? {
                return Ok(true);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use wire::Header;
    use wire::auth::{RunSecret, Stream, Verifier};

    #[test]
    fn publish_and_receive_in_one_process() {
        let run = std::process::id() as u64 ^ 0xA5A5;
        let topic = crate::topic_name(run, "unit/iox");
        let node = IoxNode::new("unit-iox").unwrap();
        let qos = TopicQos {
            publishers: 1,
            subscribers: 1,
            buffer: 4,
            max_payload: 1 << 16,
        };
        let mut sub = node.subscriber(&[(topic.clone(), qos)]).unwrap();
        let key = RunSecret::from_bytes([1; 32]).stream_key(run, Stream::Agent(3));
        let mut verifier = Verifier::new(Stream::Agent(3), key.clone(), run);
        let mut publisher = node.publisher(&topic, qos, Sealer::new(key)).unwrap();
        assert!(
            sub.receive(Duration::from_millis(10)).unwrap().is_none(),
            "nothing sent yet"
        );
        let header = Header::new(run, 3, 9, 900_000, [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]);
        publisher
            .publish_with(header, 100_000, &mut |p| {
                p.iter_mut().enumerate().for_each(|(i, b)| *b = i as u8)
            })
            .unwrap();
        publisher.publish(header, &[]).unwrap();
        // A large payload that exists already: copied into the loan and authenticated on two threads.
        let big: Vec<u8> = (0..(3 << 20) + 5).map(|i| (i % 253) as u8).collect();
        publisher.publish(header, &big).unwrap();
        let (t, h, p) = sub.receive(Duration::from_secs(2)).unwrap().expect("first message");
        assert_eq!((t, h.sender, h.frame, p.len(), h.seq), (0, 3, 9, 100_000, 0));
        assert_eq!(p[257], 1);
        verifier.check(&h, &p).unwrap();
        let (_, h, p) = sub.receive(Duration::from_secs(2)).unwrap().expect("second message");
        assert!(p.is_empty());
        verifier.check(&h, &p).unwrap();
        let (_, h, p) = sub.receive(Duration::from_secs(2)).unwrap().expect("third message");
        assert_eq!(p, big, "every byte of the loan written");
        verifier.check(&h, &p).unwrap();
        assert_eq!(publisher.reserved_bytes(), (4 + 1 + 1) * (1 << 16));
    }
}
