//! Who talks to whom on which topic, and how each topic's shared memory is
//! sized: every process derives the same QoS from the scenario, so opening a
//! service never meets an incompatible configuration.
//!
//! - `agent/<i>`: agent i -> channel emulator, one message per frame.
//! - `link`: channel emulator -> fusion server, messages as received at the ego.
//! - `fate`: channel emulator -> fusion server, one outcome per (sender, frame).
//! - `report/<i>`: channel emulator -> agent i, a receiver report per fate
//!   of its messages (only when senders size their payloads from them,
//!   `model.budget_bytes = "auto"`).
//!
//! Each topic is one stream with its own key (`wire::auth`); a process holds
//! only the keys of the streams it publishes or reads: agent i its own two,
//! the channel every agent's plus `link` and `fate`, the fusion server
//! `link` and `fate`.

use agent::sizing::max_payload_bytes;
use sim::scenario::Scenario;
use transport::iox::TopicQos;
use transport::topic_name;
use wire::auth::Stream;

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

/// Agent `agent`'s receiver-report topic: small fixed-size reports, a
/// few frames' worth (`wire::report`).
pub fn report_topic(run_id: u64, agent: usize) -> (String, TopicQos) {
    let qos = TopicQos {
        publishers: 1,
        subscribers: 1,
        buffer: 16,
        max_payload: 1024,
    };
    (topic_name(run_id, &format!("report/{agent}")), qos)
}

/// The agents the channel sends receiver reports to: every partner (not
/// the ego, whose message never goes on the air) when senders budget from
/// them, none otherwise.
pub fn report_receivers(scenario: &Scenario) -> Vec<usize> {
    let ego = scenario.ego_index();
    match scenario.model.budget_is_auto() {
        true => (0..scenario.agents.len()).filter(|&a| a != ego).collect(),
        false => Vec::new(),
    }
}

/// The streams whose keys the channel holds: every agent's (to check
/// what it receives), `link` and `fate` (to seal what it sends), and the
/// report stream of each agent it reports to.
pub fn channel_streams(scenario: &Scenario) -> Vec<Stream> {
    (0..scenario.agents.len() as u32)
        .map(Stream::Agent)
        .chain([Stream::Link, Stream::Fate])
        .chain(report_receivers(scenario).into_iter().map(|a| Stream::Report(a as u32)))
        .collect()
}

/// The streams whose keys agent `agent` holds: its own, and its report
/// stream if the channel reports to it.
pub fn agent_streams(scenario: &Scenario, agent: usize) -> Vec<Stream> {
    let mut streams = vec![Stream::Agent(agent as u32)];
    if report_receivers(scenario).contains(&agent) {
        streams.push(Stream::Report(agent as u32));
    }
    streams
}

/// The streams whose keys the fusion server holds: the two it reads.
pub fn fusion_streams() -> Vec<Stream> {
    vec![Stream::Link, Stream::Fate]
}

/// Shared memory the whole run reserves: every agent topic, `link` and
/// `fate`, each subscribers x (buffer + 1) + 1 samples of its largest payload.
pub fn shm_needed_bytes(scenario: &Scenario, run_id: u64) -> u64 {
    let reserve = |q: &TopicQos| q.samples() as u64 * q.max_payload as u64;
    let agents: u64 = (0..scenario.agents.len())
        .map(|a| reserve(&agent_topic(scenario, run_id, a).1))
        .sum();
    let reports = report_receivers(scenario).len() as u64 * reserve(&report_topic(run_id, 0).1);
    agents + reserve(&link_topic(scenario, run_id).1) + reserve(&fate_topic(scenario, run_id).1) + reports
}

/// Checks `available` bytes of shared memory cover `needed`, with a message
/// that says what to do when they do not.
pub fn check_shm(needed: u64, available: u64) -> Result<(), String> {
    if needed <= available {
        return Ok(());
    }
    let mb = |b: u64| b as f64 / (1 << 20) as f64;
    Err(format!(
        "/dev/shm too small: the run needs {:.0} MB of shared memory, {:.0} MB are free (enlarge /dev/shm, e.g. mount -o remount,size=2G /dev/shm, use fewer agents, or --transport zenoh)",
        mb(needed),
        mb(available)
    ))
}

/// Free bytes of /dev/shm.
pub fn shm_available_bytes() -> Option<u64> {
    let s = rustix::fs::statvfs("/dev/shm").ok()?;
    Some(s.f_bavail * s.f_frsize)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shared_memory_need_is_summed_and_checked() {
        let file = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("scenarios/dair_like.toml");
        let s = sim::scenario::load(&file, &[]).unwrap();
        let need = shm_needed_bytes(&s, 1);
        // Two agent topics (1 x 3 + 1 samples each), link (1 x 7 + 1), fate (1 x 25 + 1 of 4 KiB).
        let sizes: Vec<u64> = (0..2).map(|a| max_payload_bytes(&s, a) as u64).collect();
        let expected = 4 * sizes[0] + 4 * sizes[1] + 8 * sizes[0].max(sizes[1]) + 26 * 4096;
        assert_eq!(need, expected);
        assert!(check_shm(need, need).is_ok());
        let err = check_shm(300 << 20, 64 << 20).unwrap_err();
        assert!(
            err.starts_with("/dev/shm too small: the run needs 300 MB of shared memory, 64 MB are free"),
            "{err}"
        );
        assert!(shm_available_bytes().is_some_and(|b| b > 0));
    }
}
