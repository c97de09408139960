//! Message authentication: every message of a run carries a keyed BLAKE3
//! MAC over its header and payload, and its publisher's sequence number.
//!
//! `v2x run` draws a [`RunSecret`] (32 bytes from the operating system),
//! derives one [`StreamKey`] per [`Stream`] (agent i's messages on
//! `agent/<i>`, the channel's on `link` and on `fate`) and gives each child,
//! over its stdin control pipe, only the keys of the streams it publishes
//! or reads ([`Keys`]): an agent cannot forge another agent's messages or
//! the channel's. A publisher seals with a [`Sealer`] (sequence number,
//! payload length, MAC over the payload, then the header); a receiver checks with a [`Verifier`]: the MAC
//! first (nothing unauthenticated is parsed further), then the structure
//! ([`crate::validate`]), then that the sender is the stream's, then the
//! replay window. A message that fails is a [`Rejection`] with its reason,
//! never a panic.

use crate::error::WireError;
use crate::header::{Header, MAC_BYTES, MAGIC, VERSION};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// Payloads from this size on are hashed on every core (BLAKE3's tree
/// hashing); below it the threads cost more than they save.
const PARALLEL_HASH_BYTES: usize = 256 << 10;

/// The key derivation's context string (BLAKE3 `derive_key`): fixed, unique
/// to this use.
const KEY_CONTEXT: &str = "v2x 2026-12-15 per-run stream message key";

/// One publisher's messages on one topic: what a key authenticates.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Stream {
    /// Agent i's messages on `agent/<i>`.
    Agent(u32),
    /// The channel's messages to the ego on `link`.
    Link,
    /// The channel's fates on `fate`.
    Fate,
    /// The channel's receiver reports to agent i on `report/<i>` (`crate::report`).
    Report(u32),
}

impl Stream {
    /// The topic name within the run (`agent/3`, `link`, `fate`).
    pub fn name(&self) -> String {
        match self {
            Stream::Agent(i) => format!("agent/{i}"),
            Stream::Link => "link".into(),
            Stream::Fate => "fate".into(),
            Stream::Report(i) => format!("report/{i}"),
        }
    }
}

impl std::fmt::Display for Stream {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.name())
    }
}

/// The run's secret. Never printed (its `Debug` is redacted), never
/// serialised: only the stream keys derived from it leave `v2x run`.
#[derive(Clone)]
pub struct RunSecret([u8; 32]);

impl std::fmt::Debug for RunSecret {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("RunSecret(redacted)")
    }
}

impl RunSecret {
    /// 32 bytes from the operating system's generator. (The one draw of a
    /// run that is not seeded: it decides no result, only who may speak.)
    pub fn generate() -> Result<RunSecret, AuthError> {
        let mut b = [0u8; 32];
        getrandom::fill(&mut b).map_err(|e| AuthError::Entropy(e.to_string()))?;
        Ok(RunSecret(b))
    }

    /// A given secret (tests and the fuzzer, which must hold the key).
    pub fn from_bytes(b: [u8; 32]) -> RunSecret {
        RunSecret(b)
    }

    /// The key of `stream` in run `run_id`.
    pub fn stream_key(&self, run_id: u64, stream: Stream) -> StreamKey {
        let mut h = blake3::Hasher::new_derive_key(KEY_CONTEXT);
        h.update(&self.0);
        h.update(&run_id.to_le_bytes());
        h.update(stream.name().as_bytes());
        StreamKey(*h.finalize().as_bytes())
    }
}

/// A stream's MAC key. `Debug` is redacted so a key never reaches a log
/// through an error message; on the control pipe it travels as hex.
#[derive(Clone, PartialEq, Eq)]
pub struct StreamKey([u8; 32]);

impl std::fmt::Debug for StreamKey {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("StreamKey(redacted)")
    }
}

impl Serialize for StreamKey {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        let hex: String = self.0.iter().map(|b| format!("{b:02x}")).collect();
        s.serialize_str(&hex)
    }
}

