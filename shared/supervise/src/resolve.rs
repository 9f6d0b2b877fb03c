//! Where each stage's binary is.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use occ_graph::Node;

/// Maps a node to the path of its binary.
///
/// By default a binary is looked for next to the current executable under the node's
/// `binary` name (`occ-<kind>` unless the graph file names another). Overrides, by kind name
/// (`"ingest"`) or by binary name (`"occ-ingest"`), or one binary for every node, replace that
/// (for tests and development trees).
#[derive(Debug, Clone, Default)]
pub struct BinaryResolver {
    dir: Option<PathBuf>,
    by_kind: BTreeMap<String, PathBuf>,
    by_binary: BTreeMap<String, PathBuf>,
    all: Option<PathBuf>,
}

impl BinaryResolver {
    /// Binaries next to the current executable (its directory; the working directory if it
    /// cannot be found).
    pub fn next_to_current_exe() -> Self {
        let dir = std::env::current_exe()
            .ok()
            .and_then(|exe| exe.parent().map(Path::to_path_buf));
        Self {
            dir,
            ..Self::default()
        }
    }

    /// Binaries in `dir`.
    pub fn in_dir(dir: impl Into<PathBuf>) -> Self {
        Self {
            dir: Some(dir.into()),
            ..Self::default()
        }
    }

    /// One binary for every node (tests: a toy stage whose behaviour the node's `args` pick).
    pub fn single(path: impl Into<PathBuf>) -> Self {
        Self {
            all: Some(path.into()),
            ..Self::default()
        }
    }

    /// Nodes of kind `kind` (its graph-file name, `"forecaster"`) run `path`.
    pub fn with_kind(mut self, kind: impl Into<String>, path: impl Into<PathBuf>) -> Self {
        self.by_kind.insert(kind.into(), path.into());
        self
    }

    /// Nodes whose binary is `binary` (`"occ-forecaster"`) run `path`.
    pub fn with_binary(mut self, binary: impl Into<String>, path: impl Into<PathBuf>) -> Self {
        self.by_binary.insert(binary.into(), path.into());
        self
    }

    /// The path of `node`'s binary: an override by binary name, then by kind, then the
    /// single binary, then the directory joined with the binary's name.
    pub fn resolve(&self, node: &Node) -> PathBuf {
        if let Some(p) = self.by_binary.get(&node.binary) {
            return p.clone();
        }
        if let Some(p) = self.by_kind.get(node.kind.name()) {
            return p.clone();
        }
        if let Some(p) = &self.all {
            return p.clone();
        }
        match &self.dir {
            Some(dir) => dir.join(&node.binary),
            None => PathBuf::from(&node.binary),
        }
    }
}
