//! Averaging per forecast time over samples, then over forecast times (ALGORITHMS.md §5).

use serde::Serialize;

use crate::{
    AbsRelDistance, ClassificationMetrics, F1_CURVE_LEN, MetricsError, Scratch, abs_rel_distance,
    classification_metrics,
};

/// The averaged values of one [`ClassificationMetrics`]: bce, f1, ap, then the F1 curve.
const SLOTS: usize = 3 + F1_CURVE_LEN;

/// Words of one forecast time in [`MetricsAccumulator::to_words`].
const WORDS_PER_HORIZON: usize = 4 + 2 * SLOTS;

/// One sample at one forecast time. The cell slices have one entry per BEV cell.
#[derive(Debug, Clone, Copy)]
pub struct SampleInput<'a> {
    /// Ground-truth freespace: `true` for a free cell. In the all-cells variant every
    /// other cell (occupied and unknown) counts as not free.
    pub labels_free: &'a [bool],
    /// Forecast probability that the cell is free, `1 - P(not free)`.
    pub scores_free: &'a [f32],
    /// Cells traversed by at least one ray of this time's sweep.
    pub traversed: &'a [bool],
    /// Rendered distance of each evaluated ray.
    pub predicted_distance_m: &'a [f32],
    /// Measured distance of the same rays.
    pub measured_distance_m: &'a [f32],
}

/// The metrics of one sample at one forecast time.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct SampleMetrics {
    /// Over the traversed cells.
    pub traversed: ClassificationMetrics,
    /// Over all cells.
    pub all_cells: ClassificationMetrics,
    /// Over the given rays.
    pub abs_rel: AbsRelDistance,
}

#[derive(Debug, Clone, Copy, Default)]
struct Sums {
    samples: usize,
    traversed: [f64; SLOTS],
    all_cells: [f64; SLOTS],
    abs_rel_samples: usize,
    abs_rel: f64,
    rays_skipped: u64,
}

/// Averages of one forecast time over its samples.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct HorizonReport {
    /// Samples added at this time.
    pub samples: usize,
    /// Mean over samples, traversed cells; `None` without samples.
    pub traversed: Option<ClassificationMetrics>,
    /// Mean over samples, all cells; `None` without samples.
    pub all_cells: Option<ClassificationMetrics>,
    /// Mean over the samples that had at least one usable ray.
    pub abs_rel: Option<f64>,
    /// Samples that entered `abs_rel`.
    pub abs_rel_samples: usize,
    /// Rays skipped over all samples (measured distance not finite or not positive).
    pub rays_skipped: u64,
}

/// Means over the forecast times that have samples, of the per-time means.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct MeanReport {
    /// Forecast times that entered the classification means.
    pub horizons: usize,
    /// Traversed cells.
    pub traversed: Option<ClassificationMetrics>,
    /// All cells.
    pub all_cells: Option<ClassificationMetrics>,
    /// Abs-rel distance, over the times that have it.
    pub abs_rel: Option<f64>,
    /// Forecast times that entered `abs_rel`.
    pub abs_rel_horizons: usize,
}

/// Per-time and overall figures.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct MetricsReport {
    /// One entry per forecast time, in order.
    pub per_horizon: Vec<HorizonReport>,
    /// Means over forecast times.
    pub mean: MeanReport,
}

/// Accumulates [`SampleMetrics`] per forecast time.
#[derive(Debug)]
pub struct MetricsAccumulator {
    sums: Vec<Sums>,
    scratch: Scratch,
}

fn as_array(m: &ClassificationMetrics) -> [f64; SLOTS] {
    let mut a = [0.0; SLOTS];
    a[..3].copy_from_slice(&[m.bce, m.f1, m.ap]);
    a[3..].copy_from_slice(&m.f1_curve);
    a
}

fn from_array(a: [f64; SLOTS]) -> ClassificationMetrics {
    let mut f1_curve = [0.0; F1_CURVE_LEN];
    f1_curve.copy_from_slice(&a[3..]);
    ClassificationMetrics {
        bce: a[0],
        f1: a[1],
        ap: a[2],
        f1_curve,
    }
}

fn mean3(sum: [f64; SLOTS], n: usize) -> Option<ClassificationMetrics> {
    (n > 0).then(|| from_array(sum.map(|s| s / n as f64)))
}

impl MetricsAccumulator {
    /// An empty accumulator for `horizons` forecast times.
    pub fn new(horizons: usize) -> Result<MetricsAccumulator, MetricsError> {
        if horizons == 0 {
            return Err(MetricsError::ZeroHorizons);
        }
        Ok(MetricsAccumulator {
            sums: vec![Sums::default(); horizons],
            scratch: Scratch::default(),
        })
    }

