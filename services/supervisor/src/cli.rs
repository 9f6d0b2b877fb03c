//! Command-line definitions (clap).

use std::path::PathBuf;

use clap::{Args, Parser, Subcommand};

/// occ: BEV occupancy forecasting from LiDAR with differentiable raycasting, as a
/// graph of processes exchanging tensors through shared memory.
#[derive(Debug, Parser)]
#[command(name = "occ", version, about, long_about = None)]
pub struct Cli {
    /// More log output on stderr (-v info, -vv debug, -vvv trace); OCC_LOG overrides.
    #[arg(short, long, action = clap::ArgAction::Count, global = true)]
    pub verbose: u8,
    /// The command.
    #[command(subcommand)]
    pub command: Command,
}

/// Subcommands.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Generate a synthetic log from a procedural driving scene.
    Sim(SimArgs),
    /// Print what a log holds: topics, rates, points, poses, boxes.
    Inspect(InspectArgs),
    /// The main job: simulate a log, replay it through the whole graph at real time, print
    /// the latency and critic tables, write the recording and figures.
    Demo(DemoArgs),
    /// Validate a graph file: every error with its file, line, node and field.
    Check(CheckArgs),
    /// Run a graph onboard: live or simulated sensor, real time, until Ctrl-C or --duration.
    Run(GraphArgs),
    /// Replay a log through a graph (its `[mode.replay]` overlay) at its pace.
    Replay(GraphArgs),
    /// Replay a log at real time and report latency per stage and chain: table, JSON, plot.
    Profile(GraphArgs),
    /// Train the forecaster self-supervised through the graph (lock-step replay of logs).
    Train(TrainArgs),
    /// The paper's metrics of a model (Table 1 per horizon, planning at 1/2/3 s), measured
    /// by replaying logs through the graph; figures and recordings on request.
    Eval(EvalArgs),
    /// Write a checkpoint (or the seeded initial network) as an ONNX model.
    Export(ExportArgs),
    /// Copy the readable part of a cut or damaged MCAP file (a recorder killed with
    /// SIGKILL) into a complete file that ordinary readers open.
    Recover(RecoverArgs),
    /// Calibrate a model's decision threshold per horizon from an `occ eval` report on
    /// validation logs: the F1-best occupancy-logit offsets, written into a copy of the model.
    Calibrate(CalibrateArgs),
    /// Build the data-driven candidate bank from the expert trajectories of logs.
    Bank(BankArgs),
    /// Draw F1 and AP per horizon of `occ eval` reports side by side (PNG or SVG).
    Chart(ChartArgs),
    /// Benchmarks; each prints one JSON object per line.
    Bench(BenchArgs),
    /// A LiDAR without the sensor: send a capture's packets over UDP at its own timing.
    Sensor(SensorArgs),
}

/// `occ sensor ...`.
#[derive(Debug, Args)]
pub struct SensorArgs {
    /// What to do.
    #[command(subcommand)]
    pub command: SensorCommand,
}

/// `occ sensor` subcommands.
#[derive(Debug, Subcommand)]
pub enum SensorCommand {
    /// Send the LiDAR packets of a pcap capture to a UDP address, at the capture's timing
    /// (times `--rate`), so that `source = "udp"` ingest can run without a sensor.
    Replay(SensorReplayArgs),
}

/// `occ sensor replay CAPTURE.pcap [--to HOST:PORT] [--rate x1]`.
#[derive(Debug, Args)]
pub struct SensorReplayArgs {
    /// The capture (classic pcap; `tcpdump -w` or the vendor's tools write it).
    pub capture: PathBuf,
    /// Where to send the lidar packets.
    #[arg(long, default_value = "127.0.0.1:7502")]
    pub to: std::net::SocketAddr,
    /// How fast: x1 is the capture's own timing, x2 twice as fast, `max` as fast as the
    /// socket takes them.
    #[arg(long, default_value = "x1", value_parser = crate::sensor::parse_rate)]
    pub rate: crate::sensor::Rate,
    /// The capture's destination port that carries the lidar packets; default: the port
    /// most of the capture's UDP datagrams go to (an Ouster's IMU packets and a Velodyne's
    /// position packets are then left out and counted).
    #[arg(long)]
    pub port: Option<u16>,
    /// Send the capture this many times in a row (its timing continues across).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..))]
    pub repeat: u32,
}

