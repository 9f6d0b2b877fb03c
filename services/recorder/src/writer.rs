//! The MCAP-writing core of the recorder, independent of the transport: tensors and headers
//! in, Foxglove and occ protobuf messages out.

use std::collections::BTreeMap;
use std::f64::consts::FRAC_PI_2;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use foxglove::Encode;
use foxglove::messages as fg;
use foxglove::messages::packed_element_field::NumericType;
use occ_geom::{Grid, Profile};
use occ_graph::{METRICS_PER_HORIZON, METRICS_VALUES_PER_HORIZON, PLAN_WAYPOINT_VALUES};
use occ_msg::{FrameFlags, TensorHeader};
use prost::bytes::Bytes;

use crate::proto::{ForecastMetrics, HorizonMetrics, PlanLatency};
use crate::quantize::OccupancyTable;

/// Occupancy probability of each forecast: `foxglove.Grid`, one uint8 field per horizon
/// (`p_0.0s`, `p_0.5s`, ...) holding `round(sigmoid(logit) * 255)`, so `value / 255` is the
/// probability ([`occupancy_u8`]). Every `grids_every`-th sweep ([`RecordingOptions`]).
pub const TOPIC_OCCUPANCY: &str = "/occ/forecast/occupancy";
/// The residual cost head of each forecast: `foxglove.Grid`, float32 `cost_0.0s`, ... Every
/// `cost_every`-th sweep ([`RecordingOptions`]).
pub const TOPIC_COST: &str = "/occ/forecast/cost";
/// The critic's ground-truth freespace: `foxglove.Grid`, int8 `freespace_0.0s`, ... (-1 free,
/// 0 unknown, 1 occupied). Every `grids_every`-th sweep ([`RecordingOptions`]).
pub const TOPIC_FREESPACE: &str = "/occ/freespace";
/// The plan: `foxglove.SceneUpdate`, entity [`PLAN_ENTITY_ID`] with a line strip and arrows.
pub const TOPIC_PLAN: &str = "/occ/plan";
/// The critic's metrics: `occ.ForecastMetrics`.
pub const TOPIC_METRICS: &str = "/occ/metrics";
/// Per-plan latency: `occ.PlanLatency` (the only wall-clock-derived values).
pub const TOPIC_LATENCY: &str = "/occ/latency";
/// Every topic, in channel order (channels are registered in this order at creation).
/// The raw points of each sweep (`foxglove.PointCloud`, x / y / z / intensity float32 in the
/// sensor frame): streamed to the live view only, never recorded (a recording of every
/// sweep's points would be the log itself).
pub const TOPIC_POINTS: &str = "/occ/points";
/// The live view's channel index of [`TOPIC_POINTS`], after the recorded topics.
const LIVE_CH_POINTS: usize = TOPICS.len();

pub const TOPICS: [&str; 6] = [
    TOPIC_OCCUPANCY,
    TOPIC_COST,
    TOPIC_FREESPACE,
    TOPIC_PLAN,
    TOPIC_METRICS,
    TOPIC_LATENCY,
];

/// Name of the metadata record that holds the graph file and the grid.
pub const GRAPH_METADATA: &str = "occ.graph";
/// Name of the metadata record that holds the critic's run summary (written when it arrives).
pub const METRICS_SUMMARY_METADATA: &str = "occ.metrics.summary";
/// The id of the plan's scene entity (stable, so each update replaces the last).
pub const PLAN_ENTITY_ID: &str = "plan";
/// The default frame of every message: the sensor frame of the present sweep.
pub const DEFAULT_FRAME: &str = "lidar";

/// The `library` string in the MCAP header: fixed, so equal content gives equal bytes.
const LIBRARY: &str = concat!("occ-recorder/", env!("CARGO_PKG_VERSION"));

const NS_PER_S: i64 = 1_000_000_000;

/// How the occupancy fields encode a probability, stored as `occupancy_encoding` in the
/// [`GRAPH_METADATA`] record.
pub const OCCUPANCY_ENCODING: &str = "uint8 round(sigmoid(logit) * 255); probability = value / 255";

/// Which grids a recording keeps, and how hard it compresses. Selection is by `sweep_id`
/// only (`sweep_id % every == 0`; `every = 0` keeps none, 1 keeps all), so two replays of a
/// log keep the same grids. Plans, metrics and latency are always written.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RecordingOptions {
    /// Occupancy and freespace grids: every `grids_every`-th sweep.
    pub grids_every: u64,
    /// Residual-cost grids: every `cost_every`-th sweep (the persistence forecaster's cost is
    /// all zeros, and a learned one changes slowly).
    pub cost_every: u64,
    /// zstd level of the chunks (1 is zstd's fastest positive level; 0 would be zstd's
    /// default, 3).
    pub zstd_level: u32,
}

impl RecordingOptions {
    /// The defaults of the recorder's flags: every occupancy and freespace grid, every
    /// [`DEFAULT_COST_EVERY`]-th cost grid, zstd level [`DEFAULT_ZSTD_LEVEL`].
    pub const DEFAULT: Self = Self {
        grids_every: 1,
        cost_every: DEFAULT_COST_EVERY,
        zstd_level: DEFAULT_ZSTD_LEVEL,
    };

    /// Every grid (`grids_every = cost_every = 1`).
    pub const ALL: Self = Self {
        grids_every: 1,
        cost_every: 1,
        zstd_level: DEFAULT_ZSTD_LEVEL,
    };

    /// Whether the occupancy and freespace grids of `sweep_id` are written.
    pub fn writes_grids(&self, sweep_id: u64) -> bool {
        every(self.grids_every, sweep_id)
    }

    /// Whether the cost grid of `sweep_id` is written.
    pub fn writes_cost(&self, sweep_id: u64) -> bool {
        every(self.cost_every, sweep_id)
    }
}

