//! The `v2x-fusion` process: assembles each frame from every sender's fate, runs
//! the cooperative architecture and scores it against regenerated ground truth.
//! Filled by the communication and RG-Attn issues.
