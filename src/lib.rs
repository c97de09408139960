//! The `v2x` command-line orchestrator's logic; `main.rs` only parses
//! arguments and calls into here.

pub mod commands;
pub mod frame_range;
pub mod fuzz;
pub mod generated_blocks;
pub mod processes;
pub mod topology;

/// Every binary of the package (the `v2x` CLI and the processes it spawns)
/// allocates through mimalloc, which serves the models' large short-lived
/// tensors from reused memory more often than glibc's allocator does
/// (docs/benchmarks.md); every binary of the package first calls
/// [`perception::allocator::keep_freed_memory`] so that it keeps that memory.
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;
