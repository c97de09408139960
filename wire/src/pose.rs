//! The one 7-float pose of the project: translation x, y, z, then the unit
//! rotation quaternion qx, qy, qz, qw. The header carries poses this way
//! (the sender's agent -> world pose, each camera's optical -> agent pose),
//! and so do dataset samples; every conversion to and from nalgebra goes
//! through [`Pose::from_isometry`] and [`Pose::to_isometry`].

use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};
use serde::{Deserialize, Serialize};

/// A rigid transform as 7 floats: [x, y, z, qx, qy, qz, qw]. The default
/// is all zeros (the header's unused camera slots), which is not a valid
/// pose; [`Pose::IDENTITY`] is the identity.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[repr(transparent)]
#[serde(transparent)]
pub struct Pose(pub [f64; 7]);

impl From<[f64; 7]> for Pose {
    fn from(v: [f64; 7]) -> Pose {
        Pose(v)
    }
}

impl Pose {
    /// No translation, no rotation.
    pub const IDENTITY: Pose = Pose([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]);

    /// The pose of an isometry.
    pub fn from_isometry(p: &Isometry3<f64>) -> Pose {
        let t = p.translation.vector;
        Pose::from_parts([t.x, t.y, t.z], &p.rotation)
    }

    /// A translation and a rotation.
    pub fn from_parts(t: [f64; 3], q: &UnitQuaternion<f64>) -> Pose {
        let q = q.coords;
        Pose([t[0], t[1], t[2], q.x, q.y, q.z, q.w])
    }

    /// The translation x, y, z.
    pub fn translation(&self) -> [f64; 3] {
        [self.0[0], self.0[1], self.0[2]]
    }

    /// The rotation (normalised, so a slightly off quaternion still rotates).
    pub fn rotation(&self) -> UnitQuaternion<f64> {
        let p = &self.0;
        UnitQuaternion::from_quaternion(Quaternion::new(p[6], p[3], p[4], p[5]))
    }

    /// The isometry of this pose.
    pub fn to_isometry(&self) -> Isometry3<f64> {
        let p = &self.0;
        Isometry3::from_parts(Translation3::new(p[0], p[1], p[2]), self.rotation())
    }

    /// Whether every value is finite and the quaternion has unit length
    /// (what a receiver checks before trusting a pose).
    pub fn is_valid(&self) -> bool {
        let n2: f64 = self.0[3..].iter().map(|q| q * q).sum();
        self.0.iter().all(|v| v.is_finite()) && (n2 - 1.0).abs() < 1e-6
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Point3, Vector3};

    #[test]
    fn isometries_round_trip_and_the_layout_is_xyz_then_xyzw() {
        let iso = Isometry3::from_parts(
            Translation3::new(1.0, -2.0, 0.5),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 0.7),
        );
        let p = Pose::from_isometry(&iso);
        assert_eq!(p.translation(), [1.0, -2.0, 0.5]);
        // A yaw of 0.7 rad: qz = sin(0.35), qw = cos(0.35), qx = qy = 0.
        assert!((p.0[5] - 0.35f64.sin()).abs() < 1e-15 && (p.0[6] - 0.35f64.cos()).abs() < 1e-15);
        assert_eq!((p.0[3], p.0[4]), (0.0, 0.0));
        let x = Point3::new(3.0, 4.0, 5.0);
        assert!((p.to_isometry() * x - iso * x).norm() < 1e-12);
        assert!(p.is_valid() && Pose::IDENTITY.is_valid() && !Pose::default().is_valid());
        assert!(!Pose([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 2.0]).is_valid());
        assert!(!Pose([f64::NAN, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]).is_valid());
        assert_eq!(
            serde_json::to_string(&Pose::IDENTITY).unwrap(),
            "[0.0,0.0,0.0,0.0,0.0,0.0,1.0]"
        );
    }
}
