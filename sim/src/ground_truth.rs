//! Ground truth: vehicle boxes in any agent's frame, what each sensor saw of
//! each object, and the single rule deciding which objects are evaluated.

use crate::frames::yaw_of;
use crate::objects::{BoxGeom, ObjectClass, ObjectId};
use crate::world::WorldFrame;
use nalgebra::{Isometry3, Point3};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// LiDAR points an object needs from one sensor to count as seen.
pub const MIN_LIDAR_POINTS: u32 = 1;
/// Camera pixels an object needs from one camera to count as seen.
pub const MIN_CAMERA_PIXELS: u32 = 30;

/// A ground-truth box in some frame: (x, y, z) is the box centre, yaw is about
/// that frame's z axis.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct GtBox {
    pub id: ObjectId,
    pub class: ObjectClass,
    pub x: f64,
    pub y: f64,
    pub z: f64,
    pub l: f64,
    pub w: f64,
    pub h: f64,
    pub yaw: f64,
}

impl GtBox {
    /// The geometry as a box (in this box's frame).
    pub fn geom(&self) -> BoxGeom {
        BoxGeom {
            center: [self.x, self.y, self.z],
            size: [self.l, self.w, self.h],
            yaw: self.yaw,
        }
    }
}

/// Expresses a box given in frame A in frame B, where `b_from_a` maps A
/// coordinates to B. Both frames must be level (z up), as agent frames are.
pub fn transform_box(b: &GtBox, b_from_a: &Isometry3<f64>) -> GtBox {
    let c = b_from_a * Point3::new(b.x, b.y, b.z);
    GtBox {
        x: c.x,
        y: c.y,
        z: c.z,
        yaw: crate::frames::wrap_angle(b.yaw + yaw_of(b_from_a)),
        ..*b
    }
}

/// Which sensor an observation came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "kind", content = "index")]
pub enum SensorRef {
    Lidar,
    Camera(usize),
}

/// What one sensor of one agent saw: LiDAR points or camera pixels per object.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Observation {
    pub agent: usize,
    pub sensor: SensorRef,
    pub counts: BTreeMap<ObjectId, u32>,
}

impl Observation {
    /// Counts the ids in a LiDAR label list or an instance image (0 = nothing).
    pub fn from_labels(agent: usize, sensor: SensorRef, labels: &[ObjectId]) -> Observation {
        let mut counts = BTreeMap::new();
        for &l in labels.iter().filter(|&&l| l != 0) {
            *counts.entry(l).or_insert(0) += 1;
        }
        Observation { agent, sensor, counts }
    }

    /// Whether this sensor alone sees object `id` well enough.
    pub fn sees(&self, id: ObjectId) -> bool {
        let n = self.counts.get(&id).copied().unwrap_or(0);
        match self.sensor {
            SensorRef::Lidar => n >= MIN_LIDAR_POINTS,
            SensorRef::Camera(_) => n >= MIN_CAMERA_PIXELS,
        }
    }
}

/// The evaluation rule, the same for every method: an object counts when any
/// sensor of the scenario's agents sees it, i.e. at least
/// [`MIN_LIDAR_POINTS`] LiDAR point or [`MIN_CAMERA_PIXELS`] camera pixels
/// from a single sensor. Objects no sensor sees are neither required nor
/// penalised.
pub fn is_evaluable(id: ObjectId, observations: &[Observation]) -> bool {
    observations.iter().any(|o| o.sees(id))
}

/// Vehicle boxes of a frame in the frame of agent `agent` (agent frame: level,
/// origin on the ground under the agent). The agent's own body is left out.
pub fn vehicle_boxes_in_agent_frame(frame: &WorldFrame, agent: usize) -> Vec<GtBox> {
    let agent_from_world = frame.agent_poses[agent].inverse();
    frame
        .objects
        .iter()
        .filter(|o| o.class.is_vehicle() && o.agent != Some(agent))
        .map(|o| transform_box(&world_box(o), &agent_from_world))
        .collect()
}

/// An object's box in the world frame.
pub fn world_box(o: &crate::objects::Object) -> GtBox {
    GtBox {
        id: o.id,
        class: o.class,
        x: o.geom.center[0],
        y: o.geom.center[1],
        z: o.geom.center[2],
        l: o.geom.size[0],
        w: o.geom.size[1],
        h: o.geom.size[2],
        yaw: o.geom.yaw,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frames::ground_pose;

    #[test]
    fn boxes_round_trip_agent_world_agent() {
        let b = GtBox {
            id: 3,
            class: ObjectClass::Car,
            x: 12.5,
            y: -3.25,
            z: 0.8,
            l: 4.5,
            w: 1.8,
            h: 1.6,
            yaw: 2.9,
        };
        for (ax, ay, ayaw) in [(0.0, 0.0, 0.0), (105.3, -47.1, 2.2), (-3.0, 88.0, -3.1)] {
            let agent_to_world = ground_pose(ax, ay, ayaw);
            let w = transform_box(&b, &agent_to_world);
            let back = transform_box(&w, &agent_to_world.inverse());
            for (p, q) in [(b.x, back.x), (b.y, back.y), (b.z, back.z)] {
                assert!((p - q).abs() < 1e-9);
            }
            assert!(crate::frames::wrap_angle(b.yaw - back.yaw).abs() < 1e-9);
            // And through a second agent: A -> world -> B -> world -> A.
            let other = ground_pose(-20.0, 5.0, 0.7);
            let in_b = transform_box(&w, &other.inverse());
            let again = transform_box(&transform_box(&in_b, &other), &agent_to_world.inverse());
            assert!((again.x - b.x).abs() < 1e-9 && (again.y - b.y).abs() < 1e-9);
            assert!(crate::frames::wrap_angle(again.yaw - b.yaw).abs() < 1e-9);
        }
    }

    #[test]
    fn evaluation_rule_thresholds() {
        let lidar = Observation::from_labels(0, SensorRef::Lidar, &[0, 0, 4, 5, 5]);
        let cam = Observation::from_labels(1, SensorRef::Camera(0), &[[6u32; 30].as_slice(), &[7u32; 29]].concat());
        let obs = [lidar, cam];
        assert!(is_evaluable(4, &obs), "one LiDAR point is enough");
        assert!(is_evaluable(6, &obs), "30 pixels are enough");
        assert!(!is_evaluable(7, &obs), "29 pixels are not");
        assert!(!is_evaluable(8, &obs));
        assert_eq!(obs[0].counts.get(&5), Some(&2));
    }
}
