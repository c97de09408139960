//! Training targets of the pyramid's occupancy heads, built as HEAL builds
//! them: the detection head's anchor assignment (BEV IoU above `pos_iou`
//! positive, below `neg_iou` negative, the band between ignored, each box's
//! best anchor positive) reduced to one label per head cell, then
//! max-pooled to every level's resolution.
//!
//! A cell is positive when any of its anchors is, negative when all of them
//! are, ignored otherwise; a level-l cell (k x k head cells, k its stride
//! relative to the head) is positive when any cell under it is, negative
//! when every cell under it is, ignored otherwise. Ignored cells get weight
//! 0. So every box the agent's LiDAR hit inside the grid has a positive
//! cell at every level (its forced best anchor), which "cell centre inside
//! the box" does not give small cars at level 2's 3.2 m cells.

use crate::anchors::assign;
use crate::boxes::Box3;
use crate::config::{ANCHOR_YAWS, ModelConfig, cumulative_strides};

/// Label and loss weight of one cell.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum CellLabel {
    Positive,
    Negative,
    Ignored,
}

/// The occupancy targets of one level, [H * W] in row-major order.
#[derive(Debug, Clone, PartialEq)]
pub struct LevelTargets {
    /// 1 at positive cells, else 0.
    pub labels: Vec<f32>,
    /// 1 at positive and negative cells, 0 at ignored ones.
    pub weights: Vec<f32>,
    /// Number of positive cells (the loss normaliser).
    pub positives: usize,
}

/// The occupancy targets of every pyramid level of `cfg` for `boxes`
/// (the agent's own frame), `anchors` the head's anchors of `cfg`.
pub fn occupancy_targets(cfg: &ModelConfig, anchors: &[Box3], boxes: &[Box3]) -> Vec<LevelTargets> {
    let (h, w) = cfg.head_shape();
    let per_cell = ANCHOR_YAWS.len();
    let anchor_labels = assign(cfg, anchors, boxes).labels;
    let cells: Vec<CellLabel> = anchor_labels
        .chunks(per_cell)
        .map(|a| {
            if a.contains(&1) {
                CellLabel::Positive
            } else if a.iter().all(|&l| l == 0) {
                CellLabel::Negative
            } else {
                CellLabel::Ignored
            }
        })
        .collect();
    let strides = cumulative_strides(&cfg.levels);
    strides
        .iter()
        .map(|&s| {
            let k = s / strides[0];
            let (lh, lw) = (cfg.grid.height() / s, cfg.grid.width() / s);
            pool(&cells, (h, w), (lh, lw), k)
        })
        .collect()
}

