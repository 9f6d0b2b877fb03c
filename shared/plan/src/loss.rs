//! The max-margin planning loss and its gradients (ALGORITHMS.md §6).
//!
//! Per sample: `L = max_k Σ_t relu(C_e[t] - C_k[t] + m_k[t])` where `C_e[t]` is the cost
//! map at the expert's waypoint cell t, `C_k[t]` at candidate k's, and the margin
//! `m_k[t] = |w_k[t] - w_e[t]|₂ (+ 200 if w_k[t] is not in observed future freespace,
//! for the freespace-guided variant; a waypoint off the grid counts as not observed
//! free)`. The max goes to the lowest index among ties. With the planner's tie-breaking
//! [`Prior`], `C` at waypoint t is the cost map's value plus the prior's
//! `weight · |w[t] - w_prior[t]|₂`, for the expert and the candidates alike, so the loss
//! ranks candidates as the planner does; the prior is constant in the network's outputs and
//! changes only which candidate is the maximiser.
//!
//! `dL/dc` is sparse: for each t whose term of the maximising candidate is positive,
//! +1 at the expert's cell and -1 at the candidate's cell (both at horizon t). At a
//! relu kink (term exactly 0) the sub-gradient 0 is taken. Through the cost map,
//! `dc/d residual = 1` and `dc/dx = 200 σ(x)(1 - σ(x))` inside the clamp, 0 outside.

use occ_geom::Grid;

use crate::cost::{CostDims, cell_cost_grad};
use crate::{Candidates, CostSource, PlanError, Prior, Waypoint, check_finite};

/// Extra margin where a candidate waypoint is not in observed freespace.
pub const FREESPACE_MARGIN: f64 = 200.0;

/// Which cells were observed free at each horizon, `[T, L, W]`.
#[derive(Debug, Clone, Copy)]
pub enum FreeMask<'a> {
    /// `true` = free.
    Bool(&'a [bool]),
    /// Ground-truth freespace as the critic writes it: -1 free, 0 unknown, 1 occupied.
    GtFreespace(&'a [i8]),
}

impl FreeMask<'_> {
    fn len(&self) -> usize {
        match self {
            FreeMask::Bool(m) => m.len(),
            FreeMask::GtFreespace(m) => m.len(),
        }
    }

    fn is_free(&self, index: usize) -> bool {
        match self {
            FreeMask::Bool(m) => m.get(index).copied().unwrap_or(false),
            FreeMask::GtFreespace(m) => m.get(index).is_some_and(|&v| v == -1),
        }
    }
}

/// The margin of the loss.
#[derive(Debug, Clone, Copy)]
pub enum Margin<'a> {
    /// L2 distance of the waypoints only (the imitation-learning baseline, IL).
    L2,
    /// L2 plus 200 where the candidate's waypoint is not in observed future freespace.
    FreespaceGuided(FreeMask<'a>),
}

/// One sample's loss, with what its gradient needs.
#[derive(Debug, Clone, PartialEq)]
pub struct MaxMarginLoss {
    /// The loss value (≥ 0).
    pub loss: f64,
    /// Index of the candidate attaining the max (lowest among ties).
    pub argmax: usize,
    /// Per horizon: the maximiser's term `relu(C_e - C_k + m)`.
    pub terms: Vec<f64>,
    /// Per horizon: flat `[T, L, W]` index of the expert's cell.
    pub expert_cells: Vec<usize>,
    /// Per horizon: flat `[T, L, W]` index of the maximiser's cell.
    pub candidate_cells: Vec<usize>,
}

impl MaxMarginLoss {
    /// The sparse gradient `dL/dc` scaled by `scale` (for a batch mean, `1 / B`), as
    /// `(flat index, value)` pairs: per violated horizon `(expert cell, +scale)` then
    /// `(candidate cell, -scale)`. Equal cells are listed twice and cancel when summed.
    pub fn grad_costs_sparse(&self, scale: f32) -> Vec<(usize, f32)> {
        let mut out = Vec::with_capacity(2 * self.terms.len());
        for ((term, &e), &k) in self
            .terms
            .iter()
            .zip(&self.expert_cells)
            .zip(&self.candidate_cells)
        {
            if *term > 0.0 {
                out.push((e, scale));
                out.push((k, -scale));
            }
        }
        out
    }

    /// Adds `scale · dL/dc` into a dense `[T, L, W]` gradient.
    pub fn accumulate_grad_costs(
        &self,
        grid: &Grid,
        scale: f32,
        grad_costs: &mut [f32],
    ) -> Result<(), PlanError> {
        CostDims::of(grid).check("cost-map gradient", grad_costs.len())?;
        for (i, g) in self.grad_costs_sparse(scale) {
            if let Some(v) = grad_costs.get_mut(i) {
                *v += g;
            }
        }
        Ok(())
    }
}

