//! `occ sim`, `occ inspect`, `occ demo` and `occ bench sim`.

use std::path::Path;

use anyhow::{Context, bail};
use indicatif::{ProgressBar, ProgressStyle};
use occ_clock::Stopwatch;
use occ_geom::{Grid, Profile};
use occ_log::LogTopics;
use occ_sim::{LidarConfig, Scenario, SimConfig};
use serde_json::json;

use crate::cli::{DemoArgs, InspectArgs, SimArgs, SimBenchArgs};
use crate::output;

fn sim_config(args: &SimArgs) -> anyhow::Result<SimConfig> {
    let scenario = Scenario::from_name(&args.scenario)?;
    let mut config = SimConfig::new(scenario, args.seed, args.duration);
    config.lidar = LidarConfig::named(&args.lidar).context("--lidar")?;
    if let Some(v) = args.mount_height_m {
        config.lidar.mount_height_m = v;
    }
    if let Some(v) = args.pitch_deg {
        config.lidar.pitch_deg = v;
    }
    config.topics = crate::cli::log_topics(&args.topics.names());
    config.format = match args.format.as_str() {
        "foxglove" => occ_log::LogFormat::Foxglove,
        "ros2" => occ_log::LogFormat::Ros2,
        other => bail!("--format {other:?}: expected foxglove or ros2"),
    };
    if let Some(v) = args.noise_m {
        config.lidar.range_noise_m = v;
    }
    if let Some(v) = args.dropout {
        config.lidar.dropout_prob = v;
    }
    if let Some(v) = args.beams {
        config.lidar.beams = v;
        config.lidar.elevations_deg.clear();
    }
    if let Some(v) = args.azimuth_steps {
        config.lidar.azimuth_steps = v;
    }
    Ok(config)
}

fn progress_bar(total: u64, what: &str) -> ProgressBar {
    let bar = ProgressBar::new(total);
    bar.set_style(
        ProgressStyle::with_template(
            "{msg} [{elapsed_precise}] {wide_bar} {pos}/{len} sweeps ({per_sec}, eta {eta})",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    bar.set_message(what.to_string());
    bar
}

fn simulate(config: &SimConfig, out: &Path) -> anyhow::Result<occ_sim::SimSummary> {
    if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir)
            .with_context(|| format!("creating the output folder {}", dir.display()))?;
    }
    let bar = progress_bar(0, "simulating");
    let watch = Stopwatch::start();
    let summary = occ_sim::write_log(config, out, &mut |done, total| {
        bar.set_length(total);
        bar.set_position(done);
    })
    .with_context(|| format!("writing the synthetic log {}", out.display()))?;
    bar.finish_and_clear();
    output::line(&format!(
        "wrote {}: {} scenario, seed {}, {:.1} s, {} sweeps, {} points, in {:.1} s",
        out.display(),
        config.scenario.name(),
        config.seed,
        summary.duration_s,
        summary.sweeps,
        summary.points,
        watch.elapsed_s()
    ));
    Ok(summary)
}

/// `occ sim`.
pub fn run_sim(args: &SimArgs) -> anyhow::Result<()> {
    let config = sim_config(args)?;
    simulate(&config, &args.out)?;
    Ok(())
}

fn inspect_and_print(path: &Path, topics: &LogTopics) -> anyhow::Result<occ_log::LogReport> {
    let report =
        occ_log::inspect(path, topics).with_context(|| format!("inspecting {}", path.display()))?;
    output::line(&report.to_string());
    report
        .check_usable()
        .with_context(|| format!("{} cannot be used by occ", path.display()))?;
    Ok(report)
}

