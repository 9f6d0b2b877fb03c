//! Precision and recall of ground labels against known ground (the simulator's).

use serde::Serialize;

use crate::GroundError;

/// Counts of predicted against true ground labels; ground is the positive class.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct LabelConfusion {
    /// Ground labelled ground.
    pub true_positive: u64,
    /// Not ground labelled ground.
    pub false_positive: u64,
    /// Ground labelled not ground.
    pub false_negative: u64,
    /// Not ground labelled not ground.
    pub true_negative: u64,
}

impl LabelConfusion {
    /// Adds one sweep's labels (one entry per point in each slice).
    pub fn add(&mut self, predicted: &[bool], truth: &[bool]) -> Result<(), GroundError> {
        if predicted.len() != truth.len() {
            return Err(GroundError::LengthMismatch {
                what: "predicted against true ground labels",
                left: predicted.len(),
                right: truth.len(),
            });
        }
        for (&p, &t) in predicted.iter().zip(truth) {
            match (p, t) {
                (true, true) => self.true_positive += 1,
                (true, false) => self.false_positive += 1,
                (false, true) => self.false_negative += 1,
                (false, false) => self.true_negative += 1,
            }
        }
        Ok(())
    }

    /// Adds the counts of another confusion.
    pub fn merge(&mut self, other: &LabelConfusion) {
        self.true_positive += other.true_positive;
        self.false_positive += other.false_positive;
        self.false_negative += other.false_negative;
        self.true_negative += other.true_negative;
    }

    /// `tp / (tp + fp)`; `None` when nothing was labelled ground.
    pub fn precision(&self) -> Option<f64> {
        ratio(self.true_positive, self.true_positive + self.false_positive)
    }

    /// `tp / (tp + fn)`; `None` when there is no true ground.
    pub fn recall(&self) -> Option<f64> {
        ratio(self.true_positive, self.true_positive + self.false_negative)
    }

    /// Total number of points counted.
    pub fn points(&self) -> u64 {
        self.true_positive + self.false_positive + self.false_negative + self.true_negative
    }
}

fn ratio(num: u64, den: u64) -> Option<f64> {
    // Counts stay far below 2^53, so the conversions are exact.
    (den > 0).then(|| num as f64 / den as f64)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn counts_and_ratios() {
        let mut c = LabelConfusion::default();
        c.add(&[true, true, false, false], &[true, false, true, false])
            .unwrap();
        assert_eq!(c.true_positive, 1);
        assert_eq!(c.false_positive, 1);
        assert_eq!(c.false_negative, 1);
        assert_eq!(c.true_negative, 1);
        assert_eq!(c.precision(), Some(0.5));
        assert_eq!(c.recall(), Some(0.5));
        assert_eq!(LabelConfusion::default().precision(), None);
        assert!(matches!(
            c.add(&[true], &[]),
            Err(GroundError::LengthMismatch {
                left: 1,
                right: 0,
                ..
            })
        ));
    }
}
