//! The single-agent fallback's detections on the ego's own points, kept on
//! disk beside the ground truth (`v2x run --truth-cache`), so that the runs
//! of a sweep compute the ego-alone reference once per world and frame.
//!
//! With a fallback, the fusion server runs it on the ego's points on every
//! frame (the ego-alone AP every report gives beside the detector's, and the
//! stand-in where no partner arrived): on a learned model's run about a
//! third of the server's work per frame, and the same in every point of a
//! sweep whose ego receives the same points. An entry is keyed by the
//! fallback's weight file (its bytes' hash) and the points exactly as
//! received (their bytes' hash, so a lossy codec on the ego's link is a
//! different entry), in a [`CacheDir`] of the program and world; the
//! detector is deterministic, so a run with the cache detects exactly what
//! it detects without.

use perception::boxes::Detection;
use sim::cache_dir::{CacheDir, CacheDirError};
use xxhash_rust::xxh3::xxh3_128;

/// Largest entry read back: a frame's detections take a few kilobytes.
const MAX_ENTRY_BYTES: usize = 64 << 20;

/// The stored ego-alone detections of one (program, world, fallback weights).
#[derive(Debug, Clone)]
pub struct EgoAloneCache {
    entries: CacheDir,
    /// Hash of the fallback's weight file.
    weights: u128,
}

impl EgoAloneCache {
    /// The detections of the fallback whose weight file holds `weights` (its
    /// bytes), kept in `entries`, the cache directory of the run's world (the
    /// ground truth's too: the keys are apart).
    pub fn new(entries: CacheDir, weights: &[u8]) -> EgoAloneCache {
        EgoAloneCache {
            entries,
            weights: xxh3_128(weights),
        }
    }

    fn key_parts(&self, points: &[[f32; 4]]) -> Vec<u8> {
        let bytes: Vec<u8> = points.iter().flatten().flat_map(|v| v.to_le_bytes()).collect();
        let mut parts = b"ego_alone".to_vec();
        parts.extend(self.weights.to_le_bytes());
        parts.extend((points.len() as u64).to_le_bytes());
        parts.extend(xxh3_128(&bytes).to_le_bytes());
        parts
    }

    /// The stored detections on `points`, if any read back.
    pub fn load(&self, points: &[[f32; 4]]) -> Option<Vec<Detection>> {
        self.entries.read_json(&self.key_parts(points), MAX_ENTRY_BYTES)
    }

    /// Stores the detections on `points` (JSON: floats round-trip exactly).
    pub fn store(&self, points: &[[f32; 4]], detections: &[Detection]) -> Result<(), CacheDirError> {
        self.entries.write_json(&self.key_parts(points), detections)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use perception::boxes::Box3;
    use std::path::Path;

    #[test]
    fn detections_read_back_for_the_same_points_and_weights_only() {
        let tmp = tempfile::tempdir().unwrap();
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios/dair_like.toml");
        let s = sim::scenario::load(&path, &[]).unwrap();
        let entries = CacheDir::open(tmp.path(), &s, 1).unwrap();
        let cache = EgoAloneCache::new(entries.clone(), b"weights A");
        let points = vec![[1.0f32, 2.0, 0.5, 0.25], [3.0, -1.0, 0.1, 0.9]];
        let found = vec![Detection {
            bbox: Box3 {
                x: 10.1,
                y: -2.3,
                z: 0.8,
                l: 4.4,
                w: 1.8,
                h: 1.5,
                yaw: 0.7,
            },
            score: 0.123456789,
        }];
        assert_eq!(cache.load(&points), None);
        cache.store(&points, &found).unwrap();
        assert_eq!(cache.load(&points), Some(found.clone()));
        let mut moved = points.clone();
        moved[1][0] = f32::from_bits(moved[1][0].to_bits() + 1);
        assert_eq!(cache.load(&moved), None, "points one ulp apart");
        assert_eq!(cache.load(&points[..1]), None);
        let other_weights = EgoAloneCache::new(entries, b"weights B");
        assert_eq!(other_weights.load(&points), None);
    }
}
