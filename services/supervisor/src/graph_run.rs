//! `occ run`, `occ replay` and `occ profile`: a graph file under the supervisor, with the
//! latency report (table, JSON, plot).

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context as _;
use occ_clock::{Clock, SystemMonotonicClock};
use occ_graph::{Graph, Mode, NodeKind, Pace};
use occ_supervise::{BinaryResolver, StageRunState, Supervisor};
use occ_telemetry::LatencyReport;

use crate::cli::GraphArgs;
use crate::output;

/// Width and height of the latency plot, pixels.
const PLOT_SIZE_PX: (u32, u32) = (1000, 420);

/// A graph file resolved for `mode` (its `[mode.<mode>]` overlay applied).
pub fn resolve_graph(path: &Path, mode: Mode) -> anyhow::Result<Graph> {
    let base = occ_graph::load(path).map_err(|errors| {
        crate::ConfigError(format!(
            "{}: {} error(s) in the graph file (run `occ check {}`):\n{errors}",
            path.display(),
            errors.len(),
            path.display()
        ))
    })?;
    if base.overlay_modes().contains(&mode) || base.mode() != mode {
        base.apply_mode(mode).map_err(|errors| {
            anyhow::Error::from(crate::ConfigError(format!(
                "{}: in mode {}: {} error(s):\n{errors}",
                path.display(),
                mode.name(),
                errors.len()
            )))
        })
    } else {
        Ok(base)
    }
}

/// Raises `graph`'s `max_points` where a log's sweeps would not fit: the first sweep of
/// each reader, plus a quarter for the sweeps around it, rounded up to 4096 (points beyond
/// `max_points` are dropped and counted by ingest). Says so on stderr when it does.
pub fn fit_max_points<'a>(
    graph: &mut Graph,
    readers: impl IntoIterator<Item = &'a occ_log::LogReader>,
) {
    let before = graph.max_points();
    let mut most = 0usize;
    for reader in readers {
        if let Some(sweep) = reader.sweeps().find_map(Result::ok) {
            most = most.max(sweep.points_sensor.len());
        }
    }
    let wanted = (most + most / 4).div_ceil(4096) * 4096;
    if wanted > before {
        let after = graph.fit_max_points(wanted);
        eprintln!(
            "occ: the log's sweeps have about {most} points: max_points raised from {before} to {after}"
        );
    }
}

/// A graph file resolved for `mode`, with the command line's settings applied.
pub fn load_graph(path: &Path, mode: Mode, args: &GraphArgs) -> anyhow::Result<Graph> {
    let mut graph = resolve_graph(path, mode)?;
    let topics = args.topics.apply(&mut graph);
    if let Some(log) = &args.log {
        anyhow::ensure!(log.exists(), "--log {}: no such file", log.display());
        graph.set_ingest_log(log.clone());
    }
    let logs: Vec<std::path::PathBuf> = graph
        .nodes()
        .iter()
        .filter_map(|n| n.ingest.as_ref().and_then(|i| i.log.clone()))
        .collect();
    let mut readers = Vec::new();
    for log in &logs {
        let reader = occ_log::LogReader::open(log, &topics)
            .with_context(|| format!("--log {}", log.display()))?;
        readers.push(reader);
    }
    fit_max_points(&mut graph, &readers);
    if let Some(addr) = args.live {
        let recorders: Vec<String> = graph
            .nodes()
            .iter()
            .filter(|n| n.kind == NodeKind::Recorder)
            .map(|n| n.name.clone())
            .collect();
        let [recorder] = recorders.as_slice() else {
            if recorders.is_empty() {
                anyhow::bail!(
                    "--live {addr}: {} has no recorder node, and the live view streams what the recorder records",
                    path.display()
                );
            }
            anyhow::bail!(
                "--live {addr}: {} has {} recorder nodes; the live view needs exactly one",
                path.display(),
                recorders.len()
            );
        };
        graph.set_node_flag(recorder, "--live", &addr.to_string());
        if !addr.ip().is_loopback() {
            tracing::warn!(%addr, "the live view listens beyond this machine (not a loopback address)");
        }
    }
    if let Some(pace) = &args.pace {
        let pace = Pace::parse(pace).ok_or_else(|| {
            anyhow::anyhow!("--pace {pace:?}: expected realtime, lockstep or x<N>")
        })?;
        graph.set_ingest_pace(pace);
    }
    for node in graph.nodes() {
        if let Some(ingest) = &node.ingest
            && ingest.source == occ_graph::Source::Log
            && ingest.log.is_none()
        {
            anyhow::bail!(
                "{}: node {:?} replays a log but none is given: pass --log FILE.mcap",
                path.display(),
                node.name
            );
        }
    }
    Ok(graph)
}

