//! Ray casting against the ground plane and the world's oriented boxes.
//!
//! A [`Scene`] holds the boxes of one frame and a uniform 2D grid over their
//! footprints; a ray walks the grid cells it crosses (Amanatides-Woo) and only
//! tests the boxes registered there, stopping as soon as the nearest hit lies
//! inside the cells already walked. The brute-force all-boxes cast is kept as
//! the reference for tests and benchmarks.

use crate::objects::{Object, ObjectId};
use nalgebra::Vector3;

/// Edge of one grid cell, metres.
const CELL: f64 = 16.0;
/// Ignore hits closer than this (a ray leaving a surface must not hit it again).
const T_MIN: f64 = 1e-6;

/// What a ray hit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Target {
    /// The ground plane z = 0.
    Ground,
    /// The object at this index of the scene's object list.
    Object(usize),
}

/// A ray hit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Hit {
    /// Distance along the (unit) ray direction.
    pub t: f64,
    pub target: Target,
    /// Outward surface normal, world frame.
    pub normal: Vector3<f64>,
    /// Hit point in the object's box frame (centred, unrotated); world point for the ground.
    pub local: Vector3<f64>,
    /// Index of the box face hit: 0/1 = -x/+x (rear/front), 2/3 = -y/+y (right/left), 4/5 = bottom/top; 5 for the ground.
    pub face: u8,
}

/// An object box prepared for fast intersection.
#[derive(Debug, Clone, Copy)]
struct PreparedBox {
    center: Vector3<f64>,
    half: Vector3<f64>,
    cos: f64,
    sin: f64,
    /// Radius of the footprint's circumcircle, for a cheap 2D reject.
    radius: f64,
    id: ObjectId,
}

impl PreparedBox {
    fn new(o: &Object) -> PreparedBox {
        let (sin, cos) = o.geom.yaw.sin_cos();
        PreparedBox {
            center: Vector3::from(o.geom.center),
            half: Vector3::from(o.geom.size) / 2.0,
            cos,
            sin,
            radius: (o.geom.size[0].powi(2) + o.geom.size[1].powi(2)).sqrt() / 2.0,
            id: o.id,
        }
    }

    /// Whether the ray's ground projection passes farther from the box centre
    /// than its circumradius (so it cannot hit). `inv_len2` is 1 / |d_xy|.
    #[inline]
    fn misses_circle(&self, o: &Vector3<f64>, d: &Vector3<f64>, inv_len2: f64) -> bool {
        let (rx, ry) = (self.center.x - o.x, self.center.y - o.y);
        (d.x * ry - d.y * rx).abs() * inv_len2 > self.radius
    }

    /// Footprint bounding rectangle (min x, min y, max x, max y).
    fn aabb(&self) -> [f64; 4] {
        let ex = self.half.x * self.cos.abs() + self.half.y * self.sin.abs();
        let ey = self.half.x * self.sin.abs() + self.half.y * self.cos.abs();
        [
            self.center.x - ex,
            self.center.y - ey,
            self.center.x + ex,
            self.center.y + ey,
        ]
    }

    /// Slab test in the box frame: entry distance and face, if the ray enters
    /// the box at T_MIN < t < t_max. Rays starting inside the box miss it.
    fn intersect(&self, o: &Vector3<f64>, d: &Vector3<f64>, t_max: f64) -> Option<(f64, u8)> {
        let rel = o - self.center;
        let lo = Vector3::new(
            self.cos * rel.x + self.sin * rel.y,
            -self.sin * rel.x + self.cos * rel.y,
            rel.z,
        );
        let ld = Vector3::new(self.cos * d.x + self.sin * d.y, -self.sin * d.x + self.cos * d.y, d.z);
        let mut t_near = f64::NEG_INFINITY;
        let mut t_far = f64::INFINITY;
        let mut face = 0u8;
        for axis in 0..3 {
            let (p, v, h) = (lo[axis], ld[axis], self.half[axis]);
            if v.abs() < 1e-15 {
                if p.abs() > h {
                    return None;
                }
                continue;
            }
            let inv = 1.0 / v;
            let (t1, t2) = ((-h - p) * inv, (h - p) * inv);
            let (ta, tb) = if t1 < t2 { (t1, t2) } else { (t2, t1) };
            if ta > t_near {
                t_near = ta;
                // Entering through the face whose normal opposes the direction.
                face = 2 * axis as u8 + if v < 0.0 { 1 } else { 0 };
            }
            t_far = t_far.min(tb);
            if t_near > t_far {
                return None;
            }
        }
        (t_near > T_MIN && t_near < t_max).then_some((t_near, face))
    }

