//! Ray sets: a future sweep as rays in continuous grid coordinates.

use nalgebra::Point3;
use occ_geom::{Grid, Pose};

use crate::RaycastError;

/// Rays of one sweep, structure of arrays, in continuous grid coordinates (cells:
/// `x` = column, `y` = row, as [`Grid::to_grid_xy`]). Reuse one value across sweeps:
/// [`build_rays`] clears and refills it without giving its buffers back.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Rays {
    /// Origin x (columns).
    pub ox: Vec<f32>,
    /// Origin y (rows).
    pub oy: Vec<f32>,
    /// Endpoint x (columns).
    pub ex: Vec<f32>,
    /// Endpoint y (rows).
    pub ey: Vec<f32>,
    /// Whether the endpoint is an obstacle (a non-ground return).
    pub obstacle: Vec<bool>,
}

impl Rays {
    /// An empty set.
    pub fn new() -> Rays {
        Rays::default()
    }

    /// An empty set with room for `n` rays.
    pub fn with_capacity(n: usize) -> Rays {
        Rays {
            ox: Vec::with_capacity(n),
            oy: Vec::with_capacity(n),
            ex: Vec::with_capacity(n),
            ey: Vec::with_capacity(n),
            obstacle: Vec::with_capacity(n),
        }
    }

    /// Removes every ray, keeping the buffers.
    pub fn clear(&mut self) {
        self.ox.clear();
        self.oy.clear();
        self.ex.clear();
        self.ey.clear();
        self.obstacle.clear();
    }

    /// Number of rays (of the `ox` array; [`Rays::check`] verifies the others agree).
    pub fn len(&self) -> usize {
        self.ox.len()
    }

    /// Whether there are no rays.
    pub fn is_empty(&self) -> bool {
        self.ox.is_empty()
    }

    /// Appends one ray as given (the kernels skip invalid ones and count them).
    pub fn push(&mut self, origin_cells: (f32, f32), end_cells: (f32, f32), obstacle: bool) {
        self.ox.push(origin_cells.0);
        self.oy.push(origin_cells.1);
        self.ex.push(end_cells.0);
        self.ey.push(end_cells.1);
        self.obstacle.push(obstacle);
    }

    /// Errors when the arrays differ in length (`horizon` names the set in the error).
    pub fn check(&self, horizon: usize) -> Result<(), RaycastError> {
        let n = self.ox.len();
        if [
            self.oy.len(),
            self.ex.len(),
            self.ey.len(),
            self.obstacle.len(),
        ]
        .iter()
        .all(|&m| m == n)
        {
            Ok(())
        } else {
            Err(RaycastError::RayArrays {
                horizon,
                ox: n,
                oy: self.oy.len(),
                ex: self.ex.len(),
                ey: self.ey.len(),
                obstacle: self.obstacle.len(),
            })
        }
    }
}

/// What [`build_rays`] did with the points of a sweep.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct RayStats {
    /// Points given.
    pub points: usize,
    /// Rays written.
    pub rays: usize,
    /// Of those, obstacle rays (non-ground endpoints).
    pub obstacle_rays: usize,
    /// Points skipped because a coordinate (or the transformed one) is NaN or infinite.
    pub skipped_non_finite: usize,
    /// Points skipped because the ray would have zero length in the grid plane.
    pub skipped_zero_length: usize,
}

