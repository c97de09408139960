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

/// A map drawn under the picture: one value in [0, 1] per cell of a grid
/// covering the BEV range (row = y, column = x), e.g. a head's scores.
pub struct Heat<'a> {
    pub values: &'a [f32],
    pub height: usize,
    pub width: usize,
}

/// The fixed colour scale of [`Heat`] maps: 0 black, through red and
/// yellow, to 1 white, so maps drawn apart compare by colour.
pub fn heat_colour(v: f32) -> [u8; 3] {
    let v = v.clamp(0.0, 1.0) as f64;
    let ramp = |a: f64, b: f64| (((v - a) / (b - a)).clamp(0.0, 1.0) * 255.0) as u8;
    [ramp(0.0, 0.4), ramp(0.3, 0.8), ramp(0.7, 1.0)]
}

/// Writes the picture of one frame to `path`: points (grey), `gt` and every
/// layer, in that order (later layers on top).
pub fn draw(grid: &GridSpec, points: &[[f32; 4]], gt: &[Box3], layers: &[Layer], path: &Path) -> Result<()> {
    draw_over(grid, None, points, gt, layers, path)
}

/// [`draw`] over a `heat` map in [`heat_colour`]s.
pub fn draw_over(
    grid: &GridSpec,
    heat: Option<&Heat>,
    points: &[[f32; 4]],
    gt: &[Box3],
    layers: &[Layer],
    path: &Path,
) -> Result<()> {
    let ppm = 6.0;
    let g = grid;
    let (w, h) = (((g.y_max - g.y_min) * ppm) as u32, ((g.x_max - g.x_min) * ppm) as u32);
    let to_px = |x: f64, y: f64| [(g.y_max - y) * ppm, (g.x_max - x) * ppm];
    let mut c = Canvas::new(w, h, [12, 12, 16]);
    if let Some(m) = heat {
        let (cell_x, cell_y) = (
            (g.x_max - g.x_min) / m.width as f64,
            (g.y_max - g.y_min) / m.height as f64,
        );
        for v in 0..h {
            for u in 0..w {
                // The pixel's centre in metres, then its cell.
                let (x, y) = (g.x_max - (v as f64 + 0.5) / ppm, g.y_max - (u as f64 + 0.5) / ppm);
                let col = (((x - g.x_min) / cell_x) as usize).min(m.width - 1);
                let row = (((y - g.y_min) / cell_y) as usize).min(m.height - 1);
                if let Some(&value) = m.values.get(row * m.width + col) {
                    c.put(u as i64, v as i64, heat_colour(value));
                }
            }
        }
    }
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
