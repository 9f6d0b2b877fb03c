//! The occupancy term read under the ego's footprint (occ's planner option; ARCHITECTURE.md,
//! "The footprint cost").
//!
//! The paper's cost reads one cell per waypoint, the cell under the sensor. The box-collision
//! metric poses the whole ego footprint there, so a plan whose waypoints sit on free cells
//! 1 m behind a stopped car still overlaps it. The footprint reading makes the occupancy term
//! see what the metric sees:
//!
//! - The footprint (width `W`, length `L`) is covered by `n = ceil(L / W)` squares of side
//!   `2k + 1` cells, `k = round(W / 2 / cell)`, centred on the cells of `n` points spaced
//!   evenly along its centre line, the first and last `W / 2` from its ends. For the
//!   simulated car (1.9 x 4.0 m, 0.4 m cells) that is 3 squares of 5 x 5 cells.
//! - Per horizon, the occupancy logits are dilated by the square ([`FootprintReach::dilate`]):
//!   each cell holds the largest logit within `k` cells in x and in y. Since σ is
//!   increasing, `σ(max x) = max σ(x)`: the dilated logit is the most occupied cell of the
//!   square. NaN propagates (a square touching a NaN cell is NaN).
//! - Cells whose centre lies inside the ego's footprint at t = 0 are left out of the dilation
//!   (as `-inf`): no ray of any sweep starts inside the car, so the forecast there is never
//!   trained (ARCHITECTURE.md, "The ego footprint in the critic"), and every candidate would
//!   otherwise read it near the start.
//! - A waypoint's cost is `clamp(residual + 200 σ(max_i D[t, cell(p_i)]), ±1000)`, `p_i` the
//!   centre-line points posed at the waypoint and `D` the dilated logits; the residual is
//!   read at the waypoint's own cell, as in the paper's cost. Points off the grid read the
//!   nearest border cell, as waypoints do.

use occ_geom::Grid;

use crate::cost::CostDims;
use crate::{Footprint, PlanError, Waypoint, quad_contains};

/// Most centre-line points a footprint is covered with (a footprint 8 times as long as wide).
pub const MAX_REACH_POINTS: usize = 8;

/// How the footprint is read: the centre-line points, the square's half side, the cells of
/// the ego at t = 0.
#[derive(Debug, Clone, PartialEq)]
pub struct FootprintReach {
    /// Centre-line points in the body frame (x right, y forward), metres, from the rear.
    points_m: Vec<[f64; 2]>,
    /// Half side `k` of the dilation square, cells.
    radius_cells: usize,
    /// The cells whose centre lies inside the footprint at t = 0: per row, its columns.
    ego_rows: Vec<(usize, Vec<usize>)>,
}

impl FootprintReach {
    /// The reach of `footprint` on `grid`'s cells.
    pub fn new(grid: &Grid, footprint: &Footprint) -> Result<Self, PlanError> {
        let length_m = footprint.front_m + footprint.rear_m;
        for (field, value) in [
            ("footprint width", footprint.width_m),
            ("footprint length", length_m),
        ] {
            if !(value.is_finite() && value > 0.0) {
                return Err(PlanError::InvalidConfig {
                    field,
                    value,
                    reason: "must be finite and > 0",
                });
            }
        }
        let ratio = (length_m / footprint.width_m).ceil();
        if ratio > MAX_REACH_POINTS as f64 {
            return Err(PlanError::InvalidConfig {
                field: "footprint length / width",
                value: ratio,
                reason: "at most 8 squares cover a footprint",
            });
        }
        let n = (ratio as usize).max(1);
        let half_w = 0.5 * footprint.width_m;
        let first_m = -footprint.rear_m + half_w.min(0.5 * length_m);
        let step_m = if n > 1 {
            (length_m - footprint.width_m) / (n - 1) as f64
        } else {
            0.0
        };
        let points_m = (0..n)
            .map(|i| [footprint.centre_x_m, first_m + i as f64 * step_m])
            .collect();
        let cell_m = grid.config().cell_m;
        let radius_cells = (half_w / cell_m).round() as usize;
        let corners = footprint.corners(&Waypoint::new(0.0, 0.0, 0.0));
        let ego_rows = (0..grid.length)
            .filter_map(|row| {
                let cols: Vec<usize> = (0..grid.width)
                    .filter(|&col| {
                        let (x, y) = grid.cell_center_m(col, row);
                        quad_contains(&corners, x, y)
                    })
                    .collect();
                (!cols.is_empty()).then_some((row, cols))
            })
            .collect();
        Ok(Self {
            points_m,
            radius_cells,
            ego_rows,
        })
    }

