//! From the raw document to a validated [`Graph`]: defaults, then every check, collecting
//! every error with its position, node and field.

use std::collections::{BTreeSet, HashMap, VecDeque};
use std::ops::Range;
use std::sync::Arc;

use occ_geom::{Grid, GridError, Profile};

use crate::error::{ErrorKind, GraphError};
use crate::graph::Graph;
use crate::model::{
    Backend, Chain, Edge, ForecasterConfig, IngestConfig, LogNames, MessageType, Mode, Node,
    NodeKind, Pace, Restart, RestartPolicy, Source, TransportConfig,
};
use crate::raw::{RawDoc, RawEdge, RawIssue, RawNode, RawOverlay, SourceMap};

/// Default heartbeat period.
pub const DEFAULT_HEARTBEAT_MS: u64 = 100;
/// Default heartbeat deadline, as a multiple of the period.
pub const DEFAULT_HEARTBEAT_TIMEOUT_PERIODS: u64 = 10;
/// Default time from start to ready.
pub const DEFAULT_READY_TIMEOUT_MS: u64 = 10_000;
/// Default time for each stop step (cooperative, then SIGTERM).
pub const DEFAULT_STOP_TIMEOUT_MS: u64 = 2_000;
/// Default restart budget.
pub const DEFAULT_MAX_RESTARTS: u32 = 3;
/// Default initial backoff.
pub const DEFAULT_BACKOFF_MS: u64 = 100;
/// Default backoff cap.
pub const DEFAULT_BACKOFF_MAX_MS: u64 = 5_000;
/// Default maximum points per sweep.
pub const DEFAULT_MAX_POINTS: u64 = 131_072;
/// Largest `max_points` accepted.
pub const MAX_POINTS_LIMIT: u64 = 1 << 24;
/// Largest forecaster thread count accepted.
pub const MAX_THREADS: u64 = 1024;
/// Largest `pose_max_age_ms` accepted: a minute.
pub const MAX_POSE_AGE_MS: u64 = 60_000;

fn valid_name(name: &str, max_len: usize) -> bool {
    !name.is_empty()
        && name.len() <= max_len
        && name
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-')
}

/// Collects errors and locates them.
struct Ctx<'a> {
    map: &'a SourceMap,
    /// Set when checking a mode other than the file's own.
    mode_tag: Option<Mode>,
    /// The overlay key (`mode.<name>`) whose fields take precedence in locations.
    overlay: Option<&'static str>,
    errors: Vec<GraphError>,
}

impl Ctx<'_> {
    /// `path` as the graph file names it: a relative one is relative to the file's folder,
    /// wherever occ runs.
    fn beside_graph_file(&self, path: std::path::PathBuf) -> std::path::PathBuf {
        match self.map.file.parent() {
            Some(dir) if path.is_relative() => dir.join(path),
            _ => path,
        }
    }
}

impl Ctx<'_> {
    fn push(
        &mut self,
        span: Option<Range<usize>>,
        node: Option<&str>,
        chain: Option<&str>,
        field: Option<String>,
        kind: ErrorKind,
    ) {
        self.errors.push(GraphError {
            file: self.map.file.clone(),
            location: span.map(|s| self.map.location(s.start)),
            mode: self.mode_tag,
            node: node.map(str::to_string),
            chain: chain.map(str::to_string),
            field,
            kind,
        });
    }

    /// An error on a root-level path such as `graph.mode` or `grid.cell_m`.
    fn root(&mut self, path: &str, kind: ErrorKind) {
        let span = self.map.nearest(path);
        self.push(span, None, None, Some(path.to_string()), kind);
    }

    /// An error on field `field` of node `index` (named `name` when it has a name). An
    /// overlay of the mode being checked that sets the field is where it is reported.
    fn node(&mut self, index: usize, name: Option<&str>, field: &str, kind: ErrorKind) {
        let overlaid = match (self.overlay, name) {
            (Some(m), Some(n)) => self.map.exact(&format!("mode.{m}.{n}.{field}")),
            _ => None,
        };
        let span = overlaid.or_else(|| self.map.nearest(&format!("node[{index}].{field}")));
        let field = match name {
            Some(_) => field.to_string(),
            None => format!("node[{index}].{field}"),
        };
        self.push(span, name, None, Some(field), kind);
    }

    fn chain(&mut self, index: usize, name: Option<&str>, field: &str, kind: ErrorKind) {
        let span = self.map.nearest(&format!("chain[{index}].{field}"));
        let field = match name {
            Some(_) => field.to_string(),
            None => format!("chain[{index}].{field}"),
        };
        self.push(span, None, name, Some(field), kind);
    }

    /// A problem found while reading, attributed to its node or chain by its path.
    fn raw(&mut self, issue: RawIssue, doc: &RawDoc) {
        let RawIssue { span, path, kind } = issue;
        let Some(path) = path else {
            self.push(span, None, None, None, kind);
            return;
        };
        let named = |list_name: &str, names: &dyn Fn(usize) -> Option<String>| {
            let rest = path.strip_prefix(list_name)?.strip_prefix('[')?;
            let (idx, tail) = rest.split_once(']')?;
            let name = names(idx.parse().ok()?)?;
            Some((name, tail.trim_start_matches('.').to_string()))
        };
        let node_name = |i: usize| {
            doc.nodes
                .get(i)
                .and_then(|n| n.as_ref())
                .and_then(|n| n.name.clone())
        };
        let chain_name = |i: usize| {
            doc.chains
                .get(i)
                .and_then(|c| c.as_ref())
                .and_then(|c| c.name.clone())
        };
        if let Some((name, tail)) = named("node", &node_name) {
            self.push(span, Some(&name), None, Some(tail), kind);
        } else if let Some((name, tail)) = named("chain", &chain_name) {
            self.push(span, None, Some(&name), Some(tail), kind);
        } else if let Some(rest) = path.strip_prefix("mode.") {
            // mode.<mode>.<node>.<field>
            let mut parts = rest.splitn(3, '.');
            let (m, n, f) = (parts.next(), parts.next(), parts.next());
            let mode = m.and_then(Mode::from_name);
            self.errors.push(GraphError {
                file: self.map.file.clone(),
                location: span.map(|s| self.map.location(s.start)),
                mode,
                node: n.map(str::to_string),
                chain: None,
                field: f.map(str::to_string),
                kind,
            });
        } else {
            self.push(span, None, None, Some(path), kind);
        }
    }
}

