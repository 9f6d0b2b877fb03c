//! Conversions between occ types (nalgebra poses, integer nanoseconds) and Foxglove messages.

use foxglove::messages as fg;
use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};
use occ_geom::Pose;

/// Nanoseconds per second.
pub(crate) const NS_PER_S: i64 = 1_000_000_000;

/// A non-negative time in nanoseconds as a Foxglove timestamp; `None` when it does not fit.
pub(crate) fn timestamp_from_ns(time_ns: i64) -> Option<fg::Timestamp> {
    if time_ns < 0 {
        return None;
    }
    let sec = u32::try_from(time_ns / NS_PER_S).ok()?;
    let nsec = u32::try_from(time_ns % NS_PER_S).ok()?;
    fg::Timestamp::new_checked(sec, nsec)
}

/// A Foxglove timestamp in nanoseconds (it always fits an i64: u32 seconds).
pub(crate) fn ns_from_timestamp(ts: &fg::Timestamp) -> i64 {
    i64::from(ts.sec()) * NS_PER_S + i64::from(ts.nsec())
}

/// A pose as a Foxglove `Pose` message.
pub(crate) fn fg_pose(pose: &Pose) -> fg::Pose {
    let t = pose.translation.vector;
    let q = pose.rotation.quaternion();
    fg::Pose {
        position: Some(fg::Vector3 {
            x: t.x,
            y: t.y,
            z: t.z,
        }),
        orientation: Some(fg::Quaternion {
            x: q.i,
            y: q.j,
            z: q.k,
            w: q.w,
        }),
    }
}

/// A Foxglove translation and rotation as a pose. A missing translation is zero and a
/// missing rotation is the identity (protobuf defaults); an all-zero quaternion is also
/// taken as the identity, as Foxglove does. `None` when a value is not finite.
pub(crate) fn pose_from_parts(
    translation: Option<&fg::Vector3>,
    rotation: Option<&fg::Quaternion>,
) -> Option<Pose> {
    let (x, y, z) = translation.map_or((0.0, 0.0, 0.0), |v| (v.x, v.y, v.z));
    let (qx, qy, qz, qw) = rotation.map_or((0.0, 0.0, 0.0, 1.0), |q| (q.x, q.y, q.z, q.w));
    if ![x, y, z, qx, qy, qz, qw].iter().all(|v| v.is_finite()) {
        return None;
    }
    let q = Quaternion::new(qw, qx, qy, qz);
    let rot = if q.norm() < 1e-12 {
        UnitQuaternion::identity()
    } else {
        UnitQuaternion::from_quaternion(q)
    };
    Some(Isometry3::from_parts(Translation3::new(x, y, z), rot))
}

/// A Foxglove `Pose` message as a pose (see [`pose_from_parts`]).
pub(crate) fn pose_from_fg(pose: Option<&fg::Pose>) -> Option<Pose> {
    match pose {
        None => Some(Pose::identity()),
        Some(p) => pose_from_parts(p.position.as_ref(), p.orientation.as_ref()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use occ_geom::pose_from_xyz_yaw;

    #[test]
    fn timestamps_round_trip_and_refuse_out_of_range() {
        for t in [0, 1, 999_999_999, 1_000_000_000, 1_700_000_000_123_456_789] {
            let ts = timestamp_from_ns(t).unwrap();
            assert_eq!(ns_from_timestamp(&ts), t);
        }
        assert!(timestamp_from_ns(-1).is_none());
        assert!(timestamp_from_ns(i64::MAX).is_none());
    }

    #[test]
    fn poses_round_trip() {
        let p = pose_from_xyz_yaw(1.0, -2.0, 3.5, 0.7);
        let f = fg_pose(&p);
        let back = pose_from_fg(Some(&f)).unwrap();
        assert!((back.translation.vector - p.translation.vector).norm() < 1e-15);
        assert!(back.rotation.angle_to(&p.rotation) < 1e-12);
        assert_eq!(pose_from_fg(None), Some(Pose::identity()));
        let zero_q = fg::Quaternion {
            x: 0.0,
            y: 0.0,
            z: 0.0,
            w: 0.0,
        };
        assert_eq!(pose_from_parts(None, Some(&zero_q)), Some(Pose::identity()));
    }
}
