//! Tensor codecs, composable per link: at most one lossy stage (f16 or int8,
//! on f32 tensors, first), then any lossless stages (lz4, zlib).
//!
//! Error bounds of the lossy stages, for finite f32 input:
//! - `f16`: round-to-nearest half precision. For |x| in the normal half range
//!   [6.1e-5, 65504] the relative error is at most 2^-11 (4.9e-4); below it the
//!   absolute error is at most 2^-25 (3.0e-8); |x| > 65504 is out of range
//!   and rejected at encode time.
//! - `int8`: one scale per channel (the first dimension), s_c = max|x_c| / 127,
//!   q = round(x / s_c); the absolute error is at most s_c / 2 = max|x_c| / 254.
//!   The encoded form is C f32 scales (little-endian) followed by the int8 codes.
//!
//! Decoding reverses the chain and always yields the tensor's f32 (or raw)
//! bytes, so a receiver works on what the lossy link really delivered.

use crate::{CodecId, DType};
use half::f16;
use std::io::{Read, Write};

/// Largest magnitude f16 represents.
pub const F16_MAX: f32 = 65504.0;

/// A codec chain could not encode or decode.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CodecError {
    #[error("codec chain {0}: {1}")]
    BadChain(String, &'static str),
    #[error("{codec}: input of {len} bytes does not fit {elements} elements of {dtype:?}")]
    BadInput {
        codec: &'static str,
        len: usize,
        elements: u64,
        dtype: DType,
    },
    #[error("f16: value {0} outside +/-65504")]
    F16Range(f32),
    #[error("{codec}: corrupt data: {message}")]
    Corrupt { codec: &'static str, message: String },
    #[error("the autoencoder codec needs its model (perception issue)")]
    NoAutoencoder,
}

/// A codec chain with its settings.
#[derive(Debug, Clone, PartialEq)]
pub struct Chain {
    pub stages: Vec<CodecId>,
    /// zlib level 0..=9.
    pub zlib_level: u32,
}

impl Chain {
    /// Checks the chain is well formed for a tensor of `dtype`.
    pub fn check(&self, dtype: DType) -> Result<(), CodecError> {
        let name = || self.stages.iter().map(|c| c.name()).collect::<Vec<_>>().join("+");
        if self.stages.len() > crate::MAX_CODECS {
            return Err(CodecError::BadChain(name(), "at most 4 stages"));
        }
        for (i, c) in self.stages.iter().enumerate() {
            match c {
                CodecId::F16 | CodecId::Int8 | CodecId::Autoencoder if i > 0 => {
                    return Err(CodecError::BadChain(name(), "a lossy stage must come first"));
                }
                CodecId::F16 | CodecId::Int8 if dtype != DType::F32 => {
                    return Err(CodecError::BadChain(name(), "f16 and int8 apply to f32 tensors only"));
                }
                _ => {}
            }
        }
        if self.zlib_level > 9 {
            return Err(CodecError::BadChain(name(), "zlib level must be 0..=9"));
        }
        Ok(())
    }

    /// Encodes raw tensor bytes (`dtype` elements, `shape`).
    pub fn encode(&self, raw: &[u8], dtype: DType, shape: &[u32]) -> Result<Vec<u8>, CodecError> {
        self.check(dtype)?;
        let elements: u64 = shape.iter().map(|&d| d as u64).product();
        if raw.len() as u64 != elements * dtype.size() {
            return Err(CodecError::BadInput {
                codec: "input",
                len: raw.len(),
                elements,
                dtype,
            });
        }
        let mut data = raw.to_vec();
        for stage in &self.stages {
            data = match stage {
                CodecId::F16 => encode_f16(&data)?,
                CodecId::Int8 => encode_int8(&data, shape.first().copied().unwrap_or(1).max(1) as usize),
                CodecId::Lz4 | CodecId::Zlib => self.lossless(*stage, &data),
                CodecId::Autoencoder => return Err(CodecError::NoAutoencoder),
            };
        }
        Ok(data)
    }

    /// The chain (lossless stages only) applied to bytes a sender already
    /// put through its own lossy stage, whose size is that stage's to check.
    pub fn compress(&self, encoded: &[u8]) -> Result<Vec<u8>, CodecError> {
        let name = || self.stages.iter().map(|c| c.name()).collect::<Vec<_>>().join("+");
        if self.stages.iter().any(|c| c.is_lossy()) {
            return Err(CodecError::BadChain(
                name(),
                "a chain after the sender's own lossy stage must be lossless",
            ));
        }
        if self.stages.len() >= crate::MAX_CODECS {
            return Err(CodecError::BadChain(
                name(),
                "at most 3 stages after the sender's lossy one",
            ));
        }
        if self.zlib_level > 9 {
            return Err(CodecError::BadChain(name(), "zlib level must be 0..=9"));
        }
        Ok(self
            .stages
            .iter()
            .fold(encoded.to_vec(), |data, &stage| self.lossless(stage, &data)))
    }

    /// One lossless stage (lz4 with its size prefix, zlib at the chain's
    /// level); called with those two only.
    fn lossless(&self, stage: CodecId, data: &[u8]) -> Vec<u8> {
        match stage {
            CodecId::Zlib => {
                let mut e = flate2::write::ZlibEncoder::new(Vec::new(), flate2::Compression::new(self.zlib_level));
                e.write_all(data).expect("writing to a Vec");
                e.finish().expect("writing to a Vec")
            }
            CodecId::Lz4 => lz4_flex::block::compress_prepend_size(data),
            // Callers pass lossless stages only (`encode` matches them, `compress` checks).
            CodecId::F16 | CodecId::Int8 | CodecId::Autoencoder => data.to_vec(),
        }
    }
}

/// Decodes bytes that went through `stages` back to raw tensor bytes
/// (at most [`crate::MAX_PAYLOAD_BYTES`] of them; see [`decode_within`]).
pub fn decode(encoded: &[u8], stages: &[CodecId], dtype: DType, shape: &[u32]) -> Result<Vec<u8>, CodecError> {
    decode_within(encoded, stages, dtype, shape, crate::MAX_PAYLOAD_BYTES)
}

/// What a stage's output may be when a tensor is encoded.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Size {
    /// Exactly this many bytes (the raw tensor, a lossy stage's output).
    Exact(u64),
    /// At most this many (after a lossless stage: compressed size unknown,
    /// but never more than lz4's worst case growth of its input).
    AtMost(u64),
}

