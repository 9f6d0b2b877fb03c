//! The file as written: a spanned TOML tree, lenient deserialization of each section into
//! all-optional structs, and the index of every key's position.
//!
//! Each section, node, chain and overlay is deserialized on its own, so a mistake in one
//! does not hide the others. When serde refuses a value (an unknown field, a wrong type),
//! the offending key is removed and the deserialization retried, so every bad key of a node
//! is reported, not just the first, and the rest of the node is still checked.

use std::collections::HashMap;
use std::ops::Range;
use std::path::{Path, PathBuf};

use occ_geom::GridConfig;
use serde::de::DeserializeOwned;
use toml::Spanned;
use toml::de::{DeArray, DeTable, DeValue, ValueDeserializer};

use crate::error::{ErrorKind, Location};
use crate::model::{Backend, CpuPriority, Restart, Source};

/// `[graph]`.
#[derive(Debug, Clone, Default, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct RawGraphSection {
    pub name: Option<String>,
    pub mode: Option<String>,
    pub grid: Option<String>,
    pub max_points: Option<u64>,
    pub ego_box: Option<occ_geom::EgoBox>,
}

/// `[transport]`.
#[derive(Debug, Clone, Default, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct RawTransport {
    pub prefix: Option<String>,
    pub root: Option<PathBuf>,
}

/// One end of an edge.
#[derive(Debug, Clone, Default, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct RawEdge {
    pub service: Option<String>,
    pub message: Option<String>,
}

/// `[node.ingest]`.
#[derive(Debug, Clone, Default, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct RawIngest {
    pub source: Option<Source>,
    pub log: Option<PathBuf>,
    pub pace: Option<String>,
    pub scenario: Option<String>,
    pub seed: Option<u64>,
    pub points_topic: Option<String>,
    pub tf_topic: Option<String>,
    pub boxes_topic: Option<String>,
    pub world_frame: Option<String>,
    pub sensor_frame: Option<String>,
    pub sensor_height_m: Option<f64>,
    pub pose_service: Option<String>,
    pub pose_max_age_ms: Option<u64>,
    pub udp_bind: Option<String>,
    pub sensor_metadata: Option<PathBuf>,
}

impl RawIngest {
    fn overlaid(&self, top: &RawIngest) -> RawIngest {
        RawIngest {
            source: top.source.or(self.source),
            log: top.log.clone().or_else(|| self.log.clone()),
            pace: top.pace.clone().or_else(|| self.pace.clone()),
            scenario: top.scenario.clone().or_else(|| self.scenario.clone()),
            seed: top.seed.or(self.seed),
            points_topic: top
                .points_topic
                .clone()
                .or_else(|| self.points_topic.clone()),
            tf_topic: top.tf_topic.clone().or_else(|| self.tf_topic.clone()),
            boxes_topic: top.boxes_topic.clone().or_else(|| self.boxes_topic.clone()),
            world_frame: top.world_frame.clone().or_else(|| self.world_frame.clone()),
            sensor_frame: top
                .sensor_frame
                .clone()
                .or_else(|| self.sensor_frame.clone()),
            sensor_height_m: top.sensor_height_m.or(self.sensor_height_m),
            pose_service: top
                .pose_service
                .clone()
                .or_else(|| self.pose_service.clone()),
            pose_max_age_ms: top.pose_max_age_ms.or(self.pose_max_age_ms),
            udp_bind: top.udp_bind.clone().or_else(|| self.udp_bind.clone()),
            sensor_metadata: top
                .sensor_metadata
                .clone()
                .or_else(|| self.sensor_metadata.clone()),
        }
    }
}

/// `[node.forecaster]`.
#[derive(Debug, Clone, Default, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct RawForecaster {
    pub backend: Option<Backend>,
    pub model: Option<PathBuf>,
    pub threads: Option<u64>,
    pub variant: Option<crate::model::Variant>,
}

