//! The sans-IO link model: every sender has a link to the ego with its own
//! rate, queue, latency, jitter and loss; optionally all links share one
//! medium whose capacity is split max-min fairly among the links
//! transmitting at the same moment (each still capped by its own rate).
//!
//! Time and messages go in (`submit`, `advance_to`), fates come out
//! (`poll_output`), and `next_event` tells a realtime shell when to call back.
//! Nothing here reads a clock or does I/O, so virtual and realtime runs share
//! this code and tests drive it deterministically.
//!
//! Per message: it waits in its link's FIFO queue (bounded in bytes, with a
//! drop-newest or drop-oldest policy, and an optional per-frame byte budget),
//! is serialised at the link's share of capacity (bits on air / rate; bytes on
//! air = payload + one header per MTU-sized fragment), loses each fragment by
//! the loss model (the message is lost if any fragment is, unless partial
//! delivery is on), then propagates for latency + jitter. Arrival order on a
//! link is kept unless reordering is allowed. A message arriving after
//! capture time + deadline is late. With a discard timer, a message not
//! sent whole by capture + timer is dropped at the sender, queued or
//! mid-transmission, so a slowed link does not stay blocked by a message
//! that can no longer arrive in time.

use crate::fate::{Fate, Outcome};
use crate::loss::LossState;
use rand::Rng;
use rand_distr::{Distribution, Normal};
use sim::rng::{SimRng, Stream, stream_rng};
use sim::scenario::channel::{DropPolicy, Jitter, LossModel, ResolvedLink};
use std::cmp::Reverse;
use std::collections::{BTreeMap, BinaryHeap, VecDeque};

/// One jitter draw, milliseconds: uniform in [-ms, ms], normal with standard
/// deviation ms, or Pareto extra delay >= 0 with mean ms.
pub fn sample_jitter<R: Rng>(j: &Jitter, rng: &mut R) -> f64 {
    match *j {
        Jitter::None => 0.0,
        Jitter::Uniform { ms } => rng.random_range(-1.0..=1.0) * ms,
        Jitter::Normal { ms } => Normal::new(0.0, ms.max(0.0)).map_or(0.0, |n| n.sample(rng)),
        Jitter::Pareto { ms, shape } => {
            // Pareto(x_m, shape) - x_m has mean x_m / (shape - 1) = ms.
            let xm = ms * (shape - 1.0);
            let u: f64 = rng.random::<f64>().max(1e-300);
            xm / u.powf(1.0 / shape) - xm
        }
    }
}

/// A message offered to a link.
#[derive(Debug, Clone, PartialEq)]
pub struct Submission {
    pub sender: usize,
    pub frame: u64,
    pub capture_time_us: u64,
    /// Encoded payload plus message header, bytes.
    pub message_bytes: u64,
}

#[derive(Debug, Clone)]
struct Queued {
    seq: u64,
    sub: Submission,
    submit_us: f64,
    on_air: u64,
}

#[derive(Debug, Clone)]
struct InFlight {
    q: Queued,
    start_us: f64,
    remaining_bits: f64,
}

#[derive(Debug)]
struct Link {
    params: ResolvedLink,
    queue: VecDeque<Queued>,
    queued_bytes: u64,
    current: Option<InFlight>,
    last_arrival_us: f64,
    rng: SimRng,
    loss_state: LossState,
    frame_bytes: BTreeMap<u64, u64>,
}

/// A change of a link or of the shared medium during the run (the
/// scenario's schedules), applied at its time: a transmission in flight
/// goes on at the new rate from then, a message finishing after it meets
/// the new latency, jitter and loss.
#[derive(Debug, Clone, PartialEq)]
pub enum Change {
    Link {
        sender: usize,
        rate_mbps: f64,
        latency_ms: f64,
        jitter: Jitter,
        loss: LossModel,
    },
    Medium {
        bps: f64,
    },
}

