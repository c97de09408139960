//! The wire format every process speaks: a validated `#[repr(C)]` header
//! plus a byte slice. The same bytes travel over iceoryx2 (zero-copy, the
//! header as user header and the payload written into a loaned sample) and
//! zenoh (header bytes followed by the payload). Every message is
//! authenticated (`auth`: a keyed MAC per stream, a replay window), and
//! every receiver checks it before it trusts: a malformed message is a typed [`WireError`], never a
//! panic. Tensor codecs (`codec`: f16, int8, lz4, zlib) are part of the format:
//! the channel applies a link's chain, a budget-aware sender its own lossy
//! stage, the receiver decodes either. This crate is the format only; the `transport` crate moves the
//! bytes, so the sans-IO crates build without iceoryx2 or zenoh.

pub mod auth;
pub mod codec;
pub mod control;
mod error;
mod header;
mod message;
mod pose;
pub mod report;
pub mod sparse;
mod tensor;

pub use error::WireError;
pub use header::*;
pub use message::*;
pub use pose::Pose;
pub use tensor::{CodecId, DType};
