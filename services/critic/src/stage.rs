//! The critic as a stage process: forecasts and sweeps in, ground-truth freespace and
//! metrics out, each forecast evaluated as soon as its future sweeps have arrived.
//!
//! Inputs: `--forecast` (the primary input, registered first: the runtime's lineage
//! stamps, and so lock-step credits, follow it), `TensorHeader` + f32 `[2, T, L, W]`; and
//! `--sweep`, `SweepHeader` + `[max_points, 4]` f32. Outputs: `--freespace`, i8
//! `[T, L, W]` (-1 free, 0 unknown, 1 occupied), and `--metrics`, f32 `[T, 4]` (per
//! horizon: BCE, F1 and AP over the traversed cells, abs-rel over the contour rays; NaN
//! where undefined).
//!
//! Each step drains the sweep queue without blocking and, if a forecast is complete,
//! evaluates it and publishes its freespace and metrics (one evaluation per step, so that
//! heartbeats go out in between); otherwise it waits (bounded) for a forecast, copies it
//! into the [`OnlineCritic`], drains the sweeps again, and evaluates one complete forecast. Both carry the
//! evaluated forecast's lineage (`sweep_id`, `sensor_time_ns`, `ingest_mono_ns`, flags
//! without `END_OF_LOG`), a fresh `publish_mono_ns`, and the forecast's
//! `grid_from_sensor`; they are published when the last horizon's sweep arrives, about
//! 3 s after the forecast.
//!
//! A forecast flagged `END_OF_LOG` ends the run: what can be evaluated is, the forecasts
//! whose futures will never come are dropped and counted, and ONE last metrics message
//! flagged `END_OF_LOG` (with the lineage of that forecast) carries the whole run's mean
//! metrics per horizon (NaN where a horizon had no sample); then the stage is done. The
//! summary is logged at INFO when the stage stops.
//!
//! The kernels run on a rayon pool of `--threads` threads (default 1: on the 2-core `cpu`
//! profile the critic shares the machine with the forecaster).

use std::time::Duration;

use occ_geom::{Grid, Profile};
use occ_graph::{DEFAULT_MAX_POINTS, MAX_POINTS_LIMIT, MessageType};
use occ_msg::{DType, FrameFlags, FrameHeader, SweepHeader, TensorHeader};
use occ_stage::edges::{DEFAULT_EDGE_SUBSCRIBERS, edge_qos, sweep_spec};
use occ_stage::{InputId, Stage, StageContext, StageError, Step};
use occ_transport::{Publisher, ServiceSpec, Subscriber};

use crate::online::{
    CriticConfig, DEFAULT_MARGIN_SWEEPS, Evaluation, METRICS_VALUES, OnlineCritic,
};

/// Most sweeps taken from the queue in one drain (the queue holds 2; more only arrive
/// while the critic evaluates), so that a step stays bounded.
const MAX_DRAIN_SWEEPS: usize = 8;

/// Evaluations in one step (each takes tens of milliseconds on the `cpu` profile).
const MAX_EVALUATIONS_PER_STEP: usize = 1;

/// Most rayon threads `--threads` accepts.
const MAX_THREADS: usize = 64;

/// The critic stage's own arguments.
#[derive(Debug, Clone, clap::Args)]
pub struct CriticArgs {
    /// Grid profile: cpu or reference.
    #[arg(long, default_value = "cpu")]
    pub profile: String,
    /// Rows of the sweep payload (as the graph's `max_points`).
    #[arg(long, default_value_t = DEFAULT_MAX_POINTS as usize)]
    pub max_points: usize,
    /// Subscribers each service admits (must agree with the other endpoints).
    #[arg(long, default_value_t = DEFAULT_EDGE_SUBSCRIBERS)]
    pub subscribers: usize,
    /// The forecast service to read (primary input).
    #[arg(long, default_value = MessageType::Forecast.name())]
    pub forecast: String,
    /// The sweep service to read.
    #[arg(long, default_value = MessageType::Sweep.name())]
    pub sweep: String,
    /// The freespace service to publish on.
    #[arg(long, default_value = MessageType::Freespace.name())]
    pub freespace: String,
    /// The metrics service to publish on.
    #[arg(long, default_value = MessageType::Metrics.name())]
    pub metrics: String,
    /// Threads of the raycast kernels.
    #[arg(long, default_value_t = 1)]
    pub threads: usize,
    /// Sweeps kept beyond the longest horizon (room for late forecasts).
    #[arg(long, default_value_t = DEFAULT_MARGIN_SWEEPS)]
    pub margin_sweeps: usize,
}