impl std::fmt::Display for Size {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Size::Exact(n) => write!(f, "exactly {n}"),
            Size::AtMost(n) => write!(f, "at most {n}"),
        }
    }
}

impl Size {
    fn bytes(self) -> u64 {
        match self {
            Size::Exact(n) | Size::AtMost(n) => n,
        }
    }
    fn admits(self, n: u64) -> bool {
        match self {
            Size::Exact(m) => n == m,
            Size::AtMost(m) => n <= m,
        }
    }
}

/// What each stage of `stages` hands to the next when a tensor of
/// `elements` `dtype` values (`channels` rows, `raw` bytes) is encoded:
/// entry 0 is the raw tensor, entry k + 1 what stage k produced.
fn stage_sizes(
    stages: &[CodecId],
    dtype: DType,
    elements: u64,
    channels: u64,
    raw: u64,
) -> Result<Vec<Size>, CodecError> {
    let mut sizes = vec![Size::Exact(raw)];
    for (k, stage) in stages.iter().enumerate() {
        let before = sizes[k].bytes();
        sizes.push(match stage {
            // lz4's worst case (n / 255 + 16) bounds zlib's too.
            CodecId::Lz4 | CodecId::Zlib => Size::AtMost(before + before / 255 + 64),
            CodecId::F16 | CodecId::Int8 if k > 0 || dtype != DType::F32 => {
                return Err(CodecError::BadChain(
                    stages.iter().map(|c| c.name()).collect::<Vec<_>>().join("+"),
                    "f16 and int8 come first and apply to f32 tensors only",
                ));
            }
            CodecId::F16 => Size::Exact(elements * 2),
            CodecId::Int8 => Size::Exact(channels * 4 + elements),
            CodecId::Autoencoder => return Err(CodecError::NoAutoencoder),
        });
    }
    Ok(sizes)
}

