//! Per-stage statistics: processing time, queue wait, drops.

/// Samples kept for the percentiles of processing time and queue wait (a sliding window).
pub const STATS_WINDOW: usize = 1024;

/// A sliding window of durations for p50/p99, plus the run's maximum and last value.
#[derive(Debug, Clone)]
pub struct DurationWindow {
    ring_ns: Vec<i64>,
    next: usize,
    count: u64,
    max_ns: i64,
    last_ns: i64,
}

impl Default for DurationWindow {
    fn default() -> Self {
        Self {
            ring_ns: Vec::with_capacity(STATS_WINDOW),
            next: 0,
            count: 0,
            max_ns: 0,
            last_ns: 0,
        }
    }
}

impl DurationWindow {
    /// Record one duration (negative values are clamped to 0).
    pub fn record(&mut self, ns: i64) {
        let ns = ns.max(0);
        if self.ring_ns.len() < STATS_WINDOW {
            self.ring_ns.push(ns);
        } else {
            self.ring_ns[self.next] = ns;
        }
        self.next = (self.next + 1) % STATS_WINDOW;
        self.count += 1;
        self.max_ns = self.max_ns.max(ns);
        self.last_ns = ns;
    }

    /// Durations recorded over the run.
    pub fn count(&self) -> u64 {
        self.count
    }

    /// The largest duration of the run (0 when empty).
    pub fn max_ns(&self) -> i64 {
        self.max_ns
    }

    /// The last duration recorded (0 when empty).
    pub fn last_ns(&self) -> i64 {
        self.last_ns
    }

    /// Nearest-rank percentiles `qs` (each in `[0, 1]`) over the window, using `scratch` for the
    /// sort; all 0 when the window is empty.
    pub fn percentiles<const N: usize>(&self, qs: [f64; N], scratch: &mut Vec<i64>) -> [i64; N] {
        let mut out = [0; N];
        if self.ring_ns.is_empty() {
            return out;
        }
        scratch.clear();
        scratch.extend_from_slice(&self.ring_ns);
        scratch.sort_unstable();
        let n = scratch.len();
        for (o, q) in out.iter_mut().zip(qs) {
            // nearest rank: the smallest value with at least q of the samples at or below it
            let rank = (q.clamp(0.0, 1.0) * n as f64).ceil() as usize;
            *o = scratch[rank.clamp(1, n) - 1];
        }
        out
    }
}

/// A summary of a stage's statistics: carried in every status message and returned when the
/// stage stops.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct StatsSnapshot {
    /// Units of work done (`Step::Continue`).
    pub processed: u64,
    /// Idle steps (`Step::Idle`).
    pub idle_steps: u64,
    /// Input samples recorded.
    pub inputs: u64,
    /// Input samples lost upstream (sum of sequence gaps).
    pub drops: u64,
    /// Items of its input the stage dropped itself and counted (points beyond a sweep's
    /// `max_points`, for example): [`StageStats::record_discarded`].
    pub discarded: u64,
    /// Processing time of the last unit of work, ns.
    pub last_processing_ns: i64,
    /// Median processing time over the window, ns.
    pub processing_p50_ns: i64,
    /// 99th-percentile processing time over the window, ns.
    pub processing_p99_ns: i64,
    /// Largest processing time, ns.
    pub processing_max_ns: i64,
    /// Median queue wait over the window, ns.
    pub queue_wait_p50_ns: i64,
    /// 99th-percentile queue wait over the window, ns.
    pub queue_wait_p99_ns: i64,
    /// Largest queue wait, ns.
    pub queue_wait_max_ns: i64,
}

/// Identifies one input of a stage for drop (sequence-gap) accounting; from
/// [`crate::StageContext::input`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct InputId(pub(crate) usize);

/// The running statistics of a stage.
#[derive(Debug, Clone, Default)]
pub struct StageStats {
    processed: u64,
    idle_steps: u64,
    inputs: u64,
    drops: u64,
    discarded: u64,
    processing: DurationWindow,
    queue_wait: DurationWindow,
    last_sequence: Vec<Option<u64>>,
    scratch: Vec<i64>,
}

