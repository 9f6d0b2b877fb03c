//! The critic's core without any transport: a buffer of recent sweeps, the forecasts
//! waiting for their future sweeps, and the evaluation of each forecast once they are
//! all there (DESIGN.md, "The critic in deployment"; ALGORITHMS.md §3-5).
//!
//! A forecast made for the present sweep `s` (its `sweep_id`) at time `t` is evaluated
//! against one sweep per horizon `h` of the grid (`GridConfig::horizons_ms`, index 0 the
//! present sweep itself):
//! - the present sweep is the one whose `sweep_id` is the forecast's;
//! - the sweep of horizon `h > 0` is the first sweep after the present one (in sweep id
//!   order) whose sensor time is at least `t + h - period / 2`; it must lie within
//!   `t + h + period / 2` (`period` = `sweep_period_ms`), or that horizon has no sweep (a
//!   gap in the log, or sweeps dropped on the way) and the forecast is discarded.
//!   Matching on sensor time rather than on `sweep_id + h / period` keeps a log with
//!   dropped sweeps from pairing a forecast with the wrong future.
//!
//! Each future sweep's points are moved into the present sensor frame with
//! `ref_from_sweep(world_from_present, world_from_future)`; the ray origin is the future
//! sensor position in that frame ([`occ_raycast::build_rays`]). Ground returns (line-fit
//! segmentation, [`occ_ground`], computed once per sweep as it arrives, on its own sensor
//! frame) end no ray; points that are NaN or infinite, or on the ego vehicle
//! (`GridConfig::ego_box`, ALGORITHMS.md §1), are dropped and counted as the sweep
//! arrives. [`ForecastEvaluator`] then gives the ground-truth freespace and the per-horizon
//! metrics; a run-wide [`MetricsAccumulator`] averages them.
//!
//! Everything is keyed by `sweep_id` and sensor time, never by the arrival order of
//! sweeps against forecasts: any interleaving of the same sweeps and forecasts gives the
//! same evaluations, in increasing `sweep_id` order.
//!
//! Memory is bounded by a window of `max horizon + margin` sweeps (in sweep ids): older
//! sweeps are released, and forecasts older than the window (whose futures can no longer
//! be matched) are discarded and counted, as are forecasts whose present sweep never
//! arrived, or whose future has a gap. Sweep ids that go back mean the source restarted:
//! everything held is dropped and counted.
//!
//! Use: [`OnlineCritic::push_sweep`] and [`OnlineCritic::push_forecast`] as samples
//! arrive (cheap: copy and segment), [`OnlineCritic::evaluate_ready`] to evaluate what is
//! complete (the costly part), [`OnlineCritic::finish`] at the end of the log.
//!
//! Train mode ([`CriticConfig::gradients`]): each evaluation also carries the loss of the
//! forecast's occupancy head and its gradient ([`crate::loss`], by
//! [`CriticConfig::variant`]), and [`OnlineCritic::resolve_ready_at_most`] reports every
//! forecast exactly once, in `sweep_id` order, evaluated or not ([`Outcome`]), so that the
//! trainer gets one answer per forecast. Once the sweep flagged `END_OF_LOG` has come (in
//! either mode), forecasts whose future lies beyond it are dropped at once
//! ([`DiscardReason::EndOfLog`]) rather than at the end-of-log forecast.

use std::collections::VecDeque;

use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};
use occ_clock::Stopwatch;
use occ_geom::{Grid, Pose, ref_from_sweep};
use occ_ground::{GroundConfig, GroundError, GroundSegmenter};
use occ_metrics::{HorizonReport, MetricsAccumulator, MetricsError, MetricsReport, SampleMetrics};
use occ_msg::{DType, FrameFlags, FrameHeader, SWEEP_POINT_VALUES, SweepHeader, TensorHeader};
use occ_raycast::evaluate::{EvaluateError, ForecastEvaluator};
use occ_raycast::{GridDims, RaycastError, Rays, build_rays};

use crate::loss::{FreespaceEvaluator, Gradient, LossVariant, freespace_bce};

/// Sweeps kept beyond the longest horizon by default: 1 s at 10 Hz, room for the
/// forecaster's latency (a forecast arrives after its present sweep) and for a lock-step
/// lead of the sweeps over the forecasts.
/// Discarded forecasts are said at WARN for the first and every this many.
const DISCARD_WARN_EVERY: u64 = 100;

pub const DEFAULT_MARGIN_SWEEPS: usize = 10;

/// Rays a horizon is evaluated on at most, by default ([`CriticConfig::max_rays`]): what
/// keeps the real-time critic up with a 64-beam sensor on the CPU the planning chain leaves
/// on two cores (BENCHMARKS.md, "The real-time critic keeps up with 64- and 128-beam
/// sensors"). A 32-beam sweep (about 31k points)
/// is strided by 2, a 64-beam one (about 129k) by 8, a 128-beam one (about 241k) by 15.
/// Measured on a 64-beam log in lock-step, the cap moves the mean F1 by 0.5 points and the
/// mean AP by 0.2; 32,768 rays did not keep up.
pub const DEFAULT_MAX_RAYS: usize = 16_384;

/// A real-time critic (a ray cap set) that is behind thins its rays: an evaluation that
/// starts this many sweeps or more after its last future sweep arrived takes every 2nd ray of
/// each future sweep, at twice this many every 4th, and so on, to every [`MAX_THIN`]-th. A
/// backlog of evaluations then drains instead of growing until forecasts are dropped; each
/// thinned evaluation is counted ([`CriticCounters::evaluated_thinned`]). In lock-step (no
/// cap) nothing is thinned.
pub const THIN_BEHIND_SWEEPS: u64 = 2;

/// The widest stride a thinned evaluation takes ([`THIN_BEHIND_SWEEPS`]).
pub const MAX_THIN: usize = 16;

/// Values per row of a metrics message: bce, f1, ap, abs_rel
/// (`occ_graph::METRICS_PER_HORIZON`), then the F1 curve (`occ_metrics::F1_CURVE_OFFSETS_LOGIT`).
pub const METRICS_VALUES: usize = occ_graph::METRICS_VALUES_PER_HORIZON;

const _: () = assert!(occ_graph::METRICS_F1_CURVE_POINTS == occ_metrics::F1_CURVE_LEN);

/// A metrics row from its parts: `bce, f1, ap, abs_rel`, then the F1 curve.
fn row_of(
    head: [f32; 4],
    curve: Option<&[f64; occ_metrics::F1_CURVE_LEN]>,
) -> [f32; METRICS_VALUES] {
    let mut row = [f32::NAN; METRICS_VALUES];
    row[..4].copy_from_slice(&head);
    if let Some(curve) = curve {
        for (slot, &v) in row[4..].iter_mut().zip(curve) {
            *slot = v as f32;
        }
    }
    row
}

