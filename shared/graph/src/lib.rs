//! occ's process-graph file: its format, its validation, and what the rest of occ derives from
//! it (start order, each edge's dtype, shape and size, the graph hash).
//!
//! A graph file is TOML. Every table refuses unknown keys; durations are integers whose
//! name carries the unit (`heartbeat_ms = 100`). An annotated excerpt (`deploy/*.toml` are
//! complete files):
//!
//! ```toml
//! [graph]
//! name = "onboard"          # [A-Za-z0-9_-], at most 64 characters
//! mode = "run"              # run | replay | train | eval | profile
//! grid = "cpu"              # a profile (cpu | cpu_ahead | reference), or an inline [grid] table
//!                           # (every occ_geom::GridConfig field); default cpu
//! ego_box = { x_min_m = -0.95, x_max_m = 0.95, y_min_m = -1.5, y_max_m = 2.5 }
//!                           # optional: the vehicle's footprint in the sensor frame, in
//!                           # place of the profile's (voxelizer filter, critic, metrics)
//! max_points = 131072       # sizes the sweep edge: [max_points, 4] f32 (default 131072)
//!
//! [transport]               # optional
//! prefix = "occ_onboard_"   # iceoryx2 prefix (default occ_<hash8>_)
//!
//! [[node]]
//! name = "ingest"           # unique
//! kind = "ingest"           # ingest | voxelizer | forecaster | critic | scorer | recorder
//! # binary = "occ-ingest"   # always occ-<kind>: no other program (--bin-dir picks a build)
//! # args = []
//! outputs = [{ service = "sweep", message = "sweep" }]
//! heartbeat_ms = 100        # default 100, > 0
//! # heartbeat_timeout_ms = 1000  # default 10 x heartbeat_ms, > heartbeat_ms
//! # ready_timeout_ms = 10000     # default 10000, > 0
//! # stop_timeout_ms = 2000       # default 2000, > 0: cooperative, then SIGTERM, then SIGKILL
//! restart = "on-failure"    # never | on-failure (default)
//! # cpu_priority = "normal" # normal (default) | idle: Linux SCHED_IDLE, for stages off every chain
//! max_restarts = 3          # default 3
//! backoff_ms = 100          # default 100, doubling per restart ...
//! backoff_max_ms = 5000     # ... capped here (default max(5000, backoff_ms)), >= backoff_ms
//! [node.ingest]             # ingest nodes only
//! source = "sim"            # log | sim | udp (default sim)
//! # log = "drive.mcap"      # source = log; else --log on the command line
//! pace = "realtime"         # realtime | lockstep | x<factor> such as "x2.0" (default realtime)
//! # points_topic = "/lidar/points"  # source = log: where the log keeps its sweeps ...
//! # tf_topic = "/tf"                # ... its transforms,
//! # boxes_topic = "/annotations/cuboids"
//! # world_frame = "world"           # the fixed frame,
//! # sensor_frame = "lidar"          # and the LiDAR's frame (defaults shown)
//! # sensor_height_m = 1.84  # the sensor above the road; default: the log's base_link ->
//! #                         # sensor transform, else estimated from each sweep
//! # pose_service = "pose"   # poses from a localization process (occ_msg::PoseHeader) replace
//! #                         # the source's; stationary sensor until the first arrives
//! # pose_max_age_ms = 200   # with pose_service: a matched pose further away is stale (default 200)
//! # udp_bind = "127.0.0.1:7502"      # source = udp: where the sensor's lidar packets come
//! # sensor_metadata = "sensor.json"  # source = udp: the Ouster metadata JSON (relative to this file)
//!
//! [[node]]
//! name = "forecaster"
//! kind = "forecaster"
//! inputs = [{ service = "bev_input", message = "bev_input" }]
//! outputs = [{ service = "forecast", message = "forecast" }]
//! [node.forecaster]         # forecaster nodes only
//! backend = "onnx"          # persistence | onnx | trainable (train mode)
//! model = "model.onnx"      # required for onnx
//! threads = 2               # default 1
//!
//! [[chain]]                 # latency budget, rebuilt from lineage stamps
//! name = "sweep_to_plan"
//! from = "ingest"           # node
//! to = "scorer"             # node downstream of `from`
//! budget_ms = 100
//!
//! [mode.replay.ingest]      # overlay: in mode replay, node "ingest" gets these fields
//! ingest = { source = "log", pace = "x2.0" }
//! ```
//!
//! Message types and their payloads on a grid of `L x W` cells, `H` height bins, `T_in`
//! history sweeps and `T_out` horizons: `sweep` `[max_points, 4]` f32, `bev_input`
//! `[T_in*H, L, W]` u8, `forecast` `[2, T_out, L, W]` f32 (occupancy logits, residual cost),
//! `freespace` `[T_out, L, W]` i8, `plan` `[T_out, 3]` f32, `metrics` `[T_out, 29]` f32,
//! `grad_occ` and `grad_cost` `[T_out, L, W]` f32. The gradients are feedback edges: they may
//! close a loop, stay out of the start order, and exist only in train mode.
//!
//! [`load`] returns the graph or every error at once; [`check`] is what `occ check` prints:
//! one line per error, `file:line:col: node 'x': field 'y': message`.

mod error;
mod graph;
mod model;
mod raw;
mod validate;

