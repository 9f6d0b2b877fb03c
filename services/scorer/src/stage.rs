//! The scorer as a stage process: forecasts and sweeps in, the best plan out.
//!
//! [`ScorerStage`] subscribes to the forecast service (`--forecast forecast`, [`TensorHeader`] +
//! f32 `[2, T_out, L, W]`, the primary input, registered first) and to the sweep service
//! (`--sweep sweep`, [`SweepHeader`] + `[max_points, 4]` f32; only the header's pose and times
//! are used). It drains the sweep queue without blocking at the start of every step and again
//! right after a forecast arrives, pushing each pose into a [`Scorer`]; then it plans the
//! forecast's sweep (keyed by `sweep_id`, never by arrival order), reading the forecast in
//! place, and publishes on `--plan plan` a [`TensorHeader`] + f32 `[T_out, 3]`: x_m, y_m,
//! heading_rad per horizon in the sensor frame of the forecast's present sweep (occ-plan's
//! reference frame: x right, y forward, heading 0 facing +y, positive left). The plan's header
//! carries the forecast's lineage (`sweep_id`, `sensor_time_ns`, `ingest_mono_ns`, `flags`), its
//! `grid_from_sensor`, and `publish_mono_ns` stamped at send.
//!
//! Every forecast gets a plan. When planning fails (a forecast of the wrong shape, every
//! candidate NaN), the stage logs a warning and publishes the hold plan: every waypoint at the
//! origin with heading 0 (stand still). A forecast flagged [`FrameFlags::NOT_FORECAST`]
//! (train mode: zeros the trainer did not compute, past the log's end) gets the hold plan
//! too, without a warning, and no gradient. After the forecast flagged
//! [`FrameFlags::END_OF_LOG`] is planned, the stage is done.
//!
//! Train mode (`--grad-cost grad_cost`; absent, nothing of this happens): every forecast also
//! gets exactly one message on that service, in sweep_id order, after its plan: a
//! [`TensorHeader`] + f32 `[T_out, L, W]`, d(max-margin loss)/d(residual cost) of that
//! forecast ([`Scorer::grad_cost`]: L2 margin, the plan's own candidates, scale 1), with the
//! forecast's lineage (`sweep_id`, `sensor_time_ns`, `ingest_mono_ns`, `flags` copied,
//! `grid_from_sensor`), its own `sequence` and `publish_mono_ns` stamped. The loss needs the
//! expert's future poses up to 3 s ahead ([`Scorer::expert`]); ingest runs `--lead-sweeps`
//! ahead so they are normally there. When they are not yet, the plan is still published at
//! once and the stage keeps a copy of the forecast (and its candidates) until they come; a
//! later forecast's gradient waits behind it. When they never will (past the END_OF_LOG sweep,
//! a gap, a forecast that cannot be planned, a NaN cost, a restarted source), the message
//! carries [`FrameFlags::NO_GRADIENT`] and a zero payload of the same shape. Every waiting
//! forecast gets its message before the stage is done at END_OF_LOG. Only the residual head's
//! gradient is sent: the occupancy head gets its gradient from the critic (`grad_occ`).
//!
//! Every service (forecast, sweep, plan, grad_cost) is opened `--queue-depth` deep (default 2;
//! the supervisor passes `lead + 2` in train mode).

use std::collections::VecDeque;
use std::path::PathBuf;
use std::time::Duration;

use occ_clock::Stopwatch;
use occ_geom::Grid;
use occ_graph::{DEFAULT_MAX_POINTS, MessageType};
use occ_msg::{DType, FrameFlags, FrameHeader, SweepHeader, TensorHeader};
use occ_plan::{Bank, Candidates, PRIOR_WEIGHT_PER_M, PriorModel, Trajectory};
use occ_stage::edges::{
    DEFAULT_EDGE_SUBSCRIBERS, DEFAULT_QUEUE_DEPTH, grid_edge_spec, sweep_spec_depth,
};
use occ_stage::{InputId, Stage, StageContext, StageError, Step};
use occ_transport::{Publisher, ServiceSpec, Subscriber};

use crate::{
    CandidateSource, DEFAULT_CANDIDATES, Expert, POSE_HISTORY, PlanCost, Scorer, ScorerConfig,
    ScorerError, train_pose_history,
};

/// Longest wait for a forecast in one step: short, so that the sweep queue (two deep) is
/// drained often even while no forecast comes.
const FORECAST_WAIT: Duration = Duration::from_millis(20);

