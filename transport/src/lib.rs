//! Transports: one interface, two backends.
//!
//! - [`iox`]: iceoryx2 shared memory on one machine. The publisher loans a
//!   sample and the producer writes the payload straight into it; the
//!   receiver is woken by an event service through a WaitSet and reads the
//!   sample in place.
//! - [`zenoh_peer`]: zenoh in peer mode with explicit endpoints, for runs
//!   across machines; the same header and payload bytes, framed. Two
//!   flavours: `zenoh` (every byte through the network stack) and
//!   `zenoh-shm` (same-host peers read the producer's shared-memory buffer
//!   in place; other hosts get it over the network).
//!
//! Topics are namespaced by run id (`v2x/<run>/<topic>`), so concurrent runs
//! and tests never see each other's messages.

pub mod iox;
pub mod tls;
pub mod zenoh_peer;

use std::time::Duration;
use wire::Header;
use wire::auth::Sealer;

/// A transport operation failed.
#[derive(Debug, thiserror::Error)]
pub enum TransportError {
    #[error("{backend}: cannot {what} '{topic}': {message}")]
    Setup {
        backend: &'static str,
        what: &'static str,
        topic: String,
        message: String,
    },
    #[error("{backend}: send on '{topic}' failed: {message}")]
    Send {
        backend: &'static str,
        topic: String,
        message: String,
    },
    #[error("{backend}: receive on '{topic}' failed: {message}")]
    Receive {
        backend: &'static str,
        topic: String,
        message: String,
    },
    #[error("interrupted by a signal")]
    Interrupted,
}

/// Which backend carries messages.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TransportKind {
    Iceoryx2,
    /// zenoh over the network only (TCP, also on loopback).
    Zenoh,
    /// zenoh with shared memory between peers of one host.
    ZenohShm,
}

impl TransportKind {
    /// Parses the command-line name.
    pub fn parse(s: &str) -> Result<TransportKind, String> {
        match s {
            "iceoryx2" => Ok(TransportKind::Iceoryx2),
            "zenoh" => Ok(TransportKind::Zenoh),
            "zenoh-shm" => Ok(TransportKind::ZenohShm),
            other => Err(format!(
                "unknown transport '{other}': expected iceoryx2, zenoh or zenoh-shm"
            )),
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            TransportKind::Iceoryx2 => "iceoryx2",
            TransportKind::Zenoh => "zenoh",
            TransportKind::ZenohShm => "zenoh-shm",
        }
    }

    /// Whether processes find each other through zenoh endpoints.
    pub fn is_zenoh(self) -> bool {
        matches!(self, TransportKind::Zenoh | TransportKind::ZenohShm)
    }

    /// Whether publishers reserve shared memory (and /dev/shm must hold it).
    pub fn uses_shm(self) -> bool {
        matches!(self, TransportKind::Iceoryx2 | TransportKind::ZenohShm)
    }
}

/// Removes shared-memory files that processes of earlier runs left behind
/// (crashed, killed, or zenoh's, whose files outlive a clean exit): iceoryx2's
/// dead-node cleanup runs when a node is created, zenoh's orphan cleanup
/// removes `/dev/shm/*.zenoh` segments no live process holds.
pub fn remove_shm_leftovers(name: &str) -> Result<(), TransportError> {
    drop(iox::IoxNode::new(name)?);
    zenoh::shm::cleanup_orphaned_shm_segments();
    Ok(())
}

/// The full name of `topic` in run `run_id`.
pub fn topic_name(run_id: u64, topic: &str) -> String {
    format!("v2x/{run_id:016x}/{topic}")
}

/// Sends messages on one topic.
pub trait Publisher {
    /// Sends one message: reserves `payload_len` bytes (in shared memory for
    /// iceoryx2), lets `fill` write the payload in place, seals `header`
    /// with the publisher's [`Sealer`] (payload length, sequence number,
    /// MAC) and publishes.
    fn publish_with(
        &mut self,
        header: Header,
        payload_len: usize,
        fill: &mut dyn FnMut(&mut [u8]),
    ) -> Result<(), TransportError> {
        self.publish_stamped(header, payload_len, fill, &mut |_| {})
    }

    /// For benchmarks only: like `publish_with`, then `after_seal` may change
    /// the sealed payload in place right before the send (the MAC no
    /// longer matches; receivers reject it). This separates the
    /// transport's own latency from the O(n) preparation of a message.
    fn publish_stamped(
        &mut self,
        header: Header,
        payload_len: usize,
        fill: &mut dyn FnMut(&mut [u8]),
        after_seal: &mut dyn FnMut(&mut [u8]),
    ) -> Result<(), TransportError>;

    /// Shared memory this publisher reserves, bytes (0 for network backends).
    fn reserved_bytes(&self) -> u64 {
        0
    }

    /// Sends a header and a payload that already exist (one copy).
    fn publish(&mut self, header: Header, payload: &[u8]) -> Result<(), TransportError> {
        self.publish_with(header, payload.len(), &mut |dst| dst.copy_from_slice(payload))
    }
}

/// Receives messages from one or more topics.
pub trait Subscriber {
    /// Waits up to `timeout` for the next message and hands the index of its
    /// topic (in the list the subscriber was made with), its header and its
    /// payload (in place, unauthenticated) to `on_message`. Returns whether
    /// a message was handled.
    fn receive_with(
        &mut self,
        timeout: Duration,
        on_message: &mut dyn FnMut(usize, &Header, &[u8]),
    ) -> Result<bool, TransportError>;

    /// Like `receive_with`, copying the message out: (topic index, header, payload).
    fn receive(&mut self, timeout: Duration) -> Result<Option<(usize, Header, Vec<u8>)>, TransportError> {
        let mut out = None;
        self.receive_with(timeout, &mut |t, h, p| out = Some((t, *h, p.to_vec())))?;
        Ok(out)
    }
}

/// A process's handle on the chosen backend.
pub enum Node {
    Iceoryx2(iox::IoxNode),
    Zenoh(zenoh_peer::ZenohSession),
}

impl Node {
    /// Opens the backend; `endpoints` only matter to zenoh.
    pub fn open(kind: TransportKind, name: &str, endpoints: &zenoh_peer::Endpoints) -> Result<Node, TransportError> {
        Ok(match kind {
            TransportKind::Iceoryx2 => Node::Iceoryx2(iox::IoxNode::new(name)?),
            TransportKind::Zenoh => Node::Zenoh(zenoh_peer::ZenohSession::open(endpoints, false)?),
            TransportKind::ZenohShm => Node::Zenoh(zenoh_peer::ZenohSession::open(endpoints, true)?),
        })
    }

    /// A publisher on `topic` (the QoS sizes iceoryx2's shared memory)
    /// sealing every message with `sealer`.
    pub fn publisher(
        &self,
        topic: &str,
        qos: iox::TopicQos,
        sealer: Sealer,
    ) -> Result<Box<dyn Publisher>, TransportError> {
        Ok(match self {
            Node::Iceoryx2(n) => Box::new(n.publisher(topic, qos, sealer)?),
            Node::Zenoh(s) => Box::new(s.publisher(topic, qos.max_payload, qos.samples(), sealer)?),
        })
    }

    /// A subscriber on every topic given.
    pub fn subscriber(&self, topics: &[(String, iox::TopicQos)]) -> Result<Box<dyn Subscriber>, TransportError> {
        Ok(match self {
            Node::Iceoryx2(n) => Box::new(n.subscriber(topics)?),
            Node::Zenoh(s) => Box::new(s.subscriber(&topics.iter().map(|(t, _)| t.clone()).collect::<Vec<_>>())?),
        })
    }
}
