//! Evaluation of a detector on samples: the GT rule, per-frame results and
//! the AP block, shared by validation during training and `v2x eval`.

use crate::ap::{Evaluation, FrameResult, evaluate};
use crate::boxes::{Box3, Detection};
use crate::config::GridSpec;
use crate::sample::{AgentSample, GtRecord};
use serde::Serialize;

/// The boxes an agent is scored against: vehicles the scenario's evaluation
/// rule keeps (seen by any sensor of any agent) whose centre lies in the grid.
pub fn eval_gt(agent: &AgentSample, grid: &GridSpec) -> Vec<Box3> {
    eval_gt_of(&agent.gt, grid)
}

/// [`eval_gt`] of an agent's box records alone (as the fusion server's
/// ground-truth cache keeps them).
pub fn eval_gt_of(gt: &[GtRecord], grid: &GridSpec) -> Vec<Box3> {
    gt.iter()
        .filter(|g| g.evaluable && grid.contains(g.bbox.x, g.bbox.y))
        .map(|g| g.bbox)
        .collect()
}

/// The boxes a single-agent detector is trained on: vehicles its own LiDAR
/// put at least one point on, centre in the grid.
pub fn train_gt(agent: &AgentSample, grid: &GridSpec) -> Vec<Box3> {
    agent
        .gt
        .iter()
        .filter(|g| g.own_points > 0 && grid.contains(g.bbox.x, g.bbox.y))
        .map(|g| g.bbox)
        .collect()
}

/// One evaluated frame as written to detections.json.
#[derive(Debug, Clone, PartialEq, Serialize, serde::Deserialize)]
pub struct FrameDetections {
    pub seed: u64,
    pub frame: u64,
    /// The frame the boxes are expressed in (the ego agent's).
    pub agent: String,
    pub detections: Vec<Detection>,
    pub gt: Vec<Box3>,
}

/// Scores a set of frames.
pub fn score(frames: &[FrameDetections]) -> Evaluation {
    let results: Vec<FrameResult> = frames
        .iter()
        .map(|f| FrameResult {
            detections: f.detections.clone(),
            gt: f.gt.clone(),
        })
        .collect();
    evaluate(&results)
}
