//! The parameters of the line-fit segmentation, as written in configuration.

use serde::{Deserialize, Serialize};

use crate::GroundError;

/// The most bins (`n_segments * n_bins`) a configuration may ask for; it bounds the
/// scratch memory of a [`GroundSegmenter`](crate::GroundSegmenter).
pub const MAX_BINS: usize = 1 << 24;

/// Line-fit ground segmentation parameters (ALGORITHMS.md §3).
///
/// `Default` gives the values of ALGORITHMS.md §3. Fields left out of a TOML table take
/// their default; unknown fields are an error. Validate with [`GroundConfig::validate`]
/// (the segmenter does it for you).
///
/// All lengths are in the sensor frame (x right, y forward, z up), in metres; "range"
/// is the horizontal distance `sqrt(x^2 + y^2)` from the sensor.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GroundConfig {
    /// Number of angular segments over the full turn.
    pub n_segments: usize,
    /// Number of radial bins per segment, evenly spaced in range over
    /// `[range_min_m, range_max_m]`.
    pub n_bins: usize,
    /// A point is ground if its vertical distance to a fitted line is under this.
    pub max_dist_to_line_m: f64,
    /// Largest absolute slope (metres of height per metre of range) of a ground line.
    pub max_slope: f64,
    /// A gap in range between consecutive line points longer than this makes the line
    /// "long", and the next point must then lie within `max_long_height_m` of the line.
    pub long_threshold_m: f64,
    /// Largest height step across a long gap.
    pub max_long_height_m: f64,
    /// A new line may only start within this height of the current ground height
    /// (initially `-sensor_height_m`, then the end of the last accepted line).
    pub max_start_height_m: f64,
    /// Height of the sensor above the ground: the ground starts at `z = -sensor_height_m`.
    pub sensor_height_m: f64,
    /// A point whose own segment has no line at its range is compared with the lines of
    /// neighbouring segments up to this angle away.
    pub line_search_angle_rad: f64,
    /// Points with a range at or below this are not segmented (labelled not ground).
    pub range_min_m: f64,
    /// Points with a range at or above this are not segmented (labelled not ground).
    pub range_max_m: f64,
    /// Largest absolute residual of a line point from its least-squares line.
    pub max_fit_error_m: f64,
}

impl Default for GroundConfig {
    fn default() -> GroundConfig {
        GroundConfig {
            n_segments: 360,
            n_bins: 120,
            max_dist_to_line_m: 0.1,
            max_slope: 0.4,
            long_threshold_m: 2.0,
            max_long_height_m: 0.2,
            max_start_height_m: 0.4,
            sensor_height_m: crate::DEFAULT_SENSOR_HEIGHT_M,
            line_search_angle_rad: 0.2,
            range_min_m: 0.8,
            range_max_m: 70.4,
            max_fit_error_m: 0.1,
        }
    }
}

impl GroundConfig {
    /// Checks every field; the error names the first field that is wrong.
    pub fn validate(&self) -> Result<(), GroundError> {
        for (field, count) in [("n_segments", self.n_segments), ("n_bins", self.n_bins)] {
            if count == 0 {
                return Err(GroundError::Zero { field });
            }
        }
        let bins = self.n_segments.saturating_mul(self.n_bins);
        if bins > MAX_BINS {
            return Err(GroundError::TooManyBins {
                bins,
                limit: MAX_BINS,
            });
        }
        let positive = [
            ("max_dist_to_line_m", self.max_dist_to_line_m),
            ("max_slope", self.max_slope),
            ("long_threshold_m", self.long_threshold_m),
            ("max_long_height_m", self.max_long_height_m),
            ("max_start_height_m", self.max_start_height_m),
            ("sensor_height_m", self.sensor_height_m),
            ("range_max_m", self.range_max_m),
            ("max_fit_error_m", self.max_fit_error_m),
        ];
        for (field, value) in positive {
            if !(value.is_finite() && value > 0.0) {
                return Err(GroundError::NotPositive { field, value });
            }
        }
        let non_negative = [
            ("line_search_angle_rad", self.line_search_angle_rad),
            ("range_min_m", self.range_min_m),
        ];
        for (field, value) in non_negative {
            if !(value.is_finite() && value >= 0.0) {
                return Err(GroundError::Negative { field, value });
            }
        }
        if self.range_min_m >= self.range_max_m {
            return Err(GroundError::EmptyRange {
                min_m: self.range_min_m,
                max_m: self.range_max_m,
            });
        }
        Ok(())
    }
}
