//! One training/evaluation sample: every agent's sensor data and ground
//! truth at one frame of one world, built straight from the simulator so the
//! dataset cache and `v2x eval` see identical inputs.

use crate::boxes::Box3;
use serde::{Deserialize, Serialize};
use sim::capture::{AgentCapture, SensorSelection, Simulator};
use sim::frames::yaw_of;
use sim::ground_truth::{Observation, is_evaluable, vehicle_boxes_in_agent_frame};
use sim::objects::ObjectClass;
use sim::world::WorldFrame;

/// A vehicle box in an agent's frame with what decides whether it counts.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct GtRecord {
    pub bbox: Box3,
    pub id: u32,
    /// The scenario-wide evaluation rule (`sim::ground_truth::is_evaluable`).
    pub evaluable: bool,
    /// Points this agent's own LiDAR put on the box.
    pub own_points: u32,
}

/// Per image column: what the nearest object seen there is.
pub const COLUMN_BACKGROUND: u8 = 0;
pub const COLUMN_VEHICLE: u8 = 1;
pub const COLUMN_DISTRACTOR: u8 = 2;

/// A camera's calibration and (optionally) its image.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CameraRecord {
    pub name: String,
    /// Optical frame -> agent frame.
    pub optical_to_agent: wire::Pose,
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    /// Row-major RGB, when images were requested.
    pub rgb: Option<Vec<u8>>,
    /// Per image column: [`COLUMN_VEHICLE`], [`COLUMN_DISTRACTOR`] or
    /// [`COLUMN_BACKGROUND`] for the nearest sizeable object in that column.
    pub column_labels: Option<Vec<u8>>,
}

/// One agent's view of a frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AgentSample {
    pub name: String,
    pub is_rsu: bool,
    pub ego: bool,
    /// Agent -> world: x, y, z, yaw.
    pub pose: [f64; 4],
    /// Agent-frame points [x, y, z, intensity] (empty without a LiDAR).
    pub points: Vec<[f32; 4]>,
    pub has_lidar: bool,
    pub gt: Vec<GtRecord>,
    pub cameras: Vec<CameraRecord>,
}

/// Every agent at one frame of one world.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Sample {
    pub seed: u64,
    pub frame: u64,
    pub agents: Vec<AgentSample>,
}

impl Sample {
    /// The ego agent's index.
    pub fn ego(&self) -> usize {
        self.agents.iter().position(|a| a.ego).unwrap_or(0)
    }
}

/// Pixels an object needs in an image to label its columns.
const MIN_COLUMN_OBJECT_PIXELS: u32 = 30;

/// Captures frame `frame` of the simulator's world for every agent. Cameras
/// are always rendered, because the evaluation rule counts camera pixels;
/// `keep_images` decides whether the pictures are kept in the sample.
pub fn capture_sample(sim: &Simulator, frame: u64, keep_images: bool) -> Sample {
    let wf = sim.frame(frame);
    let scene = sim::raycast::Scene::new(&wf.objects);
    let caps: Vec<AgentCapture> = (0..sim.scenario().agents.len())
        .map(|a| sim.capture_with(&wf, &scene, a, SensorSelection::ALL))
        .collect();
    let observations: Vec<Observation> = caps.iter().flat_map(|c| c.observations()).collect();
    let mut agents: Vec<AgentSample> = caps.iter().map(|c| agent_sample(sim, &wf, c, &observations)).collect();
    if !keep_images {
        for cam in agents.iter_mut().flat_map(|a| a.cameras.iter_mut()) {
            cam.rgb = None;
            cam.column_labels = None;
        }
    }
    Sample {
        seed: sim.scenario().world.seed,
        frame,
        agents,
    }
}

