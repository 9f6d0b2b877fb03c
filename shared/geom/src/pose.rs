//! SE(3) poses on nalgebra.

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};

/// A rigid transform in SE(3). Name values `target_from_source`:
/// `world_from_sensor * p_sensor = p_world`.
pub type Pose = Isometry3<f64>;

/// `ref_from_sweep = inverse(world_from_ref) * world_from_sweep` (ALGORITHMS.md §1).
///
/// Maps points of a sweep (in that sweep's sensor frame) into the reference frame,
/// the sensor frame of the present sweep.
pub fn ref_from_sweep(world_from_ref: &Pose, world_from_sweep: &Pose) -> Pose {
    world_from_ref.inverse() * world_from_sweep
}

/// Rotation about +z by `yaw_rad` (counter-clockwise seen from above).
pub fn yaw_rotation(yaw_rad: f64) -> UnitQuaternion<f64> {
    UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw_rad)
}

/// A pose at `(x, y, z)` rotated by `yaw_rad` about +z.
pub fn pose_from_xyz_yaw(x_m: f64, y_m: f64, z_m: f64, yaw_rad: f64) -> Pose {
    Isometry3::from_parts(Translation3::new(x_m, y_m, z_m), yaw_rotation(yaw_rad))
}

/// Yaw (rotation about +z) of a pose, in radians in (-pi, pi].
pub fn yaw_of(pose: &Pose) -> f64 {
    pose.rotation.euler_angles().2
}

/// Interpolates between two poses: linear in translation, spherical in rotation.
/// `alpha = 0` gives `a`, `alpha = 1` gives `b`; values outside [0, 1] extrapolate
/// the translation and clamp the rotation.
pub fn interpolate_pose(a: &Pose, b: &Pose, alpha: f64) -> Pose {
    let t = a.translation.vector + (b.translation.vector - a.translation.vector) * alpha;
    let r = a
        .rotation
        .try_slerp(&b.rotation, alpha.clamp(0.0, 1.0), 1e-9)
        .unwrap_or(if alpha < 0.5 { a.rotation } else { b.rotation });
    Isometry3::from_parts(Translation3::from(t), r)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Point3;
    use std::f64::consts::FRAC_PI_2;

    #[test]
    fn ref_from_sweep_maps_a_world_point_consistently() {
        let world_from_ref = pose_from_xyz_yaw(10.0, 5.0, 1.8, 0.3);
        let world_from_sweep = pose_from_xyz_yaw(12.0, 4.0, 1.8, -0.2);
        let p_sweep = Point3::new(1.0, 2.0, 0.5);
        let p_world = world_from_sweep * p_sweep;
        let p_ref = ref_from_sweep(&world_from_ref, &world_from_sweep) * p_sweep;
        let back = world_from_ref * p_ref;
        assert!((back - p_world).norm() < 1e-12);
    }

    #[test]
    fn yaw_rotation_turns_forward_into_left() {
        // +y is forward; a +90 degree yaw turns it to -x (left).
        let v = yaw_rotation(FRAC_PI_2) * Vector3::new(0.0, 1.0, 0.0);
        assert!((v - Vector3::new(-1.0, 0.0, 0.0)).norm() < 1e-12);
        assert!((yaw_of(&pose_from_xyz_yaw(0.0, 0.0, 0.0, 1.0)) - 1.0).abs() < 1e-12);
    }

    #[test]
    fn interpolation_hits_the_midpoint() {
        let a = pose_from_xyz_yaw(0.0, 0.0, 0.0, 0.0);
        let b = pose_from_xyz_yaw(2.0, 4.0, 0.0, 0.5);
        let m = interpolate_pose(&a, &b, 0.5);
        assert!((m.translation.vector - Vector3::new(1.0, 2.0, 0.0)).norm() < 1e-12);
        assert!((yaw_of(&m) - 0.25).abs() < 1e-9);
    }
}