impl<'de> Deserialize<'de> for StreamKey {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<StreamKey, D::Error> {
        let hex = String::deserialize(d)?;
        let bad = || serde::de::Error::custom("a stream key is 64 hex digits");
        if hex.len() != 64 || !hex.is_ascii() {
            return Err(bad());
        }
        let mut b = [0u8; 32];
        for (i, out) in b.iter_mut().enumerate() {
            *out = u8::from_str_radix(&hex[2 * i..2 * i + 2], 16).map_err(|_| bad())?;
        }
        Ok(StreamKey(b))
    }
}

/// The keys a process holds, by stream name, and its TLS credentials for
/// zenoh: what `v2x run` sends each child as its first command.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Keys {
    pub streams: BTreeMap<String, StreamKey>,
    /// zenoh over TLS: the run's certificate authority and this process's
    /// own certificate and key (mutual TLS).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tls: Option<TlsCredentials>,
}

/// One peer's TLS identity in a run, as PEM text: the run's certificate
/// authority (the only one it trusts), its certificate (signed by that
/// authority, its common name naming the process) and its private key.
/// `Debug` leaves the key out.
#[derive(Clone, PartialEq, Serialize, Deserialize)]
pub struct TlsCredentials {
    pub ca_pem: String,
    pub cert_pem: String,
    pub key_pem: String,
}

impl std::fmt::Debug for TlsCredentials {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("TlsCredentials(redacted)")
    }
}

impl Keys {
    /// The keys of `streams`, derived from `secret`.
    pub fn of(secret: &RunSecret, run_id: u64, streams: &[Stream]) -> Keys {
        Keys {
            streams: streams
                .iter()
                .map(|&s| (s.name(), secret.stream_key(run_id, s)))
                .collect(),
            tls: None,
        }
    }

    /// The key of `stream`, or an error naming it.
    pub fn get(&self, stream: Stream) -> Result<StreamKey, AuthError> {
        self.streams
            .get(&stream.name())
            .cloned()
            .ok_or(AuthError::MissingKey(stream.name()))
    }
}

/// A key could not be had.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum AuthError {
    #[error("no key for stream '{0}' among the keys this process was given")]
    MissingKey(String),
    #[error("the operating system's random generator failed: {0}")]
    Entropy(String),
}

/// The MAC of a message computed as it is written: the payload bytes in
/// order, in any pieces, then the header (its `mac` field zero). The
/// payload goes first so BLAKE3's tree hashing starts on a chunk boundary
/// and spreads over every core from the first byte (header first costs
/// 40% more at 8 MiB); the header's fixed size at the end keeps the input
/// unambiguous.
pub struct MacState {
    hasher: blake3::Hasher,
}

impl MacState {
    /// Starts a MAC under `key`.
    pub fn new(key: &StreamKey) -> MacState {
        MacState {
            hasher: blake3::Hasher::new_keyed(&key.0),
        }
    }

    /// The next payload bytes.
    pub fn update(&mut self, bytes: &[u8]) {
        if bytes.len() >= PARALLEL_HASH_BYTES {
            self.hasher.update_rayon(bytes);
        } else {
            self.hasher.update(bytes);
        }
    }

    /// The MAC once the whole payload went in: `header` (sequence number
    /// and payload length set; its `mac` field is taken as zero) last.
    /// BLAKE3's output truncated to [`MAC_BYTES`].
    pub fn finish(mut self, header: &Header) -> [u8; MAC_BYTES] {
        let mut h = *header;
        h.mac = [0; MAC_BYTES];
        self.hasher.update(&h.to_bytes());
        let mut out = [0u8; MAC_BYTES];
        out.copy_from_slice(&self.hasher.finalize().as_bytes()[..MAC_BYTES]);
        out
    }
}

/// The MAC of `payload` followed by `header` (its `mac` field ignored).
pub fn mac(key: &StreamKey, header: &Header, payload: &[u8]) -> [u8; MAC_BYTES] {
    let mut m = MacState::new(key);
    m.update(payload);
    m.finish(header)
}

