//! Rotated non-maximum suppression on exact BEV IoU.

use crate::boxes::{Detection, bev_iou};

/// Keeps detections in descending score order, dropping any whose BEV IoU
/// with an already kept one exceeds `iou_threshold`; at most `max_keep`
/// survive (the reference keeps the top 1000 before NMS at IoU 0.05).
pub fn rotated_nms(mut dets: Vec<Detection>, iou_threshold: f64, max_keep: usize) -> Vec<Detection> {
    dets.sort_by(|a, b| b.score.total_cmp(&a.score));
    let mut kept: Vec<Detection> = Vec::new();
    for d in dets {
        if kept.len() >= max_keep {
            break;
        }
        if kept.iter().all(|k| bev_iou(&k.bbox, &d.bbox) <= iou_threshold) {
            kept.push(d);
        }
    }
    kept
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::boxes::Box3;

    fn det(x: f64, yaw: f64, score: f64) -> Detection {
        Detection {
            bbox: Box3 {
                x,
                y: 0.0,
                z: 0.8,
                l: 4.0,
                w: 2.0,
                h: 1.6,
                yaw,
            },
            score,
        }
    }

    #[test]
    fn overlapping_boxes_collapse_to_the_best_and_separate_ones_survive() {
        let dets = vec![
            det(0.0, 0.0, 0.5),
            det(0.3, 0.1, 0.9),
            det(10.0, 0.0, 0.7),
            det(0.0, 1.5, 0.6),
        ];
        let kept = rotated_nms(dets, 0.05, 100);
        let scores: Vec<f64> = kept.iter().map(|d| d.score).collect();
        assert_eq!(scores, vec![0.9, 0.7]);
        let capped = rotated_nms(vec![det(0.0, 0.0, 0.5), det(20.0, 0.0, 0.4)], 0.05, 1);
        assert_eq!(capped.len(), 1);
    }
}
