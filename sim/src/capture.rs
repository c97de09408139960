//! Sensor capture: what an agent's LiDAR and cameras produce at frame f,
//! computed from (scenario, agent, frame) alone so an agent process needs
//! nothing else. [`Simulator`] caches the seed-dependent world.

use crate::camera::{render, CameraImage, Intrinsics};
use crate::frames::{mount_to_agent, optical_to_body};
use crate::ground_truth::{Observation, SensorRef};
use crate::lidar::{Lidar, PointCloud};
use crate::raycast::Scene;
use crate::rng::{stream_rng, Stream};
use crate::scenario::Scenario;
use crate::world::{World, WorldFrame};
use nalgebra::Isometry3;

/// A LiDAR scan with its extrinsics.
#[derive(Debug, Clone)]
pub struct LidarCapture {
    /// LiDAR frame -> agent frame.
    pub sensor_to_agent: Isometry3<f64>,
    pub cloud: PointCloud,
}

/// A camera image with its calibration.
#[derive(Debug, Clone)]
pub struct CameraCapture {
    pub name: String,
    /// Optical frame (OpenCV) -> agent frame.
    pub optical_to_agent: Isometry3<f64>,
    pub intrinsics: Intrinsics,
    pub image: CameraImage,
}

/// Everything one agent senses in one frame.
#[derive(Debug, Clone)]
pub struct AgentCapture {
    pub agent: usize,
    pub frame: u64,
    /// Capture time, microseconds since frame 0.
    pub time_us: u64,
    /// Agent frame -> world (true pose; noise is the channel's business).
    pub pose: Isometry3<f64>,
    pub lidar: Option<LidarCapture>,
    pub cameras: Vec<CameraCapture>,
}

impl AgentCapture {
    /// Per-sensor visibility counts, for ground truth.
    pub fn observations(&self) -> Vec<Observation> {
        let mut out = Vec::new();
        if let Some(l) = &self.lidar {
            out.push(Observation::from_labels(self.agent, SensorRef::Lidar, &l.cloud.labels));
        }
        for (k, c) in self.cameras.iter().enumerate() {
            out.push(Observation::from_labels(self.agent, SensorRef::Camera(k), &c.image.instance));
        }
        out
    }
}

/// A scenario's world, ready to produce frames and captures.
#[derive(Debug, Clone)]
pub struct Simulator {
    scenario: Scenario,
    world: World,
    lidars: Vec<Option<Lidar>>,
}

impl Simulator {
    /// Prepares the world of a validated scenario.
    pub fn new(scenario: &Scenario) -> Simulator {
        Simulator {
            world: World::new(scenario),
            lidars: scenario.agents.iter().map(|a| a.lidar.as_ref().map(Lidar::new)).collect(),
            scenario: scenario.clone(),
        }
    }

    pub fn scenario(&self) -> &Scenario {
        &self.scenario
    }

    pub fn world(&self) -> &World {
        &self.world
    }

    /// The world at `frame`.
    pub fn frame(&self, frame: u64) -> WorldFrame {
        self.world.frame(frame)
    }

    /// What agent `agent` senses at `frame` (builds the frame itself).
    pub fn capture_agent(&self, agent: usize, frame: u64) -> AgentCapture {
        let wf = self.frame(frame);
        let scene = Scene::new(&wf.objects);
        self.capture(&wf, &scene, agent)
    }

    /// What every agent senses in `wf`, sharing one spatial index.
    pub fn capture_all(&self, wf: &WorldFrame) -> Vec<AgentCapture> {
        let scene = Scene::new(&wf.objects);
        (0..self.scenario.agents.len()).map(|a| self.capture(wf, &scene, a)).collect()
    }

    /// What agent `agent` senses in `wf`, given the frame's scene.
    pub fn capture(&self, wf: &WorldFrame, scene: &Scene, agent: usize) -> AgentCapture {
        let cfg = &self.scenario.agents[agent];
        let pose = wf.agent_poses[agent];
        let own = wf.agent_body(agent).map(|o| o.id);
        let roads = self.world.roads();
        let lidar = cfg.lidar.as_ref().zip(self.lidars[agent].as_ref()).map(|(spec, model)| {
            let sensor_to_agent = mount_to_agent(&spec.mount);
            let mut rng = stream_rng(
                self.scenario.world.seed,
                Stream::SensorNoise {
                    agent: agent as u32,
                    sensor: 0,
                    frame: wf.frame,
                },
            );
            let cloud = model.scan(scene, &wf.objects, roads, &(pose * sensor_to_agent), own, &mut rng);
            LidarCapture { sensor_to_agent, cloud }
        });
        let cameras = cfg
            .cameras
            .iter()
            .map(|c| {
                let optical_to_agent = mount_to_agent(&c.mount) * optical_to_body();
                let intrinsics = Intrinsics::from_hfov(c.width, c.height, c.hfov_deg);
                let image = render(scene, &wf.objects, roads, &intrinsics, &(pose * optical_to_agent), own);
                CameraCapture {
                    name: c.name.clone(),
                    optical_to_agent,
                    intrinsics,
                    image,
                }
            })
            .collect();
        AgentCapture {
            agent,
            frame: wf.frame,
            time_us: self.scenario.frame_time_us(wf.frame),
            pose,
            lidar,
            cameras,
        }
    }
}
