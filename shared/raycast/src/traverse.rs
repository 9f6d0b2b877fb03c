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
        let mut visit = visit;
        self.walk_impl(|v, _| visit(v))
    }

    /// [`Traversal::walk`] whose visitor also gets the decision gap
    /// `|t_next_col - t_next_row|` (fixed point) of the cell, for [`PathRecord`].
    #[inline(always)]
    pub(crate) fn walk_gap<F: FnMut(&CellVisit, i64) -> ControlFlow<()>>(
        &mut self,
        visit: F,
    ) -> u64 {
        self.walk_impl(visit)
    }

    #[inline(always)]
    fn walk_impl<F: FnMut(&CellVisit, i64) -> ControlFlow<()>>(&mut self, mut visit: F) -> u64 {
        if self.done {
            return 0;
        }
        // The state lives in locals (registers) during the walk: the visitor's writes
        // through its own references cannot alias them. Written back on exit.
        let (mut col, mut row, mut index) = (self.col, self.row, self.index);
        let (mut t_next_col, mut t_next_row) = (self.t_next_col, self.t_next_row);
        let (step_col, step_row, step_index_row) =
            (self.step_col, self.step_row, self.step_index_row);
        let (t_delta_col, t_delta_row) = (self.t_delta_col, self.t_delta_row);
        let (width, length, len_fixed) = (self.width, self.length, self.len_fixed);
        let mut n = 0u64;
        loop {
            let gap = (t_next_col - t_next_row).abs();
            let step_x = t_next_col < t_next_row;
            let t_exit = if step_x { t_next_col } else { t_next_row };
            let v = CellVisit {
                col: col as u32,
                row: row as u32,
                index: index as usize,
                t_exit_fixed: t_exit,
                past_endpoint: t_exit >= len_fixed,
            };
            n += 1;
            let stop = visit(&v, gap).is_break();
            // Negative values wrap to huge unsigned ones: one compare per bound.
            let out = if step_x {
                col += step_col;
                index += step_col;
                t_next_col += t_delta_col;
                (col as u64) >= width
            } else {
                row += step_row;
                index += step_index_row;
                t_next_row += t_delta_row;
                (row as u64) >= length
            };
            if stop || out {
                self.col = col;
                self.row = row;
                self.index = index;
                self.t_next_col = t_next_col;
                self.t_next_row = t_next_row;
                self.done = out;
                return n;
            }
        }
    }

    /// Moves a not yet walked traversal to the cell `(col, row)` of its own path, as if
    /// it had stepped there: `t_next = t_first + n * t_delta` per axis is exactly what
    /// the walk accumulates. The cell must lie on the ray's path (see [`PathRecord`]).
    #[inline]
    pub(crate) fn jump_to(&mut self, col: i64, row: i64) {
        let n_col = (col - self.col) * self.step_col;
        let n_row = (row - self.row) * self.step_row;
        if n_col > 0 {
            self.t_next_col += n_col * self.t_delta_col;
        }
        if n_row > 0 {
            self.t_next_row += n_row * self.t_delta_row;
        }
        self.col = col;
        self.row = row;
        self.index = row * self.width as i64 + col;
    }
}