/// Which grid field a [`GridError`] is about.
fn grid_field(e: &GridError) -> &'static str {
    match e {
        GridError::NotPositive { field, .. } | GridError::Zero { field } => field,
        GridError::EmptyExtent { field, .. } => match *field {
            "x" => "x_min_m",
            "y" => "y_min_m",
            _ => "z_min_m",
        },
        GridError::NotWholeCells { field, .. } => match *field {
            "z" => "z_cell_m",
            _ => "cell_m",
        },
        GridError::HorizonsNotIncreasing { .. } | GridError::HorizonOffSweep { .. } => {
            "horizons_ms"
        }
        GridError::TooLarge { .. } => "cell_m",
        GridError::UnknownProfile { .. } => "profile",
        GridError::EgoBoxOutside { field, .. } => match *field {
            "x_min_m" => "ego_box.x_min_m",
            "x_max_m" => "ego_box.x_max_m",
            "y_min_m" => "ego_box.y_min_m",
            _ => "ego_box.y_max_m",
        },
    }
}

/// Resolves and checks the document under `mode` (the file's own mode when `None`).
pub(crate) fn resolve(
    doc: &Arc<RawDoc>,
    map: &Arc<SourceMap>,
    issues: Vec<RawIssue>,
    mode: Option<Mode>,
) -> Result<Graph, Vec<GraphError>> {
    let mut cx = Ctx {
        map,
        mode_tag: None,
        overlay: None,
        errors: Vec::new(),
    };
    let syntax = issues
        .iter()
        .any(|i| matches!(i.kind, ErrorKind::Syntax { .. }));
    for issue in issues {
        cx.raw(issue, doc);
    }
    if syntax {
        // Nothing was read: further checks would only repeat "missing".
        return Err(cx.errors);
    }

    // [graph]
    let g = &doc.graph;
    if !doc.has_graph {
        cx.push(None, None, None, Some("graph".into()), ErrorKind::Missing);
    }
    let name = match &g.name {
        Some(n) if valid_name(n, 64) => n.clone(),
        Some(n) => {
            cx.root("graph.name", ErrorKind::InvalidName { name: n.clone() });
            n.clone()
        }
        None => {
            if doc.has_graph {
                cx.root("graph.name", ErrorKind::Missing);
            }
            String::new()
        }
    };
    let declared = match &g.mode {
        Some(m) => Mode::from_name(m).or_else(|| {
            cx.root("graph.mode", ErrorKind::UnknownMode { mode: m.clone() });
            None
        }),
        None => {
            if doc.has_graph {
                cx.root("graph.mode", ErrorKind::Missing);
            }
            None
        }
    };
    let mode_value = mode.or(declared).unwrap_or(Mode::Run);
    let base = mode.is_none() || mode == declared;
    if !base {
        cx.mode_tag = Some(mode_value);
    }

    // Overlays: structure errors are the file's, reported once, in the base check.
    let mut overlays: HashMap<&str, &RawOverlay> = HashMap::new();
    for m in &doc.modes {
        let parsed = Mode::from_name(&m.key);
        if base && parsed.is_none() {
            cx.root(
                &format!("mode.{}", m.key),
                ErrorKind::UnknownMode {
                    mode: m.key.clone(),
                },
            );
        }
        for (node, _) in &m.nodes {
            let known = doc
                .nodes
                .iter()
                .flatten()
                .any(|n| n.name.as_deref() == Some(node.as_str()));
            if base && !known {
                let span = map.exact(&format!("mode.{}.{node}", m.key));
                cx.errors.push(GraphError {
                    file: map.file.clone(),
                    location: span.map(|s| map.location(s.start)),
                    mode: parsed,
                    node: Some(node.clone()),
                    chain: None,
                    field: None,
                    kind: ErrorKind::OverlayUnknownNode { node: node.clone() },
                });
            }
        }
        if parsed == Some(mode_value) {
            cx.overlay = Some(mode_value.name());
            for (node, o) in &m.nodes {
                overlays.insert(node.as_str(), o);
            }
        }
    }

    // The grid.
    let mut grid_profile = None;
    let grid = match (&g.grid, doc.has_grid) {
        (Some(_), true) => {
            cx.root("graph.grid", ErrorKind::GridTwice);
            None
        }
        (Some(p), false) => match Profile::from_name(p) {
            Ok(p) => {
                grid_profile = Some(p);
                Some(Grid::profile(p))
            }
            Err(e) => {
                cx.root("graph.grid", ErrorKind::Grid(e));
                None
            }
        },
        (None, true) => doc.grid.clone().and_then(|c| match Grid::new(c.clone()) {
            Ok(grid) => {
                // The stages take a profile name (and an ego box): an inline grid runs when
                // it is a named profile's, its ego box aside.
                let named = Profile::ALL.into_iter().find(|p| {
                    let mut own = p.config();
                    own.ego_box = c.ego_box;
                    own == c
                });
                match named {
                    Some(p) => grid_profile = Some(p),
                    None => cx.root("grid", ErrorKind::InlineGrid),
                }
                Some(grid)
            }
            Err(e) => {
                cx.root(&format!("grid.{}", grid_field(&e)), ErrorKind::Grid(e));
                None
            }
        }),
        (None, false) => {
            grid_profile = Some(Profile::Cpu);
            Some(Grid::profile(Profile::Cpu))
        }
    };
    // Keep checking with the default grid so the other mistakes are found too.
    let mut grid = grid.unwrap_or_else(|| Grid::profile(Profile::Cpu));
    // `[graph] ego_box`: the vehicle's footprint over the profile's (one value for every stage)
    if let Some(b) = &g.ego_box {
        match grid.with_ego_box(*b) {
            Ok(with) => grid = with,
            Err(e) => {
                let field = match &e {
                    GridError::EgoBoxOutside { field, .. } => *field,
                    _ => "ego_box",
                };
                cx.root(&format!("graph.ego_box.{field}"), ErrorKind::Grid(e));
            }
        }
    }

    let max_points = g.max_points.unwrap_or(DEFAULT_MAX_POINTS);
    if max_points == 0 {
        cx.root("graph.max_points", ErrorKind::Zero);
    } else if max_points > MAX_POINTS_LIMIT {
        cx.root(
            "graph.max_points",
            ErrorKind::TooLarge {
                value: max_points,
                limit: MAX_POINTS_LIMIT,
            },
        );
    }

    // [transport]
    if let Some(p) = &doc.transport.prefix
        && !valid_name(p, 32)
    {
        cx.root(
            "transport.prefix",
            ErrorKind::InvalidPrefix { prefix: p.clone() },
        );
    }
    let transport = TransportConfig {
        prefix: doc.transport.prefix.clone(),
        root: doc.transport.root.clone(),
    };

    // Nodes.
    if doc.nodes.is_empty() {
        cx.push(None, None, None, Some("node".into()), ErrorKind::NoNodes);
    }
    let mut nodes: Vec<(usize, Node)> = Vec::new();
    let mut first_line: HashMap<String, usize> = HashMap::new();
    // Services declared by nodes that could not be resolved: their consumers are not told
    // "no producer" on top of the node's own error.
    let mut shadow: BTreeSet<String> = BTreeSet::new();
    for (i, raw) in doc.nodes.iter().enumerate() {
        let Some(raw) = raw else { continue };
        let merged = match raw.name.as_deref().and_then(|n| overlays.get(n)) {
            Some(o) => raw.overlaid(o),
            None => raw.clone(),
        };
        let Some(node) = resolve_node(&mut cx, i, &merged) else {
            shadow_outputs(&mut shadow, &merged);
            continue;
        };
        {
            let line = map
                .nearest(&format!("node[{i}].name"))
                .map_or(0, |s| map.location(s.start).line);
            if let Some(&first) = first_line.get(&node.name) {
                cx.node(
                    i,
                    Some(&node.name),
                    "name",
                    ErrorKind::DuplicateNode {
                        name: node.name.clone(),
                        first_line: first,
                    },
                );
                shadow_outputs(&mut shadow, &merged);
                continue;
            }
            first_line.insert(node.name.clone(), line);
            nodes.push((i, node));
        }
    }

    check_edges(&mut cx, &nodes, &shadow, mode_value);
    let chains = resolve_chains(&mut cx, doc, &nodes);
    check_mode(&mut cx, &nodes, &chains, mode_value);

    if cx.errors.is_empty() {
        Ok(Graph::new(
            name,
            mode_value,
            declared.unwrap_or(mode_value),
            grid,
            grid_profile,
            usize::try_from(max_points).unwrap_or(usize::MAX),
            transport,
            nodes.into_iter().map(|(_, n)| n).collect(),
            chains,
            Arc::clone(doc),
            Arc::clone(map),
        ))
    } else {
        let mut errors = cx.errors;
        errors.sort_by_key(|e| e.location);
        Err(errors)
    }
}

