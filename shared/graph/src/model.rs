//! The validated graph's parts: modes, node kinds, message types, edges, nodes, chains.

use std::fmt;
use std::path::PathBuf;

use occ_geom::Grid;
use occ_msg::DType;

/// How the graph runs (DESIGN.md, "Modes").
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Mode {
    /// Onboard: live or simulated sensor, real time.
    Run,
    /// A log at a pace.
    Replay,
    /// Lock-step replay training the forecaster through gradient feedback edges.
    Train,
    /// Replay with a model, reporting the paper's metrics.
    Eval,
    /// Replay at real time with the latency report.
    Profile,
}

impl Mode {
    /// Every mode.
    pub const ALL: [Mode; 5] = [
        Mode::Run,
        Mode::Replay,
        Mode::Train,
        Mode::Eval,
        Mode::Profile,
    ];

    /// The name as written in graph files.
    pub const fn name(self) -> &'static str {
        match self {
            Mode::Run => "run",
            Mode::Replay => "replay",
            Mode::Train => "train",
            Mode::Eval => "eval",
            Mode::Profile => "profile",
        }
    }

    /// Parses a mode name.
    pub fn from_name(name: &str) -> Option<Mode> {
        Mode::ALL.into_iter().find(|m| m.name() == name)
    }
}

impl fmt::Display for Mode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// What a node is; its binary defaults to `occ-<kind>`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum NodeKind {
    /// Sweep ingest: a log or the simulator.
    Ingest,
    /// Sweeps to the BEV input tensor.
    Voxelizer,
    /// BEV input to forecast.
    Forecaster,
    /// Raycaster-critic: freespace, metrics, and in training the occupancy gradient.
    Critic,
    /// Trajectory scorer: the plan, and in training the cost gradient.
    Scorer,
    /// Writes messages to MCAP.
    Recorder,
}

impl NodeKind {
    /// Every kind.
    pub const ALL: [NodeKind; 6] = [
        NodeKind::Ingest,
        NodeKind::Voxelizer,
        NodeKind::Forecaster,
        NodeKind::Critic,
        NodeKind::Scorer,
        NodeKind::Recorder,
    ];

    /// The name as written in graph files.
    pub const fn name(self) -> &'static str {
        match self {
            NodeKind::Ingest => "ingest",
            NodeKind::Voxelizer => "voxelizer",
            NodeKind::Forecaster => "forecaster",
            NodeKind::Critic => "critic",
            NodeKind::Scorer => "scorer",
            NodeKind::Recorder => "recorder",
        }
    }

    /// Parses a kind name.
    pub fn from_name(name: &str) -> Option<NodeKind> {
        NodeKind::ALL.into_iter().find(|k| k.name() == name)
    }

    /// The default binary, `occ-<kind>`.
    pub fn default_binary(self) -> String {
        format!("occ-{}", self.name())
    }
}

impl fmt::Display for NodeKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// Metrics per horizon in a `metrics` message, in column order.
pub const METRICS_PER_HORIZON: [&str; 4] = ["bce", "f1", "ap", "abs_rel"];

/// Points of the F1 curve that follow [`METRICS_PER_HORIZON`] in each row of a `metrics`
/// message: F1 at occupancy-logit offsets -4 ... +4 (steps of 0.25 within ±2, of 0.5 beyond) (occ-metrics'
/// `F1_CURVE_OFFSETS_LOGIT`).
pub const METRICS_F1_CURVE_POINTS: usize = 25;

/// Values per horizon in a `metrics` message: [`METRICS_PER_HORIZON`], then the F1 curve.
pub const METRICS_VALUES_PER_HORIZON: usize = METRICS_PER_HORIZON.len() + METRICS_F1_CURVE_POINTS;

/// Values per plan waypoint: `x_m`, `y_m`, `heading_rad` (occ-plan's `Waypoint`).
pub const PLAN_WAYPOINT_VALUES: usize = 3;

/// Values per sweep point: x, y, z in the sensor frame (metres) and intensity.
pub const SWEEP_POINT_VALUES: usize = 4;

