//! The recorder as a stage process: forecasts (primary), freespace, plans and metrics in, one
//! MCAP recording out ([`RecordingWriter`]).
//!
//! Order of work in a step: drain the secondary inputs without blocking, wait (bounded) for a
//! forecast, drain the secondaries again, then record the forecast. So no edge queue holds more
//! than one unread sample in lock-step replay, and the runtime's lineage stamp (from the
//! forecast, the first input registered) gives lock-step ingest its credit.
//!
//! Each input is written in its own arrival order, which is sweep order on every topic (one
//! publisher per edge); messages of different topics may interleave differently from run to
//! run, so two lock-step replays agree message by message *per topic* (apart from
//! `/occ/latency`), not byte for byte as files.
//!
//! End: after a forecast flagged `END_OF_LOG`, the recorder keeps draining until it has also
//! seen `END_OF_LOG` on the plan and the metrics inputs (the critic's run summary), then returns
//! `Step::Done`; `stop` drains once more and finalizes the file. A stop request (SIGTERM) also
//! ends in `stop`, so the file is always finalized. `--end-grace-ms` bounds the wait for the
//! plan's and metrics' end markers (host-monotonic time; it decides when to stop, never what is
//! recorded).
//!
//! Killed (SIGKILL), the recorder leaves its file cut: no summary and no end, its chunks up
//! to the cut whole (`occ recover` copies them into a complete file). A restart
//! (`--resume-after-sweep`) moves that file aside (`<out>.cut`) and copies its readable part
//! into the new recording first ([`RecordingWriter::continue_from`]), then removes it, and says
//! at WARN what was copied: the run's recording then misses only what the killed process had
//! not yet written out. A message on a secondary input that is not newer (by sweep id) than
//! the last one recorded on it is a repeat from a restarted producer: skipped and counted as
//! discarded.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Duration;

use occ_geom::{Grid, Profile};
use occ_graph::MessageType;
use occ_msg::{DType, FrameFlags, FrameHeader, SweepHeader, TensorHeader};
use occ_stage::edges::{
    DEFAULT_EDGE_SUBSCRIBERS, DEFAULT_QUEUE_DEPTH, grid_edge_spec, sweep_spec_depth,
};
use occ_stage::{InputId, Stage, StageContext, StageError, Step};
use occ_transport::{Received, ServiceSpec, Subscriber};

use crate::proto::PlanLatency;
use crate::writer::{
    DEFAULT_COST_EVERY, DEFAULT_FRAME, GraphRecord, RecorderError, RecordingOptions,
    RecordingWriter,
};

/// The longest a step waits for input (it also never waits past the next heartbeat).
const MAX_WAIT: Duration = Duration::from_millis(100);
/// Samples taken from one secondary queue per drain (a queue holds two).
const DRAIN_MAX: usize = 8;
/// Forecast latencies kept for plans that have not arrived yet.
const LATENCY_WINDOW: usize = 64;

