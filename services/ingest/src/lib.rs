//! Sweep ingest: the source stage of occ's graph (DESIGN.md, "The graph").
//!
//! [`IngestStage`] reads sweeps from an MCAP log (`--source log --log FILE`, replay) or from
//! the simulator as a live sensor (`--source sim --scenario NAME --seed N --duration S`), and
//! publishes each on the sweep service (`--sweep sweep`): it loans a sample, writes a
//! [`SweepHeader`] and the points (`[max_points, 4]` f32 rows x, y, z, intensity) in place,
//! and sends. Sweeps with more than `--max-points` points are truncated; the header counts
//! what was cut (`dropped_points`).
//!
//! - `sweep_id` = `sequence`, from 0; `ingest_mono_ns` and `publish_mono_ns` are host-monotonic
//!   stamps; the last sweep of a log carries [`FrameFlags::END_OF_LOG`], after which the stage
//!   is done (exit code 0).
//! - Pace (`--pace`): `realtime` publishes each sweep when its log-time offset from the first
//!   sweep has elapsed on the host-monotonic clock; `x<N>` does so N times faster;
//!   `lockstep` publishes as fast as the slowest stage allows, with credits: sweep `k` goes
//!   out only when every node named by `--credit-from` has stamped sweep `k - W` on its
//!   primary input (`W` = `--credit-window`, default 1; the stamps are the runtime's
//!   `<node>/stamps`, see `occ_stage::LineageStamp`). With `W` no larger than the edge queues
//!   (two deep) no queue can overflow, so nothing is dropped. A node silent for
//!   `--credit-timeout-ms` (it crashed and lost a sweep) is passed over, with a warning and a
//!   count, so that a restart does not deadlock the replay.
//! - In `--clock log` the stage's log clock is advanced to each sweep's time as it is published.
//! - A restart resumes (`--resume-after-ns T --resume-sweep-id N`, which the supervisor passes
//!   from the last sweep the killed process stamped): sweeps at or before sensor time `T` are
//!   skipped, the first one published is sweep `N`, and in lock-step the credits start as if
//!   every earlier sweep were done. Nothing is skipped; only a sweep that the dead process
//!   sent but had not yet stamped comes again, and every stage skips a repeat of its
//!   newest primary input (occ-stage's `StageContext::receive`).
//!
//! - Poses from outside (`--pose-service NAME`): each sweep's `world_from_sensor` comes
//!   from the poses a localization process publishes on that service, matched to the
//!   sweep's time (module [`pose`]), instead of the source's own; until the first pose the
//!   sensor is taken as stationary, and says so.
//!
//! - A live LiDAR (`--source udp --udp-bind ADDR --sensor-metadata SENSOR.json`): an Ouster
//!   sensor's lidar packets over UDP, one sweep per rotation (module [`udp`]); without
//!   `--pose-service` the sensor is stationary, and the stage says so.
//!
//! Reading (decompressing a log, raycasting the simulator, receiving packets) runs on a
//! source thread that hands sweeps over through a bounded channel, so the stage loop keeps
//! its heartbeats.

use std::path::PathBuf;
use std::sync::mpsc::{Receiver, RecvTimeoutError, SyncSender, sync_channel};
use std::thread::JoinHandle;
use std::time::Duration;

use occ_geom::Pose;
use occ_graph::{DEFAULT_MAX_POINTS, MAX_POINTS_LIMIT, Pace};
use occ_msg::{FrameFlags, FrameHeader, PoseHeader, SWEEP_POINT_VALUES, SweepHeader};
pub use occ_stage::edges::{
    DEFAULT_EDGE_SUBSCRIBERS, DEFAULT_QUEUE_DEPTH, edge_qos, pose_spec, sweep_spec,
    sweep_spec_depth,
};
use occ_stage::{LineageStamp, Stage, StageContext, StageError, Step, stamps_spec};
use occ_transport::{Publisher, Subscriber};
use pose::{DEFAULT_POSE_MAX_AGE_MS, PoseMatch, PoseTrack};

pub mod pose;
pub mod udp;

/// Sweeps the source thread may read ahead of the publisher.
const READ_AHEAD_SWEEPS: usize = 2;

/// Where sweeps come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum SourceKind {
    /// An MCAP log (`--log`).
    Log,
    /// The simulator as a live sensor (`--scenario`, `--seed`, `--duration`).
    Sim,
    /// A live Ouster LiDAR over UDP (`--udp-bind`, `--sensor-metadata`).
    Udp,
}

