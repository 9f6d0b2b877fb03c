//! Located validation errors: every mistake in a graph file, with file, line, node and field.

use std::fmt;
use std::path::PathBuf;

use occ_geom::GridError;

use crate::model::{Mode, NodeKind};

/// A position in the graph file, 1-based; `column` counts characters.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub struct Location {
    /// Line, starting at 1.
    pub line: usize,
    /// Column in characters, starting at 1.
    pub column: usize,
}

/// What is wrong. The node, field and position are on the enclosing [`GraphError`].
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ErrorKind {
    /// The file could not be read.
    #[error("cannot read the graph file: {reason}")]
    Read {
        /// The operating system's reason.
        reason: String,
    },
    /// The file is not valid TOML.
    #[error("TOML syntax: {message}")]
    Syntax {
        /// The parser's message.
        message: String,
    },
    /// A key or value does not fit the schema: an unknown field (the format is
    /// `deny_unknown_fields` throughout), a wrong type, an unknown variant.
    #[error("{message}")]
    Schema {
        /// The deserializer's message.
        message: String,
    },
    /// A required field is absent.
    #[error("missing required field")]
    Missing,
    /// A node kind that occ does not have.
    #[error(
        "unknown node kind {kind:?} (known: ingest, voxelizer, forecaster, critic, scorer, recorder)"
    )]
    UnknownKind {
        /// The kind as written.
        kind: String,
    },
    /// A message type that occ does not have.
    #[error(
        "unknown message type {message:?} (known: sweep, bev_input, forecast, freespace, plan, metrics, grad_occ, grad_cost)"
    )]
    UnknownMessage {
        /// The message type as written.
        message: String,
    },
    /// A mode that occ does not have.
    #[error("unknown mode {mode:?} (known: run, replay, train, eval, profile)")]
    UnknownMode {
        /// The mode as written.
        mode: String,
    },
    /// A name with characters outside `[A-Za-z0-9_-]`, or empty.
    #[error("invalid name {name:?}: use 1 to 64 characters from A-Z a-z 0-9 _ -")]
    InvalidName {
        /// The name as written.
        name: String,
    },
    /// Two nodes with one name.
    #[error("duplicate node name {name:?} (first declared on line {first_line})")]
    DuplicateNode {
        /// The name.
        name: String,
        /// Line of the first declaration (0 when unknown).
        first_line: usize,
    },
    /// Two chains with one name.
    #[error("duplicate chain name {name:?}")]
    DuplicateChain {
        /// The name.
        name: String,
    },
    /// The graph declares no node.
    #[error("the graph declares no [[node]]")]
    NoNodes,
    /// A node lists one service twice among its inputs or its outputs, or consumes its own output.
    #[error("service {service:?} appears twice on this node")]
    DuplicateEdge {
        /// The service.
        service: String,
    },
    /// An input that no node produces.
    #[error("input service {service:?} has no producer (no node lists it in its outputs)")]
    NoProducer {
        /// The service.
        service: String,
    },
    /// An input consumed as another message type than it is produced with.
    #[error(
        "service {service:?} is consumed as {consumed:?} but node {producer:?} produces it as {produced:?}"
    )]
    MessageMismatch {
        /// The service.
        service: String,
        /// The type this input declares.
        consumed: String,
        /// The type the producer declares.
        produced: String,
        /// The producing node.
        producer: String,
    },
    /// A service with two producers.
    #[error(
        "service {service:?} is already produced by node {first:?}: a service has one producer"
    )]
    TwoProducers {
        /// The service.
        service: String,
        /// The first producer.
        first: String,
    },
    /// A node kind that cannot publish a message type.
    #[error("a {kind} node cannot produce {message:?} (produced by: {producers})")]
    KindCannotProduce {
        /// The node's kind.
        kind: NodeKind,
        /// The message type.
        message: String,
        /// The kinds that may produce it.
        producers: String,
    },
    /// A gradient (feedback) edge outside train mode.
    #[error("{message:?} is a gradient feedback edge and exists only in train mode, not {mode}")]
    FeedbackOutsideTrain {
        /// The message type.
        message: String,
        /// The graph's mode.
        mode: Mode,
    },
    /// The forward edges form a loop.
    #[error(
        "cycle through nodes {}: only grad_occ/grad_cost feedback edges (train mode) may close a loop",
        path.join(" -> ")
    )]
    Cycle {
        /// The nodes of the loop, the first repeated at the end.
        path: Vec<String>,
    },
    /// A chain names a node the graph does not declare.
    #[error("chain names node {node:?}, which the graph does not declare")]
    ChainMissingNode {
        /// The node.
        node: String,
    },
    /// A chain whose end is not downstream of its start.
    #[error("no path of forward edges from {from:?} to {to:?}")]
    ChainNoPath {
        /// Start node.
        from: String,
        /// End node.
        to: String,
    },
    /// A mode overlay for a node the graph does not declare.
    #[error("overlay names node {node:?}, which the graph does not declare")]
    OverlayUnknownNode {
        /// The node.
        node: String,
    },
    /// A duration or count that must be positive is zero.
    #[error("must be greater than 0")]
    Zero,
    /// A value above its limit.
    #[error("{value} is above the limit of {limit}")]
    TooLarge {
        /// The value.
        value: u64,
        /// The limit.
        limit: u64,
    },
    /// The backoff cap is below the initial backoff.
    #[error("backoff_max_ms = {backoff_max_ms} is below backoff_ms = {backoff_ms}")]
    BackoffMaxBelowBackoff {
        /// Initial backoff.
        backoff_ms: u64,
        /// The cap.
        backoff_max_ms: u64,
    },
    /// The heartbeat deadline is not longer than the heartbeat period.
    #[error("heartbeat_timeout_ms = {timeout_ms} must exceed heartbeat_ms = {heartbeat_ms}")]
    HeartbeatTimeoutTooShort {
        /// Heartbeat period.
        heartbeat_ms: u64,
        /// Deadline.
        timeout_ms: u64,
    },
    /// A pace that does not parse.
    #[error(
        "malformed pace {pace:?}: expected \"realtime\", \"lockstep\" or \"x<factor>\" with a finite factor > 0 (like \"x2.0\")"
    )]
    Pace {
        /// The pace as written.
        pace: String,
    },
    /// A `binary` other than the kind's own: a graph file cannot name a program to run.
    #[error(
        "binary = {binary:?} is not allowed: a graph file names a stage kind, not a program (this kind runs {default} from the install folder; `--bin-dir DIR` on the command line runs another build)"
    )]
    BinaryNotAllowed {
        /// The binary as written.
        binary: String,
        /// The kind's own binary.
        default: String,
    },
    /// An inline `[grid]` that no stage can run: the stages take a named profile.
    #[error(
        "an inline [grid] must be a named profile's (cpu, cpu_ahead or reference) with at most its ego_box changed: the stages take a profile name; use grid = \"...\" and [graph] ego_box"
    )]
    InlineGrid,
    /// A sensor height outside what a vehicle can carry.
    #[error("sensor_height_m = {value} must be within [0.1, 5.0] m")]
    SensorHeight {
        /// The value as written.
        value: f64,
    },
    /// A name that must not be empty (a topic, a frame).
    #[error("must not be empty")]
    EmptyName,
    /// `udp_bind` that is not an address and port.
    #[error("{text:?} is not an address and port (\"127.0.0.1:7502\", \"0.0.0.0:7502\")")]
    UdpAddress {
        /// The value as written.
        text: String,
    },
    /// Source `udp` without the sensor's metadata.
    #[error(
        "source \"udp\" needs the sensor's metadata JSON (sensor_metadata = \"sensor.json\", relative to the graph file)"
    )]
    MissingSensorMetadata,
    /// `pose_max_age_ms` without a `pose_service` to take poses from.
    #[error("applies to poses from outside: set pose_service = \"pose\" too, or drop it")]
    PoseAgeWithoutService,
    /// The onnx backend without a model.
    #[error("backend \"onnx\" needs a model path (model = \"path/to/model.onnx\")")]
    MissingModel,
    /// A kind-specific section on a node of another kind.
    #[error("section [node.{section}] applies to {section} nodes, not to a {kind} node")]
    SectionForOtherKind {
        /// The section.
        section: &'static str,
        /// The node's kind.
        kind: NodeKind,
    },
    /// A value that the graph's mode does not allow.
    #[error("mode {mode} needs {expected}, found {found}")]
    ModeMismatch {
        /// The mode.
        mode: Mode,
        /// What the mode needs.
        expected: &'static str,
        /// What the graph has.
        found: String,
    },
    /// Both a profile name and an inline grid.
    #[error("both graph.grid (a profile name) and a [grid] table: choose one")]
    GridTwice,
    /// The grid is invalid.
    #[error(transparent)]
    Grid(#[from] GridError),
    /// An invalid transport prefix.
    #[error("invalid prefix {prefix:?}: use 1 to 32 characters from A-Z a-z 0-9 _ -")]
    InvalidPrefix {
        /// The prefix.
        prefix: String,
    },
}

