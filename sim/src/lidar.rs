//! The LiDAR model: beams at fixed elevations, azimuth steps over the
//! horizontal FOV, ray casting with occlusion, Gaussian range noise, random
//! dropout and intensity from material reflectivity and incidence angle.
//! Points are returned in the sensor frame with the instance id each ray hit
//! (ground truth only; never transmitted).

use crate::materials::appearance;
use crate::objects::{Object, ObjectId};
use crate::raycast::{Scene, Target};
use crate::rng::SimRng;
use crate::roads::RoadNetwork;
use crate::scenario::LidarSpec;
use nalgebra::{Isometry3, Vector3};
use rand::Rng;
use rand_distr::{Distribution, Normal};

/// A scan: points (x, y, z, intensity) in the sensor frame and, per point, the
/// id of the object it hit (0 for the ground).
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct PointCloud {
    pub points: Vec<[f32; 4]>,
    pub labels: Vec<ObjectId>,
}

impl PointCloud {
    pub fn len(&self) -> usize {
        self.points.len()
    }

    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }
}

/// A LiDAR with its ray directions precomputed.
#[derive(Debug, Clone)]
pub struct Lidar {
    spec: LidarSpec,
    elevations: Vec<f64>,
    azimuths: Vec<f64>,
}

impl Lidar {
    pub fn new(spec: &LidarSpec) -> Lidar {
        let [lo, hi] = spec.vertical_fov_deg.map(f64::to_radians);
        let beams = spec.beams as usize;
        let elevations = (0..beams)
            .map(|b| {
                if beams == 1 {
                    (lo + hi) / 2.0
                } else {
                    lo + (hi - lo) * b as f64 / (beams - 1) as f64
                }
            })
            .collect();
        // Column 0 at the left edge (+FOV/2), centres of equal azimuth steps.
        let fov = spec.horizontal_fov_deg.to_radians();
        let steps = spec.azimuth_steps as usize;
        let azimuths = (0..steps)
            .map(|i| fov / 2.0 - (i as f64 + 0.5) * fov / steps as f64)
            .collect();
        Lidar {
            spec: spec.clone(),
            elevations,
            azimuths,
        }
    }

    pub fn spec(&self) -> &LidarSpec {
        &self.spec
    }

    /// Beam elevations, radians, lowest first.
    pub fn elevations(&self) -> &[f64] {
        &self.elevations
    }

    /// Column azimuths, radians, left edge first.
    pub fn azimuths(&self) -> &[f64] {
        &self.azimuths
    }

