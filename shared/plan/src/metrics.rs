//! Planning metrics (ALGORITHMS.md §7): L2 error, point collision and box collision at
//! 1, 2 and 3 s, with the expert-collision exclusion.
//!
//! - **Boxes** are ground-truth object boxes expressed in the reference frame at each
//!   horizon ([`boxes_in_reference`]); only their footprint (the rectangle of
//!   [`occ_geom::ObjectBox::footprint_corners`]) matters. Every box given counts; filter
//!   labels before calling if some (say, vegetation) should not.
//! - **Point collision**: the waypoint's grid cell (`floor`, not clamped; a waypoint off
//!   the grid collides with nothing) lies inside a box as a centre-sampling rasterizer
//!   would mark it: the cell's centre is inside the box footprint (closed). This is the
//!   raster test without building the raster.
//! - **Box collision**: the ego footprint (the grid's `ego_box`, [`Footprint::of_grid`]:
//!   one value with the voxelizer's filter and the critic's footprint; the paper's 1.6 m
//!   wide, 2.5 m ahead of and 1.5 m behind the sensor origin in the reference profile, the
//!   simulated 1.9 m car in the cpu profile) posed at the waypoint's (x, y, heading)
//!   overlaps a box footprint,
//!   decided exactly with the separating-axis theorem on the two rectangles. Closed
//!   sets: footprints that only touch count as overlapping.
//! - **Exclusion**: at a horizon where the expert's own footprint overlaps a box, that
//!   sample leaves both collision rates at that horizon (L2 keeps it).
//! - A plan or expert with non-finite waypoints is skipped and counted.

use occ_geom::{EgoBox, Grid, ObjectBox, Pose};
use serde::Serialize;

use crate::cost::CostDims;
use crate::{PlanError, Waypoint};

/// The ego's footprint relative to the sensor origin, body frame (x right, y forward).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Footprint {
    /// Full width, metres.
    pub width_m: f64,
    /// Lateral offset of the footprint's centre line from the sensor origin (+x right),
    /// metres.
    pub centre_x_m: f64,
    /// Extent ahead of the sensor origin, metres.
    pub front_m: f64,
    /// Extent behind the sensor origin, metres.
    pub rear_m: f64,
}

impl Footprint {
    /// ALGORITHMS.md §7: 1.6 m wide, 4.0 m long, 2.5 m ahead and 1.5 m behind.
    pub const EGO: Footprint = Footprint {
        width_m: 1.6,
        centre_x_m: 0.0,
        front_m: 2.5,
        rear_m: 1.5,
    };

    /// The footprint of an ego box (sensor frame: x right, y forward).
    pub fn of_box(ego: &EgoBox) -> Footprint {
        Footprint {
            width_m: ego.x_max_m - ego.x_min_m,
            centre_x_m: 0.5 * (ego.x_min_m + ego.x_max_m),
            front_m: ego.y_max_m,
            rear_m: -ego.y_min_m,
        }
    }

    /// The footprint of the grid's ego box, the one value for the ego's extent.
    pub fn of_grid(grid: &Grid) -> Footprint {
        Footprint::of_box(&grid.config().ego_box)
    }

    /// The four corners (x, y) in the reference frame, posed at the waypoint,
    /// counter-clockwise.
    pub fn corners(&self, at: &Waypoint) -> [[f64; 2]; 4] {
        let hw = 0.5 * self.width_m;
        let (left, right) = (self.centre_x_m - hw, self.centre_x_m + hw);
        let local = [
            (left, -self.rear_m),
            (right, -self.rear_m),
            (right, self.front_m),
            (left, self.front_m),
        ];
        let (s, c) = at.heading_rad.sin_cos();
        local.map(|(x, y)| [at.x_m + c * x - s * y, at.y_m + s * x + c * y])
    }
}

/// Object boxes given in the world frame, expressed in the reference frame.
pub fn boxes_in_reference(world_from_ref: &Pose, boxes_world: &[ObjectBox]) -> Vec<ObjectBox> {
    let ref_from_world = world_from_ref.inverse();
    boxes_world
        .iter()
        .map(|b| b.transformed(&ref_from_world))
        .collect()
}

/// Whether two convex quadrilaterals overlap (closed sets), by separating axes: they
/// are disjoint iff the projections on some edge normal of either are disjoint.
pub fn quads_overlap(a: &[[f64; 2]; 4], b: &[[f64; 2]; 4]) -> bool {
    for poly in [a, b] {
        for i in 0..4 {
            let p = poly[i];
            let q = poly[(i + 1) % 4];
            let axis = [q[1] - p[1], p[0] - q[0]];
            let proj = |pts: &[[f64; 2]; 4]| {
                pts.iter()
                    .map(|v| v[0] * axis[0] + v[1] * axis[1])
                    .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), d| {
                        (lo.min(d), hi.max(d))
                    })
            };
            let (a_lo, a_hi) = proj(a);
            let (b_lo, b_hi) = proj(b);
            if a_hi < b_lo || b_hi < a_lo {
                return false;
            }
        }
    }
    true
}

