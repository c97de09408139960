//! The ego's ground truth per frame, kept on disk so that the runs of a
//! sweep compute it once per world instead of once per run.
//!
//! Scoring a frame needs its ground truth, which the fusion server computes
//! from the scenario by simulating every agent's sensors (a vehicle counts
//! where some sensor of some agent sees it), at the end of the run, one
//! frame after another. It depends only on the world, the agents and the
//! frame, never on the link or the model, so every point of a `v2x sweep`
//! recomputed the same truth. This cache stores, per frame, what the score
//! needs (the ego's pose and its boxes with their evaluation flags) in a
//! [`CacheDir`] (keyed by program, world, agents and frame; a damaged entry
//! reads as missing and is computed again); a run with the cache reports
//! exactly what it reports without.

use perception::sample::GtRecord;
use serde::{Deserialize, Serialize};
use sim::cache_dir::{CacheDir, Cached};

/// Largest entry read back: a frame's boxes take a few kilobytes.
const MAX_ENTRY_BYTES: usize = 64 << 20;

/// The ego's part of a frame's ground truth, as the score needs it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EgoTruth {
    /// The frame it belongs to (checked on load).
    pub frame: u64,
    /// Ego -> world: x, y, z, yaw.
    pub pose: [f64; 4],
    /// Every vehicle box in the ego's frame with its evaluation flag.
    pub gt: Vec<GtRecord>,
}

/// The stored truth of one (program, world, agents).
#[derive(Debug, Clone)]
pub struct TruthCache {
    entries: CacheDir,
}

impl TruthCache {
    /// The truth kept in `entries`, the cache directory of the run's world
    /// and agents (which may hold other kinds of entries beside).
    pub fn new(entries: CacheDir) -> TruthCache {
        TruthCache { entries }
    }

    /// The truth of `frame`: read back where an earlier run stored it (an
    /// entry that reads back as another frame's is not taken), else
    /// `compute`d and stored (JSON: floats round-trip exactly).
    pub fn truth(&self, frame: u64, compute: impl FnOnce() -> EgoTruth) -> Cached<EgoTruth> {
        let got = self.entries.json_or_compute(
            &frame.to_le_bytes(),
            MAX_ENTRY_BYTES,
            |t: &EgoTruth| t.frame == frame,
            || Ok::<_, std::convert::Infallible>(compute()),
        );
        match got {
            Ok(cached) => cached,
            Err(never) => match never {},
        }
    }

    /// Replaces the stored entry of `truth.frame` (tests that plant one).
    #[cfg(test)]
    pub(crate) fn overwrite(&self, truth: &EgoTruth) -> Result<(), sim::cache_dir::CacheDirError> {
        self.entries.write_json(&truth.frame.to_le_bytes(), truth)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use perception::boxes::Box3;
    use std::path::Path;

    fn truth(frame: u64) -> EgoTruth {
        EgoTruth {
            frame,
            pose: [1.5, -2.25, 0.1, 0.3],
            gt: vec![GtRecord {
                bbox: Box3 {
                    x: 10.123456789,
                    y: -3.0,
                    z: 0.9,
                    l: 4.5,
                    w: 1.9,
                    h: 1.6,
                    yaw: 0.1,
                },
                id: 7,
                evaluable: true,
                own_points: 42,
            }],
        }
    }

    #[test]
    fn an_entry_reads_back_exactly_for_its_frame_only() {
        let tmp = tempfile::tempdir().unwrap();
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios/dair_like.toml");
        let s = sim::scenario::load(&path, &[]).unwrap();
        let cache = TruthCache::new(CacheDir::open(tmp.path(), &s, 9).unwrap());
        let first = cache.truth(3, || truth(3));
        assert!(!first.read_back && first.store_failed.is_none());
        let again = cache.truth(3, || truth(99));
        assert!(again.read_back);
        assert_eq!(again.value, truth(3), "floats round-trip bit for bit");
        assert!(!cache.truth(4, || truth(4)).read_back);
        // Another frame's truth stored under this frame's key is not taken.
        cache.entries.write_json(&5u64.to_le_bytes(), &truth(6)).unwrap();
        let fifth = cache.truth(5, || truth(5));
        assert!(!fifth.read_back);
        assert_eq!(fifth.value, truth(5));
        assert!(cache.truth(5, || truth(99)).read_back, "written again");
    }
}