impl RawForecaster {
    fn overlaid(&self, top: &RawForecaster) -> RawForecaster {
        RawForecaster {
            backend: top.backend.or(self.backend),
            model: top.model.clone().or_else(|| self.model.clone()),
            threads: top.threads.or(self.threads),
            variant: top.variant.or(self.variant),
        }
    }
}

/// `[[node]]`.
#[derive(Debug, Clone, Default, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct RawNode {
    pub name: Option<String>,
    pub kind: Option<String>,
    pub binary: Option<String>,
    pub args: Option<Vec<String>>,
    pub inputs: Option<Vec<RawEdge>>,
    pub outputs: Option<Vec<RawEdge>>,
    pub heartbeat_ms: Option<u64>,
    pub heartbeat_timeout_ms: Option<u64>,
    pub ready_timeout_ms: Option<u64>,
    pub stop_timeout_ms: Option<u64>,
    pub restart: Option<Restart>,
    pub cpu_priority: Option<CpuPriority>,
    pub max_restarts: Option<u32>,
    pub backoff_ms: Option<u64>,
    pub backoff_max_ms: Option<u64>,
    pub ingest: Option<RawIngest>,
    pub forecaster: Option<RawForecaster>,
}

/// `[mode.<mode>.<node>]`: the node fields a mode overrides (everything but name, kind and
/// edges, so that every mode of a graph has the same services and the same graph hash).
#[derive(Debug, Clone, Default, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct RawOverlay {
    pub binary: Option<String>,
    pub args: Option<Vec<String>>,
    pub heartbeat_ms: Option<u64>,
    pub heartbeat_timeout_ms: Option<u64>,
    pub ready_timeout_ms: Option<u64>,
    pub stop_timeout_ms: Option<u64>,
    pub restart: Option<Restart>,
    pub cpu_priority: Option<CpuPriority>,
    pub max_restarts: Option<u32>,
    pub backoff_ms: Option<u64>,
    pub backoff_max_ms: Option<u64>,
    pub ingest: Option<RawIngest>,
    pub forecaster: Option<RawForecaster>,
}

impl RawNode {
    /// This node with an overlay's fields on top.
    pub fn overlaid(&self, top: &RawOverlay) -> RawNode {
        let section = |base: &Option<RawIngest>, top: &Option<RawIngest>| match (base, top) {
            (Some(b), Some(t)) => Some(b.overlaid(t)),
            (b, t) => t.clone().or_else(|| b.clone()),
        };
        let fsection = |base: &Option<RawForecaster>, top: &Option<RawForecaster>| match (base, top)
        {
            (Some(b), Some(t)) => Some(b.overlaid(t)),
            (b, t) => t.clone().or_else(|| b.clone()),
        };
        RawNode {
            name: self.name.clone(),
            kind: self.kind.clone(),
            binary: top.binary.clone().or_else(|| self.binary.clone()),
            args: top.args.clone().or_else(|| self.args.clone()),
            inputs: self.inputs.clone(),
            outputs: self.outputs.clone(),
            heartbeat_ms: top.heartbeat_ms.or(self.heartbeat_ms),
            heartbeat_timeout_ms: top.heartbeat_timeout_ms.or(self.heartbeat_timeout_ms),
            ready_timeout_ms: top.ready_timeout_ms.or(self.ready_timeout_ms),
            stop_timeout_ms: top.stop_timeout_ms.or(self.stop_timeout_ms),
            restart: top.restart.or(self.restart),
            cpu_priority: top.cpu_priority.or(self.cpu_priority),
            max_restarts: top.max_restarts.or(self.max_restarts),
            backoff_ms: top.backoff_ms.or(self.backoff_ms),
            backoff_max_ms: top.backoff_max_ms.or(self.backoff_max_ms),
            ingest: section(&self.ingest, &top.ingest),
            forecaster: fsection(&self.forecaster, &top.forecaster),
        }
    }
}

