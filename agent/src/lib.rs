//! The `v2x-agent` process: regenerates its own sensor data for each frame from
//! (scenario, agent id, frame) with `sim`, encodes it and publishes the payload.
//! Filled by the communication issue.
