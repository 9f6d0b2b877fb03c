//! The critic's training loss (train mode, `--grad-occ`): for an evaluated forecast, the
//! loss of its occupancy head against the ground-truth freespace and the gradient of that
//! loss with respect to the head, `[T, L, W]`, by variant ([`LossVariant`]):
//!
//! - [`LossVariant::Ours`] (the paper's method, ALGORITHMS.md §4.2): the head holds
//!   occupancy logits; raymax turns them into freespace logits (the logit of P(not free))
//!   along the rays of each horizon's sweep, and the loss is their BCE against
//!   `1[cell is not free]` (occupied and unknown both 1), **mean over the traversed cells of
//!   all horizons**; the gradient of a cell's term flows to its argmax cell
//!   ([`occ_raycast::Raymax::backward`], on the raymax state the evaluation left).
//! - [`LossVariant::Ff`] (the FF baseline, ALGORITHMS.md §9: "the same BCE", no raycast):
//!   the head is read directly as freespace logits `f`, `P(free) = sigmoid(f)`; the loss is
//!   the BCE of `sigmoid(f)` against `1[cell is free]` over the **traversed** cells, the
//!   same cells and the same target as the raymax BCE (occupied and unknown cells both
//!   count as not free, so the head must learn the unseen region behind an obstacle as the
//!   raymax gets it from the running maximum), mean over the traversed cells of all
//!   horizons; gradient `(sigmoid(f) - y) / N` on traversed cells, 0 elsewhere
//!   ([`freespace_bce`]). This is the published code's visible-freespace head (target
//!   "not visible freespace", unknown included) with §4.2's fix of scoring traversed cells
//!   only. Until 2026-12-25 the loss took the labelled cells alone (free or occupied, the
//!   published code's occupancy head), which left the unseen cells out of training while
//!   the metrics score them not free: FF learned "everything is free".
//!
//! The metrics follow the variant: for `Ff` they score `sigmoid(f)` itself as the freespace
//! probability of each cell ([`FreespaceEvaluator`]), not a raymax of it. Passing `-f` to
//! occ-raycast's `ForecastEvaluator::evaluate` (which expects occupancy logits) would give
//! every cell the running maximum of `1 - sigmoid(f)` along its ray instead: a different
//! reading of the head than the one it is trained on; `evaluate_head` with `Head::Freespace`
//! reads it as trained. The gradients are not weighted (the paper weights the
//! forecasting loss 1e4 against the planning loss: that is the trainer's business).

use occ_metrics::{MetricsAccumulator, SampleMetrics};
use occ_raycast::evaluate::{EvaluateError, ForecastEvaluator, Head};
use occ_raycast::{FREE, GridDims, RaycastError, Rays};

/// What the critic's loss is taken on: the network variant being trained.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub enum LossVariant {
    /// Occupancy logits through raymax (the paper's method).
    #[default]
    Ours,
    /// Freespace logits directly, no raycast (the FF baseline).
    Ff,
}

impl LossVariant {
    /// Every variant.
    pub const ALL: [LossVariant; 2] = [LossVariant::Ours, LossVariant::Ff];

    /// The name `--variant` takes.
    pub const fn name(self) -> &'static str {
        match self {
            LossVariant::Ours => "ours",
            LossVariant::Ff => "ff",
        }
    }

    /// Parses a `--variant` name.
    pub fn from_name(name: &str) -> Option<LossVariant> {
        LossVariant::ALL.into_iter().find(|v| v.name() == name)
    }
}