/// BLAKE3's chunk, the leaf of its tree.
const CHUNK: usize = 1024;

/// Payloads from this size on are copied and hashed on two threads by
/// [`copy_and_mac`] (below it, a copy then the MAC hashed on every core is
/// faster: `v2x bench mac`, 1 MB).
const PARALLEL_COPY_BYTES: usize = 4 << 20;

/// Feeds bytes `range` of the MAC's input (`payload` then `header`) to
/// `hasher`, copying the payload's part of it into `dst` (whose first byte
/// is the payload's byte `range.start`) piece by piece, so each piece is
/// hashed while it is in cache.
fn copy_and_feed(
    hasher: &mut blake3::Hasher,
    range: std::ops::Range<usize>,
    payload: &[u8],
    header: &[u8],
    dst: &mut [std::mem::MaybeUninit<u8>],
) {
    const PIECE: usize = 64 << 10;
    let p = payload.len();
    let in_payload = range.start.min(p)..range.end.min(p);
    let mut at = 0;
    for src in payload[in_payload.clone()].chunks(PIECE) {
        let written = dst[at..at + src.len()].write_copy_of_slice(src);
        hasher.update(written);
        at += src.len();
    }
    if range.end > p {
        hasher.update(&header[range.start.max(p) - p..range.end - p]);
    }
}

/// Copies `payload` into `dst` (memory not initialised yet, e.g. a
/// shared-memory loan; exactly `payload.len()` bytes, all written) and
/// returns the MAC of (`payload`, `header`), equal to [`mac`]'s: the two
/// halves of BLAKE3's tree are each copied and hashed on their own thread,
/// every piece hashed right after it is copied. A large message is thus
/// written once and authenticated in about the time of the copy alone on
/// one core. Small payloads take the plain path.
pub fn copy_and_mac(
    key: &StreamKey,
    header: &Header,
    payload: &[u8],
    dst: &mut [std::mem::MaybeUninit<u8>],
) -> [u8; MAC_BYTES] {
    use blake3::hazmat::{HasherExt, Mode, merge_subtrees_non_root, merge_subtrees_root};
    assert_eq!(
        dst.len(),
        payload.len(),
        "copy_and_mac: the destination is the payload's size"
    );
    let mut h = *header;
    h.mac = [0; MAC_BYTES];
    let head = h.to_bytes();
    if payload.len() < PARALLEL_COPY_BYTES {
        let written = dst.write_copy_of_slice(payload);
        return mac(key, header, written);
    }
    let n = payload.len() + head.len();
    let chunks = n.div_ceil(CHUNK);
    // The root's left child: the largest power-of-two count of chunks below the total.
    let left = (1usize << (usize::BITS - 1 - (chunks - 1).leading_zeros())) * CHUNK;
    let mode = Mode::KeyedHash(&key.0);
    let subtree = |range: std::ops::Range<usize>, dst: &mut [std::mem::MaybeUninit<u8>]| {
        let mut hasher = blake3::Hasher::new_keyed(&key.0);
        hasher.set_input_offset(range.start as u64);
        copy_and_feed(&mut hasher, range, payload, &head, dst);
        hasher.finalize_non_root()
    };
    let p = payload.len();
    let root = if n - left >= left / 2 {
        // Balanced enough: one thread per child of the root.
        let (d_left, d_right) = dst.split_at_mut(left.min(p));
        let (l, r) = rayon::join(|| subtree(0..left, d_left), || subtree(left..n, d_right));
        merge_subtrees_root(&l, &r, mode)
    } else {
        // The left child holds nearly everything: its two halves on two
        // threads, the short right child after.
        let half = left / 2;
        let (d_a, rest) = dst.split_at_mut(half);
        let (d_b, d_right) = rest.split_at_mut(left.min(p) - half);
        let (a, b) = rayon::join(|| subtree(0..half, d_a), || subtree(half..left, d_b));
        let l = merge_subtrees_non_root(&a, &b, mode);
        let r = subtree(left..n, d_right);
        merge_subtrees_root(&l, &r, mode)
    };
    let mut out = [0u8; MAC_BYTES];
    out.copy_from_slice(&root.as_bytes()[..MAC_BYTES]);
    out
}