/// Whether a point lies in a convex quadrilateral (closed), either winding.
pub fn quad_contains(quad: &[[f64; 2]; 4], x_m: f64, y_m: f64) -> bool {
    let mut pos = false;
    let mut neg = false;
    for i in 0..4 {
        let p = quad[i];
        let q = quad[(i + 1) % 4];
        let cross = (q[0] - p[0]) * (y_m - p[1]) - (q[1] - p[1]) * (x_m - p[0]);
        pos |= cross > 0.0;
        neg |= cross < 0.0;
    }
    !(pos && neg)
}

/// Point collision of one waypoint against boxes in the reference frame.
pub fn point_collides(grid: &Grid, at: &Waypoint, boxes: &[ObjectBox]) -> bool {
    let dims = CostDims::of(grid);
    let Some(cell) = dims.cell_in_grid(at.x_m, at.y_m) else {
        return false;
    };
    let (cx, cy) = grid.cell_center_m(cell % dims.width, cell / dims.width);
    boxes
        .iter()
        .any(|b| quad_contains(&b.footprint_corners(), cx, cy))
}

/// Box collision of the footprint posed at one waypoint against boxes.
pub fn box_collides(footprint: &Footprint, at: &Waypoint, boxes: &[ObjectBox]) -> bool {
    let ego = footprint.corners(at);
    boxes
        .iter()
        .any(|b| quads_overlap(&ego, &b.footprint_corners()))
}

/// What one sample contributed at each metric horizon.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SampleOutcome {
    /// L2 error per metric horizon, metres.
    pub l2_m: Vec<f64>,
    /// Point collision per horizon; `None` where the expert collides (excluded).
    pub point_collision: Vec<Option<bool>>,
    /// Box collision per horizon; `None` where the expert collides (excluded).
    pub box_collision: Vec<Option<bool>>,
}

/// Means over the metric horizons.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PlanningMeans {
    /// Mean L2 error, metres.
    pub l2_m: Option<f64>,
    /// Mean point collision rate, percent.
    pub point_collision_pct: Option<f64>,
    /// Mean box collision rate, percent.
    pub box_collision_pct: Option<f64>,
}

/// The planning report: one value per metric horizon (`None` without samples).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PlanningReport {
    /// Metric horizons, seconds (1, 2, 3).
    pub horizons_s: Vec<f64>,
    /// Mean L2 distance of the plan from the expert, metres.
    pub l2_m: Vec<Option<f64>>,
    /// Percentage of counted samples whose waypoint cell is inside a box.
    pub point_collision_pct: Vec<Option<f64>>,
    /// Percentage of counted samples whose posed footprint overlaps a box.
    pub box_collision_pct: Vec<Option<f64>>,
    /// Means over the horizons with values.
    pub mean: PlanningMeans,
    /// Samples added.
    pub samples: u64,
    /// Samples skipped for non-finite waypoints.
    pub skipped: u64,
    /// Per horizon: samples left out of the collision rates (the expert collides).
    pub expert_collisions: Vec<u64>,
}

/// Accumulates planning metrics over samples.
#[derive(Debug, Clone)]
pub struct PlanningMetrics {
    waypoint_indices: Vec<usize>,
    horizons_s: Vec<f64>,
    footprint: Footprint,
    samples: u64,
    skipped: u64,
    l2_sum_m: Vec<f64>,
    counted: Vec<u64>,
    point_hits: Vec<u64>,
    box_hits: Vec<u64>,
    expert_collisions: Vec<u64>,
}

impl PlanningMetrics {
    /// Metrics at 1, 2 and 3 s, found among the grid's horizons (waypoints 2, 4, 6 for
    /// the 0.5 s horizons of both profiles), with the grid's ego footprint.
    pub fn new(grid: &Grid) -> Result<Self, PlanError> {
        let hs = &grid.config().horizons_ms;
        let mut indices = Vec::new();
        for want_ms in [1000u64, 2000, 3000] {
            let i = hs
                .iter()
                .position(|&h| h == want_ms)
                .ok_or(PlanError::InvalidConfig {
                    field: "grid.horizons_ms",
                    value: want_ms as f64,
                    reason: "planning metrics need horizons at 1000, 2000 and 3000 ms",
                })?;
            indices.push(i);
        }
        Ok(Self::with_horizons(
            indices,
            vec![1.0, 2.0, 3.0],
            Footprint::of_grid(grid),
        ))
    }

