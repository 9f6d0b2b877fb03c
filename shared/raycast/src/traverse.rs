//! 2D Amanatides & Woo (1987) traversal in cell units.
//!
//! Coordinates are continuous grid coordinates: `x` in columns, `y` in rows, cell
//! `(col, row)` covers `[col, col + 1) x [row, row + 1)`; the grid covers
//! `[0, W) x [0, L)`. A ray starts at its origin `o` and runs along `u = (e - o) / |e - o|`
//! through the endpoint `e` **on to the grid edge**. `t` is the Euclidean distance
//! from the origin along the ray, in cells.
//!
//! Implementation: the set-up (clipping the ray against the grid, first cell, first
//! boundary crossings) is done in f64; the stepping is integer: crossing distances are
//! kept in 32.32 fixed point ([`T_FIXED_ONE`] = one cell), so a step is an integer
//! compare, add and select, with no rounding drift along long rays (the error is
//! below 2^-32 cell per step).
//!
//! **Ties.** When the next column and row crossings are at the same distance (the ray
//! passes exactly through a cell corner) the traversal steps in **y (row) first**, then
//! in x: it visits the cell `(col, row + step_row)`, which the ray only touches at the
//! corner, before the diagonal cell. Likewise, an origin (or a grid entry point) that
//! lies exactly on a cell boundary while the ray moves towards decreasing coordinates
//! first visits the cell `floor(o)` with zero length. Such zero-length visits are
//! measure-zero touches; every cell the ray crosses with positive length is visited
//! exactly once, in order of increasing `t`. A ray running exactly along a boundary
//! line `x = k` (or `y = k`) walks the cells of column k (row k), the half-open
//! convention points follow.

use std::ops::ControlFlow;

use occ_geom::Grid;

use crate::RaycastError;

/// One cell in fixed-point distance units (32.32): `t_fixed = t_cells * T_FIXED_ONE`.
pub const T_FIXED_ONE: f64 = 4_294_967_296.0;
const INV_T_FIXED_ONE: f64 = 1.0 / T_FIXED_ONE;
/// Rays whose grid exit lies further than this from their origin are refused as misses,
/// so fixed-point distances stay below 2^60.
const MAX_T_CELLS: f64 = 268_435_456.0; // 2^28
/// Cap for fixed-point crossing distances and increments (2^62): sums of two stay < 2^63.
const T_FIXED_CAP: f64 = 4_611_686_018_427_387_904.0;

/// Grid dimensions the kernels index: `width` columns (x), `length` rows (y), cell size.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GridDims {
    /// Columns (W, along x).
    pub width: usize,
    /// Rows (L, along y).
    pub length: usize,
    /// Cell edge, metres (the renderer reports distances in metres).
    pub cell_m: f64,
}

impl GridDims {
    /// Validated dimensions: both >= 1, `width * length < 2^31`, cell finite and > 0.
    pub fn new(width: usize, length: usize, cell_m: f64) -> Result<GridDims, RaycastError> {
        let ok = width >= 1
            && length >= 1
            && width.checked_mul(length).is_some_and(|c| c < (1 << 31))
            && cell_m.is_finite()
            && cell_m > 0.0;
        if ok {
            Ok(GridDims {
                width,
                length,
                cell_m,
            })
        } else {
            Err(RaycastError::BadGrid {
                width,
                length,
                cell_m,
            })
        }
    }

    /// The dimensions of a validated grid (its 2D part).
    pub fn of(grid: &Grid) -> Result<GridDims, RaycastError> {
        GridDims::new(grid.width, grid.length, grid.config().cell_m)
    }

    /// Cells per horizon, `L * W`.
    #[inline]
    pub fn cells(&self) -> usize {
        self.width * self.length
    }
}

/// One cell visited by a [`Traversal`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CellVisit {
    /// Column (x).
    pub col: u32,
    /// Row (y).
    pub row: u32,
    /// Flat index `row * W + col` into one horizon's `[L, W]` slice.
    pub index: usize,
    /// Distance from the origin at which the ray leaves this cell, fixed point
    /// ([`T_FIXED_ONE`] per cell). For the last cell it is the grid exit.
    pub t_exit_fixed: i64,
    /// Whether the endpoint has been reached: `t_exit >= |e - o|`. The first visit
    /// with this flag holds the endpoint (when the endpoint is in the grid).
    pub past_endpoint: bool,
}

