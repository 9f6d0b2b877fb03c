//! Criterion benchmarks of the planner on both grid profiles: sampling 2000 candidates
//! at the 7 horizons, scoring them against the two heads, and both together (one
//! frame, with the prior), on one thread. Throughput is in candidates.
#![allow(clippy::unwrap_used)] // benchmark harness: a failed set-up should abort the run

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use occ_geom::{Grid, Profile};
use occ_plan::bench::synthetic_heads;
use occ_plan::{
    Candidates, CostSource, EgoState, PRIOR_WEIGHT_PER_M, Prior, Sampler, SamplerConfig, argmin,
    constant_state_trajectory, horizon_stamps_s, score_candidates,
};

const CANDIDATES: usize = 2000;

fn planner(c: &mut Criterion) {
    for profile in [Profile::Cpu, Profile::Reference] {
        let grid = Grid::profile(profile);
        let (residual, logits) = synthetic_heads(&grid, 7);
        let costs = CostSource::Heads {
            residual: &residual,
            logits: &logits,
        };
        let stamps = horizon_stamps_s(&grid);
        let ego = EgoState {
            speed_mps: 8.0,
            curvature_per_m: 0.02,
            ..EgoState::default()
        };
        let reference = constant_state_trajectory(&ego, &stamps);
        let prior = |_: &EgoState| Prior {
            reference: &reference,
            weight_per_m: PRIOR_WEIGHT_PER_M,
        };
        let mut sampler = Sampler::new(SamplerConfig::default()).unwrap();
        let mut cands = Candidates::default();
        let mut scores = Vec::new();
        let mut g = c.benchmark_group(format!("plan/{}", profile.name()));
        g.throughput(Throughput::Elements(CANDIDATES as u64));
        let mut seed = 0u64;
        g.bench_function("sample", |b| {
            b.iter(|| {
                seed += 1;
                sampler
                    .sample_into(&ego, CANDIDATES, seed, &stamps, &mut cands)
                    .unwrap();
            })
        });
        sampler
            .sample_into(&ego, CANDIDATES, 1, &stamps, &mut cands)
            .unwrap();
        g.bench_function("score", |b| {
            b.iter(|| {
                score_candidates(&grid, costs, &cands, Some(prior(&ego)), &mut scores).unwrap();
                argmin(&scores).unwrap()
            })
        });
        g.bench_function("frame", |b| {
            b.iter(|| {
                seed += 1;
                sampler
                    .sample_into(&ego, CANDIDATES, seed, &stamps, &mut cands)
                    .unwrap();
                score_candidates(&grid, costs, &cands, Some(prior(&ego)), &mut scores).unwrap();
                argmin(&scores).unwrap()
            })
        });
        g.finish();
    }
}

criterion_group!(benches, planner);
criterion_main!(benches);
