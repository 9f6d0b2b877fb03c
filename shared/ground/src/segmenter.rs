//! The segmenter: binning, line growing per segment, and point labelling.

use std::f64::consts::PI;

use serde::Serialize;

use crate::{GroundConfig, GroundError};

/// A line covers the ranges between its first and last point widened by this margin on
/// both sides (the value of `linefit_ground_segmentation`).
pub const LINE_RANGE_MARGIN_M: f64 = 0.1;

/// What one call of [`GroundSegmenter::segment`] found.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct GroundStats {
    /// Points given.
    pub points: usize,
    /// Points labelled ground.
    pub ground_points: usize,
    /// Points with a NaN or infinite coordinate (labelled not ground).
    pub non_finite_points: usize,
    /// Finite points outside the range band (labelled not ground).
    pub out_of_range_points: usize,
    /// Ground lines fitted over all segments.
    pub lines: usize,
}

/// The lowest point of a bin, as (range, height). `range_m` is NaN while empty.
#[derive(Debug, Clone, Copy)]
struct Bin {
    range_m: f64,
    z_m: f64,
}

impl Bin {
    const EMPTY: Bin = Bin {
        range_m: f64::NAN,
        z_m: f64::INFINITY,
    };

    fn is_empty(&self) -> bool {
        self.range_m.is_nan()
    }
}

/// A fitted ground line from (`start_range_m`, `start_z_m`) to (`end_range_m`, `end_z_m`).
#[derive(Debug, Clone, Copy)]
struct Line {
    start_range_m: f64,
    start_z_m: f64,
    end_range_m: f64,
    end_z_m: f64,
}

impl Line {
    /// Vertical distance of (range, z) to the line, if the line covers that range.
    #[inline]
    fn vertical_distance_m(&self, range_m: f64, z_m: f64) -> Option<f64> {
        if self.start_range_m - LINE_RANGE_MARGIN_M < range_m
            && range_m < self.end_range_m + LINE_RANGE_MARGIN_M
        {
            let delta_range = self.end_range_m - self.start_range_m;
            let slope = if delta_range > 0.0 {
                (self.end_z_m - self.start_z_m) / delta_range
            } else {
                0.0
            };
            let expected_z = self.start_z_m + (range_m - self.start_range_m) * slope;
            Some((z_m - expected_z).abs())
        } else {
            None
        }
    }
}

/// Where a point fell: its segment (or `u32::MAX` if it was not binned), range and height.
#[derive(Debug, Clone, Copy)]
struct PointCell {
    segment: u32,
    range_m: f32,
    z_m: f32,
}

const NOT_BINNED: u32 = u32::MAX;

/// A least-squares line `z = slope * range + intercept` over the points of `points`,
/// kept as running sums so that pushing and popping a point is O(1).
#[derive(Debug, Default)]
struct LineFit {
    points: Vec<[f64; 2]>,
    sum_r: f64,
    sum_z: f64,
    sum_rr: f64,
    sum_rz: f64,
}

impl LineFit {
    fn clear(&mut self) {
        self.points.clear();
        self.sum_r = 0.0;
        self.sum_z = 0.0;
        self.sum_rr = 0.0;
        self.sum_rz = 0.0;
    }

    fn push(&mut self, p: [f64; 2]) {
        self.points.push(p);
        self.sum_r += p[0];
        self.sum_z += p[1];
        self.sum_rr += p[0] * p[0];
        self.sum_rz += p[0] * p[1];
    }

    fn pop(&mut self) {
        if let Some(p) = self.points.pop() {
            self.sum_r -= p[0];
            self.sum_z -= p[1];
            self.sum_rr -= p[0] * p[0];
            self.sum_rz -= p[0] * p[1];
        }
    }

    /// Keeps only the last point.
    fn keep_last(&mut self) {
        if let Some(&last) = self.points.last() {
            self.clear();
            self.push(last);
        }
    }

    fn len(&self) -> usize {
        self.points.len()
    }

    fn last(&self) -> Option<[f64; 2]> {
        self.points.last().copied()
    }

    /// (slope, intercept). The ranges of a segment's bins are distinct, so two or more
    /// points determine the line; a degenerate set gives a flat line through the mean.
    fn fit(&self) -> (f64, f64) {
        let n = self.points.len() as f64;
        if n == 0.0 {
            return (0.0, 0.0);
        }
        let den = n * self.sum_rr - self.sum_r * self.sum_r;
        let slope = if den > f64::EPSILON * n * self.sum_rr {
            (n * self.sum_rz - self.sum_r * self.sum_z) / den
        } else {
            0.0
        };
        (slope, (self.sum_z - slope * self.sum_r) / n)
    }

    /// Largest absolute residual from the line.
    fn max_error_m(&self, (slope, intercept): (f64, f64)) -> f64 {
        self.points
            .iter()
            .map(|p| (slope * p[0] + intercept - p[1]).abs())
            .fold(0.0, f64::max)
    }