impl CellVisit {
    /// Exit distance in cells.
    #[inline]
    pub fn t_exit_cells(&self) -> f64 {
        self.t_exit_fixed as f64 * INV_T_FIXED_ONE
    }
}

/// The state of one ray's walk; no allocation. Build with [`Traversal::new`], then
/// iterate (it is an [`Iterator`] of [`CellVisit`]) or call [`Traversal::walk`], the
/// form the kernels use.
#[derive(Debug, Clone)]
pub struct Traversal {
    col: i64,
    row: i64,
    index: i64,
    step_col: i64,
    step_row: i64,
    step_index_row: i64,
    t_next_col: i64,
    t_next_row: i64,
    t_delta_col: i64,
    t_delta_row: i64,
    width: u64,
    length: u64,
    len_fixed: i64,
    ux: f64,
    uy: f64,
    t_enter_cells: f64,
    t_exit_cells: f64,
    len_cells: f64,
    done: bool,
}

/// Why [`Traversal::new`] gave no traversal.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NoTraversal {
    /// A coordinate is NaN or infinite, or origin and endpoint coincide.
    Invalid,
    /// The ray (from the origin on, beyond the endpoint) does not enter the grid, or
    /// only touches its boundary.
    Missed,
}

#[inline]
fn to_fixed(t_cells: f64) -> i64 {
    // `as` saturates; the cap keeps sums of two values below i64::MAX.
    (t_cells * T_FIXED_ONE).min(T_FIXED_CAP) as i64
}

impl Traversal {
    /// Sets up the walk of the ray from `(ox, oy)` through `(ex, ey)` (grid
    /// coordinates, cells) over a grid of `dims`.
    #[inline]
    pub fn new(
        dims: &GridDims,
        ox: f32,
        oy: f32,
        ex: f32,
        ey: f32,
    ) -> Result<Traversal, NoTraversal> {
        let (ox, oy, ex, ey) = (f64::from(ox), f64::from(oy), f64::from(ex), f64::from(ey));
        let (dx, dy) = (ex - ox, ey - oy);
        // f32 inputs: the squares cannot overflow f64.
        let len = (dx * dx + dy * dy).sqrt();
        if !(ox.is_finite() && oy.is_finite() && len.is_finite() && len > 0.0) {
            return Err(NoTraversal::Invalid);
        }
        let inv_len = 1.0 / len;
        let (ux, uy) = (dx * inv_len, dy * inv_len);
        // Reciprocals once (infinite for a zero component, then unused).
        let (inv_ux, inv_uy) = (1.0 / ux, 1.0 / uy);
        let (w, l) = (dims.width as f64, dims.length as f64);
        // Slab clipping of the half-line t >= 0 against [0, W] x [0, L].
        let mut t0 = 0.0f64;
        let mut t1 = f64::INFINITY;
        for (o, u, inv_u, n) in [(ox, ux, inv_ux, w), (oy, uy, inv_uy, l)] {
            if u == 0.0 {
                if !(o >= 0.0 && o < n) {
                    return Err(NoTraversal::Missed);
                }
            } else {
                let ta = -o * inv_u;
                let tb = (n - o) * inv_u;
                t0 = t0.max(ta.min(tb));
                t1 = t1.min(ta.max(tb));
            }
        }
        // NaN-safe: a NaN interval is refused too.
        if t0.partial_cmp(&t1) != Some(std::cmp::Ordering::Less) || t1 > MAX_T_CELLS {
            return Err(NoTraversal::Missed);
        }
        let (px, py) = (ox + ux * t0, oy + uy * t0);
        // Truncation of a non-negative value is floor (and needs no libm call).
        let col = (px.max(0.0) as i64).min(dims.width as i64 - 1);
        let row = (py.max(0.0) as i64).min(dims.length as i64 - 1);
        let axis = |o: f64, u: f64, inv_u: f64, c: i64| -> (i64, i64, i64) {
            if u > 0.0 {
                (1, to_fixed((c as f64 + 1.0 - o) * inv_u), to_fixed(inv_u))
            } else if u < 0.0 {
                (-1, to_fixed((c as f64 - o) * inv_u), to_fixed(-inv_u))
            } else {
                (0, to_fixed(f64::INFINITY), to_fixed(f64::INFINITY))
            }
        };
        let (step_col, t_next_col, t_delta_col) = axis(ox, ux, inv_ux, col);
        let (step_row, t_next_row, t_delta_row) = axis(oy, uy, inv_uy, row);
        let width = dims.width as i64;
        Ok(Traversal {
            col,
            row,
            index: row * width + col,
            step_col,
            step_row,
            step_index_row: step_row * width,
            t_next_col,
            t_next_row,
            t_delta_col,
            t_delta_row,
            width: dims.width as u64,
            length: dims.length as u64,
            len_fixed: to_fixed(len),
            ux,
            uy,
            t_enter_cells: t0,
            t_exit_cells: t1,
            len_cells: len,
            done: false,
        })
    }

