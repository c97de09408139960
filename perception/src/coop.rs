//! The non-learned cooperative baselines on top of any single-agent
//! detector: early fusion (every agent's points moved into the ego frame and
//! merged before detection) and late fusion (every agent detects on its own,
//! boxes moved into the ego frame and merged by rotated NMS). Both use the
//! true relative poses of the sample; pose noise is the channel's business.

use crate::boxes::{Box3, Detection};
use crate::detector::LidarDetector;
use crate::nms::rotated_nms;
use crate::sample::{AgentSample, Sample};
use candle_core::Result;
use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};

/// Agent frame -> world of an agent sample.
pub fn agent_to_world(a: &AgentSample) -> Isometry3<f64> {
    pose_to_world(a.pose)
}

/// Agent frame -> world of a sample's pose `[x, y, z, yaw]`.
pub fn pose_to_world(pose: [f64; 4]) -> Isometry3<f64> {
    let [x, y, z, yaw] = pose;
    Isometry3::from_parts(
        Translation3::new(x, y, z),
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw),
    )
}

/// Maps `other`'s agent frame into `ego`'s.
pub fn ego_from(ego: &AgentSample, other: &AgentSample) -> Isometry3<f64> {
    agent_to_world(ego).inverse() * agent_to_world(other)
}

/// A box moved by a level rigid transform.
pub fn move_box(b: &Box3, t: &Isometry3<f64>) -> Box3 {
    let c = t * Point3::new(b.x, b.y, b.z);
    let yaw = b.yaw + t.rotation.euler_angles().2;
    Box3 {
        x: c.x,
        y: c.y,
        z: c.z,
        yaw: sim::frames::wrap_angle(yaw),
        ..*b
    }
}

/// Every LiDAR agent's points in the ego frame, ego first.
pub fn merged_points(s: &Sample) -> Vec<[f32; 4]> {
    let ego = &s.agents[s.ego()];
    let mut out = ego.points.clone();
    for (i, a) in s.agents.iter().enumerate() {
        if i == s.ego() || !a.has_lidar {
            continue;
        }
        let t = ego_from(ego, a);
        out.extend(a.points.iter().map(|p| {
            let q = t * Point3::new(p[0] as f64, p[1] as f64, p[2] as f64);
            [q.x as f32, q.y as f32, q.z as f32, p[3]]
        }));
    }
    out
}

/// Early fusion: detect on the merged cloud.
pub fn early(det: &LidarDetector, s: &Sample) -> Result<Vec<Detection>> {
    let pts = merged_points(s);
    Ok(det.detect(&[&pts])?.remove(0))
}

/// Late fusion: each LiDAR agent detects in its own frame; boxes move to the
/// ego frame and are merged by rotated NMS; only boxes inside the ego's grid stay.
pub fn late(det: &LidarDetector, s: &Sample) -> Result<Vec<Detection>> {
    let ego = &s.agents[s.ego()];
    let lidar_agents: Vec<&AgentSample> = s.agents.iter().filter(|a| a.has_lidar).collect();
    let clouds: Vec<&[[f32; 4]]> = lidar_agents.iter().map(|a| a.points.as_slice()).collect();
    let per_agent = det.detect(&clouds)?;
    let boxes: Vec<(&AgentSample, Vec<Detection>)> = lidar_agents.into_iter().zip(per_agent).collect();
    Ok(merge_boxes(&det.cfg, ego, &boxes))
}

/// Late fusion's merge: every agent's boxes (its own frame, at its pose)
/// moved into the ego frame, those inside the ego's grid kept, rotated NMS.
pub fn merge_boxes(
    cfg: &crate::config::ModelConfig,
    ego: &AgentSample,
    per_agent: &[(&AgentSample, Vec<Detection>)],
) -> Vec<Detection> {
    let mut all = Vec::new();
    for (a, dets) in per_agent {
        let t = ego_from(ego, a);
        all.extend(dets.iter().map(|d| Detection {
            bbox: move_box(&d.bbox, &t),
            score: d.score,
        }));
    }
    all.retain(|d| cfg.grid.contains(d.bbox.x, d.bbox.y));
    rotated_nms(all, cfg.nms_iou, cfg.max_detections)
}

/// Late fusion where some boxes are stale (a partner's older frame
/// standing in for its missing one): `fresh` merged as [`merge_boxes`]
/// does, then each stale box kept only where no fresh box overlaps it
/// (bird's-eye IoU at the NMS threshold), so stale data fills in objects
/// the fresh data lacks and never displaces a fresh box of the same object.
pub fn merge_boxes_fresh_first(
    cfg: &crate::config::ModelConfig,
    ego: &AgentSample,
    fresh: &[(&AgentSample, Vec<Detection>)],
    stale: &[(&AgentSample, Vec<Detection>)],
) -> Vec<Detection> {
    let mut kept = merge_boxes(cfg, ego, fresh);
    if stale.is_empty() {
        return kept;
    }
    let room = cfg.max_detections.saturating_sub(kept.len());
    let filling: Vec<Detection> = merge_boxes(cfg, ego, stale)
        .into_iter()
        .filter(|s| {
            kept.iter()
                .all(|f| crate::boxes::bev_iou(&f.bbox, &s.bbox) < cfg.nms_iou)
        })
        .take(room)
        .collect();
    kept.extend(filling);
    kept.sort_by(|a, b| b.score.total_cmp(&a.score));
    kept
}

#[cfg(test)]
mod tests {
    use super::*;

    fn agent(pose: [f64; 4], points: Vec<[f32; 4]>, ego: bool) -> AgentSample {
        AgentSample {
            name: if ego { "ego".into() } else { "rsu".into() },
            is_rsu: !ego,
            ego,
            pose,
            points,
            has_lidar: true,
            gt: vec![],
            cameras: vec![],
        }
    }

    #[test]
    fn points_and_boxes_move_into_the_ego_frame() {
        // The other agent stands at world (10, 5) facing +y; the ego at the origin facing +x.
        let s = Sample {
            seed: 0,
            frame: 0,
            agents: vec![
                agent([0.0, 0.0, 0.0, 0.0], vec![[1.0, 0.0, 0.5, 0.3]], true),
                agent(
                    [10.0, 5.0, 0.0, std::f64::consts::FRAC_PI_2],
                    vec![[2.0, 0.0, 1.0, 0.7]],
                    false,
                ),
            ],
        };
        let m = merged_points(&s);
        assert_eq!(m.len(), 2);
        // 2 m ahead of the other agent = world (10, 7).
        assert!((m[1][0] - 10.0).abs() < 1e-5 && (m[1][1] - 7.0).abs() < 1e-5 && m[1][2] == 1.0 && m[1][3] == 0.7);
        let t = ego_from(&s.agents[0], &s.agents[1]);
        let b = move_box(
            &Box3 {
                x: 2.0,
                y: 0.0,
                z: 0.8,
                l: 4.0,
                w: 2.0,
                h: 1.5,
                yaw: 0.0,
            },
            &t,
        );
        assert!((b.x - 10.0).abs() < 1e-9 && (b.y - 7.0).abs() < 1e-9);
        assert!((b.yaw - std::f64::consts::FRAC_PI_2).abs() < 1e-9);
    }
}
