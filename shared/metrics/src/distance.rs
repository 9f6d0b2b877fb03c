//! The abs-rel distance error of rendered against measured ray lengths.

use serde::Serialize;

use crate::MetricsError;

/// The abs-rel distance of one sample and forecast time.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct AbsRelDistance {
    /// Mean of `|D - d| / d` over the rays used; `None` when no ray was usable.
    pub mean: Option<f64>,
    /// Rays that entered the mean.
    pub rays_used: usize,
    /// Rays skipped because their measured distance was not finite or not positive.
    pub rays_skipped: usize,
}

/// Mean of `|D - d| / d` over the rays, `D = predicted_m[i]`, `d = measured_m[i]`.
///
/// A ray whose measured distance is NaN, infinite, zero or negative is skipped and
/// counted; a NaN or infinite predicted distance is an error.
pub fn abs_rel_distance(
    predicted_m: &[f32],
    measured_m: &[f32],
) -> Result<AbsRelDistance, MetricsError> {
    if measured_m.len() != predicted_m.len() {
        return Err(MetricsError::LengthMismatch {
            what: "measured distances",
            expected: predicted_m.len(),
            got: measured_m.len(),
        });
    }
    let mut sum = 0.0;
    let (mut used, mut skipped) = (0usize, 0usize);
    for (index, (&pred, &meas)) in predicted_m.iter().zip(measured_m).enumerate() {
        if !pred.is_finite() {
            return Err(MetricsError::NonFiniteDistance { index, value: pred });
        }
        if !(meas.is_finite() && meas > 0.0) {
            skipped += 1;
            continue;
        }
        let (pred, meas) = (f64::from(pred), f64::from(meas));
        sum += (pred - meas).abs() / meas;
        used += 1;
    }
    Ok(AbsRelDistance {
        mean: (used > 0).then(|| sum / used as f64),
        rays_used: used,
        rays_skipped: skipped,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn by_hand_and_skips() {
        let r = abs_rel_distance(&[1.0, 3.0, 5.0, 2.0], &[2.0, 2.0, 0.0, f32::NAN]).unwrap();
        assert_eq!(r.rays_used, 2);
        assert_eq!(r.rays_skipped, 2);
        assert!((r.mean.unwrap() - 0.5).abs() < 1e-12);
        let none = abs_rel_distance(&[1.0], &[0.0]).unwrap();
        assert_eq!(none.mean, None);
        assert!(matches!(
            abs_rel_distance(&[f32::NAN], &[1.0]),
            Err(MetricsError::NonFiniteDistance { index: 0, .. })
        ));
        assert!(matches!(
            abs_rel_distance(&[1.0], &[]),
            Err(MetricsError::LengthMismatch { .. })
        ));
    }
}
