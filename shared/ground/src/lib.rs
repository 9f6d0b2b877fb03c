//! Line-fit ground segmentation (Himmelsbach et al., "Fast segmentation of 3D point
//! clouds for ground vehicles", IV 2010), ALGORITHMS.md §3.
//!
//! Works on raw sensor-frame points (x right, y forward, z up; the ground lies about
//! `sensor_height_m` below the sensor). The points are sorted into polar segments and
//! radial bins; the lowest point of each bin is kept; per segment, 2D lines of height
//! against range are grown bin by bin over those lowest points while they stay straight,
//! flat enough and continuous; a point is ground if its vertical distance to a line of
//! its own segment (or, when its segment has no line at its range, of the nearest
//! neighbouring segment within the search angle that has one) is under the threshold.
//!
//! The line growing follows the widely used implementation of the method,
//! `linefit_ground_segmentation` (Wellhausen), with three documented differences:
//! - the fit error is the largest *absolute* residual in metres (`max_fit_error_m`), where
//!   that implementation compares squared residuals with `max_error_square`;
//! - among several lines that cover a point's range, the nearest counts (that
//!   implementation takes the last one); among the two neighbours at the same angular
//!   step, the nearer line counts (that implementation takes the farther);
//! - its `min_slope` parameter (0 by default) is left out.
//!
//! Points that are NaN or infinite, or outside the range band, are labelled not ground
//! and counted in [`GroundStats`].
//!
//! ```
//! use occ_ground::{GroundConfig, GroundSegmenter};
//! let mut segmenter = GroundSegmenter::new(GroundConfig::default())?;
//! // Flat ground: one point per degree of azimuth and metre of range.
//! let points: Vec<[f32; 3]> = (0..360 * 60)
//!     .map(|i| {
//!         let azimuth_rad = ((i / 60) as f32 + 0.5).to_radians();
//!         let range_m = 1.5 + (i % 60) as f32;
//!         [range_m * azimuth_rad.cos(), range_m * azimuth_rad.sin(), -1.84]
//!     })
//!     .collect();
//! let mut is_ground = Vec::new();
//! let stats = segmenter.segment(&points, &mut is_ground);
//! assert_eq!(is_ground.len(), points.len());
//! assert_eq!(stats.ground_points, points.len());
//! # Ok::<(), occ_ground::GroundError>(())
//! ```

mod config;
mod eval;
mod mounting;
mod segmenter;

pub use config::{GroundConfig, MAX_BINS};
pub use eval::LabelConfusion;
pub use mounting::{
    DEFAULT_SENSOR_HEIGHT_M, INLIER_M, SENSOR_HEIGHT_RANGE_M, TRANSFORM_TOLERANCE_M,
    checked_transform_height_m, estimate_sensor_height_m, plausible_height,
    resolve_sensor_height_m,
};
pub use segmenter::{GroundSegmenter, GroundStats, LINE_RANGE_MARGIN_M, segment_ground};

/// Errors of ground segmentation: configuration and input mistakes.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum GroundError {
    /// A count that must be at least 1 is 0.
    #[error("ground.{field} must be at least 1")]
    Zero {
        /// The configuration field.
        field: &'static str,
    },
    /// A length or ratio that must be finite and positive is not.
    #[error("ground.{field} = {value} must be finite and > 0")]
    NotPositive {
        /// The configuration field.
        field: &'static str,
        /// Its value.
        value: f64,
    },
    /// A value that must be finite and non-negative is not.
    #[error("ground.{field} = {value} must be finite and >= 0")]
    Negative {
        /// The configuration field.
        field: &'static str,
        /// Its value.
        value: f64,
    },
    /// The range band is empty.
    #[error("ground.range_min_m = {min_m} must be below ground.range_max_m = {max_m}")]
    EmptyRange {
        /// `range_min_m`.
        min_m: f64,
        /// `range_max_m`.
        max_m: f64,
    },
    /// `n_segments * n_bins` is too large.
    #[error("ground.n_segments * ground.n_bins = {bins} is above the limit of {limit}")]
    TooManyBins {
        /// The product asked for.
        bins: usize,
        /// [`MAX_BINS`].
        limit: usize,
    },
    /// Two label slices that must have one entry per point differ in length.
    #[error("{what}: {left} labels against {right}")]
    LengthMismatch {
        /// Which comparison.
        what: &'static str,
        /// Length of the first slice.
        left: usize,
        /// Length of the second slice.
        right: usize,
    },
}
