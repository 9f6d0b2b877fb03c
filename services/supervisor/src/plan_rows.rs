//! The planning table of `occ eval`, with its reference rows (ALGORITHMS.md §7, issue 11).
//!
//! Every recorded plan is scored against the expert (the log's future poses), and beside it
//! references computed from the log alone:
//! - **constant**: the ego keeping its current speed and curvature
//!   ([`occ_plan::constant_state_trajectory`]), the planner's default prior and what a flat
//!   cost plans with it;
//! - **constant_accel**: the ego keeping its current acceleration and curvature
//!   ([`occ_plan::constant_accel_spec`]), the scorer's `--prior constant-accel`;
//! - **oracle**: the candidate nearest the expert (least summed L2 over the horizons) among
//!   the candidates the scorer drew for that frame: the same sampler, the per-frame seed
//!   [`occ_plan::frame_seed`] of the scorer's `--seed` and its `--candidates` count, from the
//!   ego state of the same three sweep poses. It bounds what any cost could choose;
//! - **oracle_turns**: the oracle on the frames whose expert turns by more than 0.3 rad
//!   within 3 s, where straight candidates do not help.
//!
//! A frame whose expert leaves the grid at some horizon (its cost would be read from clamped
//! border cells) is counted and reported in a table of its own, never mixed into the main one.
//! A frame without an ego state (a log's first sweep: one pose, so the scorer plans for a
//! stationary ego whatever the ego does) is counted and left out of every row.

use std::collections::BTreeMap;

use anyhow::Context as _;
use occ_geom::{Grid, ObjectBox};
use occ_graph::{Graph, NodeKind};
use occ_log::LogReader;
use occ_plan::{
    Candidates, CostDims, EgoState, MAX_POSE_SPAN_NS, PlanningMetrics, PlanningReport, PriorModel,
    Sampler, SamplerConfig, Waypoint, boxes_in_reference, ego_state_from_poses, expert_trajectory,
    frame_seed, horizon_stamps_s, prior_trajectory,
};
use serde::Serialize;

/// Candidates the scorer draws when its node names no `--candidates`.
const SCORER_DEFAULT_CANDIDATES: usize = 2000;

/// The row names, in table order; `oracle_turns` is the oracle on the frames where the expert
/// turns by more than [`TURN_RAD`] within 3 s.
pub(crate) const ROWS: [&str; 5] = [
    "model",
    "constant",
    "constant_accel",
    "oracle",
    "oracle_turns",
];

/// A frame is a turn when the expert's heading at the last horizon differs from the present
/// one by more than this (about 17°).
pub(crate) const TURN_RAD: f64 = 0.3;

/// A frame's reference trajectories: the scorer's prior and the oracle candidate (none when
/// the scorer reads a bank).
pub(crate) type References = (Vec<Waypoint>, Option<Vec<Waypoint>>);

/// How the scorer of the graph draws its candidates.
#[derive(Debug, Clone)]
pub(crate) struct ScorerDraw {
    /// Candidates per frame (`None`: the scorer reads a bank; no oracle row).
    pub count: Option<usize>,
    /// Base seed.
    pub seed: u64,
    /// The scorer's prior (`--prior`), candidate 0 of its draw.
    pub prior: PriorModel,
}

impl ScorerDraw {
    /// The draw of the graph's scorer node (its `--candidates`, `--seed`, `--bank`).
    pub fn of_graph(graph: &Graph) -> anyhow::Result<ScorerDraw> {
        let Some(node) = graph.nodes().iter().find(|n| n.kind == NodeKind::Scorer) else {
            anyhow::bail!("the graph has no scorer node");
        };
        let parse = |flag: &str| -> anyhow::Result<Option<u64>> {
            node.flag_value(flag)
                .map(|v| {
                    v.parse::<u64>()
                        .with_context(|| format!("node {}: {flag} {v:?}", node.name))
                })
                .transpose()
        };
        let bank = node.flag_value("--bank").is_some();
        let count = parse("--candidates")?
            .map_or(SCORER_DEFAULT_CANDIDATES, |c| c as usize)
            .max(1);
        Ok(ScorerDraw {
            count: (!bank).then_some(count),
            seed: parse("--seed")?.unwrap_or(0),
            prior: scorer_prior(graph)?,
        })
    }
}

