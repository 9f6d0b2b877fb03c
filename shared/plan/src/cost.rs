//! Cost maps and candidate scoring (ALGORITHMS.md §6).
//!
//! A cost map is `[T, L, W]` f32, row-major (L rows along y, W columns along x), with
//! `c = clamp(residual + 200 · sigmoid(x), -1000, 1000)`. A waypoint's cell is the cell
//! containing it, `floor((p - min) / cell)`, clamped to the grid (a waypoint off the grid
//! reads the nearest border cell). A candidate's cost is the sum over its T waypoints of
//! `c[t, cell(waypoint_t)]`, accumulated in f64, plus the tie-breaking [`Prior`] when one
//! is given. The plan is the argmin; ties go to the lowest index, and a NaN cost is never
//! chosen.
//!
//! **The prior** breaks ties toward the ego keeping its speed and curvature: each waypoint
//! adds `weight · |w[t] - w_prior[t]|₂`, where `w_prior` is the prior's trajectory
//! ([`crate::prior_spec`]: by default [`crate::constant_state_spec`], or keeping the
//! acceleration too; the sampler's candidate 0). It does not depend on the
//! network, so it adds nothing to the gradient; the max-margin loss adds the same term to
//! the expert's and the candidates' costs, so the loss and the planner rank alike. With a
//! flat cost map the plan is the prior itself.

use occ_geom::Grid;

use crate::{Candidates, FootprintReach, PlanError, Waypoint};

/// Weight of the occupancy term.
pub const OCCUPANCY_WEIGHT: f32 = 200.0;
/// Costs are clamped to ±this.
pub const COST_CLAMP: f32 = 1000.0;

/// The prior's default weight, cost per metre per waypoint: 5 % of the occupancy term's
/// range (200) for a metre of deviation, so a certainly occupied cell still outweighs 20 m
/// of it. Chosen on the validation logs among 0, 0.3, 1, 3, 6, 10, 15 and 30 (RESULTS.md,
/// "The planner's prior weight").
pub const PRIOR_WEIGHT_PER_M: f64 = 10.0;

/// The tie-breaking prior of a frame.
#[derive(Debug, Clone, Copy)]
pub struct Prior<'a> {
    /// One waypoint per horizon: the constant-speed-and-curvature trajectory.
    pub reference: &'a [Waypoint],
    /// Cost per metre of distance from the reference, per waypoint (>= 0).
    pub weight_per_m: f64,
}

impl Prior<'_> {
    /// The prior's cost of waypoint `t` at `w` (0 past the reference's end).
    #[inline]
    pub fn at(&self, t: usize, w: &Waypoint) -> f64 {
        self.reference
            .get(t)
            .map_or(0.0, |r| self.weight_per_m * w.distance_m(r))
    }

    /// The prior's cost of a whole trajectory.
    pub fn trajectory(&self, wps: &[Waypoint]) -> f64 {
        wps.iter().enumerate().map(|(t, w)| self.at(t, w)).sum()
    }

    pub(crate) fn check(&self, horizons: usize) -> Result<(), PlanError> {
        if self.reference.len() != horizons {
            return Err(PlanError::ShapeMismatch {
                what: "prior waypoints",
                expected: horizons,
                got: self.reference.len(),
            });
        }
        if !(self.weight_per_m.is_finite() && self.weight_per_m >= 0.0) {
            return Err(PlanError::InvalidConfig {
                field: "prior weight",
                value: self.weight_per_m,
                reason: "must be finite and >= 0",
            });
        }
        crate::check_finite("prior waypoints", self.reference)
    }
}

/// Logistic function, in f32.
#[inline]
pub fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

/// One cell's cost from the two heads.
#[inline]
pub fn cell_cost(residual: f32, logit: f32) -> f32 {
    (residual + OCCUPANCY_WEIGHT * sigmoid(logit)).clamp(-COST_CLAMP, COST_CLAMP)
}

/// One cell's cost from the residual head alone (IL).
#[inline]
pub fn residual_cost(residual: f32) -> f32 {
    residual.clamp(-COST_CLAMP, COST_CLAMP)
}

