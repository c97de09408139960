//! The `v2x` command-line orchestrator's logic; `main.rs` only parses
//! arguments and calls into here.

pub mod commands;
pub mod frame_range;
pub mod processes;
pub mod topology;
