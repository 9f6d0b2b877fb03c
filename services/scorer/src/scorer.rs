//! The scorer's core, free of any transport: pose history -> ego state -> candidates ->
//! scores on the forecast's two heads -> the argmin trajectory.

use std::collections::BTreeMap;

use occ_geom::{Grid, Pose};
use occ_plan::{
    Bank, Candidates, CostDims, CostSource, EgoState, Footprint, FootprintReach, Margin,
    PRIOR_WEIGHT_PER_M, PlanError, Prior, PriorModel, Sampler, SamplerConfig, Trajectory, Waypoint,
    ego_state_from_poses, expert_trajectory, horizon_stamps_s, max_margin_loss, prior_trajectory,
};

pub use occ_plan::{MAX_POSE_SPAN_NS, frame_seed};

/// Candidates drawn per frame by default: the paper's test-time count (ALGORITHMS.md §6), the
/// same as `occ bench plan`'s default (0.69 ms per frame on the cpu profile, BENCHMARKS.md).
pub const DEFAULT_CANDIDATES: usize = 2000;

/// Poses kept in the history (by sweep id) outside training; more than [`EGO_POSES`] so that a
/// forecast that trails the sweeps by a few frames still finds its own pose. In train mode the
/// history is [`train_pose_history`] (the lead and the expert's future on top of this).
pub const POSE_HISTORY: usize = 8;

/// The pose history of train mode: [`POSE_HISTORY`] plus the larger of `lead_sweeps` (how far
/// ingest runs ahead of the forecasts) and the longest horizon in sweeps (how far the expert's
/// future reaches), so that a waiting forecast's present and future poses are still held when
/// the last of them arrives.
pub fn train_pose_history(grid: &Grid, lead_sweeps: usize) -> usize {
    let longest = grid.horizon_sweeps().last().copied().unwrap_or(0);
    POSE_HISTORY + lead_sweeps.max(longest)
}

/// Poses the ego state is estimated from: the present and the two before it (a second-order
/// backward difference, [`ego_state_from_poses`]).
pub const EGO_POSES: usize = 3;

/// Values per plan waypoint: x_m, y_m, heading_rad.
pub const PLAN_VALUES: usize = occ_graph::PLAN_WAYPOINT_VALUES;

/// Why the scorer refused an input or a configuration.
#[derive(Debug, thiserror::Error)]
pub enum ScorerError {
    /// The forecast slice is not `[2, T_out, L, W]` of the scorer's grid.
    #[error(
        "forecast: expected {expected} f32 values ([2, {horizons}, {length}, {width}]), got {got}"
    )]
    ForecastLength {
        /// Values the grid's forecast has.
        expected: usize,
        /// Values given.
        got: usize,
        /// T_out.
        horizons: usize,
        /// L (rows along y).
        length: usize,
        /// W (columns along x).
        width: usize,
    },
    /// The plan output slice is not `[T_out, 3]`.
    #[error("plan output: expected {expected} f32 values ([{horizons}, 3]), got {got}")]
    PlanLength {
        /// Values a plan has.
        expected: usize,
        /// Values given.
        got: usize,
        /// T_out.
        horizons: usize,
    },
    /// A sweep pose holds NaN or infinite values; it is not kept.
    #[error("pose of sweep {sweep_id} is not finite")]
    NonFinitePose {
        /// The sweep.
        sweep_id: u64,
    },
    /// The configuration is unusable.
    #[error("{field}: {reason}")]
    Config {
        /// The offending option.
        field: &'static str,
        /// Why.
        reason: String,
    },
    /// The gradient output slice is not `[T_out, L, W]`.
    #[error("gradient output: expected {expected} f32 values ([T_out, L, W]), got {got}")]
    GradLength {
        /// Values the gradient has.
        expected: usize,
        /// Values given.
        got: usize,
    },
    /// The loss touched a NaN or infinite cost (the forecast is NaN at the expert's or the
    /// maximiser's cells): no gradient.
    #[error("max-margin loss: non-finite cost at {what} cell {index} (loss {loss})")]
    NonFiniteLoss {
        /// `expert` or `candidate`.
        what: &'static str,
        /// Flat `[T, L, W]` index of the cell.
        index: usize,
        /// The loss value computed.
        loss: f64,
    },
    /// The expert trajectory leaves the grid at this horizon: its cost would be read from
    /// clamped border cells, so the frame has no loss.
    #[error("the expert trajectory leaves the grid at horizon {horizon}: no loss")]
    ExpertOffGrid {
        /// The first horizon off the grid.
        horizon: usize,
    },
    /// The planner refused (for example: every candidate's cost is NaN).
    #[error(transparent)]
    Plan(#[from] PlanError),
}

