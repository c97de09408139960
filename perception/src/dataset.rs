//! The on-disk dataset cache `v2x dataset build` writes and training reads:
//! `meta.json` (what was built, from which scenario and seeds, byte offsets)
//! and `samples.bin` (one lz4-compressed bincode [`Sample`] per entry);
//! built with delayed partners, also `delayed.bin` (each sample's agents a
//! few frames earlier, [`DelayedPartners`], in the same form).
//!
//! Splits use disjoint world seeds derived from the scenario's seed and the
//! split name by a hash, so neither split's worlds coincide with the other's
//! nor with the small hand-picked seeds people pass to `--set world.seed=N`.

use crate::delayed::{DelayedPartners, draw_delay};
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
    /// Where `delayed.bin` holds each sample's delayed partners (absent:
    /// built without them).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub delayed: Option<DelayedIndex>,
}

/// The delayed captures of a dataset: at most `max_frames` before each
/// sample's frame, `index[i]` (offset, length) that of sample i (length 0:
/// none, e.g. frame 0).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DelayedIndex {
    pub max_frames: u64,
    pub index: Vec<(u64, u64)>,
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
    /// Store every sample's agents up to this many frames earlier too (the
    /// delay drawn per sample, [`draw_delay`]); 0: none.
    pub delayed_partners: u64,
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
    let mut samples = EntryWriter::create(dir.join("samples.bin"))?;
    let mut delayed = match spec.delayed_partners {
        0 => None,
        _ => Some(EntryWriter::create(dir.join(DELAYED_FILE))?),
    };
    let mut seeds = Vec::with_capacity(worlds);
    'worlds: for w in 0..worlds as u64 {
        let seed = split_seed(scenario.world.seed, spec.split, w);
        seeds.push(seed);
        let mut sc = scenario.clone();
        sc.world.seed = seed;
        let sim = Simulator::new(&sc);
        for &f in &frames {
            if samples.index.len() >= spec.samples {
                break 'worlds;
            }
            samples.push(&encode_sample(&capture_sample(&sim, f, spec.images)))?;
            if let Some(delayed) = delayed.as_mut() {
                let d = draw_delay(seed, f, spec.delayed_partners);
                let bytes = match d {
                    0 => Vec::new(),
                    _ => encode(&DelayedPartners {
                        frames_before: d,
                        staleness_s: d as f64 / sc.world.frame_rate_hz,
                        agents: capture_sample(&sim, f - d, spec.images).agents,
                    }),
                };
                delayed.push(&bytes)?;
            }
            progress(samples.index.len(), spec.samples);
        }
    }
    let index = samples.finish()?;
    let delayed_index = delayed.map(EntryWriter::finish).transpose()?;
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
        delayed: delayed_index.map(|index| DelayedIndex {
            max_frames: spec.delayed_partners,
            index,
        }),
    };
    let meta_path = dir.join("meta.json");
    let json = serde_json::to_vec_pretty(&meta).expect("meta serialises");
    std::fs::write(&meta_path, json).map_err(io_at(&meta_path))?;
    Ok(meta)
}

/// Appends entries to one of a dataset's files (samples.bin, delayed.bin),
/// recording each entry's (offset, length) for the meta's index.
struct EntryWriter {
    path: PathBuf,
    out: std::io::BufWriter<std::fs::File>,
    offset: u64,
    index: Vec<(u64, u64)>,
}

impl EntryWriter {
    fn create(path: PathBuf) -> Result<EntryWriter> {
        let file = std::fs::File::create(&path).map_err(io_at(&path))?;
        Ok(EntryWriter {
            path,
            out: std::io::BufWriter::new(file),
            offset: 0,
            index: Vec::new(),
        })
    }

    /// Writes one entry (empty: an entry of length 0, e.g. no delayed capture).
    fn push(&mut self, bytes: &[u8]) -> Result<()> {
        self.out.write_all(bytes).map_err(io_at(&self.path))?;
        self.index.push((self.offset, bytes.len() as u64));
        self.offset += bytes.len() as u64;
        Ok(())
    }

    /// Flushes the file and hands back the entries' index.
    fn finish(mut self) -> Result<Vec<(u64, u64)>> {
        self.out.flush().map_err(io_at(&self.path))?;
        Ok(self.index)
    }
}

/// The file of a dataset's delayed partners.
pub const DELAYED_FILE: &str = "delayed.bin";

/// A sample's stored bytes: lz4 (size-prefixed) of its bincode form.
pub fn encode_sample(s: &Sample) -> Vec<u8> {
    encode(s)
}

/// Decodes bytes written by [`encode_sample`].
pub fn decode_sample(bytes: &[u8]) -> std::result::Result<Sample, String> {
    decode(bytes)
}

/// lz4 (size-prefixed) of a value's bincode form: how both files store entries.
fn encode<T: Serialize>(v: &T) -> Vec<u8> {
    let raw = bincode::serde::encode_to_vec(v, bincode::config::standard()).expect("samples serialise");
    lz4_flex::compress_prepend_size(&raw)
}

