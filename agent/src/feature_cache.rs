//! What a model's agent stage computed from a capture (a learned arch's
//! level-0 BEV map and the camera features the receiver needs; late
//! fusion's boxes), kept on disk so that the runs of a sweep encode each
//! (world, agent, frame, weights) once instead of once per run.
//!
//! `CoopDetector::agent_features` is most of an agent's work per frame
//! (pillars, the backbone's first level, the camera encoder and RG-Attn),
//! as the detector is for late fusion, and both depend only on the capture
//! and the weights: every point of a `v2x sweep` over selection fractions,
//! codecs, rates or latencies encodes the same frames with the same model.
//! What follows (cell selection, the budget, the codec chain) depends on
//! the run and is done every time.
//! An entry is keyed by the weight file's bytes, the arch, whether the agent
//! is the ego and whether cameras are used, and the capture itself (a hash
//! of its serialised bytes, so a capture that differs in any bit is another
//! entry), in a [`CacheDir`] of the program and world; the model is
//! deterministic, so a run with the cache publishes exactly what it
//! publishes without. Tensors are stored as f32 values with their shape,
//! bincode then lz4, boxes as JSON (floats round-trip exactly); an entry
//! that does not decode to well-shaped tensors or to boxes reads as missing
//! and is encoded again. Virtual time only, like the
//! capture cache (features read back shorten an agent's frame).

use candle_core::{Device, Tensor};
use perception::architectures::AgentFeatures;
use perception::boxes::Detection;
use serde::{Deserialize, Serialize};
use sim::cache_dir::{CacheDir, CacheDirError, Cached};
use sim::capture::AgentCapture;
use sim::scenario::Scenario;
use std::path::Path;
use xxhash_rust::xxh3::{Xxh3, xxh3_128};

/// Largest entry read back (decompressed): a dair_like level-0 map is about
/// 1 MB and four cameras' features a few MB more, so 256 MiB is far above
/// any shipped model and keeps an entry from asking for a huge allocation.
const MAX_ENTRY_BYTES: usize = 1 << 28;

/// Largest number of tensors one entry holds: the level-0 map and one per
/// camera.
const MAX_TENSORS: usize = 64;

/// The stored agent features of one (program, world, model).
#[derive(Debug, Clone)]
pub struct FeatureCache {
    entries: CacheDir,
    /// Hash of the weight file and the arch's name.
    model: u128,
}

/// One stored tensor: its shape and values.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct StoredTensor {
    shape: Vec<u32>,
    values: Vec<f32>,
}

/// One stored entry: [`AgentFeatures`] as plain values.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct StoredFeatures {
    level0: Option<StoredTensor>,
    cameras: Vec<StoredTensor>,
}

impl FeatureCache {
    /// The cache under `dir` for `scenario`'s world as encoded by the
    /// program `program` identifies, with the model `arch` whose weight file
    /// holds `weights` (its bytes).
    pub fn open(
        dir: &Path,
        scenario: &Scenario,
        program: u128,
        arch: &str,
        weights: &[u8],
    ) -> Result<FeatureCache, CacheDirError> {
        let mut model = xxh3_128(weights).to_le_bytes().to_vec();
        model.extend(arch.as_bytes());
        Ok(FeatureCache {
            entries: CacheDir::open(dir, scenario, program)?,
            model: xxh3_128(&model),
        })
    }

    /// The features of `capture` as seen by an agent that is the ego or not
    /// (`is_ego`) and uses its cameras or not: read back where an earlier
    /// run stored them, else `compute`d and stored. A failing `compute` is
    /// not stored.
    pub fn features<E>(
        &self,
        capture: &AgentCapture,
        is_ego: bool,
        cameras: bool,
        compute: impl FnOnce() -> Result<AgentFeatures, E>,
    ) -> Result<Cached<AgentFeatures>, E> {
        let key = self.key_parts(b"agent_features", capture, is_ego, cameras);
        if let Some(value) = self.load(&key) {
            return Ok(Cached::read_back(value));
        }
        let features = compute()?;
        let stored = match stored(&features) {
            Some(s) => {
                let raw =
                    bincode::serde::encode_to_vec(&s, bincode::config::standard()).expect("plain vectors serialise");
                self.entries.write(&key, &lz4_flex::compress_prepend_size(&raw))
            }
            // Not f32: nothing to store, the next run encodes again.
            None => Ok(()),
        };
        Ok(Cached::computed(features, stored))
    }

