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
    /// Points skipped because they lie inside the ego footprint (no ray leaves it).
    pub skipped_in_footprint: usize,
}

/// Turns a sweep into rays: sensor = translation of `ref_from_sweep`, endpoint =
/// `ref_from_sweep * p_sweep`, both projected on the grid plane in cells
/// ([`Grid::to_grid_xy`]); `ground[i]` true means point `i` is a ground return, so its
/// ray is not an obstacle ray. `rays` is cleared first. Points with a NaN or infinite
/// coordinate, and rays of zero length, are skipped and counted. Points outside the
/// grid are kept: their rays still cross it.
///
/// **The ego footprint.** The sensor sits inside its own vehicle and sees nothing of it,
/// so a ray's origin is not the sensor but the point where the segment from the sensor
/// to its return leaves the grid's ego box ([`occ_geom::EgoBox`], in the sweep's own
/// sensor frame, so posed at the sweep's time). Every kernel walks from that origin: the
/// ground-truth freespace, the raymax running maximum (and so the loss and its
/// gradient) and the rendered distance never see a cell wholly inside the footprint,
/// whatever the forecast holds there. Returns inside the box are skipped and counted
/// (the voxelizer removes them from the input too).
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
    let (sx, sy) = grid.to_grid_xy(t.x, t.y);
    if !(sx.is_finite() && sy.is_finite()) {
        stats.skipped_non_finite = points_sweep.len();
        return Ok(stats);
    }
    let ego = grid.config().ego_box;
    for (p, &is_ground) in points_sweep.iter().zip(ground) {
        if !p.iter().all(|v| v.is_finite()) {
            stats.skipped_non_finite += 1;
            continue;
        }
        let q = ref_from_sweep * Point3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
        let (ex, ey) = grid.to_grid_xy(q.x, q.y);
        if !(ex.is_finite() && ey.is_finite()) {
            stats.skipped_non_finite += 1;
            continue;
        }
        if ex == sx && ey == sy {
            stats.skipped_zero_length += 1;
            continue;
        }
        // The sensor-to-point segment is linear in its parameter in every frame, so the
        // exit found in the sensor frame is the same fraction of the projected segment.
        let Some(s) = footprint_exit(&ego, p[0], p[1]) else {
            stats.skipped_in_footprint += 1;
            continue;
        };
        let (ox, oy) = (sx + s * (ex - sx), sy + s * (ey - sy));
        rays.push((ox as f32, oy as f32), (ex as f32, ey as f32), !is_ground);
        stats.obstacle_rays += usize::from(!is_ground);
    }
    stats.rays = rays.len();
    Ok(stats)
}

/// Where the segment from the sensor (the sensor-frame origin) to the point `(x_m, y_m)`
/// leaves `ego`, as a fraction of the segment in `[0, 1)`; `None` when the point lies in
/// the closed box (the segment never leaves it). A sensor outside its own box (an odd
/// configuration) starts its rays at the sensor: 0.
fn footprint_exit(ego: &occ_geom::EgoBox, x_m: f32, y_m: f32) -> Option<f64> {
    if !ego.contains(0.0, 0.0) {
        return Some(0.0);
    }
    if ego.contains(x_m, y_m) {
        return None;
    }
    let (x_m, y_m) = (f64::from(x_m), f64::from(y_m));
    // From inside a box a ray leaves through the first bound it meets on either axis.
    let axis = |d: f64, lo: f64, hi: f64| match d {
        d if d > 0.0 => hi / d,
        d if d < 0.0 => lo / d,
        _ => f64::INFINITY,
    };
    let s = axis(x_m, ego.x_min_m, ego.x_max_m).min(axis(y_m, ego.y_min_m, ego.y_max_m));
    Some(s.clamp(0.0, 1.0))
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
        // Yaw +90: sensor +x maps to reference +y. The ray starts where it leaves the ego
        // box (at x_max of the 1 m to the point), not at the sensor.
        let exit = g.config().ego_box.x_max_m;
        assert!(exit > 0.0 && exit < 1.0);
        let (sx, sy) = g.to_grid_xy(2.0, 4.0);
        let (ex, ey) = g.to_grid_xy(2.0, 5.0);
        let (ox, oy) = (sx + exit * (ex - sx), sy + exit * (ey - sy));
        assert!(
            (f64::from(rays.ox[0]) - ox).abs() < 1e-4 && (f64::from(rays.oy[0]) - oy).abs() < 1e-4
        );
        assert!(
            (f64::from(rays.ex[0]) - ex).abs() < 1e-4 && (f64::from(rays.ey[0]) - ey).abs() < 1e-4
        );
        // Sensor +y 3 m: leaves the box at y_max 2.5 m.
        let (ex1, ey1) = g.to_grid_xy(-1.0, 4.0);
        let oy1 = sy + (2.5 / 3.0) * (ey1 - sy);
        let ox1 = sx + (2.5 / 3.0) * (ex1 - sx);
        assert!(
            (f64::from(rays.ox[1]) - ox1).abs() < 1e-4
                && (f64::from(rays.oy[1]) - oy1).abs() < 1e-4
        );
        assert_eq!(rays.obstacle, vec![true, false]);
        rays.check(0).unwrap();
        // Reuse clears.
        build_rays(&g, &pts[..1], &ground[..1], &pose, &mut rays).unwrap();
        assert_eq!(rays.len(), 1);
    }

    #[test]
    fn returns_inside_the_ego_box_are_skipped_and_counted() {
        let g = Grid::profile(Profile::Cpu);
        let pts = [[0.5, 2.0, 0.0], [0.0, -1.5, 0.0], [0.0, -1.6, 0.0]];
        let mut rays = Rays::new();
        let s = build_rays(&g, &pts, &[false; 3], &Pose::identity(), &mut rays).unwrap();
        assert_eq!(s.skipped_in_footprint, 2);
        assert_eq!(s.rays, 1);
        // The last ray starts on the box's rear edge, 1.5 m behind the sensor.
        let (_, sy) = g.to_grid_xy(0.0, 0.0);
        let back = f64::from(rays.oy[0]) - sy;
        assert!((back + 1.5 / g.config().cell_m).abs() < 1e-4, "{back}");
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
