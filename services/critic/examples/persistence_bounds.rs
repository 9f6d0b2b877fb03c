//! What persistence leaves on the table: the critic's F1 and AP per horizon of hand-made
//! forecasts built from the present sweep, on simulated logs, scored exactly as the graph's
//! critic scores a forecast. Each row changes one thing against persistence (the present
//! sweep's obstacle cells at logit +4, every other cell at -4):
//! - `unseen`: cells the present sweep's rays did not reach (unknown now) at +4 too;
//! - `dilated`: obstacle cells grown by one cell;
//! - `past`: the obstacle cells of the four sweeps before the present one as well (moved
//!   into the present frame by their poses).
//!
//! `cargo run --release -p occ-critic --example persistence_bounds [scenario seed seconds]`

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::print_stdout)]

use std::collections::HashMap;

use occ_critic::{CriticConfig, OnlineCritic};
use occ_geom::{Grid, Profile};
use occ_msg::{DType, FrameHeader, TensorHeader};
use occ_sim::{Scenario, SimConfig, SimSweep, World};

mod common;
use common::{forecast, logits, obstacles, wire_sweep};

fn dilate(grid: &Grid, map: &[bool]) -> Vec<bool> {
    let (l, w) = (grid.length, grid.width);
    let mut out = map.to_vec();
    for r in 0..l {
        for c in 0..w {
            if map[r * w + c] {
                for (dr, dc) in [(-1i64, 0i64), (1, 0), (0, -1), (0, 1)] {
                    let (rr, cc) = (r as i64 + dr, c as i64 + dc);
                    if rr >= 0 && cc >= 0 && (rr as usize) < l && (cc as usize) < w {
                        out[rr as usize * w + cc as usize] = true;
                    }
                }
            }
        }
    }
    out
}

/// Evaluates one forecast per sweep (`make(k)` gives sweep k's `[L * W]` logits, the same at
/// every horizon); returns the per-horizon F1 and AP and the present-sweep freespace of
/// every evaluated forecast (horizon 0 of its ground truth).
fn evaluate(
    grid: &Grid,
    sweeps: &[SimSweep],
    make: &dyn Fn(usize) -> Vec<f32>,
) -> (Vec<f32>, Vec<f32>, HashMap<u64, Vec<i8>>) {
    let [t, l, w] = grid.forecast_shape();
    let mut critic = OnlineCritic::new(CriticConfig::new(grid.clone())).unwrap();
    let mut present = HashMap::new();
    let (mut f1, mut ap, mut n) = (vec![0.0f32; t], vec![0.0f32; t], 0usize);
    for (k, s) in sweeps.iter().enumerate() {
        let (h, rows) = wire_sweep(s);
        critic.push_sweep(&h, &rows).unwrap();
        let frame = FrameHeader {
            sweep_id: s.index,
            sensor_time_ns: s.time_ns,
            ..FrameHeader::default()
        };
        let th =
            TensorHeader::new(frame, DType::F32, &[2, t, l, w], grid.grid_from_sensor()).unwrap();
        critic
            .push_forecast(&th, &forecast(grid, &make(k)))
            .unwrap();
        for e in critic.evaluate_ready() {
            for (hz, row) in e.metrics_rows().iter().enumerate() {
                f1[hz] += row[1];
                ap[hz] += row[2];
            }
            n += 1;
            present.insert(e.forecast.sweep_id, e.freespace[..l * w].to_vec());
            critic.recycle(e);
        }
    }
    let n = n.max(1) as f32;
    (
        f1.iter().map(|v| v / n).collect(),
        ap.iter().map(|v| v / n).collect(),
        present,
    )
}