impl StageStats {
    /// A new input slot.
    pub(crate) fn add_input(&mut self) -> InputId {
        self.last_sequence.push(None);
        InputId(self.last_sequence.len() - 1)
    }

    /// Account for an input sample with `sequence`: a jump forward by more than one counts the
    /// skipped samples as drops; a jump backwards (the publisher restarted) resets the input.
    /// Returns the drops this sample revealed.
    pub fn record_sequence(&mut self, input: InputId, sequence: u64) -> u64 {
        if input.0 >= self.last_sequence.len() {
            self.last_sequence.resize(input.0 + 1, None);
        }
        self.inputs += 1;
        let slot = &mut self.last_sequence[input.0];
        let dropped = match *slot {
            Some(last) if sequence > last => sequence - last - 1,
            _ => 0,
        };
        *slot = Some(sequence);
        self.drops += dropped;
        dropped
    }

    /// Count `n` items of input the stage dropped itself (points past a limit).
    pub fn record_discarded(&mut self, n: u64) {
        self.discarded = self.discarded.saturating_add(n);
    }

    /// Record a queue wait.
    pub fn record_queue_wait(&mut self, ns: i64) {
        self.queue_wait.record(ns);
    }

    /// Record one unit of work and its processing time.
    pub fn record_processed(&mut self, processing_ns: i64) {
        self.processed += 1;
        self.processing.record(processing_ns);
    }

    /// Record an idle step.
    pub fn record_idle(&mut self) {
        self.idle_steps += 1;
    }

    /// The summary (computes the percentiles: O(window log window)).
    pub fn snapshot(&mut self) -> StatsSnapshot {
        let [processing_p50_ns, processing_p99_ns] =
            self.processing.percentiles([0.5, 0.99], &mut self.scratch);
        let [queue_wait_p50_ns, queue_wait_p99_ns] =
            self.queue_wait.percentiles([0.5, 0.99], &mut self.scratch);
        StatsSnapshot {
            processed: self.processed,
            idle_steps: self.idle_steps,
            inputs: self.inputs,
            drops: self.drops,
            discarded: self.discarded,
            last_processing_ns: self.processing.last_ns(),
            processing_p50_ns,
            processing_p99_ns,
            processing_max_ns: self.processing.max_ns(),
            queue_wait_p50_ns,
            queue_wait_p99_ns,
            queue_wait_max_ns: self.queue_wait.max_ns(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_use_nearest_rank_over_the_window() {
        let mut w = DurationWindow::default();
        let mut scratch = Vec::new();
        assert_eq!(w.percentiles([0.5, 0.99], &mut scratch), [0, 0]);
        for ns in 1..=100 {
            w.record(ns);
        }
        assert_eq!(w.percentiles([0.5, 0.99, 1.0], &mut scratch), [50, 99, 100]);
        assert_eq!(w.max_ns(), 100);
        assert_eq!(w.last_ns(), 100);
        // the window slides: after STATS_WINDOW more samples of 7, only 7s remain
        for _ in 0..STATS_WINDOW {
            w.record(7);
        }
        assert_eq!(w.percentiles([0.5, 0.99], &mut scratch), [7, 7]);
        assert_eq!(w.max_ns(), 100, "the maximum is over the run");
        assert_eq!(w.count(), 100 + STATS_WINDOW as u64);
    }

    #[test]
    fn sequence_gaps_count_as_drops_per_input() {
        let mut s = StageStats::default();
        let a = s.add_input();
        let b = s.add_input();
        for seq in [0, 1, 2, 5, 6] {
            s.record_sequence(a, seq);
        }
        assert_eq!(
            s.record_sequence(b, 10),
            0,
            "the first sample reveals nothing"
        );
        assert_eq!(s.record_sequence(b, 12), 1);
        assert_eq!(
            s.record_sequence(b, 3),
            0,
            "a restarted publisher resets the input"
        );
        assert_eq!(s.record_sequence(b, 4), 0);
        let snap = s.snapshot();
        assert_eq!(snap.drops, 2 + 1);
        assert_eq!(snap.inputs, 9);
    }
}