use std::fmt;
use std::path::{Path, PathBuf};
use std::sync::Arc;

pub use error::{ErrorKind, GraphError, GraphErrors, Location};
pub use graph::{GRAPH_HASH_VERSION, Graph};
pub use model::{
    Backend, Chain, CpuPriority, Edge, ForecasterConfig, IngestConfig, LogNames,
    METRICS_F1_CURVE_POINTS, METRICS_PER_HORIZON, METRICS_VALUES_PER_HORIZON, MessageType, Mode,
    Node, NodeKind, PLAN_WAYPOINT_VALUES, Pace, Restart, RestartPolicy, SWEEP_POINT_VALUES,
    Service, Source, TensorSpec, TransportConfig, Variant,
};
pub use validate::{
    DEFAULT_BACKOFF_MAX_MS, DEFAULT_BACKOFF_MS, DEFAULT_HEARTBEAT_MS,
    DEFAULT_HEARTBEAT_TIMEOUT_PERIODS, DEFAULT_MAX_POINTS, DEFAULT_MAX_RESTARTS,
    DEFAULT_READY_TIMEOUT_MS, DEFAULT_STOP_TIMEOUT_MS, MAX_POINTS_LIMIT, MAX_THREADS,
};

/// Reads and validates a graph file in its own mode (`[graph] mode`, with that mode's
/// overlays applied).
pub fn load(path: &Path) -> Result<Graph, GraphErrors> {
    let text = read_text(path)?;
    parse(path, &text)
}

/// Validates graph text; `path` names the file in errors.
pub fn parse(path: &Path, text: &str) -> Result<Graph, GraphErrors> {
    let (doc, map, issues) = raw::read(path, text);
    validate::resolve(&Arc::new(doc), &Arc::new(map), issues, None)
        .map_err(|errors| GraphErrors { errors })
}

fn read_text(path: &Path) -> Result<String, GraphErrors> {
    std::fs::read_to_string(path).map_err(|e| GraphErrors {
        errors: vec![GraphError {
            file: path.to_path_buf(),
            location: None,
            mode: None,
            node: None,
            chain: None,
            field: None,
            kind: ErrorKind::Read {
                reason: e.to_string(),
            },
        }],
    })
}

/// What `occ check` reports: every error of the file in its own mode, and of every other mode
/// it has an overlay for.
#[derive(Debug, Clone)]
pub struct Report {
    /// The file.
    pub file: PathBuf,
    /// Every error, the file's own mode first, then each overlay mode's new ones.
    pub errors: Vec<GraphError>,
    /// The graph in its own mode, when that is valid.
    pub graph: Option<Graph>,
    /// The modes checked.
    pub modes: Vec<Mode>,
}

impl Report {
    /// Whether the file is valid in every mode checked.
    pub fn is_ok(&self) -> bool {
        self.errors.is_empty()
    }
}

impl fmt::Display for Report {
    /// One line per error; a one-line summary when there is none.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if let (true, Some(g)) = (self.errors.is_empty(), &self.graph) {
            let modes: Vec<&str> = self.modes.iter().map(|m| m.name()).collect();
            return write!(
                f,
                "{}: ok: graph '{}' ({} nodes, {} services, modes {}), hash {}",
                self.file.display(),
                g.name(),
                g.nodes().len(),
                g.services().len(),
                modes.join(", "),
                g.graph_hash_hex()
            );
        }
        for (i, e) in self.errors.iter().enumerate() {
            if i > 0 {
                f.write_str("\n")?;
            }
            write!(f, "{e}")?;
        }
        Ok(())
    }
}

/// Checks a graph file: [`load`], then [`Graph::apply_mode`] for every other mode the file
/// has overlays for, collecting all errors.
pub fn check(path: &Path) -> Report {
    let mut report = Report {
        file: path.to_path_buf(),
        errors: Vec::new(),
        graph: None,
        modes: Vec::new(),
    };
    let text = match read_text(path) {
        Ok(t) => t,
        Err(e) => {
            report.errors = e.errors;
            return report;
        }
    };
    let (doc, map, issues) = raw::read(path, &text);
    let syntax = issues
        .iter()
        .any(|i| matches!(i.kind, ErrorKind::Syntax { .. }));
    let (doc, map) = (Arc::new(doc), Arc::new(map));
    match validate::resolve(&doc, &map, issues, None) {
        Ok(g) => {
            report.modes.push(g.mode());
            report.graph = Some(g);
        }
        Err(errors) => report.errors = errors,
    }
    if syntax {
        return report;
    }
    let declared = doc.graph.mode.as_deref().and_then(Mode::from_name);
    for m in doc.modes.iter().filter_map(|m| Mode::from_name(&m.key)) {
        if Some(m) == declared || report.modes.contains(&m) {
            continue;
        }
        report.modes.push(m);
        if let Err(errors) = validate::resolve(&doc, &map, Vec::new(), Some(m)) {
            for e in errors {
                // An error the base check already has (same place, same problem) is not
                // repeated for each mode.
                let dup = report.errors.iter().any(|b| {
                    b.location == e.location
                        && b.node == e.node
                        && b.field == e.field
                        && b.kind == e.kind
                });
                if !dup {
                    report.errors.push(e);
                }
            }
        }
    }
    report
}
