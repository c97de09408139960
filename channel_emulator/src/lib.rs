//! The channel emulator, sans-IO: received messages and time in, what the
//! receiver gets and every message's fate out. The link's codec chain
//! (`wire::codec`), loss and
//! pose-noise models, the link model (`link`: bandwidth and queueing,
//! latency, loss, deadlines over `sim`'s resolved link settings), the
//! emulator core (`emulator`), the fate and its message on the `fate` topic
//! (`fate`), the ledger, and the receiver reports to each sender (`report`). The `v2x-channel` process
//! (`src/processes/channel.rs` of the root package) only moves messages
//! between the transport and [`emulator::Emulator`].

pub mod emulator;
pub mod fate;
pub mod ledger;
pub mod link;
pub mod loss;
pub mod pose_noise;
pub mod report;
