//! The recorder stage: forecasts, freespace, plans, metrics and latency into one MCAP file
//! that opens in Foxglove (DESIGN.md, "Data at the edges"; `proto/README.md`, "Recordings").
//!
//! [`RecordingWriter`] is the MCAP-writing core, independent of the transport (tensors and
//! headers in, messages out); [`RecorderStage`] is the stage that feeds it from the graph's
//! edges. The binary `occ-recorder` runs the stage.
//!
//! # Topics
//! | topic | schema | one message per | content |
//! |---|---|---|---|
//! | `/occ/forecast/occupancy` | `foxglove.Grid` | forecast of every `--grids-every`-th sweep (default 1) | occupancy probability per horizon as uint8 fields `p_0.0s`, `p_0.5s`, ... `p_3.0s`: `round(sigmoid(logit) * 255)`, so value / 255 is the probability |
//! | `/occ/forecast/cost` | `foxglove.Grid` | forecast of every `--cost-every`-th sweep (default 10) | the residual cost head: float32 `cost_0.0s`, ... |
//! | `/occ/freespace` | `foxglove.Grid` | critic evaluation of every `--grids-every`-th sweep | ground-truth freespace: int8 `freespace_0.0s`, ... (-1 free, 0 unknown, 1 occupied) |
//! | `/occ/plan` | `foxglove.SceneUpdate` | plan | entity `plan`: a line strip through the waypoints and an arrow per waypoint along its heading; metadata `sweep_id` |
//! | `/occ/metrics` | `occ.ForecastMetrics` (`proto/occ/metrics.proto`) | critic evaluation, and the run summary | per horizon `horizon_ms`, `bce`, `f1`, `ap`, `abs_rel`; `summary = true` on the critic's END_OF_LOG message (rows are run means) |
//! | `/occ/latency` | `occ.PlanLatency` (`proto/occ/latency.proto`) | plan | `sweep_to_plan_ms`, `sweep_to_forecast_ms` from host-monotonic stamps |
//!
//! Grids: one message holds every horizon as a field (cells interleaved, `cell_stride =
//! T_out` bytes for the uint8 occupancy and int8 freespace, `T_out * 4` for the float32 cost,
//! `row_stride = W * cell_stride`, rows along y as the tensor's `L` axis), so a forecast is one
//! message and Foxglove's 3D panel picks the horizon as the colour field. Which sweeps get
//! grids is decided by `sweep_id` alone (`sweep_id % N == 0`, N = 0 writes none): plans,
//! metrics and latency are always written. The grid's pose is its corner in the sensor frame
//! of the present sweep, from the sample's `grid_from_sensor`; `frame_id` is `lidar`
//! (`--frame`); the timestamp is the sample's `sensor_time_ns`.
//!
//! # Determinism
//! Log time and publish time of every message are the sample's `sensor_time_ns` (log time);
//! no wall-clock time, host name or process id is written anywhere except in `/occ/latency`.
//! Channels are registered at creation in a fixed order; zstd (level 1) runs single-threaded.
//! Each input is written in its arrival order, which is sweep order on every topic, so two
//! lock-step replays of a log agree message by message on every topic but `/occ/latency`; the
//! interleaving of topics in the file may differ. [`RecordingWriter`] fed the same calls in the
//! same order writes the same bytes.
//!
//! # Metadata
//! `occ.graph`: `file`, `text` (the graph file, whole), `graph_hash`, `profile`, `frame_id`,
//! `grid.length`, `grid.width`, `grid.cell_m`, `grid.x_min_m`, `grid.y_min_m`,
//! `grid.horizons_ms`, `grids_every`, `cost_every`, `occupancy_encoding`.
//! `occ.metrics.summary` (when the critic's summary arrives): `sweep_id`, `horizons_ms`, `bce`,
//! `f1`, `ap`, `abs_rel`, comma-separated per horizon.

mod live;
pub mod proto;
mod quantize;
pub mod stage;
mod writer;

pub use proto::{ForecastMetrics, HorizonMetrics, PlanLatency};
pub use stage::{Existing, LatencyJoin, RecorderArgs, RecorderStage, edge_spec};
pub use writer::{
    DEFAULT_COST_EVERY, DEFAULT_FRAME, DEFAULT_ZSTD_LEVEL, GRAPH_METADATA, GraphRecord,
    METRICS_SUMMARY_METADATA, OCCUPANCY_ENCODING, PLAN_ENTITY_ID, RecorderError, RecordingCounts,
    RecordingOptions, RecordingWriter, TOPIC_COST, TOPIC_FREESPACE, TOPIC_LATENCY, TOPIC_METRICS,
    TOPIC_OCCUPANCY, TOPIC_PLAN, TOPIC_POINTS, TOPICS, horizon_label, occupancy_u8, profile_name,
};