/// Shared prefixes: reuse of an already walked ray's cells by later rays of the same origin.
///
/// **Proof.** For two rays from one origin `O` that step in the same quadrant (same
/// signs of `step_col`, `step_row`), every step decision in a cell is a side test of the
/// cell's far corner `V`: `t_next_col - t_next_row = cross(V - O, u) / (ux uy)`, so the
/// decision (column first or row first) is the sign of `cross(V - O, u)`, the same sign
/// convention for both rays. For the recorded ray `u_r` this cross product has magnitude
/// `|ux uy| gap` with `gap = |t_next_col - t_next_row|`, and `|V - O| <= t_exit + 2`. A
/// second ray turned by delta keeps the sign when `tan(delta) < |ux uy| gap / (t_exit + 2)`
/// (write `V - O = a u_r + b n_r`: its cross product with `u` is `b cos(delta) - a sin(delta)`).
/// Each recorded decision k stores that bound with `gap` reduced by a margin of
/// `1e-5 + (k + 2) 2^-30` cells (far above the fixed-point error of both rays after k
/// steps), and the kernels compare it with `tan(delta)` rounded up; `tan(delta)` is also
/// capped at `|ux uy| / 2` so both rays' fixed-point gaps keep the margin's order of size.
/// By induction both rays are in the same cell after every shared decision: the second
/// ray walks the recorded cells, step for step, up to the first decision that cannot be
/// proven, and its integer state there (`t_next = t_first + n * t_delta`, exactly what its
/// own walk would have accumulated) is rebuilt by [`Traversal::jump_to`], so its walk
/// resumes bit for bit as if it had walked from the origin.
///
/// The record is a stack of segments: cells `start..` of a segment were recorded by the
/// ray whose direction the segment holds; a ray that resumes at cell k truncates the
/// record there and pushes its own segment. Per segment, the bounds are kept as a prefix
/// minimum, so the first unproven decision is found by binary search.
#[derive(Debug, Default)]
pub(crate) struct PathRecord {
    active: bool,
    ox_bits: u32,
    oy_bits: u32,
    step_col: i64,
    step_row: i64,
    width: i64,
    /// Whether a ray that shares every recorded decision ends where the record ends
    /// (grid exit or a stopper), rather than walking on.
    pub(crate) terminal: bool,
    /// Recorded cells (the buffers below have a fixed length, the longest path).
    n: usize,
    /// Flat cell indices of the recorded path.
    pub(crate) idx: Vec<u32>,
    /// Per recorded cell, the prefix minimum (within its segment) of the decision
    /// bounds, divided by the segment's `|ux uy|`.
    th: Vec<f32>,
    /// Per recorded cell, the running maximum after it (raymax), and its cell.
    pub(crate) best: Vec<f32>,
    pub(crate) best_idx: Vec<u32>,
    segs: Vec<RecSeg>,
    /// The running minimum of the current segment (see [`RecWriter::push`]).
    cur_min: f32,
}

#[derive(Debug, Clone, Copy)]
struct RecSeg {
    start: usize,
    ux: f64,
    uy: f64,
    cap: f64,
    kuv: f64,
}

/// Gap margin, cells of `t`, kept on both sides of every decision.
const SHARED_GAP_MARGIN_CELLS: f32 = 1e-5;
const INV_T_FIXED_ONE_F32: f32 = 1.0 / 4_294_967_296.0;
/// Fixed-point error allowance per step, cells (2^-30, four times the truncation).
const STEP_ERR_CELLS: f32 = 1.0 / 1_073_741_824.0;

impl PathRecord {
    /// A record with room for the longest path over `dims`.
    pub(crate) fn new(dims: &GridDims) -> PathRecord {
        let cap = dims.width + dims.length + 4;
        PathRecord {
            idx: vec![0; cap],
            th: vec![0.0; cap],
            best: vec![0.0; cap],
            best_idx: vec![0; cap],
            ..PathRecord::default()
        }
    }

    /// Forgets the record (no later ray shares anything with it).
    pub(crate) fn clear(&mut self) {
        self.active = false;
        self.n = 0;
        self.segs.clear();
    }

    /// Recorded cells.
    #[inline]
    pub(crate) fn len(&self) -> usize {
        self.n
    }

    /// How many leading decisions of `tr` (from origin `(ox, oy)`, not yet walked) are
    /// proven to be the recorded ones: `d` means the ray visits the recorded cells
    /// `0..=d` (all of them, and then makes the last recorded decision too, when
    /// `d == len()`). 0 when nothing can be shared.
    #[inline]
    pub(crate) fn shared_decisions(&self, tr: &Traversal, ox: f32, oy: f32) -> usize {
        if tr.t_enter_cells != 0.0 {
            return 0;
        }
        self.shared_dir(ox, oy, tr.ux, tr.uy, tr.step_col, tr.step_row)
    }