/// The link model of one receiver.
#[derive(Debug)]
pub struct LinkModel {
    links: Vec<Link>,
    medium_bps: Option<f64>,
    /// Changes still to come, in time order (microseconds).
    schedule: VecDeque<(f64, Change)>,
    now_us: f64,
    next_seq: u64,
    pending: BinaryHeap<Reverse<(u64, u64)>>,
    outcomes: BTreeMap<u64, Outcome>,
}

const EPS_BITS: f64 = 1e-6;

impl LinkModel {
    /// One link per sender (index = sender), an optional shared medium
    /// capacity in bits per second, and the seed of every draw.
    pub fn new(links: Vec<ResolvedLink>, medium_bps: Option<f64>, seed: u64) -> LinkModel {
        let links = links
            .into_iter()
            .enumerate()
            .map(|(i, params)| Link {
                params,
                queue: VecDeque::new(),
                queued_bytes: 0,
                current: None,
                last_arrival_us: 0.0,
                rng: stream_rng(seed, Stream::Link(i as u32)),
                loss_state: LossState::default(),
                frame_bytes: BTreeMap::new(),
            })
            .collect();
        LinkModel {
            links,
            medium_bps,
            schedule: VecDeque::new(),
            now_us: 0.0,
            next_seq: 0,
            pending: BinaryHeap::new(),
            outcomes: BTreeMap::new(),
        }
    }

    /// The model with `changes` (time in microseconds, change) to apply as
    /// their times come.
    pub fn with_schedule(mut self, mut changes: Vec<(f64, Change)>) -> LinkModel {
        changes.sort_by(|a, b| a.0.total_cmp(&b.0));
        self.schedule = changes.into();
        self.apply_due();
        self
    }

    /// Applies every change due by the model time.
    fn apply_due(&mut self) {
        while let Some((t, _)) = self.schedule.front()
            && *t <= self.now_us
            && let Some((_, change)) = self.schedule.pop_front()
        {
            match change {
                Change::Link {
                    sender,
                    rate_mbps,
                    latency_ms,
                    jitter,
                    loss,
                } => {
                    if let Some(l) = self.links.get_mut(sender) {
                        l.params.rate_mbps = rate_mbps;
                        l.params.latency_ms = latency_ms;
                        l.params.jitter = jitter;
                        l.params.loss = loss;
                    }
                }
                Change::Medium { bps } => self.medium_bps = Some(bps),
            }
        }
    }

    /// Current model time, microseconds.
    pub fn now_us(&self) -> f64 {
        self.now_us
    }

    /// The parameters of `sender`'s link.
    pub fn params(&self, sender: usize) -> &ResolvedLink {
        &self.links[sender].params
    }

    /// Offers a message at time `now_us` (>= the model time); returns its seq.
    /// Drops decided at submission appear in `poll_output` right away.
    pub fn submit(&mut self, now_us: f64, sub: Submission) -> u64 {
        self.advance_to(now_us);
        let seq = self.next_seq;
        self.next_seq += 1;
        let link = &mut self.links[sub.sender];
        let on_air = link.params.bytes_on_air(sub.message_bytes);
        let q = Queued {
            seq,
            sub,
            submit_us: self.now_us,
            on_air,
        };
        if let Some(budget) = link.params.frame_budget_bytes {
            let used = link.frame_bytes.get(&q.sub.frame).copied().unwrap_or(0);
            if used + on_air > budget {
                let reason = format!("over the per-frame budget ({} + {on_air} > {budget} bytes)", used);
                self.emit_dropped(q, reason);
                return seq;
            }
        }
        let buffered = |l: &Link| l.queued_bytes + l.current.as_ref().map_or(0, |c| c.q.on_air);
        if buffered(link) + on_air > link.params.queue_bytes {
            match link.params.drop_policy {
                DropPolicy::DropNewest => {
                    let reason = format!(
                        "queue overflow ({} + {on_air} > {} bytes)",
                        buffered(link),
                        link.params.queue_bytes
                    );
                    self.emit_dropped(q, reason);
                    return seq;
                }
                DropPolicy::DropOldest => {
                    let mut evicted = Vec::new();
                    while buffered(link) + on_air > link.params.queue_bytes {
                        let Some(old) = link.queue.pop_front() else { break };
                        link.queued_bytes -= old.on_air;
                        evicted.push(old);
                    }
                    let fits = buffered(link) + on_air <= link.params.queue_bytes;
                    for old in evicted {
                        self.emit_dropped(old, "queue overflow (evicted by a newer message)".into());
                    }
                    if !fits {
                        self.emit_dropped(q, "larger than the queue".into());
                        return seq;
                    }
                }
            }
        }
        let link = &mut self.links[q.sub.sender];
        *link.frame_bytes.entry(q.sub.frame).or_insert(0) += on_air;
        link.queued_bytes += on_air;
        link.queue.push_back(q);
        self.discard_due();
        self.start_idle_links();
        seq
    }