/// Lock-step: longest wait for the pose of a forecast's sweep (after a restart, the sweep
/// edge's history may come after the forecast edge's); well inside the hang timeout, since
/// no heartbeat goes out meanwhile.
const LOCKSTEP_POSE_WAIT: Duration = Duration::from_millis(300);

/// Planning failures (and, in train mode, frames without a gradient) are logged at WARN the
/// first time and then once every this many.
const FALLBACK_WARN_EVERY: u64 = 100;

/// The scorer stage's own arguments.
#[derive(Debug, Clone, clap::Args)]
pub struct ScorerArgs {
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
    /// The forecast service to read (primary input).
    #[arg(long, default_value = "forecast")]
    pub forecast: String,
    /// The sweep service to read (the ego poses).
    #[arg(long, default_value = "sweep")]
    pub sweep: String,
    /// The plan service to publish on.
    #[arg(long, default_value = "plan")]
    pub plan: String,
    /// Data-driven candidates: a bank JSON written by `occ bank` (else the seeded sampler).
    #[arg(long)]
    pub bank: Option<PathBuf>,
    /// Candidates per frame: the sampler's count (default 2000), or with --bank the
    /// trajectories taken from the nearest bucket (default: the bank's per_query).
    #[arg(long)]
    pub candidates: Option<usize>,
    /// Base seed of the candidates; each frame draws with a seed derived from it and its
    /// sweep id, so runs are deterministic.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Train mode: publish d(max-margin loss)/d(residual cost) of every forecast on this
    /// service (`grad_cost`). Absent: no gradients.
    #[arg(long)]
    pub grad_cost: Option<String>,
    /// Queue depth of every service the scorer opens (the supervisor passes lead + 2 in
    /// train mode).
    #[arg(long, default_value_t = DEFAULT_QUEUE_DEPTH)]
    pub queue_depth: usize,
    /// How many sweeps ingest runs ahead of the forecasts in train mode (sizes the pose
    /// history); default: the grid's longest horizon in sweeps.
    #[arg(long)]
    pub lead_sweeps: Option<usize>,
    /// What the forecast's first head is: `ours`/`il` occupancy logits, `ff` freespace
    /// logits (the FF baseline), which the scorer negates into occupancy logits for its
    /// cost map.
    /// IL plans on its learned (residual) cost alone, as the paper's IL baseline does.
    #[arg(long, default_value = "ours", value_parser = ["ours", "ff", "il"])]
    pub variant: String,
    /// Weight of the tie-breaking prior toward keeping the current speed and curvature, cost
    /// per metre per waypoint (0: off).
    #[arg(long, default_value_t = PRIOR_WEIGHT_PER_M)]
    pub prior_weight: f64,
    /// The prior's motion model: `constant-speed` (keep the current speed and curvature) or
    /// `constant-accel` (keep the current acceleration and curvature too).
    #[arg(long, default_value_t = PriorModel::ConstantSpeed)]
    pub prior: PriorModel,
    /// Where the occupancy term is read: `cell`, the cell under each waypoint (the paper's
    /// cost), or `footprint`, the most occupied cell under the ego's footprint posed at the
    /// waypoint (`occ_plan::FootprintReach`). IL reads no occupancy either way.
    #[arg(long, default_value = "cell", value_parser = ["cell", "footprint"])]
    pub occupancy_read: String,
}

impl Default for ScorerArgs {
    fn default() -> Self {
        Self {
            profile: "cpu".into(),
            max_points: DEFAULT_MAX_POINTS as usize,
            subscribers: DEFAULT_EDGE_SUBSCRIBERS,
            forecast: MessageType::Forecast.name().into(),
            sweep: MessageType::Sweep.name().into(),
            plan: MessageType::Plan.name().into(),
            bank: None,
            candidates: None,
            seed: 0,
            grad_cost: None,
            queue_depth: DEFAULT_QUEUE_DEPTH,
            lead_sweeps: None,
            variant: "ours".into(),
            prior_weight: PRIOR_WEIGHT_PER_M,
            prior: PriorModel::ConstantSpeed,
            occupancy_read: "cell".into(),
            ego_box: None,
        }
    }
}

impl ScorerArgs {
    /// The lead in sweeps: `--lead-sweeps`, else the grid's longest horizon in sweeps.
    pub fn lead_sweeps(&self, grid: &Grid) -> usize {
        self.lead_sweeps
            .unwrap_or_else(|| grid.horizon_sweeps().last().copied().unwrap_or(0))
    }