impl Default for RecordingOptions {
    fn default() -> Self {
        Self::DEFAULT
    }
}

/// The default of `--cost-every`.
pub const DEFAULT_COST_EVERY: u64 = 10;
/// The zstd level of the chunks: zstd's fastest positive level (the mcap writer takes no
/// negative levels; its 0 means zstd's default, 3). On the cpu profile's grids level 3 took
/// 10-40% longer and its files were no smaller (`examples/grid_timing.rs`).
pub const DEFAULT_ZSTD_LEVEL: u32 = 1;

fn every(n: u64, sweep_id: u64) -> bool {
    n != 0 && sweep_id.is_multiple_of(n)
}

/// Why recording failed or an input was refused.
#[derive(Debug, thiserror::Error)]
pub enum RecorderError {
    /// The readable part of a cut recording could not be copied into the new one.
    #[error(
        "copying the recording cut by a restart into {path}: {reason} (after {copied} messages)"
    )]
    Continue {
        /// The new recording.
        path: PathBuf,
        /// Messages copied before the failure.
        copied: u64,
        /// What failed.
        reason: String,
    },
    /// The recording file (or its folder) cannot be created.
    #[error("cannot create the recording {path}: {source}")]
    Create {
        /// The recording's path.
        path: PathBuf,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
    /// Writing the recording failed (disk full, I/O error).
    #[error("writing the recording {path} failed ({what}): {source}")]
    Write {
        /// The recording's path.
        path: PathBuf,
        /// What was being written.
        what: String,
        /// The MCAP or I/O error.
        #[source]
        source: mcap::McapError,
    },
    /// A message could not be encoded.
    #[error("cannot encode a message for {topic}: {reason}")]
    Encode {
        /// The topic.
        topic: &'static str,
        /// The encoder's error.
        reason: String,
    },
    /// The live view's server or a channel of it could not be started.
    #[error("--live {addr}: the Foxglove WebSocket server did not start: {reason}")]
    Live {
        /// The address asked for.
        addr: String,
        /// Why.
        reason: String,
    },
    /// An input sample does not fit the recording's grid or contract; it is skipped.
    #[error("{topic}: sample of sweep {sweep_id} skipped: {reason}")]
    BadInput {
        /// The topic it was meant for.
        topic: &'static str,
        /// The sample's lineage.
        sweep_id: u64,
        /// What is wrong with it.
        reason: String,
    },
}

impl RecorderError {
    /// Whether this is a refused input (a counted skip), not a failure of the recording.
    pub fn is_bad_input(&self) -> bool {
        matches!(self, Self::BadInput { .. })
    }
}

/// The graph a recording came from, stored in the [`GRAPH_METADATA`] record.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct GraphRecord {
    /// The graph file's path as given (empty when unknown).
    pub file: String,
    /// The graph file's full text (empty when unknown).
    pub text: String,
    /// The graph hash the stages were started with.
    pub hash: String,
}

/// Inputs accepted, messages written per topic, and inputs recorded with a fallback.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct RecordingCounts {
    /// Forecasts accepted (whether or not their grids were selected).
    pub forecasts: u64,
    /// Occupancy grids written (forecasts selected by `grids_every`).
    pub occupancy: u64,
    /// Cost grids written (forecasts selected by `cost_every`).
    pub cost: u64,
    /// Freespace grids accepted (whether or not selected).
    pub freespace_received: u64,
    /// Freespace grids written (selected by `grids_every`).
    pub freespace: u64,
    /// Plans.
    pub plans: u64,
    /// Metrics messages (evaluations and the summary).
    pub metrics: u64,
    /// Latency messages.
    pub latency: u64,
    /// Grids whose header carried no usable `grid_from_sensor` (not a 2D similarity), placed
    /// with the recorder's own grid instead.
    pub grid_pose_fallbacks: u64,
    /// Messages not written because the part copied from a cut recording already held
    /// them ([`RecordingWriter::continue_from`]).
    pub repeats: u64,
}

/// What [`RecordingWriter::continue_from`] copied.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Continued {
    /// Messages copied.
    pub messages: u64,
    /// The newest log time copied, nanoseconds.
    pub newest_log_time_ns: Option<u64>,
    /// The file ended in a cut or damaged record (or was no MCAP file at all).
    pub cut: bool,
}

#[derive(Debug, Clone, Copy)]
struct Channel {
    id: u16,
    sequence: u32,
}

const CH_OCCUPANCY: usize = 0;
const CH_COST: usize = 1;
const CH_FREESPACE: usize = 2;
const CH_PLAN: usize = 3;
const CH_METRICS: usize = 4;
const CH_LATENCY: usize = 5;

/// Writes a recording: MCAP with zstd chunks, `foxglove.Grid` maps, a `foxglove.SceneUpdate`
/// plan, `occ.ForecastMetrics` and `occ.PlanLatency`, the graph in the metadata.
///
/// Every message's log time and publish time are the sample's `sensor_time_ns`; channels are
/// registered at creation in [`TOPICS`] order; compression is single-threaded. Grids are kept
/// by `sweep_id` as [`RecordingOptions`] say. The same calls with the same options in the same
/// order give the same bytes.
pub struct RecordingWriter {
    path: PathBuf,
    mcap: mcap::Writer<BufWriter<File>>,
    grid: Grid,
    frame_id: String,
    labels: Vec<String>,
    options: RecordingOptions,
    channels: [Channel; 6],
    buf: Vec<u8>,
    counts: RecordingCounts,
    /// The live view (`--live`), fed every message as it is written.
    live: Option<crate::live::LiveSink>,
    /// Per channel, the newest log time copied from a cut recording
    /// ([`Self::continue_from`]).
    copied_until_ns: [Option<u64>; 6],
}

