//! The emulator core, sans-IO: received messages and time in; what the
//! receiver gets (re-encoded messages with their arrival times) and every
//! message's fate out.
//!
//! Per received message: validate (a malformed one is "rejected" with the
//! decoder's reason), encode each tensor with the link's codec chain (bytes
//! on the air shrink accordingly), add the link's pose noise to the
//! transmitted sender pose, and hand it to the link model (the channel's
//! publisher seals what goes out). When the
//! link model decides its fate, an arriving message is released together
//! with its outcome.

use crate::fate::{Fate, Outcome};
use crate::link::{Change, LinkModel, Submission};
use crate::pose_noise;
use sim::scenario::channel::ResolvedChannel;
use std::collections::{BTreeMap, BTreeSet};
use wire::codec::{Chain, CodecError};
use wire::{DType, HEADER_BYTES, Header, Message, TensorSpec, validate};

/// What the emulator emits.
#[derive(Debug, Clone, PartialEq)]
pub struct Output {
    pub outcome: Outcome,
    /// The message as received at the ego (delivered and late only).
    pub message: Option<Message>,
}

/// The emulator of one run.
#[derive(Debug)]
pub struct Emulator {
    model: LinkModel,
    chains: Vec<Chain>,
    noise: Vec<sim::scenario::channel::PoseNoise>,
    seed: u64,
    run_id: u64,
    ego: usize,
    in_flight: BTreeMap<u64, Message>,
    /// Fates decided at once (rejections, sender down, skipped), in order.
    immediate: std::collections::VecDeque<Output>,
    next_rejected_seq: u64,
    /// (sender, frame) pairs given to the emulator by [`Emulator::offer`] or
    /// [`Emulator::sender_down_from`]: in realtime a message racing its
    /// sender's death must not get a second fate.
    claimed: BTreeSet<(usize, u64)>,
    /// Realtime: frames below this are forgotten by `claimed` ([`Emulator::forget_before`]).
    forgotten_below: u64,
    /// Realtime: senders that are down, with the next frame whose "sender
    /// down" fate is still to come (fates come as their frames come due,
    /// not all at once: a long run would hold one per remaining frame).
    down: BTreeMap<usize, u64>,
}

impl Emulator {
    /// One link per agent of `channel` (the ego's own link is unused but
    /// kept so indices match agent indices); `seed` (the world's) seeds every
    /// draw of the link model and the pose noise.
    pub fn new(channel: &ResolvedChannel, seed: u64, run_id: u64) -> Emulator {
        let links = &channel.links;
        // The scenario's schedules, each step at its frame's capture time.
        let mut changes: Vec<(f64, Change)> = Vec::new();
        for (sender, l) in links.iter().enumerate() {
            for s in &l.schedule {
                let change = Change::Link {
                    sender,
                    rate_mbps: s.rate_mbps,
                    latency_ms: s.latency_ms,
                    jitter: s.jitter,
                    loss: s.loss,
                };
                changes.push((channel.frame_time_us(s.from_frame), change));
            }
        }
        for s in &channel.medium_schedule {
            let change = Change::Medium {
                bps: s.shared_medium_mbps * 1e6,
            };
            changes.push((channel.frame_time_us(s.from_frame), change));
        }
        Emulator {
            model: LinkModel::new(links.clone(), channel.shared_medium_mbps.map(|m| m * 1e6), seed)
                .with_schedule(changes),
            chains: links
                .iter()
                .map(|l| Chain {
                    stages: l.codec.clone(),
                    zlib_level: l.zlib_level,
                })
                .collect(),
            noise: links.iter().map(|l| l.pose_noise).collect(),
            seed,
            run_id,
            ego: channel.ego,
            in_flight: BTreeMap::new(),
            immediate: std::collections::VecDeque::new(),
            next_rejected_seq: 1 << 62,
            claimed: BTreeSet::new(),
            forgotten_below: 0,
            down: BTreeMap::new(),
        }
    }

    /// The link model (for inspection).
    pub fn model(&self) -> &LinkModel {
        &self.model
    }

