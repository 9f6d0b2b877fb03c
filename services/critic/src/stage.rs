//! The critic as a stage process: forecasts and sweeps in, ground-truth freespace and
//! metrics out, each forecast evaluated as soon as its future sweeps have arrived; in train
//! mode also one loss gradient per forecast, back to the forecaster.
//!
//! Inputs: `--forecast` (the primary input, registered first: the runtime's lineage
//! stamps, and so lock-step credits, follow it), `TensorHeader` + f32 `[2, T, L, W]`; and
//! `--sweep`, `SweepHeader` + `[max_points, 4]` f32. Outputs: `--freespace`, i8
//! `[T, L, W]` (-1 free, 0 unknown, 1 occupied), and `--metrics`, f32 `[T, 29]` (per
//! horizon: BCE, F1 and AP over the traversed cells, abs-rel over the contour rays, the F1 curve; NaN
//! where undefined); in train mode `--grad-occ`, f32 `[T, L, W]`. Every service is
//! `--queue-depth` deep (default 2; the supervisor passes `lead + 2` in train mode).
//!
//! Each step drains the sweep queue, takes one queued forecast without blocking (copied
//! into the [`OnlineCritic`], whose window holds a backlog of evaluations, so that a
//! critic behind the others loses nothing to a two-deep transport queue), and, if a
//! forecast is complete, evaluates it and publishes its freespace and metrics (one
//! evaluation per step, under [`StageContext::busy`], so that heartbeats go out while it
//! runs); with nothing queued and nothing to evaluate it waits (bounded) for a forecast,
//! drains the sweeps again, and evaluates one complete forecast.
//! Both carry the evaluated forecast's lineage (`sweep_id`, `sensor_time_ns`,
//! `ingest_mono_ns`, flags without `END_OF_LOG`), a fresh `publish_mono_ns`, and the
//! forecast's `grid_from_sensor`; they are published when the last horizon's sweep arrives,
//! about 3 s (of log) after the forecast.
//!
//! `--variant ours|ff` says how the forecast's occupancy head is read, for the metrics and
//! the loss ([`crate::loss`]): occupancy logits through raymax (default), or freespace
//! logits directly (the FF baseline; the metrics then score `sigmoid(head)` as the freespace
//! probability).
//!
//! **Train mode** (`--grad-occ NAME` given; absent, nothing of this happens): every forecast
//! gets exactly ONE message on `NAME`, in `sweep_id` order: for an evaluated forecast, in
//! the step of its evaluation, d(loss)/d(occupancy head) ([`crate::Gradient`]); for one that
//! can never be evaluated (its future lies beyond the sweep flagged `END_OF_LOG`, a gap in
//! its future sweeps, a refused forecast, a failed evaluation, ...) zeros flagged
//! [`FrameFlags::NO_GRADIENT`], as soon as that is known; when its future lies past the
//! log's end, also [`FrameFlags::PAST_END`], which tells the trainer that no later frame
//! can be trained (it then sends forecasts flagged `NOT_FORECAST`, zeros, which get the
//! same). Lineage: the forecast's frame
//! (`sweep_id`, `sensor_time_ns`, `ingest_mono_ns`, its flags copied, `END_OF_LOG`
//! included), the service's own `sequence`, a fresh `publish_mono_ns`, the forecast's
//! `grid_from_sensor`. The trainer waits for the gradient of forecast k before it sends
//! forecast k + 1, so while a forecast waits for its future sweeps the stage waits on the
//! sweep queue, not on the forecast queue, and evaluates the forecast in the step after its
//! last sweep came.
//!
//! A forecast flagged `END_OF_LOG` ends the run: what can be evaluated is, the forecasts
//! whose futures will never come are dropped and counted (in train mode each gets its
//! `NO_GRADIENT` message), and ONE last metrics message flagged `END_OF_LOG` (with the
//! lineage of that forecast) carries the whole run's mean metrics per horizon (NaN where a
//! horizon had no sample); then the stage is done. The summary is logged at INFO when the
//! stage stops.
//!
//! **Restarts** (`--state-dir DIR`, which the supervisor passes in lock-step; ignored in
//! train mode, which has its own account of lost gradients): every sweep and forecast
//! taken is kept in `DIR`, and after each step that changed something, before its stamp,
//! the state ([`crate::spool`]). A restart (`--resume-after-sweep`) gives the critic its
//! predecessor's window and sums again and skips what the producers' history hands it up
//! to the newest ids its predecessor took, so the run continues exactly. Without a state
//! to continue it says at WARN that the evaluations its predecessor held are lost.
//!
//! The kernels run on a rayon pool of `--threads` threads (default 1: in lock-step on the
//! 2-core `cpu` profile the critic shares the machine with the forecaster; a real-time
//! critic in `SCHED_IDLE` gets one a core from the supervisor, since it takes only idle
//! CPU time).

