//! Ground-truth visible freespace (ALGORITHMS.md §4.1).

use std::ops::ControlFlow;
use std::sync::atomic::{AtomicU8, Ordering};

use rayon::prelude::*;

use crate::traverse::PathRecord;
use crate::{GridDims, RaycastError, Rays, TraversalStats, check_rays, check_tensor};

/// A cell some ray crossed without meeting an obstacle.
pub const FREE: i8 = -1;
/// A stopper cell (it holds a non-ground point) that a ray reached.
pub const OCCUPIED: i8 = 1;
/// A cell no ray reached.
pub const UNKNOWN: i8 = 0;

const STOPPER: u8 = 1;
const REACHED: u8 = 2;
/// Rays per parallel task. The result does not depend on it (see [`gt_freespace`]).
const CHUNK_RAYS: usize = 4096;

/// Reusable buffers of [`gt_freespace_with`].
#[derive(Debug, Default)]
pub struct FreespaceWorkspace {
    /// Walk every ray, without the shared-path shortcut (same results, slower).
    pub walk_every_ray: bool,
    flags: Vec<AtomicU8>,
}

impl FreespaceWorkspace {
    /// Empty; grows on first use.
    pub fn new() -> FreespaceWorkspace {
        FreespaceWorkspace::default()
    }
}

/// Ground-truth freespace `[T, L, W]` into `out`: [`FREE`], [`OCCUPIED`] or [`UNKNOWN`].
/// `rays[t]` is the ray set of the sweep at horizon `t`.
///
/// Rules (§4.1): the *stoppers* of horizon t are the cells holding the endpoint of an
/// obstacle ray of `rays[t]`. Each ray is walked from its origin on to the grid edge;
/// a stopper cell it reaches becomes occupied and ends the ray, every other cell it
/// crosses becomes free. Ground rays therefore extend freespace beyond their endpoint
/// up to an obstacle or the edge; an obstacle ray whose endpoint lies beyond the grid
/// frees its whole path in the grid. If rounding lets an obstacle ray pass its
/// endpoint without meeting the endpoint's stopper cell (possible only when the
/// endpoint lies on a cell boundary), it ends there all the same.
///
/// Rays of one origin share the leading cells of their walks with the rays walked
/// before them in the same chunk: a ray proven to follow recorded cells (all of them
/// reached already) is walked only from the first unproven step decision on (with its
/// own endpoint rule applied from there), and not at all when it follows the whole
/// record up to where it ended at a stopper or the grid edge, or ends within the
/// recorded cells (see `FreespaceWorkspace::walk_every_ray`).
///
/// Occupied wins over free (the fix of the reference's write race) by construction:
/// a stopper cell ends every ray that reaches it, so no ray ever marks it free. The
/// marks are idempotent, so the result is independent of ray order and thread count.
pub fn gt_freespace(
    dims: &GridDims,
    rays: &[Rays],
    out: &mut [i8],
) -> Result<TraversalStats, RaycastError> {
    gt_freespace_with(dims, rays, &mut FreespaceWorkspace::new(), out)
}

