//! Things in the world: vehicles, distractors and buildings, each an oriented
//! box standing on the ground, with a class, a size drawn from a realistic
//! spread and an appearance.

use rand::Rng;
use serde::{Deserialize, Serialize};

/// Object classes. Only cars, vans and trucks are detection targets; the
/// distractors are vehicle-sized but are not vehicles.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ObjectClass {
    Car,
    Van,
    Truck,
    /// Shipping container (distractor).
    Container,
    /// Street kiosk (distractor).
    Kiosk,
    /// Hedge (distractor).
    Hedge,
    /// Building (occluder, never a target).
    Building,
}

impl ObjectClass {
    /// Whether the class is a detection target.
    pub fn is_vehicle(self) -> bool {
        matches!(self, ObjectClass::Car | ObjectClass::Van | ObjectClass::Truck)
    }

    /// Whether the class is a vehicle-sized non-vehicle.
    pub fn is_distractor(self) -> bool {
        matches!(self, ObjectClass::Container | ObjectClass::Kiosk | ObjectClass::Hedge)
    }

    pub fn name(self) -> &'static str {
        match self {
            ObjectClass::Car => "car",
            ObjectClass::Van => "van",
            ObjectClass::Truck => "truck",
            ObjectClass::Container => "container",
            ObjectClass::Kiosk => "kiosk",
            ObjectClass::Hedge => "hedge",
            ObjectClass::Building => "building",
        }
    }
}

/// Instance id: 0 means "nothing"; every object of a world has a distinct id
/// that stays the same over frames.
pub type ObjectId = u32;

/// An oriented box on the ground.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct BoxGeom {
    /// Centre of the box, world metres (z is half the height for objects on the ground).
    pub center: [f64; 3],
    /// Length (along heading), width, height, metres.
    pub size: [f64; 3],
    /// Heading, radians counter-clockwise from +x.
    pub yaw: f64,
}

impl BoxGeom {
    /// A box of `size` standing on the ground at (x, y).
    pub fn on_ground(x: f64, y: f64, yaw: f64, size: [f64; 3]) -> BoxGeom {
        BoxGeom {
            center: [x, y, size[2] / 2.0],
            size,
            yaw,
        }
    }

    /// The four footprint corners, counter-clockwise, world x/y.
    pub fn footprint(&self) -> [[f64; 2]; 4] {
        let (s, c) = self.yaw.sin_cos();
        let (hl, hw) = (self.size[0] / 2.0, self.size[1] / 2.0);
        [[hl, hw], [-hl, hw], [-hl, -hw], [hl, -hw]]
            .map(|[u, v]| [self.center[0] + c * u - s * v, self.center[1] + s * u + c * v])
    }

    /// The eight corners: footprint at the bottom, then at the top.
    pub fn corners(&self) -> [[f64; 3]; 8] {
        let f = self.footprint();
        let z0 = self.center[2] - self.size[2] / 2.0;
        let z1 = self.center[2] + self.size[2] / 2.0;
        std::array::from_fn(|i| {
            let [x, y] = f[i % 4];
            [x, y, if i < 4 { z0 } else { z1 }]
        })
    }

    /// Whether the footprints of two boxes overlap (separating-axis test).
    pub fn footprints_overlap(&self, other: &BoxGeom) -> bool {
        let a = self.footprint();
        let b = other.footprint();
        for poly in [&a, &b] {
            for i in 0..2 {
                let e = [poly[i + 1][0] - poly[i][0], poly[i + 1][1] - poly[i][1]];
                let axis = [-e[1], e[0]];
                let proj = |p: &[[f64; 2]; 4]| {
                    p.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), q| {
                        let d = q[0] * axis[0] + q[1] * axis[1];
                        (lo.min(d), hi.max(d))
                    })
                };
                let (alo, ahi) = proj(&a);
                let (blo, bhi) = proj(&b);
                if ahi < blo || bhi < alo {
                    return false;
                }
            }
        }
        true
    }
}

/// One object of the world.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Object {
    pub id: ObjectId,
    pub class: ObjectClass,
    pub geom: BoxGeom,
    /// Main colour (vehicle paint, container paint, kiosk body, hedge leaves, facade).
    pub color: [u8; 3],
    /// Velocity in the world plane, metres per second.
    pub velocity: [f64; 2],
    /// Index of the agent this object is the body of, if any.
    pub agent: Option<usize>,
}

