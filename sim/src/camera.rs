//! The pinhole camera: intrinsics from image size and horizontal FOV, and a
//! ray-traced renderer producing RGB (Lambert shading under a fixed sun, haze,
//! sky gradient), depth (optical-axis z, metres) and instance-id images.
//!
//! Pixel (u, v) covers [u, u + 1) x [v, v + 1); its centre is (u + 0.5, v + 0.5).
//! Column 0 is the left edge of the FOV, row 0 the top.

use crate::materials::appearance;
use crate::objects::{Object, ObjectId};
use crate::raycast::{Scene, Target};
use crate::roads::RoadNetwork;
use nalgebra::{Isometry3, Point3, Vector3};
use serde::{Deserialize, Serialize};

/// Farthest distance the renderer looks, metres.
pub const FAR: f64 = 300.0;

/// Pinhole intrinsics.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Intrinsics {
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
}

impl Intrinsics {
    /// Square pixels, principal point at the image centre, focal length from
    /// the horizontal FOV: fx = (W / 2) / tan(hfov / 2).
    pub fn from_hfov(width: u32, height: u32, hfov_deg: f64) -> Intrinsics {
        let fx = width as f64 / 2.0 / (hfov_deg.to_radians() / 2.0).tan();
        Intrinsics {
            width,
            height,
            fx,
            fy: fx,
            cx: width as f64 / 2.0,
            cy: height as f64 / 2.0,
        }
    }

    /// Continuous pixel coordinates of a point in the optical frame, if it is
    /// in front of the camera.
    pub fn project(&self, p: &Point3<f64>) -> Option<[f64; 2]> {
        (p.z > 1e-9).then(|| [self.fx * p.x / p.z + self.cx, self.fy * p.y / p.z + self.cy])
    }

    /// Unit ray through continuous pixel coordinates (u, v), optical frame.
    pub fn ray(&self, u: f64, v: f64) -> Vector3<f64> {
        Vector3::new((u - self.cx) / self.fx, (v - self.cy) / self.fy, 1.0).normalize()
    }

    /// Vertical field of view, radians.
    pub fn vfov(&self) -> f64 {
        2.0 * (self.height as f64 / 2.0 / self.fy).atan()
    }
}

/// A rendered image with its depth and instance ids, row-major.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CameraImage {
    pub width: u32,
    pub height: u32,
    /// RGB, 3 bytes per pixel.
    pub rgb: Vec<u8>,
    /// Optical-axis depth in metres; 0 where the ray sees the sky.
    pub depth: Vec<f32>,
    /// Id of the object seen; 0 for ground and sky.
    pub instance: Vec<ObjectId>,
}

const SUN: [f64; 3] = [0.42, 0.30, 0.86];
const SKY_HORIZON: [f64; 3] = [0.80, 0.85, 0.92];
const SKY_ZENITH: [f64; 3] = [0.38, 0.55, 0.85];

/// Linear 0..=1 -> 8-bit gamma 2.2, through a table (a powf per channel was a
/// fifth of the render time).
fn to_srgb(v: f64) -> u8 {
    const STEPS: usize = 4096;
    static TABLE: std::sync::OnceLock<Vec<u8>> = std::sync::OnceLock::new();
    let table = TABLE.get_or_init(|| {
        (0..=STEPS)
            .map(|i| ((i as f64 / STEPS as f64).powf(1.0 / 2.2) * 255.0 + 0.5) as u8)
            .collect()
    });
    table[(v.clamp(0.0, 1.0) * STEPS as f64 + 0.5) as usize]
}

