//! The planner of the method (ALGORITHMS.md §6, §7), as plain functions over slices.
//!
//! - [`Sampler`] / [`sample_candidates`]: lines, circles and clothoids (own [`fresnel`]),
//!   seeded, at the grid's horizons or the 61 fine stamps ([`fine_stamps_s`]).
//! - [`Bank`]: data-driven candidates bucketed by speed and yaw rate ([`build_bank`]).
//! - [`ego_state_from_poses`], [`ego_state_at`], [`expert_trajectory`]: ego state and
//!   expert waypoints from logged `world_from_sensor` poses.
//! - [`cost_map`], [`score_candidates`], [`plan`]: `c = clamp(residual + 200 σ(x), ±1000)`
//!   summed at the waypoint cells, plus the tie-breaking [`Prior`] toward keeping the
//!   current speed and curvature; argmin with ties to the lowest index. [`FootprintReach`]
//!   reads the occupancy term under the ego's footprint instead of one cell (occ's option).
//! - [`max_margin_loss`] with the L2 or freespace-guided [`Margin`], its sparse gradient
//!   and the chain rule into both heads ([`cost_backward_sparse`]).
//! - [`PlanningMetrics`]: L2, point and box collision at 1, 2, 3 s.
//! - [`mod@bench`]: the `occ bench plan` measurement.
//!
//! Frames and conventions: waypoints are in the reference frame (the sensor frame at
//! t = 0; x right, y forward); a heading is the yaw about +z with 0 facing +y and
//! positive turning left; curvature is positive for left turns. Tensors are `[T, L, W]`
//! row-major as the grid lays them out.

mod bank;
pub mod bench;
mod cost;
mod ego;
mod error;
mod fresnel;
mod loss;
mod metrics;
mod reach;
mod rng;
mod sampler;
mod trajectory;

pub use bank::{BANK_VERSION, Bank, BankConfig, Bucket, build_bank, build_bank_with};
pub use cost::{
    COST_CLAMP, CostDims, CostSource, OCCUPANCY_WEIGHT, PRIOR_WEIGHT_PER_M, Plan, Prior, argmin,
    cell_cost, cell_cost_grad, cost_map, plan, score_candidates, sigmoid, trajectory_cost,
};
pub use ego::{
    EgoState, MAX_CURVATURE_PER_M, MAX_POSE_SPAN_NS, MAX_SLIP_RAD, STOPPED_SPEED_MPS, ego_state_at,
    ego_state_from_poses, expert_trajectory,
};
pub use error::PlanError;
pub use fresnel::fresnel;
pub use loss::{
    FREESPACE_MARGIN, FreeMask, Margin, MaxMarginLoss, cost_backward_dense, cost_backward_sparse,
    max_margin_loss,
};
pub use metrics::{
    Footprint, PlanningMeans, PlanningMetrics, PlanningReport, SampleOutcome, box_collides,
    boxes_in_reference, point_collides, quad_contains, quads_overlap,
};
pub use reach::{FootprintReach, MAX_REACH_POINTS};
pub use rng::{SplitMix64, frame_seed};
pub use sampler::{
    ACCEL_WINDOW_MPS2, CIRCLE_LATERAL_ACCEL_MPS2, CLOTHOID_JERK_MPS3, CandidateSpec,
    PRIOR_ACCEL_LIMIT_MPS2, PriorModel, SPEED_WINDOW_MPS, Sampler, SamplerConfig, Shape,
    constant_accel_spec, constant_state_spec, constant_state_trajectory, evaluate_specs,
    prior_spec, prior_trajectory, sample_candidates, sample_specs,
};
pub use trajectory::{
    Candidates, FINE_STEP_S, Trajectory, Waypoint, check_finite, fine_stamps_s, horizon_stamps_s,
    wrap_angle_rad,
};

#[cfg(test)]
mod tests;
