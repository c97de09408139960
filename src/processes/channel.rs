//! The `v2x-channel` process loop: receives every agent's messages,
//! authenticates each against its topic's stream key (what fails is counted
//! by reason and skipped: it has no ledger entry, since its sender and frame
//! are only claims), runs the rest through the emulator core, and publishes
//! what the ego receives on `link` and every message's fate on `fate`
//! (and, in runs whose senders budget from them, a receiver report to the
//! message's sender on `report/<i>`).

use super::ProcessError;
use super::shell::{CommandQueue, ProcessArgs};
use crate::topology;
use channel_emulator::emulator::{Emulator, Output};
use channel_emulator::report::ReportBook;
use sim::scenario::Scenario;
use std::collections::BTreeMap;
use std::io::Write;
use std::time::Duration;
use transport::{Publisher, Subscriber};
use wire::Header;
use wire::auth::{Keys, RejectionCounts, Sealer, Stream, Verifier};
use wire::control::{Command, Event, send_line};

/// How long to wait for a message an agent reported as sent.
const RECEIVE_TIMEOUT: Duration = Duration::from_secs(30);

struct Channel {
    emulator: Emulator,
    run_id: u64,
    senders: usize,
    subscriber: Box<dyn Subscriber>,
    /// One per agent topic, in the subscriber's topic order.
    verifiers: Vec<Verifier>,
    rejected: RejectionCounts,
    link: Box<dyn Publisher>,
    fate: Box<dyn Publisher>,
    /// Agent i's receiver reports on `report/<i>`, for the agents the
    /// channel reports to (`topology::report_receivers`).
    reports: BTreeMap<usize, Box<dyn Publisher>>,
    book: ReportBook,
    /// Agents known to be down: they get no more reports (a killed
    /// agent's full buffer must not hold up the channel).
    down: std::collections::BTreeSet<usize>,
    stash: BTreeMap<(usize, u64), (Header, Vec<u8>)>,
    fates: u64,
    links: u64,
    /// Every fate published, for the orchestrator should the fusion server
    /// die with its ledger (one per (sender, frame): bounded by the run).
    published: Vec<channel_emulator::fate::Outcome>,
}

impl Channel {
    fn publish_outputs(&mut self) -> Result<(), ProcessError> {
        while let Some(Output { outcome, message }) = self.emulator.poll() {
            if let Some(m) = message {
                self.link.publish(m.header, &m.payload)?;
                self.links += 1;
            }
            let f = outcome.to_message(self.run_id);
            self.fate.publish(f.header, &f.payload)?;
            self.fates += 1;
            if let Some(publisher) = self.reports.get_mut(&outcome.sender)
                && !self.down.contains(&outcome.sender)
                && let Some(r) = self.book.report(&outcome)
            {
                let m = r.to_message(self.run_id, outcome.sender as u32, outcome.capture_time_us);
                publisher.publish(m.header, &m.payload)?;
            }
            self.published.push(outcome);
        }
        Ok(())
    }

    /// Publishes what is left and reports the totals. The process then stays
    /// up until the orchestrator closes its stdin, which it does after the
    /// fusion server has reported: a publisher that exits right after its
    /// last send can take undelivered messages with it (zenoh's unflushed
    /// batches, the shared-memory pool a zenoh-shm receiver has yet to map).
    fn finish<W: Write + ?Sized>(&mut self, output: &mut W, with_outcomes: bool) -> Result<(), ProcessError> {
        self.publish_outputs()?;
        let outcomes = match with_outcomes {
            true => self
                .published
                .iter()
                .map(serde_json::to_value)
                .collect::<Result<Vec<_>, _>>()
                .map_err(|e| ProcessError::Protocol(e.to_string()))?,
            false => Vec::new(),
        };
        send_line(
            output,
            &Event::Drained {
                fates: self.fates,
                links: self.links,
                peak_rss_bytes: super::host::peak_rss_bytes(),
                rejected: self.rejected.clone(),
                outcomes,
            },
        )?;
        Ok(())
    }

    /// Receives until frame `frame` of `sender` is in the stash. Only
    /// messages of this frame or the next are kept while waiting (agents
    /// send frame f after tick f, and frame f+1 is ticked after frame f is
    /// done): anything else on the topic was never asked for and is not
    /// let grow the stash.
    fn wait_for(&mut self, sender: usize, frame: u64) -> Result<(Header, Vec<u8>), ProcessError> {
        let deadline = std::time::Instant::now() + RECEIVE_TIMEOUT;
        loop {
            if let Some(m) = self.stash.remove(&(sender, frame)) {
                return Ok(m);
            }
            let left = deadline.saturating_duration_since(std::time::Instant::now());
            if left.is_zero() {
                return Err(ProcessError::Protocol(format!(
                    "no message from agent {sender} for frame {frame} within {RECEIVE_TIMEOUT:?}"
                )));
            }
            if let Some((h, p)) = self.receive(left)?
                && (frame..=frame + 1).contains(&h.frame)
            {
                self.stash.insert((h.sender as usize, h.frame), (h, p));
            }
        }
    }