/// How the core is set up.
#[derive(Debug, Clone, PartialEq)]
pub struct CriticConfig {
    /// The grid of the forecasts (extent, cells, horizons, sweep period, ego box).
    pub grid: Grid,
    /// Ground segmentation of each sweep.
    pub ground: GroundConfig,
    /// Sweeps kept beyond the longest horizon ([`DEFAULT_MARGIN_SWEEPS`]).
    pub margin_sweeps: usize,
    /// How the forecast's occupancy head is read, for the metrics and the loss
    /// ([`LossVariant`]; default the paper's method).
    pub variant: LossVariant,
    /// Train mode: each evaluation also gives the loss gradient w.r.t. the head
    /// ([`Evaluation::gradient`]), and every forecast that leaves without one is reported
    /// ([`OnlineCritic::resolve_ready_at_most`]).
    pub gradients: bool,
    /// Train mode: take the metrics (renderer, BCE, F1, AP) of every `metrics_every`-th
    /// evaluation only (1: all). The others compute the ground truth, the loss and its
    /// gradient and nothing else: the gradient does not need the metrics, and they cost
    /// about half of an evaluation. Ignored outside train mode.
    pub metrics_every: u64,
    /// Points of a future sweep kept for its rays at most, evenly strided in the sweep's
    /// order before the ground segmentation (0: all). The real-time critic's default
    /// ([`DEFAULT_MAX_RAYS`]) keeps up with a dense sensor on the CPU the planning chain
    /// leaves; in lock-step every ray is taken. The dropped points are counted
    /// ([`CriticCounters::points_strided_out`]).
    pub max_rays: usize,
}

impl CriticConfig {
    /// The default ground segmentation and margin on `grid`.
    pub fn new(grid: Grid) -> CriticConfig {
        CriticConfig {
            grid,
            ground: GroundConfig::default(),
            margin_sweeps: DEFAULT_MARGIN_SWEEPS,
            variant: LossVariant::Ours,
            gradients: false,
            metrics_every: 1,
            max_rays: 0,
        }
    }
}

/// Why the core refused an input or an evaluation failed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CriticError {
    /// The grid cannot be raycast.
    #[error("grid: {0}")]
    Grid(#[source] RaycastError),
    /// The ground segmentation configuration is invalid.
    #[error("ground segmentation: {0}")]
    Ground(#[from] GroundError),
    /// The metrics refused their input.
    #[error("metrics: {0}")]
    Metrics(#[from] MetricsError),
    /// A sweep's pose is not a finite rigid transform.
    #[error("sweep {sweep_id}: world_from_sensor is not finite")]
    BadPose {
        /// The sweep.
        sweep_id: u64,
    },
    /// A sweep's payload holds fewer rows than its header claims.
    #[error("sweep {sweep_id}: header claims {points} points, the payload holds {rows} rows")]
    SweepPayload {
        /// The sweep.
        sweep_id: u64,
        /// `SweepHeader::points`.
        points: usize,
        /// Whole rows in the payload.
        rows: usize,
    },
    /// A forecast's element type is not f32.
    #[error("forecast {sweep_id}: dtype tag {dtype}, expected f32")]
    ForecastDType {
        /// The forecast's present sweep.
        sweep_id: u64,
        /// The raw dtype tag.
        dtype: u32,
    },
    /// A forecast's shape is not `[2, T, L, W]` of the grid.
    #[error("forecast {sweep_id}: shape {got:?}, the grid expects {expected:?}")]
    ForecastShape {
        /// The forecast's present sweep.
        sweep_id: u64,
        /// `[2, T, L, W]`.
        expected: Vec<u64>,
        /// The header's shape.
        got: Vec<u64>,
    },
    /// A forecast's payload does not hold its tensor.
    #[error("forecast {sweep_id}: payload holds {got} f32, the tensor {expected}")]
    ForecastPayload {
        /// The forecast's present sweep.
        sweep_id: u64,
        /// Elements expected.
        expected: usize,
        /// Elements given.
        got: usize,
    },
    /// Occupancy logits that are NaN or infinite (a broken forecast).
    #[error("forecast {sweep_id}: {count} occupancy logits are NaN or infinite")]
    NonFiniteForecast {
        /// The forecast's present sweep.
        sweep_id: u64,
        /// How many.
        count: usize,
    },
    /// A future sweep gives no ray at all (an empty sweep).
    #[error("forecast {sweep_id}: sweep {future_sweep_id} of horizon {horizon} gives no ray")]
    NoRays {
        /// The forecast's present sweep.
        sweep_id: u64,
        /// The horizon index.
        horizon: usize,
        /// The sweep of that horizon.
        future_sweep_id: u64,
    },
    /// The evaluation kernels refused the input.
    #[error("forecast {sweep_id}: {source}")]
    Evaluate {
        /// The forecast's present sweep.
        sweep_id: u64,
        /// What the kernels said.
        #[source]
        source: EvaluateError,
    },
}

/// Why a waiting forecast was dropped without an evaluation.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DiscardReason {
    /// Its present sweep never arrived (a later sweep did).
    MissingPresent,
    /// No sweep lies within half a period of the time of this horizon (a gap).
    FutureGap {
        /// The horizon index.
        horizon: usize,
    },
    /// Older than the window of kept sweeps, or pushed out by newer forecasts.
    TooOld,
    /// The log ended before its future sweeps: the sweep flagged `END_OF_LOG` came, or the
    /// forecast flagged `END_OF_LOG` ([`OnlineCritic::finish`]).
    EndOfLog,
    /// Sweep ids went back: the source restarted.
    SourceRestart,
}

/// Why a forecast left the critic without an evaluation.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Unevaluable {
    /// Its future sweeps cannot arrive.
    Discarded(DiscardReason),
    /// Its evaluation failed (an empty future sweep, a kernel error).
    Failed,
    /// The forecast itself was refused (dtype, shape, payload, non-finite logits).
    Refused,
}

/// A forecast that left without an evaluation (train mode: it gets a gradient message
/// flagged `NO_GRADIENT`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Unevaluated {
    /// The forecast's frame as received.
    pub forecast: FrameHeader,
    /// The forecast header's `grid_from_sensor`.
    pub grid_from_sensor: [f32; 12],
    /// Why.
    pub reason: Unevaluable,
}

/// What became of one forecast ([`OnlineCritic::resolve_ready_at_most`]).
#[derive(Debug, Clone, PartialEq)]
pub enum Outcome {
    /// Evaluated (with its gradient in train mode).
    Evaluated(Evaluation),
    /// Left without an evaluation.
    Unevaluated(Unevaluated),
}

impl Outcome {
    /// The forecast's frame as received.
    pub fn forecast(&self) -> &FrameHeader {
        match self {
            Outcome::Evaluated(e) => &e.forecast,
            Outcome::Unevaluated(u) => &u.forecast,
        }
    }

    /// The forecast's present sweep.
    pub fn sweep_id(&self) -> u64 {
        self.forecast().sweep_id
    }
}