/// Where the candidates come from.
#[derive(Debug, Clone)]
pub enum CandidateSource {
    /// The seeded sampler of ALGORITHMS.md §6 (lines, circles, clothoids), `count` per frame.
    Sampler {
        /// Candidates per frame (at least 1).
        count: usize,
    },
    /// A data-driven bank (`occ bank`): `per_query` trajectories of the nearest bucket.
    Bank(Box<Bank>),
}

/// What a candidate's cost is read from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum PlanCost {
    /// `clamp(residual + 200 σ(occupancy logit))`: ours, and FF on its negated freespace
    /// logits.
    #[default]
    Heads,
    /// The residual-cost head alone, clamped: the imitation-learning baseline (IL), whose
    /// occupancy head has no training signal and is not read.
    Residual,
    /// `clamp(residual + 200 σ(occupancy logit))` with the occupancy read under the ego's
    /// footprint posed at the waypoint ([`FootprintReach`]; the residual at the waypoint's
    /// cell): occ's footprint cost (`--occupancy-read footprint`), for ours and FF.
    Footprint,
}

impl PlanCost {
    /// The cost of `--variant` with `--occupancy-read` (`cell` or `footprint`): IL reads
    /// its residual alone whatever the reading.
    pub fn of(variant: &str, occupancy_read: &str) -> PlanCost {
        match (variant, occupancy_read) {
            ("il", _) => PlanCost::Residual,
            (_, "footprint") => PlanCost::Footprint,
            _ => PlanCost::Heads,
        }
    }
}

/// The scorer's configuration.
#[derive(Debug, Clone)]
pub struct ScorerConfig {
    /// Candidate source.
    pub candidates: CandidateSource,
    /// Base seed; the seed of a frame is [`frame_seed`]`(seed, sweep_id)`.
    pub seed: u64,
    /// Poses kept (at least [`EGO_POSES`]): [`POSE_HISTORY`], or in train mode
    /// [`train_pose_history`].
    pub pose_history: usize,
    /// The cost the candidates are scored on.
    pub cost: PlanCost,
    /// Weight of the tie-breaking prior toward the prior's trajectory, cost per metre per
    /// waypoint ([`occ_plan::Prior`]); 0 turns it off (ties then go to the lowest index,
    /// candidate 0, which the sampler makes the prior itself).
    pub prior_weight_per_m: f64,
    /// The prior's motion model: constant speed and curvature (the default) or constant
    /// acceleration and curvature.
    pub prior_model: PriorModel,
}

impl Default for ScorerConfig {
    fn default() -> Self {
        Self {
            candidates: CandidateSource::Sampler {
                count: DEFAULT_CANDIDATES,
            },
            seed: 0,
            pose_history: POSE_HISTORY,
            cost: PlanCost::Heads,
            prior_weight_per_m: PRIOR_WEIGHT_PER_M,
            prior_model: PriorModel::ConstantSpeed,
        }
    }
}

/// How the ego state of a frame was obtained.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EgoSource {
    /// Finite differences over `poses` (2 or 3) sweep poses.
    Poses {
        /// Poses used.
        poses: usize,
    },
    /// Fewer than two usable poses (the first sweep of a log, or no pose at all): the
    /// documented fallback, a stationary ego (speed 0, curvature 0).
    Stationary,
}

/// The ego state of a frame and how it was obtained.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EgoEstimate {
    /// Speed and curvature handed to the candidate source.
    pub state: EgoState,
    /// Finite differences or the fallback.
    pub source: EgoSource,
    /// The frame's own sweep pose was not in the history: the latest pose before it (or, if
    /// none, the latest held) stood in for the present.
    pub present_pose_missing: bool,
}

