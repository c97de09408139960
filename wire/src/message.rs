//! Building, sealing, validating and framing messages.
//!
//! A producer plans the payload layout from its tensors' sizes
//! ([`PayloadLayout`]), writes each tensor straight into its byte range of
//! the destination (a loaned shared-memory sample or a `Vec`); the
//! publisher seals it (`auth::Sealer`: sequence number and MAC). A receiver
//! checks the MAC and then calls [`validate`] (`auth::Verifier` does both)
//! before touching anything.

use crate::error::WireError;
use crate::header::*;
use crate::tensor::{CodecId, DType};

/// Largest payload accepted, bytes.
pub const MAX_PAYLOAD_BYTES: u64 = 512 << 20;

/// What a producer wants to send in one tensor slot.
#[derive(Debug, Clone, PartialEq)]
pub struct TensorSpec {
    pub name: String,
    pub dtype: DType,
    pub shape: Vec<u32>,
    /// Codec chain the bytes were encoded with (empty: raw elements).
    pub codecs: Vec<CodecId>,
    /// Length of the (encoded) bytes.
    pub len: u64,
    /// The tensor is partial (lost fragments; a mask follows the data).
    pub partial: bool,
}

impl TensorSpec {
    /// A raw (unencoded) tensor of `dtype` and `shape`.
    pub fn raw(name: &str, dtype: DType, shape: &[u32]) -> TensorSpec {
        let elements: u64 = shape.iter().map(|&d| d as u64).product();
        TensorSpec {
            name: name.to_string(),
            dtype,
            shape: shape.to_vec(),
            codecs: Vec::new(),
            len: elements * dtype.size(),
            partial: false,
        }
    }
}

/// Where each tensor goes in the payload, and the header describing it.
#[derive(Debug, Clone, PartialEq)]
pub struct PayloadLayout {
    pub header: Header,
    /// Byte range of each tensor, in slot order.
    pub ranges: Vec<std::ops::Range<usize>>,
}

impl PayloadLayout {
    /// Lays tensors out back to back (8-byte aligned) after a header of
    /// `base` (which supplies run, sender, frame, time, pose, cameras).
    pub fn new(mut base: Header, modality: u32, tensors: &[TensorSpec]) -> Result<PayloadLayout, WireError> {
        if tensors.len() > MAX_TENSORS {
            return Err(WireError::TooMany {
                what: "tensor",
                count: tensors.len() as u32,
                max: MAX_TENSORS,
            });
        }
        base.modality = modality;
        base.tensor_count = tensors.len() as u32;
        base.tensors = [TensorDesc::EMPTY; MAX_TENSORS];
        let mut ranges = Vec::with_capacity(tensors.len());
        let mut at = 0u64;
        for (i, t) in tensors.iter().enumerate() {
            let bad = |reason: &str| WireError::BadTensor {
                index: i,
                reason: reason.to_string(),
            };
            if t.name.is_empty() || t.name.len() > TENSOR_NAME_LEN || t.name.contains('\0') {
                return Err(bad("name must be 1..=16 bytes without NUL"));
            }
            if t.shape.is_empty() || t.shape.len() > 4 {
                return Err(bad("shape must have 1..=4 dimensions"));
            }
            if t.codecs.len() > MAX_CODECS {
                return Err(bad("more than 4 codec stages"));
            }
            let d = &mut base.tensors[i];
            d.name[..t.name.len()].copy_from_slice(t.name.as_bytes());
            d.dtype = t.dtype as u8;
            d.ndim = t.shape.len() as u8;
            d.flags = t.partial as u8;
            for (k, c) in t.codecs.iter().enumerate() {
                d.codecs[k] = *c as u8;
            }
            d.shape[..t.shape.len()].copy_from_slice(&t.shape);
            d.offset = at;
            d.len = t.len;
            ranges.push(at as usize..(at + t.len) as usize);
            at = (at + t.len).div_ceil(8) * 8;
        }
        base.payload_len = ranges.last().map_or(0, |r| r.end as u64);
        if base.payload_len > MAX_PAYLOAD_BYTES {
            return Err(WireError::Oversized {
                len: base.payload_len,
                max: MAX_PAYLOAD_BYTES,
            });
        }
        Ok(PayloadLayout { header: base, ranges })
    }

    /// Total payload bytes.
    pub fn payload_len(&self) -> usize {
        self.header.payload_len as usize
    }
}