/// What the core did, since it was made. Every skipped input and dropped forecast is here.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct CriticCounters {
    /// Sweeps stored.
    pub sweeps: u64,
    /// Sweeps refused (pose, payload).
    pub sweeps_refused: u64,
    /// Sweeps whose id was the newest one already (ignored).
    pub sweeps_duplicate: u64,
    /// Times the sweep ids went back (a source restart; everything held was dropped).
    pub source_restarts: u64,
    /// Points dropped because a coordinate is NaN or infinite.
    pub points_non_finite: u64,
    /// Points dropped because they lie on the ego vehicle.
    pub points_on_ego: u64,
    /// Points left out of a dense sweep's rays by [`CriticConfig::max_rays`].
    pub points_strided_out: u64,
    /// Forecasts accepted.
    pub forecasts: u64,
    /// Forecasts refused (dtype, shape, payload, non-finite logits).
    pub forecasts_refused: u64,
    /// Forecasts for a present sweep that already had one waiting (ignored).
    pub forecasts_duplicate: u64,
    /// Forecasts evaluated.
    pub evaluated: u64,
    /// Evaluations on a thinned set of rays because the real-time critic was behind
    /// ([`THIN_BEHIND_SWEEPS`]).
    pub evaluated_thinned: u64,
    /// Forecasts whose evaluation failed (an empty future sweep, a kernel error).
    pub evaluation_failures: u64,
    /// Forecasts dropped: present sweep never arrived.
    pub discarded_missing_present: u64,
    /// Forecasts dropped: a gap in their future sweeps.
    pub discarded_gap: u64,
    /// Forecasts dropped: too old for the window.
    pub discarded_too_old: u64,
    /// Forecasts dropped at the end of the log.
    pub discarded_end_of_log: u64,
    /// Forecasts dropped on a source restart.
    pub discarded_restart: u64,
    /// Evaluations that gave a loss gradient (train mode).
    pub gradients: u64,
}

impl CriticCounters {
    /// Forecasts dropped without an evaluation, for any reason.
    pub fn discarded(&self) -> u64 {
        self.discarded_missing_present
            + self.discarded_gap
            + self.discarded_too_old
            + self.discarded_end_of_log
            + self.discarded_restart
    }

    fn count_discard(&mut self, reason: DiscardReason) {
        match reason {
            DiscardReason::MissingPresent => self.discarded_missing_present += 1,
            DiscardReason::FutureGap { .. } => self.discarded_gap += 1,
            DiscardReason::TooOld => self.discarded_too_old += 1,
            DiscardReason::EndOfLog => self.discarded_end_of_log += 1,
            DiscardReason::SourceRestart => self.discarded_restart += 1,
        }
    }
}

/// The run's sums and counters, as [`OnlineCritic::run_state`] gives them (floats as
/// their bits, so that a restored run is the same to the bit).
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct RunState {
    /// The counters.
    pub counters: CriticCounters,
    /// The metrics accumulator ([`MetricsAccumulator::to_words`]).
    pub sums: Vec<u64>,
    /// The first and the last evaluated forecast's sweep id.
    pub covers: Option<(u64, u64)>,
    /// The sum of the train-mode losses, as `f64` bits.
    pub loss_sum_bits: u64,
}

/// What [`OnlineCritic::push_sweep`] did with one sweep.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct SweepStats {
    /// Points the header carried.
    pub points: usize,
    /// Points kept.
    pub kept: usize,
    /// Of those, labelled ground.
    pub ground: usize,
    /// Dropped: NaN or infinite.
    pub non_finite: usize,
    /// Dropped: on the ego vehicle.
    pub on_ego: usize,
    /// Left out by the ray cap ([`CriticConfig::max_rays`]).
    pub strided_out: usize,
    /// The sweep id was the newest one already: nothing stored.
    pub duplicate: bool,
    /// The sensor's height above the ground its segmentation used, metres.
    pub sensor_height_m: f64,
}

/// One evaluated forecast: the ground truth and the metrics of each horizon.
#[derive(Debug, Clone, PartialEq)]
pub struct Evaluation {
    /// The forecast's frame as received (its lineage: `sweep_id`, times, flags).
    pub forecast: FrameHeader,
    /// The forecast header's `grid_from_sensor`.
    pub grid_from_sensor: [f32; 12],
    /// The sweep matched to each horizon (index 0 the present one).
    pub horizon_sweep_ids: Vec<u64>,
    /// Metrics per horizon; empty for a train-mode evaluation that took only the loss
    /// ([`CriticConfig::metrics_every`]).
    pub metrics: Vec<SampleMetrics>,
    /// Ground-truth freespace `[T, L, W]`: -1 free, 0 unknown, 1 occupied.
    pub freespace: Vec<i8>,
    /// Train mode ([`CriticConfig::gradients`]): the loss and its gradient w.r.t. the
    /// occupancy head ([`crate::loss`]); `None` otherwise.
    pub gradient: Option<Gradient>,
    /// Wall time of the evaluation (rays, kernels, metrics), nanoseconds.
    pub elapsed_ns: u64,
    /// Taken on a thinned set of rays ([`THIN_BEHIND_SWEEPS`]).
    pub thinned: bool,
}

impl Evaluation {
    /// One metrics row per horizon ([`metrics_row`]).
    pub fn metrics_rows(&self) -> Vec<[f32; METRICS_VALUES]> {
        self.metrics.iter().map(metrics_row).collect()
    }
}

/// A metrics row of one sample: BCE, F1 and AP over the traversed cells (the paper's
/// variant, ALGORITHMS.md §5), abs-rel over the contour rays (NaN when no ray ends on
/// the contour), then the traversed cells' F1 curve.
pub fn metrics_row(sample: &SampleMetrics) -> [f32; METRICS_VALUES] {
    let t = &sample.traversed;
    row_of(
        [
            t.bce as f32,
            t.f1 as f32,
            t.ap as f32,
            sample.abs_rel.mean.map_or(f32::NAN, |v| v as f32),
        ],
        Some(&t.f1_curve),
    )
}

/// A metrics row of a horizon's run-wide means; NaN where the horizon has no sample
/// (abs-rel: no sample with a contour ray).
pub fn report_row(horizon: &HorizonReport) -> [f32; METRICS_VALUES] {
    let (bce, f1, ap) = horizon
        .traversed
        .map_or((f32::NAN, f32::NAN, f32::NAN), |t| {
            (t.bce as f32, t.f1 as f32, t.ap as f32)
        });
    row_of(
        [bce, f1, ap, horizon.abs_rel.map_or(f32::NAN, |v| v as f32)],
        horizon.traversed.as_ref().map(|t| &t.f1_curve),
    )
}

