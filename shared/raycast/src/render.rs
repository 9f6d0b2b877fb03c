//! Expected ray distance by volume rendering (ALGORITHMS.md §4.3), forward and backward.
//!
//! Per ray, over the cells `i = 0..N` it crosses from the origin (or its grid entry) on
//! to the grid edge: densities `s_i >= 0`, exit distances `d_i`, crossing lengths
//! `delta_i = max(0, d_i - d_{i-1})` with `d_{-1}` the grid entry distance (0 for an
//! origin inside the grid), optical depth `c_i = sum_{j<=i} s_j delta_j`,
//! `E_i = exp(-c_i)`, `E_{-1} = 1`, termination probabilities `p_i = E_{i-1} - E_i`,
//! escape probability `p_out = E_{N-1}` and
//!
//! `D = sum_i p_i d_i + p_out d_end`.
//!
//! **Units.** The optical depth uses `delta` in **cells**, so `s` is a density per cell
//! (`s = -ln(1 - p)` stops a ray within one full cell crossing with probability p, as
//! in the metric of §5); distances `d_i`, `d_end`, `D` and the measured distance are in
//! **metres** (cells times `cell_m`).
//!
//! **Escape term.** `d_end` is the grid exit `d_{N-1}` when the measured endpoint lies
//! in the grid (or exactly on its edge), and the measured distance `|e - o|` when the
//! endpoint lies beyond the grid: a ray that escapes every crossed cell is credited
//! with the distance it was actually measured at.
//!
//! **Gradient.** With `g_j = d_{j+1} - d_j` for `j < N-1` and `g_{N-1} = d_end - d_{N-1}`:
//! `dD/ds_k = -delta_k * sum_{j>=k} E_j g_j` (computed per ray with one suffix sum).
//!
//! **Losses** (mean over the rays that enter the grid, all horizons together), with d
//! the measured distance: L1 `|D - d|`, L2 `(D - d)^2`, abs-rel `|D - d| / d`;
//! `sign(0) = 0` for the sub-gradients of the absolute values.
//!
//! **Evaluation.** `D` is summed in the telescoped form
//! `D = d_{-1} + sum_i E_{i-1} (d_i - d_{i-1}) + E_{N-1} (d_end - d_{N-1})
//!    = d_{-1} + delta_0 + S_0`, `S_k = sum_{j>=k} E_j g_j`, whose terms are all >= 0
//! (no cancellation), and since `d_{j+1} - d_j = delta_{j+1}` (cells
//! times `cell_m`) the crossing lengths are the only per-cell distances needed: they
//! are exact differences of the traversal's fixed-point exit distances, rounded once
//! to f32. The optical depth, `D`, the suffix sums and the loss are accumulated in
//! f64; `E_i = exp(-c_i)` is evaluated in f32 (a polynomial, about 1 ulp) and is
//! flushed to 0 once `c_i > 87` (`E < 1.7e-38`, the bottom of the f32 normal range).
//! From that cell on every term of `D` and of the gradient is exactly 0 (the depth
//! cannot decrease for densities >= 0), so the walk stops there: the result is that of
//! the full walk with the same f32 `E` (it differs from exact arithmetic by less than
//! `1.7e-38` times a distance), and `cell_visits` counts the cells actually walked.
//! Per cell, `delta_k S_k` is rounded to f32 before the f32 gradient sums.
//!
//! Per ray: (1) the walk keeps `(cell, delta, c)` of each cell in a per-chunk scratch
//! (no per-ray allocation, no second walk); (2) `E` for all cells in one branch-free
//! (vectorized) pass; (3) one backward pass from the last cell computes the suffix
//! sums `S_k` and `w_k = delta_k S_k` in place of `E_k`, and
//! `D = d_{-1} + delta_0 + S_0` (the telescoped form above); (4) the loss derivative
//! scales `-w_k`, scattered into the chunk's gradient grid (f32, as before). The chunk
//! grids live in the workspace; only the rows a chunk touched are cleared and merged,
//! in chunk order.

use std::ops::ControlFlow;