    /// The fitted line between the first and the last point.
    fn to_line(&self) -> Option<Line> {
        let (slope, intercept) = self.fit();
        let first = self.points.first()?;
        let last = self.points.last()?;
        Some(Line {
            start_range_m: first[0],
            start_z_m: slope * first[0] + intercept,
            end_range_m: last[0],
            end_z_m: slope * last[0] + intercept,
        })
    }
}

/// Line-fit ground segmentation with reusable scratch buffers: build one per thread and
/// call [`segment`](GroundSegmenter::segment) once per sweep; after the first sweeps it
/// no longer allocates.
#[derive(Debug)]
pub struct GroundSegmenter {
    config: GroundConfig,
    segment_step_rad: f64,
    bin_step_m: f64,
    /// How many neighbouring segments on each side the line search may look at.
    search_steps: usize,
    /// `n_segments * n_bins`, segment-major.
    bins: Vec<Bin>,
    cells: Vec<PointCell>,
    /// Lines of all segments, grouped by segment.
    lines: Vec<Line>,
    /// Segment `s` has lines `lines[line_offsets[s]..line_offsets[s + 1]]`.
    line_offsets: Vec<usize>,
    fit: LineFit,
}

impl GroundSegmenter {
    /// Validates the configuration and allocates the bins.
    pub fn new(config: GroundConfig) -> Result<GroundSegmenter, GroundError> {
        config.validate()?;
        let segment_step_rad = 2.0 * PI / config.n_segments as f64;
        let bin_step_m = (config.range_max_m - config.range_min_m) / config.n_bins as f64;
        let mut search_steps = 0;
        while search_steps < config.n_segments / 2
            && (search_steps + 1) as f64 * segment_step_rad < config.line_search_angle_rad
        {
            search_steps += 1;
        }
        Ok(GroundSegmenter {
            config,
            segment_step_rad,
            bin_step_m,
            search_steps,
            bins: vec![Bin::EMPTY; config.n_segments * config.n_bins],
            cells: Vec::new(),
            lines: Vec::new(),
            line_offsets: Vec::with_capacity(config.n_segments + 1),
            fit: LineFit::default(),
        })
    }

    /// The validated configuration.
    pub fn config(&self) -> &GroundConfig {
        &self.config
    }

    /// Sets the sensor's height above the ground for the next sweeps (where lines start;
    /// [`crate::resolve_sensor_height_m`] says what it is).
    pub fn set_sensor_height_m(&mut self, height_m: f64) -> Result<(), GroundError> {
        if !(height_m.is_finite() && height_m > 0.0) {
            return Err(GroundError::NotPositive {
                field: "sensor_height_m",
                value: height_m,
            });
        }
        self.config.sensor_height_m = height_m;
        Ok(())
    }

    /// Labels each sensor-frame point: `out_is_ground` is cleared and refilled with one
    /// entry per point, `true` for ground.
    pub fn segment(
        &mut self,
        points_sensor: &[[f32; 3]],
        out_is_ground: &mut Vec<bool>,
    ) -> GroundStats {
        let mut stats = GroundStats {
            points: points_sensor.len(),
            ..GroundStats::default()
        };
        self.bin_points(points_sensor, &mut stats);
        self.fit_lines();
        stats.lines = self.lines.len();
        out_is_ground.clear();
        out_is_ground.reserve(self.cells.len());
        for cell in &self.cells {
            let ground = cell.segment != NOT_BINNED
                && self
                    .distance_to_ground_m(
                        cell.segment as usize,
                        f64::from(cell.range_m),
                        f64::from(cell.z_m),
                    )
                    .is_some_and(|d| d < self.config.max_dist_to_line_m);
            stats.ground_points += usize::from(ground);
            out_is_ground.push(ground);
        }
        stats
    }