    /// Whether the ray from `(ox, oy)` through `(ex, ey)` is proven to walk every
    /// recorded cell and end where the record ends, computed without a full
    /// [`Traversal::new`]: its direction is computed exactly as there, and a record
    /// is only kept for an origin strictly inside the grid (so the ray enters at
    /// `t = 0` and cannot miss). False when unsure.
    #[inline]
    pub(crate) fn covers_ray(&self, ox: f32, oy: f32, ex: f32, ey: f32) -> bool {
        if !(self.active && self.terminal && self.n > 0) {
            return false;
        }
        let (dx, dy) = (f64::from(ex) - f64::from(ox), f64::from(ey) - f64::from(oy));
        let len = (dx * dx + dy * dy).sqrt();
        if !(len.is_finite() && len > 0.0) {
            return false;
        }
        let inv_len = 1.0 / len;
        let (ux, uy) = (dx * inv_len, dy * inv_len);
        let sign = |u: f64| -> i64 {
            if u > 0.0 {
                1
            } else if u < 0.0 {
                -1
            } else {
                0
            }
        };
        self.shared_dir(ox, oy, ux, uy, sign(ux), sign(uy)) == self.n
    }

    #[inline]
    fn shared_dir(
        &self,
        ox: f32,
        oy: f32,
        ux: f64,
        uy: f64,
        step_col: i64,
        step_row: i64,
    ) -> usize {
        if !self.active
            || ox.to_bits() != self.ox_bits
            || oy.to_bits() != self.oy_bits
            || step_col != self.step_col
            || step_row != self.step_row
        {
            return 0;
        }
        let tr = (ux, uy);
        let n = self.n;
        for (j, seg) in self.segs.iter().enumerate() {
            let end = self.segs.get(j + 1).map_or(n, |s| s.start);
            // Rounded up: a relative 1e-9 and an absolute 1e-15 cover the f64 errors.
            let s = (seg.ux * tr.1 - seg.uy * tr.0).abs() * (1.0 + 1e-9) + 1e-15;
            let c = (seg.ux * tr.0 + seg.uy * tr.1) * (1.0 - 1e-9);
            // tan(delta) = s / c < cap, without a division.
            if !(c > 0.5 && s < seg.cap * c) {
                return seg.start;
            }
            // The whole segment passes when its last prefix minimum does.
            if end > seg.start
                && self
                    .th
                    .get(end - 1)
                    .is_some_and(|&b| f64::from(b) * seg.kuv * (1.0 - 1e-7) * c > s)
            {
                continue;
            }
            let tan = s / (c * seg.kuv);
            // f64 to f32 rounds to nearest: lift by 1e-6 (relative) to stay above.
            let tan32 = (tan * (1.0 + 1e-6)) as f32;
            let Some(th) = self.th.get(seg.start..end) else {
                return seg.start;
            };
            let p = th.partition_point(|&b| b > tan32);
            if p < th.len() {
                return seg.start + p;
            }
        }
        n
    }

    /// Starts recording `tr` (not yet walked) from scratch.
    pub(crate) fn begin(&mut self, tr: &Traversal, ox: f32, oy: f32) {
        self.clear();
        let (w, l) = (tr.width as f64, tr.length as f64);
        let (x, y) = (f64::from(ox), f64::from(oy));
        // Strictly inside, on a grid whose exits lie well within the fixed-point range:
        // every ray from it enters at t = 0 and none is refused as a miss.
        let inside = x > 0.0 && x < w && y > 0.0 && y < l && w + l < 67_108_864.0;
        let shareable = inside && tr.step_col != 0 && tr.step_row != 0;
        self.active = shareable;
        self.ox_bits = ox.to_bits();
        self.oy_bits = oy.to_bits();
        self.step_col = tr.step_col;
        self.step_row = tr.step_row;
        self.width = tr.width as i64;
        self.push_segment(tr, 0);
    }

