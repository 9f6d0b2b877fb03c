//! Ego poses from outside the graph (`[node.ingest] pose_service`): a localization process
//! publishes [`PoseHeader`]s on the pose service, and ingest gives each sweep the pose at
//! the sweep's time instead of the source's own.
//!
//! - **Matching by time.** Poses are kept in time order (the last [`POSE_TRACK_LEN`]). A
//!   sweep at time `t` between two kept poses gets their interpolation (linear in
//!   translation, spherical in rotation: `occ_geom::interpolate_pose`). Outside the kept
//!   span it gets the nearest pose, held (no extrapolation).
//! - **Stale poses.** A sweep whose nearest pose, or whose bracketing pair's wider gap, is
//!   more than `max_age_ns` away from its time still gets that pose, and is counted
//!   (`stale`), with a warning the first time.
//! - **Stationary-sensor mode.** Until the first pose arrives, sweeps are published at the
//!   identity pose (the world frame is the sensor's own), counted (`stationary`) and said
//!   once: a daemon without a localization still forecasts around a parked sensor.
//! - **Bad poses** are skipped and counted: a non-finite value or a rotation whose norm is
//!   not within [`ROTATION_NORM_TOLERANCE`] of 1 (`malformed`), and a pose not newer than
//!   the newest kept one (`out_of_order`; a repeated stamp included).

use std::collections::VecDeque;

use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};
use occ_geom::{Pose, interpolate_pose};
use occ_msg::PoseHeader;

/// Poses kept for matching: 10 s at 100 Hz.
pub const POSE_TRACK_LEN: usize = 1000;

/// How far a pose's quaternion norm may be from 1.
pub const ROTATION_NORM_TOLERANCE: f64 = 1e-3;

/// Default of `--pose-max-age-ms`: two sweep periods at 10 Hz.
pub const DEFAULT_POSE_MAX_AGE_MS: u64 = 200;

/// What [`PoseTrack`] counted.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct PoseCounters {
    /// Poses taken into the track.
    pub received: u64,
    /// Poses skipped: a non-finite value or a rotation that is not a unit quaternion.
    pub malformed: u64,
    /// Poses skipped: not newer than the newest kept pose.
    pub out_of_order: u64,
    /// Sweeps matched between two poses.
    pub interpolated: u64,
    /// Sweeps given the nearest pose, held (before the first or after the last kept pose).
    pub held: u64,
    /// Of the matched sweeps, those whose pose was more than the maximum age away.
    pub stale: u64,
    /// Sweeps published at the identity pose: no pose had arrived yet.
    pub stationary: u64,
}

/// How a sweep's pose was found.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum PoseMatch {
    /// Interpolated between the poses around the sweep's time.
    Interpolated {
        /// The pose.
        pose: Pose,
        /// The farther of the two poses from the sweep's time, ns.
        age_ns: i64,
    },
    /// The nearest pose, held: the sweep lies outside the kept poses.
    Held {
        /// The pose.
        pose: Pose,
        /// Its distance from the sweep's time, ns.
        age_ns: i64,
    },
    /// No pose yet: the identity (stationary-sensor mode).
    Stationary,
}

impl PoseMatch {
    /// The pose a sweep gets.
    pub fn pose(&self) -> Pose {
        match self {
            PoseMatch::Interpolated { pose, .. } | PoseMatch::Held { pose, .. } => *pose,
            PoseMatch::Stationary => Pose::identity(),
        }
    }

    /// How far the matched pose is from the sweep's time; `None` when stationary.
    pub fn age_ns(&self) -> Option<i64> {
        match self {
            PoseMatch::Interpolated { age_ns, .. } | PoseMatch::Held { age_ns, .. } => {
                Some(*age_ns)
            }
            PoseMatch::Stationary => None,
        }
    }
}

/// The kept poses and the counters (module documentation).
#[derive(Debug, Clone)]
pub struct PoseTrack {
    poses: VecDeque<(i64, Pose)>,
    max_age_ns: i64,
    counters: PoseCounters,
}