/// Where a log keeps its sweeps and poses, on every command that reads a log; each one
/// left out comes from the graph file's `[node.ingest]`, else the default.
#[derive(Debug, Clone, Default, Args)]
pub struct TopicArgs {
    /// Point-cloud topic [default: /lidar/points]
    #[arg(long)]
    pub points_topic: Option<String>,
    /// Transform topic [default: /tf]
    #[arg(long)]
    pub tf_topic: Option<String>,
    /// Box topic [default: /annotations/cuboids]
    #[arg(long)]
    pub boxes_topic: Option<String>,
    /// The fixed world frame [default: world]
    #[arg(long)]
    pub world_frame: Option<String>,
    /// The LiDAR's frame [default: lidar]
    #[arg(long)]
    pub sensor_frame: Option<String>,
}

impl TopicArgs {
    /// These settings as command-line arguments again (for a child `occ` process).
    pub fn to_args(&self) -> Vec<String> {
        let mut out = Vec::new();
        for (flag, value) in [
            ("--points-topic", &self.points_topic),
            ("--tf-topic", &self.tf_topic),
            ("--boxes-topic", &self.boxes_topic),
            ("--world-frame", &self.world_frame),
            ("--sensor-frame", &self.sensor_frame),
        ] {
            if let Some(v) = value {
                out.push(flag.to_string());
                out.push(v.clone());
            }
        }
        out
    }

    /// The names this command line sets.
    pub fn names(&self) -> occ_graph::LogNames {
        occ_graph::LogNames {
            points_topic: self.points_topic.clone(),
            tf_topic: self.tf_topic.clone(),
            boxes_topic: self.boxes_topic.clone(),
            world_frame: self.world_frame.clone(),
            sensor_frame: self.sensor_frame.clone(),
        }
    }

    /// Sets them on `graph`'s ingest nodes, and returns the topics a reader of the log
    /// uses: the command line's, else the graph's, else the defaults.
    pub fn apply(&self, graph: &mut occ_graph::Graph) -> occ_log::LogTopics {
        graph.set_ingest_topics(&self.names());
        log_topics(&graph.ingest_topics())
    }
}

/// `names` over the defaults of [`occ_log::LogTopics`].
pub fn log_topics(names: &occ_graph::LogNames) -> occ_log::LogTopics {
    let d = occ_log::LogTopics::default();
    occ_log::LogTopics {
        points: names.points_topic.clone().unwrap_or(d.points),
        tf: names.tf_topic.clone().unwrap_or(d.tf),
        boxes: names.boxes_topic.clone().unwrap_or(d.boxes),
        world_frame: names.world_frame.clone().unwrap_or(d.world_frame),
        sensor_frame: names.sensor_frame.clone().unwrap_or(d.sensor_frame),
    }
}

/// `occ run | replay | profile`.
#[derive(Debug, Args)]
pub struct GraphArgs {
    /// The graph file (TOML).
    pub graph: PathBuf,
    /// The log that ingest replays (sets every log-reading ingest node's `log`).
    #[arg(long)]
    pub log: Option<PathBuf>,
    /// Write the latency report (JSON) here; `occ profile` defaults to latency.json.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Draw latency over time with its histogram here (.png or .svg); `occ profile`
    /// defaults to latency.svg.
    #[arg(long)]
    pub plot: Option<PathBuf>,
    /// Stop the graph after this long (seconds); default: until the log ends or Ctrl-C.
    #[arg(long, value_parser = parse_duration_s)]
    pub duration: Option<f64>,
    /// Override the ingest pace: realtime, x<N> or lockstep.
    #[arg(long)]
    pub pace: Option<String>,
    /// Folder of the stage binaries (default: next to `occ`).
    #[arg(long)]
    pub bin_dir: Option<PathBuf>,
    /// Serve the graph's health in the Prometheus text format at http://ADDR/metrics while
    /// it runs (per-chain latency histograms, misses, drops; per-stage restarts, hangs,
    /// heartbeats), e.g. 127.0.0.1:9464. Nothing listens without it.
    #[arg(long, value_name = "ADDR")]
    pub metrics: Option<std::net::SocketAddr>,
    /// Stream the graph live to Foxglove: the recorder node serves what it records
    /// (forecasts and freespace as `foxglove.Grid`, plans as `SceneUpdate`, the critic's
    /// metrics, the per-plan latency) over a Foxglove WebSocket server at ADDR; `--live`
    /// alone binds the loopback's 127.0.0.1:8765. Open `ws://ADDR` in Foxglove. The graph
    /// needs a recorder node.
    #[arg(long, value_name = "ADDR", num_args = 0..=1, default_missing_value = "127.0.0.1:8765")]
    pub live: Option<std::net::SocketAddr>,
    #[command(flatten)]
    pub topics: TopicArgs,
}

