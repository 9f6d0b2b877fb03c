//! `occ-scorer`, the trajectory scorer of occ's graph (DESIGN.md; ALGORITHMS.md §6): for every
//! forecast it publishes the best plan.
//!
//! - [`Scorer`]: the core, without transport. [`Scorer::push_pose`] keeps the last
//!   [`POSE_HISTORY`] sweep poses by sweep id ([`train_pose_history`] in train mode); [`Scorer::ego_state`] estimates speed and
//!   curvature at a forecast's present sweep by finite differences over up to [`EGO_POSES`]
//!   poses (fallback at the first sweep: a stationary ego); [`Scorer::plan`] draws candidates
//!   (the seeded sampler, [`DEFAULT_CANDIDATES`] per frame, or a data-driven [`occ_plan::Bank`])
//!   with the per-frame seed [`frame_seed`]`(seed, sweep_id)`, scores them on the forecast's
//!   heads (`clamp(residual + 200 σ(logit), ±1000)` summed over the waypoints' cells; IL: the
//!   clamped residual alone, [`PlanCost`]) plus the tie-breaking prior toward keeping the
//!   current speed and curvature ([`occ_plan::Prior`], `--prior-weight`) and returns the
//!   argmin.
//! - Training (ALGORITHMS.md §6, the planning half of the multi-task loss): [`Scorer::expert`]
//!   gives the expert trajectory of a forecast (the logged future poses at the horizons, up to
//!   3 s ahead, in the present sensor frame) or says it must wait or never comes;
//!   [`Scorer::grad_cost`] computes the max-margin loss with the L2 margin over the plan's own
//!   candidates, with the planner's prior, and writes d(loss)/d(residual cost) `[T_out, L, W]`
//!   densely; a frame whose expert leaves the grid has no loss.
//! - [`ScorerStage`]: the stage process (`--forecast`, `--sweep`, `--plan`, `--bank`,
//!   `--candidates`, `--seed`, `--prior-weight`, `--variant`, `--profile`, `--max-points`,
//!   `--subscribers`, `--queue-depth`;
//!   train mode: `--grad-cost`, `--lead-sweeps`).
//!
//! Frame of the plan: occ-plan's reference frame, the sensor frame of the forecast's present
//! sweep: x right, y forward (metres); heading the yaw about +z, 0 facing +y (forward), positive
//! turning left (radians, in (-π, π]). Plan payload: f32 `[T_out, 3]`, rows (x_m, y_m,
//! heading_rad) at the grid's horizons (0, 0.5, ..., 3 s).

mod scorer;
pub mod stage;

pub use scorer::{
    CandidateSource, DEFAULT_CANDIDATES, EGO_POSES, EgoEstimate, EgoSource, Expert,
    MAX_POSE_SPAN_NS, NoExpert, PLAN_VALUES, POSE_HISTORY, PlanCost, PlanLoss, PlanOut, Scorer,
    ScorerConfig, ScorerError, frame_seed, train_pose_history,
};
pub use stage::{ScorerArgs, ScorerStage};

#[cfg(test)]
mod tests;
