//! The per-process transport node, its explicit configuration, and dead-node cleanup.

use std::path::{Path, PathBuf};

use iceoryx2::config::Config;
use iceoryx2::node::NodeView;
use iceoryx2::prelude::{
    CallbackProgression, FileName, Node, NodeBuilder, NodeName, NodeState, SemanticString,
    SignalHandlingMode, ipc,
};

use crate::error::TransportError;

/// Explicit transport configuration: never read from the working directory or the user's home.
///
/// `prefix` is per graph (for example `occ_<graphhash>_`) and is put in front of every
/// shared-memory object and file iceoryx2 creates, so two graphs (or two tests) never meet.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TransportConfig {
    /// File-name prefix of every iceoryx2 resource of this graph.
    pub prefix: String,
    /// Directory for iceoryx2's node and service files; `None` keeps iceoryx2's default
    /// (`/tmp/iceoryx2/`).
    pub root_path: Option<PathBuf>,
}

impl TransportConfig {
    /// A configuration with the given prefix and iceoryx2's default root path.
    pub fn new(prefix: impl Into<String>) -> Self {
        Self {
            prefix: prefix.into(),
            root_path: None,
        }
    }

    /// The same configuration with another root path.
    pub fn with_root_path(mut self, root_path: impl Into<PathBuf>) -> Self {
        self.root_path = Some(root_path.into());
        self
    }

    /// The iceoryx2 configuration: defaults, with this prefix and root path.
    pub(crate) fn iceoryx_config(&self) -> Result<Config, TransportError> {
        let mut config = Config::default();
        config.global.prefix =
            FileName::new(self.prefix.as_bytes()).map_err(|e| TransportError::InvalidPrefix {
                prefix: self.prefix.clone(),
                reason: format!("{e:?}"),
            })?;
        if let Some(root) = &self.root_path {
            config.global.set_root_path(&root_path(root)?);
        }
        Ok(config)
    }
}

fn root_path(root: &Path) -> Result<iceoryx2::prelude::Path, TransportError> {
    let invalid = |reason: String| TransportError::InvalidRootPath {
        path: root.display().to_string(),
        reason,
    };
    let text = root
        .to_str()
        .ok_or_else(|| invalid("not valid UTF-8".to_string()))?;
    // iceoryx2 joins entries onto the root path, which therefore ends in a separator.
    let text = if text.ends_with('/') {
        text.to_string()
    } else {
        format!("{text}/")
    };
    iceoryx2::prelude::Path::new(text.as_bytes()).map_err(|e| invalid(format!("{e:?}")))
}

/// One process's handle on the transport: an iceoryx2 node under the graph's prefix.
/// Publishers and subscribers are made from it.
///
/// iceoryx2's own signal handling is disabled: the stage runtime owns SIGTERM and SIGINT.
#[derive(Debug)]
pub struct Transport {
    pub(crate) node: Node<ipc::Service>,
    pub(crate) config: TransportConfig,
}

impl Transport {
    /// Create the node `node_name` (for example the stage's name) under `config`'s prefix.
    pub fn new(config: &TransportConfig, node_name: &str) -> Result<Self, TransportError> {
        let ice = config.iceoryx_config()?;
        let name = NodeName::new(node_name).map_err(|e| TransportError::InvalidName {
            what: "node".to_string(),
            name: node_name.to_string(),
            reason: format!("{e:?}"),
        })?;
        let node = NodeBuilder::new()
            .name(&name)
            .config(&ice)
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<ipc::Service>()
            .map_err(|e| TransportError::Node {
                node: node_name.to_string(),
                prefix: config.prefix.clone(),
                cause: format!("{e:?}"),
            })?;
        Ok(Self {
            node,
            config: config.clone(),
        })
    }

    /// The configuration this transport was built with.
    pub fn config(&self) -> &TransportConfig {
        &self.config
    }
}

/// What [`cleanup_dead_nodes`] found and did.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct CleanupReport {
    /// Nodes whose process is alive.
    pub alive: usize,
    /// Nodes whose process is dead.
    pub dead: usize,
    /// Dead nodes whose stale resources (shared memory, ports, service registrations) were
    /// removed, by this call or by a concurrent one.
    pub cleaned: usize,
    /// Dead nodes whose resources could not be removed (see the logs for why).
    pub failed: usize,
    /// Nodes that could not be inspected (other user, or inconsistent state).
    pub inaccessible: usize,
}

/// Remove the stale resources of every dead node under `config`'s prefix: for the supervisor,
/// before it starts the stages and after a stage died. It creates no node itself.
///
/// Uses `Node::list` and `DeadNodeView::try_remove_stale_resources` of iceoryx2 0.10.
pub fn cleanup_dead_nodes(config: &TransportConfig) -> Result<CleanupReport, TransportError> {
    let ice = config.iceoryx_config()?;
    let mut report = CleanupReport::default();
    let mut dead = Vec::new();
    Node::<ipc::Service>::list(&ice, |state| {
        match state {
            NodeState::Alive(_) => report.alive += 1,
            NodeState::Dead(view) => dead.push(view),
            NodeState::Inaccessible(_) | NodeState::Undefined(_) => report.inaccessible += 1,
        }
        CallbackProgression::Continue
    })
    .map_err(|e| TransportError::Cleanup {
        prefix: config.prefix.clone(),
        cause: format!("{e:?}"),
    })?;
    report.dead = dead.len();
    for view in dead {
        let id = *view.id();
        match view.try_remove_stale_resources() {
            Ok(())
            | Err(iceoryx2::node::NodeCleanupFailure::ResourcesAlreadyCleanedUp)
            | Err(iceoryx2::node::NodeCleanupFailure::AnotherInstanceIsCleaningUpTheNode) => {
                report.cleaned += 1;
            }
            Err(e) => {
                tracing::warn!(node = %id, error = ?e, "cannot remove the stale resources of a dead node");
                report.failed += 1;
            }
        }
    }
    Ok(report)
}

/// Remove what iceoryx2 keeps per prefix even when no node is left: its global management
/// segment (a 16-byte node counter in `/dev/shm`). For the supervisor after a clean stop, so that
/// nothing of the graph stays in shared memory. Returns whether something was removed.
///
/// Refuses (with [`TransportError::Cleanup`]) while any node under the prefix is alive; the
/// caller must also ensure that no process starts a node under this prefix meanwhile (the
/// supervisor, having reaped its stages, is the one that starts them). Dead nodes are cleaned
/// first. Uses iceoryx2 0.10's `testing::remove_global_mgmt_segment`, which is `doc(hidden)`:
/// re-check it when upgrading iceoryx2.
pub fn remove_graph_remnants(config: &TransportConfig) -> Result<bool, TransportError> {
    let report = cleanup_dead_nodes(config)?;
    if report.alive > 0 || report.failed > 0 || report.inaccessible > 0 {
        return Err(TransportError::Cleanup {
            prefix: config.prefix.clone(),
            cause: format!("nodes remain under the prefix: {report:?}"),
        });
    }
    let ice = config.iceoryx_config()?;
    // SAFETY: iceoryx2 requires that no other process uses this prefix ("domain") meanwhile;
    // no node under it is alive (checked just above) and the caller guarantees none starts.
    let removed = unsafe { iceoryx2::testing::remove_global_mgmt_segment::<ipc::Service>(&ice) };
    removed.map_err(|e| TransportError::Cleanup {
        prefix: config.prefix.clone(),
        cause: format!("{e:?}"),
    })
}