/// The type of message an edge carries. Each fixes the payload's dtype and shape for a grid.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum MessageType {
    /// Points of one sweep, `[max_points, 4]` f32 (x, y, z, intensity); a maximum, a sample
    /// carries its own count.
    Sweep,
    /// The voxelized history, `[T_in * H, L, W]` u8.
    BevInput,
    /// Occupancy logits and residual cost, `[2, T_out, L, W]` f32.
    Forecast,
    /// Three-valued freespace (-1 free, 0 unknown, 1 occupied), `[T_out, L, W]` i8.
    Freespace,
    /// The best trajectory, one waypoint per horizon, `[T_out, 3]` f32 (x_m, y_m, heading_rad).
    Plan,
    /// Critic metrics per horizon, `[T_out, 29]` f32 (bce, f1, ap, abs_rel, then the F1 curve).
    Metrics,
    /// Gradient of the critic's loss w.r.t. the occupancy logits, `[T_out, L, W]` f32 (feedback).
    GradOcc,
    /// Gradient of the planner's loss w.r.t. the residual cost, `[T_out, L, W]` f32 (feedback).
    GradCost,
}

impl MessageType {
    /// Every message type.
    pub const ALL: [MessageType; 8] = [
        MessageType::Sweep,
        MessageType::BevInput,
        MessageType::Forecast,
        MessageType::Freespace,
        MessageType::Plan,
        MessageType::Metrics,
        MessageType::GradOcc,
        MessageType::GradCost,
    ];

    /// The name as written in graph files.
    pub const fn name(self) -> &'static str {
        match self {
            MessageType::Sweep => "sweep",
            MessageType::BevInput => "bev_input",
            MessageType::Forecast => "forecast",
            MessageType::Freespace => "freespace",
            MessageType::Plan => "plan",
            MessageType::Metrics => "metrics",
            MessageType::GradOcc => "grad_occ",
            MessageType::GradCost => "grad_cost",
        }
    }

    /// Parses a message type name.
    pub fn from_name(name: &str) -> Option<MessageType> {
        MessageType::ALL.into_iter().find(|m| m.name() == name)
    }

    /// Gradient messages flow backwards (critic/scorer to forecaster): they may close a loop,
    /// are left out of the start order, and exist only in train mode.
    pub const fn is_feedback(self) -> bool {
        matches!(self, MessageType::GradOcc | MessageType::GradCost)
    }

    /// The node kinds that may publish this message type.
    pub const fn producers(self) -> &'static [NodeKind] {
        match self {
            MessageType::Sweep => &[NodeKind::Ingest],
            MessageType::BevInput => &[NodeKind::Voxelizer],
            MessageType::Forecast => &[NodeKind::Forecaster],
            MessageType::Freespace | MessageType::GradOcc => &[NodeKind::Critic],
            MessageType::Plan | MessageType::GradCost => &[NodeKind::Scorer],
            MessageType::Metrics => &[NodeKind::Critic, NodeKind::Scorer],
        }
    }

    /// Element type and (maximum) shape of this message's payload on `grid`; `max_points`
    /// sizes sweeps.
    pub fn tensor_spec(self, grid: &Grid, max_points: usize) -> TensorSpec {
        let (l, w, t_out) = (grid.length, grid.width, grid.horizons());
        let (dtype, shape) = match self {
            MessageType::Sweep => (DType::F32, vec![max_points, SWEEP_POINT_VALUES]),
            MessageType::BevInput => (DType::U8, grid.input_shape().to_vec()),
            MessageType::Forecast => (DType::F32, vec![2, t_out, l, w]),
            MessageType::Freespace => (DType::I8, vec![t_out, l, w]),
            MessageType::Plan => (DType::F32, vec![t_out, PLAN_WAYPOINT_VALUES]),
            MessageType::Metrics => (DType::F32, vec![t_out, METRICS_VALUES_PER_HORIZON]),
            MessageType::GradOcc | MessageType::GradCost => (DType::F32, vec![t_out, l, w]),
        };
        TensorSpec::new(dtype, shape)
    }
}

impl fmt::Display for MessageType {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// Element type, shape and size of a payload.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct TensorSpec {
    /// Element type.
    pub dtype: DType,
    /// Shape, outermost first.
    pub shape: Vec<usize>,
    /// Size in bytes, `dtype.size_bytes() * product(shape)` (saturating).
    pub bytes: usize,
}

impl TensorSpec {
    /// A spec from dtype and shape; the size is derived.
    pub fn new(dtype: DType, shape: Vec<usize>) -> TensorSpec {
        let bytes = shape
            .iter()
            .fold(dtype.size_bytes(), |acc, &d| acc.saturating_mul(d));
        TensorSpec {
            dtype,
            shape,
            bytes,
        }
    }

