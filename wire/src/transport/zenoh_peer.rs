//! zenoh backend: the same header and payload bytes, framed
//! (`encode_frame`), published over a zenoh session in peer mode.
//!
//! Sessions listen and connect on explicit endpoints only; multicast and
//! gossip scouting are off, so runs and CI jobs never discover each other.
//! Publications use blocking congestion control (a slow receiver slows the
//! sender rather than losing data, as with iceoryx2) and subscribers a FIFO
//! channel.

use super::{Publisher, Subscriber, TransportError};
use crate::header::{HEADER_BYTES, Header};
use crate::message::{decode_frame, seal};
use std::time::Duration;
use zenoh::Wait;
use zenoh::handlers::FifoChannelHandler;
use zenoh::qos::CongestionControl;
use zenoh::sample::Sample;

const BACKEND: &str = "zenoh";

fn setup_err(what: &'static str, topic: &str, e: impl std::fmt::Display) -> TransportError {
    TransportError::Setup {
        backend: BACKEND,
        what,
        topic: topic.to_string(),
        message: e.to_string(),
    }
}

/// Endpoints of one process's session, e.g. `tcp/127.0.0.1:7447`.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Endpoints {
    pub listen: Vec<String>,
    pub connect: Vec<String>,
}

/// One zenoh session per process.
pub struct ZenohSession {
    session: zenoh::Session,
}

impl ZenohSession {
    /// Opens a peer session on exactly these endpoints. An endpoint to
    /// connect to that does not answer within 5 s is an error.
    pub fn open(endpoints: &Endpoints) -> Result<ZenohSession, TransportError> {
        let mut c = zenoh::Config::default();
        let json = |v: &[String]| serde_json::to_string(v).expect("strings serialise");
        let describe = format!("listen {:?} connect {:?}", endpoints.listen, endpoints.connect);
        let mut set = |k: &str, v: &str| c.insert_json5(k, v).map_err(|e| setup_err("configure", &describe, e));
        set("mode", r#""peer""#)?;
        set("listen/endpoints", &json(&endpoints.listen))?;
        set("connect/endpoints", &json(&endpoints.connect))?;
        set("connect/timeout_ms", "5000")?;
        set("connect/exit_on_failure", "true")?;
        set("scouting/multicast/enabled", "false")?;
        set("scouting/gossip/enabled", "false")?;
        let session = zenoh::open(c)
            .wait()
            .map_err(|e| setup_err("open session", &describe, e))?;
        Ok(ZenohSession { session })
    }

    /// A publisher on `topic`.
    pub fn publisher(&self, topic: &str) -> Result<ZenohPublisher, TransportError> {
        let publisher = self
            .session
            .declare_publisher(topic.to_string())
            .congestion_control(CongestionControl::Block)
            .wait()
            .map_err(|e| setup_err("declare publisher", topic, e))?;
        Ok(ZenohPublisher {
            publisher,
            topic: topic.to_string(),
            buf: Vec::new(),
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
        Ok(ZenohSubscriber { subs, next: 0 })
    }
}

/// Publishes framed messages on one key.
pub struct ZenohPublisher {
    publisher: zenoh::pubsub::Publisher<'static>,
    topic: String,
    buf: Vec<u8>,
}

impl Publisher for ZenohPublisher {
    fn publish_stamped(
        &mut self,
        mut header: Header,
        payload_len: usize,
        fill: &mut dyn FnMut(&mut [u8]),
        after_seal: &mut dyn FnMut(&mut [u8]),
    ) -> Result<(), TransportError> {
        self.buf.clear();
        self.buf.resize(HEADER_BYTES + payload_len, 0);
        let (head, payload) = self.buf.split_at_mut(HEADER_BYTES);
        fill(payload);
        header.payload_len = payload_len as u64;
        seal(&mut header, payload);
        head.copy_from_slice(&header.to_bytes());
        after_seal(payload);
        self.publisher
            .put(self.buf.clone())
            .wait()
            .map_err(|e| TransportError::Send {
                backend: BACKEND,
                topic: self.topic.clone(),
                message: e.to_string(),
            })
    }
}

/// Hands a sample's header and payload to `on_message`. Bytes too short to
/// hold a header come as an invalid (default) header, so the receiver
/// rejects them rather than losing them.
fn deliver(sample: &Sample, on_message: &mut dyn FnMut(&Header, &[u8])) {
    let bytes = sample.payload().to_bytes();
    match decode_frame(&bytes) {
        Ok((h, p)) => on_message(&h, p),
        Err(_) => on_message(&Header::default(), &[]),
    }
}

/// Receives framed messages from one or more keys.
pub struct ZenohSubscriber {
    subs: Vec<(String, zenoh::pubsub::Subscriber<FifoChannelHandler<Sample>>)>,
    next: usize,
}

impl Subscriber for ZenohSubscriber {
    fn receive_with(
        &mut self,
        timeout: Duration,
        on_message: &mut dyn FnMut(&Header, &[u8]),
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
                    deliver(&sample, on_message);
                    self.next = (i + 1) % n;
                    return Ok(true);
                }
            }
            let left = deadline.saturating_duration_since(std::time::Instant::now());
            if left.is_zero() {
                return Ok(false);
            }
            // Sleep on the first subscriber's channel for a short slice, then look at all again.
            let (topic, sub) = &self.subs[self.next % n];
            let got = sub
                .recv_timeout(left.min(Duration::from_millis(2)))
                .map_err(|e| TransportError::Receive {
                    backend: BACKEND,
                    topic: topic.clone(),
                    message: e.to_string(),
                })?;
            if let Some(sample) = got {
                deliver(&sample, on_message);
                return Ok(true);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::message::validate;

    #[test]
    fn publish_and_receive_over_loopback_tcp() {
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap()
            .port();
        let ep = format!("tcp/127.0.0.1:{port}");
        let a = ZenohSession::open(&Endpoints {
            listen: vec![ep.clone()],
            connect: vec![],
        })
        .unwrap();
        let b = ZenohSession::open(&Endpoints {
            listen: vec![],
            connect: vec![ep],
        })
        .unwrap();
        let topic = super::super::topic_name(port as u64, "unit/zenoh");
        let mut sub = a.subscriber(std::slice::from_ref(&topic)).unwrap();
        let mut publisher = b.publisher(&topic).unwrap();
        std::thread::sleep(Duration::from_millis(300)); // let the subscription propagate
        let header = Header::new(5, 1, 2, 200_000, [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]);
        publisher
            .publish_with(header, 70_000, &mut |p| {
                p.iter_mut().enumerate().for_each(|(i, b)| *b = (i % 251) as u8)
            })
            .unwrap();
        let (h, p) = sub
            .receive(Duration::from_secs(5))
            .unwrap()
            .expect("message over zenoh");
        validate(&h, &p, Some(5)).unwrap();
        assert_eq!((h.sender, h.frame, p.len(), p[300]), (1, 2, 70_000, (300 % 251) as u8));
    }

    #[test]
    fn unreachable_endpoint_is_an_error() {
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap()
            .port();
        let err = ZenohSession::open(&Endpoints {
            listen: vec![],
            connect: vec![format!("tcp/127.0.0.1:{port}")],
        });
        assert!(err.is_err(), "nothing listens on port {port}");
    }
}
