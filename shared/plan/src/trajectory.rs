//! Waypoints, trajectories and flat candidate sets.

use occ_geom::Grid;
use serde::{Deserialize, Serialize};

use crate::PlanError;

/// A planar pose in the reference frame (the sensor frame at t = 0: x right, y forward).
///
/// `heading_rad` is the yaw about +z of the body at the waypoint: 0 faces +y (forward),
/// positive turns left (counter-clockwise seen from above), so the body's forward
/// direction is `(-sin h, cos h)`. Sampled and expert headings lie in (-π, π].
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Waypoint {
    /// Lateral position, metres (right positive).
    pub x_m: f64,
    /// Longitudinal position, metres (forward positive).
    pub y_m: f64,
    /// Yaw about +z, radians; 0 = facing +y, positive = turned left.
    pub heading_rad: f64,
}

impl Waypoint {
    /// A waypoint from its parts.
    pub const fn new(x_m: f64, y_m: f64, heading_rad: f64) -> Self {
        Self {
            x_m,
            y_m,
            heading_rad,
        }
    }

    /// Whether all three values are finite.
    pub fn is_finite(&self) -> bool {
        self.x_m.is_finite() && self.y_m.is_finite() && self.heading_rad.is_finite()
    }

    /// Euclidean distance of the positions, metres.
    pub fn distance_m(&self, other: &Waypoint) -> f64 {
        // sqrt of the squares, not hypot: waypoints are metres from the ego (no overflow),
        // and the planner computes 14 k of these per frame
        let (dx, dy) = (self.x_m - other.x_m, self.y_m - other.y_m);
        (dx * dx + dy * dy).sqrt()
    }
}

/// A trajectory: one waypoint per time stamp (for the planner, the grid's horizons).
pub type Trajectory = Vec<Waypoint>;

/// Checks that every waypoint is finite; `what` names the input in the error.
pub fn check_finite(what: &'static str, waypoints: &[Waypoint]) -> Result<(), PlanError> {
    match waypoints.iter().position(|w| !w.is_finite()) {
        Some(index) => Err(PlanError::NonFinite { what, index }),
        None => Ok(()),
    }
}

/// Wraps an angle into (-π, π].
pub fn wrap_angle_rad(a: f64) -> f64 {
    use std::f64::consts::{PI, TAU};
    let w = a - TAU * ((a + PI) / TAU).floor();
    // `w` is in [-π, π); move -π to π.
    if w <= -PI { w + TAU } else { w }
}

/// Seconds of the grid's forecast horizons (0, 0.5, ..., 3 s for both profiles).
pub fn horizon_stamps_s(grid: &Grid) -> Vec<f64> {
    grid.config()
        .horizons_ms
        .iter()
        .map(|&ms| ms as f64 * 1e-3)
        .collect()
}

/// Period of the fine stamps, seconds (ALGORITHMS.md §6: 61 stamps every 0.05 s).
pub const FINE_STEP_S: f64 = 0.05;

/// The fine stamps `0, 0.05, ..., horizon_s` (61 stamps for 3 s), computed as
/// `k * 0.05` so that every tenth one equals a coarse stamp exactly.
pub fn fine_stamps_s(horizon_s: f64) -> Vec<f64> {
    let n = (horizon_s / FINE_STEP_S + 1e-9).floor().max(0.0) as usize;
    (0..=n).map(|k| k as f64 * FINE_STEP_S).collect()
}

/// A set of candidate trajectories sharing one list of time stamps, stored flat
/// (candidate-major: candidate `i` is `waypoints[i * stamps .. (i + 1) * stamps]`).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Candidates {
    stamps_s: Vec<f64>,
    waypoints: Vec<Waypoint>,
}

impl Candidates {
    /// An empty set over these stamps.
    pub fn new(stamps_s: Vec<f64>) -> Self {
        Self {
            stamps_s,
            waypoints: Vec::new(),
        }
    }

    /// An empty set with room for `count` candidates.
    pub fn with_capacity(stamps_s: Vec<f64>, count: usize) -> Self {
        let n = stamps_s.len();
        Self {
            stamps_s,
            waypoints: Vec::with_capacity(count * n),
        }
    }

