//! zenoh backend: the same header and payload bytes, framed
//! (`encode_frame`), published over a zenoh session in peer mode.
//!
//! Sessions listen and connect on explicit endpoints only; multicast and
//! gossip scouting are off, so runs and CI jobs never discover each other.
//! Publications use blocking congestion control (a slow receiver slows the
//! sender rather than losing data, as with iceoryx2) and subscribers a FIFO
//! channel.
//!
//! Two flavours ([`ZenohSession::open`]'s `shm`):
//! - network (`zenoh`): shared memory off in the session, every byte goes
//!   through the link (TCP on loopback or between machines);
//! - shared memory (`zenoh-shm`): each publisher owns a POSIX shared-memory
//!   pool; the producer writes the framed message straight into a buffer of
//!   that pool and zenoh hands peers on the same host a reference to it,
//!   which they read in place. Peers on other hosts (or without shared
//!   memory) get the same bytes over the network, so one scenario runs on
//!   one machine or several unchanged.

use crate::{Publisher, Subscriber, TransportError};
use std::time::{Duration, Instant};
use wire::auth::{Sealer, TlsCredentials};
use wire::{HEADER_BYTES, Header, decode_frame};
use zenoh::Wait;
use zenoh::handlers::FifoChannelHandler;
use zenoh::qos::CongestionControl;
use zenoh::sample::Sample;
use zenoh::shm::{
    Defragment, GarbageCollect, PosixShmProviderBackend, ShmProvider, ShmProviderBuilder, ZAllocError,
    ZLayoutAllocError,
};

const BACKEND: &str = "zenoh";

fn setup_err(what: &'static str, topic: &str, e: impl std::fmt::Display) -> TransportError {
    TransportError::Setup {
        backend: BACKEND,
        what,
        topic: topic.to_string(),
        message: e.to_string(),
    }
}

/// Endpoints of one process's session, e.g. `tcp/127.0.0.1:7447`, and its
/// TLS identity: with one, every `tcp/` endpoint is spoken as `tls/`, the
/// session trusts the run's authority alone and requires certificates of
/// its peers (mutual TLS).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Endpoints {
    pub listen: Vec<String>,
    pub connect: Vec<String>,
    pub tls: Option<TlsCredentials>,
}

/// zenoh's access control of a TLS session: a peer whose certificate names
/// the observer (`tls::OBSERVER_NAME`) may subscribe but not publish,
/// query or answer.
fn observer_acl() -> String {
    serde_json::json!({
        "enabled": true,
        "default_permission": "allow",
        "rules": [{
            "id": "observer_reads_only",
            "messages": ["put", "delete", "query", "declare_queryable", "reply", "liveliness_token", "liveliness_query"],
            "flows": ["ingress"],
            "permission": "deny",
            "key_exprs": ["**"],
        }],
        "subjects": [{ "id": "observer", "cert_common_names": [crate::tls::OBSERVER_NAME] }],
        "policies": [{ "rules": ["observer_reads_only"], "subjects": ["observer"] }],
    })
    .to_string()
}

/// The zenoh configuration of a TLS peer with `tls`'s identity (the PEMs
/// inline, base64: no file holds a key).
pub fn tls_config(c: &mut zenoh::Config, tls: &TlsCredentials) -> Result<(), String> {
    use base64::Engine;
    let b64 = |pem: &str| format!("\"{}\"", base64::engine::general_purpose::STANDARD.encode(pem));
    let mut set = |k: &str, v: &str| c.insert_json5(k, v).map_err(|e| format!("{k}: {e}"));
    set("transport/link/tls/root_ca_certificate_base64", &b64(&tls.ca_pem))?;
    set("transport/link/tls/listen_certificate_base64", &b64(&tls.cert_pem))?;
    set("transport/link/tls/listen_private_key_base64", &b64(&tls.key_pem))?;
    set("transport/link/tls/connect_certificate_base64", &b64(&tls.cert_pem))?;
    set("transport/link/tls/connect_private_key_base64", &b64(&tls.key_pem))?;
    set("transport/link/tls/enable_mtls", "true")?;
    // Peers are known by the run's authority, not by host name (agents may
    // connect to any address of the channel's host).
    set("transport/link/tls/verify_name_on_connect", "false")?;
    set("access_control", &observer_acl())?;
    Ok(())
}