    fn emit_dropped(&mut self, q: Queued, reason: String) {
        let t = self.now_us.ceil() as u64;
        let o = Outcome::unsent(
            q.seq,
            q.sub.sender,
            q.sub.frame,
            Fate::Dropped,
            &reason,
            q.sub.capture_time_us,
            q.submit_us.ceil() as u64,
        );
        self.push(t, o);
    }

    fn push(&mut self, at_us: u64, o: Outcome) {
        self.pending.push(Reverse((at_us, o.seq)));
        self.outcomes.insert(o.seq, o);
    }

    fn start_idle_links(&mut self) {
        let now = self.now_us;
        for link in &mut self.links {
            if link.current.is_none()
                && let Some(q) = link.queue.pop_front()
            {
                link.queued_bytes -= q.on_air;
                let bits = q.on_air as f64 * 8.0;
                link.current = Some(InFlight {
                    q,
                    start_us: now,
                    remaining_bits: bits,
                });
            }
        }
    }

    /// Current rate of each link, bits per microsecond (0 when idle):
    /// max-min fair share of the medium, capped by each link's own rate.
    fn rates(&self) -> Vec<f64> {
        let mut rates: Vec<f64> = self
            .links
            .iter()
            .map(|l| {
                if l.current.is_some() {
                    l.params.rate_bps() / 1e6
                } else {
                    0.0
                }
            })
            .collect();
        if let Some(medium) = self.medium_bps {
            let mut active: Vec<usize> = (0..rates.len()).filter(|&i| rates[i] > 0.0).collect();
            active.sort_by(|&a, &b| rates[a].total_cmp(&rates[b]).then(a.cmp(&b)));
            let mut left = medium / 1e6;
            for (k, &i) in active.iter().enumerate() {
                let share = left / (active.len() - k) as f64;
                rates[i] = rates[i].min(share);
                left -= rates[i];
            }
        }
        rates
    }

    /// When each link's current transmission ends at `rates` (infinite when idle).
    fn completion_times(&self, rates: &[f64]) -> Vec<f64> {
        self.links
            .iter()
            .zip(rates)
            .map(|(l, &r)| match &l.current {
                Some(c) if r > 0.0 => self.now_us + c.remaining_bits / r,
                _ => f64::INFINITY,
            })
            .collect()
    }

    /// The earliest transmission end at `rates` (infinite when all links are idle).
    fn next_completion(&self, rates: &[f64]) -> f64 {
        self.completion_times(rates).into_iter().fold(f64::INFINITY, f64::min)
    }

    /// Time of the next internal event (a transmission ending, an outcome
    /// becoming due, a scheduled change, a discard), if any.
    pub fn next_event(&self) -> Option<f64> {
        let next_done = self.next_completion(&self.rates());
        let done = next_done.is_finite().then_some(next_done);
        let due = self.pending.peek().map(|Reverse((t, _))| *t as f64);
        let change = self.schedule.front().map(|(t, _)| *t);
        let discard = self.next_discard();
        [done, due, change, discard].into_iter().flatten().reduce(f64::min)
    }

    /// When `q` is discarded on `link` if not sent whole by then, microseconds.
    fn discard_at(link: &Link, q: &Queued) -> Option<f64> {
        link.params.discard_after_us().map(|d| q.sub.capture_time_us as f64 + d)
    }

