//! The raycaster-critic (DESIGN.md, "The critic in deployment"): evaluates each forecast
//! online as its future sweeps arrive, and publishes the ground-truth freespace and the
//! paper's metrics (BCE, F1, AP, abs-rel per horizon) as a live, label-free measure of
//! forecast health.
//!
//! - [`online`]: the core without transport ([`OnlineCritic`]): the buffer of recent
//!   sweeps, the forecasts waiting for their futures, and their evaluation with
//!   occ-ground and occ-raycast's [`occ_raycast::evaluate::ForecastEvaluator`].
//! - [`loss`]: the training loss and its gradient w.r.t. the occupancy head, by variant
//!   ([`LossVariant`]: raymax BCE, or the FF baseline's direct freespace BCE), and the FF
//!   variant's evaluation ([`FreespaceEvaluator`]).
//! - [`stage`]: the stage process ([`CriticStage`], flags in [`CriticArgs`]); in train mode
//!   (`--grad-occ`) it sends one `grad_occ` message back per forecast.
//! - [`spool`]: in lock-step, the critic's window and sums on disk (`--state-dir`), so that
//!   a restarted critic continues its predecessor's run exactly.

pub mod loss;
pub mod online;
pub mod spool;
pub mod stage;

pub use loss::{FreespaceEvaluator, Gradient, LossVariant, freespace_bce};
pub use online::{
    CriticConfig, CriticCounters, CriticError, CriticSummary, DEFAULT_MARGIN_SWEEPS,
    DEFAULT_MAX_RAYS, DiscardReason, Evaluation, METRICS_VALUES, OnlineCritic, Outcome, RunState,
    SweepStats, THIN_BEHIND_SWEEPS, Unevaluable, Unevaluated, metrics_row, pose_of, report_row,
};
pub use stage::{CriticArgs, CriticStage, MAX_QUEUE_DEPTH};