/// Parses a duration in seconds: `20`, `2.5` or `20s`.
pub fn parse_seconds(text: &str) -> Result<f64, String> {
    let number = text.strip_suffix('s').unwrap_or(text);
    let seconds: f64 = number
        .parse()
        .map_err(|_| format!("{text:?} is not a duration in seconds (20, 2.5 or 20s)"))?;
    if seconds.is_finite() && seconds > 0.0 {
        Ok(seconds)
    } else {
        Err(format!("{text:?} must be a finite duration > 0"))
    }
}

fn parse_pace(text: &str) -> Result<Pace, String> {
    Pace::parse(text).ok_or_else(|| format!("{text:?} is not a pace (realtime, lockstep, x<N>)"))
}

/// The ingest stage's own arguments.
#[derive(Debug, Clone, clap::Args)]
pub struct IngestArgs {
    /// Where sweeps come from.
    #[arg(long, value_enum, default_value_t = SourceKind::Log)]
    pub source: SourceKind,
    /// The MCAP log to replay (`--source log`).
    #[arg(long)]
    pub log: Option<PathBuf>,
    /// Simulator scenario (`--source sim`): highway, urban, parking.
    #[arg(long, default_value = "urban")]
    pub scenario: String,
    /// Simulator seed (`--source sim`).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Simulated duration in seconds (`--source sim`); `20` or `20s`.
    #[arg(long = "duration", default_value = "60", value_parser = parse_seconds)]
    pub duration_s: f64,
    /// Pace: realtime, x<N> (N times real time), lockstep (for now as fast as possible).
    #[arg(long, default_value = "realtime", value_parser = parse_pace)]
    pub pace: Pace,
    /// Rows of the sweep payload; points beyond are dropped and counted.
    #[arg(long, default_value_t = DEFAULT_MAX_POINTS as usize)]
    pub max_points: usize,
    /// The log's point-cloud topic (source log).
    #[arg(long, default_value = "/lidar/points")]
    pub points_topic: String,
    /// The log's transform topic.
    #[arg(long, default_value = "/tf")]
    pub tf_topic: String,
    /// The log's box topic.
    #[arg(long, default_value = "/annotations/cuboids")]
    pub boxes_topic: String,
    /// The log's fixed world frame.
    #[arg(long, default_value = "world")]
    pub world_frame: String,
    /// The LiDAR's frame in the log.
    #[arg(long, default_value = "lidar")]
    pub sensor_frame: String,
    /// The sensor's height above the road, metres; without it, the log's `base_link ->
    /// sensor` transform, else each sweep's own estimate (`occ_ground`).
    #[arg(long)]
    pub sensor_height_m: Option<f64>,
    /// The sweep service to publish on.
    #[arg(long, default_value = "sweep")]
    pub sweep: String,
    /// Subscribers the sweep service admits (must agree with its consumers).
    #[arg(long, default_value_t = DEFAULT_EDGE_SUBSCRIBERS)]
    pub subscribers: usize,
    /// Queue depth of the sweep service (the supervisor passes `lead + 2` in train mode).
    #[arg(long, default_value_t = DEFAULT_QUEUE_DEPTH)]
    pub queue_depth: usize,
    /// Lock-step: the nodes whose stamps pace the replay (comma-separated).
    #[arg(long, value_delimiter = ',')]
    pub credit_from: Vec<String>,
    /// Lock-step: sweeps that may be in flight ahead of the slowest credit node.
    #[arg(long, default_value_t = 1)]
    pub credit_window: u64,
    /// Lock-step: how long to wait for one credit before passing a silent node over.
    #[arg(long, default_value_t = 10_000)]
    pub credit_timeout_ms: u64,
    /// A restart: skip the source's sweeps at or before this sensor time (ns), the last one
    /// the previous process published (with `--resume-sweep-id`; the supervisor passes both).
    #[arg(long, requires = "resume_sweep_id")]
    pub resume_after_ns: Option<i64>,
    /// A restart: the sweep id (and sequence) of the first sweep this process publishes.
    #[arg(long, requires = "resume_after_ns")]
    pub resume_sweep_id: Option<u64>,
    /// Poses from outside: the service (under the graph's prefix, `occ_stage::edges::
    /// pose_spec`) a localization publishes `occ_msg::PoseHeader`s on; each sweep takes
    /// the pose at its time from them instead of the source's (module `pose`).
    #[arg(long)]
    pub pose_service: Option<String>,
    /// With `--pose-service`: a sweep whose matched pose is further than this from its
    /// time is counted stale.
    #[arg(long, default_value_t = DEFAULT_POSE_MAX_AGE_MS)]
    pub pose_max_age_ms: u64,
    /// `--source udp`: the address and port to receive the sensor's lidar packets on.
    #[arg(long, default_value = udp::DEFAULT_UDP_BIND)]
    pub udp_bind: String,
    /// `--source udp`: the sensor's metadata JSON (what the Ouster sensor serves at
    /// `/api/v1/sensor/metadata`, or what its SDK saved beside a capture).
    #[arg(long)]
    pub sensor_metadata: Option<PathBuf>,
}