use rayon::prelude::*;

use crate::{GridDims, RaycastError, Rays, T_FIXED_ONE, TraversalStats, check_rays, check_tensor};

/// Fixed number of ray chunks per horizon. Gradients are summed per chunk in ray order
/// and the chunks in chunk order, so this constant, not the thread count, fixes the
/// floating-point summation order.
const CHUNKS_PER_HORIZON: usize = 4;

/// Optical depth beyond which `E = exp(-c)` is flushed to 0 (and the walk stops).
const FLUSH_DEPTH: f64 = 87.0;

/// One fixed-point unit (see [`T_FIXED_ONE`]) in cells, f32.
const INV_T_FIXED_ONE_F32: f32 = 1.0 / 4_294_967_296.0;

/// `exp(-c)` in f32 for `0 <= c <= FLUSH_DEPTH` (callers flush larger depths to 0):
/// Cody–Waite reduction `x = n ln 2 + r`, `|r| <= ln 2 / 2`, and the Cephes `expf`
/// polynomial (about 1 ulp), scaled by `2^n` through the exponent bits. Branch-free.
#[inline(always)]
fn exp_neg(c: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    // 1.5 * 2^23: adding it rounds to the nearest integer, kept in the low mantissa bits.
    const ROUND: f32 = 12_582_912.0;
    // Clamped so that n stays in [-127, 0] (and NaN stays NaN through r).
    let x = (-c).clamp(-87.5, 0.0);
    let k = x * LOG2E + ROUND;
    let n = k - ROUND;
    let r = x - n * LN2_HI - n * LN2_LO;
    let mut p = 1.987_569_1e-4f32;
    p = p * r + 1.398_199_9e-3;
    p = p * r + 8.333_452e-3;
    p = p * r + 4.166_579_6e-2;
    p = p * r + 1.666_666_5e-1;
    p = p * r + 0.5;
    p = p * r * r + r + 1.0;
    // n = k's low mantissa bits minus 2^22 (ROUND's); 2^n = (n + 127) << 23.
    let n_int = (k.to_bits() as i32).wrapping_sub(ROUND.to_bits() as i32);
    let scale = f32::from_bits((n_int.wrapping_add(127) as u32) << 23);
    p * scale
}

/// The loss on the expected distance.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DistanceLoss {
    /// `|D - d|`.
    L1,
    /// `(D - d)^2`.
    L2,
    /// `|D - d| / d`.
    AbsRel,
}

impl DistanceLoss {
    /// Loss and its derivative with respect to `D`.
    #[inline]
    fn eval(self, pred_m: f64, measured_m: f64) -> (f64, f64) {
        let e = pred_m - measured_m;
        let sign = if e > 0.0 {
            1.0
        } else if e < 0.0 {
            -1.0
        } else {
            0.0
        };
        match self {
            DistanceLoss::L1 => (e.abs(), sign),
            DistanceLoss::L2 => (e * e, 2.0 * e),
            DistanceLoss::AbsRel => (e.abs() / measured_m, sign / measured_m),
        }
    }
}

/// Per-chunk buffers: the gradient sum over the chunk's rays (one horizon's grid) and
/// the per-ray scratch, one entry per crossed cell (room for the longest walk).
#[derive(Debug, Default)]
struct ChunkBuf {
    grad: Vec<f32>,
    /// Cells `lo..hi` of `grad` that may be non-zero (the rest is zero): whole rows.
    dirty: (usize, usize),
    /// The crossed cells of the ray.
    cells: Vec<Cell>,
    /// `E_k = exp(-c_k)` per crossed cell.
    e: Vec<f32>,
}

/// One crossed cell in the per-ray scratch.
#[derive(Debug, Clone, Copy, Default)]
struct Cell {
    /// Flat cell index.
    index: u32,
    /// Crossing length `delta`, cells.
    delta: f32,
    /// Optical depth `c` after the cell.
    depth: f32,
}

/// Reusable buffers of [`render_distance`].
#[derive(Debug, Default)]
pub struct RenderWorkspace {
    chunks: Vec<ChunkBuf>,
}

