//! The world: static scenery from the seed, traffic and agent poses from the
//! frame index. `World::new` does the seed-dependent work once; `World::frame`
//! is cheap and pure, so every process computes the same frame f.

use crate::frames::ground_pose;
use crate::objects::{
    BoxGeom, Object, ObjectClass, ObjectId, sample_color, sample_distractor_class, sample_size, sample_vehicle_class,
};
use crate::rng::{Stream, stream_rng};
use crate::roads::{PARKING_WIDTH, Rect, RoadNetwork};
use crate::scenario::{AgentKind, Layout, Scenario};
use crate::traffic::{LaneTraffic, Reserved, populate_lane};
use nalgebra::Isometry3;
use rand::Rng;

/// Size of every agent vehicle's body (l, w, h), metres.
pub const AGENT_VEHICLE_SIZE: [f64; 3] = [4.6, 1.9, 1.6];

/// How an agent moves.
#[derive(Debug, Clone, PartialEq)]
enum AgentMotion {
    Lane { lane: usize, start: f64, speed: f64 },
    Fixed { x: f64, y: f64, yaw: f64 },
}

/// The world of one scenario: everything that depends only on the seed.
#[derive(Debug, Clone)]
pub struct World {
    roads: RoadNetwork,
    frame_rate_hz: f64,
    static_objects: Vec<Object>,
    lanes: Vec<(LaneTraffic, ObjectId)>,
    agents: Vec<AgentMotion>,
}

/// Everything at one frame: objects with their boxes and the agents' poses.
#[derive(Debug, Clone)]
pub struct WorldFrame {
    pub frame: u64,
    /// Seconds since frame 0.
    pub time_s: f64,
    /// All objects: agent vehicles, traffic, roadside objects, buildings.
    pub objects: Vec<Object>,
    /// Agent frame -> world, per scenario agent.
    pub agent_poses: Vec<Isometry3<f64>>,
}

impl WorldFrame {
    /// The object that is the body of agent `agent` (RSUs have none).
    pub fn agent_body(&self, agent: usize) -> Option<&Object> {
        self.objects.iter().find(|o| o.agent == Some(agent))
    }

    /// The object with instance id `id`.
    pub fn object(&self, id: ObjectId) -> Option<&Object> {
        self.objects.iter().find(|o| o.id == id)
    }
}

/// Id of agent `i`'s body; ids 1..=agents are reserved for agents.
fn agent_object_id(i: usize) -> ObjectId {
    i as ObjectId + 1
}

impl World {
    /// Builds the static world of `scenario` (validated).
    pub fn new(scenario: &Scenario) -> World {
        let cfg = &scenario.world;
        let roads = RoadNetwork::new(cfg.layout);
        let agents: Vec<AgentMotion> = scenario
            .agents
            .iter()
            .map(|a| match a.kind {
                AgentKind::Vehicle => AgentMotion::Lane {
                    lane: a.lane.unwrap_or(0),
                    start: a.start_m.unwrap_or(0.0),
                    speed: a.speed_mps.unwrap_or(0.0),
                },
                AgentKind::Rsu => {
                    let [x, y] = a.position.unwrap_or([0.0, 0.0]);
                    AgentMotion::Fixed {
                        x,
                        y,
                        yaw: a.yaw_deg.unwrap_or(0.0).to_radians(),
                    }
                }
            })
            .collect();
        let mut next_id = scenario.agents.len() as ObjectId + 1;
        let mut layout_rng = stream_rng(cfg.seed, Stream::Layout);
        let mut static_objects = Vec::new();
        if cfg.buildings {
            place_buildings(&roads, &mut layout_rng, &mut next_id, &mut static_objects);
        }
        place_roadside(
            &roads,
            cfg.roadside_density,
            cfg.distractor_share,
            &mut layout_rng,
            &mut next_id,
            &mut static_objects,
        );
        let (lo, hi) = match cfg.layout {
            Layout::Straight => (20.0, 30.0),
            Layout::Intersection => (7.0, 14.0),
            Layout::GridTown => (5.0, 11.0),
        };
        let mut lanes = Vec::new();
        for (li, lane) in roads.lanes().iter().enumerate() {
            let mut rng = stream_rng(cfg.seed, Stream::Lane(li as u32));
            let mut flow = rng.random_range(lo..hi);
            let mut reserved = Vec::new();
            for m in &agents {
                if let AgentMotion::Lane { lane: l, start, speed } = m
                    && *l == li
                {
                    flow = *speed;
                    reserved.push(Reserved {
                        s0: *start,
                        length: AGENT_VEHICLE_SIZE[0],
                    });
                }
            }
            let traffic = populate_lane(&mut rng, lane.length(), cfg.traffic_density, flow, &reserved);
            lanes.push((traffic, next_id));
            next_id += lanes.last().map_or(0, |(t, _)| t.vehicles.len() as ObjectId);
        }
        World {
            roads,
            frame_rate_hz: cfg.frame_rate_hz,
            static_objects,
            lanes,
            agents,
        }
    }