fn shadow_outputs(shadow: &mut BTreeSet<String>, raw: &RawNode) {
    let outputs = raw.outputs.iter().flatten();
    shadow.extend(outputs.filter_map(|e| e.service.clone()));
}

fn positive(cx: &mut Ctx<'_>, i: usize, name: &str, field: &str, value: u64) {
    if value == 0 {
        cx.node(i, Some(name), field, ErrorKind::Zero);
    }
}

fn resolve_edges(cx: &mut Ctx<'_>, i: usize, name: &str, list: &str, raw: &[RawEdge]) -> Vec<Edge> {
    let mut edges = Vec::new();
    for (j, e) in raw.iter().enumerate() {
        let service = match &e.service {
            Some(s) if valid_name(s, 64) => Some(s.clone()),
            Some(s) => {
                let kind = ErrorKind::InvalidName { name: s.clone() };
                cx.node(i, Some(name), &format!("{list}[{j}].service"), kind);
                None
            }
            None => {
                let f = format!("{list}[{j}].service");
                cx.node(i, Some(name), &f, ErrorKind::Missing);
                None
            }
        };
        let message = match &e.message {
            Some(m) => MessageType::from_name(m).or_else(|| {
                let kind = ErrorKind::UnknownMessage { message: m.clone() };
                cx.node(i, Some(name), &format!("{list}[{j}].message"), kind);
                None
            }),
            None => {
                let f = format!("{list}[{j}].message");
                cx.node(i, Some(name), &f, ErrorKind::Missing);
                None
            }
        };
        if let (Some(service), Some(message)) = (service, message) {
            edges.push(Edge { service, message });
        }
    }
    edges
}