/// The recorder stage's own arguments.
#[derive(Debug, Clone, clap::Args)]
pub struct RecorderArgs {
    /// The recording to write (its folder is created).
    #[arg(long)]
    pub out: PathBuf,
    /// What becomes of a recording already at `--out` when the recorder starts: `keep`
    /// it under the first free name `<stem>.<n>.<ext>` (said at WARN), or `replace` it (a
    /// command that writes the same recording run after run, as `occ train`'s latest run).
    #[arg(long, value_enum, default_value_t = Existing::Keep)]
    pub existing: Existing,
    /// The graph file, stored whole in the recording's `occ.graph` metadata; its grid is the
    /// recording's grid unless --profile is given (and then they must agree).
    #[arg(long)]
    pub graph_file: Option<PathBuf>,
    /// Grid profile: cpu, cpu_ahead or reference (default: the graph file's grid, else cpu).
    #[arg(long)]
    pub profile: Option<String>,
    /// The vehicle's footprint, `x_min_m,x_max_m,y_min_m,y_max_m`, in place of the profile's
    /// ego box (the graph file's `[graph] ego_box`).
    #[arg(long, allow_hyphen_values = true)]
    pub ego_box: Option<occ_geom::EgoBox>,
    /// The forecast service (primary input).
    #[arg(long, default_value = "forecast")]
    pub forecast: String,
    /// The freespace service; "" records none.
    #[arg(long, default_value = "freespace")]
    pub freespace: String,
    /// The plan service; "" records none.
    #[arg(long, default_value = "plan")]
    pub plan: String,
    /// The metrics service; "" records none.
    #[arg(long, default_value = "metrics")]
    pub metrics: String,
    /// The sweep service, whose points go to the live view (`/occ/points`, never to the
    /// recording); "" (the default) takes none. A graph gives it by listing a sweep input.
    #[arg(long, default_value = "")]
    pub sweep: String,
    /// Rows of the sweep payload (as the graph's `max_points`), with `--sweep`.
    #[arg(long, default_value_t = occ_graph::DEFAULT_MAX_POINTS as usize)]
    pub max_points: usize,
    /// Frame id of every recorded message (the sensor frame).
    #[arg(long, default_value = DEFAULT_FRAME)]
    pub frame: String,
    /// Subscribers each service admits (must agree with the other endpoints).
    #[arg(long, default_value_t = DEFAULT_EDGE_SUBSCRIBERS)]
    pub subscribers: usize,
    /// Queue depth of each service (the supervisor passes `lead + 2` in train mode).
    #[arg(long, default_value_t = DEFAULT_QUEUE_DEPTH)]
    pub queue_depth: usize,
    /// After the forecasts' END_OF_LOG, how long to wait for the plans' and metrics' end
    /// markers before finishing anyway, in milliseconds; 0 waits until stopped.
    #[arg(long, default_value_t = 30_000)]
    pub end_grace_ms: u64,
    /// Occupancy and freespace grids of every N-th sweep (sweep_id % N == 0); 0 writes none,
    /// 1 all. Plans, metrics and latency are always written.
    #[arg(long, value_name = "N", default_value_t = 1)]
    pub grids_every: u64,
    /// Residual-cost grids of every N-th sweep (sweep_id % N == 0); 0 writes none, 1 all.
    #[arg(long, value_name = "N", default_value_t = DEFAULT_COST_EVERY)]
    pub cost_every: u64,
    /// Stream every recorded message to a Foxglove WebSocket server at this address too
    /// (the live view; open `ws://ADDR` in Foxglove).
    #[arg(long, value_name = "ADDR")]
    pub live: Option<std::net::SocketAddr>,
}

impl RecorderArgs {
    /// Arguments with every default, writing to `out`.
    pub fn new(out: impl Into<PathBuf>) -> Self {
        Self {
            out: out.into(),
            existing: Existing::Keep,
            graph_file: None,
            profile: None,
            ego_box: None,
            forecast: MessageType::Forecast.name().to_string(),
            freespace: MessageType::Freespace.name().to_string(),
            plan: MessageType::Plan.name().to_string(),
            metrics: MessageType::Metrics.name().to_string(),
            sweep: String::new(),
            max_points: occ_graph::DEFAULT_MAX_POINTS as usize,
            frame: DEFAULT_FRAME.to_string(),
            subscribers: DEFAULT_EDGE_SUBSCRIBERS,
            queue_depth: DEFAULT_QUEUE_DEPTH,
            end_grace_ms: 30_000,
            grids_every: 1,
            cost_every: DEFAULT_COST_EVERY,
            live: None,
        }
    }

    /// The writer's options from `--grids-every` and `--cost-every`.
    pub fn recording_options(&self) -> RecordingOptions {
        RecordingOptions {
            grids_every: self.grids_every,
            cost_every: self.cost_every,
            ..RecordingOptions::DEFAULT
        }
    }
}

/// The service of a graph edge carrying `message` on `grid` with two-deep queues, as
/// every producer builds it ([`grid_edge_spec`]).
pub fn edge_spec(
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

/// Host-monotonic latency from ingest to publish of a frame, ms; NaN without both stamps.
fn ingest_to_publish_ms(frame: &FrameHeader) -> f64 {
    if frame.ingest_mono_ns > 0 && frame.publish_mono_ns > 0 {
        frame.publish_mono_ns.saturating_sub(frame.ingest_mono_ns) as f64 / 1e6
    } else {
        f64::NAN
    }
}

/// The payload as f32, or a refused input (another dtype, a misaligned payload).
fn f32_values<'a>(
    sample: &'a Received<TensorHeader>,
    topic: &'static str,
) -> Result<&'a [f32], RecorderError> {
    sample.payload_f32().map_err(|e| RecorderError::BadInput {
        topic,
        sweep_id: sample.header().frame.sweep_id,
        reason: e.to_string(),
    })
}

/// Joins each plan with the forecast of the same sweep into a [`PlanLatency`], whichever of
/// the two the recorder reads first.
#[derive(Debug, Default)]
pub struct LatencyJoin {
    /// sweep_id -> sweep-to-forecast ms of forecasts whose plan has not come yet.
    forecasts: BTreeMap<u64, f64>,
    /// sweep_id -> (sensor time, sweep-to-plan ms) of plans whose forecast has not come yet.
    plans: BTreeMap<u64, (i64, f64)>,
    /// The newest forecast's sweep.
    newest_forecast: Option<u64>,
}

