//! The paper's Fig. 7 analog: the classification-head heatmaps of a model
//! with cameras and of its LiDAR-only counterpart on the same frame, one
//! PNG per anchor yaw, all on one fixed colour scale (score 0 black to 1
//! white), with the points, the ground truth (green) and the model's
//! detections (blue) drawn over them. `v2x eval --heatmaps` writes them for
//! its picture frames, `v2x tables` for the val frames where the camera
//! gains and loses most.

use crate::commands::bev_picture::{COMPARISON_COLOUR, Heat, Layer, draw_over};
use anyhow::{Context, Result};
use perception::coop_input::SensorMix;
use perception::eval::eval_gt;
use perception::heatmap::class_heatmaps;
use perception::sample::Sample;
use perception::zoo::Model;
use std::path::{Path, PathBuf};

/// One model to draw: its label (file names), the model and its sensor mix.
pub struct Drawn<'a> {
    pub label: &'a str,
    pub model: &'a Model,
    pub mix: &'a SensorMix,
}

/// Writes `<dir>/<stem>_<label>_yaw<deg>.png` for every model and anchor
/// yaw on sample `s`; returns the paths written.
pub fn write(dir: &Path, stem: &str, s: &Sample, models: &[Drawn]) -> Result<Vec<PathBuf>> {
    let mut paths = Vec::new();
    for d in models {
        let heat = class_heatmaps(d.model, s, d.mix).with_context(|| format!("{}: head scores", d.label))?;
        let dets = d
            .model
            .detect(s, d.mix)
            .with_context(|| format!("{}: detection", d.label))?;
        let grid = d.model.cfg().grid;
        let ego = &s.agents[s.ego()];
        let gt = eval_gt(ego, &grid);
        // What the model sees: the ego's cloud, or every agent's merged.
        let ego_only = match d.model {
            Model::SingleLidar(_) => true,
            Model::Coop(m) => !m.arch.cooperative(),
            _ => false,
        };
        let points = if ego_only {
            ego.points.clone()
        } else {
            perception::coop::merged_points(s)
        };
        for (k, yaw) in perception::config::ANCHOR_YAWS.iter().enumerate() {
            let path = dir.join(format!("{stem}_{}_yaw{:.0}.png", d.label, yaw.to_degrees()));
            let map = Heat {
                values: &heat.channels[k],
                height: heat.height,
                width: heat.width,
            };
            let layer = Layer {
                detections: &dets,
                colour: COMPARISON_COLOUR,
            };
            draw_over(&grid, Some(&map), &points, &gt, &[layer], &path)?;
            paths.push(path);
        }
    }
    Ok(paths)
}