impl CriticArgs {
    /// The defaults, as the command line gives them.
    pub fn new() -> CriticArgs {
        CriticArgs {
            profile: "cpu".to_string(),
            max_points: DEFAULT_MAX_POINTS as usize,
            subscribers: DEFAULT_EDGE_SUBSCRIBERS,
            forecast: MessageType::Forecast.name().to_string(),
            sweep: MessageType::Sweep.name().to_string(),
            freespace: MessageType::Freespace.name().to_string(),
            metrics: MessageType::Metrics.name().to_string(),
            threads: 1,
            margin_sweeps: DEFAULT_MARGIN_SWEEPS,
        }
    }
}

impl Default for CriticArgs {
    fn default() -> Self {
        Self::new()
    }
}

/// The service of a grid-shaped edge (`forecast`, `freespace`, `metrics`, ...) on `grid`:
/// the message type's dtype and shape, [`edge_qos`]. Producer and consumers must agree.
pub fn grid_edge_spec(
    message: MessageType,
    service: &str,
    grid: &Grid,
    graph_hash: &str,
    subscribers: usize,
) -> ServiceSpec {
    let tensor = message.tensor_spec(grid, 0);
    ServiceSpec::tensor(
        service,
        tensor.dtype,
        &tensor.shape_u64(),
        graph_hash,
        edge_qos(subscribers),
    )
}

/// The critic stage.
#[derive(Debug)]
pub struct CriticStage {
    critic: OnlineCritic,
    pool: rayon::ThreadPool,
    forecast: Subscriber<TensorHeader>,
    forecast_id: InputId,
    sweep: Subscriber<SweepHeader>,
    sweep_id: InputId,
    freespace: Publisher<TensorHeader>,
    metrics: Publisher<TensorHeader>,
    freespace_shape: [usize; 3],
    metrics_shape: [usize; 2],
    freespace_sequence: u64,
    metrics_sequence: u64,
}

impl Stage for CriticStage {
    type Args = CriticArgs;