    /// An outcome decided at `now_us` without the air (rejected, sender
    /// down, skipped, or the ego's own data), numbered from the sequence
    /// kept apart from the link's.
    fn unsent_now(
        &mut self,
        sender: usize,
        frame: u64,
        fate: Fate,
        reason: &str,
        capture_time_us: u64,
        now_us: f64,
    ) -> Outcome {
        let seq = self.next_rejected_seq;
        self.next_rejected_seq += 1;
        Outcome::unsent(seq, sender, frame, fate, reason, capture_time_us, now_us.ceil() as u64)
    }

    fn rejected(&mut self, sender: usize, frame: u64, capture_time_us: u64, now_us: f64, reason: String) {
        let outcome = self.unsent_now(sender, frame, Fate::Rejected, &reason, capture_time_us, now_us);
        self.immediate.push_back(Output { outcome, message: None });
    }

    /// A message from a sender at `now_us`. Returns the bytes it will put on
    /// the air, or `None` when it was rejected.
    pub fn on_message(&mut self, now_us: f64, header: &Header, payload: &[u8], senders: usize) -> Option<u64> {
        self.on_message_owned(now_us, header, payload.to_vec(), senders)
    }

    /// Like `on_message`, taking the payload by value (no copy when no codec applies).
    pub fn on_message_owned(&mut self, now_us: f64, header: &Header, payload: Vec<u8>, senders: usize) -> Option<u64> {
        let (sender, frame, t) = (header.sender as usize, header.frame, header.capture_time_us);
        if let Err(e) = validate(header, &payload, Some(self.run_id)) {
            self.rejected(
                sender.min(senders.saturating_sub(1)),
                frame,
                t,
                now_us,
                format!("invalid message: {e}"),
            );
            return None;
        }
        if sender >= senders {
            self.rejected(0, frame, t, now_us, format!("unknown sender {sender}"));
            return None;
        }
        if sender == self.ego {
            // The ego's own data never goes on the air: delivered locally, as is.
            let local = self.unsent_now(sender, frame, Fate::Delivered, "local (ego)", t, now_us);
            self.immediate.push_back(Output {
                outcome: Outcome {
                    arrival_time_us: Some(t.max(now_us.ceil() as u64)),
                    total_latency_us: Some((now_us.ceil() as u64).saturating_sub(t)),
                    ..local
                },
                message: Some(Message {
                    header: *header,
                    payload,
                }),
            });
            return Some(0);
        }
        let encoded = match self.encode(header, payload, sender) {
            Ok(m) => m,
            Err(e) => {
                self.rejected(sender, frame, t, now_us, format!("cannot encode: {e}"));
                return None;
            }
        };
        let bytes = (HEADER_BYTES + encoded.payload.len()) as u64;
        let seq = self.model.submit(
            now_us,
            Submission {
                sender,
                frame,
                capture_time_us: t,
                message_bytes: bytes,
            },
        );
        self.in_flight.insert(seq, encoded);
        Some(self.model.params(sender).bytes_on_air(bytes))
    }