/// Fills the defaults of one node and checks its own fields.
fn resolve_node(cx: &mut Ctx<'_>, i: usize, raw: &RawNode) -> Option<Node> {
    let name = match &raw.name {
        Some(n) if valid_name(n, 64) => n.clone(),
        Some(n) => {
            cx.node(i, None, "name", ErrorKind::InvalidName { name: n.clone() });
            return None;
        }
        None => {
            cx.node(i, None, "name", ErrorKind::Missing);
            return None;
        }
    };
    let n = name.as_str();
    let kind = match &raw.kind {
        Some(k) => NodeKind::from_name(k).or_else(|| {
            cx.node(
                i,
                Some(n),
                "kind",
                ErrorKind::UnknownKind { kind: k.clone() },
            );
            None
        }),
        None => {
            cx.node(i, Some(n), "kind", ErrorKind::Missing);
            None
        }
    };
    let binary = raw
        .binary
        .clone()
        .or_else(|| kind.map(NodeKind::default_binary))
        .unwrap_or_default();
    if binary.is_empty() && raw.binary.is_some() {
        cx.node(
            i,
            Some(n),
            "binary",
            ErrorKind::InvalidName {
                name: binary.clone(),
            },
        );
    } else if let (Some(written), Some(k)) = (&raw.binary, kind)
        && *written != k.default_binary()
    {
        // A graph file names a stage kind, never a program to run: the stage binaries come
        // from the install folder (`--bin-dir` on the command line picks another).
        cx.node(
            i,
            Some(n),
            "binary",
            ErrorKind::BinaryNotAllowed {
                binary: written.clone(),
                default: k.default_binary(),
            },
        );
    }

    let inputs = resolve_edges(cx, i, n, "inputs", raw.inputs.as_deref().unwrap_or(&[]));
    let outputs = resolve_edges(cx, i, n, "outputs", raw.outputs.as_deref().unwrap_or(&[]));
    for (list, edges) in [("inputs", &inputs), ("outputs", &outputs)] {
        for (j, e) in edges.iter().enumerate() {
            if edges[..j].iter().any(|p| p.service == e.service) {
                let kind = ErrorKind::DuplicateEdge {
                    service: e.service.clone(),
                };
                cx.node(i, Some(n), &format!("{list}[{j}].service"), kind);
            }
        }
    }

    let heartbeat_ms = raw.heartbeat_ms.unwrap_or(DEFAULT_HEARTBEAT_MS);
    positive(cx, i, n, "heartbeat_ms", heartbeat_ms);
    let heartbeat_timeout_ms = raw
        .heartbeat_timeout_ms
        .unwrap_or(heartbeat_ms.saturating_mul(DEFAULT_HEARTBEAT_TIMEOUT_PERIODS));
    if heartbeat_ms > 0 && heartbeat_timeout_ms <= heartbeat_ms {
        cx.node(
            i,
            Some(n),
            "heartbeat_timeout_ms",
            ErrorKind::HeartbeatTimeoutTooShort {
                heartbeat_ms,
                timeout_ms: heartbeat_timeout_ms,
            },
        );
    }
    let ready_timeout_ms = raw.ready_timeout_ms.unwrap_or(DEFAULT_READY_TIMEOUT_MS);
    positive(cx, i, n, "ready_timeout_ms", ready_timeout_ms);
    let stop_timeout_ms = raw.stop_timeout_ms.unwrap_or(DEFAULT_STOP_TIMEOUT_MS);
    positive(cx, i, n, "stop_timeout_ms", stop_timeout_ms);

    let backoff_ms = raw.backoff_ms.unwrap_or(DEFAULT_BACKOFF_MS);
    positive(cx, i, n, "backoff_ms", backoff_ms);
    let backoff_max_ms = raw
        .backoff_max_ms
        .unwrap_or(DEFAULT_BACKOFF_MAX_MS.max(backoff_ms));
    if backoff_max_ms < backoff_ms {
        cx.node(
            i,
            Some(n),
            "backoff_max_ms",
            ErrorKind::BackoffMaxBelowBackoff {
                backoff_ms,
                backoff_max_ms,
            },
        );
    }
    let restart = RestartPolicy {
        restart: raw.restart.unwrap_or(Restart::OnFailure),
        max_restarts: raw.max_restarts.unwrap_or(DEFAULT_MAX_RESTARTS),
        backoff_ms,
        backoff_max_ms,
    };

    let mut ingest = None;
    let mut forecaster = None;
    if let Some(kind) = kind {
        if kind != NodeKind::Ingest && raw.ingest.is_some() {
            let e = ErrorKind::SectionForOtherKind {
                section: "ingest",
                kind,
            };
            cx.node(i, Some(n), "ingest", e);
        }
        if kind != NodeKind::Forecaster && raw.forecaster.is_some() {
            let e = ErrorKind::SectionForOtherKind {
                section: "forecaster",
                kind,
            };
            cx.node(i, Some(n), "forecaster", e);
        }
        if kind == NodeKind::Ingest {
            let r = raw.ingest.clone().unwrap_or_default();
            let pace = match &r.pace {
                None => Pace::Realtime,
                Some(p) => Pace::parse(p).unwrap_or_else(|| {
                    cx.node(
                        i,
                        Some(n),
                        "ingest.pace",
                        ErrorKind::Pace { pace: p.clone() },
                    );
                    Pace::Realtime
                }),
            };
            let topics = LogNames {
                points_topic: r.points_topic,
                tf_topic: r.tf_topic,
                boxes_topic: r.boxes_topic,
                world_frame: r.world_frame,
                sensor_frame: r.sensor_frame,
            };
            for (flag, value) in topics.flags() {
                if value.trim().is_empty() {
                    let field =
                        format!("ingest.{}", flag.trim_start_matches("--").replace('-', "_"));
                    cx.node(i, Some(n), &field, ErrorKind::EmptyName);
                }
            }
            if let Some(value) = r.sensor_height_m
                && !(value.is_finite() && (0.1..=5.0).contains(&value))
            {
                cx.node(
                    i,
                    Some(n),
                    "ingest.sensor_height_m",
                    ErrorKind::SensorHeight { value },
                );
            }
            if r.pose_service.as_ref().is_some_and(|v| v.trim().is_empty()) {
                cx.node(i, Some(n), "ingest.pose_service", ErrorKind::EmptyName);
            }
            if let Some(ms) = r.pose_max_age_ms {
                if ms == 0 {
                    cx.node(i, Some(n), "ingest.pose_max_age_ms", ErrorKind::Zero);
                } else if ms > MAX_POSE_AGE_MS {
                    let e = ErrorKind::TooLarge {
                        value: ms,
                        limit: MAX_POSE_AGE_MS,
                    };
                    cx.node(i, Some(n), "ingest.pose_max_age_ms", e);
                }
                if r.pose_service.is_none() {
                    cx.node(
                        i,
                        Some(n),
                        "ingest.pose_max_age_ms",
                        ErrorKind::PoseAgeWithoutService,
                    );
                }
            }
            let source = r.source.unwrap_or(Source::Sim);
            let udp_bind = r.udp_bind.as_ref().and_then(|text| {
                let parsed = text.parse::<std::net::SocketAddr>().ok();
                if parsed.is_none() {
                    let e = ErrorKind::UdpAddress { text: text.clone() };
                    cx.node(i, Some(n), "ingest.udp_bind", e);
                }
                parsed
            });
            if source == Source::Udp && r.sensor_metadata.is_none() {
                cx.node(
                    i,
                    Some(n),
                    "ingest.sensor_metadata",
                    ErrorKind::MissingSensorMetadata,
                );
            }
            // like a model, the metadata is relative to the graph file
            let sensor_metadata = r.sensor_metadata.map(|m| cx.beside_graph_file(m));
            ingest = Some(IngestConfig {
                udp_bind,
                sensor_metadata,
                pose_service: r.pose_service,
                pose_max_age_ms: r.pose_max_age_ms,
                source,
                log: r.log,
                pace,
                scenario: r.scenario,
                seed: r.seed.unwrap_or(0),
                topics,
                sensor_height_m: r.sensor_height_m,
            });
        }
        if kind == NodeKind::Forecaster {
            let r = raw.forecaster.clone().unwrap_or_default();
            let backend = r.backend.unwrap_or(Backend::Persistence);
            if backend == Backend::Onnx && r.model.is_none() {
                cx.node(i, Some(n), "forecaster.model", ErrorKind::MissingModel);
            }
            let threads = r.threads.unwrap_or(1);
            if threads == 0 {
                cx.node(i, Some(n), "forecaster.threads", ErrorKind::Zero);
            } else if threads > MAX_THREADS {
                let e = ErrorKind::TooLarge {
                    value: threads,
                    limit: MAX_THREADS,
                };
                cx.node(i, Some(n), "forecaster.threads", e);
            }
            // a relative model path is relative to the graph file, wherever occ runs
            let model = r.model.map(|m| cx.beside_graph_file(m));
            forecaster = Some(ForecasterConfig {
                backend,
                model,
                threads: usize::try_from(threads).unwrap_or(1),
                variant: r.variant.unwrap_or_default(),
            });
        }
    }

    Some(Node {
        name,
        kind: kind?,
        binary,
        args: raw.args.clone().unwrap_or_default(),
        inputs,
        outputs,
        heartbeat_ms,
        heartbeat_timeout_ms,
        ready_timeout_ms,
        stop_timeout_ms,
        restart,
        cpu_priority: raw.cpu_priority.unwrap_or_default(),
        ingest,
        forecaster,
    })
}

