//! Evaluation of one forecast against the future sweeps (ALGORITHMS.md §5): ground-truth
//! freespace, raymax freespace, the classification metrics in both variants, and the
//! abs-rel distance of the rendered rays, fed into an [`occ_metrics::MetricsAccumulator`].
//!
//! Conventions:
//! - Freespace is the positive class. A cell's label is `free` when the ground-truth
//!   cast marks it free; occupied and unknown cells are `not free`.
//! - The score of a traversed cell is `1 - sigmoid(raymax logit)`. In the all-cells
//!   variant an untraversed cell is scored from its own occupancy logit,
//!   `1 - sigmoid(o)`, which is a ray of zero length starting in the cell (the
//!   published code gathers cell (0, 0) instead, a defect).
//! - abs-rel is taken over the obstacle rays whose endpoint cell the ground truth marks
//!   occupied (rays that end on the freespace contour). Densities are the raymaxed
//!   probability sharpened as `p' = sigmoid(3 * logit)`, `s = -ln(1 - p') =
//!   softplus(3 * logit)`; the measured distance is the origin-to-endpoint length. A
//!   dense sensor's horizon has more such rays than the mean needs, and rendering is the
//!   costliest kernel: at most [`MAX_CONTOUR_RAYS`] are rendered, evenly strided in the
//!   sweep's order (all of them for a 32-beam sweep, which has about 15k).

use occ_metrics::{MetricsAccumulator, MetricsError, SampleInput, SampleMetrics};

use crate::{
    DistanceLoss, FREE, FreespaceWorkspace, GridDims, OCCUPIED, RaycastError, Raymax, Rays,
    RenderWorkspace, gt_freespace_with, render_distance,
};

/// Most contour rays a horizon's abs-rel is taken over (evenly strided beyond it).
pub const MAX_CONTOUR_RAYS: usize = 32_768;

