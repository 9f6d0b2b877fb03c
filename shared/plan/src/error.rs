//! The crate's error type.

use std::path::PathBuf;

/// Why a planning function refused its input.
#[derive(Debug, thiserror::Error)]
pub enum PlanError {
    /// A slice or tensor has the wrong number of elements for the grid or the candidates.
    #[error("{what}: expected {expected} elements, got {got}")]
    ShapeMismatch {
        /// Which input.
        what: &'static str,
        /// Elements the grid or the other inputs call for.
        expected: usize,
        /// Elements given.
        got: usize,
    },
    /// A value that must be finite is NaN or infinite.
    #[error("{what}[{index}] is not finite")]
    NonFinite {
        /// Which input.
        what: &'static str,
        /// Index of the first offending element (waypoint, candidate, ...).
        index: usize,
    },
    /// A pose holds NaN or infinite values.
    #[error("pose at {t_ns} ns is not finite")]
    NonFinitePose {
        /// Time of the pose.
        t_ns: i64,
    },
    /// No pose is available at a time the computation needs.
    #[error("no pose at {t_ns} ns")]
    MissingPose {
        /// The time asked for.
        t_ns: i64,
    },
    /// Pose samples must be given in strictly increasing time order.
    #[error("pose times must increase strictly, got {earlier_ns} ns then {later_ns} ns")]
    TimesNotIncreasing {
        /// The earlier sample's time.
        earlier_ns: i64,
        /// The next sample's time.
        later_ns: i64,
    },
    /// Too few pose samples for a finite difference.
    #[error("need at least {needed} pose samples, got {got}")]
    TooFewPoses {
        /// Samples needed.
        needed: usize,
        /// Samples given.
        got: usize,
    },
    /// A configuration value is out of range.
    #[error("{field} = {value} is invalid: {reason}")]
    InvalidConfig {
        /// The offending field.
        field: &'static str,
        /// Its value.
        value: f64,
        /// What it must be.
        reason: &'static str,
    },
    /// There are no candidates to choose from.
    #[error("no candidates")]
    NoCandidates,
    /// Every candidate's cost is NaN.
    #[error("all {candidates} candidate costs are NaN")]
    NoFiniteCost {
        /// Candidates scored.
        candidates: usize,
    },
    /// No bucket of the bank has enough members.
    #[error("no bank bucket has at least {min_members} trajectories (largest: {largest})")]
    NoBucket {
        /// Members a bucket needs to be used.
        min_members: usize,
        /// Members of the largest bucket.
        largest: usize,
    },
    /// Reading or writing a file failed.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        #[source]
        source: std::io::Error,
    },
    /// A bank file is not valid JSON of the expected shape.
    #[error("{}: {source}", path.display())]
    Json {
        /// The file.
        path: PathBuf,
        /// The parser's error.
        #[source]
        source: serde_json::Error,
    },
}
