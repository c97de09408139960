//! Training-time data augmentation: one global transform per sample applied
//! to points and boxes alike (random flip across the x axis, rotation about
//! z, uniform scale), drawn from a seeded RNG so training is reproducible.
//!
//! Cameras take every part of the draw ([`Augment::camera`]): a rotation
//! turns the extrinsic, a scale moves the camera with the scene (a pinhole
//! image of a uniformly scaled scene taken from the scaled position is the
//! same image), a flip mirrors the image left-right with the extrinsic
//! mirrored to match, so the moved points still project where the image
//! shows them.

use crate::boxes::Box3;
use crate::sample::CameraRecord;
use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3};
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

    /// A camera record after the augmentation: the extrinsic moved with
    /// the scene and, for a flip, the image, its column labels and its
    /// principal point mirrored left-right. A point p seen at pixel u is
    /// seen, once moved to A p, at pixel u of the returned camera (at
    /// W - u before mirroring, which the mirrored image shows).
    ///
    /// With the scene map A = s R F (F the flip across x), a camera with
    /// rotation Rc and position t becomes rotation R F Rc G and position
    /// s R F t, where G mirrors the optical x axis when flipping (so the
    /// rotation stays proper) and the optical coordinates scale by s, which
    /// leaves every pixel where it was.
    pub fn camera(&self, c: &CameraRecord) -> CameraRecord {
        if *self == Augment::IDENTITY {
            return c.clone();
        }
        let pose = c.optical_to_agent.to_isometry();
        let rot = *UnitQuaternion::from_axis_angle(&Vector3::z_axis(), self.rotation)
            .to_rotation_matrix()
            .matrix();
        let (f, g) = if self.flip {
            (
                Matrix3::from_diagonal(&Vector3::new(1.0, -1.0, 1.0)),
                Matrix3::from_diagonal(&Vector3::new(-1.0, 1.0, 1.0)),
            )
        } else {
            (Matrix3::identity(), Matrix3::identity())
        };
        let r = rot * f * pose.rotation.to_rotation_matrix().matrix() * g;
        let t = rot * f * pose.translation.vector * self.scale;
        let moved = Isometry3::from_parts(
            Translation3::from(t),
            UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r)),
        );
        let mut out = CameraRecord {
            optical_to_agent: wire::Pose::from_isometry(&moved),
            ..c.clone()
        };
        if self.flip && c.width > 0 {
            out.cx = c.width as f64 - c.cx;
            if let Some(rgb) = out.rgb.as_mut() {
                for row in rgb.chunks_exact_mut(c.width as usize * 3) {
                    let (mut i, mut j) = (0, c.width as usize - 1);
                    while i < j {
                        for ch in 0..3 {
                            row.swap(i * 3 + ch, j * 3 + ch);
                        }
                        i += 1;
                        j -= 1;
                    }
                }
            }
            if let Some(labels) = out.column_labels.as_mut() {
                labels.reverse();
            }
        }
        out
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

    /// A 64 x 48 camera 1 m ahead, 1.6 m up, looking along +x (optical z =
    /// agent x), principal point off-centre, with a picture that tells
    /// every pixel apart.
    fn record() -> CameraRecord {
        let q = UnitQuaternion::from_matrix(&Matrix3::new(0.0, 0.0, 1.0, -1.0, 0.0, 0.0, 0.0, -1.0, 0.0));
        let qq = q.quaternion();
        let (w, h) = (64u32, 48u32);
        CameraRecord {
            name: "front".into(),
            optical_to_agent: wire::Pose([1.0, 0.2, 1.6, qq.i, qq.j, qq.k, qq.w]),
            width: w,
            height: h,
            fx: 40.0,
            fy: 40.0,
            cx: 30.0,
            cy: 24.0,
            rgb: Some(
                (0..w * h)
                    .flat_map(|i| [(i % w) as u8, (i / w) as u8, ((i * 7) % 251) as u8])
                    .collect(),
            ),
            column_labels: Some((0..w).map(|u| (u % 3) as u8).collect()),
        }
    }

    /// Pixel (u, v) of agent-frame point `p` through `c`.
    fn project(c: &CameraRecord, p: [f64; 3]) -> [f64; 2] {
        let o = c.optical_to_agent.to_isometry().inverse() * nalgebra::Point3::new(p[0], p[1], p[2]);
        assert!(o.z > 0.0);
        [c.fx * o.x / o.z + c.cx, c.fy * o.y / o.z + c.cy]
    }

    #[test]
    fn moved_points_project_through_the_moved_camera_onto_the_same_picture() {
        let c = record();
        let pts = [[12.0, 2.5, 0.7], [20.0, -4.0, 1.5], [8.0, 0.3, 0.2]];
        for a in [
            Augment {
                flip: false,
                rotation: -0.6,
                scale: 1.0,
            },
            Augment {
                flip: false,
                rotation: 0.4,
                scale: 1.04,
            },
            Augment {
                flip: true,
                rotation: 0.0,
                scale: 1.0,
            },
            Augment {
                flip: true,
                rotation: 0.7,
                scale: 0.96,
            },
        ] {
            let m = a.camera(&c);
            // Still a proper rotation, the intrinsics mirrored only on a flip.
            assert!(
                (m.optical_to_agent
                    .to_isometry()
                    .rotation
                    .to_rotation_matrix()
                    .matrix()
                    .determinant()
                    - 1.0)
                    .abs()
                    < 1e-9
            );
            assert_eq!(m.cx, if a.flip { 34.0 } else { 30.0 });
            for p in pts {
                let mut moved = [[p[0] as f32, p[1] as f32, p[2] as f32, 0.0]];
                a.points(&mut moved);
                let [u, v] = project(&c, p);
                let [u2, v2] = project(&m, [moved[0][0] as f64, moved[0][1] as f64, moved[0][2] as f64]);
                let want_u = if a.flip { c.width as f64 - u } else { u };
                assert!(
                    (u2 - want_u).abs() < 1e-3 && (v2 - v).abs() < 1e-3,
                    "{a:?} {p:?}: ({u2}, {v2}) vs ({want_u}, {v})"
                );
                // The picture shows at the new pixel what the old one showed at the old.
                let px = |c: &CameraRecord, u: f64, v: f64| {
                    let (x, y) = (u.floor() as usize, v.floor() as usize);
                    let i = (y * c.width as usize + x) * 3;
                    c.rgb.as_ref().unwrap()[i..i + 3].to_vec()
                };
                // Pixel centres: the continuous u of pixel x is x + 0.5; test the pixel u lies in.
                let (uc, vc) = (u.floor() + 0.5, v.floor() + 0.5);
                let uc2 = if a.flip { c.width as f64 - uc } else { uc };
                assert_eq!(px(&m, uc2, vc), px(&c, uc, vc), "{a:?} {p:?}");
                let lab = |c: &CameraRecord, u: f64| c.column_labels.as_ref().unwrap()[u.floor() as usize];
                assert_eq!(lab(&m, uc2), lab(&c, uc));
            }
        }
        // The identity changes nothing.
        assert_eq!(Augment::IDENTITY.camera(&c), c);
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
