//! The validated graph: nodes, services and their shapes, start order, hash, mode overlays.

use std::fmt;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use occ_geom::{Grid, Profile};

use crate::error::GraphErrors;
use crate::model::{
    Chain, MessageType, Mode, Node, Pace, Service, Source, TensorSpec, TransportConfig,
};
use crate::raw::{RawDoc, SourceMap};
use crate::validate::{forward_successors, kahn, path_between, resolve};

/// Version tag at the head of the canonical contract; bump it when its layout changes.
pub const GRAPH_HASH_VERSION: &str = "occ.graph_hash.v1";

/// A graph file, validated, with defaults filled in, in one mode.
#[derive(Clone)]
pub struct Graph {
    name: String,
    mode: Mode,
    declared_mode: Mode,
    grid: Grid,
    grid_profile: Option<Profile>,
    max_points: usize,
    transport: TransportConfig,
    nodes: Vec<Node>,
    chains: Vec<Chain>,
    raw: Arc<RawDoc>,
    source: Arc<SourceMap>,
}

impl fmt::Debug for Graph {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Graph")
            .field("file", &self.source.file)
            .field("name", &self.name)
            .field("mode", &self.mode)
            .field("grid_profile", &self.grid_profile)
            .field("nodes", &self.nodes)
            .field("chains", &self.chains)
            .finish_non_exhaustive()
    }
}

fn fnv1a_64(bytes: &[u8]) -> u64 {
    const OFFSET: u64 = 0xcbf2_9ce4_8422_2325;
    const PRIME: u64 = 0x0000_0100_0000_01b3;
    bytes
        .iter()
        .fold(OFFSET, |h, &b| (h ^ u64::from(b)).wrapping_mul(PRIME))
}

impl Graph {
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn new(
        name: String,
        mode: Mode,
        declared_mode: Mode,
        grid: Grid,
        grid_profile: Option<Profile>,
        max_points: usize,
        transport: TransportConfig,
        nodes: Vec<Node>,
        chains: Vec<Chain>,
        raw: Arc<RawDoc>,
        source: Arc<SourceMap>,
    ) -> Graph {
        Graph {
            name,
            mode,
            declared_mode,
            grid,
            grid_profile,
            max_points,
            transport,
            nodes,
            chains,
            raw,
            source,
        }
    }

    /// `[graph] name`.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// The mode this graph is resolved in (its own, or the one given to [`Graph::apply_mode`]).
    pub fn mode(&self) -> Mode {
        self.mode
    }

    /// `[graph] mode`, as the file declares it.
    pub fn declared_mode(&self) -> Mode {
        self.declared_mode
    }

    /// The validated grid.
    pub fn grid(&self) -> &Grid {
        &self.grid
    }

    /// The named profile, when the grid is one (`graph.grid = "cpu"`, or no grid given).
    pub fn grid_profile(&self) -> Option<Profile> {
        self.grid_profile
    }

    /// Maximum points per sweep (`graph.max_points`, default 131072).
    pub fn max_points(&self) -> usize {
        self.max_points
    }

    /// `[transport]`.
    pub fn transport(&self) -> &TransportConfig {
        &self.transport
    }

    /// The iceoryx2 prefix: `[transport] prefix`, or `occ_<first 8 hex digits of the hash>_`.
    pub fn transport_prefix(&self) -> String {
        match &self.transport.prefix {
            Some(p) => p.clone(),
            None => format!("occ_{}_", &self.graph_hash_hex()[..8]),
        }
    }

    /// Sets the iceoryx2 prefix (`occ eval --workers` gives each concurrent graph its own).
    pub fn set_transport_prefix(&mut self, prefix: impl Into<String>) {
        self.transport.prefix = Some(prefix.into());
    }

    /// The nodes, in file order.
    pub fn nodes(&self) -> &[Node] {
        &self.nodes
    }

    /// The node with this name.
    pub fn node(&self, name: &str) -> Option<&Node> {
        self.nodes.iter().find(|n| n.name == name)
    }