/// One mistake in a graph file.
#[derive(Debug, Clone, PartialEq)]
pub struct GraphError {
    /// The graph file.
    pub file: PathBuf,
    /// Where in the file, when known.
    pub location: Option<Location>,
    /// The mode overlay under which the error appears, when it is not the file's own mode.
    pub mode: Option<Mode>,
    /// The node concerned, when there is one.
    pub node: Option<String>,
    /// The chain concerned, when there is one.
    pub chain: Option<String>,
    /// The field, relative to the node or chain when there is one (`heartbeat_ms`,
    /// `ingest.pace`, `outputs[0].message`), otherwise from the file's root (`graph.mode`,
    /// `grid.cell_m`).
    pub field: Option<String>,
    /// What is wrong.
    pub kind: ErrorKind,
}

impl fmt::Display for GraphError {
    /// `file:line:col: node 'x': field 'y': message` (the parts that apply).
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}", self.file.display())?;
        if let Some(loc) = self.location {
            write!(f, ":{}:{}", loc.line, loc.column)?;
        }
        f.write_str(": ")?;
        if let Some(mode) = self.mode {
            write!(f, "mode '{mode}': ")?;
        }
        if let Some(node) = &self.node {
            write!(f, "node '{node}': ")?;
        }
        if let Some(chain) = &self.chain {
            write!(f, "chain '{chain}': ")?;
        }
        if let Some(field) = &self.field {
            write!(f, "field '{field}': ")?;
        }
        write!(f, "{}", self.kind)
    }
}

impl std::error::Error for GraphError {}

/// Every mistake found in a graph file, in file order. Never empty when returned as an error.
#[derive(Debug, Clone, PartialEq)]
pub struct GraphErrors {
    /// The errors.
    pub errors: Vec<GraphError>,
}

impl GraphErrors {
    /// Number of errors.
    pub fn len(&self) -> usize {
        self.errors.len()
    }

    /// Whether there are none.
    pub fn is_empty(&self) -> bool {
        self.errors.is_empty()
    }

    /// Iterates over the errors.
    pub fn iter(&self) -> std::slice::Iter<'_, GraphError> {
        self.errors.iter()
    }
}

impl fmt::Display for GraphErrors {
    /// One line per error.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        for (i, e) in self.errors.iter().enumerate() {
            if i > 0 {
                f.write_str("\n")?;
            }
            write!(f, "{e}")?;
        }
        Ok(())
    }
}

impl std::error::Error for GraphErrors {}

impl<'a> IntoIterator for &'a GraphErrors {
    type Item = &'a GraphError;
    type IntoIter = std::slice::Iter<'a, GraphError>;
    fn into_iter(self) -> Self::IntoIter {
        self.errors.iter()
    }
}
