//! A seeded generator of hostile messages for `v2x fuzz`.
//!
//! Random bytes rarely get past a MAC, so most cases here are made the
//! other way round: structurally plausible messages that lie in one place
//! (a tensor's dtype or rank, a shape whose size overflows, a codec chain
//! that lies about sizes, a truncated compressed stream, too many tensors,
//! a frame far in the future, a sender that is not the topic's, values that
//! are not finite, camera calibration that does not match the features),
//! sealed with the stream's real key: the fuzzer holds it, as an agent
//! process of the run would. A share of the cases stays random bytes and
//! flipped bytes, which the MAC must turn away.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use wire::auth::{Sealer, StreamKey};
use wire::{CameraCalib, CodecId, DType, Header, MAX_TENSORS, PayloadLayout, Pose, TensorSpec};

/// Tensor names a receiver acts on (and one it does not know).
const NAMES: [&str; 8] = [
    "bev",
    "points",
    "boxes",
    "bev_features",
    "bev_cells",
    "camera_features",
    "mask",
    "junk",
];

/// What kind of lie a case tells.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Kind {
    RandomBytes,
    FlippedBytes,
    WrongDtype,
    WrongRank,
    OverflowingShape,
    LyingCodecs,
    TruncatedStream,
    TooManyTensors,
    FarFrame,
    WrongSender,
    NonFinite,
    CameraMismatch,
    TrueShapes,
}

impl Kind {
    const ALL: [Kind; 13] = [
        Kind::RandomBytes,
        Kind::FlippedBytes,
        Kind::WrongDtype,
        Kind::WrongRank,
        Kind::OverflowingShape,
        Kind::LyingCodecs,
        Kind::TruncatedStream,
        Kind::TooManyTensors,
        Kind::FarFrame,
        Kind::WrongSender,
        Kind::NonFinite,
        Kind::CameraMismatch,
        Kind::TrueShapes,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Kind::RandomBytes => "random bytes",
            Kind::FlippedBytes => "flipped bytes",
            Kind::WrongDtype => "wrong dtype",
            Kind::WrongRank => "wrong rank",
            Kind::OverflowingShape => "overflowing shape",
            Kind::LyingCodecs => "lying codecs",
            Kind::TruncatedStream => "truncated stream",
            Kind::TooManyTensors => "too many tensors",
            Kind::FarFrame => "far frame",
            Kind::WrongSender => "wrong sender",
            Kind::NonFinite => "non-finite values",
            Kind::CameraMismatch => "camera mismatch",
            Kind::TrueShapes => "true shapes",
        }
    }
}

/// The shapes the run's model really takes, so some cases reach the network.
#[derive(Debug, Clone)]
pub struct TrueShapes {
    /// [C, H, W] of the level-0 map.
    pub bev_features: [u32; 3],
    /// [C2, H2, W2] of one camera's features.
    pub camera: [u32; 3],
}

/// One hostile message, sealed, with the stream it is sent on.
pub struct Case {
    pub kind: Kind,
    /// The agent whose topic it is sent on.
    pub stream_agent: u32,
    pub header: Header,
    pub payload: Vec<u8>,
}

/// The generator: one seeded stream of cases.
pub struct Hostile {
    rng: ChaCha8Rng,
    run_id: u64,
    agents: u32,
    shapes: TrueShapes,
}

impl Hostile {
    pub fn new(seed: u64, run_id: u64, agents: u32, shapes: TrueShapes) -> Hostile {
        Hostile {
            rng: ChaCha8Rng::seed_from_u64(seed),
            run_id,
            agents: agents.max(1),
            shapes,
        }
    }

    /// The next case, sealed with `keys[agent]` (the key of the topic it goes on).
    pub fn case(&mut self, sealers: &mut [Sealer], wrong_key: &StreamKey) -> Case {
        let kind = Kind::ALL[self.rng.random_range(0..Kind::ALL.len())];
        let agent = self.rng.random_range(0..self.agents);
        if kind == Kind::RandomBytes {
            let len = self.rng.random_range(0..4096);
            let bytes: Vec<u8> = (0..len).map(|_| self.rng.random()).collect();
            let (header, payload) = match wire::decode_frame(&bytes) {
                Ok((h, p)) => (h, p.to_vec()),
                Err(_) => (Header::default(), bytes),
            };
            return Case {
                kind,
                stream_agent: agent,
                header,
                payload,
            };
        }
        let (mut header, payload) = self.plausible(kind, agent);
        if kind == Kind::FlippedBytes || self.rng.random_bool(0.02) {
            // Sealed under a key that is not the topic's, or sealed and then changed.
            let mut other = Sealer::new(wrong_key.clone());
            other.seal(&mut header, &payload);
        } else {
            sealers[agent as usize].seal(&mut header, &payload);
        }
        let mut payload = payload;
        if kind == Kind::FlippedBytes && !payload.is_empty() {
            let i = self.rng.random_range(0..payload.len());
            payload[i] ^= self.rng.random_range(1..=255u8);
        }
        Case {
            kind,
            stream_agent: agent,
            header,
            payload,
        }
    }

