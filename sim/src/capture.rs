//! Sensor capture: what an agent's LiDAR and cameras produce at frame f,
//! computed from (scenario, agent, frame) alone so an agent process needs
//! nothing else. [`Simulator`] caches the seed-dependent world.

use crate::camera::{CameraImage, Intrinsics, render};
use crate::frames::{mount_to_agent, optical_to_body};
use crate::ground_truth::{Observation, SensorRef};
use crate::lidar::{Lidar, PointCloud};
use crate::raycast::Scene;
use crate::rng::{Stream, stream_rng};
use crate::scenario::Scenario;
use crate::world::{World, WorldFrame};
use nalgebra::Isometry3;
use serde::{Deserialize, Serialize};

/// A LiDAR scan with its extrinsics.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LidarCapture {
    /// LiDAR frame -> agent frame.
    pub sensor_to_agent: Isometry3<f64>,
    pub cloud: PointCloud,
}

/// A camera image with its calibration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CameraCapture {
    pub name: String,
    /// Optical frame (OpenCV) -> agent frame.
    pub optical_to_agent: Isometry3<f64>,
    pub intrinsics: Intrinsics,
    /// The rendered image (`None` when the capture did not ask for images).
    pub image: Option<CameraImage>,
}

/// Which sensors a capture runs. Calibration is always filled in.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SensorSelection {
    pub lidar: bool,
    /// Render camera images (the expensive part of a capture).
    pub cameras: bool,
}

impl SensorSelection {
    /// Every sensor.
    pub const ALL: SensorSelection = SensorSelection {
        lidar: true,
        cameras: true,
    };
    /// LiDAR only; cameras keep their calibration but are not rendered.
    pub const LIDAR_ONLY: SensorSelection = SensorSelection {
        lidar: true,
        cameras: false,
    };
}