    fn init(ctx: &mut StageContext, args: CriticArgs) -> Result<Self, StageError> {
        let profile =
            Profile::from_name(&args.profile).map_err(|e| StageError::config("--profile", e))?;
        if args.max_points == 0 || args.max_points as u64 > MAX_POINTS_LIMIT {
            return Err(StageError::config(
                "--max-points",
                format!("{} is outside 1..={MAX_POINTS_LIMIT}", args.max_points),
            ));
        }
        if args.threads == 0 || args.threads > MAX_THREADS {
            return Err(StageError::config(
                "--threads",
                format!("{} is outside 1..={MAX_THREADS}", args.threads),
            ));
        }
        let grid = Grid::profile(profile);
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(args.threads)
            .thread_name(|i| format!("critic-{i}"))
            .build()
            .map_err(|e| StageError::runtime("rayon pool", e))?;
        let mut config = CriticConfig::new(grid.clone());
        config.margin_sweeps = args.margin_sweeps;
        let critic = OnlineCritic::new(config).map_err(|e| StageError::config("--profile", e))?;

        let hash = ctx.args().graph_hash.clone();
        let subs = args.subscribers;
        let freespace_spec =
            grid_edge_spec(MessageType::Freespace, &args.freespace, &grid, &hash, subs);
        let metrics_spec = grid_edge_spec(MessageType::Metrics, &args.metrics, &grid, &hash, subs);
        let forecast_spec =
            grid_edge_spec(MessageType::Forecast, &args.forecast, &grid, &hash, subs);
        let sweep_spec = sweep_spec(&args.sweep, args.max_points, &hash, subs);
        let freespace = ctx.transport().publisher::<TensorHeader>(&freespace_spec)?;
        let metrics = ctx.transport().publisher::<TensorHeader>(&metrics_spec)?;
        // The forecast is the primary input: registered first.
        let forecast = ctx.transport().subscriber::<TensorHeader>(&forecast_spec)?;
        let forecast_id = ctx.input();
        let sweep = ctx.transport().subscriber::<SweepHeader>(&sweep_spec)?;
        let sweep_id = ctx.input();
        let [t, l, w] = grid.forecast_shape();
        tracing::info!(
            profile = %args.profile,
            forecast = %args.forecast,
            sweep = %args.sweep,
            freespace = %args.freespace,
            metrics = %args.metrics,
            threads = args.threads,
            window_sweeps = critic.window_sweeps(),
            "critic ready"
        );
        Ok(Self {
            critic,
            pool,
            forecast,
            forecast_id,
            sweep,
            sweep_id,
            freespace,
            metrics,
            freespace_shape: [t, l, w],
            metrics_shape: [t, METRICS_VALUES],
            freespace_sequence: 0,
            metrics_sequence: 0,
        })
    }

    fn process(&mut self, ctx: &mut StageContext) -> Result<Step, StageError> {
        let sweeps = self.drain_sweeps(ctx)?;
        // one evaluation per step, so that heartbeats go out in between
        if self.publish_ready(ctx, MAX_EVALUATIONS_PER_STEP)? > 0 {
            return Ok(Step::Continue);
        }
        let timeout = ctx.wait_budget().min(Duration::from_millis(100));
        let Some(sample) = ctx.receive(&self.forecast, self.forecast_id, timeout)? else {
            return Ok(if sweeps > 0 {
                Step::Continue
            } else {
                Step::Idle
            });
        };
        let header = *sample.header();
        let pushed = match sample.payload_f32() {
            Ok(payload) => self
                .critic
                .push_forecast(&header, payload)
                .map_err(|e| e.to_string()),
            Err(e) => Err(e.to_string()),
        };
        drop(sample);
        if let Err(error) = pushed {
            tracing::warn!(sweep_id = header.frame.sweep_id, %error, "forecast skipped");
        }
        // sweeps that came while waiting, before the forecast is acted on
        self.drain_sweeps(ctx)?;
        if header.frame.flags & FrameFlags::END_OF_LOG == 0 {
            self.publish_ready(ctx, MAX_EVALUATIONS_PER_STEP)?;
            return Ok(Step::Continue);
        }
        // end of log: evaluate whatever can be, drop the rest, publish the summary
        self.publish_ready(ctx, usize::MAX)?;
        let summary = self.critic.finish();
        self.publish_metrics(ctx, &header.frame, header.grid_from_sensor, &summary.rows())?;
        tracing::info!(
            sweep_id = header.frame.sweep_id,
            evaluated = summary.counters.evaluated,
            discarded = summary.counters.discarded(),
            "end of log: final metrics published"
        );
        Ok(Step::Done)
    }

    fn stop(&mut self, _ctx: &mut StageContext) -> Result<(), StageError> {
        self.critic.summary().log();
        Ok(())
    }
}