/// `occ train`.
#[derive(Debug, Args)]
pub struct TrainArgs {
    /// The train graph file (TOML), e.g. deploy/train.toml.
    pub graph: PathBuf,
    /// Logs to train on, replayed in this order every epoch.
    #[arg(long = "log", required = true, num_args = 1..)]
    pub logs: Vec<PathBuf>,
    /// Output folder: checkpoint.safetensors, model.onnx, train.jsonl.
    #[arg(long)]
    pub out: PathBuf,
    /// Passes over the logs.
    #[arg(long, default_value_t = 1)]
    pub epochs: u32,
    /// Continue from the checkpoint in --out.
    #[arg(long)]
    pub resume: bool,
    /// Folder of the stage binaries (default: next to `occ`).
    #[arg(long)]
    pub bin_dir: Option<PathBuf>,
    #[command(flatten)]
    pub topics: TopicArgs,
    /// Data-parallel training on this machine: N workers, each its own graph over its share
    /// of the runs (run i of the (epoch, log) pairs goes to worker i mod N), the gradients
    /// summed every batch, so the batch is N x the graph's `--accumulate`. Each worker
    /// writes `OUT/rank-R`; the model is `OUT/model.onnx`.
    #[arg(long, conflicts_with_all = ["rank", "world"], value_parser = clap::value_parser!(u32).range(1..=256))]
    pub workers: Option<u32>,
    /// Data-parallel training across machines: this worker's rank, 0..world (with --world
    /// and --coordinator). Rank 0 hosts the rendezvous.
    #[arg(long, requires = "world")]
    pub rank: Option<u32>,
    /// Data-parallel training across machines: the number of workers.
    #[arg(long, requires_all = ["rank", "coordinator"], value_parser = clap::value_parser!(u32).range(1..=256))]
    pub world: Option<u32>,
    /// `HOST:PORT` of rank 0's rendezvous (rank 0 listens on PORT on every interface).
    #[arg(long)]
    pub coordinator: Option<String>,
    /// The host the other workers reach this one at [default: this machine's host name].
    #[arg(long)]
    pub advertise: Option<String>,
    /// This worker's data port, where the other workers connect [default: the
    /// coordinator's port + 1 + rank].
    #[arg(long)]
    pub data_port: Option<u16>,
    /// The most a rendezvous or one all-reduce may take, in seconds; a worker that does not
    /// take part in time (dead, or cut off) stops the job with an error.
    #[arg(long, default_value_t = 120, value_parser = clap::value_parser!(u64).range(1..=86_400))]
    pub collective_timeout_s: u64,
}

/// `occ eval`.
#[derive(Debug, Args)]
pub struct EvalArgs {
    /// The eval graph file (TOML), e.g. deploy/eval.toml.
    pub graph: PathBuf,
    /// Logs to evaluate on (also accepted as --log).
    pub logs: Vec<PathBuf>,
    /// More logs (the same as the positional ones).
    #[arg(long = "log", num_args = 1..)]
    pub log: Vec<PathBuf>,
    /// The ONNX model the forecaster runs, or `persistence` for the baseline.
    #[arg(long)]
    pub model: String,
    /// How the model's head is read: ours or il (occupancy logits), ff (freespace logits).
    /// Default: what the model's metadata says, else ours.
    #[arg(long)]
    pub variant: Option<String>,
    /// Write the report (JSON) here.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Draw figures (PNG) of chosen frames into this folder.
    #[arg(long)]
    pub figures: Option<PathBuf>,
    /// The sweeps to draw (ids, comma-separated; default: three evaluated forecasts per log).
    #[arg(long, value_delimiter = ',')]
    pub frames: Option<Vec<u64>>,
    /// The planner's weight of its prior toward the current speed and curvature (the
    /// scorer's `--prior-weight`, cost per metre per waypoint), for a model whose weight
    /// was chosen on validation (RESULTS.md). Default: the graph file's scorer `args`,
    /// else the scorer's default.
    #[arg(long)]
    pub prior_weight: Option<f64>,
    /// The planner's prior (the scorer's `--prior`): `constant-speed`, keeping the current
    /// speed and curvature, or `constant-accel`, keeping the current acceleration too.
    /// Default: the graph file's scorer `args`, else `constant-speed`.
    #[arg(long)]
    pub prior: Option<occ_plan::PriorModel>,
    /// Keep the recording (forecasts and ground-truth freespace as foxglove.Grid, plans,
    /// metrics) here; with several logs, FILE_<k>.mcap per log.
    #[arg(long)]
    pub record: Option<PathBuf>,
    /// Folder of the stage binaries (default: next to `occ`).
    #[arg(long)]
    pub bin_dir: Option<PathBuf>,
    /// Graphs run at once, one log each (each with its own transport prefix). The logs'
    /// results are merged in the order given, so the report is the one a single worker
    /// writes.
    #[arg(long, default_value_t = 1)]
    pub workers: usize,
    #[command(flatten)]
    pub topics: TopicArgs,
}

