//! `occ calibrate`: the decision threshold of each horizon, chosen on validation logs and
//! written into a copy of the model (ARCHITECTURE.md, "The decision threshold").
//!
//! `occ eval --json` reports, per horizon, the mean F1 the forecast would have with each
//! occupancy-logit offset from -4 to +4 added (occ-metrics' F1 curve). This command takes
//! the best offset of each horizon from such a report and adds it to the bias of the
//! model's occupancy read-out (`occ_onnx::calibrate`), so the calibrated model thresholded
//! at 0.5 is the original thresholded at `sigmoid(offset)`. Its AP is unchanged.

use anyhow::Context as _;
use serde::Deserialize;

use crate::cli::CalibrateArgs;
use crate::eval::F1Curve;
use crate::output;

/// The part of an `occ eval` report that calibration reads.
#[derive(Debug, Deserialize)]
struct Report {
    model: String,
    variant: String,
    logs: Vec<String>,
    horizons_s: Vec<f64>,
    forecasts_evaluated: u64,
    f1_curve: F1Curve,
}

/// `occ calibrate --model M.onnx --eval val.json --out M_cal.onnx`.
pub fn run(args: &CalibrateArgs) -> anyhow::Result<()> {
    let text = std::fs::read_to_string(&args.eval)
        .with_context(|| format!("reading {}", args.eval.display()))?;
    let report: Report = serde_json::from_str(&text).with_context(|| {
        format!(
            "{}: not an `occ eval --json` report with an F1 curve (re-run occ eval)",
            args.eval.display()
        )
    })?;
    anyhow::ensure!(
        report.model != "persistence",
        "{}: the report is of persistence, not of a model",
        args.eval.display()
    );
    let variant = crate::eval::stored_variant(&args.model)?.unwrap_or(occ_graph::Variant::Ours);
    anyhow::ensure!(
        variant.name() == report.variant,
        "{} is a {} model, but {} evaluated a {} model",
        args.model.display(),
        variant.name(),
        args.eval.display(),
        report.variant
    );
    let same_file = std::path::Path::new(&report.model).file_name() == args.model.file_name();
    if !same_file {
        tracing::warn!(
            "{} evaluated {}, not {}: the offsets are those of the evaluated model",
            args.eval.display(),
            report.model,
            args.model.display()
        );
    }
    let curve = &report.f1_curve;
    anyhow::ensure!(
        curve.best_offset_logit.len() == report.horizons_s.len(),
        "{}: the F1 curve has {} horizons, the report {}",
        args.eval.display(),
        curve.best_offset_logit.len(),
        report.horizons_s.len()
    );
    anyhow::ensure!(
        args.min_gain.is_finite() && args.min_gain >= 0.0,
        "--min-gain {} must be a finite F1 gain of at least 0",
        args.min_gain
    );
    let at_zero = curve
        .offsets_logit
        .iter()
        .position(|&o| o == 0.0)
        .context("the F1 curve has no offset 0")?;
    let offsets: Vec<f32> = curve
        .best_offset_logit
        .iter()
        .zip(&curve.best_f1)
        .zip(&curve.f1)
        .zip(&report.horizons_s)
        .map(|(((offset, best), row), h)| {
            let none = || {
                format!(
                    "{}: no forecast evaluated at {h} s, so no threshold to choose",
                    args.eval.display()
                )
            };
            let (offset, best) = (offset.with_context(none)?, best.with_context(none)?);
            let zero = row.get(at_zero).copied().flatten().with_context(none)?;
            Ok(if best - zero >= args.min_gain {
                offset
            } else {
                0.0
            })
        })
        .collect::<anyhow::Result<_>>()?;
    let bytes =
        std::fs::read(&args.model).with_context(|| format!("reading {}", args.model.display()))?;
    let calibrated = occ_onnx::calibrate::apply_logit_offsets(
        &bytes,
        &offsets,
        variant == occ_graph::Variant::Ff,
    )
    .with_context(|| format!("calibrating {}", args.model.display()))?;
    std::fs::write(&args.out, calibrated)
        .with_context(|| format!("writing {}", args.out.display()))?;
    output::line(&format!(
        "decision thresholds from {} ({} forecasts on {} log(s): {})",
        args.eval.display(),
        report.forecasts_evaluated,
        report.logs.len(),
        report.logs.join(", ")
    ));
    output::line(&format!(
        "{:>10}  {:>10}  {:>9}  {:>8}  {:>8}",
        "horizon_s", "offset", "threshold", "f1 at 0", "f1 then"
    ));
    for (h, (&t, &o)) in report.horizons_s.iter().zip(&offsets).enumerate() {
        let f = |v: Option<f64>| v.map_or_else(|| "-".into(), |v| format!("{v:.3}"));
        output::line(&format!(
            "{t:>10.1}  {o:>+10.2}  {:>9.3}  {:>8}  {:>8}",
            occ_metrics::f1_threshold_at_offset(o),
            f(curve
                .f1
                .get(h)
                .and_then(|r| r.get(at_zero).copied().flatten())),
            f(curve.f1.get(h).and_then(|row| {
                let k = curve.offsets_logit.iter().position(|&x| x == o)?;
                row.get(k).copied().flatten()
            })),
        ));
    }
    output::line(&format!(
        "{}: {} with these offsets on its occupancy logits (metadata {})",
        args.out.display(),
        args.model.display(),
        occ_onnx::calibrate::OFFSETS_METADATA
    ));
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use occ_onnx::synthetic::{self, Topology};

    fn report(model: &str, variant: &str, rows: Vec<Vec<Option<f64>>>) -> String {
        serde_json::json!({
            "model": model,
            "variant": variant,
            "logs": ["val_urban_201.mcap"],
            "horizons_s": (0..rows.len()).map(|h| h as f64 * 0.5).collect::<Vec<_>>(),
            "forecasts_evaluated": 10,
            "f1_curve": F1Curve::new(rows),
        })
        .to_string()
    }

    #[test]
    fn offsets_move_only_where_they_gain_and_bad_reports_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let mut spec = synthetic::network(&Topology::tiny(2, 8, 8, 2), 3);
        spec.metadata = vec![(occ_model::METADATA_VARIANT.into(), "ours".into())];
        let model = dir.path().join("m.onnx");
        occ_onnx::write_onnx(&spec, &model).unwrap();
        let n = occ_metrics::F1_CURVE_LEN;
        // horizon 0: best at -1.0 (index 8) by 0.01; horizon 1: best at -0.5 by 0.0005
        let mut r0 = vec![Some(0.70); n];
        r0[8] = Some(0.71);
        let mut r1 = vec![Some(0.60); n];
        r1[10] = Some(0.6005);
        let eval = dir.path().join("val.json");
        std::fs::write(
            &eval,
            report("m.onnx", "ours", vec![r0.clone(), r1.clone()]),
        )
        .unwrap();
        let out = dir.path().join("cal.onnx");
        let args = |eval: &std::path::Path| CalibrateArgs {
            model: model.clone(),
            eval: eval.to_path_buf(),
            out: out.clone(),
            min_gain: 0.001,
        };
        run(&args(&eval)).unwrap();
        let meta = occ_onnx::read_metadata(&out).unwrap();
        assert_eq!(
            occ_onnx::calibrate::recorded_offsets(&meta),
            Some(vec![-1.0, 0.0])
        );
        // persistence, another variant, a missing horizon, a report without a curve
        for (name, text) in [
            (
                "pers",
                report("persistence", "ours", vec![r0.clone(), r1.clone()]),
            ),
            ("ff", report("m.onnx", "ff", vec![r0.clone(), r1.clone()])),
            (
                "gap",
                report("m.onnx", "ours", vec![r0.clone(), vec![None; n]]),
            ),
            (
                "old",
                r#"{"model": "m.onnx", "variant": "ours"}"#.to_string(),
            ),
        ] {
            let path = dir.path().join(format!("{name}.json"));
            std::fs::write(&path, text).unwrap();
            let e = run(&args(&path)).unwrap_err();
            assert!(!format!("{e:#}").is_empty(), "{name}");
        }
        let e = format!("{:#}", run(&args(&dir.path().join("ff.json"))).unwrap_err());
        assert!(e.contains("is a ours model, but"), "{e}");
    }
}