/// Checks every field and length of a message before use (its structure;
/// its authenticity is `auth::Verifier`'s). `expected_run` rejects messages
/// of other runs when given.
pub fn validate(header: &Header, payload: &[u8], expected_run: Option<u64>) -> Result<(), WireError> {
    if header.magic != MAGIC {
        return Err(WireError::BadMagic { found: header.magic });
    }
    if header.version != VERSION {
        return Err(WireError::UnsupportedVersion {
            found: header.version,
            supported: VERSION,
        });
    }
    if header._pad0 != 0 {
        return Err(WireError::NonZeroPadding);
    }
    if let Some(run) = expected_run
        && header.run_id != run
    {
        return Err(WireError::WrongRun {
            found: header.run_id,
            expected: run,
        });
    }
    if header.modality & !modality::ALL != 0 {
        return Err(WireError::UnknownModality { bits: header.modality });
    }
    if header.camera_count as usize > MAX_CAMERAS {
        return Err(WireError::TooMany {
            what: "camera",
            count: header.camera_count,
            max: MAX_CAMERAS,
        });
    }
    if header.tensor_count as usize > MAX_TENSORS {
        return Err(WireError::TooMany {
            what: "tensor",
            count: header.tensor_count,
            max: MAX_TENSORS,
        });
    }
    if header.payload_len > MAX_PAYLOAD_BYTES {
        return Err(WireError::Oversized {
            len: header.payload_len,
            max: MAX_PAYLOAD_BYTES,
        });
    }
    if header.payload_len != payload.len() as u64 {
        return Err(WireError::LengthMismatch {
            header: header.payload_len,
            actual: payload.len() as u64,
        });
    }
    if !header.pose.is_valid() {
        return Err(WireError::BadPose);
    }
    for (index, c) in header.cameras().iter().enumerate() {
        let bad = |reason| WireError::BadCamera { index, reason };
        if c.width == 0 || c.height == 0 || c.width > 16384 || c.height > 16384 {
            return Err(bad("image size must be 1..=16384 pixels"));
        }
        if !c.intrinsics.iter().all(|v| v.is_finite()) || c.intrinsics[0] <= 0.0 || c.intrinsics[1] <= 0.0 {
            return Err(bad("intrinsics must be finite with positive focal lengths"));
        }
        if !c.optical_to_agent.is_valid() {
            return Err(bad("extrinsics are not finite or not a unit quaternion"));
        }
    }
    let mut prev_end = 0u64;
    for (index, t) in header.tensors().iter().enumerate() {
        validate_tensor(t, payload.len() as u64, prev_end).map_err(|reason| WireError::BadTensor { index, reason })?;
        prev_end = t.offset + t.len;
    }
    let unused_clean = header.tensors[header.tensors().len()..]
        .iter()
        .all(|t| *t == TensorDesc::EMPTY)
        && header.cameras[header.cameras().len()..]
            .iter()
            .all(|c| *c == CameraCalib::EMPTY);
    if !unused_clean || header.reserved.iter().any(|&b| b != 0) {
        return Err(WireError::NonZeroPadding);
    }
    Ok(())
}

fn validate_tensor(t: &TensorDesc, payload_len: u64, prev_end: u64) -> Result<(), String> {
    let name = t.name_str().ok_or("name is not UTF-8")?;
    if name.is_empty() || t.name[name.len()..].iter().any(|&b| b != 0) {
        return Err("name must be non-empty and NUL-padded".into());
    }
    let dtype = DType::from_u8(t.dtype).ok_or_else(|| format!("{name}: unknown dtype {}", t.dtype))?;
    if !(1..=4).contains(&t.ndim) {
        return Err(format!("{name}: ndim {} not in 1..=4", t.ndim));
    }
    if t._pad != 0 || t.flags & !1 != 0 {
        return Err(format!("{name}: unknown flags or non-zero padding"));
    }
    let nd = t.ndim as usize;
    if t.shape[..nd].contains(&0) || t.shape[nd..].iter().any(|&d| d != 0) {
        return Err(format!("{name}: shape {:?} has zero or stray dimensions", t.shape));
    }
    let ids = t.codec_ids();
    if t.codecs[ids.len()..].iter().any(|&c| c != 0) {
        return Err(format!("{name}: codec chain has a gap"));
    }
    if let Some(bad) = ids.iter().find(|&&c| CodecId::from_u8(c).is_none()) {
        return Err(format!("{name}: unknown codec {bad}"));
    }
    let end = t
        .offset
        .checked_add(t.len)
        .ok_or_else(|| format!("{name}: byte range overflows"))?;
    if t.offset < prev_end || end > payload_len {
        return Err(format!(
            "{name}: byte range {}..{end} overlaps another tensor or leaves the payload",
            t.offset
        ));
    }
    let elements = t.shape[..nd].iter().try_fold(1u64, |acc, &d| acc.checked_mul(d as u64));
    let raw = elements
        .and_then(|e| e.checked_mul(dtype.size()))
        .ok_or_else(|| format!("{name}: shape overflows"))?;
    if ids.is_empty() && t.flags & 1 == 0 && t.len != raw {
        return Err(format!(
            "{name}: {} bytes for {raw} bytes of raw {dtype:?} elements",
            t.len
        ));
    }
    Ok(())
}