/// Seals one stream's messages: numbers them and computes their MAC.
pub struct Sealer {
    key: StreamKey,
    next_seq: u64,
}

impl Sealer {
    pub fn new(key: StreamKey) -> Sealer {
        Sealer { key, next_seq: 0 }
    }

    /// Gives `header` the next sequence number and `payload_len`, and
    /// starts its MAC: feed it the payload, then put `finish(header)` in `mac`.
    pub fn begin(&mut self, header: &mut Header, payload_len: usize) -> MacState {
        self.number(header, payload_len);
        MacState::new(&self.key)
    }

    /// Gives `header` the next sequence number and `payload_len`.
    fn number(&mut self, header: &mut Header, payload_len: usize) {
        header.seq = self.next_seq;
        self.next_seq += 1;
        header.payload_len = payload_len as u64;
    }

    /// Seals a message while copying its `payload` into `dst` (uninitialised,
    /// the payload's size): [`copy_and_mac`].
    pub fn seal_copying(&mut self, header: &mut Header, payload: &[u8], dst: &mut [std::mem::MaybeUninit<u8>]) {
        self.number(header, payload.len());
        header.mac = copy_and_mac(&self.key, header, payload, dst);
    }

    /// Seals a message whose payload is written already.
    pub fn seal(&mut self, header: &mut Header, payload: &[u8]) {
        let mut m = self.begin(header, payload.len());
        m.update(payload);
        header.mac = m.finish(header);
    }
}

/// Why a received message was not accepted.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Rejection {
    /// Not made with the stream's key: forged, of another run, corrupted,
    /// or sent on another stream's topic.
    #[error("bad MAC")]
    BadMac,
    /// Authentic, but its sequence number was seen already or is too old.
    #[error("replay: sequence number {seq} {why}")]
    Replay { seq: u64, why: &'static str },
    /// Authentic, but names another sender than its stream's.
    #[error("sender {claimed} on stream {stream}")]
    WrongSender { claimed: u32, stream: Stream },
    /// Not a message of this format, or authentic but failing validation.
    #[error("malformed: {0}")]
    Malformed(WireError),
    /// Authentic, but for a frame the receiver takes no message of (of no
    /// frame of the run, ahead of the clock, or far behind it).
    #[error("frame {frame} outside the frames taken now ({taken})")]
    OutOfWindow { frame: u64, taken: String },
}

impl Rejection {
    /// The reason as counted in reports.
    pub fn reason(&self) -> &'static str {
        match self {
            Rejection::BadMac => "bad mac",
            Rejection::Replay { .. } => "replay",
            Rejection::WrongSender { .. } => "wrong sender",
            Rejection::Malformed(_) => "malformed",
            Rejection::OutOfWindow { .. } => "frame out of window",
        }
    }
}

/// Sequence numbers a stream accepts: each at most once, and none more than
/// [`ReplayWindow::SPAN`] behind the highest seen (a sliding bitmap, as
/// IPsec's anti-replay window).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ReplayWindow {
    highest: Option<u64>,
    /// Bit k: `highest - k` was seen.
    seen: u64,
}

impl ReplayWindow {
    /// How far behind the highest a number may come.
    pub const SPAN: u64 = 64;