/// The max-margin loss of one sample, with the planner's prior when one is given.
///
/// `expert` has one waypoint per horizon; the candidates' stamps must be the grid's
/// horizons. NaN waypoints are errors; NaN costs propagate into the loss.
pub fn max_margin_loss(
    grid: &Grid,
    costs: CostSource<'_>,
    expert: &[Waypoint],
    candidates: &Candidates,
    margin: Margin<'_>,
    prior: Option<Prior<'_>>,
) -> Result<MaxMarginLoss, PlanError> {
    let dims = CostDims::of(grid);
    costs.check(&dims)?;
    if expert.len() != dims.horizons {
        return Err(PlanError::ShapeMismatch {
            what: "expert waypoints",
            expected: dims.horizons,
            got: expert.len(),
        });
    }
    if candidates.stamps() != dims.horizons {
        return Err(PlanError::ShapeMismatch {
            what: "candidate waypoints per horizon",
            expected: dims.horizons,
            got: candidates.stamps(),
        });
    }
    if candidates.is_empty() {
        return Err(PlanError::NoCandidates);
    }
    check_finite("expert waypoints", expert)?;
    if let Some(p) = &prior {
        p.check(dims.horizons)?;
    }
    if let Some(i) = candidates.waypoints().iter().position(|w| !w.is_finite()) {
        return Err(PlanError::NonFinite {
            what: "candidate waypoints",
            index: i / dims.horizons,
        });
    }
    if let Margin::FreespaceGuided(mask) = margin {
        dims.check("freespace mask", mask.len())?;
    }
    let cells = dims.cells();
    let expert_cells: Vec<usize> = expert
        .iter()
        .enumerate()
        .map(|(t, w)| dims.waypoint_index(t, w))
        .collect();
    let prior_at = |t: usize, w: &Waypoint| prior.map_or(0.0, |p| p.at(t, w));
    let expert_costs: Vec<f64> = expert_cells
        .iter()
        .zip(expert)
        .enumerate()
        .map(|(t, (_, w))| f64::from(costs.at_waypoint(&dims, t, w)) + prior_at(t, w))
        .collect();

    let term = |t: usize, w: &Waypoint, e: &Waypoint| -> (f64, usize) {
        let idx = dims.waypoint_index(t, w);
        let mut m = w.distance_m(e);
        if let Margin::FreespaceGuided(mask) = margin {
            let free = dims
                .cell_in_grid(w.x_m, w.y_m)
                .is_some_and(|c| mask.is_free(t * cells + c));
            if !free {
                m += FREESPACE_MARGIN;
            }
        }
        let v = expert_costs.get(t).copied().unwrap_or(f64::NAN)
            - f64::from(costs.at_waypoint(&dims, t, w))
            - prior_at(t, w)
            + m;
        (v.max(0.0), idx)
    };

    let mut best = (f64::NEG_INFINITY, 0usize);
    for (k, cand) in candidates.iter().enumerate() {
        let total: f64 = cand
            .iter()
            .zip(expert)
            .enumerate()
            .map(|(t, (w, e))| term(t, w, e).0)
            .sum();
        // Strictly greater: ties keep the lowest index; NaN never replaces.
        if total > best.0 {
            best = (total, k);
        }
    }
    let argmax = best.1;
    let cand = candidates.get(argmax).ok_or(PlanError::NoCandidates)?;
    let (terms, candidate_cells): (Vec<f64>, Vec<usize>) = cand
        .iter()
        .zip(expert)
        .enumerate()
        .map(|(t, (w, e))| term(t, w, e))
        .unzip();
    Ok(MaxMarginLoss {
        loss: terms.iter().sum(),
        argmax,
        terms,
        expert_cells,
        candidate_cells,
    })
}

/// Chain rule through `c = clamp(residual + 200 σ(x))` for a sparse `dL/dc`: adds
/// `g · dc/d residual` into `grad_residual` and `g · dc/dx` into `grad_logits`.
pub fn cost_backward_sparse(
    grid: &Grid,
    residual: &[f32],
    logits: &[f32],
    grad_costs: &[(usize, f32)],
    grad_residual: &mut [f32],
    grad_logits: &mut [f32],
) -> Result<(), PlanError> {
    let dims = CostDims::of(grid);
    dims.check("residual cost", residual.len())?;
    dims.check("occupancy logits", logits.len())?;
    dims.check("residual gradient", grad_residual.len())?;
    dims.check("logit gradient", grad_logits.len())?;
    for &(i, g) in grad_costs {
        let (Some(&r), Some(&x)) = (residual.get(i), logits.get(i)) else {
            return Err(PlanError::ShapeMismatch {
                what: "sparse gradient index",
                expected: dims.len(),
                got: i,
            });
        };
        let (dr, dx) = cell_cost_grad(r, x);
        if let Some(v) = grad_residual.get_mut(i) {
            *v += g * dr;
        }
        if let Some(v) = grad_logits.get_mut(i) {
            *v += g * dx;
        }
    }
    Ok(())
}

/// Chain rule through the cost map for a dense `dL/dc` (`[T, L, W]`), accumulating.
pub fn cost_backward_dense(
    grid: &Grid,
    residual: &[f32],
    logits: &[f32],
    grad_costs: &[f32],
    grad_residual: &mut [f32],
    grad_logits: &mut [f32],
) -> Result<(), PlanError> {
    let dims = CostDims::of(grid);
    dims.check("residual cost", residual.len())?;
    dims.check("occupancy logits", logits.len())?;
    dims.check("cost-map gradient", grad_costs.len())?;
    dims.check("residual gradient", grad_residual.len())?;
    dims.check("logit gradient", grad_logits.len())?;
    for ((((&r, &x), &g), gr), gx) in residual
        .iter()
        .zip(logits)
        .zip(grad_costs)
        .zip(grad_residual.iter_mut())
        .zip(grad_logits.iter_mut())
    {
        if g != 0.0 {
            let (dr, dx) = cell_cost_grad(r, x);
            *gr += g * dr;
            *gx += g * dx;
        }
    }
    Ok(())
}