/// [`decode`] for a receiver that knows its senders' tensors are at most
/// `max_raw` bytes: a shape implying more is refused before anything is
/// allocated, and every stage may only produce the size the shape implies
/// for it (exactly, or at most where a compressed stage came before: the
/// lz4 size prefix must say so, a zlib stream is cut one byte past it), so
/// no stream, however crafted, inflates beyond that.
pub fn decode_within(
    encoded: &[u8],
    stages: &[CodecId],
    dtype: DType,
    shape: &[u32],
    max_raw: u64,
) -> Result<Vec<u8>, CodecError> {
    let elements = shape.iter().try_fold(1u64, |acc, &d| acc.checked_mul(d as u64));
    let raw_len = elements
        .and_then(|e| e.checked_mul(dtype.size()))
        .filter(|&n| n <= max_raw.min(crate::MAX_PAYLOAD_BYTES))
        .ok_or(CodecError::BadInput {
            codec: "shape",
            len: encoded.len(),
            elements: elements.unwrap_or(u64::MAX),
            dtype,
        })?;
    let elements = elements.unwrap_or(0);
    let channels = shape.first().copied().unwrap_or(1).max(1) as u64;
    let sizes = stage_sizes(stages, dtype, elements, channels, raw_len)?;
    let mut data = encoded.to_vec();
    for (k, stage) in stages.iter().enumerate().rev() {
        let want = sizes[k];
        data = match stage {
            CodecId::Lz4 => {
                // The prepended size is untrusted: it must be what the shape implies.
                let claimed = data
                    .get(..4)
                    .map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as u64);
                if !claimed.is_some_and(|n| want.admits(n)) {
                    return Err(CodecError::Corrupt {
                        codec: "lz4",
                        message: format!("size prefix {claimed:?}, the tensor's shape implies {want} bytes"),
                    });
                }
                lz4_flex::block::decompress_size_prepended(&data).map_err(|e| CodecError::Corrupt {
                    codec: "lz4",
                    message: e.to_string(),
                })?
            }
            CodecId::Zlib => {
                let mut out = Vec::new();
                flate2::read::ZlibDecoder::new(&data[..])
                    .take(want.bytes() + 1)
                    .read_to_end(&mut out)
                    .map_err(|e| CodecError::Corrupt {
                        codec: "zlib",
                        message: e.to_string(),
                    })?;
                out
            }
            CodecId::F16 => decode_f16(&data, elements)?,
            CodecId::Int8 => decode_int8(&data, elements, channels as usize)?,
            CodecId::Autoencoder => return Err(CodecError::NoAutoencoder),
        };
        if !want.admits(data.len() as u64) {
            return Err(CodecError::Corrupt {
                codec: stage.name(),
                message: format!("decoded to {} bytes, the tensor's shape implies {want}", data.len()),
            });
        }
    }
    if data.len() as u64 != raw_len {
        return Err(CodecError::Corrupt {
            codec: "chain",
            message: format!("decoded to {} bytes, tensor needs {raw_len}", data.len()),
        });
    }
    Ok(data)
}

fn f32s(bytes: &[u8]) -> impl Iterator<Item = f32> + '_ {
    bytes.chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap()))
}

fn encode_f16(data: &[u8]) -> Result<Vec<u8>, CodecError> {
    let mut out = Vec::with_capacity(data.len() / 2);
    for v in f32s(data) {
        if !v.is_finite() || v.abs() > F16_MAX {
            return Err(CodecError::F16Range(v));
        }
        out.extend_from_slice(&f16::from_f32(v).to_le_bytes());
    }
    Ok(out)
}

fn decode_f16(data: &[u8], elements: u64) -> Result<Vec<u8>, CodecError> {
    if data.len() as u64 != elements * 2 {
        return Err(CodecError::BadInput {
            codec: "f16",
            len: data.len(),
            elements,
            dtype: DType::F16,
        });
    }
    Ok(data
        .chunks_exact(2)
        .flat_map(|c| f16::from_le_bytes([c[0], c[1]]).to_f32().to_le_bytes())
        .collect())
}

fn encode_int8(data: &[u8], channels: usize) -> Vec<u8> {
    let values: Vec<f32> = f32s(data).collect();
    let per = values.len() / channels;
    let mut out = Vec::with_capacity(channels * 4 + values.len());
    let scales: Vec<f32> = values
        .chunks(per.max(1))
        .map(|ch| ch.iter().fold(0.0f32, |m, v| m.max(v.abs())) / 127.0)
        .collect();
    scales.iter().for_each(|s| out.extend_from_slice(&s.to_le_bytes()));
    for (c, ch) in values.chunks(per.max(1)).enumerate() {
        let s = scales[c];
        out.extend(ch.iter().map(|&v| {
            if s > 0.0 {
                (v / s).round().clamp(-127.0, 127.0) as i8 as u8
            } else {
                0
            }
        }));
    }
    out
}

