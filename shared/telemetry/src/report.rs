//! The latency report (JSON and table) and the per-sweep series behind the plot.

use std::fmt;
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::error::TelemetryError;

/// One chain of the latency report.
///
/// The contract keys are `name`, `p50_ms`, `p99_ms`, `max_ms`, `misses`, `drops`; the
/// others are extras. Latencies are `null` when no sweep completed the chain.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ChainReport {
    /// Chain name.
    pub name: String,
    /// First stage.
    pub from: String,
    /// Last stage.
    pub to: String,
    /// Budget, ms.
    pub budget_ms: u64,
    /// Sweeps that completed the chain.
    pub samples: u64,
    /// Median latency (nearest rank), ms.
    pub p50_ms: Option<f64>,
    /// 99th-percentile latency (nearest rank), ms.
    pub p99_ms: Option<f64>,
    /// Largest latency, ms.
    pub max_ms: Option<f64>,
    /// Mean latency, ms.
    pub mean_ms: Option<f64>,
    /// Completed sweeps over budget.
    pub misses: u64,
    /// Sweeps that entered the chain and did not complete it (within the timeout).
    pub drops: u64,
    /// Sweeps still in flight (within the timeout) when the report was made.
    pub pending: u64,
}

/// One stage of the latency report: processing time (`done - received`) per sample.
///
/// The contract keys are `name`, `p50_ms`, `p99_ms`, `drops`, `restarts`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StageReport {
    /// Stage (node) name.
    pub name: String,
    /// Samples processed.
    pub samples: u64,
    /// Median processing time (nearest rank), ms.
    pub p50_ms: Option<f64>,
    /// 99th-percentile processing time (nearest rank), ms.
    pub p99_ms: Option<f64>,
    /// Largest processing time, ms.
    pub max_ms: Option<f64>,
    /// Mean processing time, ms.
    pub mean_ms: Option<f64>,
    /// Median hand-off into the stage: upstream `publish_mono_ns` to this stage's receive
    /// of its primary input (transport wake-up plus any wait while the stage was busy), ms.
    #[serde(default)]
    pub handoff_p50_ms: Option<f64>,
    /// 99th-percentile hand-off into the stage, ms.
    #[serde(default)]
    pub handoff_p99_ms: Option<f64>,
    /// Input samples lost: sequence gaps, summed over every input (the larger of the
    /// stage's own count and its primary input's gaps in the stamps, which span restarts).
    pub drops: u64,
    /// Items of input the stage dropped itself and counted, from its status (ingest: points
    /// beyond a sweep's `max_points`).
    #[serde(default)]
    pub discarded: u64,
    /// Restarts (from the supervisor).
    pub restarts: u64,
}

/// The latency report: `{"chains": [...], "stages": [...]}`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct LatencyReport {
    /// Per chain, in declaration order.
    pub chains: Vec<ChainReport>,
    /// Per stage, in declaration (or first-stamp) order.
    pub stages: Vec<StageReport>,
}

impl LatencyReport {
    /// Pretty JSON.
    ///
    /// # Errors
    /// [`TelemetryError::Json`] (not expected: the report holds no maps or floats that
    /// JSON cannot represent; missing values are `null`).
    pub fn to_json_pretty(&self) -> Result<String, TelemetryError> {
        serde_json::to_string_pretty(self).map_err(|source| TelemetryError::Json { source })
    }

    /// Write the pretty JSON to `path` (the `--json FILE` of `occ profile`).
    ///
    /// # Errors
    /// [`TelemetryError::Json`] or [`TelemetryError::Io`].
    pub fn write_json(&self, path: &Path) -> Result<(), TelemetryError> {
        let mut text = self.to_json_pretty()?;
        text.push('\n');
        std::fs::write(path, text).map_err(|source| TelemetryError::Io {
            path: path.to_path_buf(),
            source,
        })
    }
}

/// Formats an optional millisecond value with two decimals, `-` for none.
fn ms(value: Option<f64>) -> String {
    value.map_or_else(|| "-".to_owned(), |v| format!("{v:.2}"))
}

/// Writes rows as a table: first column left-aligned, the others right-aligned, columns
/// separated by two spaces.
fn write_table(f: &mut fmt::Formatter<'_>, rows: &[Vec<String>]) -> fmt::Result {
    let columns = rows.iter().map(Vec::len).max().unwrap_or(0);
    let widths: Vec<usize> = (0..columns)
        .map(|c| {
            rows.iter()
                .filter_map(|r| r.get(c))
                .map(|s| s.chars().count())
                .max()
                .unwrap_or(0)
        })
        .collect();
    for row in rows {
        let mut line = String::new();
        for (c, (cell, width)) in row.iter().zip(&widths).enumerate() {
            if c == 0 {
                line.push_str(&format!("{cell:<width$}"));
            } else {
                line.push_str(&format!("  {cell:>width$}"));
            }
        }
        writeln!(f, "{}", line.trim_end())?;
    }
    Ok(())
}

impl fmt::Display for LatencyReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let mut chains = vec![
            [
                "chain",
                "budget_ms",
                "samples",
                "p50_ms",
                "p99_ms",
                "max_ms",
                "misses",
                "drops",
            ]
            .map(str::to_owned)
            .to_vec(),
        ];
        for c in &self.chains {
            chains.push(vec![
                c.name.clone(),
                c.budget_ms.to_string(),
                c.samples.to_string(),
                ms(c.p50_ms),
                ms(c.p99_ms),
                ms(c.max_ms),
                c.misses.to_string(),
                c.drops.to_string(),
            ]);
        }
        write_table(f, &chains)?;
        writeln!(f)?;
        let mut stages = vec![
            [
                "stage",
                "samples",
                "p50_ms",
                "p99_ms",
                "max_ms",
                "handoff_p50_ms",
                "handoff_p99_ms",
                "drops",
                "discarded",
                "restarts",
            ]
            .map(str::to_owned)
            .to_vec(),
        ];
        for s in &self.stages {
            stages.push(vec![
                s.name.clone(),
                s.samples.to_string(),
                ms(s.p50_ms),
                ms(s.p99_ms),
                ms(s.max_ms),
                ms(s.handoff_p50_ms),
                ms(s.handoff_p99_ms),
                s.drops.to_string(),
                s.discarded.to_string(),
                s.restarts.to_string(),
            ]);
        }
        write_table(f, &stages)
    }
}

/// One completed sweep of a chain.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SeriesPoint {
    /// Sweep (sensor) time since the first sweep, s.
    pub t_s: f64,
    /// Chain latency, ms.
    pub latency_ms: f64,
}

/// The per-sweep latencies of one chain.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ChainSeries {
    /// Chain name.
    pub name: String,
    /// Budget, ms.
    pub budget_ms: u64,
    /// Completed sweeps, by time.
    pub points: Vec<SeriesPoint>,
    /// Sweep times of dropped sweeps, s.
    pub drops_t_s: Vec<f64>,
}

/// Per-sweep latencies of every chain: the data of [`crate::plot`].
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct LatencySeries {
    /// Per chain, in declaration order.
    pub chains: Vec<ChainSeries>,
}