/// The pose a [`PoseHeader`] carries; `None` if a value is not finite or the rotation's
/// norm is not within [`ROTATION_NORM_TOLERANCE`] of 1.
pub fn pose_of(header: &PoseHeader) -> Option<Pose> {
    let [tx, ty, tz] = header.world_from_sensor_translation_m;
    let [qx, qy, qz, qw] = header.world_from_sensor_rotation_xyzw;
    if ![tx, ty, tz, qx, qy, qz, qw].iter().all(|v| v.is_finite()) {
        return None;
    }
    let norm = (qx * qx + qy * qy + qz * qz + qw * qw).sqrt();
    if (norm - 1.0).abs() > ROTATION_NORM_TOLERANCE {
        return None;
    }
    Some(Isometry3::from_parts(
        Translation3::new(tx, ty, tz),
        UnitQuaternion::from_quaternion(Quaternion::new(qw, qx, qy, qz)),
    ))
}

impl PoseTrack {
    /// An empty track; a matched pose more than `max_age_ns` from its sweep is stale.
    pub fn new(max_age_ns: i64) -> Self {
        Self {
            poses: VecDeque::with_capacity(POSE_TRACK_LEN),
            max_age_ns: max_age_ns.max(0),
            counters: PoseCounters::default(),
        }
    }

    /// What was counted so far.
    pub fn counters(&self) -> PoseCounters {
        self.counters
    }

    /// Takes a pose in (or counts why not); `true` when it was kept.
    pub fn push(&mut self, header: &PoseHeader) -> bool {
        let Some(pose) = pose_of(header) else {
            self.counters.malformed += 1;
            return false;
        };
        let t = header.frame.sensor_time_ns;
        if self.poses.back().is_some_and(|&(newest, _)| t <= newest) {
            self.counters.out_of_order += 1;
            return false;
        }
        if self.poses.len() == POSE_TRACK_LEN {
            self.poses.pop_front();
        }
        self.poses.push_back((t, pose));
        self.counters.received += 1;
        true
    }

    /// The pose of a sweep at `time_ns`, counted (module documentation).
    pub fn pose_at(&mut self, time_ns: i64) -> PoseMatch {
        let (Some(&(first_ns, first)), Some(&(last_ns, last))) =
            (self.poses.front(), self.poses.back())
        else {
            self.counters.stationary += 1;
            return PoseMatch::Stationary;
        };
        let found = if time_ns <= first_ns {
            PoseMatch::Held {
                pose: first,
                age_ns: first_ns.saturating_sub(time_ns),
            }
        } else if time_ns >= last_ns {
            PoseMatch::Held {
                pose: last,
                age_ns: time_ns.saturating_sub(last_ns),
            }
        } else {
            // the first kept pose after the sweep; the one before it is at or before it
            let after = self.poses.partition_point(|&(t, _)| t <= time_ns);
            let (t0, p0) = self.poses[after - 1];
            let (t1, p1) = self.poses[after];
            let alpha = (time_ns - t0) as f64 / (t1 - t0) as f64;
            PoseMatch::Interpolated {
                pose: interpolate_pose(&p0, &p1, alpha),
                age_ns: (time_ns - t0).max(t1 - time_ns),
            }
        };
        match found {
            PoseMatch::Interpolated { .. } => self.counters.interpolated += 1,
            PoseMatch::Held { .. } => self.counters.held += 1,
            PoseMatch::Stationary => {}
        }
        if self.is_stale(&found) {
            self.counters.stale += 1;
        }
        found
    }

