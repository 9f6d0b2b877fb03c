//! The benchmark setting of `occ bench raycast` and the criterion bench: synthetic,
//! LiDAR-like sweeps over the grid, and timed runs of every kernel on a rayon pool of
//! exactly the requested size.

use occ_clock::Stopwatch;
use occ_geom::{Grid, Pose, pose_from_xyz_yaw};
use serde::Serialize;

use crate::{
    DistanceLoss, FreespaceWorkspace, GridDims, RaycastError, Raymax, Rays, RenderWorkspace,
    TraversalStats, build_rays, gt_freespace_with, render_distance,
};

/// One kernel's figures, one JSON line of `occ bench raycast`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct KernelResult {
    /// Kernel name, e.g. `raycast.raymax_fwd`.
    pub bench: String,
    /// Threads of the rayon pool it ran on.
    pub threads: usize,
    /// Rays per call (all horizons).
    pub rays: u64,
    /// Cells visited per call (all horizons; for `raycast.critic_step` both kernels).
    pub cell_visits: u64,
    /// Timed calls.
    pub iters: usize,
    /// Median wall time of one call, milliseconds.
    pub ms_p50: f64,
    /// Fastest call, milliseconds.
    pub ms_min: f64,
    /// Rays per second at the median.
    pub rays_per_s: f64,
    /// Cell visits per second per thread at the median.
    pub cell_visits_per_s_per_core: f64,
    /// Grid columns x rows.
    pub grid_cells: [usize; 2],
    /// Points per sweep.
    pub points_per_sweep: usize,
    /// Horizons (sweeps) per call.
    pub horizons: usize,
}

/// Why a benchmark could not run.
#[derive(Debug, thiserror::Error)]
pub enum BenchError {
    /// The thread pool could not be built.
    #[error("cannot build a rayon pool of {threads} threads: {reason}")]
    Pool {
        /// Threads asked for.
        threads: usize,
        /// rayon's message.
        reason: String,
    },
    /// A kernel refused its input.
    #[error(transparent)]
    Raycast(#[from] RaycastError),
}

/// SplitMix64: a small deterministic generator for the synthetic data.
#[derive(Debug, Clone)]
struct Rng(u64);

impl Rng {
    fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in [0, 1).
    fn unit(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }
}

/// A synthetic LiDAR-like sweep in its sensor frame, with ground labels and its
/// `ref_from_sweep` (the ego drives forward 2.5 m per horizon with a slight turn).
///
/// 32 beams from -30 to +10 degrees elevation, sensor 1.84 m above flat ground,
/// azimuth-major order as a spinning sensor delivers them. Obstacles (walls, cars) at
/// 4 to 60 m fill sectors of random width; beams below the horizon that reach the
/// ground before the obstacle are ground returns; beams at or above the horizon with
/// no obstacle hit a distant facade at 90 m (beyond the reference grid).
pub fn synthetic_sweep(
    points: usize,
    horizon: usize,
    seed: u64,
) -> (Vec<[f32; 3]>, Vec<bool>, Pose) {
    const BEAMS: usize = 32;
    const SENSOR_HEIGHT_M: f64 = 1.84;
    let mut rng = Rng(seed ^ (horizon as u64).wrapping_mul(0x5851_F42D_4C95_7F2D));
    let azimuths = points.div_ceil(BEAMS).max(1);
    let mut pts = Vec::with_capacity(points);
    let mut ground = Vec::with_capacity(points);
    let mut obstacle_m = f64::INFINITY;
    let mut sector_left = 0usize;
    'outer: for a in 0..azimuths {
        if sector_left == 0 {
            sector_left = 4 + (rng.unit() * 120.0) as usize;
            obstacle_m = if rng.unit() < 0.25 {
                f64::INFINITY
            } else {
                4.0 + rng.unit() * 56.0
            };
        }
        sector_left -= 1;
        let az = std::f64::consts::TAU * (a as f64 + 0.5) / azimuths as f64;
        let (sa, ca) = az.sin_cos();
        for b in 0..BEAMS {
            if pts.len() == points {
                break 'outer;
            }
            let el = (-30.0 + 40.0 * b as f64 / (BEAMS - 1) as f64).to_radians();
            let noise = 1.0 + 0.002 * (rng.unit() - 0.5);
            let (r, z, is_ground) = if el < 0.0 && SENSOR_HEIGHT_M / (-el).tan() < obstacle_m {
                (SENSOR_HEIGHT_M / (-el).tan(), -SENSOR_HEIGHT_M, true)
            } else {
                let r = if obstacle_m.is_finite() {
                    obstacle_m
                } else {
                    90.0
                };
                (r, r * el.tan(), false)
            };
            let r = r * noise;
            pts.push([(r * ca) as f32, (r * sa) as f32, z as f32]);
            ground.push(is_ground);
        }
    }
    let pose = pose_from_xyz_yaw(0.0, 2.5 * horizon as f64, 0.0, 0.02 * horizon as f64);
    (pts, ground, pose)
}