    /// The scorer configuration these arguments name on `grid` (loads the bank; in train
    /// mode the pose history is [`train_pose_history`]).
    pub fn scorer_config(&self, grid: &Grid) -> Result<ScorerConfig, StageError> {
        if self.candidates == Some(0) {
            return Err(StageError::config("--candidates", "must be at least 1"));
        }
        if self.queue_depth == 0 {
            return Err(StageError::config("--queue-depth", "must be at least 1"));
        }
        let candidates = match &self.bank {
            Some(path) => {
                let mut bank = Bank::load(path).map_err(|e| StageError::config("--bank", e))?;
                if let Some(n) = self.candidates {
                    bank.config.per_query = n;
                }
                CandidateSource::Bank(Box::new(bank))
            }
            None => CandidateSource::Sampler {
                count: self.candidates.unwrap_or(DEFAULT_CANDIDATES),
            },
        };
        let pose_history = match self.grad_cost {
            Some(_) => train_pose_history(grid, self.lead_sweeps(grid)),
            None => POSE_HISTORY,
        };
        Ok(ScorerConfig {
            candidates,
            seed: self.seed,
            pose_history,
            cost: PlanCost::of(&self.variant, &self.occupancy_read),
            prior_weight_per_m: self.prior_weight,
            prior_model: self.prior,
        })
    }
}

/// A service of `message`'s tensor on `grid` with the default two-deep queue, as producer and
/// consumers open it ([`grid_edge_spec`] with [`DEFAULT_QUEUE_DEPTH`]).
pub fn tensor_spec(
    message: MessageType,
    service: &str,
    grid: &Grid,
    graph_hash: &str,
    subscribers: usize,
) -> ServiceSpec {
    grid_edge_spec(
        message,
        service,
        grid,
        graph_hash,
        subscribers,
        DEFAULT_QUEUE_DEPTH,
    )
}

/// The sensor pose a sweep header carries (`world_from_sensor`).
pub use occ_stage::edges::sweep_pose as pose_of;

/// A forecast whose gradient message is not yet sent (train mode).
#[derive(Debug)]
struct Pending {
    header: TensorHeader,
    /// A copy of the forecast `[2, T_out, L, W]`, the candidates of its plan and the plan's
    /// prior trajectory; `None` when the forecast could not be planned (its message will be
    /// `NO_GRADIENT`).
    input: Option<(Vec<f32>, Candidates, Trajectory)>,
}

/// What a gradient message is computed from.
enum GradSource<'a> {
    /// The forecast, the candidates of its plan, the plan's prior and its expert trajectory.
    Loss {
        forecast: &'a [f32],
        candidates: &'a Candidates,
        prior: &'a [occ_plan::Waypoint],
        expert: &'a [occ_plan::Waypoint],
    },
    /// No gradient for this frame; why (logged).
    None(String),
}

/// The train-mode state: the `grad_cost` publisher and the forecasts waiting for their
/// expert's future.
#[derive(Debug)]
struct Train {
    output: Publisher<TensorHeader>,
    pending: VecDeque<Pending>,
    /// At most this many forecasts wait (the pose history: an older one's present pose is
    /// gone anyway); beyond it the oldest gets `NO_GRADIENT`.
    max_pending: usize,
    /// The sweep id of the last forecast given a message or queued.
    last_forecast: Option<u64>,
    sequence: u64,
    gradients: u64,
    no_gradients: u64,
    grad_len: usize,
    dims: [usize; 3],
}