impl std::fmt::Debug for RecordingWriter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RecordingWriter")
            .field("path", &self.path)
            .field("frame_id", &self.frame_id)
            .field("options", &self.options)
            .field("counts", &self.counts)
            .finish_non_exhaustive()
    }
}

/// A horizon in seconds as a field-name suffix: `0.0s`, `0.5s`, `0.25s`.
pub fn horizon_label(horizon_ms: u64) -> String {
    let s = horizon_ms as f64 / 1000.0;
    if horizon_ms.is_multiple_of(100) {
        format!("{s:.1}s")
    } else if horizon_ms.is_multiple_of(10) {
        format!("{s:.2}s")
    } else {
        format!("{s:.3}s")
    }
}

/// The profile name of a grid, or `custom`.
pub fn profile_name(grid: &Grid) -> &'static str {
    Profile::ALL
        .into_iter()
        .find(|p| Grid::profile(*p) == *grid)
        .map_or("custom", Profile::name)
}

/// Numerically stable logistic function, in f64: monotone over f32 inputs (in f32 its rounding
/// makes it step back by an ulp here and there).
fn sigmoid(x: f64) -> f64 {
    if x >= 0.0 {
        1.0 / (1.0 + (-x).exp())
    } else {
        let e = x.exp();
        e / (1.0 + e)
    }
}

/// An occupancy logit as the recorded uint8: `round(sigmoid(logit) * 255)` (in f64, halves
/// rounding up), so `value / 255` is the probability; 0 below about -6.23 and 255 above +6.23;
/// NaN gives 0. The writer computes it by table lookup, equal for every f32.
pub fn occupancy_u8(logit: f32) -> u8 {
    // a float-to-int `as` saturates, and maps NaN to 0
    (sigmoid(f64::from(logit)) * 255.0).round() as u8
}

fn timestamp(time_ns: i64) -> Option<fg::Timestamp> {
    if time_ns < 0 {
        return None;
    }
    let sec = u32::try_from(time_ns / NS_PER_S).ok()?;
    let nsec = u32::try_from(time_ns % NS_PER_S).ok()?;
    fg::Timestamp::new_checked(sec, nsec)
}

fn yaw_pose(x: f64, y: f64, z: f64, yaw_rad: f64) -> fg::Pose {
    let half = 0.5 * yaw_rad;
    fg::Pose {
        position: Some(fg::Vector3 { x, y, z }),
        orientation: Some(fg::Quaternion {
            x: 0.0,
            y: 0.0,
            z: half.sin(),
            w: half.cos(),
        }),
    }
}

/// Where a grid lies in the sensor frame: the pose of its corner cell's outer corner, and the
/// cell size. `None` unless `grid_from_sensor`'s x-y block is a finite 2D similarity (uniform
/// scale, rotation about z) that does not mix in z.
fn grid_placement(m: &[f32; 12]) -> Option<(fg::Pose, f64)> {
    let [a, b, c0, tx, c, d, c1, ty] =
        [m[0], m[1], m[2], m[3], m[4], m[5], m[6], m[7]].map(f64::from);
    if ![a, b, c, d, tx, ty].iter().all(|v| v.is_finite()) {
        return None;
    }
    let scale = a.hypot(b);
    // a, b finite, so scale is finite and >= 0
    if scale <= 0.0 {
        return None;
    }
    let tol = 1e-4 * scale;
    if (a - d).abs() > tol || (b + c).abs() > tol || c0.abs() > tol || c1.abs() > tol {
        return None;
    }
    // cell = A p + t with A = R(yaw)^T / cell_m, so p = cell_m^2 A^T (cell - t)
    let cell_m = 1.0 / scale;
    let yaw = b.atan2(a);
    let k = cell_m * cell_m;
    let x0 = -k * (a * tx + c * ty);
    let y0 = -k * (b * tx + d * ty);
    Some((yaw_pose(x0, y0, 0.0, yaw), cell_m))
}

impl RecordingWriter {
    /// [`Self::with_options`] with [`RecordingOptions::DEFAULT`].
    pub fn new(
        path: &Path,
        graph: &GraphRecord,
        grid: &Grid,
        frame_id: &str,
    ) -> Result<Self, RecorderError> {
        Self::with_options(path, graph, grid, frame_id, RecordingOptions::DEFAULT)
    }