use std::time::Duration;

use occ_graph::{DEFAULT_MAX_POINTS, MAX_POINTS_LIMIT, MessageType};
use occ_msg::{DType, FrameFlags, FrameHeader, SWEEP_POINT_VALUES, SweepHeader, TensorHeader};
use occ_stage::edges::{
    DEFAULT_EDGE_SUBSCRIBERS, DEFAULT_QUEUE_DEPTH, grid_edge_spec, sweep_spec_depth,
};
use occ_stage::{InputId, Stage, StageContext, StageError, Step};
use occ_transport::{Publisher, Subscriber};

use crate::loss::LossVariant;
use crate::online::{
    CriticConfig, DEFAULT_MARGIN_SWEEPS, DEFAULT_MAX_RAYS, DiscardReason, Evaluation,
    METRICS_VALUES, OnlineCritic, Outcome, Unevaluable,
};
use crate::spool::{SavedState, Spool};

/// Most sweeps taken from the queue in one drain, so that a step stays bounded (a deeper
/// train-mode queue is drained over several steps).
const MAX_DRAIN_SWEEPS: usize = 8;

/// Evaluations in one step (each takes tens of milliseconds on the `cpu` profile).
const MAX_EVALUATIONS_PER_STEP: usize = 1;

/// Most rayon threads `--threads` accepts.
const MAX_THREADS: usize = 64;

/// Deepest queue `--queue-depth` accepts.
pub const MAX_QUEUE_DEPTH: usize = 256;

/// The critic stage's own arguments.
#[derive(Debug, Clone, clap::Args)]
pub struct CriticArgs {
    /// Grid profile: cpu, cpu_ahead or reference.
    #[arg(long, default_value = "cpu")]
    pub profile: String,
    /// The vehicle's footprint in the sensor frame, `x_min_m,x_max_m,y_min_m,y_max_m`, in
    /// place of the profile's ego box (the graph file's `[graph] ego_box`).
    #[arg(long, allow_hyphen_values = true)]
    pub ego_box: Option<occ_geom::EgoBox>,
    /// Rows of the sweep payload (as the graph's `max_points`).
    #[arg(long, default_value_t = DEFAULT_MAX_POINTS as usize)]
    pub max_points: usize,
    /// Subscribers each service admits (must agree with the other endpoints).
    #[arg(long, default_value_t = DEFAULT_EDGE_SUBSCRIBERS)]
    pub subscribers: usize,
    /// Queue depth of each service (the supervisor passes `lead + 2` in train mode).
    #[arg(long, default_value_t = DEFAULT_QUEUE_DEPTH)]
    pub queue_depth: usize,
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
    /// Train mode: the service to send each forecast's loss gradient on (absent: no
    /// gradients).
    #[arg(long)]
    pub grad_occ: Option<String>,
    /// How the occupancy head is read, for metrics and loss: ours (occupancy logits,
    /// raycast) or ff (freespace logits, no raycast).
    #[arg(long, default_value = "ours")]
    pub variant: String,
    /// Threads of the raycast kernels (the supervisor passes one a core to a real-time
    /// critic in `SCHED_IDLE`).
    #[arg(long, default_value_t = 1)]
    pub threads: usize,
    /// Sweeps kept beyond the longest horizon (room for late forecasts).
    #[arg(long, default_value_t = DEFAULT_MARGIN_SWEEPS)]
    pub margin_sweeps: usize,
    /// Train mode: metrics (and freespace) of every N-th evaluation only; the others
    /// take the loss and its gradient alone.
    #[arg(long, default_value_t = 1)]
    pub metrics_every: u64,
    /// Rays a horizon is evaluated on at most, evenly strided over the future sweep (0:
    /// every ray). The default keeps a real-time critic up with a dense sensor; the
    /// supervisor passes 0 in lock-step (`occ eval`, `occ train`).
    #[arg(long, default_value_t = DEFAULT_MAX_RAYS)]
    pub max_rays: usize,
}

