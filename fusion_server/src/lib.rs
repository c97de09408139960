//! The `v2x-fusion` process's logic: assembles each frame from every
//! sender's fate and hands complete frames to the architecture (filled by the
//! RG-Attn issue) and the evaluation.

pub mod assembler;
