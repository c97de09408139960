//! Who talks to whom on which topic, and how each topic's shared memory is
//! sized: every process derives the same QoS from the scenario, so opening a
//! service never meets an incompatible configuration.
//!
//! - `agent/<i>`: agent i -> channel emulator, one message per frame.
//! - `link`: channel emulator -> fusion server, messages as received at the ego.
//! - `fate`: channel emulator -> fusion server, one outcome per (sender, frame).

use sim::scenario::Scenario;
use wire::transport::iox::TopicQos;
use wire::transport::topic_name;

/// The largest payload agent `agent` can produce: points at every beam x
/// step (16 bytes each) plus the BEV tensor.
pub fn max_payload_bytes(scenario: &Scenario, agent: usize) -> usize {
    let points = scenario.agents[agent]
        .lidar
        .as_ref()
        .map_or(0, |l| l.beams as usize * l.azimuth_steps as usize * 16);
    points + agent::bev_raster::BevGrid::CPU.elements() * 4 + 64
}

/// Agent `agent`'s topic: one publisher, one subscriber, two frames deep.
pub fn agent_topic(scenario: &Scenario, run_id: u64, agent: usize) -> (String, TopicQos) {
    let qos = TopicQos {
        publishers: 1,
        subscribers: 1,
        buffer: 2,
        max_payload: max_payload_bytes(scenario, agent),
    };
    (topic_name(run_id, &format!("agent/{agent}")), qos)
}

/// The link topic: deep enough for every sender's message of a few frames.
pub fn link_topic(scenario: &Scenario, run_id: u64) -> (String, TopicQos) {
    let n = scenario.agents.len();
    let max_payload = (0..n).map(|a| max_payload_bytes(scenario, a)).max().unwrap_or(0);
    (
        topic_name(run_id, "link"),
        TopicQos {
            publishers: 1,
            subscribers: 1,
            buffer: 2 * n + 2,
            max_payload,
        },
    )
}

/// The fate topic: small JSON outcomes.
pub fn fate_topic(scenario: &Scenario, run_id: u64) -> (String, TopicQos) {
    let n = scenario.agents.len();
    (
        topic_name(run_id, "fate"),
        TopicQos {
            publishers: 1,
            subscribers: 1,
            buffer: 8 * n + 8,
            max_payload: 4096,
        },
    )
}
