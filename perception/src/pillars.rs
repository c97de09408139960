//! Pillarisation: agent-frame points to the PointPillar encoder's inputs.
//!
//! CPU-side and deterministic: each non-empty pillar keeps at most
//! `max_points_per_pillar` points (evenly strided when it has more, so no
//! randomness is needed), and every kept point gets the 10 PointPillar
//! features. The encoder then gathers each pillar's points, so the learned
//! part needs only `index_select`, `max` and `index_add`, whose gradients are
//! verified (../shared/notes/candle-0.11.md).

use crate::config::GridSpec;

/// Point features per point: x, y, z, intensity, offsets to the pillar's
/// point mean (3), offsets to the pillar centre (3).
pub const POINT_FEATURES: usize = 10;

/// A batch of pillarised samples, ready to become tensors.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PillarBatch {
    /// [num_points, POINT_FEATURES], row-major.
    pub features: Vec<f32>,
    pub num_points: usize,
    /// [num_pillars, slots] point rows; `num_points` marks an empty slot
    /// (it selects an extra all-zero row).
    pub gather: Vec<u32>,
    pub slots: usize,
    /// Flat BEV cell of every pillar: sample * H * W + row * W + column.
    pub cells: Vec<u32>,
    pub num_pillars: usize,
    pub batch: usize,
}

/// Pillarises the agent-frame point clouds of a batch ([x, y, z, intensity] each).
pub fn pillarise(grid: &GridSpec, slots: usize, clouds: &[&[[f32; 4]]]) -> PillarBatch {
    let (w, h) = (grid.width(), grid.height());
    let mut out = PillarBatch {
        slots,
        batch: clouds.len(),
        ..PillarBatch::default()
    };
    let mut members: Vec<Vec<u32>> = Vec::new();
    let mut cell_of_pillar: Vec<u32> = Vec::new();
    for (b, cloud) in clouds.iter().enumerate() {
        // Points of each cell, in input order.
        let mut by_cell: std::collections::BTreeMap<u32, Vec<u32>> = std::collections::BTreeMap::new();
        for (i, p) in cloud.iter().enumerate() {
            let (x, y, z) = (p[0] as f64, p[1] as f64, p[2] as f64);
            if !grid.contains(x, y) || z < grid.z_min || z > grid.z_max || !p.iter().all(|v| v.is_finite()) {
                continue;
            }
            let c = (((x - grid.x_min) / grid.cell_m) as usize).min(w - 1);
            let r = (((y - grid.y_min) / grid.cell_m) as usize).min(h - 1);
            by_cell.entry((r * w + c) as u32).or_default().push(i as u32);
        }
        for (cell, idx) in by_cell {
            let n = idx.len();
            let keep: Vec<u32> = if n <= slots {
                idx
            } else {
                (0..slots).map(|k| idx[k * n / slots]).collect()
            };
            let (r, c) = ((cell as usize) / w, (cell as usize) % w);
            let cx = grid.x_min + (c as f64 + 0.5) * grid.cell_m;
            let cy = grid.y_min + (r as f64 + 0.5) * grid.cell_m;
            let cz = 0.5 * (grid.z_min + grid.z_max);
            let k = keep.len() as f64;
            let mean = keep.iter().fold([0.0f64; 3], |m, &i| {
                let p = cloud[i as usize];
                [m[0] + p[0] as f64 / k, m[1] + p[1] as f64 / k, m[2] + p[2] as f64 / k]
            });
            let mut rows = Vec::with_capacity(keep.len());
            for &i in &keep {
                let p = cloud[i as usize];
                let (x, y, z) = (p[0] as f64, p[1] as f64, p[2] as f64);
                let f = [
                    x,
                    y,
                    z,
                    p[3] as f64,
                    x - mean[0],
                    y - mean[1],
                    z - mean[2],
                    x - cx,
                    y - cy,
                    z - cz,
                ];
                out.features.extend(f.iter().map(|&v| v as f32));
                rows.push(out.num_points as u32);
                out.num_points += 1;
            }
            members.push(rows);
            cell_of_pillar.push((b * h * w + cell as usize) as u32);
        }
    }
    out.num_pillars = members.len();
    out.cells = cell_of_pillar;
    out.gather = Vec::with_capacity(out.num_pillars * slots);
    for rows in &members {
        out.gather.extend(rows.iter().copied());
        out.gather
            .extend(std::iter::repeat_n(out.num_points as u32, slots - rows.len()));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::ModelConfig;

    #[test]
    fn features_offsets_and_cells() {
        let g = ModelConfig::cpu().grid;
        // Two points in the cell whose lower corner is (0, 0): columns 64, row 32.
        let pts = [
            [0.2f32, 0.2, 1.0, 0.5],
            [0.6, 0.4, 2.0, 0.1],
            [100.0, 0.0, 1.0, 0.0],
            [1.0, 1.0, 9.0, 0.0],
        ];
        let b = pillarise(&g, 4, &[&pts, &pts[..1]]);
        assert_eq!(b.num_pillars, 2);
        assert_eq!(b.num_points, 3);
        assert_eq!(b.cells, vec![32 * 128 + 64, 128 * 64 + 32 * 128 + 64]);
        assert_eq!(&b.gather[..4], &[0, 1, 3, 3]);
        let f0 = &b.features[..10];
        // Mean (0.4, 0.3, 1.5); centre (0.4, 0.4, 1.5).
        let want = [0.2, 0.2, 1.0, 0.5, -0.2, -0.1, -0.5, -0.2, -0.2, -0.5];
        for (a, w) in f0.iter().zip(want) {
            assert!((*a as f64 - w).abs() < 1e-6, "{f0:?}");
        }
    }

    #[test]
    fn crowded_pillars_are_strided_to_the_slot_count() {
        let g = ModelConfig::cpu().grid;
        let pts: Vec<[f32; 4]> = (0..100).map(|i| [0.1 + 0.005 * i as f32, 0.1, 0.5, 0.0]).collect();
        let b = pillarise(&g, 32, &[&pts]);
        assert_eq!((b.num_pillars, b.num_points), (1, 32));
        assert!((b.features[0] - 0.1).abs() < 1e-6);
        // Point 3 of the kept ones is input point 3 * 100 / 32 = 9.
        assert!((b.features[30] - (0.1 + 0.005 * 9.0)).abs() < 1e-6);
    }
}