/// The prior the graph's first scorer node plans with: its `--prior`, else the scorer's
/// default.
pub(crate) fn scorer_prior(graph: &Graph) -> anyhow::Result<PriorModel> {
    let Some(node) = graph.nodes().iter().find(|n| n.kind == NodeKind::Scorer) else {
        return Ok(PriorModel::default());
    };
    match node.flag_value("--prior") {
        Some(v) => v
            .parse::<PriorModel>()
            .map_err(|e| anyhow::anyhow!("node {}: the scorer's --prior: {e}", node.name)),
        None => Ok(PriorModel::default()),
    }
}

/// One row's metrics: frames whose expert stays on the grid, and those whose expert leaves it.
#[derive(Debug, Clone)]
struct Row {
    on_grid: PlanningMetrics,
    off_grid: PlanningMetrics,
}

/// One row of the report.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PlanningRow {
    /// `model`, `constant`, `constant_accel`, `oracle` or `oracle_turns`.
    pub name: String,
    /// Frames whose expert stays on the grid at every horizon: the main table.
    pub on_grid: PlanningReport,
    /// Frames whose expert leaves the grid at some horizon, reported apart.
    pub off_grid: PlanningReport,
}

/// The planning tables.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PlanningRows {
    /// The rows, in [`ROWS`] order (the oracle only when the scorer samples).
    pub rows: Vec<PlanningRow>,
    /// Frames whose expert leaves the grid.
    pub expert_off_grid: u64,
    /// Frames left out of every row: no ego state (the log's first sweep, where the scorer
    /// can only assume a stationary ego, or no pose at the present time).
    pub without_reference: u64,
}

/// Accumulates the planning tables over logs.
#[derive(Debug)]
pub(crate) struct PlanningTables {
    rows: Vec<(&'static str, Row)>,
    draw: ScorerDraw,
    sampler: Sampler,
    candidates: Candidates,
    stamps_s: Vec<f64>,
    expert_off_grid: u64,
    without_reference: u64,
}

impl PlanningTables {
    /// Tables for `grid` with the graph's scorer draw.
    pub fn new(grid: &Grid, draw: ScorerDraw) -> anyhow::Result<PlanningTables> {
        let metrics = || PlanningMetrics::new(grid).context("planning metrics for the grid");
        let names: &[&'static str] = if draw.count.is_some() {
            &ROWS
        } else {
            &ROWS[..3]
        };
        let mut rows = Vec::new();
        for &name in names {
            rows.push((
                name,
                Row {
                    on_grid: metrics()?,
                    off_grid: metrics()?,
                },
            ));
        }
        let stamps_s = horizon_stamps_s(grid);
        let sampler = Sampler::new(SamplerConfig {
            prior_model: draw.prior,
            ..SamplerConfig::default()
        })
        .context("the scorer's sampler")?;
        Ok(PlanningTables {
            rows,
            draw,
            sampler,
            candidates: Candidates::new(stamps_s.clone()),
            stamps_s,
            expert_off_grid: 0,
            without_reference: 0,
        })
    }

    /// The ego state at the plan of `sweep_id`, as the scorer estimates it: the present pose
    /// and up to two before it (the earlier plans' sweep times), within 1 s. `None` without
    /// the present pose or without an earlier one (the log's first sweep, where the scorer
    /// falls back to a stationary ego whatever the ego does).
    fn ego_state(
        reader: &LogReader,
        plans: &BTreeMap<u64, (i64, Vec<Waypoint>)>,
        sweep_id: u64,
        t0_ns: i64,
    ) -> Option<EgoState> {
        let mut chain = vec![(t0_ns, reader.world_from_sensor(t0_ns)?)];
        for (_, (t_ns, _)) in plans.range(..sweep_id).rev().take(2) {
            let later = chain.last().map_or(t0_ns, |c| c.0);
            if *t_ns >= later || t0_ns.saturating_sub(*t_ns) > MAX_POSE_SPAN_NS {
                break;
            }
            let Some(pose) = reader.world_from_sensor(*t_ns) else {
                break;
            };
            chain.push((*t_ns, pose));
        }
        chain.reverse();
        ego_state_from_poses(&chain).ok()
    }

