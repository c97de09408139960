//! Bird's-eye pictures of detections: one frame of the ego's BEV grid with
//! LiDAR points, ground truth and one or more sets of detections, each in
//! its own colour (`v2x eval` draws its model's; `v2x run` draws the fused
//! detections next to the ego alone). x forward is up, 6 px per metre.

use anyhow::{Context, Result};
use perception::boxes::{Box3, Detection};
use perception::config::GridSpec;
use sim::viz::Canvas;
use std::path::Path;

/// Ground truth's colour (green).
pub const GT_COLOUR: [u8; 3] = [40, 220, 90];
/// The evaluated model's detections (red).
pub const DETECTION_COLOUR: [u8; 3] = [255, 50, 50];
/// A second set of detections drawn for comparison, e.g. the ego alone (light blue).
pub const COMPARISON_COLOUR: [u8; 3] = [80, 170, 255];

/// One set of detections and the colour it is drawn in (brightness grows with score).
pub struct Layer<'a> {
    pub detections: &'a [Detection],
    pub colour: [u8; 3],
}

/// Writes the picture of one frame to `path`: points (grey), `gt` and every
/// layer, in that order (later layers on top).
pub fn draw(grid: &GridSpec, points: &[[f32; 4]], gt: &[Box3], layers: &[Layer], path: &Path) -> Result<()> {
    let ppm = 6.0;
    let g = grid;
    let (w, h) = (((g.y_max - g.y_min) * ppm) as u32, ((g.x_max - g.x_min) * ppm) as u32);
    let to_px = |x: f64, y: f64| [(g.y_max - y) * ppm, (g.x_max - x) * ppm];
    let mut c = Canvas::new(w, h, [12, 12, 16]);
    for p in points {
        let [u, v] = to_px(p[0] as f64, p[1] as f64);
        c.put(u as i64, v as i64, [110, 110, 110]);
    }
    let outline = |c: &mut Canvas, b: &Box3, col: [u8; 3]| {
        let pts: Vec<[f64; 2]> = b.corners().iter().map(|p| to_px(p[0], p[1])).collect();
        c.polygon(&pts, col);
        let (s, co) = b.yaw.sin_cos();
        let front = to_px(b.x + co * b.l / 2.0, b.y + s * b.l / 2.0);
        c.line(to_px(b.x, b.y), front, col);
    };
    for b in gt {
        outline(&mut c, b, GT_COLOUR);
    }
    for layer in layers {
        for d in layer.detections {
            let k = (0.4 + 0.6 * d.score).min(1.0);
            let col = layer.colour.map(|v| (v as f64 * k) as u8);
            outline(&mut c, &d.bbox, col);
        }
    }
    sim::viz::write_rgb_png(path, w, h, &c.rgb).with_context(|| format!("{}: cannot write", path.display()))
}