    /// The shape as `u64`, as the transport's service attributes carry it.
    pub fn shape_u64(&self) -> Vec<u64> {
        self.shape.iter().map(|&d| d as u64).collect()
    }
}

/// One end of an edge as a node declares it: a service name and its message type.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct Edge {
    /// The service name (unique producer per service).
    pub service: String,
    /// The message type.
    pub message: MessageType,
}

/// Where an ingest node reads sweeps.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Source {
    /// An MCAP log (`log = path`, or `--log` on the command line).
    Log,
    /// The simulator as a live sensor.
    Sim,
    /// A live Ouster LiDAR over UDP (`udp_bind`, `sensor_metadata`).
    Udp,
}

impl Source {
    /// The name as written in graph files.
    pub const fn name(self) -> &'static str {
        match self {
            Source::Log => "log",
            Source::Sim => "sim",
            Source::Udp => "udp",
        }
    }
}

/// How fast an ingest node publishes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Pace {
    /// Log time maps to wall time one to one.
    Realtime,
    /// `factor` times real time (`"x2.0"`).
    Factor(f64),
    /// As fast as the slowest stage, with back-pressure: nothing is dropped.
    Lockstep,
}

impl Pace {
    /// Parses `"realtime"`, `"lockstep"` or `"x<factor>"` (finite factor > 0).
    pub fn parse(text: &str) -> Option<Pace> {
        match text {
            "realtime" => Some(Pace::Realtime),
            "lockstep" => Some(Pace::Lockstep),
            _ => {
                let factor: f64 = text.strip_prefix('x')?.parse().ok()?;
                (factor.is_finite() && factor > 0.0).then_some(Pace::Factor(factor))
            }
        }
    }
}

impl fmt::Display for Pace {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Pace::Realtime => f.write_str("realtime"),
            Pace::Lockstep => f.write_str("lockstep"),
            Pace::Factor(x) => write!(f, "x{x:?}"),
        }
    }
}

/// Settings of an ingest node (`[node.ingest]`).
#[derive(Debug, Clone, PartialEq)]
pub struct IngestConfig {
    /// Log or simulator (default `sim`).
    pub source: Source,
    /// The log to replay; `None` means it comes from the command line (`--log`).
    pub log: Option<PathBuf>,
    /// Publishing pace (default `realtime`).
    pub pace: Pace,
    /// Simulator scenario (source `sim`), `None` for the simulator's default.
    pub scenario: Option<String>,
    /// Simulator seed (source `sim`, default 0).
    pub seed: u64,
    /// Where a log keeps its sweeps and poses (source `log`); unset: the defaults.
    pub topics: LogNames,
    /// The sensor's height above the road, metres, when set: it wins over the log's
    /// transforms and the per-sweep estimate (`--sensor-height-m` of ingest).
    pub sensor_height_m: Option<f64>,
    /// Poses from outside: the service a localization process publishes on (ingest's
    /// `--pose-service`); `None`: the source's own poses.
    pub pose_service: Option<String>,
    /// With `pose_service`: the age beyond which a matched pose is counted stale, ms
    /// (ingest's `--pose-max-age-ms`); `None`: ingest's default.
    pub pose_max_age_ms: Option<u64>,
    /// Source `udp`: the address and port the sensor's lidar packets come to (ingest's
    /// `--udp-bind`); `None`: ingest's default, `127.0.0.1:7502`.
    pub udp_bind: Option<std::net::SocketAddr>,
    /// Source `udp`: the sensor's metadata JSON (ingest's `--sensor-metadata`), relative to
    /// the graph file.
    pub sensor_metadata: Option<PathBuf>,
}

/// The topics and frames of a log (`[node.ingest]`, or `--points-topic` ... on the command
/// line); `None` takes the default of `occ_log::LogTopics` (`/lidar/points`, `/tf`,
/// `/annotations/cuboids`, `world`, `lidar`).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct LogNames {
    /// The point-cloud topic.
    pub points_topic: Option<String>,
    /// The transform topic.
    pub tf_topic: Option<String>,
    /// The box topic.
    pub boxes_topic: Option<String>,
    /// The fixed world frame.
    pub world_frame: Option<String>,
    /// The LiDAR's frame.
    pub sensor_frame: Option<String>,
}