/// Draws sweep `index` (default: the middle usable one) of a log as a BEV PNG.
fn draw_sweep(
    log: &Path,
    topics: &LogTopics,
    index: Option<usize>,
    sweeps: usize,
    png: &Path,
) -> anyhow::Result<()> {
    let reader = occ_log::LogReader::open(log, topics)
        .with_context(|| format!("opening {}", log.display()))?;
    let want = index.unwrap_or(sweeps / 2);
    let sweep = reader
        .sweeps()
        .filter_map(Result::ok)
        .nth(want)
        .with_context(|| {
            format!(
                "{} has no usable sweep number {want} ({sweeps} usable)",
                log.display()
            )
        })?;
    let grid = Grid::profile(Profile::Reference);
    crate::render::sweep_bev_png(
        &grid,
        &sweep.points_sensor,
        &sweep.world_from_sensor,
        &sweep.boxes,
        png,
    )?;
    output::line(&format!(
        "drew sweep {want} ({} points, {} boxes) into {}",
        sweep.points_sensor.len(),
        sweep.boxes.len(),
        png.display()
    ));
    Ok(())
}

/// `occ inspect`.
pub fn run_inspect(args: &InspectArgs) -> anyhow::Result<()> {
    let topics = crate::cli::log_topics(&args.topics.names());
    let report = inspect_and_print(&args.log, &topics)?;
    if let Some(png) = &args.png {
        draw_sweep(
            &args.log,
            &topics,
            args.sweep,
            report.sweep_count as usize,
            png,
        )?;
    }
    Ok(())
}

/// The shipped `cpu` model with its thresholds chosen on validation (RESULTS.md;
/// `scripts/train_by_epoch.sh` trained it and `occ calibrate` set them), which `occ demo` writes next to its recording and runs.
const SHIPPED_MODEL: &[u8] = include_bytes!("../../../deploy/models/cpu_cal.onnx");

/// The graph `occ demo` runs, with `@LOG@`, `@RECORDING@`, `@PREFIX@`, `@PACE@` and `@MODEL@`
/// to fill.
const DEMO_GRAPH: &str = include_str!("demo_graph.toml");

/// A TOML basic string's contents for `text` (quotes and backslashes escaped).
fn toml_escape(text: &str) -> String {
    text.replace('\\', "\\\\").replace('"', "\\\"")
}

