//! Anchors, training-target assignment and the box encoding.
//!
//! Every head cell carries two anchors (yaw 0 and 90 degrees) of the
//! reference car size. Anchor index order is (row, column, yaw), matching the
//! head's outputs once they are permuted to channels-last.

use crate::boxes::{Box3, bev_iou};
use crate::config::{ANCHOR_YAWS, BOX_CODE, DIR_BINS, DIR_OFFSET, ModelConfig};
use std::f64::consts::PI;

/// The anchors of one sample, in index order.
pub fn anchors(cfg: &ModelConfig) -> Vec<Box3> {
    let (h, w) = cfg.head_shape();
    let cell = cfg.head_cell_m();
    let a = cfg.anchor;
    let mut out = Vec::with_capacity(h * w * ANCHOR_YAWS.len());
    for r in 0..h {
        for c in 0..w {
            for &yaw in &ANCHOR_YAWS {
                out.push(Box3 {
                    x: cfg.grid.x_min + (c as f64 + 0.5) * cell,
                    y: cfg.grid.y_min + (r as f64 + 0.5) * cell,
                    z: a.z,
                    l: a.l,
                    w: a.w,
                    h: a.h,
                    yaw,
                });
            }
        }
    }
    out
}

/// `x` reduced into [lo, lo + period).
pub fn limit_period(x: f64, lo: f64, period: f64) -> f64 {
    x - ((x - lo) / period).floor() * period
}

/// Encodes a box relative to an anchor: centre offsets over the anchor
/// diagonal (x, y) and height (z), log size ratios, yaw difference.
pub fn encode(gt: &Box3, a: &Box3) -> [f64; BOX_CODE] {
    let diag = a.l.hypot(a.w);
    [
        (gt.x - a.x) / diag,
        (gt.y - a.y) / diag,
        (gt.z - a.z) / a.h,
        (gt.l / a.l).ln(),
        (gt.w / a.w).ln(),
        (gt.h / a.h).ln(),
        gt.yaw - a.yaw,
    ]
}

/// Direction bin of a yaw: which half-turn it lies in after the offset.
pub fn direction_bin(yaw: f64) -> usize {
    let period = 2.0 * PI / DIR_BINS as f64;
    ((limit_period(yaw - DIR_OFFSET, 0.0, 2.0 * PI) / period).floor() as usize).min(DIR_BINS - 1)
}

/// Decodes regression deltas against an anchor; `dir_bin` resolves the
/// half-turn ambiguity the sin-difference loss leaves. Yaw in (-pi, pi].
pub fn decode(d: &[f64; BOX_CODE], a: &Box3, dir_bin: usize) -> Box3 {
    let diag = a.l.hypot(a.w);
    let raw_yaw = a.yaw + d[6];
    let period = 2.0 * PI / DIR_BINS as f64;
    let yaw = limit_period(raw_yaw - DIR_OFFSET, 0.0, period) + DIR_OFFSET + period * dir_bin as f64;
    Box3 {
        x: a.x + d[0] * diag,
        y: a.y + d[1] * diag,
        z: a.z + d[2] * a.h,
        l: a.l * d[3].clamp(-5.0, 5.0).exp(),
        w: a.w * d[4].clamp(-5.0, 5.0).exp(),
        h: a.h * d[5].clamp(-5.0, 5.0).exp(),
        yaw: -limit_period(-yaw, -PI, 2.0 * PI),
    }
}

/// Training targets of one sample.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Targets {
    /// Per anchor: 1 positive, 0 negative, -1 ignored.
    pub labels: Vec<i8>,
    /// (anchor index, encoded box, direction bin) per positive.
    pub positives: Vec<(usize, [f64; BOX_CODE], usize)>,
}

