//! The `v2x-agent` process's logic: regenerates its own sensor data for each
//! frame from (scenario, agent, frame) with `sim` (or reads it from a
//! sweep's `capture_cache`, or in realtime simulates every frame before
//! the clock starts: `sensors_ahead`), runs the model stage
//! (`encoder`; its learned features kept across a sweep's runs by
//! `feature_cache`), builds the payload (`payload`, `bev_raster`), sizes it
//! (`sizing`) and records or replays it (`recording`); `pacing` picks the
//! frame to work on (the newest due; older ones are skipped when busy);
//! `select` which BEV cells go, `budget` how many bytes the next map may
//! take (from receiver reports) and `plan` which lossy stage the sender
//! applies itself to spend them (`model.auto_codecs`). The process loop
//! (`src/processes/agent.rs` of the root package) only moves the bytes.

pub mod bev_raster;
pub mod budget;
pub mod capture_cache;
pub mod encoder;
pub mod feature_cache;
pub mod pacing;
pub mod payload;
pub mod plan;
pub mod recording;
pub mod select;
pub mod sensors_ahead;
pub mod sizing;
