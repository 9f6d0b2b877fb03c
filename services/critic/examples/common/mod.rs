//! What the examples share: a simulated sweep as the critic's wire message.

use occ_geom::Grid;
use occ_msg::{FrameHeader, SweepHeader};
use occ_sim::SimSweep;

/// Sweep `s` as a `SweepHeader` and its `[points, 4]` rows (intensity 0).
pub fn wire_sweep(s: &SimSweep) -> (SweepHeader, Vec<f32>) {
    let t = s.world_from_sensor.translation.vector;
    let q = s.world_from_sensor.rotation.coords;
    let header = SweepHeader {
        frame: FrameHeader {
            sweep_id: s.index,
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
        .flat_map(|p| [p[0], p[1], p[2], 0.0])
        .collect();
    (header, rows)
}

/// Marks the cells of `s`'s non-ground returns, seen from the frame of sweep `present`.
pub fn obstacles(grid: &Grid, s: &SimSweep, present: &SimSweep, map: &mut [bool]) {
    let w = grid.width;
    let present_from_s = present.world_from_sensor.inverse() * s.world_from_sensor;
    for (p, &g) in s.points_sensor.iter().zip(&s.is_ground) {
        if g {
            continue;
        }
        let q = present_from_s
            * nalgebra::Point3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
        if let Some(c) = grid.cell_of([q.x, q.y, q.z]) {
            map[c.row * w + c.col] = true;
        }
    }
}

/// Occupancy logits: +4 on the marked cells, -4 elsewhere.
pub fn logits(map: &[bool]) -> Vec<f32> {
    map.iter().map(|&o| if o { 4.0 } else { -4.0 }).collect()
}

/// A forecast message's payload `[2, T, L, W]`: `occupancy` (one `[L, W]` map for every
/// horizon, or all `[T, L, W]`), then a zero residual cost.
pub fn forecast(grid: &Grid, occupancy: &[f32]) -> Vec<f32> {
    let [t, l, w] = grid.forecast_shape();
    let mut out = Vec::with_capacity(2 * t * l * w);
    if occupancy.len() == l * w {
        for _ in 0..t {
            out.extend_from_slice(occupancy);
        }
    } else {
        out.extend_from_slice(occupancy);
    }
    out.resize(2 * t * l * w, 0.0);
    out
}