/// Everything one agent senses in one frame (serialisable, so a sweep's
/// runs can keep what the simulator produced: `agent::capture_cache`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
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
    /// The bytes its points, labels and images hold in memory (what keeping
    /// many captures costs; the calibration and the struct itself are
    /// negligible beside them).
    pub fn heap_bytes(&self) -> usize {
        let id = std::mem::size_of::<crate::objects::ObjectId>();
        let lidar = self
            .lidar
            .as_ref()
            .map_or(0, |l| l.cloud.points.len() * 16 + l.cloud.labels.len() * id);
        let cameras: usize = self
            .cameras
            .iter()
            .filter_map(|c| c.image.as_ref())
            .map(|i| i.rgb.len() + i.depth.len() * 4 + i.instance.len() * id)
            .sum();
        lidar + cameras
    }

    /// Per-sensor visibility counts, for ground truth.
    pub fn observations(&self) -> Vec<Observation> {
        let mut out = Vec::new();
        if let Some(l) = &self.lidar {
            out.push(Observation::from_labels(self.agent, SensorRef::Lidar, &l.cloud.labels));
        }
        for (k, c) in self.cameras.iter().enumerate() {
            if let Some(img) = &c.image {
                out.push(Observation::from_labels(
                    self.agent,
                    SensorRef::Camera(k),
                    &img.instance,
                ));
            }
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
            lidars: scenario
                .agents
                .iter()
                .map(|a| a.lidar.as_ref().map(Lidar::new))
                .collect(),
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

    /// What agent `agent` senses at `frame` with every sensor (builds the frame itself).
    pub fn capture_agent(&self, agent: usize, frame: u64) -> AgentCapture {
        self.capture_agent_with(agent, frame, SensorSelection::ALL)
    }

    /// What agent `agent` senses at `frame` with the selected sensors.
    pub fn capture_agent_with(&self, agent: usize, frame: u64, sensors: SensorSelection) -> AgentCapture {
        let wf = self.frame(frame);
        let scene = Scene::new(&wf.objects);
        self.capture_with(&wf, &scene, agent, sensors)
    }

    /// What every agent senses in `wf`, sharing one spatial index.
    pub fn capture_all(&self, wf: &WorldFrame) -> Vec<AgentCapture> {
        let scene = Scene::new(&wf.objects);
        (0..self.scenario.agents.len())
            .map(|a| self.capture(wf, &scene, a))
            .collect()
    }

    /// What agent `agent` senses in `wf` with every sensor, given the frame's scene.
    pub fn capture(&self, wf: &WorldFrame, scene: &Scene, agent: usize) -> AgentCapture {
        self.capture_with(wf, scene, agent, SensorSelection::ALL)
    }

    /// What agent `agent` senses in `wf` with the selected sensors.
    pub fn capture_with(&self, wf: &WorldFrame, scene: &Scene, agent: usize, sensors: SensorSelection) -> AgentCapture {
        let cfg = &self.scenario.agents[agent];
        let pose = wf.agent_poses[agent];
        let own = wf.agent_body(agent).map(|o| o.id);
        let roads = self.world.roads();
        let lidar = cfg
            .lidar
            .as_ref()
            .zip(self.lidars[agent].as_ref())
            .map(|(spec, model)| {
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
                let image = sensors
                    .cameras
                    .then(|| render(scene, &wf.objects, roads, &intrinsics, &(pose * optical_to_agent), own));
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

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::Path;

    fn dair(sets: &[&str]) -> Scenario {
        let file = Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios/dair_like.toml");
        let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
        crate::scenario::load(&file, &sets).unwrap()
    }

    fn bytes(c: &AgentCapture) -> (Vec<u8>, Vec<u8>) {
        let l = c.lidar.as_ref().unwrap();
        let pts: Vec<u8> = l.cloud.points.iter().flatten().flat_map(|v| v.to_le_bytes()).collect();
        let img: Vec<u8> = c
            .cameras
            .iter()
            .flat_map(|k| k.image.as_ref().unwrap().rgb.clone())
            .collect();
        (pts, img)
    }

    #[test]
    fn heap_bytes_count_points_labels_and_every_image_plane() {
        let s = dair(&[]);
        let c = Simulator::new(&s).capture_agent(0, 3);
        let points = c.lidar.as_ref().unwrap().cloud.len();
        let pixels: usize = c
            .cameras
            .iter()
            .map(|k| k.image.as_ref().map_or(0, |i| (i.width * i.height) as usize))
            .sum();
        assert!(points > 1000 && pixels > 1000, "{points} points, {pixels} pixels");
        // 16 bytes a point + a 4-byte label; 3 colour bytes, a 4-byte depth
        // and a 4-byte instance id a pixel.
        assert_eq!(c.heap_bytes(), points * 20 + pixels * 11);
    }

    #[test]
    fn same_seed_and_frame_give_identical_bytes_and_other_seeds_differ() {
        let s = dair(&[]);
        let a = Simulator::new(&s).capture_agent(1, 12);
        let b = Simulator::new(&s).capture_agent(1, 12);
        assert_eq!(bytes(&a), bytes(&b));
        assert_eq!(
            a.lidar.as_ref().unwrap().cloud.labels,
            b.lidar.as_ref().unwrap().cloud.labels
        );
        // One agent alone equals the same agent captured together with the others.
        let sim = Simulator::new(&s);
        let all = sim.capture_all(&sim.frame(12));
        assert_eq!(bytes(&all[1]), bytes(&a));
        let other = Simulator::new(&dair(&["world.seed=2025"])).capture_agent(1, 12);
        let (pa, ia) = bytes(&a);
        let (po, io) = bytes(&other);
        assert_ne!(pa, po);
        assert_ne!(ia, io);
        let later = Simulator::new(&s).capture_agent(0, 13);
        assert_ne!(bytes(&later), bytes(&Simulator::new(&s).capture_agent(0, 12)));
    }

    #[test]
    fn observations_match_labels_and_instance_images() {
        let s = dair(&[]);
        let c = Simulator::new(&s).capture_agent(0, 0);
        let obs = c.observations();
        assert_eq!(obs.len(), 2);
        let lidar_total: u32 = obs[0].counts.values().sum();
        let non_ground = c
            .lidar
            .as_ref()
            .unwrap()
            .cloud
            .labels
            .iter()
            .filter(|&&l| l != 0)
            .count();
        assert_eq!(lidar_total as usize, non_ground);
        let img = c.cameras[0].image.as_ref().unwrap();
        let cam_total: u32 = obs[1].counts.values().sum();
        assert_eq!(cam_total as usize, img.instance.iter().filter(|&&i| i != 0).count());
        assert!(!obs[0].counts.contains_key(&1), "the ego does not see its own body");
        assert_eq!(img.instance.len(), (img.width * img.height) as usize);
    }
}
