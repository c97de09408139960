//! The `v2x-agent` process loop: on `tick f` commands, produce the newest
//! frame ticked (from the simulator through `agent`'s payload and model
//! stage, or from a recording, `agent::recording`) and publish it on
//! `agent/<index>`; frames that came due while busy are reported skipped.

use super::reports::ReportReader;
use super::shell::{CommandQueue, ProcessArgs, Waiting};
use crate::topology;
use agent::capture_cache::CaptureCache;
use agent::encoder::AgentEncoder;
use agent::pacing::FramePacer;
use agent::payload::Outgoing;
use agent::recording::{RecordingError, Source, record, replay};
use agent::sensors_ahead::{CapturesAhead, MAX_AHEAD_BYTES};
use fusion_server::report::SensorTiming;
use sim::Simulator;
use sim::scenario::Scenario;
use std::io::Write;
use std::path::PathBuf;
use std::time::{Duration, Instant};
use transport::TransportError;
use wire::HEADER_BYTES;
use wire::auth::{Keys, Sealer, Stream, Verifier};
use wire::control::{Command, Event, send_line};

/// How often an agent waiting for its next tick reads its report stream.
const REPORT_POLL: Duration = Duration::from_millis(2);

/// What an agent process needs.
#[derive(Debug, Clone)]
pub struct AgentConfig {
    pub scenario: Scenario,
    pub agent: usize,
    pub run_id: u64,
    pub source: Source,
    /// Record every published message under this directory.
    pub record: Option<PathBuf>,
    /// Read the sensors' captures from (and store them in) this directory
    /// instead of simulating each again (`v2x run --capture-cache`).
    pub capture_cache: Option<PathBuf>,
    /// Read the model stage's outputs (a learned arch's agent features,
    /// late fusion's boxes) from (and store them in) this directory instead
    /// of encoding each capture again (`v2x run --feature-cache`).
    pub feature_cache: Option<PathBuf>,
    /// When the sensors are simulated: at each capture, or every frame
    /// before readiness (`v2x run --sensors ahead`, realtime).
    pub sensors: SensorTiming,
}