    /// The centre-line points, body frame, metres.
    pub fn points_m(&self) -> &[[f64; 2]] {
        &self.points_m
    }

    /// Half side of the dilation square, cells.
    pub fn radius_cells(&self) -> usize {
        self.radius_cells
    }

    /// How many cells of each horizon are the ego's at t = 0 (left out of the dilation).
    pub fn ego_cells(&self) -> usize {
        self.ego_rows.iter().map(|(_, cols)| cols.len()).sum()
    }

    /// Dilates `[T, L, W]` occupancy logits into `out` (resized), with `scratch` for the
    /// first pass: the largest logit within `k` cells in x and y, the ego's cells at t = 0
    /// as `-inf`, NaN kept.
    pub fn dilate(
        &self,
        dims: &CostDims,
        logits: &[f32],
        scratch: &mut Vec<f32>,
        out: &mut Vec<f32>,
    ) -> Result<(), PlanError> {
        dims.check("occupancy logits", logits.len())?;
        let (w, cells, k) = (
            dims.width,
            dims.cells(),
            self.radius_cells.min(dims.width - 1),
        );
        // Along x, into `scratch`: each row's maximum over the window, as shifted slices
        // (vectorises).
        scratch.clear();
        scratch.extend_from_slice(logits);
        for (src, dst) in logits.chunks_exact(w).zip(scratch.chunks_exact_mut(w)) {
            row_window_max(src, dst, k);
        }
        // The rows holding ego cells again, from a copy with those cells at -inf.
        let mut masked = vec![0.0f32; w];
        for t in 0..dims.horizons {
            for (row, cols) in &self.ego_rows {
                let at = t * cells + row * w;
                let (Some(src), Some(dst)) = (logits.get(at..at + w), scratch.get_mut(at..at + w))
                else {
                    continue;
                };
                masked.copy_from_slice(src);
                for &c in cols {
                    if let Some(v) = masked.get_mut(c).filter(|v| !v.is_nan()) {
                        *v = f32::NEG_INFINITY;
                    }
                }
                dst.copy_from_slice(&masked);
                row_window_max(&masked, dst, k);
            }
        }
        // Along y, into `out`: each row the maximum of the rows within k, within its horizon.
        out.clear();
        out.extend_from_slice(scratch);
        let rows = dims.length;
        let k_rows = self.radius_cells;
        for (src, dst) in scratch.chunks_exact(cells).zip(out.chunks_exact_mut(cells)) {
            for row in 0..rows {
                let lo = row.saturating_sub(k_rows);
                let hi = (row + k_rows).min(rows - 1);
                let dst_row = &mut dst[row * w..(row + 1) * w];
                for r in (lo..=hi).filter(|&r| r != row) {
                    max_into(dst_row, &src[r * w..(r + 1) * w]);
                }
            }
        }
        Ok(())
    }

    /// The largest dilated logit under the footprint posed at waypoint `t` (NaN if any is).
    #[inline]
    pub fn read(&self, dims: &CostDims, dilated: &[f32], t: usize, at: &Waypoint) -> f32 {
        // f32 is exact enough here (the points lie within a few metres of the waypoint) and
        // twice as fast as f64.
        let (s, c) = (at.heading_rad as f32).sin_cos();
        let (s, c) = (f64::from(s), f64::from(c));
        let base = t * dims.cells();
        let mut best = f32::NEG_INFINITY;
        for &[bx, by] in &self.points_m {
            let x = at.x_m + c * bx - s * by;
            let y = at.y_m + s * bx + c * by;
            let v = dilated
                .get(base + dims.clamped_cell(x, y))
                .copied()
                .unwrap_or(f32::NAN);
            best = nan_max(best, v);
        }
        best
    }
}

/// `max(a, b)`, NaN if either is.
#[inline]
fn nan_max(a: f32, b: f32) -> f32 {
    if a.is_nan() || a >= b { a } else { b }
}

/// `dst[c] = max(src[c - k ..= c + k])` within the row, for `dst` holding `src` already.
#[inline]
fn row_window_max(src: &[f32], dst: &mut [f32], k: usize) {
    let w = src.len();
    for d in 1..=k {
        max_into(&mut dst[..w - d], &src[d..]);
        max_into(&mut dst[d..], &src[..w - d]);
    }
}

#[inline]
fn max_into(dst: &mut [f32], src: &[f32]) {
    for (d, &s) in dst.iter_mut().zip(src) {
        *d = nan_max(*d, s);
    }
}
