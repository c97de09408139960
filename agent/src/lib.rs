//! The `v2x-agent` process's logic: regenerates its own sensor data for each
//! frame from (scenario, agent, frame) with `sim`, builds the payload and
//! publishes it. The binary (`src/bin/v2x-agent.rs` of the root package) only
//! parses arguments.

pub mod bev_raster;
pub mod encoder;
pub mod payload;
