//! `occ eval GRAPH.toml --model M.onnx --log FILE... [--json F] [--figures DIR] [--record F]`:
//! the paper's metrics of a forecaster, measured through the graph.
//!
//! Each log is replayed in lock-step (nothing dropped) through the eval graph with the
//! forecaster running `--model` (an ONNX file, or `persistence` for the baseline). The
//! online critic scores every forecast whose future sweeps exist (ALGORITHMS.md §5) and
//! the scorer plans on it; the recorder writes it all. From the recordings and the logs
//! this command then computes:
//! - Table 1: BCE, F1, AP and abs-rel per horizon, each averaged over the forecasts of all
//!   logs (per horizon, over the forecasts with a finite value), then over the horizons;
//! - Tables 2 and 3: L2 distance of the plan from the expert (the logged future poses) and
//!   point and box collision rates with the logged object boxes at 1, 2 and 3 s
//!   (ALGORITHMS.md §7, [`occ_plan::PlanningMetrics`]), with the reference rows `constant`
//!   (keep speed and curvature) and `oracle` (the drawn candidate nearest the expert), and
//!   the frames whose expert leaves the grid apart ([`crate::plan_rows`]);
//! - figures for chosen frames (PNG, [`crate::render::eval_figure_png`]);
//! - the recordings themselves (`--record`): forecasts and ground-truth freespace as
//!   `foxglove.Grid`, plans, per-forecast metrics, so others can check the figures.
//!
//! An ONNX model exported by occ says in its metadata whether its head is occupancy (`ours`,
//! `il`) or freespace (`ff`); the critic is told (`--variant` overrides).

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::Ordering::Relaxed;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize};

use anyhow::Context as _;
use foxglove::messages as fg;
use occ_clock::{Clock, SystemMonotonicClock};
use occ_geom::{Grid, yaw_of};
use occ_graph::{Backend, Mode, NodeKind, Pace, Variant};
use occ_log::LogReader;
use occ_metrics::{F1_CURVE_LEN, F1_CURVE_OFFSETS_LOGIT};
use occ_plan::{PlanningReport, Waypoint, boxes_in_reference, expert_trajectory};
use occ_recorder::{ForecastMetrics, TOPIC_FREESPACE, TOPIC_METRICS, TOPIC_OCCUPANCY, TOPIC_PLAN};
use prost::Message as _;
use serde::{Deserialize, Serialize};

use crate::cli::EvalArgs;
use crate::output;
use crate::plan_rows::{PlanningRows, PlanningTables, ScorerDraw};

/// Figures drawn per log when `--frames` is not given.
const DEFAULT_FIGURES_PER_LOG: usize = 3;

/// The model `occ eval` runs: an ONNX file or the persistence baseline.
#[derive(Debug, Clone)]
struct ModelChoice {
    backend: Backend,
    path: Option<PathBuf>,
    variant: Variant,
    label: String,
}

fn model_choice(args: &EvalArgs) -> anyhow::Result<ModelChoice> {
    let forced = match &args.variant {
        Some(name) => Some(
            Variant::from_name(name)
                .ok_or_else(|| anyhow::anyhow!("--variant {name:?}: expected ours, ff or il"))?,
        ),
        None => None,
    };
    if args.model == "persistence" {
        return Ok(ModelChoice {
            backend: Backend::Persistence,
            path: None,
            variant: forced.unwrap_or(Variant::Ours),
            label: "persistence".to_string(),
        });
    }
    let path =
        std::path::absolute(&args.model).with_context(|| format!("--model {}", args.model))?;
    anyhow::ensure!(
        path.is_file(),
        "--model {}: no such file (an ONNX model, or `persistence`)",
        path.display()
    );
    let stored = stored_variant(&path).with_context(|| format!("--model {}", path.display()))?;
    Ok(ModelChoice {
        backend: Backend::Onnx,
        variant: forced.or(stored).unwrap_or(Variant::Ours),
        label: path.display().to_string(),
        path: Some(path),
    })
}

/// The names of `graph`'s scorer nodes.
fn scorer_names(graph: &occ_graph::Graph) -> Vec<String> {
    graph
        .nodes()
        .iter()
        .filter(|n| n.kind == NodeKind::Scorer)
        .map(|n| n.name.clone())
        .collect()
}

/// Sets `--prior-weight` on every scorer node of `graph` when `weight` is given, and
/// returns the weight the scorers run with where a flag names it (`None`: their default).
fn set_prior_weight(
    graph: &mut occ_graph::Graph,
    weight: Option<f64>,
) -> anyhow::Result<Option<f64>> {
    const FLAG: &str = "--prior-weight";
    if let Some(w) = weight {
        anyhow::ensure!(
            w.is_finite() && w >= 0.0,
            "--prior-weight {w}: a weight must be finite and at least 0"
        );
        for name in &scorer_names(graph) {
            graph.set_node_flag(name, FLAG, &w.to_string());
        }
        return Ok(Some(w));
    }
    // the graph file's own setting, `--prior-weight W` or `--prior-weight=W`
    let named = graph
        .nodes()
        .iter()
        .filter(|n| n.kind == NodeKind::Scorer)
        .find_map(|n| n.flag_value(FLAG));
    named
        .map(|v| {
            v.parse::<f64>()
                .with_context(|| format!("the scorer's {FLAG} {v:?} in the graph file"))
        })
        .transpose()
}

/// Sets `--prior` on every scorer node of `graph` when `model` is given, and returns the
/// prior the scorers run with (the graph file's `--prior`, else the scorer's default), as
/// the oracle's draw reads it ([`crate::plan_rows::scorer_prior`]).
fn set_prior_model(
    graph: &mut occ_graph::Graph,
    model: Option<occ_plan::PriorModel>,
) -> anyhow::Result<occ_plan::PriorModel> {
    if let Some(m) = model {
        for name in &scorer_names(graph) {
            graph.set_node_flag(name, "--prior", m.name());
        }
    }
    crate::plan_rows::scorer_prior(graph)
}

