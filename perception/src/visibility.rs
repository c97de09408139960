//! Recall split by how the agents' LiDARs saw each ground-truth vehicle:
//! seen by the ego only, by partners only, by both, or by no LiDAR at all
//! (a camera saw it), and by how many LiDAR points all agents together put
//! on it. AP cannot be split this way (a false positive belongs to no GT
//! box), so each model is read at one operating point: the lowest score at
//! which its detections, pooled over all frames, still reach a target
//! precision at IoU 0.5. This is the diagnostic behind "where does early
//! fusion win over intermediate fusion" in docs/results.md.

use crate::ap::{FrameMatches, match_frame};
use crate::config::GridSpec;
use crate::eval::FrameDetections;
use crate::sample::Sample;
use serde::Serialize;
use std::collections::BTreeMap;

/// How the LiDARs of a frame saw one evaluated GT box.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct GtVisibility {
    /// Points the ego's own LiDAR put on it.
    pub ego_points: u32,
    /// Points every other agent's LiDAR put on it, summed.
    pub partner_points: u32,
    /// Some partner that put points on it has its centre inside that
    /// partner's own BEV grid (the area a partner's feature map or its own
    /// detections cover; its raw points reach further).
    pub in_partner_grid: bool,
}

impl GtVisibility {
    /// Which agents' LiDAR saw it: `ego_only`, `partners_only`, `both`, `no_lidar`.
    pub fn source(&self) -> &'static str {
        match (self.ego_points > 0, self.partner_points > 0) {
            (true, false) => "ego_only",
            (false, true) => "partners_only",
            (true, true) => "both",
            (false, false) => "no_lidar",
        }
    }

    /// For boxes a partner's LiDAR saw: `inside` or `outside` the grid of
    /// every partner that saw it; None for the others.
    pub fn partner_grid(&self) -> Option<&'static str> {
        (self.partner_points > 0).then_some(if self.in_partner_grid { "inside" } else { "outside" })
    }

    /// Points of all agents together, bucketed: `0`, `1-9`, `10-49`, `50+`.
    pub fn points_bucket(&self) -> &'static str {
        match self.ego_points + self.partner_points {
            0 => "0",
            1..=9 => "1-9",
            10..=49 => "10-49",
            _ => "50+",
        }
    }
}

/// The visibility of every box `eval::eval_gt` scores the ego against, in the
/// same order: the ego's own point count and its partners', matched by
/// vehicle id (a partner that does not list the vehicle put no point on it).
pub fn gt_visibility(s: &Sample, grid: &GridSpec) -> Vec<GtVisibility> {
    let ego_i = s.ego();
    let ego = &s.agents[ego_i];
    ego.gt
        .iter()
        .filter(|g| g.evaluable && grid.contains(g.bbox.x, g.bbox.y))
        .map(|g| {
            let seen_by_partners: Vec<_> = s
                .agents
                .iter()
                .enumerate()
                .filter(|(i, _)| *i != ego_i)
                .flat_map(|(_, a)| a.gt.iter().filter(|o| o.id == g.id && o.own_points > 0))
                .collect();
            GtVisibility {
                ego_points: g.own_points,
                partner_points: seen_by_partners.iter().map(|o| o.own_points).sum(),
                in_partner_grid: seen_by_partners.iter().any(|o| grid.contains(o.bbox.x, o.bbox.y)),
            }
        })
        .collect()
}

/// Recall of one stratum at the operating point.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct StratumRecall {
    pub num_gt: usize,
    pub recall50: f64,
    pub recall70: f64,
}

/// Recall by visibility at one operating point.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct VisibilityRecall {
    /// The precision (IoU 0.5, all frames pooled) the operating point keeps.
    pub target_precision: f64,
    /// Detections scoring at least this count; infinite when no score
    /// reaches the target precision.
    pub score_threshold: f64,
    pub by_source: BTreeMap<String, StratumRecall>,
    pub by_points: BTreeMap<String, StratumRecall>,
    /// Boxes a partner's LiDAR saw, by whether they lie in its own grid.
    pub by_partner_grid: BTreeMap<String, StratumRecall>,
}

/// The precision the operating point of `recall_by_visibility` keeps in
/// `v2x eval` reports.
pub const TARGET_PRECISION: f64 = 0.8;

/// The lowest score at which the pooled detections still have precision
/// >= `target` at IoU 0.5 (infinite when none does).
pub fn operating_score(frames: &[FrameDetections], target: f64) -> f64 {
    let m50: Vec<FrameMatches> = frames.iter().map(|f| match_frame(&f.detections, &f.gt, 0.5)).collect();
    operating_score_of(&m50, target)
}