impl LatencyJoin {
    /// A forecast was read: completes a waiting plan of its sweep, and gives up (NaN) on older
    /// waiting plans, whose forecasts cannot come any more (a publisher sends in order).
    pub fn forecast(&mut self, frame: &FrameHeader) -> Vec<PlanLatency> {
        let sweep = frame.sweep_id;
        let forecast_ms = ingest_to_publish_ms(frame);
        self.newest_forecast = Some(self.newest_forecast.map_or(sweep, |n| n.max(sweep)));
        let later = self.plans.split_off(&sweep.saturating_add(1));
        let done = std::mem::replace(&mut self.plans, later);
        let mut out = Vec::with_capacity(done.len());
        let mut matched = false;
        for (sweep_id, (sensor_time_ns, plan_ms)) in done {
            let f = if sweep_id == sweep {
                matched = true;
                forecast_ms
            } else {
                f64::NAN
            };
            out.push(PlanLatency {
                sweep_id,
                sensor_time_ns,
                sweep_to_plan_ms: plan_ms,
                sweep_to_forecast_ms: f,
            });
        }
        if !matched {
            self.forecasts.insert(sweep, forecast_ms);
            while self.forecasts.len() > LATENCY_WINDOW {
                self.forecasts.pop_first();
            }
        }
        out
    }

    /// A plan was read: its latency now if its forecast was seen (or can no longer come),
    /// else `None` until [`Self::forecast`] or [`Self::flush`].
    pub fn plan(&mut self, frame: &FrameHeader) -> Option<PlanLatency> {
        let sweep = frame.sweep_id;
        let plan_ms = ingest_to_publish_ms(frame);
        let forecast_ms = match self.forecasts.remove(&sweep) {
            Some(ms) => Some(ms),
            None if self.newest_forecast.is_some_and(|n| n >= sweep) => Some(f64::NAN),
            None => None,
        };
        // forecasts older than this plan will not be matched any more
        self.forecasts = self.forecasts.split_off(&sweep);
        match forecast_ms {
            Some(f) => Some(PlanLatency {
                sweep_id: sweep,
                sensor_time_ns: frame.sensor_time_ns,
                sweep_to_plan_ms: plan_ms,
                sweep_to_forecast_ms: f,
            }),
            None => {
                self.plans.insert(sweep, (frame.sensor_time_ns, plan_ms));
                None
            }
        }
    }

    /// Every plan still waiting, with NaN for the forecast.
    pub fn flush(&mut self) -> Vec<PlanLatency> {
        std::mem::take(&mut self.plans)
            .into_iter()
            .map(|(sweep_id, (sensor_time_ns, plan_ms))| PlanLatency {
                sweep_id,
                sensor_time_ns,
                sweep_to_plan_ms: plan_ms,
                sweep_to_forecast_ms: f64::NAN,
            })
            .collect()
    }
}

/// Which secondary input.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Kind {
    Freespace,
    Plan,
    Metrics,
}

impl Kind {
    fn name(self) -> &'static str {
        match self {
            Self::Freespace => "freespace",
            Self::Plan => "plan",
            Self::Metrics => "metrics",
        }
    }

    /// Whether the recorder waits for this input's END_OF_LOG before it is done.
    fn awaits_end(self) -> bool {
        matches!(self, Self::Plan | Self::Metrics)
    }
}

#[derive(Debug)]
struct Input {
    kind: Kind,
    subscriber: Subscriber<TensorHeader>,
    id: InputId,
    ended: bool,
    skipped: u64,
    /// The newest sweep id recorded on this input: every producer sends its messages in
    /// increasing sweep id order, so one at or below it is a repeat from a restarted
    /// producer (the critic's last evaluation, sent again when it was killed before it
    /// saved its state), skipped and counted as discarded.
    newest: Option<u64>,
}

/// The recorder stage.
#[derive(Debug)]
pub struct RecorderStage {
    writer: Option<RecordingWriter>,
    forecast: Subscriber<TensorHeader>,
    forecast_id: InputId,
    forecasts_skipped: u64,
    inputs: Vec<Input>,
    latency: LatencyJoin,
    freespace: Vec<i8>,
    forecast_ended_mono_ns: Option<i64>,
    end_grace_ns: i64,
    /// `--sweep`: the points for the live view.
    sweeps: Option<(Subscriber<SweepHeader>, InputId)>,
}