    /// The latency chains, in file order.
    pub fn chains(&self) -> &[Chain] {
        &self.chains
    }

    /// The graph file's path, as given to [`crate::load`].
    pub fn file(&self) -> &Path {
        &self.source.file
    }

    /// The graph file's text (recordings store it in their metadata).
    pub fn source_text(&self) -> &str {
        &self.source.text
    }

    /// Dtype, shape and byte size of a message type's payload on this graph's grid.
    pub fn tensor_spec(&self, message: MessageType) -> TensorSpec {
        message.tensor_spec(&self.grid, self.max_points)
    }

    /// Every service, sorted by name: its message type, payload, producer and consumers.
    pub fn services(&self) -> Vec<Service> {
        let mut services: Vec<Service> = Vec::new();
        for n in &self.nodes {
            for e in &n.outputs {
                services.push(Service {
                    name: e.service.clone(),
                    message: e.message,
                    tensor: self.tensor_spec(e.message),
                    producer: n.name.clone(),
                    consumers: Vec::new(),
                });
            }
        }
        for n in &self.nodes {
            for e in &n.inputs {
                if let Some(s) = services.iter_mut().find(|s| s.name == e.service) {
                    s.consumers.push(n.name.clone());
                }
            }
        }
        services.sort_by(|a, b| a.name.cmp(&b.name));
        services
    }

    /// The service with this name.
    pub fn service(&self, name: &str) -> Option<Service> {
        self.services().into_iter().find(|s| s.name == name)
    }

    /// The text that [`Graph::graph_hash`] hashes. It covers what a stage's shared memory
    /// depends on, and nothing else:
    /// - the version tag [`GRAPH_HASH_VERSION`];
    /// - every grid field (floats by their exact bits), whether from a profile or inline;
    /// - every service, sorted by name: name, message type, dtype and shape (sweeps'
    ///   shape carries `max_points`).
    ///
    /// It leaves out node names, binaries, arguments, timeouts, restart policies, chains,
    /// the transport prefix and the mode: changing those does not change what travels on an
    /// edge, and mode overlays cannot change edges, so all modes of a file share one hash.
    pub fn canonical_contract(&self) -> String {
        let c = self.grid.config();
        let mut s = String::new();
        let f = |v: f64| format!("{:#018x}", v.to_bits());
        // Writing into a String cannot fail.
        let _ = writeln!(s, "{GRAPH_HASH_VERSION}");
        for (k, v) in [
            ("x_min_m", c.x_min_m),
            ("x_max_m", c.x_max_m),
            ("y_min_m", c.y_min_m),
            ("y_max_m", c.y_max_m),
            ("z_min_m", c.z_min_m),
            ("z_max_m", c.z_max_m),
            ("cell_m", c.cell_m),
            ("z_cell_m", c.z_cell_m),
            ("ego_box.x_min_m", c.ego_box.x_min_m),
            ("ego_box.x_max_m", c.ego_box.x_max_m),
            ("ego_box.y_min_m", c.ego_box.y_min_m),
            ("ego_box.y_max_m", c.ego_box.y_max_m),
        ] {
            let _ = writeln!(s, "grid.{k}={}", f(v));
        }
        let _ = writeln!(s, "grid.history={}", c.history);
        let _ = writeln!(s, "grid.history_stride={}", c.history_stride);
        let _ = writeln!(s, "grid.sweep_period_ms={}", c.sweep_period_ms);
        let horizons: Vec<String> = c.horizons_ms.iter().map(u64::to_string).collect();
        let _ = writeln!(s, "grid.horizons_ms={}", horizons.join(","));
        for svc in self.services() {
            let shape: Vec<String> = svc.tensor.shape.iter().map(usize::to_string).collect();
            let _ = writeln!(
                s,
                "service {} {} {} [{}]",
                svc.name,
                svc.message.name(),
                svc.tensor.dtype.name(),
                shape.join(",")
            );
        }
        s
    }

