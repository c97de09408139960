//! The on-disk dataset cache `v2x dataset build` writes and training reads:
//! `meta.json` (what was built, from which scenario and seeds, byte offsets)
//! and `samples.bin` (one lz4-compressed bincode [`Sample`] per entry).
//!
//! Splits use disjoint world seeds derived from the scenario's seed and the
//! split name by a hash, so neither split's worlds coincide with the other's
//! nor with the small hand-picked seeds people pass to `--set world.seed=N`.

use crate::error::{PerceptionError, Result, io_at};
use crate::sample::{Sample, capture_sample};
use serde::{Deserialize, Serialize};
use sim::capture::Simulator;
use sim::scenario::Scenario;
use std::io::{Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

/// Current cache format.
/// 2: camera poses are `wire::Pose` (quaternion x, y, z, w; 1 stored w, x, y, z).
pub const FORMAT_VERSION: u32 = 2;

/// Which split a dataset is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Split {
    Train,
    Val,
}

impl Split {
    pub fn name(self) -> &'static str {
        match self {
            Split::Train => "train",
            Split::Val => "val",
        }
    }
}

/// The world seed of world `i` of a split: SplitMix64's finaliser of
/// base, split tag and index.
pub fn split_seed(base: u64, split: Split, i: u64) -> u64 {
    let tag: u64 = match split {
        Split::Train => 0x7472_6169_6e00_0000,
        Split::Val => 0x7661_6c00_0000_0000,
    };
    sim::rng::mix64(base ^ tag ^ i.wrapping_mul(0x9E37_79B9_7F4A_7C15))
}

/// What a dataset holds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DatasetMeta {
    pub format: u32,
    pub scenario: String,
    pub split: Split,
    pub base_seed: u64,
    pub seeds: Vec<u64>,
    /// Frames taken from each world.
    pub frames: Vec<u64>,
    pub images: bool,
    /// (offset, length) of every sample in samples.bin.
    pub index: Vec<(u64, u64)>,
    /// The resolved scenario as JSON (seed of the split's base).
    pub scenario_json: String,
}

/// Build parameters.
#[derive(Debug, Clone, PartialEq)]
pub struct BuildSpec {
    pub split: Split,
    /// Total samples.
    pub samples: usize,
    /// Samples per world (spread evenly over the scenario's frames).
    pub per_world: usize,
    pub images: bool,
}

/// Frames taken from one world: `per_world` evenly spaced frame numbers.
pub fn world_frames(total_frames: u64, per_world: usize) -> Vec<u64> {
    let k = per_world.max(1) as u64;
    (0..k)
        .map(|i| i * total_frames / k)
        .filter(|&f| f < total_frames)
        .collect()
}

/// Builds a dataset into `dir`, calling `progress(done, total)` after each sample.
pub fn build(
    scenario: &Scenario,
    scenario_name: &str,
    spec: &BuildSpec,
    dir: &Path,
    mut progress: impl FnMut(usize, usize),
) -> Result<DatasetMeta> {
    std::fs::create_dir_all(dir).map_err(io_at(dir))?;
    let frames = world_frames(scenario.world.frames, spec.per_world);
    if frames.is_empty() {
        return Err(PerceptionError::Config("the scenario has no frames to sample".into()));
    }
    let worlds = spec.samples.div_ceil(frames.len());
    let bin_path = dir.join("samples.bin");
    let mut out = std::io::BufWriter::new(std::fs::File::create(&bin_path).map_err(io_at(&bin_path))?);
    let mut index = Vec::with_capacity(spec.samples);
    let mut seeds = Vec::with_capacity(worlds);
    let mut offset = 0u64;
    'worlds: for w in 0..worlds as u64 {
        let seed = split_seed(scenario.world.seed, spec.split, w);
        seeds.push(seed);
        let mut sc = scenario.clone();
        sc.world.seed = seed;
        let sim = Simulator::new(&sc);
        for &f in &frames {
            if index.len() >= spec.samples {
                break 'worlds;
            }
            let bytes = encode_sample(&capture_sample(&sim, f, spec.images));
            out.write_all(&bytes).map_err(io_at(&bin_path))?;
            index.push((offset, bytes.len() as u64));
            offset += bytes.len() as u64;
            progress(index.len(), spec.samples);
        }
    }
    out.flush().map_err(io_at(&bin_path))?;
    let meta = DatasetMeta {
        format: FORMAT_VERSION,
        scenario: scenario_name.to_string(),
        split: spec.split,
        base_seed: scenario.world.seed,
        seeds,
        frames,
        images: spec.images,
        index,
        scenario_json: serde_json::to_string(scenario).unwrap_or_default(),
    };
    let meta_path = dir.join("meta.json");
    let json = serde_json::to_vec_pretty(&meta).expect("meta serialises");
    std::fs::write(&meta_path, json).map_err(io_at(&meta_path))?;
    Ok(meta)
}