/// [`gt_freespace`] with reusable buffers.
pub fn gt_freespace_with(
    dims: &GridDims,
    rays: &[Rays],
    ws: &mut FreespaceWorkspace,
    out: &mut [i8],
) -> Result<TraversalStats, RaycastError> {
    check_rays(rays)?;
    check_tensor("ground-truth freespace", out.len(), dims, rays.len())?;
    let cells = dims.cells();
    let total = cells * rays.len();
    if ws.flags.len() != total {
        ws.flags = (0..total).map(|_| AtomicU8::new(0)).collect();
    }
    let flags = &ws.flags[..];
    let sharing = !ws.walk_every_ray;
    // Phase 1: clear and mark stoppers, per horizon.
    flags
        .par_chunks(cells)
        .zip(rays.par_iter())
        .for_each(|(f, r)| {
            f.iter().for_each(|x| x.store(0, Ordering::Relaxed));
            for ((&ex, &ey), &obstacle) in r.ex.iter().zip(&r.ey).zip(&r.obstacle) {
                if !obstacle {
                    continue;
                }
                let (cx, cy) = (f64::from(ex).floor(), f64::from(ey).floor());
                let inside =
                    cx >= 0.0 && cx < dims.width as f64 && cy >= 0.0 && cy < dims.length as f64;
                if let Some(x) = f
                    .get(cy as usize * dims.width + cx as usize)
                    .filter(|_| inside)
                {
                    x.store(STOPPER, Ordering::Relaxed);
                }
            }
        });
    // Phase 2: walk the rays, in chunks over all horizons.
    let tasks: Vec<(usize, usize, usize)> = rays
        .iter()
        .enumerate()
        .flat_map(|(h, r)| {
            (0..r.len().div_ceil(CHUNK_RAYS))
                .map(move |k| (h, k * CHUNK_RAYS, ((k + 1) * CHUNK_RAYS).min(r.len())))
        })
        .collect();
    let stats = tasks
        .par_iter()
        .map(
            |&(h, lo, hi)| match (rays.get(h), flags.get(h * cells..(h + 1) * cells)) {
                (Some(r), Some(f)) => walk_chunk(dims, r, lo, hi, f, sharing),
                _ => TraversalStats::default(),
            },
        )
        .reduce(TraversalStats::default, TraversalStats::merged);
    // Phase 3: flags to labels.
    out.par_chunks_mut(cells.max(1))
        .zip(flags.par_chunks(cells.max(1)))
        .for_each(|(o, f)| {
            for (o, f) in o.iter_mut().zip(f) {
                let x = f.load(Ordering::Relaxed);
                *o = if x & REACHED == 0 {
                    UNKNOWN
                } else if x & STOPPER != 0 {
                    OCCUPIED
                } else {
                    FREE
                };
            }
        });
    Ok(stats)
}

