//! Latency budgets for the occ process graph.
//!
//! Every sample carries an [`occ_msg::FrameHeader`] whose `sweep_id` names the sweep it
//! derives from. Stages (or the supervisor, reading their status) feed a
//! [`LatencyRecorder`] one [`Stamp`] per processed sample; the recorder rebuilds each
//! declared chain ([`ChainSpec`], for example ingest to plan) from that lineage and
//! produces a [`LatencyReport`]:
//!
//! - per chain: latency p50/p99/max/mean over all sweeps, misses (over budget) and drops
//!   (a sweep that entered the chain and never came out of it within the timeout);
//! - per stage: processing time p50/p99/max/mean, drops (sequence gaps per input) and
//!   restarts (set by the supervisor).
//!
//! The report serializes to the JSON of the command-line contract (`"chains"`, `"stages"`)
//! and prints as an aligned table ([`std::fmt::Display`]). [`LatencySeries`] holds the
//! per-sweep latencies; [`plot`] draws them over time with their histogram, as SVG or PNG.
//!
//! This crate is a plain library: it has no transport and reads no clock; every time is
//! passed in by the caller.

pub mod chart;
mod error;
pub mod plot;
mod quantile;
mod raster;
mod recorder;
mod report;

pub use error::TelemetryError;
pub use quantile::{Summary, quantile_nearest_rank};
pub use recorder::{
    ChainOrigin, ChainSpec, DEFAULT_CHAIN_TIMEOUT_NS, LatencyRecorder, RecorderConfig, Stamp,
};
pub use report::{
    ChainReport, ChainSeries, LatencyReport, LatencySeries, SeriesPoint, StageReport,
};