    fn hit(&self, index: usize, o: &Vector3<f64>, d: &Vector3<f64>, t: f64, face: u8) -> Hit {
        let p = o + d * t - self.center;
        let local = Vector3::new(self.cos * p.x + self.sin * p.y, -self.sin * p.x + self.cos * p.y, p.z);
        let sign = if face % 2 == 1 { 1.0 } else { -1.0 };
        let n_local = match face / 2 {
            0 => Vector3::new(sign, 0.0, 0.0),
            1 => Vector3::new(0.0, sign, 0.0),
            _ => Vector3::new(0.0, 0.0, sign),
        };
        let normal = Vector3::new(
            self.cos * n_local.x - self.sin * n_local.y,
            self.sin * n_local.x + self.cos * n_local.y,
            n_local.z,
        );
        Hit {
            t,
            target: Target::Object(index),
            normal,
            local,
            face,
        }
    }
}

/// The boxes of one frame with a spatial index.
#[derive(Debug, Clone)]
pub struct Scene {
    boxes: Vec<PreparedBox>,
    top: f64,
    origin: [f64; 2],
    dims: [usize; 2],
    cell_start: Vec<u32>,
    cell_items: Vec<u32>,
    /// Highest box top registered in each cell: a ray passing above it skips the cell.
    cell_top: Vec<f64>,
}

/// Per-caller scratch (so a scene can be shared by threads, each with its own).
#[derive(Debug, Clone)]
pub struct Caster<'a> {
    scene: &'a Scene,
    stamps: Vec<u32>,
    stamp: u32,
}

impl Scene {
    /// Indexes `objects` (their order defines [`Target::Object`] indices).
    pub fn new(objects: &[Object]) -> Scene {
        let boxes: Vec<PreparedBox> = objects.iter().map(PreparedBox::new).collect();
        let top = boxes.iter().map(|b| b.center.z + b.half.z).fold(0.0, f64::max);
        let mut lo = [f64::INFINITY; 2];
        let mut hi = [f64::NEG_INFINITY; 2];
        for b in &boxes {
            let a = b.aabb();
            lo = [lo[0].min(a[0]), lo[1].min(a[1])];
            hi = [hi[0].max(a[2]), hi[1].max(a[3])];
        }
        if boxes.is_empty() {
            lo = [0.0, 0.0];
            hi = [CELL, CELL];
        }
        let dims = [
            (((hi[0] - lo[0]) / CELL).ceil() as usize).clamp(1, 4096),
            (((hi[1] - lo[1]) / CELL).ceil() as usize).clamp(1, 4096),
        ];
        let cell_of = |v: f64, axis: usize| (((v - lo[axis]) / CELL).floor().max(0.0) as usize).min(dims[axis] - 1);
        let mut counts = vec![0u32; dims[0] * dims[1] + 1];
        let ranges: Vec<[usize; 4]> = boxes
            .iter()
            .map(|b| {
                let a = b.aabb();
                [cell_of(a[0], 0), cell_of(a[1], 1), cell_of(a[2], 0), cell_of(a[3], 1)]
            })
            .collect();
        for r in &ranges {
            for cy in r[1]..=r[3] {
                for cx in r[0]..=r[2] {
                    counts[cy * dims[0] + cx + 1] += 1;
                }
            }
        }
        for i in 1..counts.len() {
            counts[i] += counts[i - 1];
        }
        let mut fill = counts.clone();
        let mut items = vec![0u32; *counts.last().unwrap_or(&0) as usize];
        let mut cell_top = vec![0.0f64; dims[0] * dims[1]];
        for (bi, r) in ranges.iter().enumerate() {
            let b_top = boxes[bi].center.z + boxes[bi].half.z;
            for cy in r[1]..=r[3] {
                for cx in r[0]..=r[2] {
                    let c = cy * dims[0] + cx;
                    items[fill[c] as usize] = bi as u32;
                    fill[c] += 1;
                    cell_top[c] = cell_top[c].max(b_top);
                }
            }
        }
        Scene {
            boxes,
            top,
            origin: lo,
            dims,
            cell_start: counts,
            cell_items: items,
            cell_top,
        }
    }