/// [`operating_score`] from the frames' matches at IoU 0.5.
fn operating_score_of(m50: &[FrameMatches], target: f64) -> f64 {
    let mut all: Vec<(f64, bool)> = m50.iter().flat_map(|m| m.scored.iter().copied()).collect();
    all.sort_by(|a, b| b.0.total_cmp(&a.0));
    let (mut tp, mut threshold) = (0usize, f64::INFINITY);
    for (k, (score, is_tp)) in all.iter().enumerate() {
        tp += usize::from(*is_tp);
        if tp as f64 / (k + 1) as f64 >= target {
            threshold = *score;
        }
    }
    threshold
}

/// Recall per stratum of the frames' GT (`visibility[f]` aligned with
/// `frames[f].gt`) at the operating point of `target` precision.
///
/// Greedy matching in score order means the detections above the threshold
/// claim exactly the boxes they would claim alone, so one matching over all
/// detections serves every threshold.
pub fn recall_by_visibility(
    frames: &[FrameDetections],
    visibility: &[Vec<GtVisibility>],
    target: f64,
) -> VisibilityRecall {
    // The IoU-0.5 matching serves both the operating point and the recall.
    let m50: Vec<FrameMatches> = frames.iter().map(|f| match_frame(&f.detections, &f.gt, 0.5)).collect();
    let threshold = operating_score_of(&m50, target);
    // Per stratum: (gt, hit at 0.5, hit at 0.7).
    let mut by_source: BTreeMap<String, (usize, usize, usize)> = BTreeMap::new();
    let mut by_points: BTreeMap<String, (usize, usize, usize)> = BTreeMap::new();
    let mut by_partner_grid: BTreeMap<String, (usize, usize, usize)> = BTreeMap::new();
    for ((f, m50), vis) in frames.iter().zip(&m50).zip(visibility) {
        let (h50, h70) = (
            recalled(m50, threshold),
            recalled(&match_frame(&f.detections, &f.gt, 0.7), threshold),
        );
        for (j, v) in vis.iter().enumerate() {
            let mut strata = vec![(&mut by_source, v.source()), (&mut by_points, v.points_bucket())];
            if let Some(key) = v.partner_grid() {
                strata.push((&mut by_partner_grid, key));
            }
            for (map, key) in strata {
                let e = map.entry(key.to_string()).or_default();
                e.0 += 1;
                e.1 += usize::from(h50[j]);
                e.2 += usize::from(h70[j]);
            }
        }
    }
    let finish = |m: BTreeMap<String, (usize, usize, usize)>| {
        m.into_iter()
            .map(|(k, (n, a, b))| {
                (
                    k,
                    StratumRecall {
                        num_gt: n,
                        recall50: a as f64 / n as f64,
                        recall70: b as f64 / n as f64,
                    },
                )
            })
            .collect()
    };
    VisibilityRecall {
        target_precision: target,
        score_threshold: threshold,
        by_source: finish(by_source),
        by_points: finish(by_points),
        by_partner_grid: finish(by_partner_grid),
    }
}