/// Draws a vehicle class with a realistic mix: 80% cars, 15% vans, 5% trucks.
pub fn sample_vehicle_class<R: Rng>(rng: &mut R) -> ObjectClass {
    let u: f64 = rng.random();
    if u < 0.80 {
        ObjectClass::Car
    } else if u < 0.95 {
        ObjectClass::Van
    } else {
        ObjectClass::Truck
    }
}

/// Draws a distractor class: containers, kiosks and hedges in equal shares.
pub fn sample_distractor_class<R: Rng>(rng: &mut R) -> ObjectClass {
    match rng.random_range(0..3) {
        0 => ObjectClass::Container,
        1 => ObjectClass::Kiosk,
        _ => ObjectClass::Hedge,
    }
}

/// Draws a size (length, width, height) for a class.
pub fn sample_size<R: Rng>(rng: &mut R, class: ObjectClass) -> [f64; 3] {
    let mut u = |lo: f64, hi: f64| rng.random_range(lo..=hi);
    match class {
        ObjectClass::Car => [u(3.8, 4.9), u(1.65, 1.95), u(1.40, 1.65)],
        ObjectClass::Van => [u(4.8, 5.9), u(1.90, 2.10), u(1.90, 2.60)],
        ObjectClass::Truck => [u(7.0, 12.0), u(2.40, 2.55), u(3.00, 3.80)],
        // 20 ft or 40 ft ISO containers.
        ObjectClass::Container => {
            let long = u(0.0, 1.0) < 0.3;
            [if long { 12.19 } else { 6.06 }, 2.44, 2.59]
        }
        ObjectClass::Kiosk => [u(2.5, 4.5), u(2.0, 2.8), u(2.4, 3.0)],
        ObjectClass::Hedge => [u(3.0, 8.0), u(1.0, 1.6), u(1.0, 1.8)],
        ObjectClass::Building => [u(10.0, 30.0), u(10.0, 30.0), u(6.0, 28.0)],
    }
}

/// Draws a colour for a class.
pub fn sample_color<R: Rng>(rng: &mut R, class: ObjectClass) -> [u8; 3] {
    const PAINT: [[u8; 3]; 8] = [
        [200, 30, 30],
        [230, 230, 230],
        [30, 30, 35],
        [40, 70, 160],
        [150, 150, 155],
        [60, 120, 70],
        [220, 180, 40],
        [110, 40, 30],
    ];
    const CONTAINER: [[u8; 3]; 4] = [[170, 60, 30], [30, 80, 140], [40, 110, 60], [200, 120, 30]];
    const FACADE: [[u8; 3]; 4] = [[170, 160, 150], [190, 175, 140], [130, 125, 120], [160, 110, 90]];
    match class {
        ObjectClass::Car | ObjectClass::Van | ObjectClass::Truck => PAINT[rng.random_range(0..PAINT.len())],
        ObjectClass::Container => CONTAINER[rng.random_range(0..CONTAINER.len())],
        ObjectClass::Kiosk => [235, 225, 200],
        ObjectClass::Hedge => [40 + rng.random_range(0..20), 100 + rng.random_range(0..40), 35],
        ObjectClass::Building => FACADE[rng.random_range(0..FACADE.len())],
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn footprint_and_overlap() {
        let a = BoxGeom::on_ground(0.0, 0.0, 0.0, [4.0, 2.0, 1.5]);
        let f = a.footprint();
        assert_eq!(f[0], [2.0, 1.0]);
        assert_eq!(f[2], [-2.0, -1.0]);
        assert_eq!(a.corners()[7], [2.0, -1.0, 1.5]);
        let b = BoxGeom::on_ground(3.9, 0.0, 0.0, [4.0, 2.0, 1.5]);
        let c = BoxGeom::on_ground(4.1, 0.0, 0.0, [4.0, 2.0, 1.5]);
        assert!(a.footprints_overlap(&b));
        assert!(!a.footprints_overlap(&c));
        // rotated by 45 deg: corner reaches sqrt(2) * 1 + ... test a diagonal miss
        let d = BoxGeom::on_ground(2.9, 2.9, std::f64::consts::FRAC_PI_4, [2.0, 2.0, 1.0]);
        assert!(!a.footprints_overlap(&d));
        let e = BoxGeom::on_ground(2.5, 1.5, std::f64::consts::FRAC_PI_4, [2.0, 2.0, 1.0]);
        assert!(a.footprints_overlap(&e));
    }
}
