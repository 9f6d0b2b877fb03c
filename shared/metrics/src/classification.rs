//! BCE, F1 and AP of freespace scores against freespace labels.

use serde::Serialize;

use crate::MetricsError;

/// The clipping of [`binary_cross_entropy`]: scikit-learn's `np.finfo(float32).eps`.
pub const BCE_CLIP_EPS: f32 = f32::EPSILON;

/// [`f1_score`] predicts a cell free when its score is strictly above this.
pub const F1_THRESHOLD: f32 = 0.5;

/// Points of the F1 curve: [`F1_CURVE_OFFSETS_LOGIT`]'s length.
pub const F1_CURVE_LEN: usize = 25;

/// The occupancy-logit offsets at which [`classification_metrics`] also reports F1, from
/// -4 to +4, in steps of 0.25 within ±2 and of 0.5 beyond (entry [`F1_CURVE_ZERO`], offset 0,
/// is [`f1_score`]). F1 at offset `b` is the
/// F1 the forecast would have if `b` were added to every occupancy logit: since the
/// raymax is a running maximum, that shifts every cell's freespace logit by `-b`, so a
/// cell is predicted free when its score is strictly above `sigmoid(b)`. The curve is what
/// a decision threshold is calibrated on (`occ calibrate`).
pub const F1_CURVE_OFFSETS_LOGIT: [f32; F1_CURVE_LEN] = [
    -4.0, -3.5, -3.0, -2.5, -2.0, -1.75, -1.5, -1.25, -1.0, -0.75, -0.5, -0.25, 0.0, 0.25, 0.5,
    0.75, 1.0, 1.25, 1.5, 1.75, 2.0, 2.5, 3.0, 3.5, 4.0,
];

/// The index of offset 0 in [`F1_CURVE_OFFSETS_LOGIT`].
pub const F1_CURVE_ZERO: usize = 12;

/// The score threshold of F1 at occupancy-logit offset `offset` ([`F1_CURVE_OFFSETS_LOGIT`]):
/// `sigmoid(offset)`, exactly [`F1_THRESHOLD`] at 0.
pub fn f1_threshold_at_offset(offset: f32) -> f32 {
    1.0 / (1.0 + (-offset).exp())
}

/// BCE, F1 and AP of one selection of cells.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ClassificationMetrics {
    /// [`binary_cross_entropy`].
    pub bce: f64,
    /// [`f1_score`].
    pub f1: f64,
    /// [`average_precision`].
    pub ap: f64,
    /// F1 at each of [`F1_CURVE_OFFSETS_LOGIT`] (entry [`F1_CURVE_ZERO`] equals `f1`).
    pub f1_curve: [f64; F1_CURVE_LEN],
}

/// Reusable buffer of [`average_precision_in`] and [`classification_metrics`]; after the
/// first call of a given size they no longer allocate.
#[derive(Debug, Default)]
pub struct Scratch {
    pairs: Vec<(f32, bool)>,
}

/// Checks the lengths and yields the selected `(index, label, score)` triples.
fn selected<'a>(
    labels_free: &'a [bool],
    scores_free: &'a [f32],
    mask: Option<&'a [bool]>,
) -> Result<impl Iterator<Item = (usize, bool, f32)> + 'a, MetricsError> {
    if labels_free.len() != scores_free.len() {
        return Err(MetricsError::LengthMismatch {
            what: "labels",
            expected: scores_free.len(),
            got: labels_free.len(),
        });
    }
    if let Some(mask) = mask
        && mask.len() != scores_free.len()
    {
        return Err(MetricsError::LengthMismatch {
            what: "mask",
            expected: scores_free.len(),
            got: mask.len(),
        });
    }
    Ok(labels_free
        .iter()
        .zip(scores_free)
        .enumerate()
        .filter(move |(i, _)| mask.is_none_or(|m| m[*i]))
        .map(|(i, (&label, &score))| (i, label, score)))
}

fn check_finite(index: usize, value: f32) -> Result<(), MetricsError> {
    if value.is_finite() {
        Ok(())
    } else {
        Err(MetricsError::NonFiniteScore { index, value })
    }
}