    /// Adds a log's plans; returns the plans without an expert (the log ends too soon).
    pub fn add_log(
        &mut self,
        grid: &Grid,
        reader: &LogReader,
        plans: &BTreeMap<u64, (i64, Vec<Waypoint>)>,
    ) -> anyhow::Result<u64> {
        let horizons_ns: Vec<i64> = grid
            .config()
            .horizons_ms
            .iter()
            .map(|&ms| i64::try_from(ms).unwrap_or(i64::MAX / 2_000_000) * 1_000_000)
            .collect();
        let dims = CostDims::of(grid);
        let mut without = 0u64;
        for (&sweep_id, (t0_ns, plan)) in plans {
            let at = |t: i64| reader.world_from_sensor(t);
            let Ok(expert) = expert_trajectory(at, *t0_ns, &horizons_ns) else {
                without += 1;
                continue;
            };
            let Some(world_from_ref) = reader.world_from_sensor(*t0_ns) else {
                without += 1;
                continue;
            };
            let boxes: Vec<Vec<ObjectBox>> = horizons_ns
                .iter()
                .map(|h| boxes_in_reference(&world_from_ref, reader.boxes_at(t0_ns + h)))
                .collect();
            // every row is scored on the same frames: one without an ego state (the log's
            // first sweep) has no reference rows and is left out of all of them
            let Some(ego) = Self::ego_state(reader, plans, sweep_id, *t0_ns) else {
                self.without_reference += 1;
                continue;
            };
            let oracle = self.oracle(&ego, sweep_id, &expert)?;
            let constant = prior_trajectory(PriorModel::ConstantSpeed, &ego, &self.stamps_s);
            let accel = prior_trajectory(PriorModel::ConstantAccel, &ego, &self.stamps_s);
            let off_grid = expert
                .iter()
                .any(|w| dims.cell_in_grid(w.x_m, w.y_m).is_none());
            self.expert_off_grid += u64::from(off_grid);
            let turn = expert
                .last()
                .is_some_and(|w| w.heading_rad.abs() > TURN_RAD);
            for (name, row) in &mut self.rows {
                let trajectory: &[Waypoint] = match (*name, &oracle) {
                    ("model", _) => plan,
                    ("constant", _) => &constant,
                    ("constant_accel", _) => &accel,
                    ("oracle", Some(oracle)) => oracle,
                    ("oracle_turns", Some(oracle)) if turn => oracle,
                    _ => continue,
                };
                let metrics = if off_grid {
                    &mut row.off_grid
                } else {
                    &mut row.on_grid
                };
                metrics
                    .add(grid, trajectory, &expert, &boxes)
                    .context("planning metrics")?;
            }
        }
        Ok(without)
    }

    /// The scorer's prior trajectory and the oracle candidate of the plan of `sweep_id` (at
    /// `t0_ns`), for a figure; `None` without a pose at `t0_ns`.
    pub fn references_of(
        &mut self,
        reader: &LogReader,
        plans: &BTreeMap<u64, (i64, Vec<Waypoint>)>,
        sweep_id: u64,
        t0_ns: i64,
        expert: &[Waypoint],
    ) -> anyhow::Result<Option<References>> {
        match Self::ego_state(reader, plans, sweep_id, t0_ns) {
            Some(ego) => Ok(Some(self.references(&ego, sweep_id, expert)?)),
            None => Ok(None),
        }
    }

    /// The scorer's prior trajectory and the oracle candidate of one frame.
    fn references(
        &mut self,
        ego: &EgoState,
        sweep_id: u64,
        expert: &[Waypoint],
    ) -> anyhow::Result<References> {
        let prior = prior_trajectory(self.draw.prior, ego, &self.stamps_s);
        Ok((prior, self.oracle(ego, sweep_id, expert)?))
    }