/// Per GT box of a frame's matches: claimed by a detection scoring >= `threshold`.
fn recalled(m: &FrameMatches, threshold: f64) -> Vec<bool> {
    m.gt_matched_by
        .iter()
        .map(|m| m.is_some_and(|s| s >= threshold))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::boxes::{Box3, Detection};
    use crate::test_support::car_at as car;

    fn det(x: f64, score: f64) -> Detection {
        Detection { bbox: car(x), score }
    }

    fn frame(detections: Vec<Detection>, gt: Vec<Box3>) -> FrameDetections {
        FrameDetections {
            seed: 0,
            frame: 0,
            agent: "ego".into(),
            detections,
            gt,
        }
    }

    #[test]
    fn strata_name_the_agents_that_saw_the_box() {
        let v = |e, p| GtVisibility {
            ego_points: e,
            partner_points: p,
            in_partner_grid: true,
        };
        assert_eq!(v(3, 0).source(), "ego_only");
        assert_eq!(v(0, 3).source(), "partners_only");
        assert_eq!(v(1, 1).source(), "both");
        assert_eq!(v(0, 0).source(), "no_lidar");
        assert_eq!(v(5, 4).points_bucket(), "1-9");
        assert_eq!(v(5, 5).points_bucket(), "10-49");
        assert_eq!(v(49, 1).points_bucket(), "50+");
        assert_eq!(v(3, 0).partner_grid(), None);
        assert_eq!(v(0, 3).partner_grid(), Some("inside"));
    }

    #[test]
    fn visibility_matches_partners_by_vehicle_id() {
        use crate::sample::fixtures::{agent, gt as rec};
        let s = Sample {
            seed: 1,
            frame: 0,
            agents: vec![
                // The partner puts 6 points on vehicle 7 inside its grid and
                // 2 on vehicle 9 outside it (200 m ahead of it); it lists 8
                // without points.
                agent(
                    "rsu",
                    false,
                    [0.0; 4],
                    vec![rec(7, 0.0, 6, true), rec(8, 3.0, 0, true), rec(9, 200.0, 2, true)],
                ),
                agent(
                    "ego",
                    true,
                    [0.0; 4],
                    vec![
                        rec(7, 5.0, 4, true),
                        rec(8, 10.0, 0, true),
                        rec(9, 20.0, 0, true),
                        rec(10, 30.0, 9, false),
                        rec(11, 500.0, 9, true),
                    ],
                ),
            ],
        };
        let grid = crate::config::ModelConfig::cpu().grid;
        let v = gt_visibility(&s, &grid);
        // Not evaluable (10) and outside the grid (11) are dropped, as eval_gt does.
        assert_eq!(v.len(), crate::eval::eval_gt(&s.agents[1], &grid).len());
        assert_eq!(
            v.iter().map(|g| g.source()).collect::<Vec<_>>(),
            ["both", "no_lidar", "partners_only"]
        );
        assert_eq!(v[0].partner_points, 6);
        assert_eq!(v[0].points_bucket(), "10-49");
        assert_eq!(v[0].partner_grid(), Some("inside"));
        assert_eq!(v[1].partner_points, 0);
        assert_eq!(v[2].partner_grid(), Some("outside"));
    }

    #[test]
    fn operating_point_keeps_the_target_precision() {
        // Scores 0.9 TP, 0.8 FP, 0.7 TP, 0.6 FP: precision 1, 1/2, 2/3, 1/2.
        let f = frame(
            vec![det(0.0, 0.9), det(30.0, 0.8), det(10.0, 0.7), det(40.0, 0.6)],
            vec![car(0.0), car(10.0), car(20.0)],
        );
        assert_eq!(operating_score(std::slice::from_ref(&f), 0.6), 0.7);
        assert_eq!(operating_score(std::slice::from_ref(&f), 0.9), 0.9);
        assert_eq!(operating_score(std::slice::from_ref(&f), 1.01), f64::INFINITY);
    }

    #[test]
    fn recall_counts_only_boxes_claimed_above_the_operating_point() {
        // GT 0 (ego only) found at 0.9; GT 1 (both) found at 0.7; GT 2
        // (partners only) found at 0.5 after two false positives.
        let f = frame(
            vec![
                det(0.0, 0.9),
                det(10.0, 0.7),
                det(50.0, 0.65),
                det(60.0, 0.6),
                det(20.0, 0.5),
            ],
            vec![car(0.0), car(10.0), car(20.0)],
        );
        let vis = vec![
            GtVisibility {
                ego_points: 20,
                partner_points: 0,
                in_partner_grid: false,
            },
            GtVisibility {
                ego_points: 2,
                partner_points: 3,
                in_partner_grid: true,
            },
            GtVisibility {
                ego_points: 0,
                partner_points: 60,
                in_partner_grid: false,
            },
        ];
        // Precision 1, 1, 2/3, 1/2, 3/5: at 0.6 target the point is score 0.5.
        let r = recall_by_visibility(std::slice::from_ref(&f), std::slice::from_ref(&vis), 0.6);
        assert_eq!(r.score_threshold, 0.5);
        assert_eq!(r.by_source["partners_only"].recall50, 1.0);
        // At 0.9 target only the first two count (precision 1 down to 0.7).
        let r = recall_by_visibility(std::slice::from_ref(&f), std::slice::from_ref(&vis), 0.9);
        assert_eq!(r.score_threshold, 0.7);
        assert_eq!(r.by_source["ego_only"].recall50, 1.0);
        assert_eq!(r.by_source["both"].recall70, 1.0);
        assert_eq!(r.by_source["partners_only"].recall50, 0.0);
        assert_eq!(r.by_points["1-9"].num_gt, 1);
        assert_eq!(r.by_points["10-49"].recall50, 1.0);
        assert_eq!(r.by_points["50+"].recall50, 0.0);
        assert_eq!(r.by_partner_grid["inside"].recall50, 1.0);
        assert_eq!(r.by_partner_grid["outside"].num_gt, 1);
        assert_eq!(r.by_partner_grid["outside"].recall50, 0.0);
    }
}