/// Ingest's pose input: the subscriber, the kept poses, and whether the first stale match
/// and stationary-sensor mode were said.
#[derive(Debug)]
struct PoseInput {
    service: String,
    subscriber: Subscriber<PoseHeader>,
    track: PoseTrack,
    said_stationary: bool,
    said_stale: bool,
    said_first: bool,
}

impl PoseInput {
    /// Takes every pose that arrived, then the pose of a sweep at `time_ns`.
    fn pose_at(&mut self, time_ns: i64, sweep_id: u64) -> Result<Pose, StageError> {
        while let Some(sample) = self.subscriber.try_receive()? {
            let header = *sample.header();
            if !self.track.push(&header) {
                tracing::debug!(service = %self.service, time_ns = header.frame.sensor_time_ns, "pose skipped (malformed or not newer)");
            }
        }
        let found = self.track.pose_at(time_ns);
        match found {
            PoseMatch::Stationary if !self.said_stationary => {
                self.said_stationary = true;
                tracing::warn!(
                    service = %self.service,
                    sweep_id,
                    "no pose received yet: stationary-sensor mode (the world frame is the \
                     sensor's own) until the localization publishes"
                );
            }
            PoseMatch::Interpolated { .. } | PoseMatch::Held { .. } if !self.said_first => {
                self.said_first = true;
                tracing::info!(service = %self.service, sweep_id, "poses from outside: sweeps take the pose at their time");
            }
            _ => {}
        }
        if self.track.is_stale(&found) && !self.said_stale {
            self.said_stale = true;
            tracing::warn!(
                service = %self.service,
                sweep_id,
                ?found,
                "stale pose: the nearest pose is older than --pose-max-age-ms (counted; said once)"
            );
        }
        Ok(found.pose())
    }
}

/// Lock-step credits: the highest sweep each credit node has stamped.
#[derive(Debug)]
struct Credits {
    nodes: Vec<CreditNode>,
    window: u64,
    timeout_ns: i64,
    /// Host-monotonic time the current wait began.
    waiting_since_ns: Option<i64>,
    /// Credits given up on (a node silent for the timeout).
    timeouts: u64,
}

#[derive(Debug)]
struct CreditNode {
    name: String,
    stamps: Subscriber<LineageStamp>,
    /// Sweeps `< done` are done (the highest stamped `sweep_id` + 1).
    done: u64,
}

impl Credits {
    fn open(ctx: &StageContext, args: &IngestArgs) -> Result<Option<Self>, StageError> {
        // a resumed ingest: every sweep before the first it publishes is taken as done
        let done = args.resume_sweep_id.unwrap_or(0);
        if args.pace != Pace::Lockstep {
            return Ok(None);
        }
        if args.credit_from.is_empty() {
            tracing::warn!("lock-step without --credit-from: publishing as fast as possible");
            return Ok(None);
        }
        if args.credit_window == 0 {
            return Err(StageError::config("--credit-window", "must be at least 1"));
        }
        let hash = ctx.args().graph_hash.clone();
        let nodes = args
            .credit_from
            .iter()
            .map(|name| {
                let stamps = ctx
                    .transport()
                    .subscriber::<LineageStamp>(&stamps_spec(name, &hash))?;
                Ok(CreditNode {
                    name: name.clone(),
                    stamps,
                    done,
                })
            })
            .collect::<Result<Vec<_>, StageError>>()?;
        Ok(Some(Self {
            nodes,
            window: args.credit_window,
            timeout_ns: i64::try_from(args.credit_timeout_ms)
                .unwrap_or(i64::MAX / 1_000_000)
                .saturating_mul(1_000_000),
            waiting_since_ns: None,
            timeouts: 0,
        }))
    }

    /// What every node's `done` must reach before sweep `sweep_id` goes out.
    fn needed(&self, sweep_id: u64) -> u64 {
        if sweep_id < self.window {
            0
        } else {
            sweep_id - self.window + 1
        }
    }

    /// Reads every stamp that arrived; `true` when sweep `sweep_id` may go out.
    fn ready_for(&mut self, sweep_id: u64) -> Result<bool, StageError> {
        let needed = self.needed(sweep_id);
        let mut ready = true;
        for node in &mut self.nodes {
            while let Some(stamp) = node.stamps.try_receive()? {
                node.done = node
                    .done
                    .max(stamp.header().frame.sweep_id.saturating_add(1));
            }
            ready &= node.done >= needed;
        }
        Ok(ready)
    }

