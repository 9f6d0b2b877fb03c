//! The benchmark of `occ bench plan` and the criterion bench: per frame, sample the
//! candidates for a new ego state and seed (with the prior's trajectory), score them
//! against the two network heads plus the prior
//! (cost evaluated at the touched cells only, or, with the footprint reading, the logits
//! dilated once per frame and read under the footprint) and take the argmin, on one thread.

use occ_clock::Stopwatch;
use occ_geom::Grid;
use serde::Serialize;

use crate::rng::SplitMix64;
use crate::{
    Candidates, CostDims, CostSource, EgoState, Footprint, FootprintReach, PRIOR_WEIGHT_PER_M,
    PlanError, Prior, Sampler, SamplerConfig, argmin, constant_state_trajectory, horizon_stamps_s,
    score_candidates,
};

/// The figures of one `occ bench plan` run (one JSON line).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct BenchResult {
    /// `"plan"`.
    pub bench: String,
    /// Threads used (always 1).
    pub threads: usize,
    /// Grid columns x rows.
    pub grid_cells: [usize; 2],
    /// Horizons (waypoints per candidate).
    pub horizons: usize,
    /// Candidates per frame.
    pub candidates: usize,
    /// Where the occupancy is read: `cell` or `footprint` (the dilation is timed as scoring).
    pub occupancy_read: String,
    /// Timed frames.
    pub iters: usize,
    /// Median of sampling + scoring + argmin per frame, milliseconds.
    pub ms_per_frame_p50: f64,
    /// 99th percentile (nearest rank) of the same, milliseconds.
    pub ms_per_frame_p99: f64,
    /// Fastest frame, milliseconds.
    pub ms_per_frame_min: f64,
    /// Median time of sampling alone, milliseconds.
    pub sample_ms_p50: f64,
    /// Median time of scoring + argmin alone, milliseconds.
    pub score_ms_p50: f64,
    /// Candidates sampled per second at the sampling median.
    pub sampling_candidates_per_s: f64,
    /// Candidates scored per second at the scoring median.
    pub scoring_candidates_per_s: f64,
    /// Candidates sampled and scored per second at the frame median.
    pub candidates_per_s: f64,
}

/// Smooth pseudo-random occupancy logits and residual costs `[T, L, W]` for `grid`.
pub fn synthetic_heads(grid: &Grid, seed: u64) -> (Vec<f32>, Vec<f32>) {
    let (w, l) = (grid.width, grid.length);
    let n = grid.horizons() * w * l;
    let mut rng = SplitMix64::new(seed);
    let mut logits = Vec::with_capacity(n);
    let mut residual = Vec::with_capacity(n);
    for i in 0..n {
        let c = (i % w) as f64;
        let r = ((i / w) % l) as f64;
        let wave = (c * 0.07).sin() * (r * 0.05).cos();
        logits.push((-1.5 + 3.0 * wave + 1.5 * (rng.unit() - 0.5)) as f32);
        residual.push((10.0 * (rng.unit() - 0.5)) as f32);
    }
    (residual, logits)
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let rank = ((q * sorted.len() as f64).ceil() as usize).clamp(1, sorted.len());
    sorted.get(rank - 1).copied().unwrap_or(f64::NAN)
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    percentile(&v, 0.5)
}

/// Times `iters` frames (at least 1, after 3 untimed warm-up frames) of sampling
/// `candidates` candidates over the grid's horizons and scoring them on `grid`, the
/// occupancy read at the waypoint cells or (`footprint`) under the grid's ego footprint.
pub fn run(
    grid: &Grid,
    candidates: usize,
    iters: usize,
    footprint: bool,
) -> Result<BenchResult, PlanError> {
    let iters = iters.max(1);
    let (residual, logits) = synthetic_heads(grid, 7);
    let dims = CostDims::of(grid);
    let reach = FootprintReach::new(grid, &Footprint::of_grid(grid))?;
    let (mut dilated, mut scratch) = (Vec::new(), Vec::new());
    let stamps = horizon_stamps_s(grid);
    let mut sampler = Sampler::new(SamplerConfig::default())?;
    let mut cands = Candidates::with_capacity(stamps.clone(), candidates);
    let mut scores = Vec::with_capacity(candidates);
    let mut frame_ms = Vec::with_capacity(iters);
    let mut sample_ms = Vec::with_capacity(iters);
    let mut score_ms = Vec::with_capacity(iters);
    for frame in 0..iters + 3 {
        let ego = EgoState {
            speed_mps: 2.0 + (frame % 13) as f64,
            curvature_per_m: if frame % 2 == 0 { 0.02 } else { -0.005 },
            ..EgoState::default()
        };
        let sw = Stopwatch::start();
        sampler.sample_into(&ego, candidates, frame as u64, &stamps, &mut cands)?;
        let reference = constant_state_trajectory(&ego, &stamps);
        let prior = Prior {
            reference: &reference,
            weight_per_m: PRIOR_WEIGHT_PER_M,
        };
        let t_sample = sw.elapsed_s();
        let costs = if footprint {
            reach.dilate(&dims, &logits, &mut scratch, &mut dilated)?;
            CostSource::Footprint {
                residual: &residual,
                dilated: &dilated,
                reach: &reach,
            }
        } else {
            CostSource::Heads {
                residual: &residual,
                logits: &logits,
            }
        };
        score_candidates(grid, costs, &cands, Some(prior), &mut scores)?;
        let plan = argmin(&scores)?;
        let t_total = sw.elapsed_s();
        std::hint::black_box(plan);
        if frame >= 3 {
            frame_ms.push(t_total * 1e3);
            sample_ms.push(t_sample * 1e3);
            score_ms.push((t_total - t_sample) * 1e3);
        }
    }
    let mut sorted = frame_ms.clone();
    sorted.sort_by(f64::total_cmp);
    let p50 = percentile(&sorted, 0.5);
    let s50 = median(sample_ms);
    let c50 = median(score_ms);
    let per_s = |ms: f64| candidates as f64 / (ms * 1e-3);
    Ok(BenchResult {
        bench: "plan".into(),
        threads: 1,
        grid_cells: [grid.width, grid.length],
        horizons: stamps.len(),
        candidates,
        occupancy_read: if footprint { "footprint" } else { "cell" }.into(),
        iters,
        ms_per_frame_p50: p50,
        ms_per_frame_p99: percentile(&sorted, 0.99),
        ms_per_frame_min: sorted.first().copied().unwrap_or(f64::NAN),
        sample_ms_p50: s50,
        score_ms_p50: c50,
        sampling_candidates_per_s: per_s(s50),
        scoring_candidates_per_s: per_s(c50),
        candidates_per_s: per_s(p50),
    })
}
