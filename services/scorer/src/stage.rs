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
//! origin with heading 0 (stand still). After the forecast flagged
//! [`FrameFlags::END_OF_LOG`] is planned, the stage is done.

use std::path::PathBuf;
use std::time::Duration;

use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};
use occ_geom::{Grid, Profile};
use occ_graph::{DEFAULT_MAX_POINTS, MessageType};
use occ_msg::{DType, FrameFlags, FrameHeader, SweepHeader, TensorHeader};
use occ_plan::Bank;
use occ_stage::edges::{DEFAULT_EDGE_SUBSCRIBERS, edge_qos, sweep_spec};
use occ_stage::{InputId, Stage, StageContext, StageError, Step};
use occ_transport::{Publisher, ServiceSpec, Subscriber};

use crate::{CandidateSource, DEFAULT_CANDIDATES, Scorer, ScorerConfig, ScorerError};

/// Longest wait for a forecast in one step: short, so that the sweep queue (two deep) is
/// drained often even while no forecast comes.
const FORECAST_WAIT: Duration = Duration::from_millis(20);

/// Planning failures are logged at WARN the first time and then once every this many.
const FALLBACK_WARN_EVERY: u64 = 100;

/// The scorer stage's own arguments.
#[derive(Debug, Clone, clap::Args)]
pub struct ScorerArgs {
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
        }
    }
}

impl ScorerArgs {
    /// The scorer configuration these arguments name (loads the bank).
    pub fn scorer_config(&self) -> Result<ScorerConfig, StageError> {
        if self.candidates == Some(0) {
            return Err(StageError::config("--candidates", "must be at least 1"));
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
        Ok(ScorerConfig {
            candidates,
            seed: self.seed,
        })
    }
}

/// A service of `message`'s tensor on `grid` with [`edge_qos`], as producer and consumers
/// open it.
pub fn tensor_spec(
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

/// The sensor pose a sweep header carries (`world_from_sensor`).
pub fn pose_of(header: &SweepHeader) -> occ_geom::Pose {
    let [tx, ty, tz] = header.world_from_sensor_translation_m;
    let [qx, qy, qz, qw] = header.world_from_sensor_rotation_xyzw;
    Isometry3::from_parts(
        Translation3::new(tx, ty, tz),
        UnitQuaternion::from_quaternion(Quaternion::new(qw, qx, qy, qz)),
    )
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
    forecast_shape: [u64; 4],
    grid_from_sensor: [f32; 12],
    warned_grid: bool,
    sequence: u64,
    fallbacks: u64,
}

impl ScorerStage {
    /// Takes every queued sweep's pose, without waiting; returns how many.
    fn drain_sweeps(&mut self, ctx: &mut StageContext) -> Result<usize, StageError> {
        let mut drained = 0;
        while let Some(sample) = ctx.receive(&self.sweep, self.sweep_id, Duration::ZERO)? {
            let header = *sample.header();
            drop(sample);
            let id = header.frame.sweep_id;
            if let Err(e) = self
                .scorer
                .push_pose(id, header.frame.sensor_time_ns, pose_of(&header))
            {
                tracing::debug!(sweep_id = id, error = %e, "sweep pose skipped");
            }
            drained += 1;
        }
        Ok(drained)
    }
}

impl Stage for ScorerStage {
    type Args = ScorerArgs;

    fn init(ctx: &mut StageContext, args: ScorerArgs) -> Result<Self, StageError> {
        let profile =
            Profile::from_name(&args.profile).map_err(|e| StageError::config("--profile", e))?;
        let grid = Grid::profile(profile);
        let config = args.scorer_config()?;
        let scorer = Scorer::new(grid.clone(), config).map_err(|e| match e {
            ScorerError::Config { field, reason } => StageError::config(field, reason),
            other => StageError::config("scorer", other),
        })?;
        let hash = ctx.args().graph_hash.clone();
        let forecast_spec = tensor_spec(
            MessageType::Forecast,
            &args.forecast,
            &grid,
            &hash,
            args.subscribers,
        );
        let plan_spec = tensor_spec(
            MessageType::Plan,
            &args.plan,
            &grid,
            &hash,
            args.subscribers,
        );
        let input_spec = sweep_spec(&args.sweep, args.max_points, &hash, args.subscribers);
        let output = ctx.transport().publisher::<TensorHeader>(&plan_spec)?;
        let forecast = ctx.transport().subscriber::<TensorHeader>(&forecast_spec)?;
        // the forecast is the primary input: registered first
        let forecast_id = ctx.input();
        let sweep = ctx.transport().subscriber::<SweepHeader>(&input_spec)?;
        let sweep_id = ctx.input();
        let [t, l, w] = grid.forecast_shape();
        let forecast_shape = [2, t as u64, l as u64, w as u64];
        tracing::info!(
            profile = %args.profile,
            forecast = %args.forecast,
            sweep = %args.sweep,
            plan = %args.plan,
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
            forecast_shape,
            warned_grid: false,
            sequence: 0,
            fallbacks: 0,
        })
    }

    fn process(&mut self, ctx: &mut StageContext) -> Result<Step, StageError> {
        // A step that took a sweep does not wait for the forecast: the runtime measures the
        // step's processing time from its first input, which would then include the wait.
        let timeout = if self.drain_sweeps(ctx)? > 0 {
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
        if !self.warned_grid && header.grid_from_sensor != self.grid_from_sensor {
            self.warned_grid = true;
            tracing::warn!(
                sweep_id,
                forecast = ?header.grid_from_sensor,
                scorer = ?self.grid_from_sensor,
                "the forecast's grid_from_sensor differs from the scorer's grid (--profile?)"
            );
        }
        // the forecast is read in place; its sample goes back once the plan is chosen
        if header.dims() != self.forecast_shape {
            // the length check below names both sizes; the shape is only logged
            tracing::debug!(sweep_id, dims = ?header.dims(), "forecast header shape differs");
        }
        let planned = match sample.payload_f32() {
            Ok(forecast) => self
                .scorer
                .plan(forecast, sweep_id)
                .map_err(|e| e.to_string()),
            Err(e) => Err(e.to_string()),
        };
        drop(sample);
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
        if header.frame.flags & FrameFlags::END_OF_LOG != 0 {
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