/// An owned, validated message.
#[derive(Debug, Clone, PartialEq)]
pub struct Message {
    pub header: Header,
    pub payload: Vec<u8>,
}

impl Message {
    /// Builds a message from tensors given as bytes (unsealed: its
    /// publisher numbers it and computes its MAC).
    pub fn build(base: Header, modality: u32, tensors: &[(TensorSpec, &[u8])]) -> Result<Message, WireError> {
        let specs: Vec<TensorSpec> = tensors.iter().map(|(s, _)| s.clone()).collect();
        let layout = PayloadLayout::new(base, modality, &specs)?;
        let mut payload = vec![0u8; layout.payload_len()];
        for ((spec, bytes), range) in tensors.iter().zip(&layout.ranges) {
            if bytes.len() as u64 != spec.len {
                return Err(WireError::BadTensor {
                    index: 0,
                    reason: format!("{}: spec says {} bytes, {} given", spec.name, spec.len, bytes.len()),
                });
            }
            payload[range.clone()].copy_from_slice(bytes);
        }
        Ok(Message {
            header: layout.header,
            payload,
        })
    }

    /// Parses and validates the framed form (header bytes, then payload).
    pub fn decode(bytes: &[u8], expected_run: Option<u64>) -> Result<Message, WireError> {
        let (header, payload) = decode_frame(bytes)?;
        validate(&header, payload, expected_run)?;
        Ok(Message {
            header,
            payload: payload.to_vec(),
        })
    }

    /// The framed form: header bytes followed by the payload.
    pub fn encode(&self) -> Vec<u8> {
        encode_frame(&self.header, &self.payload)
    }

    /// The first tensor called `name`, with its bytes.
    pub fn tensor(&self, name: &str) -> Option<(&TensorDesc, &[u8])> {
        self.header
            .tensors()
            .iter()
            .find(|t| t.name_str() == Some(name))
            .map(|t| (t, &self.payload[t.offset as usize..(t.offset + t.len) as usize]))
    }
}

/// Header bytes followed by the payload.
pub fn encode_frame(header: &Header, payload: &[u8]) -> Vec<u8> {
    let mut out = Vec::with_capacity(HEADER_BYTES + payload.len());
    out.extend_from_slice(&header.to_bytes());
    out.extend_from_slice(payload);
    out
}