    /// Whether a match is stale (for the caller's warning).
    pub fn is_stale(&self, found: &PoseMatch) -> bool {
        found.age_ns().is_some_and(|age| age > self.max_age_ns)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use occ_geom::{pose_from_xyz_yaw, yaw_of};

    fn header(t_ns: i64, pose: &Pose) -> PoseHeader {
        let v = pose.translation.vector;
        let q = pose.rotation.coords;
        let mut h = PoseHeader {
            world_from_sensor_translation_m: [v.x, v.y, v.z],
            world_from_sensor_rotation_xyzw: [q.x, q.y, q.z, q.w],
            ..PoseHeader::default()
        };
        h.frame.sensor_time_ns = t_ns;
        h
    }

    const MS: i64 = 1_000_000;

    #[test]
    fn a_sweep_between_two_poses_gets_their_interpolation() {
        let mut track = PoseTrack::new(100 * MS);
        assert!(track.push(&header(0, &pose_from_xyz_yaw(0.0, 0.0, 1.8, 0.0))));
        assert!(track.push(&header(100 * MS, &pose_from_xyz_yaw(2.0, 1.0, 1.8, 0.2))));
        let m = track.pose_at(25 * MS);
        let PoseMatch::Interpolated { pose, age_ns } = m else {
            panic!("{m:?}");
        };
        assert_eq!(age_ns, 75 * MS);
        let v = pose.translation.vector;
        assert!(
            (v.x - 0.5).abs() < 1e-12 && (v.y - 0.25).abs() < 1e-12,
            "{v:?}"
        );
        assert!((yaw_of(&pose) - 0.05).abs() < 1e-12);
        // exactly on a pose: that pose
        let on = track.pose_at(100 * MS).pose();
        assert!((on.translation.vector.x - 2.0).abs() < 1e-12);
        let c = track.counters();
        assert_eq!((c.received, c.interpolated, c.held, c.stale), (2, 1, 1, 0));
    }

    #[test]
    fn outside_the_track_the_nearest_pose_is_held_and_an_old_one_is_stale() {
        let mut track = PoseTrack::new(50 * MS);
        track.push(&header(100 * MS, &pose_from_xyz_yaw(1.0, 0.0, 0.0, 0.0)));
        track.push(&header(200 * MS, &pose_from_xyz_yaw(2.0, 0.0, 0.0, 0.0)));
        let late = track.pose_at(240 * MS);
        assert_eq!(
            late,
            PoseMatch::Held {
                pose: pose_from_xyz_yaw(2.0, 0.0, 0.0, 0.0),
                age_ns: 40 * MS
            }
        );
        assert!(!track.is_stale(&late));
        let stale = track.pose_at(400 * MS);
        assert!(track.is_stale(&stale));
        let early = track.pose_at(0);
        assert!((early.pose().translation.vector.x - 1.0).abs() < 1e-12);
        // a gap wider than the age between two poses is stale too
        track.push(&header(1_000 * MS, &pose_from_xyz_yaw(3.0, 0.0, 0.0, 0.0)));
        track.pose_at(600 * MS);
        let c = track.counters();
        assert_eq!((c.held, c.interpolated, c.stale), (3, 1, 3));
    }

    #[test]
    fn without_poses_the_sensor_is_stationary() {
        let mut track = PoseTrack::new(MS);
        assert_eq!(track.pose_at(5), PoseMatch::Stationary);
        assert_eq!(PoseMatch::Stationary.pose(), Pose::identity());
        assert_eq!(track.counters().stationary, 1);
    }

    #[test]
    fn bad_and_out_of_order_poses_are_counted_and_skipped() {
        let mut track = PoseTrack::new(MS);
        let good = pose_from_xyz_yaw(1.0, 2.0, 3.0, 0.5);
        assert!(track.push(&header(10, &good)));
        let mut nan = header(20, &good);
        nan.world_from_sensor_translation_m[1] = f64::NAN;
        assert!(!track.push(&nan));
        let mut not_unit = header(30, &good);
        not_unit.world_from_sensor_rotation_xyzw = [0.0, 0.0, 0.0, 2.0];
        assert!(!track.push(&not_unit));
        let mut inf = header(40, &good);
        inf.world_from_sensor_rotation_xyzw[0] = f64::INFINITY;
        assert!(!track.push(&inf));
        assert!(!track.push(&header(10, &good)), "a repeated stamp");
        assert!(!track.push(&header(5, &good)), "an older stamp");
        assert!(track.push(&header(11, &good)));
        let c = track.counters();
        assert_eq!((c.received, c.malformed, c.out_of_order), (2, 3, 2));
    }

    #[test]
    fn the_track_keeps_the_newest_poses() {
        let mut track = PoseTrack::new(MS);
        for k in 0..(POSE_TRACK_LEN as i64 + 10) {
            track.push(&header(k * MS, &pose_from_xyz_yaw(k as f64, 0.0, 0.0, 0.0)));
        }
        // the ten oldest are gone: time 0 now holds pose 10
        let m = track.pose_at(0);
        assert!(
            (m.pose().translation.vector.x - 10.0).abs() < 1e-12,
            "{m:?}"
        );
    }
}
