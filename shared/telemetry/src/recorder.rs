//! The recorder: stamps in, chains and stage statistics out.

use std::collections::{BTreeMap, HashMap, HashSet};

use occ_msg::FrameHeader;

use crate::error::TelemetryError;
use crate::quantile::Summary;
use crate::report::{
    ChainReport, ChainSeries, LatencyReport, LatencySeries, SeriesPoint, StageReport,
};

/// Default time after a sweep's chain origin at which a sweep that has not reached the
/// chain's end counts as a drop in [`LatencyRecorder::report_at`]: 1 s.
pub const DEFAULT_CHAIN_TIMEOUT_NS: i64 = 1_000_000_000;

/// A latency budget: from one stage to another, rebuilt from the `sweep_id` lineage.
///
/// Mirrors `occ_graph::Chain` (a graph file's `[[chain]]`), without depending on it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ChainSpec {
    /// Unique name, as in the latency report.
    pub name: String,
    /// First stage.
    pub from: String,
    /// Last stage.
    pub to: String,
    /// Budget; a sweep whose chain latency exceeds it is a miss.
    pub budget_ms: u64,
}

impl ChainSpec {
    /// A chain named `name` from stage `from` to stage `to` with a budget in ms.
    pub fn new(
        name: impl Into<String>,
        from: impl Into<String>,
        to: impl Into<String>,
        budget_ms: u64,
    ) -> Self {
        Self {
            name: name.into(),
            from: from.into(),
            to: to.into(),
            budget_ms,
        }
    }
}

/// Where a chain's latency starts for a sweep. The end is always the earliest time the
/// `to` stage finished a sample of that sweep (its stamp's `done_mono_ns`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ChainOrigin {
    /// The header's `ingest_mono_ns`: the time ingest published the sweep (sweep-to-X).
    /// A sweep enters the chain when a stamp of the `from` or the `to` stage is seen.
    #[default]
    IngestPublish,
    /// The earliest `received_mono_ns` of a `from` stamp of the sweep (the `from` stage's
    /// input). A sweep enters the chain with its first `from` stamp.
    FromReceived,
    /// The earliest `done_mono_ns` of a `from` stamp of the sweep (the `from` stage's
    /// publish time). A sweep enters the chain with its first `from` stamp.
    FromDone,
}

/// How the recorder rebuilds chains.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RecorderConfig {
    /// Where chain latency starts.
    pub origin: ChainOrigin,
    /// A sweep that has not reached a chain's end this long after its origin is a drop
    /// (in [`LatencyRecorder::report_at`]; [`LatencyRecorder::report_final`] counts every
    /// unfinished sweep). Must be positive.
    pub chain_timeout_ns: i64,
}

impl Default for RecorderConfig {
    fn default() -> Self {
        Self {
            origin: ChainOrigin::default(),
            chain_timeout_ns: DEFAULT_CHAIN_TIMEOUT_NS,
        }
    }
}

/// One processed sample, as a stage reports it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Stamp<'a> {
    /// The stage (graph node) that processed the sample.
    pub stage: &'a str,
    /// The input (service) the sample came from, for sequence-gap accounting; `None` for a
    /// source such as ingest, whose header is its own output.
    pub input: Option<&'a str>,
    /// The sample's header as received (its `sweep_id` is the lineage; `sequence` is the
    /// upstream publisher's).
    pub header: FrameHeader,
    /// Monotonic time the stage received (started on) the sample, ns.
    pub received_mono_ns: i64,
    /// Monotonic time the stage finished it (published its output), ns.
    pub done_mono_ns: i64,
}

/// What one stage did for one sweep (earliest times over its stamps of the sweep).
#[derive(Debug, Clone, Copy)]
struct StageVisit {
    received_mono_ns: i64,
    done_mono_ns: i64,
}

/// Everything seen of one sweep.
#[derive(Debug, Clone)]
struct SweepRecord {
    sensor_time_ns: i64,
    ingest_mono_ns: i64,
    /// Indexed by stage index.
    visits: HashMap<usize, StageVisit>,
}