/// Forward (non-feedback) successors of each node, by position in `nodes`.
pub(crate) fn forward_successors(nodes: &[&Node]) -> Vec<BTreeSet<usize>> {
    let mut producer: HashMap<&str, (usize, MessageType)> = HashMap::new();
    for (p, n) in nodes.iter().enumerate() {
        for e in &n.outputs {
            producer.entry(e.service.as_str()).or_insert((p, e.message));
        }
    }
    let mut succ = vec![BTreeSet::new(); nodes.len()];
    for (c, n) in nodes.iter().enumerate() {
        for e in &n.inputs {
            if let Some(&(p, m)) = producer.get(e.service.as_str())
                && !m.is_feedback()
                && !e.message.is_feedback()
            {
                succ[p].insert(c);
            }
        }
    }
    succ
}

/// Kahn's algorithm, ties broken by position: the start order, and the nodes left in cycles.
pub(crate) fn kahn(succ: &[BTreeSet<usize>]) -> (Vec<usize>, Vec<usize>) {
    let mut indegree = vec![0usize; succ.len()];
    for s in succ {
        for &c in s {
            indegree[c] += 1;
        }
    }
    let mut ready: BTreeSet<usize> = (0..succ.len()).filter(|&i| indegree[i] == 0).collect();
    let mut order = Vec::with_capacity(succ.len());
    while let Some(i) = ready.pop_first() {
        order.push(i);
        for &c in &succ[i] {
            indegree[c] -= 1;
            if indegree[c] == 0 {
                ready.insert(c);
            }
        }
    }
    let left = (0..succ.len()).filter(|&i| indegree[i] > 0).collect();
    (order, left)
}