    /// Number of boxes.
    pub fn len(&self) -> usize {
        self.boxes.len()
    }

    pub fn is_empty(&self) -> bool {
        self.boxes.is_empty()
    }

    /// A caster with its own scratch space.
    pub fn caster(&self) -> Caster<'_> {
        Caster {
            scene: self,
            stamps: vec![0; self.boxes.len()],
            stamp: 0,
        }
    }

    /// Hit of the ground plane, if the ray goes down to it before `t_max`.
    fn ground_hit(o: &Vector3<f64>, d: &Vector3<f64>, t_max: f64) -> Option<Hit> {
        if d.z >= -1e-12 || o.z <= 0.0 {
            return None;
        }
        let t = -o.z / d.z;
        (t < t_max).then(|| Hit {
            t,
            target: Target::Ground,
            normal: Vector3::z(),
            local: o + d * t,
            face: 5,
        })
    }

    /// Reference cast: tests every box. `d` must be a unit vector.
    pub fn cast_brute_force(
        &self,
        o: &Vector3<f64>,
        d: &Vector3<f64>,
        t_max: f64,
        ignore: Option<ObjectId>,
    ) -> Option<Hit> {
        let mut best: Option<(f64, u8, usize)> = None;
        for (i, b) in self.boxes.iter().enumerate() {
            if Some(b.id) == ignore {
                continue;
            }
            let limit = best.map_or(t_max, |h| h.0);
            if let Some((t, face)) = b.intersect(o, d, limit) {
                best = Some((t, face, i));
            }
        }
        match best {
            Some((t, face, i)) => Some(self.boxes[i].hit(i, o, d, t, face)),
            None => Self::ground_hit(o, d, t_max),
        }
    }
}