/// `[[chain]]`.
#[derive(Debug, Clone, Default, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct RawChain {
    pub name: Option<String>,
    pub from: Option<String>,
    pub to: Option<String>,
    pub budget_ms: Option<u64>,
}

/// The overlays of one mode.
#[derive(Debug, Clone)]
pub(crate) struct RawMode {
    /// The mode key as written.
    pub key: String,
    /// Overlays by node name, in file order.
    pub nodes: Vec<(String, RawOverlay)>,
}

/// A problem found while reading the file, before any semantic check.
#[derive(Debug, Clone)]
pub(crate) struct RawIssue {
    /// Byte span in the source.
    pub span: Option<Range<usize>>,
    /// Dotted path from the root (`node[1].ingest.pace`), when known.
    pub path: Option<String>,
    /// What is wrong.
    pub kind: ErrorKind,
}

/// The whole file as written.
#[derive(Debug, Clone, Default)]
pub(crate) struct RawDoc {
    pub graph: RawGraphSection,
    /// Whether the document has a `[graph]` table.
    pub has_graph: bool,
    /// `[grid]`, when present and well-formed.
    pub grid: Option<GridConfig>,
    /// Whether the document has a `[grid]` table (well-formed or not).
    pub has_grid: bool,
    pub transport: RawTransport,
    /// Nodes in file order; `None` for an entry that is not a table.
    pub nodes: Vec<Option<RawNode>>,
    pub chains: Vec<Option<RawChain>>,
    pub modes: Vec<RawMode>,
}

/// Where every key of the file is, and how to turn a byte offset into line and column.
#[derive(Debug, Clone)]
pub(crate) struct SourceMap {
    pub file: PathBuf,
    pub text: String,
    line_starts: Vec<usize>,
    spans: HashMap<String, Range<usize>>,
}

impl SourceMap {
    fn new(file: &Path, text: &str) -> SourceMap {
        let mut line_starts = vec![0];
        line_starts.extend(text.match_indices('\n').map(|(i, _)| i + 1));
        SourceMap {
            file: file.to_path_buf(),
            text: text.to_string(),
            line_starts,
            spans: HashMap::new(),
        }
    }

    /// Line and column (characters) of a byte offset.
    pub fn location(&self, offset: usize) -> Location {
        let offset = offset.min(self.text.len());
        let line = self.line_starts.partition_point(|&s| s <= offset).max(1);
        let start = self.line_starts.get(line - 1).copied().unwrap_or(0);
        let column = self
            .text
            .get(start..offset)
            .map_or(offset - start, |s| s.chars().count())
            + 1;
        Location { line, column }
    }

    /// The span of exactly this dotted path.
    pub fn exact(&self, path: &str) -> Option<Range<usize>> {
        self.spans.get(path).cloned()
    }

    /// The span of this path, or of its nearest ancestor that exists in the file.
    pub fn nearest(&self, path: &str) -> Option<Range<usize>> {
        let mut p = path;
        loop {
            if let Some(s) = self.spans.get(p) {
                return Some(s.clone());
            }
            let cut = p.rfind(['.', '['])?;
            p = &p[..cut];
        }
    }

    fn index_table(&mut self, prefix: &str, table: &DeTable<'_>) {
        for (k, v) in table.iter() {
            let path = join_key(prefix, k.get_ref());
            self.spans.insert(path.clone(), k.span());
            self.index_value(&path, v);
        }
    }

    fn index_value(&mut self, path: &str, v: &Spanned<DeValue<'_>>) {
        match v.get_ref() {
            DeValue::Table(t) => self.index_table(path, t),
            DeValue::Array(a) => {
                for (i, e) in a.iter().enumerate() {
                    let p = format!("{path}[{i}]");
                    self.spans.insert(p.clone(), e.span());
                    self.index_value(&p, e);
                }
            }
            _ => {}
        }
    }
}

fn join_key(prefix: &str, key: &str) -> String {
    if prefix.is_empty() {
        key.to_string()
    } else {
        format!("{prefix}.{key}")
    }
}

