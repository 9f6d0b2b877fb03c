//! The raycaster-critic (DESIGN.md, "The critic in deployment"): evaluates each forecast
//! online as its future sweeps arrive, and publishes the ground-truth freespace and the
//! paper's metrics (BCE, F1, AP, abs-rel per horizon) as a live, label-free measure of
//! forecast health.
//!
//! - [`online`]: the core without transport ([`OnlineCritic`]): the buffer of recent
//!   sweeps, the forecasts waiting for their futures, and their evaluation with
//!   occ-ground and occ-raycast's [`occ_raycast::evaluate::ForecastEvaluator`].
//! - [`stage`]: the stage process ([`CriticStage`], flags in [`CriticArgs`]).

pub mod online;
pub mod stage;

pub use online::{
    CriticConfig, CriticCounters, CriticError, CriticSummary, DEFAULT_MARGIN_SWEEPS, DiscardReason,
    Evaluation, METRICS_VALUES, OnlineCritic, SweepStats, metrics_row, pose_of, report_row,
};
pub use stage::{CriticArgs, CriticStage, grid_edge_spec};
