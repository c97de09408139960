//! The control protocol between `v2x run` and the processes it spawns: one
//! JSON object per line, commands on the child's stdin, events on its
//! stdout. Data never travels here, only orchestration (ticks, readiness,
//! completion); payloads go through the transports.

use crate::auth::{Keys, RejectionCounts};
use serde::{Deserialize, Serialize};
use std::io::{BufRead, Write};

/// Orchestrator -> process.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "cmd", rename_all = "snake_case")]
pub enum Command {
    /// Every process, first: the keys of the streams it publishes and reads
    /// (`auth`). Over the control pipe, never argv or the environment.
    Keys { keys: Keys },
    /// Agents: produce and publish frame `frame`. `reports` (virtual time,
    /// runs with receiver reports): the agent sizes the frame from exactly
    /// its first `reports` reports, waiting for any not yet received, so
    /// a run does not depend on when the transport delivers them.
    Tick {
        frame: u64,
        #[serde(default, skip_serializing_if = "Option::is_none")]
        reports: Option<u64>,
    },
    /// Channel: take frame `frame` from `senders`, record senders in `down` as
    /// lost ("sender down"), run the link model up to `until_us` and publish
    /// every outcome due by then.
    Frame {
        frame: u64,
        senders: Vec<usize>,
        down: Vec<usize>,
        until_us: u64,
    },
    /// Fusion: wait for `fates` fates and `links` link messages in total, then
    /// assemble every frame complete at `now_us`.
    Time { now_us: u64, fates: u64, links: u64 },
    /// Realtime channel and fusion server: the run's clock starts at this
    /// wall-clock instant (microseconds since the Unix epoch); frame f is
    /// captured at start + t_f.
    Start { epoch_unix_us: u64 },
    /// Realtime channel: `sender` is down from frame `from_frame` on.
    Down { sender: usize, from_frame: u64 },
    /// Realtime channel: `sender` skipped frame `frame` (compute busy).
    Skipped { sender: usize, frame: u64 },
    /// Channel: drain the link model and publish what is left (realtime: once
    /// `fates` messages, the number the agents sent, have been received, and in
    /// real time). Fusion: wait for `fates` / `links` in total, then report.
    /// Agents: exit. `frames`: the frames that were ticked (fewer than the
    /// scenario's when the run was stopped): nothing beyond them is
    /// assembled or given a fate. After a fault: `missing` (fusion) is the
    /// reason to record as the fate "lost" of every (sender, frame) below
    /// `frames` whose fate never came (the channel died); `outcomes`
    /// (channel) asks for every fate published in `drained` (the fusion
    /// server died, and with it its ledger).
    Finish {
        fates: u64,
        links: u64,
        frames: u64,
        #[serde(default, skip_serializing_if = "Option::is_none")]
        missing: Option<String>,
        #[serde(default, skip_serializing_if = "std::ops::Not::not")]
        outcomes: bool,
    },
}

/// Process -> orchestrator.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "event", rename_all = "snake_case")]
pub enum Event {
    /// Ports are up; `shm_bytes` is the shared memory this process's publishers reserve.
    Ready { shm_bytes: u64 },
    /// An agent published frame `frame` (`bytes` = header + payload) after
    /// `capture_us` of sensor simulation and `encode_us` of payload and model
    /// work (the compute delay of the scenario included).
    Sent {
        frame: u64,
        bytes: u64,
        #[serde(default)]
        capture_us: u64,
        #[serde(default)]
        encode_us: u64,
        /// Messages the agent rejected so far (forged receiver reports),
        /// by stream and reason.
        #[serde(default, skip_serializing_if = "RejectionCounts::is_empty")]
        rejected: RejectionCounts,
    },
    /// An agent skipped frame `frame`: it was still busy with an earlier one
    /// when the frame was due, and went on with the newest frame instead.
    Skipped { frame: u64 },
    /// The channel handled a frame command; totals published so far
    /// (`reports`: per agent, in runs with receiver reports).
    FrameDone {
        frame: u64,
        fates: u64,
        links: u64,
        #[serde(default, skip_serializing_if = "Vec::is_empty")]
        reports: Vec<u64>,
    },
    /// The channel drained; totals published, its peak resident memory and
    /// the messages it rejected.
    Drained {
        fates: u64,
        links: u64,
        peak_rss_bytes: u64,
        #[serde(default)]
        rejected: RejectionCounts,
        /// Every fate published (only when `finish` asked for them).
        #[serde(default, skip_serializing_if = "Vec::is_empty")]
        outcomes: Vec<serde_json::Value>,
    },
    /// Every process, every [`HEARTBEAT`] from a thread of its own: it is
    /// alive (a stopped process sends none; the orchestrator's liveness
    /// timeout notices).
    Alive,
    /// The fusion server's report block.
    Report { report: serde_json::Value },
    /// Fatal error in the process (it exits afterwards).
    Failed { message: String },
}

/// How often every process says it is alive.
pub const HEARTBEAT: std::time::Duration = std::time::Duration::from_millis(500);

/// Writes one line.
pub fn send_line<T: Serialize, W: Write + ?Sized>(out: &mut W, msg: &T) -> std::io::Result<()> {
    let mut line = serde_json::to_string(msg).map_err(std::io::Error::other)?;
    line.push('\n');
    out.write_all(line.as_bytes())?;
    out.flush()
}

/// Reads one line; `Ok(None)` at end of input.
pub fn read_line<T: for<'de> Deserialize<'de>, R: BufRead + ?Sized>(input: &mut R) -> std::io::Result<Option<T>> {
    let mut line = String::new();
    if input.read_line(&mut line)? == 0 {
        return Ok(None);
    }
    // The line itself is not repeated: it may be the run's keys.
    serde_json::from_str(line.trim()).map(Some).map_err(|e| {
        std::io::Error::new(
            std::io::ErrorKind::InvalidData,
            format!("bad control line ({} bytes): {e}", line.trim().len()),
        )
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lines_round_trip() {
        let mut buf = Vec::new();
        send_line(
            &mut buf,
            &Command::Frame {
                frame: 3,
                senders: vec![0, 2],
                down: vec![1],
                until_us: 400_000,
            },
        )
        .unwrap();
        let sent = Event::Sent {
            frame: 3,
            bytes: 99,
            capture_us: 7,
            encode_us: 11,
            rejected: RejectionCounts::default(),
        };
        send_line(&mut buf, &sent).unwrap();
        let mut r = std::io::BufReader::new(&buf[..]);
        let c: Command = read_line(&mut r).unwrap().unwrap();
        assert_eq!(
            c,
            Command::Frame {
                frame: 3,
                senders: vec![0, 2],
                down: vec![1],
                until_us: 400_000
            }
        );
        let e: Event = read_line(&mut r).unwrap().unwrap();
        assert_eq!(e, sent);
        assert!(read_line::<Command, _>(&mut r).unwrap().is_none());
        assert!(read_line::<Command, _>(&mut std::io::BufReader::new(&b"{\"cmd\":\"nope\"}\n"[..])).is_err());
    }
}