/// `-ln p` of one cell, `p` the clipped probability of its label (see the crate docs).
#[inline]
fn cell_log_loss(label_free: bool, score_free: f32) -> f64 {
    let p = if label_free {
        score_free
    } else {
        1.0 - score_free
    };
    -f64::from(p.clamp(BCE_CLIP_EPS, 1.0 - BCE_CLIP_EPS)).ln()
}

/// Log loss, as `sklearn.metrics.log_loss` on `float32` scores (crate docs). `mask`
/// selects the cells (`None`: all).
pub fn binary_cross_entropy(
    labels_free: &[bool],
    scores_free: &[f32],
    mask: Option<&[bool]>,
) -> Result<f64, MetricsError> {
    let mut sum = 0.0;
    let mut n = 0usize;
    for (i, label, score) in selected(labels_free, scores_free, mask)? {
        check_probability(i, score)?;
        sum += cell_log_loss(label, score);
        n += 1;
    }
    if n == 0 {
        return Err(MetricsError::Empty { what: "BCE" });
    }
    Ok(sum / n as f64)
}

fn check_probability(index: usize, value: f32) -> Result<(), MetricsError> {
    check_finite(index, value)?;
    if (0.0..=1.0).contains(&value) {
        Ok(())
    } else {
        Err(MetricsError::ScoreOutOfRange { index, value })
    }
}

/// Confusion counts at [`F1_THRESHOLD`].
#[derive(Debug, Default, Clone, Copy)]
struct Counts {
    tp: u64,
    fp: u64,
    fn_: u64,
}

impl Counts {
    #[inline]
    fn add(&mut self, label_free: bool, score_free: f32) {
        let predicted = score_free > F1_THRESHOLD;
        self.tp += u64::from(label_free && predicted);
        self.fp += u64::from(!label_free && predicted);
        self.fn_ += u64::from(label_free && !predicted);
    }

    fn f1(&self) -> f64 {
        let den = 2 * self.tp + self.fp + self.fn_;
        if den == 0 {
            0.0
        } else {
            (2 * self.tp) as f64 / den as f64
        }
    }
}

/// F1 of "free if score > 0.5", as `sklearn.metrics.f1_score(labels, scores > 0.5)`
/// (crate docs). `mask` selects the cells (`None`: all).
pub fn f1_score(
    labels_free: &[bool],
    scores_free: &[f32],
    mask: Option<&[bool]>,
) -> Result<f64, MetricsError> {
    let mut counts = Counts::default();
    let mut n = 0usize;
    for (i, label, score) in selected(labels_free, scores_free, mask)? {
        check_finite(i, score)?;
        counts.add(label, score);
        n += 1;
    }
    if n == 0 {
        return Err(MetricsError::Empty { what: "F1" });
    }
    Ok(counts.f1())
}

/// Average precision, as `sklearn.metrics.average_precision_score(labels, scores)`
/// (crate docs). Allocates; use [`average_precision_in`] to reuse a buffer.
pub fn average_precision(
    labels_free: &[bool],
    scores_free: &[f32],
    mask: Option<&[bool]>,
) -> Result<f64, MetricsError> {
    average_precision_in(&mut Scratch::default(), labels_free, scores_free, mask)
}

/// [`average_precision`] with a reusable buffer.
pub fn average_precision_in(
    scratch: &mut Scratch,
    labels_free: &[bool],
    scores_free: &[f32],
    mask: Option<&[bool]>,
) -> Result<f64, MetricsError> {
    scratch.pairs.clear();
    for (i, label, score) in selected(labels_free, scores_free, mask)? {
        check_finite(i, score)?;
        scratch.pairs.push((score, label));
    }
    ap_of_pairs(&mut scratch.pairs)
}