/// `occ export`.
#[derive(Debug, Args)]
pub struct ExportArgs {
    /// Grid profile the network is built for: cpu, cpu_ahead or reference.
    #[arg(long, default_value = "cpu")]
    pub profile: String,
    /// A checkpoint (safetensors) of `occ train`; without it, the seeded initial weights.
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// Seed of the initial weights (without --checkpoint).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Output ONNX file.
    #[arg(long)]
    pub out: PathBuf,
}

/// `occ recover`.
#[derive(Debug, Args)]
pub struct RecoverArgs {
    /// The cut MCAP file.
    pub input: PathBuf,
    /// Where the complete copy goes.
    #[arg(long)]
    pub out: PathBuf,
}

/// `occ calibrate`.
#[derive(Debug, Args)]
pub struct CalibrateArgs {
    /// The ONNX model to calibrate.
    #[arg(long)]
    pub model: PathBuf,
    /// `occ eval --json` report of that model on validation logs (never the test logs).
    #[arg(long)]
    pub eval: PathBuf,
    /// The calibrated model to write.
    #[arg(long)]
    pub out: PathBuf,
    /// A horizon's offset leaves 0 only when it gains at least this much mean F1 on the
    /// report's logs (F1 points / 100), so noise does not move a threshold.
    #[arg(long, default_value_t = 0.001)]
    pub min_gain: f64,
}

/// `occ check`.
#[derive(Debug, Args)]
pub struct CheckArgs {
    /// The graph file (TOML).
    pub graph: PathBuf,
}

/// `occ bank`.
#[derive(Debug, Args)]
pub struct BankArgs {
    /// Logs whose ego trajectories become the bank.
    #[arg(long = "log", required = true, num_args = 1..)]
    pub logs: Vec<PathBuf>,
    /// Output bank file (JSON).
    #[arg(long, default_value = "bank.json")]
    pub out: PathBuf,
    /// Grid profile whose horizons the trajectories use.
    #[arg(long, default_value = "cpu")]
    pub profile: String,
    #[command(flatten)]
    pub topics: TopicArgs,
}

/// `occ sim`.
#[derive(Debug, Args)]
pub struct SimArgs {
    /// Scenario: highway, urban or parking.
    #[arg(long, default_value = "urban")]
    pub scenario: String,
    /// Seed of the scene and the sensor noise; the same seed gives the same file.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Length of the log, seconds ("20" or "20s").
    #[arg(long, default_value = "20", value_parser = parse_duration_s)]
    pub duration: f64,
    /// Output MCAP file.
    #[arg(long, default_value = "sim.mcap")]
    pub out: PathBuf,
    /// Standard deviation of the range noise, metres.
    #[arg(long)]
    pub noise_m: Option<f64>,
    /// Probability that a return is dropped.
    #[arg(long)]
    pub dropout: Option<f64>,
    /// The LiDAR: sim32 (32 beams, -30..+10 degrees, the default), hdl64 (a Velodyne
    /// HDL-64E-like table, +2..-24.3 degrees, up to 131k points a sweep) or os128 (an Ouster
    /// OS1-128-like table, +-22.5 degrees, up to 262k points a sweep)
    #[arg(long, default_value = "sim32")]
    pub lidar: String,
    /// The sensor's height above the road, metres (default 1.84)
    #[arg(long)]
    pub mount_height_m: Option<f64>,
    /// The sensor's pitch, degrees (positive: nose down; default 0)
    #[arg(long, allow_hyphen_values = true)]
    pub pitch_deg: Option<f64>,
    /// Number of LiDAR beams, evenly spaced over the sensor's vertical field (replaces a
    /// beam table).
    #[arg(long)]
    pub beams: Option<usize>,
    /// Azimuth steps per revolution.
    #[arg(long)]
    pub azimuth_steps: Option<usize>,
    /// The topics and frames to write the log with.
    #[command(flatten)]
    pub topics: TopicArgs,
    /// foxglove (protobuf, occ's frames; the default) or ros2 (a rosbag2 MCAP:
    /// sensor_msgs/msg/PointCloud2 and tf2_msgs/msg/TFMessage in CDR, ROS's frames).
    #[arg(long, default_value = "foxglove")]
    pub format: String,
}