fn contains(span: &Range<usize>, pos: usize) -> bool {
    span.contains(&pos) || (span.is_empty() && span.start == pos)
}

/// Result of pruning a value at a position.
enum Prune {
    /// A key or element at this relative path was removed.
    Removed(String),
    /// The position is in this value itself, not in a removable child.
    Here,
}

/// Removes the deepest key (or array element) whose key or value holds `pos`.
fn prune(v: &mut Spanned<DeValue<'_>>, pos: usize) -> Option<Prune> {
    let span = v.span();
    match v.get_mut() {
        DeValue::Table(t) => {
            let mut hit: Option<String> = None;
            for (k, val) in t.iter_mut() {
                if contains(&k.span(), pos) {
                    hit = Some(k.get_ref().to_string());
                    break;
                }
                match prune(val, pos) {
                    Some(Prune::Removed(p)) => {
                        let sep = if p.starts_with('[') { "" } else { "." };
                        return Some(Prune::Removed(format!("{}{sep}{p}", k.get_ref())));
                    }
                    Some(Prune::Here) => {
                        hit = Some(k.get_ref().to_string());
                        break;
                    }
                    None => {}
                }
            }
            if let Some(key) = hit {
                t.remove(key.as_str());
                return Some(Prune::Removed(key));
            }
        }
        DeValue::Array(a) => {
            let mut hit = None;
            for (i, e) in a.iter_mut().enumerate() {
                match prune(e, pos) {
                    Some(Prune::Removed(p)) => {
                        let sep = if p.starts_with('[') { "" } else { "." };
                        return Some(Prune::Removed(format!("[{i}]{sep}{p}")));
                    }
                    Some(Prune::Here) => {
                        hit = Some(i);
                        break;
                    }
                    None => {}
                }
            }
            if let Some(i) = hit {
                let kept: DeArray<'_> = std::mem::replace(a, DeArray::new())
                    .into_iter()
                    .enumerate()
                    .filter(|&(j, _)| j != i)
                    .map(|(_, e)| e)
                    .collect();
                *a = kept;
                return Some(Prune::Removed(format!("[{i}]")));
            }
        }
        _ => {}
    }
    contains(&span, pos).then_some(Prune::Here)
}

/// The field named in a serde "missing field `x`" message.
fn missing_field(message: &str) -> Option<&str> {
    let rest = message.strip_prefix("missing field `")?;
    rest.split('`').next()
}

/// Deserializes `value` into `T`, removing and reporting each key serde refuses until the rest
/// fits. `path` is the value's dotted path from the root.
fn lenient<T: DeserializeOwned>(
    value: &Spanned<DeValue<'_>>,
    path: &str,
    issues: &mut Vec<RawIssue>,
) -> Option<T> {
    let mut v = value.clone();
    // Each round removes one key, so the number of keys bounds the rounds; the cap guards
    // against a deserializer error that points nowhere removable.
    for _ in 0..256 {
        let err = match T::deserialize(ValueDeserializer::from(v.clone())) {
            Ok(t) => return Some(t),
            Err(e) => e,
        };
        let message = err.message().to_string();
        let span = err.span();
        let removed = span.as_ref().and_then(|s| prune(&mut v, s.start));
        let rel = match (&removed, missing_field(&message)) {
            (Some(Prune::Removed(p)), Some(m)) => Some(format!("{p}.{m}")),
            (Some(Prune::Removed(p)), None) => Some(p.clone()),
            (_, Some(m)) => Some(m.to_string()),
            _ => None,
        };
        let field_path = rel.map(|r| {
            if r.starts_with('[') {
                format!("{path}{r}")
            } else {
                join_key(path, &r)
            }
        });
        let kind = if missing_field(&message).is_some() {
            ErrorKind::Missing
        } else {
            ErrorKind::Schema { message }
        };
        issues.push(RawIssue {
            span,
            path: field_path,
            kind,
        });
        if !matches!(removed, Some(Prune::Removed(_))) {
            return None;
        }
    }
    None
}