/// The recording's grid: `--profile`, else the graph file's grid, else cpu; both given must
/// agree. Returns the grid and the graph file's record.
fn resolve(args: &RecorderArgs, graph_hash: &str) -> Result<(Grid, GraphRecord), StageError> {
    let profile = args
        .profile
        .as_deref()
        .map(|name| Profile::from_name(name).map_err(|e| StageError::config("--profile", e)))
        .transpose()?;
    let mut record = GraphRecord {
        hash: graph_hash.to_string(),
        ..GraphRecord::default()
    };
    let graph_grid = match &args.graph_file {
        Some(path) => {
            let text = std::fs::read_to_string(path).map_err(|e| {
                StageError::config(
                    "--graph-file",
                    format!("cannot read {}: {e}", path.display()),
                )
            })?;
            let graph =
                occ_graph::parse(path, &text).map_err(|e| StageError::config("--graph-file", e))?;
            record.file = path.display().to_string();
            record.text = text;
            Some(graph.grid().clone())
        }
        None => {
            tracing::warn!("no --graph-file: the recording's occ.graph metadata has no graph text");
            None
        }
    };
    let profile_grid = |p: Profile| -> Result<Grid, StageError> {
        occ_stage::edges::stage_grid(p.name(), args.ego_box)
    };
    let grid = match (profile, graph_grid) {
        (Some(p), Some(g)) => {
            let grid = profile_grid(p)?;
            if grid != g {
                return Err(StageError::config(
                    "--profile",
                    format!("{} differs from the grid of the graph file", p.name()),
                ));
            }
            grid
        }
        (Some(p), None) => profile_grid(p)?,
        (None, Some(g)) => g,
        (None, None) => Grid::profile(Profile::Cpu),
    };
    Ok((grid, record))
}

impl RecorderStage {
    fn writer(&mut self) -> Result<&mut RecordingWriter, StageError> {
        self.writer
            .as_mut()
            .ok_or_else(|| StageError::runtime("recording", "the recording is already finished"))
    }

    /// A refused input is a counted skip; a failure of the recording ends the stage.
    fn outcome(result: Result<(), RecorderError>, skipped: &mut u64) -> Result<bool, StageError> {
        match result {
            Ok(()) => Ok(true),
            Err(e) if e.is_bad_input() => {
                *skipped += 1;
                tracing::warn!(error = %e, "input skipped");
                Ok(false)
            }
            Err(e) => Err(StageError::runtime("recording", e)),
        }
    }

    fn write_latencies(&mut self, latencies: Vec<PlanLatency>) -> Result<(), StageError> {
        for l in latencies {
            let result = self.writer()?.write_latency(&l);
            let mut skipped = 0;
            Self::outcome(result, &mut skipped)?;
        }
        Ok(())
    }

    fn record_secondary(
        &mut self,
        ctx: &mut StageContext,
        k: usize,
        sample: &Received<TensorHeader>,
    ) -> Result<(), StageError> {
        let header = *sample.header();
        let kind = self.inputs[k].kind;
        let id = header.frame.sweep_id;
        if self.inputs[k].newest.is_some_and(|newest| id <= newest) {
            tracing::info!(
                input = kind.name(),
                sweep_id = id,
                "a message of a sweep already recorded came again (a restarted producer); skipped"
            );
            ctx.record_discarded(1);
            return Ok(());
        }
        self.inputs[k].newest = Some(id);
        if header.frame.flags & FrameFlags::END_OF_LOG != 0 && !self.inputs[k].ended {
            self.inputs[k].ended = true;
            tracing::info!(
                input = kind.name(),
                sweep_id = header.frame.sweep_id,
                "end of log"
            );
        }
        let result = match kind {
            Kind::Freespace => {
                if header.dtype() != Some(DType::I8) {
                    Err(RecorderError::BadInput {
                        topic: crate::TOPIC_FREESPACE,
                        sweep_id: header.frame.sweep_id,
                        reason: format!("dtype tag {}, expected i8", header.dtype),
                    })
                } else {
                    let mut values = std::mem::take(&mut self.freespace);
                    values.clear();
                    values.extend(sample.payload().iter().map(|&b| i8::from_le_bytes([b])));
                    let r = self.writer()?.write_freespace(&header, &values);
                    self.freespace = values;
                    r
                }
            }
            Kind::Plan => {
                let r = match f32_values(sample, crate::TOPIC_PLAN) {
                    Ok(values) => self.writer()?.write_plan(&header, values),
                    Err(e) => Err(e),
                };
                if r.is_ok()
                    && let Some(l) = self.latency.plan(&header.frame)
                {
                    self.write_latencies(vec![l])?;
                }
                r
            }
            Kind::Metrics => match f32_values(sample, crate::TOPIC_METRICS) {
                Ok(values) => self.writer()?.write_metrics(&header, values),
                Err(e) => Err(e),
            },
        };
        Self::outcome(result, &mut self.inputs[k].skipped)?;
        Ok(())
    }