/// The variant an ONNX model says it is (`occ.variant` in its metadata), if any.
pub(crate) fn stored_variant(path: &Path) -> anyhow::Result<Option<Variant>> {
    Ok(occ_onnx::read_metadata(path)?
        .iter()
        .find(|(k, _)| k == occ_model::METADATA_VARIANT)
        .and_then(|(_, v)| Variant::from_name(v)))
}

/// Where the recording of log `k` of `n` goes.
fn record_path(record: Option<&Path>, tmp: &Path, k: usize, n: usize) -> PathBuf {
    match record {
        Some(p) if n == 1 => p.to_path_buf(),
        Some(p) => {
            let stem = p
                .file_stem()
                .map_or_else(|| "eval".into(), |s| s.to_string_lossy().into_owned());
            p.with_file_name(format!("{stem}_{k}.mcap"))
        }
        None => tmp.join(format!("eval_{k}.mcap")),
    }
}

/// What one recording holds that the evaluation needs.
#[derive(Debug, Default)]
struct Recorded {
    /// Per-forecast critic metrics (not the run summary), in sweep order.
    metrics: Vec<ForecastMetrics>,
    /// Plans by sweep id: sensor time and waypoints in the sweep's sensor frame.
    plans: BTreeMap<u64, (i64, Vec<Waypoint>)>,
}

/// Checks, once per file, that the MCAP file `bytes` (read from `path`) can be streamed
/// safely: its framing (when it is whole) and every chunk's lengths (`occ_log::scan`; the
/// `mcap` stream trusts them). [`for_each_message`] expects bytes that passed.
pub(crate) fn check_recording(bytes: &[u8], path: &Path) -> anyhow::Result<()> {
    if bytes.len() >= 16 && bytes.starts_with(mcap::MAGIC) && bytes.ends_with(mcap::MAGIC) {
        occ_log::scan::check_framing(bytes).map_err(|e| {
            anyhow::anyhow!("{}: damaged at {}: {}", path.display(), e.where_, e.reason)
        })?;
    }
    if let Some((at, reason)) = occ_log::scan::first_bad_record(bytes) {
        anyhow::bail!("{}: damaged at byte {at}: {reason}", path.display());
    }
    Ok(())
}

/// Calls `f(index, topic, log_time, data)` for every message of the MCAP file `bytes`
/// (read from `path`, named in errors; checked by [`check_recording`]), without copying
/// the payloads.
pub(crate) fn for_each_message(
    bytes: &[u8],
    path: &Path,
    mut f: impl FnMut(usize, &str, u64, &[u8]) -> anyhow::Result<()>,
) -> anyhow::Result<()> {
    occ_log::scan::no_panic(|| -> anyhow::Result<()> {
        let stream = mcap::MessageStream::new(bytes)
            .with_context(|| format!("{}: not an MCAP file", path.display()))?;
        for (i, m) in stream.enumerate() {
            let m = m.with_context(|| format!("{}: record after message {i}", path.display()))?;
            f(i, &m.channel.topic, m.log_time, &m.data)?;
        }
        Ok(())
    })
    .map_err(|reason| anyhow::anyhow!("{}: {reason}", path.display()))?
}

/// A plan decoded from its `foxglove.SceneUpdate`: the line strip's points and the arrows'
/// yaws (an arrow points along +x, a heading of 0 faces +y).
fn decode_plan(update: &fg::SceneUpdate) -> Option<(u64, Vec<Waypoint>)> {
    let entity = update.entities.first()?;
    let sweep_id = entity
        .metadata
        .iter()
        .find(|kv| kv.key == "sweep_id")
        .and_then(|kv| kv.value.parse().ok())?;
    let line = entity.lines.first()?;
    if line.points.len() != entity.arrows.len() {
        return None;
    }
    let waypoints = line
        .points
        .iter()
        .zip(&entity.arrows)
        .map(|(p, a)| {
            let q = a.pose.as_ref().and_then(|pose| pose.orientation.as_ref());
            let yaw = q.map_or(f64::NAN, |q| {
                let quat = nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
                    q.w, q.x, q.y, q.z,
                ));
                yaw_of(&nalgebra::Isometry3::from_parts(
                    nalgebra::Translation3::identity(),
                    quat,
                ))
            });
            Waypoint::new(p.x, p.y, yaw - std::f64::consts::FRAC_PI_2)
        })
        .collect();
    Some((sweep_id, waypoints))
}

fn read_recording(bytes: &[u8], path: &Path) -> anyhow::Result<Recorded> {
    let mut out = Recorded::default();
    for_each_message(bytes, path, |i, topic, log_time, data| {
        if topic == TOPIC_METRICS {
            let m = ForecastMetrics::decode(data)
                .with_context(|| format!("{}: message {i} on {TOPIC_METRICS}", path.display()))?;
            if !m.summary {
                out.metrics.push(m);
            }
        } else if topic == TOPIC_PLAN {
            let update = fg::SceneUpdate::decode(data)
                .with_context(|| format!("{}: message {i} on {TOPIC_PLAN}", path.display()))?;
            // the recorder writes every message at its sweep's sensor time
            let time_ns = i64::try_from(log_time).unwrap_or(i64::MAX);
            match decode_plan(&update) {
                Some((sweep_id, wps)) => {
                    out.plans.insert(sweep_id, (time_ns, wps));
                }
                None => tracing::warn!(
                    message = i,
                    "a plan in {} is malformed; skipped",
                    path.display()
                ),
            }
        }
        Ok(())
    })?;
    Ok(out)
}

/// The grids of one frame, read back from a recording.
#[derive(Debug, Clone, Default)]
pub struct FrameGrids {
    /// Occupancy probability per horizon, `[T][L * W]`, 0..=255 (the head as recorded).
    pub occupancy_u8: Vec<Vec<u8>>,
    /// Ground-truth freespace per horizon, `[T][L * W]`: -1 free, 0 unknown, 1 occupied.
    pub freespace: Vec<Vec<i8>>,
}