    /// Distance from the origin at which the ray enters the grid (0 when the origin is inside), cells.
    #[inline]
    pub fn t_enter_cells(&self) -> f64 {
        self.t_enter_cells
    }

    /// Distance from the origin at which the ray leaves the grid, cells.
    #[inline]
    pub fn t_exit_cells(&self) -> f64 {
        self.t_exit_cells
    }

    /// Flat index of the next cell to visit (the first one before the walk starts).
    #[inline]
    pub fn first_index(&self) -> usize {
        self.index as usize
    }

    /// Length of the segment origin to endpoint, cells.
    #[inline]
    pub fn len_cells(&self) -> f64 {
        self.len_cells
    }

    /// Length of the segment origin to endpoint in fixed point.
    #[inline]
    pub fn len_fixed(&self) -> i64 {
        self.len_fixed
    }

    /// Whether the endpoint lies beyond the grid exit (the ray leaves the grid first).
    #[inline]
    pub fn endpoint_beyond_grid(&self) -> bool {
        self.len_cells > self.t_exit_cells
    }

    /// Walks the remaining cells in order, calling `visit` on each until it breaks
    /// or the ray leaves the grid. Returns the number of cells visited.
    #[inline(always)]
    pub fn walk<F: FnMut(&CellVisit) -> ControlFlow<()>>(&mut self, visit: F) -> u64 {
        self.walk_impl::<F, false>(visit).0
    }

    /// [`Traversal::walk`] that also returns the smallest gap `|t_next_col - t_next_row|`
    /// (fixed point) over the step decisions it made, for [`SharedPath`].
    #[inline(always)]
    pub(crate) fn walk_tracking<F: FnMut(&CellVisit) -> ControlFlow<()>>(
        &mut self,
        visit: F,
    ) -> (u64, i64) {
        self.walk_impl::<F, true>(visit)
    }

    #[inline(always)]
    fn walk_impl<F: FnMut(&CellVisit) -> ControlFlow<()>, const TRACK: bool>(
        &mut self,
        mut visit: F,
    ) -> (u64, i64) {
        let mut n = 0u64;
        let mut min_gap = i64::MAX;
        if self.done {
            return (0, min_gap);
        }
        loop {
            if TRACK {
                min_gap = min_gap.min((self.t_next_col - self.t_next_row).abs());
            }
            let step_x = self.t_next_col < self.t_next_row;
            let t_exit = if step_x {
                self.t_next_col
            } else {
                self.t_next_row
            };
            let v = CellVisit {
                col: self.col as u32,
                row: self.row as u32,
                index: self.index as usize,
                t_exit_fixed: t_exit,
                past_endpoint: t_exit >= self.len_fixed,
            };
            n += 1;
            if visit(&v).is_break() {
                self.advance(step_x);
                return (n, min_gap);
            }
            if self.advance(step_x) {
                return (n, min_gap);
            }
        }
    }

