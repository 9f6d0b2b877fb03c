//! Times the critic's core on the `cpu` profile: simulated urban sweeps (default LiDAR),
//! a persistence forecast for every sweep, one evaluation per sweep once the 3 s of
//! future sweeps are in. Prints the median and p90 of one evaluation (rays, ground
//! truth, raymax, contour render, metrics) and of storing one sweep (filter and ground
//! segmentation), for rayon pools of 1 and 2 threads.
//!
//! `cargo run --release -p occ-critic --example critic_timing [seconds]`

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::print_stdout)]

use occ_clock::Stopwatch;
use occ_critic::{CriticConfig, OnlineCritic};
use occ_geom::{Grid, Profile};
use occ_msg::{DType, FrameHeader, TensorHeader};
use occ_sim::{Scenario, SimConfig, SimSweep, World};

mod common;
use common::wire_sweep;

fn persistence(grid: &Grid, s: &SimSweep) -> Vec<f32> {
    let mut map = vec![false; grid.length * grid.width];
    common::obstacles(grid, s, s, &mut map);
    common::forecast(grid, &common::logits(&map))
}

fn percentile(v: &mut [f64], q: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * q).round() as usize]
}

fn main() {
    let seconds: f64 = std::env::args()
        .nth(1)
        .map_or(6.0, |s| s.parse().expect("seconds"));
    let grid = Grid::profile(Profile::Cpu);
    let sweeps: Vec<SimSweep> = World::new(&SimConfig::new(Scenario::Urban, 1, seconds))
        .unwrap()
        .collect();
    let points: usize = sweeps.iter().map(|s| s.points_sensor.len()).sum();
    println!(
        "cpu profile {}x{}, {} horizons, {} sweeps, {} points per sweep on average",
        grid.width,
        grid.length,
        grid.horizons(),
        sweeps.len(),
        points / sweeps.len()
    );
    let wire: Vec<_> = sweeps.iter().map(wire_sweep).collect();
    let forecasts: Vec<Vec<f32>> = sweeps.iter().map(|s| persistence(&grid, s)).collect();
    let [t, l, w] = grid.forecast_shape();
    for threads in [1, 2] {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        let mut critic = OnlineCritic::new(CriticConfig::new(grid.clone())).unwrap();
        let (mut eval_ms, mut sweep_ms, mut f1) = (Vec::new(), Vec::new(), Vec::new());
        for (s, ((h, rows), logits)) in sweeps.iter().zip(wire.iter().zip(&forecasts)) {
            let watch = Stopwatch::start();
            critic.push_sweep(h, rows).unwrap();
            sweep_ms.push(watch.elapsed_s() * 1e3);
            let frame = FrameHeader {
                sweep_id: s.index,
                sensor_time_ns: s.time_ns,
                ..FrameHeader::default()
            };
            let th = TensorHeader::new(frame, DType::F32, &[2, t, l, w], grid.grid_from_sensor())
                .unwrap();
            critic.push_forecast(&th, logits).unwrap();
            for e in pool.install(|| critic.evaluate_ready()) {
                eval_ms.push(e.elapsed_ns as f64 * 1e-6);
                f1.push(e.metrics_rows()[6][1]);
                critic.recycle(e);
            }
        }
        let summary = critic.finish();
        let n = eval_ms.len();
        println!(
            "threads {threads}: {n} evaluations, evaluation ms p50 {:.1} p90 {:.1} max {:.1}; \
             sweep store ms p50 {:.1}; mean F1 at 3 s {:.3}; discarded at end {}",
            percentile(&mut eval_ms, 0.5),
            percentile(&mut eval_ms, 0.9),
            percentile(&mut eval_ms, 1.0),
            percentile(&mut sweep_ms, 0.5),
            f1.iter().sum::<f32>() / f1.len().max(1) as f32,
            summary.counters.discarded_end_of_log,
        );
    }
}
