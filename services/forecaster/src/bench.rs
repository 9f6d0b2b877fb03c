//! The timing helper behind `occ bench forecast`.

use occ_clock::Stopwatch;
use occ_geom::Grid;

use crate::{Backend, ForecastError};

/// The benchmark's input: about 5 % of the grid's voxels set, spread deterministically.
pub fn bench_input(grid: &Grid) -> Vec<u8> {
    let [c, l, w] = grid.input_shape();
    (0..c * l * w)
        .map(|i| u8::from((i.wrapping_mul(2_654_435_761) >> 7) % 20 == 0))
        .collect()
}

/// Runs `backend` `iters` times (at least once, after one untimed warm-up) on a fixed
/// synthetic input of the grid's shape and returns the median time per forecast, in
/// milliseconds (`ms_p50`).
///
/// The input has about 5 % of its voxels set, spread deterministically, so a model sees
/// non-trivial data; the output buffers are allocated once, as a shared-memory sample is.
pub fn bench(backend: &mut dyn Backend, grid: &Grid, iters: usize) -> Result<f64, ForecastError> {
    let input = bench_input(grid);
    let [t, l, w] = grid.forecast_shape();
    let mut logits = vec![0.0_f32; t * l * w];
    let mut residual = vec![0.0_f32; t * l * w];
    backend.forecast(&input, &mut logits, &mut residual)?;
    let mut times_ms = Vec::with_capacity(iters.max(1));
    for _ in 0..iters.max(1) {
        let sw = Stopwatch::start();
        backend.forecast(&input, &mut logits, &mut residual)?;
        times_ms.push(sw.elapsed_s() * 1e3);
    }
    times_ms.sort_by(f64::total_cmp);
    let n = times_ms.len();
    let p50 = if n % 2 == 1 {
        times_ms[n / 2]
    } else {
        0.5 * (times_ms[n / 2 - 1] + times_ms[n / 2])
    };
    Ok(p50)
}
