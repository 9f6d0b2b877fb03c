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

/// Where POSIX shared memory lives on Linux, and so iceoryx2's per-prefix management segment.
const SHM_DIR: &str = "/dev/shm";

/// Whether `name` is iceoryx2 0.10's global management segment of `prefix`:
/// `<prefix><40 hex digits>_node.<version>.global_mgmt` (the digits hash iceoryx2's root;
/// one file per iceoryx2 version that ran). A longer prefix that starts with `prefix` does
/// not match.
fn is_global_mgmt_of(name: &str, prefix: &str) -> bool {
    let Some(rest) = name.strip_prefix(prefix) else {
        return false;
    };
    let (hash, tail) = rest.split_at(rest.len().min(40));
    hash.len() == 40
        && hash.bytes().all(|b| b.is_ascii_hexdigit())
        && tail.starts_with("_node.")
        && tail.ends_with(".global_mgmt")
}

/// The files in `/dev/shm` that hold `config`'s prefix's global management segment.
fn global_mgmt_files(config: &TransportConfig) -> Vec<std::path::PathBuf> {
    std::fs::read_dir(SHM_DIR)
        .map(|dir| {
            dir.filter_map(Result::ok)
                .filter(|e| is_global_mgmt_of(&e.file_name().to_string_lossy(), &config.prefix))
                .map(|e| e.path())
                .collect()
        })
        .unwrap_or_default()
}

/// Makes the prefix's iceoryx2 management segment private to this user. iceoryx2 0.10
/// creates it with mode 0666, so any local user could write its node counter, and a file
/// another user created first under the prefix would stop the graph. A file owned by another
/// user is refused with [`TransportError::ManagementFile`], naming the owner. The user's own
/// file is set to 0600. Returns how many files were checked. The supervisor calls it before
/// it opens its node (a file left by someone else) and right after (the file it created).
pub fn secure_global_mgmt(config: &TransportConfig) -> Result<usize, TransportError> {
    use std::os::unix::fs::{MetadataExt, PermissionsExt};
    // SAFETY: geteuid has no preconditions and cannot fail.
    let me = unsafe { libc::geteuid() };
    let files = global_mgmt_files(config);
    for path in &files {
        let fail = |reason: String| TransportError::ManagementFile {
            path: path.clone(),
            reason,
        };
        let meta = std::fs::symlink_metadata(path)
            .map_err(|e| fail(format!("cannot read its owner: {e}")))?;
        if meta.uid() != me {
            return Err(fail(format!(
                "owned by uid {}, not this user ({me}): another user's file blocks the transport prefix {:?}; remove it, or give the graph another [transport] prefix",
                meta.uid(),
                config.prefix
            )));
        }
        if !meta.file_type().is_file() {
            return Err(fail("not a regular file".into()));
        }
        if meta.permissions().mode() & 0o077 != 0 {
            std::fs::set_permissions(path, std::fs::Permissions::from_mode(0o600))
                .map_err(|e| fail(format!("cannot make it private (0600): {e}")))?;
        }
    }
    Ok(files.len())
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

#[cfg(test)]
mod tests {
    use super::is_global_mgmt_of;

    #[test]
    fn only_the_prefixs_own_management_file_matches() {
        let hash = "9204dd183d1c4d8e1ff592a30766ffa6765aa8b5";
        let name = format!("occ_demo_{hash}_node.0_10_0.global_mgmt");
        assert!(is_global_mgmt_of(&name, "occ_demo_"));
        // a shorter prefix that the name merely starts with
        assert!(!is_global_mgmt_of(&name, "occ_"));
        assert!(!is_global_mgmt_of(&name, "occ_demo_x"));
        assert!(!is_global_mgmt_of(
            &format!("occ_demo_{hash}_node.0_10_0.service"),
            "occ_demo_"
        ));
        assert!(!is_global_mgmt_of(
            "occ_demo_node.0_10_0.global_mgmt",
            "occ_demo_"
        ));
    }
}