fn check_edges(cx: &mut Ctx<'_>, nodes: &[(usize, Node)], shadow: &BTreeSet<String>, mode: Mode) {
    let mut producers: HashMap<&str, (&str, MessageType)> = HashMap::new();
    for (i, n) in nodes {
        for (j, e) in n.outputs.iter().enumerate() {
            let kinds = e.message.producers();
            if !kinds.contains(&n.kind) {
                let producers = kinds
                    .iter()
                    .map(|k| k.name())
                    .collect::<Vec<_>>()
                    .join(", ");
                let kind = ErrorKind::KindCannotProduce {
                    kind: n.kind,
                    message: e.message.name().to_string(),
                    producers,
                };
                cx.node(*i, Some(&n.name), &format!("outputs[{j}].message"), kind);
            }
            if e.message.is_feedback() && mode != Mode::Train {
                let kind = ErrorKind::FeedbackOutsideTrain {
                    message: e.message.name().to_string(),
                    mode,
                };
                cx.node(*i, Some(&n.name), &format!("outputs[{j}].message"), kind);
            }
            match producers.get(e.service.as_str()) {
                Some((first, _)) if *first != n.name => {
                    let kind = ErrorKind::TwoProducers {
                        service: e.service.clone(),
                        first: (*first).to_string(),
                    };
                    cx.node(*i, Some(&n.name), &format!("outputs[{j}].service"), kind);
                }
                Some(_) => {}
                None => {
                    producers.insert(&e.service, (&n.name, e.message));
                }
            }
        }
    }
    for (i, n) in nodes {
        for (j, e) in n.inputs.iter().enumerate() {
            match producers.get(e.service.as_str()) {
                None if shadow.contains(&e.service) => {}
                None => {
                    let kind = ErrorKind::NoProducer {
                        service: e.service.clone(),
                    };
                    cx.node(*i, Some(&n.name), &format!("inputs[{j}].service"), kind);
                }
                Some((producer, m)) if *m != e.message => {
                    let kind = ErrorKind::MessageMismatch {
                        service: e.service.clone(),
                        consumed: e.message.name().to_string(),
                        produced: m.name().to_string(),
                        producer: (*producer).to_string(),
                    };
                    cx.node(*i, Some(&n.name), &format!("inputs[{j}].message"), kind);
                }
                Some(_) => {}
            }
        }
    }

    // Cycles of forward edges.
    let refs: Vec<&Node> = nodes.iter().map(|(_, n)| n).collect();
    let succ = forward_successors(&refs);
    let (_, left) = kahn(&succ);
    if left.is_empty() {
        return;
    }
    let left_set: BTreeSet<usize> = left.iter().copied().collect();
    let mut pred: Vec<Vec<usize>> = vec![Vec::new(); refs.len()];
    for (p, s) in succ.iter().enumerate() {
        for &c in s {
            if left_set.contains(&p) {
                pred[c].push(p);
            }
        }
    }
    let mut reported = BTreeSet::new();
    for &start in &left {
        if reported.contains(&start) {
            continue;
        }
        // Walk predecessors inside the leftover set until a node repeats: that is a cycle.
        let mut walk = vec![start];
        let cycle = loop {
            let Some(&cur) = walk.last() else { break None };
            let Some(&p) = pred[cur].first() else {
                break None;
            };
            if reported.contains(&p) {
                break None;
            }
            if let Some(pos) = walk.iter().position(|&w| w == p) {
                break Some(walk[pos..].to_vec());
            }
            walk.push(p);
        };
        reported.extend(walk.iter().copied());
        let Some(mut cyc) = cycle else { continue };
        // `cyc` runs against the edges; turn it forward and start at the earliest node.
        cyc.reverse();
        let Some(first) = cyc
            .iter()
            .enumerate()
            .min_by_key(|&(_, &v)| v)
            .map(|(k, _)| k)
        else {
            continue;
        };
        cyc.rotate_left(first);
        let head = cyc[0];
        let Some(&tail) = cyc.last() else { continue };
        let mut path: Vec<String> = cyc.iter().map(|&v| refs[v].name.clone()).collect();
        path.push(refs[head].name.clone());
        let tail_outputs: BTreeSet<&str> = refs[tail]
            .outputs
            .iter()
            .map(|e| e.service.as_str())
            .collect();
        let j = refs[head]
            .inputs
            .iter()
            .position(|e| tail_outputs.contains(e.service.as_str()))
            .unwrap_or(0);
        let (idx, node) = &nodes[head];
        cx.node(
            *idx,
            Some(&node.name),
            &format!("inputs[{j}]"),
            ErrorKind::Cycle { path },
        );
    }
}