    /// One step; returns whether the ray has left the grid.
    #[inline(always)]
    fn advance(&mut self, step_x: bool) -> bool {
        if step_x {
            self.col += self.step_col;
            self.index += self.step_col;
            self.t_next_col += self.t_delta_col;
            // Negative values wrap to huge unsigned ones: one compare per bound.
            self.done = (self.col as u64) >= self.width;
        } else {
            self.row += self.step_row;
            self.index += self.step_index_row;
            self.t_next_row += self.t_delta_row;
            self.done = (self.row as u64) >= self.length;
        }
        self.done
    }
}

/// Proof that later rays walk exactly the cells of an already walked reference ray.
///
/// Rays from one origin whose directions differ by a tiny angle (the beams of one
/// LiDAR azimuth) cross the same cells unless a cell corner lies between them. Each
/// step decision of the reference (column or row next) is a side test of the
/// current cell's far corner V; its perpendicular distance from the reference is
/// `|ux uy| |t_next_col - t_next_row|` and `|OV| <= t_exit + 2`. A second ray from the
/// same origin, in the same quadrant, turned by an angle delta with
/// `sin(delta) < |ux uy| (min_gap - margin) / (t_exit + 2)` keeps every such corner on
/// the same side with a margin of 1e-5 cell in `t`, far above the fixed-point error
/// (< 1e-6 cell), so its walk makes the same decisions in the same cells: the same
/// cell sequence, step for step, up to where the reference stopped. Kernels that
/// only depend on the cell sequence (not on the exit distances) skip such rays.
/// Exact: tests check that results are bit-identical with and without it.
#[derive(Debug, Clone, Copy)]
pub(crate) struct SharedPath {
    ox_bits: u32,
    oy_bits: u32,
    step_col: i64,
    step_row: i64,
    ux: f64,
    uy: f64,
    max_sin: f64,
}

/// Gap margin, cells of `t`, kept on both sides of every decision.
const SHARED_GAP_MARGIN_CELLS: f64 = 1e-5;

impl SharedPath {
    /// The proof for the reference `tr` (as it was before its walk) from the origin
    /// `(ox, oy)`, given the `min_gap` its walk returned; None when it cannot serve.
    #[inline]
    pub(crate) fn new(tr: &Traversal, ox: f32, oy: f32, min_gap: i64) -> Option<SharedPath> {
        if tr.t_enter_cells != 0.0 || tr.step_col == 0 || tr.step_row == 0 {
            return None;
        }
        let gap = min_gap as f64 * INV_T_FIXED_ONE - SHARED_GAP_MARGIN_CELLS;
        let max_sin = (tr.ux * tr.uy).abs() * gap / (tr.t_exit_cells + 2.0);
        (max_sin > 0.0).then_some(SharedPath {
            ox_bits: ox.to_bits(),
            oy_bits: oy.to_bits(),
            step_col: tr.step_col,
            step_row: tr.step_row,
            ux: tr.ux,
            uy: tr.uy,
            max_sin,
        })
    }

    /// Whether the ray `tr` from `(ox, oy)` walks the reference's cells.
    #[inline]
    pub(crate) fn covers(&self, tr: &Traversal, ox: f32, oy: f32) -> bool {
        ox.to_bits() == self.ox_bits
            && oy.to_bits() == self.oy_bits
            && tr.step_col == self.step_col
            && tr.step_row == self.step_row
            && (self.ux * tr.uy - self.uy * tr.ux).abs() < self.max_sin
    }
}

impl Iterator for Traversal {
    type Item = CellVisit;