    /// Codec chain and pose noise of `sender`'s link applied to a valid message.
    fn encode(&self, header: &Header, payload: Vec<u8>, sender: usize) -> Result<Message, CodecError> {
        let chain = &self.chains[sender];
        let off = pose_noise::draw(&self.noise[sender], self.seed, sender, header.frame);
        if chain.stages.is_empty() {
            // No codec: the payload goes on as it is; only the pose changes.
            let mut h = *header;
            h.pose = noisy_pose(&header.pose, off);
            return Ok(Message { header: h, payload });
        }
        // The autoencoder runs at the sender (it needs the model); here it is skipped.
        let lossless: Vec<_> = chain
            .stages
            .iter()
            .copied()
            .filter(|c| matches!(c, wire::CodecId::Lz4 | wire::CodecId::Zlib))
            .collect();
        let mut parts = Vec::new();
        for t in header.tensors() {
            let raw = &payload[t.offset as usize..(t.offset + t.len) as usize];
            let dtype = DType::from_u8(t.dtype).expect("validated");
            let name = t.name_str().expect("validated").to_string();
            let sender_codecs: Vec<wire::CodecId> = t.codec_stages();
            let (bytes, codecs) = if let [lossy] = sender_codecs[..]
                && lossy.is_lossy()
            {
                // The sender's own lossy stage (the learned codec's latent,
                // or f16 / int8 its budget chose): the link's lossless stages still apply.
                let rest = Chain {
                    stages: lossless.clone(),
                    zlib_level: chain.zlib_level,
                };
                let mut codecs = sender_codecs;
                codecs.extend(&lossless);
                (rest.compress(raw)?, codecs)
            } else if !sender_codecs.is_empty() {
                // Already encoded by the sender otherwise: carried as is.
                (raw.to_vec(), sender_codecs)
            } else {
                // Lossy stages apply to f32 tensors only; others get the lossless part of the chain.
                let stages: Vec<_> = chain
                    .stages
                    .iter()
                    .copied()
                    .filter(|c| *c != wire::CodecId::Autoencoder)
                    .filter(|c| dtype == DType::F32 || lossless.contains(c))
                    .collect();
                let tensor_chain = Chain {
                    stages: stages.clone(),
                    zlib_level: chain.zlib_level,
                };
                (tensor_chain.encode(raw, dtype, t.dims())?, stages)
            };
            parts.push((
                TensorSpec {
                    name,
                    dtype,
                    shape: t.dims().to_vec(),
                    codecs,
                    len: bytes.len() as u64,
                    partial: t.flags & 1 == 1,
                },
                bytes,
            ));
        }
        let mut base = *header;
        base.pose = noisy_pose(&header.pose, off);
        let specs: Vec<(TensorSpec, &[u8])> = parts.iter().map(|(s, b)| (s.clone(), b.as_slice())).collect();
        Message::build(base, header.modality, &specs).map_err(|e| CodecError::Corrupt {
            codec: "relayout",
            message: e.to_string(),
        })
    }

    /// Records every frame-`frame` message of a sender that is down as lost.
    pub fn sender_down(&mut self, sender: usize, frame: u64, capture_time_us: u64, now_us: f64) {
        let outcome = self.unsent_now(sender, frame, Fate::Lost, "sender down", capture_time_us, now_us);
        self.immediate.push_back(Output { outcome, message: None });
    }

    /// Realtime: `sender` skipped frame `frame` (it was busy with an earlier
    /// one): the frame gets the fate "skipped", reason "compute busy", unless
    /// it has a fate coming already.
    pub fn sender_skipped(&mut self, sender: usize, frame: u64, capture_time_us: u64, now_us: f64) {
        if !self.claim(sender, frame) {
            return;
        }
        let outcome = self.unsent_now(
            sender,
            frame,
            Fate::Skipped,
            crate::fate::COMPUTE_BUSY,
            capture_time_us,
            now_us,
        );
        self.immediate.push_back(Output { outcome, message: None });
    }

    /// Realtime: forgets which (sender, frame) pairs have a fate for frames
    /// before `frame` (the channel takes no message that old any more), so
    /// the book holds a window of frames, not the whole run.
    pub fn forget_before(&mut self, frame: u64) {
        if frame > self.forgotten_below {
            self.forgotten_below = frame;
            self.claimed.retain(|&(_, f)| f >= frame);
        }
    }

    /// Takes (sender, frame) for a fate unless it has one, or its frame is
    /// older than what the book still remembers (then it had its fate).
    fn claim(&mut self, sender: usize, frame: u64) -> bool {
        frame >= self.forgotten_below && self.claimed.insert((sender, frame))
    }

    /// Realtime: takes a message unless its (sender, frame) already has a
    /// fate coming (a duplicate, or its sender was declared down first).
    /// Returns whether it was taken.
    pub fn offer(&mut self, now_us: f64, header: &Header, payload: Vec<u8>, senders: usize) -> bool {
        if !self.claim(header.sender as usize, header.frame) {
            return false;
        }
        self.on_message_owned(now_us, header, payload, senders);
        true
    }

    /// Realtime: `sender` is down from frame `from_frame` on. Each of its
    /// frames gets the fate "sender down" when it comes due
    /// ([`Emulator::down_fates_until`]) unless it has a message already.
    pub fn sender_down_from(&mut self, sender: usize, from_frame: u64) {
        self.down.entry(sender).or_insert(from_frame);
    }

