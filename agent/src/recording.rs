//! Recording and replay of an agent's messages: `v2x run --record` keeps
//! every published message as `<dir>/<agent>/frame_NNNNNN.v2x` (the framed
//! header + payload bytes), and `--source replay:DIR` sends those bytes again
//! instead of sensing, re-labelled for the new run.

use std::path::{Path, PathBuf};
use wire::Message;

/// Where an agent's payloads come from.
#[derive(Debug, Clone, PartialEq)]
pub enum Source {
    /// Sense the simulated world.
    Sim,
    /// Replay framed messages recorded by an earlier run from this directory
    /// (`<dir>/<agent name>/frame_NNNNNN.v2x`).
    Replay(PathBuf),
}

impl std::str::FromStr for Source {
    type Err = String;

    /// `sim` or `replay:DIR`.
    fn from_str(s: &str) -> Result<Source, String> {
        match s.split_once(':') {
            _ if s == "sim" => Ok(Source::Sim),
            Some(("replay", dir)) if !dir.is_empty() => Ok(Source::Replay(PathBuf::from(dir))),
            _ => Err(format!("unknown source '{s}': expected sim or replay:DIR")),
        }
    }
}

impl std::fmt::Display for Source {
    /// The spelling `FromStr` reads (what `v2x run` passes to each agent).
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Source::Sim => write!(f, "sim"),
            Source::Replay(dir) => write!(f, "replay:{}", dir.display()),
        }
    }
}

/// A recording could not be written or read.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{}: {message}", path.display())]
pub struct RecordingError {
    pub path: PathBuf,
    pub message: String,
}

fn recording_path(dir: &Path, agent: &str, frame: u64) -> PathBuf {
    dir.join(agent).join(format!("frame_{frame:06}.v2x"))
}

/// Writes `m` as agent `agent`'s recording of its frame.
pub fn record(dir: &Path, agent: &str, m: &Message) -> Result<(), RecordingError> {
    let path = recording_path(dir, agent, m.header.frame);
    let err = |e: std::io::Error| RecordingError {
        path: path.clone(),
        message: e.to_string(),
    };
    std::fs::create_dir_all(path.parent().expect("has a parent")).map_err(err)?;
    std::fs::write(&path, m.encode()).map_err(err)
}

/// Loads the recorded message for `frame` (recordings shorter than the run
/// are cycled) and re-labels it for this run: run id, frame, capture time
/// (the publisher gives it this run's sequence number and MAC; recordings
/// are checked for their structure only).
pub fn replay(dir: &Path, agent: &str, frame: u64, run_id: u64, time_us: u64) -> Result<Message, RecordingError> {
    let agent_dir = dir.join(agent);
    let mut path = recording_path(dir, agent, frame);
    if !path.exists() {
        let recorded = std::fs::read_dir(&agent_dir)
            .map_err(|e| RecordingError {
                path: agent_dir.clone(),
                message: e.to_string(),
            })?
            .filter(|e| {
                e.as_ref()
                    .is_ok_and(|e| e.file_name().to_string_lossy().ends_with(".v2x"))
            })
            .count() as u64;
        if recorded == 0 {
            return Err(RecordingError {
                path: agent_dir,
                message: "no recorded frames".into(),
            });
        }
        path = recording_path(dir, agent, frame % recorded);
    }
    let bytes = std::fs::read(&path).map_err(|e| RecordingError {
        path: path.clone(),
        message: e.to_string(),
    })?;
    let m = Message::decode(&bytes, None).map_err(|e| RecordingError {
        path: path.clone(),
        message: format!("corrupt recording: {e}"),
    })?;
    let mut header = m.header;
    header.run_id = run_id;
    header.frame = frame;
    header.capture_time_us = time_us;
    Ok(Message {
        header,
        payload: m.payload,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use wire::{DType, Header, TensorSpec};

    fn message(frame: u64) -> Message {
        let header = Header::new(1, 0, frame, frame * 100_000, [1.0, 2.0, 0.0, 0.0, 0.0, 0.0, 1.0]);
        let data = [frame as u8; 12];
        Message::build(header, 0, &[(TensorSpec::raw("bev", DType::U8, &[12]), &data[..])]).unwrap()
    }

    #[test]
    fn a_recording_replays_relabelled_and_cycles() {
        let dir = tempfile::tempdir().unwrap();
        for f in 0..2 {
            record(dir.path(), "rsu", &message(f)).unwrap();
        }
        // Frame 3 of a two-frame recording is recorded frame 1, labelled frame 3 of run 9.
        let m = replay(dir.path(), "rsu", 3, 9, 300_000).unwrap();
        wire::validate(&m.header, &m.payload, Some(9)).unwrap();
        assert_eq!(
            (m.header.frame, m.header.capture_time_us, m.header.pose.0[0]),
            (3, 300_000, 1.0)
        );
        assert_eq!(m.tensor("bev").unwrap().1, &[1u8; 12][..]);
        let missing = replay(dir.path(), "car", 0, 9, 0).unwrap_err();
        assert_eq!(missing.path, dir.path().join("car"));
        std::fs::write(dir.path().join("rsu/frame_000000.v2x"), b"junk").unwrap();
        let corrupt = replay(dir.path(), "rsu", 0, 9, 0).unwrap_err();
        assert!(corrupt.message.starts_with("corrupt recording: "), "{corrupt}");
    }

    #[test]
    fn sources_parse() {
        assert_eq!("sim".parse(), Ok(Source::Sim));
        assert_eq!("replay:out/a".parse(), Ok(Source::Replay(PathBuf::from("out/a"))));
        assert!("replay:".parse::<Source>().is_err());
        assert!("file".parse::<Source>().is_err());
        let replay: Source = "replay:out/a".parse().unwrap();
        assert_eq!(replay.to_string().parse(), Ok(replay));
    }
}