/// `occ inspect`.
#[derive(Debug, Args)]
pub struct InspectArgs {
    /// The MCAP log.
    pub log: PathBuf,
    #[command(flatten)]
    pub topics: TopicArgs,
    /// Also draw a bird's-eye view of one sweep with its boxes into this PNG.
    #[arg(long)]
    pub png: Option<PathBuf>,
    /// The sweep to draw (index among the usable sweeps; default: the middle one).
    #[arg(long)]
    pub sweep: Option<usize>,
}

/// `occ demo`.
#[derive(Debug, Args)]
pub struct DemoArgs {
    /// Length of the simulated log, seconds.
    #[arg(long, default_value = "20", value_parser = parse_duration_s)]
    pub duration: f64,
    /// Output folder for the log and reports.
    #[arg(long, default_value = "occ-demo")]
    pub out: PathBuf,
    /// Scenario.
    #[arg(long, default_value = "urban")]
    pub scenario: String,
    /// Seed.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Replay pace: realtime (the default), x<N> or lockstep.
    #[arg(long, default_value = "realtime")]
    pub pace: String,
    /// The simulated LiDAR: sim32 (the default), hdl64 or os128 (as `occ sim --lidar`).
    #[arg(long, default_value = "sim32")]
    pub lidar: String,
    /// The sensor's height above the road, metres (default 1.84).
    #[arg(long)]
    pub mount_height_m: Option<f64>,
    /// The forecaster's ONNX model, or `persistence`; default: the shipped `cpu` model
    /// (deploy/models/cpu_cal.onnx, built into occ).
    #[arg(long)]
    pub model: Option<String>,
    /// Folder of the stage binaries (default: next to `occ`).
    #[arg(long)]
    pub bin_dir: Option<PathBuf>,
}

/// `occ bench`.
#[derive(Debug, Args)]
pub struct BenchArgs {
    /// Which benchmark.
    #[command(subcommand)]
    pub which: BenchWhich,
}

/// Benchmarks.
#[derive(Debug, Subcommand)]
pub enum BenchWhich {
    /// Voxelizer: sweeps per second with a full history.
    Voxelize(VoxelizeBenchArgs),
    /// Simulator: seconds of log generated per second.
    Sim(SimBenchArgs),
    /// Raycaster-critic kernels: rays and cell visits per second, the critic step.
    Raycast(RaycastBenchArgs),
    /// Planner: sampling and scoring candidates, milliseconds per frame.
    Plan(PlanBenchArgs),
    /// Shared-memory tensor hand-off against a copy through a Unix socket.
    Transport(TransportBenchArgs),
    /// Forecaster backends: milliseconds per forecast.
    Forecast(ForecastBenchArgs),
    /// The trainable network: milliseconds per training forward and backward.
    Train(TrainBenchArgs),
    /// Data-parallel training's all-reduce: milliseconds per sum of one batch's gradients
    /// between `--world` processes on this machine (occ-collective over loopback TCP).
    Allreduce(AllreduceBenchArgs),
}

