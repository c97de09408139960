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