    /// Number of forecast times.
    pub fn horizons(&self) -> usize {
        self.sums.len()
    }

    /// The sums so far as words (counts, and every `f64` as its bits), so that a process
    /// that continues another's run ([`Self::from_words`]) gives the same report to the
    /// bit.
    pub fn to_words(&self) -> Vec<u64> {
        let mut out = Vec::with_capacity(self.sums.len() * WORDS_PER_HORIZON);
        for s in &self.sums {
            out.extend([
                s.samples as u64,
                s.abs_rel_samples as u64,
                s.rays_skipped,
                s.abs_rel.to_bits(),
            ]);
            out.extend(s.traversed.iter().chain(&s.all_cells).map(|v| v.to_bits()));
        }
        out
    }

    /// An accumulator for `horizons` forecast times holding the sums of
    /// [`Self::to_words`]; an error when the words are not of that many times.
    pub fn from_words(horizons: usize, words: &[u64]) -> Result<MetricsAccumulator, MetricsError> {
        let mut acc = MetricsAccumulator::new(horizons)?;
        if words.len() != horizons * WORDS_PER_HORIZON {
            return Err(MetricsError::StateSize {
                expected: horizons * WORDS_PER_HORIZON,
                got: words.len(),
            });
        }
        for (s, w) in acc
            .sums
            .iter_mut()
            .zip(words.chunks_exact(WORDS_PER_HORIZON))
        {
            s.samples = usize::try_from(w[0]).unwrap_or(usize::MAX);
            s.abs_rel_samples = usize::try_from(w[1]).unwrap_or(usize::MAX);
            s.rays_skipped = w[2];
            s.abs_rel = f64::from_bits(w[3]);
            for (dst, &src) in s.traversed.iter_mut().zip(&w[4..4 + SLOTS]) {
                *dst = f64::from_bits(src);
            }
            for (dst, &src) in s.all_cells.iter_mut().zip(&w[4 + SLOTS..]) {
                *dst = f64::from_bits(src);
            }
        }
        Ok(acc)
    }

    /// Computes one sample's metrics at forecast time `horizon` and adds them. On error
    /// nothing is added.
    pub fn add(
        &mut self,
        horizon: usize,
        input: &SampleInput<'_>,
    ) -> Result<SampleMetrics, MetricsError> {
        let horizons = self.sums.len();
        if horizon >= horizons {
            return Err(MetricsError::HorizonOutOfRange { horizon, horizons });
        }
        let traversed = classification_metrics(
            &mut self.scratch,
            input.labels_free,
            input.scores_free,
            Some(input.traversed),
        )?;
        let all_cells = classification_metrics(
            &mut self.scratch,
            input.labels_free,
            input.scores_free,
            None,
        )?;
        let abs_rel = abs_rel_distance(input.predicted_distance_m, input.measured_distance_m)?;
        let sample = SampleMetrics {
            traversed,
            all_cells,
            abs_rel,
        };
        self.add_metrics(horizon, &sample)?;
        Ok(sample)
    }

    /// Adds metrics computed elsewhere (for example in parallel) at forecast time `horizon`.
    pub fn add_metrics(
        &mut self,
        horizon: usize,
        sample: &SampleMetrics,
    ) -> Result<(), MetricsError> {
        let horizons = self.sums.len();
        let sums = self
            .sums
            .get_mut(horizon)
            .ok_or(MetricsError::HorizonOutOfRange { horizon, horizons })?;
        sums.samples += 1;
        for (s, v) in sums.traversed.iter_mut().zip(as_array(&sample.traversed)) {
            *s += v;
        }
        for (s, v) in sums.all_cells.iter_mut().zip(as_array(&sample.all_cells)) {
            *s += v;
        }
        if let Some(abs_rel) = sample.abs_rel.mean {
            sums.abs_rel += abs_rel;
            sums.abs_rel_samples += 1;
        }
        sums.rays_skipped += sample.abs_rel.rays_skipped as u64;
        Ok(())
    }

