//! The fixed-size message header.
//!
//! `Header` is `#[repr(C)]` with explicit padding fields, so it can travel as
//! an iceoryx2 user header in shared memory unchanged (the `transport` crate
//! marks it so), and its little-endian
//! byte form (`to_bytes` / `from_bytes`) is fully defined for zenoh and for
//! recordings. The header describes the byte slice that follows it: the
//! sender, the frame, the sender's pose, camera calibration and up to
//! [`MAX_TENSORS`] tensors with dtype, shape, codec chain and byte range.

use crate::pose::Pose;

/// First bytes of every message.
pub const MAGIC: [u8; 4] = *b"V2XW";
/// Wire format version; bumped on any layout change (2: the keyed MAC and
/// sequence number replace the unkeyed checksum).
pub const VERSION: u16 = 2;
/// Cameras a header can describe (7: the eighth slot's bytes went to the
/// MAC and sequence number, so the header and every size on the air kept
/// their length).
pub const MAX_CAMERAS: usize = 7;
/// Tensors a message can carry.
pub const MAX_TENSORS: usize = 8;
/// Bytes of a tensor name (UTF-8, NUL-padded).
pub const TENSOR_NAME_LEN: usize = 16;
/// Codec stages a tensor can go through.
pub const MAX_CODECS: usize = 4;
/// Size of the header's byte form.
pub const HEADER_BYTES: usize = 1336;
/// Bytes of the message authentication code.
pub const MAC_BYTES: usize = 16;
/// Reserved header bytes (zero), for later fields.
pub const RESERVED_BYTES: usize = 80;

/// Modality flags: what kinds of payload a message carries.
pub mod modality {
    /// Raw LiDAR points (early fusion).
    pub const RAW_POINTS: u32 = 1 << 0;
    /// LiDAR BEV feature tensor (intermediate fusion).
    pub const LIDAR_BEV: u32 = 1 << 1;
    /// Camera feature tensors.
    pub const CAMERA_FEATURES: u32 = 1 << 2;
    /// Detected boxes (late fusion).
    pub const BOXES: u32 = 1 << 3;
    /// Every defined flag.
    pub const ALL: u32 = RAW_POINTS | LIDAR_BEV | CAMERA_FEATURES | BOXES;
}

/// Calibration of one camera of the sender.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
#[repr(C)]
pub struct CameraCalib {
    pub width: u32,
    pub height: u32,
    /// fx, fy, cx, cy in pixels.
    pub intrinsics: [f64; 4],
    /// Optical frame (OpenCV) -> agent frame.
    pub optical_to_agent: Pose,
}

/// Description of one tensor in the payload.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
#[repr(C)]
pub struct TensorDesc {
    /// UTF-8 name, NUL-padded (e.g. "bev", "points", "cam0").
    pub name: [u8; TENSOR_NAME_LEN],
    /// Element type after decoding (`DType` as u8).
    pub dtype: u8,
    /// Number of used `shape` entries, 1..=4.
    pub ndim: u8,
    /// Bit 0: some fragments were lost and the tensor is partial (a mask follows the data).
    pub flags: u8,
    pub _pad: u8,
    /// Codec chain applied by the sender, first stage first; 0 ends the chain.
    pub codecs: [u8; MAX_CODECS],
    pub shape: [u32; 4],
    /// Byte range in the payload.
    pub offset: u64,
    pub len: u64,
}

/// The message header.
#[derive(Debug, Clone, Copy, PartialEq)]
#[repr(C)]
pub struct Header {
    pub magic: [u8; 4],
    pub version: u16,
    pub _pad0: u16,
    /// `modality` flags.
    pub modality: u32,
    /// Sender's agent index in the scenario.
    pub sender: u32,
    /// Run this message belongs to (messages of other runs are rejected).
    pub run_id: u64,
    pub frame: u64,
    /// Capture time, microseconds since the run's frame 0.
    pub capture_time_us: u64,
    /// Sender agent frame -> world as sent.
    pub pose: Pose,
    pub camera_count: u32,
    pub tensor_count: u32,
    pub cameras: [CameraCalib; MAX_CAMERAS],
    pub tensors: [TensorDesc; MAX_TENSORS],
    /// Length of the payload byte slice.
    pub payload_len: u64,
    /// The publisher's sequence number on its stream (0, 1, 2, ...): the
    /// receiver's replay window rejects a number it has seen.
    pub seq: u64,
    /// Zero; room for later fields without changing the header's size.
    pub reserved: [u8; RESERVED_BYTES],
    /// Keyed BLAKE3 of the header bytes (with this field zero) followed by
    /// the payload, under the key of the publisher's stream (`auth`).
    pub mac: [u8; MAC_BYTES],
}