impl Caster<'_> {
    /// Nearest hit along the ray from `o` in unit direction `d` within `t_max`,
    /// skipping the object `ignore` (a sensor's own body).
    pub fn cast(&mut self, o: &Vector3<f64>, d: &Vector3<f64>, t_max: f64, ignore: Option<ObjectId>) -> Option<Hit> {
        let scene = self.scene;
        let ground = Scene::ground_hit(o, d, t_max);
        let mut t_end = ground.map_or(t_max, |g| g.t);
        // Boxes live in 0 <= z <= top: clip the ray to that slab.
        let mut t_start = 0.0f64;
        if d.z.abs() > 1e-15 {
            let (ta, tb) = ((0.0 - o.z) / d.z, (scene.top - o.z) / d.z);
            t_start = t_start.max(ta.min(tb));
            t_end = t_end.min(ta.max(tb));
        } else if o.z < 0.0 || o.z > scene.top {
            return ground;
        }
        // ... and to the grid's rectangle.
        let lo = scene.origin;
        let hi = [lo[0] + scene.dims[0] as f64 * CELL, lo[1] + scene.dims[1] as f64 * CELL];
        for axis in 0..2 {
            if d[axis].abs() < 1e-15 {
                if o[axis] < lo[axis] || o[axis] > hi[axis] {
                    return ground;
                }
            } else {
                let (ta, tb) = ((lo[axis] - o[axis]) / d[axis], (hi[axis] - o[axis]) / d[axis]);
                t_start = t_start.max(ta.min(tb));
                t_end = t_end.min(ta.max(tb));
            }
        }
        if t_start >= t_end || scene.boxes.is_empty() {
            return ground;
        }
        self.stamp = self.stamp.wrapping_add(1);
        if self.stamp == 0 {
            self.stamps.iter_mut().for_each(|s| *s = 0);
            self.stamp = 1;
        }
        let p = o + d * t_start;
        let mut cell = [0i64; 2];
        let mut step = [0i64; 2];
        let mut t_next = [f64::INFINITY; 2];
        let mut t_delta = [f64::INFINITY; 2];
        for axis in 0..2 {
            let c = ((p[axis] - lo[axis]) / CELL).floor() as i64;
            cell[axis] = c.clamp(0, scene.dims[axis] as i64 - 1);
            if d[axis] > 1e-15 {
                step[axis] = 1;
                t_delta[axis] = CELL / d[axis];
                t_next[axis] = (lo[axis] + (cell[axis] + 1) as f64 * CELL - o[axis]) / d[axis];
            } else if d[axis] < -1e-15 {
                step[axis] = -1;
                t_delta[axis] = -CELL / d[axis];
                t_next[axis] = (lo[axis] + cell[axis] as f64 * CELL - o[axis]) / d[axis];
            }
        }
        let len2 = (d.x * d.x + d.y * d.y).sqrt();
        let inv_len2 = if len2 > 1e-12 { 1.0 / len2 } else { 0.0 };
        let mut best: Option<(f64, u8, usize)> = None;
        let mut t_enter = t_start;
        loop {
            let c = cell[1] as usize * scene.dims[0] + cell[0] as usize;
            let t_exit = t_next[0].min(t_next[1]);
            let z_low = o.z + d.z * if d.z < 0.0 { t_exit.min(t_end) } else { t_enter };
            let (a, b) = if z_low > scene.cell_top[c] {
                (0, 0)
            } else {
                (scene.cell_start[c] as usize, scene.cell_start[c + 1] as usize)
            };
            for &bi in &scene.cell_items[a..b] {
                let bi = bi as usize;
                if self.stamps[bi] == self.stamp {
                    continue;
                }
                self.stamps[bi] = self.stamp;
                let bx = &scene.boxes[bi];
                if Some(bx.id) == ignore || bx.misses_circle(o, d, inv_len2) {
                    continue;
                }
                let limit = best.map_or(t_max, |h| h.0);
                if let Some((t, face)) = bx.intersect(o, d, limit) {
                    best = Some((t, face, bi));
                }
            }
            if best.is_some_and(|h| h.0 <= t_exit) || t_exit >= t_end {
                break;
            }
            t_enter = t_exit;
            let axis = if t_next[0] < t_next[1] { 0 } else { 1 };
            cell[axis] += step[axis];
            if cell[axis] < 0 || cell[axis] >= scene.dims[axis] as i64 {
                break;
            }
            t_next[axis] += t_delta[axis];
        }
        match best {
            Some((t, face, i)) => Some(scene.boxes[i].hit(i, o, d, t, face)),
            None => ground,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::objects::{BoxGeom, ObjectClass};
    use rand::{Rng, SeedableRng};

    fn object(id: ObjectId, x: f64, y: f64, yaw: f64, size: [f64; 3]) -> Object {
        Object {
            id,
            class: ObjectClass::Car,
            geom: BoxGeom::on_ground(x, y, yaw, size),
            color: [0, 0, 0],
            velocity: [0.0, 0.0],
            agent: None,
        }
    }

    #[test]
    fn exact_distance_to_a_hand_placed_box() {
        // Box 4 x 2 x 1.5 centred at (10, 0): its rear face is at x = 8.
        let scene = Scene::new(&[object(1, 10.0, 0.0, 0.0, [4.0, 2.0, 1.5])]);
        let o = Vector3::new(0.0, 0.0, 1.0);
        let h = scene.caster().cast(&o, &Vector3::x(), 100.0, None).unwrap();
        assert!((h.t - 8.0).abs() < 1e-12);
        assert_eq!(h.target, Target::Object(0));
        assert_eq!(h.face, 0);
        assert!((h.normal + Vector3::x()).norm() < 1e-12);
        // Rotated 90 deg: now 2 long in x, the near face is at x = 9.
        let scene = Scene::new(&[object(1, 10.0, 0.0, std::f64::consts::FRAC_PI_2, [4.0, 2.0, 1.5])]);
        let h = scene.caster().cast(&o, &Vector3::x(), 100.0, None).unwrap();
        assert!((h.t - 9.0).abs() < 1e-12);
        // Diagonal ray at a 45-deg box corner: box yawed 45 deg, corner at (10 - sqrt(2), 0).
        let scene = Scene::new(&[object(1, 10.0, 0.0, std::f64::consts::FRAC_PI_4, [2.0, 2.0, 1.5])]);
        let h = scene.caster().cast(&o, &Vector3::x(), 100.0, None).unwrap();
        assert!((h.t - (10.0 - 2f64.sqrt())).abs() < 1e-9);
    }

    #[test]
    fn exact_distance_to_the_ground() {
        let scene = Scene::new(&[]);
        let o = Vector3::new(0.0, 0.0, 2.0);
        let d = Vector3::new(1.0, 0.0, -1.0).normalize();
        let h = scene.caster().cast(&o, &d, 100.0, None).unwrap();
        assert_eq!(h.target, Target::Ground);
        assert!((h.t - 2.0 * 2f64.sqrt()).abs() < 1e-12);
        assert!((h.local - Vector3::new(2.0, 0.0, 0.0)).norm() < 1e-12);
        assert!(scene.caster().cast(&o, &d, 2.0, None).is_none(), "beyond max range");
        assert!(
            scene.caster().cast(&o, &Vector3::x(), 100.0, None).is_none(),
            "parallel to ground"
        );
    }

    #[test]
    fn a_box_behind_another_is_occluded_and_own_body_is_ignored() {
        let scene = Scene::new(&[
            object(1, 10.0, 0.0, 0.0, [4.0, 2.0, 1.5]),
            object(2, 20.0, 0.0, 0.0, [4.0, 2.0, 2.5]),
            object(3, 0.0, 0.0, 0.0, [4.6, 1.9, 1.6]),
        ]);
        let o = Vector3::new(0.0, 0.0, 1.0);
        let mut c = scene.caster();
        let h = c.cast(&o, &Vector3::x(), 100.0, Some(3)).unwrap();
        assert_eq!(h.target, Target::Object(0));
        // The ray starts inside box 3: it is never hit from inside.
        let h = c.cast(&o, &Vector3::x(), 100.0, None).unwrap();
        assert_eq!(h.target, Target::Object(0));
        // Over the top of the first box (z = 1.5) but into the second.
        let up = Vector3::new(0.0, 0.0, 1.52);
        let h = c.cast(&up, &Vector3::x(), 100.0, Some(3)).unwrap();
        assert_eq!(h.target, Target::Object(1));
        assert!((h.t - 18.0).abs() < 1e-12);
    }

    #[test]
    fn grid_cast_equals_brute_force_on_random_scenes() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let objects: Vec<Object> = (0..150)
            .map(|i| {
                object(
                    i + 1,
                    rng.random_range(-80.0..80.0),
                    rng.random_range(-80.0..80.0),
                    rng.random_range(-3.2..3.2),
                    [
                        rng.random_range(1.0..12.0),
                        rng.random_range(1.0..3.0),
                        rng.random_range(1.0..20.0),
                    ],
                )
            })
            .collect();
        let scene = Scene::new(&objects);
        let mut c = scene.caster();
        for _ in 0..20000 {
            let o = Vector3::new(
                rng.random_range(-100.0..100.0),
                rng.random_range(-100.0..100.0),
                rng.random_range(0.1..25.0),
            );
            let d = Vector3::new(
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
                rng.random_range(-0.6..0.3),
            )
            .normalize();
            let a = c.cast(&o, &d, 150.0, Some(5));
            let b = scene.cast_brute_force(&o, &d, 150.0, Some(5));
            match (a, b) {
                (None, None) => {}
                (Some(a), Some(b)) => {
                    assert_eq!(a.target, b.target);
                    assert!((a.t - b.t).abs() < 1e-9);
                }
                (a, b) => panic!("grid {a:?} vs brute force {b:?}"),
            }
        }
    }
}
