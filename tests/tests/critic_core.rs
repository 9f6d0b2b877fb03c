//! The critic's core end to end on simulated sweeps: ground segmentation, ray sets in
//! the reference frame, ground-truth freespace, raymax, and the paper's metrics.
//! A forecast built from the future sweeps themselves (an oracle) must score better
//! than persistence (the present sweep carried forward), and both far better than a
//! forecast that calls everything occupied.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use occ_geom::{Grid, Pose, Profile, ref_from_sweep};
use occ_ground::{GroundConfig, GroundSegmenter};
use occ_metrics::MetricsAccumulator;
use occ_raycast::evaluate::ForecastEvaluator;
use occ_raycast::{GridDims, Rays, build_rays};
use occ_sim::{Scenario, SimConfig, SimSweep, World};

/// Logits `[L, W]`: +4 where a non-ground point of `sweep` lands (in the reference
/// frame), -4 elsewhere.
fn occupancy_logits(grid: &Grid, sweep: &SimSweep, ground: &[bool], ref_from: &Pose) -> Vec<f32> {
    let mut out = vec![-4.0f32; grid.cells()];
    for (p, &g) in sweep.points_sensor.iter().zip(ground) {
        if g {
            continue;
        }
        let q = ref_from * nalgebra::Point3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
        if let Some(c) = grid.cell_of([q.x, q.y, q.z]) {
            out[c.row * grid.width + c.col] = 4.0;
        }
    }
    out
}

#[test]
fn oracle_beats_persistence_beats_all_occupied_on_simulated_sweeps() {
    let grid = Grid::profile(Profile::Cpu);
    let dims = GridDims::of(&grid).unwrap();
    let horizons = grid.horizon_sweeps();
    let sweeps: Vec<SimSweep> = World::new(&SimConfig::new(Scenario::Urban, 5, 3.5))
        .unwrap()
        .collect();
    let t0 = 2; // the present sweep; horizons reach 30 sweeps (3 s) ahead
    let present = &sweeps[t0];
    let mut seg = GroundSegmenter::new(GroundConfig::default()).unwrap();

    let mut rays = Vec::new();
    let mut oracle = Vec::new();
    let mut persistence = Vec::new();
    let mut present_ground = Vec::new();
    seg.segment(&present.points_sensor, &mut present_ground);
    let present_logits = occupancy_logits(&grid, present, &present_ground, &Pose::identity());
    for &h in &horizons {
        let future = &sweeps[t0 + h];
        let mut ground = Vec::new();
        seg.segment(&future.points_sensor, &mut ground);
        let ref_from = ref_from_sweep(&present.world_from_sensor, &future.world_from_sensor);
        let mut r = Rays::new();
        let stats = build_rays(&grid, &future.points_sensor, &ground, &ref_from, &mut r).unwrap();
        assert!(stats.rays > 10_000, "{stats:?}");
        rays.push(r);
        oracle.extend(occupancy_logits(&grid, future, &ground, &ref_from));
        persistence.extend_from_slice(&present_logits);
    }
    let all_occupied = vec![4.0f32; persistence.len()];

    let mut ev = ForecastEvaluator::new();
    let mut score = |logits: &[f32]| {
        let mut acc = MetricsAccumulator::new(horizons.len()).unwrap();
        ev.evaluate(&dims, logits, &rays, &mut acc).unwrap();
        acc.report()
    };
    let o = score(&oracle);
    let p = score(&persistence);
    let a = score(&all_occupied);
    let (o_t, p_t, a_t) = (
        o.mean.traversed.unwrap(),
        p.mean.traversed.unwrap(),
        a.mean.traversed.unwrap(),
    );
    eprintln!("oracle {o_t:?}\npersistence {p_t:?}\nall occupied {a_t:?}");
    assert!(o_t.f1 > 0.95 && o_t.ap > 0.95, "oracle {o_t:?}");
    assert!(p_t.f1 > 0.8, "persistence {p_t:?}");
    assert!(
        o_t.f1 >= p_t.f1 && o_t.bce < p_t.bce,
        "oracle {o_t:?} vs persistence {p_t:?}"
    );
    assert!(a_t.f1 < 0.05, "all occupied {a_t:?}");
    // Persistence degrades with the horizon: the ego and traffic move.
    let p0 = p.per_horizon[0].traversed.unwrap().f1;
    let p6 = p.per_horizon[6].traversed.unwrap().f1;
    assert!(p6 <= p0, "persistence F1 at 0 s {p0} and at 3 s {p6}");
    // abs-rel is computed on contour rays and is small for the oracle.
    assert!(o.mean.abs_rel.unwrap() < p.mean.abs_rel.unwrap() + 1e-9);
}