    /// Late fusion's boxes on `capture`: read back where an earlier run
    /// stored them, else `detect`ed and stored. A failing `detect` is not
    /// stored.
    pub fn boxes<E>(
        &self,
        capture: &AgentCapture,
        detect: impl FnOnce() -> Result<Vec<Detection>, E>,
    ) -> Result<Cached<Vec<Detection>>, E> {
        let key = self.key_parts(b"agent_boxes", capture, false, false);
        self.entries.json_or_compute(&key, MAX_ENTRY_BYTES, |_| true, detect)
    }

    /// The entry's key: what it holds (`kind`), the model, the two flags and
    /// the capture's bytes as bincode serialises them (hashed as a stream,
    /// no copy).
    fn key_parts(&self, kind: &[u8], capture: &AgentCapture, is_ego: bool, cameras: bool) -> Vec<u8> {
        let mut hasher = HashWriter(Xxh3::new());
        bincode::serde::encode_into_std_write(capture, &mut hasher, bincode::config::standard())
            .expect("a capture serialises into a hasher");
        let mut parts = kind.to_vec();
        parts.extend(self.model.to_le_bytes());
        parts.extend([u8::from(is_ego), u8::from(cameras)]);
        parts.extend(hasher.0.digest128().to_le_bytes());
        parts
    }

    fn load(&self, key: &[u8]) -> Option<AgentFeatures> {
        let bytes = self.entries.read(key, MAX_ENTRY_BYTES)?;
        let size = u32::from_le_bytes(bytes.get(..4)?.try_into().ok()?) as usize;
        if size > MAX_ENTRY_BYTES {
            return None;
        }
        let raw = lz4_flex::decompress_size_prepended(&bytes).ok()?;
        let config = bincode::config::standard().with_limit::<MAX_ENTRY_BYTES>();
        let (s, read) = bincode::serde::decode_from_slice::<StoredFeatures, _>(&raw, config).ok()?;
        if read != raw.len() || s.cameras.len() > MAX_TENSORS {
            return None;
        }
        Some(AgentFeatures {
            level0: match s.level0 {
                Some(t) => Some(tensor(t)?),
                None => None,
            },
            cameras: s.cameras.into_iter().map(tensor).collect::<Option<_>>()?,
        })
    }
}

/// `features` as plain values, or `None` when a tensor is not f32.
fn stored(features: &AgentFeatures) -> Option<StoredFeatures> {
    let one = |t: &Tensor| -> Option<StoredTensor> {
        Some(StoredTensor {
            shape: t.dims().iter().map(|&d| u32::try_from(d).ok()).collect::<Option<_>>()?,
            values: t.flatten_all().ok()?.to_vec1::<f32>().ok()?,
        })
    };
    Some(StoredFeatures {
        level0: match &features.level0 {
            Some(t) => Some(one(t)?),
            None => None,
        },
        cameras: features.cameras.iter().map(one).collect::<Option<_>>()?,
    })
}

/// A stored tensor back as a CPU tensor, or `None` when its shape does not
/// hold its values.
fn tensor(t: StoredTensor) -> Option<Tensor> {
    let shape: Vec<usize> = t.shape.iter().map(|&d| d as usize).collect();
    let count = shape.iter().try_fold(1usize, |n, &d| n.checked_mul(d))?;
    if count != t.values.len() || shape.is_empty() {
        return None;
    }
    Tensor::from_vec(t.values, shape, &Device::Cpu).ok()
}

/// Feeds written bytes to a hasher.
struct HashWriter(Xxh3);