/// The plan of one frame.
#[derive(Debug, Clone, PartialEq)]
pub struct PlanOut {
    /// The forecast's (present) sweep.
    pub sweep_id: u64,
    /// One waypoint per horizon (`T_out`) in the reference frame of occ-plan: the sensor frame
    /// of the present sweep, x right, y forward (metres), heading the yaw about +z with 0 facing
    /// +y and positive turning left (radians, in (-π, π]).
    pub waypoints: Trajectory,
    /// Index of the chosen candidate.
    pub index: usize,
    /// Its cost (sum over the waypoints of `clamp(residual + 200 σ(logit), ±1000)`, or of the
    /// clamped residual for IL, plus the prior's).
    pub cost: f64,
    /// The prior's trajectory (constant speed and curvature), one waypoint per horizon.
    pub prior: Trajectory,
    /// Candidates scored.
    pub candidates: usize,
    /// Candidates whose cost was NaN (they touched a NaN cell of the forecast; never chosen).
    pub nan_candidates: usize,
    /// The ego state used.
    pub ego: EgoEstimate,
}

impl PlanOut {
    /// Writes the waypoints as `[T_out, 3]` f32 rows (x_m, y_m, heading_rad) into `out`.
    pub fn write_f32(&self, out: &mut [f32]) -> Result<(), ScorerError> {
        let expected = self.waypoints.len() * PLAN_VALUES;
        if out.len() != expected {
            return Err(ScorerError::PlanLength {
                expected,
                got: out.len(),
                horizons: self.waypoints.len(),
            });
        }
        for (row, w) in out.chunks_exact_mut(PLAN_VALUES).zip(&self.waypoints) {
            row.copy_from_slice(&[w.x_m as f32, w.y_m as f32, w.heading_rad as f32]);
        }
        Ok(())
    }

    /// The waypoints as `[T_out, 3]` f32 rows.
    pub fn to_f32(&self) -> Vec<f32> {
        self.waypoints
            .iter()
            .flat_map(|w| [w.x_m as f32, w.y_m as f32, w.heading_rad as f32])
            .collect()
    }
}

/// Why a forecast's expert trajectory can never be had (its gradient message is then
/// `NO_GRADIENT`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NoExpert {
    /// A needed sweep lies after the sweep flagged END_OF_LOG.
    PastEndOfLog {
        /// The sweep needed.
        needed: u64,
        /// The END_OF_LOG sweep.
        last: u64,
    },
    /// A needed sweep is missing although a later one is held, or the END_OF_LOG sweep has
    /// been seen (sweeps arrive in increasing id): a gap in the log, a dropped sample, a pose
    /// refused as non-finite, or a pose evicted from the history.
    Gap {
        /// The sweep needed.
        needed: u64,
    },
    /// A needed sweep's sensor time is more than half a sweep period off its horizon (the log
    /// skipped sweeps without a gap in the ids).
    TimeMismatch {
        /// The sweep.
        sweep_id: u64,
        /// Its time after the present sweep, ns.
        after_ns: i64,
        /// The horizon's, ns.
        horizon_ns: i64,
    },
}

/// The expert trajectory of a forecast, as far as the pose history tells.
#[derive(Debug, Clone, PartialEq)]
pub enum Expert {
    /// Every pose is there: one waypoint per horizon in the present sensor frame.
    Ready(Trajectory),
    /// Sweep `needed` (the first missing one) has not come yet; it still may.
    Waiting {
        /// The first sweep missing.
        needed: u64,
    },
    /// The poses will never all be there.
    Impossible(NoExpert),
}

/// The max-margin loss of one forecast (what [`Scorer::grad_cost`] returns besides the dense
/// gradient).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlanLoss {
    /// `max_k Σ_t relu(C_e[t] - C_k[t] + |w_k[t] - w_e[t]|₂)` (≥ 0).
    pub loss: f64,
    /// The maximising candidate (lowest index among ties).
    pub argmax: usize,
    /// Horizons whose term is positive (each puts +1 at the expert's cell and -1 at the
    /// maximiser's, through the clamp).
    pub violated: usize,
}

/// The cost source of a plan or a loss: both heads, the residual alone (IL), or the
/// residual and the dilated logits read under the footprint (`dilated` and `reach` are used
/// by [`PlanCost::Footprint`] only).
fn cost_source<'a>(
    cost: PlanCost,
    residual: &'a [f32],
    logits: &'a [f32],
    dilated: &'a [f32],
    reach: &'a FootprintReach,
) -> CostSource<'a> {
    match cost {
        PlanCost::Heads => CostSource::Heads { residual, logits },
        PlanCost::Residual => CostSource::Residual(residual),
        PlanCost::Footprint => CostSource::Footprint {
            residual,
            dilated,
            reach,
        },
    }
}