    /// Moves `tr` to recorded cell k; `tr` must have been proven (by
    /// [`PathRecord::shared_decisions`] >= k) to reach it. Returns the ray's exit
    /// distance of cell `k - 1` (fixed point; `i64::MIN` for k = 0).
    pub(crate) fn jump(&self, tr: &mut Traversal, k: usize) -> i64 {
        let Some(&cell) = self.idx.get(k).filter(|_| k < self.n) else {
            return i64::MIN;
        };
        let w = self.width.max(1);
        tr.jump_to(i64::from(cell) % w, i64::from(cell) / w);
        if k == 0 {
            i64::MIN
        } else {
            (tr.t_next_col - tr.t_delta_col).max(tr.t_next_row - tr.t_delta_row)
        }
    }

    /// Keeps the recorded cells `0..k` and records `tr` (moved to cell k by
    /// [`PathRecord::jump`]) from cell k on.
    pub(crate) fn adopt(&mut self, tr: &Traversal, k: usize) {
        self.n = self.n.min(k);
        while self.segs.last().is_some_and(|s| s.start >= k) {
            self.segs.pop();
        }
        self.push_segment(tr, k);
    }

    /// [`PathRecord::jump`] then [`PathRecord::adopt`].
    #[cfg(test)]
    pub(crate) fn resume(&mut self, tr: &mut Traversal, k: usize) -> i64 {
        let prev = self.jump(tr, k);
        self.adopt(tr, k);
        prev
    }

    fn push_segment(&mut self, tr: &Traversal, start: usize) {
        let kuv = (tr.ux * tr.uy).abs();
        self.segs.push(RecSeg {
            start,
            ux: tr.ux,
            uy: tr.uy,
            cap: 0.5 * kuv,
            kuv,
        });
        self.cur_min = f32::INFINITY;
    }

    /// A writer that appends visits after the recorded cells; hand it back with
    /// [`PathRecord::finish`]. Its counters are locals of the walk (registers).
    #[inline(always)]
    pub(crate) fn writer(&mut self) -> RecWriter<'_> {
        RecWriter {
            n: self.n,
            cur_min: self.cur_min,
            idx: &mut self.idx,
            th: &mut self.th,
            best: &mut self.best,
            best_idx: &mut self.best_idx,
        }
    }

    /// Takes back what a writer appended.
    #[inline(always)]
    pub(crate) fn finish(&mut self, n: usize, cur_min: f32) {
        self.n = n;
        self.cur_min = cur_min;
    }
}

/// See [`PathRecord::writer`].
#[derive(Debug)]
pub(crate) struct RecWriter<'a> {
    pub(crate) n: usize,
    pub(crate) cur_min: f32,
    idx: &'a mut [u32],
    th: &'a mut [f32],
    best: &'a mut [f32],
    best_idx: &'a mut [u32],
}