/// What a graph run produced.
#[derive(Debug)]
pub struct GraphOutcome {
    /// The final latency report.
    pub report: LatencyReport,
    /// Whether every stage finished by itself (end of log) rather than being stopped.
    pub finished: bool,
}

/// Runs `graph` under the supervisor until every stage finished (end of log), `duration_s`
/// passed, or SIGINT/SIGTERM; then stops it, prints the latency table, and writes the JSON
/// and the plot when asked.
pub fn run_graph(
    graph: &Graph,
    duration_s: Option<f64>,
    json: Option<&Path>,
    plot: Option<&Path>,
    binaries: BinaryResolver,
    metrics: Option<std::net::SocketAddr>,
) -> anyhow::Result<GraphOutcome> {
    occ_stage::install_stop_handlers().context("installing the SIGINT/SIGTERM handlers")?;
    // bound before the graph starts, so that a taken address fails fast
    let mut exporter = match metrics {
        Some(addr) => {
            let server = crate::metrics::MetricsServer::start(addr)?;
            eprintln!(
                "occ: metrics (Prometheus text format) at http://{}/metrics",
                server.addr()
            );
            Some(server.exporter())
        }
        None => None,
    };
    let clock: Arc<dyn Clock> = Arc::new(SystemMonotonicClock::new());
    let mut sup = Supervisor::new(graph, binaries, Arc::clone(&clock))
        .with_context(|| format!("graph {:?}", graph.name()))?
        .with_stage_log(crate::stage_log_filter());
    eprintln!(
        "occ: starting graph {:?} ({} mode, {} stages, prefix {})",
        graph.name(),
        graph.mode().name(),
        graph.nodes().len(),
        sup.transport_config().prefix
    );
    sup.start()
        .with_context(|| format!("starting graph {:?}", graph.name()))?;
    eprintln!("occ: every stage is ready; Ctrl-C stops the graph");
    if let Some(e) = exporter.as_mut() {
        e.attach_critic(graph, &mut sup);
    }
    let shm = shm_usage(&sup.transport_config().prefix);
    eprintln!(
        "occ: shared memory of the graph: {:.1} MiB mapped in {} files under /dev/shm ({:.1} MiB resident)",
        shm.apparent_bytes as f64 / 1048576.0,
        shm.files,
        shm.resident_bytes as f64 / 1048576.0
    );
    let timeout = duration_s.map_or(Duration::from_secs(u64::MAX / 4), Duration::from_secs_f64);
    let deadline_ns = clock
        .now_ns()
        .saturating_add(i64::try_from(timeout.as_nanos()).unwrap_or(i64::MAX));
    // watched in slices of at most a second, so that the metrics stay fresh
    let stopped_early = loop {
        let left_ns = deadline_ns.saturating_sub(clock.now_ns()).max(0);
        let slice = Duration::from_nanos(left_ns.unsigned_abs()).min(Duration::from_secs(1));
        let stopped = sup
            .watch_until(slice, |_| occ_stage::stop_signalled())
            .with_context(|| format!("graph {:?} failed", graph.name()))?;
        if let Some(e) = exporter.as_mut() {
            e.refresh(&mut sup, clock.now_ns(), false);
        }
        let all_finished = sup
            .stages()
            .iter()
            .all(|s| s.state == StageRunState::Finished);
        if stopped || all_finished || clock.now_ns() >= deadline_ns {
            break stopped;
        }
    };
    let finished = sup
        .stages()
        .iter()
        .all(|s| s.state == StageRunState::Finished);
    if stopped_early {
        eprintln!("occ: stop requested");
    } else if !finished {
        eprintln!("occ: duration reached; stopping");
    }
    if let Some(e) = exporter.as_mut() {
        // the critic's last evaluations (the stop closes the supervisor's subscriber)
        e.refresh(&mut sup, clock.now_ns(), true);
    }
    sup.stop().context("stopping the graph")?;
    if let Some(e) = exporter.as_mut() {
        e.refresh(&mut sup, clock.now_ns(), true);
    }
    let report = sup.latency_report();
    let series = sup.latency_series();
    output::line(&report.to_string());
    for stage in sup.stages() {
        if stage.restarts > 0 || stage.hangs > 0 {
            output::line(&format!(
                "stage {}: {} restart(s), {} hang(s)",
                stage.name, stage.restarts, stage.hangs
            ));
        }
    }
    if let Some(path) = json {
        report
            .write_json(path)
            .with_context(|| format!("writing the latency report {}", path.display()))?;
        eprintln!("occ: latency report written to {}", path.display());
    }
    if let Some(path) = plot {
        occ_telemetry::plot::write_plot(&series, path, PLOT_SIZE_PX.0, PLOT_SIZE_PX.1)
            .with_context(|| format!("writing the latency plot {}", path.display()))?;
        eprintln!("occ: latency plot written to {}", path.display());
    }
    Ok(GraphOutcome { report, finished })
}