#[derive(Debug, Clone, Copy)]
struct PoseSample {
    sensor_time_ns: i64,
    world_from_sensor: Pose,
}

/// The trajectory scorer: keeps the recent sweep poses, estimates the ego state at a
/// forecast's present sweep, draws candidates, scores them on the forecast's heads (channel 0
/// occupancy logits, channel 1 residual cost) and returns the argmin (ties to the lowest index,
/// NaN never chosen).
///
/// Frame: every waypoint, candidate and plan is in occ-plan's reference frame, the sensor frame
/// of the forecast's present sweep (x right, y forward, z up; heading 0 = facing +y, positive =
/// left). The forecast's `grid_from_sensor` maps this frame to its cells.
#[derive(Debug)]
pub struct Scorer {
    grid: Grid,
    stamps_s: Vec<f64>,
    source: CandidateSource,
    sampler: Sampler,
    seed: u64,
    poses: BTreeMap<u64, PoseSample>,
    pose_history: usize,
    end_of_log: Option<u64>,
    candidates: Candidates,
    scores: Vec<f64>,
    cost: PlanCost,
    prior_weight_per_m: f64,
    prior_model: PriorModel,
    prior: Trajectory,
    /// The footprint's reading on the grid (used by [`PlanCost::Footprint`]).
    reach: FootprintReach,
    /// The last frame's dilated logits and the dilation's scratch ([`PlanCost::Footprint`]).
    dilated: Vec<f32>,
    dilate_scratch: Vec<f32>,
}

impl Scorer {
    /// A scorer over `grid`. A bank must have the grid's horizons as its stamps and at least one
    /// bucket that can serve queries; a sampler count must be at least 1; the pose history at
    /// least [`EGO_POSES`].
    pub fn new(grid: Grid, config: ScorerConfig) -> Result<Self, ScorerError> {
        let stamps_s = horizon_stamps_s(&grid);
        if config.pose_history < EGO_POSES {
            return Err(ScorerError::Config {
                field: "pose history",
                reason: format!("{} poses, at least {EGO_POSES} needed", config.pose_history),
            });
        }
        match &config.candidates {
            CandidateSource::Sampler { count: 0 } => {
                return Err(ScorerError::Config {
                    field: "--candidates",
                    reason: "must be at least 1".into(),
                });
            }
            CandidateSource::Sampler { .. } => {}
            CandidateSource::Bank(bank) => {
                let bank_stamps = &bank.config.stamps_s;
                let same = bank_stamps.len() == stamps_s.len()
                    && bank_stamps
                        .iter()
                        .zip(&stamps_s)
                        .all(|(a, b)| (a - b).abs() < 1e-9);
                if !same {
                    return Err(ScorerError::Config {
                        field: "--bank",
                        reason: format!(
                            "the bank's stamps {bank_stamps:?} s are not the grid's horizons {stamps_s:?} s"
                        ),
                    });
                }
                if bank.config.per_query == 0 {
                    return Err(ScorerError::Config {
                        field: "--bank",
                        reason: "per_query is 0".into(),
                    });
                }
                // Some bucket must serve queries (any ego state finds the same set of buckets).
                bank.nearest_bucket(&EgoState::default())
                    .map_err(|e| ScorerError::Config {
                        field: "--bank",
                        reason: e.to_string(),
                    })?;
            }
        }
        if !(config.prior_weight_per_m.is_finite() && config.prior_weight_per_m >= 0.0) {
            return Err(ScorerError::Config {
                field: "--prior-weight",
                reason: format!("{} must be finite and >= 0", config.prior_weight_per_m),
            });
        }
        let capacity = match &config.candidates {
            CandidateSource::Sampler { count } => *count,
            CandidateSource::Bank(bank) => bank.config.per_query,
        };
        let reach = FootprintReach::new(&grid, &Footprint::of_grid(&grid))?;
        Ok(Self {
            grid,
            candidates: Candidates::with_capacity(stamps_s.clone(), capacity),
            stamps_s,
            source: config.candidates,
            sampler: Sampler::new(SamplerConfig {
                prior_model: config.prior_model,
                ..SamplerConfig::default()
            })?,
            seed: config.seed,
            poses: BTreeMap::new(),
            pose_history: config.pose_history,
            end_of_log: None,
            scores: Vec::with_capacity(capacity),
            cost: config.cost,
            prior_weight_per_m: config.prior_weight_per_m,
            prior_model: config.prior_model,
            prior: Vec::new(),
            reach,
            dilated: Vec::new(),
            dilate_scratch: Vec::new(),
        })
    }