/// Sequence-gap state of one input of one stage.
#[derive(Debug, Clone, Default)]
struct InputState {
    last_sequence: Option<u64>,
}

/// Per-stage accumulators.
#[derive(Debug, Clone, Default)]
struct StageState {
    name: String,
    processing_ns: Vec<i64>,
    /// Hand-off from the upstream publish to this stage's receive, per input sample.
    handoff_ns: Vec<i64>,
    inputs: HashMap<String, InputState>,
    drops: u64,
    /// The stage's own count of its input gaps, every input (from its status).
    status_drops: u64,
    restarts: u64,
    discarded: u64,
}

/// Rebuilds latency chains and per-stage statistics from [`Stamp`]s.
///
/// Stamps may arrive in any order across stages and sweeps (chains are matched by
/// `sweep_id`, taking the earliest times). Sequence-gap drops are counted per
/// (stage, input) in arrival order, as a stage processes its input: a jump forward by `k > 1`
/// counts `k - 1` drops; a jump backwards means the publisher restarted and resets the input.
///
/// Memory grows with the number of sweeps (all samples are kept for exact quantiles): a
/// minute at 10 Hz is 600 sweeps.
#[derive(Debug, Clone)]
pub struct LatencyRecorder {
    chains: Vec<ChainSpec>,
    config: RecorderConfig,
    stages: Vec<StageState>,
    stage_index: HashMap<String, usize>,
    sweeps: BTreeMap<u64, SweepRecord>,
}

impl LatencyRecorder {
    /// A recorder for `chains` (report order is this order).
    ///
    /// # Errors
    /// [`TelemetryError::DuplicateChain`], [`TelemetryError::EmptyChainField`] or
    /// [`TelemetryError::InvalidTimeout`].
    pub fn new(chains: Vec<ChainSpec>, config: RecorderConfig) -> Result<Self, TelemetryError> {
        if config.chain_timeout_ns <= 0 {
            return Err(TelemetryError::InvalidTimeout {
                timeout_ns: config.chain_timeout_ns,
            });
        }
        let mut names = HashSet::new();
        for chain in &chains {
            for (field, value) in [
                ("name", &chain.name),
                ("from", &chain.from),
                ("to", &chain.to),
            ] {
                if value.is_empty() {
                    return Err(TelemetryError::EmptyChainField {
                        name: chain.name.clone(),
                        field,
                    });
                }
            }
            if !names.insert(chain.name.as_str()) {
                return Err(TelemetryError::DuplicateChain {
                    name: chain.name.clone(),
                });
            }
        }
        Ok(Self {
            chains,
            config,
            stages: Vec::new(),
            stage_index: HashMap::new(),
            sweeps: BTreeMap::new(),
        })
    }

    /// The declared chains.
    pub fn chains(&self) -> &[ChainSpec] {
        &self.chains
    }

    /// Make `stage` appear in reports even before (or without) any stamp. Stages are
    /// reported in the order they were declared or first stamped.
    pub fn declare_stage(&mut self, stage: &str) {
        self.stage_slot(stage);
    }

    /// Set the restart count of `stage` (the supervisor owns it).
    pub fn set_restarts(&mut self, stage: &str, restarts: u64) {
        let slot = self.stage_slot(stage);
        if let Some(state) = self.stages.get_mut(slot) {
            state.restarts = restarts;
        }
    }

    /// Set the count of input items `stage` dropped itself (from its status).
    pub fn set_discarded(&mut self, stage: &str, discarded: u64) {
        let slot = self.stage_slot(stage);
        if let Some(state) = self.stages.get_mut(slot) {
            state.discarded = discarded;
        }
    }

    /// Set the stage's own count of sequence gaps over all its inputs (from its status).
    /// Stamps name only a step's primary input, so a lost sample of another input (the
    /// critic's sweeps, the recorder's metrics) shows only there. The report gives the
    /// larger of the two counts: a restarted process counts from zero again, while the
    /// stamps' gaps span the restart.
    pub fn set_status_drops(&mut self, stage: &str, drops: u64) {
        let slot = self.stage_slot(stage);
        if let Some(state) = self.stages.get_mut(slot) {
            state.status_drops = drops;
        }
    }