    #[inline]
    fn next(&mut self) -> Option<CellVisit> {
        let mut out = None;
        self.walk(|v| {
            out = Some(*v);
            ControlFlow::Break(())
        });
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    const EPS: f64 = 1e-7;

    /// Liang–Barsky: the parameter interval of the half-line `o + t u, t >= 0`
    /// inside the box `[x0, x1] x [y0, y1]`, or None.
    fn clip(o: (f64, f64), u: (f64, f64), b: (f64, f64, f64, f64)) -> Option<(f64, f64)> {
        let (mut t0, mut t1) = (0.0f64, f64::INFINITY);
        for (p, q) in [
            (-u.0, o.0 - b.0),
            (u.0, b.1 - o.0),
            (-u.1, o.1 - b.2),
            (u.1, b.3 - o.1),
        ] {
            if p == 0.0 {
                if q < 0.0 {
                    return None;
                }
            } else {
                let r = q / p;
                if p < 0.0 {
                    t0 = t0.max(r);
                } else {
                    t1 = t1.min(r);
                }
            }
        }
        (t0 <= t1).then_some((t0, t1))
    }

    /// Checks a traversal against brute force over every cell.
    fn check_ray(w: usize, l: usize, o: (f32, f32), e: (f32, f32)) -> Result<(), TestCaseError> {
        let dims = GridDims::new(w, l, 0.2).unwrap();
        let (ox, oy, ex, ey) = (
            f64::from(o.0),
            f64::from(o.1),
            f64::from(e.0),
            f64::from(e.1),
        );
        let len = (ex - ox).hypot(ey - oy);
        let tr = Traversal::new(&dims, o.0, o.1, e.0, e.1);
        if len == 0.0 {
            prop_assert_eq!(tr.err(), Some(NoTraversal::Invalid));
            return Ok(());
        }
        let u = ((ex - ox) / len, (ey - oy) / len);
        // Oracle: every cell with its crossing interval.
        let mut crossed = Vec::new();
        for row in 0..l {
            for col in 0..w {
                let (c, r) = (col as f64, row as f64);
                if let Some((a, b)) = clip((ox, oy), u, (c, c + 1.0, r, r + 1.0)) {
                    crossed.push((col as u32, row as u32, a, b));
                }
            }
        }
        // A cell must be visited when the ray crosses it with positive length and the
        // middle of that crossing lies in the half-open cell: a ray running exactly
        // along a boundary line x = k belongs to column k, as points do.
        let positive: Vec<_> = crossed
            .iter()
            .filter(|c| {
                let tm = 0.5 * (c.2 + c.3);
                let (mx, my) = (ox + u.0 * tm, oy + u.1 * tm);
                c.3 - c.2 > EPS && mx.floor() as u32 == c.0 && my.floor() as u32 == c.1
            })
            .collect();
        let visits: Vec<CellVisit> = match tr {
            Ok(t) => t.collect(),
            Err(NoTraversal::Missed) => {
                prop_assert!(positive.is_empty(), "missed, but crosses {:?}", positive);
                return Ok(());
            }
            Err(NoTraversal::Invalid) => {
                prop_assert!(false, "valid ray refused");
                unreachable!()
            }
        };
        prop_assert!(!visits.is_empty());
        // 1. Every cell crossed with positive length is visited, with its exit distance.
        for &&(col, row, _a, b) in &positive {
            let v = visits.iter().find(|v| v.col == col && v.row == row);
            prop_assert!(v.is_some(), "cell ({}, {}) not visited", col, row);
            let v = v.unwrap();
            prop_assert!(
                (v.t_exit_cells() - b).abs() < 1e-6,
                "exit {} vs {}",
                v.t_exit_cells(),
                b
            );
            if b < len - 1e-6 {
                prop_assert!(!v.past_endpoint);
            } else if b > len + 1e-6 {
                prop_assert!(v.past_endpoint);
            }
        }
        // 2. Every visited cell touches the ray (within EPS), no duplicates, 4-connected,
        //    in order of non-decreasing exit distance.
        let mut prev: Option<&CellVisit> = None;
        for v in &visits {
            prop_assert!((v.col as usize) < w && (v.row as usize) < l);
            prop_assert_eq!(v.index, v.row as usize * w + v.col as usize);
            let (c, r) = (f64::from(v.col), f64::from(v.row));
            let touch = clip(
                (ox, oy),
                u,
                (c - EPS, c + 1.0 + EPS, r - EPS, r + 1.0 + EPS),
            );
            prop_assert!(
                touch.is_some(),
                "visited ({}, {}) is off the ray",
                v.col,
                v.row
            );
            if let Some(p) = prev {
                let step = (i64::from(p.col) - i64::from(v.col)).abs()
                    + (i64::from(p.row) - i64::from(v.row)).abs();
                prop_assert_eq!(step, 1);
                prop_assert!(v.t_exit_fixed >= p.t_exit_fixed);
            }
            prev = Some(v);
        }
        let mut seen: Vec<_> = visits.iter().map(|v| v.index).collect();
        seen.sort_unstable();
        seen.dedup();
        prop_assert_eq!(seen.len(), visits.len());
        // 3. The walk ends at the grid edge: the last exit is the grid exit.
        let last = visits.last().unwrap();
        let grid_exit = clip((ox, oy), u, (0.0, w as f64, 0.0, l as f64)).unwrap().1;
        prop_assert!((last.t_exit_cells() - grid_exit).abs() < 1e-6);
        Ok(())
    }

    fn coord(lo: f32, hi: f32) -> impl Strategy<Value = f32> {
        lo..hi
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(600))]

