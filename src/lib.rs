//! The `v2x` command-line orchestrator's logic; `main.rs` only parses
//! arguments and calls into here.

pub mod commands;
pub mod frame_range;
pub mod fuzz;
pub mod processes;
pub mod topology;

/// Every binary of the package (the `v2x` CLI and the processes it spawns)
/// allocates through mimalloc, which serves the models' large short-lived
/// tensors from reused memory more often than glibc's allocator does
/// (docs/benchmarks.md).
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// Makes the allocator keep the memory a process frees
/// ([`perception::allocator::keep_freed_memory`]); every binary of the
/// package calls it first.
pub fn keep_freed_memory() {
    perception::allocator::keep_freed_memory();
}