    /// Waits (at most `budget`) for sweep `sweep_id`'s credit: `true` when it may go out.
    fn wait_for(
        &mut self,
        sweep_id: u64,
        now_mono_ns: i64,
        budget: Duration,
    ) -> Result<bool, StageError> {
        if self.ready_for(sweep_id)? {
            self.waiting_since_ns = None;
            return Ok(true);
        }
        let since = *self.waiting_since_ns.get_or_insert(now_mono_ns);
        if now_mono_ns.saturating_sub(since) > self.timeout_ns {
            let needed = self.needed(sweep_id);
            let behind: Vec<&str> = self
                .nodes
                .iter()
                .filter(|n| n.done < needed)
                .map(|n| n.name.as_str())
                .collect();
            tracing::warn!(
                sweep_id,
                ?behind,
                timeout_ns = self.timeout_ns,
                "no credit in time; passing silent nodes over"
            );
            self.timeouts += 1;
            let floor = self.needed(sweep_id);
            for node in &mut self.nodes {
                node.done = node.done.max(floor);
            }
            self.waiting_since_ns = None;
            return Ok(true);
        }
        // block on the node furthest behind; its stamp is the one missing
        if let Some(lagging) = self.nodes.iter_mut().min_by_key(|n| n.done) {
            match lagging.stamps.receive_timeout(budget) {
                Ok(Some(stamp)) => {
                    let done = stamp.header().frame.sweep_id.saturating_add(1);
                    lagging.done = lagging.done.max(done);
                }
                Ok(None) | Err(occ_transport::TransportError::Interrupted { .. }) => {}
                Err(e) => return Err(e.into()),
            }
        }
        let ready = self.ready_for(sweep_id)?;
        if ready {
            // the next sweep's wait starts from zero: the timeout bounds one sweep's wait,
            // not the sum of all of them
            self.waiting_since_ns = None;
        }
        Ok(ready)
    }
}

/// A sweep as a source yields it.
#[derive(Debug, Clone)]
struct SourceSweep {
    time_ns: i64,
    points_sensor: Vec<[f32; 3]>,
    intensity: Option<Vec<f32>>,
    world_from_sensor: Pose,
    /// The sensor's height above the road, resolved in the source thread (off the
    /// chain): `--sensor-height-m`, else the source's own (the log's `base_link -> sensor`
    /// transform checked against the sweep, the simulator's mounting), else the sweep's
    /// estimate ([`occ_ground::resolve_sensor_height_m`]).
    sensor_height_m: f64,
}

/// What the source thread hands over.
#[derive(Debug)]
enum SourceItem {
    /// A sweep; `last` when the source has no more.
    Sweep { sweep: SourceSweep, last: bool },
    /// The source failed; nothing follows.
    Failed(String),
}

/// Hands sweeps to the stage one behind the source, so that the last one can be marked.
#[derive(Debug)]
struct Emitter {
    tx: SyncSender<SourceItem>,
    previous: Option<SourceSweep>,
}

impl Emitter {
    /// Passes on a sweep (or a failure); `false` when the stage no longer listens.
    fn emit(&mut self, item: Result<SourceSweep, String>) -> bool {
        match item {
            Ok(sweep) => match self.previous.replace(sweep) {
                Some(p) => self
                    .tx
                    .send(SourceItem::Sweep {
                        sweep: p,
                        last: false,
                    })
                    .is_ok(),
                None => true,
            },
            Err(reason) => {
                if let Some(p) = self.previous.take() {
                    let _ = self.tx.send(SourceItem::Sweep {
                        sweep: p,
                        last: false,
                    });
                }
                let _ = self.tx.send(SourceItem::Failed(reason));
                false
            }
        }
    }

    /// The source is exhausted: the held sweep goes out as the last one.
    fn finish(mut self) {
        if let Some(p) = self.previous.take() {
            let _ = self.tx.send(SourceItem::Sweep {
                sweep: p,
                last: true,
            });
        }
    }
}

/// Runs a source on its own thread; `produce` calls the emitter per sweep and stops when it
/// returns `false`.
fn spawn_source(
    name: &str,
    produce: impl FnOnce(&mut Emitter) + Send + 'static,
    tx: SyncSender<SourceItem>,
) -> Result<JoinHandle<()>, StageError> {
    std::thread::Builder::new()
        .name(format!("occ-ingest-{name}"))
        .spawn(move || {
            let mut emitter = Emitter { tx, previous: None };
            produce(&mut emitter);
            emitter.finish();
        })
        .map_err(|e| StageError::Io {
            op: "spawn the source thread",
            source: e,
        })
}

