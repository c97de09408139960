//! The `v2x-fusion` process loop: receives `link` messages and `fate`
//! outcomes, keeps the ledger, assembles frames, runs the scenario's
//! detector on what arrived by each frame's deadline, and records what the
//! received payloads hold (decoded through the link's codecs, exactly as a
//! receiver would).

use super::ProcessError;
use crate::topology;
use channel_emulator::fate::{Fate, Outcome};
use channel_emulator::ledger::Ledger;
use fusion_server::assembler::FrameAssembler;
use fusion_server::detection::FrameDetector;
use serde::Serialize;
use sim::scenario::Scenario;
use std::collections::BTreeMap;
use std::io::{BufRead, Write};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, mpsc};
use std::time::Duration;
use wire::control::{Command, Event, read_line, send_line};

use super::shell::ProcessArgs;
use wire::{CodecId, DType, Header, Message};

const PUMP_TIMEOUT: Duration = Duration::from_secs(30);

/// What one sender contributed to an assembled frame.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SenderInFrame {
    pub agent: String,
    /// `None` when the message was still travelling at the deadline.
    pub fate: Option<Fate>,
    /// BEV cells with at least one point, after decoding.
    pub bev_cells: Option<u64>,
    /// Points received, after decoding.
    pub points: Option<u64>,
}

/// One assembled frame.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FrameRecord {
    pub frame: u64,
    pub by_deadline: bool,
    pub senders: Vec<SenderInFrame>,
}

/// A tensor's dims and decoded bytes; None when the message lacks it.
type DecodedTensor = Option<(Vec<u32>, Vec<u8>)>;

/// Counts decoded payload content (BEV occupancy and points) of a message.
/// `known_points`: the point count when the detector already decoded the
/// message (its points are not decoded a second time).
fn measure(m: &Message, known_points: Option<Option<u64>>) -> Result<(Option<u64>, Option<u64>), String> {
    let decode = |name: &str| -> Result<DecodedTensor, String> {
        let Some((desc, bytes)) = m.tensor(name) else {
            return Ok(None);
        };
        let stages: Vec<CodecId> = desc.codec_ids().iter().filter_map(|&c| CodecId::from_u8(c)).collect();
        let dtype = DType::from_u8(desc.dtype).ok_or("bad dtype")?;
        let raw =
            channel_emulator::codec::decode(bytes, &stages, dtype, desc.dims()).map_err(|e| format!("{name}: {e}"))?;
        Ok(Some((desc.dims().to_vec(), raw)))
    };
    let bev = decode("bev")?.map(|(dims, raw)| {
        let plane = (dims[1] * dims[2]) as usize;
        raw[..plane * 4]
            .chunks_exact(4)
            .filter(|c| f32::from_le_bytes((*c).try_into().unwrap()) > 0.0)
            .count() as u64
    });
    let points = match known_points {
        Some(n) => n,
        None => decode("points")?.map(|(dims, _)| dims[0] as u64),
    };
    Ok((bev, points))
}

/// Where `v2x-fusion` looks for the detector's weights when the scenario names none.
pub const DEFAULT_WEIGHTS: &str = "models/single_lidar.safetensors";

enum Incoming {
    /// Boxed: a message header is large next to an outcome.
    Link(Box<Message>),
    Fate(Outcome),
}

/// The fusion server's books: ledger, assembler, messages waiting for their frame.
struct FusionState {
    ledger: Ledger,
    assembler: FrameAssembler,
    messages: BTreeMap<(usize, u64), Message>,
    links: u64,
    frames: Vec<FrameRecord>,
    names: Vec<String>,
    detector: Option<FrameDetector>,
    /// Delivered messages the detector could not decode, with the reason.
    undecodable: Vec<String>,
}