/// Why an agent process stopped.
#[derive(Debug, thiserror::Error)]
pub enum AgentError {
    #[error(transparent)]
    Transport(#[from] TransportError),
    #[error("control channel: {0}")]
    Control(#[from] std::io::Error),
    #[error(transparent)]
    Recording(#[from] RecordingError),
    #[error("payload: {0}")]
    Payload(#[from] wire::WireError),
    #[error("{0}")]
    Setup(String),
    #[error(transparent)]
    Reports(#[from] super::ProcessError),
    #[error(transparent)]
    Encoder(Box<agent::encoder::EncoderError>),
}

impl From<agent::encoder::EncoderError> for AgentError {
    fn from(e: agent::encoder::EncoderError) -> Self {
        AgentError::Encoder(Box::new(e))
    }
}

/// Runs the agent until `finish` or end of input. When free it works on
/// the newest frame ticked (`agent::pacing`); older ticked frames it has not
/// started are reported `skipped` (realtime, compute busy).
pub fn run<W: Write + ?Sized>(
    cfg: &AgentConfig,
    args: &ProcessArgs,
    keys: &Keys,
    commands: &CommandQueue,
    output: &mut W,
) -> Result<(), AgentError> {
    let name = &cfg.scenario.agents[cfg.agent].name;
    let node = args
        .node(&format!("v2x-agent-{name}"), keys)
        .map_err(AgentError::Setup)?;
    let (topic, qos) = topology::agent_topic(&cfg.scenario, cfg.run_id, cfg.agent);
    let key = keys
        .get(Stream::Agent(cfg.agent as u32))
        .map_err(|e| AgentError::Setup(e.to_string()))?;
    let mut publisher = node.publisher(&topic, qos, Sealer::new(key))?;
    let sim = (cfg.source == Source::Sim).then(|| Simulator::new(&cfg.scenario));
    // The model stage (late fusion's boxes, the learned archs' features), loaded before readiness.
    let mut encoder = match &sim {
        Some(_) => AgentEncoder::load(&cfg.scenario, cfg.agent)?,
        None => None,
    };
    if let (Some(e), Some(dir)) = (&mut encoder, &cfg.feature_cache) {
        e.keep_features(dir, &cfg.scenario, super::program_identity("--feature-cache")?)
            .map_err(|e| AgentError::Setup(format!("--feature-cache: {e}")))?;
    }
    let encoder = encoder;
    let selection = if encoder.as_ref().is_some_and(AgentEncoder::uses_cameras) {
        sim::capture::SensorSelection::ALL
    } else {
        sim::capture::SensorSelection::LIDAR_ONLY
    };
    let cache = match (&sim, &cfg.capture_cache) {
        (Some(_), Some(dir)) => Some(
            CaptureCache::open(dir, &cfg.scenario, super::program_identity("--capture-cache")?)
                .map_err(|e| AgentError::Setup(format!("--capture-cache: {e}")))?,
        ),
        _ => None,
    };
    // Realtime with the sensors ahead: every frame simulated before readiness.
    let mut ahead = match (&sim, cfg.sensors) {
        (Some(sim), SensorTiming::Ahead) => Some(
            CapturesAhead::simulate(sim, cfg.agent, cfg.scenario.world.frames, selection, MAX_AHEAD_BYTES)
                .map_err(|e| AgentError::Setup(e.to_string()))?,
        ),
        _ => None,
    };
    // Captures read back from the cache, of all taken through it; the same for features.
    let mut cache_counts = (0usize, 0usize);
    let mut feature_counts = (0usize, 0usize);
    if let (Some(sim), Some(e), fusion_server::report::TimeMode::Realtime) = (&sim, &encoder, args.time) {
        // The first encoding pays for first use (allocation, caches): not on
        // frame 0's clock. Frame 0 simulated ahead serves, else it is simulated.
        let simulated;
        let first = match ahead.as_ref().and_then(|a| a.peek(0)) {
            Some(ready) => ready,
            None => {
                simulated = sim.capture_agent_with(cfg.agent, 0, selection);
                &simulated
            }
        };
        e.encode(first)?;
    }
    // Runs whose senders budget from the channel's receiver reports.
    let mut reports = match encoder
        .as_ref()
        .and_then(|e| e.cell_budget(&cfg.scenario.channel.link_for(name)))
    {
        Some(budget) => {
            let stream = Stream::Report(cfg.agent as u32);
            let key = keys.get(stream).map_err(|e| AgentError::Setup(e.to_string()))?;
            let subscriber = node.subscriber(&[topology::report_topic(cfg.run_id, cfg.agent)])?;
            Some(ReportReader::new(
                subscriber,
                Verifier::new(stream, key, cfg.run_id),
                cfg.run_id,
                budget,
            ))
        }
        None => None,
    };
    // The reports the newest tick asks to have been taken (virtual time).
    let mut reports_due: Option<u64> = None;
    let share = cfg.scenario.shared_by(cfg.agent);
    let delay = Duration::from_secs_f64(cfg.scenario.compute.agent_delay_ms / 1e3);
    send_line(
        output,
        &Event::Ready {
            shm_bytes: publisher.reserved_bytes(),
        },
    )?;
    let mut pacer = FramePacer::new();
    // Ticks go to the pacer; `finish` or the end of input ends the loop.
    let take = |cmd: Command, pacer: &mut FramePacer, due: &mut Option<u64>| -> Result<bool, AgentError> {
        match cmd {
            Command::Tick { frame, reports } => {
                pacer.tick(frame);
                *due = reports;
                Ok(true)
            }
            Command::Finish { .. } => Ok(false),
            other => Err(AgentError::Control(std::io::Error::other(format!(
                "agents do not take {other:?}"
            )))),
        }
    };
    loop {
        if pacer.pending() == 0 {
            // Waiting for the next tick: keep the report stream read, so the
            // channel never blocks on this agent's full buffer.
            let cmd = loop {
                match &mut reports {
                    None => break commands.recv()?,
                    Some(r) => match commands.wait(REPORT_POLL)? {
                        Waiting::Command(c) => break Some(c),
                        Waiting::Ended => break None,
                        Waiting::Nothing => r.pump()?,
                    },
                }
            };
            let Some(cmd) = cmd else { break };
            if !take(cmd, &mut pacer, &mut reports_due)? {
                break;
            }
        }
        // Everything that came due while this agent was busy.
        let mut more = true;
        while more && let Some(cmd) = commands.try_recv()? {
            more = take(cmd, &mut pacer, &mut reports_due)?;
        }
        let Some(work) = pacer.take_newest() else {
            if more {
                continue;
            }
            break;
        };
        for frame in work.skipped {
            send_line(output, &Event::Skipped { frame })?;
        }
        let frame = work.frame;
        let started = Instant::now();
        let (bytes, capture_us) = match (&sim, &cfg.source) {
            (Some(sim), _) => {
                // Cameras are rendered only for a model that encodes them; calibration always travels.
                let capture = match (ahead.as_mut().and_then(|a| a.take(frame)), &cache) {
                    (Some(ready), _) => ready,
                    (None, Some(c)) => {
                        let got = c.capture(sim, cfg.agent, frame, selection);
                        cache_counts.0 += usize::from(got.read_back);
                        cache_counts.1 += 1;
                        if let Some(e) = got.store_failed {
                            eprintln!("warning: {e} (the capture is simulated again by the next run)");
                        }
                        got.value
                    }
                    (None, None) => sim.capture_agent_with(cfg.agent, frame, selection),
                };
                let captured = started.elapsed();
                if let Some(r) = &mut reports {
                    r.take(reports_due)?;
                }
                let plan = reports
                    .as_ref()
                    .map(|r| r.budget.plan(cfg.scenario.model.camera_share_max));
                let cameras = plan.is_none_or(|p| p.cameras);
                let (learned, bev_stage_bytes) = match &encoder {
                    Some(e) => {
                        let enc = e.encode_within(&capture, plan.map(|p| p.cell_bytes), cameras)?;
                        if let Some(used) = enc.feature_cache {
                            feature_counts.0 += usize::from(used.read_back);
                            feature_counts.1 += 1;
                            if let Some(e) = used.store_failed {
                                eprintln!("warning: {e} (the next run encodes this capture again)");
                            }
                        }
                        (enc.tensors, enc.bev_stage_bytes)
                    }
                    None => (Vec::new(), None),
                };
                let out = Outgoing::new(&capture, cfg.run_id, &share, learned)?;
                std::thread::sleep(delay);
                publisher.publish_with(out.layout.header, out.layout.payload_len(), &mut |p| out.write(p))?;
                if let (Some(r), Some(b)) = (&mut reports, bev_stage_bytes) {
                    r.budget.on_sent_plan(frame, b, cameras);
                }
                if let Some(dir) = &cfg.record {
                    record(dir, name, &out.to_message())?;
                }
                (out.layout.payload_len(), captured)
            }
            (None, Source::Replay(dir)) => {
                let m = replay(dir, name, frame, cfg.run_id, cfg.scenario.frame_time_us(frame))?;
                std::thread::sleep(delay);
                publisher.publish(m.header, &m.payload)?;
                (m.payload.len(), Duration::ZERO)
            }
            (None, Source::Sim) => unreachable!("a simulator exists for the sim source"),
        };
        let micros = |d: Duration| d.as_micros() as u64;
        send_line(
            output,
            &Event::Sent {
                frame,
                bytes: (HEADER_BYTES + bytes) as u64,
                capture_us: micros(capture_us),
                encode_us: micros(started.elapsed().saturating_sub(capture_us)),
                rejected: reports.as_ref().map(|r| r.rejected.clone()).unwrap_or_default(),
            },
        )?;
        if !more {
            break;
        }
    }
    if cache.is_some() {
        eprintln!(
            "capture cache: {} of {} captures read back",
            cache_counts.0, cache_counts.1
        );
    }
    if feature_counts.1 > 0 {
        eprintln!(
            "feature cache: {} of {} model-stage outputs read back",
            feature_counts.0, feature_counts.1
        );
    }
    Ok(())
}
