//! Detection at the fusion server: turns what actually arrived for a frame
//! (decoded points and the pose each message carries, noise included) into a
//! cooperative sample, runs the scenario's detector on it and scores it
//! against the frame's ground truth, which the server computes itself from
//! the scenario (it never travels over the channel).

use nalgebra::{Quaternion, UnitQuaternion};
use perception::ap::Evaluation;
use perception::boxes::Detection;
use perception::detector::LidarDetector;
use perception::eval::{FrameDetections, eval_gt, score};
use perception::sample::{AgentSample, Sample, capture_sample};
use sim::capture::Simulator;
use sim::scenario::{DetectorArch, Scenario};
use std::path::{Path, PathBuf};

/// Why detection could not start.
#[derive(Debug, thiserror::Error)]
pub enum DetectionError {
    #[error("model.weights = {path}: {source}")]
    Weights {
        path: PathBuf,
        #[source]
        source: perception::error::PerceptionError,
    },
    #[error("{0}")]
    Model(#[from] candle_core::Error),
}

/// What one sender delivered for a frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Received {
    pub sender: usize,
    /// The header's pose [x, y, z, qx, qy, qz, qw] (agent -> world, as transmitted).
    pub pose: [f64; 7],
    /// Decoded agent-frame points [x, y, z, intensity].
    pub points: Vec<[f32; 4]>,
}

/// The server-side detector and its scores so far.
pub struct FrameDetector {
    arch: DetectorArch,
    det: LidarDetector,
    sim: Simulator,
    ego: usize,
    names: Vec<String>,
    frames: Vec<FrameDetections>,
}

fn yaw_of(pose: &[f64; 7]) -> f64 {
    let q = UnitQuaternion::from_quaternion(Quaternion::new(pose[6], pose[3], pose[4], pose[5]));
    q.euler_angles().2
}

impl FrameDetector {
    /// Loads the detector the scenario asks for (`None` when it asks for none).
    pub fn new(scenario: &Scenario, weights_default: &Path) -> Result<Option<FrameDetector>, DetectionError> {
        if scenario.model.detector == DetectorArch::None {
            return Ok(None);
        }
        let path = scenario
            .model
            .weights
            .as_ref()
            .map(PathBuf::from)
            .unwrap_or_else(|| weights_default.to_path_buf());
        let det =
            LidarDetector::load(&path, "single_lidar").map_err(|source| DetectionError::Weights { path, source })?;
        Ok(Some(FrameDetector {
            arch: scenario.model.detector,
            det,
            sim: Simulator::new(scenario),
            ego: scenario.ego_index(),
            names: scenario.agents.iter().map(|a| a.name.clone()).collect(),
            frames: Vec::new(),
        }))
    }

    /// Detects on frame `frame` from what arrived and records the result.
    /// Without the ego's own points (ego down) the frame has no detections.
    pub fn on_frame(&mut self, frame: u64, received: &[Received]) -> Result<&FrameDetections, DetectionError> {
        let truth = capture_sample(&self.sim, frame, false);
        let gt = eval_gt(&truth.agents[self.ego], &self.det.cfg.grid);
        let as_agent = |r: &Received| AgentSample {
            name: self.names[r.sender].clone(),
            is_rsu: false,
            ego: r.sender == self.ego,
            pose: [r.pose[0], r.pose[1], r.pose[2], yaw_of(&r.pose)],
            points: r.points.clone(),
            has_lidar: true,
            gt: vec![],
            cameras: vec![],
        };
        let ego = received.iter().find(|r| r.sender == self.ego);
        let detections: Vec<Detection> = match (ego, self.arch) {
            (None, _) | (_, DetectorArch::None) => Vec::new(),
            (Some(e), DetectorArch::SingleLidar) => self.det.detect(&[&e.points])?.remove(0),
            (Some(e), DetectorArch::Early) => {
                let mut agents = vec![as_agent(e)];
                agents.extend(received.iter().filter(|r| r.sender != self.ego).map(as_agent));
                let s = Sample {
                    seed: truth.seed,
                    frame,
                    agents,
                };
                perception::coop::early(&self.det, &s)?
            }
        };
        self.frames.push(FrameDetections {
            seed: truth.seed,
            frame,
            agent: self.names[self.ego].clone(),
            detections,
            gt,
        });
        Ok(self.frames.last().expect("just pushed"))
    }

    /// AP over every frame so far.
    pub fn evaluation(&self) -> Evaluation {
        score(&self.frames)
    }

    pub fn frames(&self) -> &[FrameDetections] {
        &self.frames
    }

    pub fn arch(&self) -> &'static str {
        self.arch.name()
    }
}