    /// The grid.
    pub fn grid(&self) -> &Grid {
        &self.grid
    }

    /// Horizons `T_out` (waypoints per plan).
    pub fn horizons(&self) -> usize {
        self.stamps_s.len()
    }

    /// Values of a forecast, `2 * T_out * L * W`.
    pub fn forecast_len(&self) -> usize {
        2 * self.head_len()
    }

    /// Values of a plan, `T_out * 3`.
    pub fn plan_len(&self) -> usize {
        self.horizons() * PLAN_VALUES
    }

    fn head_len(&self) -> usize {
        self.grid.horizons() * self.grid.length * self.grid.width
    }

    /// Poses held.
    pub fn poses(&self) -> usize {
        self.poses.len()
    }

    /// Poses kept at most ([`ScorerConfig::pose_history`]).
    pub fn pose_history(&self) -> usize {
        self.pose_history
    }

    /// Whether the pose of sweep `sweep_id` is held.
    pub fn has_pose(&self, sweep_id: u64) -> bool {
        self.poses.contains_key(&sweep_id)
    }

    /// The newest sweep id whose pose is held.
    pub fn newest_pose(&self) -> Option<u64> {
        self.poses.last_key_value().map(|(&id, _)| id)
    }

    /// The candidates of the last [`Scorer::plan`] (the set the plan was chosen from; the
    /// loss of that forecast is taken over the same set).
    pub fn candidates(&self) -> &Candidates {
        &self.candidates
    }

    /// The prior trajectory of the last [`Scorer::plan`] (empty before the first).
    pub fn prior(&self) -> &[Waypoint] {
        &self.prior
    }

    /// Notes that sweep `sweep_id` is the last of the log (it carried `END_OF_LOG`): no later
    /// sweep will come, so a forecast needing one has no expert ([`NoExpert::PastEndOfLog`]).
    /// Forgotten when the history is cleared (a restarted source).
    pub fn set_end_of_log(&mut self, sweep_id: u64) {
        self.end_of_log = Some(sweep_id);
    }

    /// Adds the pose of a sweep (`world_from_sensor` at `sensor_time_ns`). Sweeps arrive in
    /// increasing id on one edge; a lower id than the newest held means the source restarted,
    /// and the history (and the end-of-log mark) is cleared first. The same id again replaces
    /// its pose. Only the last [`ScorerConfig::pose_history`] poses are kept. A non-finite pose
    /// is refused and not kept.
    pub fn push_pose(
        &mut self,
        sweep_id: u64,
        sensor_time_ns: i64,
        world_from_sensor: Pose,
    ) -> Result<(), ScorerError> {
        let finite = world_from_sensor
            .translation
            .vector
            .iter()
            .chain(world_from_sensor.rotation.coords.iter())
            .all(|v| v.is_finite());
        if !finite {
            return Err(ScorerError::NonFinitePose { sweep_id });
        }
        if self
            .poses
            .last_key_value()
            .is_some_and(|(&newest, _)| sweep_id < newest)
        {
            tracing::debug!(sweep_id, "sweep id went back: pose history cleared");
            self.poses.clear();
            self.end_of_log = None;
        }
        self.poses.insert(
            sweep_id,
            PoseSample {
                sensor_time_ns,
                world_from_sensor,
            },
        );
        while self.poses.len() > self.pose_history {
            self.poses.pop_first();
        }
        Ok(())
    }

