//! [`occupancy_u8`] by table lookup: one subtraction, one multiplication and one comparison
//! per value instead of an `exp` and a division (with those, the conversion was over half of
//! the occupancy path's time).
//!
//! `round(sigmoid(x) * 255)` is a step function of `x` with 255 steps (monotone over f32, as
//! [`occupancy_u8`] computes it in f64): value `k` from the smallest f32 `t_k` where it reaches
//! `k` on. The table cuts the logit axis into buckets
//! narrower than the narrowest step (so no bucket holds two `t_k`) and keeps per bucket the
//! value at its start and the `t_k` inside it, if any. The `t_k` are found by bisection on the
//! function itself, so the lookup agrees with it for every f32 (the tests check).

use std::sync::OnceLock;

use crate::writer::occupancy_u8;

/// The step table of [`occupancy_u8`].
#[derive(Debug)]
pub(crate) struct OccupancyTable {
    /// The start of bucket 0 (below it every value is 0).
    x0: f32,
    /// Buckets per unit of logit.
    inv_step: f32,
    /// Per bucket: the value at its start.
    base: Vec<u8>,
    /// Per bucket: where in it the value steps up by one (+inf if nowhere).
    step_at: Vec<f32>,
}

/// The smallest f32 whose [`occupancy_u8`] is at least `k` (1..=255), by bisection between
/// two adjacent floats.
fn first_at_least(k: u8) -> f32 {
    let (mut lo, mut hi) = (-32.0f32, 32.0f32);
    loop {
        let mid = lo + 0.5 * (hi - lo);
        if mid <= lo || mid >= hi {
            return hi;
        }
        if occupancy_u8(mid) >= k {
            hi = mid;
        } else {
            lo = mid;
        }
    }
}

impl OccupancyTable {
    /// The table, built on first use (a few thousand `sigmoid` evaluations).
    pub(crate) fn get() -> &'static Self {
        static TABLE: OnceLock<OccupancyTable> = OnceLock::new();
        TABLE.get_or_init(Self::build)
    }

    fn build() -> Self {
        let steps: Vec<f32> = (1..=255u8).map(first_at_least).collect();
        let min_gap = steps
            .windows(2)
            .map(|w| w[1] - w[0])
            .fold(f32::INFINITY, f32::min);
        let x0 = steps.first().copied().unwrap_or(0.0) - 1.0;
        let mut step = 0.5 * min_gap;
        loop {
            if let Some(table) = Self::with_step(&steps, x0, step) {
                return table;
            }
            // rounding put two steps in one bucket: halve the buckets (does not happen with a
            // bucket half the narrowest gap, but the table must never be wrong)
            step *= 0.5;
        }
    }

    fn with_step(steps: &[f32], x0: f32, step: f32) -> Option<Self> {
        let mut table = Self {
            x0,
            inv_step: 1.0 / step,
            base: Vec::new(),
            step_at: Vec::new(),
        };
        let last = table.bucket(*steps.last()?)?;
        table.step_at = vec![f32::INFINITY; last + 1];
        table.base = vec![0; last + 1];
        let mut count = vec![0u8; last + 1];
        for &t in steps {
            let b = table.bucket(t)?;
            if count[b] > 0 {
                return None;
            }
            count[b] = 1;
            table.step_at[b] = t;
        }
        let mut below = 0u8;
        for (base, &n) in table.base.iter_mut().zip(&count) {
            *base = below;
            below += n;
        }
        Some(table)
    }

    /// The bucket of `x`: `None` below the table (and for NaN); may lie past its end.
    #[inline]
    fn bucket(&self, x: f32) -> Option<usize> {
        let r = (x - self.x0) * self.inv_step;
        // a float-to-int `as` saturates, so +inf lands past the end
        (r >= 0.0).then_some(r as usize)
    }

    /// [`occupancy_u8`] of `logit`.
    #[inline]
    pub(crate) fn lookup(&self, logit: f32) -> u8 {
        match self.bucket(logit) {
            None => 0,
            Some(b) => match (self.base.get(b), self.step_at.get(b)) {
                (Some(&base), Some(&at)) => base.saturating_add(u8::from(logit >= at)),
                _ => u8::MAX,
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn next_up(x: f32) -> f32 {
        if x >= 0.0 {
            f32::from_bits(x.to_bits() + 1)
        } else {
            f32::from_bits(x.to_bits() - 1)
        }
    }

    fn next_down(x: f32) -> f32 {
        -next_up(-x)
    }

    #[test]
    fn the_table_agrees_with_the_function_at_every_step_and_between() {
        let table = OccupancyTable::get();
        assert!(table.base.len() < 4096, "{} buckets", table.base.len());
        for k in 1..=255u8 {
            // 32 floats either side of each step
            let mut x = first_at_least(k);
            for _ in 0..32 {
                x = next_down(x);
            }
            for _ in 0..64 {
                assert_eq!(table.lookup(x), occupancy_u8(x), "k {k} x {x:e}");
                x = next_up(x);
            }
        }
        // a dense sweep over the steps, and far outside
        let n = 200_000;
        for i in 0..=n {
            let x = -8.0 + 16.0 * i as f32 / n as f32;
            assert_eq!(table.lookup(x), occupancy_u8(x), "x {x:e}");
        }
        for x in [
            f32::NEG_INFINITY,
            -1e30,
            -40.0,
            -0.0,
            0.0,
            f32::MIN_POSITIVE,
            40.0,
            1e30,
            f32::INFINITY,
            f32::NAN,
        ] {
            assert_eq!(table.lookup(x), occupancy_u8(x), "x {x:e}");
        }
    }

    #[test]
    fn the_table_agrees_with_the_function_on_random_floats() {
        let table = OccupancyTable::get();
        let mut s = 0x2545_F491_4F6C_DD1Du64;
        for _ in 0..200_000 {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            // all bit patterns, and the logit range a model produces
            let any = f32::from_bits(s as u32);
            let near = ((s >> 40) as f32 / (1u64 << 24) as f32 - 0.5) * 20.0;
            for x in [any, near] {
                assert_eq!(table.lookup(x), occupancy_u8(x), "x {x:e}");
            }
        }
    }
}