fn walk_chunk(
    dims: &GridDims,
    r: &Rays,
    lo: usize,
    hi: usize,
    flags: &[AtomicU8],
    sharing: bool,
) -> TraversalStats {
    let mut st = TraversalStats::default();
    let (Some(ox), Some(oy), Some(ex), Some(ey), Some(obs)) = (
        r.ox.get(lo..hi),
        r.oy.get(lo..hi),
        r.ex.get(lo..hi),
        r.ey.get(lo..hi),
        r.obstacle.get(lo..hi),
    ) else {
        return st;
    };
    let mut rec = PathRecord::new(dims);
    for ((((&ox, &oy), &ex), &ey), &obstacle) in ox.iter().zip(oy).zip(ex).zip(ey).zip(obs) {
        st.rays += 1;
        if sharing && rec.covers_ray(ox, oy, ex, ey) {
            st.rays_shared += 1;
            continue;
        }
        let Some(mut tr) = st.start(dims, ox, oy, ex, ey) else {
            continue;
        };
        // Obstacle rays end once a cell starts beyond their endpoint.
        let len = if obstacle { tr.len_fixed() } else { i64::MAX };
        let d = if sharing {
            rec.shared_decisions(&tr, ox, oy)
        } else {
            0
        };
        let n = rec.len();
        // Every recorded cell is reached already, and the record ends where a ray
        // sharing all of it ends too (grid exit or stopper) when it is terminal.
        if d > 0 && d == n && rec.terminal {
            st.rays_shared += 1;
            continue;
        }
        let mut prev_exit = i64::MIN;
        if d == 0 {
            rec.begin(&tr, ox, oy);
        } else {
            // Resume at recorded cell k (the last one when all decisions are shared).
            let k = d.min(n - 1);
            prev_exit = rec.jump(&mut tr, k);
            if prev_exit > len {
                // It ends within the recorded cells: nothing new to mark.
                st.rays_shared += 1;
                continue;
            }
            rec.adopt(&tr, k);
            st.rays_shared_prefix += 1;
        }
        let mut terminal = true;
        let mut w = rec.writer();
        let visits = tr.walk_gap(|v, gap| {
            if prev_exit > len {
                terminal = false;
                return ControlFlow::Break(());
            }
            prev_exit = v.t_exit_fixed;
            let Some(f) = flags.get(v.index) else {
                return ControlFlow::Break(());
            };
            let x = f.load(Ordering::Relaxed);
            if x & REACHED == 0 {
                f.store(x | REACHED, Ordering::Relaxed);
            }
            if sharing {
                w.push(v, gap, 0.0, 0);
            }
            if x & STOPPER != 0 {
                ControlFlow::Break(())
            } else {
                ControlFlow::Continue(())
            }
        });
        let (n, m) = (w.n, w.cur_min);
        rec.finish(n, m);
        rec.terminal = terminal;
        st.cell_visits += visits;
    }
    st
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dims(w: usize, l: usize) -> GridDims {
        GridDims::new(w, l, 1.0).unwrap()
    }

    #[test]
    fn an_obstacle_stops_rays_and_ground_returns_extend_freespace() {
        let d = dims(10, 3);
        let mut r = Rays::new();
        // Obstacle at column 6 of row 1; ground return at column 3 of row 0.
        r.push((0.5, 1.5), (6.5, 1.5), true);
        r.push((0.5, 0.5), (3.5, 0.5), false);
        let mut out = vec![7i8; 30];
        let st = gt_freespace(&d, &[r], &mut out).unwrap();
        assert_eq!(st.rays, 2);
        let row1: Vec<i8> = out[10..20].to_vec();
        assert_eq!(row1, vec![-1, -1, -1, -1, -1, -1, 1, 0, 0, 0]);
        // The ground ray runs on to the edge.
        assert_eq!(&out[0..10], &[-1; 10]);
        assert_eq!(&out[20..30], &[0; 10]);
    }

    #[test]
    fn occupied_wins_over_free_whatever_the_order() {
        let d = dims(10, 1);
        // A ground ray that would cross column 4, and an obstacle point in column 4.
        for order in [false, true] {
            let mut r = Rays::new();
            let ground = ((0.5, 0.5), (8.5, 0.5), false);
            let obst = ((0.5, 0.5), (4.5, 0.5), true);
            for (o, e, b) in if order {
                [ground, obst]
            } else {
                [obst, ground]
            } {
                r.push(o, e, b);
            }
            let mut out = vec![0i8; 10];
            gt_freespace(&d, &[r], &mut out).unwrap();
            assert_eq!(out, vec![-1, -1, -1, -1, 1, 0, 0, 0, 0, 0]);
        }
    }

    #[test]
    fn an_obstacle_beyond_the_grid_frees_the_path_and_outside_origins_enter() {
        let d = dims(5, 1);
        let mut r = Rays::new();
        r.push((-3.0, 0.5), (20.0, 0.5), true);
        let mut out = vec![0i8; 5];
        let st = gt_freespace(&d, &[r], &mut out).unwrap();
        assert_eq!(out, vec![-1; 5]);
        assert_eq!(st.cell_visits, 5);
    }

    #[test]
    fn path_sharing_changes_nothing_and_thread_count_neither() {
        let g = occ_geom::Grid::profile(occ_geom::Profile::Cpu);
        let d = GridDims::of(&g).unwrap();
        let rays = crate::bench::synthetic_rays(&g, 20_000, 3, 9).unwrap();
        let run = |every: bool, threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            pool.install(|| {
                let mut ws = FreespaceWorkspace::new();
                ws.walk_every_ray = every;
                let mut out = vec![0i8; 3 * d.cells()];
                let st = gt_freespace_with(&d, &rays, &mut ws, &mut out).unwrap();
                (out, st)
            })
        };
        let (a, sa) = run(true, 1);
        let (b, sb) = run(false, 2);
        let (c, _) = run(false, 1);
        assert_eq!(a, b);
        assert_eq!(a, c);
        assert_eq!(sa.rays_shared, 0);
        assert!(sb.rays_shared > 10_000, "{sb:?}");
        assert!(a.contains(&FREE) && a.contains(&OCCUPIED) && a.contains(&UNKNOWN));
    }

    #[test]
    fn bad_rays_are_counted_and_shapes_checked() {
        let d = dims(4, 4);
        let mut r = Rays::new();
        r.push((1.0, 1.0), (1.0, 1.0), true);
        r.push((f32::NAN, 1.0), (2.0, 1.0), false);
        r.push((-1.0, 1.0), (-2.0, 1.0), false);
        let mut out = vec![0i8; 16];
        let st = gt_freespace(&d, std::slice::from_ref(&r), &mut out).unwrap();
        assert_eq!(
            (st.rays, st.rays_invalid, st.rays_missed, st.cell_visits),
            (3, 2, 1, 0)
        );
        let mut short = vec![0i8; 15];
        assert!(matches!(
            gt_freespace(&d, &[r.clone()], &mut short),
            Err(RaycastError::TensorShape {
                expected: 16,
                got: 15,
                ..
            })
        ));
        assert!(matches!(
            gt_freespace(&d, &[], &mut out),
            Err(RaycastError::NoHorizons)
        ));
        let mut bad = r;
        bad.obstacle.pop();
        assert!(matches!(
            gt_freespace(&d, &[bad], &mut out),
            Err(RaycastError::RayArrays { .. })
        ));
    }
}