impl Train {
    /// Publishes the one gradient message of the forecast with `header`.
    fn publish(
        &mut self,
        ctx: &mut StageContext,
        scorer: &Scorer,
        header: &TensorHeader,
        source: GradSource<'_>,
    ) -> Result<(), StageError> {
        let sweep_id = header.frame.sweep_id;
        let frame = FrameHeader {
            sequence: self.sequence,
            publish_mono_ns: 0,
            ..header.frame
        };
        let tensor = TensorHeader::new(frame, DType::F32, &self.dims, header.grid_from_sensor)
            .ok_or_else(|| StageError::runtime("tensor header", "rank above MAX_RANK"))?;
        let mut loan = self.output.loan(self.grad_len * size_of::<f32>())?;
        *loan.header_mut() = tensor;
        let out = loan.payload_f32_mut()?;
        let mut loss_value = None;
        let why = match source {
            GradSource::Loss {
                forecast,
                candidates,
                prior,
                expert,
            } => match scorer.grad_cost(forecast, candidates, prior, expert, out) {
                Ok(loss) => {
                    tracing::trace!(
                        sweep_id,
                        loss = loss.loss,
                        argmax = loss.argmax,
                        violated = loss.violated,
                        "grad_cost"
                    );
                    loss_value = Some(loss.loss as f32);
                    None
                }
                Err(e) => Some(e.to_string()),
            },
            GradSource::None(why) => Some(why),
        };
        if let Some(why) = why {
            out.fill(0.0);
            loan.header_mut().frame.flags |= FrameFlags::NO_GRADIENT;
            self.no_gradients += 1;
            if self.no_gradients % FALLBACK_WARN_EVERY == 1 {
                tracing::warn!(sweep_id, reason = %why, no_gradients = self.no_gradients, "no gradient for this forecast");
            } else {
                tracing::debug!(sweep_id, reason = %why, no_gradients = self.no_gradients, "no gradient for this forecast");
            }
        } else {
            self.gradients += 1;
            if let Some(loss) = loss_value {
                // the trainer's progress shows the loss
                loan.header_mut().frame.set_loss(loss);
            }
        }
        ctx.stamp_publish(&mut loan.header_mut().frame);
        loan.send()?;
        self.sequence += 1;
        Ok(())
    }

    /// Sends the messages of the waiting forecasts, oldest first, while their expert is
    /// known (ready or impossible); with `flush`, also those still waiting (`NO_GRADIENT`).
    /// Returns how many were sent.
    fn resolve(
        &mut self,
        ctx: &mut StageContext,
        scorer: &Scorer,
        flush: bool,
    ) -> Result<usize, StageError> {
        let mut sent = 0;
        while let Some(front) = self.pending.front() {
            let over = self.pending.len() > self.max_pending;
            let expert = scorer.expert(front.header.frame.sweep_id);
            if matches!(expert, Expert::Waiting { .. }) && !flush && !over {
                break;
            }
            let Some(p) = self.pending.pop_front() else {
                break;
            };
            let source = match (&p.input, &expert) {
                (None, _) => GradSource::None("the forecast could not be planned".into()),
                (Some((forecast, candidates, prior)), Expert::Ready(trajectory)) => {
                    GradSource::Loss {
                        forecast,
                        candidates,
                        prior,
                        expert: trajectory,
                    }
                }
                (Some(_), Expert::Impossible(reason)) => {
                    GradSource::None(format!("no expert trajectory: {reason:?}"))
                }
                (Some(_), Expert::Waiting { needed }) => GradSource::None(format!(
                    "sweep {needed} of the expert's future never came ({})",
                    if flush {
                        "end of log"
                    } else {
                        "too many forecasts waiting"
                    }
                )),
            };
            self.publish(ctx, scorer, &p.header, source)?;
            sent += 1;
        }
        Ok(sent)
    }
}

/// The scorer stage.
#[derive(Debug)]
pub struct ScorerStage {
    scorer: Scorer,
    forecast: Subscriber<TensorHeader>,
    forecast_id: InputId,
    sweep: Subscriber<SweepHeader>,
    sweep_id: InputId,
    output: Publisher<TensorHeader>,
    train: Option<Train>,
    forecast_shape: [u64; 4],
    grid_from_sensor: [f32; 12],
    warned_grid: bool,
    sequence: u64,
    fallbacks: u64,
    /// The head holds freespace logits (`--variant ff`): planned on their negation.
    head_is_freespace: bool,
    /// The forecast with its first head negated (FF only).
    negated: Vec<f32>,
}

impl ScorerStage {
    /// Takes every queued sweep's pose, without waiting; returns how many. In train mode a
    /// restarted source (a sweep id below the newest held) first sends the messages of the
    /// waiting forecasts (their future is gone with the old history), and an END_OF_LOG sweep
    /// is noted so that forecasts needing later sweeps are given up.
    fn drain_sweeps(&mut self, ctx: &mut StageContext) -> Result<usize, StageError> {
        self.drain_sweeps_within(ctx, Duration::ZERO)
    }