    fn f32s(&mut self, n: usize, wild: bool) -> Vec<u8> {
        const WILD: [f32; 7] = [f32::NAN, f32::INFINITY, f32::NEG_INFINITY, f32::MAX, -1e30, 1e-42, 0.0];
        (0..n)
            .flat_map(|_| {
                let v = if wild && self.rng.random_bool(0.5) {
                    WILD[self.rng.random_range(0..WILD.len())]
                } else {
                    self.rng.random_range(-80.0..80.0f32)
                };
                v.to_le_bytes()
            })
            .collect()
    }

    /// A shape the receiver expects for `name`, with small sizes.
    fn shape_of(&mut self, name: &str) -> Vec<u32> {
        let n = self.rng.random_range(1..64);
        match name {
            "points" => vec![n, 4],
            "boxes" => vec![n.min(8), 8],
            "bev" => vec![2, 64, 128],
            // Dense [C, H, W], or the values of a sparse map [C, k].
            "bev_features" if self.rng.random_bool(0.25) => vec![self.rng.random_range(1..8), n],
            "bev_features" => vec![self.rng.random_range(1..8), n, self.rng.random_range(1..16)],
            "camera_features" => vec![1, self.rng.random_range(1..8), 4, n],
            _ => vec![n],
        }
    }

    /// An honest encoding of `raw` through a random valid chain.
    fn encode(&mut self, raw: &[u8], dtype: DType, shape: &[u32]) -> (Vec<CodecId>, Vec<u8>) {
        let mut stages = Vec::new();
        if dtype == DType::F32 && self.rng.random_bool(0.3) {
            stages.push(if self.rng.random_bool(0.5) {
                CodecId::Int8
            } else {
                CodecId::F16
            });
        }
        if self.rng.random_bool(0.6) {
            stages.push(if self.rng.random_bool(0.5) {
                CodecId::Lz4
            } else {
                CodecId::Zlib
            });
        }
        let chain = wire::codec::Chain {
            stages: stages.clone(),
            zlib_level: 1,
        };
        match chain.encode(raw, dtype, shape) {
            Ok(bytes) => (stages, bytes),
            // f16 out of range (wild values): sent raw instead.
            Err(_) => (Vec::new(), raw.to_vec()),
        }
    }