/// `d cost / d residual` and `d cost / d logit` at one cell: `(1, 200 σ (1 - σ))` inside
/// the clamp, `(0, 0)` where the unclamped cost lies strictly outside ±1000.
#[inline]
pub fn cell_cost_grad(residual: f32, logit: f32) -> (f32, f32) {
    let s = sigmoid(logit);
    let raw = residual + OCCUPANCY_WEIGHT * s;
    if raw.abs() > COST_CLAMP {
        (0.0, 0.0)
    } else {
        (1.0, OCCUPANCY_WEIGHT * s * (1.0 - s))
    }
}

/// The shape `[T, L, W]` of cost tensors over a grid.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CostDims {
    /// Horizons T.
    pub horizons: usize,
    /// Rows L (along y).
    pub length: usize,
    /// Columns W (along x).
    pub width: usize,
    x_min_m: f64,
    y_min_m: f64,
    inv_cell_per_m: f64,
}

impl CostDims {
    /// The forecast shape of `grid`.
    pub fn of(grid: &Grid) -> Self {
        let c = grid.config();
        Self {
            horizons: grid.horizons(),
            length: grid.length,
            width: grid.width,
            x_min_m: c.x_min_m,
            y_min_m: c.y_min_m,
            inv_cell_per_m: 1.0 / c.cell_m,
        }
    }

    /// Cells per horizon, `L * W`.
    pub fn cells(&self) -> usize {
        self.length * self.width
    }

    /// Elements of a `[T, L, W]` tensor.
    pub fn len(&self) -> usize {
        self.horizons * self.cells()
    }

    /// Whether the tensor would be empty.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Checks a tensor's length.
    pub fn check(&self, what: &'static str, len: usize) -> Result<(), PlanError> {
        if len == self.len() {
            Ok(())
        } else {
            Err(PlanError::ShapeMismatch {
                what,
                expected: self.len(),
                got: len,
            })
        }
    }

    /// Index within one horizon (`row * W + col`) of the cell holding the point,
    /// clamped to the grid. NaN lands in cell (0, 0) (callers check finiteness).
    #[inline]
    pub fn clamped_cell(&self, x_m: f64, y_m: f64) -> usize {
        let col = floor_index((x_m - self.x_min_m) * self.inv_cell_per_m);
        let row = floor_index((y_m - self.y_min_m) * self.inv_cell_per_m);
        let col = col.min(self.width - 1);
        let row = row.min(self.length - 1);
        row * self.width + col
    }

    /// Like [`CostDims::clamped_cell`], but `None` off the grid.
    #[inline]
    pub fn cell_in_grid(&self, x_m: f64, y_m: f64) -> Option<usize> {
        let col = ((x_m - self.x_min_m) * self.inv_cell_per_m).floor();
        let row = ((y_m - self.y_min_m) * self.inv_cell_per_m).floor();
        if col >= 0.0 && col < self.width as f64 && row >= 0.0 && row < self.length as f64 {
            Some(row as usize * self.width + col as usize)
        } else {
            None
        }
    }

    /// Flat `[T, L, W]` index of waypoint `t`'s clamped cell.
    #[inline]
    pub fn waypoint_index(&self, t: usize, w: &Waypoint) -> usize {
        t * self.cells() + self.clamped_cell(w.x_m, w.y_m)
    }

    fn check_candidates(&self, candidates: &Candidates) -> Result<(), PlanError> {
        if candidates.stamps() != self.horizons {
            return Err(PlanError::ShapeMismatch {
                what: "candidate waypoints per horizon",
                expected: self.horizons,
                got: candidates.stamps(),
            });
        }
        Ok(())
    }
}

/// `floor(v)` as an index: 0 for negative values and NaN, saturating above. Inline, where
/// `f64::floor` is a libm call on the baseline x86-64 target (no SSE4.1), which cost the
/// scoring loop a tenth of its time.
#[inline]
fn floor_index(v: f64) -> usize {
    // `as` truncates toward zero and saturates (NaN gives 0); below zero every value maps
    // to 0 either way, so truncation is the floor here.
    if v > 0.0 { v as usize } else { 0 }
}