    /// FNV-1a (64 bit) of [`Graph::canonical_contract`]: stable across runs, builds and
    /// machines; the transport puts it in every service's attributes.
    pub fn graph_hash(&self) -> u64 {
        fnv1a_64(self.canonical_contract().as_bytes())
    }

    /// [`Graph::graph_hash`] as 16 lowercase hex digits, the form of the `occ.graph_hash`
    /// service attribute.
    pub fn graph_hash_hex(&self) -> String {
        format!("{:016x}", self.graph_hash())
    }

    /// Start order: every node after the producers of its forward inputs (gradient feedback
    /// edges are left out); ties keep file order.
    pub fn topological_order(&self) -> Vec<&Node> {
        let refs: Vec<&Node> = self.nodes.iter().collect();
        let (order, _) = kahn(&forward_successors(&refs));
        order.into_iter().map(|i| refs[i]).collect()
    }

    /// The nodes on any forward path of a chain from its `from` to its `to` node, in start
    /// order: the stages whose work the chain's latency covers.
    pub fn chain_path(&self, chain: &str) -> Option<Vec<&str>> {
        let c = self.chains.iter().find(|c| c.name == chain)?;
        let refs: Vec<&Node> = self.nodes.iter().collect();
        let from = refs.iter().position(|n| n.name == c.from)?;
        let to = refs.iter().position(|n| n.name == c.to)?;
        let succ = forward_successors(&refs);
        path_between(&succ, from, to)?;
        let reach = |start: usize, next: &dyn Fn(usize) -> Vec<usize>| {
            let mut seen = vec![false; refs.len()];
            let mut stack = vec![start];
            while let Some(v) = stack.pop() {
                if !std::mem::replace(&mut seen[v], true) {
                    stack.extend(next(v));
                }
            }
            seen
        };
        let down = reach(from, &|v| succ[v].iter().copied().collect());
        let up = reach(to, &|v| {
            (0..refs.len()).filter(|&p| succ[p].contains(&v)).collect()
        });
        let (order, _) = kahn(&succ);
        Some(
            order
                .into_iter()
                .filter(|&i| down[i] && up[i])
                .map(|i| refs[i].name.as_str())
                .collect(),
        )
    }

    /// The same file resolved in `mode`: its `[mode.<mode>]` overlays applied to the nodes
    /// they name, and everything validated again (errors point at the overlay's keys where
    /// an overlay set the value). Command-line settings such as [`Graph::set_ingest_log`]
    /// are not carried over; apply them afterwards.
    pub fn apply_mode(&self, mode: Mode) -> Result<Graph, GraphErrors> {
        resolve(&self.raw, &self.source, Vec::new(), Some(mode))
            .map_err(|errors| GraphErrors { errors })
    }

    /// Modes for which the file has a `[mode.<name>]` table.
    pub fn overlay_modes(&self) -> Vec<Mode> {
        self.raw
            .modes
            .iter()
            .filter_map(|m| Mode::from_name(&m.key))
            .collect()
    }

    /// Raises `graph.max_points` to at least `points` (at most `MAX_POINTS_LIMIT`), so that
    /// a denser sensor's sweeps travel whole; returns the new value. The sweep edge's shape
    /// carries it, so the hash changes with it.
    pub fn fit_max_points(&mut self, points: usize) -> usize {
        let limit = usize::try_from(crate::MAX_POINTS_LIMIT).unwrap_or(usize::MAX);
        self.max_points = self.max_points.max(points.min(limit));
        self.max_points
    }

    /// Sets the log of every ingest node that reads a log (`--log` on the command line).
    /// The hash does not change.
    pub fn set_ingest_log(&mut self, log: PathBuf) {
        for n in &mut self.nodes {
            if let Some(ing) = &mut n.ingest
                && ing.source == Source::Log
            {
                ing.log = Some(log.clone());
            }
        }
    }
}

