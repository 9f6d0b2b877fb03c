//! Clocks. This crate is the only one allowed to read the system time
//! (`clippy.toml` bans `Instant::now` and `SystemTime::now` elsewhere).
//!
//! A stage receives a [`Clock`]: onboard it is [`MonotonicClock`], in replay and
//! training it is a [`LogClock`] that the ingest advances to the log time, so a
//! replay is deterministic. [`SystemMonotonicClock`] has one epoch for every process on
//! the host, for stamps that cross processes.

use std::sync::Arc;
use std::sync::atomic::{AtomicI64, Ordering};
use std::time::{Duration, Instant};

/// A source of time in integer nanoseconds.
pub trait Clock: Send + Sync + std::fmt::Debug {
    /// Nanoseconds since the clock's epoch; never decreases.
    fn now_ns(&self) -> i64;
}

/// Monotonic wall time since the clock was created (or since a shared origin).
#[derive(Debug, Clone, Copy)]
pub struct MonotonicClock {
    origin: Instant,
}

impl MonotonicClock {
    /// A clock whose epoch is now.
    #[allow(clippy::disallowed_methods)] // the clock module is the one place allowed to read time
    pub fn new() -> Self {
        Self {
            origin: Instant::now(),
        }
    }
}

impl Default for MonotonicClock {
    fn default() -> Self {
        Self::new()
    }
}

impl Clock for MonotonicClock {
    #[allow(clippy::disallowed_methods)] // the clock module is the one place allowed to read time
    fn now_ns(&self) -> i64 {
        let elapsed = Instant::now().saturating_duration_since(self.origin);
        i64::try_from(elapsed.as_nanos()).unwrap_or(i64::MAX)
    }
}

/// `CLOCK_MONOTONIC` in nanoseconds: the same epoch (boot) in every process on the host, so a
/// `publish_mono_ns` stamped by one stage can be subtracted from the time another stage reads.
///
/// [`MonotonicClock`] counts from its own creation, a per-process epoch, which would
/// make queue waits across processes meaningless; this clock is what the runtime uses for
/// heartbeats, statistics and `publish_mono_ns`, and what a stage gets as its clock in
/// `--clock monotonic`. It reads the time with `clock_gettime`, not `Instant::now`.
#[derive(Debug, Clone, Copy, Default)]
pub struct SystemMonotonicClock;

impl SystemMonotonicClock {
    /// The clock (it has no state).
    pub fn new() -> Self {
        Self
    }
}

impl Clock for SystemMonotonicClock {
    fn now_ns(&self) -> i64 {
        let mut ts = libc::timespec {
            tv_sec: 0,
            tv_nsec: 0,
        };
        // SAFETY: `ts` is a valid, writable timespec that lives across the call, and
        // CLOCK_MONOTONIC is supported on every Unix this crate builds for.
        let rc = unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
        if rc != 0 {
            // Cannot happen for CLOCK_MONOTONIC with a valid pointer; never run backwards.
            return 0;
        }
        // time_t and c_long are narrower than i64 on 32-bit targets
        #[allow(clippy::useless_conversion)]
        let (sec, nsec) = (i64::from(ts.tv_sec), i64::from(ts.tv_nsec));
        sec.saturating_mul(1_000_000_000).saturating_add(nsec)
    }
}

/// A clock driven by the log: whoever replays sets it, everyone else reads it.
#[derive(Debug, Clone, Default)]
pub struct LogClock {
    now_ns: Arc<AtomicI64>,
}

impl LogClock {
    /// A log clock at time `start_ns`.
    pub fn new(start_ns: i64) -> Self {
        Self {
            now_ns: Arc::new(AtomicI64::new(start_ns)),
        }
    }

    /// Advance to `t_ns`; a time earlier than the current one is ignored, so the
    /// clock never runs backwards.
    pub fn advance_to(&self, t_ns: i64) {
        self.now_ns.fetch_max(t_ns, Ordering::AcqRel);
    }
}

impl Clock for LogClock {
    fn now_ns(&self) -> i64 {
        self.now_ns.load(Ordering::Acquire)
    }
}

/// Measures elapsed wall time for benchmarks and progress reporting.
#[derive(Debug, Clone, Copy)]
pub struct Stopwatch {
    start: Instant,
}

impl Stopwatch {
    /// Start measuring now.
    #[allow(clippy::disallowed_methods)] // the clock module is the one place allowed to read time
    pub fn start() -> Self {
        Self {
            start: Instant::now(),
        }
    }

    /// Time since start.
    pub fn elapsed(&self) -> Duration {
        self.start.elapsed()
    }

    /// Seconds since start, as f64.
    pub fn elapsed_s(&self) -> f64 {
        self.elapsed().as_secs_f64()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn monotonic_clock_never_decreases() {
        let c = MonotonicClock::new();
        let mut last = c.now_ns();
        for _ in 0..1000 {
            let t = c.now_ns();
            assert!(t >= last);
            last = t;
        }
    }

    #[test]
    fn system_monotonic_clock_advances_and_is_positive() {
        let c = SystemMonotonicClock::new();
        let a = c.now_ns();
        std::thread::sleep(std::time::Duration::from_millis(2));
        let b = c.now_ns();
        assert!(a > 0);
        assert!(b >= a + 1_000_000);
    }

    #[test]
    fn log_clock_follows_the_log_and_never_runs_backwards() {
        let c = LogClock::new(5);
        assert_eq!(c.now_ns(), 5);
        c.advance_to(100);
        assert_eq!(c.now_ns(), 100);
        c.advance_to(50);
        assert_eq!(c.now_ns(), 100);
        let shared = c.clone();
        shared.advance_to(200);
        assert_eq!(c.now_ns(), 200);
    }
}