/// Assigns anchors by BEV IoU: positive above `pos_iou`, negative below
/// `neg_iou`, ignored between; each GT's best anchor is positive too (so
/// boxes far from the anchor shape, like trucks, still get one).
pub fn assign(cfg: &ModelConfig, anchors: &[Box3], gt: &[Box3]) -> Targets {
    let mut best_iou = vec![0.0f64; anchors.len()];
    let mut best_gt = vec![usize::MAX; anchors.len()];
    let mut forced: Vec<(usize, usize)> = Vec::new();
    let (h, w) = cfg.head_shape();
    let cell = cfg.head_cell_m();
    let per_cell = ANCHOR_YAWS.len();
    let anchor_radius = 0.5 * cfg.anchor.l.hypot(cfg.anchor.w);
    for (g, b) in gt.iter().enumerate() {
        // Only anchors whose circles can touch the box.
        let reach = b.radius() + anchor_radius + cell;
        let c0 = (((b.x - reach - cfg.grid.x_min) / cell).floor().max(0.0)) as usize;
        let c1 = ((((b.x + reach - cfg.grid.x_min) / cell).ceil()).max(0.0) as usize).min(w);
        let r0 = (((b.y - reach - cfg.grid.y_min) / cell).floor().max(0.0)) as usize;
        let r1 = ((((b.y + reach - cfg.grid.y_min) / cell).ceil()).max(0.0) as usize).min(h);
        let mut best = (0.0f64, usize::MAX);
        for r in r0..r1 {
            for c in c0..c1 {
                for k in 0..per_cell {
                    let i = (r * w + c) * per_cell + k;
                    let iou = bev_iou(&anchors[i], b);
                    if iou > best_iou[i] {
                        best_iou[i] = iou;
                        best_gt[i] = g;
                    }
                    if iou > best.0 {
                        best = (iou, i);
                    }
                }
            }
        }
        if best.1 != usize::MAX {
            forced.push((best.1, g));
        }
    }
    let mut labels: Vec<i8> = best_iou
        .iter()
        .map(|&v| {
            if v >= cfg.anchor.pos_iou {
                1
            } else if v < cfg.anchor.neg_iou {
                0
            } else {
                -1
            }
        })
        .collect();
    for &(i, g) in &forced {
        labels[i] = 1;
        best_gt[i] = g;
    }
    let positives = labels
        .iter()
        .enumerate()
        .filter(|(_, l)| **l == 1)
        .map(|(i, _)| {
            let g = &gt[best_gt[i]];
            (i, encode(g, &anchors[i]), direction_bin(g.yaw))
        })
        .collect();
    Targets { labels, positives }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn encode_decode_round_trips() {
        let cfg = ModelConfig::cpu();
        let a = anchors(&cfg);
        for (k, yaw) in [-3.1, -1.2, 0.0, 0.4, 1.7, 3.0, PI].into_iter().enumerate() {
            let g = Box3 {
                x: 3.3 + k as f64,
                y: -7.1,
                z: 0.9,
                l: 4.6,
                w: 1.8,
                h: 1.5,
                yaw,
            };
            let anchor = &a[4000 + k];
            let d = decode(&encode(&g, anchor), anchor, direction_bin(g.yaw));
            for (p, q) in [(d.x, g.x), (d.y, g.y), (d.z, g.z), (d.l, g.l), (d.w, g.w), (d.h, g.h)] {
                assert!((p - q).abs() < 1e-5, "{d:?} vs {g:?}");
            }
            let dyaw = limit_period(d.yaw - g.yaw, -PI, 2.0 * PI);
            assert!(dyaw.abs() < 1e-5, "yaw {} vs {}", d.yaw, g.yaw);
        }
    }

    #[test]
    fn a_box_on_a_cell_centre_gets_positives_there_and_nowhere_far() {
        let cfg = ModelConfig::cpu();
        let a = anchors(&cfg);
        let (_, w) = cfg.head_shape();
        // Cell (row 40, column 70) centre.
        let (r, c) = (40usize, 70usize);
        let centre = &a[(r * w + c) * 2];
        let g = Box3 { yaw: 0.0, ..*centre };
        let t = assign(&cfg, &a, &[g]);
        assert!(!t.positives.is_empty());
        assert_eq!(t.labels[(r * w + c) * 2], 1, "the exact anchor is positive");
        for &(i, d, _) in &t.positives {
            let cell = i / 2;
            let (pr, pc) = (cell / w, cell % w);
            assert!(pr.abs_diff(r) <= 2 && pc.abs_diff(c) <= 3, "positive at {pr},{pc}");
            assert!(d[0].abs() < 0.6 && d[1].abs() < 0.6);
        }
        // The 90-degree anchor at the same cell overlaps 1.6 x 1.6 of 3.9 x 1.6: negative.
        assert_eq!(t.labels[(r * w + c) * 2 + 1], 0);
        assert!(t.labels.iter().filter(|&&l| l == 0).count() > a.len() - 40);
        // A truck no anchor overlaps above 0.6 still gets its best anchor.
        let truck = Box3 {
            l: 11.0,
            w: 2.5,
            h: 3.5,
            ..g
        };
        assert!(!assign(&cfg, &a, &[truck]).positives.is_empty());
    }
}
