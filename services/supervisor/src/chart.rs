//! `occ chart LABEL=REPORT.json... --out F.png`: F1 and AP per forecast horizon of several
//! `occ eval` reports, one line per report, two panels.

use anyhow::Context as _;
use occ_telemetry::chart::{Panel, Series, write_chart};

use crate::cli::ChartArgs;
use crate::output;

/// One report's label and its per-horizon metrics.
struct Report {
    label: String,
    horizons_s: Vec<f64>,
    f1: Vec<f64>,
    ap: Vec<f64>,
}

fn numbers(v: &serde_json::Value, key: &str, path: &str) -> anyhow::Result<Vec<f64>> {
    let items = v
        .get(key)
        .and_then(serde_json::Value::as_array)
        .with_context(|| format!("{path}: no array {key:?} (not an `occ eval --json` report?)"))?;
    // NaN is written as null: a horizon without samples.
    Ok(items
        .iter()
        .map(|x| x.as_f64().unwrap_or(f64::NAN))
        .collect())
}

fn read(spec: &str) -> anyhow::Result<Report> {
    let (label, path) = match spec.split_once('=') {
        Some((label, path)) => (Some(label.to_string()), path),
        None => (None, spec),
    };
    let text = std::fs::read_to_string(path).with_context(|| format!("reading {path}"))?;
    let v: serde_json::Value =
        serde_json::from_str(&text).with_context(|| format!("{path}: not JSON"))?;
    let report = Report {
        label: label.unwrap_or_else(|| {
            v.get("model")
                .and_then(serde_json::Value::as_str)
                .unwrap_or(path)
                .to_string()
        }),
        horizons_s: numbers(&v, "horizons_s", path)?,
        f1: numbers(&v, "f1", path)?,
        ap: numbers(&v, "ap", path)?,
    };
    anyhow::ensure!(
        report.f1.len() == report.horizons_s.len() && report.ap.len() == report.horizons_s.len(),
        "{path}: f1, ap and horizons_s differ in length"
    );
    Ok(report)
}

/// `occ chart`.
pub fn run(args: &ChartArgs) -> anyhow::Result<()> {
    let reports = args
        .reports
        .iter()
        .map(|s| read(s))
        .collect::<anyhow::Result<Vec<_>>>()?;
    let panel = |title: &str, y_label: &str, pick: fn(&Report) -> &Vec<f64>| Panel {
        title: title.to_string(),
        x_label: "forecast horizon (s)".to_string(),
        y_label: y_label.to_string(),
        y_range: Some((0.0, 1.0)),
        series: reports
            .iter()
            .map(|r| Series {
                name: r.label.clone(),
                points: r
                    .horizons_s
                    .iter()
                    .copied()
                    .zip(pick(r).iter().copied())
                    .collect(),
            })
            .collect(),
    };
    let panels = [
        panel("F1 (freespace, traversed cells)", "F1", |r| &r.f1),
        panel("AP (freespace, traversed cells)", "AP", |r| &r.ap),
    ];
    write_chart(&panels, &args.out, 1100, 420)
        .with_context(|| format!("writing {}", args.out.display()))?;
    output::line(&format!(
        "{}: F1 and AP per horizon of {} report(s)",
        args.out.display(),
        reports.len()
    ));
    Ok(())
}
