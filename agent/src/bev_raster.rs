//! The non-learned LiDAR BEV that agents share until the perception models
//! exist: per cell of the `cpu` profile grid (0.8 m over x in [-51.2, 51.2],
//! y in [-25.6, 25.6], agent frame), the number of points and the highest
//! point above the ground.

use nalgebra::{Isometry3, Point3};

/// The BEV grid.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BevGrid {
    pub x_min: f64,
    pub y_min: f64,
    pub cell_m: f64,
    /// Cells along x (columns) and y (rows).
    pub width: usize,
    pub height: usize,
}

impl BevGrid {
    /// The `cpu` profile grid: 128 x 64 cells of 0.8 m.
    pub const CPU: BevGrid = BevGrid {
        x_min: -51.2,
        y_min: -25.6,
        cell_m: 0.8,
        width: 128,
        height: 64,
    };

    /// Elements of the [2, height, width] tensor.
    pub fn elements(&self) -> usize {
        2 * self.width * self.height
    }

    /// Cell (row, column) of an agent-frame point, if inside.
    pub fn cell(&self, x: f64, y: f64) -> Option<(usize, usize)> {
        let c = ((x - self.x_min) / self.cell_m).floor();
        let r = ((y - self.y_min) / self.cell_m).floor();
        (c >= 0.0 && r >= 0.0 && (c as usize) < self.width && (r as usize) < self.height)
            .then_some((r as usize, c as usize))
    }
}

/// Rasterises sensor-frame points into `out` ([2, H, W] f32: counts, then
/// max height; little-endian bytes), `sensor_to_agent` placing them in the
/// agent frame.
pub fn rasterise(grid: &BevGrid, points: &[[f32; 4]], sensor_to_agent: &Isometry3<f64>, out: &mut [u8]) {
    let plane = grid.width * grid.height;
    let mut counts = vec![0f32; plane];
    let mut heights = vec![0f32; plane];
    for p in points {
        let q = sensor_to_agent * Point3::new(p[0] as f64, p[1] as f64, p[2] as f64);
        if let Some((r, c)) = grid.cell(q.x, q.y) {
            let i = r * grid.width + c;
            counts[i] += 1.0;
            heights[i] = heights[i].max(q.z as f32);
        }
    }
    for (dst, v) in out.chunks_exact_mut(4).zip(counts.iter().chain(&heights)) {
        dst.copy_from_slice(&v.to_le_bytes());
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn points_land_in_their_cells() {
        let g = BevGrid::CPU;
        assert_eq!(g.cell(-51.2, -25.6), Some((0, 0)));
        assert_eq!(g.cell(0.1, 0.1), Some((32, 64)));
        assert_eq!(g.cell(51.2, 0.0), None);
        let mut out = vec![0u8; g.elements() * 4];
        // Sensor 2 m up: these points are at agent height 0.5 and 1.5.
        let pts = [[0.1, 0.1, -1.5, 0.3], [0.2, 0.3, -0.5, 0.3], [60.0, 0.0, 0.0, 0.0]];
        rasterise(&g, &pts, &Isometry3::translation(0.0, 0.0, 2.0), &mut out);
        let f = |i: usize| f32::from_le_bytes(out[i * 4..i * 4 + 4].try_into().unwrap());
        let cell = 32 * 128 + 64;
        assert_eq!(f(cell), 2.0);
        assert_eq!(f(g.width * g.height + cell), 1.5);
        assert_eq!(
            (0..g.width * g.height).map(f).sum::<f32>(),
            2.0,
            "the point outside the grid is ignored"
        );
    }
}
