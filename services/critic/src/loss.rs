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
//! - [`LossVariant::Ff`] (the FF baseline, ALGORITHMS.md §9): the head is read directly as
//!   freespace logits `f`, `P(free) = sigmoid(f)`, no raycast; the loss is the BCE of
//!   `sigmoid(f)` against `1[cell is free]` over the **labelled** cells (ground truth free
//!   or occupied; unknown cells take no part), mean over the labelled cells of all
//!   horizons (the raymax BCE's normalisation: one mean over every cell in the loss, not a
//!   mean of per-horizon means); gradient `(sigmoid(f) - y) / N` on labelled cells, 0
//!   elsewhere ([`freespace_bce`]).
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
use occ_raycast::{FREE, GridDims, OCCUPIED, RaycastError, Rays};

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
    /// Cells in the loss: traversed cells (`Ours`) or labelled cells (`Ff`), all horizons.
    pub cells: usize,
    /// d(loss)/d(head), `[T, L, W]`.
    pub grad_occ: Vec<f32>,
}

/// The FF loss (module documentation): BCE of `sigmoid(freespace_logits)` against
/// `1[gt is free]` over the labelled cells of `gt_freespace` (free or occupied), mean over
/// them; the gradient goes to `grad` (overwritten, 0 on unlabelled cells). Returns the loss
/// (0 when no cell is labelled) and the number of labelled cells. Each term is taken in f64,
/// in a form without cancellation (`softplus(-f)` for free cells, `softplus(f)` for
/// occupied ones).
pub fn freespace_bce(
    gt_freespace: &[i8],
    freespace_logits: &[f32],
    grad: &mut [f32],
) -> Result<(f64, usize), RaycastError> {
    let n = freespace_logits.len();
    for (what, got) in [
        ("ground-truth freespace", gt_freespace.len()),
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
    let labelled = gt_freespace
        .iter()
        .filter(|&&g| g == FREE || g == OCCUPIED)
        .count();
    grad.fill(0.0);
    if labelled == 0 {
        return Ok((0.0, 0));
    }
    let inv_n = 1.0 / labelled as f64;
    let mut sum = 0.0f64;
    for ((&x, &g), d) in freespace_logits
        .iter()
        .zip(gt_freespace)
        .zip(grad.iter_mut())
    {
        let x = f64::from(x);
        // softplus(x) - x y as softplus(-x) (free) or softplus(x) (occupied): no cancellation
        let (z, y) = match g {
            FREE => (-x, 1.0),
            OCCUPIED => (x, 0.0),
            _ => continue,
        };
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
    Ok((sum * inv_n, labelled))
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

    /// The ground-truth freespace of `rays` alone, for the loss (no metrics):
    /// `ForecastEvaluator::prepare_loss` with [`Head::Freespace`].
    pub fn prepare_loss(
        &mut self,
        dims: &GridDims,
        freespace_logits: &[f32],
        rays: &[Rays],
    ) -> Result<(), EvaluateError> {
        self.inner
            .prepare_loss(dims, Head::Freespace, freespace_logits, rays)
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
    use occ_raycast::UNKNOWN;

    fn bce_f64(x: f64, y: f64) -> f64 {
        x.max(0.0) - x * y + (-x.abs()).exp().ln_1p()
    }

    /// The FF loss in f64, the reference of the finite differences.
    fn reference(gt: &[i8], f: &[f64]) -> f64 {
        let mut sum = 0.0;
        let mut n = 0;
        for (&g, &x) in gt.iter().zip(f) {
            let y = match g {
                FREE => 1.0,
                OCCUPIED => 0.0,
                _ => continue,
            };
            sum += bce_f64(x, y);
            n += 1;
        }
        sum / f64::from(n)
    }

    #[test]
    fn freespace_bce_gradient_matches_finite_differences() {
        // two horizons of a 3 x 4 grid: all three classes
        let gt: Vec<i8> = (0..24)
            .map(|i| [FREE, OCCUPIED, UNKNOWN, FREE, OCCUPIED][i % 5])
            .collect();
        let f: Vec<f32> = (0..24).map(|i| ((i * 7 % 11) as f32 - 5.0) * 0.7).collect();
        let mut grad = vec![1.0f32; 24];
        let (loss, n) = freespace_bce(&gt, &f, &mut grad).unwrap();
        assert_eq!(n, gt.iter().filter(|&&g| g != UNKNOWN).count());
        let f64s: Vec<f64> = f.iter().map(|&x| f64::from(x)).collect();
        assert!((loss - reference(&gt, &f64s)).abs() < 1e-6, "{loss}");
        let h = 1e-5;
        for c in 0..24 {
            let mut p = f64s.clone();
            let mut m = f64s.clone();
            p[c] += h;
            m[c] -= h;
            let fd = (reference(&gt, &p) - reference(&gt, &m)) / (2.0 * h);
            let g = f64::from(grad[c]);
            assert!((fd - g).abs() < 1e-6, "cell {c}: fd {fd} vs grad {g}");
            if gt[c] == UNKNOWN {
                assert_eq!(grad[c], 0.0, "unknown cells take no part");
            }
        }
    }

    #[test]
    fn a_perfect_freespace_forecast_has_near_zero_loss_and_gradient() {
        let gt: Vec<i8> = (0..40).map(|i| [FREE, OCCUPIED, UNKNOWN][i % 3]).collect();
        let perfect: Vec<f32> = gt
            .iter()
            .map(|&g| match g {
                FREE => 12.0,
                OCCUPIED => -12.0,
                _ => 0.0,
            })
            .collect();
        let wrong: Vec<f32> = perfect.iter().map(|&x| -x).collect();
        let mut grad = vec![0.0f32; 40];
        let (good, _) = freespace_bce(&gt, &perfect, &mut grad).unwrap();
        assert!(good < 1e-4, "{good}");
        assert!(grad.iter().all(|g| g.abs() < 1e-6), "{grad:?}");
        let (bad, _) = freespace_bce(&gt, &wrong, &mut grad).unwrap();
        assert!(bad > 10.0, "{bad}");
        // descent direction: the gradient points from the wrong forecast away from the truth
        for ((&g, &x), &t) in grad.iter().zip(&wrong).zip(&gt) {
            if t != UNKNOWN {
                assert!(g * x > 0.0, "{g} at {x}");
            }
        }
        // nothing labelled: no loss, no gradient
        let (none, n) = freespace_bce(&[UNKNOWN; 4], &[3.0; 4], &mut grad[..4]).unwrap();
        assert_eq!((none, n), (0.0, 0));
        assert!(freespace_bce(&gt[1..], &perfect, &mut grad).is_err());
        assert!(freespace_bce(&gt, &perfect, &mut grad[1..]).is_err());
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