    /// Per-time means over samples and their means over times.
    pub fn report(&self) -> MetricsReport {
        let per_horizon: Vec<HorizonReport> = self
            .sums
            .iter()
            .map(|s| HorizonReport {
                samples: s.samples,
                traversed: mean3(s.traversed, s.samples),
                all_cells: mean3(s.all_cells, s.samples),
                abs_rel: (s.abs_rel_samples > 0).then(|| s.abs_rel / s.abs_rel_samples as f64),
                abs_rel_samples: s.abs_rel_samples,
                rays_skipped: s.rays_skipped,
            })
            .collect();
        let (mut traversed, mut all_cells, mut horizons) = ([0.0; SLOTS], [0.0; SLOTS], 0);
        let (mut abs_rel, mut abs_rel_horizons) = (0.0, 0);
        for h in &per_horizon {
            if let (Some(t), Some(a)) = (h.traversed, h.all_cells) {
                for (s, v) in traversed.iter_mut().zip(as_array(&t)) {
                    *s += v;
                }
                for (s, v) in all_cells.iter_mut().zip(as_array(&a)) {
                    *s += v;
                }
                horizons += 1;
            }
            if let Some(r) = h.abs_rel {
                abs_rel += r;
                abs_rel_horizons += 1;
            }
        }
        MetricsReport {
            per_horizon,
            mean: MeanReport {
                horizons,
                traversed: mean3(traversed, horizons),
                all_cells: mean3(all_cells, horizons),
                abs_rel: (abs_rel_horizons > 0).then(|| abs_rel / f64::from(abs_rel_horizons)),
                abs_rel_horizons: abs_rel_horizons as usize,
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sums_saved_as_words_continue_to_the_same_report() {
        const LABELS: [bool; 4] = [true, false, true, false];
        const TRAVERSED: [bool; 4] = [true, true, false, true];
        const A: [f32; 4] = [0.9, 0.2, 0.7, 0.4];
        const B: [f32; 4] = [0.3, 0.8, 0.6, 0.1];
        let sample = |scores: &'static [f32; 4], measured: &'static [f32; 1]| SampleInput {
            labels_free: &LABELS,
            scores_free: scores,
            traversed: &TRAVERSED,
            predicted_distance_m: &[1.3],
            measured_distance_m: measured,
        };
        let mut whole = MetricsAccumulator::new(2).unwrap();
        whole.add(0, &sample(&A, &[2.0])).unwrap();
        whole.add(1, &sample(&B, &[0.0])).unwrap();
        let words = whole.to_words();
        let mut continued = MetricsAccumulator::from_words(2, &words).unwrap();
        for acc in [&mut whole, &mut continued] {
            acc.add(0, &sample(&B, &[3.1])).unwrap();
        }
        assert_eq!(continued.report(), whole.report());
        assert_eq!(continued.to_words(), whole.to_words());
        assert!(matches!(
            MetricsAccumulator::from_words(3, &words),
            Err(MetricsError::StateSize { .. })
        ));
    }

    #[test]
    fn averages_per_horizon_then_over_horizons() {
        let mut acc = MetricsAccumulator::new(2).unwrap();
        let labels = [true, false, true, false];
        let traversed = [true, true, false, false];
        // Horizon 0, two samples: F1 over traversed cells 1 and 0.
        let good = [0.9, 0.1, 0.9, 0.9];
        let bad = [0.1, 0.9, 0.9, 0.9];
        for scores in [&good, &bad] {
            acc.add(
                0,
                &SampleInput {
                    labels_free: &labels,
                    scores_free: scores,
                    traversed: &traversed,
                    predicted_distance_m: &[1.0],
                    measured_distance_m: &[2.0],
                },
            )
            .unwrap();
        }
        // Horizon 1, one sample with F1 1 and no usable ray.
        acc.add(
            1,
            &SampleInput {
                labels_free: &labels,
                scores_free: &good,
                traversed: &traversed,
                predicted_distance_m: &[1.0],
                measured_distance_m: &[0.0],
            },
        )
        .unwrap();
        let r = acc.report();
        assert_eq!(r.per_horizon[0].samples, 2);
        assert_eq!(r.per_horizon[0].traversed.unwrap().f1, 0.5);
        assert_eq!(r.per_horizon[1].traversed.unwrap().f1, 1.0);
        assert_eq!(r.mean.traversed.unwrap().f1, 0.75);
        assert_eq!(r.per_horizon[0].abs_rel, Some(0.5));
        assert_eq!(r.per_horizon[1].abs_rel, None);
        assert_eq!(r.per_horizon[1].rays_skipped, 1);
        assert_eq!(r.mean.abs_rel, Some(0.5));
        assert_eq!(r.mean.abs_rel_horizons, 1);
        // All cells: good has tp 2 fp 1 fn 0 -> 0.8; bad tp 1 fp 2 fn 1 -> 0.4.
        assert!((r.per_horizon[0].all_cells.unwrap().f1 - 0.6).abs() < 1e-12);
        assert!(matches!(
            acc.add(
                2,
                &SampleInput {
                    labels_free: &labels,
                    scores_free: &good,
                    traversed: &traversed,
                    predicted_distance_m: &[],
                    measured_distance_m: &[],
                }
            ),
            Err(MetricsError::HorizonOutOfRange {
                horizon: 2,
                horizons: 2
            })
        ));
        assert!(matches!(
            MetricsAccumulator::new(0),
            Err(MetricsError::ZeroHorizons)
        ));
    }
}