impl CriticArgs {
    /// The defaults, as the command line gives them.
    pub fn new() -> CriticArgs {
        CriticArgs {
            profile: "cpu".to_string(),
            ego_box: None,
            max_points: DEFAULT_MAX_POINTS as usize,
            subscribers: DEFAULT_EDGE_SUBSCRIBERS,
            queue_depth: DEFAULT_QUEUE_DEPTH,
            forecast: MessageType::Forecast.name().to_string(),
            sweep: MessageType::Sweep.name().to_string(),
            freespace: MessageType::Freespace.name().to_string(),
            metrics: MessageType::Metrics.name().to_string(),
            grad_occ: None,
            variant: LossVariant::Ours.name().to_string(),
            threads: 1,
            margin_sweeps: DEFAULT_MARGIN_SWEEPS,
            metrics_every: 1,
            max_rays: DEFAULT_MAX_RAYS,
        }
    }
}

impl Default for CriticArgs {
    fn default() -> Self {
        Self::new()
    }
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
    /// Train mode.
    grad_occ: Option<Publisher<TensorHeader>>,
    freespace_shape: [usize; 3],
    metrics_shape: [usize; 2],
    freespace_sequence: u64,
    metrics_sequence: u64,
    /// A ray cap is set (`--max-rays` above 0): the real-time critic, whose intake goes
    /// before its evaluations. In lock-step the supervisor passes 0.
    real_time: bool,
    grad_sequence: u64,
    /// Lock-step outside train mode (`--state-dir`): what is held, kept on disk.
    spool: Option<Spool>,
    /// Something the state on disk says changed in this step.
    dirty: bool,
    /// The newest sweep and forecast ids taken in.
    newest_sweep_in: Option<u64>,
    newest_forecast_in: Option<u64>,
    /// A restart that continued its predecessor's state: inputs up to these ids were
    /// taken by it and come again from the producers' history (skipped).
    taken_sweeps_through: Option<u64>,
    taken_forecasts_through: Option<u64>,
}

/// Whether `id` is at or below `through`.
fn covered(through: Option<u64>, id: u64) -> bool {
    through.is_some_and(|t| id <= t)
}

