//! The QoS and specs of graph edges, shared by the producer and the consumers of an edge
//! (they must agree, or the service is refused at open).

use occ_graph::MessageType;
use occ_transport::{Overflow, QosSpec, ServiceSpec};

/// Subscribers every graph edge's service admits by default: the sweep edge has three
/// consumers in the full graph (voxelizer, critic, scorer), plus one for a tool or a test.
pub const DEFAULT_EDGE_SUBSCRIBERS: usize = 4;

/// The QoS of a graph edge with at most `subscribers` subscribers: one publisher, a two-deep
/// queue per subscriber, no history, one loan, one borrow, the oldest sample overwritten when a
/// queue is full (real time: the newest data wins). Producer and consumers of an edge must
/// agree on it.
pub fn edge_qos(subscribers: usize) -> QosSpec {
    QosSpec {
        publishers: 1,
        subscribers: subscribers.max(1),
        buffer: 2,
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
    let grid = occ_geom::Grid::profile(occ_geom::Profile::Cpu);
    let tensor = MessageType::Sweep.tensor_spec(&grid, max_points);
    ServiceSpec::tensor(
        service,
        tensor.dtype,
        &tensor.shape_u64(),
        graph_hash,
        edge_qos(subscribers),
    )
}