    /// The road network.
    pub fn roads(&self) -> &RoadNetwork {
        &self.roads
    }

    /// Pose of agent `i` at time `t` seconds (agent frame -> world).
    pub fn agent_pose(&self, i: usize, t: f64) -> Isometry3<f64> {
        match &self.agents[i] {
            AgentMotion::Lane { lane, start, speed } => {
                let l = &self.roads.lanes()[*lane];
                let [x, y] = l.point_at(start + speed * t);
                ground_pose(x, y, l.heading)
            }
            AgentMotion::Fixed { x, y, yaw } => ground_pose(*x, *y, *yaw),
        }
    }

    /// The world at `frame`.
    ///
    /// Crossing traffic may meet inside a junction; the vehicle of the
    /// lower-priority lane (agents first, then lanes in index order) is left
    /// out of that frame so boxes never overlap.
    pub fn frame(&self, frame: u64) -> WorldFrame {
        let t = frame as f64 / self.frame_rate_hz;
        let mut objects = Vec::with_capacity(self.static_objects.len() + 64);
        let agent_poses: Vec<_> = (0..self.agents.len()).map(|i| self.agent_pose(i, t)).collect();
        for (i, m) in self.agents.iter().enumerate() {
            if let AgentMotion::Lane { lane, speed, .. } = m {
                let l = &self.roads.lanes()[*lane];
                let p = agent_poses[i].translation.vector;
                objects.push(Object {
                    id: agent_object_id(i),
                    class: ObjectClass::Car,
                    geom: BoxGeom::on_ground(p.x, p.y, l.heading, AGENT_VEHICLE_SIZE),
                    color: [250, 250, 250],
                    velocity: [l.direction[0] * speed, l.direction[1] * speed],
                    agent: Some(i),
                });
            }
        }
        let mut in_junction: Vec<BoxGeom> = objects
            .iter()
            .filter(|o| self.roads.near_junction(o.geom.center[0], o.geom.center[1], 8.0))
            .map(|o| o.geom)
            .collect();
        for (li, (traffic, first_id)) in self.lanes.iter().enumerate() {
            let lane = &self.roads.lanes()[li];
            for (k, v) in traffic.vehicles.iter().enumerate() {
                let (s, speed) = v.state(traffic.flow_speed, t);
                let [x, y] = lane.point_at(s);
                let geom = BoxGeom::on_ground(x, y, lane.heading, v.size);
                if self.roads.near_junction(x, y, 8.0) {
                    if in_junction.iter().any(|g| g.footprints_overlap(&geom)) {
                        continue;
                    }
                    in_junction.push(geom);
                }
                objects.push(Object {
                    id: first_id + k as ObjectId,
                    class: v.class,
                    geom,
                    color: v.color,
                    velocity: [lane.direction[0] * speed, lane.direction[1] * speed],
                    agent: None,
                });
            }
        }
        objects.extend(self.static_objects.iter().cloned());
        WorldFrame {
            frame,
            time_s: t,
            objects,
            agent_poses,
        }
    }
}

/// Rectangular blocks of buildings between the road corridors.
fn place_buildings(roads: &RoadNetwork, rng: &mut crate::rng::SimRng, next_id: &mut ObjectId, out: &mut Vec<Object>) {
    let ext = roads.extent();
    let area = (ext.max[0] - ext.min[0]) * (ext.max[1] - ext.min[1]);
    let attempts = (area / 250.0) as usize;
    let mut placed: Vec<Rect> = Vec::new();
    for _ in 0..attempts {
        let size = sample_size(rng, ObjectClass::Building);
        let x = rng.random_range(ext.min[0]..ext.max[0]);
        let y = rng.random_range(ext.min[1]..ext.max[1]);
        let rect = Rect::spanning(
            [x - size[0] / 2.0, y - size[1] / 2.0],
            [x + size[0] / 2.0, y + size[1] / 2.0],
        );
        if roads.touches_corridor(&rect, 1.5) || placed.iter().any(|p| p.grown(2.0).overlaps(&rect)) {
            continue;
        }
        placed.push(rect);
        out.push(Object {
            id: *next_id,
            class: ObjectClass::Building,
            geom: BoxGeom::on_ground(x, y, 0.0, size),
            color: sample_color(rng, ObjectClass::Building),
            velocity: [0.0, 0.0],
            agent: None,
        });
        *next_id += 1;
    }
}