    /// [`Self::drain_sweeps`], waiting at most `first_wait` for the first sweep.
    fn drain_sweeps_within(
        &mut self,
        ctx: &mut StageContext,
        first_wait: Duration,
    ) -> Result<usize, StageError> {
        let mut drained = 0;
        let mut wait = first_wait;
        while let Some(sample) = ctx.receive(&self.sweep, self.sweep_id, wait)? {
            wait = Duration::ZERO;
            let header = *sample.header();
            drop(sample);
            let id = header.frame.sweep_id;
            if let Some(train) = self.train.as_mut()
                && self.scorer.newest_pose().is_some_and(|newest| id < newest)
            {
                train.resolve(ctx, &self.scorer, true)?;
            }
            if let Err(e) = self
                .scorer
                .push_pose(id, header.frame.sensor_time_ns, pose_of(&header))
            {
                tracing::debug!(sweep_id = id, error = %e, "sweep pose skipped");
            }
            if header.frame.flags & FrameFlags::END_OF_LOG != 0 {
                self.scorer.set_end_of_log(id);
            }
            drained += 1;
        }
        Ok(drained)
    }

    /// Train mode: the gradient message of the forecast just planned (`forecast` its
    /// payload, `None` if unreadable; `planned` whether the plan succeeded), sent at once when
    /// nothing older waits and its expert is known, else queued with a copy of the forecast.
    fn gradient_of(
        &mut self,
        ctx: &mut StageContext,
        header: &TensorHeader,
        forecast: Option<&[f32]>,
        planned: bool,
    ) -> Result<(), StageError> {
        let Some(train) = self.train.as_mut() else {
            return Ok(());
        };
        let sweep_id = header.frame.sweep_id;
        if train.last_forecast.is_some_and(|last| sweep_id <= last) {
            // a restarted (or repeating) source: what waits is given up, the order restarts
            tracing::debug!(
                sweep_id,
                "forecast sweep id went back: waiting forecasts given up"
            );
            train.resolve(ctx, &self.scorer, true)?;
        }
        train.last_forecast = Some(sweep_id);
        let forecast = forecast.filter(|f| planned && f.len() == self.scorer.forecast_len());
        if train.pending.is_empty() {
            let expert = self.scorer.expert(sweep_id);
            let source = match (forecast, &expert) {
                (None, _) => Some(GradSource::None("the forecast could not be planned".into())),
                (Some(forecast), Expert::Ready(trajectory)) => Some(GradSource::Loss {
                    forecast,
                    candidates: self.scorer.candidates(),
                    prior: self.scorer.prior(),
                    expert: trajectory,
                }),
                (Some(_), Expert::Impossible(reason)) => Some(GradSource::None(format!(
                    "no expert trajectory: {reason:?}"
                ))),
                (Some(_), Expert::Waiting { .. }) => None,
            };
            if let Some(source) = source {
                return train.publish(ctx, &self.scorer, header, source);
            }
        }
        train.pending.push_back(Pending {
            header: *header,
            input: forecast.map(|f| {
                (
                    f.to_vec(),
                    self.scorer.candidates().clone(),
                    self.scorer.prior().to_vec(),
                )
            }),
        });
        train.resolve(ctx, &self.scorer, false)?;
        Ok(())
    }
}

impl Stage for ScorerStage {
    type Args = ScorerArgs;

