//! Ego state and expert trajectories from logged poses (logs carry no CAN bus).

use occ_geom::{Pose, yaw_of};
use serde::{Deserialize, Serialize};

use crate::{PlanError, Trajectory, Waypoint, wrap_angle_rad};

/// Below this speed the ego counts as stopped and its curvature is 0: the heading
/// change over a few centimetres of travel is noise.
pub const STOPPED_SPEED_MPS: f64 = 0.2;
/// Curvatures beyond this magnitude (a 2 m radius) are clamped: a car cannot turn
/// tighter, so larger values are pose noise.
pub const MAX_CURVATURE_PER_M: f64 = 0.5;
/// Older sweep poses than this before the present one are not used for the ego state (a gap
/// in the sweeps, a restarted source): 1 s. The scorer and `occ eval`'s reference rows
/// both walk back no further.
pub const MAX_POSE_SPAN_NS: i64 = 1_000_000_000;
/// Slip angles beyond this magnitude (about 17°) are clamped: more is pose noise or a car
/// sliding.
pub const MAX_SLIP_RAD: f64 = 0.3;

/// The ego's motion at the present sweep, as the sampler needs it.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct EgoState {
    /// Speed along the body's forward axis (+y), m/s; negative when reversing.
    pub speed_mps: f64,
    /// Signed path curvature, 1/m; positive turns left (yaw increasing).
    pub curvature_per_m: f64,
    /// Forward acceleration, m/s² (0 when fewer than three poses gave the state).
    #[serde(default)]
    pub accel_mps2: f64,
    /// Angle of the sensor's velocity from the body's forward axis, radians, positive to the
    /// left. In a turn a sensor ahead of the rear axle moves into the turn, not along its
    /// heading: `atan(κ d)` for a sensor `d` ahead of the axle. 0 when stopped.
    #[serde(default)]
    pub slip_rad: f64,
}

impl EgoState {
    /// Checks that both values are finite.
    pub fn validate(&self) -> Result<(), PlanError> {
        for (what, v) in [
            ("ego.speed_mps", self.speed_mps),
            ("ego.curvature_per_m", self.curvature_per_m),
            ("ego.accel_mps2", self.accel_mps2),
            ("ego.slip_rad", self.slip_rad),
        ] {
            if !v.is_finite() {
                return Err(PlanError::NonFinite { what, index: 0 });
            }
        }
        Ok(())
    }

    /// Heading change per second, `speed * curvature`, rad/s (the bank's second key).
    pub fn yaw_rate_rad_per_s(&self) -> f64 {
        self.speed_mps * self.curvature_per_m
    }
}

fn pose_is_finite(p: &Pose) -> bool {
    p.translation.vector.iter().all(|v| v.is_finite())
        && p.rotation.coords.iter().all(|v| v.is_finite())
}