/// Splits a recorded `foxglove.Grid` into its fields' planes (one byte per value).
fn grid_planes(grid: &fg::Grid) -> Vec<Vec<u8>> {
    let stride = grid.cell_stride as usize;
    let fields = grid.fields.len();
    if stride == 0 || fields == 0 {
        return Vec::new();
    }
    (0..fields)
        .map(|f| {
            grid.data
                .chunks_exact(stride)
                .map(|cell| cell[f.min(stride - 1)])
                .collect()
        })
        .collect()
}

/// The grids of the frames at `times_ns` (sensor times).
fn read_frames(
    bytes: &[u8],
    path: &Path,
    times_ns: &BTreeSet<i64>,
) -> anyhow::Result<BTreeMap<i64, FrameGrids>> {
    let mut out: BTreeMap<i64, FrameGrids> = BTreeMap::new();
    for_each_message(bytes, path, |_, topic, log_time, data| {
        let t = i64::try_from(log_time).unwrap_or(i64::MAX);
        if !times_ns.contains(&t) || (topic != TOPIC_OCCUPANCY && topic != TOPIC_FREESPACE) {
            return Ok(());
        }
        let grid = fg::Grid::decode(data)
            .with_context(|| format!("{}: a grid on {topic}", path.display()))?;
        let planes = grid_planes(&grid);
        let entry = out.entry(t).or_default();
        if topic == TOPIC_OCCUPANCY {
            entry.occupancy_u8 = planes;
        } else {
            entry.freespace = planes
                .into_iter()
                .map(|p| p.into_iter().map(|b| i8::from_le_bytes([b])).collect())
                .collect();
        }
        Ok(())
    })?;
    Ok(out)
}

/// Table 1 accumulated over forecasts: per horizon, the sums and counts of each metric.
#[derive(Debug, Clone)]
struct ForecastTable {
    horizons_ms: Vec<u32>,
    sums: [Vec<f64>; 4],
    counts: [Vec<u64>; 4],
    /// Per horizon: the sums of the F1 curve's points and the forecasts that had a curve.
    curve_sums: Vec<[f64; F1_CURVE_LEN]>,
    curve_counts: Vec<u64>,
}

/// F1 per horizon with each occupancy-logit offset added to the forecast
/// (occ-metrics' `F1_CURVE_OFFSETS_LOGIT`): the curve `occ calibrate` picks a decision
/// threshold from. Offset 0 is Table 1's F1.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct F1Curve {
    /// The offsets, in the order of each horizon's row.
    pub offsets_logit: Vec<f32>,
    /// `[horizon][offset]`: mean F1 over the forecasts (`null` without any).
    pub f1: Vec<Vec<Option<f64>>>,
    /// Per horizon: the offset with the highest mean F1 (ties to the one nearest 0, then
    /// to the lower).
    pub best_offset_logit: Vec<Option<f32>>,
    /// Per horizon: that F1.
    pub best_f1: Vec<Option<f64>>,
}

impl F1Curve {
    pub(crate) fn new(f1: Vec<Vec<Option<f64>>>) -> Self {
        let offsets = F1_CURVE_OFFSETS_LOGIT.to_vec();
        let best: Vec<Option<(f32, f64)>> = f1
            .iter()
            .map(|row| {
                row.iter()
                    .zip(&offsets)
                    .filter_map(|(v, &o)| v.map(|v| (o, v)))
                    .fold(None, |best: Option<(f32, f64)>, (o, v)| match best {
                        Some((bo, bv)) if bv > v || (bv == v && bo.abs() <= o.abs()) => {
                            Some((bo, bv))
                        }
                        _ => Some((o, v)),
                    })
            })
            .collect();
        Self {
            offsets_logit: offsets,
            f1,
            best_offset_logit: best.iter().map(|b| b.map(|b| b.0)).collect(),
            best_f1: best.iter().map(|b| b.map(|b| b.1)).collect(),
        }
    }
}

/// The metric names, in the critic's column order.
const METRICS: [&str; 4] = ["bce", "f1", "ap", "abs_rel"];

impl ForecastTable {
    fn new(horizons_ms: Vec<u32>) -> Self {
        let n = horizons_ms.len();
        Self {
            horizons_ms,
            sums: std::array::from_fn(|_| vec![0.0; n]),
            counts: std::array::from_fn(|_| vec![0; n]),
            curve_sums: vec![[0.0; F1_CURVE_LEN]; n],
            curve_counts: vec![0; n],
        }
    }

    fn add(&mut self, m: &ForecastMetrics) {
        for (h, row) in m.horizons.iter().enumerate().take(self.horizons_ms.len()) {
            for (k, v) in [row.bce, row.f1, row.ap, row.abs_rel]
                .into_iter()
                .enumerate()
            {
                if v.is_finite() {
                    self.sums[k][h] += f64::from(v);
                    self.counts[k][h] += 1;
                }
            }
            if row.f1_curve.len() == F1_CURVE_LEN && row.f1_curve.iter().all(|v| v.is_finite()) {
                for (s, &v) in self.curve_sums[h].iter_mut().zip(&row.f1_curve) {
                    *s += f64::from(v);
                }
                self.curve_counts[h] += 1;
            }
        }
    }

    /// The mean F1 curve per horizon.
    fn curve(&self) -> F1Curve {
        F1Curve::new(
            self.curve_sums
                .iter()
                .zip(&self.curve_counts)
                .map(|(sums, &n)| {
                    sums.iter()
                        .map(|&s| (n > 0).then(|| s / n as f64))
                        .collect()
                })
                .collect(),
        )
    }

    /// Per metric: the per-horizon means (`None` without a finite value).
    fn means(&self, k: usize) -> Vec<Option<f64>> {
        self.sums[k]
            .iter()
            .zip(&self.counts[k])
            .map(|(&s, &n)| (n > 0).then(|| s / n as f64))
            .collect()
    }
}