/// `occ bench allreduce`.
#[derive(Debug, Args)]
pub struct AllreduceBenchArgs {
    /// Values (f32) per all-reduce [default: the `cpu` network's 126,806 parameters].
    #[arg(long, default_value_t = 126_806, value_parser = clap::value_parser!(u64).range(1..=(1u64 << 28)))]
    pub values: u64,
    /// All-reduces timed (after 3 untimed).
    #[arg(long, default_value_t = 50, value_parser = clap::value_parser!(u64).range(1..=100_000))]
    pub iters: u64,
    /// Processes taking part.
    #[arg(long, default_value_t = 2, value_parser = clap::value_parser!(u32).range(2..=16))]
    pub world: u32,
    /// Internal: this process is rank R of a benchmark started by rank 0.
    #[arg(long, hide = true)]
    pub child_rank: Option<u32>,
    /// Internal: the benchmark's coordinator port.
    #[arg(long, hide = true)]
    pub port: Option<u16>,
}

/// `occ chart`.
#[derive(Debug, Args)]
pub struct ChartArgs {
    /// Reports of `occ eval --json`, each as LABEL=FILE.json (or FILE.json, labelled by
    /// its model).
    #[arg(required = true, num_args = 1..)]
    pub reports: Vec<String>,
    /// The figure: PNG when it ends in .png, SVG otherwise.
    #[arg(long)]
    pub out: PathBuf,
}

/// `occ bench train`.
#[derive(Debug, Args)]
pub struct TrainBenchArgs {
    /// Grid profile: reference or cpu.
    #[arg(long, default_value = "cpu")]
    pub profile: String,
    /// Timed samples (after one untimed warm-up).
    #[arg(long, default_value_t = 10)]
    pub iters: usize,
    /// Layers of the training forward: fused (3x3 and transposed convolutions, batch
    /// norm with ReLU, each one op with its own backward), gemm (matrix products of burn
    /// ops) or burn (burn's own conv modules), to time one against another.
    #[arg(long, default_value = "fused")]
    pub conv: String,
    /// Threads of the CPU backend's pool.
    #[arg(long, default_value_t = 1)]
    pub threads: usize,
    /// glibc's allocator: kept (the trainer's thresholds, `occ_model::alloc`) or default
    /// (glibc's own), to time one against the other.
    #[arg(long, default_value = "kept")]
    pub malloc: String,
    /// Networks trained at once, one a thread (each with its own pool of --threads): 2
    /// shows whether two trainings in one process slow each other. samples_per_s counts
    /// them all.
    #[arg(long, default_value_t = 1)]
    pub copies: usize,
    /// Threads of the backward worker: each sample's backward runs on a thread of its own
    /// beside the next sample's forward (as the trainer's `--backward-threads`); 0 runs
    /// it after the forward on the same thread. samples_per_s is then from the wall time.
    #[arg(long, default_value_t = 0)]
    pub backward_threads: usize,
}

/// `occ bench forecast`.
#[derive(Debug, Args)]
pub struct ForecastBenchArgs {
    /// Grid profile: reference or cpu.
    #[arg(long, default_value = "cpu")]
    pub profile: String,
    /// An ONNX model to time with tract; without it the persistence baseline is timed.
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Timed forecasts.
    #[arg(long, default_value_t = 20)]
    pub iters: usize,
    /// tract threads (ONNX only).
    #[arg(long, default_value_t = 1)]
    pub threads: usize,
    /// Also time every operator of tract's optimised plan once (ONNX only): one line per
    /// operator kind, `"bench": "forecast.onnx.op"`, with `ms` and `nodes`.
    #[arg(long)]
    pub ops: bool,
}

/// `occ bench transport`.
#[derive(Debug, Args)]
pub struct TransportBenchArgs {
    /// Tensor size in bytes (default: a reference forecast, 2 x 7 x 704 x 400 f32 = 15.8 MB,
    /// rounded up to the 22.5 MB of the figure).
    #[arg(long, default_value_t = 22_500_000)]
    pub bytes: usize,
    /// Hand-offs timed.
    #[arg(long, default_value_t = 200)]
    pub iters: usize,
    /// Threads (publisher and subscriber are one thread each; other values are refused).
    #[arg(long, default_value_t = 2)]
    pub threads: usize,
}