    /// Number of stamps recorded for `stage` (0 for an unknown one).
    pub fn stage_samples(&self, stage: &str) -> usize {
        self.stage_index
            .get(stage)
            .and_then(|&i| self.stages.get(i))
            .map_or(0, |s| s.processing_ns.len())
    }

    /// Record one processed sample.
    pub fn record(&mut self, stamp: &Stamp<'_>) {
        let slot = self.stage_slot(stamp.stage);
        if let Some(state) = self.stages.get_mut(slot) {
            state.processing_ns.push(
                stamp
                    .done_mono_ns
                    .saturating_sub(stamp.received_mono_ns)
                    .max(0),
            );
            // a source's stamp is its own output: no hand-off to measure
            if stamp.input.is_some() && stamp.header.publish_mono_ns > 0 {
                state.handoff_ns.push(
                    stamp
                        .received_mono_ns
                        .saturating_sub(stamp.header.publish_mono_ns)
                        .max(0),
                );
            }
            if let Some(input) = stamp.input {
                let input_state = state.inputs.entry(input.to_owned()).or_default();
                let sequence = stamp.header.sequence;
                if let Some(last) = input_state.last_sequence
                    && sequence > last
                {
                    state.drops += sequence - last - 1;
                }
                input_state.last_sequence = Some(sequence);
            }
        }
        let header = &stamp.header;
        let sweep = self
            .sweeps
            .entry(header.sweep_id)
            .or_insert_with(|| SweepRecord {
                sensor_time_ns: header.sensor_time_ns,
                ingest_mono_ns: header.ingest_mono_ns,
                visits: HashMap::new(),
            });
        let visit = sweep.visits.entry(slot).or_insert(StageVisit {
            received_mono_ns: stamp.received_mono_ns,
            done_mono_ns: stamp.done_mono_ns,
        });
        visit.received_mono_ns = visit.received_mono_ns.min(stamp.received_mono_ns);
        visit.done_mono_ns = visit.done_mono_ns.min(stamp.done_mono_ns);
    }

    /// The report as of monotonic time `now_mono_ns`: an unfinished sweep is a drop once
    /// its origin is older than the chain timeout, and pending before that.
    pub fn report_at(&self, now_mono_ns: i64) -> LatencyReport {
        self.build_report(Some(now_mono_ns))
    }

    /// The report at the end of a run: every sweep that entered a chain and never reached
    /// its end is a drop.
    pub fn report_final(&self) -> LatencyReport {
        self.build_report(None)
    }

    /// Per-sweep chain latencies over sweep (sensor) time, for [`crate::plot`]. Time zero
    /// is the earliest sensor time of any recorded sweep. Unfinished sweeps are listed as
    /// drops (as in [`LatencyRecorder::report_final`]).
    pub fn series(&self) -> LatencySeries {
        let t0_ns = self
            .sweeps
            .values()
            .map(|s| s.sensor_time_ns)
            .min()
            .unwrap_or(0);
        let to_s = |ns: i64| ns.saturating_sub(t0_ns) as f64 / 1e9;
        let chains = self
            .chains
            .iter()
            .map(|chain| {
                let mut points = Vec::new();
                let mut drops_t_s = Vec::new();
                for outcome in self.chain_outcomes(chain) {
                    match outcome.latency_ns {
                        Some(latency_ns) => points.push(SeriesPoint {
                            t_s: to_s(outcome.sensor_time_ns),
                            latency_ms: latency_ns as f64 / 1e6,
                        }),
                        None => drops_t_s.push(to_s(outcome.sensor_time_ns)),
                    }
                }
                points.sort_by(|a, b| a.t_s.total_cmp(&b.t_s));
                drops_t_s.sort_by(f64::total_cmp);
                ChainSeries {
                    name: chain.name.clone(),
                    budget_ms: chain.budget_ms,
                    points,
                    drops_t_s,
                }
            })
            .collect();
        LatencySeries { chains }
    }