fn mean_of(v: &[Option<f64>]) -> Option<f64> {
    let vals: Vec<f64> = v.iter().flatten().copied().collect();
    (!vals.is_empty()).then(|| vals.iter().sum::<f64>() / vals.len() as f64)
}

/// One log's run through the graph: what the critic should have evaluated, what it did,
/// and what went wrong.
#[derive(Debug, Clone, Serialize, PartialEq, Eq)]
pub struct LogRun {
    /// The log.
    pub log: String,
    /// Forecasts whose future is in the log: sweeps at least the longest horizon (less half
    /// a sweep period) before the log's last sweep.
    pub forecasts_expected: u64,
    /// Forecasts the critic evaluated.
    pub forecasts_evaluated: u64,
    /// `forecasts_expected - forecasts_evaluated` (0 when the critic evaluated them all).
    pub forecasts_lost: u64,
    /// Stage restarts during this log's run, all stages.
    pub restarts: u32,
    /// What went wrong: the stages that restarted or hung, or why forecasts were lost; empty
    /// when nothing did.
    pub reason: String,
}

impl LogRun {
    fn new(log: &Path, expected: u64, evaluated: u64, end: &crate::graph_run::RunEnd) -> LogRun {
        let lost = expected.saturating_sub(evaluated);
        let reason = match (end.describe(), lost) {
            (stages, _) if !stages.is_empty() => stages,
            (_, 0) => String::new(),
            (_, _) => "the critic could not evaluate them (a gap in the log's sweeps, or sweeps \
                       the ingest skipped: see `occ inspect`)"
                .to_string(),
        };
        LogRun {
            log: log.display().to_string(),
            forecasts_expected: expected,
            forecasts_evaluated: evaluated,
            forecasts_lost: lost,
            restarts: end.restarts(),
            reason,
        }
    }
}

/// Forecasts of a log with sweeps at `times_ns` whose future (`max_horizon_ns` ahead,
/// within `tolerance_ns`) is in the log.
fn forecasts_with_future(times_ns: &[i64], max_horizon_ns: i64, tolerance_ns: i64) -> u64 {
    let Some(&last) = times_ns.iter().max() else {
        return 0;
    };
    times_ns
        .iter()
        .filter(|&&t| t.saturating_add(max_horizon_ns) <= last.saturating_add(tolerance_ns))
        .count() as u64
}

/// The evaluation report (`--json`; DESIGN.md's keys).
#[derive(Debug, Clone, Serialize)]
pub struct EvalReport {
    /// The graph file.
    pub graph: String,
    /// The model file, or `persistence`.
    pub model: String,
    /// How the head was read: `ours`/`il` occupancy, `ff` freespace.
    pub variant: String,
    /// The planner's prior weight (`--prior-weight`, else the graph file's scorer `args`,
    /// else the scorer's default).
    pub prior_weight_per_m: f64,
    /// The planner's prior (`--prior`, else the graph file's scorer `args`, else
    /// `constant-speed`).
    pub prior: String,
    /// The logs, in order.
    pub logs: Vec<String>,
    /// Forecasts the critic evaluated (all logs).
    pub forecasts_evaluated: u64,
    /// Forecasts whose future was in the logs but that the critic did not evaluate.
    pub forecasts_lost: u64,
    /// Stage restarts over all logs.
    pub restarts: u32,
    /// Per log: forecasts expected, evaluated and lost, restarts, and why.
    pub runs: Vec<LogRun>,
    /// The forecast horizons, seconds.
    pub horizons_s: Vec<f64>,
    /// Table 1, per horizon (`null` where no forecast had a finite value).
    pub f1: Vec<Option<f64>>,
    /// Average precision per horizon.
    pub ap: Vec<Option<f64>>,
    /// Binary cross-entropy per horizon.
    pub bce: Vec<Option<f64>>,
    /// Relative distance error per horizon.
    pub abs_rel: Vec<Option<f64>>,
    /// F1 per horizon at each occupancy-logit offset, and the best offset.
    pub f1_curve: F1Curve,
    /// Means over the horizons, and the planning means.
    pub mean: BTreeMap<String, Option<f64>>,
    /// Planning metric horizons, seconds (1, 2, 3).
    pub planning_horizons_s: Vec<f64>,
    /// Plan-to-expert L2 at 1, 2, 3 s, metres.
    pub l2_m: Vec<Option<f64>>,
    /// Point collision rate at 1, 2, 3 s, percent.
    pub point_collision_pct: Vec<Option<f64>>,
    /// Box collision rate at 1, 2, 3 s, percent.
    pub box_collision_pct: Vec<Option<f64>>,
    /// The model's planning report in full (samples, skips, expert collisions), over the
    /// frames whose expert stays on the grid.
    pub planning: PlanningReport,
    /// Every planning row (model, constant, oracle), on and off the grid.
    pub planning_rows: PlanningRows,
    /// Plans without an expert trajectory (the log ends within 3 s), not counted.
    pub plans_without_expert: u64,
    /// The recordings written (kept with `--record`).
    pub recordings: Vec<String>,
    /// The figures written.
    pub figures: Vec<String>,
    /// Wall time of the evaluation, seconds.
    pub wall_s: f64,
}

