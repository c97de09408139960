//! Which frame an agent works on next, sans-IO: ticks in, work out.
//!
//! A car's computer never queues sensor frames: when it is free it takes
//! the newest frame that is due, and every older one it has not started is
//! skipped (each gets the fate "skipped", reason "compute busy", so the
//! ledger still accounts every frame). In virtual time the orchestrator
//! waits for each frame before ticking the next, so nothing is ever skipped.

use std::collections::BTreeSet;

/// The frame to work on now and the frames given up for it, oldest first.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Work {
    pub frame: u64,
    pub skipped: Vec<u64>,
}

/// Frames ticked and not yet started.
#[derive(Debug, Clone, Default)]
pub struct FramePacer {
    due: BTreeSet<u64>,
}

impl FramePacer {
    pub fn new() -> FramePacer {
        FramePacer::default()
    }

    /// Frame `frame` is due.
    pub fn tick(&mut self, frame: u64) {
        self.due.insert(frame);
    }

    /// Frames due and not started.
    pub fn pending(&self) -> usize {
        self.due.len()
    }

    /// The newest due frame, with every older due frame skipped; `None`
    /// when nothing is due.
    pub fn take_newest(&mut self) -> Option<Work> {
        let frame = self.due.pop_last()?;
        let skipped = std::mem::take(&mut self.due).into_iter().collect();
        Some(Work { frame, skipped })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_free_agent_takes_each_frame_and_a_busy_one_the_newest() {
        let mut p = FramePacer::new();
        assert_eq!(p.take_newest(), None);
        p.tick(0);
        assert_eq!(
            p.take_newest(),
            Some(Work {
                frame: 0,
                skipped: vec![]
            })
        );
        // Busy with frame 0 while frames 1, 2 and 3 came due.
        for f in 1..=3 {
            p.tick(f);
        }
        assert_eq!(p.pending(), 3);
        assert_eq!(
            p.take_newest(),
            Some(Work {
                frame: 3,
                skipped: vec![1, 2]
            })
        );
        assert_eq!((p.pending(), p.take_newest()), (0, None));
        // A repeated tick is one frame.
        p.tick(4);
        p.tick(4);
        assert_eq!(
            p.take_newest(),
            Some(Work {
                frame: 4,
                skipped: vec![]
            })
        );
    }
}