/// The whole run: mean metrics per horizon and the counters.
#[derive(Debug, Clone, PartialEq)]
pub struct CriticSummary {
    /// The forecast times, milliseconds.
    pub horizons_ms: Vec<u64>,
    /// Means per horizon over the evaluated forecasts, and over horizons.
    pub report: MetricsReport,
    /// What the core did.
    pub counters: CriticCounters,
    /// Forecasts still waiting for their futures.
    pub pending: usize,
    /// Train mode: the mean loss over the evaluations with a gradient (`None` before any).
    pub mean_loss: Option<f64>,
    /// The sweep ids of the first and the last forecast evaluated: what the means cover
    /// (after a restart, only what this process evaluated).
    pub covers: Option<(u64, u64)>,
}

impl CriticSummary {
    /// One row per horizon ([`report_row`]): the payload of the final metrics message.
    pub fn rows(&self) -> Vec<[f32; METRICS_VALUES]> {
        self.report.per_horizon.iter().map(report_row).collect()
    }

    /// Logs the summary at INFO: one line per horizon, one with the means and counters.
    pub fn log(&self) {
        for (horizon, (h, ms)) in self
            .report
            .per_horizon
            .iter()
            .zip(&self.horizons_ms)
            .enumerate()
        {
            let [bce, f1, ap, abs_rel, ..] = report_row(h);
            tracing::info!(
                horizon,
                horizon_ms = ms,
                samples = h.samples,
                bce,
                f1,
                ap,
                abs_rel,
                "critic metrics"
            );
        }
        let mean = &self.report.mean;
        let c = &self.counters;
        tracing::info!(
            bce = mean.traversed.map_or(f64::NAN, |t| t.bce),
            f1 = mean.traversed.map_or(f64::NAN, |t| t.f1),
            ap = mean.traversed.map_or(f64::NAN, |t| t.ap),
            abs_rel = mean.abs_rel.unwrap_or(f64::NAN),
            sweeps = c.sweeps,
            forecasts = c.forecasts,
            evaluated = c.evaluated,
            discarded = c.discarded(),
            discarded_end_of_log = c.discarded_end_of_log,
            discarded_gap = c.discarded_gap,
            discarded_missing_present = c.discarded_missing_present,
            discarded_too_old = c.discarded_too_old,
            evaluation_failures = c.evaluation_failures,
            refused = c.sweeps_refused + c.forecasts_refused,
            pending = self.pending,
            gradients = c.gradients,
            mean_loss = self.mean_loss.unwrap_or(f64::NAN),
            covers_first_sweep_id = self.covers.map(|c| c.0),
            covers_last_sweep_id = self.covers.map(|c| c.1),
            points_strided_out = c.points_strided_out,
            evaluated_thinned = c.evaluated_thinned,
            "critic summary (mean over horizons)"
        );
    }
}

/// A sweep as kept: finite points off the ego vehicle, in its own sensor frame, with
/// their ground labels.
#[derive(Debug)]
struct StoredSweep {
    sweep_id: u64,
    time_ns: i64,
    world_from_sensor: Pose,
    points: Vec<[f32; 3]>,
    ground: Vec<bool>,
}

#[derive(Debug)]
struct PendingForecast {
    frame: FrameHeader,
    grid_from_sensor: [f32; 12],
    /// Channel 0 of the forecast, `[T, L, W]`.
    logits: Vec<f32>,
}

enum Resolution {
    /// Every horizon has its sweep (indices in `OnlineCritic::horizon_idx`); `present`
    /// is the index of the present sweep.
    Ready { present: usize },
    /// A sweep it needs may still come.
    Waiting,
    /// It can never be evaluated.
    Hopeless(DiscardReason),
}

/// The sensor pose a sweep header carries; `None` if a value is not finite or the
/// quaternion is zero.
pub fn pose_of(header: &SweepHeader) -> Option<Pose> {
    let [tx, ty, tz] = header.world_from_sensor_translation_m;
    let [qx, qy, qz, qw] = header.world_from_sensor_rotation_xyzw;
    let all = [tx, ty, tz, qx, qy, qz, qw];
    let norm = (qx * qx + qy * qy + qz * qz + qw * qw).sqrt();
    if !all.iter().all(|v| v.is_finite()) || norm <= 1e-9 {
        return None;
    }
    Some(Isometry3::from_parts(
        Translation3::new(tx, ty, tz),
        UnitQuaternion::from_quaternion(Quaternion::new(qw, qx, qy, qz)),
    ))
}

/// The critic's core: see the module documentation.
#[derive(Debug)]
pub struct OnlineCritic {
    grid: Grid,
    dims: GridDims,
    horizons_ms: Vec<u64>,
    tolerance_ns: i64,
    window_sweeps: u64,
    max_pending: usize,
    segmenter: GroundSegmenter,
    /// Increasing sweep ids.
    sweeps: VecDeque<StoredSweep>,
    /// Increasing sweep ids.
    pending: VecDeque<PendingForecast>,
    newest_sweep_id: Option<u64>,
    /// The newest sweep is flagged `END_OF_LOG`: no sweep comes after it.
    log_ended: bool,
    variant: LossVariant,
    gradients: bool,
    metrics_every: u64,
    max_rays: usize,
    /// Train mode: forecasts resolved (evaluated or not), in sweep id order, held until
    /// every older forecast is resolved too.
    outbox: VecDeque<Outcome>,
    loss_sum: f64,
    /// The first and the last evaluated forecast's sweep id.
    covers: Option<(u64, u64)>,
    evaluator: ForecastEvaluator,
    ff_evaluator: FreespaceEvaluator,
    rays: Vec<Rays>,
    horizon_idx: Vec<usize>,
    run: MetricsAccumulator,
    counters: CriticCounters,
    spare_points: Vec<Vec<[f32; 3]>>,
    spare_ground: Vec<Vec<bool>>,
    /// A thinned evaluation's points and labels of one future sweep ([`Self::thinning`]).
    thin_points: Vec<[f32; 3]>,
    thin_ground: Vec<bool>,
    spare_logits: Vec<Vec<f32>>,
    spare_freespace: Vec<Vec<i8>>,
    spare_grad: Vec<Vec<f32>>,
}

impl OnlineCritic {
    /// A critic on `config.grid`.
    pub fn new(config: CriticConfig) -> Result<OnlineCritic, CriticError> {
        let grid = config.grid;
        let dims = GridDims::of(&grid).map_err(CriticError::Grid)?;
        let c = grid.config();
        let horizons_ms = c.horizons_ms.clone();
        let period_ns = i64::try_from(c.sweep_period_ms)
            .unwrap_or(i64::MAX / 1_000_000)
            .saturating_mul(1_000_000);
        let max_horizon_sweeps = grid.horizon_sweeps().into_iter().max().unwrap_or(0);
        let window = max_horizon_sweeps.saturating_add(config.margin_sweeps);
        let run = MetricsAccumulator::new(horizons_ms.len())?;
        Ok(OnlineCritic {
            dims,
            tolerance_ns: period_ns / 2,
            window_sweeps: window as u64,
            max_pending: window + 1,
            segmenter: GroundSegmenter::new(config.ground)?,
            sweeps: VecDeque::new(),
            pending: VecDeque::new(),
            newest_sweep_id: None,
            log_ended: false,
            variant: config.variant,
            gradients: config.gradients,
            metrics_every: config.metrics_every,
            max_rays: config.max_rays,
            outbox: VecDeque::new(),
            loss_sum: 0.0,
            covers: None,
            evaluator: ForecastEvaluator::new(),
            ff_evaluator: FreespaceEvaluator::new(),
            rays: Vec::new(),
            horizon_idx: Vec::with_capacity(horizons_ms.len()),
            horizons_ms,
            run,
            counters: CriticCounters::default(),
            spare_points: Vec::new(),
            spare_ground: Vec::new(),
            thin_points: Vec::new(),
            thin_ground: Vec::new(),
            spare_logits: Vec::new(),
            spare_freespace: Vec::new(),
            spare_grad: Vec::new(),
            grid,
        })
    }