    /// Scans `scene` from `sensor_to_world`, skipping the object `own_body`.
    /// `rng` supplies range noise, dropout and intensity noise.
    pub fn scan(
        &self,
        scene: &Scene,
        objects: &[Object],
        roads: &RoadNetwork,
        sensor_to_world: &Isometry3<f64>,
        own_body: Option<ObjectId>,
        rng: &mut SimRng,
    ) -> PointCloud {
        let origin = sensor_to_world.translation.vector;
        let rot = sensor_to_world.rotation.to_rotation_matrix();
        let noise = Normal::new(0.0, self.spec.range_noise_m.max(0.0)).expect("validated sigma");
        let mut caster = scene.caster();
        let mut cloud = PointCloud::default();
        let az_trig: Vec<(f64, f64)> = self.azimuths.iter().map(|a| a.sin_cos()).collect();
        for &el in &self.elevations {
            let (se, ce) = el.sin_cos();
            for &(sa, ca) in &az_trig {
                let local = Vector3::new(ce * ca, ce * sa, se);
                let d = rot * local;
                let Some(hit) = caster.cast(&origin, &d, self.spec.max_range_m, own_body) else {
                    continue;
                };
                // Draws happen for every return, so dropout does not shift later noise.
                let drop: f64 = rng.random();
                let dr = if self.spec.range_noise_m > 0.0 {
                    noise.sample(rng)
                } else {
                    0.0
                };
                let jitter: f64 = rng.random_range(-0.03..0.03);
                if drop < self.spec.dropout {
                    continue;
                }
                let range = (hit.t + dr).max(0.0);
                let p = local * range;
                let look = appearance(objects, roads, &hit);
                let cos_inc = hit.normal.dot(&d).abs();
                let intensity = (look.reflectivity * (0.35 + 0.65 * cos_inc) + jitter).clamp(0.0, 1.0);
                cloud
                    .points
                    .push([p.x as f32, p.y as f32, p.z as f32, intensity as f32]);
                cloud.labels.push(match hit.target {
                    Target::Ground => 0,
                    Target::Object(i) => objects[i].id,
                });
            }
        }
        cloud
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::objects::{BoxGeom, ObjectClass};
    use crate::rng::{Stream, stream_rng};
    use crate::scenario::{Layout, Mount};

    fn spec(hfov: f64, beams: u32) -> LidarSpec {
        LidarSpec {
            mount: Mount {
                z: 2.0,
                ..Default::default()
            },
            beams,
            vertical_fov_deg: [-20.0, 5.0],
            horizontal_fov_deg: hfov,
            azimuth_steps: 400,
            max_range_m: 80.0,
            range_noise_m: 0.0,
            dropout: 0.0,
        }
    }

    fn car(id: ObjectId, x: f64, y: f64) -> Object {
        Object {
            id,
            class: ObjectClass::Car,
            geom: BoxGeom::on_ground(x, y, 0.0, [4.0, 2.0, 1.6]),
            color: [200, 0, 0],
            velocity: [0.0, 0.0],
            agent: None,
        }
    }

    fn scan(spec: &LidarSpec, objects: &[Object], pose: Isometry3<f64>) -> PointCloud {
        let roads = RoadNetwork::new(Layout::Intersection);
        let scene = Scene::new(objects);
        let rng = &mut stream_rng(
            1,
            Stream::SensorNoise {
                agent: 0,
                sensor: 0,
                frame: 0,
            },
        );
        Lidar::new(spec).scan(&scene, objects, &roads, &pose, None, rng)
    }

    #[test]
    fn points_stay_inside_the_fov_and_range() {
        let s = spec(100.0, 16);
        let objects = [car(5, 15.0, 3.0), car(6, 10.0, -20.0), car(7, -12.0, 0.0)];
        let pose = Isometry3::translation(0.0, 0.0, 2.0);
        let cloud = scan(&s, &objects, pose);
        assert!(cloud.len() > 1000);
        for p in &cloud.points {
            let (x, y, z) = (p[0] as f64, p[1] as f64, p[2] as f64);
            let az = y.atan2(x).to_degrees();
            let el = z.atan2(x.hypot(y)).to_degrees();
            assert!(az.abs() <= 50.0 + 1e-3, "azimuth {az}");
            assert!((-20.0 - 1e-3..=5.0 + 1e-3).contains(&el), "elevation {el}");
            assert!((x * x + y * y + z * z).sqrt() <= 80.0 + 1e-3);
        }
        assert!(cloud.labels.contains(&5));
        assert!(
            !cloud.labels.contains(&7),
            "the car behind the sensor is outside the 100 deg FOV"
        );
    }

    #[test]
    fn occluded_car_gets_no_points() {
        let s = spec(360.0, 32);
        // Car 6 sits right behind car 5 as seen from the origin, and is lower.
        let mut hidden = car(6, 20.0, 0.0);
        hidden.geom = BoxGeom::on_ground(20.0, 0.0, 0.0, [4.0, 1.6, 1.2]);
        let cloud = scan(&s, &[car(5, 10.0, 0.0), hidden], Isometry3::translation(0.0, 0.0, 1.0));
        assert!(cloud.labels.iter().filter(|&&l| l == 5).count() > 20);
        assert_eq!(cloud.labels.iter().filter(|&&l| l == 6).count(), 0);
    }

    #[test]
    fn ground_returns_have_exact_range_without_noise() {
        let s = spec(360.0, 8);
        let cloud = scan(&s, &[], Isometry3::translation(0.0, 0.0, 2.0));
        for (p, l) in cloud.points.iter().zip(&cloud.labels) {
            assert_eq!(*l, 0);
            assert!((p[2] + 2.0).abs() < 1e-4, "ground point at z = {}", p[2]);
        }
    }

    #[test]
    fn noise_and_dropout_have_their_configured_size() {
        let mut s = spec(360.0, 16);
        s.range_noise_m = 0.05;
        s.dropout = 0.2;
        let clean = scan(&spec(360.0, 16), &[], Isometry3::translation(0.0, 0.0, 2.0));
        let noisy = scan(&s, &[], Isometry3::translation(0.0, 0.0, 2.0));
        let kept = noisy.len() as f64 / clean.len() as f64;
        assert!((kept - 0.8).abs() < 0.03, "kept {kept}");
        // Height error of ground points: range error times sin(elevation).
        let mut sq = 0.0;
        let mut n = 0.0;
        for p in &noisy.points {
            let r = (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt() as f64;
            let true_r = 2.0 * r / -(p[2] as f64);
            sq += (r - true_r).powi(2);
            n += 1.0;
        }
        let sigma = (sq / n).sqrt();
        assert!((sigma - 0.05).abs() < 0.005, "sigma {sigma}");
    }
}