    fn init(ctx: &mut StageContext, args: ScorerArgs) -> Result<Self, StageError> {
        let grid = occ_stage::edges::stage_grid(&args.profile, args.ego_box)?;
        let config = args.scorer_config(&grid)?;
        let scorer = Scorer::new(grid.clone(), config).map_err(|e| match e {
            ScorerError::Config { field, reason } => StageError::config(field, reason),
            other => StageError::config("scorer", other),
        })?;
        let hash = ctx.args().graph_hash.clone();
        let depth = args.queue_depth;
        let (sweep_history, grid_history) = (ctx.args().sweep_history(), ctx.args().grid_history());
        let spec = |message: MessageType, service: &str| {
            grid_edge_spec(message, service, &grid, &hash, args.subscribers, depth)
                .with_history(grid_history)
        };
        let forecast_spec = spec(MessageType::Forecast, &args.forecast);
        let plan_spec = spec(MessageType::Plan, &args.plan);
        let input_spec =
            sweep_spec_depth(&args.sweep, args.max_points, &hash, args.subscribers, depth)
                .with_history(sweep_history);
        let output = ctx.transport().publisher::<TensorHeader>(&plan_spec)?;
        let [t, l, w] = grid.forecast_shape();
        let train = match &args.grad_cost {
            Some(service) => {
                let lead = args.lead_sweeps(&grid);
                let longest = grid.horizon_sweeps().last().copied().unwrap_or(0);
                if lead < longest {
                    tracing::warn!(
                        lead_sweeps = lead,
                        longest_horizon_sweeps = longest,
                        "--lead-sweeps is shorter than the expert's future: forecasts wait for sweeps ingest has not sent"
                    );
                }
                let output = ctx
                    .transport()
                    .publisher::<TensorHeader>(&spec(MessageType::GradCost, service))?;
                Some(Train {
                    output,
                    pending: VecDeque::new(),
                    max_pending: scorer.pose_history(),
                    last_forecast: None,
                    sequence: 0,
                    gradients: 0,
                    no_gradients: 0,
                    grad_len: t * l * w,
                    dims: [t, l, w],
                })
            }
            None => None,
        };
        let forecast = ctx.transport().subscriber::<TensorHeader>(&forecast_spec)?;
        // the forecast is the primary input: registered first
        let forecast_id = ctx.input();
        let sweep = ctx.transport().subscriber::<SweepHeader>(&input_spec)?;
        let sweep_id = ctx.input();
        let forecast_shape = [2, t as u64, l as u64, w as u64];
        tracing::info!(
            profile = %args.profile,
            forecast = %args.forecast,
            sweep = %args.sweep,
            plan = %args.plan,
            grad_cost = ?args.grad_cost,
            queue_depth = depth,
            pose_history = scorer.pose_history(),
            bank = ?args.bank,
            candidates = ?args.candidates,
            seed = args.seed,
            "scorer ready"
        );
        Ok(Self {
            grid_from_sensor: grid.grid_from_sensor(),
            scorer,
            forecast,
            forecast_id,
            sweep,
            sweep_id,
            output,
            train,
            forecast_shape,
            warned_grid: false,
            sequence: 0,
            fallbacks: 0,
            head_is_freespace: args.variant == "ff",
            negated: Vec::new(),
        })
    }
    fn connect_outputs(&self) -> Result<(), StageError> {
        self.output.update_connections()?;
        if let Some(train) = &self.train {
            train.output.update_connections()?;
        }
        Ok(())
    }