    /// The oracle candidate of one frame (none when the scorer reads a bank).
    fn oracle(
        &mut self,
        ego: &EgoState,
        sweep_id: u64,
        expert: &[Waypoint],
    ) -> anyhow::Result<Option<Vec<Waypoint>>> {
        let Some(count) = self.draw.count else {
            return Ok(None);
        };
        self.sampler
            .sample_into(
                ego,
                count,
                frame_seed(self.draw.seed, sweep_id),
                &self.stamps_s,
                &mut self.candidates,
            )
            .context("drawing the scorer's candidates")?;
        Ok(oracle_of(&self.candidates, expert))
    }

    /// The report.
    pub fn report(&self) -> PlanningRows {
        PlanningRows {
            rows: self
                .rows
                .iter()
                .map(|(name, row)| PlanningRow {
                    name: (*name).to_string(),
                    on_grid: row.on_grid.report(),
                    off_grid: row.off_grid.report(),
                })
                .collect(),
            expert_off_grid: self.expert_off_grid,
            without_reference: self.without_reference,
        }
    }
}

/// The candidate with the least summed L2 to the expert over the horizons (lowest index
/// among ties), or `None` without candidates.
pub(crate) fn oracle_of(candidates: &Candidates, expert: &[Waypoint]) -> Option<Vec<Waypoint>> {
    let mut best: Option<(f64, &[Waypoint])> = None;
    for c in candidates.iter() {
        let d: f64 = c.iter().zip(expert).map(|(a, b)| a.distance_m(b)).sum();
        if best.is_none_or(|(b, _)| d < b) {
            best = Some((d, c));
        }
    }
    best.map(|(_, c)| c.to_vec())
}

impl PlanningRows {
    /// The table as text: one line per row and horizon group, then the off-grid frames.
    pub fn table(&self) -> String {
        let f =
            |v: Option<f64>, p: usize| v.map_or_else(|| "-".to_string(), |v| format!("{v:.p$}"));
        let mut s = String::new();
        let header = format!(
            "{:>14}  {:>6}  {:>22}  {:>22}  {:>22}\n",
            "row", "plans", "l2_m at 1 / 2 / 3 s", "point_% at 1 / 2 / 3 s", "box_% at 1 / 2 / 3 s"
        );
        for (title, pick) in [
            (
                "expert on the grid",
                (|r: &PlanningRow| &r.on_grid) as fn(&PlanningRow) -> &PlanningReport,
            ),
            (
                "expert leaves the grid (reported apart)",
                |r: &PlanningRow| &r.off_grid,
            ),
        ] {
            s.push_str(&format!("{title}\n{header}"));
            for row in &self.rows {
                let rep = pick(row);
                let three = |v: &[Option<f64>], p: usize| {
                    v.iter().map(|x| f(*x, p)).collect::<Vec<_>>().join(" / ")
                };
                s.push_str(&format!(
                    "{:>14}  {:>6}  {:>22}  {:>22}  {:>22}\n",
                    row.name,
                    rep.samples,
                    three(&rep.l2_m, 2),
                    three(&rep.point_collision_pct, 1),
                    three(&rep.box_collision_pct, 1)
                ));
            }
        }
        s.push_str(&format!(
            "{} frames' expert leaves the grid; {} frames without an ego state (a log's first sweep) left out",
            self.expert_off_grid, self.without_reference
        ));
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_oracle_is_the_nearest_candidate() {
        let mut c = Candidates::new(vec![0.0, 1.0]);
        let wp = |x: f64, y: f64| Waypoint::new(x, y, 0.0);
        c.push(&[wp(0.0, 0.0), wp(0.0, 5.0)]).unwrap();
        c.push(&[wp(0.0, 0.0), wp(1.0, 9.0)]).unwrap();
        let expert = [wp(0.0, 0.0), wp(0.5, 8.0)];
        assert_eq!(
            oracle_of(&c, &expert),
            Some(vec![wp(0.0, 0.0), wp(1.0, 9.0)])
        );
        assert_eq!(oracle_of(&Candidates::new(vec![0.0]), &expert), None);
    }
}
