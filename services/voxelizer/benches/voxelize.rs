//! Criterion benchmark: push + voxelize of 100k-point sweeps with a full history.
#![allow(clippy::unwrap_used)] // a benchmark aborts on a broken setup

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use occ_geom::{Grid, Pose, Profile, pose_from_xyz_yaw};
use occ_voxelizer::{Voxelizer, bench::synthetic_sweep};

fn voxelize(c: &mut Criterion) {
    for profile in [Profile::Reference, Profile::Cpu] {
        let grid = Grid::profile(profile);
        let sweep = synthetic_sweep(100_000, 7);
        let mut v = Voxelizer::new(grid.clone());
        let capacity = (grid.history() - 1) * grid.config().history_stride + 1;
        for k in 0..capacity {
            v.push(
                k as u64,
                0,
                pose_from_xyz_yaw(0.0, k as f64, 1.84, 0.0),
                &sweep,
            )
            .unwrap();
        }
        let mut out = vec![0u8; v.input_len()];
        let mut group = c.benchmark_group(format!("voxelize/{}", profile.name()));
        group.throughput(Throughput::Elements(1));
        group.sample_size(20);
        let mut k = capacity as u64;
        group.bench_function("push+voxelize (elements = sweeps)", |b| {
            b.iter(|| {
                v.push(k, 0, Pose::identity(), &sweep).unwrap();
                k += 1;
                v.voxelize_into(&mut out).unwrap()
            })
        });
        group.finish();
    }
}

criterion_group!(benches, voxelize);
criterion_main!(benches);