    /// Accepts `seq` once.
    pub fn accept(&mut self, seq: u64) -> Result<(), Rejection> {
        match self.highest {
            None => {
                self.highest = Some(seq);
                self.seen = 1;
            }
            Some(top) if seq > top => {
                let shift = seq - top;
                self.seen = if shift >= Self::SPAN { 0 } else { self.seen << shift };
                self.seen |= 1;
                self.highest = Some(seq);
            }
            Some(top) => {
                let back = top - seq;
                if back >= Self::SPAN {
                    return Err(Rejection::Replay {
                        seq,
                        why: "is older than the replay window",
                    });
                }
                if self.seen & (1 << back) != 0 {
                    return Err(Rejection::Replay {
                        seq,
                        why: "was seen already",
                    });
                }
                self.seen |= 1 << back;
            }
        }
        Ok(())
    }
}

/// Checks one stream's messages.
#[derive(Clone)]
pub struct Verifier {
    stream: Stream,
    key: StreamKey,
    run_id: u64,
    window: ReplayWindow,
}

impl Verifier {
    pub fn new(stream: Stream, key: StreamKey, run_id: u64) -> Verifier {
        Verifier {
            stream,
            key,
            run_id,
            window: ReplayWindow::default(),
        }
    }

    pub fn stream(&self) -> Stream {
        self.stream
    }

    /// Accepts an authentic message once: format and version, MAC, the
    /// stream's sender, replay window. Its structure is not checked: the
    /// channel hands an authentic but malformed agent message to the
    /// emulator, which gives it its ledger fate ("rejected").
    pub fn authenticate(&mut self, header: &Header, payload: &[u8]) -> Result<(), Rejection> {
        if header.magic != MAGIC {
            return Err(Rejection::Malformed(WireError::BadMagic { found: header.magic }));
        }
        if header.version != VERSION {
            return Err(Rejection::Malformed(WireError::UnsupportedVersion {
                found: header.version,
                supported: VERSION,
            }));
        }
        let expected = mac(&self.key, header, payload);
        if !constant_time_eq::constant_time_eq_16(&expected, &header.mac) {
            return Err(Rejection::BadMac);
        }
        if let Stream::Agent(i) | Stream::Report(i) = self.stream
            && header.sender != i
        {
            return Err(Rejection::WrongSender {
                claimed: header.sender,
                stream: self.stream,
            });
        }
        self.window.accept(header.seq)
    }

    /// [`Verifier::authenticate`], then the structure ([`crate::validate`]).
    pub fn check(&mut self, header: &Header, payload: &[u8]) -> Result<(), Rejection> {
        self.authenticate(header, payload)?;
        crate::validate(header, payload, Some(self.run_id)).map_err(Rejection::Malformed)
    }
}

/// Most rejected messages a process takes before it gives up: hostile
/// input is counted and skipped, but a flood past this is a fault to
/// report, not to absorb for ever.
pub const MAX_REJECTED: u64 = 10_000;

/// Examples of rejections a report keeps (the first ones).
const EXAMPLES: usize = 8;

/// Rejected messages of a process, by stream and reason.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct RejectionCounts {
    pub total: u64,
    /// stream name -> reason -> count.
    pub by_stream: BTreeMap<String, BTreeMap<String, u64>>,
    /// The first few, each with what it claimed to be.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub examples: Vec<String>,
}

impl RejectionCounts {
    /// Counts one rejection of a message with `header` on `stream`.
    pub fn record(&mut self, stream: &str, header: &Header, why: &Rejection) {
        self.total += 1;
        *self
            .by_stream
            .entry(stream.to_string())
            .or_default()
            .entry(why.reason().to_string())
            .or_default() += 1;
        if self.examples.len() < EXAMPLES {
            self.examples.push(format!(
                "{stream}: {why} (claims sender {} frame {} seq {})",
                header.sender, header.frame, header.seq
            ));
        }
    }

    /// Nothing was rejected.
    pub fn is_empty(&self) -> bool {
        self.total == 0
    }

    /// Adds another process's counts.
    pub fn merge(&mut self, other: &RejectionCounts) {
        self.total += other.total;
        for (stream, reasons) in &other.by_stream {
            let mine = self.by_stream.entry(stream.clone()).or_default();
            for (reason, n) in reasons {
                *mine.entry(reason.clone()).or_default() += n;
            }
        }
        let room = EXAMPLES.saturating_sub(self.examples.len());
        self.examples.extend(other.examples.iter().take(room).cloned());
    }