impl RenderWorkspace {
    /// Empty; grows on first use.
    pub fn new() -> RenderWorkspace {
        RenderWorkspace::default()
    }
}

/// What [`render_distance`] computed.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RenderOutput {
    /// Per horizon, per ray, the expected distance `D`, metres; NaN for rays that are
    /// invalid or never enter the grid.
    pub distance_m: Vec<Vec<f32>>,
    /// The mean loss over the rays used.
    pub loss: f64,
    /// Rays in the loss (valid and entering the grid).
    pub rays_used: usize,
    /// Traversal counts.
    pub stats: TraversalStats,
}

/// Forward (and, when `grad_densities` is given, backward) of the expected-distance
/// renderer over `densities [T, L, W]` (per cell, >= 0) for the rays `rays[t]` of each
/// horizon. `grad_densities [T, L, W]` is overwritten with `dLoss/ds`.
pub fn render_distance(
    dims: &GridDims,
    densities: &[f32],
    rays: &[Rays],
    loss: DistanceLoss,
    ws: &mut RenderWorkspace,
    grad_densities: Option<&mut [f32]>,
) -> Result<RenderOutput, RaycastError> {
    check_rays(rays)?;
    let horizons = rays.len();
    check_tensor("densities", densities.len(), dims, horizons)?;
    if let Some(g) = &grad_densities {
        check_tensor("density gradient", g.len(), dims, horizons)?;
    }
    let want_grad = grad_densities.is_some();
    let cells = dims.cells();
    let tasks = horizons * CHUNKS_PER_HORIZON;
    if ws.chunks.len() != tasks {
        ws.chunks.resize_with(tasks, ChunkBuf::default);
    }
    let seg_cap = dims.width + dims.length + 4;
    for c in &mut ws.chunks {
        if want_grad && c.grad.len() != cells {
            c.grad.clear();
            c.grad.resize(cells, 0.0);
            c.dirty = (0, 0);
        }
        if c.cells.len() < seg_cap {
            c.cells.resize(seg_cap, Cell::default());
            c.e.resize(seg_cap, 0.0);
        }
    }
    let mut distance_m: Vec<Vec<f32>> = rays.iter().map(|r| vec![f32::NAN; r.len()]).collect();
    // Split each horizon's distance output into the task's ray range.
    let mut jobs: Vec<(usize, usize, &mut [f32])> = Vec::with_capacity(tasks);
    for (h, (r, out)) in rays.iter().zip(distance_m.iter_mut()).enumerate() {
        let n = r.len();
        let mut rest: &mut [f32] = out;
        for k in 0..CHUNKS_PER_HORIZON {
            let (lo, hi) = (k * n / CHUNKS_PER_HORIZON, (k + 1) * n / CHUNKS_PER_HORIZON);
            let (head, tail) = rest.split_at_mut((hi - lo).min(rest.len()));
            rest = tail;
            jobs.push((h, lo, head));
        }
    }
    let results: Vec<(f64, usize, TraversalStats)> = jobs
        .into_par_iter()
        .zip(ws.chunks.par_iter_mut())
        .map(|((h, lo, out), buf)| {
            run_chunk(dims, densities, rays, loss, h, lo, out, buf, want_grad)
        })
        .collect();
    let mut out = RenderOutput::default();
    let mut loss_sum = 0.0;
    for (l, n, st) in &results {
        loss_sum += l;
        out.rays_used += n;
        out.stats = out.stats.merged(*st);
    }
    let inv_n = if out.rays_used > 0 {
        1.0 / out.rays_used as f64
    } else {
        0.0
    };
    out.loss = loss_sum * inv_n;
    if let Some(gd) = grad_densities {
        let chunks = &ws.chunks;
        gd.par_chunks_mut(cells).enumerate().for_each(|(h, gh)| {
            let mine = chunks
                .get(h * CHUNKS_PER_HORIZON..(h + 1) * CHUNKS_PER_HORIZON)
                .unwrap_or(&[]);
            // Cells some chunk touched; every chunk's buffer is zero outside its own range.
            let (lo, hi) = mine
                .iter()
                .filter(|c| c.dirty.0 < c.dirty.1)
                .fold((usize::MAX, 0), |(lo, hi), c| {
                    (lo.min(c.dirty.0), hi.max(c.dirty.1))
                });
            let (lo, hi) = if lo < hi {
                (lo.min(gh.len()), hi.min(gh.len()))
            } else {
                (0, 0)
            };
            let (head, rest) = gh.split_at_mut(lo);
            let (body, tail) = rest.split_at_mut(hi - lo);
            head.fill(0.0);
            tail.fill(0.0);
            // ((c0 + c1) + c2) + c3, then the mean; slice-wise (vectorized).
            body.fill(0.0);
            for cb in mine {
                if let Some(src) = cb.grad.get(lo..hi) {
                    for (g, &x) in body.iter_mut().zip(src) {
                        *g += x;
                    }
                }
            }
            for g in body.iter_mut() {
                *g = (f64::from(*g) * inv_n) as f32;
            }
        });
    }
    out.distance_m = distance_m;
    Ok(out)
}