    /// The grid.
    pub fn grid(&self) -> &Grid {
        &self.grid
    }

    /// Elements of one `[T, L, W]` map stack: freespace and occupancy logits.
    pub fn maps_len(&self) -> usize {
        self.horizons_ms.len() * self.dims.cells()
    }

    /// The counters so far.
    pub fn counters(&self) -> &CriticCounters {
        &self.counters
    }

    /// Sweeps held.
    pub fn stored_sweeps(&self) -> usize {
        self.sweeps.len()
    }

    /// Forecasts waiting for their futures.
    pub fn pending_forecasts(&self) -> usize {
        self.pending.len()
    }

    /// The window of sweep ids kept: the longest horizon plus the margin.
    pub fn window_sweeps(&self) -> u64 {
        self.window_sweeps
    }

    /// How the occupancy head is read.
    pub fn variant(&self) -> LossVariant {
        self.variant
    }

    /// Whether evaluations give gradients (train mode).
    pub fn gradients(&self) -> bool {
        self.gradients
    }

    /// The sweep ids held, oldest first.
    pub fn held_sweep_ids(&self) -> Vec<u64> {
        self.sweeps.iter().map(|s| s.sweep_id).collect()
    }

    /// The sweep ids of the forecasts waiting for their futures, oldest first.
    pub fn pending_forecast_ids(&self) -> Vec<u64> {
        self.pending.iter().map(|f| f.frame.sweep_id).collect()
    }

    /// What the run has added up so far, beyond the sweeps and forecasts held: enough, with
    /// those given again, for another process to continue the run exactly
    /// ([`Self::restore_run`]).
    pub fn run_state(&self) -> RunState {
        RunState {
            counters: self.counters,
            sums: self.run.to_words(),
            covers: self.covers,
            loss_sum_bits: self.loss_sum.to_bits(),
        }
    }

    /// Continues the run of [`Self::run_state`]: its counters, sums and coverage replace
    /// this critic's (call it after giving the held sweeps and forecasts again, whose
    /// counts it overwrites). Pending outcomes are not part of it (outside train mode
    /// none is held between steps).
    pub fn restore_run(&mut self, state: &RunState) -> Result<(), CriticError> {
        self.run = MetricsAccumulator::from_words(self.horizons_ms.len(), &state.sums)?;
        self.counters = state.counters;
        self.covers = state.covers;
        self.loss_sum = f64::from_bits(state.loss_sum_bits);
        Ok(())
    }

    /// Whether the newest sweep was flagged `END_OF_LOG` (no sweep comes after it).
    pub fn log_ended(&self) -> bool {
        self.log_ended
    }

    /// Stores a sweep (`SweepHeader` and its `[rows, 4]` payload, of which the first
    /// `header.points` rows are valid), labels its ground, and releases the sweeps and
    /// forecasts that fell out of the window. Evaluates nothing: call
    /// [`Self::evaluate_ready`]. A refused sweep is counted and changes nothing else.
    pub fn push_sweep(
        &mut self,
        header: &SweepHeader,
        rows: &[f32],
    ) -> Result<SweepStats, CriticError> {
        let sweep_id = header.frame.sweep_id;
        let points = header.points as usize;
        let available = rows.len() / SWEEP_POINT_VALUES;
        if points > available {
            self.counters.sweeps_refused += 1;
            return Err(CriticError::SweepPayload {
                sweep_id,
                points,
                rows: available,
            });
        }
        let Some(world_from_sensor) = pose_of(header) else {
            self.counters.sweeps_refused += 1;
            return Err(CriticError::BadPose { sweep_id });
        };
        let mut stats = SweepStats {
            points,
            ..SweepStats::default()
        };
        if let Some(newest) = self.newest_sweep_id {
            if sweep_id == newest {
                self.counters.sweeps_duplicate += 1;
                stats.duplicate = true;
                return Ok(stats);
            }
            if sweep_id < newest {
                self.restart(sweep_id, newest);
            }
        }

        let ego = self.grid.config().ego_box;
        let mut kept = self.spare_points.pop().unwrap_or_default();
        kept.clear();
        kept.reserve(points);
        for row in rows.chunks_exact(SWEEP_POINT_VALUES).take(points) {
            let p = [row[0], row[1], row[2]];
            if !p.iter().all(|v| v.is_finite()) {
                stats.non_finite += 1;
            } else if ego.contains(p[0], p[1]) {
                stats.on_ego += 1;
            } else {
                kept.push(p);
            }
        }
        let mut ground = self.spare_ground.pop().unwrap_or_default();
        // The ray cap strides first: the segmentation's cost grows with the points too.
        stats.strided_out = stride_to(self.max_rays, &mut kept);
        // the mounting ingest resolved, else this sweep's own estimate (one rule for all)
        let said_m = f64::from(header.sensor_height_m);
        let height_m = occ_ground::resolve_sensor_height_m((said_m > 0.0).then_some(said_m), &kept);
        self.segmenter.set_sensor_height_m(height_m)?;
        stats.sensor_height_m = height_m;
        stats.ground = self.segmenter.segment(&kept, &mut ground).ground_points;
        stats.kept = kept.len();
        self.counters.sweeps += 1;
        self.counters.points_non_finite += stats.non_finite as u64;
        self.counters.points_on_ego += stats.on_ego as u64;
        self.counters.points_strided_out += stats.strided_out as u64;
        self.sweeps.push_back(StoredSweep {
            sweep_id,
            time_ns: header.frame.sensor_time_ns,
            world_from_sensor,
            points: kept,
            ground,
        });
        self.newest_sweep_id = Some(sweep_id);
        self.log_ended = header.frame.flags & FrameFlags::END_OF_LOG != 0;
        self.release(sweep_id);
        Ok(stats)
    }

