//! Detection boxes and exact rotated-rectangle BEV overlap.
//!
//! Boxes live in an agent frame (x forward, y left, z up, yaw counter-clockwise
//! from +x). BEV IoU is what the field's evaluation uses (OpenCOOD scores
//! shapely polygons of the box footprints), so we compute it exactly by
//! clipping one footprint against the other.

use serde::{Deserialize, Serialize};

/// A 3D box: centre, size (length along the heading, width, height) and yaw.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Box3 {
    pub x: f64,
    pub y: f64,
    pub z: f64,
    pub l: f64,
    pub w: f64,
    pub h: f64,
    pub yaw: f64,
}

impl Box3 {
    /// Footprint corners, counter-clockwise.
    pub fn corners(&self) -> [[f64; 2]; 4] {
        let (s, c) = self.yaw.sin_cos();
        let (hl, hw) = (self.l / 2.0, self.w / 2.0);
        [[hl, hw], [-hl, hw], [-hl, -hw], [hl, -hw]].map(|[u, v]| [self.x + c * u - s * v, self.y + s * u + c * v])
    }

    /// Footprint area.
    pub fn area(&self) -> f64 {
        self.l * self.w
    }

    /// Radius of the footprint's circumscribed circle.
    pub fn radius(&self) -> f64 {
        0.5 * self.l.hypot(self.w)
    }

    /// Distance of the centre from the frame origin in the ground plane.
    pub fn range(&self) -> f64 {
        self.x.hypot(self.y)
    }
}

/// A scored detection.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Detection {
    #[serde(flatten)]
    pub bbox: Box3,
    pub score: f64,
}

/// Shoelace area of a simple polygon (positive when counter-clockwise).
fn signed_area(poly: &[[f64; 2]]) -> f64 {
    let n = poly.len();
    (0..n)
        .map(|i| {
            let (a, b) = (poly[i], poly[(i + 1) % n]);
            a[0] * b[1] - b[0] * a[1]
        })
        .sum::<f64>()
        / 2.0
}

/// Area of the intersection of two convex counter-clockwise polygons
/// (Sutherland-Hodgman: clip `subject` by every edge of `clip`).
pub fn convex_intersection_area(subject: &[[f64; 2]], clip: &[[f64; 2]]) -> f64 {
    let mut out: Vec<[f64; 2]> = subject.to_vec();
    let n = clip.len();
    for i in 0..n {
        if out.is_empty() {
            return 0.0;
        }
        let (a, b) = (clip[i], clip[(i + 1) % n]);
        // Inside = left of the directed edge a->b (or on it).
        let side = |p: [f64; 2]| (b[0] - a[0]) * (p[1] - a[1]) - (b[1] - a[1]) * (p[0] - a[0]);
        let input = std::mem::take(&mut out);
        for j in 0..input.len() {
            let p = input[j];
            let q = input[(j + 1) % input.len()];
            let (sp, sq) = (side(p), side(q));
            if sp >= 0.0 {
                out.push(p);
            }
            if (sp >= 0.0) != (sq >= 0.0) {
                let t = sp / (sp - sq);
                out.push([p[0] + t * (q[0] - p[0]), p[1] + t * (q[1] - p[1])]);
            }
        }
    }
    if out.len() < 3 { 0.0 } else { signed_area(&out).max(0.0) }
}

/// Exact BEV intersection-over-union of two boxes' footprints.
pub fn bev_iou(a: &Box3, b: &Box3) -> f64 {
    let d = (a.x - b.x).hypot(a.y - b.y);
    if d > a.radius() + b.radius() {
        return 0.0;
    }
    let inter = convex_intersection_area(&a.corners(), &b.corners());
    let union = a.area() + b.area() - inter;
    if union <= 0.0 {
        0.0
    } else {
        (inter / union).clamp(0.0, 1.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::FRAC_PI_2;

    fn bx(x: f64, y: f64, l: f64, w: f64, yaw: f64) -> Box3 {
        Box3 {
            x,
            y,
            z: 0.0,
            l,
            w,
            h: 1.5,
            yaw,
        }
    }

    #[test]
    fn identical_disjoint_and_shifted_boxes() {
        let a = bx(3.0, -2.0, 4.0, 2.0, 0.7);
        assert!((bev_iou(&a, &a) - 1.0).abs() < 1e-12);
        assert_eq!(bev_iou(&a, &bx(30.0, 0.0, 4.0, 2.0, 0.0)), 0.0);
        // Two 4x2 boxes shifted by 1 m along their length: overlap 3x2 = 6, union 10.
        let b = bx(0.0, 0.0, 4.0, 2.0, 0.0);
        let c = bx(1.0, 0.0, 4.0, 2.0, 0.0);
        assert!((bev_iou(&b, &c) - 0.6).abs() < 1e-12);
        // Touching edges only: zero.
        assert!(bev_iou(&b, &bx(4.0, 0.0, 4.0, 2.0, 0.0)).abs() < 1e-12);
    }

    #[test]
    fn rotated_cases_match_hand_computed_overlaps() {
        // A square rotated by 90 degrees is the same square.
        let s = bx(0.0, 0.0, 2.0, 2.0, 0.0);
        assert!((bev_iou(&s, &bx(0.0, 0.0, 2.0, 2.0, FRAC_PI_2)) - 1.0).abs() < 1e-12);
        // A 4x2 box and the same box turned 90 degrees: overlap 2x2 = 4, union 12.
        let a = bx(0.0, 0.0, 4.0, 2.0, 0.0);
        let r = bx(0.0, 0.0, 4.0, 2.0, FRAC_PI_2);
        assert!((bev_iou(&a, &r) - 4.0 / 12.0).abs() < 1e-12);
        // Unit squares, one rotated 45 degrees about the common centre: the
        // overlap is a regular octagon of area 2(sqrt2 - 1) = 0.828427.
        let u = bx(0.0, 0.0, 1.0, 1.0, 0.0);
        let d = bx(0.0, 0.0, 1.0, 1.0, std::f64::consts::FRAC_PI_4);
        let inter = 2.0 * (2f64.sqrt() - 1.0);
        assert!((bev_iou(&u, &d) - inter / (2.0 - inter)).abs() < 1e-12);
        // Yaw by pi is the same footprint.
        assert!((bev_iou(&a, &bx(0.0, 0.0, 4.0, 2.0, std::f64::consts::PI)) - 1.0).abs() < 1e-12);
    }

    #[test]
    fn tiny_slivers_are_small_and_finite() {
        let a = bx(0.0, 0.0, 4.0, 2.0, 0.0);
        // Overlapping by 1 mm along x: 0.001 x 2 over 16 - 0.002.
        let b = bx(3.999, 0.0, 4.0, 2.0, 0.0);
        let want = 0.002 / (16.0 - 0.002);
        assert!((bev_iou(&a, &b) - want).abs() < 1e-9);
        let thin = bx(0.0, 0.0, 4.0, 1e-6, 0.3);
        let v = bev_iou(&a, &thin);
        assert!(v.is_finite() && (0.0..1e-6).contains(&v));
    }
}
