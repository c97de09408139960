//! Average precision exactly as the field's evaluation computes it
//! (OpenCOOD / HEAL `eval_utils`, see ../shared/notes/reference.md):
//! per frame greedy matching by BEV IoU in score order, all frames pooled and
//! sorted globally by score, VOC all-points interpolation.

use crate::boxes::{Box3, Detection, bev_iou};
use serde::{Deserialize, Serialize};

/// IoU thresholds the field reports.
pub const THRESHOLDS: [f64; 3] = [0.3, 0.5, 0.7];

/// Range buckets (metres from the ego, ground plane) for per-range AP.
pub const RANGE_BUCKETS: [(f64, f64); 3] = [(0.0, 30.0), (30.0, 50.0), (50.0, f64::INFINITY)];

/// One frame's detections and ground truth, in the same frame.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct FrameResult {
    pub detections: Vec<Detection>,
    pub gt: Vec<Box3>,
}

/// A frame's detections marked true or false positive at one threshold.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct FrameMatches {
    /// (score, is_tp) per detection.
    pub scored: Vec<(f64, bool)>,
    pub num_gt: usize,
    /// Per GT box (input order): the score of the detection that claimed it
    /// as a true positive, None when no detection did.
    pub gt_matched_by: Vec<Option<f64>>,
}

/// Greedy matching of one frame: detections in descending score take the
/// remaining GT box of highest IoU; TP when that IoU >= `threshold` (ties at
/// the threshold count), and the GT is then used up.
pub fn match_frame(detections: &[Detection], gt: &[Box3], threshold: f64) -> FrameMatches {
    let mut order: Vec<usize> = (0..detections.len()).collect();
    // Stable sort: equal scores keep their input order, as numpy's argsort does for the reference.
    order.sort_by(|&a, &b| detections[b].score.total_cmp(&detections[a].score));
    let mut taken = vec![false; gt.len()];
    let mut gt_matched_by = vec![None; gt.len()];
    let mut scored = Vec::with_capacity(detections.len());
    for i in order {
        let d = &detections[i];
        let best = gt
            .iter()
            .enumerate()
            .filter(|(j, _)| !taken[*j])
            .map(|(j, g)| (j, bev_iou(&d.bbox, g)))
            .fold(None::<(usize, f64)>, |acc, (j, iou)| match acc {
                Some((_, b)) if b >= iou => acc,
                _ => Some((j, iou)),
            });
        let tp = match best {
            Some((j, iou)) if iou >= threshold => {
                taken[j] = true;
                gt_matched_by[j] = Some(d.score);
                true
            }
            _ => false,
        };
        scored.push((d.score, tp));
    }
    FrameMatches {
        scored,
        num_gt: gt.len(),
        gt_matched_by,
    }
}

/// VOC all-points AP of pooled matches: global sort by score, cumulative
/// precision/recall, precision made monotone from the right, area summed over
/// recall steps. No GT at all gives AP 0 (nothing to recall).
pub fn average_precision(frames: &[FrameMatches]) -> f64 {
    let num_gt: usize = frames.iter().map(|f| f.num_gt).sum();
    let mut all: Vec<(f64, bool)> = frames.iter().flat_map(|f| f.scored.iter().copied()).collect();
    rank(&mut all);
    ranked_average_precision(&all, num_gt)
}

/// Sorts (score, is_tp) pairs the way [`average_precision`] pools them:
/// by descending score, ties in input order (a stable sort, which also
/// merges runs that are already sorted in linear time).
pub fn rank(scored: &mut [(f64, bool)]) {
    scored.sort_by(|a, b| b.0.total_cmp(&a.0));
}

/// VOC all-points AP of detections already [`rank`]ed, against `num_gt`
/// ground-truth boxes.
pub fn ranked_average_precision(all: &[(f64, bool)], num_gt: usize) -> f64 {
    if num_gt == 0 {
        return 0.0;
    }
    let (mut tp, mut fp) = (0usize, 0usize);
    let mut rec = vec![0.0];
    let mut prec = vec![0.0];
    for (_, is_tp) in all {
        if *is_tp {
            tp += 1;
        } else {
            fp += 1;
        }
        rec.push(tp as f64 / num_gt as f64);
        prec.push(tp as f64 / (tp + fp) as f64);
    }
    rec.push(1.0);
    prec.push(0.0);
    for i in (0..prec.len() - 1).rev() {
        prec[i] = prec[i].max(prec[i + 1]);
    }
    (1..rec.len())
        .filter(|&i| rec[i] != rec[i - 1])
        .map(|i| (rec[i] - rec[i - 1]) * prec[i])
        .sum()
}

