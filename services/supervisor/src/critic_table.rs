//! The online critic's metrics, read back from a recording (`/occ/metrics`), as a table.

use std::path::Path;

use anyhow::Context as _;
use occ_recorder::{ForecastMetrics, HorizonMetrics, TOPIC_METRICS};
use prost::Message as _;

use crate::output;

/// Every `/occ/metrics` message of a recording, decoded, in file order.
pub fn read_metrics(path: &Path) -> anyhow::Result<Vec<ForecastMetrics>> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let mut out = Vec::new();
    crate::eval::for_each_message(&bytes, path, |i, topic, _, data| {
        if topic == TOPIC_METRICS {
            let decoded = ForecastMetrics::decode(data)
                .with_context(|| format!("{}: message {i} on {TOPIC_METRICS}", path.display()))?;
            out.push(decoded);
        }
        Ok(())
    })?;
    Ok(out)
}

/// Per-horizon means over the evaluations (NaN-free values only), when there is no summary.
fn mean_rows(evaluations: &[&ForecastMetrics]) -> Vec<HorizonMetrics> {
    let Some(first) = evaluations.first() else {
        return Vec::new();
    };
    (0..first.horizons.len())
        .map(|h| {
            let column = |f: fn(&HorizonMetrics) -> f32| {
                let values: Vec<f64> = evaluations
                    .iter()
                    .filter_map(|e| e.horizons.get(h).map(f))
                    .filter(|v| v.is_finite())
                    .map(f64::from)
                    .collect();
                if values.is_empty() {
                    f32::NAN
                } else {
                    (values.iter().sum::<f64>() / values.len() as f64) as f32
                }
            };
            HorizonMetrics {
                horizon_ms: first.horizons[h].horizon_ms,
                bce: column(|m| m.bce),
                f1: column(|m| m.f1),
                ap: column(|m| m.ap),
                abs_rel: column(|m| m.abs_rel),
                f1_curve: Vec::new(),
            }
        })
        .collect()
}

/// Prints the critic's metrics per horizon: the critic's own run summary when the recording
/// has it (a replay that reached the end of the log), else the mean over the evaluations.
pub fn print_recording_metrics(path: &Path) -> anyhow::Result<()> {
    let messages = read_metrics(path)?;
    let evaluations: Vec<&ForecastMetrics> = messages.iter().filter(|m| !m.summary).collect();
    let summary = messages.iter().find(|m| m.summary);
    let (rows, source) = match summary {
        Some(s) => (s.horizons.clone(), "the critic's run summary"),
        None => (
            mean_rows(&evaluations),
            "mean over the recorded evaluations",
        ),
    };
    output::line(&format!(
        "\nonline critic (label-free, from {}): {} forecasts evaluated; {source}",
        path.display(),
        evaluations.len()
    ));
    if rows.is_empty() {
        output::line("no forecast was evaluated (the log is shorter than the longest horizon?)");
        return Ok(());
    }
    output::line(&format!(
        "{:>10}  {:>7}  {:>7}  {:>7}  {:>7}",
        "horizon_s", "bce", "f1", "ap", "abs_rel"
    ));
    for r in &rows {
        output::line(&format!(
            "{:>10.1}  {:>7.3}  {:>7.3}  {:>7.3}  {:>7.3}",
            f64::from(r.horizon_ms) / 1000.0,
            r.bce,
            r.f1,
            r.ap,
            r.abs_rel
        ));
    }
    Ok(())
}