    /// Realtime: the "sender down" fates of every down sender's frames
    /// below `frames` captured by `until_us` (`frame_time` gives a frame's
    /// capture time), decided at `now_us`.
    pub fn down_fates_until(&mut self, until_us: f64, frames: u64, frame_time: impl Fn(u64) -> u64, now_us: f64) {
        let mut due = Vec::new();
        for (&sender, next) in self.down.iter_mut() {
            while *next < frames && frame_time(*next) as f64 <= until_us {
                due.push((sender, *next));
                *next += 1;
            }
        }
        for (sender, f) in due {
            // Not `claim`: a down sender's frames from its first unreported
            // one had no message, however old they are by now.
            if self.claimed.insert((sender, f)) {
                self.sender_down(sender, f, frame_time(f), now_us);
            }
        }
    }

    /// Runs the link model up to `t_us`.
    pub fn advance_to(&mut self, t_us: f64) {
        self.model.advance_to(t_us);
    }

    /// Runs until every message has a fate.
    pub fn drain(&mut self) {
        self.model.drain();
        let far = self
            .model
            .next_event()
            .unwrap_or(self.model.now_us())
            .max(self.model.now_us());
        self.model.advance_to(far + 1e12);
    }

    /// The next output due: rejections and sender-down fates first, then link outcomes in time order.
    pub fn poll(&mut self) -> Option<Output> {
        if let Some(o) = self.immediate.pop_front() {
            return Some(o);
        }
        let outcome = self.model.poll_output()?;
        let mut message = self.in_flight.remove(&outcome.seq).filter(|_| outcome.fate.arrives());
        if outcome.partial {
            message = message.map(|m| self.mask_lost_fragments(m, outcome.sender, &outcome.lost_fragments));
        }
        Some(Output { outcome, message })
    }

    /// A partially delivered message as the receiver gets it: the payload
    /// bytes of lost fragments zeroed, tensors that lost bytes flagged
    /// partial, and a `mask` tensor (u8 per fragment, 1 = received) appended.
    /// Fragment k covers bytes [k p, (k + 1) p) of the framed message
    /// (header first), p = MTU - fragment header.
    fn mask_lost_fragments(&self, m: Message, sender: usize, lost: &[u32]) -> Message {
        let params = self.model.params(sender);
        let per = params.mtu_bytes.saturating_sub(params.fragment_overhead_bytes).max(1) as usize;
        let fragments = params.fragments((HEADER_BYTES + m.payload.len()) as u64) as usize;
        let mut payload = m.payload;
        let mut mask = vec![1u8; fragments];
        let mut hit: Vec<(usize, usize)> = Vec::new();
        for &k in lost {
            let k = k as usize;
            mask[k.min(fragments - 1)] = 0;
            let start = (k * per).saturating_sub(HEADER_BYTES).min(payload.len());
            let end = ((k + 1) * per).saturating_sub(HEADER_BYTES).min(payload.len());
            payload[start..end].iter_mut().for_each(|b| *b = 0);
            hit.push((start, end));
        }
        let mut parts: Vec<(TensorSpec, Vec<u8>)> = m
            .header
            .tensors()
            .iter()
            .map(|t| {
                let (a, b) = (t.offset as usize, (t.offset + t.len) as usize);
                let partial = t.flags & 1 == 1 || hit.iter().any(|&(s, e)| s < b && a < e);
                let spec = TensorSpec {
                    name: t.name_str().unwrap_or("?").to_string(),
                    dtype: DType::from_u8(t.dtype).unwrap_or(DType::U8),
                    shape: t.dims().to_vec(),
                    codecs: t.codec_stages(),
                    len: t.len,
                    partial,
                };
                (spec, payload[a..b].to_vec())
            })
            .collect();
        // A message that already carries every tensor slot has no room for
        // the mask: its damaged tensors are still flagged partial.
        if parts.len() < wire::MAX_TENSORS {
            parts.push((TensorSpec::raw("mask", DType::U8, &[fragments as u32]), mask));
        }
        let specs: Vec<(TensorSpec, &[u8])> = parts.iter().map(|(s, b)| (s.clone(), b.as_slice())).collect();
        match Message::build(m.header, m.header.modality, &specs) {
            Ok(masked) => masked,
            // Cannot happen for a layout that passed validation; the zeroed
            // payload still goes out rather than a panic.
            Err(_) => Message {
                header: m.header,
                payload,
            },
        }
    }