/// Where costs come from: a precomputed map, or the two network heads evaluated only
/// at the cells the candidates touch (14 k cells for 2000 candidates, instead of the
/// whole `[T, L, W]` map).
#[derive(Debug, Clone, Copy)]
pub enum CostSource<'a> {
    /// A `[T, L, W]` cost map, already clamped.
    Map(&'a [f32]),
    /// The residual-cost head alone, `[T, L, W]` (clamped to ±1000): the imitation-learning
    /// baseline's learned cost.
    Residual(&'a [f32]),
    /// The residual-cost and occupancy-logit heads, both `[T, L, W]`.
    Heads {
        /// Residual cost.
        residual: &'a [f32],
        /// Occupancy (or raymaxed freespace) logits.
        logits: &'a [f32],
    },
    /// The residual at the waypoint's cell and the occupancy read under the ego's footprint
    /// ([`FootprintReach`]): occ's footprint cost.
    Footprint {
        /// Residual cost, `[T, L, W]`.
        residual: &'a [f32],
        /// Occupancy logits dilated by [`FootprintReach::dilate`], `[T, L, W]`.
        dilated: &'a [f32],
        /// How the footprint is read.
        reach: &'a FootprintReach,
    },
}

impl CostSource<'_> {
    /// Checks the tensors against the grid.
    pub fn check(&self, dims: &CostDims) -> Result<(), PlanError> {
        match self {
            CostSource::Map(m) => dims.check("cost map", m.len()),
            CostSource::Residual(r) => dims.check("residual cost", r.len()),
            CostSource::Heads { residual, logits } => {
                dims.check("residual cost", residual.len())?;
                dims.check("occupancy logits", logits.len())
            }
            CostSource::Footprint {
                residual, dilated, ..
            } => {
                dims.check("residual cost", residual.len())?;
                dims.check("dilated occupancy logits", dilated.len())
            }
        }
    }

    /// The cost of waypoint `t` at `w`: the cell's for the one-cell sources, the
    /// footprint's for [`CostSource::Footprint`] (which the shape check made in range).
    #[inline]
    pub fn at_waypoint(&self, dims: &CostDims, t: usize, w: &Waypoint) -> f32 {
        match self {
            CostSource::Footprint {
                residual,
                dilated,
                reach,
            } => {
                let r = residual
                    .get(dims.waypoint_index(t, w))
                    .copied()
                    .unwrap_or(f32::NAN);
                cell_cost(r, reach.read(dims, dilated, t, w))
            }
            _ => self.at(dims.waypoint_index(t, w)),
        }
    }

    /// `d cost / d residual` at waypoint `t` at `w`: 1 inside the clamp, 0 outside.
    pub fn residual_grad_at(&self, dims: &CostDims, t: usize, w: &Waypoint) -> f32 {
        let i = dims.waypoint_index(t, w);
        match self {
            CostSource::Map(_) => 0.0,
            CostSource::Residual(r) => match r.get(i) {
                Some(v) if v.abs() <= COST_CLAMP => 1.0,
                _ => 0.0,
            },
            CostSource::Heads { residual, logits } => match (residual.get(i), logits.get(i)) {
                (Some(&r), Some(&x)) => cell_cost_grad(r, x).0,
                _ => 0.0,
            },
            CostSource::Footprint {
                residual,
                dilated,
                reach,
            } => match residual.get(i) {
                Some(&r) => cell_cost_grad(r, reach.read(dims, dilated, t, w)).0,
                None => 0.0,
            },
        }
    }

    /// The cost at a flat index (which must be in range: callers check the shape).
    #[inline]
    pub fn at(&self, index: usize) -> f32 {
        match self {
            CostSource::Map(m) => m.get(index).copied().unwrap_or(f32::NAN),
            CostSource::Residual(r) => r.get(index).map_or(f32::NAN, |&v| residual_cost(v)),
            CostSource::Heads { residual, logits } => {
                match (residual.get(index), logits.get(index)) {
                    (Some(&r), Some(&x)) => cell_cost(r, x),
                    _ => f32::NAN,
                }
            }
            // One cell stands for the footprint centred on it: its dilated logit.
            CostSource::Footprint {
                residual, dilated, ..
            } => match (residual.get(index), dilated.get(index)) {
                (Some(&r), Some(&x)) => cell_cost(r, x),
                _ => f32::NAN,
            },
        }
    }
}

/// Fills `out` (`[T, L, W]`) with `clamp(residual + 200 sigmoid(logits), ±1000)`.
pub fn cost_map(
    grid: &Grid,
    residual: &[f32],
    logits: &[f32],
    out: &mut [f32],
) -> Result<(), PlanError> {
    let dims = CostDims::of(grid);
    dims.check("residual cost", residual.len())?;
    dims.check("occupancy logits", logits.len())?;
    dims.check("cost map output", out.len())?;
    for ((o, &r), &x) in out.iter_mut().zip(residual).zip(logits) {
        *o = cell_cost(r, x);
    }
    Ok(())
}

