//! Benchmark support: synthetic LiDAR-like sweeps and the timed voxelization loop
//! shared by `occ bench voxelize` and the criterion bench.

use occ_clock::Stopwatch;
use occ_geom::{Grid, pose_from_xyz_yaw};

use crate::{VoxelError, Voxelizer};

/// A deterministic sweep of `n` points shaped like a spinning 64-beam LiDAR's, in the
/// order such a sensor emits them (azimuth by azimuth, beam by beam): the lower beams
/// return from a ground plane 1.84 m below the sensor out to about 70 m, the upper
/// ones from walls and vehicles at random ranges.
pub fn synthetic_sweep(n: usize, seed: u64) -> Vec<[f32; 3]> {
    const BEAMS: usize = 64;
    let mut state = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    let mut next = move || {
        // xorshift64*: enough for benchmark geometry.
        state ^= state >> 12;
        state ^= state << 25;
        state ^= state >> 27;
        (state.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 40) as f32 / (1u64 << 24) as f32
    };
    let steps = n.div_ceil(BEAMS).max(1);
    (0..n)
        .map(|i| {
            let az = (i / BEAMS) as f32 / steps as f32 * std::f32::consts::TAU;
            let beam = i % BEAMS;
            let ground = beam < BEAMS * 6 / 10;
            let (r, z) = if ground {
                // Ground range grows with the beam's elevation.
                let r = 2.0 + 68.0 * (beam as f32 / (BEAMS as f32 * 0.6)).powi(2);
                (r * (1.0 + 0.02 * next()), -1.84)
            } else {
                (3.0 + 60.0 * next(), -1.84 + 3.0 * next())
            };
            [r * az.cos(), r * az.sin(), z]
        })
        .collect()
}

/// Result of [`run`]: per-sweep times in seconds, sorted.
#[derive(Debug, Clone)]
pub struct BenchRun {
    /// Sorted per-iteration times (push + voxelize), seconds.
    pub times_s: Vec<f64>,
    /// Points per sweep.
    pub points_per_sweep: usize,
    /// Sweeps in the history.
    pub history: usize,
}

impl BenchRun {
    /// Quantile `q` in [0, 1] of the iteration time, seconds.
    pub fn quantile_s(&self, q: f64) -> f64 {
        if self.times_s.is_empty() {
            return f64::NAN;
        }
        let i = ((self.times_s.len() - 1) as f64 * q).round() as usize;
        self.times_s[i.min(self.times_s.len() - 1)]
    }
}

/// Fills the history, then times `iters` frames of push + voxelize on this thread.
/// The ego drives forward at 10 m/s with a slight turn, so every frame re-aligns
/// every sweep of the history.
pub fn run(grid: &Grid, points_per_sweep: usize, iters: usize) -> Result<BenchRun, VoxelError> {
    let history = grid.history();
    let period_s = grid.config().sweep_period_ms as f64 * 1e-3;
    let sweeps: Vec<Vec<[f32; 3]>> = (0..8)
        .map(|k| synthetic_sweep(points_per_sweep, k))
        .collect();
    let mut v = Voxelizer::new(grid.clone());
    let mut out = vec![0u8; v.input_len()];
    let capacity = (history - 1) * grid.config().history_stride + 1;
    let mut times_s = Vec::with_capacity(iters);
    for k in 0..(capacity + iters) {
        let t_s = k as f64 * period_s;
        let pose = pose_from_xyz_yaw(0.0, 10.0 * t_s, 1.84, 0.02 * t_s);
        let watch = Stopwatch::start();
        v.push(
            k as u64,
            (t_s * 1e9) as i64,
            pose,
            &sweeps[k % sweeps.len()],
        )?;
        v.voxelize_into(&mut out)?;
        if k >= capacity {
            times_s.push(watch.elapsed_s());
        }
    }
    times_s.sort_by(f64::total_cmp);
    Ok(BenchRun {
        times_s,
        points_per_sweep,
        history,
    })
}