    /// Messages whose fate is still open.
    pub fn pending(&self) -> usize {
        self.in_flight.len()
    }
}

/// The header pose with x, y and yaw offsets applied (the rotation gains a yaw about z).
fn noisy_pose(p: &wire::Pose, off: pose_noise::PoseOffset) -> wire::Pose {
    use nalgebra::{UnitQuaternion, Vector3};
    let q = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), off.dyaw) * p.rotation();
    let [x, y, z] = p.translation();
    wire::Pose::from_parts([x + off.dx, y + off.dy, z], &q)
}

#[cfg(test)]
mod tests {
    use super::*;
    use sim::scenario::Scenario;
    use std::path::Path;

    fn scenario(sets: &[&str]) -> Scenario {
        let file = Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios/dair_like.toml");
        // The shipped link's codec off: these tests set their own.
        let base = ["channel.default.codec=[]"];
        let sets: Vec<String> = base.iter().chain(sets).map(|s| s.to_string()).collect();
        sim::scenario::load(&file, &sets).unwrap()
    }

    fn emulator(s: &Scenario) -> Emulator {
        Emulator::new(&s.resolved_channel(), s.world.seed, 5)
    }

    #[test]
    fn the_egos_own_message_is_delivered_locally_without_bytes_on_air() {
        let s = scenario(&["channel.default.latency_ms=50"]);
        let mut e = emulator(&s);
        let m = bev_message(5, 0, 2);
        assert_eq!(e.on_message(200_000.0, &m.header, &m.payload, 2), Some(0));
        let out = e.poll().unwrap();
        assert_eq!(
            (out.outcome.fate, out.outcome.bytes_on_air, out.outcome.total_latency_us),
            (Fate::Delivered, 0, Some(0))
        );
        assert_eq!(out.message.unwrap(), m);
    }

    #[test]
    fn partial_delivery_zeroes_lost_fragments_and_attaches_a_mask() {
        let s = scenario(&[
            r#"channel.default.loss={ kind = "bernoulli", p = 0.2 }"#,
            "channel.default.partial_delivery=true",
        ]);
        let mut e = emulator(&s);
        let mut checked = 0;
        for f in 0..20 {
            let m = bev_message(5, 1, f);
            e.on_message(f as f64 * 100_000.0, &m.header, &m.payload, 2).unwrap();
            e.drain();
            let out = e.poll().unwrap();
            if out.outcome.fate == Fate::Lost {
                assert_eq!(
                    out.outcome.reason.as_deref().map(|r| r.contains("(first: 0)")),
                    Some(true),
                    "only a lost header loses the message"
                );
                continue;
            }
            let got = out.message.unwrap();
            validate(&got.header, &got.payload, Some(5)).unwrap();
            let (mask_desc, mask) = got.tensor("mask").unwrap();
            assert_eq!(mask_desc.dims(), &[47], "66 872 message bytes in 1448-byte fragments");
            assert_eq!(
                mask.iter().filter(|&&b| b == 0).count(),
                out.outcome.lost_fragments.len()
            );
            let (bev, bytes) = got.tensor("bev").unwrap();
            assert_eq!(bev.flags & 1 == 1, out.outcome.partial);
            for (k, &ok) in mask.iter().enumerate() {
                let start = (k * 1448).saturating_sub(1336);
                let end = ((k + 1) * 1448).saturating_sub(1336).min(bytes.len());
                let same = bytes[start..end] == m.payload[start..end];
                if ok == 1 {
                    assert!(same, "received fragment {k} is intact");
                } else {
                    assert!(bytes[start..end].iter().all(|&b| b == 0), "lost fragment {k} is zeroed");
                }
            }
            checked += out.outcome.partial as u32;
        }
        assert!(checked > 5, "20% fragment loss makes most messages partial ({checked})");
    }