    /// Stores a forecast (`TensorHeader` and its f32 `[2, T, L, W]` payload; channel 0,
    /// the occupancy logits, is copied) until its future sweeps are there. Evaluates
    /// nothing: call [`Self::evaluate_ready`]. A refused forecast is counted (and, in train
    /// mode, reported as [`Unevaluable::Refused`]); a duplicate of a forecast still waiting
    /// is counted and ignored.
    pub fn push_forecast(
        &mut self,
        header: &TensorHeader,
        payload: &[f32],
    ) -> Result<(), CriticError> {
        let result = self.accept_forecast(header, payload);
        if result.is_err() {
            self.counters.forecasts_refused += 1;
            self.emit_unevaluated(header.frame, header.grid_from_sensor, Unevaluable::Refused);
        }
        result
    }

    fn accept_forecast(
        &mut self,
        header: &TensorHeader,
        payload: &[f32],
    ) -> Result<(), CriticError> {
        let frame = header.frame;
        let sweep_id = frame.sweep_id;
        if header.dtype() != Some(DType::F32) {
            return Err(CriticError::ForecastDType {
                sweep_id,
                dtype: header.dtype,
            });
        }
        let expected = [
            2,
            self.horizons_ms.len() as u64,
            self.dims.length as u64,
            self.dims.width as u64,
        ];
        if header.dims() != expected {
            return Err(CriticError::ForecastShape {
                sweep_id,
                expected: expected.to_vec(),
                got: header.dims().to_vec(),
            });
        }
        let n = self.maps_len();
        if payload.len() != 2 * n {
            return Err(CriticError::ForecastPayload {
                sweep_id,
                expected: 2 * n,
                got: payload.len(),
            });
        }
        let logits_in = &payload[..n];
        let bad = logits_in.iter().filter(|v| !v.is_finite()).count();
        if bad > 0 {
            return Err(CriticError::NonFiniteForecast {
                sweep_id,
                count: bad,
            });
        }
        let at = match self
            .pending
            .binary_search_by_key(&sweep_id, |p| p.frame.sweep_id)
        {
            Ok(_) => {
                self.counters.forecasts_duplicate += 1;
                tracing::debug!(sweep_id, "a forecast for this sweep is already waiting");
                return Ok(());
            }
            Err(at) => at,
        };
        let mut logits = self.spare_logits.pop().unwrap_or_default();
        logits.clear();
        logits.extend_from_slice(logits_in);
        self.pending.insert(
            at,
            PendingForecast {
                frame,
                grid_from_sensor: header.grid_from_sensor,
                logits,
            },
        );
        self.counters.forecasts += 1;
        while self.pending.len() > self.max_pending {
            if let Some(old) = self.pending.pop_front() {
                self.discard(old, DiscardReason::TooOld);
            }
        }
        Ok(())
    }

    /// Evaluates every waiting forecast whose sweeps are all there, in increasing
    /// `sweep_id` order, and drops (and counts) those that can never be. A failed
    /// evaluation is logged and counted; the others go on. In train mode use
    /// [`Self::resolve_ready_at_most`], which also reports the forecasts that leave without
    /// an evaluation (this drops those reports).
    pub fn evaluate_ready(&mut self) -> Vec<Evaluation> {
        self.evaluate_ready_at_most(usize::MAX)
    }

    /// [`Self::evaluate_ready`], stopping after `max` evaluations (the others stay ready
    /// for the next call), so that a caller can bound the time of one call.
    pub fn evaluate_ready_at_most(&mut self, max: usize) -> Vec<Evaluation> {
        self.resolve_ready_at_most(max)
            .into_iter()
            .filter_map(|o| match o {
                Outcome::Evaluated(e) => Some(e),
                Outcome::Unevaluated(_) => None,
            })
            .collect()
    }

    /// Evaluates at most `max` waiting forecasts whose sweeps are all there and drops (and
    /// counts) those that can never be; returns what became of the forecasts resolved so
    /// far.
    ///
    /// Outside train mode: the evaluations only, in increasing `sweep_id` order.
    ///
    /// In train mode ([`CriticConfig::gradients`]) every forecast given to
    /// [`Self::push_forecast`] comes out exactly once, evaluated or not (a duplicate of one
    /// still waiting is not a new forecast), in increasing `sweep_id` order: forecasts are
    /// resolved oldest first, and an outcome is held back while an older forecast still
    /// waits (also those of forecasts dropped in [`Self::push_sweep`],
    /// [`Self::push_forecast`] or [`Self::finish`], for which `max = 0` just collects).
    /// Once the sweep flagged `END_OF_LOG` has come, a forecast whose future lies beyond it
    /// is dropped ([`DiscardReason::EndOfLog`]) at once, so that a trainer waiting for it
    /// never waits in vain.
    pub fn resolve_ready_at_most(&mut self, max: usize) -> Vec<Outcome> {
        let mut evaluated = 0;
        let mut i = 0;
        while i < self.pending.len() {
            let mut resolution = resolve(
                &self.sweeps,
                &self.horizons_ms,
                self.tolerance_ns,
                self.newest_sweep_id,
                self.pending[i].frame.sweep_id,
                &mut self.horizon_idx,
            );
            if matches!(resolution, Resolution::Waiting) && self.log_ended {
                resolution = Resolution::Hopeless(DiscardReason::EndOfLog);
            }
            match resolution {
                Resolution::Waiting if self.gradients => break,
                Resolution::Waiting => i += 1,
                Resolution::Hopeless(reason) => {
                    if let Some(f) = self.pending.remove(i) {
                        self.discard(f, reason);
                    }
                }
                Resolution::Ready { .. } if evaluated >= max => break,
                Resolution::Ready { present } => {
                    let Some(f) = self.pending.remove(i) else {
                        break;
                    };
                    evaluated += 1;
                    match self.evaluate(&f, present) {
                        Ok(ev) => {
                            self.counters.evaluated += 1;
                            self.counters.evaluated_thinned += u64::from(ev.thinned);
                            let id = ev.forecast.sweep_id;
                            self.covers =
                                Some(self.covers.map_or((id, id), |(first, last)| {
                                    (first.min(id), last.max(id))
                                }));
                            if let Some(g) = &ev.gradient {
                                self.counters.gradients += 1;
                                self.loss_sum += g.loss;
                            }
                            tracing::debug!(
                                sweep_id = ev.forecast.sweep_id,
                                elapsed_ns = ev.elapsed_ns,
                                loss = ev.gradient.as_ref().map(|g| g.loss),
                                "forecast evaluated"
                            );
                            self.emit(Outcome::Evaluated(ev));
                        }
                        Err(e) => {
                            self.counters.evaluation_failures += 1;
                            tracing::warn!(error = %e, "forecast not evaluated");
                            self.emit_unevaluated(f.frame, f.grid_from_sensor, Unevaluable::Failed);
                        }
                    }
                    self.spare_logits.push(f.logits);
                }
            }
        }
        self.take_outcomes()
    }

    /// The outcomes resolved so far that no older waiting forecast holds back (train mode;
    /// outside it only evaluations are kept, and none is held back). Evaluates nothing.
    pub fn take_outcomes(&mut self) -> Vec<Outcome> {
        let limit = match (self.gradients, self.pending.front()) {
            (true, Some(f)) => f.frame.sweep_id,
            _ => u64::MAX,
        };
        let ready = self
            .outbox
            .iter()
            .take_while(|o| !self.gradients || self.pending.is_empty() || o.sweep_id() < limit)
            .count();
        self.outbox.drain(..ready).collect()
    }