fn decode_int8(data: &[u8], elements: u64, channels: usize) -> Result<Vec<u8>, CodecError> {
    if data.len() as u64 != channels as u64 * 4 + elements {
        return Err(CodecError::BadInput {
            codec: "int8",
            len: data.len(),
            elements,
            dtype: DType::I8,
        });
    }
    let (scales, codes) = data.split_at(channels * 4);
    let scales: Vec<f32> = f32s(scales).collect();
    if scales.iter().any(|s| !s.is_finite() || *s < 0.0) {
        return Err(CodecError::Corrupt {
            codec: "int8",
            message: "scale not finite and >= 0".into(),
        });
    }
    let per = (elements as usize / channels).max(1);
    Ok(codes
        .iter()
        .enumerate()
        .flat_map(|(i, &q)| (q as i8 as f32 * scales[(i / per).min(channels - 1)]).to_le_bytes())
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn to_bytes(v: &[f32]) -> Vec<u8> {
        v.iter().flat_map(|x| x.to_le_bytes()).collect()
    }

    /// A sparse BEV-like tensor: 4 channels x 64 x 128, 5% occupied cells.
    fn sparse_bev() -> (Vec<f32>, Vec<u32>) {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let v = (0..4 * 64 * 128)
            .map(|i| {
                if rng.random::<f64>() < 0.05 {
                    (i % 4) as f32 + rng.random::<f32>() * 3.0
                } else {
                    0.0
                }
            })
            .collect();
        (v, vec![4, 64, 128])
    }

    fn chain(stages: &[CodecId]) -> Chain {
        Chain {
            stages: stages.to_vec(),
            zlib_level: 6,
        }
    }

    #[test]
    fn a_senders_own_lossy_stage_then_the_links_lossless_ones_equal_the_whole_chain() {
        let (v, shape) = sparse_bev();
        let raw = to_bytes(&v);
        for lossy in [CodecId::F16, CodecId::Int8] {
            let at_sender = chain(&[lossy]).encode(&raw, DType::F32, &shape).unwrap();
            for lossless in [vec![], vec![CodecId::Lz4], vec![CodecId::Zlib, CodecId::Lz4]] {
                let on_link = chain(&lossless).compress(&at_sender).unwrap();
                let mut whole = vec![lossy];
                whole.extend(&lossless);
                assert_eq!(
                    on_link,
                    chain(&whole).encode(&raw, DType::F32, &shape).unwrap(),
                    "{whole:?}"
                );
                assert_eq!(
                    decode(&on_link, &whole, DType::F32, &shape).unwrap(),
                    decode(&at_sender, &[lossy], DType::F32, &shape).unwrap()
                );
            }
        }
        assert!(matches!(
            chain(&[CodecId::Int8, CodecId::Lz4]).compress(&raw),
            Err(CodecError::BadChain(..))
        ));
    }

    #[test]
    fn lossless_chains_round_trip_exactly_and_compress_sparse_bev() {
        let (v, shape) = sparse_bev();
        let raw = to_bytes(&v);
        for stages in [
            vec![],
            vec![CodecId::Lz4],
            vec![CodecId::Zlib],
            vec![CodecId::Lz4, CodecId::Zlib],
        ] {
            let c = chain(&stages);
            let enc = c.encode(&raw, DType::F32, &shape).unwrap();
            assert_eq!(decode(&enc, &stages, DType::F32, &shape).unwrap(), raw, "{stages:?}");
            let ratio = raw.len() as f64 / enc.len() as f64;
            eprintln!("{stages:?}: {} -> {} bytes, ratio {ratio:.2}", raw.len(), enc.len());
            if !stages.is_empty() {
                assert!(ratio > 3.0, "{stages:?} ratio {ratio}");
            }
        }
    }

    #[test]
    fn f16_within_its_stated_bound() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
        let v: Vec<f32> = (0..10_000)
            .map(|_| rng.random_range(-1000.0f32..1000.0) * rng.random::<f32>().powi(6))
            .collect();
        let stages = [CodecId::F16, CodecId::Lz4];
        let enc = chain(&stages).encode(&to_bytes(&v), DType::F32, &[10_000]).unwrap();
        let dec: Vec<f32> = f32s(&decode(&enc, &stages, DType::F32, &[10_000]).unwrap()).collect();
        for (a, b) in v.iter().zip(&dec) {
            let bound = (a.abs() * 2f32.powi(-11)).max(2f32.powi(-25));
            assert!((a - b).abs() <= bound, "{a} -> {b}");
        }
        assert_eq!(
            chain(&[CodecId::F16]).encode(&to_bytes(&[70000.0]), DType::F32, &[1]),
            Err(CodecError::F16Range(70000.0))
        );
    }

    #[test]
    fn int8_within_its_stated_bound_per_channel() {
        let (v, shape) = sparse_bev();
        let raw = to_bytes(&v);
        let stages = [CodecId::Int8, CodecId::Zlib];
        let enc = chain(&stages).encode(&raw, DType::F32, &shape).unwrap();
        let dec: Vec<f32> = f32s(&decode(&enc, &stages, DType::F32, &shape).unwrap()).collect();
        let per = v.len() / 4;
        for c in 0..4 {
            let max = v[c * per..(c + 1) * per].iter().fold(0.0f32, |m, x| m.max(x.abs()));
            for i in c * per..(c + 1) * per {
                assert!(
                    (v[i] - dec[i]).abs() <= max / 254.0 * 1.0001,
                    "channel {c}: {} -> {}",
                    v[i],
                    dec[i]
                );
            }
        }
        assert!(enc.len() < raw.len() / 4);
    }

    #[test]
    fn compressed_streams_inflate_to_the_shape_implied_size_and_no_further() {
        // 64 MiB of zeros compress to a few KB: a bomb for a tensor that claims 64 values.
        let zeros = vec![0u8; 64 << 20];
        for stages in [[CodecId::Lz4], [CodecId::Zlib]] {
            let bomb = chain(&stages).encode(&zeros, DType::U8, &[64 << 20]).unwrap();
            assert!(bomb.len() < 1 << 20);
            let e = decode(&bomb, &stages, DType::U8, &[64]).unwrap_err().to_string();
            assert!(e.contains("implies exactly 64"), "{stages:?}: {e}");
            // The honest shape decodes; a receiver's limit below it refuses before inflating.
            assert_eq!(decode(&bomb, &stages, DType::U8, &[64 << 20]).unwrap().len(), 64 << 20);
            let e = decode_within(&bomb, &stages, DType::U8, &[64 << 20], 1 << 20).unwrap_err();
            assert!(matches!(e, CodecError::BadInput { codec: "shape", .. }), "{e}");
        }
        // A truncated stream, a lying lossy stage, a shape whose size overflows.
        let (v, shape) = sparse_bev();
        let z = chain(&[CodecId::Zlib])
            .encode(&to_bytes(&v), DType::F32, &shape)
            .unwrap();
        assert!(decode(&z[..z.len() / 2], &[CodecId::Zlib], DType::F32, &shape).is_err());
        assert!(decode(&[0; 64], &[CodecId::Int8], DType::U8, &[64]).is_err());
        assert!(decode(&[0; 8], &[CodecId::Lz4], DType::F32, &[u32::MAX, u32::MAX, u32::MAX]).is_err());
    }

    #[test]
    fn bad_chains_and_corrupt_data_are_errors() {
        assert!(chain(&[CodecId::Lz4, CodecId::F16]).check(DType::F32).is_err());
        assert!(chain(&[CodecId::Int8]).check(DType::U8).is_err());
        let raw = to_bytes(&[1.0, 2.0, 3.0, 4.0]);
        let enc = chain(&[CodecId::Lz4]).encode(&raw, DType::F32, &[4]).unwrap();
        assert!(decode(&enc[..enc.len() - 1], &[CodecId::Lz4], DType::F32, &[4]).is_err());
        assert!(decode(&[0xff; 8], &[CodecId::Zlib], DType::F32, &[4]).is_err());
        assert!(
            decode(&enc, &[CodecId::Lz4], DType::F32, &[5]).is_err(),
            "wrong shape is caught"
        );
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        for _ in 0..500 {
            let junk: Vec<u8> = (0..rng.random_range(0..64)).map(|_| rng.random()).collect();
            for stages in [
                [CodecId::Lz4].as_slice(),
                &[CodecId::Zlib],
                &[CodecId::F16],
                &[CodecId::Int8],
            ] {
                let _ = decode(&junk, stages, DType::F32, &[4, 4]);
            }
        }
    }
}