/// One zenoh session per process.
pub struct ZenohSession {
    session: zenoh::Session,
    shm: bool,
}

impl ZenohSession {
    /// Opens a peer session on exactly these endpoints, with shared memory
    /// (`shm`) or without. An endpoint to connect to that does not answer
    /// within 5 s is an error.
    pub fn open(endpoints: &Endpoints, shm: bool) -> Result<ZenohSession, TransportError> {
        let mut c = zenoh::Config::default();
        let secure = |v: &[String]| -> Vec<String> {
            match endpoints.tls {
                Some(_) => v.iter().map(|e| e.replacen("tcp/", "tls/", 1)).collect(),
                None => v.to_vec(),
            }
        };
        let json = |v: &[String]| serde_json::to_string(&secure(v)).expect("strings serialise");
        let describe = format!("listen {:?} connect {:?}", endpoints.listen, endpoints.connect);
        let mut set = |k: &str, v: &str| c.insert_json5(k, v).map_err(|e| setup_err("configure", &describe, e));
        set("mode", r#""peer""#)?;
        set("listen/endpoints", &json(&endpoints.listen))?;
        set("connect/endpoints", &json(&endpoints.connect))?;
        set("connect/timeout_ms", "5000")?;
        set("connect/exit_on_failure", "true")?;
        set("scouting/multicast/enabled", "false")?;
        set("scouting/gossip/enabled", "false")?;
        // Without shm, zenoh must not move large payloads through shared
        // memory behind our back: the network flavour measures the network.
        set("transport/shared_memory/enabled", if shm { "true" } else { "false" })?;
        if shm {
            set("transport/shared_memory/mode", r#""init""#)?;
            set("transport/shared_memory/transport_optimization/enabled", "false")?;
        }
        if let Some(tls) = &endpoints.tls {
            tls_config(&mut c, tls).map_err(|e| setup_err("configure TLS", &describe, e))?;
        }
        let session = zenoh::open(c)
            .wait()
            .map_err(|e| setup_err("open session", &describe, e))?;
        Ok(ZenohSession { session, shm })
    }

    /// A publisher on `topic`. With shared memory, its pool holds
    /// `pool_slots` messages of `max_payload` bytes (it grows when a larger
    /// message comes). Every message is sealed with `sealer`.
    pub fn publisher(
        &self,
        topic: &str,
        max_payload: usize,
        pool_slots: usize,
        sealer: Sealer,
    ) -> Result<ZenohPublisher, TransportError> {
        let publisher = self
            .session
            .declare_publisher(topic.to_string())
            .congestion_control(CongestionControl::Block)
            .wait()
            .map_err(|e| setup_err("declare publisher", topic, e))?;
        let pool = if self.shm {
            Some(ShmPool::new(topic, HEADER_BYTES + max_payload, pool_slots.max(1))?)
        } else {
            None
        };
        Ok(ZenohPublisher {
            publisher,
            topic: topic.to_string(),
            buf: Vec::new(),
            pool,
            sealer,
        })
    }

    /// A subscriber receiving from every topic in `topics`.
    pub fn subscriber(&self, topics: &[String]) -> Result<ZenohSubscriber, TransportError> {
        let mut subs = Vec::new();
        for t in topics {
            let s = self
                .session
                .declare_subscriber(t.clone())
                .with(zenoh::handlers::FifoChannel::new(256))
                .wait()
                .map_err(|e| setup_err("declare subscriber", t, e))?;
            subs.push((t.clone(), s));
        }
        Ok(ZenohSubscriber {
            subs,
            next: 0,
            shm_received: 0,
        })
    }
}

/// How long a publisher waits for room in its shared-memory pool (receivers
/// still holding every buffer) before the send fails.
const POOL_WAIT: Duration = Duration::from_secs(10);

/// How long a publisher going away waits for receivers to let go of its
/// buffers: its pool is unlinked when it drops, and a message a receiver has
/// not yet mapped would be lost.
const DRAIN_WAIT: Duration = Duration::from_secs(3);

/// A publisher's shared-memory pool: `slots` buffers of `slot_bytes`.
struct ShmPool {
    provider: ShmProvider<PosixShmProviderBackend>,
    /// Bytes free in `provider` when no buffer is in use.
    capacity: usize,
    slot_bytes: usize,
    slots: usize,
    /// Pools replaced by a larger one; kept until the publisher goes, since
    /// receivers may still read buffers in them.
    retired: Vec<ShmProvider<PosixShmProviderBackend>>,
    retired_bytes: usize,
}

impl ShmPool {
    fn provider(topic: &str, bytes: usize) -> Result<ShmProvider<PosixShmProviderBackend>, TransportError> {
        ShmProviderBuilder::default_backend(bytes)
            .wait()
            .map_err(|e| setup_err("create shared-memory pool", topic, e))
    }

    fn new(topic: &str, slot_bytes: usize, slots: usize) -> Result<ShmPool, TransportError> {
        let provider = ShmPool::provider(topic, slot_bytes * slots)?;
        Ok(ShmPool {
            capacity: provider.available(),
            provider,
            slot_bytes,
            slots,
            retired: Vec::new(),
            retired_bytes: 0,
        })
    }

    /// Shared memory this pool (and the pools it replaced) reserve, bytes.
    fn reserved_bytes(&self) -> u64 {
        (self.slot_bytes * self.slots + self.retired_bytes) as u64
    }

    /// A zeroed buffer of `len` bytes in shared memory, waiting up to
    /// [`POOL_WAIT`] for receivers to release buffers.
    fn buffer(&mut self, topic: &str, len: usize) -> Result<zenoh::shm::ZShmMut, TransportError> {
        if len > self.slot_bytes {
            let slot_bytes = len.next_power_of_two();
            let grown = ShmPool::provider(topic, slot_bytes * self.slots)?;
            self.capacity = grown.available();
            let old = std::mem::replace(&mut self.provider, grown);
            self.retired.push(old);
            self.retired_bytes += self.slot_bytes * self.slots;
            self.slot_bytes = slot_bytes;
        }
        let full = |e: &dyn std::fmt::Display| TransportError::Send {
            backend: BACKEND,
            topic: topic.to_string(),
            message: format!("shared-memory pool of {} x {} B: {e}", self.slots, self.slot_bytes),
        };
        let deadline = Instant::now() + POOL_WAIT;
        loop {
            match self
                .provider
                .alloc(len.max(1))
                .with_policy::<Defragment<GarbageCollect>>()
                .wait()
            {
                Ok(mut buf) => {
                    buf.fill(0);
                    return Ok(buf);
                }
                Err(ZLayoutAllocError::Alloc(ZAllocError::OutOfMemory | ZAllocError::NeedDefragment))
                    if Instant::now() < deadline =>
                {
                    std::thread::sleep(Duration::from_micros(200));
                }
                Err(e) => return Err(full(&e)),
            }
        }
    }
}

impl Drop for ShmPool {
    /// Waits (up to [`DRAIN_WAIT`]) until receivers have released every
    /// buffer of the current pool, so the last messages are not lost.
    fn drop(&mut self) {
        let deadline = Instant::now() + DRAIN_WAIT;
        while Instant::now() < deadline {
            self.provider.garbage_collect();
            if self.provider.available() >= self.capacity {
                break;
            }
            std::thread::sleep(Duration::from_millis(1));
        }
    }
}

/// Publishes framed messages on one key.
pub struct ZenohPublisher {
    publisher: zenoh::pubsub::Publisher<'static>,
    topic: String,
    /// The network flavour's frame buffer, reused between messages.
    buf: Vec<u8>,
    /// The shared-memory flavour's pool.
    pool: Option<ShmPool>,
    sealer: Sealer,
}

/// Writes one framed message into `frame` (zeroed, header + payload bytes):
/// the producer fills the payload, the header is sealed over it.
fn write_frame(
    frame: &mut [u8],
    mut header: Header,
    sealer: &mut Sealer,
    fill: &mut dyn FnMut(&mut [u8]),
    after_seal: &mut dyn FnMut(&mut [u8]),
) {
    let (head, payload) = frame.split_at_mut(HEADER_BYTES);
    fill(payload);
    sealer.seal(&mut header, payload);
    head.copy_from_slice(&header.to_bytes());
    after_seal(payload);
}

impl Publisher for ZenohPublisher {
    fn publish_stamped(
        &mut self,
        header: Header,
        payload_len: usize,
        fill: &mut dyn FnMut(&mut [u8]),
        after_seal: &mut dyn FnMut(&mut [u8]),
    ) -> Result<(), TransportError> {
        let bytes: zenoh::bytes::ZBytes = match &mut self.pool {
            Some(pool) => {
                // Written in place in shared memory: no copy before the receiver reads it.
                let mut frame = pool.buffer(&self.topic, HEADER_BYTES + payload_len)?;
                write_frame(
                    &mut frame[..HEADER_BYTES + payload_len],
                    header,
                    &mut self.sealer,
                    fill,
                    after_seal,
                );
                frame.into()
            }
            None => {
                self.buf.clear();
                self.buf.resize(HEADER_BYTES + payload_len, 0);
                write_frame(&mut self.buf, header, &mut self.sealer, fill, after_seal);
                // zenoh takes ownership; the next message gets a fresh buffer.
                std::mem::take(&mut self.buf).into()
            }
        };
        self.publisher.put(bytes).wait().map_err(|e| TransportError::Send {
            backend: BACKEND,
            topic: self.topic.clone(),
            message: e.to_string(),
        })
    }

    fn reserved_bytes(&self) -> u64 {
        self.pool.as_ref().map_or(0, ShmPool::reserved_bytes)
    }
}

/// Hands a sample's header and payload to `on_message`. Bytes too short to
/// hold a header come as an invalid (default) header, so the receiver
/// rejects them rather than losing them.
/// Returns whether the bytes were read in place in shared memory.
fn deliver(topic: usize, sample: &Sample, on_message: &mut dyn FnMut(usize, &Header, &[u8])) -> bool {
    let in_shm = sample.payload().as_shm().is_some();
    let bytes = sample.payload().to_bytes();
    match decode_frame(&bytes) {
        Ok((h, p)) => on_message(topic, &h, p),
        Err(_) => on_message(topic, &Header::default(), &[]),
    }
    in_shm
}

/// Receives framed messages from one or more keys.
pub struct ZenohSubscriber {
    subs: Vec<(String, zenoh::pubsub::Subscriber<FifoChannelHandler<Sample>>)>,
    next: usize,
    shm_received: u64,
}

impl ZenohSubscriber {
    /// Messages so far that arrived as a reference to the sender's shared
    /// memory rather than as bytes over the network.
    pub fn shm_received(&self) -> u64 {
        self.shm_received
    }
}

impl Subscriber for ZenohSubscriber {
    fn receive_with(
        &mut self,
        timeout: Duration,
        on_message: &mut dyn FnMut(usize, &Header, &[u8]),
    ) -> Result<bool, TransportError> {
        let deadline = std::time::Instant::now() + timeout;
        loop {
            let n = self.subs.len();
            for k in 0..n {
                let i = (self.next + k) % n;
                let (topic, sub) = &self.subs[i];
                let got = sub.try_recv().map_err(|e| TransportError::Receive {
                    backend: BACKEND,
                    topic: topic.clone(),
                    message: e.to_string(),
                })?;
                if let Some(sample) = got {
                    self.shm_received += deliver(i, &sample, on_message) as u64;
                    self.next = (i + 1) % n;
                    return Ok(true);
                }
            }
            let left = deadline.saturating_duration_since(std::time::Instant::now());
            if left.is_zero() {
                return Ok(false);
            }
            // Sleep on the first subscriber's channel for a short slice, then look at all again.
            let first = self.next % n;
            let (topic, sub) = &self.subs[first];
            let got = sub
                .recv_timeout(left.min(Duration::from_millis(2)))
                .map_err(|e| TransportError::Receive {
                    backend: BACKEND,
                    topic: topic.clone(),
                    message: e.to_string(),
                })?;
            if let Some(sample) = got {
                self.shm_received += deliver(first, &sample, on_message) as u64;
                return Ok(true);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use wire::auth::{RunSecret, Stream, StreamKey, Verifier};

    fn key() -> StreamKey {
        RunSecret::from_bytes([2; 32]).stream_key(5, Stream::Agent(1))
    }

    fn authentic(h: &Header, p: &[u8]) {
        Verifier::new(Stream::Agent(1), key(), 5).check(h, p).unwrap();
    }

    /// Sends one 70 KB message from one session to another over loopback
    /// and returns it with how many messages came through shared memory.
    fn round_trip(shm: bool) -> (Header, Vec<u8>, u64) {
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap()
            .port();
        let ep = format!("tcp/127.0.0.1:{port}");
        let a = ZenohSession::open(
            &Endpoints {
                listen: vec![ep.clone()],
                connect: vec![],
                tls: None,
            },
            shm,
        )
        .unwrap();
        let b = ZenohSession::open(
            &Endpoints {
                listen: vec![],
                connect: vec![ep],
                tls: None,
            },
            shm,
        )
        .unwrap();
        let topic = crate::topic_name(port as u64, "unit/zenoh");
        let mut sub = a.subscriber(std::slice::from_ref(&topic)).unwrap();
        // A pool smaller than the message: the publisher grows it.
        let mut publisher = b.publisher(&topic, 1 << 10, 2, Sealer::new(key())).unwrap();
        std::thread::sleep(Duration::from_millis(300)); // let the subscription propagate
        let header = Header::new(5, 1, 2, 200_000, [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]);
        publisher
            .publish_with(header, 70_000, &mut |p| {
                p.iter_mut().enumerate().for_each(|(i, b)| *b = (i % 251) as u8)
            })
            .unwrap();
        if shm {
            assert_eq!(
                publisher.reserved_bytes(),
                2 * (HEADER_BYTES + (1 << 10)) as u64 + 2 * (1 << 17)
            );
        } else {
            assert_eq!(publisher.reserved_bytes(), 0);
        }
        let (_, h, p) = sub
            .receive(Duration::from_secs(5))
            .unwrap()
            .expect("message over zenoh");
        (h, p, sub.shm_received())
    }

    #[test]
    fn publish_and_receive_over_loopback_tcp() {
        let (h, p, in_shm) = round_trip(false);
        authentic(&h, &p);
        assert_eq!((h.sender, h.frame, p.len(), p[300]), (1, 2, 70_000, (300 % 251) as u8));
        assert_eq!(in_shm, 0, "the network flavour keeps shared memory off");
    }

    #[test]
    fn shared_memory_flavour_hands_over_the_buffer_in_place() {
        let (h, p, in_shm) = round_trip(true);
        authentic(&h, &p);
        assert_eq!((h.sender, h.frame, p.len(), p[300]), (1, 2, 70_000, (300 % 251) as u8));
        assert_eq!(in_shm, 1, "same-host peers read the sender's shared memory");
    }

    #[test]
    fn unreachable_endpoint_is_an_error() {
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap()
            .port();
        let err = ZenohSession::open(
            &Endpoints {
                listen: vec![],
                connect: vec![format!("tcp/127.0.0.1:{port}")],
                tls: None,
            },
            false,
        );
        assert!(err.is_err(), "nothing listens on port {port}");
    }
}