    #[test]
    fn a_message_racing_its_senders_death_gets_one_fate() {
        let s = scenario(&[]);
        let mut e = emulator(&s);
        let m = bev_message(5, 1, 0);
        assert!(e.offer(0.0, &m.header, m.payload.clone(), 2));
        assert!(
            !e.offer(1.0, &m.header, m.payload.clone(), 2),
            "a duplicate is not taken"
        );
        // Down from frame 0: frame 0 already has a message, frames 1 and 2 are
        // lost as they come due (frame 2 at 200 ms).
        e.sender_down_from(1, 0);
        e.down_fates_until(150_000.0, 3, |f| f * 100_000, 150_000.0);
        assert_eq!(e.immediate.len(), 1, "only frame 1 is due at 150 ms");
        e.down_fates_until(f64::INFINITY, 3, |f| f * 100_000, 160_000.0);
        let late = bev_message(5, 1, 2);
        assert!(
            !e.offer(3.0, &late.header, late.payload, 2),
            "frame 2 already has its fate"
        );
        e.drain();
        let mut fates = Vec::new();
        while let Some(o) = e.poll() {
            fates.push((o.outcome.frame, o.outcome.fate, o.outcome.reason));
        }
        fates.sort_by_key(|f| f.0);
        assert_eq!(fates.len(), 3, "{fates:?}");
        assert_eq!((fates[0].0, &fates[0].1), (0, &Fate::Delivered));
        for f in &fates[1..] {
            assert_eq!((&f.1, f.2.as_deref()), (&Fate::Lost, Some("sender down")));
        }
    }

    #[test]
    fn a_skipped_frame_gets_one_skipped_fate_and_a_later_message_for_it_none() {
        let s = scenario(&[]);
        let mut e = emulator(&s);
        e.sender_skipped(1, 4, 400_000, 650_000.0);
        e.sender_skipped(1, 4, 400_000, 660_000.0);
        let m = bev_message(5, 1, 4);
        assert!(!e.offer(670_000.0, &m.header, m.payload, 2), "frame 4 has its fate");
        e.drain();
        let o = e.poll().expect("one fate").outcome;
        assert_eq!(
            (o.sender, o.frame, &o.fate, o.reason.as_deref()),
            (1, 4, &Fate::Skipped, Some("compute busy"))
        );
        assert_eq!(
            (o.capture_time_us, o.submit_time_us, o.bytes_on_air),
            (400_000, 650_000, 0)
        );
        assert!(e.poll().is_none(), "a second skip of the same frame is ignored");
    }

    #[test]
    fn a_partial_message_with_every_tensor_slot_taken_is_flagged_without_a_mask() {
        // Regression: eight tensors plus the mask made nine, and the emulator panicked.
        let s = scenario(&[
            r#"channel.default.loss={ kind = "bernoulli", p = 0.3 }"#,
            "channel.default.partial_delivery=true",
        ]);
        let mut e = emulator(&s);
        let data = vec![7u8; 20_000];
        let names: Vec<String> = (0..wire::MAX_TENSORS).map(|i| format!("t{i}")).collect();
        let mut partial = 0;
        for f in 0..10 {
            let parts: Vec<(TensorSpec, &[u8])> = names
                .iter()
                .map(|n| (TensorSpec::raw(n, DType::U8, &[20_000]), &data[..]))
                .collect();
            let m = Message::build(Header::new(5, 1, f, f * 100_000, wire::Pose::IDENTITY), 0, &parts).unwrap();
            e.on_message(f as f64 * 100_000.0, &m.header, &m.payload, 2).unwrap();
            e.drain();
            let out = e.poll().unwrap();
            let Some(got) = out.message.filter(|_| out.outcome.partial) else {
                continue;
            };
            partial += 1;
            validate(&got.header, &got.payload, Some(5)).unwrap();
            assert!(got.tensor("mask").is_none(), "no slot left for a mask");
            assert_eq!(got.header.tensors().len(), wire::MAX_TENSORS);
            assert!(
                got.header.tensors().iter().any(|t| t.flags & 1 == 1),
                "damage is flagged"
            );
        }
        assert!(
            partial > 0,
            "30% fragment loss over 110 fragments makes partial messages"
        );
    }

