//! The QoS and specs of graph edges, shared by the producer and the consumers of an edge
//! (they must agree, or the service is refused at open).

use occ_graph::MessageType;
use occ_transport::{Overflow, QosSpec, ServiceSpec};

/// Subscribers every graph edge's service admits by default: the sweep edge has three
/// consumers in the full graph (voxelizer, critic, scorer), plus one for a tool or a test.
pub const DEFAULT_EDGE_SUBSCRIBERS: usize = 4;

/// Poses the scorer's ego state is estimated from (occ-scorer's `EGO_POSES`): a restarted
/// scorer needs them again.
pub const EGO_STATE_SWEEPS: usize = 3;

/// The sweep history of a lock-step graph on `grid` (`--restart-history`): what a restarted
/// consumer of the sweep edge needs again to carry on exactly as its predecessor would have,
/// the sweeps the voxelizer stacks (`(history - 1) * history_stride + 1`: 9 on the `cpu`
/// profile) or the scorer's [`EGO_STATE_SWEEPS`], whichever is more.
pub fn restart_history_sweeps(grid: &occ_geom::Grid) -> usize {
    let c = grid.config();
    (c.history.saturating_sub(1) * c.history_stride + 1).max(EGO_STATE_SWEEPS)
}

/// The QoS of a graph edge with at most `subscribers` subscribers: one publisher, a two-deep
/// queue per subscriber, no history, one loan, one borrow, the oldest sample overwritten when a
/// queue is full (real time: the newest data wins). Producer and consumers of an edge must
/// agree on it.
pub fn edge_qos(subscribers: usize) -> QosSpec {
    edge_qos_depth(subscribers, DEFAULT_QUEUE_DEPTH)
}

/// Queue depth of a graph edge outside training: two samples per subscriber.
pub const DEFAULT_QUEUE_DEPTH: usize = 2;

/// [`edge_qos`] with a `depth`-deep queue per subscriber (`--queue-depth`; the supervisor
/// passes `lead + 2` in train mode, where ingest runs `lead` sweeps ahead of the trainer).
pub fn edge_qos_depth(subscribers: usize, depth: usize) -> QosSpec {
    QosSpec {
        publishers: 1,
        subscribers: subscribers.max(1),
        buffer: depth.max(1),
        history: 0,
        loans: 1,
        borrows: 1,
        overflow: Overflow::DropOldest,
    }
}

/// The sweep service: `[max_points, 4]` f32 as the graph sizes it, [`edge_qos`].
pub fn sweep_spec(
    service: &str,
    max_points: usize,
    graph_hash: &str,
    subscribers: usize,
) -> ServiceSpec {
    sweep_spec_depth(
        service,
        max_points,
        graph_hash,
        subscribers,
        DEFAULT_QUEUE_DEPTH,
    )
}

/// [`sweep_spec`] with a `depth`-deep queue ([`edge_qos_depth`]).
pub fn sweep_spec_depth(
    service: &str,
    max_points: usize,
    graph_hash: &str,
    subscribers: usize,
    depth: usize,
) -> ServiceSpec {
    let grid = occ_geom::Grid::profile(occ_geom::Profile::Cpu);
    let tensor = MessageType::Sweep.tensor_spec(&grid, max_points);
    ServiceSpec::tensor(
        service,
        tensor.dtype,
        &tensor.shape_u64(),
        graph_hash,
        edge_qos_depth(subscribers, depth),
    )
}

/// Poses ingest's pose service queues: a localization at up to 100 Hz against 10 Hz
/// sweeps, with room for a sweep that waits (ingest drains the queue before each sweep).
pub const POSE_QUEUE_DEPTH: usize = 64;

/// The contract string of the pose service, in place of a graph hash: a process outside
/// the graph publishes on it and cannot know the graph's hash. The layout is pinned by
/// `occ_msg::POSE_HEADER_TYPE`, which the transport checks at open.
pub const POSE_CONTRACT: &str = "occ.pose.v1";