    /// Outcomes resolved but held back behind an older waiting forecast (train mode).
    pub fn held_outcomes(&self) -> usize {
        self.outbox.len()
    }

    /// Queues an outcome: in sweep id order in train mode (after those of the same id),
    /// evaluations only and in evaluation order otherwise.
    fn emit(&mut self, outcome: Outcome) {
        if !self.gradients {
            if matches!(outcome, Outcome::Evaluated(_)) {
                self.outbox.push_back(outcome);
            }
            return;
        }
        let id = outcome.sweep_id();
        let at = self.outbox.partition_point(|o| o.sweep_id() <= id);
        self.outbox.insert(at, outcome);
    }

    fn emit_unevaluated(
        &mut self,
        forecast: FrameHeader,
        grid_from_sensor: [f32; 12],
        reason: Unevaluable,
    ) {
        if self.gradients {
            self.emit(Outcome::Unevaluated(Unevaluated {
                forecast,
                grid_from_sensor,
                reason,
            }));
        }
    }

    /// Gives an evaluation's buffers back for reuse.
    pub fn recycle(&mut self, evaluation: Evaluation) {
        self.spare_freespace.push(evaluation.freespace);
        if let Some(g) = evaluation.gradient {
            self.spare_grad.push(g.grad_occ);
        }
    }

    /// The run so far: means per horizon and counters.
    pub fn summary(&self) -> CriticSummary {
        CriticSummary {
            horizons_ms: self.horizons_ms.clone(),
            report: self.run.report(),
            counters: self.counters,
            pending: self.pending.len(),
            covers: self.covers,
            mean_loss: (self.counters.gradients > 0)
                .then(|| self.loss_sum / self.counters.gradients as f64),
        }
    }

    /// The end of the log: drops (and counts) every forecast still waiting, since its
    /// future sweeps will never come, and returns the run's summary. Call
    /// [`Self::resolve_ready_at_most`] (or [`Self::evaluate_ready`]) first so that whatever
    /// can be evaluated is; in train mode, [`Self::take_outcomes`] after it gives the
    /// forecasts dropped here (and everything still held back).
    pub fn finish(&mut self) -> CriticSummary {
        let left = self.pending.len();
        if left > 0 {
            let first = self.pending.front().map(|f| f.frame.sweep_id);
            let last = self.pending.back().map(|f| f.frame.sweep_id);
            tracing::info!(
                forecasts = left,
                first_sweep_id = first,
                last_sweep_id = last,
                "end of log: forecasts whose future sweeps never come are dropped"
            );
        }
        while let Some(f) = self.pending.pop_front() {
            self.discard(f, DiscardReason::EndOfLog);
        }
        self.summary()
    }

    fn discard(&mut self, f: PendingForecast, reason: DiscardReason) {
        self.counters.count_discard(reason);
        match reason {
            DiscardReason::SourceRestart => {}
            DiscardReason::EndOfLog => tracing::debug!(
                sweep_id = f.frame.sweep_id,
                "forecast dropped: its future lies beyond the end of the log"
            ),
            // A live sensor that loses a rotation now and then would say this for every
            // forecast across the gap: at WARN the first and every 100th, the rest at
            // DEBUG; the run summary counts them all.
            _ if self.counters.discarded() % DISCARD_WARN_EVERY == 1 => tracing::warn!(
                sweep_id = f.frame.sweep_id,
                ?reason,
                discarded = self.counters.discarded(),
                "forecast discarded: its future sweeps cannot arrive (said for the first \
                 and every {DISCARD_WARN_EVERY}th; counted in the summary)"
            ),
            _ => tracing::debug!(
                sweep_id = f.frame.sweep_id,
                ?reason,
                discarded = self.counters.discarded(),
                "forecast discarded: its future sweeps cannot arrive"
            ),
        }
        self.emit_unevaluated(f.frame, f.grid_from_sensor, Unevaluable::Discarded(reason));
        self.spare_logits.push(f.logits);
    }

    /// Sweep ids went back from `newest` to `sweep_id`: drop everything held.
    fn restart(&mut self, sweep_id: u64, newest: u64) {
        self.counters.source_restarts += 1;
        let dropped = self.pending.len();
        tracing::warn!(
            sweep_id,
            newest_sweep_id = newest,
            forecasts_dropped = dropped,
            "sweep ids went back: the source restarted; dropping the sweeps and forecasts held"
        );
        while let Some(f) = self.pending.pop_front() {
            self.discard(f, DiscardReason::SourceRestart);
        }
        while let Some(s) = self.sweeps.pop_front() {
            self.recycle_sweep(s);
        }
        self.newest_sweep_id = None;
        self.log_ended = false;
    }

    /// Releases the sweeps and forecasts older than the window before `newest`.
    fn release(&mut self, newest: u64) {
        let oldest_kept = newest.saturating_sub(self.window_sweeps);
        while self
            .sweeps
            .front()
            .is_some_and(|s| s.sweep_id < oldest_kept)
        {
            if let Some(s) = self.sweeps.pop_front() {
                self.recycle_sweep(s);
            }
        }
        while self
            .pending
            .front()
            .is_some_and(|f| f.frame.sweep_id < oldest_kept)
        {
            if let Some(f) = self.pending.pop_front() {
                self.discard(f, DiscardReason::TooOld);
            }
        }
    }

    fn recycle_sweep(&mut self, s: StoredSweep) {
        self.spare_points.push(s.points);
        self.spare_ground.push(s.ground);
    }

    /// The stride of the rays this evaluation takes ([`THIN_BEHIND_SWEEPS`]): 1 in lock-step
    /// and while the critic keeps up.
    fn thinning(&self) -> usize {
        if self.max_rays == 0 {
            return 1;
        }
        let last_future = self
            .horizon_idx
            .iter()
            .filter_map(|&i| self.sweeps.get(i))
            .map(|s| s.sweep_id)
            .max();
        let behind = match (self.newest_sweep_id, last_future) {
            (Some(newest), Some(last)) => newest.saturating_sub(last),
            _ => 0,
        };
        // 2-3 sweeps behind: every 2nd ray; 4-7: every 4th; 8-15: every 8th; then 16th
        match behind / THIN_BEHIND_SWEEPS {
            0 => 1,
            k => (2 << k.ilog2()).min(MAX_THIN),
        }
    }