/// A sample's stored bytes: lz4 (size-prefixed) of its bincode form.
pub fn encode_sample(s: &Sample) -> Vec<u8> {
    let raw = bincode::serde::encode_to_vec(s, bincode::config::standard()).expect("samples serialise");
    lz4_flex::compress_prepend_size(&raw)
}

/// Decodes bytes written by [`encode_sample`].
pub fn decode_sample(bytes: &[u8]) -> std::result::Result<Sample, String> {
    let raw = lz4_flex::decompress_size_prepended(bytes).map_err(|e| format!("lz4: {e}"))?;
    let (s, _) =
        bincode::serde::decode_from_slice(&raw, bincode::config::standard()).map_err(|e| format!("decode: {e}"))?;
    Ok(s)
}

/// An opened dataset.
pub struct Dataset {
    pub dir: PathBuf,
    pub meta: DatasetMeta,
    file: std::sync::Mutex<std::fs::File>,
}

impl Dataset {
    /// Opens a dataset directory, checking its format.
    pub fn open(dir: &Path) -> Result<Dataset> {
        let meta_path = dir.join("meta.json");
        let text = std::fs::read(&meta_path).map_err(io_at(&meta_path))?;
        let meta: DatasetMeta = serde_json::from_slice(&text).map_err(|e| PerceptionError::Dataset {
            path: meta_path.clone(),
            reason: e.to_string(),
        })?;
        if meta.format != FORMAT_VERSION {
            return Err(PerceptionError::Dataset {
                path: meta_path,
                reason: format!("format {} (this build reads {FORMAT_VERSION}); rebuild it", meta.format),
            });
        }
        let bin = dir.join("samples.bin");
        let file = std::fs::File::open(&bin).map_err(io_at(&bin))?;
        Ok(Dataset {
            dir: dir.to_path_buf(),
            meta,
            file: std::sync::Mutex::new(file),
        })
    }

    pub fn len(&self) -> usize {
        self.meta.index.len()
    }

    pub fn is_empty(&self) -> bool {
        self.meta.index.is_empty()
    }

    /// Reads sample `i`.
    pub fn get(&self, i: usize) -> Result<Sample> {
        let bin = self.dir.join("samples.bin");
        let (off, len) = *self.meta.index.get(i).ok_or_else(|| PerceptionError::Dataset {
            path: bin.clone(),
            reason: format!("sample {i} out of {}", self.len()),
        })?;
        let mut buf = vec![0u8; len as usize];
        {
            let mut f = self.file.lock().expect("dataset file lock");
            f.seek(SeekFrom::Start(off)).map_err(io_at(&bin))?;
            f.read_exact(&mut buf).map_err(io_at(&bin))?;
        }
        decode_sample(&buf).map_err(|reason| PerceptionError::Dataset {
            path: bin,
            reason: format!("sample {i}: {reason}"),
        })
    }
}