/// The critic's state directory: a fresh one on a first start; on a restart the
/// predecessor's, with its held sweeps and forecasts given to `critic` again and its sums
/// restored (the state it says, or `None` when it could not be continued: said at WARN,
/// and the directory starts again).
fn open_spool(
    dir: &std::path::Path,
    restart: bool,
    critic: &mut OnlineCritic,
    config: &CriticConfig,
) -> Result<(Spool, Option<SavedState>), StageError> {
    let spool_err = |e: crate::spool::SpoolError| StageError::runtime("--state-dir", e);
    if !restart {
        return Ok((Spool::create(dir).map_err(spool_err)?, None));
    }
    let restored = Spool::reopen(dir)
        .map_err(|e| e.to_string())
        .and_then(|(spool, state)| {
            let state = state.ok_or_else(|| "the previous process saved no state".to_string())?;
            for &id in &state.held_sweeps {
                let (header, rows) = spool.read_sweep(id).map_err(|e| e.to_string())?;
                critic
                    .push_sweep(&header, &rows)
                    .map_err(|e| format!("sweep {id}: {e}"))?;
            }
            for &id in &state.pending_forecasts {
                let (header, payload) = spool
                    .read_forecast(id, critic.maps_len())
                    .map_err(|e| e.to_string())?;
                critic
                    .push_forecast(&header, &payload)
                    .map_err(|e| format!("forecast {id}: {e}"))?;
            }
            if critic.held_sweep_ids() != state.held_sweeps
                || critic.pending_forecast_ids() != state.pending_forecasts
            {
                return Err("the window given again is not the saved one".to_string());
            }
            critic.restore_run(&state.run).map_err(|e| e.to_string())?;
            Ok((spool, state))
        });
    match restored {
        Ok((spool, state)) => {
            // at WARN beside the supervisor's word of the restart
            tracing::warn!(
                dir = %dir.display(),
                sweeps = state.held_sweeps.len(),
                forecasts = state.pending_forecasts.len(),
                evaluated = state.run.counters.evaluated,
                "restarted: the previous process's window and sums restored; its run continues exactly"
            );
            Ok((spool, Some(state)))
        }
        Err(reason) => {
            // start again: the evaluations the predecessor held are lost, and said so
            *critic = OnlineCritic::new(config.clone())
                .map_err(|e| StageError::config("--profile", e))?;
            tracing::warn!(
                dir = %dir.display(),
                %reason,
                "restarted without the previous process's state: the evaluations it still held are lost; the summary covers later forecasts only"
            );
            Ok((Spool::create(dir).map_err(spool_err)?, None))
        }
    }
}

impl Stage for CriticStage {
    type Args = CriticArgs;

    fn init(ctx: &mut StageContext, args: CriticArgs) -> Result<Self, StageError> {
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
        if args.queue_depth == 0 || args.queue_depth > MAX_QUEUE_DEPTH {
            return Err(StageError::config(
                "--queue-depth",
                format!("{} is outside 1..={MAX_QUEUE_DEPTH}", args.queue_depth),
            ));
        }
        let variant = LossVariant::from_name(&args.variant).ok_or_else(|| {
            StageError::config(
                "--variant",
                format!("unknown variant {:?} (ours or ff)", args.variant),
            )
        })?;
        let grid = occ_stage::edges::stage_grid(&args.profile, args.ego_box)?;
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(args.threads)
            .thread_name(|i| format!("critic-{i}"))
            .build()
            .map_err(|e| StageError::runtime("rayon pool", e))?;
        let mut config = CriticConfig::new(grid.clone());
        config.margin_sweeps = args.margin_sweeps;
        config.variant = variant;
        config.gradients = args.grad_occ.is_some();
        config.metrics_every = args.metrics_every;
        config.max_rays = args.max_rays;
        let mut critic =
            OnlineCritic::new(config.clone()).map_err(|e| StageError::config("--profile", e))?;
        let restart = ctx.args().resume_after_sweep;
        // Lock-step outside train mode: the window and sums on disk, so that a restart
        // continues exactly (train mode has its own account of lost gradients).
        let state_dir = ctx
            .args()
            .state_dir
            .clone()
            .filter(|_| args.grad_occ.is_none());
        let (spool, saved) = match &state_dir {
            Some(dir) => {
                let (spool, saved) = open_spool(dir, restart.is_some(), &mut critic, &config)?;
                (Some(spool), saved)
            }
            None => (None, None),
        };
        if let (Some(after), None) = (restart, &saved) {
            // The window is not carried over: the forecasts the previous process held for
            // their futures (up to the longest horizon's worth) are not evaluated, and this
            // process's summary covers only what it evaluates (`occ eval` counts the loss).
            tracing::warn!(
                after_sweep_id = after,
                "restarted: the evaluations the previous process still held are lost; the summary covers later forecasts only"
            );
        }

        let hash = ctx.args().graph_hash.clone();
        let (subs, depth) = (args.subscribers, args.queue_depth);
        let (sweep_history, grid_history) = (ctx.args().sweep_history(), ctx.args().grid_history());
        let edge = |message: MessageType, service: &str| {
            grid_edge_spec(message, service, &grid, &hash, subs, depth).with_history(grid_history)
        };
        let freespace_spec = edge(MessageType::Freespace, &args.freespace);
        let metrics_spec = edge(MessageType::Metrics, &args.metrics);
        let forecast_spec = edge(MessageType::Forecast, &args.forecast);
        let sweep_spec = sweep_spec_depth(&args.sweep, args.max_points, &hash, subs, depth)
            .with_history(sweep_history);
        let freespace = ctx.transport().publisher::<TensorHeader>(&freespace_spec)?;
        let metrics = ctx.transport().publisher::<TensorHeader>(&metrics_spec)?;
        let grad_occ = match &args.grad_occ {
            Some(service) => Some(
                ctx.transport()
                    .publisher::<TensorHeader>(&edge(MessageType::GradOcc, service))?,
            ),
            None => None,
        };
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
            grad_occ = args.grad_occ.as_deref().unwrap_or("(none: not training)"),
            %variant,
            queue_depth = depth,
            threads = args.threads,
            window_sweeps = critic.window_sweeps(),
            max_rays = if args.max_rays == 0 {
                "every ray".to_string()
            } else {
                format!("{} a horizon, evenly strided", args.max_rays)
            },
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
            grad_occ,
            freespace_shape: [t, l, w],
            metrics_shape: [t, METRICS_VALUES],
            freespace_sequence: 0,
            metrics_sequence: 0,
            real_time: args.max_rays > 0,
            grad_sequence: 0,
            spool,
            dirty: false,
            newest_sweep_in: saved.as_ref().and_then(|s| s.newest_sweep_in),
            newest_forecast_in: saved.as_ref().and_then(|s| s.newest_forecast_in),
            taken_sweeps_through: saved.as_ref().and_then(|s| s.newest_sweep_in),
            taken_forecasts_through: saved.as_ref().and_then(|s| s.newest_forecast_in),
        })
        .map(|mut stage| {
            if let Some(s) = &saved {
                stage.freespace_sequence = s.freespace_sequence;
                stage.metrics_sequence = s.metrics_sequence;
            }
            stage
        })
    }
    fn connect_outputs(&self) -> Result<(), StageError> {
        self.freespace.update_connections()?;
        self.metrics.update_connections()?;
        if let Some(grad) = &self.grad_occ {
            grad.update_connections()?;
        }
        Ok(())
    }

    fn process(&mut self, ctx: &mut StageContext) -> Result<Step, StageError> {
        let step = self.step(ctx)?;
        // before the step's stamp goes out: what the stamp says is done is on disk
        self.save_state()?;
        Ok(step)
    }

    fn stop(&mut self, _ctx: &mut StageContext) -> Result<(), StageError> {
        self.critic.summary().log();
        Ok(())
    }
}