/// Why an evaluation failed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum EvaluateError {
    /// A kernel refused its input (shapes).
    #[error(transparent)]
    Raycast(#[from] RaycastError),
    /// The metrics refused their input (for example a NaN forecast).
    #[error("metrics: {0}")]
    Metrics(#[from] MetricsError),
    /// The accumulator was made for another number of horizons.
    #[error("accumulator has {accumulator} horizons, the forecast {forecast}")]
    Horizons {
        /// The accumulator's horizons.
        accumulator: usize,
        /// The forecast's horizons.
        forecast: usize,
    },
}

/// Reusable buffers for [`ForecastEvaluator::evaluate`].
#[derive(Debug, Default)]
pub struct ForecastEvaluator {
    raymax: Raymax,
    gt_ws: FreespaceWorkspace,
    render_ws: RenderWorkspace,
    gt: Vec<i8>,
    densities: Vec<f32>,
    contour: Vec<Rays>,
    contour_index: Vec<usize>,
    labels: Vec<bool>,
    scores: Vec<f32>,
    measured_m: Vec<f32>,
}

fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

fn softplus(x: f32) -> f32 {
    // ln(1 + e^x) without overflow.
    x.max(0.0) + (-x.abs()).exp().ln_1p()
}

impl ForecastEvaluator {
    /// Empty; buffers grow on first use.
    pub fn new() -> ForecastEvaluator {
        ForecastEvaluator::default()
    }

    /// The ground-truth freespace `[T, L, W]` of the last evaluation.
    pub fn gt_freespace(&self) -> &[i8] {
        &self.gt
    }

    /// The raymax state (freespace logits, mask) of the last evaluation.
    pub fn raymax(&self) -> &Raymax {
        &self.raymax
    }

    /// Evaluates occupancy logits `[T, L, W]` against `rays[t]`, the rays of the sweep
    /// at each forecast time, and adds one sample per horizon to `acc`. Returns the
    /// per-horizon metrics of this sample.
    pub fn evaluate(
        &mut self,
        dims: &GridDims,
        occ_logits: &[f32],
        rays: &[Rays],
        acc: &mut MetricsAccumulator,
    ) -> Result<Vec<SampleMetrics>, EvaluateError> {
        self.evaluate_head(dims, Head::Occupancy, occ_logits, rays, acc)
    }

    /// What a training loss needs and no more: the ground-truth freespace of `rays` and
    /// the raymax forward of `logits` (so that [`Raymax::backward`] can follow, and the
    /// traversed cells, which a freespace head's loss also covers); no rendering and no
    /// metrics. Afterwards
    /// [`ForecastEvaluator::gt_freespace`] and [`ForecastEvaluator::raymax`] hold exactly
    /// what [`ForecastEvaluator::evaluate_head`] would have left there.
    pub fn prepare_loss(
        &mut self,
        dims: &GridDims,
        logits: &[f32],
        rays: &[Rays],
    ) -> Result<(), EvaluateError> {
        let horizons = rays.len();
        self.gt.resize(dims.cells() * horizons, 0);
        gt_freespace_with(dims, rays, &mut self.gt_ws, &mut self.gt)?;
        // Either head: the raymax forward marks the traversed cells, the cells of the
        // loss (for a freespace head its logits are not used).
        self.raymax.forward(dims, logits, rays)?;
        Ok(())
    }

    /// [`ForecastEvaluator::evaluate`] of a head read as `head` says: occupancy logits
    /// (raymaxed along the rays) or freespace logits (the FF baseline: scored as
    /// `sigmoid(f)` and rendered from `softplus(-3 f)`, no raymax). The traversed cells
    /// come from the raymax forward either way.
    pub fn evaluate_head(
        &mut self,
        dims: &GridDims,
        head: Head,
        logits: &[f32],
        rays: &[Rays],
        acc: &mut MetricsAccumulator,
    ) -> Result<Vec<SampleMetrics>, EvaluateError> {
        let horizons = rays.len();
        if acc.horizons() != horizons {
            return Err(EvaluateError::Horizons {
                accumulator: acc.horizons(),
                forecast: horizons,
            });
        }
        let cells = dims.cells();
        self.gt.resize(cells * horizons, 0);
        gt_freespace_with(dims, rays, &mut self.gt_ws, &mut self.gt)?;
        self.raymax.forward(dims, logits, rays)?;

        // Sharpened densities for the renderer.
        self.densities.clear();
        match head {
            Head::Occupancy => self.densities.extend(
                self.raymax
                    .freespace_logits
                    .iter()
                    .zip(&self.raymax.mask)
                    .zip(logits)
                    .map(|((&f, &m), &o)| softplus(3.0 * if m { f } else { o })),
            ),
            Head::Freespace => self
                .densities
                .extend(logits.iter().map(|&f| softplus(-3.0 * f))),
        }
        // Rays ending on the freespace contour: at most MAX_CONTOUR_RAYS a horizon, evenly
        // strided in the sweep's order.
        self.contour.resize_with(horizons, Rays::new);
        for (t, (r, out)) in rays.iter().zip(self.contour.iter_mut()).enumerate() {
            out.clear();
            let gt_t = &self.gt[t * cells..(t + 1) * cells];
            self.contour_index.clear();
            for i in 0..r.len() {
                if !r.obstacle[i] {
                    continue;
                }
                let (ex, ey) = (r.ex[i].floor(), r.ey[i].floor());
                let inside = ex >= 0.0
                    && ey >= 0.0
                    && (ex as usize) < dims.width
                    && (ey as usize) < dims.length;
                if inside && gt_t.get(ey as usize * dims.width + ex as usize) == Some(&OCCUPIED) {
                    self.contour_index.push(i);
                }
            }
            let n = self.contour_index.len();
            let kept = n.min(MAX_CONTOUR_RAYS);
            for k in 0..kept {
                let i = self.contour_index[k * n / kept];
                out.push((r.ox[i], r.oy[i]), (r.ex[i], r.ey[i]), true);
            }
        }
        let rendered = render_distance(
            dims,
            &self.densities,
            &self.contour,
            DistanceLoss::AbsRel,
            &mut self.render_ws,
            None,
        )?;

        let mut samples = Vec::with_capacity(horizons);
        for t in 0..horizons {
            let range = t * cells..(t + 1) * cells;
            self.labels.clear();
            self.labels
                .extend(self.gt[range.clone()].iter().map(|&g| g == FREE));
            self.scores.clear();
            match head {
                Head::Occupancy => self.scores.extend(
                    self.raymax.freespace_logits[range.clone()]
                        .iter()
                        .zip(&self.raymax.mask[range.clone()])
                        .zip(&logits[range.clone()])
                        .map(|((&f, &m), &o)| 1.0 - sigmoid(if m { f } else { o })),
                ),
                Head::Freespace => self
                    .scores
                    .extend(logits[range.clone()].iter().map(|&f| sigmoid(f))),
            }
            let r = &self.contour[t];
            self.measured_m.clear();
            self.measured_m.extend((0..r.len()).map(|i| {
                ((r.ex[i] - r.ox[i]).hypot(r.ey[i] - r.oy[i]) as f64 * dims.cell_m) as f32
            }));
            let empty = Vec::new();
            let predicted = rendered.distance_m.get(t).unwrap_or(&empty);
            let sample = acc.add(
                t,
                &SampleInput {
                    labels_free: &self.labels,
                    scores_free: &self.scores,
                    traversed: &self.raymax.mask[range],
                    predicted_distance_m: predicted,
                    measured_distance_m: &self.measured_m,
                },
            )?;
            samples.push(sample);
        }
        Ok(samples)
    }
}

/// How a forecast head is read by [`ForecastEvaluator::evaluate_head`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Head {
    /// Occupancy logits, turned into freespace by the raymax (the paper's method).
    Occupancy,
    /// Freespace logits read directly (the FF baseline).
    Freespace,
}