    /// Takes whatever the secondary queues hold, without blocking. Whether anything came.
    fn drain(&mut self, ctx: &mut StageContext) -> Result<bool, StageError> {
        let mut any = false;
        for k in 0..self.inputs.len() {
            for _ in 0..DRAIN_MAX {
                let Some(sample) = self.inputs[k].subscriber.try_receive()? else {
                    break;
                };
                ctx.record_input(self.inputs[k].id, &sample.header().frame);
                self.record_secondary(ctx, k, &sample)?;
                any = true;
            }
        }
        if let Some((subscriber, id)) = &self.sweeps {
            for _ in 0..DRAIN_MAX {
                let Some(sample) = subscriber.try_receive()? else {
                    break;
                };
                let header = *sample.header();
                ctx.record_input(*id, &header.frame);
                // a payload that is not f32 rows is the producer's fault, and only the
                // live view would miss it
                if let (Ok(rows), Some(writer)) = (sample.payload_f32(), self.writer.as_mut()) {
                    let n = (header.points as usize).saturating_mul(occ_msg::SWEEP_POINT_VALUES);
                    writer.live_points(header.frame.sensor_time_ns, &rows[..n.min(rows.len())]);
                }
                any = true;
            }
        }
        Ok(any)
    }

    /// The forecasts, and every input the recorder waits for, have ended.
    fn finished(&self) -> bool {
        self.forecast_ended_mono_ns.is_some()
            && self.inputs.iter().all(|i| i.ended || !i.kind.awaits_end())
    }

    fn record_forecast(&mut self, sample: &Received<TensorHeader>) -> Result<(), StageError> {
        let header = *sample.header();
        let result = match f32_values(sample, crate::TOPIC_OCCUPANCY) {
            Ok(values) => self.writer()?.write_forecast(&header, values),
            Err(e) => Err(e),
        };
        if Self::outcome(result, &mut self.forecasts_skipped)? {
            let latencies = self.latency.forecast(&header.frame);
            self.write_latencies(latencies)?;
        }
        Ok(())
    }

    /// After the forecasts ended: wait for the end markers still missing.
    fn await_ends(&mut self, ctx: &mut StageContext, mut any: bool) -> Result<Step, StageError> {
        if self.finished() {
            return Ok(Step::Done);
        }
        if let Some(ended_ns) = self.forecast_ended_mono_ns
            && self.end_grace_ns > 0
            && ctx.mono_now_ns().saturating_sub(ended_ns) > self.end_grace_ns
        {
            let missing: Vec<&str> = self
                .inputs
                .iter()
                .filter(|i| i.kind.awaits_end() && !i.ended)
                .map(|i| i.kind.name())
                .collect();
            tracing::warn!(
                ?missing,
                "no end of log on these inputs within --end-grace-ms; finishing"
            );
            return Ok(Step::Done);
        }
        let timeout = ctx.wait_budget().min(MAX_WAIT);
        if let Some(k) = self
            .inputs
            .iter()
            .position(|i| i.kind.awaits_end() && !i.ended)
        {
            let (subscriber, id) = (&self.inputs[k].subscriber, self.inputs[k].id);
            if let Some(sample) = ctx.receive(subscriber, id, timeout)? {
                self.record_secondary(ctx, k, &sample)?;
                any = true;
            }
            any |= self.drain(ctx)?;
        }
        Ok(if self.finished() {
            Step::Done
        } else if any {
            Step::Continue
        } else {
            Step::Idle
        })
    }
}

/// `--existing`: what becomes of an earlier recording at `--out`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Existing {
    /// Kept under the first free name beside it.
    Keep,
    /// Overwritten.
    Replace,
}

/// A first start whose `--out` already exists (an earlier run's recording): that file is
/// kept under the first free name `<stem>.<n>.<ext>`, said at WARN, never overwritten.
fn keep_earlier_recording(out: &Path) -> Result<(), StageError> {
    if !out.exists() {
        return Ok(());
    }
    let Some(kept) = free_name(out) else {
        return Err(StageError::config(
            "--out",
            format!(
                "{} exists, and so does every kept name beside it",
                out.display()
            ),
        ));
    };
    std::fs::rename(out, &kept).map_err(|e| {
        StageError::runtime(
            "recording",
            format!("keeping the earlier recording {}: {e}", out.display()),
        )
    })?;
    tracing::warn!(
        out = %out.display(),
        kept = %kept.display(),
        "the recording exists (an earlier run); kept under another name"
    );
    Ok(())
}