    /// Evaluates `f` against the sweeps in `self.horizon_idx`, `present` its present sweep.
    fn evaluate(&mut self, f: &PendingForecast, present: usize) -> Result<Evaluation, CriticError> {
        let watch = Stopwatch::start();
        let sweep_id = f.frame.sweep_id;
        let horizons = self.horizons_ms.len();
        let world_from_present = match self.sweeps.get(present) {
            Some(s) => s.world_from_sensor,
            None => {
                return Err(CriticError::Evaluate {
                    sweep_id,
                    source: EvaluateError::Raycast(RaycastError::NoHorizons),
                });
            }
        };
        self.rays.resize_with(horizons, Rays::new);
        let thin = self.thinning();
        let mut horizon_sweep_ids = Vec::with_capacity(horizons);
        for (horizon, (&i, rays)) in self.horizon_idx.iter().zip(&mut self.rays).enumerate() {
            let Some(s) = self.sweeps.get(i) else {
                return Err(CriticError::Evaluate {
                    sweep_id,
                    source: EvaluateError::Raycast(RaycastError::NoHorizons),
                });
            };
            let present_from_future = ref_from_sweep(&world_from_present, &s.world_from_sensor);
            let built = if thin > 1 {
                self.thin_points.clear();
                self.thin_points
                    .extend(s.points.iter().step_by(thin).copied());
                self.thin_ground.clear();
                self.thin_ground
                    .extend(s.ground.iter().step_by(thin).copied());
                build_rays(
                    &self.grid,
                    &self.thin_points,
                    &self.thin_ground,
                    &present_from_future,
                    rays,
                )
            } else {
                build_rays(&self.grid, &s.points, &s.ground, &present_from_future, rays)
            };
            built.map_err(|e| CriticError::Evaluate {
                sweep_id,
                source: EvaluateError::Raycast(e),
            })?;
            if rays.is_empty() {
                return Err(CriticError::NoRays {
                    sweep_id,
                    horizon,
                    future_sweep_id: s.sweep_id,
                });
            }
            horizon_sweep_ids.push(s.sweep_id);
        }
        // One sample's own accumulator, so that a failure adds nothing to the run.
        let mut sample_acc = MetricsAccumulator::new(horizons)?;
        let with_metrics = !self.gradients
            || self
                .counters
                .evaluated
                .is_multiple_of(self.metrics_every.max(1));
        let evaluated = match (self.variant, with_metrics) {
            (LossVariant::Ours, true) => {
                self.evaluator
                    .evaluate(&self.dims, &f.logits, &self.rays, &mut sample_acc)
            }
            (LossVariant::Ff, true) => {
                self.ff_evaluator
                    .evaluate(&self.dims, &f.logits, &self.rays, &mut sample_acc)
            }
            (LossVariant::Ours, false) => self
                .evaluator
                .prepare_loss(&self.dims, &f.logits, &self.rays)
                .map(|()| Vec::new()),
            (LossVariant::Ff, false) => self
                .ff_evaluator
                .prepare_loss(&self.dims, &f.logits, &self.rays)
                .map(|()| Vec::new()),
        };
        let metrics = evaluated.map_err(|source| CriticError::Evaluate { sweep_id, source })?;
        let gt = match self.variant {
            LossVariant::Ours => self.evaluator.gt_freespace(),
            LossVariant::Ff => self.ff_evaluator.gt_freespace(),
        };
        let gradient = if self.gradients {
            let mut grad_occ = self.spare_grad.pop().unwrap_or_default();
            grad_occ.clear();
            grad_occ.resize(f.logits.len(), 0.0);
            // Ours: the raymax state of this evaluation (freespace logits, argmax, mask).
            let loss = match self.variant {
                LossVariant::Ours => {
                    let raymax = self.evaluator.raymax();
                    raymax
                        .backward(gt, &mut grad_occ)
                        .map(|loss| (loss, raymax.traversed()))
                }
                LossVariant::Ff => {
                    freespace_bce(gt, self.ff_evaluator.traversed(), &f.logits, &mut grad_occ)
                }
            };
            let (loss, cells) = loss.map_err(|e| CriticError::Evaluate {
                sweep_id,
                source: EvaluateError::Raycast(e),
            })?;
            Some(Gradient {
                loss,
                cells,
                grad_occ,
            })
        } else {
            None
        };
        for (horizon, sample) in metrics.iter().enumerate() {
            self.run.add_metrics(horizon, sample)?;
        }
        let mut freespace = self.spare_freespace.pop().unwrap_or_default();
        freespace.clear();
        freespace.extend_from_slice(gt);
        Ok(Evaluation {
            forecast: f.frame,
            grid_from_sensor: f.grid_from_sensor,
            horizon_sweep_ids,
            metrics,
            freespace,
            gradient,
            elapsed_ns: u64::try_from(watch.elapsed().as_nanos()).unwrap_or(u64::MAX),
            thinned: thin > 1,
        })
    }
}

/// Keeps every `stride`-th point, the stride the smallest that leaves at most `max` (0: all
/// kept). Returns how many were left out.
fn stride_to(max: usize, points: &mut Vec<[f32; 3]>) -> usize {
    let n = points.len();
    if max == 0 || n <= max {
        return 0;
    }
    let stride = n.div_ceil(max);
    let mut kept = 0;
    for i in (0..n).step_by(stride) {
        points[kept] = points[i];
        kept += 1;
    }
    points.truncate(kept);
    n - kept
}

/// Finds the sweep of each horizon for the forecast of `sweep_id` (module documentation),
/// writing their indices in `sweeps` into `idx`.
fn resolve(
    sweeps: &VecDeque<StoredSweep>,
    horizons_ms: &[u64],
    tolerance_ns: i64,
    newest_sweep_id: Option<u64>,
    sweep_id: u64,
    idx: &mut Vec<usize>,
) -> Resolution {
    idx.clear();
    let present = match sweeps.binary_search_by_key(&sweep_id, |s| s.sweep_id) {
        Ok(i) => i,
        Err(_) => {
            return match newest_sweep_id {
                Some(newest) if newest > sweep_id => {
                    if sweeps.front().is_some_and(|s| s.sweep_id > sweep_id) {
                        Resolution::Hopeless(DiscardReason::TooOld)
                    } else {
                        Resolution::Hopeless(DiscardReason::MissingPresent)
                    }
                }
                _ => Resolution::Waiting,
            };
        }
    };
    let t0 = sweeps[present].time_ns;
    for (horizon, &h_ms) in horizons_ms.iter().enumerate() {
        if h_ms == 0 {
            idx.push(present);
            continue;
        }
        let target = t0.saturating_add(
            i64::try_from(h_ms)
                .unwrap_or(i64::MAX / 1_000_000)
                .saturating_mul(1_000_000),
        );
        let from = idx.last().copied().unwrap_or(present) + 1;
        let candidate = (from..sweeps.len())
            .find(|&i| sweeps[i].time_ns >= target.saturating_sub(tolerance_ns));
        match candidate {
            None => return Resolution::Waiting,
            Some(i) if sweeps[i].time_ns <= target.saturating_add(tolerance_ns) => idx.push(i),
            Some(_) => return Resolution::Hopeless(DiscardReason::FutureGap { horizon }),
        }
    }
    Resolution::Ready { present }
}