impl EvalReport {
    fn table(&self) -> String {
        let f = |v: Option<f64>| v.map_or_else(|| "-".to_string(), |v| format!("{v:.3}"));
        let mut s = format!(
            "freespace forecasting (ALGORITHMS.md §5), {} forecasts, model {} ({})\n{:>10}  {:>7}  {:>7}  {:>7}  {:>7}\n",
            self.forecasts_evaluated,
            self.model,
            self.variant,
            "horizon_s",
            "bce",
            "f1",
            "ap",
            "abs_rel"
        );
        for (h, t) in self.horizons_s.iter().enumerate() {
            let at = |v: &[Option<f64>]| f(v.get(h).copied().flatten());
            s.push_str(&format!(
                "{t:>10.1}  {:>7}  {:>7}  {:>7}  {:>7}\n",
                at(&self.bce),
                at(&self.f1),
                at(&self.ap),
                at(&self.abs_rel)
            ));
        }
        let m = |k: &str| f(self.mean.get(k).copied().flatten());
        s.push_str(&format!(
            "{:>10}  {:>7}  {:>7}  {:>7}  {:>7}\n\nplanning (ALGORITHMS.md §7), {} plans, prior {} with weight {}\n{}",
            "mean",
            m("bce"),
            m("f1"),
            m("ap"),
            m("abs_rel"),
            self.planning.samples + self.planning_rows.expert_off_grid,
            self.prior,
            self.prior_weight_per_m,
            self.planning_rows.table()
        ));
        s.push_str(&self.runs_table());
        s
    }

    /// Per log: forecasts expected, evaluated, lost, restarts and why.
    fn runs_table(&self) -> String {
        let mut s = format!(
            "\nruns: {} forecast(s) lost, {} restart(s)\n{:>9}  {:>9}  {:>5}  {:>8}  log\n",
            self.forecasts_lost, self.restarts, "expected", "evaluated", "lost", "restarts"
        );
        for r in &self.runs {
            s.push_str(&format!(
                "{:>9}  {:>9}  {:>5}  {:>8}  {}{}\n",
                r.forecasts_expected,
                r.forecasts_evaluated,
                r.forecasts_lost,
                r.restarts,
                r.log,
                if r.reason.is_empty() {
                    String::new()
                } else {
                    format!(" ({})", r.reason)
                }
            ));
        }
        s
    }
}

/// The sweeps to draw for one log: `--frames`, or evenly spaced evaluated forecasts.
fn chosen_frames(args: &EvalArgs, rec: &Recorded) -> Vec<u64> {
    if let Some(frames) = &args.frames {
        return frames.clone();
    }
    let evaluated: Vec<u64> = rec.metrics.iter().map(|m| m.sweep_id).collect();
    if evaluated.is_empty() {
        return Vec::new();
    }
    let n = DEFAULT_FIGURES_PER_LOG.min(evaluated.len());
    (0..n)
        .map(|k| evaluated[(2 * k + 1) * evaluated.len() / (2 * n)])
        .collect()
}