    /// A plausible message of `agent` that lies the way `kind` says.
    fn plausible(&mut self, kind: Kind, agent: u32) -> (Header, Vec<u8>) {
        let frame = self.rng.random_range(0..100_000u64);
        let mut base = Header::new(
            self.run_id,
            agent,
            frame,
            frame * 100_000,
            Pose::from_parts(
                [
                    self.rng.random_range(-50.0..50.0),
                    self.rng.random_range(-50.0..50.0),
                    0.0,
                ],
                &nalgebra::UnitQuaternion::from_euler_angles(0.0, 0.0, self.rng.random_range(-3.0..3.0)),
            ),
        );
        let cameras = self.rng.random_range(0..3u32);
        base.camera_count = cameras;
        for c in base.cameras.iter_mut().take(cameras as usize) {
            *c = CameraCalib {
                width: 320,
                height: 240,
                intrinsics: [160.0, 160.0, 160.0, 120.0],
                optical_to_agent: Pose([1.0, 0.0, 1.6, 0.5, -0.5, 0.5, -0.5]),
            };
        }
        let count = match kind {
            Kind::TooManyTensors => MAX_TENSORS,
            _ => self.rng.random_range(1..4),
        };
        let mut parts: Vec<(TensorSpec, Vec<u8>)> = Vec::new();
        for k in 0..count {
            let name = if kind == Kind::TooManyTensors {
                NAMES[k % NAMES.len()]
            } else {
                NAMES[self.rng.random_range(0..NAMES.len() - 2)]
            };
            let mut shape = self.shape_of(name);
            if kind == Kind::TrueShapes {
                let s = &self.shapes;
                match name {
                    "bev_features" if shape.len() == 2 => shape[0] = s.bev_features[0],
                    "bev_features" => shape = s.bev_features.to_vec(),
                    "camera_features" => shape = vec![cameras.max(1), s.camera[0], s.camera[1], s.camera[2]],
                    _ => {}
                }
            }
            if kind == Kind::WrongRank {
                let rank = self.rng.random_range(1..=4);
                shape = (0..rank).map(|_| self.rng.random_range(1..40)).collect();
            }
            let mut dtype = if name == "bev_cells" { DType::U32 } else { DType::F32 };
            if kind == Kind::WrongDtype {
                dtype = [DType::F16, DType::I8, DType::U8, DType::U32][self.rng.random_range(0..4)];
            }
            let elements: usize = shape.iter().map(|&d| d as usize).product();
            let raw = if name == "bev_cells" && dtype == DType::U32 && shape.len() == 1 {
                // Cell indices of the true grid, mostly increasing (a lie now and then).
                let grid = self.shapes.bev_features[1] * self.shapes.bev_features[2];
                let mut cells: Vec<u32> = (0..elements)
                    .map(|_| self.rng.random_range(0..grid.max(1) + 2))
                    .collect();
                if self.rng.random_bool(0.8) {
                    cells.sort_unstable();
                    cells.dedup();
                    cells.resize(elements, grid);
                }
                cells.iter().flat_map(|c| c.to_le_bytes()).collect()
            } else if dtype == DType::F32 {
                let wild = kind == Kind::NonFinite;
                if kind == Kind::TrueShapes && self.rng.random_bool(0.5) {
                    vec![0u8; elements * 4]
                } else {
                    self.f32s(elements, wild)
                }
            } else {
                (0..elements * dtype.size() as usize)
                    .map(|_| self.rng.random())
                    .collect()
            };
            let (mut codecs, mut bytes) = self.encode(&raw, dtype, &shape);
            match kind {
                Kind::OverflowingShape => {
                    // The bytes of a small tensor under a shape of billions of elements.
                    shape = (0..self.rng.random_range(2..=4))
                        .map(|_| self.rng.random_range(1 << 16..=u32::MAX))
                        .collect();
                    if codecs.is_empty() {
                        codecs.push(CodecId::Lz4);
                    }
                }
                Kind::LyingCodecs => {
                    let all = [
                        CodecId::F16,
                        CodecId::Int8,
                        CodecId::Lz4,
                        CodecId::Zlib,
                        CodecId::Autoencoder,
                    ];
                    codecs = (0..self.rng.random_range(1..=4))
                        .map(|_| all[self.rng.random_range(0..all.len())])
                        .collect();
                    if self.rng.random_bool(0.5) && bytes.len() >= 4 {
                        // An lz4 size prefix that claims far more.
                        bytes[..4].copy_from_slice(&self.rng.random::<u32>().to_le_bytes());
                    }
                }
                Kind::TruncatedStream if !bytes.is_empty() => {
                    let keep = self.rng.random_range(0..bytes.len());
                    bytes.truncate(keep);
                    if codecs.is_empty() {
                        codecs.push(CodecId::Zlib);
                    }
                }
                _ => {}
            }
            let partial = self.rng.random_bool(0.05);
            let spec = TensorSpec {
                name: name.to_string(),
                dtype,
                shape,
                codecs,
                len: bytes.len() as u64,
                partial,
            };
            parts.push((spec, bytes));
        }
        match kind {
            Kind::FarFrame => {
                base.frame = [u64::MAX, u64::MAX / 2, 1 << 40, 10_000][self.rng.random_range(0..4)];
                base.capture_time_us = self.rng.random();
            }
            Kind::WrongSender => base.sender = self.rng.random_range(0..u32::MAX),
            Kind::CameraMismatch => {
                base.camera_count = self.rng.random_range(0..=wire::MAX_CAMERAS as u32);
                for c in base.cameras.iter_mut().take(base.camera_count as usize) {
                    *c = CameraCalib {
                        width: self.rng.random_range(1..20_000),
                        height: self.rng.random_range(1..20_000),
                        intrinsics: [
                            self.rng.random_range(0.001..1e6),
                            1.0,
                            f64::from(self.rng.random::<f32>()),
                            0.0,
                        ],
                        optical_to_agent: Pose([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]),
                    };
                }
            }
            _ => {}
        }
        let modality: u32 = self.rng.random_range(0..=wire::modality::ALL);
        let specs: Vec<TensorSpec> = parts.iter().map(|(s, _)| s.clone()).collect();
        match PayloadLayout::new(base, modality, &specs) {
            Ok(layout) => {
                let mut payload = vec![0u8; layout.payload_len()];
                for ((_, bytes), range) in parts.iter().zip(&layout.ranges) {
                    payload[range.clone()].copy_from_slice(bytes);
                }
                (layout.header, payload)
            }
            // A lie the layout itself refuses (a name too long): the header as it stands.
            Err(_) => (base, Vec::new()),
        }
    }
}