/// Ego state from recent sensor poses by finite differences.
///
/// `samples` are `(time_ns, world_from_sensor)` in strictly increasing time, the last
/// one the present (at least 2; 3 give a second-order estimate, more are used for the
/// curvature only). Positions are taken in the present sensor frame; the speed is the
/// forward (+y) component of the velocity (second-order backward difference over the
/// last three samples, first-order with two), the acceleration its second difference over
/// the same three samples (0 with two), the slip the direction of the velocity (the same
/// difference of x) from +y, clamped to ±[`MAX_SLIP_RAD`]. The curvature is the yaw change from the
/// first to the last sample over the distance travelled along the samples, 0 when the
/// speed is under [`STOPPED_SPEED_MPS`], clamped to ±[`MAX_CURVATURE_PER_M`].
pub fn ego_state_from_poses(samples: &[(i64, Pose)]) -> Result<EgoState, PlanError> {
    let [.., (t_now, now)] = samples else {
        return Err(PlanError::TooFewPoses {
            needed: 2,
            got: samples.len(),
        });
    };
    if samples.len() < 2 {
        return Err(PlanError::TooFewPoses {
            needed: 2,
            got: samples.len(),
        });
    }
    for (t, p) in samples {
        if !pose_is_finite(p) {
            return Err(PlanError::NonFinitePose { t_ns: *t });
        }
    }
    for w in samples.windows(2) {
        if let [(a, _), (b, _)] = w
            && b <= a
        {
            return Err(PlanError::TimesNotIncreasing {
                earlier_ns: *a,
                later_ns: *b,
            });
        }
    }
    let now_from_world = now.inverse();
    // (time s relative to now, x, y, yaw) in the present sensor frame.
    let local: Vec<(f64, f64, f64, f64)> = samples
        .iter()
        .map(|(t, p)| {
            let rel = now_from_world * p;
            (
                (t - t_now) as f64 * 1e-9,
                rel.translation.vector.x,
                rel.translation.vector.y,
                yaw_of(&rel),
            )
        })
        .collect();
    let n = local.len();
    let (vx, vy, accel_mps2) = match local.get(n.saturating_sub(3)..) {
        Some([(t0, x0, y0, _), (t1, x1, y1, _), (t2, x2, y2, _)]) => {
            // Second-order backward difference on an uneven grid, and the second
            // difference.
            let (h1, h2) = (t1 - t0, t2 - t1);
            let d1 = |p0: f64, p1: f64, p2: f64| {
                p2 * (2.0 * h2 + h1) / (h2 * (h1 + h2)) - p1 * (h1 + h2) / (h1 * h2)
                    + p0 * h2 / (h1 * (h1 + h2))
            };
            let a = 2.0 * (y2 / (h2 * (h1 + h2)) - y1 / (h1 * h2) + y0 / (h1 * (h1 + h2)));
            (d1(*x0, *x1, *x2), d1(*y0, *y1, *y2), a)
        }
        Some([(t0, x0, y0, _), (t1, x1, y1, _)]) => {
            ((x1 - x0) / (t1 - t0), (y1 - y0) / (t1 - t0), 0.0)
        }
        _ => (0.0, 0.0, 0.0),
    };
    // x is to the right, a positive slip to the left
    let slip_rad = if vy >= STOPPED_SPEED_MPS {
        (-vx).atan2(vy).clamp(-MAX_SLIP_RAD, MAX_SLIP_RAD)
    } else {
        0.0
    };
    let path_m: f64 = local
        .windows(2)
        .map(|w| match w {
            [a, b] => (b.1 - a.1).hypot(b.2 - a.2),
            _ => 0.0,
        })
        .sum();
    let curvature_per_m = match (local.first(), local.last()) {
        (Some(first), Some(last)) if vy.abs() >= STOPPED_SPEED_MPS && path_m > 0.0 => {
            (wrap_angle_rad(last.3 - first.3) / path_m)
                .clamp(-MAX_CURVATURE_PER_M, MAX_CURVATURE_PER_M)
        }
        _ => 0.0,
    };
    Ok(EgoState {
        speed_mps: vy,
        curvature_per_m,
        accel_mps2,
        slip_rad,
    })
}

/// Ego state at `t_ns` from the poses at `t_ns - 2 dt`, `t_ns - dt` and `t_ns`
/// (for example `dt_ns` = 0.1 s), looked up with `world_from_sensor_at`.
pub fn ego_state_at(
    world_from_sensor_at: impl Fn(i64) -> Option<Pose>,
    t_ns: i64,
    dt_ns: i64,
) -> Result<EgoState, PlanError> {
    if dt_ns <= 0 {
        return Err(PlanError::InvalidConfig {
            field: "dt_ns",
            value: dt_ns as f64,
            reason: "must be > 0",
        });
    }
    let mut samples = Vec::with_capacity(3);
    for k in (0..3).rev() {
        let t = t_ns - k * dt_ns;
        let p = world_from_sensor_at(t).ok_or(PlanError::MissingPose { t_ns: t })?;
        samples.push((t, p));
    }
    ego_state_from_poses(&samples)
}