/// Maps log time to host-monotonic publish times for a pace.
#[derive(Debug, Clone, Copy)]
struct Pacer {
    /// `None`: as fast as possible.
    factor: Option<f64>,
    /// (log time, host-monotonic time) of the first sweep.
    origin: Option<(i64, i64)>,
}

impl Pacer {
    fn new(pace: Pace) -> Self {
        let factor = match pace {
            Pace::Realtime => Some(1.0),
            Pace::Factor(x) => Some(x),
            Pace::Lockstep => None,
        };
        Self {
            factor,
            origin: None,
        }
    }

    /// A live source's pacer: each sweep goes out when it is complete, its time being its
    /// arrival.
    fn live() -> Self {
        Self {
            factor: None,
            origin: None,
        }
    }

    /// The host-monotonic time at which a sweep of log time `time_ns` is due (`now_mono_ns`
    /// for the first one and for an unpaced run).
    fn due_mono_ns(&mut self, time_ns: i64, now_mono_ns: i64) -> i64 {
        let Some(factor) = self.factor else {
            return now_mono_ns;
        };
        let (t0, m0) = *self.origin.get_or_insert((time_ns, now_mono_ns));
        let offset_ns = (time_ns.saturating_sub(t0).max(0) as f64 / factor) as i64;
        m0.saturating_add(offset_ns)
    }
}

/// The ingest stage.
#[derive(Debug)]
pub struct IngestStage {
    publisher: Publisher<SweepHeader>,
    max_points: usize,
    items: Option<Receiver<SourceItem>>,
    thread: Option<JoinHandle<()>>,
    pending: Option<(SourceSweep, bool)>,
    pacer: Pacer,
    credits: Option<Credits>,
    sequence: u64,
    /// Started with `--resume-sweep-id`: a source with nothing left is done, not empty.
    resumed: bool,
    dropped_points_total: u64,
    poses: Option<PoseInput>,
    /// `--source udp`: tells the source thread to stop (it waits on the socket, not on the
    /// channel).
    udp_stop: Option<std::sync::Arc<std::sync::atomic::AtomicBool>>,
}

fn sim_source(args: &IngestArgs) -> Result<occ_sim::World, StageError> {
    let scenario = occ_sim::Scenario::from_name(&args.scenario)
        .map_err(|e| StageError::config("--scenario", e))?;
    let config = occ_sim::SimConfig::new(scenario, args.seed, args.duration_s);
    occ_sim::World::new(&config).map_err(|e| StageError::config("--source sim", e))
}

impl Stage for IngestStage {
    type Args = IngestArgs;

