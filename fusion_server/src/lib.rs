//! The fusion server's logic, sans-IO: the ledger and the frame assembler
//! (`server`: fates and messages in, assembled frames out), the detector
//! the scenario names run on what arrived by each frame's deadline and
//! scored against ground truth the server computes itself (`detection`,
//! `received`), the run's reports as types (`report`), where compute time went
//! (`compute`), when a realtime server stops waiting for partners
//! (`compute_reserve`) and which partners it does not expect by then
//! (`arrival_forecast`), streaming AP (`streaming`), the motion compensation of
//! stale boxes (`motion`) and the scores per segment of a changing link
//! (`segments`). The `v2x-fusion`
//! process is a thin loop around [`server::FusionServer`].

pub mod arrival_forecast;
pub mod assembler;
pub mod compute;
pub mod compute_reserve;
pub mod detection;
pub mod ego_alone_cache;
pub mod motion;
pub mod received;
pub mod report;
pub mod segments;
pub mod server;
pub mod streaming;
pub mod truth_cache;