/// The pose service ingest subscribes to (`[node.ingest] pose_service`, DESIGN-level in
/// ARCHITECTURE.md "Poses from outside"): `occ_msg::PoseHeader` messages without payload,
/// one publisher (the localization), [`POSE_QUEUE_DEPTH`] deep for each of up to
/// [`DEFAULT_EDGE_SUBSCRIBERS`] subscribers, the oldest pose overwritten when full, and
/// the last [`POSE_QUEUE_DEPTH`] poses handed to a subscriber that joins late (an ingest
/// started, or restarted, after the localization). Publisher and subscriber build it with
/// this function, under the graph's transport prefix.
pub fn pose_spec(service: &str) -> ServiceSpec {
    ServiceSpec::tensor(
        service,
        occ_msg::DType::U8,
        &[0],
        POSE_CONTRACT,
        edge_qos_depth(DEFAULT_EDGE_SUBSCRIBERS, POSE_QUEUE_DEPTH),
    )
    .with_history(POSE_QUEUE_DEPTH)
}

/// The critic's outputs (freespace, metrics) queue at least this many samples per
/// subscriber. They come in bursts, not at the sweep rate: the evaluations that a stall held
/// back, and those left at the end of the log, go out one right after the other, and a
/// two-deep queue would overwrite the oldest before the recorder takes it.
pub const CRITIC_OUTPUT_QUEUE_DEPTH: usize = 8;

/// The service of a grid-shaped edge: message type `message` on `grid`
/// ([`MessageType::tensor_spec`]), [`edge_qos_depth`] (for the critic's outputs at least
/// [`CRITIC_OUTPUT_QUEUE_DEPTH`] deep). Every producer and consumer of the edge builds it the
/// same way.
pub fn grid_edge_spec(
    message: MessageType,
    service: &str,
    grid: &occ_geom::Grid,
    graph_hash: &str,
    subscribers: usize,
    depth: usize,
) -> ServiceSpec {
    let depth = match message {
        MessageType::Freespace | MessageType::Metrics => depth.max(CRITIC_OUTPUT_QUEUE_DEPTH),
        _ => depth,
    };
    let tensor = message.tensor_spec(grid, 0);
    ServiceSpec::tensor(
        service,
        tensor.dtype,
        &tensor.shape_u64(),
        graph_hash,
        edge_qos_depth(subscribers, depth),
    )
}

/// The sensor pose a sweep header carries (`world_from_sensor`).
pub fn sweep_pose(header: &occ_msg::SweepHeader) -> occ_geom::Pose {
    use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};
    let [tx, ty, tz] = header.world_from_sensor_translation_m;
    let [qx, qy, qz, qw] = header.world_from_sensor_rotation_xyzw;
    Isometry3::from_parts(
        Translation3::new(tx, ty, tz),
        UnitQuaternion::from_quaternion(Quaternion::new(qw, qx, qy, qz)),
    )
}

/// The grid a stage runs on: the named profile (`--profile`), with the graph file's ego box
/// in place of the profile's when the supervisor passes one (`--ego-box`).
pub fn stage_grid(
    profile: &str,
    ego_box: Option<occ_geom::EgoBox>,
) -> Result<occ_geom::Grid, crate::StageError> {
    let profile = occ_geom::Profile::from_name(profile)
        .map_err(|e| crate::StageError::config("--profile", e))?;
    let grid = occ_geom::Grid::profile(profile);
    match ego_box {
        Some(b) => grid
            .with_ego_box(b)
            .map_err(|e| crate::StageError::config("--ego-box", e)),
        None => Ok(grid),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_critics_outputs_queue_deeper_than_the_other_grid_edges() {
        let grid = occ_geom::Grid::profile(occ_geom::Profile::Cpu);
        let depth = |m: MessageType, depth: usize| {
            grid_edge_spec(m, m.name(), &grid, "h", 2, depth).qos.buffer
        };
        for m in [MessageType::Freespace, MessageType::Metrics] {
            assert_eq!(depth(m, DEFAULT_QUEUE_DEPTH), CRITIC_OUTPUT_QUEUE_DEPTH);
            // a deeper queue (training's lead) stays
            assert_eq!(depth(m, 20), 20);
        }
        assert_eq!(
            depth(MessageType::Forecast, DEFAULT_QUEUE_DEPTH),
            DEFAULT_QUEUE_DEPTH
        );
    }
}
