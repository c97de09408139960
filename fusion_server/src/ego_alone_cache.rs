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
use sim::cache_dir::{CacheDir, Cached};
use xxhash_rust::xxh3::{Xxh3, xxh3_128};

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

    /// The entry's key: the weights, the number of points and the hash of
    /// their little-endian bytes (streamed, no copy of the cloud).
    fn key_parts(&self, points: &[[f32; 4]]) -> Vec<u8> {
        let mut hasher = Xxh3::new();
        for p in points {
            for v in p {
                hasher.update(&v.to_le_bytes());
            }
        }
        let mut parts = b"ego_alone".to_vec();
        parts.extend(self.weights.to_le_bytes());
        parts.extend((points.len() as u64).to_le_bytes());
        parts.extend(hasher.digest128().to_le_bytes());
        parts
    }

    /// The detections on `points`: read back where an earlier run stored
    /// them, else `detect`ed and stored (a failed store still gives them and
    /// says why; the next run detects again).
    pub fn detections<E>(
        &self,
        points: &[[f32; 4]],
        detect: impl FnOnce() -> Result<Vec<Detection>, E>,
    ) -> Result<Cached<Vec<Detection>>, E> {
        self.entries
            .json_or_compute(&self.key_parts(points), MAX_ENTRY_BYTES, |_| true, detect)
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
        // Detected once, then read back exactly without detecting.
        let calls = std::cell::Cell::new(0);
        let detect = || -> Result<Vec<Detection>, ()> {
            calls.set(calls.get() + 1);
            Ok(found.clone())
        };
        let first = cache.detections(&points, detect).unwrap();
        assert_eq!((&first.value, first.read_back, calls.get()), (&found, false, 1));
        assert!(first.store_failed.is_none());
        let again = cache.detections(&points, detect).unwrap();
        assert_eq!((&again.value, again.read_back, calls.get()), (&found, true, 1));
        // Points one ulp apart, fewer points, other weights: detected anew.
        let mut moved = points.clone();
        moved[1][0] = f32::from_bits(moved[1][0].to_bits() + 1);
        assert!(
            !cache.detections(&moved, detect).unwrap().read_back,
            "points one ulp apart"
        );
        assert!(!cache.detections(&points[..1], detect).unwrap().read_back);
        let other_weights = EgoAloneCache::new(entries, b"weights B");
        assert!(!other_weights.detections(&points, detect).unwrap().read_back);
        assert_eq!(calls.get(), 4);
        // The key hashes the points' bytes as one stream: the same as hashing them copied.
        let bytes: Vec<u8> = points.iter().flatten().flat_map(|v| v.to_le_bytes()).collect();
        assert!(cache.key_parts(&points).ends_with(&xxh3_128(&bytes).to_le_bytes()));
        // A detector that fails is not stored.
        let unseen = [[9.0f32, 9.0, 9.0, 9.0]];
        let failed = cache.detections(&unseen, || Err::<Vec<Detection>, _>("no"));
        assert_eq!(failed.unwrap_err(), "no");
        assert!(!cache.detections(&unseen, detect).unwrap().read_back);
        assert_eq!(calls.get(), 5);
    }
}
