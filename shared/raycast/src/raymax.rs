//! Emergent occupancy to freespace, "raymax" (ALGORITHMS.md §4.2), forward and backward.

use std::ops::ControlFlow;

use rayon::prelude::*;

use crate::traverse::PathRecord;
use crate::{FREE, GridDims, RaycastError, Rays, TraversalStats, check_rays, check_tensor};

/// [`Raymax::argmax`] of a cell that no ray traverses.
pub const NOT_TRAVERSED: u32 = u32::MAX;

/// Raymax forward results, and the buffers reused from call to call.
///
/// **Ray choice.** Several rays cross one cell; its freespace logit comes from **the
/// lowest-index ray of its horizon's [`Rays`] that traverses it** (walking from the
/// origin on to the grid edge): the running maximum of the occupancy logits along
/// that ray, from its first cell in the grid up to and including this cell. Ties in
/// the running maximum keep the earlier cell (strict `>`), so the argmax is the
/// first cell along the ray that attains the maximum. The choice depends on ray
/// order only, never on scheduling, so results are bit-identical for any thread
/// count: rays are split into chunks, each chunk records first claims in ray order
/// in its own buffer, and the chunks are merged in ray order.
///
/// **Shared prefixes.** Rays of one origin share the leading cells of their walks with
/// the rays walked before them in the same chunk (the traversal module's `PathRecord`
/// proves, per step decision, how far a ray follows the recorded path). A ray is
/// walked only from the first unproven decision on, resuming with the running maximum
/// recorded there, and not at all when it follows the whole record: every recorded
/// cell is already claimed by a lower ray, so this changes nothing. Set
/// `walk_every_ray` to walk every ray from its origin anyway.
///
/// Cells no ray traverses are masked out (`mask` false, logit 0, argmax
/// [`NOT_TRAVERSED`]) and take no part in the loss (the fix of §4.2).
#[derive(Debug, Default)]
pub struct Raymax {
    /// Walk every ray, without the shared-path shortcut (same results, slower).
    pub walk_every_ray: bool,
    /// Freespace logits `[T, L, W]`: the logit of P(not free); 0 where not traversed.
    pub freespace_logits: Vec<f32>,
    /// Per cell `[T, L, W]`, the index within its horizon's `[L, W]` slice of the cell
    /// whose occupancy logit gave the freespace logit; [`NOT_TRAVERSED`] where masked.
    pub argmax: Vec<u32>,
    /// `[T, L, W]`: whether some ray traverses the cell.
    pub mask: Vec<bool>,
    /// Traversed cells per horizon.
    pub traversed_per_horizon: Vec<usize>,
    dims: Option<GridDims>,
    claims: Vec<Vec<u32>>,
}

impl Raymax {
    /// Empty; buffers grow on first use.
    pub fn new() -> Raymax {
        Raymax::default()
    }

    /// Cells traversed, over all horizons.
    pub fn traversed(&self) -> usize {
        self.traversed_per_horizon.iter().sum()
    }