    fn init(ctx: &mut StageContext, args: IngestArgs) -> Result<Self, StageError> {
        if args.max_points == 0 || args.max_points as u64 > MAX_POINTS_LIMIT {
            return Err(StageError::config(
                "--max-points",
                format!("{} is outside 1..={MAX_POINTS_LIMIT}", args.max_points),
            ));
        }
        if let Some(h) = args.sensor_height_m
            && !occ_ground::plausible_height(h)
        {
            let (lo, hi) = occ_ground::SENSOR_HEIGHT_RANGE_M;
            return Err(StageError::config(
                "--sensor-height-m",
                format!("{h} is outside [{lo}, {hi}] m"),
            ));
        }
        let setting_m = args.sensor_height_m;
        let (tx, rx) = sync_channel(READ_AHEAD_SWEEPS);
        let mut udp_stop = None;
        let thread = match args.source {
            SourceKind::Log => {
                let path = args
                    .log
                    .clone()
                    .ok_or_else(|| StageError::config("--log", "required with --source log"))?;
                let topics = occ_log::LogTopics {
                    points: args.points_topic.clone(),
                    tf: args.tf_topic.clone(),
                    boxes: args.boxes_topic.clone(),
                    world_frame: args.world_frame.clone(),
                    sensor_frame: args.sensor_frame.clone(),
                };
                let reader = occ_log::LogReader::open(&path, &topics)
                    .map_err(|e| StageError::config("--log", e))?;
                tracing::info!(log = %path.display(), sweeps = reader.cloud_count(), pace = %args.pace, points_topic = %topics.points, sensor_frame = %topics.sensor_frame, "replaying");
                let after_ns = args.resume_after_ns;
                spawn_source(
                    "log",
                    move |out| {
                        let mut warned = false;
                        for item in reader.sweeps() {
                            if let (Ok(s), Some(after)) = (&item, after_ns)
                                && s.time_ns <= after
                            {
                                continue;
                            }
                            let item = item.map(|s| from_log(&reader, s, setting_m, &mut warned));
                            if !out.emit(item.map_err(|e| e.to_string())) {
                                return;
                            }
                        }
                    },
                    tx,
                )?
            }
            SourceKind::Sim => {
                let mut world = sim_source(&args)?;
                tracing::info!(scenario = %args.scenario, seed = args.seed, duration_s = args.duration_s, sweeps = world.total_sweeps(), pace = %args.pace, "simulating");
                let after_ns = args.resume_after_ns;
                spawn_source(
                    "sim",
                    move |out| {
                        let mounted_m = world.base_from_sensor().translation.vector.z;
                        while let Some(s) = world.next_sweep() {
                            if after_ns.is_some_and(|after| s.time_ns <= after) {
                                continue;
                            }
                            let sweep = SourceSweep {
                                time_ns: s.time_ns,
                                points_sensor: s.points_sensor,
                                intensity: Some(s.intensity),
                                world_from_sensor: s.world_from_sensor,
                                sensor_height_m: occ_ground::resolve_sensor_height_m(
                                    setting_m.or(Some(mounted_m)),
                                    &[],
                                ),
                            };
                            if !out.emit(Ok(sweep)) {
                                return;
                            }
                        }
                    },
                    tx,
                )?
            }
            SourceKind::Udp => {
                let bind: std::net::SocketAddr = args.udp_bind.parse().map_err(|e| {
                    StageError::config(
                        "--udp-bind",
                        format!("{:?} is not an address and port: {e}", args.udp_bind),
                    )
                })?;
                let path = args.sensor_metadata.as_deref().ok_or_else(|| {
                    StageError::config("--sensor-metadata", "required with --source udp")
                })?;
                let meta = udp::read_metadata(path)?;
                tracing::info!(bind = %bind, sensor = %meta.prod_line, serial = ?meta.prod_sn, profile = ?meta.profile, port = meta.udp_port_lidar, columns = meta.columns_per_frame, beams = meta.pixels_per_column, "receiving the sensor's lidar packets");
                if args.pose_service.is_none() {
                    tracing::warn!(
                        "no --pose-service: stationary-sensor mode (every sweep's pose is the \
                         identity; the world frame is the sensor's own)"
                    );
                }
                let source = udp::spawn(bind, meta, setting_m, tx)?;
                udp_stop = Some(source.stop);
                source.thread
            }
        };
        let spec = sweep_spec_depth(
            &args.sweep,
            args.max_points,
            &ctx.args().graph_hash,
            args.subscribers,
            args.queue_depth,
        )
        .with_history(ctx.args().sweep_history());
        let publisher = ctx.transport().publisher::<SweepHeader>(&spec)?;
        let credits = Credits::open(ctx, &args)?;
        if let Some(c) = &credits {
            tracing::info!(credit_from = ?args.credit_from, window = c.window, "lock-step");
        }
        if let (Some(after_ns), Some(first)) = (args.resume_after_ns, args.resume_sweep_id) {
            tracing::warn!(
                after_ns,
                first_sweep_id = first,
                "resuming after the last sweep the previous process published"
            );
        }
        let poses = match &args.pose_service {
            None => None,
            Some(service) if service.trim().is_empty() => {
                return Err(StageError::config(
                    "--pose-service",
                    "an empty service name",
                ));
            }
            Some(service) => {
                let subscriber = ctx
                    .transport()
                    .subscriber::<PoseHeader>(&pose_spec(service))?;
                tracing::info!(service = %service, max_age_ms = args.pose_max_age_ms, "poses from outside");
                Some(PoseInput {
                    service: service.clone(),
                    subscriber,
                    track: PoseTrack::new(
                        i64::try_from(args.pose_max_age_ms)
                            .unwrap_or(i64::MAX / 1_000_000)
                            .saturating_mul(1_000_000),
                    ),
                    said_stationary: false,
                    said_stale: false,
                    said_first: false,
                })
            }
        };
        Ok(Self {
            poses,
            publisher,
            max_points: args.max_points,
            items: Some(rx),
            thread: Some(thread),
            pending: None,
            pacer: if args.source == SourceKind::Udp {
                Pacer::live()
            } else {
                Pacer::new(args.pace)
            },
            udp_stop,
            credits,
            sequence: args.resume_sweep_id.unwrap_or(0),
            resumed: args.resume_sweep_id.is_some(),
            dropped_points_total: 0,
        })
    }
    fn connect_outputs(&self) -> Result<(), StageError> {
        self.publisher.update_connections()?;
        Ok(())
    }