/// The ray sets of `horizons` synthetic sweeps of `points_per_sweep` points each.
pub fn synthetic_rays(
    grid: &Grid,
    points_per_sweep: usize,
    horizons: usize,
    seed: u64,
) -> Result<Vec<Rays>, RaycastError> {
    (0..horizons)
        .map(|h| {
            let (pts, ground, pose) = synthetic_sweep(points_per_sweep, h, seed);
            let mut rays = Rays::with_capacity(pts.len());
            build_rays(grid, &pts, &ground, &pose, &mut rays)?;
            Ok(rays)
        })
        .collect()
}

/// Smooth pseudo-random occupancy logits `[T, L, W]` in about [-6, 3].
pub fn synthetic_logits(dims: &GridDims, horizons: usize, seed: u64) -> Vec<f32> {
    let mut rng = Rng(seed);
    (0..horizons * dims.cells())
        .map(|i| {
            let c = i % dims.width;
            let r = (i / dims.width) % dims.length;
            let wave = ((c as f64) * 0.07).sin() * ((r as f64) * 0.05).cos();
            (-1.5 + 3.0 * wave + 1.5 * (rng.unit() - 0.5)) as f32
        })
        .collect()
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    match v.len() {
        0 => f64::NAN,
        n if n % 2 == 1 => v.get(n / 2).copied().unwrap_or(f64::NAN),
        n => {
            (v.get(n / 2 - 1).copied().unwrap_or(f64::NAN)
                + v.get(n / 2).copied().unwrap_or(f64::NAN))
                / 2.0
        }
    }
}

/// Times every raycast kernel on `horizons` synthetic sweeps of `points_per_sweep`
/// points over `grid`, on a rayon pool of exactly `threads` threads: one untimed
/// warm-up call, then `iters` timed calls each (at least 1). Kernels:
/// `raycast.gt_freespace`, `raycast.raymax_fwd`, `raycast.raymax_fwd_bwd`,
/// `raycast.render_fwd_bwd` (L1 loss) and `raycast.critic_step` (ground truth plus
/// raymax forward and backward).
pub fn run_all(
    grid: &Grid,
    points_per_sweep: usize,
    horizons: usize,
    threads: usize,
    iters: usize,
) -> Result<Vec<KernelResult>, BenchError> {
    run_kernels(grid, points_per_sweep, horizons, threads, iters, &KERNELS)
}

/// Every kernel name [`run_all`] reports, in order.
pub const KERNELS: [&str; 8] = [
    "raycast.gt_freespace",
    "raycast.raymax_fwd",
    "raycast.raymax_fwd_bwd",
    "raycast.render_fwd_bwd",
    "raycast.critic_step",
    "raycast.gt_freespace_every_ray",
    "raycast.raymax_fwd_every_ray",
    "raycast.critic_step_every_ray",
];