    /// Forward: freespace logits from occupancy logits `occ_logits [T, L, W]`, with
    /// `rays[t]` the ray set of horizon t. Fills the public fields.
    pub fn forward(
        &mut self,
        dims: &GridDims,
        occ_logits: &[f32],
        rays: &[Rays],
    ) -> Result<TraversalStats, RaycastError> {
        check_rays(rays)?;
        let horizons = rays.len();
        check_tensor("occupancy logits", occ_logits.len(), dims, horizons)?;
        let cells = dims.cells();
        // Chunks per horizon: enough tasks for the pool; the result does not depend on it.
        let threads = rayon::current_num_threads().max(1);
        let chunks = (4 * threads).div_ceil(horizons).clamp(1, 16);
        let tasks = horizons * chunks;
        if self.claims.len() != tasks || self.claims.first().is_some_and(|c| c.len() != cells) {
            self.claims = (0..tasks).map(|_| vec![NOT_TRAVERSED; cells]).collect();
        }
        let walk_every_ray = self.walk_every_ray;
        let stats = self
            .claims
            .par_iter_mut()
            .enumerate()
            .map(|(task, claim)| {
                let (h, k) = (task / chunks, task % chunks);
                claim.fill(NOT_TRAVERSED);
                match (rays.get(h), occ_logits.get(h * cells..(h + 1) * cells)) {
                    (Some(r), Some(o)) => {
                        let n = r.len();
                        forward_chunk(
                            dims,
                            r,
                            k * n / chunks,
                            (k + 1) * n / chunks,
                            o,
                            claim,
                            !walk_every_ray,
                        )
                    }
                    _ => TraversalStats::default(),
                }
            })
            .reduce(TraversalStats::default, TraversalStats::merged);
        // Merge: per cell, the first chunk (lowest ray indices) that claimed it.
        let total = horizons * cells;
        self.freespace_logits.resize(total, 0.0);
        self.argmax.resize(total, NOT_TRAVERSED);
        self.mask.resize(total, false);
        self.traversed_per_horizon.resize(horizons, 0);
        let claims = &self.claims;
        self.freespace_logits
            .par_chunks_mut(cells)
            .zip(self.argmax.par_chunks_mut(cells))
            .zip(self.mask.par_chunks_mut(cells))
            .zip(self.traversed_per_horizon.par_iter_mut())
            .enumerate()
            .for_each(|(h, (((logit, arg), mask), count))| {
                let o = occ_logits.get(h * cells..(h + 1) * cells).unwrap_or(&[]);
                let mine = claims.get(h * chunks..(h + 1) * chunks).unwrap_or(&[]);
                // Later chunks fill only what earlier ones left unclaimed.
                arg.fill(NOT_TRAVERSED);
                for cl in mine {
                    for (a, &c) in arg.iter_mut().zip(cl.iter()) {
                        if *a == NOT_TRAVERSED {
                            *a = c;
                        }
                    }
                }
                let mut n = 0usize;
                for ((lo, mo), &a) in logit.iter_mut().zip(mask.iter_mut()).zip(arg.iter()) {
                    match o.get(a as usize) {
                        Some(&x) => {
                            *lo = x;
                            *mo = true;
                            n += 1;
                        }
                        None => {
                            *lo = 0.0;
                            *mo = false;
                        }
                    }
                }
                *count = n;
            });
        self.dims = Some(*dims);
        Ok(stats)
    }

    /// Backward: the BCE-with-logits loss of the freespace logits against the target
    /// `1[cell is not free]` (from `gt_freespace [T, L, W]`, so occupied and unknown both
    /// count as 1), **mean over all traversed cells of all horizons**, and its gradient
    /// with respect to the occupancy logits, written to `grad_occ [T, L, W]`
    /// (overwritten). The gradient of a cell's term flows only to its argmax cell
    /// (the sub-gradient of max). Returns the loss (0 when nothing is traversed).
    /// Call after [`Raymax::forward`].
    pub fn backward(&self, gt_freespace: &[i8], grad_occ: &mut [f32]) -> Result<f64, RaycastError> {
        let horizons = self.traversed_per_horizon.len();
        let Some(dims) = self.dims.filter(|_| horizons > 0) else {
            return Err(RaycastError::NoHorizons);
        };
        check_tensor(
            "ground-truth freespace",
            gt_freespace.len(),
            &dims,
            horizons,
        )?;
        check_tensor("occupancy gradient", grad_occ.len(), &dims, horizons)?;
        let cells = dims.cells();
        let n = self.traversed();
        if n == 0 {
            grad_occ.fill(0.0);
            return Ok(0.0);
        }
        let inv_n = 1.0 / n as f64;
        let loss_sum: f64 = grad_occ
            .par_chunks_mut(cells)
            .enumerate()
            .map(|(h, g)| {
                g.fill(0.0);
                let range = h * cells..(h + 1) * cells;
                let (Some(x), Some(a), Some(y)) = (
                    self.freespace_logits.get(range.clone()),
                    self.argmax.get(range.clone()),
                    gt_freespace.get(range),
                ) else {
                    return 0.0;
                };
                let mut sum = 0.0f64;
                for ((&x, &a), &y) in x.iter().zip(a).zip(y) {
                    if a == NOT_TRAVERSED {
                        continue;
                    }
                    let y = if y == FREE { 0.0f32 } else { 1.0 };
                    // One exp in f32: e = exp(-|x|) gives both the loss and the sigmoid.
                    let e = (-x.abs()).exp();
                    let sig = if x >= 0.0 {
                        1.0 / (1.0 + e)
                    } else {
                        e / (1.0 + e)
                    };
                    sum += f64::from(x.max(0.0) - x * y + e.ln_1p());
                    if let Some(ga) = g.get_mut(a as usize) {
                        *ga += ((f64::from(sig - y)) * inv_n) as f32;
                    }
                }
                sum
            })
            .collect::<Vec<f64>>()
            .iter()
            .sum();
        Ok(loss_sum * inv_n)
    }
}