        #[test]
        fn random_rays_match_the_oracle(ox in coord(-4.0, 16.0), oy in coord(-4.0, 13.0), ex in coord(-4.0, 16.0), ey in coord(-4.0, 13.0)) {
            check_ray(12, 9, (ox, oy), (ex, ey))?;
        }

        #[test]
        fn rays_from_inside_match_the_oracle(ox in coord(0.0, 12.0), oy in coord(0.0, 9.0), ex in coord(-20.0, 32.0), ey in coord(-20.0, 29.0)) {
            check_ray(12, 9, (ox, oy), (ex, ey))?;
        }

        #[test]
        fn axis_aligned_rays_match_the_oracle(a in coord(-3.0, 15.0), b in coord(-3.0, 12.0), d in coord(-20.0, 20.0), horizontal in any::<bool>(), on_line in any::<bool>()) {
            // Optionally exactly on a cell boundary line.
            let b = if on_line { b.round() } else { b };
            if horizontal {
                check_ray(12, 9, (a, b), (a + d, b))?;
            } else {
                check_ray(12, 9, (b, a), (b, a + d))?;
            }
        }

        #[test]
        fn lattice_rays_through_corners_match_the_oracle(ox in -3i32..15, oy in -3i32..12, dx in -4i32..5, dy in -4i32..5, half in any::<bool>()) {
            // Integer origins and integer directions pass through cell corners.
            let off = if half { 0.5 } else { 0.0 };
            let o = (ox as f32 + off, oy as f32 + off);
            check_ray(12, 9, o, (o.0 + dx as f32, o.1 + dy as f32))?;
        }