    fn process(&mut self, ctx: &mut StageContext) -> Result<Step, StageError> {
        if self.pending.is_none() {
            let Some(items) = &self.items else {
                return Ok(Step::Done);
            };
            match items.recv_timeout(ctx.wait_budget()) {
                Ok(SourceItem::Sweep { sweep, last }) => self.pending = Some((sweep, last)),
                Ok(SourceItem::Failed(reason)) => {
                    return Err(StageError::runtime("reading the source", reason));
                }
                Err(RecvTimeoutError::Timeout) => return Ok(Step::Idle),
                // A source that ends before its first sweep leaves nothing to flag as the
                // end of the log: the others would wait for it forever.
                Err(RecvTimeoutError::Disconnected) if self.sequence == 0 && !self.resumed => {
                    return Err(StageError::config(
                        "--log",
                        "the source ended without one usable sweep (every cloud empty, \
                         without finite points, unreadable or without a pose: `occ inspect` \
                         counts them); nothing to replay",
                    ));
                }
                Err(RecvTimeoutError::Disconnected) => return Ok(Step::Done),
            }
        }
        let Some((sweep, _)) = &self.pending else {
            return Ok(Step::Idle);
        };
        let now = ctx.mono_now_ns();
        let due = self.pacer.due_mono_ns(sweep.time_ns, now);
        if now < due {
            // Waiting is an idle step, so that the processing time measures publishing only.
            let wait_ns = u64::try_from(due - now).unwrap_or(0);
            std::thread::sleep(Duration::from_nanos(wait_ns).min(ctx.wait_budget()));
            return Ok(Step::Idle);
        }
        if let Some(credits) = &mut self.credits
            && !credits.wait_for(self.sequence, now, ctx.wait_budget())?
        {
            return Ok(Step::Idle);
        }
        let Some((sweep, last)) = self.pending.take() else {
            return Ok(Step::Idle);
        };
        self.publish(ctx, &sweep, last)?;
        Ok(if last { Step::Done } else { Step::Continue })
    }

    fn stop(&mut self, _ctx: &mut StageContext) -> Result<(), StageError> {
        // Dropping the receiver ends the source thread at its next hand-over; the UDP
        // source waits on its socket and looks at its flag instead.
        if let Some(stop) = &self.udp_stop {
            stop.store(true, std::sync::atomic::Ordering::Relaxed);
        }
        drop(self.items.take());
        if let Some(thread) = self.thread.take()
            && thread.join().is_err()
        {
            return Err(StageError::runtime(
                "the source thread",
                "panicked".to_string(),
            ));
        }
        if self.dropped_points_total > 0 {
            tracing::warn!(
                dropped_points = self.dropped_points_total,
                max_points = self.max_points,
                "points beyond max_points were dropped from the sweeps"
            );
        }
        if let Some(p) = &self.poses {
            let c = p.track.counters();
            tracing::info!(
                service = %p.service,
                received = c.received,
                malformed = c.malformed,
                out_of_order = c.out_of_order,
                interpolated = c.interpolated,
                held = c.held,
                stale = c.stale,
                stationary = c.stationary,
                "poses from outside"
            );
        }
        tracing::info!(
            sweeps = self.sequence,
            dropped_points = self.dropped_points_total,
            credit_timeouts = self.credits.as_ref().map_or(0, |c| c.timeouts),
            "ingest stopped"
        );
        Ok(())
    }
}