/// Parked vehicles and distractors along both curbs of every road. Parked
/// vehicles and containers stand in the parking strip; kiosks and hedges on
/// the sidewalk. Junction mouths stay clear.
fn place_roadside(
    roads: &RoadNetwork,
    density_per_km: f64,
    distractor_share: f64,
    rng: &mut crate::rng::SimRng,
    next_id: &mut ObjectId,
    out: &mut Vec<Object>,
) {
    if density_per_km <= 0.0 {
        return;
    }
    let ext = roads.extent();
    let mean_spacing = 1000.0 / density_per_km;
    for road in roads.roads() {
        for side in [-1.0f64, 1.0] {
            let mut cursor = road.from + rng.random_range(0.0..mean_spacing);
            while cursor < road.to {
                let distractor = rng.random::<f64>() < distractor_share;
                let class = if distractor {
                    sample_distractor_class(rng)
                } else {
                    sample_vehicle_class(rng)
                };
                let size = sample_size(rng, class);
                let color = sample_color(rng, class);
                let on_sidewalk = matches!(class, ObjectClass::Kiosk | ObjectClass::Hedge);
                let lateral = road.half_width()
                    + if on_sidewalk {
                        PARKING_WIDTH + 0.3 + size[1] / 2.0
                    } else {
                        PARKING_WIDTH / 2.0 + rng.random_range(-0.15..0.15)
                    };
                let along = cursor + size[0] / 2.0;
                let [x, y] = road.world(along, side * lateral);
                let heading = road.heading() + if side > 0.0 { std::f64::consts::PI } else { 0.0 };
                let yaw = heading + rng.random_range(-0.05..0.05);
                let geom = BoxGeom::on_ground(x, y, yaw, size);
                cursor = along + size[0] / 2.0 + 1.0 + -rng.random::<f64>().max(1e-12).ln() * mean_spacing;
                let clear_of_junctions = !roads.near_junction(x, y, 10.0 + size[0] / 2.0);
                let inside = ext.contains(x, y);
                let clear_of_others = !out.iter().any(|o: &Object| o.geom.footprints_overlap(&geom));
                let clear_of_other_roads = roads.roads().iter().all(|r| {
                    std::ptr::eq(r, road)
                        || !r.footprint(r.half_width() + 0.5).overlaps(&Rect::spanning(
                            [x - size[0] / 2.0, y - size[0] / 2.0],
                            [x + size[0] / 2.0, y + size[0] / 2.0],
                        ))
                });
                if clear_of_junctions && inside && clear_of_others && clear_of_other_roads {
                    out.push(Object {
                        id: *next_id,
                        class,
                        geom,
                        color,
                        velocity: [0.0, 0.0],
                        agent: None,
                    });
                    *next_id += 1;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scenario;
    use std::path::Path;

    pub(crate) fn dair_like() -> Scenario {
        let file = Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios/dair_like.toml");
        scenario::load(&file, &[]).unwrap()
    }

    #[test]
    fn frames_are_deterministic_and_seed_dependent() {
        let s = dair_like();
        let a = World::new(&s).frame(7);
        let b = World::new(&s).frame(7);
        assert_eq!(a.objects, b.objects);
        let mut s2 = s.clone();
        s2.world.seed += 1;
        let c = World::new(&s2).frame(7);
        assert_ne!(a.objects, c.objects);
    }

    #[test]
    fn no_two_footprints_overlap_and_ids_are_unique() {
        let mut s = dair_like();
        s.world.traffic_density = 80.0;
        let w = World::new(&s);
        for f in (0..200).step_by(10) {
            let fr = w.frame(f);
            let mut ids: Vec<_> = fr.objects.iter().map(|o| o.id).collect();
            ids.sort();
            ids.dedup();
            assert_eq!(ids.len(), fr.objects.len());
            let movers: Vec<_> = fr.objects.iter().filter(|o| o.class.is_vehicle()).collect();
            for (i, a) in movers.iter().enumerate() {
                for b in &movers[i + 1..] {
                    assert!(
                        !a.geom.footprints_overlap(&b.geom),
                        "frame {f}: {} overlaps {}",
                        a.id,
                        b.id
                    );
                }
            }
        }
    }

    #[test]
    fn world_has_the_expected_mix() {
        let s = dair_like();
        let fr = World::new(&s).frame(0);
        let count = |f: fn(ObjectClass) -> bool| fr.objects.iter().filter(|o| f(o.class)).count();
        assert!(count(ObjectClass::is_vehicle) > 20);
        assert!(count(ObjectClass::is_distractor) > 5);
        assert!(count(|c| c == ObjectClass::Building) > 10);
        assert!(
            fr.objects
                .iter()
                .any(|o| o.class.is_vehicle() && o.velocity == [0.0, 0.0]),
            "some parked"
        );
        let ego = s.ego_index();
        assert_eq!(fr.agent_body(ego).unwrap().id, 1);
    }

    #[test]
    fn agents_follow_their_motion() {
        let s = dair_like();
        let w = World::new(&s);
        let ego = s.ego_index();
        let p0 = w.frame(0).agent_poses[ego].translation.vector;
        let p10 = w.frame(10).agent_poses[ego].translation.vector;
        let speed = s.agents[ego].speed_mps.unwrap();
        assert!(((p10 - p0).norm() - speed * 10.0 / s.world.frame_rate_hz).abs() < 1e-9);
        for (i, a) in s.agents.iter().enumerate() {
            if a.kind == AgentKind::Rsu {
                assert_eq!(w.frame(0).agent_poses[i], w.frame(10).agent_poses[i]);
            }
        }
    }
}