    /// The ego state at sweep `sweep_id`, from its pose and up to two poses before it.
    ///
    /// The present is the pose of `sweep_id`; when it is missing, the latest held pose before
    /// it (or, when every held pose is newer, the latest held), flagged
    /// [`EgoEstimate::present_pose_missing`]. Earlier poses are taken backwards from it while
    /// their sensor times decrease strictly and lie within [`MAX_POSE_SPAN_NS`] of the present.
    /// With two or three poses, [`ego_state_from_poses`]; with fewer (the first sweep), the
    /// fallback [`EgoSource::Stationary`]: speed 0 and curvature 0, so the sampler still draws
    /// its spread of speeds (half the candidates are uniform in [0, 15) m/s) and only the
    /// prior and the keep-the-current-speed candidates start at rest.
    pub fn ego_state(&self, sweep_id: u64) -> EgoEstimate {
        let present_pose_missing = !self.poses.contains_key(&sweep_id);
        let mut before = self.poses.range(..=sweep_id).rev().peekable();
        let walk: Box<dyn Iterator<Item = (&u64, &PoseSample)>> = if before.peek().is_some() {
            Box::new(before)
        } else {
            Box::new(self.poses.iter().rev())
        };
        let mut chain: Vec<(i64, Pose)> = Vec::with_capacity(EGO_POSES);
        for (_, p) in walk {
            match chain.last() {
                None => chain.push((p.sensor_time_ns, p.world_from_sensor)),
                Some(&(later_ns, _)) => {
                    let present_ns = chain.first().map_or(later_ns, |c| c.0);
                    if p.sensor_time_ns >= later_ns
                        || present_ns.saturating_sub(p.sensor_time_ns) > MAX_POSE_SPAN_NS
                    {
                        break;
                    }
                    chain.push((p.sensor_time_ns, p.world_from_sensor));
                }
            }
            if chain.len() == EGO_POSES {
                break;
            }
        }
        chain.reverse();
        let stationary = EgoEstimate {
            state: EgoState::default(),
            source: EgoSource::Stationary,
            present_pose_missing,
        };
        if chain.len() < 2 {
            return stationary;
        }
        match ego_state_from_poses(&chain) {
            Ok(state) => EgoEstimate {
                state,
                source: EgoSource::Poses { poses: chain.len() },
                present_pose_missing,
            },
            Err(e) => {
                // Unreachable with the checks above (finite poses, increasing times).
                tracing::debug!(sweep_id, error = %e, "ego state fallback: stationary");
                stationary
            }
        }
    }

    /// Plans sweep `sweep_id` on `forecast`, `[2, T_out, L, W]` f32 of the scorer's grid
    /// (channel 0 occupancy logits, channel 1 residual cost).
    ///
    /// A NaN cell makes every candidate through it NaN, and those are never chosen
    /// ([`PlanOut::nan_candidates`] counts them); when all are NaN the plan is refused with
    /// [`PlanError::NoFiniteCost`]. Infinite logits are fine (σ saturates); infinite residuals
    /// are clamped to ±1000.
    pub fn plan(&mut self, forecast: &[f32], sweep_id: u64) -> Result<PlanOut, ScorerError> {
        let cells = self.head_len();
        if forecast.len() != 2 * cells {
            return Err(ScorerError::ForecastLength {
                expected: 2 * cells,
                got: forecast.len(),
                horizons: self.grid.horizons(),
                length: self.grid.length,
                width: self.grid.width,
            });
        }
        let (logits, residual) = forecast.split_at(cells);
        let ego = self.ego_state(sweep_id);
        let seed = frame_seed(self.seed, sweep_id);
        match &self.source {
            CandidateSource::Sampler { count } => self.sampler.sample_into(
                &ego.state,
                *count,
                seed,
                &self.stamps_s,
                &mut self.candidates,
            )?,
            CandidateSource::Bank(bank) => self.candidates = bank.candidates(&ego.state, seed)?,
        }
        self.prior = prior_trajectory(self.prior_model, &ego.state, &self.stamps_s);
        let prior = Prior {
            reference: &self.prior,
            weight_per_m: self.prior_weight_per_m,
        };
        if self.cost == PlanCost::Footprint {
            let dims = CostDims::of(&self.grid);
            self.reach
                .dilate(&dims, logits, &mut self.dilate_scratch, &mut self.dilated)?;
        }
        let costs = cost_source(self.cost, residual, logits, &self.dilated, &self.reach);
        let best = occ_plan::plan(
            &self.grid,
            costs,
            &self.candidates,
            Some(prior),
            &mut self.scores,
        )?;
        let waypoints = self
            .candidates
            .get(best.index)
            .map(<[_]>::to_vec)
            .ok_or(PlanError::NoCandidates)?;
        Ok(PlanOut {
            sweep_id,
            waypoints,
            index: best.index,
            cost: best.cost,
            prior: self.prior.clone(),
            candidates: self.candidates.len(),
            nan_candidates: self.scores.iter().filter(|c| c.is_nan()).count(),
            ego,
        })
    }