impl IngestStage {
    /// Loans a sample, writes header and points in place, sends.
    fn publish(
        &mut self,
        ctx: &mut StageContext,
        sweep: &SourceSweep,
        last: bool,
    ) -> Result<(), StageError> {
        let total = sweep.points_sensor.len();
        let kept = total.min(self.max_points);
        let dropped = total - kept;
        self.dropped_points_total += dropped as u64;
        let row_bytes = SWEEP_POINT_VALUES * size_of::<f32>();
        let mut loan = self.publisher.loan(kept * row_bytes)?;
        {
            let rows = loan.payload_f32_mut()?;
            let intensity = sweep.intensity.as_deref().unwrap_or(&[]);
            for (i, (row, p)) in rows
                .chunks_exact_mut(SWEEP_POINT_VALUES)
                .zip(&sweep.points_sensor)
                .enumerate()
            {
                row[..3].copy_from_slice(p);
                row[3] = intensity.get(i).copied().unwrap_or(0.0);
            }
        }
        if let Some(log) = ctx.log_clock() {
            log.advance_to(sweep.time_ns);
        }
        let ingest_mono_ns = ctx.mono_now_ns();
        let mut frame = FrameHeader {
            sequence: self.sequence,
            sweep_id: self.sequence,
            sensor_time_ns: sweep.time_ns,
            ingest_mono_ns,
            publish_mono_ns: ingest_mono_ns,
            flags: if last { FrameFlags::END_OF_LOG } else { 0 },
            reserved: 0,
        };
        ctx.stamp_publish(&mut frame);
        let world_from_sensor = match &mut self.poses {
            Some(p) => p.pose_at(sweep.time_ns, self.sequence)?,
            None => sweep.world_from_sensor,
        };
        let t = world_from_sensor.translation.vector;
        let q = world_from_sensor.rotation.coords;
        *loan.header_mut() = SweepHeader {
            frame,
            world_from_sensor_translation_m: [t.x, t.y, t.z],
            world_from_sensor_rotation_xyzw: [q.x, q.y, q.z, q.w],
            points: u32::try_from(kept).unwrap_or(u32::MAX),
            dropped_points: u32::try_from(dropped).unwrap_or(u32::MAX),
            sensor_height_m: sweep.sensor_height_m as f32,
            reserved: [0; 3],
        };
        loan.send()?;
        ctx.set_lineage(&frame);
        if dropped > 0 {
            ctx.record_discarded(dropped as u64);
            if self.dropped_points_total == dropped as u64 {
                // the first truncation is said without -v; the total at the stop
                tracing::warn!(
                    sweep_id = self.sequence,
                    dropped,
                    max_points = self.max_points,
                    "sweep truncated to max_points (raise graph.max_points; said once)"
                );
            } else {
                tracing::debug!(sweep_id = self.sequence, dropped, "sweep truncated");
            }
        }
        self.sequence += 1;
        Ok(())
    }
}

/// The frame whose z = 0 plane is the road, when a log has it (REP 105's `base_link` on
/// the ground, as occ's simulator writes it).
pub const GROUND_FRAME: &str = "base_link";

/// Converts a log sweep into what the source thread hands over. The sensor's height:
/// `setting_m`, else its z in [`GROUND_FRAME`] when the log's transforms reach that frame
/// and the sweep's road agrees ([`occ_ground::checked_transform_height_m`]: a warning when
/// it does not), else the sweep's own estimate.
fn from_log(
    reader: &occ_log::LogReader,
    sweep: occ_log::Sweep,
    setting_m: Option<f64>,
    warned: &mut bool,
) -> SourceSweep {
    let transform_m = reader
        .world_from_frame(GROUND_FRAME, sweep.time_ns)
        .map(|world_from_ground| {
            (world_from_ground.inverse() * sweep.world_from_sensor)
                .translation
                .vector
                .z
        })
        .filter(|&h| occ_ground::plausible_height(h));
    let known_m = setting_m.or_else(|| {
        transform_m.map(|t| {
            let (h, overruled) = occ_ground::checked_transform_height_m(t, &sweep.points_sensor);
            if overruled && !*warned {
                *warned = true;
                tracing::warn!(
                    time_ns = sweep.time_ns,
                    transform_m = t,
                    road_m = h,
                    "the {GROUND_FRAME} transform puts the sensor {t:.2} m up, the road lies {h:.2} m below it: the road wins (said once)"
                );
            }
            h
        })
    });
    SourceSweep {
        time_ns: sweep.time_ns,
        sensor_height_m: occ_ground::resolve_sensor_height_m(known_m, &sweep.points_sensor),
        points_sensor: sweep.points_sensor,
        intensity: sweep.intensity,
        world_from_sensor: sweep.world_from_sensor,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn seconds_accept_a_suffix() {
        assert_eq!(parse_seconds("20"), Ok(20.0));
        assert_eq!(parse_seconds("2.5s"), Ok(2.5));
        assert!(parse_seconds("-1").is_err());
        assert!(parse_seconds("abc").is_err());
    }

    #[test]
    fn pacer_maps_log_offsets_to_host_time() {
        let mut p = Pacer::new(Pace::Factor(2.0));
        assert_eq!(p.due_mono_ns(1_000, 50), 50);
        assert_eq!(p.due_mono_ns(1_000 + 100_000_000, 60), 50 + 50_000_000);
        let mut rt = Pacer::new(Pace::Realtime);
        assert_eq!(rt.due_mono_ns(0, 7), 7);
        assert_eq!(rt.due_mono_ns(100, 8), 107);
        let mut fast = Pacer::new(Pace::Lockstep);
        assert_eq!(fast.due_mono_ns(1_000_000_000, 9), 9);
    }
}