fn agent_sample(sim: &Simulator, wf: &WorldFrame, c: &AgentCapture, obs: &[Observation]) -> AgentSample {
    let cfg = &sim.scenario().agents[c.agent];
    let mut own: std::collections::BTreeMap<u32, u32> = std::collections::BTreeMap::new();
    let mut points = Vec::new();
    if let Some(l) = &c.lidar {
        points = points_in_agent_frame(l);
        for &label in l.cloud.labels.iter().filter(|&&l| l != 0) {
            *own.entry(label).or_insert(0) += 1;
        }
    }
    let gt = vehicle_boxes_in_agent_frame(wf, c.agent)
        .into_iter()
        .map(|b| GtRecord {
            bbox: Box3 {
                x: b.x,
                y: b.y,
                z: b.z,
                l: b.l,
                w: b.w,
                h: b.h,
                yaw: b.yaw,
            },
            id: b.id,
            evaluable: is_evaluable(b.id, obs),
            own_points: own.get(&b.id).copied().unwrap_or(0),
        })
        .collect();
    let cameras = c.cameras.iter().map(|k| camera_record(k, Some(wf))).collect();
    let p = &c.pose;
    AgentSample {
        name: cfg.name.clone(),
        is_rsu: cfg.kind == sim::scenario::AgentKind::Rsu,
        ego: cfg.ego,
        pose: [
            p.translation.vector.x,
            p.translation.vector.y,
            p.translation.vector.z,
            yaw_of(p),
        ],
        points,
        has_lidar: c.lidar.is_some(),
        gt,
        cameras,
    }
}

/// A LiDAR capture's points [x, y, z, intensity] in the agent frame.
pub fn points_in_agent_frame(l: &sim::capture::LidarCapture) -> Vec<[f32; 4]> {
    l.cloud
        .points
        .iter()
        .map(|p| {
            let q = l.sensor_to_agent * nalgebra::Point3::new(p[0] as f64, p[1] as f64, p[2] as f64);
            [q.x as f32, q.y as f32, q.z as f32, p[3]]
        })
        .collect()
}

/// A camera capture as a sample record: calibration, the picture when it
/// was rendered, and (given the world frame) per-column labels.
pub fn camera_record(k: &sim::capture::CameraCapture, wf: Option<&WorldFrame>) -> CameraRecord {
    CameraRecord {
        name: k.name.clone(),
        optical_to_agent: wire::Pose::from_isometry(&k.optical_to_agent),
        width: k.intrinsics.width,
        height: k.intrinsics.height,
        fx: k.intrinsics.fx,
        fy: k.intrinsics.fy,
        cx: k.intrinsics.cx,
        cy: k.intrinsics.cy,
        rgb: k.image.as_ref().map(|i| i.rgb.clone()),
        column_labels: match (&k.image, wf) {
            (Some(img), Some(wf)) => Some(column_labels(img, wf)),
            _ => None,
        },
    }
}

/// The nearest sizeable object's class per image column.
fn column_labels(img: &sim::camera::CameraImage, wf: &WorldFrame) -> Vec<u8> {
    let (w, h) = (img.width as usize, img.height as usize);
    let mut pixels: std::collections::HashMap<u32, u32> = std::collections::HashMap::new();
    for &id in img.instance.iter().filter(|&&i| i != 0) {
        *pixels.entry(id).or_insert(0) += 1;
    }
    (0..w)
        .map(|u| {
            let mut best = (f32::INFINITY, COLUMN_BACKGROUND);
            for v in 0..h {
                let i = v * w + u;
                let id = img.instance[i];
                if id == 0 || pixels.get(&id).copied().unwrap_or(0) < MIN_COLUMN_OBJECT_PIXELS {
                    continue;
                }
                let class = match wf.object(id).map(|o| o.class) {
                    Some(c) if c.is_vehicle() => COLUMN_VEHICLE,
                    Some(c) if c.is_distractor() => COLUMN_DISTRACTOR,
                    Some(ObjectClass::Building) | Some(_) | None => continue,
                };
                if img.depth[i] < best.0 {
                    best = (img.depth[i], class);
                }
            }
            best.1
        })
        .collect()
}

/// Hand-made samples for unit tests.
#[cfg(test)]
pub(crate) mod fixtures {
    use crate::boxes::Box3;

    /// An agent with one point at (1, 0, 0) and the given GT records.
    pub fn agent(name: &str, ego: bool, pose: [f64; 4], gt: Vec<super::GtRecord>) -> super::AgentSample {
        super::AgentSample {
            name: name.into(),
            is_rsu: !ego,
            ego,
            pose,
            points: vec![[1.0, 0.0, 0.0, 0.0]],
            has_lidar: true,
            gt,
            cameras: vec![],
        }
    }

    /// A 4 x 1.8 m car record at (x, 0) of the agent's frame.
    pub fn gt(id: u32, x: f64, own_points: u32, evaluable: bool) -> super::GtRecord {
        super::GtRecord {
            bbox: Box3 {
                x,
                y: 0.0,
                z: 0.8,
                l: 4.0,
                w: 1.8,
                h: 1.5,
                yaw: 0.0,
            },
            id,
            evaluable,
            own_points,
        }
    }
}