    /// The next authentic agent message within `timeout`: one that fails
    /// authentication is counted and skipped (the run fails only past
    /// `auth::MAX_REJECTED`).
    fn receive(&mut self, timeout: Duration) -> Result<Option<(Header, Vec<u8>)>, ProcessError> {
        let Some((topic, h, p)) = self.subscriber.receive(timeout)? else {
            return Ok(None);
        };
        let Some(verifier) = self.verifiers.get_mut(topic) else {
            return Err(ProcessError::Protocol(format!(
                "message from unknown topic index {topic}"
            )));
        };
        match verifier.authenticate(&h, &p) {
            Ok(()) => Ok(Some((h, p))),
            Err(why) => {
                self.rejected
                    .reject(&verifier.stream().name(), &h, &why)
                    .map_err(ProcessError::Protocol)?;
                Ok(None)
            }
        }
    }
}

/// Runs the channel emulator until `finish`: in virtual time, frame by
/// frame as the orchestrator ticks; in realtime, on the wall clock, holding
/// every message until its arrival time (it looks at the commands waiting
/// between receiving data).
pub fn run<W: Write + ?Sized>(
    scenario: &Scenario,
    args: &ProcessArgs,
    keys: &Keys,
    realtime: bool,
    commands: &CommandQueue,
    output: &mut W,
) -> Result<(), ProcessError> {
    let run_id = args.run_id;
    let node = args.node("v2x-channel", keys).map_err(ProcessError::Protocol)?;
    let agents: Vec<_> = (0..scenario.agents.len())
        .map(|a| topology::agent_topic(scenario, run_id, a))
        .collect();
    let (link_topic, link_qos) = topology::link_topic(scenario, run_id);
    let (fate_topic, fate_qos) = topology::fate_topic(scenario, run_id);
    let key = |s: Stream| keys.get(s).map_err(|e| ProcessError::Protocol(e.to_string()));
    let link = node.publisher(&link_topic, link_qos, Sealer::new(key(Stream::Link)?))?;
    let fate = node.publisher(&fate_topic, fate_qos, Sealer::new(key(Stream::Fate)?))?;
    let reports = topology::report_receivers(scenario)
        .into_iter()
        .map(|a| {
            let (topic, qos) = topology::report_topic(run_id, a);
            Ok((
                a,
                node.publisher(&topic, qos, Sealer::new(key(Stream::Report(a as u32))?))?,
            ))
        })
        .collect::<Result<BTreeMap<_, _>, ProcessError>>()?;
    let verifiers = (0..scenario.agents.len() as u32)
        .map(|a| Ok(Verifier::new(Stream::Agent(a), key(Stream::Agent(a))?, run_id)))
        .collect::<Result<Vec<_>, ProcessError>>()?;
    let mut ch = Channel {
        emulator: Emulator::new(&scenario.resolved_channel(), scenario.world.seed, run_id),
        run_id,
        senders: scenario.agents.len(),
        subscriber: node.subscriber(&agents)?,
        verifiers,
        rejected: RejectionCounts::default(),
        stash: BTreeMap::new(),
        fates: 0,
        links: 0,
        published: Vec::new(),
        link,
        fate,
        book: ReportBook::new(scenario.agents.len()),
        reports,
        down: Default::default(),
    };
    send_line(
        output,
        &Event::Ready {
            shm_bytes: ch.link.reserved_bytes()
                + ch.fate.reserved_bytes()
                + ch.reports.values().map(|r| r.reserved_bytes()).sum::<u64>(),
        },
    )?;
    if realtime {
        realtime_loop(scenario, &mut ch, commands, output)?;
        // Stay up until the orchestrator closes stdin (see `Channel::finish`).
        while commands.recv()?.is_some() {}
        Ok(())
    } else {
        virtual_loop(scenario, &mut ch, commands, output)
    }
}

fn virtual_loop<W: Write + ?Sized>(
    scenario: &Scenario,
    ch: &mut Channel,
    commands: &CommandQueue,
    output: &mut W,
) -> Result<(), ProcessError> {
    while let Some(cmd) = commands.recv()? {
        match cmd {
            Command::Frame {
                frame,
                senders,
                down,
                until_us,
            } => {
                let now = scenario.frame_time_us(frame) as f64;
                // Collect first, then submit in sender order: arrival order over
                // the transport must not change the emulated outcome.
                let mut got = Vec::new();
                for &s in &senders {
                    got.push(ch.wait_for(s, frame)?);
                }
                for (h, p) in got {
                    ch.emulator.on_message_owned(now, &h, p, ch.senders);
                }
                // Frame f is done: nothing of it or before can be asked for again.
                ch.stash.retain(|&(_, f), _| f > frame);
                for &s in &down {
                    ch.down.insert(s);
                    ch.emulator.sender_down(s, frame, scenario.frame_time_us(frame), now);
                }
                ch.emulator.advance_to(until_us as f64);
                ch.publish_outputs()?;
                send_line(
                    output,
                    &Event::FrameDone {
                        frame,
                        fates: ch.fates,
                        links: ch.links,
                        reports: ch.book.counts(),
                    },
                )?;
            }
            Command::Finish { outcomes, .. } => {
                ch.emulator.drain();
                ch.finish(output, outcomes)?;
                // Stay up until the orchestrator closes stdin (see `Channel::finish`).
                while commands.recv()?.is_some() {}
                return Ok(());
            }
            other => {
                return Err(ProcessError::Protocol(format!(
                    "the virtual-time channel does not take {other:?}"
                )));
            }
        }
    }
    Ok(())
}