impl TensorDesc {
    /// An unused slot.
    pub const EMPTY: TensorDesc = TensorDesc {
        name: [0; TENSOR_NAME_LEN],
        dtype: 0,
        ndim: 0,
        flags: 0,
        _pad: 0,
        codecs: [0; MAX_CODECS],
        shape: [0; 4],
        offset: 0,
        len: 0,
    };

    /// The name as text (up to the first NUL), if valid UTF-8.
    pub fn name_str(&self) -> Option<&str> {
        let end = self.name.iter().position(|&b| b == 0).unwrap_or(TENSOR_NAME_LEN);
        std::str::from_utf8(&self.name[..end]).ok()
    }

    /// The used dimensions.
    pub fn dims(&self) -> &[u32] {
        &self.shape[..(self.ndim as usize).min(4)]
    }

    /// The codec ids of the chain, without the terminating zeros.
    pub fn codec_ids(&self) -> &[u8] {
        let n = self.codecs.iter().position(|&c| c == 0).unwrap_or(MAX_CODECS);
        &self.codecs[..n]
    }

    /// The codec stages of the chain, in order (ids this build does not
    /// know are left out; validation refuses them before anyone decodes).
    pub fn codec_stages(&self) -> Vec<crate::CodecId> {
        self.codec_ids()
            .iter()
            .filter_map(|&c| crate::CodecId::from_u8(c))
            .collect()
    }
}

impl CameraCalib {
    /// An unused slot.
    pub const EMPTY: CameraCalib = CameraCalib {
        width: 0,
        height: 0,
        intrinsics: [0.0; 4],
        optical_to_agent: Pose([0.0; 7]),
    };
}

impl Default for Header {
    /// All zero: not a valid message (no magic), what a receiver hands on
    /// for bytes too short to hold a header, so they are rejected.
    fn default() -> Header {
        Header {
            magic: [0; 4],
            version: 0,
            ..Header::new(0, 0, 0, 0, Pose::default())
        }
    }
}

impl Header {
    /// A header with no cameras and no tensors.
    pub fn new(run_id: u64, sender: u32, frame: u64, capture_time_us: u64, pose: impl Into<Pose>) -> Header {
        Header {
            magic: MAGIC,
            version: VERSION,
            _pad0: 0,
            modality: 0,
            sender,
            run_id,
            frame,
            capture_time_us,
            pose: pose.into(),
            camera_count: 0,
            tensor_count: 0,
            cameras: [CameraCalib::EMPTY; MAX_CAMERAS],
            tensors: [TensorDesc::EMPTY; MAX_TENSORS],
            payload_len: 0,
            seq: 0,
            reserved: [0; RESERVED_BYTES],
            mac: [0; MAC_BYTES],
        }
    }

    /// The used camera slots (clamped to the array).
    pub fn cameras(&self) -> &[CameraCalib] {
        &self.cameras[..(self.camera_count as usize).min(MAX_CAMERAS)]
    }

    /// The used tensor slots (clamped to the array).
    pub fn tensors(&self) -> &[TensorDesc] {
        &self.tensors[..(self.tensor_count as usize).min(MAX_TENSORS)]
    }

    /// Little-endian byte form, fields in declaration order.
    pub fn to_bytes(&self) -> [u8; HEADER_BYTES] {
        let mut w = Writer {
            buf: [0; HEADER_BYTES],
            at: 0,
        };
        w.bytes(&self.magic);
        w.bytes(&self.version.to_le_bytes());
        w.bytes(&self._pad0.to_le_bytes());
        w.u32(self.modality);
        w.u32(self.sender);
        w.u64(self.run_id);
        w.u64(self.frame);
        w.u64(self.capture_time_us);
        self.pose.0.iter().for_each(|&v| w.f64(v));
        w.u32(self.camera_count);
        w.u32(self.tensor_count);
        for c in &self.cameras {
            w.u32(c.width);
            w.u32(c.height);
            c.intrinsics.iter().for_each(|&v| w.f64(v));
            c.optical_to_agent.0.iter().for_each(|&v| w.f64(v));
        }
        for t in &self.tensors {
            w.bytes(&t.name);
            w.bytes(&[t.dtype, t.ndim, t.flags, t._pad]);
            w.bytes(&t.codecs);
            t.shape.iter().for_each(|&v| w.u32(v));
            w.u64(t.offset);
            w.u64(t.len);
        }
        w.u64(self.payload_len);
        w.u64(self.seq);
        w.bytes(&self.reserved);
        w.bytes(&self.mac);
        debug_assert_eq!(w.at, HEADER_BYTES);
        w.buf
    }

