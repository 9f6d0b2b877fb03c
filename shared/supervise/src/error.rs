//! The supervisor's errors, each naming the node it is about.

use std::path::PathBuf;

use occ_transport::TransportError;

use crate::ExitInfo;

/// What went wrong while supervising a graph.
#[derive(Debug, thiserror::Error)]
pub enum SuperviseError {
    /// The graph's transport root is not private to this user.
    #[error("transport root {}: {reason}", path.display())]
    UnsafeRoot {
        /// The root directory.
        path: std::path::PathBuf,
        /// What is wrong with it.
        reason: String,
    },
    /// The run's state directory (lock-step) cannot be made.
    #[error("state directory {}: {reason}", path.display())]
    StateDir {
        /// The directory.
        path: std::path::PathBuf,
        /// What went wrong.
        reason: String,
    },
    /// Another graph holds the transport prefix (or its lock cannot be taken).
    #[error("prefix '{prefix}' ({}): {reason}", path.display())]
    PrefixInUse {
        /// The graph's transport prefix.
        prefix: String,
        /// The lock file.
        path: std::path::PathBuf,
        /// Why the lock was not taken.
        reason: String,
    },
    /// The graph's chains cannot be measured (duplicate or empty chain fields).
    #[error("graph {graph:?}: latency chains: {reason}")]
    Latency {
        /// The graph.
        graph: String,
        /// What was wrong.
        reason: String,
    },
    /// A transport operation of the supervisor itself failed (cleanup, opening a status
    /// service).
    #[error("transport: {op} (prefix '{prefix}'): {source}")]
    Transport {
        /// What the supervisor was doing.
        op: &'static str,
        /// The graph's transport prefix.
        prefix: String,
        /// The transport's error.
        #[source]
        source: Box<TransportError>,
    },
    /// A stage's status service could not be opened.
    #[error("node '{node}': cannot watch its status service: {source}")]
    Watch {
        /// The node.
        node: String,
        /// The transport's error.
        #[source]
        source: Box<TransportError>,
    },
    /// A stage's binary does not exist.
    #[error(
        "node '{node}': binary '{binary}' not found at {} (build every stage with `cargo build --release` at the workspace root, or point --bin-dir at them)",
        path.display()
    )]
    BinaryNotFound {
        /// The node.
        node: String,
        /// The binary's name (`occ-<kind>` or the node's `binary`).
        binary: String,
        /// Where it was looked for.
        path: PathBuf,
    },
    /// A stage process could not be started.
    #[error("node '{node}': cannot start {}: {source}", path.display())]
    Spawn {
        /// The node.
        node: String,
        /// The binary.
        path: PathBuf,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
    /// The spawner thread is gone (it panicked); no stage can be started.
    #[error("node '{node}': the spawner thread is gone")]
    SpawnerGone {
        /// The node that was to be started.
        node: String,
    },
    /// Waiting for, or signalling, a stage process failed.
    #[error("node '{node}': {op}: {source}")]
    Process {
        /// The node.
        node: String,
        /// The operation (`waitpid`, `kill(SIGTERM)`, ...).
        op: &'static str,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
    /// A stage exited with a configuration error (exit code 78): never restarted; the whole
    /// graph stops.
    #[error(
        "node '{node}': configuration error (exit code 78); not restarted, the graph stops (see the stage's log)"
    )]
    Config {
        /// The node.
        node: String,
    },
    /// A stage failed and its policy does not restart it (`restart = "never"`).
    #[error("node '{node}': failed ({reason}) and its restart policy is 'never'; the graph stops")]
    Failed {
        /// The node.
        node: String,
        /// How it failed.
        reason: FailureReason,
    },
    /// A stage failed after using its whole restart budget.
    #[error(
        "node '{node}': failed ({reason}) after {restarts} restarts, its budget (max_restarts = {max_restarts}); the graph stops"
    )]
    RestartBudget {
        /// The node.
        node: String,
        /// How it failed the last time.
        reason: FailureReason,
        /// Restarts done.
        restarts: u32,
        /// The policy's budget.
        max_restarts: u32,
    },
    /// [`crate::Supervisor::start`] was called on a running graph.
    #[error("graph '{graph}' is already started")]
    AlreadyStarted {
        /// The graph's name.
        graph: String,
    },
    /// A watch was asked of a graph that is not started.
    #[error("graph '{graph}' is not started")]
    NotStarted {
        /// The graph's name.
        graph: String,
    },
    /// After the stop, the graph's shared memory could not be removed.
    #[error("graph '{graph}': cannot remove its shared memory (prefix '{prefix}'): {source}")]
    Remnants {
        /// The graph's name.
        graph: String,
        /// The transport prefix.
        prefix: String,
        /// The transport's error.
        #[source]
        source: Box<TransportError>,
    },
}

/// Why a stage counts as failed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FailureReason {
    /// The process exited with a failure (non-zero exit code other than 78, or a signal).
    Exited(ExitInfo),
    /// No heartbeat within `heartbeat_timeout_ms`: hung; the supervisor killed it.
    Hung {
        /// Time since the last status, milliseconds.
        silent_ms: u64,
    },
    /// Not ready within `ready_timeout_ms`; the supervisor killed it.
    NotReady {
        /// The node's ready timeout.
        timeout_ms: u64,
    },
}

impl std::fmt::Display for FailureReason {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Exited(exit) => write!(f, "exited: {exit}"),
            Self::Hung { silent_ms } => write!(f, "hung: no heartbeat for {silent_ms} ms"),
            Self::NotReady { timeout_ms } => write!(f, "not ready within {timeout_ms} ms"),
        }
    }
}