impl CriticStage {
    /// Takes the queued sweeps (without waiting) into the critic; returns how many.
    fn drain_sweeps(&mut self, ctx: &mut StageContext) -> Result<usize, StageError> {
        let mut taken = 0;
        while taken < MAX_DRAIN_SWEEPS {
            let Some(sample) = ctx.receive(&self.sweep, self.sweep_id, Duration::ZERO)? else {
                break;
            };
            let header = *sample.header();
            let pushed = match sample.payload_f32() {
                Ok(rows) => self
                    .critic
                    .push_sweep(&header, rows)
                    .map_err(|e| e.to_string()),
                Err(e) => Err(e.to_string()),
            };
            // the sweep's memory goes back to ingest before any evaluation
            drop(sample);
            match pushed {
                Ok(stats) => tracing::trace!(
                    sweep_id = header.frame.sweep_id,
                    kept = stats.kept,
                    ground = stats.ground,
                    "sweep stored"
                ),
                Err(error) => {
                    tracing::warn!(sweep_id = header.frame.sweep_id, %error, "sweep skipped");
                }
            }
            taken += 1;
        }
        Ok(taken)
    }

    /// Evaluates at most `max` complete forecasts and publishes freespace and metrics for
    /// each; returns how many.
    fn publish_ready(&mut self, ctx: &mut StageContext, max: usize) -> Result<usize, StageError> {
        let critic = &mut self.critic;
        let evaluations = self.pool.install(|| critic.evaluate_ready_at_most(max));
        let published = evaluations.len();
        for evaluation in evaluations {
            let mut frame = evaluation.forecast;
            // only the final summary carries END_OF_LOG
            frame.flags &= !FrameFlags::END_OF_LOG;
            self.publish_freespace(ctx, &frame, &evaluation)?;
            self.publish_metrics(
                ctx,
                &frame,
                evaluation.grid_from_sensor,
                &evaluation.metrics_rows(),
            )?;
            tracing::debug!(
                sweep_id = frame.sweep_id,
                elapsed_ns = evaluation.elapsed_ns,
                "freespace and metrics published"
            );
            self.critic.recycle(evaluation);
        }
        Ok(published)
    }

    fn lineage(&self, forecast: &FrameHeader, sequence: u64) -> FrameHeader {
        FrameHeader {
            sequence,
            sweep_id: forecast.sweep_id,
            sensor_time_ns: forecast.sensor_time_ns,
            ingest_mono_ns: forecast.ingest_mono_ns,
            publish_mono_ns: 0,
            flags: forecast.flags,
            reserved: 0,
        }
    }

    fn publish_freespace(
        &mut self,
        ctx: &mut StageContext,
        forecast: &FrameHeader,
        evaluation: &Evaluation,
    ) -> Result<(), StageError> {
        let mut loan = self.freespace.loan(evaluation.freespace.len())?;
        for (dst, &src) in loan.payload_mut().iter_mut().zip(&evaluation.freespace) {
            *dst = src.to_ne_bytes()[0];
        }
        let mut frame = self.lineage(forecast, self.freespace_sequence);
        ctx.stamp_publish(&mut frame);
        *loan.header_mut() = TensorHeader::new(
            frame,
            DType::I8,
            &self.freespace_shape,
            evaluation.grid_from_sensor,
        )
        .ok_or_else(|| StageError::runtime("tensor header", "rank above MAX_RANK"))?;
        loan.send()?;
        self.freespace_sequence += 1;
        Ok(())
    }

    fn publish_metrics(
        &mut self,
        ctx: &mut StageContext,
        forecast: &FrameHeader,
        grid_from_sensor: [f32; 12],
        rows: &[[f32; METRICS_VALUES]],
    ) -> Result<(), StageError> {
        let values = rows.len() * METRICS_VALUES;
        let mut loan = self.metrics.loan(values * size_of::<f32>())?;
        let mut frame = self.lineage(forecast, self.metrics_sequence);
        ctx.stamp_publish(&mut frame);
        *loan.header_mut() =
            TensorHeader::new(frame, DType::F32, &self.metrics_shape, grid_from_sensor)
                .ok_or_else(|| StageError::runtime("tensor header", "rank above MAX_RANK"))?;
        let out = loan.payload_f32_mut()?;
        for (dst, &src) in out.iter_mut().zip(rows.as_flattened()) {
            *dst = src;
        }
        loan.send()?;
        self.metrics_sequence += 1;
        Ok(())
    }
}
