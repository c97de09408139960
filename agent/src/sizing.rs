//! How large an agent's message can get, so every process sizes the same
//! shared memory for its topic (`iceoryx2` pools are fixed per publisher).

use sim::scenario::Scenario;

/// The largest payload agent `agent` can produce: the tensors the
/// scenario's `model.share` names at their largest (points at every beam x
/// step, 16 bytes each; the BEV raster; the learned features of the
/// scenario's model profile; the detector's most boxes), plus room for
/// codec framing.
pub fn max_payload_bytes(scenario: &Scenario, agent: usize) -> usize {
    use sim::scenario::PayloadKind;
    let a = &scenario.agents[agent];
    let cfg =
        perception::config::ModelConfig::by_name(scenario.model.profile.name()).expect("every profile has a config");
    let shared = scenario.shared_by(agent);
    let bytes = |k: &PayloadKind| -> usize {
        match k {
            PayloadKind::RawPoints => a
                .lidar
                .as_ref()
                .map_or(0, |l| l.beams as usize * l.azimuth_steps as usize * 16),
            PayloadKind::LidarBev => crate::bev_raster::BevGrid::CPU.elements() * 4,
            PayloadKind::BevFeatures => {
                let g = perception::warp::BevGeometry::of(
                    &cfg.grid,
                    perception::config::cumulative_strides(&cfg.levels)[0],
                );
                cfg.levels[0].channels * g.width * g.height * 4
            }
            PayloadKind::CameraFeatures => {
                a.cameras.len().min(wire::MAX_CAMERAS) * cfg.camera.c2 * cfg.camera.h2 * cfg.camera.w2 * 4
            }
            PayloadKind::Boxes => cfg.max_detections.max(1) * crate::encoder::BOX_VALUES * 4,
        }
    };
    // Lossless codecs may grow incompressible data slightly (lz4: n / 255 + 16; zlib less).
    shared.iter().map(|k| bytes(k) + bytes(k) / 128 + 64).sum::<usize>() + 64
}
