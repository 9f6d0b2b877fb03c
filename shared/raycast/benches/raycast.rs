//! Criterion benchmarks of the raycast kernels on the reference grid, 100k-point
//! sweeps, 7 horizons, with rayon pools of 1 and 2 threads.
//! Throughput is reported in cell visits (the traversal-bound unit).
#![allow(clippy::unwrap_used)] // benchmark harness: a failed set-up should abort the run

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use occ_geom::{Grid, Profile};
use occ_raycast::bench::{synthetic_logits, synthetic_rays};
use occ_raycast::{
    DistanceLoss, FreespaceWorkspace, GridDims, Raymax, RenderWorkspace, gt_freespace_with,
    render_distance,
};

fn kernels(c: &mut Criterion) {
    let grid = Grid::profile(Profile::Reference);
    let dims = GridDims::of(&grid).unwrap();
    let horizons = 7;
    let rays = synthetic_rays(&grid, 100_000, horizons, 1).unwrap();
    let logits = synthetic_logits(&dims, horizons, 2);
    let densities: Vec<f32> = logits.iter().map(|&x| (1.0 + x.exp()).ln()).collect();
    let total = horizons * dims.cells();
    let mut gt = vec![0i8; total];
    let mut grad = vec![0f32; total];
    let mut fs = FreespaceWorkspace::new();
    let mut rm = Raymax::new();
    let mut rw = RenderWorkspace::new();
    for threads in [1usize, 2] {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        let mut g = c.benchmark_group(format!("raycast/{threads}t"));
        g.sample_size(10);
        let visits = pool.install(|| {
            gt_freespace_with(&dims, &rays, &mut fs, &mut gt)
                .unwrap()
                .cell_visits
        });
        g.throughput(Throughput::Elements(visits));
        g.bench_function("gt_freespace", |b| {
            b.iter(|| pool.install(|| gt_freespace_with(&dims, &rays, &mut fs, &mut gt).unwrap()))
        });
        let visits = pool.install(|| rm.forward(&dims, &logits, &rays).unwrap().cell_visits);
        g.throughput(Throughput::Elements(visits));
        g.bench_function("raymax_fwd", |b| {
            b.iter(|| pool.install(|| rm.forward(&dims, &logits, &rays).unwrap()))
        });
        g.bench_function("raymax_fwd_bwd", |b| {
            b.iter(|| {
                pool.install(|| {
                    rm.forward(&dims, &logits, &rays).unwrap();
                    rm.backward(&gt, &mut grad).unwrap()
                })
            })
        });
        let visits = pool.install(|| {
            render_distance(
                &dims,
                &densities,
                &rays,
                DistanceLoss::L1,
                &mut rw,
                Some(&mut grad),
            )
            .unwrap()
            .stats
            .cell_visits
        });
        g.throughput(Throughput::Elements(visits));
        g.bench_function("render_fwd_bwd", |b| {
            b.iter(|| {
                pool.install(|| {
                    render_distance(
                        &dims,
                        &densities,
                        &rays,
                        DistanceLoss::L1,
                        &mut rw,
                        Some(&mut grad),
                    )
                    .unwrap()
                    .loss
                })
            })
        });
        g.throughput(Throughput::Elements(
            rays.iter().map(|r| r.len() as u64).sum(),
        ));
        g.bench_function("critic_step", |b| {
            b.iter(|| {
                pool.install(|| {
                    gt_freespace_with(&dims, &rays, &mut fs, &mut gt).unwrap();
                    rm.forward(&dims, &logits, &rays).unwrap();
                    rm.backward(&gt, &mut grad).unwrap()
                })
            })
        });
        g.finish();
    }
}

criterion_group!(benches, kernels);
criterion_main!(benches);
