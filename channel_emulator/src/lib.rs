//! The channel emulator: a sans-IO link model (messages and time in, fates
//! and arrival times out) with codecs, pose noise, bandwidth and queueing,
//! latency, loss and deadlines. The `v2x-channel` process shell (transport
//! I/O) is filled by the communication issue's process work.

pub mod codec;
pub mod emulator;
pub mod fate;
pub mod ledger;
pub mod link;
pub mod loss;
pub mod pose_noise;
