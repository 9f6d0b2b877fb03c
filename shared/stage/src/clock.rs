//! The host-wide monotonic clock that stamps samples and times the runtime lives in
//! `occ-clock`, the one crate that reads the time.

pub use occ_clock::SystemMonotonicClock;