/// Splits framed bytes into header and payload (not yet validated).
pub fn decode_frame(bytes: &[u8]) -> Result<(Header, &[u8]), WireError> {
    let head: &[u8; HEADER_BYTES] =
        bytes
            .get(..HEADER_BYTES)
            .and_then(|h| h.try_into().ok())
            .ok_or(WireError::Truncated {
                got: bytes.len(),
                need: HEADER_BYTES,
            })?;
    Ok((Header::from_bytes(head), &bytes[HEADER_BYTES..]))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    const POSE: [f64; 7] = [10.0, -2.0, 0.0, 0.0, 0.0, 0.0, 1.0];

    fn sample() -> Message {
        let mut base = Header::new(42, 1, 7, 700_000, POSE);
        base.camera_count = 1;
        base.cameras[0] = CameraCalib {
            width: 320,
            height: 240,
            intrinsics: [160.0, 160.0, 160.0, 120.0],
            optical_to_agent: crate::Pose([1.0, 0.0, 1.6, 0.5, -0.5, 0.5, -0.5]),
        };
        let bev: Vec<u8> = (0..2 * 4 * 8).flat_map(|i| (i as f32 * 0.5).to_le_bytes()).collect();
        let pts: Vec<u8> = (0..3 * 4).flat_map(|i| (i as f32).to_le_bytes()).collect();
        Message::build(
            base,
            modality::LIDAR_BEV | modality::RAW_POINTS,
            &[
                (TensorSpec::raw("bev", DType::F32, &[2, 4, 8]), &bev),
                (TensorSpec::raw("points", DType::F32, &[3, 4]), &pts),
            ],
        )
        .unwrap()
    }

    #[test]
    fn valid_message_round_trips() {
        let m = sample();
        let back = Message::decode(&m.encode(), Some(42)).unwrap();
        assert_eq!(back, m);
        let (desc, bytes) = back.tensor("points").unwrap();
        assert_eq!(desc.dims(), &[3, 4]);
        assert_eq!(f32::from_le_bytes(bytes[4..8].try_into().unwrap()), 1.0);
        assert_eq!(back.tensor("bev").unwrap().0.offset, 0);
        assert_eq!(back.tensor("points").unwrap().0.offset, 256);
    }

    #[test]
    fn each_defect_gives_its_error() {
        let m = sample();
        let bytes = m.encode();
        assert!(matches!(
            Message::decode(&bytes[..100], None),
            Err(WireError::Truncated { .. })
        ));
        assert!(matches!(
            Message::decode(&bytes[..bytes.len() - 1], None),
            Err(WireError::LengthMismatch { .. })
        ));
        let mut longer = bytes.clone();
        longer.push(0);
        assert!(matches!(
            Message::decode(&longer, None),
            Err(WireError::LengthMismatch { .. })
        ));
        assert!(matches!(
            Message::decode(&bytes, Some(43)),
            Err(WireError::WrongRun { .. })
        ));
        let tamper = |f: &dyn Fn(&mut Header)| {
            let mut h = m.header;
            f(&mut h);
            validate(&h, &m.payload, None)
        };
        assert!(matches!(
            tamper(&|h| h.magic = *b"XXXX"),
            Err(WireError::BadMagic { .. })
        ));
        assert!(matches!(
            tamper(&|h| h.version = 9),
            Err(WireError::UnsupportedVersion { found: 9, .. })
        ));
        assert!(matches!(
            tamper(&|h| h.tensor_count = 9),
            Err(WireError::TooMany { .. })
        ));
        assert!(matches!(tamper(&|h| h.pose.0[6] = 2.0), Err(WireError::BadPose)));
        assert!(matches!(
            tamper(&|h| h.cameras[0].width = 0),
            Err(WireError::BadCamera { index: 0, .. })
        ));
        assert!(matches!(
            tamper(&|h| h.tensors[1].len = 1 << 40),
            Err(WireError::BadTensor { index: 1, .. })
        ));
        assert!(matches!(
            tamper(&|h| h.tensors[0].dtype = 77),
            Err(WireError::BadTensor { index: 0, .. })
        ));
        assert!(matches!(
            tamper(&|h| h.tensors[0].shape[1] = 5),
            Err(WireError::BadTensor { index: 0, .. })
        ));
        assert!(matches!(
            tamper(&|h| h.tensors[0].codecs = [3, 0, 4, 0]),
            Err(WireError::BadTensor { .. })
        ));
        assert!(matches!(
            tamper(&|h| h.payload_len = u64::MAX),
            Err(WireError::Oversized { .. })
        ));
        assert!(matches!(tamper(&|h| h.reserved[7] = 1), Err(WireError::NonZeroPadding)));
    }

    #[test]
    fn random_and_mutated_bytes_are_rejected_without_panic() {
        use crate::auth::{RunSecret, Sealer, Stream, Verifier};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2024);
        let key = RunSecret::from_bytes([3; 32]).stream_key(42, Stream::Agent(1));
        let mut good = sample();
        Sealer::new(key.clone()).seal(&mut good.header, &good.payload);
        let good = good.encode();
        for case in 0..4000 {
            let bytes: Vec<u8> = match case % 4 {
                // Pure noise of random length.
                0 => (0..rng.random_range(0..3000)).map(|_| rng.random()).collect(),
                // A valid message with a few bytes flipped.
                1 => {
                    let mut b = good.clone();
                    for _ in 0..rng.random_range(1..4) {
                        let i = rng.random_range(0..b.len());
                        b[i] ^= rng.random_range(1..=255u8);
                    }
                    b
                }
                // Truncated at a random point.
                2 => good[..rng.random_range(0..good.len())].to_vec(),
                // Right magic and version, noise elsewhere.
                _ => {
                    let mut b: Vec<u8> = (0..good.len()).map(|_| rng.random()).collect();
                    b[..8].copy_from_slice(&good[..8]);
                    b
                }
            };
            // Every case is rejected by the MAC or by the format, never accepted, never a panic.
            let mut verifier = Verifier::new(Stream::Agent(1), key.clone(), 42);
            let verdict = decode_frame(&bytes).map(|(h, p)| verifier.check(&h, p));
            assert!(!matches!(verdict, Ok(Ok(()))), "case {case} accepted");
            let _ = Message::decode(&bytes, None);
        }
    }
}