/// Realtime: how long behind the clock a message may still come (an agent
/// works on the newest due frame, so a real one is never far; a sender
/// declared down after the liveness timeout must find its frames still
/// in the book), seconds; at least 64 frames.
const REALTIME_WINDOW_S: f64 = 30.0;

/// Longest sleep between checks of the clock and the command queue.
const REALTIME_POLL: Duration = Duration::from_millis(2);

fn realtime_loop<W: Write + ?Sized>(
    scenario: &Scenario,
    ch: &mut Channel,
    commands: &CommandQueue,
    output: &mut W,
) -> Result<(), ProcessError> {
    let epoch = match commands.recv()? {
        Some(Command::Start { epoch_unix_us }) => epoch_unix_us,
        other => {
            return Err(ProcessError::Protocol(format!(
                "the realtime channel expected start, got {other:?}"
            )));
        }
    };
    let now_us = || super::host::unix_us().saturating_sub(epoch) as f64;
    let window_frames = ((REALTIME_WINDOW_S * scenario.world.frame_rate_hz) as u64).max(64);
    let mut received = 0u64;
    let mut finish_after: Option<(u64, u64, bool)> = None;
    loop {
        let now = now_us();
        let wait = ch.emulator.model().next_event().map_or(REALTIME_POLL, |t| {
            Duration::from_micros((t - now).max(0.0) as u64).min(REALTIME_POLL)
        });
        if let Some((h, p)) = ch.receive(wait)? {
            // Every authentic message counts towards what the agents sent.
            received += 1;
            // Only frames of the run and none ahead of the clock; the book of
            // taken (sender, frame) pairs keeps a window of frames behind it
            // (a frame it forgot had its fate: `offer` refuses it).
            let now_frame = (now_us() * scenario.world.frame_rate_hz / 1e6) as u64;
            let oldest = now_frame.saturating_sub(window_frames);
            let in_run = h.frame < scenario.world.frames && h.frame <= now_frame + 1;
            let taken = in_run && ch.emulator.offer(now_us(), &h, p, ch.senders);
            // (A duplicate inside the window gets no second fate and is no rejection.)
            if !in_run || (!taken && h.frame < oldest) {
                let why = wire::auth::Rejection::OutOfWindow {
                    frame: h.frame,
                    taken: format!("{oldest}..={}", now_frame + 1),
                };
                ch.rejected
                    .reject(&format!("agent/{}", h.sender), &h, &why)
                    .map_err(ProcessError::Protocol)?;
            }
            ch.emulator.forget_before(oldest);
        }
        // The emulator really holds each message until its arrival time.
        let now = now_us();
        ch.emulator.advance_to(now);
        // Once the run stopped, only its ticked frames get fates.
        let frames = finish_after.map_or(scenario.world.frames, |(_, ticked, _)| {
            ticked.min(scenario.world.frames)
        });
        ch.emulator
            .down_fates_until(now, frames, |f| scenario.frame_time_us(f), now);
        ch.publish_outputs()?;
        while let Some(cmd) = commands.try_recv()? {
            match cmd {
                Command::Down { sender, from_frame } => {
                    ch.down.insert(sender);
                    ch.emulator.sender_down_from(sender, from_frame)
                }
                Command::Skipped { sender, frame } => {
                    ch.emulator
                        .sender_skipped(sender, frame, scenario.frame_time_us(frame), now_us());
                }
                Command::Finish {
                    fates: sent,
                    frames: ticked,
                    outcomes,
                    ..
                } => finish_after = Some((sent, ticked, outcomes)),
                other => {
                    return Err(ProcessError::Protocol(format!(
                        "the realtime channel does not take {other:?}"
                    )));
                }
            }
        }
        if let Some((sent, ticked, outcomes)) = finish_after
            && received >= sent
            && ch.emulator.pending() == 0
        {
            // Ticked frames not yet due when the run stopped (interrupted) get their fates now.
            let now = now_us();
            let frames = ticked.min(scenario.world.frames);
            ch.emulator
                .down_fates_until(f64::INFINITY, frames, |f| scenario.frame_time_us(f), now);
            return ch.finish(output, outcomes);
        }
    }
}