    /// The time stamps, seconds after the present.
    pub fn stamps_s(&self) -> &[f64] {
        &self.stamps_s
    }

    /// Waypoints per candidate.
    pub fn stamps(&self) -> usize {
        self.stamps_s.len()
    }

    /// Number of candidates.
    pub fn len(&self) -> usize {
        self.waypoints
            .len()
            .checked_div(self.stamps_s.len())
            .unwrap_or(0)
    }

    /// Whether there are no candidates.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Candidate `i`'s waypoints.
    pub fn get(&self, i: usize) -> Option<&[Waypoint]> {
        let n = self.stamps_s.len();
        self.waypoints.get(i * n..(i + 1) * n)
    }

    /// Every candidate in order.
    pub fn iter(&self) -> impl Iterator<Item = &[Waypoint]> {
        self.waypoints.chunks_exact(self.stamps_s.len().max(1))
    }

    /// All waypoints, candidate-major.
    pub fn waypoints(&self) -> &[Waypoint] {
        &self.waypoints
    }

    /// Appends one candidate; it must have one waypoint per stamp.
    pub fn push(&mut self, trajectory: &[Waypoint]) -> Result<(), PlanError> {
        if trajectory.len() != self.stamps_s.len() {
            return Err(PlanError::ShapeMismatch {
                what: "candidate waypoints",
                expected: self.stamps_s.len(),
                got: trajectory.len(),
            });
        }
        self.waypoints.extend_from_slice(trajectory);
        Ok(())
    }

    /// Appends every candidate of `other`, which must have the same stamps.
    pub fn extend_from(&mut self, other: &Candidates) -> Result<(), PlanError> {
        if other.stamps_s != self.stamps_s {
            return Err(PlanError::ShapeMismatch {
                what: "candidate stamps",
                expected: self.stamps_s.len(),
                got: other.stamps_s.len(),
            });
        }
        self.waypoints.extend_from_slice(&other.waypoints);
        Ok(())
    }

    /// Removes every candidate, keeping the stamps and the allocation.
    pub fn clear(&mut self) {
        self.waypoints.clear();
    }

    pub(crate) fn waypoints_mut(&mut self) -> &mut Vec<Waypoint> {
        &mut self.waypoints
    }

    pub(crate) fn set_stamps(&mut self, stamps_s: &[f64]) {
        if self.stamps_s != stamps_s {
            self.stamps_s.clear();
            self.stamps_s.extend_from_slice(stamps_s);
            self.waypoints.clear();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use occ_geom::Profile;
    use std::f64::consts::PI;

    #[test]
    fn stamps_match_the_paper() {
        let coarse = horizon_stamps_s(&Grid::profile(Profile::Cpu));
        assert_eq!(coarse, vec![0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0]);
        let fine = fine_stamps_s(3.0);
        assert_eq!(fine.len(), 61);
        for (k, c) in coarse.iter().enumerate() {
            assert_eq!(fine[10 * k], *c);
        }
    }

    #[test]
    fn wrap_angle_lands_in_half_open_interval() {
        for (a, w) in [
            (0.0, 0.0),
            (PI, PI),
            (-PI, PI),
            (3.0 * PI, PI),
            (-0.5, -0.5),
            (7.0, 7.0 - 2.0 * PI),
        ] {
            assert!((wrap_angle_rad(a) - w).abs() < 1e-12, "{a}");
        }
    }

    #[test]
    fn candidates_are_stored_flat_and_checked() {
        let mut c = Candidates::new(vec![0.0, 1.0]);
        c.push(&[Waypoint::default(), Waypoint::new(0.0, 1.0, 0.0)])
            .unwrap();
        assert_eq!(c.len(), 1);
        assert!(c.push(&[Waypoint::default()]).is_err());
        assert_eq!(c.get(0).unwrap()[1].y_m, 1.0);
        assert!(c.get(1).is_none());
        assert_eq!(Candidates::new(vec![]).len(), 0);
        assert!(check_finite("t", &[Waypoint::new(f64::NAN, 0.0, 0.0)]).is_err());
    }
}