impl LogNames {
    /// `(flag, value)` of each name set: `--points-topic`, `--tf-topic`, `--boxes-topic`,
    /// `--world-frame`, `--sensor-frame`.
    pub fn flags(&self) -> Vec<(&'static str, &str)> {
        [
            ("--points-topic", &self.points_topic),
            ("--tf-topic", &self.tf_topic),
            ("--boxes-topic", &self.boxes_topic),
            ("--world-frame", &self.world_frame),
            ("--sensor-frame", &self.sensor_frame),
        ]
        .into_iter()
        .filter_map(|(flag, v)| v.as_deref().map(|v| (flag, v)))
        .collect()
    }

    /// These names with `top`'s on top (where `top` sets one).
    pub fn overlaid(&self, top: &LogNames) -> LogNames {
        let pick = |a: &Option<String>, b: &Option<String>| b.clone().or_else(|| a.clone());
        LogNames {
            points_topic: pick(&self.points_topic, &top.points_topic),
            tf_topic: pick(&self.tf_topic, &top.tf_topic),
            boxes_topic: pick(&self.boxes_topic, &top.boxes_topic),
            world_frame: pick(&self.world_frame, &top.world_frame),
            sensor_frame: pick(&self.sensor_frame, &top.sensor_frame),
        }
    }
}

/// The forecaster's implementation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Backend {
    /// The last observed occupancy carried forward: a real baseline.
    Persistence,
    /// An ONNX model run by tract (`model = path` required).
    Onnx,
    /// The trainable network (train mode only); `model` optionally names a checkpoint to resume.
    Trainable,
}

impl Backend {
    /// The name as written in graph files.
    pub const fn name(self) -> &'static str {
        match self {
            Backend::Persistence => "persistence",
            Backend::Onnx => "onnx",
            Backend::Trainable => "trainable",
        }
    }
}

/// What the forecaster's network is trained for (`[node.forecaster] variant`, ALGORITHMS.md
/// §9): the paper's method and its two baselines. The supervisor derives the critic's loss
/// and which gradients flow from it.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Hash, Default, serde::Serialize, serde::Deserialize,
)]
#[serde(rename_all = "lowercase")]
pub enum Variant {
    /// Occupancy logits, rendered into freespace by differentiable raycasting (raymax BCE),
    /// plus the planner's max-margin loss.
    #[default]
    Ours,
    /// The FF baseline: the head predicts freespace logits directly, trained with the same
    /// BCE (no raycast), plus the planner's loss. The critic scores the head as freespace.
    Ff,
    /// The IL baseline: the planner's max-margin loss alone (no critic gradient).
    Il,
}

impl Variant {
    /// Every variant.
    pub const ALL: [Variant; 3] = [Variant::Ours, Variant::Ff, Variant::Il];

    /// The name as written in graph files and on command lines.
    pub const fn name(self) -> &'static str {
        match self {
            Variant::Ours => "ours",
            Variant::Ff => "ff",
            Variant::Il => "il",
        }
    }

    /// Parses a name.
    pub fn from_name(name: &str) -> Option<Variant> {
        Variant::ALL.into_iter().find(|v| v.name() == name)
    }

    /// Whether the head is read as freespace logits (FF) rather than occupancy logits.
    pub const fn head_is_freespace(self) -> bool {
        matches!(self, Variant::Ff)
    }
}

impl std::fmt::Display for Variant {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// Settings of a forecaster node (`[node.forecaster]`).
#[derive(Debug, Clone, PartialEq)]
pub struct ForecasterConfig {
    /// Implementation (default `persistence`).
    pub backend: Backend,
    /// Model file: ONNX for `onnx`, a checkpoint for `trainable`; a relative path in the
    /// graph file is taken relative to the graph file's folder.
    pub model: Option<PathBuf>,
    /// Inference threads (default 1).
    pub threads: usize,
    /// What the network is (trained) for (default `ours`).
    pub variant: Variant,
}

/// Whether the supervisor restarts a node that exits with a failure.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Restart {
    /// Never restart; a failure stops the graph.
    Never,
    /// Restart after a failure (not after a configuration error), within `max_restarts`.
    OnFailure,
}