/// `<stem>.<n>.<ext>` beside `path` for the smallest `n` in 1..=9999 not taken.
fn free_name(path: &Path) -> Option<PathBuf> {
    let stem = path.file_stem()?.to_string_lossy().into_owned();
    let ext = path
        .extension()
        .map(|e| format!(".{}", e.to_string_lossy()))
        .unwrap_or_default();
    (1..=9999)
        .map(|n| path.with_file_name(format!("{stem}.{n}{ext}")))
        .find(|p| !p.exists())
}

/// Copies the readable part of the cut recording `aside` into `writer` (a restart), then
/// removes it; says at WARN what was kept, and keeps the file when the copy failed.
fn continue_recording(writer: &mut RecordingWriter, aside: &Path, after_sweep: Option<u64>) {
    let copied = std::fs::read(aside)
        .map_err(|e| e.to_string())
        .and_then(|bytes| writer.continue_from(&bytes).map_err(|e| e.to_string()));
    match copied {
        Ok(done) => {
            tracing::warn!(
                messages = done.messages,
                newest_log_time_ns = done.newest_log_time_ns,
                resumed_after_sweep_id = after_sweep,
                "restarted: the recording before the restart was copied from the cut file; what the previous process had not yet written out (its last chunk) is missing"
            );
            if let Err(e) = std::fs::remove_file(aside) {
                tracing::warn!(path = %aside.display(), error = %e, "the cut recording was not removed");
            }
        }
        Err(reason) => tracing::warn!(
            path = %aside.display(),
            %reason,
            "restarted: the recording before the restart could not be copied; it is kept there (occ recover reads its readable part)"
        ),
    }
}

impl Stage for RecorderStage {
    type Args = RecorderArgs;

    fn init(ctx: &mut StageContext, args: RecorderArgs) -> Result<Self, StageError> {
        let hash = ctx.args().graph_hash.clone();
        let (grid, graph) = resolve(&args, &hash)?;
        if args.frame.is_empty() {
            return Err(StageError::config("--frame", "must be non-empty"));
        }
        if args.forecast.is_empty() {
            return Err(StageError::config(
                "--forecast",
                "the primary input is required",
            ));
        }
        let grid_history = ctx.args().grid_history();
        let spec = |m, name: &str| {
            grid_edge_spec(m, name, &grid, &hash, args.subscribers, args.queue_depth)
                .with_history(grid_history)
        };
        // the primary input first: its InputId(0) names the lineage stamps
        let forecast = ctx
            .transport()
            .subscriber::<TensorHeader>(&spec(MessageType::Forecast, &args.forecast))?;
        let forecast_id = ctx.input();
        let mut inputs = Vec::new();
        for (kind, message, name) in [
            (Kind::Freespace, MessageType::Freespace, &args.freespace),
            (Kind::Plan, MessageType::Plan, &args.plan),
            (Kind::Metrics, MessageType::Metrics, &args.metrics),
        ] {
            if name.is_empty() {
                continue;
            }
            let subscriber = ctx
                .transport()
                .subscriber::<TensorHeader>(&spec(message, name))?;
            inputs.push(Input {
                kind,
                subscriber,
                id: ctx.input(),
                ended: false,
                skipped: 0,
                newest: None,
            });
        }
        let sweeps = if args.sweep.is_empty() {
            None
        } else {
            let spec = sweep_spec_depth(
                &args.sweep,
                args.max_points,
                &hash,
                args.subscribers,
                args.queue_depth,
            )
            .with_history(ctx.args().sweep_history());
            let subscriber = ctx.transport().subscriber::<SweepHeader>(&spec)?;
            Some((subscriber, ctx.input()))
        };
        let options = args.recording_options();
        // A restart: the previous process's recording, cut where it was killed, is moved
        // aside and its readable part copied into the new one first, so that the run's
        // recording keeps what was written before the restart.
        let cut = match ctx.args().resume_after_sweep {
            Some(_) if args.out.exists() => {
                let aside = PathBuf::from(format!("{}.cut", args.out.display()));
                std::fs::rename(&args.out, &aside).map_err(|e| {
                    StageError::runtime(
                        "recording",
                        format!("moving the cut recording {} aside: {e}", args.out.display()),
                    )
                })?;
                Some(aside)
            }
            None if args.existing == Existing::Keep => {
                keep_earlier_recording(&args.out)?;
                None
            }
            None => None,
            Some(_) => None,
        };
        let mut writer =
            RecordingWriter::with_options(&args.out, &graph, &grid, &args.frame, options).map_err(
                |e| match e {
                    RecorderError::Create { .. } => StageError::config("--out", e),
                    other => StageError::runtime("recording", other),
                },
            )?;
        if let Some(aside) = cut {
            continue_recording(&mut writer, &aside, ctx.args().resume_after_sweep);
        }
        let writer = match args.live {
            Some(addr) => writer
                .with_live(addr)
                .map_err(|e| StageError::config("--live", e))?,
            None => writer,
        };
        tracing::info!(
            out = %args.out.display(),
            profile = crate::writer::profile_name(&grid),
            graph_file = %graph.file,
            inputs = ?inputs.iter().map(|i| i.kind.name()).collect::<Vec<_>>(),
            grids_every = options.grids_every,
            cost_every = options.cost_every,
            live = ?writer.live_addr(),
            "recorder ready"
        );
        Ok(Self {
            writer: Some(writer),
            forecast,
            forecast_id,
            forecasts_skipped: 0,
            inputs,
            latency: LatencyJoin::default(),
            freespace: Vec::new(),
            forecast_ended_mono_ns: None,
            end_grace_ns: i64::try_from(args.end_grace_ms)
                .unwrap_or(i64::MAX / 1_000_000)
                .saturating_mul(1_000_000),
            sweeps,
        })
    }