impl std::io::Write for HashWriter {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.0.update(buf);
        Ok(buf.len())
    }

    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use sim::capture::{SensorSelection, Simulator};

    /// A dair_like world, its simulator and an empty cache for model "m".
    fn fixture() -> (tempfile::TempDir, Simulator, CacheDir, FeatureCache) {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios/dair_like.toml");
        let s = sim::scenario::load(&path, &["world.seed=3".to_string()]).unwrap();
        let tmp = tempfile::tempdir().unwrap();
        let cache = FeatureCache::open(tmp.path(), &s, 1, "ptp", b"weights A").unwrap();
        let entries = CacheDir::open(tmp.path(), &s, 1).unwrap();
        (tmp, Simulator::new(&s), entries, cache)
    }

    /// Features with odd sizes and values that must survive exactly.
    fn features(seed: f32) -> AgentFeatures {
        let values: Vec<f32> = (0..3 * 5 * 7).map(|i| (i as f32 * 0.37 + seed).sin() * 1e-3).collect();
        AgentFeatures {
            level0: Some(Tensor::from_vec(values, (1, 3, 5, 7), &Device::Cpu).unwrap()),
            cameras: vec![
                Tensor::from_vec(vec![seed, -0.0, f32::MIN_POSITIVE], (1, 3, 1, 1), &Device::Cpu).unwrap(),
                Tensor::from_vec(vec![1.5f32; 4], (1, 1, 2, 2), &Device::Cpu).unwrap(),
            ],
        }
    }

    fn values(f: &AgentFeatures) -> Vec<(Vec<usize>, Vec<u32>)> {
        f.level0
            .iter()
            .chain(&f.cameras)
            .map(|t| {
                let bits = t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
                (t.dims().to_vec(), bits.iter().map(|v| v.to_bits()).collect())
            })
            .collect()
    }

    #[test]
    fn features_read_back_bit_for_bit_for_the_same_capture_model_and_flags_only() {
        let (tmp, sim, _, cache) = fixture();
        let capture = sim.capture_agent_with(1, 4, SensorSelection::LIDAR_ONLY);
        let calls = std::cell::Cell::new(0);
        let compute = |seed: f32| {
            let calls = &calls;
            move || -> Result<AgentFeatures, ()> {
                calls.set(calls.get() + 1);
                Ok(features(seed))
            }
        };
        let first = cache.features(&capture, false, false, compute(1.0)).unwrap();
        assert!(!first.read_back && first.store_failed.is_none());
        let again = cache.features(&capture, false, false, compute(2.0)).unwrap();
        assert!(again.read_back);
        assert_eq!(values(&again.value), values(&features(1.0)), "read back exactly");
        assert_eq!(calls.get(), 1);
        // Another frame's capture, the ego's view, cameras, another model: encoded anew.
        let other = sim.capture_agent_with(1, 5, SensorSelection::LIDAR_ONLY);
        assert!(!cache.features(&other, false, false, compute(3.0)).unwrap().read_back);
        assert!(!cache.features(&capture, true, false, compute(3.0)).unwrap().read_back);
        assert!(!cache.features(&capture, false, true, compute(3.0)).unwrap().read_back);
        let s = sim::scenario::load(
            &Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios/dair_like.toml"),
            &["world.seed=3".to_string()],
        )
        .unwrap();
        for model in [
            FeatureCache::open(tmp.path(), &s, 1, "ptp", b"weights B").unwrap(),
            FeatureCache::open(tmp.path(), &s, 1, "prgaf", b"weights A").unwrap(),
        ] {
            assert!(!model.features(&capture, false, false, compute(3.0)).unwrap().read_back);
        }
        assert_eq!(calls.get(), 6);
        // A capture one point's coordinate one ulp apart is another entry.
        let mut moved = capture.clone();
        let points = &mut moved.lidar.as_mut().unwrap().cloud.points;
        assert!(!points.is_empty());
        points[0][0] = f32::from_bits(points[0][0].to_bits() + 1);
        assert!(!cache.features(&moved, false, false, compute(3.0)).unwrap().read_back);
        // A failing encoder is not stored.
        let unseen = sim.capture_agent_with(0, 6, SensorSelection::LIDAR_ONLY);
        assert_eq!(
            cache
                .features(&unseen, false, false, || Err::<AgentFeatures, _>("no"))
                .unwrap_err(),
            "no"
        );
        assert!(!cache.features(&unseen, false, false, compute(3.0)).unwrap().read_back);
        // No level-0 map (an agent that shares none) round-trips as none.
        let cams_only = AgentFeatures {
            level0: None,
            cameras: features(4.0).cameras,
        };
        let capture7 = sim.capture_agent_with(0, 7, SensorSelection::LIDAR_ONLY);
        cache
            .features(&capture7, false, false, || Ok::<_, ()>(cams_only))
            .unwrap();
        let back = cache.features(&capture7, false, false, compute(5.0)).unwrap();
        assert!(back.read_back && back.value.level0.is_none());
        assert_eq!(values(&back.value), values(&features(4.0))[1..].to_vec());
    }

    #[test]
    fn boxes_read_back_exactly_and_apart_from_features() {
        let (_tmp, sim, _, cache) = fixture();
        let capture = sim.capture_agent_with(1, 3, SensorSelection::LIDAR_ONLY);
        let found = vec![Detection {
            bbox: perception::boxes::Box3 {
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
        let calls = std::cell::Cell::new(0);
        let detect = || -> Result<Vec<Detection>, ()> {
            calls.set(calls.get() + 1);
            Ok(found.clone())
        };
        let first = cache.boxes(&capture, detect).unwrap();
        assert!(!first.read_back && first.store_failed.is_none());
        let again = cache.boxes(&capture, detect).unwrap();
        assert_eq!((&again.value, again.read_back, calls.get()), (&found, true, 1));
        // The same capture's features are another entry, and boxes on another capture too.
        assert!(
            !cache
                .features(&capture, false, false, || Ok::<_, ()>(features(1.0)))
                .unwrap()
                .read_back
        );
        let other = sim.capture_agent_with(1, 4, SensorSelection::LIDAR_ONLY);
        assert!(!cache.boxes(&other, detect).unwrap().read_back);
        assert_eq!(cache.boxes(&other, || Ok::<_, ()>(vec![])).unwrap().value, found);
        // A failing detector is not stored.
        let unseen = sim.capture_agent_with(0, 5, SensorSelection::LIDAR_ONLY);
        assert_eq!(
            cache.boxes(&unseen, || Err::<Vec<Detection>, _>("no")).unwrap_err(),
            "no"
        );
        assert!(!cache.boxes(&unseen, detect).unwrap().read_back);
    }

    #[test]
    fn an_entry_that_does_not_decode_to_well_shaped_tensors_is_encoded_again() {
        let (_tmp, sim, entries, cache) = fixture();
        let capture = sim.capture_agent_with(0, 2, SensorSelection::LIDAR_ONLY);
        let key = cache.key_parts(b"agent_features", &capture, false, false);
        let bad_shape = StoredFeatures {
            level0: Some(StoredTensor {
                shape: vec![1, 3, 5, 8],
                values: vec![0.0; 3 * 5 * 7],
            }),
            cameras: vec![],
        };
        let overflowing = StoredFeatures {
            level0: Some(StoredTensor {
                shape: vec![u32::MAX, u32::MAX, u32::MAX],
                values: vec![0.0; 4],
            }),
            cameras: vec![],
        };
        let encode = |s: &StoredFeatures| {
            lz4_flex::compress_prepend_size(&bincode::serde::encode_to_vec(s, bincode::config::standard()).unwrap())
        };
        for payload in [
            [&100u32.to_le_bytes()[..], b"not lz4 at all"].concat(),
            [&[0xff; 4][..], b"junk"].concat(),
            encode(&bad_shape),
            encode(&overflowing),
        ] {
            entries.write(&key, &payload).unwrap();
            assert!(cache.load(&key).is_none());
            let again = cache
                .features(&capture, false, false, || Ok::<_, ()>(features(1.0)))
                .unwrap();
            assert!(!again.read_back && again.store_failed.is_none());
            assert_eq!(
                values(&cache.load(&key).unwrap()),
                values(&features(1.0)),
                "written again"
            );
        }
    }
}