    /// Metrics at chosen waypoint indices (labelled `horizons_s`) with a footprint.
    pub fn with_horizons(
        waypoint_indices: Vec<usize>,
        horizons_s: Vec<f64>,
        footprint: Footprint,
    ) -> Self {
        let n = waypoint_indices.len();
        Self {
            waypoint_indices,
            horizons_s,
            footprint,
            samples: 0,
            skipped: 0,
            l2_sum_m: vec![0.0; n],
            counted: vec![0; n],
            point_hits: vec![0; n],
            box_hits: vec![0; n],
            expert_collisions: vec![0; n],
        }
    }

    /// Adds one sample. `plan` and `expert` have one waypoint per grid horizon;
    /// `boxes_ref[k]` are the boxes at waypoint k's time, in the reference frame.
    /// Returns `Ok(None)` (and counts a skip) when a needed waypoint is not finite.
    pub fn add<B: AsRef<[ObjectBox]>>(
        &mut self,
        grid: &Grid,
        plan: &[Waypoint],
        expert: &[Waypoint],
        boxes_ref: &[B],
    ) -> Result<Option<SampleOutcome>, PlanError> {
        let need = self.waypoint_indices.iter().max().map_or(0, |m| m + 1);
        for (what, len) in [
            ("plan waypoints", plan.len()),
            ("expert waypoints", expert.len()),
            ("boxes per horizon", boxes_ref.len()),
        ] {
            if len < need {
                return Err(PlanError::ShapeMismatch {
                    what,
                    expected: need,
                    got: len,
                });
            }
        }
        let usable = self.waypoint_indices.iter().all(|&i| {
            plan.get(i).is_some_and(Waypoint::is_finite)
                && expert.get(i).is_some_and(Waypoint::is_finite)
        });
        if !usable {
            self.skipped += 1;
            return Ok(None);
        }
        let mut out = SampleOutcome {
            l2_m: Vec::new(),
            point_collision: Vec::new(),
            box_collision: Vec::new(),
        };
        for (k, &i) in self.waypoint_indices.iter().enumerate() {
            let (Some(p), Some(e), Some(boxes)) = (plan.get(i), expert.get(i), boxes_ref.get(i))
            else {
                continue;
            };
            let boxes = boxes.as_ref();
            let l2 = p.distance_m(e);
            out.l2_m.push(l2);
            if let Some(s) = self.l2_sum_m.get_mut(k) {
                *s += l2;
            }
            if box_collides(&self.footprint, e, boxes) {
                if let Some(c) = self.expert_collisions.get_mut(k) {
                    *c += 1;
                }
                out.point_collision.push(None);
                out.box_collision.push(None);
                continue;
            }
            let point = point_collides(grid, p, boxes);
            let boxed = box_collides(&self.footprint, p, boxes);
            for (v, hit) in [(&mut self.point_hits, point), (&mut self.box_hits, boxed)] {
                if let Some(c) = v.get_mut(k) {
                    *c += u64::from(hit);
                }
            }
            if let Some(c) = self.counted.get_mut(k) {
                *c += 1;
            }
            out.point_collision.push(Some(point));
            out.box_collision.push(Some(boxed));
        }
        self.samples += 1;
        Ok(Some(out))
    }

    /// The report so far.
    pub fn report(&self) -> PlanningReport {
        let pct = |hits: &[u64]| -> Vec<Option<f64>> {
            hits.iter()
                .zip(&self.counted)
                .map(|(&h, &n)| (n > 0).then(|| 100.0 * h as f64 / n as f64))
                .collect()
        };
        let mean = |v: &[Option<f64>]| -> Option<f64> {
            let vals: Vec<f64> = v.iter().flatten().copied().collect();
            (!vals.is_empty()).then(|| vals.iter().sum::<f64>() / vals.len() as f64)
        };
        let l2_m: Vec<Option<f64>> = self
            .l2_sum_m
            .iter()
            .map(|&s| (self.samples > 0).then(|| s / self.samples as f64))
            .collect();
        let point = pct(&self.point_hits);
        let boxed = pct(&self.box_hits);
        PlanningReport {
            horizons_s: self.horizons_s.clone(),
            mean: PlanningMeans {
                l2_m: mean(&l2_m),
                point_collision_pct: mean(&point),
                box_collision_pct: mean(&boxed),
            },
            l2_m,
            point_collision_pct: point,
            box_collision_pct: boxed,
            samples: self.samples,
            skipped: self.skipped,
            expert_collisions: self.expert_collisions.clone(),
        }
    }
}