/// The CPU scheduling class a node runs in.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum CpuPriority {
    /// The ordinary time-sharing class (`SCHED_OTHER`, nice 0).
    #[default]
    Normal,
    /// Linux's `SCHED_IDLE`: the node runs only on CPU time no normal process wants. For
    /// stages off the latency chains (the online critic, whose evaluation of a forecast
    /// waits for the sweep 3 s later anyway), so that they never delay a plan. In a
    /// lock-step graph (eval, train) every stage paces the replay, and the supervisor runs
    /// idle nodes in the normal class.
    Idle,
}

/// Restart policy and its budget.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RestartPolicy {
    /// Whether to restart (default `on-failure`).
    pub restart: Restart,
    /// Restarts allowed over the graph's life (default 3).
    pub max_restarts: u32,
    /// Wait before the first restart, doubling each time (default 100 ms).
    pub backoff_ms: u64,
    /// Cap on the wait (default 5000 ms, or `backoff_ms` when that is larger).
    pub backoff_max_ms: u64,
}

impl RestartPolicy {
    /// The wait before restart number `attempt` (0 for the first):
    /// `min(backoff_ms * 2^attempt, backoff_max_ms)`.
    pub fn backoff_for_ms(&self, attempt: u32) -> u64 {
        let factor = 1u64.checked_shl(attempt).unwrap_or(u64::MAX);
        self.backoff_ms
            .saturating_mul(factor)
            .min(self.backoff_max_ms)
    }
}

/// One process of the graph, with defaults filled in.
#[derive(Debug, Clone, PartialEq)]
pub struct Node {
    /// Unique name.
    pub name: String,
    /// Kind.
    pub kind: NodeKind,
    /// Binary to run (default `occ-<kind>`).
    pub binary: String,
    /// Extra command-line arguments.
    pub args: Vec<String>,
    /// Services consumed.
    pub inputs: Vec<Edge>,
    /// Services produced.
    pub outputs: Vec<Edge>,
    /// Heartbeat period (default 100 ms).
    pub heartbeat_ms: u64,
    /// A node silent for this long is hung (default 10 x `heartbeat_ms`).
    pub heartbeat_timeout_ms: u64,
    /// Time allowed from start to ready (default 10 000 ms).
    pub ready_timeout_ms: u64,
    /// Time allowed for a cooperative stop before SIGTERM, and again before SIGKILL
    /// (default 2000 ms).
    pub stop_timeout_ms: u64,
    /// Restart policy.
    pub restart: RestartPolicy,
    /// CPU scheduling class of the node's process and every thread it starts.
    pub cpu_priority: CpuPriority,
    /// Ingest settings; `Some` exactly for ingest nodes.
    pub ingest: Option<IngestConfig>,
    /// Forecaster settings; `Some` exactly for forecaster nodes.
    pub forecaster: Option<ForecasterConfig>,
}

impl Node {
    /// The value `args` gives `flag` (`--flag value` or `--flag=value`; the last one when
    /// repeated), as [`crate::Graph::set_node_flag`] writes it.
    pub fn flag_value(&self, flag: &str) -> Option<&str> {
        let mut found = None;
        let mut it = self.args.iter();
        while let Some(a) = it.next() {
            if a == flag {
                found = it.next().map(String::as_str);
            } else if let Some(v) = a.strip_prefix(flag).and_then(|r| r.strip_prefix('=')) {
                found = Some(v);
            }
        }
        found
    }
}

/// A latency budget from one node's input to another's output, rebuilt from lineage stamps.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Chain {
    /// Unique name, as in the latency report.
    pub name: String,
    /// First node.
    pub from: String,
    /// Last node (downstream of `from` along forward edges).
    pub to: String,
    /// Budget; a frame over it is a miss.
    pub budget_ms: u64,
}

/// `[transport]`: how the transport isolates this graph.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct TransportConfig {
    /// The iceoryx2 prefix; `None` derives `occ_<hash8>_` from the graph hash.
    pub prefix: Option<String>,
    /// The iceoryx2 root path; `None` for iceoryx2's default.
    pub root: Option<PathBuf>,
}

/// A service of the graph: one producer, its consumers and its payload.
#[derive(Debug, Clone, PartialEq)]
pub struct Service {
    /// Service name.
    pub name: String,
    /// Message type.
    pub message: MessageType,
    /// Payload dtype, shape and size on this graph's grid.
    pub tensor: TensorSpec,
    /// The producing node.
    pub producer: String,
    /// The consuming nodes, in file order.
    pub consumers: Vec<String>,
}