    fn process(&mut self, ctx: &mut StageContext) -> Result<Step, StageError> {
        // A step that took a sweep (or sent a waiting forecast's gradient) does not wait for
        // the forecast: the runtime measures the step's processing time from its first input,
        // which would then include the wait. Such a step without a forecast counts as idle.
        if let Some(train) = self.train.as_mut() {
            // a restart: the trainer would otherwise wait for what the previous process held
            ctx.send_lost_gradients_marker(&train.output, &train.dims, &mut train.sequence)?;
        }
        let mut busy = self.drain_sweeps(ctx)? > 0;
        if let Some(train) = self.train.as_mut() {
            busy |= train.resolve(ctx, &self.scorer, false)? > 0;
        }
        let timeout = if busy {
            Duration::ZERO
        } else {
            ctx.wait_budget().min(FORECAST_WAIT)
        };
        let Some(sample) = ctx.receive(&self.forecast, self.forecast_id, timeout)? else {
            return Ok(Step::Idle);
        };
        // the sweep of this forecast may have come in while we waited
        self.drain_sweeps(ctx)?;
        let header = *sample.header();
        let sweep_id = header.frame.sweep_id;
        if ctx.args().sweep_history() > 0 && !self.scorer.has_pose(sweep_id) {
            // Lock-step: ingest sent this sweep before its forecast could exist. After a
            // restart of this node the two edges' histories come in either order: wait
            // (bounded) for the pose, so that the plan is the one the predecessor would
            // have made.
            let watch = Stopwatch::start();
            while !self.scorer.has_pose(sweep_id) && watch.elapsed() < LOCKSTEP_POSE_WAIT {
                self.drain_sweeps_within(ctx, LOCKSTEP_POSE_WAIT / 10)?;
            }
            if !self.scorer.has_pose(sweep_id) {
                tracing::warn!(
                    sweep_id,
                    "lock-step: the forecast's sweep did not come; planned without its pose"
                );
            }
        }
        if !self.warned_grid && header.grid_from_sensor != self.grid_from_sensor {
            self.warned_grid = true;
            tracing::warn!(
                sweep_id,
                forecast = ?header.grid_from_sensor,
                scorer = ?self.grid_from_sensor,
                "the forecast's grid_from_sensor differs from the scorer's grid (--profile?)"
            );
        }
        // the forecast is read in place; its sample goes back once the plan (and in train
        // mode the gradient, or its copy) is done
        if header.dims() != self.forecast_shape {
            // the length check below names both sizes; the shape is only logged
            tracing::debug!(sweep_id, dims = ?header.dims(), "forecast header shape differs");
        }
        let mut negated = std::mem::take(&mut self.negated);
        let mut payload = sample.payload_f32();
        if self.head_is_freespace
            && let Ok(forecast) = &payload
        {
            // occupancy logit = -freespace logit: sigmoid(-f) = 1 - P(free)
            let heads = forecast.len() / 2;
            negated.clear();
            negated.extend(
                forecast
                    .iter()
                    .enumerate()
                    .map(|(i, &v)| if i < heads { -v } else { v }),
            );
            payload = Ok(negated.as_slice());
        }
        // train mode: a forecast the trainer did not compute (past the log's end) is not
        // planned on; it gets the hold plan and no gradient
        let not_forecast = header.frame.flags & FrameFlags::NOT_FORECAST != 0;
        let planned = match &payload {
            _ if not_forecast => {
                Err("not computed: the frame's future lies past the log's end".into())
            }
            Ok(forecast) => self
                .scorer
                .plan(forecast, sweep_id)
                .map_err(|e| e.to_string()),
            Err(e) => Err(e.to_string()),
        };
        let frame = FrameHeader {
            sequence: self.sequence,
            sweep_id,
            sensor_time_ns: header.frame.sensor_time_ns,
            ingest_mono_ns: header.frame.ingest_mono_ns,
            publish_mono_ns: 0,
            flags: header.frame.flags,
            reserved: 0,
        };
        let tensor = TensorHeader::new(
            frame,
            DType::F32,
            &[self.scorer.horizons(), crate::PLAN_VALUES],
            header.grid_from_sensor,
        )
        .ok_or_else(|| StageError::runtime("tensor header", "rank above MAX_RANK"))?;
        let mut loan = self
            .output
            .loan(self.scorer.plan_len() * size_of::<f32>())?;
        // the header first: it names the payload's dtype
        *loan.header_mut() = tensor;
        let out = loan.payload_f32_mut()?;
        let plan_ok = planned.is_ok();
        match planned {
            Ok(plan) => {
                plan.write_f32(out)
                    .map_err(|e| StageError::runtime("plan output", e))?;
                tracing::trace!(
                    sweep_id,
                    index = plan.index,
                    cost = plan.cost,
                    speed_mps = plan.ego.state.speed_mps,
                    ego = ?plan.ego.source,
                    nan_candidates = plan.nan_candidates,
                    "plan"
                );
                if plan.ego.present_pose_missing {
                    tracing::debug!(
                        sweep_id,
                        "no pose of the forecast's sweep: latest pose used"
                    );
                }
                if plan.nan_candidates > 0 {
                    tracing::debug!(sweep_id, nan_candidates = plan.nan_candidates, "NaN costs");
                }
            }
            Err(_) if not_forecast => out.fill(0.0),
            Err(e) => {
                self.fallbacks += 1;
                if self.fallbacks % FALLBACK_WARN_EVERY == 1 {
                    tracing::warn!(sweep_id, error = %e, fallbacks = self.fallbacks, "planning failed: hold plan published");
                } else {
                    tracing::debug!(sweep_id, error = %e, fallbacks = self.fallbacks, "planning failed: hold plan published");
                }
                out.fill(0.0);
            }
        }
        ctx.stamp_publish(&mut loan.header_mut().frame);
        loan.send()?;
        self.sequence += 1;
        // train mode: the gradient comes after the plan
        self.gradient_of(ctx, &header, payload.ok(), plan_ok)?;
        drop(sample);
        self.negated = negated;
        if header.frame.flags & FrameFlags::END_OF_LOG != 0 {
            if let Some(train) = self.train.as_mut() {
                train.resolve(ctx, &self.scorer, true)?;
                tracing::info!(
                    sweep_id,
                    gradients = train.gradients,
                    no_gradients = train.no_gradients,
                    "end of log: every forecast has its gradient message"
                );
            }
            tracing::info!(
                sweep_id,
                plans = self.sequence,
                fallbacks = self.fallbacks,
                "end of log"
            );
            return Ok(Step::Done);
        }
        Ok(Step::Continue)
    }
}