#[cfg(test)]
mod tests {
    use super::*;

    /// One horizon, a 20 x 20 grid, rays fanning out from the centre; a wall of
    /// obstacle endpoints at column 15.
    fn scene() -> (GridDims, Vec<Rays>) {
        let dims = GridDims::new(20, 20, 0.5).unwrap();
        let mut rays = Rays::new();
        for k in 0..40 {
            let ey = 2.0 + k as f32 * 0.4;
            rays.push((10.2, 10.3), (15.5, ey), true);
            rays.push((10.2, 10.3), (4.5, ey), false);
        }
        (dims, vec![rays])
    }

    #[test]
    fn a_forecast_that_matches_the_world_scores_high() {
        let (dims, rays) = scene();
        let cells = dims.cells();
        // Occupancy logits: high at the wall, low elsewhere.
        let mut good = vec![-6.0f32; cells];
        for row in 0..20 {
            good[row * 20 + 15] = 6.0;
        }
        let bad = vec![6.0f32; cells];
        let mut ev = ForecastEvaluator::new();
        let mut acc_good = MetricsAccumulator::new(1).unwrap();
        let mut acc_bad = MetricsAccumulator::new(1).unwrap();
        let g = ev.evaluate(&dims, &good, &rays, &mut acc_good).unwrap();
        let b = ev.evaluate(&dims, &bad, &rays, &mut acc_bad).unwrap();
        assert!(g[0].traversed.f1 > 0.95, "{:?}", g[0]);
        assert!(g[0].traversed.ap > 0.95, "{:?}", g[0]);
        assert!(b[0].traversed.f1 < 0.05, "{:?}", b[0]);
        assert!(g[0].traversed.bce < b[0].traversed.bce);
        // The wall is at about the measured distance when the forecast puts it there.
        let abs_rel = g[0].abs_rel.mean.unwrap();
        assert!(abs_rel < 0.15, "abs-rel {abs_rel}");
        assert!(g[0].abs_rel.rays_used > 0);
        let bad_rel = b[0].abs_rel.mean.unwrap();
        assert!(bad_rel > abs_rel, "{bad_rel} vs {abs_rel}");
        let report = acc_good.report();
        assert_eq!(report.per_horizon[0].samples, 1);
    }

    /// A dense sweep's contour rays are capped at MAX_CONTOUR_RAYS, evenly strided; the
    /// abs-rel of a wall every ray meets at the same distance is the same either way.
    #[test]
    fn abs_rel_renders_at_most_the_contour_ray_cap_evenly_strided() {
        let dims = GridDims::new(20, 20, 0.5).unwrap();
        let mut rays = Rays::new();
        let n = MAX_CONTOUR_RAYS + 5_000;
        for k in 0..n {
            let ey = 2.0 + 16.0 * k as f32 / n as f32;
            rays.push((10.2, 10.3), (15.5, ey), true);
        }
        let rays = vec![rays];
        let mut logits = vec![-6.0f32; dims.cells()];
        for row in 0..20 {
            logits[row * 20 + 15] = 6.0;
        }
        let mut ev = ForecastEvaluator::new();
        let mut acc = MetricsAccumulator::new(1).unwrap();
        let m = ev.evaluate(&dims, &logits, &rays, &mut acc).unwrap();
        assert_eq!(ev.contour[0].len(), MAX_CONTOUR_RAYS);
        assert_eq!(m[0].abs_rel.rays_used, MAX_CONTOUR_RAYS);
        // evenly strided: the kept rays span the whole fan
        let ey = &ev.contour[0].ey;
        assert!(
            ey[0] < 2.01 && ey[ey.len() - 1] > 17.9,
            "{} .. {}",
            ey[0],
            ey[ey.len() - 1]
        );
        assert!(m[0].abs_rel.mean.unwrap() < 0.15, "{:?}", m[0].abs_rel);
    }