/// The most an lz4 block expands: a match length goes on in bytes of 255,
/// so each input byte yields at most about 255 output bytes; a size prefix
/// above that (plus a little slack) is a lie.
const LZ4_MAX_EXPANSION: usize = 255;

fn decode<T: serde::de::DeserializeOwned>(bytes: &[u8]) -> std::result::Result<T, String> {
    // The size prefix sizes the output buffer: checked before it is allocated.
    let Some(prefix) = bytes.first_chunk::<4>() else {
        return Err(format!("{} bytes: shorter than the size prefix", bytes.len()));
    };
    let declared = u32::from_le_bytes(*prefix) as usize;
    if declared > (bytes.len() - 4).saturating_mul(LZ4_MAX_EXPANSION).saturating_add(64) {
        return Err(format!(
            "lz4 size prefix {declared} bytes cannot come from {} compressed bytes",
            bytes.len() - 4
        ));
    }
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
    /// `delayed.bin`, when the dataset holds delayed partners.
    delayed_file: Option<std::sync::Mutex<std::fs::File>>,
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
        let delayed_file = match &meta.delayed {
            None => None,
            Some(d) => {
                if d.index.len() != meta.index.len() {
                    return Err(PerceptionError::Dataset {
                        path: meta_path,
                        reason: format!(
                            "delayed.index holds {} entries for {} samples; rebuild it",
                            d.index.len(),
                            meta.index.len()
                        ),
                    });
                }
                let path = dir.join(DELAYED_FILE);
                Some(std::sync::Mutex::new(std::fs::File::open(&path).map_err(io_at(&path))?))
            }
        };
        Ok(Dataset {
            dir: dir.to_path_buf(),
            meta,
            file: std::sync::Mutex::new(file),
            delayed_file,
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
        let entry = *self.meta.index.get(i).ok_or_else(|| PerceptionError::Dataset {
            path: bin.clone(),
            reason: format!("sample {i} out of {}", self.len()),
        })?;
        read_entry(&self.file, &bin, i, entry)
    }

    /// Whether every sample's delayed partners are stored (built with
    /// [`BuildSpec::delayed_partners`] > 0).
    pub fn has_delayed_partners(&self) -> bool {
        self.delayed_file.is_some()
    }

    /// How many samples hold an older capture of their agents (0 without
    /// delayed partners; a world's first frame never has one).
    pub fn delayed_count(&self) -> usize {
        self.meta
            .delayed
            .as_ref()
            .map_or(0, |d| d.index.iter().filter(|e| e.1 > 0).count())
    }

    /// Sample `i`'s agents some frames earlier (None: the dataset holds
    /// none, or this sample has none, e.g. frame 0).
    pub fn delayed(&self, i: usize) -> Result<Option<DelayedPartners>> {
        let (Some(file), Some(d)) = (&self.delayed_file, &self.meta.delayed) else {
            return Ok(None);
        };
        let path = self.dir.join(DELAYED_FILE);
        let entry = *d.index.get(i).ok_or_else(|| PerceptionError::Dataset {
            path: path.clone(),
            reason: format!("sample {i} out of {}", d.index.len()),
        })?;
        if entry.1 == 0 {
            return Ok(None);
        }
        let delayed: DelayedPartners = read_entry(file, &path, i, entry)?;
        // The delay and its seconds steer the fusion's learned rates: checked, not trusted.
        let plausible = (1..=d.max_frames).contains(&delayed.frames_before)
            && delayed.staleness_s.is_finite()
            && delayed.staleness_s > 0.0;
        if !plausible {
            return Err(PerceptionError::Dataset {
                path,
                reason: format!(
                    "entry {i}: {} frames ({} s) before its sample, outside 1..={} frames; rebuild it",
                    delayed.frames_before, delayed.staleness_s, d.max_frames
                ),
            });
        }
        Ok(Some(delayed))
    }
}

/// Entry `i` at (offset, length) of an open file of a dataset, decoded.
fn read_entry<T: serde::de::DeserializeOwned>(
    file: &std::sync::Mutex<std::fs::File>,
    path: &Path,
    i: usize,
    (off, len): (u64, u64),
) -> Result<T> {
    let mut f = file.lock().expect("dataset file lock");
    let size = f.metadata().map_err(io_at(path))?.len();
    if off.checked_add(len).is_none_or(|end| end > size) {
        return Err(PerceptionError::Dataset {
            path: path.to_path_buf(),
            reason: format!("entry {i} ({len} bytes at {off}) lies past the file's {size} bytes; rebuild it"),
        });
    }
    let mut buf = vec![0u8; len as usize];
    f.seek(SeekFrom::Start(off)).map_err(io_at(path))?;
    f.read_exact(&mut buf).map_err(io_at(path))?;
    drop(f);
    decode(&buf).map_err(|reason| PerceptionError::Dataset {
        path: path.to_path_buf(),
        reason: format!("entry {i}: {reason}"),
    })
}