impl RecWriter<'_> {
    /// Records the visit of one cell with its decision gap (fixed point) and exit
    /// distance, and the raymax running maximum after it.
    #[inline(always)]
    pub(crate) fn push(&mut self, v: &CellVisit, gap: i64, best: f32, best_idx: u32) {
        let k = self.n;
        let margin = SHARED_GAP_MARGIN_CELLS + (k as f32 + 2.0) * STEP_ERR_CELLS;
        let g = gap as f32 * INV_T_FIXED_ONE_F32;
        let t = v.t_exit_fixed as f32 * INV_T_FIXED_ONE_F32;
        // The bound is `|ux uy| * q` with `q = (gap - margin) / (t + 2)`; the prefix
        // minimum of q is kept (scaled down by 1e-4 for the f32 rounding), dividing
        // only when the compare (biased towards dividing) says q may be a new minimum.
        // A corner at the origin itself (both crossings at t = 0, exactly, for every
        // ray of the quadrant) gives every such ray the same (tie) decision: no bound.
        let (num, den) = (g - margin, t + 2.0);
        if !(gap == 0 && v.t_exit_fixed == 0) && num < self.cur_min * den * (1.0 + 1e-5) {
            let q = num / den * (1.0 - 1e-4);
            if q < self.cur_min {
                self.cur_min = q;
            }
        }
        // A walk visits at most W + L - 1 cells: the buffers always have room.
        if let (Some(i), Some(th), Some(be), Some(bi)) = (
            self.idx.get_mut(k),
            self.th.get_mut(k),
            self.best.get_mut(k),
            self.best_idx.get_mut(k),
        ) {
            *i = v.index as u32;
            *th = self.cur_min;
            *be = best;
            *bi = best_idx;
            self.n = k + 1;
        }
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

        /// Whenever the record proves d shared decisions, the new ray walks the recorded
        /// cells 0..=d, and after the jump its walk is bit-identical to its own full walk.
        #[test]
        fn shared_prefix_proof_implies_identical_cells(
            ox in coord(0.0, 40.0), oy in coord(0.0, 30.0), ang in 0.0f64..std::f64::consts::TAU,
            log_turn in -9.0f64..-1.0, sign in any::<bool>(), r1 in 0.5f64..60.0, r2 in 0.5f64..60.0,
        ) {
            let dims = GridDims::new(40, 30, 0.2).unwrap();
            let turn = if sign { 10f64.powf(log_turn) } else { -(10f64.powf(log_turn)) };
            let a2 = ang + turn;
            let e1 = (ox + (r1 * ang.cos()) as f32, oy + (r1 * ang.sin()) as f32);
            let e2 = (ox + (r2 * a2.cos()) as f32, oy + (r2 * a2.sin()) as f32);
            let (Ok(mut t1), Ok(t2)) = (Traversal::new(&dims, ox, oy, e1.0, e1.1), Traversal::new(&dims, ox, oy, e2.0, e2.1)) else {
                return Ok(());
            };
            let mut rec = PathRecord::new(&dims);
            rec.begin(&t1, ox, oy);
            let mut w = rec.writer();
            t1.walk_gap(|v, gap| { w.push(v, gap, 0.0, 0); ControlFlow::Continue(()) });
            let (n, m) = (w.n, w.cur_min);
            rec.finish(n, m);
            let d = rec.shared_decisions(&t2, ox, oy);
            let full: Vec<CellVisit> = t2.clone().collect();
            let n = rec.len();
            let upto = (d + 1).min(n);
            prop_assert!(full.len() >= upto);
            let got: Vec<u32> = full[..upto].iter().map(|v| v.index as u32).collect();
            prop_assert_eq!(&got[..], &rec.idx[..upto]);
            if d == n {
                prop_assert_eq!(full.len(), n);
            }
            if d > 0 {
                let k = d.min(n - 1);
                let mut t3 = t2.clone();
                let prev = rec.resume(&mut t3, k);
                let rest: Vec<CellVisit> = t3.collect();
                prop_assert_eq!(&rest[..], &full[k..]);
                if k > 0 {
                    prop_assert_eq!(prev, full[k - 1].t_exit_fixed);
                }
            }
        }
    }

    #[test]
    fn shared_prefix_covers_near_collinear_beams() {
        let dims = GridDims::new(400, 704, 0.2).unwrap();
        let (ox, oy) = (200.3f32, 352.7f32);
        let (mut full, mut total) = (0, 0);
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
            let mut rec = PathRecord::new(&dims);
            rec.begin(&t1, ox, oy);
            let mut w = rec.writer();
            t1.walk_gap(|v, gap| {
                w.push(v, gap, 0.0, 0);
                ControlFlow::Continue(())
            });
            let (n, m) = (w.n, w.cur_min);
            rec.finish(n, m);
            let d = rec.shared_decisions(&t2, ox, oy);
            full += usize::from(d == rec.len());
            total += d;
        }
        assert!(full > 100, "{full}");
        assert!(total > 200 * 150, "{total}");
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
