//! Coordinate frames: agent poses, sensor mounts and the camera's optical axes.
//!
//! World and agent frames are right-handed with x forward, y left, z up; an
//! agent's frame has its origin on the ground under its centre. A sensor's body
//! frame is the agent frame moved by its [`Mount`]. A camera's optical frame
//! follows OpenCV (x right, y down, z forward).

use crate::scenario::Mount;
use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3};

/// Pose of something standing level on the ground at (x, y) with heading `yaw`.
pub fn ground_pose(x: f64, y: f64, yaw: f64) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(x, y, 0.0),
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw),
    )
}

/// Sensor body frame -> agent frame for a mount: translate, then yaw about z,
/// pitch about y (positive looks down), roll about x.
pub fn mount_to_agent(m: &Mount) -> Isometry3<f64> {
    let r = Rotation3::from_axis_angle(&Vector3::z_axis(), m.yaw_deg.to_radians())
        * Rotation3::from_axis_angle(&Vector3::y_axis(), m.pitch_deg.to_radians())
        * Rotation3::from_axis_angle(&Vector3::x_axis(), m.roll_deg.to_radians());
    Isometry3::from_parts(
        Translation3::new(m.x, m.y, m.z),
        UnitQuaternion::from_rotation_matrix(&r),
    )
}

/// Camera optical frame (x right, y down, z forward) -> sensor body frame
/// (x forward, y left, z up).
pub fn optical_to_body() -> Isometry3<f64> {
    let m = Matrix3::new(0.0, 0.0, 1.0, -1.0, 0.0, 0.0, 0.0, -1.0, 0.0);
    Isometry3::from_parts(
        Translation3::identity(),
        UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(m)),
    )
}

/// Heading (rotation about z) of a pose, radians in (-pi, pi].
pub fn yaw_of(pose: &Isometry3<f64>) -> f64 {
    let x = pose.rotation * Vector3::x();
    x.y.atan2(x.x)
}

/// Wraps an angle into (-pi, pi].
pub fn wrap_angle(a: f64) -> f64 {
    use std::f64::consts::PI;
    let w = (a + PI).rem_euclid(2.0 * PI) - PI;
    if w <= -PI { w + 2.0 * PI } else { w }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Point3;

    #[test]
    fn pitch_down_points_forward_axis_below_horizon() {
        let m = Mount {
            z: 5.0,
            pitch_deg: 30.0,
            ..Default::default()
        };
        let d = mount_to_agent(&m).rotation * Vector3::x();
        assert!((d.z + 0.5).abs() < 1e-12);
        assert!((d.x - 3f64.sqrt() / 2.0).abs() < 1e-12);
    }

    #[test]
    fn optical_axes_map_to_body_axes() {
        let t = optical_to_body();
        assert!((t * Vector3::z() - Vector3::x()).norm() < 1e-12, "optical z is forward");
        assert!((t * Vector3::x() + Vector3::y()).norm() < 1e-12, "optical x is right");
        assert!((t * Vector3::y() + Vector3::z()).norm() < 1e-12, "optical y is down");
    }

    #[test]
    fn ground_pose_and_yaw() {
        let p = ground_pose(3.0, 4.0, 2.5);
        assert!((yaw_of(&p) - 2.5).abs() < 1e-12);
        let q = p * Point3::new(1.0, 0.0, 0.0);
        assert!((q.x - (3.0 + 2.5f64.cos())).abs() < 1e-12);
        assert!((wrap_angle(3.0 * std::f64::consts::PI) - std::f64::consts::PI).abs() < 1e-12);
        assert!((wrap_angle(-0.5) + 0.5).abs() < 1e-15);
    }
}
