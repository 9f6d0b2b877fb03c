//! The graph's own persistence (voxelizer then `occ_forecaster::Persistence`) scored by
//! the online critic: horizon 0 is the present sweep's own occupancy, so F1 there must
//! be high. Guards against a layout or frame mismatch between voxelizer, forecaster and
//! critic, and against scoring ground returns as obstacles.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use occ_critic::{CriticConfig, OnlineCritic};
use occ_forecaster::{Backend, Persistence};
use occ_geom::{Grid, GridConfig};
use occ_msg::{DType, FrameHeader, SweepHeader, TensorHeader};
use occ_sim::{Scenario, SimConfig, SimSweep, World};
use occ_voxelizer::Voxelizer;

fn wire_sweep(s: &SimSweep, sweep_id: u64) -> (SweepHeader, Vec<f32>) {
    let p = &s.world_from_sensor;
    let t = p.translation.vector;
    let q = p.rotation.coords;
    let header = SweepHeader {
        frame: FrameHeader {
            sequence: sweep_id,
            sweep_id,
            sensor_time_ns: s.time_ns,
            ..FrameHeader::default()
        },
        world_from_sensor_translation_m: [t.x, t.y, t.z],
        world_from_sensor_rotation_xyzw: [q.x, q.y, q.z, q.w],
        points: s.points_sensor.len() as u32,
        ..SweepHeader::default()
    };
    let rows = s
        .points_sensor
        .iter()
        .zip(&s.intensity)
        .flat_map(|(p, &i)| [p[0], p[1], p[2], i])
        .collect();
    (header, rows)
}

#[test]
fn graph_persistence_scores_high_at_horizon_zero() {
    let mut c = GridConfig::cpu();
    c.horizons_ms = vec![0, 200];
    let grid = Grid::new(c).unwrap();
    let sweeps: Vec<SimSweep> = World::new(&SimConfig::new(Scenario::Urban, 5, 0.6))
        .unwrap()
        .collect();
    let mut vox = Voxelizer::new(grid.clone());
    let mut critic = OnlineCritic::new(CriticConfig::new(grid.clone())).unwrap();
    let mut persistence = Persistence::new(&grid);
    let [t, l, w] = grid.forecast_shape();
    let mut input = vec![0u8; vox.input_len()];
    let mut logits = vec![0f32; t * l * w];
    let mut residual = vec![0f32; t * l * w];
    let mut evals = Vec::new();
    for (i, s) in sweeps.iter().enumerate() {
        let id = i as u64;
        vox.push(id, s.time_ns, s.world_from_sensor, &s.points_sensor)
            .unwrap();
        vox.voxelize_into(&mut input).unwrap();
        persistence
            .forecast(&input, &mut logits, &mut residual)
            .unwrap();
        let (h, rows) = wire_sweep(s, id);
        critic.push_sweep(&h, &rows).unwrap();
        let frame = FrameHeader {
            sequence: id,
            sweep_id: id,
            sensor_time_ns: s.time_ns,
            ..FrameHeader::default()
        };
        let header =
            TensorHeader::new(frame, DType::F32, &[2, t, l, w], grid.grid_from_sensor()).unwrap();
        let mut payload = logits.clone();
        payload.extend_from_slice(&residual);
        critic.push_forecast(&header, &payload).unwrap();
        evals.extend(critic.evaluate_ready());
    }
    assert!(!evals.is_empty());
    for e in &evals {
        let f1 = e.metrics[0].traversed.f1;
        eprintln!(
            "sweep {} h0 {:?}",
            e.forecast.sweep_id, e.metrics[0].traversed
        );
        assert!(f1 > 0.8, "horizon-0 F1 {f1}");
    }
}