    /// The ego footprint rule (`build_rays`): a forecast that differs from another only in
    /// cells wholly inside the ego's footprint gets the same ground truth, metrics, loss and
    /// gradient, and no gradient lands in the footprint. Two horizons: the present sensor
    /// on a cell corner (the cpu grid's centre) and a future one driven ahead and turned.
    #[test]
    fn a_forecast_differing_only_inside_the_ego_footprint_scores_the_same() {
        use crate::build_rays;
        use nalgebra::Point3;
        use occ_geom::{Grid, Profile, pose_from_xyz_yaw};

        let grid = Grid::profile(Profile::Cpu);
        let dims = GridDims::of(&grid).unwrap();
        let (w, l) = (dims.width, dims.length);
        let poses = [
            pose_from_xyz_yaw(0.0, 0.0, 0.0, 0.0),
            pose_from_xyz_yaw(1.2, 8.0, 0.0, 0.3),
        ];
        // A ring of walls 12 m out (obstacles) and ground returns closer in.
        let mut points = Vec::new();
        let mut ground = Vec::new();
        for k in 0..720 {
            let a = k as f32 * std::f32::consts::TAU / 720.0;
            points.push([12.0 * a.cos(), 12.0 * a.sin(), 0.0]);
            ground.push(false);
            points.push([6.0 * a.cos(), 6.0 * a.sin(), -1.8]);
            ground.push(true);
        }
        let mut rays = vec![Rays::new(), Rays::new()];
        for (r, pose) in rays.iter_mut().zip(&poses) {
            build_rays(&grid, &points, &ground, pose, r).unwrap();
            assert_eq!(r.len(), points.len());
        }
        // Cells whose four corners lie in the footprint of their horizon's pose.
        let ego = grid.config().ego_box;
        let mut inside = vec![false; 2 * dims.cells()];
        for (t, pose) in poses.iter().enumerate() {
            let sensor_from_ref = pose.inverse();
            for row in 0..l {
                for col in 0..w {
                    let (cx, cy) = grid.cell_center_m(col, row);
                    let h = 0.5 * dims.cell_m;
                    inside[t * dims.cells() + row * w + col] = [(-h, -h), (-h, h), (h, -h), (h, h)]
                        .iter()
                        .all(|&(dx, dy)| {
                            let q = sensor_from_ref * Point3::new(cx + dx, cy + dy, 0.0);
                            ego.contains(q.x as f32, q.y as f32)
                        });
                }
            }
        }
        assert!(
            inside.iter().filter(|&&i| i).count() > 40,
            "footprints are found"
        );
        // A plausible forecast, and the same with certain occupancy inside the footprints.
        let a: Vec<f32> = (0..2 * dims.cells())
            .map(|i| ((i * 37 % 101) as f32 / 101.0 - 0.8) * 4.0)
            .collect();
        let b: Vec<f32> = a
            .iter()
            .zip(&inside)
            .map(|(&x, &i)| if i { 9.0 } else { x })
            .collect();
        let mut ev = ForecastEvaluator::new();
        let run = |ev: &mut ForecastEvaluator, logits: &[f32]| {
            let mut acc = MetricsAccumulator::new(2).unwrap();
            let m = ev.evaluate(&dims, logits, &rays, &mut acc).unwrap();
            let mut grad = vec![0.0f32; logits.len()];
            let loss = ev.raymax().backward(ev.gt_freespace(), &mut grad).unwrap();
            (
                m,
                loss,
                grad,
                ev.gt_freespace().to_vec(),
                ev.raymax().mask.clone(),
            )
        };
        let (ma, la, ga, gta, mask_a) = run(&mut ev, &a);
        let (mb, lb, gb, gtb, mask_b) = run(&mut ev, &b);
        // The paper's metrics (traversed cells) and abs-rel are the same; the all-cells
        // variant (the published code's, for comparison) scores every cell of the grid,
        // the footprint's too, by its definition.
        for (x, y) in ma.iter().zip(&mb) {
            assert_eq!(x.traversed, y.traversed);
            assert_eq!(x.abs_rel, y.abs_rel);
        }
        assert_eq!(la, lb);
        assert_eq!(gta, gtb);
        assert_eq!(mask_a, mask_b);
        assert_eq!(ga, gb);
        for (t, m) in mb.iter().enumerate() {
            assert!(m.traversed.f1 > 0.0, "horizon {t}: {m:?}");
        }
        for (i, &is_in) in inside.iter().enumerate() {
            if is_in {
                assert!(!mask_b[i], "cell {i} inside the footprint is traversed");
                assert_eq!(gb[i], 0.0, "gradient inside the footprint at {i}");
            }
        }
    }

    #[test]
    fn shape_and_horizon_mismatches_are_errors() {
        let (dims, rays) = scene();
        let mut ev = ForecastEvaluator::new();
        let mut acc = MetricsAccumulator::new(2).unwrap();
        let logits = vec![0.0; dims.cells()];
        assert!(matches!(
            ev.evaluate(&dims, &logits, &rays, &mut acc),
            Err(EvaluateError::Horizons { .. })
        ));
        let mut acc = MetricsAccumulator::new(1).unwrap();
        assert!(matches!(
            ev.evaluate(&dims, &logits[1..], &rays, &mut acc),
            Err(EvaluateError::Raycast(_))
        ));
        let nan = vec![f32::NAN; dims.cells()];
        assert!(ev.evaluate(&dims, &nan, &rays, &mut acc).is_err());
    }
}