/// AP of (score, label) pairs, all scores finite; sorts `pairs`.
fn ap_of_pairs(pairs: &mut [(f32, bool)]) -> Result<f64, MetricsError> {
    if pairs.is_empty() {
        return Err(MetricsError::Empty { what: "AP" });
    }
    let positives = pairs.iter().filter(|p| p.1).count();
    if positives == 0 {
        // scikit-learn sets recall to 1 everywhere, so AP is the precision at the highest
        // score, which is 0 without positives.
        return Ok(0.0);
    }
    pairs.sort_unstable_by(|a, b| b.0.total_cmp(&a.0));
    let positives = positives as f64;
    let (mut tp, mut seen) = (0u64, 0u64);
    let (mut ap, mut prev_recall) = (0.0, 0.0);
    let mut k = 0;
    while k < pairs.len() {
        // One threshold per distinct score (-0.0 == 0.0, as in numpy).
        let threshold = pairs[k].0;
        while k < pairs.len() && pairs[k].0 == threshold {
            tp += u64::from(pairs[k].1);
            seen += 1;
            k += 1;
        }
        let precision = tp as f64 / seen as f64;
        let recall = tp as f64 / positives;
        ap += (recall - prev_recall) * precision;
        prev_recall = recall;
    }
    Ok(ap.max(0.0))
}

/// F1 at each of [`F1_CURVE_OFFSETS_LOGIT`] from `pairs` sorted by descending score (as
/// [`ap_of_pairs`] leaves them when there is a positive); all 0 without a positive.
fn f1_curve_of_sorted(pairs: &[(f32, bool)]) -> [f64; F1_CURVE_LEN] {
    let positives = pairs.iter().filter(|p| p.1).count() as u64;
    let mut curve = [0.0; F1_CURVE_LEN];
    if positives == 0 {
        return curve;
    }
    let (mut tp, mut seen, mut k) = (0u64, 0u64, 0usize);
    // The largest offset has the highest threshold: walk the thresholds downwards.
    for (slot, &offset) in curve.iter_mut().zip(&F1_CURVE_OFFSETS_LOGIT).rev() {
        let threshold = f1_threshold_at_offset(offset);
        while k < pairs.len() && pairs[k].0 > threshold {
            tp += u64::from(pairs[k].1);
            seen += 1;
            k += 1;
        }
        // 2 tp / (2 tp + fp + fn), with fp = seen - tp and fn = positives - tp.
        *slot = (2 * tp) as f64 / (seen + positives) as f64;
    }
    curve
}