impl CriticStage {
    /// One step (see the module's documentation).
    fn step(&mut self, ctx: &mut StageContext) -> Result<Step, StageError> {
        if let Some(grad) = &self.grad_occ {
            // a restart: the trainer would otherwise wait for what the previous process held
            ctx.send_lost_gradients_marker(grad, &self.freespace_shape, &mut self.grad_sequence)?;
        }
        let sweeps = self.drain_sweeps(ctx)?;
        // A forecast already queued comes into the critic beside each evaluation, so that a
        // backlog of evaluations waits in the critic's window, not in the two-deep
        // transport queue, where a forecast would be overwritten (a drop). One of each a
        // step: the step's lineage stamp is its forecast's, and in lock-step the intake
        // (the credits) cannot run ahead of the evaluations.
        let took = self.take_forecast(ctx, Duration::ZERO)?;
        if let Some(header) = &took {
            self.drain_sweeps(ctx)?;
            if header.frame.flags & FrameFlags::END_OF_LOG != 0 {
                return self.finish(ctx, header);
            }
            // Real time (a ray cap set): the intake goes first, so that a slow step leaves
            // no forecast in the queue to be overwritten; the evaluations follow in the
            // steps between two forecasts, and a backlog thins its rays.
            if self.real_time {
                return Ok(Step::Continue);
            }
        }
        // one evaluation per step, so that heartbeats go out in between
        if self.publish_ready(ctx, MAX_EVALUATIONS_PER_STEP)? > 0 || took.is_some() {
            return Ok(Step::Continue);
        }
        let timeout = ctx.wait_budget().min(Duration::from_millis(100));
        // Train mode with a forecast waiting for its future: the trainer waits for its
        // gradient before it sends the next forecast, so what comes next is a sweep.
        let awaiting_sweeps = self.grad_occ.is_some() && self.critic.pending_forecasts() > 0;
        if awaiting_sweeps && sweeps >= MAX_DRAIN_SWEEPS {
            return Ok(Step::Continue); // more may be queued
        }
        let forecast_wait = if awaiting_sweeps {
            Duration::ZERO
        } else {
            timeout
        };
        let Some(header) = self.take_forecast(ctx, forecast_wait)? else {
            let got = awaiting_sweeps && self.take_sweep(ctx, timeout)?;
            return Ok(if got || sweeps > 0 {
                Step::Continue
            } else {
                Step::Idle
            });
        };
        // sweeps that came while waiting, before the forecast is acted on
        self.drain_sweeps(ctx)?;
        if header.frame.flags & FrameFlags::END_OF_LOG == 0 {
            self.publish_ready(ctx, MAX_EVALUATIONS_PER_STEP)?;
            return Ok(Step::Continue);
        }
        self.finish(ctx, &header)
    }

