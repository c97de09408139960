//! The `v2x-fusion` process's logic: assembles each frame from every
//! sender's fate and hands complete frames to the architecture (filled by the
//! RG-Attn issue) and the evaluation (`detection`: the detector the scenario
//! names, run on what arrived and scored against ground truth).

pub mod assembler;
pub mod detection;
pub mod received;
