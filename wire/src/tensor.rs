//! Element types and codec identifiers as they appear in tensor descriptors.

/// Element type of a decoded tensor.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum DType {
    F32 = 1,
    F16 = 2,
    I8 = 3,
    U8 = 4,
    U32 = 5,
}

impl DType {
    /// Parses the descriptor byte.
    pub fn from_u8(v: u8) -> Option<DType> {
        Some(match v {
            1 => DType::F32,
            2 => DType::F16,
            3 => DType::I8,
            4 => DType::U8,
            5 => DType::U32,
            _ => return None,
        })
    }

    /// Bytes per element.
    pub fn size(self) -> u64 {
        match self {
            DType::F32 | DType::U32 => 4,
            DType::F16 => 2,
            DType::I8 | DType::U8 => 1,
        }
    }
}

/// One codec stage: its id in tensor descriptors (part of the wire format;
/// never renumber) and its name in scenario files (`codec = ["int8", "lz4"]`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
#[repr(u8)]
pub enum CodecId {
    /// f32 -> IEEE half precision.
    F16 = 1,
    /// f32 -> int8 with one scale per channel (first dimension).
    Int8 = 2,
    /// LZ4 block compression (lossless).
    Lz4 = 3,
    /// zlib / DEFLATE (lossless).
    Zlib = 4,
    /// The model's learned channel autoencoder (runs at the sender, see `agent::encoder`).
    Autoencoder = 5,
}

impl CodecId {
    pub fn from_u8(v: u8) -> Option<CodecId> {
        Some(match v {
            1 => CodecId::F16,
            2 => CodecId::Int8,
            3 => CodecId::Lz4,
            4 => CodecId::Zlib,
            5 => CodecId::Autoencoder,
            _ => return None,
        })
    }

    /// Whether the stage changes values (quantisation, the learned codec)
    /// rather than only their encoding.
    pub fn is_lossy(self) -> bool {
        matches!(self, CodecId::F16 | CodecId::Int8 | CodecId::Autoencoder)
    }

    /// The name scenario files and reports use.
    pub fn name(self) -> &'static str {
        match self {
            CodecId::F16 => "f16",
            CodecId::Int8 => "int8",
            CodecId::Lz4 => "lz4",
            CodecId::Zlib => "zlib",
            CodecId::Autoencoder => "autoencoder",
        }
    }
}