/// Turns a sweep into rays: origin = translation of `ref_from_sweep`, endpoint =
/// `ref_from_sweep * p_sweep`, both projected on the grid plane in cells
/// ([`Grid::to_grid_xy`]); `ground[i]` true means point `i` is a ground return, so its
/// ray is not an obstacle ray. `rays` is cleared first. Points with a NaN or infinite
/// coordinate, and rays of zero length, are skipped and counted. Points outside the
/// grid are kept: their rays still cross it.
pub fn build_rays(
    grid: &Grid,
    points_sweep: &[[f32; 3]],
    ground: &[bool],
    ref_from_sweep: &Pose,
    rays: &mut Rays,
) -> Result<RayStats, RaycastError> {
    if ground.len() != points_sweep.len() {
        return Err(RaycastError::LabelCount {
            what: "ground labels",
            points: points_sweep.len(),
            got: ground.len(),
        });
    }
    rays.clear();
    let mut stats = RayStats {
        points: points_sweep.len(),
        ..RayStats::default()
    };
    let t = ref_from_sweep.translation.vector;
    let (ox, oy) = grid.to_grid_xy(t.x, t.y);
    let (ox, oy) = (ox as f32, oy as f32);
    if !(ox.is_finite() && oy.is_finite()) {
        stats.skipped_non_finite = points_sweep.len();
        return Ok(stats);
    }
    for (p, &is_ground) in points_sweep.iter().zip(ground) {
        if !p.iter().all(|v| v.is_finite()) {
            stats.skipped_non_finite += 1;
            continue;
        }
        let q = ref_from_sweep * Point3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
        let (ex, ey) = grid.to_grid_xy(q.x, q.y);
        let (ex, ey) = (ex as f32, ey as f32);
        if !(ex.is_finite() && ey.is_finite()) {
            stats.skipped_non_finite += 1;
            continue;
        }
        if ex == ox && ey == oy {
            stats.skipped_zero_length += 1;
            continue;
        }
        rays.push((ox, oy), (ex, ey), !is_ground);
        stats.obstacle_rays += usize::from(!is_ground);
    }
    stats.rays = rays.len();
    Ok(stats)
}

#[cfg(test)]
mod tests {
    use super::*;
    use occ_geom::{Profile, pose_from_xyz_yaw};

    #[test]
    fn rays_start_at_the_sweep_origin_and_end_at_transformed_points() {
        let g = Grid::profile(Profile::Cpu);
        let pose = pose_from_xyz_yaw(2.0, 4.0, 0.0, std::f64::consts::FRAC_PI_2);
        let pts = [
            [1.0, 0.0, 0.5],
            [0.0, 3.0, -1.0],
            [f32::NAN, 0.0, 0.0],
            [0.0, 0.0, 5.0],
            [f32::INFINITY, 1.0, 1.0],
        ];
        let ground = [false, true, false, true, false];
        let mut rays = Rays::with_capacity(8);
        let s = build_rays(&g, &pts, &ground, &pose, &mut rays).unwrap();
        assert_eq!(s.points, 5);
        assert_eq!(s.rays, 2);
        assert_eq!(s.obstacle_rays, 1);
        assert_eq!(s.skipped_non_finite, 2);
        // A point straight above the sensor has zero length in the plane.
        assert_eq!(s.skipped_zero_length, 1);
        let (ox, oy) = g.to_grid_xy(2.0, 4.0);
        assert!(
            (f64::from(rays.ox[0]) - ox).abs() < 1e-5 && (f64::from(rays.oy[0]) - oy).abs() < 1e-5
        );
        // Yaw +90: sensor +x maps to reference +y.
        let (ex, ey) = g.to_grid_xy(2.0, 5.0);
        assert!(
            (f64::from(rays.ex[0]) - ex).abs() < 1e-4 && (f64::from(rays.ey[0]) - ey).abs() < 1e-4
        );
        assert_eq!(rays.obstacle, vec![true, false]);
        rays.check(0).unwrap();
        // Reuse clears.
        build_rays(&g, &pts[..1], &ground[..1], &pose, &mut rays).unwrap();
        assert_eq!(rays.len(), 1);
    }

    #[test]
    fn label_count_mismatch_is_an_error() {
        let g = Grid::profile(Profile::Cpu);
        let mut rays = Rays::new();
        let e = build_rays(&g, &[[1.0, 1.0, 0.0]], &[], &Pose::identity(), &mut rays);
        assert!(matches!(
            e,
            Err(RaycastError::LabelCount {
                points: 1,
                got: 0,
                ..
            })
        ));
        rays.ex.push(1.0);
        assert!(matches!(
            rays.check(3),
            Err(RaycastError::RayArrays { horizon: 3, .. })
        ));
    }
}