/// [`run_all`] restricted to the kernels named in `only` (names from [`KERNELS`]);
/// the `_every_ray` variants walk every ray, without the shared-path shortcut.
pub fn run_kernels(
    grid: &Grid,
    points_per_sweep: usize,
    horizons: usize,
    threads: usize,
    iters: usize,
    only: &[&str],
) -> Result<Vec<KernelResult>, BenchError> {
    let threads = threads.max(1);
    let iters = iters.max(1);
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .map_err(|e| BenchError::Pool {
            threads,
            reason: e.to_string(),
        })?;
    let dims = GridDims::of(grid)?;
    let rays = synthetic_rays(grid, points_per_sweep, horizons.max(1), 1)?;
    let horizons = rays.len();
    let logits = synthetic_logits(&dims, horizons, 2);
    let densities: Vec<f32> = logits.iter().map(|&x| (1.0 + x.exp()).ln()).collect();
    let n_rays: u64 = rays.iter().map(|r| r.len() as u64).sum();
    let total = horizons * dims.cells();
    let mut gt = vec![0i8; total];
    let mut grad = vec![0f32; total];
    let mut fs_ws = FreespaceWorkspace::new();
    let mut rm = Raymax::new();
    let mut rw = RenderWorkspace::new();

    pool.install(|| {
        let mut results = Vec::new();
        let mut time = |name: &str,
                        f: &mut dyn FnMut() -> Result<TraversalStats, RaycastError>|
         -> Result<(), RaycastError> {
            if !only.contains(&name) {
                return Ok(());
            }
            let st = f()?;
            let mut ms = Vec::with_capacity(iters);
            for _ in 0..iters {
                let sw = Stopwatch::start();
                f()?;
                ms.push(sw.elapsed_s() * 1e3);
            }
            let min = ms.iter().copied().fold(f64::INFINITY, f64::min);
            let p50 = median(ms);
            let s = p50 / 1e3;
            results.push(KernelResult {
                bench: name.to_string(),
                threads,
                rays: n_rays,
                cell_visits: st.cell_visits,
                iters,
                ms_p50: p50,
                ms_min: min,
                rays_per_s: n_rays as f64 / s,
                cell_visits_per_s_per_core: st.cell_visits as f64 / s / threads as f64,
                grid_cells: [dims.width, dims.length],
                points_per_sweep,
                horizons,
            });
            Ok(())
        };
        time("raycast.gt_freespace", &mut || {
            gt_freespace_with(&dims, &rays, &mut fs_ws, &mut gt)
        })?;
        time("raycast.raymax_fwd", &mut || {
            rm.forward(&dims, &logits, &rays)
        })?;
        time("raycast.raymax_fwd_bwd", &mut || {
            let st = rm.forward(&dims, &logits, &rays)?;
            rm.backward(&gt, &mut grad)?;
            Ok(st)
        })?;
        time("raycast.render_fwd_bwd", &mut || {
            render_distance(
                &dims,
                &densities,
                &rays,
                DistanceLoss::L1,
                &mut rw,
                Some(&mut grad),
            )
            .map(|o| o.stats)
        })?;
        time("raycast.critic_step", &mut || {
            let a = gt_freespace_with(&dims, &rays, &mut fs_ws, &mut gt)?;
            let b = rm.forward(&dims, &logits, &rays)?;
            rm.backward(&gt, &mut grad)?;
            Ok(a.merged(b))
        })?;
        fs_ws.walk_every_ray = true;
        rm.walk_every_ray = true;
        time("raycast.gt_freespace_every_ray", &mut || {
            gt_freespace_with(&dims, &rays, &mut fs_ws, &mut gt)
        })?;
        time("raycast.raymax_fwd_every_ray", &mut || {
            rm.forward(&dims, &logits, &rays)
        })?;
        time("raycast.critic_step_every_ray", &mut || {
            let a = gt_freespace_with(&dims, &rays, &mut fs_ws, &mut gt)?;
            let b = rm.forward(&dims, &logits, &rays)?;
            rm.backward(&gt, &mut grad)?;
            Ok(a.merged(b))
        })?;
        Ok::<_, BenchError>(results)
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use occ_geom::Profile;

    #[test]
    fn synthetic_sweeps_are_lidar_like_and_mostly_in_the_grid() {
        let g = Grid::profile(Profile::Reference);
        let (pts, ground, _) = synthetic_sweep(10_000, 0, 1);
        assert_eq!(pts.len(), 10_000);
        let n_ground = ground.iter().filter(|&&x| x).count();
        assert!(n_ground > 2_000 && n_ground < 8_000, "{n_ground}");
        let inside = pts
            .iter()
            .filter(|p| g.cell_of([f64::from(p[0]), f64::from(p[1]), 0.0]).is_some())
            .count();
        assert!(inside > 7_000, "{inside}");
    }

    #[test]
    fn run_all_reports_every_kernel() {
        let g = Grid::profile(Profile::Cpu);
        let r = run_all(&g, 2_000, 2, 2, 1).unwrap();
        let names: Vec<&str> = r.iter().map(|k| k.bench.as_str()).collect();
        assert_eq!(
            run_kernels(&g, 500, 1, 1, 1, &["raycast.raymax_fwd"])
                .unwrap()
                .len(),
            1
        );
        assert_eq!(names, KERNELS);
        for k in &r {
            assert_eq!(k.threads, 2);
            assert!(k.cell_visits > 0 && k.ms_p50 > 0.0 && k.rays_per_s > 0.0);
            let line = serde_json::to_string(k).unwrap();
            assert!(line.contains("\"cell_visits_per_s_per_core\""));
        }
    }
}