impl std::fmt::Display for LossVariant {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// The loss of one evaluated forecast and its gradient.
#[derive(Debug, Clone, PartialEq)]
pub struct Gradient {
    /// The loss (BCE, mean over the cells in it); 0 when no cell is.
    pub loss: f64,
    /// Cells in the loss: the traversed cells of all horizons (either variant).
    pub cells: usize,
    /// d(loss)/d(head), `[T, L, W]`.
    pub grad_occ: Vec<f32>,
}

/// The FF loss (module documentation): BCE of `sigmoid(freespace_logits)` against
/// `1[gt is free]` over the cells `traversed` marks (a ground-truth cell that is occupied
/// or unknown counts as not free), mean over them; the gradient goes to `grad`
/// (overwritten, 0 on cells no ray traverses). Returns the loss (0 when no cell is
/// traversed) and the number of traversed cells. Each term is taken in f64, in a form
/// without cancellation (`softplus(-f)` for free cells, `softplus(f)` for the others).
pub fn freespace_bce(
    gt_freespace: &[i8],
    traversed: &[bool],
    freespace_logits: &[f32],
    grad: &mut [f32],
) -> Result<(f64, usize), RaycastError> {
    let n = freespace_logits.len();
    for (what, got) in [
        ("ground-truth freespace", gt_freespace.len()),
        ("traversed mask", traversed.len()),
        ("occupancy gradient", grad.len()),
    ] {
        if got != n {
            return Err(RaycastError::TensorShape {
                what,
                expected: n,
                got,
                horizons: 1,
                length: 1,
                width: n,
            });
        }
    }
    let cells = traversed.iter().filter(|&&t| t).count();
    grad.fill(0.0);
    if cells == 0 {
        return Ok((0.0, 0));
    }
    let inv_n = 1.0 / cells as f64;
    let mut sum = 0.0f64;
    for (((&x, &g), &t), d) in freespace_logits
        .iter()
        .zip(gt_freespace)
        .zip(traversed)
        .zip(grad.iter_mut())
    {
        if !t {
            continue;
        }
        let x = f64::from(x);
        // softplus(x) - x y as softplus(-x) (free) or softplus(x) (not free): no cancellation
        let (z, y) = if g == FREE { (-x, 1.0) } else { (x, 0.0) };
        let e = (-z.abs()).exp();
        sum += z.max(0.0) + e.ln_1p();
        let sig = if x >= 0.0 {
            1.0 / (1.0 + (-x).exp())
        } else {
            let ex = x.exp();
            ex / (1.0 + ex)
        };
        *d = ((sig - y) * inv_n) as f32;
    }
    Ok((sum * inv_n, cells))
}

/// The FF variant's evaluation (ALGORITHMS.md §5 with the head read as freespace logits):
/// the ground-truth freespace of the rays, and per horizon BCE, F1 and AP of the score
/// `sigmoid(f)` over the traversed cells (and over all cells), and abs-rel of the distance
/// rendered from the densities `softplus(-3 f)` (the sharpened P(not free) of each cell,
/// `1 - sigmoid(f)`, as §5 takes it, without raymax) over the rays that end on the freespace
/// contour. The traversed cells are those some ray crosses up to the grid edge, as for the
/// raymax variant. occ-raycast's `ForecastEvaluator` with [`Head::Freespace`].
#[derive(Debug, Default)]
pub struct FreespaceEvaluator {
    inner: ForecastEvaluator,
}

impl FreespaceEvaluator {
    /// Empty; buffers grow on first use.
    pub fn new() -> FreespaceEvaluator {
        FreespaceEvaluator::default()
    }

    /// The ground-truth freespace `[T, L, W]` of the last evaluation.
    pub fn gt_freespace(&self) -> &[i8] {
        self.inner.gt_freespace()
    }

    /// `[T, L, W]`: whether some ray of the last evaluation traverses the cell.
    pub fn traversed(&self) -> &[bool] {
        &self.inner.raymax().mask
    }

    /// The ground-truth freespace of `rays` and the traversed cells, for the loss (no
    /// metrics): `ForecastEvaluator::prepare_loss`.
    pub fn prepare_loss(
        &mut self,
        dims: &GridDims,
        freespace_logits: &[f32],
        rays: &[Rays],
    ) -> Result<(), EvaluateError> {
        self.inner.prepare_loss(dims, freespace_logits, rays)
    }

    /// Evaluates freespace logits `[T, L, W]` against `rays[t]`, the rays of the sweep at
    /// each forecast time, and adds one sample per horizon to `acc`. Returns the
    /// per-horizon metrics of this sample.
    pub fn evaluate(
        &mut self,
        dims: &GridDims,
        freespace_logits: &[f32],
        rays: &[Rays],
        acc: &mut MetricsAccumulator,
    ) -> Result<Vec<SampleMetrics>, EvaluateError> {
        self.inner
            .evaluate_head(dims, Head::Freespace, freespace_logits, rays, acc)
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used)]

    use super::*;
    use occ_raycast::{OCCUPIED, UNKNOWN};

    fn bce_f64(x: f64, y: f64) -> f64 {
        x.max(0.0) - x * y + (-x.abs()).exp().ln_1p()
    }

    /// The FF loss in f64, the reference of the finite differences.
    fn reference(gt: &[i8], traversed: &[bool], f: &[f64]) -> f64 {
        let mut sum = 0.0;
        let mut n = 0;
        for ((&g, &t), &x) in gt.iter().zip(traversed).zip(f) {
            if !t {
                continue;
            }
            sum += bce_f64(x, if g == FREE { 1.0 } else { 0.0 });
            n += 1;
        }
        sum / n as f64
    }

