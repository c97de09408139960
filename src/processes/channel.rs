//! The `v2x-channel` process loop: receives every agent's messages, runs
//! them through the emulator core, and publishes what the ego receives on
//! `link` and every message's fate on `fate`.

use crate::topology;
use channel_emulator::emulator::{Emulator, Output};
use sim::scenario::Scenario;
use std::collections::BTreeMap;
use std::io::{BufRead, Write};
use std::time::Duration;
use wire::control::{Command, Event, read_line, send_line};
use wire::transport::iox::{IoxNode, IoxPublisher, IoxSubscriber};
use wire::transport::{Publisher, Subscriber};
use wire::{DType, Header, Message, TensorSpec};

/// How long to wait for a message an agent reported as sent.
const RECEIVE_TIMEOUT: Duration = Duration::from_secs(30);

/// A process loop failed.
#[derive(Debug, thiserror::Error)]
pub enum ProcessError {
    #[error(transparent)]
    Transport(#[from] wire::transport::TransportError),
    #[error("control channel: {0}")]
    Control(#[from] std::io::Error),
    #[error("{0}")]
    Protocol(String),
}

/// Encodes an outcome as a message on the fate topic: the header names the
/// sender and frame, one u8 tensor holds the outcome as JSON.
pub fn fate_message(run_id: u64, o: &channel_emulator::fate::Outcome) -> Message {
    let json = serde_json::to_vec(o).expect("outcomes serialise");
    let header = Header::new(
        run_id,
        o.sender as u32,
        o.frame,
        o.capture_time_us,
        [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0],
    );
    Message::build(
        header,
        0,
        &[(TensorSpec::raw("outcome", DType::U8, &[json.len() as u32]), &json)],
    )
    .expect("a small u8 tensor always fits")
}

struct Channel {
    emulator: Emulator,
    run_id: u64,
    senders: usize,
    subscriber: IoxSubscriber,
    link: IoxPublisher,
    fate: IoxPublisher,
    stash: BTreeMap<(usize, u64), (Header, Vec<u8>)>,
    fates: u64,
    links: u64,
}

impl Channel {
    fn publish_outputs(&mut self) -> Result<(), ProcessError> {
        while let Some(Output { outcome, message }) = self.emulator.poll() {
            if let Some(m) = message {
                self.link.publish(m.header, &m.payload)?;
                self.links += 1;
            }
            let f = fate_message(self.run_id, &outcome);
            self.fate.publish(f.header, &f.payload)?;
            self.fates += 1;
        }
        Ok(())
    }

    /// Receives until frame `frame` of `sender` is in the stash.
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
            if let Some((h, p)) = self.subscriber.receive(left)? {
                self.stash.insert((h.sender as usize, h.frame), (h, p));
            }
        }
    }
}

/// Runs the channel emulator in virtual time until `finish`.
pub fn run<R: BufRead + ?Sized, W: Write + ?Sized>(
    scenario: &Scenario,
    run_id: u64,
    input: &mut R,
    output: &mut W,
) -> Result<(), ProcessError> {
    let node = IoxNode::new("v2x-channel")?;
    let agents: Vec<_> = (0..scenario.agents.len())
        .map(|a| topology::agent_topic(scenario, run_id, a))
        .collect();
    let (link_topic, link_qos) = topology::link_topic(scenario, run_id);
    let (fate_topic, fate_qos) = topology::fate_topic(scenario, run_id);
    let link = node.publisher(&link_topic, link_qos)?;
    let fate = node.publisher(&fate_topic, fate_qos)?;
    let mut ch = Channel {
        emulator: Emulator::new(scenario, run_id),
        run_id,
        senders: scenario.agents.len(),
        subscriber: node.subscriber(&agents)?,
        stash: BTreeMap::new(),
        fates: 0,
        links: 0,
        link,
        fate,
    };
    send_line(
        output,
        &Event::Ready {
            shm_bytes: ch.link.reserved_bytes() + ch.fate.reserved_bytes(),
        },
    )?;
    while let Some(cmd) = read_line::<Command, _>(input)? {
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
                for (h, p) in &got {
                    ch.emulator.on_message(now, h, p, ch.senders);
                }
                for &s in &down {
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
                    },
                )?;
            }
            Command::Finish { .. } => {
                ch.emulator.drain();
                ch.publish_outputs()?;
                send_line(
                    output,
                    &Event::Drained {
                        fates: ch.fates,
                        links: ch.links,
                    },
                )?;
                break;
            }
            other => return Err(ProcessError::Protocol(format!("the channel does not take {other:?}"))),
        }
    }
    Ok(())
}