/// Renders `scene` through a camera whose optical frame maps to the world by
/// `optical_to_world`, skipping the object `own_body`.
pub fn render(
    scene: &Scene,
    objects: &[Object],
    roads: &RoadNetwork,
    intr: &Intrinsics,
    optical_to_world: &Isometry3<f64>,
    own_body: Option<ObjectId>,
) -> CameraImage {
    let (w, h) = (intr.width as usize, intr.height as usize);
    let mut img = CameraImage {
        width: intr.width,
        height: intr.height,
        rgb: vec![0; w * h * 3],
        depth: vec![0.0; w * h],
        instance: vec![0; w * h],
    };
    let origin = optical_to_world.translation.vector;
    let rot = optical_to_world.rotation.to_rotation_matrix();
    let sun = Vector3::from(SUN).normalize();
    let mut caster = scene.caster();
    // Unnormalised optical-frame ray components per column and row.
    let xs: Vec<f64> = (0..w).map(|u| (u as f64 + 0.5 - intr.cx) / intr.fx).collect();
    let ys: Vec<f64> = (0..h).map(|v| (v as f64 + 0.5 - intr.cy) / intr.fy).collect();
    for (v, &y) in ys.iter().enumerate() {
        for (u, &x) in xs.iter().enumerate() {
            let local = Vector3::new(x, y, 1.0) / (x * x + y * y + 1.0).sqrt();
            let d = rot * local;
            let i = v * w + u;
            let color = match caster.cast(&origin, &d, FAR, own_body) {
                Some(hit) => {
                    let look = appearance(objects, roads, &hit);
                    let shade = 0.45 + 0.55 * hit.normal.dot(&sun).max(0.0);
                    let haze = 1.0 - (-hit.t / 450.0).exp();
                    img.depth[i] = (hit.t * local.z) as f32;
                    if let Target::Object(k) = hit.target {
                        img.instance[i] = objects[k].id;
                    }
                    std::array::from_fn(|c| look.albedo[c] * shade * (1.0 - haze) + SKY_HORIZON[c] * haze)
                }
                None => {
                    let up = d.z.clamp(0.0, 1.0).sqrt();
                    std::array::from_fn(|c| SKY_HORIZON[c] * (1.0 - up) + SKY_ZENITH[c] * up)
                }
            };
            let c: [f64; 3] = color;
            img.rgb[i * 3..i * 3 + 3].copy_from_slice(&c.map(to_srgb));
        }
    }
    img
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frames::{ground_pose, mount_to_agent, optical_to_body};
    use crate::objects::{BoxGeom, ObjectClass};
    use crate::scenario::{Layout, Mount};

    #[test]
    fn intrinsics_from_fov() {
        let k = Intrinsics::from_hfov(320, 240, 90.0);
        assert!((k.fx - 160.0).abs() < 1e-9);
        assert_eq!((k.cx, k.cy), (160.0, 120.0));
    }

    #[test]
    fn known_point_projects_to_hand_computed_pixel() {
        // Camera 1.5 m up looking along world +x. A point 20 m ahead, 2 m to the
        // left, at 0.5 m height is 1 m below the camera: optical (x, y, z) = (-2, 1, 20).
        // u = 160 * -2 / 20 + 160 = 144, v = 160 * 1 / 20 + 120 = 128.
        let k = Intrinsics::from_hfov(320, 240, 90.0);
        let mount = Mount {
            z: 1.5,
            ..Default::default()
        };
        let opt_to_world = ground_pose(0.0, 0.0, 0.0) * mount_to_agent(&mount) * optical_to_body();
        let p = opt_to_world.inverse() * Point3::new(20.0, 2.0, 0.5);
        let [u, v] = k.project(&p).unwrap();
        assert!((u - 144.0).abs() < 1e-9 && (v - 128.0).abs() < 1e-9, "({u}, {v})");
        // Yawed 90 deg left, the same point must be seen from a camera rotated with it.
        let mount = Mount {
            z: 1.5,
            yaw_deg: 90.0,
            ..Default::default()
        };
        let opt_to_world = mount_to_agent(&mount) * optical_to_body();
        let p = opt_to_world.inverse() * Point3::new(2.0, 20.0, 0.5);
        let [u, v] = k.project(&p).unwrap();
        assert!((u - 176.0).abs() < 1e-9 && (v - 128.0).abs() < 1e-9, "({u}, {v})");
        assert!(k.project(&Point3::new(0.0, 0.0, -1.0)).is_none());
    }

    #[test]
    fn instance_image_of_a_box_agrees_with_its_projected_corners() {
        let objects = [Object {
            id: 9,
            class: ObjectClass::Van,
            geom: BoxGeom {
                center: [18.0, 3.0, 1.1],
                size: [5.0, 2.0, 2.2],
                yaw: 0.6,
            },
            color: [50, 60, 200],
            velocity: [0.0, 0.0],
            agent: None,
        }];
        let scene = Scene::new(&objects);
        let roads = RoadNetwork::new(Layout::Intersection);
        let k = Intrinsics::from_hfov(320, 240, 90.0);
        let mount = Mount {
            z: 1.6,
            ..Default::default()
        };
        let opt_to_world = mount_to_agent(&mount) * optical_to_body();
        let img = render(&scene, &objects, &roads, &k, &opt_to_world, None);
        let (mut u0, mut v0, mut u1, mut v1) = (f64::MAX, f64::MAX, f64::MIN, f64::MIN);
        for c in objects[0].geom.corners() {
            let [u, v] = k.project(&(opt_to_world.inverse() * Point3::from(c))).unwrap();
            (u0, v0, u1, v1) = (u0.min(u), v0.min(v), u1.max(u), v1.max(v));
        }
        let mut count = 0;
        let (mut pu0, mut pv0, mut pu1, mut pv1) = (usize::MAX, usize::MAX, 0, 0);
        for v in 0..240 {
            for u in 0..320 {
                let inside =
                    (u as f64 + 0.5) > u0 && (u as f64 + 0.5) < u1 && (v as f64 + 0.5) > v0 && (v as f64 + 0.5) < v1;
                if img.instance[v * 320 + u] == 9 {
                    count += 1;
                    assert!(inside, "pixel ({u}, {v}) outside the corner hull box");
                    (pu0, pv0, pu1, pv1) = (pu0.min(u), pv0.min(v), pu1.max(u), pv1.max(v));
                    assert!(img.depth[v * 320 + u] > 10.0);
                }
            }
        }
        assert!(count > 500);
        // The instance box spans the projected corners to within one pixel.
        assert!(
            (pu0 as f64 - u0).abs() <= 1.0 && (pu1 as f64 + 1.0 - u1).abs() <= 1.0,
            "u {pu0}..{pu1} vs {u0}..{u1}"
        );
        assert!(
            (pv0 as f64 - v0).abs() <= 1.0 && (pv1 as f64 + 1.0 - v1).abs() <= 1.0,
            "v {pv0}..{pv1} vs {v0}..{v1}"
        );
    }

    #[test]
    fn box_straddling_the_left_edge_is_clipped_to_the_image() {
        // A box ahead and to the left (+y): its left part lies outside the 90 deg FOV.
        let objects = [Object {
            id: 4,
            class: ObjectClass::Container,
            geom: BoxGeom::on_ground(10.0, 10.0, 0.0, [6.0, 2.4, 2.6]),
            color: [200, 100, 30],
            velocity: [0.0, 0.0],
            agent: None,
        }];
        let scene = Scene::new(&objects);
        let roads = RoadNetwork::new(Layout::Intersection);
        let k = Intrinsics::from_hfov(160, 120, 90.0);
        let opt_to_world = mount_to_agent(&Mount {
            z: 1.5,
            ..Default::default()
        }) * optical_to_body();
        let img = render(&scene, &objects, &roads, &k, &opt_to_world, None);
        assert_eq!(img.instance.len(), 160 * 120);
        let cols: Vec<usize> = (0..160 * 120)
            .filter(|&i| img.instance[i] == 4)
            .map(|i| i % 160)
            .collect();
        assert!(!cols.is_empty());
        assert_eq!(
            *cols.iter().min().unwrap(),
            0,
            "the box reaches the left edge (column 0)"
        );
        assert!(
            *cols.iter().max().unwrap() < 80,
            "a box on the left stays in the left half"
        );
        // Its right edge in the image is the far-right corner (13, 8.8): optical
        // x = -8.8, z = 13, so u = cx + fx * (-8.8 / 13).
        let u_edge = 80.0 - 80.0 * 8.8 / 13.0;
        assert!((*cols.iter().max().unwrap() as f64 + 1.0 - u_edge).abs() <= 1.0);
    }
}