    /// Writes the state to the state directory if this step changed it.
    fn save_state(&mut self) -> Result<(), StageError> {
        if !std::mem::take(&mut self.dirty) {
            return Ok(());
        }
        let Some(spool) = &mut self.spool else {
            return Ok(());
        };
        let mut state = SavedState::new(self.critic.run_state());
        state.newest_sweep_in = self.newest_sweep_in;
        state.newest_forecast_in = self.newest_forecast_in;
        state.held_sweeps = self.critic.held_sweep_ids();
        state.pending_forecasts = self.critic.pending_forecast_ids();
        state.freespace_sequence = self.freespace_sequence;
        state.metrics_sequence = self.metrics_sequence;
        spool
            .save(&state)
            .map_err(|e| StageError::runtime("--state-dir", e))
    }

    /// End of log (`header` is the forecast flagged `END_OF_LOG`): evaluates whatever can
    /// be, drops the rest, publishes the summary.
    fn finish(
        &mut self,
        ctx: &mut StageContext,
        header: &TensorHeader,
    ) -> Result<Step, StageError> {
        // One at a time, each published as soon as it is done, so that the sinks take
        // them as they come rather than in one burst (their queues overwrite the oldest).
        while self.publish_ready(ctx, 1)? > 0 {}
        self.dirty = true;
        let summary = self.critic.finish();
        // train mode: the forecasts dropped at the end get their NO_GRADIENT messages
        let left = self.critic.take_outcomes();
        self.publish_outcomes(ctx, left)?;
        self.publish_metrics(ctx, &header.frame, header.grid_from_sensor, &summary.rows())?;
        tracing::info!(
            sweep_id = header.frame.sweep_id,
            evaluated = summary.counters.evaluated,
            evaluated_thinned = summary.counters.evaluated_thinned,
            discarded = summary.counters.discarded(),
            gradients = summary.counters.gradients,
            covers_first_sweep_id = summary.covers.map(|c| c.0),
            covers_last_sweep_id = summary.covers.map(|c| c.1),
            resumed_after_sweep = ctx.args().resume_after_sweep,
            "end of log: final metrics published"
        );
        Ok(Step::Done)
    }