/// How a graph run to its end went.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct RunEnd {
    /// Whether a stop signal ended it.
    pub stopped: bool,
    /// The stages that restarted or hung: `(node, restarts, hangs)`, in graph order.
    pub troubles: Vec<(String, u32, u32)>,
}

impl RunEnd {
    /// Restarts of every stage together.
    pub fn restarts(&self) -> u32 {
        self.troubles.iter().map(|t| t.1).sum()
    }

    /// `critic restarted 1 time(s) (1 hang)`, one clause a stage; empty without troubles.
    pub fn describe(&self) -> String {
        let parts: Vec<String> = self
            .troubles
            .iter()
            .map(|(name, restarts, hangs)| {
                format!("{name} restarted {restarts} time(s) ({hangs} hang(s) found)")
            })
            .collect();
        parts.join(", ")
    }
}

/// Runs `graph` under a supervisor until every stage finished (the end of a lock-step
/// replay) or a stop signal came, calling `tick` about every 250 ms (progress bars).
/// Returns whether a stop signal ended it and which stages restarted or hung. The stages
/// are stopped either way.
pub fn run_to_end(
    graph: &Graph,
    binaries: BinaryResolver,
    clock: Arc<dyn Clock>,
    what: &str,
    mut tick: impl FnMut(&Supervisor),
) -> anyhow::Result<RunEnd> {
    let mut sup =
        Supervisor::new(graph, binaries, clock)?.with_stage_log(crate::stage_log_filter());
    sup.start()
        .with_context(|| format!("starting the {what} graph"))?;
    let stopped = loop {
        let stopped =
            sup.watch_until(Duration::from_millis(250), |_| occ_stage::stop_signalled())?;
        tick(&sup);
        let finished = sup
            .stages()
            .iter()
            .all(|s| s.state == StageRunState::Finished);
        if stopped || finished {
            break stopped;
        }
    };
    sup.stop()
        .with_context(|| format!("stopping the {what} graph"))?;
    let troubles = sup
        .stages()
        .iter()
        .filter(|s| s.restarts > 0 || s.hangs > 0)
        .map(|s| (s.name.clone(), s.restarts, s.hangs))
        .collect();
    Ok(RunEnd { stopped, troubles })
}

/// What a graph holds in `/dev/shm`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ShmUsage {
    /// Files whose name contains the graph's prefix.
    pub files: usize,
    /// Their sizes (what is mapped).
    pub apparent_bytes: u64,
    /// Their allocated blocks (what is resident: pages touched).
    pub resident_bytes: u64,
}

/// The shared memory of the graph with transport prefix `prefix`.
pub fn shm_usage(prefix: &str) -> ShmUsage {
    use std::os::unix::fs::MetadataExt as _;
    let mut usage = ShmUsage::default();
    let Ok(dir) = std::fs::read_dir("/dev/shm") else {
        return usage;
    };
    for entry in dir.flatten() {
        if entry.file_name().to_string_lossy().contains(prefix)
            && let Ok(meta) = entry.metadata()
        {
            usage.files += 1;
            usage.apparent_bytes += meta.len();
            usage.resident_bytes += meta.blocks() * 512;
        }
    }
    usage
}

/// Where the stage binaries are: `--bin-dir`, else next to `occ`.
pub fn binaries(bin_dir: Option<&PathBuf>) -> BinaryResolver {
    match bin_dir {
        Some(dir) => BinaryResolver::in_dir(dir),
        None => BinaryResolver::next_to_current_exe(),
    }
}

/// `occ run | replay | profile GRAPH.toml`.
pub fn run_mode(mode: Mode, args: &GraphArgs) -> anyhow::Result<()> {
    let graph = load_graph(&args.graph, mode, args)?;
    let (json, plot) = match mode {
        Mode::Profile => (
            Some(
                args.json
                    .clone()
                    .unwrap_or_else(|| PathBuf::from("latency.json")),
            ),
            Some(
                args.plot
                    .clone()
                    .unwrap_or_else(|| PathBuf::from("latency.svg")),
            ),
        ),
        _ => (args.json.clone(), args.plot.clone()),
    };
    run_graph(
        &graph,
        args.duration,
        json.as_deref(),
        plot.as_deref(),
        binaries(args.bin_dir.as_ref()),
        args.metrics,
    )?;
    Ok(())
}
