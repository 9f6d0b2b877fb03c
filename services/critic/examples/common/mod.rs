//! What the examples share: a simulated sweep as the critic's wire message.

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