/// Max-pools head-cell labels (positive over ignored over negative) into a
/// `(lh, lw)` level whose cells cover `k` x `k` head cells each.
fn pool(cells: &[CellLabel], (h, w): (usize, usize), (lh, lw): (usize, usize), k: usize) -> LevelTargets {
    let mut labels = vec![0f32; lh * lw];
    let mut weights = vec![0f32; lh * lw];
    let mut positives = 0;
    for r in 0..lh {
        for c in 0..lw {
            let mut any_pos = false;
            let mut all_neg = true;
            for hr in (r * k)..((r + 1) * k).min(h) {
                for hc in (c * k)..((c + 1) * k).min(w) {
                    match cells[hr * w + hc] {
                        CellLabel::Positive => any_pos = true,
                        CellLabel::Ignored => all_neg = false,
                        CellLabel::Negative => {}
                    }
                }
            }
            let i = r * lw + c;
            if any_pos {
                labels[i] = 1.0;
                weights[i] = 1.0;
                positives += 1;
            } else if all_neg {
                weights[i] = 1.0;
            }
        }
    }
    LevelTargets {
        labels,
        weights,
        positives,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::anchors::anchors;
    use crate::config::{GridSpec, LevelSpec};
    use rand::{Rng, SeedableRng};

    /// The cpu profile on a small grid: 16 x 8 head cells of 0.8 m, levels
    /// at strides 1, 2, 4.
    fn small() -> ModelConfig {
        let mut cfg = ModelConfig::cpu();
        cfg.grid = GridSpec {
            x_min: -6.4,
            x_max: 6.4,
            y_min: -3.2,
            y_max: 3.2,
            ..cfg.grid
        };
        cfg.levels = vec![
            LevelSpec {
                channels: 4,
                blocks: 1,
                stride: 1,
            },
            LevelSpec {
                channels: 8,
                blocks: 1,
                stride: 2,
            },
            LevelSpec {
                channels: 8,
                blocks: 1,
                stride: 2,
            },
        ];
        cfg
    }

    fn car(x: f64, y: f64, yaw: f64) -> Box3 {
        Box3 {
            x,
            y,
            z: 0.78,
            l: 3.9,
            w: 1.6,
            h: 1.56,
            yaw,
        }
    }

    #[test]
    fn an_anchor_sized_car_is_positive_at_its_cells_on_every_level_with_an_ignore_band_around_them() {
        let cfg = small();
        let a = anchors(&cfg);
        // Heading along x, centred on the edge between head cells (row 4,
        // column 8) and (4, 9) (centres x = 0.4 and 1.2): both yaw-0 anchors
        // 0.4 m away, IoU 5.6 / 6.88 = 0.81, positive; columns 7 and 10
        // (1.2 m away) IoU 4.32 / 8.16 = 0.53, in the band, ignored; columns
        // 6 and 11 (2.0 m) 0.32 and the rows beside (0.8 m across) 0.29,
        // negative; every yaw-90 anchor is below 0.45.
        let t = occupancy_targets(&cfg, &a, &[car(0.8, 0.4, 0.0)]);
        assert_eq!(t.len(), 3);
        assert_eq!((t[0].labels.len(), t[1].labels.len(), t[2].labels.len()), (128, 32, 8));
        let pos = |l: &LevelTargets| (0..l.labels.len()).filter(|&i| l.labels[i] == 1.0).collect::<Vec<_>>();
        let ignored = |l: &LevelTargets| (0..l.labels.len()).filter(|&i| l.weights[i] == 0.0).collect::<Vec<_>>();
        assert_eq!(pos(&t[0]), vec![4 * 16 + 8, 4 * 16 + 9]);
        assert_eq!(ignored(&t[0]), vec![4 * 16 + 7, 4 * 16 + 10]);
        assert_eq!(t[0].positives, 2);
        // Every other cell is a negative of weight 1.
        assert_eq!((t[0].labels[4 * 16 + 11], t[0].weights[4 * 16 + 11]), (0.0, 1.0));
        assert_eq!((t[0].labels[3 * 16 + 8], t[0].weights[3 * 16 + 8]), (0.0, 1.0));
        // Level 1 (2 x 2 head cells): the window of rows 4-5, columns 8-9 is
        // positive; the windows beside hold an ignored cell and no positive,
        // so they are ignored too.
        assert_eq!(pos(&t[1]), vec![2 * 8 + 4]);
        assert_eq!(ignored(&t[1]), vec![2 * 8 + 3, 2 * 8 + 5]);
        // Level 2 (4 x 4): rows 4-7 x columns 8-11 positive, columns 4-7 ignored.
        assert_eq!(pos(&t[2]), vec![4 + 2]);
        assert_eq!(ignored(&t[2]), vec![4 + 1]);
        assert_eq!((t[1].positives, t[2].positives), (1, 1));
        // With no box every cell is a weighted negative.
        let empty = occupancy_targets(&cfg, &a, &[]);
        assert!(
            empty
                .iter()
                .all(|l| l.positives == 0 && l.weights.iter().all(|&w| w == 1.0))
        );
    }

    #[test]
    fn every_box_gets_a_positive_cell_at_every_level() {
        let cfg = small();
        let a = anchors(&cfg);
        let mut rng = rand::rngs::StdRng::seed_from_u64(11);
        for _ in 0..200 {
            // Any position and heading, any car-like size (the forced best
            // anchor gives even a small or rotated box its cell).
            let b = Box3 {
                x: rng.random_range(-6.0..6.0),
                y: rng.random_range(-2.8..2.8),
                l: rng.random_range(3.0..5.0),
                w: rng.random_range(1.4..2.0),
                ..car(0.0, 0.0, rng.random_range(-3.2..3.2))
            };
            let t = occupancy_targets(&cfg, &a, &[b]);
            for (l, lt) in t.iter().enumerate() {
                assert!(lt.positives >= 1, "level {l}: no positive for {b:?}");
                let s = [0.8, 1.6, 3.2][l];
                let lw = 16 >> l;
                // Every positive lies within one level cell of the box centre.
                for i in (0..lt.labels.len()).filter(|&i| lt.labels[i] == 1.0) {
                    let (x, y) = (-6.4 + ((i % lw) as f64 + 0.5) * s, -3.2 + ((i / lw) as f64 + 0.5) * s);
                    assert!(
                        (x - b.x).abs() <= b.l / 2.0 + s && (y - b.y).abs() <= b.l / 2.0 + s,
                        "level {l}: positive at ({x}, {y}) far from {b:?}"
                    );
                }
            }
        }
    }
}