    fn stage_slot(&mut self, stage: &str) -> usize {
        if let Some(&i) = self.stage_index.get(stage) {
            return i;
        }
        let i = self.stages.len();
        self.stages.push(StageState {
            name: stage.to_owned(),
            ..StageState::default()
        });
        self.stage_index.insert(stage.to_owned(), i);
        i
    }

    /// The sweeps that entered `chain`, in sweep-id order.
    fn chain_outcomes(&self, chain: &ChainSpec) -> Vec<Outcome> {
        let from = self.stage_index.get(&chain.from).copied();
        let to = self.stage_index.get(&chain.to).copied();
        let mut out = Vec::new();
        for sweep in self.sweeps.values() {
            let from_visit = from.and_then(|i| sweep.visits.get(&i));
            let to_visit = to.and_then(|i| sweep.visits.get(&i));
            let origin_ns = match self.config.origin {
                ChainOrigin::IngestPublish => {
                    if from_visit.is_none() && to_visit.is_none() {
                        continue;
                    }
                    sweep.ingest_mono_ns
                }
                ChainOrigin::FromReceived => match from_visit {
                    Some(v) => v.received_mono_ns,
                    None => continue,
                },
                ChainOrigin::FromDone => match from_visit {
                    Some(v) => v.done_mono_ns,
                    None => continue,
                },
            };
            out.push(Outcome {
                sensor_time_ns: sweep.sensor_time_ns,
                origin_ns,
                latency_ns: to_visit.map(|v| v.done_mono_ns.saturating_sub(origin_ns).max(0)),
            });
        }
        out
    }

    fn build_report(&self, now_mono_ns: Option<i64>) -> LatencyReport {
        let chains = self
            .chains
            .iter()
            .map(|chain| {
                let budget_ns = i64::try_from(chain.budget_ms)
                    .unwrap_or(i64::MAX)
                    .saturating_mul(1_000_000);
                let mut latencies_ns = Vec::new();
                let mut drops = 0u64;
                let mut pending = 0u64;
                let mut misses = 0u64;
                for outcome in self.chain_outcomes(chain) {
                    match outcome.latency_ns {
                        Some(latency_ns) => {
                            if latency_ns > budget_ns {
                                misses += 1;
                            }
                            latencies_ns.push(latency_ns);
                        }
                        None => match now_mono_ns {
                            Some(now)
                                if now.saturating_sub(outcome.origin_ns)
                                    <= self.config.chain_timeout_ns =>
                            {
                                pending += 1;
                            }
                            _ => drops += 1,
                        },
                    }
                }
                let summary = Summary::from_ns(&mut latencies_ns);
                ChainReport {
                    name: chain.name.clone(),
                    from: chain.from.clone(),
                    to: chain.to.clone(),
                    budget_ms: chain.budget_ms,
                    samples: summary.samples,
                    p50_ms: summary.p50_ms,
                    p99_ms: summary.p99_ms,
                    max_ms: summary.max_ms,
                    mean_ms: summary.mean_ms,
                    misses,
                    drops,
                    pending,
                }
            })
            .collect();
        let stages = self
            .stages
            .iter()
            .map(|stage| {
                let mut processing_ns = stage.processing_ns.clone();
                let summary = Summary::from_ns(&mut processing_ns);
                let mut handoff_ns = stage.handoff_ns.clone();
                let handoff = Summary::from_ns(&mut handoff_ns);
                StageReport {
                    name: stage.name.clone(),
                    samples: summary.samples,
                    p50_ms: summary.p50_ms,
                    p99_ms: summary.p99_ms,
                    max_ms: summary.max_ms,
                    mean_ms: summary.mean_ms,
                    handoff_p50_ms: handoff.p50_ms,
                    handoff_p99_ms: handoff.p99_ms,
                    drops: stage.drops.max(stage.status_drops),
                    discarded: stage.discarded,
                    restarts: stage.restarts,
                }
            })
            .collect();
        LatencyReport { chains, stages }
    }
}

/// One sweep of one chain.
#[derive(Debug, Clone, Copy)]
struct Outcome {
    sensor_time_ns: i64,
    origin_ns: i64,
    /// `None`: the sweep never reached the chain's end.
    latency_ns: Option<i64>,
}
