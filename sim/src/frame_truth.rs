//! The per-frame ground-truth record (`gt.json`): agents and their poses,
//! every vehicle and distractor with its world box and what each sensor saw of
//! it, whether it is evaluated, and the vehicle boxes in each agent's frame.

use crate::capture::AgentCapture;
use crate::frames::yaw_of;
use crate::ground_truth::{GtBox, Observation, SensorRef, is_evaluable, vehicle_boxes_in_agent_frame, world_box};
use crate::objects::ObjectClass;
use crate::scenario::{AgentKind, Scenario};
use crate::world::WorldFrame;
use serde::Serialize;
use std::collections::BTreeMap;

/// A level pose: position and heading.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Pose2 {
    pub x: f64,
    pub y: f64,
    pub z: f64,
    pub yaw: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct AgentTruth {
    pub name: String,
    pub kind: AgentKind,
    pub ego: bool,
    /// Agent frame -> world.
    pub pose: Pose2,
    /// LiDAR points in this frame's scan.
    pub lidar_points: usize,
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ObjectTruth {
    #[serde(flatten)]
    pub world_box: GtBox,
    pub is_vehicle: bool,
    pub moving: bool,
    /// LiDAR points per agent name (only agents that saw it).
    pub lidar_points: BTreeMap<String, u32>,
    /// Camera pixels per "agent/camera" (only cameras that saw it).
    pub camera_pixels: BTreeMap<String, u32>,
    /// The evaluation rule's verdict (see `ground_truth::is_evaluable`).
    pub evaluable: bool,
}

/// Everything `gt.json` holds for one frame.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FrameTruth {
    pub frame: u64,
    pub time_us: u64,
    pub seed: u64,
    pub agents: Vec<AgentTruth>,
    /// Vehicles and distractors (buildings are left out).
    pub objects: Vec<ObjectTruth>,
    /// Vehicle boxes in each agent's frame (its own body left out), by agent name.
    pub boxes_by_agent: BTreeMap<String, Vec<GtBox>>,
}

impl FrameTruth {
    /// Builds the record from a frame and every agent's capture of it.
    pub fn new(scenario: &Scenario, wf: &WorldFrame, captures: &[AgentCapture]) -> FrameTruth {
        let observations: Vec<Observation> = captures.iter().flat_map(|c| c.observations()).collect();
        let agent_name = |i: usize| scenario.agents[i].name.clone();
        let objects = wf
            .objects
            .iter()
            .filter(|o| o.class != ObjectClass::Building)
            .map(|o| {
                let mut lidar_points = BTreeMap::new();
                let mut camera_pixels = BTreeMap::new();
                for obs in &observations {
                    let Some(&n) = obs.counts.get(&o.id) else { continue };
                    match obs.sensor {
                        SensorRef::Lidar => {
                            lidar_points.insert(agent_name(obs.agent), n);
                        }
                        SensorRef::Camera(k) => {
                            let cam = &scenario.agents[obs.agent].cameras[k].name;
                            camera_pixels.insert(format!("{}/{cam}", agent_name(obs.agent)), n);
                        }
                    }
                }
                ObjectTruth {
                    world_box: world_box(o),
                    is_vehicle: o.class.is_vehicle(),
                    moving: o.velocity != [0.0, 0.0],
                    lidar_points,
                    camera_pixels,
                    evaluable: is_evaluable(o.id, &observations),
                }
            })
            .collect();
        let agents = scenario
            .agents
            .iter()
            .enumerate()
            .map(|(i, a)| {
                let p = &wf.agent_poses[i];
                AgentTruth {
                    name: a.name.clone(),
                    kind: a.kind,
                    ego: a.ego,
                    pose: Pose2 {
                        x: p.translation.vector.x,
                        y: p.translation.vector.y,
                        z: p.translation.vector.z,
                        yaw: yaw_of(p),
                    },
                    lidar_points: captures
                        .get(i)
                        .and_then(|c| c.lidar.as_ref())
                        .map_or(0, |l| l.cloud.len()),
                }
            })
            .collect();
        let boxes_by_agent = (0..scenario.agents.len())
            .map(|i| (agent_name(i), vehicle_boxes_in_agent_frame(wf, i)))
            .collect();
        FrameTruth {
            frame: wf.frame,
            time_us: scenario.frame_time_us(wf.frame),
            seed: scenario.world.seed,
            agents,
            objects,
            boxes_by_agent,
        }
    }

    /// Number of vehicles, and how many of them are evaluated.
    pub fn vehicle_counts(&self) -> (usize, usize) {
        let v: Vec<_> = self.objects.iter().filter(|o| o.is_vehicle).collect();
        (v.len(), v.iter().filter(|o| o.evaluable).count())
    }
}