    /// The earliest discard of a queued or in-flight message, no earlier than now.
    fn next_discard(&self) -> Option<f64> {
        self.links
            .iter()
            .flat_map(|l| {
                let current = l.current.as_ref().and_then(|c| Self::discard_at(l, &c.q));
                let queued = l.queue.iter().filter_map(|q| Self::discard_at(l, q));
                current.into_iter().chain(queued)
            })
            .reduce(f64::min)
            .map(|t| t.max(self.now_us))
    }

    /// Discards every message due by now: a queued one is dropped unsent, a
    /// transmission in flight is cut off (its link is free at once), each
    /// with the bytes it got on the air.
    fn discard_due(&mut self) {
        let now = self.now_us;
        for i in 0..self.links.len() {
            let link = &mut self.links[i];
            let Some(after_us) = link.params.discard_after_us() else {
                continue;
            };
            let due = |q: &Queued| q.sub.capture_time_us as f64 + after_us <= now;
            let ms = after_us / 1e3;
            let mut out = Vec::new();
            if link.current.as_ref().is_some_and(|c| due(&c.q)) {
                let c = link.current.take().expect("checked above");
                let sent = ((c.q.on_air as f64 * 8.0 - c.remaining_bits).max(0.0) / 8.0).round() as u64;
                let mut o = Outcome::unsent(
                    c.q.seq,
                    c.q.sub.sender,
                    c.q.sub.frame,
                    Fate::Dropped,
                    &format!(
                        "discarded mid-transmission, {ms} ms after capture ({sent} of {} bytes sent)",
                        c.q.on_air
                    ),
                    c.q.sub.capture_time_us,
                    c.q.submit_us.ceil() as u64,
                );
                o.bytes_on_air = sent;
                o.queue_delay_us = (c.start_us - c.q.submit_us).max(0.0).round() as u64;
                o.tx_start_us = Some(c.start_us.round() as u64);
                o.tx_end_us = Some(now.round() as u64);
                out.push(o);
            }
            // Called at every step of the model: only rebuild a queue that has something due.
            let gone: VecDeque<Queued> = match link.queue.iter().any(due) {
                true => {
                    let (gone, kept) = link.queue.drain(..).partition(|q| due(q));
                    link.queue = kept;
                    gone
                }
                false => VecDeque::new(),
            };
            for q in gone {
                link.queued_bytes -= q.on_air;
                let mut o = Outcome::unsent(
                    q.seq,
                    q.sub.sender,
                    q.sub.frame,
                    Fate::Dropped,
                    &format!("discarded unsent, {ms} ms after capture"),
                    q.sub.capture_time_us,
                    q.submit_us.ceil() as u64,
                );
                o.queue_delay_us = (now - q.submit_us).max(0.0).round() as u64;
                out.push(o);
            }
            for o in out {
                self.push(now.ceil() as u64, o);
            }
        }
    }

    /// Runs the model up to `t_us`.
    pub fn advance_to(&mut self, t_us: f64) {
        while t_us > self.now_us {
            let rates = self.rates();
            let done_at = self.completion_times(&rates);
            let next_done = done_at.iter().copied().fold(f64::INFINITY, f64::min);
            // A scheduled change is a step of its own: rates are re-planned there.
            let next_change = self.schedule.front().map_or(f64::INFINITY, |(t, _)| *t);
            let next_discard = self.next_discard().unwrap_or(f64::INFINITY);
            let step_to = next_done.min(t_us).min(next_change).min(next_discard);
            let dt = step_to - self.now_us;
            self.now_us = step_to;
            // Links whose transmission ends by `step_to` finish exactly there
            // (decided by time, not by a float remainder reaching zero).
            for i in 0..self.links.len() {
                let ends = done_at[i] <= step_to;
                let Some(c) = &mut self.links[i].current else { continue };
                if ends {
                    let c = self.links[i].current.take().expect("checked above");
                    self.finish(i, c);
                } else {
                    c.remaining_bits = (c.remaining_bits - rates[i] * dt).max(EPS_BITS);
                }
            }
            self.apply_due();
            self.discard_due();
            self.start_idle_links();
            if next_done > t_us && next_change > t_us && next_discard > t_us {
                break;
            }
        }
    }

