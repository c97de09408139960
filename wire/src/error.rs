//! Why a message was rejected.

/// A message failed validation. Every variant names what was wrong, so the
/// ledger can record the reason for a "rejected" fate.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum WireError {
    #[error("truncated: {got} bytes, need at least {need}")]
    Truncated { got: usize, need: usize },
    #[error("bad magic {found:02x?}")]
    BadMagic { found: [u8; 4] },
    #[error("unsupported wire version {found} (this build speaks {supported})")]
    UnsupportedVersion { found: u16, supported: u16 },
    #[error("message of run {found:#x}, expected run {expected:#x}")]
    WrongRun { found: u64, expected: u64 },
    #[error("unknown modality bits {bits:#x}")]
    UnknownModality { bits: u32 },
    #[error("{what} count {count} exceeds {max}")]
    TooMany { what: &'static str, count: u32, max: usize },
    #[error("payload length {header} in header but {actual} bytes present")]
    LengthMismatch { header: u64, actual: u64 },
    #[error("payload of {len} bytes exceeds the {max}-byte limit")]
    Oversized { len: u64, max: u64 },
    #[error("sender pose is not finite or its rotation is not a unit quaternion")]
    BadPose,
    #[error("camera {index}: {reason}")]
    BadCamera { index: usize, reason: &'static str },
    #[error("tensor {index}: {reason}")]
    BadTensor { index: usize, reason: String },
    #[error("padding bytes are not zero")]
    NonZeroPadding,
}