/// `occ demo`: simulate the embedded default scene, inspect the log, replay it at real time
/// through the whole graph under the supervisor, and print the latency table and the online
/// critic's metrics. Everything lands in `--out`: the log, `bev.png`, `graph.toml`,
/// `recording.mcap`, `latency.json` and `latency.svg`.
pub fn run_demo(args: &DemoArgs) -> anyhow::Result<()> {
    let scenario = Scenario::from_name(&args.scenario)?;
    let mut config = SimConfig::new(scenario, args.seed, args.duration);
    config.lidar = LidarConfig::named(&args.lidar).context("--lidar")?;
    if let Some(v) = args.mount_height_m {
        config.lidar.mount_height_m = v;
    }
    let log = args
        .out
        .join(format!("{}-seed{}.mcap", scenario.name(), args.seed));
    simulate(&config, &log)?;
    output::line("");
    let report = inspect_and_print(&log, &config.topics)?;
    let png = args.out.join("bev.png");
    draw_sweep(
        &log,
        &config.topics,
        None,
        report.sweep_count as usize,
        &png,
    )?;

    let out = std::path::absolute(&args.out)
        .with_context(|| format!("resolving {}", args.out.display()))?;
    let recording = out.join("recording.mcap");
    let graph_path = out.join("graph.toml");
    let model = match args.model.as_deref() {
        None => {
            let shipped = out.join("model.onnx");
            std::fs::write(&shipped, SHIPPED_MODEL)
                .with_context(|| format!("writing {}", shipped.display()))?;
            Some(shipped)
        }
        Some("persistence") => None,
        Some(path) => Some(std::path::absolute(path).with_context(|| format!("--model {path}"))?),
    };
    let text = DEMO_GRAPH
        .replace(
            "@LOG@",
            &toml_escape(
                &out.join(log.file_name().unwrap_or_default())
                    .to_string_lossy(),
            ),
        )
        .replace("@RECORDING@", &toml_escape(&recording.to_string_lossy()))
        .replace("@PREFIX@", &format!("occ_demo_{}_", std::process::id()))
        .replace("@PACE@", &args.pace)
        .replace(
            "@MODEL@",
            &toml_escape(&model.as_deref().unwrap_or(Path::new("")).to_string_lossy()),
        );
    std::fs::write(&graph_path, text)
        .with_context(|| format!("writing {}", graph_path.display()))?;
    let mut graph = occ_graph::load(&graph_path).map_err(|errors| {
        anyhow::anyhow!(
            "{}: the demo graph is invalid:\n{errors}",
            graph_path.display()
        )
    })?;
    if model.is_none() {
        graph.set_forecaster_model(occ_graph::Backend::Persistence, None);
    }
    let reader = occ_log::LogReader::open(&log, &config.topics)
        .with_context(|| format!("reading {}", log.display()))?;
    crate::graph_run::fit_max_points(&mut graph, [&reader]);
    output::line(&format!(
        "forecaster: {}",
        model.as_ref().map_or_else(
            || "the persistence baseline".to_string(),
            |m| format!("the ONNX model {} (tract)", m.display())
        )
    ));
    output::line("");
    output::line(&format!(
        "replaying {} through the graph ({}; pace {}):",
        log.display(),
        graph_path.display(),
        args.pace
    ));
    let json = out.join("latency.json");
    let plot = out.join("latency.svg");
    let outcome = crate::graph_run::run_graph(
        &graph,
        None,
        Some(&json),
        Some(&plot),
        crate::graph_run::binaries(args.bin_dir.as_ref()),
        None,
    )?;
    if !outcome.finished {
        output::line("the graph was stopped before the end of the log");
    }
    let drops: u64 = outcome.report.chains.iter().map(|c| c.drops).sum();
    let misses: u64 = outcome.report.chains.iter().map(|c| c.misses).sum();
    output::line(&format!(
        "chains: {drops} drop(s), {misses} deadline miss(es) over {} sweeps",
        report.sweep_count
    ));
    crate::critic_table::print_recording_metrics(&recording)?;
    output::line(&format!(
        "\nwrote {}, {}, {}, {} and {}",
        log.display(),
        png.display(),
        recording.display(),
        json.display(),
        plot.display()
    ));
    Ok(())
}

/// `occ bench sim`: seconds of log generated per second of wall time.
pub fn bench_sim(args: &SimBenchArgs) -> anyhow::Result<()> {
    if args.threads != 1 {
        bail!(
            "--threads {}: the simulator runs on one thread",
            args.threads
        );
    }
    let scenario = Scenario::from_name(&args.scenario)?;
    let config = SimConfig::new(scenario, 1, args.duration);
    let dir = tempfile_dir()?;
    let path = dir.join("bench-sim.mcap");
    let watch = Stopwatch::start();
    let summary = occ_sim::write_log(&config, &path, &mut |_, _| {})?;
    let wall_s = watch.elapsed_s();
    let bytes = std::fs::metadata(&path).map(|m| m.len()).unwrap_or(0);
    let _ = std::fs::remove_file(&path);
    let _ = std::fs::remove_dir(&dir);
    output::json_line(&json!({
        "bench": "sim",
        "threads": 1,
        "scenario": scenario.name(),
        "log_s": summary.duration_s,
        "sweeps": summary.sweeps,
        "points": summary.points,
        "wall_s": wall_s,
        "log_s_per_wall_s": summary.duration_s / wall_s,
        "sweeps_per_s": summary.sweeps as f64 / wall_s,
        "file_bytes": bytes,
    }));
    Ok(())
}

fn tempfile_dir() -> anyhow::Result<std::path::PathBuf> {
    let dir = std::env::temp_dir().join(format!("occ-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    Ok(dir)
}