/// AP at 0.3 / 0.5 / 0.7 with the counts behind it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ApBlock {
    pub ap30: f64,
    pub ap50: f64,
    pub ap70: f64,
    pub num_gt: usize,
    pub num_detections: usize,
}

/// AP at the three thresholds over `frames`.
pub fn ap_block(frames: &[FrameResult]) -> ApBlock {
    let ap = |t: f64| {
        let m: Vec<FrameMatches> = frames.iter().map(|f| match_frame(&f.detections, &f.gt, t)).collect();
        average_precision(&m)
    };
    ApBlock {
        ap30: ap(THRESHOLDS[0]),
        ap50: ap(THRESHOLDS[1]),
        ap70: ap(THRESHOLDS[2]),
        num_gt: frames.iter().map(|f| f.gt.len()).sum(),
        num_detections: frames.iter().map(|f| f.detections.len()).sum(),
    }
}

/// Keeps the detections and GT whose centre range lies in `[lo, hi)`, the way
/// DAIR-V2X's benchmark splits AP by distance (both sides filtered).
pub fn in_range_bucket(frame: &FrameResult, lo: f64, hi: f64) -> FrameResult {
    let inside = |b: &Box3| (lo..hi).contains(&b.range());
    FrameResult {
        detections: frame.detections.iter().filter(|d| inside(&d.bbox)).copied().collect(),
        gt: frame.gt.iter().filter(|b| inside(b)).copied().collect(),
    }
}

/// The full evaluation report block: overall AP, AP per range bucket, and
/// OpenCOOD's key names for the same numbers.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Evaluation {
    pub ap30: f64,
    pub ap50: f64,
    pub ap70: f64,
    pub frames: usize,
    pub num_gt: usize,
    pub num_detections: usize,
    /// Keyed "0-30", "30-50", "50+".
    pub by_range: std::collections::BTreeMap<String, ApBlock>,
    pub opencood: OpenCoodKeys,
    /// How detections were pooled before the PR curve (always "global").
    pub sort: String,
}

/// The same numbers under OpenCOOD's `eval.yaml` names.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct OpenCoodKeys {
    pub ap30: f64,
    pub ap_50: f64,
    pub ap_70: f64,
}

