//! The `v2x-agent` process loop: on each `tick f` command, produce frame f (from
//! the simulator through `agent`'s payload and model stage, or from a
//! recording, `agent::recording`) and publish it on `agent/<index>`.

use super::shell::ProcessArgs;
use crate::topology;
use agent::encoder::AgentEncoder;
use agent::payload::Outgoing;
use agent::recording::{RecordingError, Source, record, replay};
use sim::Simulator;
use sim::scenario::Scenario;
use std::io::{BufRead, Write};
use std::path::PathBuf;
use transport::TransportError;
use wire::HEADER_BYTES;
use wire::control::{Command, Event, read_line, send_line};

/// What an agent process needs.
#[derive(Debug, Clone)]
pub struct AgentConfig {
    pub scenario: Scenario,
    pub agent: usize,
    pub run_id: u64,
    pub source: Source,
    /// Record every published message under this directory.
    pub record: Option<PathBuf>,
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
    Encoder(Box<agent::encoder::EncoderError>),
}

impl From<agent::encoder::EncoderError> for AgentError {
    fn from(e: agent::encoder::EncoderError) -> Self {
        AgentError::Encoder(Box::new(e))
    }
}

/// Runs the agent until `finish` or end of input.
pub fn run<R: BufRead + ?Sized, W: Write + ?Sized>(
    cfg: &AgentConfig,
    args: &ProcessArgs,
    input: &mut R,
    output: &mut W,
) -> Result<(), AgentError> {
    let name = &cfg.scenario.agents[cfg.agent].name;
    let node = args.node(&format!("v2x-agent-{name}")).map_err(AgentError::Setup)?;
    let (topic, qos) = topology::agent_topic(&cfg.scenario, cfg.run_id, cfg.agent);
    let mut publisher = node.publisher(&topic, qos)?;
    let sim = (cfg.source == Source::Sim).then(|| Simulator::new(&cfg.scenario));
    // The model stage (late fusion's boxes, the learned archs' features), loaded before readiness.
    let encoder = match &sim {
        Some(_) => AgentEncoder::load(&cfg.scenario, cfg.agent)?,
        None => None,
    };
    let selection = if encoder.as_ref().is_some_and(AgentEncoder::uses_cameras) {
        sim::capture::SensorSelection::ALL
    } else {
        sim::capture::SensorSelection::LIDAR_ONLY
    };
    let share = cfg.scenario.shared_by(cfg.agent);
    send_line(
        output,
        &Event::Ready {
            shm_bytes: publisher.reserved_bytes(),
        },
    )?;
    while let Some(cmd) = read_line::<Command, _>(input)? {
        match cmd {
            Command::Tick { frame } => {
                let bytes = match (&sim, &cfg.source) {
                    (Some(sim), _) => {
                        // Cameras are rendered only for a model that encodes them; calibration always travels.
                        let capture = sim.capture_agent_with(cfg.agent, frame, selection);
                        let learned = match &encoder {
                            Some(e) => e.encode(&capture)?,
                            None => Vec::new(),
                        };
                        let out = Outgoing::new(&capture, cfg.run_id, &share, learned)?;
                        publisher.publish_with(out.layout.header, out.layout.payload_len(), &mut |p| out.write(p))?;
                        if let Some(dir) = &cfg.record {
                            record(dir, name, &out.to_message())?;
                        }
                        out.layout.payload_len()
                    }
                    (None, Source::Replay(dir)) => {
                        let m = replay(dir, name, frame, cfg.run_id, cfg.scenario.frame_time_us(frame))?;
                        publisher.publish(m.header, &m.payload)?;
                        m.payload.len()
                    }
                    (None, Source::Sim) => unreachable!("a simulator exists for the sim source"),
                };
                send_line(
                    output,
                    &Event::Sent {
                        frame,
                        bytes: (HEADER_BYTES + bytes) as u64,
                    },
                )?;
            }
            Command::Finish { .. } => break,
            other => {
                return Err(AgentError::Control(std::io::Error::other(format!(
                    "agents do not take {other:?}"
                ))));
            }
        }
    }
    Ok(())
}