    fn bev_message(run: u64, sender: u32, frame: u64) -> Message {
        let vals: Vec<u8> = (0..2 * 64 * 128)
            .flat_map(|i| (if i % 17 == 0 { 3.0f32 } else { 0.0 }).to_le_bytes())
            .collect();
        Message::build(
            Header::new(run, sender, frame, frame * 100_000, [1.0, 2.0, 0.0, 0.0, 0.0, 0.0, 1.0]),
            wire::modality::LIDAR_BEV,
            &[(TensorSpec::raw("bev", DType::F32, &[2, 64, 128]), &vals)],
        )
        .unwrap()
    }

    #[test]
    fn codec_shrinks_bytes_on_air_and_receiver_decodes_what_was_sent() {
        let s = scenario(&[r#"channel.default.codec=["int8", "zlib"]"#]);
        let mut e = emulator(&s);
        let m = bev_message(5, 1, 0);
        let on_air = e.on_message(0.0, &m.header, &m.payload, 2).unwrap();
        assert!(
            on_air < (m.payload.len() / 4) as u64,
            "{on_air} bytes on air for {}",
            m.payload.len()
        );
        e.drain();
        let out = e.poll().unwrap();
        assert_eq!(out.outcome.fate, Fate::Delivered);
        let got = out.message.unwrap();
        validate(&got.header, &got.payload, Some(5)).unwrap();
        let (desc, bytes) = got.tensor("bev").unwrap();
        let decoded = wire::codec::decode(
            bytes,
            &[wire::CodecId::Int8, wire::CodecId::Zlib],
            DType::F32,
            desc.dims(),
        )
        .unwrap();
        assert_eq!(decoded, m.payload, "3.0 and 0.0 are exact in int8 with scale 3/127");
    }

    #[test]
    fn an_autoencoded_latent_gets_the_links_lossless_stages_and_other_tensors_skip_the_autoencoder() {
        let s = scenario(&[r#"channel.default.codec=["autoencoder", "lz4"]"#, "model.detector=ptp"]);
        let mut e = emulator(&s);
        let latent: Vec<u8> = (0..4 * 8 * 8).flat_map(|i| ((i % 5) as f32).to_le_bytes()).collect();
        let points: Vec<u8> = (0..3 * 4).flat_map(|i| (i as f32).to_le_bytes()).collect();
        let m = Message::build(
            Header::new(5, 1, 0, 0, [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]),
            wire::modality::LIDAR_BEV,
            &[
                (
                    TensorSpec {
                        name: "bev_features".into(),
                        dtype: DType::F32,
                        shape: vec![4, 8, 8],
                        codecs: vec![wire::CodecId::Autoencoder],
                        len: latent.len() as u64,
                        partial: false,
                    },
                    &latent,
                ),
                (TensorSpec::raw("points", DType::F32, &[3, 4]), &points),
            ],
        )
        .unwrap();
        e.on_message(0.0, &m.header, &m.payload, 2).unwrap();
        e.drain();
        let got = e.poll().unwrap().message.unwrap();
        let (desc, bytes) = got.tensor("bev_features").unwrap();
        let ids: Vec<_> = desc.codec_stages();
        assert_eq!(ids, vec![wire::CodecId::Autoencoder, wire::CodecId::Lz4]);
        assert!(bytes.len() < latent.len(), "lz4 shrinks the repetitive latent");
        let back = wire::codec::decode(bytes, &ids[1..], DType::F32, desc.dims()).unwrap();
        assert_eq!(back, latent);
        let (desc, bytes) = got.tensor("points").unwrap();
        let ids: Vec<_> = desc.codec_stages();
        assert_eq!(
            ids,
            vec![wire::CodecId::Lz4],
            "the autoencoder applies to bev_features only"
        );
        assert_eq!(
            wire::codec::decode(bytes, &ids, DType::F32, desc.dims()).unwrap(),
            points
        );
    }

    #[test]
    fn values_the_sender_quantised_itself_get_only_the_links_lossless_stages() {
        let s = scenario(&[r#"channel.default.codec=["lz4"]"#, "model.detector=ptp"]);
        let mut e = emulator(&s);
        let values: Vec<u8> = (0..4 * 16).flat_map(|i| ((i % 7) as f32 - 3.0).to_le_bytes()).collect();
        let int8 = Chain {
            stages: vec![wire::CodecId::Int8],
            zlib_level: 6,
        }
        .encode(&values, DType::F32, &[4, 16])
        .unwrap();
        let m = Message::build(
            Header::new(5, 1, 0, 0, [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]),
            wire::modality::LIDAR_BEV,
            &[(
                TensorSpec {
                    name: "bev_features".into(),
                    dtype: DType::F32,
                    shape: vec![4, 16],
                    codecs: vec![wire::CodecId::Int8],
                    len: int8.len() as u64,
                    partial: false,
                },
                &int8,
            )],
        )
        .unwrap();
        e.on_message(0.0, &m.header, &m.payload, 2).unwrap();
        e.drain();
        let got = e.poll().unwrap().message.unwrap();
        let (desc, bytes) = got.tensor("bev_features").unwrap();
        assert_eq!(desc.codec_stages(), vec![wire::CodecId::Int8, wire::CodecId::Lz4]);
        // Quantised once, at the sender: what arrives is exactly its int8 map.
        assert_eq!(
            wire::codec::decode(bytes, &desc.codec_stages(), DType::F32, desc.dims()).unwrap(),
            wire::codec::decode(&int8, &[wire::CodecId::Int8], DType::F32, &[4, 16]).unwrap()
        );
    }

    #[test]
    fn malformed_and_foreign_messages_are_rejected_with_a_reason() {
        // (Authentication is the channel process's, before the emulator: these are authentic.)
        let s = scenario(&[]);
        let mut e = emulator(&s);
        let mut m = bev_message(5, 1, 0);
        m.header.tensors[0].shape[0] += 1;
        assert_eq!(e.on_message(0.0, &m.header, &m.payload, 2), None);
        let other_run = bev_message(6, 1, 1);
        assert_eq!(e.on_message(0.0, &other_run.header, &other_run.payload, 2), None);
        let a = e.poll().unwrap().outcome;
        assert_eq!(a.fate, Fate::Rejected);
        assert!(
            a.reason.unwrap().contains("raw F32 elements"),
            "the tensor's size no longer matches"
        );
        assert!(e.poll().unwrap().outcome.reason.unwrap().contains("run"));
    }

    #[test]
    fn the_realtime_book_of_fates_keeps_a_window_and_refuses_what_it_forgot() {
        let s = scenario(&[]);
        let mut e = emulator(&s);
        let m = bev_message(5, 1, 10);
        assert!(e.offer(1_000_000.0, &m.header, m.payload.clone(), 2));
        assert!(!e.offer(1_000_000.0, &m.header, m.payload.clone(), 2), "a duplicate");
        e.forget_before(20);
        assert!(e.claimed.is_empty(), "frames before 20 are forgotten");
        // Forgotten means decided: neither a late copy nor a skip report gets a second fate.
        assert!(!e.offer(2_000_000.0, &m.header, m.payload.clone(), 2));
        e.sender_skipped(1, 12, 1_200_000, 2_000_000.0);
        let fates: Vec<_> = std::iter::from_fn(|| {
            e.drain();
            e.poll()
        })
        .map(|o| o.outcome.frame)
        .collect();
        assert_eq!(fates, vec![10], "one fate, for the first copy");
    }

    #[test]
    fn pose_noise_moves_the_transmitted_pose_only() {
        let s = scenario(&[
            "channel.default.pose_noise.sigma_p_m=0.5",
            "channel.default.pose_noise.sigma_r_deg=1.0",
        ]);
        let mut e = emulator(&s);
        let m = bev_message(5, 1, 4);
        e.on_message(0.0, &m.header, &m.payload, 2).unwrap();
        e.drain();
        let got = e.poll().unwrap().message.unwrap();
        let off = pose_noise::draw(&s.channel.link_for("rsu").pose_noise, s.world.seed, 1, 4);
        assert!((got.header.pose.0[0] - (1.0 + off.dx)).abs() < 1e-12);
        assert!((got.header.pose.0[1] - (2.0 + off.dy)).abs() < 1e-12);
        let yaw = 2.0 * got.header.pose.0[5].atan2(got.header.pose.0[6]);
        assert!((yaw - off.dyaw).abs() < 1e-9);
        assert_eq!(got.payload, m.payload, "the payload is untouched without a codec");
    }
}