    /// The first horizon at which `expert` lies off the grid, if any: such a frame has no
    /// loss (its cost would be read from clamped border cells).
    pub fn expert_off_grid(&self, expert: &[Waypoint]) -> Option<usize> {
        let dims = CostDims::of(&self.grid);
        expert
            .iter()
            .position(|w| dims.cell_in_grid(w.x_m, w.y_m).is_none())
    }

    /// The expert trajectory of the forecast at present sweep `sweep_id`: the ego's logged
    /// poses at the horizons (sweeps `sweep_id + grid.horizon_sweeps()[t]`, up to 3 s ahead)
    /// expressed in the present sensor frame ([`expert_trajectory`]: x right, y forward, heading
    /// 0 facing +y), one waypoint per horizon, the first the origin.
    ///
    /// [`Expert::Waiting`] while a needed sweep has not come and still may;
    /// [`Expert::Impossible`] when it never will: past the END_OF_LOG sweep, missing while a
    /// later sweep is held or after END_OF_LOG (a gap), or at a sensor time more than half a
    /// sweep period off its horizon.
    pub fn expert(&self, sweep_id: u64) -> Expert {
        let config = self.grid.config();
        let half_period_ns = i64::try_from(config.sweep_period_ms)
            .unwrap_or(i64::MAX / 1_000_000)
            .saturating_mul(500_000);
        let newest = self.newest_pose();
        // index 0: the present (reference) pose; 1..: the horizons'
        let mut table: Vec<Pose> = Vec::with_capacity(self.grid.horizons() + 1);
        let mut present_ns = 0i64;
        let offsets = std::iter::once((0usize, 0u64)).chain(
            self.grid
                .horizon_sweeps()
                .into_iter()
                .zip(config.horizons_ms.iter().copied()),
        );
        for (i, (ahead, horizon_ms)) in offsets.enumerate() {
            let Some(needed) = sweep_id.checked_add(ahead as u64) else {
                return Expert::Impossible(NoExpert::Gap { needed: u64::MAX });
            };
            let Some(pose) = self.poses.get(&needed) else {
                let reason = match self.end_of_log {
                    Some(last) if needed > last => NoExpert::PastEndOfLog { needed, last },
                    Some(_) => NoExpert::Gap { needed },
                    None if newest.is_some_and(|n| n > needed) => NoExpert::Gap { needed },
                    None => return Expert::Waiting { needed },
                };
                return Expert::Impossible(reason);
            };
            if i == 0 {
                present_ns = pose.sensor_time_ns;
            } else {
                let after_ns = pose.sensor_time_ns.saturating_sub(present_ns);
                let horizon_ns = i64::try_from(horizon_ms)
                    .unwrap_or(i64::MAX / 1_000_000)
                    .saturating_mul(1_000_000);
                if after_ns.abs_diff(horizon_ns) > half_period_ns.unsigned_abs() {
                    return Expert::Impossible(NoExpert::TimeMismatch {
                        sweep_id: needed,
                        after_ns,
                        horizon_ns,
                    });
                }
            }
            table.push(pose.world_from_sensor);
        }
        let at = |i: i64| usize::try_from(i).ok().and_then(|i| table.get(i).copied());
        let horizons: Vec<i64> = (1..table.len() as i64).collect();
        match expert_trajectory(at, 0, &horizons) {
            Ok(trajectory) => Expert::Ready(trajectory),
            // unreachable: every pose is held and finite (push_pose refuses others)
            Err(e) => {
                tracing::debug!(sweep_id, error = %e, "expert trajectory refused");
                Expert::Impossible(NoExpert::Gap { needed: sweep_id })
            }
        }
    }