/// Scores every candidate into `out` (resized to the number of candidates), adding the
/// prior's cost when one is given.
pub fn score_candidates(
    grid: &Grid,
    costs: CostSource<'_>,
    candidates: &Candidates,
    prior: Option<Prior<'_>>,
    out: &mut Vec<f64>,
) -> Result<(), PlanError> {
    let dims = CostDims::of(grid);
    costs.check(&dims)?;
    dims.check_candidates(candidates)?;
    if let Some(p) = &prior {
        p.check(dims.horizons)?;
    }
    out.clear();
    out.reserve(candidates.len());
    match costs {
        // Monomorphic loops for the sources: the match stays out of the inner loop.
        CostSource::Map(map) => {
            out.extend(
                candidates
                    .iter()
                    .map(|c| candidate_cost(&dims, c, prior, |i| map[i])),
            );
        }
        CostSource::Residual(residual) => {
            out.extend(
                candidates
                    .iter()
                    .map(|c| candidate_cost(&dims, c, prior, |i| residual_cost(residual[i]))),
            );
        }
        CostSource::Heads { residual, logits } => {
            out.extend(
                candidates.iter().map(|c| {
                    candidate_cost(&dims, c, prior, |i| cell_cost(residual[i], logits[i]))
                }),
            );
        }
        CostSource::Footprint { .. } => {
            out.extend(candidates.iter().map(|wps| {
                let map: f64 = wps
                    .iter()
                    .enumerate()
                    .map(|(t, w)| f64::from(costs.at_waypoint(&dims, t, w)))
                    .sum();
                map + prior.map_or(0.0, |p| p.trajectory(wps))
            }));
        }
    }
    Ok(())
}

#[inline]
fn candidate_cost(
    dims: &CostDims,
    wps: &[Waypoint],
    prior: Option<Prior<'_>>,
    cost: impl Fn(usize) -> f32,
) -> f64 {
    // Indices are in range: `waypoint_index` clamps to the grid and `t < T`.
    let map: f64 = wps
        .iter()
        .enumerate()
        .map(|(t, w)| f64::from(cost(dims.waypoint_index(t, w))))
        .sum();
    map + prior.map_or(0.0, |p| p.trajectory(wps))
}

/// The cost of one trajectory (for example the expert's) under `costs`.
pub fn trajectory_cost(
    grid: &Grid,
    costs: CostSource<'_>,
    trajectory: &[Waypoint],
) -> Result<f64, PlanError> {
    let dims = CostDims::of(grid);
    costs.check(&dims)?;
    if trajectory.len() != dims.horizons {
        return Err(PlanError::ShapeMismatch {
            what: "trajectory waypoints",
            expected: dims.horizons,
            got: trajectory.len(),
        });
    }
    Ok(trajectory
        .iter()
        .enumerate()
        .map(|(t, w)| f64::from(costs.at_waypoint(&dims, t, w)))
        .sum())
}

/// The chosen candidate.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Plan {
    /// Index into the candidates.
    pub index: usize,
    /// Its cost.
    pub cost: f64,
}

/// Argmin of candidate costs: the lowest index among equal minima; NaN never wins.
pub fn argmin(costs: &[f64]) -> Result<Plan, PlanError> {
    if costs.is_empty() {
        return Err(PlanError::NoCandidates);
    }
    let mut best: Option<Plan> = None;
    for (index, &cost) in costs.iter().enumerate() {
        if cost.is_nan() {
            continue;
        }
        match best {
            Some(b) if b.cost <= cost => {}
            _ => best = Some(Plan { index, cost }),
        }
    }
    best.ok_or(PlanError::NoFiniteCost {
        candidates: costs.len(),
    })
}

/// Scores the candidates (with the prior, if any) and returns the argmin; `scratch` holds
/// the costs afterwards.
pub fn plan(
    grid: &Grid,
    costs: CostSource<'_>,
    candidates: &Candidates,
    prior: Option<Prior<'_>>,
    scratch: &mut Vec<f64>,
) -> Result<Plan, PlanError> {
    score_candidates(grid, costs, candidates, prior, scratch)?;
    argmin(scratch)
}