fn forward_chunk(
    dims: &GridDims,
    r: &Rays,
    lo: usize,
    hi: usize,
    o: &[f32],
    claim: &mut [u32],
    sharing: bool,
) -> TraversalStats {
    let mut st = TraversalStats::default();
    let (Some(ox), Some(oy), Some(ex), Some(ey)) = (
        r.ox.get(lo..hi),
        r.oy.get(lo..hi),
        r.ex.get(lo..hi),
        r.ey.get(lo..hi),
    ) else {
        return st;
    };
    let mut rec = PathRecord::new(dims);
    for (((&ox, &oy), &ex), &ey) in ox.iter().zip(oy).zip(ex).zip(ey) {
        st.rays += 1;
        if sharing && rec.covers_ray(ox, oy, ex, ey) {
            st.rays_shared += 1;
            continue;
        }
        let Some(mut tr) = st.start(dims, ox, oy, ex, ey) else {
            continue;
        };
        let d = if sharing {
            rec.shared_decisions(&tr, ox, oy)
        } else {
            0
        };
        // Every recorded cell is claimed already (by the recording ray or earlier).
        if d > 0 && d == rec.len() {
            st.rays_shared += 1;
            continue;
        }
        let (mut best, mut best_index) = (f32::NEG_INFINITY, tr.first_index() as u32);
        if d == 0 {
            rec.begin(&tr, ox, oy);
        } else {
            // Resume at recorded cell d with the running maximum after cell d - 1.
            if let (Some(&b), Some(&bi)) = (rec.best.get(d - 1), rec.best_idx.get(d - 1)) {
                best = b;
                best_index = bi;
            }
            rec.jump(&mut tr, d);
            rec.adopt(&tr, d);
            st.rays_shared_prefix += 1;
        }
        let mut w = rec.writer();
        let visits = tr.walk_gap(|v, gap| {
            let (Some(&x), Some(c)) = (o.get(v.index), claim.get_mut(v.index)) else {
                return ControlFlow::Break(());
            };
            if x > best {
                best = x;
                best_index = v.index as u32;
            }
            if *c == NOT_TRAVERSED {
                *c = best_index;
            }
            if sharing {
                w.push(v, gap, best, best_index);
            }
            ControlFlow::Continue(())
        });
        let (n, m) = (w.n, w.cur_min);
        rec.finish(n, m);
        rec.terminal = true;
        st.cell_visits += visits;
    }
    st
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gt_freespace;

    /// `max(x, 0) - x y + ln(1 + exp(-|x|))`, stable for any x.
    #[inline]
    fn bce_with_logits(x: f64, y: f64) -> f64 {
        x.max(0.0) - x * y + (-x.abs()).exp().ln_1p()
    }

    /// Brute force: walk every ray in index order, first claim wins, f64 loss.
    fn brute(dims: &GridDims, o: &[f32], rays: &[Rays], gt: &[i8]) -> (Vec<Option<usize>>, f64) {
        let cells = dims.cells();
        let mut arg = vec![None; o.len()];
        for (h, r) in rays.iter().enumerate() {
            for i in 0..r.len() {
                let Ok(tr) = crate::Traversal::new(dims, r.ox[i], r.oy[i], r.ex[i], r.ey[i]) else {
                    continue;
                };
                let mut best: Option<usize> = None;
                for v in tr {
                    let g = h * cells + v.index;
                    if best.is_none_or(|b| o[g] > o[b]) {
                        best = Some(g);
                    }
                    if arg[g].is_none() {
                        arg[g] = best;
                    }
                }
            }
        }
        let n = arg.iter().flatten().count();
        let loss = arg
            .iter()
            .enumerate()
            .filter_map(|(c, a)| {
                a.map(|a| bce_with_logits(f64::from(o[a]), if gt[c] == FREE { 0.0 } else { 1.0 }))
            })
            .sum::<f64>()
            / n as f64;
        (arg, loss)
    }

    struct Rng(u64);
    impl Rng {
        fn f(&mut self) -> f32 {
            self.0 ^= self.0 << 13;
            self.0 ^= self.0 >> 7;
            self.0 ^= self.0 << 17;
            (self.0 >> 40) as f32 / (1u64 << 24) as f32
        }
    }

    fn setup(seed: u64, rays_per_h: usize) -> (GridDims, Vec<f32>, Vec<Rays>, Vec<i8>) {
        let dims = GridDims::new(23, 17, 0.5).unwrap();
        let mut rng = Rng(seed | 1);
        let horizons = 3;
        let o: Vec<f32> = (0..horizons * dims.cells())
            .map(|_| rng.f() * 8.0 - 4.0)
            .collect();
        let rays: Vec<Rays> = (0..horizons)
            .map(|h| {
                let mut r = Rays::new();
                let (ox, oy) = (11.3 + h as f32 * 0.7, 8.1 - h as f32 * 0.4);
                for _ in 0..rays_per_h {
                    let (ex, ey) = (rng.f() * 30.0 - 4.0, rng.f() * 24.0 - 4.0);
                    r.push((ox, oy), (ex, ey), rng.f() < 0.5);
                }
                // One ray from outside the grid.
                r.push((-3.0, -2.0), (5.0, 4.0), true);
                r
            })
            .collect();
        let mut gt = vec![0i8; o.len()];
        gt_freespace(&dims, &rays, &mut gt).unwrap();
        (dims, o, rays, gt)
    }

    #[test]
    fn forward_and_loss_match_brute_force() {
        let (dims, o, rays, gt) = setup(7, 60);
        let mut rm = Raymax::new();
        rm.forward(&dims, &o, &rays).unwrap();
        let (arg, loss) = brute(&dims, &o, &rays, &gt);
        let cells = dims.cells();
        for (g, a) in arg.iter().enumerate() {
            match a {
                Some(a) => {
                    assert!(rm.mask[g]);
                    assert_eq!(rm.argmax[g] as usize, a % cells);
                    assert_eq!(rm.freespace_logits[g], o[*a]);
                }
                None => {
                    assert!(!rm.mask[g]);
                    assert_eq!(rm.argmax[g], NOT_TRAVERSED);
                }
            }
        }
        let mut grad = vec![0f32; o.len()];
        let l = rm.backward(&gt, &mut grad).unwrap();
        // f32 transcendentals in the kernel, f64 in the reference.
        assert!((l - loss).abs() < 1e-6 * loss.abs(), "{l} vs {loss}");
        // Some cells are left untraversed in this setting, and some are traversed.
        assert!(rm.traversed() > 0 && rm.traversed() < o.len());
    }

    #[test]
    fn gradient_matches_central_finite_differences() {
        let (dims, o, rays, gt) = setup(11, 40);
        let mut rm = Raymax::new();
        rm.forward(&dims, &o, &rays).unwrap();
        let mut grad = vec![0f32; o.len()];
        rm.backward(&gt, &mut grad).unwrap();
        let loss_at = |o: &[f32]| brute(&dims, o, &rays, &gt).1;
        let h = 1e-3f32;
        let mut checked = 0;
        for c in (0..o.len()).step_by(7) {
            let mut p = o.clone();
            let mut m = o.clone();
            p[c] += h;
            m[c] -= h;
            // Away from ties: the argmax structure must not change under the perturbation.
            let (ap, _) = brute(&dims, &p, &rays, &gt);
            let (am, _) = brute(&dims, &m, &rays, &gt);
            let (a0, _) = brute(&dims, &o, &rays, &gt);
            if ap != a0 || am != a0 {
                continue;
            }
            let fd = (loss_at(&p) - loss_at(&m)) / (f64::from(p[c]) - f64::from(m[c]));
            let g = f64::from(grad[c]);
            assert!(
                (fd - g).abs() < 1e-6 + 1e-3 * g.abs(),
                "cell {c}: fd {fd} vs grad {g}"
            );
            checked += 1;
        }
        assert!(checked > 50, "only {checked} cells checked");
        assert!(grad.iter().any(|&g| g != 0.0));
    }

    #[test]
    fn results_are_bit_identical_for_one_and_two_threads() {
        let (dims, o, rays, gt) = setup(3, 300);
        let run = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            pool.install(|| {
                let mut rm = Raymax::new();
                let st = rm.forward(&dims, &o, &rays).unwrap();
                let mut grad = vec![0f32; o.len()];
                let loss = rm.backward(&gt, &mut grad).unwrap();
                (
                    rm.freespace_logits,
                    rm.argmax,
                    rm.mask,
                    grad,
                    loss.to_bits(),
                    st,
                )
            })
        };
        let a = run(1);
        let b = run(2);
        let c = run(5);
        assert_eq!(
            a.0.iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
            b.0.iter().map(|x| x.to_bits()).collect::<Vec<_>>()
        );
        assert_eq!(a.1, b.1);
        assert_eq!(a.2, b.2);
        assert_eq!(
            a.3.iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
            b.3.iter().map(|x| x.to_bits()).collect::<Vec<_>>()
        );
        assert_eq!(a.4, b.4);
        assert_eq!(a.5, b.5);
        assert_eq!(a.1, c.1);
        assert_eq!(
            a.3.iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
            c.3.iter().map(|x| x.to_bits()).collect::<Vec<_>>()
        );
    }

    #[test]
    fn path_sharing_changes_nothing() {
        let g = occ_geom::Grid::profile(occ_geom::Profile::Cpu);
        let d = GridDims::of(&g).unwrap();
        let rays = crate::bench::synthetic_rays(&g, 20_000, 3, 4).unwrap();
        let o = crate::bench::synthetic_logits(&d, 3, 5);
        let mut gt = vec![0i8; o.len()];
        gt_freespace(&d, &rays, &mut gt).unwrap();
        let run = |every: bool| {
            let mut rm = Raymax::new();
            rm.walk_every_ray = every;
            let st = rm.forward(&d, &o, &rays).unwrap();
            let mut grad = vec![0f32; o.len()];
            let loss = rm.backward(&gt, &mut grad).unwrap();
            (
                rm.argmax,
                rm.mask,
                grad.iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
                loss.to_bits(),
                st,
            )
        };
        let a = run(true);
        let b = run(false);
        assert_eq!((&a.0, &a.1, &a.2, a.3), (&b.0, &b.1, &b.2, b.3));
        assert_eq!(a.4.rays_shared, 0);
        assert!(b.4.rays_shared > 10_000, "{:?}", b.4);
        assert!(b.4.cell_visits * 4 < a.4.cell_visits);
    }

    #[test]
    fn shape_mismatches_are_errors() {
        let (dims, o, rays, gt) = setup(5, 5);
        let mut rm = Raymax::new();
        assert!(matches!(
            rm.forward(&dims, &o[1..], &rays),
            Err(RaycastError::TensorShape { .. })
        ));
        let mut grad = vec![0f32; o.len()];
        assert!(matches!(
            rm.backward(&gt, &mut grad),
            Err(RaycastError::NoHorizons)
        ));
        rm.forward(&dims, &o, &rays).unwrap();
        assert!(matches!(
            rm.backward(&gt[1..], &mut grad),
            Err(RaycastError::TensorShape { .. })
        ));
        assert!(matches!(
            rm.backward(&gt, &mut grad[1..]),
            Err(RaycastError::TensorShape { .. })
        ));
    }
}
