//! The classification head's output as maps (the paper's Fig. 7): for one
//! sample, the sigmoid score of every head cell per anchor yaw, so a reader
//! can see where an RG-Attn arch believes a car stands and where its
//! LiDAR-only counterpart does.

use crate::coop_input::SensorMix;
use crate::error::{PerceptionError, Result};
use crate::sample::Sample;
use crate::zoo::Model;
use candle_core::Device;
use sim::scenario::DetectorArch;

/// Per anchor yaw, the head's score (0..1) of every cell, [H * W] row-major
/// (row = y, column = x, like the BEV grid).
#[derive(Debug, Clone, PartialEq)]
pub struct ClassHeatmaps {
    pub height: usize,
    pub width: usize,
    /// Channel k: anchors at `config::ANCHOR_YAWS[k]`.
    pub channels: Vec<Vec<f32>>,
}

/// The LiDAR-only model an arch with cameras is compared with: the pyramid
/// for the cooperative RG-Attn archs, the single-agent detector for
/// single_lc; `None` for archs without cameras.
pub fn lidar_counterpart(arch: DetectorArch) -> Option<DetectorArch> {
    match arch {
        DetectorArch::Ptp | DetectorArch::Coscoco | DetectorArch::Prgaf => Some(DetectorArch::PyramidLidar),
        DetectorArch::SingleLc => Some(DetectorArch::SingleLidar),
        _ => None,
    }
}

/// The head's scores of `model` on `s` under `mix` (the ego's head: late
/// fusion, which merges boxes, has none).
pub fn class_heatmaps(model: &Model, s: &Sample, mix: &SensorMix) -> Result<ClassHeatmaps> {
    let cls = match model {
        Model::SingleLidar(d) => d.forward(&[&s.agents[s.ego()].points], false)?.cls,
        Model::Early(d) => d.forward(&[&crate::coop::merged_points(s)], false)?.cls,
        Model::Late(_) => {
            return Err(PerceptionError::Config(
                "late fusion merges boxes; it has no head map to draw".into(),
            ));
        }
        Model::Coop(m) => {
            let inputs = crate::coop_input::inference_inputs(s, mix, &m.cfg.camera, &Device::Cpu)?;
            m.check(&inputs).map_err(PerceptionError::Config)?;
            m.forward(&[inputs], false, None)?.head.cls
        }
    };
    let (height, width) = model.cfg().head_shape();
    let yaws = crate::config::ANCHOR_YAWS.len();
    let scores: Vec<f32> = candle_nn::ops::sigmoid(&cls.flatten_all()?)?.to_vec1()?;
    if scores.len() != height * width * yaws {
        return Err(PerceptionError::Config(format!(
            "the head gave {} scores for {height} x {width} cells x {yaws} anchors",
            scores.len()
        )));
    }
    let channels = (0..yaws)
        .map(|k| (0..height * width).map(|i| scores[i * yaws + k]).collect())
        .collect();
    Ok(ClassHeatmaps {
        height,
        width,
        channels,
    })
}
