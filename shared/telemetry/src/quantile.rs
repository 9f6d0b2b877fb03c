//! Exact quantiles by the nearest-rank method.

use serde::{Deserialize, Serialize};

/// The `q`-quantile of `sorted` (ascending) by the nearest-rank method.
///
/// For `n` values the result is the value of rank `ceil(q * n)` (1-based), clamped to
/// `1..=n`; so `q = 0` gives the minimum, `q = 1` the maximum, the median of
/// `[1, 2, 3, 4]` is 2 and the p99 of `1..=100` is 99. The result is always one of the
/// samples (no interpolation). Returns `None` for an empty slice or a `q` outside `[0, 1]`
/// (NaN included).
pub fn quantile_nearest_rank<T: Copy>(sorted: &[T], q: f64) -> Option<T> {
    if sorted.is_empty() || !(0.0..=1.0).contains(&q) {
        return None;
    }
    let n = sorted.len();
    // A tiny tolerance keeps products like 0.99 * 100 (= 99.000...01 in binary) on rank 99.
    let rank = (q * n as f64 - 1e-9).ceil();
    let rank = if rank < 1.0 {
        1
    } else {
        (rank as usize).min(n)
    };
    sorted.get(rank - 1).copied()
}

/// Exact summary of a set of durations, in milliseconds; `None` where there are no samples.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Summary {
    /// Number of samples.
    pub samples: u64,
    /// Median (nearest rank), ms.
    pub p50_ms: Option<f64>,
    /// 99th percentile (nearest rank), ms.
    pub p99_ms: Option<f64>,
    /// Largest sample, ms.
    pub max_ms: Option<f64>,
    /// Arithmetic mean, ms.
    pub mean_ms: Option<f64>,
}

impl Summary {
    /// Summarize durations in nanoseconds (sorts `durations_ns` in place).
    pub fn from_ns(durations_ns: &mut [i64]) -> Self {
        durations_ns.sort_unstable();
        let to_ms = |ns: i64| ns as f64 / 1e6;
        let n = durations_ns.len();
        let mean_ms = if n == 0 {
            None
        } else {
            let sum_ns: i128 = durations_ns.iter().map(|&d| i128::from(d)).sum();
            Some(sum_ns as f64 / n as f64 / 1e6)
        };
        Self {
            samples: n as u64,
            p50_ms: quantile_nearest_rank(durations_ns, 0.5).map(to_ms),
            p99_ms: quantile_nearest_rank(durations_ns, 0.99).map(to_ms),
            max_ms: durations_ns.last().copied().map(to_ms),
            mean_ms,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_rank_against_hand_computed_values() {
        let v: Vec<i64> = (1..=10).collect();
        assert_eq!(quantile_nearest_rank(&v, 0.5), Some(5)); // ceil(5.0) = 5
        assert_eq!(quantile_nearest_rank(&v, 0.99), Some(10)); // ceil(9.9) = 10
        assert_eq!(quantile_nearest_rank(&v, 0.0), Some(1));
        assert_eq!(quantile_nearest_rank(&v, 1.0), Some(10));
        assert_eq!(quantile_nearest_rank(&v, 0.25), Some(3)); // ceil(2.5) = 3

        let h: Vec<i64> = (1..=100).collect();
        assert_eq!(quantile_nearest_rank(&h, 0.99), Some(99));
        assert_eq!(quantile_nearest_rank(&h, 0.5), Some(50));

        let two_hundred: Vec<i64> = (1..=200).collect();
        assert_eq!(quantile_nearest_rank(&two_hundred, 0.99), Some(198));

        assert_eq!(quantile_nearest_rank(&[1, 2, 3, 4], 0.5), Some(2));
        assert_eq!(quantile_nearest_rank(&[7], 0.99), Some(7));
        assert_eq!(quantile_nearest_rank::<i64>(&[], 0.5), None);
        assert_eq!(quantile_nearest_rank(&[1], f64::NAN), None);
        assert_eq!(quantile_nearest_rank(&[1], 1.5), None);
    }

    #[test]
    fn summary_in_ms() {
        let mut d = vec![3_000_000, 1_000_000, 2_000_000, 10_000_000];
        let s = Summary::from_ns(&mut d);
        assert_eq!(s.samples, 4);
        assert_eq!(s.p50_ms, Some(2.0));
        assert_eq!(s.p99_ms, Some(10.0));
        assert_eq!(s.max_ms, Some(10.0));
        assert_eq!(s.mean_ms, Some(4.0));
        assert_eq!(Summary::from_ns(&mut []), Summary::default());
    }
}
