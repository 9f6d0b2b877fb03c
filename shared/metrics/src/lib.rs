//! The freespace forecasting metrics of the paper (ALGORITHMS.md §5), as plain functions
//! over slices, matching scikit-learn.
//!
//! Freespace is the positive class. A cell's *label* is `true` when the ground truth says
//! it is free; its *score* is the forecast probability that it is free,
//! `1 - P(not free)`. Each metric is computed per sample and forecast time over a
//! selection of cells: the cells traversed by at least one ray of that time's sweep (the
//! *traversed* variant, pass the mask) or every cell (the *all-cells* variant of the
//! published code, pass `None`; there untraversed cells count with whatever label the
//! caller gives them, normally "not free").
//!
//! Conventions, each matching scikit-learn 1.9 (`scripts/make_goldens.py` checks them and
//! records the version in `tests/fixtures/goldens.json`):
//! - **BCE** is `sklearn.metrics.log_loss(labels, scores)` on `float32` scores: each
//!   probability (`score` for a free cell, `1 - score` computed in `f32` for an occupied
//!   one) is clipped to `[eps, 1 - eps]` with `eps = f32::EPSILON` (scikit-learn's
//!   `np.finfo(dtype).eps`), then the mean of `-ln p` is taken (in `f64` here). Scores must
//!   lie in `[0, 1]` (scikit-learn raises otherwise).
//! - **F1** is `sklearn.metrics.f1_score(labels, scores > 0.5)`: a cell is predicted free
//!   when its score is *strictly* above [`F1_THRESHOLD`], as scikit-learn's classifiers'
//!   `predict` does for probabilities. `F1 = 2 tp / (2 tp + fp + fn)`; when that
//!   denominator is 0 (no free cell and none predicted free) it is 0, scikit-learn's
//!   default `zero_division="warn"`.
//! - **AP** is `sklearn.metrics.average_precision_score(labels, scores)`: the sum over the
//!   distinct score values, from the highest down, of `(R_k - R_{k-1}) * P_k`, where `P_k`
//!   and `R_k` are the precision and recall of "predicted free if score >= that value"
//!   (tied scores enter together). With no free cell at all the result is 0, as
//!   scikit-learn's (which warns).
//! - **abs-rel distance** is the mean of `|D - d| / d` over the given rays, `D` the
//!   predicted and `d` the measured distance.
//!
//! Bad input: mismatched lengths are errors; a NaN or infinite score in the selected cells
//! is an error (it signals a broken forecast; skipping it would bias the figures); an empty
//! selection is an error. A ray whose measured distance is not finite or not positive is
//! skipped and counted (as the ray kernels do); a non-finite predicted distance is an error.

mod accumulator;
mod classification;
mod distance;

pub use accumulator::{
    HorizonReport, MeanReport, MetricsAccumulator, MetricsReport, SampleInput, SampleMetrics,
};
pub use classification::{
    BCE_CLIP_EPS, ClassificationMetrics, F1_CURVE_LEN, F1_CURVE_OFFSETS_LOGIT, F1_CURVE_ZERO,
    F1_THRESHOLD, Scratch, average_precision, average_precision_in, binary_cross_entropy,
    classification_metrics, f1_score, f1_threshold_at_offset,
};
pub use distance::{AbsRelDistance, abs_rel_distance};

/// Errors of the metric functions.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MetricsError {
    /// Two slices that must match in length do not.
    #[error("{what}: expected {expected} entries, got {got}")]
    LengthMismatch {
        /// Which slice.
        what: &'static str,
        /// Length it must have (that of the scores, or of the predicted distances).
        expected: usize,
        /// Length it has.
        got: usize,
    },
    /// A selected score is NaN or infinite.
    #[error("score {index} is {value}, not finite")]
    NonFiniteScore {
        /// Index of the cell.
        index: usize,
        /// Its score.
        value: f32,
    },
    /// A selected score is outside `[0, 1]` (BCE needs probabilities).
    #[error("score {index} is {value}, outside [0, 1]")]
    ScoreOutOfRange {
        /// Index of the cell.
        index: usize,
        /// Its score.
        value: f32,
    },
    /// A predicted distance is NaN or infinite.
    #[error("predicted distance {index} is {value} m, not finite")]
    NonFiniteDistance {
        /// Index of the ray.
        index: usize,
        /// Its predicted distance.
        value: f32,
    },
    /// No cell is selected, so the metric is undefined.
    #[error("no cells selected for {what}")]
    Empty {
        /// Which metric.
        what: &'static str,
    },
    /// An accumulator needs at least one horizon.
    #[error("an accumulator needs at least one horizon")]
    ZeroHorizons,
    /// A horizon index is out of range.
    #[error("horizon {horizon} out of range: the accumulator has {horizons}")]
    HorizonOutOfRange {
        /// The index given.
        horizon: usize,
        /// Number of horizons.
        horizons: usize,
    },
    /// Saved sums ([`MetricsAccumulator::from_words`]) are not of the horizons asked for.
    #[error("saved sums of {got} words, expected {expected}")]
    StateSize {
        /// Words for the horizons asked for.
        expected: usize,
        /// Words given.
        got: usize,
    },
}
