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

use std::ops::ControlFlow;

use rayon::prelude::*;

use crate::{GridDims, RaycastError, Rays, Traversal, TraversalStats, check_rays, check_tensor};

/// Fixed number of ray chunks per horizon. Gradients are summed per chunk in ray order
/// and the chunks in chunk order, so this constant, not the thread count, fixes the
/// floating-point summation order.
const CHUNKS_PER_HORIZON: usize = 4;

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

/// Reusable buffers of [`render_distance`].
#[derive(Debug, Default)]
pub struct RenderWorkspace {
    chunk_grads: Vec<Vec<f32>>,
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

/// One crossed cell in the per-ray scratch.
#[derive(Debug, Clone, Copy)]
struct Seg {
    index: u32,
    delta_cells: f64,
    d_m: f64,
    e: f64,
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
    if want_grad
        && (ws.chunk_grads.len() != tasks
            || ws.chunk_grads.first().is_some_and(|g| g.len() != cells))
    {
        ws.chunk_grads = (0..tasks).map(|_| vec![0.0; cells]).collect();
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
    let mut empty: Vec<Vec<f32>> = Vec::new();
    let grads: &mut Vec<Vec<f32>> = if want_grad {
        &mut ws.chunk_grads
    } else {
        &mut empty
    };
    let results: Vec<(f64, usize, TraversalStats)> = if want_grad {
        jobs.into_par_iter()
            .zip(grads.par_iter_mut())
            .map(|((h, lo, out), g)| {
                g.fill(0.0);
                run_chunk(dims, densities, rays, loss, h, lo, out, Some(g))
            })
            .collect()
    } else {
        jobs.into_par_iter()
            .map(|(h, lo, out)| run_chunk(dims, densities, rays, loss, h, lo, out, None))
            .collect()
    };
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
        let grads = &ws.chunk_grads;
        gd.par_chunks_mut(cells).enumerate().for_each(|(h, gh)| {
            let mine = grads
                .get(h * CHUNKS_PER_HORIZON..(h + 1) * CHUNKS_PER_HORIZON)
                .unwrap_or(&[]);
            for (c, g) in gh.iter_mut().enumerate() {
                let mut s = 0.0f32;
                for cg in mine {
                    s += cg.get(c).copied().unwrap_or(0.0);
                }
                *g = (f64::from(s) * inv_n) as f32;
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
    mut grad: Option<&mut Vec<f32>>,
) -> (f64, usize, TraversalStats) {
    let cells = dims.cells();
    let mut st = TraversalStats::default();
    let (Some(r), Some(s)) = (rays.get(h), densities.get(h * cells..(h + 1) * cells)) else {
        return (0.0, 0, st);
    };
    let cell_m = dims.cell_m;
    let mut scratch: Vec<Seg> = Vec::with_capacity(dims.width + dims.length + 2);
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
        let mut tr = match Traversal::new(dims, ox, oy, ex, ey) {
            Ok(t) => t,
            Err(crate::NoTraversal::Invalid) => {
                st.rays_invalid += 1;
                continue;
            }
            Err(crate::NoTraversal::Missed) => {
                st.rays_missed += 1;
                continue;
            }
        };
        let measured_m = tr.len_cells() * cell_m;
        let beyond = tr.endpoint_beyond_grid();
        scratch.clear();
        let mut t_prev = tr.t_enter_cells();
        let mut depth = 0.0f64;
        let mut e_prev = 1.0f64;
        let mut dist = 0.0f64;
        st.cell_visits += tr.walk(|v| {
            let t = v.t_exit_cells();
            let delta = (t - t_prev).max(0.0);
            t_prev = t;
            let sv = s.get(v.index).copied().map_or(0.0, f64::from);
            depth += sv * delta;
            let e = (-depth).exp();
            let d_m = t * cell_m;
            dist += (e_prev - e) * d_m;
            e_prev = e;
            scratch.push(Seg {
                index: v.index as u32,
                delta_cells: delta,
                d_m,
                e,
            });
            ControlFlow::Continue(())
        });
        let Some(last) = scratch.last().copied() else {
            continue;
        };
        let d_end = if beyond { measured_m } else { last.d_m };
        dist += last.e * d_end;
        *d_out = dist as f32;
        let (l, dl) = loss.eval(dist, measured_m);
        loss_sum += l;
        used += 1;
        if let Some(g) = grad.as_deref_mut() {
            if dl == 0.0 {
                continue;
            }
            // Suffix sum S_k = sum_{j>=k} E_j g_j, from the last cell back.
            let mut suffix = 0.0f64;
            let mut d_next = d_end;
            for seg in scratch.iter().rev() {
                suffix += seg.e * (d_next - seg.d_m);
                d_next = seg.d_m;
                if let Some(gc) = g.get_mut(seg.index as usize) {
                    *gc += (-dl * seg.delta_cells * suffix) as f32;
                }
            }
        }
    }
    (loss_sum, used, st)
}

#[cfg(test)]
mod tests {
    use super::*;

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
}