/// The expert (logged) trajectory of the ego from `t0_ns`: one waypoint per horizon
/// (`t0_ns + horizons_ns[k]`), the sensor pose there expressed in the reference frame
/// (the sensor frame at `t0_ns`): `ref_from_future = inverse(world_from_ref) *
/// world_from_future`, its translation's (x, y) and its yaw as the heading.
///
/// A missing pose (past the end of the log) gives [`PlanError::MissingPose`], a NaN
/// pose [`PlanError::NonFinitePose`]; callers count these as skips.
pub fn expert_trajectory(
    world_from_sensor_at: impl Fn(i64) -> Option<Pose>,
    t0_ns: i64,
    horizons_ns: &[i64],
) -> Result<Trajectory, PlanError> {
    let world_from_ref =
        world_from_sensor_at(t0_ns).ok_or(PlanError::MissingPose { t_ns: t0_ns })?;
    if !pose_is_finite(&world_from_ref) {
        return Err(PlanError::NonFinitePose { t_ns: t0_ns });
    }
    let ref_from_world = world_from_ref.inverse();
    horizons_ns
        .iter()
        .map(|&h| {
            let t = t0_ns + h;
            let world_from_future =
                world_from_sensor_at(t).ok_or(PlanError::MissingPose { t_ns: t })?;
            if !pose_is_finite(&world_from_future) {
                return Err(PlanError::NonFinitePose { t_ns: t });
            }
            let ref_from_future = ref_from_world * world_from_future;
            let v = ref_from_future.translation.vector;
            Ok(Waypoint::new(v.x, v.y, yaw_of(&ref_from_future)))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use occ_geom::pose_from_xyz_yaw;

    /// A car on a circle of radius r (left turn) at speed v, starting at (5, 3)
    /// heading 0.3 rad: pose at time t.
    fn on_circle(r: f64, v: f64, t_s: f64) -> Pose {
        let h0: f64 = 0.3;
        let th = v * t_s / r;
        // Centre to the left of the start: left of heading h is (-cos h, -sin h).
        let (cx, cy) = (5.0 - r * h0.cos(), 3.0 - r * h0.sin());
        let h = h0 + th;
        pose_from_xyz_yaw(cx + r * h.cos(), cy + r * h.sin(), 1.8, h)
    }

    #[test]
    fn a_sensor_ahead_of_the_axle_slips_into_the_turn_and_the_prior_follows_it() {
        // The rear axle on a circle of 7.5 m (left), the sensor 0.7 m ahead of it.
        let (r, v, d) = (7.5, 3.0, 0.7);
        let sensor_at = |t: f64| on_circle(r, v, t) * occ_geom::pose_from_xyz_yaw(0.0, d, 0.0, 0.0);
        let samples: Vec<(i64, Pose)> = [-0.2, -0.1, 0.0]
            .iter()
            .map(|&t| ((t * 1e9) as i64, sensor_at(t)))
            .collect();
        let s = ego_state_from_poses(&samples).unwrap();
        let slip = (d / r).atan();
        assert!((s.slip_rad - slip).abs() < 2e-3, "{s:?} vs {slip}");
        // The prior starts along the velocity: after 1 s it is where the sensor is.
        let prior = crate::constant_state_trajectory(&s, &[0.0, 1.0, 2.0]);
        let t0_ns = 0;
        let expert = expert_trajectory(
            |t| Some(sensor_at(t as f64 * 1e-9)),
            t0_ns,
            &[0, 1_000_000_000, 2_000_000_000],
        )
        .unwrap();
        for (p, e) in prior.iter().zip(&expert) {
            assert!(p.distance_m(e) < 0.05, "{p:?} vs {e:?}");
            assert!((p.heading_rad - e.heading_rad).abs() < 0.01);
        }
        // Without the slip the path would miss by about 0.3 m after a second.
        let unslipped = crate::constant_state_trajectory(&EgoState { slip_rad: 0.0, ..s }, &[1.0]);
        assert!(unslipped[0].distance_m(&expert[1]) > 0.2);
    }

    #[test]
    fn speed_and_curvature_on_a_circle() {
        let samples: Vec<(i64, Pose)> = [-0.2, -0.1, 0.0]
            .iter()
            .map(|&t| ((t * 1e9) as i64, on_circle(25.0, 8.0, t)))
            .collect();
        let s = ego_state_from_poses(&samples).unwrap();
        assert!((s.speed_mps - 8.0).abs() < 0.01, "{s:?}");
        assert!((s.curvature_per_m - 0.04).abs() < 1e-3, "{s:?}");
        // A right turn: mirror image.
        let mirrored: Vec<(i64, Pose)> = [-0.2, -0.1, 0.0]
            .iter()
            .map(|&t| {
                let p = on_circle(25.0, 8.0, t);
                let v = p.translation.vector;
                (
                    (t * 1e9) as i64,
                    pose_from_xyz_yaw(-v.x, v.y, v.z, -yaw_of(&p)),
                )
            })
            .collect();
        let m = ego_state_from_poses(&mirrored).unwrap();
        assert!((m.curvature_per_m + 0.04).abs() < 1e-3, "{m:?}");
    }

    #[test]
    fn accelerating_straight_line_gives_the_present_speed() {
        // y = 2 t + 1.5 t^2 along heading 0 (+y): speed at t = 0 is 2 m/s.
        let samples: Vec<(i64, Pose)> = [-0.2, -0.1, 0.0]
            .iter()
            .map(|&t: &f64| {
                (
                    (t * 1e9) as i64,
                    pose_from_xyz_yaw(0.0, 2.0 * t + 1.5 * t * t, 0.0, 0.0),
                )
            })
            .collect();
        let s = ego_state_from_poses(&samples).unwrap();
        assert!((s.speed_mps - 2.0).abs() < 1e-9, "{s:?}");
        assert_eq!(s.curvature_per_m, 0.0);
    }

    #[test]
    fn stopped_ego_has_zero_curvature() {
        // Standing still with a little yaw jitter.
        let samples = vec![
            (0, pose_from_xyz_yaw(1.0, 1.0, 0.0, 0.0)),
            (100_000_000, pose_from_xyz_yaw(1.0, 1.0 + 1e-4, 0.0, 0.01)),
            (200_000_000, pose_from_xyz_yaw(1.0, 1.0, 0.0, -0.01)),
        ];
        let s = ego_state_from_poses(&samples).unwrap();
        assert!(s.speed_mps.abs() < STOPPED_SPEED_MPS);
        assert_eq!(s.curvature_per_m, 0.0);
    }

    #[test]
    fn bad_poses_are_errors_not_panics() {
        let mut bad = pose_from_xyz_yaw(0.0, 0.0, 0.0, 0.0);
        bad.translation.vector.x = f64::NAN;
        let good = pose_from_xyz_yaw(0.0, 1.0, 0.0, 0.0);
        assert!(matches!(
            ego_state_from_poses(&[(0, good), (1, bad)]),
            Err(PlanError::NonFinitePose { t_ns: 1 })
        ));
        assert!(matches!(
            ego_state_from_poses(&[(0, good)]),
            Err(PlanError::TooFewPoses { .. })
        ));
        assert!(matches!(
            ego_state_from_poses(&[(5, good), (5, good)]),
            Err(PlanError::TimesNotIncreasing { .. })
        ));
        assert!(matches!(
            ego_state_at(|_| None, 0, 100),
            Err(PlanError::MissingPose { .. })
        ));
        assert!(matches!(
            expert_trajectory(
                |t| if t == 0 { Some(good) } else { Some(bad) },
                0,
                &[0, 500]
            ),
            Err(PlanError::NonFinitePose { t_ns: 500 })
        ));
    }

    #[test]
    fn expert_trajectory_is_in_the_reference_frame() {
        // World pose at t0: at (10, 20) facing yaw 0.5; the ego drives 5 m/s forward.
        let at = |t: i64| {
            let ts = t as f64 * 1e-9;
            let h: f64 = 0.5;
            Some(pose_from_xyz_yaw(
                10.0 - h.sin() * 5.0 * ts,
                20.0 + h.cos() * 5.0 * ts,
                1.8,
                h,
            ))
        };
        let horizons: Vec<i64> = (0..7).map(|k| k * 500_000_000).collect();
        let traj = expert_trajectory(at, 0, &horizons).unwrap();
        assert_eq!(traj.len(), 7);
        for (k, w) in traj.iter().enumerate() {
            assert!(
                w.x_m.abs() < 1e-9 && (w.y_m - 2.5 * k as f64).abs() < 1e-9,
                "{w:?}"
            );
            assert!(w.heading_rad.abs() < 1e-9);
        }
    }
}