/// `occ eval`.
pub fn run_eval(args: &EvalArgs) -> anyhow::Result<()> {
    let logs: Vec<PathBuf> = args.logs.iter().chain(&args.log).cloned().collect();
    anyhow::ensure!(
        !logs.is_empty(),
        "no log to evaluate on: give LOG... or --log FILE"
    );
    let model = model_choice(args)?;
    let mut base = crate::graph_run::resolve_graph(&args.graph, Mode::Eval)?;
    let topics = args.topics.apply(&mut base);
    let recorder = base
        .nodes()
        .iter()
        .find(|n| n.kind == NodeKind::Recorder)
        .map(|n| n.name.clone())
        .ok_or_else(|| {
            anyhow::anyhow!(
                "{}: the eval graph needs a recorder node",
                args.graph.display()
            )
        })?;
    for kind in [NodeKind::Forecaster, NodeKind::Critic, NodeKind::Scorer] {
        anyhow::ensure!(
            base.nodes().iter().any(|n| n.kind == kind),
            "{}: the eval graph needs a {} node",
            args.graph.display(),
            kind.name()
        );
    }
    let mut readers = Vec::new();
    for log in &logs {
        let reader =
            LogReader::open(log, &topics).with_context(|| format!("--log {}", log.display()))?;
        readers.push(reader);
    }
    crate::graph_run::fit_max_points(&mut base, &readers);
    let prior_weight_per_m = set_prior_weight(&mut base, args.prior_weight)?;
    let prior = set_prior_model(&mut base, args.prior)?;
    let grid = base.grid().clone();
    let horizons_ms: Vec<u32> = grid
        .config()
        .horizons_ms
        .iter()
        .map(|&h| u32::try_from(h).unwrap_or(u32::MAX))
        .collect();
    let tmp = tempfile::tempdir().context("creating a folder for the recordings")?;
    if let Some(dir) = &args.figures {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    occ_stage::install_stop_handlers().context("installing the SIGINT/SIGTERM handlers")?;
    let clock: Arc<dyn Clock> = Arc::new(SystemMonotonicClock::new());
    let watch = occ_clock::Stopwatch::start();
    let total: u64 = readers.iter().map(|r| r.cloud_count() as u64).sum();
    let bar = output::progress_bar(total, "sweeps");
    let mut table = ForecastTable::new(horizons_ms);
    let mut planning = PlanningTables::new(&grid, ScorerDraw::of_graph(&base)?)?;
    let mut plans_without_expert = 0u64;
    let mut recordings = Vec::new();
    let mut figures = Vec::new();
    let mut evaluated = 0u64;
    let mut runs = Vec::new();
    let max_horizon_ns =
        i64::try_from(grid.config().horizons_ms.iter().copied().max().unwrap_or(0))
            .unwrap_or(i64::MAX / 1_000_000)
            .saturating_mul(1_000_000);
    let tolerance_ns = i64::try_from(grid.config().sweep_period_ms)
        .unwrap_or(0)
        .saturating_mul(500_000);
    // The graphs first, `--workers` at a time (one log each, each under its own prefix),
    // then the logs' results in the order given, so that the report does not depend on
    // which graph ended first.
    anyhow::ensure!(
        args.workers >= 1,
        "--workers {}: at least one graph must run",
        args.workers
    );
    let workers = args.workers.min(logs.len().max(1));
    let rec_paths: Vec<PathBuf> = (0..logs.len())
        .map(|k| {
            let p = record_path(args.record.as_deref(), tmp.path(), k, logs.len());
            std::path::absolute(&p).unwrap_or(p)
        })
        .collect();
    let processed: Vec<AtomicU64> = (0..logs.len()).map(|_| AtomicU64::new(0)).collect();
    let next = AtomicUsize::new(0);
    let failed = AtomicBool::new(false);
    let base_prefix = base.transport_prefix();
    let run_log = |k: usize, worker: usize| -> anyhow::Result<crate::graph_run::RunEnd> {
        let log = &logs[k];
        let mut graph = base.clone();
        if workers > 1 {
            graph.set_transport_prefix(format!("{base_prefix}w{worker}_"));
        }
        graph.set_ingest_pace(Pace::Lockstep);
        graph.set_ingest_log(std::path::absolute(log).unwrap_or_else(|_| log.clone()));
        graph.set_forecaster_model(model.backend, model.path.clone());
        graph.set_forecaster_variant(model.variant);
        graph.set_node_flag(&recorder, "--out", &rec_paths[k].display().to_string());
        // every forecast's grids: the figures and the recording need them
        graph.set_node_flag(&recorder, "--grids-every", "1");
        let forecaster = graph
            .nodes()
            .iter()
            .find(|n| n.kind == NodeKind::Forecaster)
            .map(|n| n.name.clone())
            .unwrap_or_default();
        let sweeps = readers[k].cloud_count() as u64;
        let end = crate::graph_run::run_to_end(
            &graph,
            crate::graph_run::binaries(args.bin_dir.as_ref()),
            Arc::clone(&clock),
            "eval",
            |sup| {
                let done = sup
                    .stage(&forecaster)
                    .and_then(|s| s.last_status)
                    .map_or(0, |s| s.processed);
                processed[k].store(done.min(sweeps), Relaxed);
                let all: u64 = processed.iter().map(|p| p.load(Relaxed)).sum();
                bar.set_position(all);
            },
        )
        .with_context(|| format!("evaluating on {}", log.display()))?;
        anyhow::ensure!(!end.stopped, "stopped before the end of {}", log.display());
        processed[k].store(sweeps, Relaxed);
        Ok(end)
    };
    let mut ends: Vec<Option<anyhow::Result<crate::graph_run::RunEnd>>> =
        (0..logs.len()).map(|_| None).collect();
    bar.set_prefix(format!(
        "eval {} log(s), {workers} graph(s) at a time",
        logs.len()
    ));
    let n_logs = logs.len();
    std::thread::scope(|scope| {
        let handles: Vec<_> = (0..workers)
            .map(|worker| {
                let (next, failed, run_log) = (&next, &failed, &run_log);
                scope.spawn(move || {
                    let mut out = Vec::new();
                    while !failed.load(Relaxed) {
                        let k = next.fetch_add(1, Relaxed);
                        if k >= n_logs {
                            break;
                        }
                        let end = run_log(k, worker);
                        if end.is_err() {
                            failed.store(true, Relaxed);
                        }
                        out.push((k, end));
                    }
                    out
                })
            })
            .collect();
        for h in handles {
            match h.join() {
                Ok(out) => {
                    for (k, end) in out {
                        ends[k] = Some(end);
                    }
                }
                Err(_) => failed.store(true, Relaxed),
            }
        }
    });
    for (k, (log, reader)) in logs.iter().zip(&readers).enumerate() {
        let rec_path = rec_paths[k].clone();
        let end = match ends[k].take() {
            Some(end) => end?,
            None => anyhow::bail!(
                "{}: not evaluated (another log's graph failed first)",
                log.display()
            ),
        };
        // one read of the recording serves the tables and the figures
        let recorded =
            std::fs::read(&rec_path).with_context(|| format!("reading {}", rec_path.display()))?;
        check_recording(&recorded, &rec_path)?;
        let rec = read_recording(&recorded, &rec_path)?;
        evaluated += rec.metrics.len() as u64;
        let times_ns: Vec<i64> = reader.cloud_log_times_ns().collect();
        let expected = forecasts_with_future(&times_ns, max_horizon_ns, tolerance_ns);
        runs.push(LogRun::new(log, expected, rec.metrics.len() as u64, &end));
        for m in &rec.metrics {
            table.add(m);
        }
        plans_without_expert += planning
            .add_log(&grid, reader, &rec.plans)
            .with_context(|| format!("planning metrics of {}", log.display()))?;
        if let Some(dir) = &args.figures {
            figures.extend(draw_figures(
                dir,
                &grid,
                log,
                reader,
                &rec,
                (&recorded, &rec_path),
                &chosen_frames(args, &rec),
                model.variant,
                &mut planning,
            )?);
        }
        if args.record.is_some() {
            recordings.push(rec_path.display().to_string());
        }
    }
    bar.finish_and_clear();
    let horizons_s: Vec<f64> = table
        .horizons_ms
        .iter()
        .map(|&h| f64::from(h) / 1000.0)
        .collect();
    let per: Vec<Vec<Option<f64>>> = (0..METRICS.len()).map(|k| table.means(k)).collect();
    let planning_rows = planning.report();
    let plan = planning_rows
        .rows
        .first()
        .map(|r| r.on_grid.clone())
        .context("the planning table has no model row")?;
    let mut mean = BTreeMap::new();
    for (k, name) in METRICS.iter().enumerate() {
        mean.insert((*name).to_string(), mean_of(&per[k]));
    }
    mean.insert("l2_m".to_string(), plan.mean.l2_m);
    mean.insert(
        "point_collision_pct".to_string(),
        plan.mean.point_collision_pct,
    );
    mean.insert("box_collision_pct".to_string(), plan.mean.box_collision_pct);
    let report = EvalReport {
        graph: args.graph.display().to_string(),
        model: model.label.clone(),
        variant: model.variant.name().to_string(),
        prior_weight_per_m: prior_weight_per_m.unwrap_or(occ_plan::PRIOR_WEIGHT_PER_M),
        prior: prior.name().to_string(),
        logs: logs.iter().map(|l| l.display().to_string()).collect(),
        forecasts_evaluated: evaluated,
        forecasts_lost: runs.iter().map(|r| r.forecasts_lost).sum(),
        restarts: runs.iter().map(|r| r.restarts).sum(),
        runs,
        horizons_s,
        bce: per[0].clone(),
        f1: per[1].clone(),
        ap: per[2].clone(),
        abs_rel: per[3].clone(),
        f1_curve: table.curve(),
        mean,
        planning_horizons_s: plan.horizons_s.clone(),
        l2_m: plan.l2_m.clone(),
        point_collision_pct: plan.point_collision_pct.clone(),
        box_collision_pct: plan.box_collision_pct.clone(),
        planning: plan,
        planning_rows,
        plans_without_expert,
        recordings,
        figures,
        wall_s: watch.elapsed_s(),
    };
    output::line(&report.table());
    if let Some(path) = &args.json {
        let text = serde_json::to_string_pretty(&report).context("encoding the report")?;
        std::fs::write(path, text + "\n").with_context(|| format!("writing {}", path.display()))?;
        eprintln!("occ: evaluation report written to {}", path.display());
    }
    for f in &report.figures {
        eprintln!("occ: figure {f}");
    }
    for r in &report.recordings {
        eprintln!("occ: recording {r} (open it in Foxglove)");
    }
    let crashed: Vec<String> = report
        .runs
        .iter()
        .filter(|r| r.restarts > 0 && r.forecasts_lost > 0)
        .map(|r| {
            format!(
                "{}: {} forecast(s) lost; {}",
                r.log, r.forecasts_lost, r.reason
            )
        })
        .collect();
    anyhow::ensure!(
        crashed.is_empty(),
        "the evaluation lost forecasts to stage restarts, so its tables are partial:\n  {}",
        crashed.join("\n  ")
    );
    anyhow::ensure!(
        evaluated > 0,
        "no forecast was evaluated: are the logs longer than the longest horizon ({} ms)?",
        table.horizons_ms.last().copied().unwrap_or(0)
    );
    Ok(())
}

/// Draws the chosen frames of one log; returns the files written.
#[allow(clippy::too_many_arguments)]
fn draw_figures(
    dir: &Path,
    grid: &Grid,
    log: &Path,
    reader: &LogReader,
    rec: &Recorded,
    (recorded, rec_path): (&[u8], &Path),
    frames: &[u64],
    variant: Variant,
    planning: &mut PlanningTables,
) -> anyhow::Result<Vec<String>> {
    let stem = log
        .file_stem()
        .map_or_else(|| "log".to_string(), |s| s.to_string_lossy().into_owned());
    let times: BTreeMap<u64, i64> = frames
        .iter()
        .filter_map(|id| rec.plans.get(id).map(|(t, _)| (*id, *t)))
        .collect();
    for id in frames {
        if !times.contains_key(id) {
            tracing::warn!(
                sweep_id = id,
                "no plan was recorded for sweep {id} of {}: no figure",
                log.display()
            );
        }
    }
    let wanted: BTreeSet<i64> = times.values().copied().collect();
    let grids = read_frames(recorded, rec_path, &wanted)?;
    let horizons_ns: Vec<i64> = grid
        .config()
        .horizons_ms
        .iter()
        .map(|&ms| i64::try_from(ms).unwrap_or(0) * 1_000_000)
        .collect();
    let mut written = Vec::new();
    for (id, t0_ns) in times {
        let Some(frame) = grids.get(&t0_ns) else {
            continue;
        };
        let Some(sweep) = reader.sweeps_from(t0_ns).next().and_then(Result::ok) else {
            continue;
        };
        let plan = rec
            .plans
            .get(&id)
            .map(|(_, w)| w.clone())
            .unwrap_or_default();
        let expert = expert_trajectory(|t| reader.world_from_sensor(t), t0_ns, &horizons_ns).ok();
        let references = match &expert {
            Some(e) => planning.references_of(reader, &rec.plans, id, t0_ns, e)?,
            None => None,
        };
        let (constant, oracle) = references.unzip();
        let boxes = boxes_in_reference(&sweep.world_from_sensor, reader.boxes_at(t0_ns));
        let path = dir.join(format!("{stem}_sweep{id:05}.png"));
        crate::render::eval_figure_png(
            grid,
            &crate::render::EvalFrame {
                points_sensor: &sweep.points_sensor,
                boxes_ref: &boxes,
                grids: frame,
                plan: &plan,
                expert: expert.as_deref(),
                constant: constant.as_deref(),
                oracle: oracle.flatten().as_deref(),
                head_is_freespace: variant.head_is_freespace(),
            },
            &path,
        )?;
        written.push(path.display().to_string());
    }
    Ok(written)
}

#[cfg(test)]
mod tests {
    #[test]
    fn f1_curve_best_prefers_the_offset_nearest_zero_on_ties() {
        let n = F1_CURVE_LEN;
        let flat = vec![Some(0.5); n];
        let mut peaked = vec![Some(0.5); n];
        peaked[6] = Some(0.6);
        peaked[18] = Some(0.6);
        let c = F1Curve::new(vec![flat, peaked, vec![None; n]]);
        assert_eq!(c.best_offset_logit, vec![Some(0.0), Some(-1.5), None]);
        assert_eq!(c.best_f1, vec![Some(0.5), Some(0.6), None]);
        assert_eq!(c.offsets_logit.len(), n);
    }

    use super::*;

    #[test]
    fn the_prior_comes_from_the_flag_else_the_graph_file_and_a_wrong_one_is_an_error() {
        use occ_plan::PriorModel;
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../deploy/replay.toml");
        let text = std::fs::read_to_string(&path).unwrap();
        let mut graph = occ_graph::parse(&path, &text).unwrap();
        // deploy/replay.toml names the prior chosen on validation
        assert_eq!(
            set_prior_model(&mut graph, None).unwrap(),
            PriorModel::ConstantAccel
        );
        assert_eq!(
            crate::plan_rows::ScorerDraw::of_graph(&graph)
                .unwrap()
                .prior,
            PriorModel::ConstantAccel
        );
        // the flag overrides it on the scorer, and the oracle's draw follows
        assert_eq!(
            set_prior_model(&mut graph, Some(PriorModel::ConstantSpeed)).unwrap(),
            PriorModel::ConstantSpeed
        );
        assert_eq!(
            crate::plan_rows::ScorerDraw::of_graph(&graph)
                .unwrap()
                .prior,
            PriorModel::ConstantSpeed
        );
        let bad = text.replace("constant-accel", "constant-jerk");
        let mut graph = occ_graph::parse(&path, &bad).unwrap();
        let err = set_prior_model(&mut graph, None).unwrap_err().to_string();
        assert!(
            err.contains("constant-jerk") && err.contains("--prior"),
            "{err}"
        );
        assert!(crate::plan_rows::ScorerDraw::of_graph(&graph).is_err());
    }

    #[test]
    fn records_go_where_asked_with_one_file_per_log() {
        let tmp = Path::new("/tmp/x");
        assert_eq!(
            record_path(Some(Path::new("a/r.mcap")), tmp, 0, 1),
            PathBuf::from("a/r.mcap")
        );
        assert_eq!(
            record_path(Some(Path::new("a/r.mcap")), tmp, 1, 2),
            PathBuf::from("a/r_1.mcap")
        );
        assert_eq!(
            record_path(None, tmp, 2, 3),
            PathBuf::from("/tmp/x/eval_2.mcap")
        );
    }

    #[test]
    fn a_plan_round_trips_through_its_scene_update() {
        let update = fg::SceneUpdate {
            deletions: Vec::new(),
            entities: vec![fg::SceneEntity {
                metadata: vec![fg::KeyValuePair {
                    key: "sweep_id".into(),
                    value: "12".into(),
                }],
                lines: vec![fg::LinePrimitive {
                    points: vec![
                        fg::Point3 {
                            x: 0.0,
                            y: 0.0,
                            z: 0.0,
                        },
                        fg::Point3 {
                            x: 1.0,
                            y: 5.0,
                            z: 0.0,
                        },
                    ],
                    ..Default::default()
                }],
                arrows: [0.0f64, 0.3]
                    .iter()
                    .map(|h| {
                        let q = nalgebra::UnitQuaternion::from_euler_angles(
                            0.0,
                            0.0,
                            h + std::f64::consts::FRAC_PI_2,
                        );
                        fg::ArrowPrimitive {
                            pose: Some(fg::Pose {
                                position: None,
                                orientation: Some(fg::Quaternion {
                                    x: q.i,
                                    y: q.j,
                                    z: q.k,
                                    w: q.w,
                                }),
                            }),
                            ..Default::default()
                        }
                    })
                    .collect(),
                ..Default::default()
            }],
        };
        let (id, w) = decode_plan(&update).unwrap();
        assert_eq!(id, 12);
        assert_eq!(w.len(), 2);
        assert!((w[1].x_m - 1.0).abs() < 1e-12 && (w[1].y_m - 5.0).abs() < 1e-12);
        assert!(w[0].heading_rad.abs() < 1e-9, "{:?}", w[0]);
        assert!((w[1].heading_rad - 0.3).abs() < 1e-9, "{:?}", w[1]);
    }

    #[test]
    fn forecasts_with_a_future_and_what_was_lost() {
        // 200 sweeps at 10 Hz, 3 s horizon: the first 170 have their future
        let times: Vec<i64> = (0..200).map(|k| 1_000 + k * 100_000_000).collect();
        assert_eq!(
            forecasts_with_future(&times, 3_000_000_000, 50_000_000),
            170
        );
        assert_eq!(
            forecasts_with_future(&times[..20], 3_000_000_000, 50_000_000),
            0
        );
        assert_eq!(forecasts_with_future(&[], 3_000_000_000, 50_000_000), 0);
        let log = Path::new("a.mcap");
        let calm = crate::graph_run::RunEnd::default();
        let run = LogRun::new(log, 170, 170, &calm);
        assert_eq!(
            (run.forecasts_lost, run.restarts, run.reason.as_str()),
            (0, 0, "")
        );
        let gap = LogRun::new(log, 170, 160, &calm);
        assert_eq!(gap.forecasts_lost, 10);
        assert!(gap.reason.contains("gap"), "{}", gap.reason);
        let crash = crate::graph_run::RunEnd {
            stopped: false,
            troubles: vec![("critic".to_string(), 1, 1)],
        };
        let run = LogRun::new(log, 170, 140, &crash);
        assert_eq!((run.forecasts_lost, run.restarts), (30, 1));
        assert!(
            run.reason.contains("critic restarted 1 time(s)"),
            "{}",
            run.reason
        );
    }

    #[test]
    fn table_means_skip_non_finite_values() {
        use occ_recorder::HorizonMetrics;
        let row = |f1: f32| HorizonMetrics {
            horizon_ms: 0,
            bce: 0.5,
            f1,
            ap: 0.7,
            abs_rel: f32::NAN,
            f1_curve: Vec::new(),
        };
        let mut t = ForecastTable::new(vec![0, 500]);
        for f1 in [0.2, 0.4] {
            t.add(&ForecastMetrics {
                sweep_id: 0,
                sensor_time_ns: 0,
                summary: false,
                horizons: vec![row(f1), row(f32::NAN)],
                thinned: false,
            });
        }
        let f1 = t.means(1);
        assert!((f1[0].unwrap() - 0.3).abs() < 1e-6);
        assert_eq!(f1[1], None);
        assert_eq!(t.means(3), vec![None, None]);
        assert!((mean_of(&f1).unwrap() - 0.3).abs() < 1e-6);
    }
}
