//! Bird's-eye view of a frame, centred on one agent with its heading up:
//! ground surfaces, buildings, every agent's LiDAR points coloured by height,
//! ground-truth vehicles (green when evaluated, grey when no sensor sees them),
//! distractors (orange), agents (cyan) with their camera FOV wedges (yellow).

use super::canvas::Canvas;
use crate::capture::AgentCapture;
use crate::frame_truth::FrameTruth;
use crate::objects::ObjectClass;
use crate::roads::{RoadNetwork, Surface};
use crate::scenario::Scenario;
use crate::world::WorldFrame;
use nalgebra::{Isometry3, Point3, Vector3};

/// Which part of the world the picture shows.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BevView {
    /// Agent the view is centred on (x forward = up in the picture, y left = left).
    pub agent: usize,
    /// Half the side of the square shown, metres.
    pub half_extent_m: f64,
    pub pixels_per_m: f64,
}

impl BevView {
    fn size(&self) -> u32 {
        (2.0 * self.half_extent_m * self.pixels_per_m).round() as u32
    }

    /// Picture coordinates of a point in the view agent's frame.
    fn pixel_of(&self, p: &Point3<f64>) -> [f64; 2] {
        let c = self.size() as f64 / 2.0;
        [c - p.y * self.pixels_per_m, c - p.x * self.pixels_per_m]
    }
}

fn height_color(z: f64) -> [u8; 3] {
    // 0 m blue -> 1 m green -> 2 m yellow -> 3+ m red.
    let t = (z / 3.0).clamp(0.0, 1.0);
    let stops = [
        [40.0, 120.0, 255.0],
        [40.0, 220.0, 90.0],
        [250.0, 230.0, 40.0],
        [255.0, 60.0, 40.0],
    ];
    let s = t * 3.0;
    let i = (s.floor() as usize).min(2);
    let f = s - i as f64;
    std::array::from_fn(|k| (stops[i][k] * (1.0 - f) + stops[i + 1][k] * f) as u8)
}

/// Draws the bird's-eye view.
pub fn draw_bev(
    view: &BevView,
    scenario: &Scenario,
    roads: &RoadNetwork,
    wf: &WorldFrame,
    captures: &[AgentCapture],
    truth: &FrameTruth,
) -> Canvas {
    let size = view.size();
    let mut canvas = Canvas::new(size, size, [18, 18, 22]);
    let view_to_world = wf.agent_poses[view.agent];
    let world_to_view = view_to_world.inverse();

    // Ground surfaces.
    for py in 0..size {
        for px in 0..size {
            let c = size as f64 / 2.0;
            let x = (c - (py as f64 + 0.5)) / view.pixels_per_m;
            let y = (c - (px as f64 + 0.5)) / view.pixels_per_m;
            let w = view_to_world * Point3::new(x, y, 0.0);
            let col = match roads.surface_at(w.x, w.y) {
                Surface::Asphalt => [42, 42, 48],
                Surface::WhiteMarking => [95, 95, 100],
                Surface::YellowMarking => [95, 85, 40],
                Surface::Parking => [48, 48, 55],
                Surface::Sidewalk => [58, 56, 54],
                Surface::Verge => [22, 30, 22],
            };
            canvas.put(px as i64, py as i64, col);
        }
    }
    let footprint_px = |corners: [[f64; 2]; 4]| -> Vec<[f64; 2]> {
        corners
            .iter()
            .map(|c| view.pixel_of(&(world_to_view * Point3::new(c[0], c[1], 0.0))))
            .collect()
    };
    for o in wf.objects.iter().filter(|o| o.class == ObjectClass::Building) {
        canvas.fill_polygon(&footprint_px(o.geom.footprint()), [70, 70, 78]);
    }

    // LiDAR points of every agent, above-ground points coloured by height.
    for cap in captures {
        let Some(l) = &cap.lidar else { continue };
        let sensor_to_view: Isometry3<f64> = world_to_view * cap.pose * l.sensor_to_agent;
        for p in &l.cloud.points {
            let q = sensor_to_view * Point3::new(p[0] as f64, p[1] as f64, p[2] as f64);
            let [px, py] = view.pixel_of(&q);
            let col = if q.z < 0.15 { [90, 90, 100] } else { height_color(q.z) };
            canvas.put(px as i64, py as i64, col);
        }
    }

    // Ground truth and distractors.
    for t in &truth.objects {
        let o = wf.object(t.world_box.id).expect("truth comes from this frame");
        let poly = footprint_px(o.geom.footprint());
        let col = if o.agent.is_some() {
            [0, 230, 230]
        } else if o.class.is_distractor() {
            [255, 140, 0]
        } else if t.evaluable {
            [60, 255, 60]
        } else {
            [110, 110, 110]
        };
        canvas.polygon(&poly, col);
        if o.class.is_vehicle() {
            // Heading tick: centre to the middle of the front edge.
            let centre = [(poly[0][0] + poly[2][0]) / 2.0, (poly[0][1] + poly[2][1]) / 2.0];
            let front = [(poly[0][0] + poly[3][0]) / 2.0, (poly[0][1] + poly[3][1]) / 2.0];
            canvas.line(centre, front, col);
        }
    }

    // Agents: marker and camera FOV wedges.
    for (i, a) in scenario.agents.iter().enumerate() {
        let agent_to_view = world_to_view * wf.agent_poses[i];
        let c = view.pixel_of(&(agent_to_view * Point3::origin()));
        let r = 5.0;
        canvas.fill_polygon(
            &[[c[0] - r, c[1]], [c[0], c[1] - r], [c[0] + r, c[1]], [c[0], c[1] + r]],
            [0, 230, 230],
        );
        for cam in &a.cameras {
            let mount = crate::frames::mount_to_agent(&cam.mount);
            let apex = agent_to_view * mount * Point3::origin();
            let half = cam.hfov_deg.to_radians() / 2.0;
            for s in [-half, half] {
                let dir = agent_to_view.rotation * mount.rotation * Vector3::new(s.cos(), s.sin(), 0.0);
                let end = apex + Vector3::new(dir.x, dir.y, 0.0).normalize() * 25.0;
                canvas.line(view.pixel_of(&apex), view.pixel_of(&end), [240, 220, 40]);
            }
        }
    }
    canvas
}
