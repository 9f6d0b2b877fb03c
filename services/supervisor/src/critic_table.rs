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
    crate::eval::check_recording(&bytes, path)?;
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

/// Prints the critic's metrics per horizon ([`metrics_table`]).
pub fn print_recording_metrics(path: &Path) -> anyhow::Result<()> {
    let messages = read_metrics(path)?;
    output::line(&metrics_table(path, &messages));
    Ok(())
}

/// The critic's metrics per horizon: the mean over every evaluation the recording holds,
/// checked against the critic's own run summary when there is one. A critic that was
/// restarted sums only the evaluations since its restart, and a metrics message lost on
/// its way to the recorder (a counted drop there) is missing from the mean; the table then
/// says that the two differ.
fn metrics_table(path: &Path, messages: &[ForecastMetrics]) -> String {
    let evaluations: Vec<&ForecastMetrics> = messages.iter().filter(|m| !m.summary).collect();
    let summary = messages.iter().rfind(|m| m.summary);
    let rows = mean_rows(&evaluations);
    let check = match summary {
        None => "no run summary from the critic (the replay did not reach the end?)".to_string(),
        Some(s) => {
            let differs = s.horizons.len() != rows.len()
                || s.horizons.iter().zip(&rows).any(|(a, b)| {
                    [(a.f1, b.f1), (a.ap, b.ap), (a.bce, b.bce)]
                        .iter()
                        .any(|&(x, y)| x.is_finite() != y.is_finite() || (x - y).abs() > 1e-4)
                });
            if differs {
                "the critic's own run summary differs: it covers only the evaluations since its last restart, or some of its metrics did not reach the recording (the recorder's drops)".to_string()
            } else {
                "the critic's own run summary agrees".to_string()
            }
        }
    };
    let thinned = evaluations.iter().filter(|m| m.thinned).count();
    let thinned = if thinned == 0 {
        String::new()
    } else {
        format!(" ({thinned} of them on thinned rays: the critic was behind)")
    };
    let mut out = format!(
        "\nonline critic (label-free, from {}): {} forecasts evaluated{thinned}; mean over the recorded evaluations; {check}",
        path.display(),
        evaluations.len()
    );
    if rows.is_empty() {
        out.push_str("\nno forecast was evaluated (the log is shorter than the longest horizon?)");
        return out;
    }
    out.push_str(&format!(
        "\n{:>10}  {:>7}  {:>7}  {:>7}  {:>7}",
        "horizon_s", "bce", "f1", "ap", "abs_rel"
    ));
    for r in &rows {
        out.push_str(&format!(
            "\n{:>10.1}  {:>7.3}  {:>7.3}  {:>7.3}  {:>7.3}",
            f64::from(r.horizon_ms) / 1000.0,
            r.bce,
            r.f1,
            r.ap,
            r.abs_rel
        ));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn forecast(sweep_id: u64, f1: f32, summary: bool) -> ForecastMetrics {
        ForecastMetrics {
            sweep_id,
            sensor_time_ns: 0,
            summary,
            horizons: vec![HorizonMetrics {
                horizon_ms: 1000,
                bce: 0.5,
                f1,
                ap: 0.7,
                abs_rel: f32::NAN,
                f1_curve: Vec::new(),
            }],
            thinned: false,
        }
    }

    #[test]
    fn the_table_is_the_recorded_mean_and_says_when_the_summary_covers_part_of_the_run() {
        let p = Path::new("r.mcap");
        let whole = [
            forecast(0, 0.6, false),
            forecast(1, 0.8, false),
            forecast(1, 0.7, true),
        ];
        let t = metrics_table(p, &whole);
        assert!(t.contains("2 forecasts evaluated;"), "{t}");
        assert!(t.contains("summary agrees"), "{t}");
        assert!(t.contains("0.700"), "{t}");
        // a restarted critic summed only the last evaluation
        let partial = [
            forecast(0, 0.6, false),
            forecast(1, 0.8, false),
            forecast(1, 0.8, true),
        ];
        let t = metrics_table(p, &partial);
        assert!(t.contains("summary differs"), "{t}");
        assert!(t.contains("0.700"), "the table is the mean of both: {t}");
        let t = metrics_table(p, &partial[..2]);
        assert!(t.contains("no run summary"), "{t}");
        // evaluations the real-time critic thinned are counted
        let mut thinned = whole.clone();
        thinned[1].thinned = true;
        let t = metrics_table(p, &thinned);
        assert!(
            t.contains("2 forecasts evaluated (1 of them on thinned rays"),
            "{t}"
        );
        assert!(metrics_table(p, &[]).contains("no forecast was evaluated"));
    }
}