    fn process(&mut self, ctx: &mut StageContext) -> Result<Step, StageError> {
        let any = self.drain(ctx)?;
        if self.forecast_ended_mono_ns.is_some() {
            return self.await_ends(ctx, any);
        }
        let timeout = ctx.wait_budget().min(MAX_WAIT);
        let Some(sample) = ctx.receive(&self.forecast, self.forecast_id, timeout)? else {
            return Ok(if any { Step::Continue } else { Step::Idle });
        };
        // what came meanwhile on the other inputs goes first, so no queue holds two
        self.drain(ctx)?;
        self.record_forecast(&sample)?;
        let frame = sample.header().frame;
        drop(sample);
        if frame.flags & FrameFlags::END_OF_LOG != 0 {
            tracing::info!(input = "forecast", sweep_id = frame.sweep_id, "end of log");
            self.forecast_ended_mono_ns = Some(ctx.mono_now_ns());
            if self.finished() {
                return Ok(Step::Done);
            }
        }
        tracing::trace!(sweep_id = frame.sweep_id, "forecast recorded");
        Ok(Step::Continue)
    }

    fn stop(&mut self, ctx: &mut StageContext) -> Result<(), StageError> {
        // what is already queued still goes in; a failure here must not lose the file
        if let Err(e) = self.drain(ctx) {
            tracing::warn!(error = %e, "last drain failed; finishing the recording");
        }
        let pending = self.latency.flush();
        if let Err(e) = self.write_latencies(pending) {
            tracing::warn!(error = %e, "cannot write the last latencies");
        }
        let Some(writer) = self.writer.take() else {
            return Ok(());
        };
        let path = writer.path().to_path_buf();
        let counts = writer
            .finish()
            .map_err(|e| StageError::runtime("recording", e))?;
        let skipped: Vec<(&str, u64)> = std::iter::once(("forecast", self.forecasts_skipped))
            .chain(self.inputs.iter().map(|i| (i.kind.name(), i.skipped)))
            .filter(|(_, n)| *n > 0)
            .collect();
        tracing::info!(
            out = %path.display(),
            forecasts = counts.forecasts,
            occupancy = counts.occupancy,
            cost = counts.cost,
            freespace_received = counts.freespace_received,
            freespace = counts.freespace,
            plans = counts.plans,
            metrics = counts.metrics,
            latency = counts.latency,
            grid_pose_fallbacks = counts.grid_pose_fallbacks,
            ?skipped,
            complete = self.finished(),
            "recording finished"
        );
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(sweep: u64, ingest: i64, publish: i64) -> FrameHeader {
        FrameHeader {
            sweep_id: sweep,
            sensor_time_ns: 100 * sweep as i64,
            ingest_mono_ns: ingest,
            publish_mono_ns: publish,
            ..FrameHeader::default()
        }
    }

    #[test]
    fn a_plan_meets_its_forecast_in_either_order() {
        let mut join = LatencyJoin::default();
        // forecast first
        assert!(join.forecast(&frame(0, 1_000_000, 21_000_000)).is_empty());
        let l = join.plan(&frame(0, 1_000_000, 31_000_000)).unwrap();
        assert_eq!((l.sweep_id, l.sensor_time_ns), (0, 0));
        assert_eq!((l.sweep_to_plan_ms, l.sweep_to_forecast_ms), (30.0, 20.0));
        // plan first: it waits for the forecast
        assert!(join.plan(&frame(1, 1_000_000, 41_000_000)).is_none());
        let done = join.forecast(&frame(1, 1_000_000, 11_000_000));
        assert_eq!(done.len(), 1);
        assert_eq!(
            (done[0].sweep_to_plan_ms, done[0].sweep_to_forecast_ms),
            (40.0, 10.0)
        );
        assert!(join.flush().is_empty());
    }

    #[test]
    fn a_plan_whose_forecast_cannot_come_gets_nan() {
        let mut join = LatencyJoin::default();
        // a plan of sweep 2 waits; the forecast of sweep 3 shows that 2's was dropped
        assert!(join.plan(&frame(2, 1, 2_000_001)).is_none());
        let done = join.forecast(&frame(3, 1, 1_000_001));
        assert_eq!(done.len(), 1);
        assert_eq!(done[0].sweep_id, 2);
        assert!(done[0].sweep_to_forecast_ms.is_nan());
        // a late plan of a sweep older than the newest forecast is written at once
        let l = join.plan(&frame(2, 1, 2_000_001));
        assert!(l.is_some_and(|l| l.sweep_to_forecast_ms.is_nan()));
        // missing stamps read as NaN; the rest waits until flushed
        assert!(join.plan(&frame(5, 0, 7)).is_none());
        let rest = join.flush();
        assert_eq!(rest.len(), 1);
        assert!(rest[0].sweep_to_plan_ms.is_nan() && rest[0].sweep_to_forecast_ms.is_nan());
    }

    #[test]
    fn forecasts_without_plans_are_forgotten_beyond_the_window() {
        let mut join = LatencyJoin::default();
        for s in 0..(LATENCY_WINDOW as u64 + 10) {
            join.forecast(&frame(s, 1, 1_000_001));
        }
        assert_eq!(join.forecasts.len(), LATENCY_WINDOW);
        let l = join.plan(&frame(70, 1, 2_000_001)).unwrap();
        assert_eq!(l.sweep_to_forecast_ms, 1.0);
        assert!(join.forecasts.keys().all(|&k| k > 70));
    }

    #[derive(Debug, clap::Parser)]
    struct Cli {
        #[command(flatten)]
        args: RecorderArgs,
    }

    #[test]
    fn the_every_n_flags_parse_and_default_as_documented() {
        use clap::Parser as _;
        let cli = Cli::try_parse_from(["occ-recorder", "--out", "r.mcap"]).unwrap();
        assert_eq!((cli.args.grids_every, cli.args.cost_every), (1, 10));
        assert_eq!(cli.args.recording_options(), RecordingOptions::DEFAULT);
        let d = RecorderArgs::new("r.mcap");
        assert_eq!((d.grids_every, d.cost_every), (1, 10));
        let cli = Cli::try_parse_from([
            "occ-recorder",
            "--out",
            "r.mcap",
            "--grids-every",
            "5",
            "--cost-every",
            "0",
        ])
        .unwrap();
        let o = cli.args.recording_options();
        assert_eq!((o.grids_every, o.cost_every), (5, 0));
        assert_eq!(o.zstd_level, RecordingOptions::DEFAULT.zstd_level);
        assert!(Cli::try_parse_from(["occ-recorder", "--out", "r", "--cost-every", "-1"]).is_err());
    }

    #[test]
    fn the_grid_comes_from_the_profile_or_the_graph_file() {
        let dir = tempfile::tempdir().unwrap();
        let graph = dir.path().join("g.toml");
        std::fs::write(
            &graph,
            "[graph]\nname = \"g\"\nmode = \"run\"\ngrid = \"reference\"\n\n[[node]]\nname = \"ingest\"\nkind = \"ingest\"\noutputs = [{ service = \"sweep\", message = \"sweep\" }]\n",
        )
        .unwrap();
        let mut args = RecorderArgs::new(dir.path().join("r.mcap"));
        let (grid, record) = resolve(&args, "h").unwrap();
        assert_eq!(grid, Grid::profile(Profile::Cpu));
        assert!(record.text.is_empty());
        args.graph_file = Some(graph.clone());
        let (grid, record) = resolve(&args, "h").unwrap();
        assert_eq!(grid, Grid::profile(Profile::Reference));
        assert!(record.text.contains("grid = \"reference\""));
        assert_eq!(record.hash, "h");
        args.profile = Some("cpu".into());
        let e = resolve(&args, "h").unwrap_err();
        assert!(matches!(e, StageError::Config { .. }), "{e}");
        args.profile = Some("nope".into());
        assert!(matches!(
            resolve(&args, "h"),
            Err(StageError::Config { .. })
        ));
        args.profile = None;
        args.graph_file = Some(dir.path().join("missing.toml"));
        let e = resolve(&args, "h").unwrap_err();
        assert!(e.to_string().contains("missing.toml"), "{e}");
    }
}
