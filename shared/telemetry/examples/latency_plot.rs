//! Render a sample latency report, table and plot from synthetic stamps.
//!
//! `cargo run -p occ-telemetry --example latency_plot -- OUT_DIR` writes `latency.json`,
//! `latency.txt`, `latency.svg` and `latency.png` into `OUT_DIR` (default: the temp dir).

use std::path::PathBuf;

use occ_msg::FrameHeader;
use occ_telemetry::plot::{DEFAULT_HEIGHT_PX, DEFAULT_WIDTH_PX, write_plot};
use occ_telemetry::{ChainSpec, LatencyRecorder, RecorderConfig, Stamp, TelemetryError};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let out = std::env::args_os()
        .nth(1)
        .map_or_else(std::env::temp_dir, PathBuf::from);
    std::fs::create_dir_all(&out)?;
    let mut rec = LatencyRecorder::new(
        vec![
            ChainSpec::new("sweep_to_plan", "ingest", "scorer", 100),
            ChainSpec::new("sweep_to_forecast", "ingest", "forecaster", 60),
        ],
        RecorderConfig::default(),
    )?;
    let ms = 1_000_000i64;
    // 60 s at 10 Hz, with a deterministic wobble, a slow patch and a few lost sweeps.
    for sweep in 0..600u64 {
        let t0 = 5_000 * ms + sweep as i64 * 100 * ms;
        let header = FrameHeader {
            sequence: sweep,
            sweep_id: sweep,
            sensor_time_ns: sweep as i64 * 100 * ms,
            ingest_mono_ns: t0,
            ..FrameHeader::default()
        };
        let wobble = ((sweep * 7919) % 23) as i64;
        let slow = if (300..330).contains(&sweep) { 45 } else { 0 };
        let vox = t0 + (8 + wobble / 4) * ms;
        let fc = vox + (25 + wobble + slow) * ms;
        let plan = fc + (12 + wobble / 2) * ms;
        let mut feed = vec![
            Stamp {
                stage: "ingest",
                input: None,
                header,
                received_mono_ns: t0 - ms,
                done_mono_ns: t0,
            },
            Stamp {
                stage: "voxelizer",
                input: Some("sweeps"),
                header,
                received_mono_ns: t0 + ms,
                done_mono_ns: vox,
            },
            Stamp {
                stage: "forecaster",
                input: Some("grids"),
                header,
                received_mono_ns: vox,
                done_mono_ns: fc,
            },
        ];
        if sweep % 97 != 50 {
            feed.push(Stamp {
                stage: "scorer",
                input: Some("forecasts"),
                header,
                received_mono_ns: fc,
                done_mono_ns: plan,
            });
        }
        for stamp in &feed {
            rec.record(stamp);
        }
    }
    rec.set_restarts("forecaster", 1);
    let report = rec.report_final();
    report.write_json(&out.join("latency.json"))?;
    std::fs::write(out.join("latency.txt"), report.to_string())?;
    let series = rec.series();
    for name in ["latency.svg", "latency.png"] {
        write_plot(
            &series,
            &out.join(name),
            DEFAULT_WIDTH_PX,
            DEFAULT_HEIGHT_PX,
        )
        .map_err(|e: TelemetryError| Box::new(e) as Box<dyn std::error::Error>)?;
    }
    Ok(())
}
