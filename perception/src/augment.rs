//! Training-time data augmentation: one global transform per sample applied
//! to points and boxes alike (random flip across the x axis, rotation about
//! z, uniform scale), drawn from a seeded RNG so training is reproducible.
//!
//! With cameras in the sample only the rotation is consistent with the
//! images (it is applied to the extrinsics as well); flip and scale would need
//! mirrored or rescaled images, so [`Augment::rotation_only`] is used there.

use crate::boxes::Box3;
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use rand::Rng;

/// Augmentation ranges.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AugmentSpec {
    /// Rotation drawn uniformly from [-max, max] radians.
    pub max_rotation: f64,
    pub flip: bool,
    pub scale: (f64, f64),
}

impl Default for AugmentSpec {
    fn default() -> Self {
        AugmentSpec {
            max_rotation: std::f64::consts::FRAC_PI_4,
            flip: true,
            scale: (0.95, 1.05),
        }
    }
}

/// One drawn transform: p -> scale * R(rot) * F(flip) * p.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Augment {
    pub flip: bool,
    pub rotation: f64,
    pub scale: f64,
}

impl Augment {
    pub const IDENTITY: Augment = Augment {
        flip: false,
        rotation: 0.0,
        scale: 1.0,
    };

    pub fn draw<R: Rng>(spec: &AugmentSpec, rng: &mut R) -> Augment {
        let flip = spec.flip && rng.random_bool(0.5);
        let rotation = if spec.max_rotation > 0.0 {
            rng.random_range(-spec.max_rotation..=spec.max_rotation)
        } else {
            0.0
        };
        let scale = if spec.scale.1 > spec.scale.0 {
            rng.random_range(spec.scale.0..=spec.scale.1)
        } else {
            spec.scale.0
        };
        Augment { flip, rotation, scale }
    }

    /// The same draw with flip and scale removed (for samples with cameras).
    pub fn rotation_only(self) -> Augment {
        Augment {
            flip: false,
            scale: 1.0,
            ..self
        }
    }

    fn xy(&self, x: f64, y: f64) -> (f64, f64) {
        let y = if self.flip { -y } else { y };
        let (s, c) = self.rotation.sin_cos();
        (self.scale * (c * x - s * y), self.scale * (s * x + c * y))
    }

    pub fn points(&self, pts: &mut [[f32; 4]]) {
        for p in pts {
            let (x, y) = self.xy(p[0] as f64, p[1] as f64);
            p[0] = x as f32;
            p[1] = y as f32;
            p[2] = (p[2] as f64 * self.scale) as f32;
        }
    }

    /// A camera's optical -> agent pose after the augmentation, so that the
    /// moved points still project where the image shows them. Only defined
    /// for rotation-only draws (flip and scale have no rigid equivalent).
    pub fn extrinsic(&self, pose: &wire::Pose) -> wire::Pose {
        debug_assert!(!self.flip && self.scale == 1.0, "only rotations keep images consistent");
        let moved = Isometry3::from_parts(
            Translation3::identity(),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), self.rotation),
        ) * pose.to_isometry();
        wire::Pose::from_isometry(&moved)
    }

    pub fn bbox(&self, b: &Box3) -> Box3 {
        let (x, y) = self.xy(b.x, b.y);
        let yaw = if self.flip { -b.yaw } else { b.yaw } + self.rotation;
        Box3 {
            x,
            y,
            z: b.z * self.scale,
            l: b.l * self.scale,
            w: b.w * self.scale,
            h: b.h * self.scale,
            yaw: sim::frames::wrap_angle(yaw),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Point3;

    #[test]
    fn rotated_points_project_to_the_same_pixel_through_the_rotated_camera() {
        let a = Augment {
            flip: true,
            rotation: -0.6,
            scale: 1.03,
        }
        .rotation_only();
        // A camera 1 m ahead, 1.6 m up, looking along +x (optical z = agent x).
        let q = UnitQuaternion::from_matrix(&nalgebra::Matrix3::new(0.0, 0.0, 1.0, -1.0, 0.0, 0.0, 0.0, -1.0, 0.0));
        let qq = q.quaternion();
        let cam = wire::Pose([1.0, 0.0, 1.6, qq.i, qq.j, qq.k, qq.w]);
        let to_iso = |p: &wire::Pose| p.to_isometry();
        let pt = [[12.0f32, 2.5, 0.7, 0.0]];
        let mut moved = pt;
        a.points(&mut moved);
        let before = to_iso(&cam).inverse() * Point3::new(12.0, 2.5, 0.7);
        let after = to_iso(&a.extrinsic(&cam)).inverse()
            * Point3::new(moved[0][0] as f64, moved[0][1] as f64, moved[0][2] as f64);
        assert!((before - after).norm() < 1e-5, "{before:?} vs {after:?}");
    }

    #[test]
    fn points_and_boxes_move_together() {
        let a = Augment {
            flip: true,
            rotation: 0.7,
            scale: 1.04,
        };
        let b = Box3 {
            x: 10.0,
            y: 3.0,
            z: 0.8,
            l: 4.0,
            w: 1.8,
            h: 1.5,
            yaw: 0.4,
        };
        // The box's front-left corner, as a point, lands on the moved box's corner
        // (flip swaps left and right, so it becomes the front-right one).
        let c = b.corners()[0];
        let mut p = [[c[0] as f32, c[1] as f32, 1.5, 0.0]];
        a.points(&mut p);
        let nb = a.bbox(&b);
        let moved = nb.corners();
        let hit = moved
            .iter()
            .any(|m| (m[0] - p[0][0] as f64).abs() < 1e-4 && (m[1] - p[0][1] as f64).abs() < 1e-4);
        assert!(hit, "{p:?} not a corner of {moved:?}");
        assert!((p[0][2] as f64 - 1.5 * 1.04).abs() < 1e-5);
        assert!((nb.l - 4.16).abs() < 1e-12);
    }
}