    /// Creates (or truncates) the recording at `path`, creating its folder, and writes the
    /// header, every channel (in [`TOPICS`] order) and the [`GRAPH_METADATA`] record: keys
    /// `file`, `text`, `graph_hash`, `profile`, `frame_id`, `grid.length`, `grid.width`,
    /// `grid.cell_m`, `grid.x_min_m`, `grid.y_min_m`, `grid.horizons_ms`, `grids_every`,
    /// `cost_every`, `occupancy_encoding` ([`OCCUPANCY_ENCODING`]). Messages are in `frame_id`
    /// (the sensor frame of each sample's present sweep).
    pub fn with_options(
        path: &Path,
        graph: &GraphRecord,
        grid: &Grid,
        frame_id: &str,
        options: RecordingOptions,
    ) -> Result<Self, RecorderError> {
        let create = |source| RecorderError::Create {
            path: path.to_path_buf(),
            source,
        };
        if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
            std::fs::create_dir_all(parent).map_err(create)?;
        }
        let file = File::create(path).map_err(create)?;
        let write_options = mcap::WriteOptions::new()
            .compression(Some(mcap::Compression::Zstd))
            .compression_level(options.zstd_level)
            // one compression thread: multi-threaded zstd output depends on the worker count
            .compression_threads(0)
            .library(LIBRARY)
            .profile("");
        let write_err = |what: &str, source| RecorderError::Write {
            path: path.to_path_buf(),
            what: what.to_string(),
            source,
        };
        let mut mcap = mcap::Writer::with_options(BufWriter::new(file), write_options)
            .map_err(|e| write_err("MCAP header", e))?;
        let channels = [
            register::<fg::Grid>(&mut mcap, TOPIC_OCCUPANCY),
            register::<fg::Grid>(&mut mcap, TOPIC_COST),
            register::<fg::Grid>(&mut mcap, TOPIC_FREESPACE),
            register::<fg::SceneUpdate>(&mut mcap, TOPIC_PLAN),
            register::<ForecastMetrics>(&mut mcap, TOPIC_METRICS),
            register::<PlanLatency>(&mut mcap, TOPIC_LATENCY),
        ];
        let mut ids = [Channel { id: 0, sequence: 0 }; 6];
        for (slot, (topic, result)) in ids.iter_mut().zip(TOPICS.iter().zip(channels)) {
            let id = result.map_err(|e| write_err(&format!("channel {topic}"), e))?;
            *slot = Channel { id, sequence: 0 };
        }
        let config = grid.config();
        let horizons_ms: Vec<String> = config.horizons_ms.iter().map(u64::to_string).collect();
        let metadata: BTreeMap<String, String> = [
            ("file", graph.file.clone()),
            ("text", graph.text.clone()),
            ("graph_hash", graph.hash.clone()),
            ("profile", profile_name(grid).to_string()),
            ("frame_id", frame_id.to_string()),
            ("grid.length", grid.length.to_string()),
            ("grid.width", grid.width.to_string()),
            ("grid.cell_m", config.cell_m.to_string()),
            ("grid.x_min_m", config.x_min_m.to_string()),
            ("grid.y_min_m", config.y_min_m.to_string()),
            ("grid.horizons_ms", horizons_ms.join(",")),
            ("grids_every", options.grids_every.to_string()),
            ("cost_every", options.cost_every.to_string()),
            ("occupancy_encoding", OCCUPANCY_ENCODING.to_string()),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_string(), v))
        .collect();
        mcap.write_metadata(&mcap::records::Metadata {
            name: GRAPH_METADATA.to_string(),
            metadata,
        })
        .map_err(|e| write_err(GRAPH_METADATA, e))?;
        Ok(Self {
            path: path.to_path_buf(),
            mcap,
            grid: grid.clone(),
            frame_id: frame_id.to_string(),
            labels: config
                .horizons_ms
                .iter()
                .map(|&h| horizon_label(h))
                .collect(),
            options,
            channels: ids,
            buf: Vec::new(),
            counts: RecordingCounts::default(),
            live: None,
            copied_until_ns: [None; 6],
        })
    }

    /// Copies into this recording, in order and with their times, every message on its
    /// topics that the readable part of `cut` holds: a recording of the same graph that a
    /// killed recorder left without its end (the readable part is what
    /// [`occ_log::scan::first_bad_record`] finds before the cut, as `occ recover` reads
    /// it). A message given later that is not newer than the last copied one on its topic
    /// is a repeat and is not written ([`RecordingCounts::repeats`]).
    pub fn continue_from(&mut self, cut: &[u8]) -> Result<Continued, RecorderError> {
        let mut done = Continued::default();
        if !cut.starts_with(mcap::MAGIC) {
            done.cut = true;
            return Ok(done);
        }
        let (readable, bad) = occ_log::scan::readable_part(cut);
        let stopped = occ_log::scan::for_each_message(readable, |m| {
            let Some(channel) = TOPICS.iter().position(|t| *t == m.channel.topic) else {
                return Ok(());
            };
            let ch = &mut self.channels[channel];
            let header = mcap::records::MessageHeader {
                channel_id: ch.id,
                sequence: ch.sequence,
                log_time: m.log_time,
                publish_time: m.publish_time,
            };
            ch.sequence = ch.sequence.wrapping_add(1);
            self.mcap
                .write_to_known_channel(&header, &m.data)
                .map_err(|e| RecorderError::Continue {
                    path: self.path.clone(),
                    copied: done.messages,
                    reason: e.to_string(),
                })?;
            let until = &mut self.copied_until_ns[channel];
            *until = Some(until.map_or(m.log_time, |u| u.max(m.log_time)));
            done.messages += 1;
            done.newest_log_time_ns = done.newest_log_time_ns.max(Some(m.log_time));
            let counts = &mut self.counts;
            match channel {
                CH_OCCUPANCY => counts.occupancy += 1,
                CH_COST => counts.cost += 1,
                CH_FREESPACE => counts.freespace += 1,
                CH_PLAN => counts.plans += 1,
                CH_METRICS => counts.metrics += 1,
                _ => counts.latency += 1,
            }
            Ok(())
        })?;
        done.cut = bad.is_some() || stopped.is_some();
        Ok(done)
    }

    /// Streams every message written from now on to a Foxglove WebSocket server at `addr`
    /// as well ([`crate::live`]): one channel per recorded topic, with its schema.
    pub fn with_live(mut self, addr: std::net::SocketAddr) -> Result<Self, RecorderError> {
        let ctx = foxglove::Context::new();
        let channels = vec![
            crate::live::channel_of::<fg::Grid>(&ctx, addr, TOPIC_OCCUPANCY)?,
            crate::live::channel_of::<fg::Grid>(&ctx, addr, TOPIC_COST)?,
            crate::live::channel_of::<fg::Grid>(&ctx, addr, TOPIC_FREESPACE)?,
            crate::live::channel_of::<fg::SceneUpdate>(&ctx, addr, TOPIC_PLAN)?,
            crate::live::channel_of::<ForecastMetrics>(&ctx, addr, TOPIC_METRICS)?,
            crate::live::channel_of::<PlanLatency>(&ctx, addr, TOPIC_LATENCY)?,
            crate::live::channel_of::<fg::PointCloud>(&ctx, addr, TOPIC_POINTS)?,
        ];
        self.live = Some(crate::live::LiveSink::start(addr, &ctx, channels)?);
        Ok(self)
    }

    /// Streams one sweep's points (`rows`: `[points, 4]` f32 x, y, z, intensity in the
    /// sensor frame) to the live view on [`TOPIC_POINTS`]; nothing without a live view.
    /// Never written to the recording.
    pub fn live_points(&mut self, sensor_time_ns: i64, rows: &[f32]) {
        let Some(live) = &self.live else {
            return;
        };
        let Ok(log_time) = u64::try_from(sensor_time_ns) else {
            return;
        };
        const VALUES: usize = occ_msg::SWEEP_POINT_VALUES;
        let fields = ["x", "y", "z", "intensity"]
            .iter()
            .enumerate()
            .map(|(i, name)| fg::PackedElementField {
                name: (*name).to_string(),
                offset: (i * 4) as u32,
                r#type: NumericType::Float32 as i32,
            })
            .collect();
        let usable = rows.len() - rows.len() % VALUES;
        let mut data = Vec::with_capacity(usable * 4);
        for v in &rows[..usable] {
            data.extend_from_slice(&v.to_le_bytes());
        }
        let cloud = fg::PointCloud {
            timestamp: timestamp(sensor_time_ns),
            frame_id: self.frame_id.clone(),
            pose: Some(yaw_pose(0.0, 0.0, 0.0, 0.0)),
            point_stride: (VALUES * 4) as u32,
            fields,
            data: Bytes::from(data),
        };
        self.buf.clear();
        if cloud.encode(&mut self.buf).is_ok() {
            live.log(LIVE_CH_POINTS, &self.buf, log_time);
        }
    }

    /// Where the live view listens, when it runs.
    pub fn live_addr(&self) -> Option<std::net::SocketAddr> {
        self.live.as_ref().map(crate::live::LiveSink::addr)
    }

    /// The recording's path.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The grid the recording expects.
    pub fn grid(&self) -> &Grid {
        &self.grid
    }

    /// Which grids the recording keeps.
    pub fn options(&self) -> RecordingOptions {
        self.options
    }

    /// What has been written so far.
    pub fn counts(&self) -> RecordingCounts {
        self.counts
    }

    fn write_error(&self, what: String, source: mcap::McapError) -> RecorderError {
        RecorderError::Write {
            path: self.path.clone(),
            what,
            source,
        }
    }

    fn write<M: Encode>(
        &mut self,
        channel: usize,
        time_ns: i64,
        message: &M,
    ) -> Result<(), RecorderError> {
        let topic = TOPICS[channel];
        let log_time = u64::try_from(time_ns).map_err(|_| RecorderError::BadInput {
            topic,
            sweep_id: 0,
            reason: format!("negative sensor time {time_ns} ns"),
        })?;
        if self.copied_until_ns[channel].is_some_and(|until| log_time <= until) {
            // already in the part copied from the cut recording
            self.counts.repeats += 1;
            return Ok(());
        }
        self.buf.clear();
        if let Some(n) = message.encoded_len() {
            self.buf.reserve(n);
        }
        message
            .encode(&mut self.buf)
            .map_err(|e| RecorderError::Encode {
                topic,
                reason: e.to_string(),
            })?;
        let ch = &mut self.channels[channel];
        let header = mcap::records::MessageHeader {
            channel_id: ch.id,
            sequence: ch.sequence,
            log_time,
            publish_time: log_time,
        };
        ch.sequence = ch.sequence.wrapping_add(1);
        if let Err(e) = self.mcap.write_to_known_channel(&header, &self.buf) {
            return Err(self.write_error(format!("message on {topic} at {time_ns} ns"), e));
        }
        if let Some(live) = &self.live {
            live.log(channel, &self.buf, log_time);
        }
        Ok(())
    }

    fn check(
        &self,
        topic: &'static str,
        header: &TensorHeader,
        shape: &[usize],
        len: usize,
    ) -> Result<usize, RecorderError> {
        let bad = |reason: String| RecorderError::BadInput {
            topic,
            sweep_id: header.frame.sweep_id,
            reason,
        };
        let dims = header.dims();
        if dims.len() != shape.len() || dims.iter().zip(shape).any(|(&d, &s)| d != s as u64) {
            return Err(bad(format!("shape {dims:?}, the grid needs {shape:?}")));
        }
        let numel: usize = shape.iter().product();
        if len < numel {
            return Err(bad(format!("{len} values, the shape needs {numel}")));
        }
        if timestamp(header.frame.sensor_time_ns).is_none() {
            return Err(bad(format!(
                "sensor time {} ns is outside what a timestamp holds",
                header.frame.sensor_time_ns
            )));
        }
        Ok(numel)
    }

    /// The placement of a sample's grid: from its header's `grid_from_sensor`, or from the
    /// recorder's grid when that is unusable (counted in `grid_pose_fallbacks`).
    fn placement(&mut self, header: &TensorHeader) -> (fg::Pose, f64) {
        match grid_placement(&header.grid_from_sensor) {
            Some(p) => p,
            None => {
                self.counts.grid_pose_fallbacks += 1;
                tracing::debug!(
                    sweep_id = header.frame.sweep_id,
                    "grid_from_sensor unusable; the recorder's grid places the map"
                );
                grid_placement(&self.grid.grid_from_sensor())
                    .unwrap_or_else(|| (yaw_pose(0.0, 0.0, 0.0, 0.0), self.grid.config().cell_m))
            }
        }
    }

    /// A `foxglove.Grid` of `T` fields (one per horizon) from `[T, L, W]` values, interleaved
    /// per cell: `cell_stride = T * size`, `row_stride = W * cell_stride`.
    fn grid_message<V: Copy>(
        &mut self,
        header: &TensorHeader,
        prefix: &str,
        kind: NumericType,
        values: &[V],
        to_bytes: impl Fn(V, &mut [u8]),
        size: usize,
    ) -> fg::Grid {
        let t_out = self.labels.len();
        let cells = self.grid.cells();
        let cell_stride = t_out * size;
        let mut data = vec![0u8; cells * cell_stride];
        for (t, plane) in values.chunks_exact(cells).take(t_out).enumerate() {
            let field = t * size..(t + 1) * size;
            for (cell, &v) in data.chunks_exact_mut(cell_stride).zip(plane) {
                to_bytes(v, &mut cell[field.clone()]);
            }
        }
        let fields = self
            .labels
            .iter()
            .enumerate()
            .map(|(t, label)| fg::PackedElementField {
                name: format!("{prefix}_{label}"),
                offset: (t * size) as u32,
                r#type: kind as i32,
            })
            .collect();
        let (pose, cell_m) = self.placement(header);
        fg::Grid {
            timestamp: timestamp(header.frame.sensor_time_ns),
            frame_id: self.frame_id.clone(),
            pose: Some(pose),
            column_count: self.grid.width as u32,
            cell_size: Some(fg::Vector2 {
                x: cell_m,
                y: cell_m,
            }),
            row_stride: (self.grid.width * cell_stride) as u32,
            cell_stride: cell_stride as u32,
            fields,
            data: Bytes::from(data),
        }
    }

    /// One forecast (`TensorHeader` + f32 `[2, T_out, L, W]`: occupancy logits, residual
    /// cost): [`occupancy_u8`] of the logits on [`TOPIC_OCCUPANCY`] when its sweep is selected
    /// by `grids_every`, the cost (float32) on [`TOPIC_COST`] when selected by `cost_every`.
    /// The input is checked either way.
    pub fn write_forecast(
        &mut self,
        header: &TensorHeader,
        values: &[f32],
    ) -> Result<(), RecorderError> {
        let [t, l, w] = self.grid.forecast_shape();
        let numel = self.check(TOPIC_OCCUPANCY, header, &[2, t, l, w], values.len())?;
        let (logits, cost) = values[..numel].split_at(numel / 2);
        let (sweep_id, time_ns) = (header.frame.sweep_id, header.frame.sensor_time_ns);
        if self.options.writes_grids(sweep_id) {
            let table = OccupancyTable::get();
            let occupancy = self.grid_message(
                header,
                "p",
                NumericType::Uint8,
                logits,
                |v, out| out[0] = table.lookup(v),
                1,
            );
            self.write(CH_OCCUPANCY, time_ns, &occupancy)?;
            self.counts.occupancy += 1;
        }
        if self.options.writes_cost(sweep_id) {
            let f32_le = |v: f32, out: &mut [u8]| out.copy_from_slice(&v.to_le_bytes());
            let cost = self.grid_message(header, "cost", NumericType::Float32, cost, f32_le, 4);
            self.write(CH_COST, time_ns, &cost)?;
            self.counts.cost += 1;
        }
        self.counts.forecasts += 1;
        Ok(())
    }

    /// The critic's ground-truth freespace (`TensorHeader` + i8 `[T_out, L, W]`, -1 free,
    /// 0 unknown, 1 occupied) on [`TOPIC_FREESPACE`], int8 fields `freespace_<horizon>`, when
    /// its sweep is selected by `grids_every`. The input is checked either way.
    pub fn write_freespace(
        &mut self,
        header: &TensorHeader,
        values: &[i8],
    ) -> Result<(), RecorderError> {
        let shape = self.grid.forecast_shape();
        let numel = self.check(TOPIC_FREESPACE, header, &shape, values.len())?;
        self.counts.freespace_received += 1;
        if !self.options.writes_grids(header.frame.sweep_id) {
            return Ok(());
        }
        let grid = self.grid_message(
            header,
            "freespace",
            NumericType::Int8,
            &values[..numel],
            |v: i8, out| out.copy_from_slice(&v.to_le_bytes()),
            1,
        );
        self.write(CH_FREESPACE, header.frame.sensor_time_ns, &grid)?;
        self.counts.freespace += 1;
        Ok(())
    }

    /// A plan (`TensorHeader` + f32 `[T_out, 3]`: `x_m`, `y_m`, `heading_rad` per horizon in
    /// the present sensor frame, heading 0 facing +y, positive to the left) on [`TOPIC_PLAN`]:
    /// one entity [`PLAN_ENTITY_ID`] with a line strip through the waypoints and an arrow per
    /// waypoint pointing along its heading; metadata `sweep_id`.
    pub fn write_plan(
        &mut self,
        header: &TensorHeader,
        values: &[f32],
    ) -> Result<(), RecorderError> {
        let t_out = self.labels.len();
        let numel = self.check(
            TOPIC_PLAN,
            header,
            &[t_out, PLAN_WAYPOINT_VALUES],
            values.len(),
        )?;
        let waypoints: Vec<[f64; 3]> = values[..numel]
            .chunks_exact(PLAN_WAYPOINT_VALUES)
            .map(|w| [f64::from(w[0]), f64::from(w[1]), f64::from(w[2])])
            .collect();
        if let Some(k) = waypoints
            .iter()
            .position(|w| !w.iter().all(|v| v.is_finite()))
        {
            return Err(RecorderError::BadInput {
                topic: TOPIC_PLAN,
                sweep_id: header.frame.sweep_id,
                reason: format!("waypoint {k} is not finite"),
            });
        }
        let stamp = timestamp(header.frame.sensor_time_ns);
        let line_color = fg::Color {
            r: 0.1,
            g: 0.9,
            b: 0.3,
            a: 1.0,
        };
        let line = fg::LinePrimitive {
            r#type: fg::line_primitive::Type::LineStrip as i32,
            pose: Some(yaw_pose(0.0, 0.0, 0.0, 0.0)),
            thickness: 0.2,
            scale_invariant: false,
            points: waypoints
                .iter()
                .map(|w| fg::Point3 {
                    x: w[0],
                    y: w[1],
                    z: 0.0,
                })
                .collect(),
            color: Some(line_color),
            colors: Vec::new(),
            indices: Vec::new(),
        };
        // an arrow points along its pose's +x; a heading of 0 faces +y
        let arrows = waypoints
            .iter()
            .map(|w| fg::ArrowPrimitive {
                pose: Some(yaw_pose(w[0], w[1], 0.0, w[2] + FRAC_PI_2)),
                shaft_length: 0.8,
                shaft_diameter: 0.1,
                head_length: 0.4,
                head_diameter: 0.3,
                color: Some(fg::Color {
                    r: 1.0,
                    g: 0.8,
                    b: 0.1,
                    a: 1.0,
                }),
            })
            .collect();
        let update = fg::SceneUpdate {
            deletions: Vec::new(),
            entities: vec![fg::SceneEntity {
                timestamp: stamp,
                frame_id: self.frame_id.clone(),
                id: PLAN_ENTITY_ID.to_string(),
                lifetime: None,
                frame_locked: false,
                metadata: vec![fg::KeyValuePair {
                    key: "sweep_id".to_string(),
                    value: header.frame.sweep_id.to_string(),
                }],
                arrows,
                lines: vec![line],
                ..Default::default()
            }],
        };
        self.write(CH_PLAN, header.frame.sensor_time_ns, &update)?;
        self.counts.plans += 1;
        Ok(())
    }

    /// Critic metrics (`TensorHeader` + f32 `[T_out, 29]`, columns bce, f1, ap, abs_rel,
    /// then the 25 points of the F1 curve) on
    /// [`TOPIC_METRICS`]. A sample flagged `END_OF_LOG` is the run summary: `summary = true`,
    /// and its values also go into the [`METRICS_SUMMARY_METADATA`] record (keys `sweep_id`,
    /// `horizons_ms`, `bce`, `f1`, `ap`, `abs_rel`; comma-separated per horizon).
    pub fn write_metrics(
        &mut self,
        header: &TensorHeader,
        values: &[f32],
    ) -> Result<(), RecorderError> {
        let t_out = self.labels.len();
        let cols = METRICS_VALUES_PER_HORIZON;
        let numel = self.check(TOPIC_METRICS, header, &[t_out, cols], values.len())?;
        let summary = header.frame.flags & FrameFlags::END_OF_LOG != 0;
        let horizons: Vec<HorizonMetrics> = self
            .grid
            .config()
            .horizons_ms
            .iter()
            .zip(values[..numel].chunks_exact(cols))
            .map(|(&h, row)| HorizonMetrics {
                horizon_ms: u32::try_from(h).unwrap_or(u32::MAX),
                bce: row[0],
                f1: row[1],
                ap: row[2],
                abs_rel: row[3],
                f1_curve: row[METRICS_PER_HORIZON.len()..].to_vec(),
            })
            .collect();
        let message = ForecastMetrics {
            sweep_id: header.frame.sweep_id,
            sensor_time_ns: header.frame.sensor_time_ns,
            summary,
            horizons,
            thinned: header.frame.flags & FrameFlags::THINNED_RAYS != 0,
        };
        self.write(CH_METRICS, header.frame.sensor_time_ns, &message)?;
        self.counts.metrics += 1;
        if summary {
            self.write_summary_metadata(&message)?;
        }
        Ok(())
    }

    fn write_summary_metadata(&mut self, m: &ForecastMetrics) -> Result<(), RecorderError> {
        let join = |f: fn(&HorizonMetrics) -> String| -> String {
            m.horizons.iter().map(f).collect::<Vec<_>>().join(",")
        };
        let metadata: BTreeMap<String, String> = [
            ("sweep_id", m.sweep_id.to_string()),
            ("horizons_ms", join(|h| h.horizon_ms.to_string())),
            ("bce", join(|h| h.bce.to_string())),
            ("f1", join(|h| h.f1.to_string())),
            ("ap", join(|h| h.ap.to_string())),
            ("abs_rel", join(|h| h.abs_rel.to_string())),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_string(), v))
        .collect();
        if let Err(e) = self.mcap.write_metadata(&mcap::records::Metadata {
            name: METRICS_SUMMARY_METADATA.to_string(),
            metadata,
        }) {
            return Err(self.write_error(METRICS_SUMMARY_METADATA.to_string(), e));
        }
        Ok(())
    }

    /// One plan's latency on [`TOPIC_LATENCY`], at log time `sensor_time_ns`.
    pub fn write_latency(&mut self, latency: &PlanLatency) -> Result<(), RecorderError> {
        self.write(CH_LATENCY, latency.sensor_time_ns, latency)?;
        self.counts.latency += 1;
        Ok(())
    }

    /// Writes the summary section and footer, flushes, and closes the file. A recording that
    /// is dropped without `finish` is still finalized, but errors are then lost.
    pub fn finish(mut self) -> Result<RecordingCounts, RecorderError> {
        if let Err(e) = self.mcap.finish() {
            return Err(self.write_error("summary and footer".to_string(), e));
        }
        let path = self.path.clone();
        let counts = self.counts;
        let mut w = self.mcap.into_inner();
        w.flush().map_err(|e| RecorderError::Write {
            path,
            what: "final flush".to_string(),
            source: mcap::McapError::Io(e),
        })?;
        Ok(counts)
    }
}