fn resolve_chains(cx: &mut Ctx<'_>, doc: &RawDoc, nodes: &[(usize, Node)]) -> Vec<Chain> {
    let refs: Vec<&Node> = nodes.iter().map(|(_, n)| n).collect();
    let succ = forward_successors(&refs);
    let position = |name: &str| refs.iter().position(|n| n.name == name);
    let mut chains: Vec<Chain> = Vec::new();
    for (i, raw) in doc.chains.iter().enumerate() {
        let Some(raw) = raw else { continue };
        let name = match &raw.name {
            Some(n) if valid_name(n, 64) => n.clone(),
            Some(n) => {
                cx.chain(i, None, "name", ErrorKind::InvalidName { name: n.clone() });
                continue;
            }
            None => {
                cx.chain(i, None, "name", ErrorKind::Missing);
                continue;
            }
        };
        if chains.iter().any(|c| c.name == name) {
            let e = ErrorKind::DuplicateChain { name: name.clone() };
            cx.chain(i, Some(&name), "name", e);
        }
        let mut ends = Vec::new();
        for (field, value) in [("from", &raw.from), ("to", &raw.to)] {
            match value {
                None => cx.chain(i, Some(&name), field, ErrorKind::Missing),
                Some(node) => match position(node) {
                    Some(p) => ends.push(p),
                    // A node declared but refused has its own error already.
                    None if doc
                        .nodes
                        .iter()
                        .flatten()
                        .any(|n| n.name.as_deref() == Some(node.as_str())) => {}
                    None => {
                        let e = ErrorKind::ChainMissingNode { node: node.clone() };
                        cx.chain(i, Some(&name), field, e);
                    }
                },
            }
        }
        if let [from, to] = ends[..]
            && path_between(&succ, from, to).is_none()
        {
            let e = ErrorKind::ChainNoPath {
                from: refs[from].name.clone(),
                to: refs[to].name.clone(),
            };
            cx.chain(i, Some(&name), "to", e);
        }
        let budget_ms = match raw.budget_ms {
            None => {
                cx.chain(i, Some(&name), "budget_ms", ErrorKind::Missing);
                0
            }
            Some(0) => {
                cx.chain(i, Some(&name), "budget_ms", ErrorKind::Zero);
                0
            }
            Some(b) => b,
        };
        chains.push(Chain {
            name,
            from: raw.from.clone().unwrap_or_default(),
            to: raw.to.clone().unwrap_or_default(),
            budget_ms,
        });
    }
    chains
}

