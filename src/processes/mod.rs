//! The loops of the processes `v2x run` spawns. Each reads commands from
//! stdin and reports on stdout (`wire::control`), moves data over the
//! transport, and leaves every decision to the sans-IO cores in the
//! libraries (payload building, emulator, frame assembler, ledger).

pub mod agent;
pub mod channel;
pub mod fusion;
pub mod host;
pub mod reports;
pub mod shell;

/// A process loop failed.
#[derive(Debug, thiserror::Error)]
pub enum ProcessError {
    #[error(transparent)]
    Transport(#[from] transport::TransportError),
    #[error("control channel: {0}")]
    Control(#[from] std::io::Error),
    #[error("{0}")]
    Protocol(String),
}

/// Identifies the running program for the caches of what the simulator
/// produced (`--truth-cache`, `--capture-cache`, named by `flag` in an
/// error): a hash of its executable, so a rebuilt binary (whose simulation
/// may differ) never reads an older one's entries. On Linux it reads
/// `/proc/self/exe`, which stays the running program even when a rebuild
/// replaces the file on disk meanwhile.
pub fn program_identity(flag: &str) -> Result<u128, ProcessError> {
    let exe = std::fs::read("/proc/self/exe")
        .or_else(|_| std::env::current_exe().and_then(std::fs::read))
        .map_err(|e| ProcessError::Protocol(format!("{flag}: cannot read this program to identify it: {e}")))?;
    Ok(xxhash_rust::xxh3::xxh3_128(&exe))
}