fn register<M: Encode>(
    mcap: &mut mcap::Writer<BufWriter<File>>,
    topic: &str,
) -> mcap::McapResult<u16> {
    let schema_id = match M::get_schema() {
        Some(s) => mcap.add_schema(&s.name, &s.encoding, &s.data)?,
        None => 0,
    };
    mcap.add_channel(
        schema_id,
        topic,
        &M::get_message_encoding(),
        &BTreeMap::new(),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn horizon_labels_read_as_seconds() {
        assert_eq!(horizon_label(0), "0.0s");
        assert_eq!(horizon_label(500), "0.5s");
        assert_eq!(horizon_label(3000), "3.0s");
        assert_eq!(horizon_label(250), "0.25s");
        assert_eq!(horizon_label(1234), "1.234s");
    }

    #[test]
    fn sigmoid_is_stable_at_the_extremes() {
        assert_eq!(sigmoid(0.0), 0.5);
        assert!((sigmoid(2.0) - 0.880_797).abs() < 1e-6);
        assert!(sigmoid(-800.0) >= 0.0 && sigmoid(800.0) == 1.0);
        assert_eq!(sigmoid(-1000.0), 0.0);
        assert_eq!(sigmoid(1000.0), 1.0);
        assert!((sigmoid(-2.0) + sigmoid(2.0) - 1.0).abs() < 1e-6);
    }

    #[test]
    fn occupancy_is_the_rounded_probability_in_255ths() {
        assert_eq!(occupancy_u8(0.0), 128); // 127.5 rounds up
        assert_eq!(occupancy_u8(4.0), 250); // 0.982 * 255 = 250.4
        assert_eq!(occupancy_u8(-4.0), 5); // 0.018 * 255 = 4.6
        assert_eq!(occupancy_u8(-6.3), 0);
        assert_eq!(occupancy_u8(6.3), 255);
        assert_eq!(occupancy_u8(f32::NEG_INFINITY), 0);
        assert_eq!(occupancy_u8(f32::INFINITY), 255);
        assert_eq!(occupancy_u8(f32::NAN), 0);
        for x in [-5.0f32, -1.0, -0.1, 0.3, 2.0, 5.5] {
            let p = f64::from(occupancy_u8(x)) / 255.0;
            assert!((p - sigmoid(f64::from(x))).abs() <= 0.5 / 255.0, "{x}");
        }
    }

    #[test]
    fn grids_are_selected_by_sweep_id() {
        let o = RecordingOptions {
            grids_every: 3,
            cost_every: 0,
            ..RecordingOptions::DEFAULT
        };
        let grids: Vec<u64> = (0..10).filter(|&s| o.writes_grids(s)).collect();
        assert_eq!(grids, [0, 3, 6, 9]);
        assert!((0..10).all(|s| !o.writes_cost(s)));
        let d = RecordingOptions::default();
        assert_eq!(d, RecordingOptions::DEFAULT);
        assert!((0..25).all(|s| d.writes_grids(s)));
        let cost: Vec<u64> = (0..25).filter(|&s| d.writes_cost(s)).collect();
        assert_eq!(cost, [0, 10, 20]);
        assert!((0..5).all(|s| RecordingOptions::ALL.writes_cost(s)));
        assert!(d.writes_cost(u64::MAX - 5) && !d.writes_cost(u64::MAX));
    }

    #[test]
    fn grid_placement_of_the_cpu_grid_is_its_corner() {
        let grid = Grid::profile(Profile::Cpu);
        let (pose, cell_m) = grid_placement(&grid.grid_from_sensor()).unwrap();
        let p = pose.position.unwrap();
        assert!((cell_m - 0.4).abs() < 1e-6);
        assert!(
            (p.x + 32.0).abs() < 1e-4 && (p.y + 51.2).abs() < 1e-4,
            "{p:?}"
        );
        let q = pose.orientation.unwrap();
        assert!(q.z.abs() < 1e-9 && (q.w - 1.0).abs() < 1e-9);
    }

    #[test]
    fn grid_placement_handles_a_rotated_grid_and_refuses_a_sheared_one() {
        // cell = R(yaw)^T (p - o) / cell_m with yaw 90 degrees, o = (1, 2), cell 0.5 m
        let (s, c) = (1.0f32, 0.0f32);
        let k = 2.0f32;
        let (ox, oy) = (1.0f32, 2.0f32);
        let (a, b, cc, d) = (k * c, k * s, -k * s, k * c);
        let m = [
            a,
            b,
            0.0,
            -(a * ox + b * oy),
            cc,
            d,
            0.0,
            -(cc * ox + d * oy),
            0.0,
            0.0,
            1.0,
            0.0,
        ];
        let (pose, cell_m) = grid_placement(&m).unwrap();
        let p = pose.position.unwrap();
        assert!((cell_m - 0.5).abs() < 1e-6);
        assert!(
            (p.x - 1.0).abs() < 1e-5 && (p.y - 2.0).abs() < 1e-5,
            "{p:?}"
        );
        let q = pose.orientation.unwrap();
        let yaw = 2.0 * q.z.atan2(q.w);
        assert!((yaw - FRAC_PI_2).abs() < 1e-6);
        let mut sheared = m;
        sheared[1] += 0.5;
        assert!(grid_placement(&sheared).is_none());
        assert!(grid_placement(&[0.0; 12]).is_none());
    }

    #[test]
    fn profile_names_are_found() {
        assert_eq!(profile_name(&Grid::profile(Profile::Cpu)), "cpu");
        assert_eq!(
            profile_name(&Grid::profile(Profile::Reference)),
            "reference"
        );
    }
}
