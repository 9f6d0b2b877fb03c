//! Writing a simulation as an occ log.

use std::path::Path;

use occ_log::{LogError, LogWriter};

use crate::world::World;
use crate::{BASE_FRAME, START_TIME_NS, SimConfig, SimError};

/// What [`write_log`] wrote.
#[derive(Debug, Clone, PartialEq)]
pub struct SimSummary {
    /// Point-cloud messages.
    pub sweeps: u64,
    /// Points over all sweeps.
    pub points: u64,
    /// Most boxes in one scene update.
    pub boxes_max: usize,
    /// Length of the simulated log, seconds.
    pub duration_s: f64,
}

/// Simulates `config` and writes the log to `path` (MCAP, Foxglove schemas; see the crate
/// documentation for what it holds). `progress(done, total)` is called after each sweep.
pub fn write_log(
    config: &SimConfig,
    path: &Path,
    progress: &mut dyn FnMut(u64, u64),
) -> Result<SimSummary, SimError> {
    let mut world = World::new(config)?;
    let log_err = |source: LogError| SimError::Log {
        path: path.to_path_buf(),
        source: Box::new(source),
    };
    let topics = &config.topics;
    let mut writer = LogWriter::create(path, topics)
        .map_err(log_err)?
        .with_format(config.format);
    writer
        .write_metadata("occ.sim", &world.metadata())
        .map_err(log_err)?;
    writer
        .write_transform(
            START_TIME_NS,
            BASE_FRAME,
            &topics.sensor_frame,
            &world.base_from_sensor(),
        )
        .map_err(log_err)?;

    let total = world.total_sweeps();
    let mut summary = SimSummary {
        sweeps: 0,
        points: 0,
        boxes_max: 0,
        duration_s: config.duration_s,
    };
    while let Some(sweep) = world.next_sweep() {
        for (t_ns, pose) in world.take_poses_until(sweep.time_ns) {
            writer
                .write_transform(t_ns, &topics.world_frame, BASE_FRAME, &pose)
                .map_err(log_err)?;
        }
        writer
            .write_points(
                sweep.time_ns,
                &topics.sensor_frame,
                &sweep.points_sensor,
                Some(&sweep.intensity),
            )
            .map_err(log_err)?;
        writer
            .write_boxes(sweep.time_ns, &topics.world_frame, &sweep.boxes)
            .map_err(log_err)?;
        summary.sweeps += 1;
        summary.points += sweep.points_sensor.len() as u64;
        summary.boxes_max = summary.boxes_max.max(sweep.boxes.len());
        progress(summary.sweeps, total);
    }
    for (t_ns, pose) in world.take_final_poses() {
        writer
            .write_transform(t_ns, &topics.world_frame, BASE_FRAME, &pose)
            .map_err(log_err)?;
    }
    writer.finish().map_err(log_err)?;
    tracing::info!(
        path = %path.display(),
        scenario = config.scenario.name(),
        seed = config.seed,
        sweeps = summary.sweeps,
        points = summary.points,
        "synthetic log written"
    );
    Ok(summary)
}