    /// Two horizons of a 3 x 4 grid with all three classes; every seventh cell is not
    /// traversed, unknown cells among both.
    fn labelled_grid() -> (Vec<i8>, Vec<bool>) {
        let gt: Vec<i8> = (0..24)
            .map(|i| [FREE, OCCUPIED, UNKNOWN, FREE, OCCUPIED][i % 5])
            .collect();
        let traversed: Vec<bool> = (0..24).map(|i| i % 7 != 3).collect();
        (gt, traversed)
    }

    #[test]
    fn freespace_bce_gradient_matches_finite_differences() {
        let (gt, traversed) = labelled_grid();
        assert!((0..24).any(|i| gt[i] == UNKNOWN && traversed[i]));
        assert!((0..24).any(|i| gt[i] == UNKNOWN && !traversed[i]));
        let f: Vec<f32> = (0..24).map(|i| ((i * 7 % 11) as f32 - 5.0) * 0.7).collect();
        let mut grad = vec![1.0f32; 24];
        let (loss, n) = freespace_bce(&gt, &traversed, &f, &mut grad).unwrap();
        assert_eq!(n, traversed.iter().filter(|&&t| t).count());
        let f64s: Vec<f64> = f.iter().map(|&x| f64::from(x)).collect();
        assert!(
            (loss - reference(&gt, &traversed, &f64s)).abs() < 1e-6,
            "{loss}"
        );
        let h = 1e-5;
        for c in 0..24 {
            let mut p = f64s.clone();
            let mut m = f64s.clone();
            p[c] += h;
            m[c] -= h;
            let fd = (reference(&gt, &traversed, &p) - reference(&gt, &traversed, &m)) / (2.0 * h);
            let g = f64::from(grad[c]);
            assert!((fd - g).abs() < 1e-6, "cell {c}: fd {fd} vs grad {g}");
            if !traversed[c] {
                assert_eq!(grad[c], 0.0, "untraversed cells take no part");
            } else if gt[c] == UNKNOWN {
                // an unseen cell is not free: the gradient raises its P(not free)
                assert!(grad[c] > 0.0, "cell {c}: {}", grad[c]);
            }
        }
    }

    #[test]
    fn a_perfect_freespace_forecast_has_near_zero_loss_and_gradient() {
        let gt: Vec<i8> = (0..40).map(|i| [FREE, OCCUPIED, UNKNOWN][i % 3]).collect();
        let traversed: Vec<bool> = (0..40).map(|i| i % 4 != 0).collect();
        let perfect: Vec<f32> = gt
            .iter()
            .map(|&g| if g == FREE { 12.0 } else { -12.0 })
            .collect();
        let wrong: Vec<f32> = perfect.iter().map(|&x| -x).collect();
        let mut grad = vec![0.0f32; 40];
        let (good, _) = freespace_bce(&gt, &traversed, &perfect, &mut grad).unwrap();
        assert!(good < 1e-4, "{good}");
        assert!(grad.iter().all(|g| g.abs() < 1e-6), "{grad:?}");
        let (bad, _) = freespace_bce(&gt, &traversed, &wrong, &mut grad).unwrap();
        assert!(bad > 10.0, "{bad}");
        // descent direction: the gradient points from the wrong forecast away from the truth
        for ((&g, &x), &t) in grad.iter().zip(&wrong).zip(&traversed) {
            if t {
                assert!(g * x > 0.0, "{g} at {x}");
            } else {
                assert_eq!(g, 0.0);
            }
        }
        // the all-free forecast is not a minimum where unseen cells are traversed
        let all_free = vec![12.0f32; 40];
        let (free_loss, _) = freespace_bce(&gt, &traversed, &all_free, &mut grad).unwrap();
        assert!(free_loss > 5.0, "{free_loss}");
        // nothing traversed: no loss, no gradient
        let (none, n) = freespace_bce(&[FREE; 4], &[false; 4], &[3.0; 4], &mut grad[..4]).unwrap();
        assert_eq!((none, n), (0.0, 0));
        assert!(freespace_bce(&gt[1..], &traversed, &perfect, &mut grad).is_err());
        assert!(freespace_bce(&gt, &traversed[1..], &perfect, &mut grad).is_err());
        assert!(freespace_bce(&gt, &traversed, &perfect, &mut grad[1..]).is_err());
    }

    #[test]
    fn variant_names_round_trip() {
        for v in LossVariant::ALL {
            assert_eq!(LossVariant::from_name(v.name()), Some(v));
        }
        assert_eq!(LossVariant::from_name("il"), None);
        assert_eq!(LossVariant::default(), LossVariant::Ours);
    }
}
