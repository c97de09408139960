//! What an agent's sensors produced, kept on disk so that the runs of a
//! sweep simulate each (world, agent, frame) once instead of once per run.
//!
//! An agent's sensor simulation (ray-cast LiDAR, rendered cameras) is about
//! a third of a run's compute, and it depends only on the world, the agents
//! and the frame: every point of a `v2x sweep` over link settings or
//! architectures senses the same frames. An entry is one capture (points,
//! images, calibration, pose), bincode then lz4, under a key of the program
//! (a rebuilt binary never reads an older binary's entries), the scenario's
//! simulation inputs (`Scenario::simulation_inputs`), the agent, the frame
//! and the sensors simulated. An entry that cannot be read back as that
//! capture is simulated and written again, so a run with the cache publishes
//! exactly what it publishes without.

use sim::capture::{AgentCapture, SensorSelection, Simulator};
use sim::scenario::Scenario;
use std::path::{Path, PathBuf};

/// Largest entry read back (decompressed): far above any capture of the
/// shipped scenarios (an agent with four cameras of 320 x 240 and a LiDAR is
/// about 4 MB), so that a damaged size prefix cannot ask for a huge
/// allocation.
const MAX_ENTRY_BYTES: usize = 1 << 28;

/// Why the cache cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum CaptureCacheError {
    #[error("{path}: cannot create the capture cache: {source}")]
    Create {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: cannot write a capture: {source}")]
    Write {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
}

/// A directory of captures for one (program, world, agents).
#[derive(Debug, Clone)]
pub struct CaptureCache {
    dir: PathBuf,
    /// Hash of the program and the scenario's simulation inputs.
    world_key: u128,
}

impl CaptureCache {
    /// The cache in `dir` (created when missing, and shown to be writable)
    /// for `scenario`'s world and agents as simulated by the program
    /// `program` identifies (e.g. a hash of the running executable).
    pub fn open(dir: &Path, scenario: &Scenario, program: u128) -> Result<CaptureCache, CaptureCacheError> {
        let probe = dir.join(format!(".probe{}", std::process::id()));
        std::fs::create_dir_all(dir)
            .and_then(|()| std::fs::write(&probe, b""))
            .and_then(|()| std::fs::remove_file(&probe))
            .map_err(|source| CaptureCacheError::Create {
                path: dir.to_path_buf(),
                source,
            })?;
        let mut bytes = program.to_le_bytes().to_vec();
        bytes.extend(scenario.simulation_inputs());
        Ok(CaptureCache {
            dir: dir.to_path_buf(),
            world_key: xxhash_rust::xxh3::xxh3_128(&bytes),
        })
    }

    fn path(&self, agent: usize, frame: u64, sensors: SensorSelection) -> PathBuf {
        let mut bytes = self.world_key.to_le_bytes().to_vec();
        bytes.extend((agent as u64).to_le_bytes());
        bytes.extend(frame.to_le_bytes());
        bytes.extend([u8::from(sensors.lidar), u8::from(sensors.cameras)]);
        self.dir
            .join(format!("{:032x}.bin", xxhash_rust::xxh3::xxh3_128(&bytes)))
    }

    /// Agent `agent`'s capture of `frame` with `sensors`: read back when an
    /// earlier run stored it, else simulated by `sim` and stored.
    pub fn capture(
        &self,
        sim: &Simulator,
        agent: usize,
        frame: u64,
        sensors: SensorSelection,
    ) -> Result<AgentCapture, CaptureCacheError> {
        let path = self.path(agent, frame, sensors);
        if let Some(c) = load(&path).filter(|c| c.agent == agent && c.frame == frame) {
            return Ok(c);
        }
        let capture = sim.capture_agent_with(agent, frame, sensors);
        store(&path, &capture)?;
        Ok(capture)
    }
}

fn load(path: &Path) -> Option<AgentCapture> {
    let bytes = std::fs::read(path).ok()?;
    let size = u32::from_le_bytes(bytes.get(..4)?.try_into().ok()?) as usize;
    if size > MAX_ENTRY_BYTES {
        return None;
    }
    let raw = lz4_flex::decompress_size_prepended(&bytes).ok()?;
    let config = bincode::config::standard().with_limit::<MAX_ENTRY_BYTES>();
    match bincode::serde::decode_from_slice::<AgentCapture, _>(&raw, config) {
        Ok((capture, read)) if read == raw.len() => Some(capture),
        _ => None,
    }
}

/// Writes through a temporary file, so that a run beside this one never
/// reads half an entry.
fn store(path: &Path, capture: &AgentCapture) -> Result<(), CaptureCacheError> {
    let raw = bincode::serde::encode_to_vec(capture, bincode::config::standard()).expect("a capture serialises");
    let tmp = path.with_extension(format!("tmp{}", std::process::id()));
    std::fs::write(&tmp, lz4_flex::compress_prepend_size(&raw))
        .and_then(|()| std::fs::rename(&tmp, path))
        .map_err(|source| CaptureCacheError::Write {
            path: path.to_path_buf(),
            source,
        })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scenario(seed: u64, extra: &[&str]) -> Scenario {
        let mut sets = vec![format!("world.seed={seed}")];
        sets.extend(extra.iter().map(|s| s.to_string()));
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios/dair_like.toml");
        sim::scenario::load(&path, &sets).unwrap()
    }

    #[test]
    fn a_stored_capture_reads_back_bit_for_bit_and_only_for_its_key() {
        let tmp = tempfile::tempdir().unwrap();
        let s = scenario(3, &[]);
        let sim = Simulator::new(&s);
        let cache = CaptureCache::open(tmp.path(), &s, 1).unwrap();
        let fresh = sim.capture_agent_with(1, 4, SensorSelection::ALL);
        assert!(fresh.lidar.as_ref().is_some_and(|l| !l.cloud.is_empty()));
        assert!(fresh.cameras.iter().any(|c| c.image.is_some()));
        assert_eq!(
            cache.capture(&sim, 1, 4, SensorSelection::ALL).unwrap(),
            fresh,
            "simulated"
        );
        let entries = || std::fs::read_dir(tmp.path()).unwrap().count();
        assert_eq!(entries(), 1);
        assert_eq!(
            load(&cache.path(1, 4, SensorSelection::ALL)).unwrap(),
            fresh,
            "read back exactly"
        );
        // Another link and model share the entry; another selection, agent,
        // frame, world or program does not.
        let same_world = scenario(
            3,
            &[
                "channel.default.rate_mbps=6",
                "model.detector=late",
                "model.fallback=none",
            ],
        );
        let shared = CaptureCache::open(tmp.path(), &same_world, 1).unwrap();
        assert_eq!(
            shared.path(1, 4, SensorSelection::ALL),
            cache.path(1, 4, SensorSelection::ALL)
        );
        let others = [
            cache.path(1, 4, SensorSelection::LIDAR_ONLY),
            cache.path(0, 4, SensorSelection::ALL),
            cache.path(1, 5, SensorSelection::ALL),
            CaptureCache::open(tmp.path(), &scenario(4, &[]), 1)
                .unwrap()
                .path(1, 4, SensorSelection::ALL),
            CaptureCache::open(tmp.path(), &s, 2)
                .unwrap()
                .path(1, 4, SensorSelection::ALL),
        ];
        for p in &others {
            assert_ne!(p, &cache.path(1, 4, SensorSelection::ALL));
        }
        let lidar_only = cache.capture(&sim, 1, 4, SensorSelection::LIDAR_ONLY).unwrap();
        assert_eq!(lidar_only, sim.capture_agent_with(1, 4, SensorSelection::LIDAR_ONLY));
        assert_eq!(entries(), 2);
    }

    #[test]
    fn a_damaged_entry_is_simulated_again() {
        let tmp = tempfile::tempdir().unwrap();
        let s = scenario(3, &[]);
        let sim = Simulator::new(&s);
        let cache = CaptureCache::open(tmp.path(), &s, 1).unwrap();
        let fresh = cache.capture(&sim, 0, 2, SensorSelection::LIDAR_ONLY).unwrap();
        let path = cache.path(0, 2, SensorSelection::LIDAR_ONLY);
        let good = std::fs::read(&path).unwrap();
        for damaged in [
            good[..good.len() / 2].to_vec(),
            // A size prefix asking for 4 GiB.
            [&[0xff, 0xff, 0xff, 0xff][..], &good[4..]].concat(),
            b"junk".to_vec(),
        ] {
            std::fs::write(&path, &damaged).unwrap();
            assert_eq!(load(&path), None);
            assert_eq!(cache.capture(&sim, 0, 2, SensorSelection::LIDAR_ONLY).unwrap(), fresh);
            assert_eq!(std::fs::read(&path).unwrap(), good, "written again");
        }
        // Another frame's capture under this frame's name is not taken.
        let other = sim.capture_agent_with(0, 3, SensorSelection::LIDAR_ONLY);
        store(&path, &other).unwrap();
        assert_eq!(cache.capture(&sim, 0, 2, SensorSelection::LIDAR_ONLY).unwrap(), fresh);
    }
}
