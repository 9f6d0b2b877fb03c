//! Quick timing of `Scorer::plan` (ego state, sampling, scoring, argmin) per frame on a grid
//! profile, over synthetic heads: `cargo run --release -p occ-scorer --example plan_timing --
//! [cpu|reference] [candidates] [frames]`. Prints one line: the median, p99 and min in ms.

#![allow(clippy::print_stdout)] // the example's output

use occ_clock::Stopwatch;
use occ_geom::{Grid, Profile, pose_from_xyz_yaw};
use occ_scorer::{CandidateSource, Scorer, ScorerConfig};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let profile = Profile::from_name(&args.next().unwrap_or_else(|| "cpu".into()))?;
    let count: usize = args.next().map_or(Ok(2000), |s| s.parse())?;
    let frames: usize = args.next().map_or(Ok(300), |s| s.parse())?;
    let grid = Grid::profile(profile);
    let (residual, logits) = occ_plan::bench::synthetic_heads(&grid, 7);
    let mut forecast = logits;
    forecast.extend_from_slice(&residual);
    let mut scorer = Scorer::new(
        grid,
        ScorerConfig {
            candidates: CandidateSource::Sampler { count },
            seed: 0,
            ..ScorerConfig::default()
        },
    )?;
    let mut ms = Vec::with_capacity(frames);
    for k in 0..(frames + 3) as u64 {
        // a gentle left turn at 8 m/s, 10 Hz
        let yaw = 0.002 * k as f64;
        let pose = pose_from_xyz_yaw(-0.8 * k as f64 * yaw.sin(), 0.8 * k as f64, 1.8, yaw);
        scorer.push_pose(k, k as i64 * 100_000_000, pose)?;
        let sw = Stopwatch::start();
        let plan = scorer.plan(&forecast, k)?;
        let t = sw.elapsed_s() * 1e3;
        std::hint::black_box(plan);
        if k >= 3 {
            ms.push(t);
        }
    }
    ms.sort_by(f64::total_cmp);
    let at = |q: f64| ms[((q * ms.len() as f64).ceil() as usize).clamp(1, ms.len()) - 1];
    println!(
        "scorer.plan profile={} candidates={count} frames={frames} ms_p50={:.3} ms_p99={:.3} ms_min={:.3}",
        profile.name(),
        at(0.5),
        at(0.99),
        ms[0]
    );
    Ok(())
}