impl FusionState {
    fn take(&mut self, item: Result<Incoming, String>) -> Result<(), ProcessError> {
        match item.map_err(ProcessError::Protocol)? {
            Incoming::Fate(o) => {
                self.assembler.on_outcome(&o);
                self.ledger
                    .record(o)
                    .map_err(|e| ProcessError::Protocol(e.to_string()))?;
            }
            Incoming::Link(m) => {
                self.links += 1;
                self.messages.insert((m.header.sender as usize, m.header.frame), *m);
            }
        }
        Ok(())
    }

    /// Blocks until the counts the channel reported, then takes whatever else is already here.
    fn pump(
        &mut self,
        rx: &mpsc::Receiver<Result<Incoming, String>>,
        fates: u64,
        links: u64,
    ) -> Result<(), ProcessError> {
        while (self.ledger.len() as u64) < fates || self.links < links {
            let item = rx.recv_timeout(PUMP_TIMEOUT).map_err(|_| {
                ProcessError::Protocol(format!(
                    "waited {PUMP_TIMEOUT:?} for {fates} fates / {links} links, have {} / {}",
                    self.ledger.len(),
                    self.links
                ))
            })?;
            self.take(item)?;
        }
        while let Ok(item) = rx.try_recv() {
            self.take(item)?;
        }
        Ok(())
    }

    /// Records every frame complete at `now_us`.
    fn assemble(&mut self, now_us: u64) -> Result<(), ProcessError> {
        while let Some(done) = self.assembler.poll_complete(now_us) {
            let mut senders = Vec::new();
            let mut received = Vec::new();
            for (s, fate) in done.fates.iter().enumerate() {
                let (bev_cells, points) = match self.messages.remove(&(s, done.frame)) {
                    Some(m) if fate.as_ref().is_some_and(Fate::arrives) => {
                        // Only messages that arrived by the deadline are fused:
                        // late ones are in the ledger but came after the frame was due.
                        let mut known_points = None;
                        if self.detector.is_some() && fate == &Some(Fate::Delivered) {
                            // A message whose tensors cannot be decoded is not fused, and the report says why.
                            match fusion_server::received::decode(&m) {
                                Ok(r) => {
                                    known_points = Some(r.points.as_ref().map(|p| p.len() as u64));
                                    received.push(r);
                                }
                                Err(e) => self.undecodable.push(e.to_string()),
                            }
                        }
                        // A partial tensor whose codec cannot decode the zeroed bytes is unusable, not fatal.
                        measure(&m, known_points).unwrap_or((None, None))
                    }
                    _ => (None, None),
                };
                senders.push(SenderInFrame {
                    agent: self.names[s].clone(),
                    fate: fate.clone(),
                    bev_cells,
                    points,
                });
            }
            if let Some(d) = self.detector.as_mut() {
                d.on_frame(done.frame, &received)
                    .map_err(|e| ProcessError::Protocol(format!("detection on frame {}: {e}", done.frame)))?;
            }
            self.frames.push(FrameRecord {
                frame: done.frame,
                by_deadline: done.by_deadline,
                senders,
            });
        }
        Ok(())
    }
}