        #[test]
        fn rays_pointing_away_miss(ox in coord(-30.0, -1.0), oy in coord(-5.0, 15.0), d in coord(0.1, 10.0)) {
            check_ray(12, 9, (ox, oy), (ox - d, oy + d * 0.3))?;
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(3000))]

        /// Whenever the shared-path proof accepts a ray, it walks exactly the
        /// reference's cells.
        #[test]
        fn shared_path_proof_implies_identical_cells(
            ox in coord(0.0, 40.0), oy in coord(0.0, 30.0), ang in 0.0f64..std::f64::consts::TAU,
            log_turn in -9.0f64..-2.0, sign in any::<bool>(), r1 in 0.5f64..60.0, r2 in 0.5f64..60.0,
        ) {
            let dims = GridDims::new(40, 30, 0.2).unwrap();
            let turn = if sign { 10f64.powf(log_turn) } else { -(10f64.powf(log_turn)) };
            let a2 = ang + turn;
            let e1 = (ox + (r1 * ang.cos()) as f32, oy + (r1 * ang.sin()) as f32);
            let e2 = (ox + (r2 * a2.cos()) as f32, oy + (r2 * a2.sin()) as f32);
            let (Ok(mut t1), Ok(t2)) = (Traversal::new(&dims, ox, oy, e1.0, e1.1), Traversal::new(&dims, ox, oy, e2.0, e2.1)) else {
                return Ok(());
            };
            let mut c1 = Vec::new();
            let (_, gap) = t1.walk_tracking(|v| { c1.push(v.index); ControlFlow::Continue(()) });
            if SharedPath::new(&t1, ox, oy, gap).is_some_and(|sp| sp.covers(&t2, ox, oy)) {
                let c2: Vec<usize> = t2.map(|v| v.index).collect();
                prop_assert_eq!(c1, c2);
            }
        }
    }

    #[test]
    fn shared_path_proof_accepts_near_collinear_beams() {
        let dims = GridDims::new(400, 704, 0.2).unwrap();
        let (ox, oy) = (200.3f32, 352.7f32);
        let mut accepted = 0;
        for k in 0..200 {
            let ang = 0.0314 * k as f64 + 0.01;
            let e1 = (
                ox + (80.0 * ang.cos()) as f32,
                oy + (80.0 * ang.sin()) as f32,
            );
            let e2 = (
                ox + (40.0 * ang.cos()) as f32,
                oy + (40.0 * ang.sin()) as f32,
            );
            let mut t1 = Traversal::new(&dims, ox, oy, e1.0, e1.1).unwrap();
            let t2 = Traversal::new(&dims, ox, oy, e2.0, e2.1).unwrap();
            let (_, gap) = t1.walk_tracking(|_| ControlFlow::Continue(()));
            if SharedPath::new(&t1, ox, oy, gap).is_some_and(|s| s.covers(&t2, ox, oy)) {
                accepted += 1;
            }
        }
        assert!(accepted > 100, "{accepted}");
    }

    #[test]
    fn diagonal_corner_tie_steps_row_first() {
        let dims = GridDims::new(4, 4, 1.0).unwrap();
        let cells: Vec<_> = Traversal::new(&dims, 0.5, 0.5, 1.5, 1.5)
            .unwrap()
            .map(|v| (v.col, v.row))
            .collect();
        assert_eq!(
            cells,
            vec![(0, 0), (0, 1), (1, 1), (1, 2), (2, 2), (2, 3), (3, 3)]
        );
    }

    #[test]
    fn origin_outside_enters_and_endpoint_flag_is_set_once_reached() {
        let dims = GridDims::new(10, 3, 1.0).unwrap();
        let tr = Traversal::new(&dims, -5.0, 1.5, 2.5, 1.5).unwrap();
        assert_eq!(tr.t_enter_cells(), 5.0);
        assert_eq!(tr.t_exit_cells(), 15.0);
        let v: Vec<_> = tr.collect();
        assert_eq!(v.len(), 10);
        assert_eq!(v[0].col, 0);
        assert!(!v[1].past_endpoint && v[2].past_endpoint && v[9].past_endpoint);
        assert_eq!(v[2].t_exit_cells(), 8.0);
    }

    #[test]
    fn invalid_and_missing_rays_are_refused() {
        let dims = GridDims::new(10, 10, 1.0).unwrap();
        assert_eq!(
            Traversal::new(&dims, 1.0, 1.0, 1.0, 1.0).err(),
            Some(NoTraversal::Invalid)
        );
        assert_eq!(
            Traversal::new(&dims, f32::NAN, 1.0, 2.0, 1.0).err(),
            Some(NoTraversal::Invalid)
        );
        assert_eq!(
            Traversal::new(&dims, 1.0, 1.0, f32::INFINITY, 1.0).err(),
            Some(NoTraversal::Invalid)
        );
        assert_eq!(
            Traversal::new(&dims, -1.0, 1.0, -2.0, 1.0).err(),
            Some(NoTraversal::Missed)
        );
        // Along the max boundary line (half-open grid): outside.
        assert_eq!(
            Traversal::new(&dims, -1.0, 10.0, 2.0, 10.0).err(),
            Some(NoTraversal::Missed)
        );
        // Far origin beyond the fixed-point range.
        assert_eq!(
            Traversal::new(&dims, -1e9, 1.0, 0.0, 1.0).err(),
            Some(NoTraversal::Missed)
        );
    }
}