    /// The max-margin loss of a forecast (ALGORITHMS.md §6) and its gradient with respect to
    /// the residual-cost head, written densely into `grad_residual` (`[T_out, L, W]`, zeroed
    /// first).
    ///
    /// `forecast` is `[2, T_out, L, W]` (channel 0 occupancy logits, channel 1 residual),
    /// `candidates` the set the frame's plan was chosen from ([`Scorer::candidates`] right after
    /// [`Scorer::plan`]), `prior` that plan's [`PlanOut::prior`] (the loss adds the same
    /// prior as the planner), `expert` the frame's [`Scorer::expert`] trajectory. The loss is
    /// `max_k Σ_t relu(C_e[t] - C_k[t] + m_k[t])` on the cost map `c = clamp(residual + 200
    /// σ(logit), ±1000)` with the **L2 margin** `m_k[t] = |w_k[t] - w_e[t]|₂`
    /// ([`Margin::L2`]): the scorer has no observed future freespace, so the freespace-guided
    /// margin of the paper is not available here. The cost map reads the forecast's occupancy
    /// logits (the paper's training reads the raymaxed freespace logits, which the critic
    /// holds, not the scorer). For IL ([`PlanCost::Residual`]) the cost is the clamped
    /// residual alone; with [`PlanCost::Footprint`] the occupancy is read under the footprint,
    /// as the plan reads it. One sample, no batch mean: scale 1.
    ///
    /// The gradient: per horizon whose term of the maximiser is positive, `+dc/dr` at the
    /// expert's cell and `-dc/dr` at the maximiser's (`dc/dr` = 1 inside the clamp, 0 outside;
    /// equal cells cancel); 0 elsewhere, and at a relu kink. The loss also depends on the
    /// occupancy logits through σ, but only `d/d residual` is computed: the occupancy head
    /// takes its gradient from the critic.
    ///
    /// A NaN or infinite cost at the expert's or the maximiser's cells is refused
    /// ([`ScorerError::NonFiniteLoss`]), and so is an expert that leaves the grid
    /// ([`ScorerError::ExpertOffGrid`]).
    pub fn grad_cost(
        &self,
        forecast: &[f32],
        candidates: &Candidates,
        prior: &[Waypoint],
        expert: &[Waypoint],
        grad_residual: &mut [f32],
    ) -> Result<PlanLoss, ScorerError> {
        let cells = self.head_len();
        if forecast.len() != 2 * cells {
            return Err(ScorerError::ForecastLength {
                expected: 2 * cells,
                got: forecast.len(),
                horizons: self.grid.horizons(),
                length: self.grid.length,
                width: self.grid.width,
            });
        }
        if grad_residual.len() != cells {
            return Err(ScorerError::GradLength {
                expected: cells,
                got: grad_residual.len(),
            });
        }
        if let Some(horizon) = self.expert_off_grid(expert) {
            return Err(ScorerError::ExpertOffGrid { horizon });
        }
        let (logits, residual) = forecast.split_at(cells);
        let dims = CostDims::of(&self.grid);
        let mut dilated = Vec::new();
        if self.cost == PlanCost::Footprint {
            self.reach
                .dilate(&dims, logits, &mut Vec::new(), &mut dilated)?;
        }
        let costs = cost_source(self.cost, residual, logits, &dilated, &self.reach);
        let prior = Prior {
            reference: prior,
            weight_per_m: self.prior_weight_per_m,
        };
        let loss = max_margin_loss(
            &self.grid,
            costs,
            expert,
            candidates,
            Margin::L2,
            Some(prior),
        )?;
        let maximiser = candidates.get(loss.argmax).ok_or(PlanError::NoCandidates)?;
        let waypoints_used = [("expert", expert, 1.0f32), ("candidate", maximiser, -1.0)];
        for (what, wps, _) in waypoints_used {
            for (t, w) in wps.iter().enumerate() {
                if !costs.at_waypoint(&dims, t, w).is_finite() {
                    return Err(ScorerError::NonFiniteLoss {
                        what,
                        index: dims.waypoint_index(t, w),
                        loss: loss.loss,
                    });
                }
            }
        }
        // Per violated horizon: +1 at the expert's cell and -1 at the maximiser's, through
        // the clamp (`MaxMarginLoss::grad_costs_sparse`, read per waypoint).
        grad_residual.fill(0.0);
        for (_, wps, sign) in waypoints_used {
            for (t, w) in wps.iter().enumerate() {
                if loss.terms.get(t).is_some_and(|&term| term > 0.0)
                    && let Some(out) = grad_residual.get_mut(dims.waypoint_index(t, w))
                {
                    *out += sign * costs.residual_grad_at(&dims, t, w);
                }
            }
        }
        Ok(PlanLoss {
            loss: loss.loss,
            argmax: loss.argmax,
            violated: loss.terms.iter().filter(|&&t| t > 0.0).count(),
        })
    }
}
