//! A directory of entries derived from what the simulator produces for one
//! world (the fusion server's ground truth, the agents' captures), shared
//! by the runs of a sweep so that each world is simulated once.
//!
//! Entries live in a subdirectory per program (a hash of the executable that
//! wrote them: a rebuilt binary, whose simulation may differ, starts a new
//! one; older ones can be deleted) and are named by a hash of the scenario's
//! [`Scenario::simulation_inputs`] and the caller's key parts. Each file is
//! a header (the entry's full key, the payload's length and its xxh3-128)
//! and the payload, so a damaged, truncated or misplaced entry reads as
//! missing and the caller simulates it again. Writes go through a
//! temporary file in the same directory and a rename, so a run beside this
//! one never reads half an entry.

use crate::scenario::Scenario;
use serde::Serialize;
use serde::de::DeserializeOwned;
use std::io::Write;
use std::path::{Path, PathBuf};
use xxhash_rust::xxh3::xxh3_128;

/// Header bytes: key (16), payload length (8), payload hash (16).
const HEADER: usize = 40;

/// Why the cache directory cannot be used or an entry not written.
#[derive(Debug, thiserror::Error)]
pub enum CacheDirError {
    #[error("{path}: cannot create the cache directory: {source}")]
    Create {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: cannot write a cache entry: {source}")]
    Write {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: cannot encode a cache entry as JSON: {source}")]
    Encode {
        path: PathBuf,
        #[source]
        source: serde_json::Error,
    },
}

/// What a cache gave for one entry: the value (read back, or computed and
/// then stored), whether it was read back, and, when storing it failed, why
/// (the value is still good; a later run computes it again).
#[derive(Debug)]
pub struct Cached<T> {
    pub value: T,
    pub read_back: bool,
    pub store_failed: Option<CacheDirError>,
}

impl<T> Cached<T> {
    /// A value read back from the cache.
    pub fn read_back(value: T) -> Cached<T> {
        Cached {
            value,
            read_back: true,
            store_failed: None,
        }
    }

    /// A value computed, with the outcome of storing it.
    pub fn computed(value: T, stored: Result<(), CacheDirError>) -> Cached<T> {
        Cached {
            value,
            read_back: false,
            store_failed: stored.err(),
        }
    }

    /// The value, and how the cache served it.
    pub fn split(self) -> (T, Cached<()>) {
        let how = Cached {
            value: (),
            read_back: self.read_back,
            store_failed: self.store_failed,
        };
        (self.value, how)
    }
}

/// The entries of one (program, world, agents) in a cache directory.
#[derive(Debug, Clone)]
pub struct CacheDir {
    /// `root/<program hash>`.
    dir: PathBuf,
    /// Hash of the program and the scenario's simulation inputs.
    world_key: u128,
}

impl CacheDir {
    /// The entries under `root` for `scenario`'s world and agents as the
    /// program `program` identifies simulates them; the directory is created
    /// and shown to be writable before any run starts.
    pub fn open(root: &Path, scenario: &Scenario, program: u128) -> Result<CacheDir, CacheDirError> {
        let dir = root.join(format!("{program:032x}"));
        std::fs::create_dir_all(&dir)
            .and_then(|()| tempfile::NamedTempFile::new_in(&dir).map(drop))
            .map_err(|source| CacheDirError::Create {
                path: dir.clone(),
                source,
            })?;
        let mut bytes = program.to_le_bytes().to_vec();
        bytes.extend(scenario.simulation_inputs());
        Ok(CacheDir {
            dir,
            world_key: xxh3_128(&bytes),
        })
    }

    /// The full key of the entry named by `parts` (e.g. agent, frame, sensors).
    fn key(&self, parts: &[u8]) -> u128 {
        let mut bytes = self.world_key.to_le_bytes().to_vec();
        bytes.extend(parts);
        xxh3_128(&bytes)
    }

    /// Where the entry named by `parts` lives.
    pub fn path(&self, parts: &[u8]) -> PathBuf {
        self.dir.join(format!("{:032x}", self.key(parts)))
    }

    /// The payload stored under `parts`, or `None` when there is none whose
    /// header matches this key, its length and its hash (or it is longer
    /// than `limit`).
    pub fn read(&self, parts: &[u8], limit: usize) -> Option<Vec<u8>> {
        let path = self.path(parts);
        let len = usize::try_from(std::fs::metadata(&path).ok()?.len()).ok()?;
        if len < HEADER || len - HEADER > limit {
            return None;
        }
        let bytes = std::fs::read(&path).ok()?;
        let (header, payload) = bytes.split_at_checked(HEADER)?;
        let key = u128::from_le_bytes(header[..16].try_into().ok()?);
        let size = u64::from_le_bytes(header[16..24].try_into().ok()?);
        let hash = u128::from_le_bytes(header[24..40].try_into().ok()?);
        (key == self.key(parts) && size == payload.len() as u64 && hash == xxh3_128(payload)).then(|| payload.to_vec())
    }

    /// Stores `payload` under `parts`.
    pub fn write(&self, parts: &[u8], payload: &[u8]) -> Result<(), CacheDirError> {
        let path = self.path(parts);
        let error = |source| CacheDirError::Write {
            path: path.clone(),
            source,
        };
        let mut tmp = tempfile::NamedTempFile::new_in(&self.dir).map_err(error)?;
        let mut header = Vec::with_capacity(HEADER);
        header.extend(self.key(parts).to_le_bytes());
        header.extend((payload.len() as u64).to_le_bytes());
        header.extend(xxh3_128(payload).to_le_bytes());
        tmp.write_all(&header)
            .and_then(|()| tmp.write_all(payload))
            .map_err(error)?;
        // A failed rename drops (deletes) the temporary file.
        tmp.persist(&path).map_err(|e| error(e.error))?;
        Ok(())
    }

    /// The entry under `parts` decoded from JSON, or `None` when none reads
    /// back ([`CacheDir::read`]) or it does not decode as a `T`.
    pub fn read_json<T: DeserializeOwned>(&self, parts: &[u8], limit: usize) -> Option<T> {
        serde_json::from_slice(&self.read(parts, limit)?).ok()
    }

    /// Stores `value` as JSON under `parts` (floats round-trip exactly).
    pub fn write_json<T: Serialize + ?Sized>(&self, parts: &[u8], value: &T) -> Result<(), CacheDirError> {
        let bytes = serde_json::to_vec(value).map_err(|source| CacheDirError::Encode {
            path: self.path(parts),
            source,
        })?;
        self.write(parts, &bytes)
    }

    /// The JSON entry under `parts` that `accept` takes: read back where one
    /// is stored, else `compute`d and stored (a failing `compute` is not).
    pub fn json_or_compute<T: Serialize + DeserializeOwned, E>(
        &self,
        parts: &[u8],
        limit: usize,
        accept: impl FnOnce(&T) -> bool,
        compute: impl FnOnce() -> Result<T, E>,
    ) -> Result<Cached<T>, E> {
        if let Some(value) = self.read_json(parts, limit).filter(accept) {
            return Ok(Cached::read_back(value));
        }
        let value = compute()?;
        let stored = self.write_json(parts, &value);
        Ok(Cached::computed(value, stored))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scenario(seed: u64, extra: &[&str]) -> Scenario {
        let mut sets = vec![format!("world.seed={seed}")];
        sets.extend(extra.iter().map(|s| s.to_string()));
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios/dair_like.toml");
        crate::scenario::load(&path, &sets).unwrap()
    }

    #[test]
    fn an_entry_reads_back_only_for_its_program_world_and_key() {
        let tmp = tempfile::tempdir().unwrap();
        let cache = CacheDir::open(tmp.path(), &scenario(1, &[]), 9).unwrap();
        assert_eq!(cache.read(b"f3", 100), None);
        cache.write(b"f3", b"payload").unwrap();
        assert_eq!(cache.read(b"f3", 100).as_deref(), Some(&b"payload"[..]));
        assert_eq!(cache.read(b"f3", 6), None, "over the limit");
        assert_eq!(cache.read(b"f4", 100), None);
        let other_world = CacheDir::open(tmp.path(), &scenario(2, &[]), 9).unwrap();
        assert_eq!(other_world.read(b"f3", 100), None);
        let other_program = CacheDir::open(tmp.path(), &scenario(1, &[]), 10).unwrap();
        assert_eq!(other_program.read(b"f3", 100), None);
        assert_eq!(
            std::fs::read_dir(tmp.path()).unwrap().count(),
            2,
            "a subdirectory per program"
        );
        // What the simulator never reads (the link, the model) is not part of the key.
        let other_link = scenario(
            1,
            &[
                "channel.default.latency_ms=250",
                "model.detector=late",
                "model.fallback=none",
            ],
        );
        let same = CacheDir::open(tmp.path(), &other_link, 9).unwrap();
        assert_eq!(same.read(b"f3", 100).as_deref(), Some(&b"payload"[..]));
        // Nothing but the entry is left in the directory (no temporary files).
        assert_eq!(std::fs::read_dir(&cache.dir).unwrap().count(), 1);
    }

    #[test]
    fn a_damaged_or_misplaced_entry_reads_as_missing() {
        let tmp = tempfile::tempdir().unwrap();
        let cache = CacheDir::open(tmp.path(), &scenario(1, &[]), 9).unwrap();
        cache.write(b"a", b"payload of a").unwrap();
        cache.write(b"b", b"payload of b").unwrap();
        let (a, b) = (cache.path(b"a"), cache.path(b"b"));
        let good = std::fs::read(&a).unwrap();
        let mut flipped = good.clone();
        *flipped.last_mut().unwrap() ^= 1;
        for damaged in [
            good[..good.len() - 1].to_vec(),
            flipped,
            good[..10].to_vec(),
            Vec::new(),
        ] {
            std::fs::write(&a, &damaged).unwrap();
            assert_eq!(cache.read(b"a", 100), None);
        }
        std::fs::copy(&b, &a).unwrap();
        assert_eq!(cache.read(b"a", 100), None, "b's entry under a's name");
        cache.write(b"a", b"payload of a").unwrap();
        assert_eq!(cache.read(b"a", 100).as_deref(), Some(&b"payload of a"[..]));
    }

    #[test]
    fn a_json_entry_reads_back_exactly_and_only_as_its_type() {
        let tmp = tempfile::tempdir().unwrap();
        let cache = CacheDir::open(tmp.path(), &scenario(1, &[]), 9).unwrap();
        let value = (7u64, vec![0.1f64, -1e-300, 123456.789]);
        cache.write_json(b"j", &value).unwrap();
        assert_eq!(cache.read_json::<(u64, Vec<f64>)>(b"j", 1000), Some(value));
        assert_eq!(cache.read_json::<String>(b"j", 1000), None, "another type");
        assert_eq!(cache.read_json::<(u64, Vec<f64>)>(b"j", 4), None, "over the limit");
        assert_eq!(cache.read_json::<(u64, Vec<f64>)>(b"k", 1000), None);
    }
}