fn not_a(what: &str, path: &str, v: &Spanned<DeValue<'_>>, issues: &mut Vec<RawIssue>) {
    issues.push(RawIssue {
        span: Some(v.span()),
        path: Some(path.to_string()),
        kind: ErrorKind::Schema {
            message: format!("invalid type: {}, expected {what}", v.get_ref().type_str()),
        },
    });
}

/// Reads the file's text into the raw document and its source map, or the syntax errors.
pub(crate) fn read(file: &Path, text: &str) -> (RawDoc, SourceMap, Vec<RawIssue>) {
    let mut map = SourceMap::new(file, text);
    let mut issues = Vec::new();
    let mut doc = RawDoc::default();
    let (root, syntax) = DeTable::parse_recoverable(text);
    if !syntax.is_empty() {
        // The parser recovers and goes on, which often yields follow-on errors on the same
        // line; the first per line is the one that matters.
        let mut seen_lines = Vec::new();
        for e in syntax {
            let line = e.span().map(|s| map.location(s.start).line);
            if seen_lines.contains(&line) {
                continue;
            }
            seen_lines.push(line);
            issues.push(RawIssue {
                span: e.span(),
                path: None,
                kind: ErrorKind::Syntax {
                    message: e.message().to_string(),
                },
            });
        }
        return (doc, map, issues);
    }
    map.index_table("", root.get_ref());
    for (k, v) in root.get_ref().iter() {
        let key = k.get_ref().as_ref();
        match key {
            "graph" => {
                doc.has_graph = true;
                doc.graph = lenient(v, "graph", &mut issues).unwrap_or_default();
            }
            "grid" => {
                doc.has_grid = true;
                doc.grid = lenient(v, "grid", &mut issues);
            }
            "transport" => {
                doc.transport = lenient(v, "transport", &mut issues).unwrap_or_default();
            }
            "node" | "chain" => {
                let DeValue::Array(items) = v.get_ref() else {
                    not_a("an array of tables ([[node]] / [[chain]])", key, v, &mut issues);
                    continue;
                };
                for (i, item) in items.iter().enumerate() {
                    let path = format!("{key}[{i}]");
                    if key == "node" {
                        doc.nodes.push(lenient(item, &path, &mut issues));
                    } else {
                        doc.chains.push(lenient(item, &path, &mut issues));
                    }
                }
            }
            "mode" => {
                let DeValue::Table(modes) = v.get_ref() else {
                    not_a("a table of modes ([mode.<name>.<node>])", key, v, &mut issues);
                    continue;
                };
                for (mk, mv) in modes.iter() {
                    let mpath = format!("mode.{}", mk.get_ref());
                    let DeValue::Table(nodes) = mv.get_ref() else {
                        not_a("a table of node overlays", &mpath, mv, &mut issues);
                        continue;
                    };
                    let mut raw = RawMode {
                        key: mk.get_ref().to_string(),
                        nodes: Vec::new(),
                    };
                    for (nk, nv) in nodes.iter() {
                        let npath = format!("{mpath}.{}", nk.get_ref());
                        if !nv.get_ref().is_table() {
                            not_a("a table of node fields", &npath, nv, &mut issues);
                            continue;
                        }
                        if let Some(o) = lenient(nv, &npath, &mut issues) {
                            raw.nodes.push((nk.get_ref().to_string(), o));
                        }
                    }
                    doc.modes.push(raw);
                }
            }
            _ => issues.push(RawIssue {
                span: Some(k.span()),
                path: Some(key.to_string()),
                kind: ErrorKind::Schema {
                    message: format!(
                        "unknown section `{key}`, expected one of `graph`, `grid`, `transport`, `node`, `chain`, `mode`"
                    ),
                },
            }),
        }
    }
    (doc, map, issues)
}
