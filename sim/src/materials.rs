//! What a surface looks like where a ray hits it: its colour for the camera and
//! its reflectivity for the LiDAR. Vehicles have a body colour, a darker glass
//! band and black wheels; containers are corrugated, kiosks have a banner and a
//! window, hedges are mottled leaves, buildings have rows of windows; the
//! ground has asphalt, paint, parking strip, sidewalk and verge.

use crate::objects::{Object, ObjectClass};
use crate::raycast::{Hit, Target};
use crate::roads::{RoadNetwork, Surface};

/// Appearance at a hit point.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Appearance {
    /// Linear RGB albedo in 0..=1.
    pub albedo: [f64; 3],
    /// LiDAR reflectivity in 0..=1.
    pub reflectivity: f64,
}

fn rgb(c: [u8; 3], scale: f64) -> [f64; 3] {
    c.map(|v| (v as f64 / 255.0 * scale).min(1.0))
}

/// Cheap deterministic hash noise in 0..1 for texture detail.
fn hash_noise(a: i64, b: i64, c: i64) -> f64 {
    let mut h = (a as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
        ^ (b as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F)
        ^ (c as u64).wrapping_mul(0x1656_67B1_9E37_79F9);
    h ^= h >> 29;
    h = h.wrapping_mul(0xBF58_476D_1CE4_E5B9);
    h ^= h >> 32;
    (h & 0xFFFF) as f64 / 65535.0
}

/// Appearance of the surface `hit` (from a cast over `objects`).
pub fn appearance(objects: &[Object], roads: &RoadNetwork, hit: &Hit) -> Appearance {
    match hit.target {
        Target::Ground => ground(roads, hit.local.x, hit.local.y),
        Target::Object(i) => object(&objects[i], hit),
    }
}

fn ground(roads: &RoadNetwork, x: f64, y: f64) -> Appearance {
    let n = 0.9 + 0.1 * hash_noise((x * 4.0).floor() as i64, (y * 4.0).floor() as i64, 1);
    let (albedo, reflectivity) = match roads.surface_at(x, y) {
        Surface::Asphalt => ([0.22 * n, 0.22 * n, 0.23 * n], 0.10),
        Surface::Parking => ([0.27 * n, 0.27 * n, 0.28 * n], 0.12),
        Surface::WhiteMarking => ([0.9, 0.9, 0.88], 0.85),
        Surface::YellowMarking => ([0.85, 0.7, 0.15], 0.75),
        Surface::Sidewalk => ([0.58 * n, 0.56 * n, 0.53 * n], 0.30),
        Surface::Verge => ([0.30 * n, 0.42 * n, 0.22 * n], 0.20),
    };
    Appearance { albedo, reflectivity }
}

fn object(o: &Object, hit: &Hit) -> Appearance {
    let [l, w, h] = o.geom.size;
    let p = hit.local;
    let zb = p.z + h / 2.0; // height above the object's bottom
    let side = hit.face == 2 || hit.face == 3;
    let end = hit.face <= 1;
    let top = hit.face == 5;
    match o.class {
        ObjectClass::Car | ObjectClass::Van | ObjectClass::Truck => {
            let wheel_r = if o.class == ObjectClass::Truck { 0.5 } else { 0.34 };
            let axle = l / 2.0 - if o.class == ObjectClass::Truck { 1.4 } else { 0.85 };
            if side && zb < 2.0 * wheel_r && ((p.x.abs() - axle).powi(2) + (zb - wheel_r).powi(2)).sqrt() < wheel_r {
                return Appearance {
                    albedo: [0.04, 0.04, 0.04],
                    reflectivity: 0.05,
                };
            }
            if (side || end) && zb < 0.12 {
                return Appearance {
                    albedo: [0.05, 0.05, 0.05],
                    reflectivity: 0.05,
                };
            }
            // Glass band; trucks have it only on the cab at the front.
            let in_band = zb > 0.58 * h && zb < 0.9 * h && (side || end);
            let glass = match o.class {
                ObjectClass::Truck => in_band && p.x > l / 2.0 - 2.2 && zb < 0.8 * h,
                _ => in_band && (end || p.x.abs() < l / 2.0 - 0.35),
            };
            if glass {
                Appearance {
                    albedo: [0.08, 0.10, 0.13],
                    reflectivity: 0.08,
                }
            } else if end && zb > 0.3 * h && zb < 0.45 * h && p.y.abs() > w / 2.0 - 0.4 {
                // Lights: white in front, red at the back.
                let albedo = if hit.face == 1 {
                    [0.95, 0.95, 0.85]
                } else {
                    [0.8, 0.05, 0.05]
                };
                Appearance {
                    albedo,
                    reflectivity: 0.9,
                }
            } else {
                Appearance {
                    albedo: rgb(o.color, if top { 0.9 } else { 1.0 }),
                    reflectivity: 0.55,
                }
            }
        }
        ObjectClass::Container => {
            // Vertical corrugation ribs every 0.3 m along the long faces.
            let along = if side { p.x } else { p.y };
            let rib = if (along / 0.15).floor().rem_euclid(2.0) == 0.0 {
                1.0
            } else {
                0.72
            };
            let band = if zb > h - 0.15 || zb < 0.15 { 0.6 } else { 1.0 };
            Appearance {
                albedo: rgb(o.color, rib * band),
                reflectivity: 0.45,
            }
        }
        ObjectClass::Kiosk => {
            if zb > 0.8 * h && !top {
                return Appearance {
                    albedo: [0.1, 0.35, 0.75],
                    reflectivity: 0.4,
                };
            }
            if end && zb > 0.35 * h && zb < 0.72 * h && p.y.abs() < w / 2.0 - 0.3 {
                return Appearance {
                    albedo: [0.12, 0.12, 0.1],
                    reflectivity: 0.1,
                };
            }
            Appearance {
                albedo: rgb(o.color, 1.0),
                reflectivity: 0.35,
            }
        }
        ObjectClass::Hedge => {
            let q = |v: f64| (v / 0.18).floor() as i64;
            let n = hash_noise(q(p.x), q(p.y), q(p.z));
            Appearance {
                albedo: rgb(o.color, 0.55 + 0.6 * n),
                reflectivity: 0.15,
            }
        }
        ObjectClass::Building => {
            if top {
                return Appearance {
                    albedo: [0.35, 0.35, 0.36],
                    reflectivity: 0.25,
                };
            }
            let along = if side { p.x + l / 2.0 } else { p.y + w / 2.0 };
            let window = zb > 1.0
                && zb.rem_euclid(3.2) > 1.0
                && zb.rem_euclid(3.2) < 2.3
                && along.rem_euclid(3.0) > 0.8
                && along.rem_euclid(3.0) < 2.2
                && zb < h - 0.8;
            if window {
                Appearance {
                    albedo: [0.15, 0.2, 0.28],
                    reflectivity: 0.1,
                }
            } else {
                Appearance {
                    albedo: rgb(o.color, 1.0),
                    reflectivity: 0.3,
                }
            }
        }
    }
}