/// BCE, F1 and AP in one pass over the selected cells plus one sort.
pub fn classification_metrics(
    scratch: &mut Scratch,
    labels_free: &[bool],
    scores_free: &[f32],
    mask: Option<&[bool]>,
) -> Result<ClassificationMetrics, MetricsError> {
    scratch.pairs.clear();
    let mut counts = Counts::default();
    let mut bce_sum = 0.0;
    for (i, label, score) in selected(labels_free, scores_free, mask)? {
        check_probability(i, score)?;
        bce_sum += cell_log_loss(label, score);
        counts.add(label, score);
        scratch.pairs.push((score, label));
    }
    let n = scratch.pairs.len();
    if n == 0 {
        return Err(MetricsError::Empty {
            what: "BCE, F1 and AP",
        });
    }
    let ap = ap_of_pairs(&mut scratch.pairs)?;
    Ok(ClassificationMetrics {
        bce: bce_sum / n as f64,
        f1: counts.f1(),
        ap,
        f1_curve: f1_curve_of_sorted(&scratch.pairs),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn f1_curve_offsets_are_sorted_with_zero_in_place() {
        assert_eq!(F1_CURVE_OFFSETS_LOGIT[F1_CURVE_ZERO], 0.0);
        assert!(F1_CURVE_OFFSETS_LOGIT.windows(2).all(|w| w[0] < w[1]));
    }

    #[test]
    fn f1_curve_by_hand() {
        let labels = [true, false, true, false, true];
        let scores = [0.9, 0.8, 0.6, 0.3, 0.1];
        let m = classification_metrics(&mut Scratch::default(), &labels, &scores, None).unwrap();
        assert_eq!(m.f1_curve[F1_CURVE_ZERO], m.f1);
        for (k, &offset) in F1_CURVE_OFFSETS_LOGIT.iter().enumerate() {
            let t = f1_threshold_at_offset(offset);
            let predicted: Vec<f32> = scores
                .iter()
                .map(|&s| if s > t { 1.0 } else { 0.0 })
                .collect();
            let want = f1_score(&labels, &predicted, None).unwrap();
            assert!((m.f1_curve[k] - want).abs() < 1e-12, "offset {offset}");
        }
        // sigmoid(-2) = 0.119: four cells free, tp 2 fp 2 fn 1; sigmoid(2) = 0.881: one, tp 1.
        assert!((m.f1_curve[4] - 4.0 / 7.0).abs() < 1e-12);
        assert!((m.f1_curve[20] - 0.5).abs() < 1e-12);
        let none = classification_metrics(&mut Scratch::default(), &[false; 3], &scores[..3], None);
        assert_eq!(none.unwrap().f1_curve, [0.0; F1_CURVE_LEN]);
    }

    #[test]
    fn ap_by_hand() {
        // Scores 0.9 (free), 0.8 (occupied), 0.7 (free): P = 1, 1/2, 2/3; R = 1/2, 1/2, 1.
        let ap = average_precision(&[true, false, true], &[0.9, 0.8, 0.7], None).unwrap();
        assert!((ap - (0.5 + 0.5 * 2.0 / 3.0)).abs() < 1e-12);
    }

    #[test]
    fn ties_enter_together() {
        // All tied: one threshold, precision 1/2, recall 1.
        let ap = average_precision(&[true, false], &[0.5, 0.5], None).unwrap();
        assert_eq!(ap, 0.5);
    }

    #[test]
    fn f1_threshold_is_strict() {
        assert_eq!(f1_score(&[true], &[0.5], None).unwrap(), 0.0);
        assert_eq!(f1_score(&[true], &[0.500_001], None).unwrap(), 1.0);
        assert_eq!(f1_score(&[false], &[0.2], None).unwrap(), 0.0);
    }

    #[test]
    fn bce_clips() {
        let bce = binary_cross_entropy(&[true, false], &[0.0, 1.0], None).unwrap();
        assert!((bce - -f64::from(f32::EPSILON).ln()).abs() < 1e-9);
    }

    #[test]
    fn mask_selects() {
        let labels = [true, false, true];
        let scores = [0.9, 0.9, 0.1];
        let mask = [true, false, false];
        assert_eq!(f1_score(&labels, &scores, Some(&mask)).unwrap(), 1.0);
        assert_eq!(
            average_precision(&labels, &scores, Some(&mask)).unwrap(),
            1.0
        );
        // A NaN outside the mask does not matter.
        let scores = [0.9, f32::NAN, 0.1];
        assert!(binary_cross_entropy(&labels, &scores, Some(&mask)).is_ok());
        assert!(matches!(
            binary_cross_entropy(&labels, &scores, None),
            Err(MetricsError::NonFiniteScore { index: 1, .. })
        ));
    }

    #[test]
    fn bad_input() {
        assert!(matches!(
            f1_score(&[true], &[0.1, 0.2], None),
            Err(MetricsError::LengthMismatch {
                what: "labels",
                expected: 2,
                got: 1
            })
        ));
        assert!(matches!(
            f1_score(&[true, true], &[0.1, 0.2], Some(&[true])),
            Err(MetricsError::LengthMismatch { what: "mask", .. })
        ));
        assert!(matches!(
            average_precision(&[true], &[0.1], Some(&[false])),
            Err(MetricsError::Empty { .. })
        ));
        assert!(matches!(
            binary_cross_entropy(&[true], &[1.5], None),
            Err(MetricsError::ScoreOutOfRange { index: 0, .. })
        ));
        assert!(matches!(
            average_precision(&[true], &[f32::INFINITY], None),
            Err(MetricsError::NonFiniteScore { index: 0, .. })
        ));
    }

    #[test]
    fn combined_matches_separate() {
        let labels: Vec<bool> = (0..200).map(|i| (i * 7919) % 3 == 0).collect();
        let scores: Vec<f32> = (0..200)
            .map(|i| ((i * 104_729) % 101) as f32 / 100.0)
            .collect();
        let mask: Vec<bool> = (0..200).map(|i| i % 5 != 0).collect();
        let m =
            classification_metrics(&mut Scratch::default(), &labels, &scores, Some(&mask)).unwrap();
        assert_eq!(
            m.bce,
            binary_cross_entropy(&labels, &scores, Some(&mask)).unwrap()
        );
        assert_eq!(m.f1, f1_score(&labels, &scores, Some(&mask)).unwrap());
        assert_eq!(
            m.ap,
            average_precision(&labels, &scores, Some(&mask)).unwrap()
        );
    }
}
