//! The ego's ground truth per frame, kept on disk so that the runs of a
//! sweep compute it once per world instead of once per run.
//!
//! Scoring a frame needs its ground truth, which the fusion server computes
//! from the scenario by simulating every agent's sensors (a vehicle counts
//! where some sensor of some agent sees it), about as much work as the
//! agents' own sensor simulation. It depends only on the world, the agents
//! and the frame, never on the link or the model, so every point of a
//! `v2x sweep` over link settings or architectures recomputes the same
//! truth: at the end of every run, one frame after another. This cache
//! stores, per frame, what the score needs (the ego's pose and its boxes with
//! their evaluation flags) under a key of the program (a rebuilt binary
//! never reads an older binary's entries), the scenario's world and agents,
//! and the frame. An entry that cannot be read or does not match is
//! recomputed and written again; a run with the cache reports exactly what
//! it reports without.

use perception::sample::GtRecord;
use serde::{Deserialize, Serialize};
use sim::scenario::Scenario;
use std::path::{Path, PathBuf};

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

/// Why the cache directory cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum TruthCacheError {
    #[error("{path}: cannot create the ground-truth cache: {source}")]
    Create {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: cannot write a ground-truth entry: {source}")]
    Write {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
}

/// A directory of [`EgoTruth`] entries for one (program, world, agents).
#[derive(Debug, Clone)]
pub struct TruthCache {
    dir: PathBuf,
    /// Hash of the program and the scenario's world and agents.
    world_key: u128,
}

impl TruthCache {
    /// The cache in `dir` (created when missing) for `scenario`'s world and
    /// agents as simulated by the program `program` identifies (e.g. a hash
    /// of the running executable).
    pub fn open(dir: &Path, scenario: &Scenario, program: u128) -> Result<TruthCache, TruthCacheError> {
        // Created, and shown to be writable, before the run starts (a store
        // that fails later only costs a recomputation next time).
        let probe = dir.join(format!(".probe{}", std::process::id()));
        std::fs::create_dir_all(dir)
            .and_then(|()| std::fs::write(&probe, b""))
            .and_then(|()| std::fs::remove_file(&probe))
            .map_err(|source| TruthCacheError::Create {
                path: dir.to_path_buf(),
                source,
            })?;
        let mut bytes = program.to_le_bytes().to_vec();
        // Runs that differ only in what the simulator never reads (the
        // link, the model) share their entries.
        bytes.extend(scenario.simulation_inputs());
        Ok(TruthCache {
            dir: dir.to_path_buf(),
            world_key: xxhash_rust::xxh3::xxh3_128(&bytes),
        })
    }

    fn path(&self, frame: u64) -> PathBuf {
        let mut bytes = self.world_key.to_le_bytes().to_vec();
        bytes.extend(frame.to_le_bytes());
        self.dir
            .join(format!("{:032x}.json", xxhash_rust::xxh3::xxh3_128(&bytes)))
    }

    /// The stored truth of `frame`, or `None` when there is none that reads
    /// back as this frame's.
    pub fn load(&self, frame: u64) -> Option<EgoTruth> {
        let bytes = std::fs::read(self.path(frame)).ok()?;
        serde_json::from_slice::<EgoTruth>(&bytes)
            .ok()
            .filter(|t| t.frame == frame)
    }

    /// Stores `truth` (through a temporary file, so that a run beside this
    /// one never reads half an entry).
    pub fn store(&self, truth: &EgoTruth) -> Result<(), TruthCacheError> {
        let path = self.path(truth.frame);
        let tmp = path.with_extension(format!("tmp{}", std::process::id()));
        let bytes = serde_json::to_vec(truth).expect("the truth serialises");
        std::fs::write(&tmp, bytes)
            .and_then(|()| std::fs::rename(&tmp, &path))
            .map_err(|source| TruthCacheError::Write { path, source })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use perception::boxes::Box3;

    fn scenario(seed: u64, extra: &[&str]) -> Scenario {
        let mut sets = vec![format!("world.seed={seed}")];
        sets.extend(extra.iter().map(|s| s.to_string()));
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios/dair_like.toml");
        sim::scenario::load(&path, &sets).unwrap()
    }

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
    fn an_entry_reads_back_exactly_for_its_world_program_and_frame_only() {
        let tmp = tempfile::tempdir().unwrap();
        let cache = TruthCache::open(tmp.path(), &scenario(1, &[]), 9).unwrap();
        assert_eq!(cache.load(3), None);
        cache.store(&truth(3)).unwrap();
        assert_eq!(cache.load(3), Some(truth(3)), "floats round-trip bit for bit");
        assert_eq!(cache.load(4), None);
        assert_eq!(
            TruthCache::open(tmp.path(), &scenario(2, &[]), 9).unwrap().load(3),
            None,
            "another world"
        );
        assert_eq!(
            TruthCache::open(tmp.path(), &scenario(1, &[]), 10).unwrap().load(3),
            None,
            "another program"
        );
        // The link and the model are not part of the key.
        let other_link = scenario(
            1,
            &[
                "channel.default.latency_ms=250",
                "model.detector=late",
                "model.fallback=none",
            ],
        );
        assert_eq!(
            TruthCache::open(tmp.path(), &other_link, 9).unwrap().load(3),
            Some(truth(3))
        );
    }

    #[test]
    fn a_damaged_or_foreign_entry_is_a_miss() {
        let tmp = tempfile::tempdir().unwrap();
        let cache = TruthCache::open(tmp.path(), &scenario(1, &[]), 9).unwrap();
        cache.store(&truth(5)).unwrap();
        let path = cache.path(5);
        std::fs::write(&path, b"{\"frame\": 5, \"pose\": [").unwrap();
        assert_eq!(cache.load(5), None, "truncated");
        std::fs::write(&path, serde_json::to_vec(&truth(6)).unwrap()).unwrap();
        assert_eq!(cache.load(5), None, "another frame's entry under this frame's name");
        cache.store(&truth(5)).unwrap();
        assert_eq!(cache.load(5), Some(truth(5)), "written again");
    }
}