    /// Waits at most `timeout` for a forecast and copies it into the critic (a refused one
    /// is logged, and counted there); returns its header.
    fn take_forecast(
        &mut self,
        ctx: &mut StageContext,
        timeout: Duration,
    ) -> Result<Option<TensorHeader>, StageError> {
        let Some(sample) = ctx.receive(&self.forecast, self.forecast_id, timeout)? else {
            return Ok(None);
        };
        let header = *sample.header();
        let id = header.frame.sweep_id;
        // The previous process took it (its state says so): a replay of the history. The
        // end of the log is taken again all the same, so that the run ends (a predecessor
        // killed as it finished; the recorder skips the repeated summary).
        let end_of_log = header.frame.flags & FrameFlags::END_OF_LOG != 0;
        if covered(self.taken_forecasts_through, id) && !end_of_log {
            tracing::debug!(
                sweep_id = id,
                "a forecast the previous process took; skipped"
            );
            ctx.record_discarded(1);
            return Ok(None);
        }
        self.newest_forecast_in = Some(id);
        self.dirty = true;
        let maps = self.critic.maps_len();
        let pushed = match sample.payload_f32() {
            Ok(payload) => {
                if let Some(spool) = self.spool.as_mut().filter(|_| payload.len() == 2 * maps) {
                    spool
                        .put_forecast(&header, &payload[..maps])
                        .map_err(|e| StageError::runtime("--state-dir", e))?;
                }
                self.critic
                    .push_forecast(&header, payload)
                    .map_err(|e| e.to_string())
            }
            Err(e) => {
                // refused as an empty payload, so that train mode still answers it
                let _refused = self.critic.push_forecast(&header, &[]);
                Err(e.to_string())
            }
        };
        drop(sample);
        if let Err(error) = pushed {
            tracing::warn!(sweep_id = header.frame.sweep_id, %error, "forecast skipped");
        }
        Ok(Some(header))
    }

    /// Takes the queued sweeps (without waiting) into the critic; returns how many.
    fn drain_sweeps(&mut self, ctx: &mut StageContext) -> Result<usize, StageError> {
        let mut taken = 0;
        while taken < MAX_DRAIN_SWEEPS && self.take_sweep(ctx, Duration::ZERO)? {
            taken += 1;
        }
        Ok(taken)
    }

    /// Waits at most `timeout` for one sweep and takes it into the critic; whether one came.
    fn take_sweep(
        &mut self,
        ctx: &mut StageContext,
        timeout: Duration,
    ) -> Result<bool, StageError> {
        let Some(sample) = ctx.receive(&self.sweep, self.sweep_id, timeout)? else {
            return Ok(false);
        };
        let header = *sample.header();
        let id = header.frame.sweep_id;
        if covered(self.taken_sweeps_through, id) {
            tracing::debug!(sweep_id = id, "a sweep the previous process took; skipped");
            ctx.record_discarded(1);
            return Ok(true);
        }
        self.newest_sweep_in = Some(id);
        self.dirty = true;
        let pushed = match sample.payload_f32() {
            Ok(rows) => {
                if let Some(spool) = &mut self.spool {
                    let valid = (header.points as usize).saturating_mul(SWEEP_POINT_VALUES);
                    spool
                        .put_sweep(&header, &rows[..valid.min(rows.len())])
                        .map_err(|e| StageError::runtime("--state-dir", e))?;
                }
                // the segmentation of a dense sweep, and a drain of several of them, must
                // not silence the heartbeats either
                let critic = &mut self.critic;
                ctx.busy(|| critic.push_sweep(&header, rows))?
                    .map_err(|e| e.to_string())
            }
            Err(e) => Err(e.to_string()),
        };
        // the sweep's memory goes back to ingest before any evaluation
        drop(sample);
        match pushed {
            Ok(stats) => tracing::trace!(
                sweep_id = header.frame.sweep_id,
                kept = stats.kept,
                ground = stats.ground,
                sensor_height_m = stats.sensor_height_m,
                "sweep stored"
            ),
            Err(error) => {
                tracing::warn!(sweep_id = header.frame.sweep_id, %error, "sweep skipped");
            }
        }
        Ok(true)
    }

    /// Evaluates at most `max` complete forecasts and publishes what became of the
    /// forecasts resolved ([`Self::publish_outcomes`]); returns how many.
    fn publish_ready(&mut self, ctx: &mut StageContext, max: usize) -> Result<usize, StageError> {
        let (critic, pool) = (&mut self.critic, &self.pool);
        let before = *critic.counters();
        // one evaluation of a large sweep can outlast the hang timeout: heartbeat meanwhile
        let outcomes = ctx.busy(|| pool.install(|| critic.resolve_ready_at_most(max)))?;
        // a forecast dropped without an outcome changes the state too
        self.dirty |= *self.critic.counters() != before;
        self.publish_outcomes(ctx, outcomes)
    }