/// Evaluates a set of frames overall and per range bucket.
pub fn evaluate(frames: &[FrameResult]) -> Evaluation {
    let all = ap_block(frames);
    let by_range = RANGE_BUCKETS
        .iter()
        .map(|&(lo, hi)| {
            let name = if hi.is_finite() {
                format!("{lo}-{hi}")
            } else {
                format!("{lo}+")
            };
            let sub: Vec<FrameResult> = frames.iter().map(|f| in_range_bucket(f, lo, hi)).collect();
            (name, ap_block(&sub))
        })
        .collect();
    Evaluation {
        ap30: all.ap30,
        ap50: all.ap50,
        ap70: all.ap70,
        frames: frames.len(),
        num_gt: all.num_gt,
        num_detections: all.num_detections,
        by_range,
        opencood: OpenCoodKeys {
            ap30: all.ap30,
            ap_50: all.ap50,
            ap_70: all.ap70,
        },
        sort: "global".into(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn bx(x: f64, y: f64) -> Box3 {
        Box3 {
            x,
            y,
            z: 0.8,
            l: 4.0,
            w: 2.0,
            h: 1.6,
            yaw: 0.0,
        }
    }
    fn det(b: Box3, score: f64) -> Detection {
        Detection { bbox: b, score }
    }

    #[test]
    fn perfect_detections_give_one_and_false_positives_give_zero() {
        let gt = vec![bx(0.0, 0.0), bx(10.0, 5.0), bx(-20.0, 3.0)];
        let perfect = FrameResult {
            detections: gt
                .iter()
                .enumerate()
                .map(|(i, b)| det(*b, 0.9 - 0.1 * i as f64))
                .collect(),
            gt: gt.clone(),
        };
        let e = evaluate(std::slice::from_ref(&perfect));
        assert_eq!((e.ap30, e.ap50, e.ap70), (1.0, 1.0, 1.0));
        let wrong = FrameResult {
            detections: vec![det(bx(40.0, 0.0), 0.9), det(bx(45.0, 0.0), 0.8)],
            gt,
        };
        assert_eq!(evaluate(&[wrong]).ap50, 0.0);
        // No GT and no detections: finite zeros, no NaN.
        let empty = evaluate(&[FrameResult::default()]);
        assert_eq!(empty.ap50, 0.0);
    }

    #[test]
    fn two_frame_case_matches_hand_computed_voc_ap() {
        // Frame A: GT a1, a2. Detections 0.9 on a1 (TP), 0.6 far away (FP).
        // Frame B: GT b1. Detections 0.8 on b1 (TP), 0.7 on b1 again (FP: used up).
        // Global order 0.9 TP, 0.8 TP, 0.7 FP, 0.6 FP over 3 GT:
        // recall 1/3, 2/3, 2/3, 2/3; precision 1, 1, 2/3, 1/2.
        // AP = 1/3 * 1 + 1/3 * 1 = 2/3 (a2 never found).
        let a = FrameResult {
            detections: vec![det(bx(0.0, 0.0), 0.9), det(bx(30.0, 0.0), 0.6)],
            gt: vec![bx(0.0, 0.0), bx(10.0, 0.0)],
        };
        let b = FrameResult {
            detections: vec![det(bx(5.0, 5.0), 0.8), det(bx(5.0, 5.0), 0.7)],
            gt: vec![bx(5.0, 5.0)],
        };
        assert!((evaluate(&[a.clone(), b.clone()]).ap50 - 2.0 / 3.0).abs() < 1e-12);
        // Now the FP of frame A outranks frame B's TP: order 0.9 TP, 0.85 FP,
        // 0.8 TP: precision 1, 1/2, 2/3 -> monotone 1, 2/3, 2/3; AP = 1/3 + 1/3 * 2/3 = 5/9.
        let mut a2 = a;
        a2.detections[1].score = 0.85;
        assert!((evaluate(&[a2, b]).ap50 - 5.0 / 9.0).abs() < 1e-12);
    }

    #[test]
    fn iou_exactly_at_the_threshold_counts_as_true_positive() {
        // 4x2 boxes shifted by 1 m: IoU exactly 0.6 -> TP at threshold 0.6.
        let gt = bx(0.0, 0.0);
        let d = det(bx(1.0, 0.0), 0.5);
        let m = match_frame(&[d], &[gt], 0.6);
        assert_eq!(m.scored, vec![(0.5, true)]);
        // Shifted by 8/3 m: inter 8/3, union 16 - 8/3 = 40/3, IoU 0.2: FP at 0.3.
        let far = det(bx(4.0 / 3.0 * 2.0, 0.0), 0.5);
        assert_eq!(match_frame(&[far], &[gt], 0.3).scored, vec![(0.5, false)]);
    }

    #[test]
    fn range_buckets_split_gt_and_detections() {
        let f = FrameResult {
            detections: vec![det(bx(10.0, 0.0), 0.9), det(bx(40.0, 0.0), 0.8)],
            gt: vec![bx(10.0, 0.0), bx(40.0, 0.0), bx(70.0, 0.0)],
        };
        let e = evaluate(&[f]);
        assert_eq!(e.by_range["0-30"].ap50, 1.0);
        assert_eq!(e.by_range["30-50"].ap50, 1.0);
        assert_eq!(e.by_range["50+"].ap50, 0.0);
        assert_eq!(e.by_range["50+"].num_gt, 1);
        assert!((e.ap50 - 2.0 / 3.0).abs() < 1e-12);
        assert_eq!(e.opencood.ap_50, e.ap50);
    }
}
