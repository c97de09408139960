//! An agent's sensor frames simulated before a realtime run's clock starts
//! (`v2x run --sensors ahead`), so that at each capture the data is ready,
//! as a real sensor's is, and the cores carry only the perception.
//!
//! The harness's sensor simulation (ray-cast LiDAR, rendered cameras) costs
//! 25-35 ms of CPU per agent and frame on a 2-core machine: in realtime it
//! would compete with the encoding and the fusion for the same cores and
//! push every output past its deadline, a cost no car pays. Frames are kept
//! in memory up to [`MAX_AHEAD_BYTES`] per agent; a run that would need more
//! is refused before it starts (with `--sensors inline` it simulates at each
//! capture instead).

use sim::capture::{AgentCapture, SensorSelection, Simulator};

/// Most bytes of captures one agent holds ahead (about 500 frames of an
/// agent with four cameras and a LiDAR, 4000 of dair_like's one camera).
pub const MAX_AHEAD_BYTES: usize = 2 << 30;

/// Why the frames cannot be simulated ahead.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum AheadError {
    #[error(
        "--sensors ahead: {frames} frames of about {per_frame_mb:.1} MB each would hold {total_gb:.1} GB of \
         captures in this agent's memory, over the {limit_gb:.0} GiB it may; run with --sensors inline or fewer \
         world.frames"
    )]
    TooLarge {
        frames: u64,
        per_frame_mb: f64,
        total_gb: f64,
        limit_gb: f64,
    },
}

/// Every frame of one agent, simulated before the run; each is taken once.
#[derive(Debug)]
pub struct CapturesAhead {
    frames: Vec<Option<AgentCapture>>,
}

impl CapturesAhead {
    /// Simulates frames `0..frames` of `agent` with `sensors`, refusing
    /// (after the first frame, from its size) a run whose captures would
    /// take more than `limit_bytes`.
    pub fn simulate(
        sim: &Simulator,
        agent: usize,
        frames: u64,
        sensors: SensorSelection,
        limit_bytes: usize,
    ) -> Result<CapturesAhead, AheadError> {
        let mut out = Vec::new();
        for frame in 0..frames {
            let capture = sim.capture_agent_with(agent, frame, sensors);
            if frame == 0 {
                let per_frame = capture.heap_bytes();
                let total = per_frame as u128 * frames as u128;
                if total > limit_bytes as u128 {
                    return Err(AheadError::TooLarge {
                        frames,
                        per_frame_mb: per_frame as f64 / 1e6,
                        total_gb: total as f64 / 1e9,
                        limit_gb: limit_bytes as f64 / (1u64 << 30) as f64,
                    });
                }
                out.reserve_exact(frames as usize);
            }
            out.push(Some(capture));
        }
        Ok(CapturesAhead { frames: out })
    }

    /// Frame `frame`'s capture, left in place (`None` for a frame beyond
    /// the run or one already taken).
    pub fn peek(&self, frame: u64) -> Option<&AgentCapture> {
        self.frames.get(usize::try_from(frame).ok()?)?.as_ref()
    }

    /// Frame `frame`'s capture, handed out once (`None` for a frame beyond
    /// the run or one already taken).
    pub fn take(&mut self, frame: u64) -> Option<AgentCapture> {
        self.frames.get_mut(usize::try_from(frame).ok()?)?.take()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::Path;

    fn scenario() -> sim::Scenario {
        let file = Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios/dair_like.toml");
        sim::scenario::load(&file, &["world.frames=3".to_string()]).unwrap()
    }

    #[test]
    fn frames_ahead_are_the_captures_simulated_at_capture_and_each_is_taken_once() {
        let s = scenario();
        let sim = Simulator::new(&s);
        let mut ahead = CapturesAhead::simulate(&sim, 1, 3, SensorSelection::ALL, MAX_AHEAD_BYTES).unwrap();
        assert_eq!(ahead.peek(2), Some(&sim.capture_agent_with(1, 2, SensorSelection::ALL)));
        for frame in [2, 0, 1] {
            let c = ahead.take(frame).unwrap();
            assert_eq!(c, sim.capture_agent_with(1, frame, SensorSelection::ALL));
        }
        assert_eq!(ahead.take(1), None, "taken already");
        assert_eq!(ahead.peek(1), None, "taken already");
        assert_eq!(ahead.take(3), None, "beyond the run");
        assert_eq!(ahead.take(u64::MAX), None);
    }

    #[test]
    fn a_run_whose_captures_exceed_the_limit_is_refused_with_the_sizes() {
        let s = scenario();
        let sim = Simulator::new(&s);
        let one = sim.capture_agent_with(0, 0, SensorSelection::ALL).heap_bytes();
        // Room for two frames of three: refused, naming the sizes and the way out.
        let e = CapturesAhead::simulate(&sim, 0, 3, SensorSelection::ALL, 2 * one).unwrap_err();
        let AheadError::TooLarge {
            frames, per_frame_mb, ..
        } = &e;
        assert_eq!(*frames, 3);
        assert!((per_frame_mb - one as f64 / 1e6).abs() < 1e-9);
        assert!(e.to_string().contains("--sensors inline"), "{e}");
        // Room for all three: simulated.
        assert!(CapturesAhead::simulate(&sim, 0, 3, SensorSelection::ALL, 3 * one).is_ok());
    }
}