/// A shortest path of forward edges from `from` to `to` (both included), breadth first.
pub(crate) fn path_between(succ: &[BTreeSet<usize>], from: usize, to: usize) -> Option<Vec<usize>> {
    let mut prev = vec![usize::MAX; succ.len()];
    let mut queue = VecDeque::from([from]);
    prev[from] = from;
    while let Some(v) = queue.pop_front() {
        if v == to {
            let mut path = vec![to];
            let mut cur = to;
            while cur != from {
                cur = prev[cur];
                path.push(cur);
            }
            path.reverse();
            return Some(path);
        }
        for &c in &succ[v] {
            if prev[c] == usize::MAX {
                prev[c] = v;
                queue.push_back(c);
            }
        }
    }
    None
}

/// What each mode requires of the ingest and the forecaster.
fn check_mode(cx: &mut Ctx<'_>, nodes: &[(usize, Node)], chains: &[Chain], mode: Mode) {
    for (i, n) in nodes {
        if let Some(ing) = &n.ingest {
            let (live, expected) = match mode {
                Mode::Run => (true, "a live source (source = \"sim\" or \"udp\")"),
                _ => (false, "a log (source = \"log\")"),
            };
            let is_live = matches!(ing.source, Source::Sim | Source::Udp);
            if is_live != live {
                let e = ErrorKind::ModeMismatch {
                    mode,
                    expected,
                    found: format!("source = {:?}", ing.source.name()),
                };
                cx.node(*i, Some(&n.name), "ingest.source", e);
            }
            let pace_need = match (mode, ing.pace) {
                (Mode::Run, Pace::Lockstep) => Some("a real-time pace (not lockstep)"),
                (Mode::Profile, p) if p != Pace::Realtime => Some("pace = \"realtime\""),
                (Mode::Train, p) if p != Pace::Lockstep => Some("pace = \"lockstep\""),
                _ => None,
            };
            if let Some(expected) = pace_need {
                let e = ErrorKind::ModeMismatch {
                    mode,
                    expected,
                    found: format!("pace = \"{}\"", ing.pace),
                };
                cx.node(*i, Some(&n.name), "ingest.pace", e);
            }
        }
        if let Some(f) = &n.forecaster {
            let need = match (mode, f.backend) {
                (Mode::Train, b) if b != Backend::Trainable => Some("backend = \"trainable\""),
                (m, Backend::Trainable) if m != Mode::Train => {
                    Some("backend = \"persistence\" or \"onnx\" (trainable is for train mode)")
                }
                _ => None,
            };
            if let Some(expected) = need {
                let e = ErrorKind::ModeMismatch {
                    mode,
                    expected,
                    found: format!("backend = {:?}", f.backend.name()),
                };
                cx.node(*i, Some(&n.name), "forecaster.backend", e);
            }
        }
    }
    if mode == Mode::Profile && chains.is_empty() {
        cx.root(
            "graph.mode",
            ErrorKind::ModeMismatch {
                mode,
                expected: "at least one [[chain]] latency budget",
                found: "none".into(),
            },
        );
    }
}