impl Graph {
    /// Appends command-line arguments to node `name`'s `args` (a tool such as `occ train`
    /// passing per-run settings); `false` if there is no such node. The hash does not change.
    pub fn push_node_args(&mut self, name: &str, args: impl IntoIterator<Item = String>) -> bool {
        match self.nodes.iter_mut().find(|n| n.name == name) {
            Some(node) => {
                node.args.extend(args);
                true
            }
            None => false,
        }
    }

    /// Sets every forecaster node's backend and model file (`occ eval --model`). The hash
    /// does not change.
    pub fn set_forecaster_model(&mut self, backend: crate::Backend, model: Option<PathBuf>) {
        for n in &mut self.nodes {
            if let Some(f) = &mut n.forecaster {
                f.backend = backend;
                f.model = model.clone();
            }
        }
    }

    /// Sets every forecaster node's variant. The hash does not change.
    pub fn set_forecaster_variant(&mut self, variant: crate::Variant) {
        for n in &mut self.nodes {
            if let Some(f) = &mut n.forecaster {
                f.variant = variant;
            }
        }
    }

    /// The variant of the graph's forecaster (the first forecaster node's; `ours` without one).
    pub fn forecaster_variant(&self) -> crate::Variant {
        self.nodes
            .iter()
            .find_map(|n| n.forecaster.as_ref().map(|f| f.variant))
            .unwrap_or_default()
    }

    /// Sets `flag value` in node `name`'s `args`, replacing the flag's earlier values
    /// (`--flag v` or `--flag=v`); `false` if there is no such node. The hash does not change.
    pub fn set_node_flag(&mut self, name: &str, flag: &str, value: &str) -> bool {
        let Some(node) = self.nodes.iter_mut().find(|n| n.name == name) else {
            return false;
        };
        let mut kept = Vec::with_capacity(node.args.len() + 2);
        let mut args = std::mem::take(&mut node.args).into_iter();
        while let Some(a) = args.next() {
            if a == flag {
                let _ = args.next();
            } else if !a
                .strip_prefix(flag)
                .is_some_and(|rest| rest.starts_with('='))
            {
                kept.push(a);
            }
        }
        kept.push(flag.to_string());
        kept.push(value.to_string());
        node.args = kept;
        true
    }

    /// Sets the topics and frames of every ingest node where `names` sets them
    /// (`--points-topic` ... on the command line). The hash does not change.
    pub fn set_ingest_topics(&mut self, names: &crate::LogNames) {
        for n in &mut self.nodes {
            if let Some(ing) = &mut n.ingest {
                ing.topics = ing.topics.overlaid(names);
            }
        }
    }

    /// The topics and frames of the first ingest node (all unset without one).
    pub fn ingest_topics(&self) -> crate::LogNames {
        self.nodes
            .iter()
            .find_map(|n| n.ingest.as_ref())
            .map(|i| i.topics.clone())
            .unwrap_or_default()
    }

    /// Sets the pace of every ingest node (`--pace` on the command line). The hash does not
    /// change.
    pub fn set_ingest_pace(&mut self, pace: Pace) {
        for n in &mut self.nodes {
            if let Some(ing) = &mut n.ingest {
                ing.pace = pace;
            }
        }
    }

    /// Every node's restart policy set to `never`: a failed stage stops the graph (`occ
    /// train`, which runs the whole run again from its start instead, so that a restart
    /// is exact). The hash does not change.
    pub fn set_restart_never(&mut self) {
        for n in &mut self.nodes {
            n.restart.restart = crate::Restart::Never;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::fnv1a_64;

    #[test]
    fn fnv1a_matches_the_reference_vectors() {
        // From the FNV reference test suite (Landon Curt Noll).
        assert_eq!(fnv1a_64(b""), 0xcbf2_9ce4_8422_2325);
        assert_eq!(fnv1a_64(b"a"), 0xaf63_dc4c_8601_ec8c);
        assert_eq!(fnv1a_64(b"foobar"), 0x8594_4171_f739_67e8);
    }
}