    /// Counts one rejection; past [`MAX_REJECTED`] the error to stop with.
    pub fn reject(&mut self, stream: &str, header: &Header, why: &Rejection) -> Result<(), String> {
        self.record(stream, header, why);
        self.over_limit().map_or(Ok(()), Err)
    }

    /// Past [`MAX_REJECTED`]: the error to stop with.
    pub fn over_limit(&self) -> Option<String> {
        (self.total > MAX_REJECTED).then(|| {
            format!(
                "more than {MAX_REJECTED} rejected messages ({:?}); first: {}",
                self.by_stream,
                self.examples.first().map_or("-", String::as_str)
            )
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{DType, Message, TensorSpec};

    fn secret() -> RunSecret {
        RunSecret::from_bytes([7; 32])
    }

    fn message(sender: u32, frame: u64) -> Message {
        let h = Header::new(5, sender, frame, frame * 100_000, [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]);
        let data: Vec<u8> = (0..64u8).collect();
        Message::build(h, 0, &[(TensorSpec::raw("bev", DType::U8, &[64]), &data[..])]).unwrap()
    }

    #[test]
    fn a_sealed_message_is_accepted_once_and_every_forgery_has_its_reason() {
        let key = secret().stream_key(5, Stream::Agent(1));
        let mut sealer = Sealer::new(key.clone());
        let mut verifier = Verifier::new(Stream::Agent(1), key, 5);
        let mut m = message(1, 3);
        sealer.seal(&mut m.header, &m.payload);
        assert_eq!(m.header.seq, 0);
        assert_eq!(verifier.check(&m.header, &m.payload), Ok(()));
        assert_eq!(verifier.check(&m.header, &m.payload).unwrap_err().reason(), "replay");

        // Another stream's key (agent 2 publishing as agent 1), another run's secret.
        for key in [
            secret().stream_key(5, Stream::Agent(2)),
            RunSecret::from_bytes([8; 32]).stream_key(5, Stream::Agent(1)),
            secret().stream_key(6, Stream::Agent(1)),
        ] {
            let mut forged = message(1, 4);
            Sealer::new(key).seal(&mut forged.header, &forged.payload);
            assert_eq!(verifier.check(&forged.header, &forged.payload), Err(Rejection::BadMac));
        }
        // One payload bit, one header field changed after sealing.
        let mut next = message(1, 4);
        sealer.seal(&mut next.header, &next.payload);
        let mut flipped = next.payload.clone();
        flipped[9] ^= 1;
        assert_eq!(verifier.check(&next.header, &flipped), Err(Rejection::BadMac));
        let mut moved = next.header;
        moved.frame = 40;
        assert_eq!(verifier.check(&moved, &next.payload), Err(Rejection::BadMac));
        // Its own key, another sender's name in the header.
        let mut other = message(2, 5);
        sealer.seal(&mut other.header, &other.payload);
        assert_eq!(
            verifier.check(&other.header, &other.payload).unwrap_err().reason(),
            "wrong sender"
        );
        // Authentic but malformed: `authenticate` takes it, `check` does not.
        let mut bad = message(1, 6);
        bad.header.tensors[0].dtype = 99;
        sealer.seal(&mut bad.header, &bad.payload);
        assert_eq!(verifier.clone().authenticate(&bad.header, &bad.payload), Ok(()));
        assert_eq!(
            verifier.check(&bad.header, &bad.payload).unwrap_err().reason(),
            "malformed"
        );
        // Junk.
        assert_eq!(
            verifier.check(&Header::default(), &[]).unwrap_err().reason(),
            "malformed"
        );
        // The genuine next one is still taken after all that.
        assert_eq!(verifier.check(&next.header, &next.payload), Ok(()));
    }

    #[test]
    fn rejections_are_counted_by_stream_and_reason_and_merge() {
        let h = Header::default();
        let mut a = RejectionCounts::default();
        a.record("agent/1", &h, &Rejection::BadMac);
        a.record("agent/1", &h, &Rejection::BadMac);
        let mut b = RejectionCounts::default();
        b.record(
            "link",
            &h,
            &Rejection::Replay {
                seq: 3,
                why: "was seen already",
            },
        );
        a.merge(&b);
        assert_eq!(a.total, 3);
        assert_eq!(a.by_stream["agent/1"]["bad mac"], 2);
        assert_eq!(a.by_stream["link"]["replay"], 1);
        assert_eq!(a.examples.len(), 3);
        assert!(a.over_limit().is_none());
        a.total = MAX_REJECTED + 1;
        assert!(a.over_limit().unwrap().contains("bad mac"));
    }

    #[test]
    fn the_replay_window_takes_each_number_once_and_nothing_too_old() {
        let mut w = ReplayWindow::default();
        for seq in [0, 1, 5, 3, 2, 4, 100] {
            assert_eq!(w.accept(seq), Ok(()), "{seq}");
        }
        for seq in [5, 100, 36] {
            assert!(w.accept(seq).is_err(), "{seq} again or too old");
        }
        assert_eq!(w.accept(37), Ok(()), "63 behind the highest is inside");
        assert_eq!(w.accept(1_000), Ok(()));
        assert!(w.accept(100).is_err());
    }

    #[test]
    fn keys_travel_as_hex_and_never_print() {
        let keys = Keys::of(&secret(), 5, &[Stream::Link, Stream::Agent(0)]);
        let json = serde_json::to_string(&keys).unwrap();
        let back: Keys = serde_json::from_str(&json).unwrap();
        assert_eq!(back, keys);
        assert_eq!(back.get(Stream::Link), Ok(secret().stream_key(5, Stream::Link)));
        assert_eq!(back.get(Stream::Fate), Err(AuthError::MissingKey("fate".into())));
        let shown = format!("{keys:?} {:?}", secret());
        assert!(shown.contains("redacted") && !shown.contains("07"), "{shown}");
        assert!(serde_json::from_str::<Keys>(r#"{"streams":{"link":"zz"}}"#).is_err());
        assert_ne!(
            secret().stream_key(5, Stream::Link),
            secret().stream_key(5, Stream::Fate)
        );
    }

    #[test]
    fn copying_and_hashing_on_two_threads_gives_the_mac_and_the_bytes() {
        let key = secret().stream_key(1, Stream::Link);
        let mut h = Header::new(1, 0, 3, 0, [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]);
        // Below, at and around powers of two of chunks, odd sizes, both tree shapes.
        for size in [
            1000,
            (4 << 20) - 1337,
            (4 << 20) - 100,
            1 << 20,
            (4 << 20) + 1,
            3 * (1 << 21) + 7,
            (2 << 20) - 1,
            (5 << 20) + 333,
            8 << 20,
        ] {
            let payload: Vec<u8> = (0..size)
                .map(|i| (i as u32).wrapping_mul(2_654_435_761) as u8)
                .collect();
            h.payload_len = size as u64;
            let mut dst = vec![std::mem::MaybeUninit::<u8>::uninit(); size];
            let tag = copy_and_mac(&key, &h, &payload, &mut dst);
            assert_eq!(tag, mac(&key, &h, &payload), "size {size}");
            // (The copied bytes are checked where they can be read: transport's publish test.)
        }
    }

    #[test]
    fn the_mac_written_in_pieces_equals_the_mac_of_the_whole() {
        let key = secret().stream_key(1, Stream::Link);
        let h = Header::new(1, 0, 0, 0, [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]);
        let payload: Vec<u8> = (0..600_000u32).map(|i| (i * 31 % 251) as u8).collect();
        let mut m = MacState::new(&key);
        for piece in payload.chunks(70_001) {
            m.update(piece);
        }
        assert_eq!(m.finish(&h), mac(&key, &h, &payload));
    }
}