/// `occ bench plan`.
#[derive(Debug, Args)]
pub struct PlanBenchArgs {
    /// Grid profile: reference or cpu.
    #[arg(long, default_value = "cpu")]
    pub profile: String,
    /// Candidates per frame.
    #[arg(long, default_value_t = 2000)]
    pub candidates: usize,
    /// Timed frames.
    #[arg(long, default_value_t = 300)]
    pub iters: usize,
    /// Where the occupancy is read: `cell` (the paper's cost) or `footprint` (the scorer's
    /// `--occupancy-read footprint`).
    #[arg(long, default_value = "cell", value_parser = ["cell", "footprint"])]
    pub occupancy_read: String,
    /// Threads (the planner runs on one; other values are refused).
    #[arg(long, default_value_t = 1)]
    pub threads: usize,
}

/// `occ bench raycast`.
#[derive(Debug, Args)]
pub struct RaycastBenchArgs {
    /// Grid profile: reference or cpu.
    #[arg(long, default_value = "reference")]
    pub profile: String,
    /// Points per sweep (one sweep per horizon).
    #[arg(long, default_value_t = 100_000)]
    pub points: usize,
    /// Timed calls per kernel.
    #[arg(long, default_value_t = 7)]
    pub iters: usize,
    /// Threads; without it each kernel runs with 1 and then 2 threads.
    #[arg(long)]
    pub threads: Option<usize>,
    /// Only kernels whose name contains this text (e.g. critic_step).
    #[arg(long)]
    pub only: Option<String>,
}

/// `occ bench voxelize`.
#[derive(Debug, Args)]
pub struct VoxelizeBenchArgs {
    /// Grid profile: reference or cpu.
    #[arg(long, default_value = "reference")]
    pub profile: String,
    /// Points per sweep.
    #[arg(long, default_value_t = 100_000)]
    pub points: usize,
    /// Timed frames.
    #[arg(long, default_value_t = 40)]
    pub iters: usize,
    /// Threads (the voxelizer runs on one; other values are refused).
    #[arg(long, default_value_t = 1)]
    pub threads: usize,
}

/// `occ bench sim`.
#[derive(Debug, Args)]
pub struct SimBenchArgs {
    /// Scenario.
    #[arg(long, default_value = "urban")]
    pub scenario: String,
    /// Seconds of log to generate.
    #[arg(long, default_value = "60", value_parser = parse_duration_s)]
    pub duration: f64,
    /// Threads (the simulator runs on one; other values are refused).
    #[arg(long, default_value_t = 1)]
    pub threads: usize,
}

/// Parses a duration in seconds: `20`, `20s`, `1.5`, `1500ms`.
/// The longest duration a command accepts, seconds (a year): longer ones overflow the
/// clocks' nanoseconds.
pub const MAX_DURATION_S: f64 = 365.0 * 24.0 * 3600.0;

pub fn parse_duration_s(text: &str) -> Result<f64, String> {
    let t = text.trim();
    let (number, scale) = if let Some(ms) = t.strip_suffix("ms") {
        (ms, 1e-3)
    } else if let Some(s) = t.strip_suffix('s') {
        (s, 1.0)
    } else if let Some(m) = t.strip_suffix("min") {
        (m, 60.0)
    } else {
        (t, 1.0)
    };
    let v: f64 = number
        .trim()
        .parse()
        .map_err(|_| format!("{text:?} is not a duration (examples: 20, 20s, 1500ms)"))?;
    if !(v.is_finite() && v > 0.0) {
        return Err(format!("duration {text:?} must be positive"));
    }
    let seconds = v * scale;
    if seconds > MAX_DURATION_S {
        return Err(format!(
            "duration {text:?} is longer than {MAX_DURATION_S} s (a year)"
        ));
    }
    Ok(seconds)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn durations_parse_with_and_without_units() {
        assert_eq!(parse_duration_s("20"), Ok(20.0));
        assert_eq!(parse_duration_s("20s"), Ok(20.0));
        assert_eq!(parse_duration_s("1500ms"), Ok(1.5));
        assert_eq!(parse_duration_s("2min"), Ok(120.0));
        assert!(parse_duration_s("abc").is_err());
        assert!(parse_duration_s("-3").is_err());
        assert!(parse_duration_s("0").is_err());
        // `occ replay --duration 1e20` once panicked after the graph had started
        let err = parse_duration_s("1e20").unwrap_err();
        assert!(err.contains("longer than"), "{err}");
        assert_eq!(parse_duration_s("86400"), Ok(86400.0));
    }

    #[test]
    fn cli_definition_is_consistent() {
        use clap::CommandFactory;
        Cli::command().debug_assert();
    }
}