    /// Parses the byte form. Only the length is checked here; `validate`
    /// checks the contents.
    pub fn from_bytes(b: &[u8; HEADER_BYTES]) -> Header {
        let mut r = Reader { buf: b, at: 0 };
        let mut h = Header::new(0, 0, 0, 0, [0.0; 7]);
        h.magic = r.array();
        h.version = u16::from_le_bytes(r.array());
        h._pad0 = u16::from_le_bytes(r.array());
        h.modality = r.u32();
        h.sender = r.u32();
        h.run_id = r.u64();
        h.frame = r.u64();
        h.capture_time_us = r.u64();
        h.pose = Pose(std::array::from_fn(|_| r.f64()));
        h.camera_count = r.u32();
        h.tensor_count = r.u32();
        for c in h.cameras.iter_mut() {
            c.width = r.u32();
            c.height = r.u32();
            c.intrinsics = std::array::from_fn(|_| r.f64());
            c.optical_to_agent = Pose(std::array::from_fn(|_| r.f64()));
        }
        for t in h.tensors.iter_mut() {
            t.name = r.array();
            [t.dtype, t.ndim, t.flags, t._pad] = r.array();
            t.codecs = r.array();
            t.shape = std::array::from_fn(|_| r.u32());
            t.offset = r.u64();
            t.len = r.u64();
        }
        h.payload_len = r.u64();
        h.seq = r.u64();
        h.reserved = r.array();
        h.mac = r.array();
        h
    }
}

struct Writer {
    buf: [u8; HEADER_BYTES],
    at: usize,
}

impl Writer {
    fn bytes(&mut self, b: &[u8]) {
        self.buf[self.at..self.at + b.len()].copy_from_slice(b);
        self.at += b.len();
    }
    fn u32(&mut self, v: u32) {
        self.bytes(&v.to_le_bytes());
    }
    fn u64(&mut self, v: u64) {
        self.bytes(&v.to_le_bytes());
    }
    fn f64(&mut self, v: f64) {
        self.bytes(&v.to_le_bytes());
    }
}

struct Reader<'a> {
    buf: &'a [u8; HEADER_BYTES],
    at: usize,
}

impl Reader<'_> {
    fn array<const N: usize>(&mut self) -> [u8; N] {
        let a: [u8; N] = self.buf[self.at..self.at + N].try_into().expect("fixed layout");
        self.at += N;
        a
    }
    fn u32(&mut self) -> u32 {
        u32::from_le_bytes(self.array())
    }
    fn u64(&mut self) -> u64 {
        u64::from_le_bytes(self.array())
    }
    fn f64(&mut self) -> f64 {
        f64::from_le_bytes(self.array())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn byte_form_has_the_struct_size_and_round_trips() {
        assert_eq!(std::mem::size_of::<Header>(), HEADER_BYTES, "no hidden padding");
        assert_eq!(std::mem::size_of::<TensorDesc>(), 56);
        assert_eq!(std::mem::size_of::<CameraCalib>(), 96);
        let mut h = Header::new(7, 2, 99, 9_900_000, [1.0, 2.0, 0.0, 0.0, 0.0, 0.6, 0.8]);
        h.camera_count = 1;
        h.cameras[0] = CameraCalib {
            width: 320,
            height: 240,
            intrinsics: [160.0, 160.0, 160.0, 120.0],
            optical_to_agent: Pose([1.0, 0.0, 1.6, 0.5, -0.5, 0.5, -0.5]),
        };
        h.tensor_count = 1;
        h.tensors[0].name[..3].copy_from_slice(b"bev");
        h.tensors[0].shape = [2, 64, 128, 0];
        h.tensors[0].ndim = 3;
        h.seq = 0xDEAD_BEEF;
        h.mac[3] = 9;
        let back = Header::from_bytes(&h.to_bytes());
        assert_eq!(back, h);
        assert_eq!(back.tensors[0].name_str(), Some("bev"));
        assert_eq!(&h.to_bytes()[..4], b"V2XW");
    }
}