/// Runs the fusion server in virtual time until `finish`.
pub fn run<R: BufRead + ?Sized, W: Write + ?Sized>(
    scenario: &Scenario,
    args: &ProcessArgs,
    input: &mut R,
    output: &mut W,
) -> Result<(), ProcessError> {
    let run_id = args.run_id;
    let names: Vec<String> = scenario.agents.iter().map(|a| a.name.clone()).collect();
    // Before readiness: a bad weight file fails the handshake, not frame 0.
    let detector = FrameDetector::new(scenario, std::path::Path::new(DEFAULT_WEIGHTS))
        .map_err(|e| ProcessError::Protocol(e.to_string()))?;
    let (link_topic, link_qos) = topology::link_topic(scenario, run_id);
    let (fate_topic, fate_qos) = topology::fate_topic(scenario, run_id);
    // The receiving thread owns its iceoryx2 ports (they are single-threaded)
    // and drains them continuously, so the channel never waits on us.
    let (tx, rx) = mpsc::channel::<Result<Incoming, String>>();
    let (ready_tx, ready_rx) = mpsc::channel::<Result<(), String>>();
    let stop = Arc::new(AtomicBool::new(false));
    let stop_rx = stop.clone();
    let thread_args = args.clone();
    let receiver = std::thread::spawn(move || {
        let setup = || -> Result<_, String> {
            let node = thread_args.node("v2x-fusion")?;
            let sub = node
                .subscriber(&[(link_topic.clone(), link_qos), (fate_topic.clone(), fate_qos)])
                .map_err(|e| e.to_string())?;
            Ok((node, sub))
        };
        let (_node, mut sub) = match setup() {
            Ok(x) => {
                let _ = ready_tx.send(Ok(()));
                x
            }
            Err(e) => {
                let _ = ready_tx.send(Err(e));
                return;
            }
        };
        while !stop_rx.load(Ordering::Relaxed) {
            let mut got: Option<(Header, Vec<u8>)> = None;
            match sub.receive_with(Duration::from_millis(50), &mut |h, p| got = Some((*h, p.to_vec()))) {
                Ok(_) => {}
                Err(e) => {
                    let _ = tx.send(Err(e.to_string()));
                    return;
                }
            }
            let Some((header, payload)) = got else { continue };
            let item = match wire::validate(&header, &payload, Some(run_id)) {
                Err(e) => Err(format!("invalid message from the channel: {e}")),
                Ok(()) => {
                    let m = Message { header, payload };
                    match m.tensor("outcome") {
                        Some((_, json)) => serde_json::from_slice::<Outcome>(json)
                            .map(Incoming::Fate)
                            .map_err(|e| e.to_string()),
                        None => Ok(Incoming::Link(Box::new(m))),
                    }
                }
            };
            if tx.send(item).is_err() {
                return;
            }
        }
    });
    ready_rx
        .recv()
        .map_err(|_| ProcessError::Protocol("receiver thread died".into()))?
        .map_err(ProcessError::Protocol)?;
    send_line(output, &Event::Ready { shm_bytes: 0 })?;

    let period_us = 1e6 / scenario.world.frame_rate_hz;
    let deadline_us = scenario.channel.link_for(&names[scenario.ego_index()]).deadline_ms as u64 * 1000;
    let mut st = FusionState {
        ledger: Ledger::new(),
        assembler: FrameAssembler::new(names.len(), scenario.world.frames, period_us, deadline_us),
        messages: BTreeMap::new(),
        links: 0,
        frames: Vec::new(),
        names: names.clone(),
        detector,
        undecodable: Vec::new(),
    };
    let result = (|| -> Result<(), ProcessError> {
        while let Some(cmd) = read_line::<Command, _>(input)? {
            match cmd {
                Command::Time { now_us, fates, links } => {
                    st.pump(&rx, fates, links)?;
                    st.assemble(now_us)?;
                }
                Command::Finish { fates, links } => {
                    st.pump(&rx, fates, links)?;
                    st.assemble(u64::MAX)?;
                    let detection = st
                        .detector
                        .as_ref()
                        .map(|d| serde_json::json!({"arch": d.arch(), "ap": d.evaluation(), "frames": d.frames(), "undecodable": st.undecodable, "fallback_frames": d.fallback_frames()}));
                    let report = serde_json::json!({
                        "detection": detection,
                        "ledger": st.ledger.summary(&names),
                        "frames_assembled": st.assembler.assembled(),
                        "frames": st.frames,
                        "outcomes": st.ledger.outcomes().collect::<Vec<_>>(),
                    });
                    send_line(output, &Event::Report { report })?;
                    return Ok(());
                }
                other => {
                    return Err(ProcessError::Protocol(format!(
                        "the fusion server does not take {other:?}"
                    )));
                }
            }
        }
        Ok(())
    })();
    stop.store(true, Ordering::Relaxed);
    let _ = receiver.join();
    result
}