    /// Publishes, for each evaluated forecast, its gradient (train mode), freespace and
    /// metrics, and for each forecast that left without an evaluation (train mode only) its
    /// `NO_GRADIENT` message; returns how many outcomes.
    fn publish_outcomes(
        &mut self,
        ctx: &mut StageContext,
        outcomes: Vec<Outcome>,
    ) -> Result<usize, StageError> {
        let published = outcomes.len();
        self.dirty |= published > 0;
        for outcome in outcomes {
            match outcome {
                Outcome::Evaluated(evaluation) => {
                    // the trainer waits for this one: first
                    self.publish_gradient(
                        ctx,
                        &evaluation.forecast,
                        evaluation.grid_from_sensor,
                        evaluation
                            .gradient
                            .as_ref()
                            .map(|g| (g.grad_occ.as_slice(), g.loss)),
                        false,
                    )?;
                    let mut frame = evaluation.forecast;
                    // only the final summary carries END_OF_LOG
                    frame.flags &= !FrameFlags::END_OF_LOG;
                    if evaluation.thinned {
                        frame.flags |= FrameFlags::THINNED_RAYS;
                    }
                    // a train-mode evaluation that took the loss alone has no metrics
                    if !evaluation.metrics.is_empty() {
                        self.publish_freespace(ctx, &frame, &evaluation)?;
                        self.publish_metrics(
                            ctx,
                            &frame,
                            evaluation.grid_from_sensor,
                            &evaluation.metrics_rows(),
                        )?;
                    }
                    tracing::debug!(
                        sweep_id = frame.sweep_id,
                        elapsed_ns = evaluation.elapsed_ns,
                        loss = evaluation.gradient.as_ref().map(|g| g.loss),
                        "freespace and metrics published"
                    );
                    self.critic.recycle(evaluation);
                }
                Outcome::Unevaluated(u) => {
                    tracing::debug!(
                        sweep_id = u.forecast.sweep_id,
                        reason = ?u.reason,
                        "no gradient for this forecast"
                    );
                    let past_end = u.reason == Unevaluable::Discarded(DiscardReason::EndOfLog);
                    self.publish_gradient(ctx, &u.forecast, u.grid_from_sensor, None, past_end)?;
                }
            }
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

    /// Train mode: the gradient of `forecast`, or (`None`) zeros flagged `NO_GRADIENT`, and
    /// `PAST_END` too with `past_end` (its future lies past the log's end); the forecast's
    /// flags copied. Nothing outside train mode.
    fn publish_gradient(
        &mut self,
        ctx: &mut StageContext,
        forecast: &FrameHeader,
        grid_from_sensor: [f32; 12],
        gradient: Option<(&[f32], f64)>,
        past_end: bool,
    ) -> Result<(), StageError> {
        let mut frame = self.lineage(forecast, self.grad_sequence);
        let Some(publisher) = &self.grad_occ else {
            return Ok(());
        };
        let values = self.freespace_shape.iter().product::<usize>();
        let gradient = gradient.filter(|(g, _)| g.len() == values);
        match gradient {
            // the trainer's progress shows the loss
            Some((_, loss)) => frame.set_loss(loss as f32),
            None if past_end => frame.flags |= FrameFlags::NO_GRADIENT | FrameFlags::PAST_END,
            None => frame.flags |= FrameFlags::NO_GRADIENT,
        }
        let gradient = gradient.map(|(g, _)| g);
        let mut loan = publisher.loan(values * size_of::<f32>())?;
        ctx.stamp_publish(&mut frame);
        *loan.header_mut() =
            TensorHeader::new(frame, DType::F32, &self.freespace_shape, grid_from_sensor)
                .ok_or_else(|| StageError::runtime("tensor header", "rank above MAX_RANK"))?;
        let out = loan.payload_f32_mut()?;
        match gradient {
            Some(g) => out.copy_from_slice(g),
            None => out.fill(0.0),
        }
        loan.send()?;
        self.grad_sequence += 1;
        Ok(())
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