    /// Sorts the points into segments and bins, keeping the lowest point of each bin.
    fn bin_points(&mut self, points_sensor: &[[f32; 3]], stats: &mut GroundStats) {
        let c = &self.config;
        self.bins.fill(Bin::EMPTY);
        self.cells.clear();
        self.cells.reserve(points_sensor.len());
        for p in points_sensor {
            if !(p[0].is_finite() && p[1].is_finite() && p[2].is_finite()) {
                stats.non_finite_points += 1;
                self.cells.push(PointCell {
                    segment: NOT_BINNED,
                    range_m: 0.0,
                    z_m: 0.0,
                });
                continue;
            }
            let (x, y, z) = (f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
            let range_m = x.hypot(y);
            if !(range_m > c.range_min_m && range_m < c.range_max_m) {
                stats.out_of_range_points += 1;
                self.cells.push(PointCell {
                    segment: NOT_BINNED,
                    range_m: range_m as f32,
                    z_m: p[2],
                });
                continue;
            }
            // Both indices are floors of non-negative finite values; the casts saturate
            // and the `min`s catch the rounding at the upper edge.
            let segment = (((y.atan2(x) + PI) / self.segment_step_rad) as usize).min(c.n_segments)
                % c.n_segments;
            let bin = (((range_m - c.range_min_m) / self.bin_step_m) as usize).min(c.n_bins - 1);
            let slot = &mut self.bins[segment * c.n_bins + bin];
            if z < slot.z_m {
                *slot = Bin { range_m, z_m: z };
            }
            self.cells.push(PointCell {
                // n_segments <= MAX_BINS < u32::MAX.
                segment: segment as u32,
                range_m: range_m as f32,
                z_m: p[2],
            });
        }
    }

    /// Grows the ground lines of every segment over the lowest points of its bins.
    fn fit_lines(&mut self) {
        self.lines.clear();
        self.line_offsets.clear();
        let n_bins = self.config.n_bins;
        for segment in 0..self.config.n_segments {
            self.line_offsets.push(self.lines.len());
            let start = segment * n_bins;
            fit_segment(
                &self.config,
                &self.bins[start..start + n_bins],
                &mut self.fit,
                &mut self.lines,
            );
        }
        self.line_offsets.push(self.lines.len());
    }

    /// Vertical distance to the nearest line covering `range_m` in `segment`, or failing
    /// that in the nearest neighbouring segments within the search angle.
    fn distance_to_ground_m(&self, segment: usize, range_m: f64, z_m: f64) -> Option<f64> {
        let n = self.config.n_segments;
        if let Some(d) = self.segment_distance_m(segment, range_m, z_m) {
            return Some(d);
        }
        for step in 1..=self.search_steps {
            let left = (segment + step) % n;
            let right = (segment + n - step % n) % n;
            let found = match (
                self.segment_distance_m(left, range_m, z_m),
                self.segment_distance_m(right, range_m, z_m),
            ) {
                (Some(a), Some(b)) => Some(a.min(b)),
                (a, b) => a.or(b),
            };
            if found.is_some() {
                return found;
            }
        }
        None
    }

    fn segment_distance_m(&self, segment: usize, range_m: f64, z_m: f64) -> Option<f64> {
        let lines = self
            .lines
            .get(self.line_offsets[segment]..self.line_offsets[segment + 1])?;
        lines
            .iter()
            .filter_map(|line| line.vertical_distance_m(range_m, z_m))
            .reduce(f64::min)
    }
}

/// Grows the lines of one segment (the loop of `linefit_ground_segmentation`'s
/// `Segment::fitSegmentLines`), appending them to `lines`.
fn fit_segment(c: &GroundConfig, bins: &[Bin], fit: &mut LineFit, lines: &mut Vec<Line>) {
    fit.clear();
    let Some(first) = bins.iter().position(|b| !b.is_empty()) else {
        return;
    };
    fit.push([bins[first].range_m, bins[first].z_m]);
    let mut is_long_line = false;
    let mut ground_z_m = -c.sensor_height_m;
    let mut current = (0.0, 0.0);
    let mut i = first + 1;
    while i < bins.len() {
        let bin = bins[i];
        if bin.is_empty() {
            i += 1;
            continue;
        }
        let point = [bin.range_m, bin.z_m];
        let Some(last) = fit.last() else {
            fit.push(point);
            i += 1;
            continue;
        };
        if point[0] - last[0] > c.long_threshold_m {
            is_long_line = true;
        }
        if fit.len() >= 2 {
            // Across a long gap the point must continue the current line; a line of two
            // points cannot vouch for that, so the gap ends it.
            let expected_z_m = if is_long_line && fit.len() > 2 {
                current.0 * point[0] + current.1
            } else {
                f64::INFINITY
            };
            fit.push(point);
            let candidate = fit.fit();
            let bad = fit.max_error_m(candidate) > c.max_fit_error_m
                || candidate.0.abs() > c.max_slope
                || (is_long_line && (expected_z_m - point[1]).abs() > c.max_long_height_m);
            if bad {
                fit.pop();
                // A line needs at least three points.
                if fit.len() >= 3
                    && let Some(line) = fit.to_line()
                {
                    ground_z_m = line.end_z_m;
                    lines.push(line);
                }
                is_long_line = false;
                fit.keep_last();
                // Look at this bin again as the start of a new line.
                continue;
            }
            current = candidate;
        } else if point[0] - last[0] < c.long_threshold_m
            && (last[1] - ground_z_m).abs() < c.max_start_height_m
        {
            fit.push(point);
        } else {
            fit.clear();
            fit.push(point);
        }
        i += 1;
    }
    if fit.len() > 2
        && let Some(line) = fit.to_line()
    {
        lines.push(line);
    }
}

/// Segments one sweep with a fresh [`GroundSegmenter`] (which allocates; keep a
/// segmenter to reuse its buffers across sweeps).
pub fn segment_ground(
    points_sensor: &[[f32; 3]],
    config: &GroundConfig,
    out_is_ground: &mut Vec<bool>,
) -> Result<GroundStats, GroundError> {
    let mut segmenter = GroundSegmenter::new(*config)?;
    Ok(segmenter.segment(points_sensor, out_is_ground))
}