    /// Runs until every queued and in-flight message has a fate (outcomes
    /// still travelling are due at their arrival times).
    pub fn drain(&mut self) {
        while self.links.iter().any(|l| l.current.is_some() || !l.queue.is_empty()) {
            let next_done = self.next_completion(&self.rates());
            assert!(next_done.is_finite(), "busy links always progress");
            self.advance_to(next_done);
        }
    }

    fn finish(&mut self, i: usize, c: InFlight) {
        let now = self.now_us;
        let link = &mut self.links[i];
        let p = &link.params;
        let fragments = p.fragments(c.q.sub.message_bytes);
        let mut lost_list = Vec::new();
        for k in 0..fragments {
            if link.loss_state.next_lost(&p.loss, &mut link.rng) {
                lost_list.push(k as u32);
            }
        }
        let lost = lost_list.len() as u64;
        let first_lost = lost_list.first().map(|&k| k as u64);
        // The first fragment carries the message header: without it nothing can be used.
        let header_lost = first_lost == Some(0);
        let jitter_ms = sample_jitter(&p.jitter, &mut link.rng);
        let mut arrival = now + (p.latency_us() + jitter_ms * 1000.0).max(0.0);
        if !p.reorder {
            arrival = arrival.max(link.last_arrival_us);
        }
        let queue_delay = (c.start_us - c.q.submit_us).max(0.0).round() as u64;
        let base = Outcome {
            seq: c.q.seq,
            sender: c.q.sub.sender,
            frame: c.q.sub.frame,
            fate: Fate::Lost,
            reason: None,
            capture_time_us: c.q.sub.capture_time_us,
            submit_time_us: c.q.submit_us.ceil() as u64,
            bytes_on_air: c.q.on_air,
            queue_delay_us: queue_delay,
            arrival_time_us: None,
            total_latency_us: None,
            partial: false,
            tx_start_us: Some(c.start_us.round() as u64),
            tx_end_us: Some(now.round() as u64),
            lost_fragments: Vec::new(),
        };
        let outcome = if lost > 0 && (!p.partial_delivery || header_lost) {
            let reason = format!(
                "{lost} of {fragments} fragments lost (first: {})",
                first_lost.unwrap_or(0)
            );
            Outcome {
                reason: Some(reason),
                ..base
            }
        } else {
            link.last_arrival_us = arrival;
            let arrival_us = arrival.ceil() as u64;
            let late = arrival_us > c.q.sub.capture_time_us + p.deadline_us();
            Outcome {
                fate: if late { Fate::Late } else { Fate::Delivered },
                reason: match (late, lost > 0) {
                    (true, _) => Some(format!(
                        "arrived {} us after capture, deadline {} us",
                        arrival_us - c.q.sub.capture_time_us,
                        p.deadline_us()
                    )),
                    (false, true) => Some(format!("partial: {lost} of {fragments} fragments lost")),
                    _ => None,
                },
                arrival_time_us: Some(arrival_us),
                total_latency_us: Some(arrival_us.saturating_sub(c.q.sub.capture_time_us)),
                partial: lost > 0,
                lost_fragments: lost_list,
                ..base
            }
        };
        let at = outcome.arrival_time_us.unwrap_or(now.ceil() as u64);
        self.push(at, outcome);
    }

