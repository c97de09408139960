//! What an agent's sensors produced, kept on disk so that the runs of a
//! sweep simulate each (world, agent, frame) once instead of once per run.
//!
//! An agent's sensor simulation (ray-cast LiDAR, rendered cameras) depends
//! only on the world, the agents and the frame: every point of a `v2x
//! sweep` over link settings or architectures senses the same frames. An
//! entry is one capture (points, images, calibration, pose), bincode then
//! lz4, in a [`CacheDir`] keyed by program, world, agents, agent, frame and
//! the sensors simulated; a damaged entry reads as missing and is simulated
//! again, so a run with the cache publishes exactly what it publishes
//! without. Virtual time only (`v2x run` refuses it in realtime, where a
//! capture read back instead of simulated changes which frames are skipped).

use sim::cache_dir::{CacheDir, CacheDirError, Cached};
use sim::capture::{AgentCapture, SensorSelection, Simulator};
use sim::scenario::Scenario;
use std::path::Path;

/// Largest capture read back (decompressed): far above any capture of the
/// shipped scenarios (an agent with four cameras of 320 x 240 and a LiDAR is
/// about 4 MB before compression), so that an entry cannot ask for a huge
/// allocation.
const MAX_ENTRY_BYTES: usize = 1 << 28;

/// The stored captures of one (program, world, agents).
#[derive(Debug, Clone)]
pub struct CaptureCache {
    entries: CacheDir,
}

impl CaptureCache {
    /// The cache under `dir` for `scenario`'s world and agents as simulated
    /// by the program `program` identifies (e.g. a hash of the running
    /// executable).
    pub fn open(dir: &Path, scenario: &Scenario, program: u128) -> Result<CaptureCache, CacheDirError> {
        Ok(CaptureCache {
            entries: CacheDir::open(dir, scenario, program)?,
        })
    }

    /// Agent `agent`'s capture of `frame` with `sensors`: read back when an
    /// earlier run stored it, else simulated by `sim` and stored.
    pub fn capture(&self, sim: &Simulator, agent: usize, frame: u64, sensors: SensorSelection) -> Cached<AgentCapture> {
        let parts = key_parts(agent, frame, sensors);
        if let Some(capture) = self.load(&parts).filter(|c| c.agent == agent && c.frame == frame) {
            return Cached::read_back(capture);
        }
        let capture = sim.capture_agent_with(agent, frame, sensors);
        let raw = bincode::serde::encode_to_vec(&capture, bincode::config::standard()).expect("a capture serialises");
        let stored = self.entries.write(&parts, &lz4_flex::compress_prepend_size(&raw));
        Cached::computed(capture, stored)
    }

    fn load(&self, parts: &[u8]) -> Option<AgentCapture> {
        let bytes = self.entries.read(parts, MAX_ENTRY_BYTES)?;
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
}

/// The key parts of an agent's capture: agent, frame and the sensors run.
fn key_parts(agent: usize, frame: u64, sensors: SensorSelection) -> Vec<u8> {
    let mut parts = (agent as u64).to_le_bytes().to_vec();
    parts.extend(frame.to_le_bytes());
    parts.extend([u8::from(sensors.lidar), u8::from(sensors.cameras)]);
    parts
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A dair_like world, its simulator and an empty cache in a fresh directory.
    fn fixture() -> (tempfile::TempDir, Simulator, CaptureCache) {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios/dair_like.toml");
        let s = sim::scenario::load(&path, &["world.seed=3".to_string()]).unwrap();
        let tmp = tempfile::tempdir().unwrap();
        let cache = CaptureCache::open(tmp.path(), &s, 1).unwrap();
        (tmp, Simulator::new(&s), cache)
    }

    #[test]
    fn a_stored_capture_reads_back_bit_for_bit_for_its_agent_frame_and_sensors() {
        let (_tmp, sim, cache) = fixture();
        let fresh = sim.capture_agent_with(1, 4, SensorSelection::ALL);
        assert!(fresh.lidar.as_ref().is_some_and(|l| !l.cloud.is_empty()));
        assert!(fresh.cameras.iter().any(|c| c.image.is_some()));
        let first = cache.capture(&sim, 1, 4, SensorSelection::ALL);
        assert!(first.store_failed.is_none() && !first.read_back);
        assert_eq!(first.value, fresh);
        let second = cache.capture(&sim, 1, 4, SensorSelection::ALL);
        assert!(second.read_back);
        assert_eq!(second.value, fresh);
        let all = key_parts(1, 4, SensorSelection::ALL);
        assert_eq!(cache.load(&all), Some(fresh), "read back exactly");
        for other in [
            key_parts(1, 4, SensorSelection::LIDAR_ONLY),
            key_parts(0, 4, SensorSelection::ALL),
            key_parts(1, 5, SensorSelection::ALL),
        ] {
            assert_eq!(cache.load(&other), None);
        }
        let lidar_only = cache.capture(&sim, 1, 4, SensorSelection::LIDAR_ONLY).value;
        assert_eq!(lidar_only, sim.capture_agent_with(1, 4, SensorSelection::LIDAR_ONLY));
        assert!(cache.load(&key_parts(1, 4, SensorSelection::LIDAR_ONLY)).is_some());
    }

    #[test]
    fn a_bad_payload_or_another_frames_capture_is_simulated_again() {
        let (_tmp, sim, cache) = fixture();
        let parts = key_parts(0, 2, SensorSelection::LIDAR_ONLY);
        let fresh = sim.capture_agent_with(0, 2, SensorSelection::LIDAR_ONLY);
        // Entries whose checksum holds but whose payload is not this capture:
        // garbage after a valid size prefix, a size prefix asking for 4 GiB,
        // and another frame's capture.
        let other = bincode::serde::encode_to_vec(
            sim.capture_agent_with(0, 3, SensorSelection::LIDAR_ONLY),
            bincode::config::standard(),
        )
        .unwrap();
        for payload in [
            [&100u32.to_le_bytes()[..], b"not lz4 at all"].concat(),
            [&[0xff; 4][..], b"junk"].concat(),
            lz4_flex::compress_prepend_size(&other),
        ] {
            cache.entries.write(&parts, &payload).unwrap();
            assert_eq!(cache.load(&parts).filter(|c| c.frame == 2), None);
            let again = cache.capture(&sim, 0, 2, SensorSelection::LIDAR_ONLY);
            assert!(again.store_failed.is_none() && !again.read_back);
            assert_eq!(again.value, fresh);
            assert_eq!(cache.load(&parts).as_ref(), Some(&fresh), "written again");
        }
    }

    #[test]
    fn a_store_that_fails_still_gives_the_capture_and_says_why() {
        let (tmp, sim, cache) = fixture();
        // The program's subdirectory removed under the running cache.
        std::fs::remove_dir_all(tmp.path().join(format!("{:032x}", 1u128))).unwrap();
        let c = cache.capture(&sim, 0, 1, SensorSelection::LIDAR_ONLY);
        assert_eq!(c.value, sim.capture_agent_with(0, 1, SensorSelection::LIDAR_ONLY));
        let e = c.store_failed.expect("the store failed").to_string();
        assert!(e.contains("cannot write a cache entry"), "{e}");
    }
}