fn print_row(name: &str, f1: &[f32], ap: &[f32]) {
    let mean = |v: &[f32]| v.iter().sum::<f32>() / v.len() as f32;
    let fmt = |v: &[f32]| {
        v.iter()
            .map(|x| format!("{x:.3}"))
            .collect::<Vec<_>>()
            .join(" ")
    };
    println!(
        "{name:>12}  F1 {} mean {:.3} | AP {} mean {:.3}",
        fmt(f1),
        mean(f1),
        fmt(ap),
        mean(ap)
    );
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let scenario = args.get(1).map_or("urban", String::as_str);
    let seed: u64 = args.get(2).map_or(201, |s| s.parse().expect("seed"));
    let seconds: f64 = args.get(3).map_or(20.0, |s| s.parse().expect("seconds"));
    let grid = Grid::profile(Profile::Cpu);
    let scenario = Scenario::from_name(scenario).expect("scenario");
    let sweeps: Vec<SimSweep> = World::new(&SimConfig::new(scenario, seed, seconds))
        .unwrap()
        .collect();
    let (l, w) = (grid.length, grid.width);
    let present_obstacles: Vec<Vec<bool>> = sweeps
        .iter()
        .map(|s| {
            let mut m = vec![false; l * w];
            obstacles(&grid, s, s, &mut m);
            m
        })
        .collect();
    let (f1, ap, present) = evaluate(&grid, &sweeps, &|k| logits(&present_obstacles[k]));
    print_row("persistence", &f1, &ap);
    let unseen = |k: usize| {
        let mut map = logits(&present_obstacles[k]);
        if let Some(fs) = present.get(&sweeps[k].index) {
            for (v, &f) in map.iter_mut().zip(fs) {
                if f == 0 {
                    *v = 4.0;
                }
            }
        }
        map
    };
    let (f1, ap, _) = evaluate(&grid, &sweeps, &unseen);
    print_row("unseen", &f1, &ap);
    let (f1, ap, _) = evaluate(&grid, &sweeps, &|k| {
        logits(&dilate(&grid, &present_obstacles[k]))
    });
    print_row("dilated", &f1, &ap);
    let past = |k: usize| {
        let mut m = present_obstacles[k].clone();
        for j in k.saturating_sub(4)..k {
            obstacles(&grid, &sweeps[j], &sweeps[k], &mut m);
        }
        logits(&m)
    };
    let (f1, ap, _) = evaluate(&grid, &sweeps, &past);
    print_row("past", &f1, &ap);
    // The oracle of motion: every box that moves is taken out of the present sweep and
    // drawn where it will be at each horizon (its footprint, in the present frame).
    let steps: Vec<usize> = grid
        .config()
        .horizons_ms
        .iter()
        .map(|&ms| (ms / 100) as usize)
        .collect();
    let future = |k: usize, moving_only: bool| {
        let s = &sweeps[k];
        let world_to_present = s.world_from_sensor.inverse();
        let mut out = Vec::with_capacity(steps.len() * l * w);
        for &dk in &steps {
            let f = &sweeps[(k + dk).min(sweeps.len() - 1)];
            let moved: Vec<usize> = (0..s.boxes.len().min(f.boxes.len()))
                .filter(|&b| {
                    let d = (s.boxes[b].frame_from_box.translation.vector
                        - f.boxes[b].frame_from_box.translation.vector)
                        .norm();
                    d > 0.3
                })
                .collect();
            let mut m = vec![false; l * w];
            for (p, &g) in s.points_sensor.iter().zip(&s.is_ground) {
                if g {
                    continue;
                }
                let q = nalgebra::Point3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
                let qw = s.world_from_sensor * q;
                if moved.iter().any(|&b| s.boxes[b].contains(&qw)) {
                    continue;
                }
                if let Some(c) = grid.cell_of([q.x, q.y, q.z]) {
                    m[c.row * w + c.col] = true;
                }
            }
            if !moving_only {
                for &b in &moved {
                    let bx = f.boxes[b].transformed(&world_to_present);
                    let h = bx.size_m * 0.5;
                    let n = 12;
                    for i in 0..=n {
                        for j in 0..=n {
                            let u = -h.x + 2.0 * h.x * i as f64 / n as f64;
                            let v = -h.y + 2.0 * h.y * j as f64 / n as f64;
                            let p = bx.frame_from_box * nalgebra::Point3::new(u, v, 0.0);
                            if let Some(c) = grid.cell_of([p.x, p.y, 0.0]) {
                                m[c.row * w + c.col] = true;
                            }
                        }
                    }
                }
            }
            out.extend(logits(&m));
        }
        out
    };
    let (f1, ap, _) = evaluate(&grid, &sweeps, &|k| future(k, true));
    print_row("no movers", &f1, &ap);
    let (f1, ap, _) = evaluate(&grid, &sweeps, &|k| future(k, false));
    print_row("motion", &f1, &ap);
}