/// One chunk of one horizon: rays `lo .. lo + out.len()`. Returns (loss sum, rays used, stats).
#[allow(clippy::too_many_arguments)]
fn run_chunk(
    dims: &GridDims,
    densities: &[f32],
    rays: &[Rays],
    loss: DistanceLoss,
    h: usize,
    lo: usize,
    out: &mut [f32],
    buf: &mut ChunkBuf,
    want_grad: bool,
) -> (f64, usize, TraversalStats) {
    let cells = dims.cells();
    let width = dims.width.max(1);
    let mut st = TraversalStats::default();
    let ChunkBuf {
        grad,
        dirty,
        cells: cellbuf,
        e: ebuf,
    } = buf;
    if want_grad {
        // Clear what the previous call left.
        let (a, b) = (dirty.0.min(grad.len()), dirty.1.min(grad.len()));
        if let Some(g) = grad.get_mut(a..b) {
            g.fill(0.0);
        }
        *dirty = (0, 0);
    }
    let (mut row_lo, mut row_hi) = (usize::MAX, 0usize);
    let (Some(r), Some(s)) = (rays.get(h), densities.get(h * cells..(h + 1) * cells)) else {
        return (0.0, 0, st);
    };
    let cell_m = dims.cell_m;
    let mut loss_sum = 0.0;
    let mut used = 0usize;
    for (j, d_out) in out.iter_mut().enumerate() {
        let i = lo + j;
        st.rays += 1;
        let (Some(&ox), Some(&oy), Some(&ex), Some(&ey)) =
            (r.ox.get(i), r.oy.get(i), r.ex.get(i), r.ey.get(i))
        else {
            continue;
        };
        let Some(mut tr) = st.start(dims, ox, oy, ex, ey) else {
            continue;
        };
        let len_cells = tr.len_cells();
        let beyond = tr.endpoint_beyond_grid();
        let t_enter = tr.t_enter_cells();
        let first_index = tr.first_index();
        // 1. Walk: cells, crossing lengths and optical depths.
        // d_{-1} in fixed point (exact for an origin inside the grid).
        let mut prev_fixed = (t_enter * T_FIXED_ONE) as i64;
        let mut c = 0.0f64;
        let mut n = 0usize;
        let mut flushed = false;
        {
            let cellbuf = &mut cellbuf[..];
            st.cell_visits += tr.walk(|v| {
                let dl = (v.t_exit_fixed - prev_fixed).max(0) as f32 * INV_T_FIXED_ONE_F32;
                prev_fixed = v.t_exit_fixed;
                let sv = s.get(v.index).copied().unwrap_or(0.0);
                c += f64::from(sv * dl);
                // A walk visits at most W + L - 1 cells: the buffers always have room.
                if let Some(cell) = cellbuf.get_mut(n) {
                    *cell = Cell {
                        index: v.index as u32,
                        delta: dl,
                        depth: c as f32,
                    };
                    n += 1;
                }
                if c > FLUSH_DEPTH {
                    // E = 0 from here on: every later term is exactly 0.
                    flushed = true;
                    return ControlFlow::Break(());
                }
                ControlFlow::Continue(())
            });
        }
        let (Some(cl), Some(e)) = (cellbuf.get(..n), ebuf.get_mut(..n)) else {
            continue;
        };
        let (Some(last), Some(first)) = (cl.last().copied(), cl.first().copied()) else {
            continue;
        };
        let (last_index, delta0) = (last.index, first.delta);
        // 2. E_k = exp(-c_k) (a branch-free map the compiler vectorizes).
        for (x, cell) in e.iter_mut().zip(cl) {
            *x = exp_neg(cell.depth);
        }
        if flushed && let Some(x) = e.last_mut() {
            *x = 0.0;
        }
        // 3. g_{N-1} = d_end - d_{N-1} (cells), the tail.
        let tail = if beyond && !flushed {
            len_cells - prev_fixed as f64 * (1.0 / T_FIXED_ONE)
        } else {
            0.0
        };
        // 4. Suffix sums S_k = sum_{j>=k} E_j g_j (cells), g_j = delta_{j+1} for j < N-1,
        // from the last cell back; E_k is replaced by w_k = delta_k S_k (dD/ds_k is
        // -w_k, metres per cell density, times cell_m), and D = d_{-1} + delta_0 + S_0.
        let mut acc = 0.0f64;
        let mut g_next = 0.0f32;
        if let Some((wl, _)) = e.split_last_mut() {
            acc = f64::from(*wl) * tail;
            *wl = last.delta * acc as f32;
            g_next = last.delta;
        }
        if let Some((_, w_head)) = e.split_last_mut() {
            for (w, ck) in w_head.iter_mut().zip(cl).rev() {
                acc += f64::from(*w * g_next);
                g_next = ck.delta;
                *w = g_next * acc as f32;
            }
        }
        let dist = cell_m * (t_enter + f64::from(delta0) + acc);
        *d_out = dist as f32;
        let (l, dl) = loss.eval(dist, len_cells * cell_m);
        loss_sum += l;
        used += 1;
        if !want_grad || dl == 0.0 {
            continue;
        }
        let r0 = first_index / width;
        let r1 = last_index as usize / width;
        row_lo = row_lo.min(r0.min(r1));
        row_hi = row_hi.max(r0.max(r1) + 1);
        // 5. Scatter dLoss/ds_k (times the ray count) into the chunk's grid.
        let scale = (-dl * cell_m) as f32;
        for (ck, &w) in cl.iter().zip(e.iter()) {
            if let Some(gc) = grad.get_mut(ck.index as usize) {
                *gc += scale * w;
            }
        }
    }
    if want_grad && row_lo < row_hi {
        *dirty = (row_lo * width, row_hi * width);
    }
    (loss_sum, used, st)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Traversal;

    /// Independent f64 reference of D for one ray from the traversal and densities.
    fn reference_d(dims: &GridDims, s: &[f64], ox: f32, oy: f32, ex: f32, ey: f32) -> Option<f64> {
        let tr = Traversal::new(dims, ox, oy, ex, ey).ok()?;
        let (t0, beyond, len) = (
            tr.t_enter_cells(),
            tr.endpoint_beyond_grid(),
            tr.len_cells(),
        );
        let v: Vec<CellVisitLite> = tr
            .map(|v| CellVisitLite {
                index: v.index,
                t: v.t_exit_cells(),
            })
            .collect();
        let mut c = 0.0;
        let mut prev = t0;
        let mut p = Vec::new();
        let mut e_prev = 1.0;
        for x in &v {
            c += s[x.index] * (x.t - prev).max(0.0);
            prev = x.t;
            let e = (-c).exp();
            p.push(e_prev - e);
            e_prev = e;
        }
        let d_end = if beyond { len } else { v.last()?.t } * dims.cell_m;
        let sum_p: f64 = p.iter().sum();
        assert!((sum_p + e_prev - 1.0).abs() < 1e-12);
        Some(
            p.iter()
                .zip(&v)
                .map(|(p, x)| p * x.t * dims.cell_m)
                .sum::<f64>()
                + e_prev * d_end,
        )
    }

    struct CellVisitLite {
        index: usize,
        t: f64,
    }

    fn setup() -> (GridDims, Vec<f32>, Vec<Rays>) {
        let dims = GridDims::new(13, 11, 0.4).unwrap();
        let mut x = 12345u64;
        let mut rnd = move || {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            (x >> 40) as f32 / (1u64 << 24) as f32
        };
        let dens: Vec<f32> = (0..2 * dims.cells()).map(|_| rnd() * 0.6).collect();
        let rays = (0..2)
            .map(|h| {
                let mut r = Rays::new();
                for _ in 0..25 {
                    r.push(
                        (6.2 + h as f32, 5.3),
                        (rnd() * 19.0 - 3.0, rnd() * 17.0 - 3.0),
                        true,
                    );
                }
                r.push((-2.0, -1.0), (3.0, 2.5), true);
                r.push((-2.0, -1.0), (-3.0, 2.5), true); // misses
                r
            })
            .collect();
        (dims, dens, rays)
    }

    #[test]
    fn forward_matches_an_independent_reference() {
        let (dims, dens, rays) = setup();
        let mut ws = RenderWorkspace::new();
        let out = render_distance(&dims, &dens, &rays, DistanceLoss::L1, &mut ws, None).unwrap();
        let cells = dims.cells();
        let mut used = 0;
        for (h, r) in rays.iter().enumerate() {
            let s: Vec<f64> = dens[h * cells..(h + 1) * cells]
                .iter()
                .map(|&v| f64::from(v))
                .collect();
            for i in 0..r.len() {
                let want = reference_d(&dims, &s, r.ox[i], r.oy[i], r.ex[i], r.ey[i]);
                let got = out.distance_m[h][i];
                match want {
                    Some(w) => {
                        used += 1;
                        assert!((f64::from(got) - w).abs() < 1e-4, "{got} vs {w}");
                    }
                    None => assert!(got.is_nan()),
                }
            }
        }
        assert_eq!(out.rays_used, used);
        assert_eq!(out.stats.rays_missed, 2);
    }

    #[test]
    fn dense_first_cell_stops_at_its_exit_and_empty_grid_escapes() {
        let dims = GridDims::new(10, 1, 0.5).unwrap();
        let mut r = Rays::new();
        r.push((0.5, 0.5), (4.5, 0.5), true); // in the grid
        r.push((0.5, 0.5), (30.5, 0.5), true); // beyond the grid
        let mut ws = RenderWorkspace::new();
        let zero = vec![0.0f32; 10];
        let out = render_distance(
            &dims,
            &zero,
            std::slice::from_ref(&r),
            DistanceLoss::L2,
            &mut ws,
            None,
        )
        .unwrap();
        // Nothing stops the ray: it escapes at the grid exit (9.5 cells) or at the measurement (30 cells).
        assert!((out.distance_m[0][0] - 9.5 * 0.5).abs() < 1e-5);
        assert!((out.distance_m[0][1] - 30.0 * 0.5).abs() < 1e-5);
        let mut wall = zero.clone();
        wall[0] = 1e6;
        let out = render_distance(&dims, &wall, &[r], DistanceLoss::L2, &mut ws, None).unwrap();
        assert!((out.distance_m[0][0] - 0.5 * 0.5).abs() < 1e-5);
    }

    #[test]
    fn gradients_match_central_finite_differences() {
        let (dims, dens, rays) = setup();
        let cells = dims.cells();
        for loss in [DistanceLoss::L1, DistanceLoss::L2, DistanceLoss::AbsRel] {
            // f64 loss at arbitrary densities, via the independent reference.
            let loss_at = |s: &[f64]| {
                let mut sum = 0.0;
                let mut n = 0;
                for (h, r) in rays.iter().enumerate() {
                    for i in 0..r.len() {
                        if let Some(d) = reference_d(
                            &dims,
                            &s[h * cells..(h + 1) * cells],
                            r.ox[i],
                            r.oy[i],
                            r.ex[i],
                            r.ey[i],
                        ) {
                            let tr =
                                Traversal::new(&dims, r.ox[i], r.oy[i], r.ex[i], r.ey[i]).unwrap();
                            sum += loss.eval(d, tr.len_cells() * dims.cell_m).0;
                            n += 1;
                        }
                    }
                }
                sum / n as f64
            };
            let mut ws = RenderWorkspace::new();
            let mut grad = vec![0f32; dens.len()];
            let out = render_distance(&dims, &dens, &rays, loss, &mut ws, Some(&mut grad)).unwrap();
            let s0: Vec<f64> = dens.iter().map(|&v| f64::from(v)).collect();
            assert!((out.loss - loss_at(&s0)).abs() < 1e-5);
            let h = 1e-5;
            let mut checked = 0;
            for c in 0..dens.len() {
                let mut p = s0.clone();
                let mut m = s0.clone();
                p[c] += h;
                m[c] -= h;
                let fd = (loss_at(&p) - loss_at(&m)) / (2.0 * h);
                let g = f64::from(grad[c]);
                // L1 / abs-rel have kinks at D = d: skip where the FD straddles one.
                if (loss_at(&p) - 2.0 * loss_at(&s0) + loss_at(&m)).abs() > 1e-7
                    && loss != DistanceLoss::L2
                {
                    continue;
                }
                assert!(
                    (fd - g).abs() < 1e-5 + 1e-3 * g.abs(),
                    "{loss:?} cell {c}: fd {fd} vs grad {g}"
                );
                checked += 1;
            }
            assert!(checked > dens.len() / 2, "{loss:?}: {checked}");
            assert!(grad.iter().any(|&g| g != 0.0));
        }
    }

    #[test]
    fn results_are_bit_identical_for_one_and_two_threads() {
        let (dims, dens, rays) = setup();
        let run = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            pool.install(|| {
                let mut ws = RenderWorkspace::new();
                let mut grad = vec![0f32; dens.len()];
                let out = render_distance(
                    &dims,
                    &dens,
                    &rays,
                    DistanceLoss::AbsRel,
                    &mut ws,
                    Some(&mut grad),
                )
                .unwrap();
                let d: Vec<u32> = out
                    .distance_m
                    .iter()
                    .flatten()
                    .map(|x| x.to_bits())
                    .collect();
                (
                    d,
                    grad.iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
                    out.loss.to_bits(),
                )
            })
        };
        assert_eq!(run(1), run(2));
        assert_eq!(run(1), run(3));
    }

    #[test]
    fn shape_mismatches_are_errors() {
        let (dims, dens, rays) = setup();
        let mut ws = RenderWorkspace::new();
        assert!(
            render_distance(&dims, &dens[1..], &rays, DistanceLoss::L1, &mut ws, None).is_err()
        );
        let mut g = vec![0f32; 3];
        assert!(
            render_distance(&dims, &dens, &rays, DistanceLoss::L1, &mut ws, Some(&mut g)).is_err()
        );
    }

    #[test]
    fn fast_exp_is_accurate_to_a_few_ulp() {
        let mut worst = 0.0f64;
        for k in 0..=870_000 {
            let c = k as f32 * 1e-4;
            let want = (-f64::from(c)).exp();
            let got = f64::from(exp_neg(c));
            worst = worst.max((got - want).abs() / want);
        }
        assert!(worst < 4.0 * f64::from(f32::EPSILON), "{worst}");
        assert_eq!(exp_neg(0.0), 1.0);
    }

    /// Dense grids: most rays reach the flush depth (E = 0) and stop early.
    fn dense_setup() -> (GridDims, Vec<f32>, Vec<Rays>) {
        let (dims, dens, rays) = setup();
        let dens = dens.iter().map(|&x| x * 40.0).collect();
        (dims, dens, rays)
    }

    #[test]
    fn flushed_rays_match_the_reference_and_finite_differences() {
        let (dims, dens, rays) = dense_setup();
        let cells = dims.cells();
        let mut ws = RenderWorkspace::new();
        let mut grad = vec![0f32; dens.len()];
        let out = render_distance(
            &dims,
            &dens,
            &rays,
            DistanceLoss::L2,
            &mut ws,
            Some(&mut grad),
        )
        .unwrap();
        let s0: Vec<f64> = dens.iter().map(|&v| f64::from(v)).collect();
        let loss_at = |s: &[f64]| {
            let (mut sum, mut n) = (0.0, 0);
            for (h, r) in rays.iter().enumerate() {
                for i in 0..r.len() {
                    let sh = &s[h * cells..(h + 1) * cells];
                    if let Some(d) = reference_d(&dims, sh, r.ox[i], r.oy[i], r.ex[i], r.ey[i]) {
                        let tr = Traversal::new(&dims, r.ox[i], r.oy[i], r.ex[i], r.ey[i]).unwrap();
                        sum += DistanceLoss::L2.eval(d, tr.len_cells() * dims.cell_m).0;
                        n += 1;
                    }
                }
            }
            sum / n as f64
        };
        // The walk stopped early on dense rays: fewer visits than the full walks.
        let full: u64 = rays
            .iter()
            .flat_map(|r| (0..r.len()).map(move |i| (r, i)))
            .filter_map(|(r, i)| Traversal::new(&dims, r.ox[i], r.oy[i], r.ex[i], r.ey[i]).ok())
            .map(|t| t.count() as u64)
            .sum();
        assert!(
            out.stats.cell_visits < full,
            "{} vs {full}",
            out.stats.cell_visits
        );
        for (h, r) in rays.iter().enumerate() {
            for i in 0..r.len() {
                let sh = &s0[h * cells..(h + 1) * cells];
                let want = reference_d(&dims, sh, r.ox[i], r.oy[i], r.ex[i], r.ey[i]);
                let got = out.distance_m[h][i];
                match want {
                    Some(w) => assert!((f64::from(got) - w).abs() < 1e-4, "{got} vs {w}"),
                    None => assert!(got.is_nan()),
                }
            }
        }
        assert!((out.loss - loss_at(&s0)).abs() < 1e-5 * (1.0 + out.loss));
        let h = 1e-5;
        for c in 0..dens.len() {
            let mut p = s0.clone();
            let mut m = s0.clone();
            p[c] += h;
            m[c] -= h;
            let fd = (loss_at(&p) - loss_at(&m)) / (2.0 * h);
            let g = f64::from(grad[c]);
            assert!(
                (fd - g).abs() < 1e-5 + 1e-3 * g.abs(),
                "cell {c}: fd {fd} vs grad {g}"
            );
        }
    }

    #[test]
    fn a_reused_workspace_gives_the_results_of_a_fresh_one() {
        let (dims, dens, rays) = setup();
        let (_, dense, _) = dense_setup();
        let run = |ws: &mut RenderWorkspace, d: &[f32], r: &[Rays]| {
            let mut grad = vec![f32::NAN; d.len()];
            let out = render_distance(&dims, d, r, DistanceLoss::L1, ws, Some(&mut grad)).unwrap();
            let d: Vec<u32> = out
                .distance_m
                .iter()
                .flatten()
                .map(|x| x.to_bits())
                .collect();
            let g: Vec<u32> = grad.iter().map(|x| x.to_bits()).collect();
            (d, g, out.loss.to_bits(), out.stats)
        };
        let mut ws = RenderWorkspace::new();
        // Other rays (one horizon's rays in the other's place) and densities first.
        let swapped = vec![rays[1].clone(), rays[0].clone()];
        run(&mut ws, &dense, &swapped);
        render_distance(&dims, &dens, &rays, DistanceLoss::L1, &mut ws, None).unwrap();
        let again = run(&mut ws, &dens, &rays);
        let fresh = run(&mut RenderWorkspace::new(), &dens, &rays);
        assert_eq!(again, fresh);
    }
}