    /// The next outcome due by the model time, in time order (ties by seq).
    pub fn poll_output(&mut self) -> Option<Outcome> {
        let Reverse((t, seq)) = *self.pending.peek()?;
        if t as f64 > self.now_us.ceil() {
            return None;
        }
        self.pending.pop();
        self.outcomes.remove(&seq)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use sim::scenario::channel::LossModel;

    fn params(rate_mbps: f64) -> ResolvedLink {
        sim::scenario::channel::LinkSpec {
            rate_mbps: Some(rate_mbps),
            latency_ms: Some(0.0),
            fragment_overhead_bytes: Some(0),
            queue_bytes: Some(100_000_000),
            ..Default::default()
        }
        .resolve()
    }

    fn sub(sender: usize, frame: u64, bytes: u64) -> Submission {
        Submission {
            sender,
            frame,
            capture_time_us: frame * 100_000,
            message_bytes: bytes,
        }
    }

    fn drain(m: &mut LinkModel) -> Vec<Outcome> {
        m.drain();
        m.advance_to(m.next_event().unwrap_or(m.now_us()).max(m.now_us()) + 1e9);
        std::iter::from_fn(|| m.poll_output()).collect()
    }

    #[test]
    fn the_discard_timer_cuts_off_a_late_transmission_and_drops_what_waits() {
        // 6 Mb/s, discard 100 ms after capture. Frame 0: 1 MB, 75 000 bytes
        // sent by 100 ms, then cut off. Frame 0's second message (10 KB,
        // queued behind it) is also 100 ms old then: dropped unsent. Frame
        // 1 (10 KB, captured at 100 ms) has the link at once: 13.3 ms.
        let mut p = params(6.0);
        p.discard_after_ms = Some(100.0);
        let mut m = LinkModel::new(vec![p], None, 1);
        m.submit(0.0, sub(0, 0, 1_000_000));
        m.submit(0.0, sub(0, 0, 10_000));
        m.submit(100_000.0, sub(0, 1, 10_000));
        let out = drain(&mut m);
        let fates: Vec<_> = out.iter().map(|o| (o.frame, o.fate.clone(), o.bytes_on_air)).collect();
        assert_eq!(
            fates,
            [
                (0, Fate::Dropped, 75_000),
                (0, Fate::Dropped, 0),
                (1, Fate::Delivered, 10_000)
            ]
        );
        assert_eq!((out[0].tx_start_us, out[0].tx_end_us), (Some(0), Some(100_000)));
        assert!(
            out[0]
                .reason
                .as_deref()
                .unwrap()
                .starts_with("discarded mid-transmission")
        );
        assert_eq!(out[1].reason.as_deref(), Some("discarded unsent, 100 ms after capture"));
        assert_eq!(out[1].queue_delay_us, 100_000);
        assert_eq!(out[2].arrival_time_us, Some(113_334));
        // Without the timer the first message holds the link for 1.33 s.
        let mut m = LinkModel::new(vec![params(6.0)], None, 1);
        m.submit(0.0, sub(0, 0, 1_000_000));
        m.submit(100_000.0, sub(0, 1, 10_000));
        let out = drain(&mut m);
        assert_eq!(out[1].tx_start_us, Some(1_333_333));
    }

    #[test]
    fn serialization_delay_is_bits_over_rate() {
        // 125 000 bytes = 1 Mbit at 10 Mb/s: 100 ms, plus 5 ms latency.
        let mut p = params(10.0);
        p.latency_ms = 5.0;
        p.deadline_ms = 1000.0;
        let mut m = LinkModel::new(vec![p], None, 1);
        m.submit(0.0, sub(0, 0, 125_000));
        let out = drain(&mut m);
        assert_eq!(out.len(), 1);
        assert_eq!(out[0].fate, Fate::Delivered);
        assert_eq!(out[0].arrival_time_us, Some(105_000));
        assert_eq!(out[0].bytes_on_air, 125_000);
    }

    #[test]
    fn a_scheduled_rate_change_replans_the_transmission_in_flight() {
        // 1 Mbit at 10 Mb/s: half sent by 50 ms, then 20 Mb/s for the rest (25 ms); then 30 ms latency.
        let mut p = params(10.0);
        p.deadline_ms = 1000.0;
        let step = Change::Link {
            sender: 0,
            rate_mbps: 20.0,
            latency_ms: 30.0,
            jitter: Jitter::None,
            loss: LossModel::None,
        };
        let mut m = LinkModel::new(vec![p.clone()], None, 1).with_schedule(vec![(50_000.0, step)]);
        assert_eq!(m.next_event(), Some(50_000.0), "the change is an event");
        m.submit(0.0, sub(0, 0, 125_000));
        let out = drain(&mut m);
        assert_eq!(out[0].tx_end_us, Some(75_000));
        assert_eq!(out[0].arrival_time_us, Some(105_000));
        // The shared medium steps too: 10 Mb/s link, medium cut to 5 Mb/s from 0 on.
        let mut m = LinkModel::new(vec![p], Some(100e6), 1).with_schedule(vec![(0.0, Change::Medium { bps: 5e6 })]);
        m.submit(0.0, sub(0, 0, 125_000));
        assert_eq!(drain(&mut m)[0].tx_end_us, Some(200_000));
    }

    #[test]
    fn bytes_on_air_count_a_header_per_fragment() {
        let mut p = params(10.0);
        p.fragment_overhead_bytes = 52;
        assert_eq!(p.fragments(1448), 1);
        assert_eq!(p.fragments(1449), 2);
        assert_eq!(p.bytes_on_air(10_000), 10_000 + 7 * 52);
        assert_eq!(p.bytes_on_air(0), 52);
    }

    #[test]
    fn shared_medium_splits_capacity() {
        // Two 10 Mb/s links on a 10 Mb/s medium: each gets 5 Mb/s while both send.
        let mut m = LinkModel::new(vec![params(10.0), params(10.0)], Some(10e6), 1);
        m.submit(0.0, sub(0, 0, 62_500)); // 0.5 Mbit
        m.submit(0.0, sub(1, 0, 125_000)); // 1 Mbit
        let mut out = drain(&mut m);
        out.sort_by_key(|o| o.sender);
        // Link 0: 0.5 Mbit at 5 Mb/s = 100 ms. Link 1: 0.5 Mbit by then, the rest alone at 10 Mb/s: +50 ms.
        assert_eq!(out[0].arrival_time_us, Some(100_000));
        assert_eq!(out[1].arrival_time_us, Some(150_000));
        // A slow link is capped by its own rate and leaves the rest to the other.
        let mut m = LinkModel::new(vec![params(2.0), params(10.0)], Some(10e6), 1);
        m.submit(0.0, sub(0, 0, 25_000)); // 0.2 Mbit at 2 Mb/s = 100 ms
        m.submit(0.0, sub(1, 0, 100_000)); // 0.8 Mbit at 8 Mb/s = 100 ms
        let out = drain(&mut m);
        assert!(out.iter().all(|o| o.arrival_time_us == Some(100_000)), "{out:?}");
    }

    #[test]
    fn queue_overflow_drops_by_policy_and_records_it() {
        let mut p = params(1.0);
        p.queue_bytes = 250_000;
        p.deadline_ms = 1e12;
        for policy in [DropPolicy::DropNewest, DropPolicy::DropOldest] {
            p.drop_policy = policy;
            let mut m = LinkModel::new(vec![p.clone()], None, 1);
            for f in 0..4 {
                m.submit(0.0, sub(0, f, 100_000));
            }
            let out = drain(&mut m);
            assert_eq!(out.len(), 4, "every message gets a fate");
            let fate_of = |f: u64| out.iter().find(|o| o.frame == f).unwrap().fate.clone();
            let dropped: Vec<u64> = (0..4).filter(|&f| fate_of(f) == Fate::Dropped).collect();
            match policy {
                // 0 is in flight, 1 waits; 2 and 3 do not fit.
                DropPolicy::DropNewest => assert_eq!(dropped, vec![2, 3]),
                // 2 evicts 1, then 3 evicts 2.
                DropPolicy::DropOldest => assert_eq!(dropped, vec![1, 2]),
            }
            assert!(
                out.iter()
                    .filter(|o| o.fate == Fate::Dropped)
                    .all(|o| o.bytes_on_air == 0 && o.reason.as_deref().unwrap().contains("queue overflow"))
            );
        }
    }

    #[test]
    fn frame_budget_drops_the_excess() {
        let mut p = params(100.0);
        p.frame_budget_bytes = Some(150_000);
        let mut m = LinkModel::new(vec![p], None, 1);
        m.submit(0.0, sub(0, 0, 100_000));
        m.submit(0.0, sub(0, 0, 100_000));
        m.submit(0.0, sub(0, 1, 100_000));
        let out = drain(&mut m);
        let fates: Vec<(u64, Fate)> = out.iter().map(|o| (o.seq, o.fate.clone())).collect();
        assert!(fates.contains(&(1, Fate::Dropped)));
        assert!(fates.contains(&(0, Fate::Delivered)) && fates.contains(&(2, Fate::Delivered)));
    }

    #[test]
    fn deadline_marks_late_and_queueing_is_measured() {
        // 1 Mbit per message at 10 Mb/s: the second waits 100 ms and arrives at 200 ms.
        let mut m = LinkModel::new(vec![params(10.0)], None, 1);
        m.submit(
            0.0,
            Submission {
                sender: 0,
                frame: 0,
                capture_time_us: 0,
                message_bytes: 125_000,
            },
        );
        m.submit(
            0.0,
            Submission {
                sender: 0,
                frame: 1,
                capture_time_us: 0,
                message_bytes: 125_000,
            },
        );
        let out = drain(&mut m);
        assert_eq!(out[0].fate, Fate::Delivered);
        assert_eq!(out[1].fate, Fate::Late);
        assert_eq!(out[1].queue_delay_us, 100_000);
        assert_eq!(out[1].total_latency_us, Some(200_000));
    }

    #[test]
    fn jitter_sample_statistics() {
        let mut rng = stream_rng(3, Stream::Link(0));
        let stats = |j: Jitter, rng: &mut SimRng| {
            let v: Vec<f64> = (0..50_000).map(|_| sample_jitter(&j, rng)).collect();
            let m = v.iter().sum::<f64>() / v.len() as f64;
            (
                m,
                (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / v.len() as f64).sqrt(),
            )
        };
        let (m, s) = stats(Jitter::Uniform { ms: 6.0 }, &mut rng);
        assert!(m.abs() < 0.1 && (s - 6.0 / 3f64.sqrt()).abs() < 0.1, "{m} {s}");
        let (m, s) = stats(Jitter::Normal { ms: 4.0 }, &mut rng);
        assert!(m.abs() < 0.1 && (s - 4.0).abs() < 0.1, "{m} {s}");
        let (m, _) = stats(Jitter::Pareto { ms: 5.0, shape: 3.0 }, &mut rng);
        assert!((m - 5.0).abs() < 0.3, "pareto mean {m}");
    }

    #[test]
    fn no_reordering_unless_allowed() {
        let mut p = params(1000.0);
        p.latency_ms = 20.0;
        p.jitter = Jitter::Uniform { ms: 15.0 };
        p.deadline_ms = 1000.0;
        for reorder in [false, true] {
            p.reorder = reorder;
            let mut m = LinkModel::new(vec![p.clone()], None, 4);
            for f in 0..200 {
                m.submit(f as f64 * 1000.0, sub(0, f, 1000));
            }
            let mut out = drain(&mut m);
            out.sort_by_key(|o| o.seq);
            let arrivals: Vec<u64> = out.iter().map(|o| o.arrival_time_us.unwrap()).collect();
            let in_order = arrivals.windows(2).all(|w| w[0] <= w[1]);
            assert_eq!(in_order, !reorder);
        }
    }

    #[test]
    fn loss_is_per_fragment_and_same_seed_gives_same_fates() {
        let mut p = params(100.0);
        p.loss = LossModel::Bernoulli { p: 0.01 };
        let run = |seed| {
            let mut m = LinkModel::new(vec![p.clone()], None, seed);
            for f in 0..300 {
                m.submit(f as f64 * 100_000.0, sub(0, f, 30_000)); // 21 fragments each
            }
            drain(&mut m)
                .into_iter()
                .map(|o| (o.seq, o.fate, o.arrival_time_us))
                .collect::<Vec<_>>()
        };
        let a = run(7);
        assert_eq!(a, run(7));
        assert_ne!(a, run(8));
        let lost = a.iter().filter(|o| o.1 == Fate::Lost).count() as f64 / 300.0;
        // P(message lost) = 1 - 0.99^21 = 0.19
        assert!((lost - 0.19).abs() < 0.06, "{lost}");
    }
}
