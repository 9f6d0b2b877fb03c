//! occ's transport: the only crate that touches iceoryx2.
//!
//! Stages exchange samples through iceoryx2 publish-subscribe services in shared memory. A
//! sample is a `#[repr(C)]` header ([`occ_msg::TensorHeader`] or [`occ_msg::FrameHeader`])
//! followed by a `[u8]` payload, 64-byte aligned, sized from the graph. The producer loans a
//! sample, writes header and payload in place, and sends; consumers read it where it lies.
//! Nothing is serialized or copied.
//!
//! ```no_run
//! use occ_msg::{DType, FrameHeader, TensorHeader};
//! use occ_transport::{QosSpec, ServiceSpec, Transport, TransportConfig};
//! # fn main() -> Result<(), occ_transport::TransportError> {
//! let config = TransportConfig::new("occ_1234abcd_");
//! let spec = ServiceSpec::tensor("bev_input", DType::F32, &[7, 704, 400], "1234abcd", QosSpec::default());
//! let transport = Transport::new(&config, "voxelizer")?;
//! let publisher = transport.publisher::<TensorHeader>(&spec)?;
//! let mut loan = publisher.loan(spec.max_payload_bytes)?;
//! if let Some(header) = TensorHeader::new(FrameHeader::default(), DType::F32, &[7, 704, 400], [0.0; 12]) {
//!     *loan.header_mut() = header;
//! }
//! loan.payload_f32_mut()?.fill(0.0); // the voxelizer writes the grid here, in place
//! loan.send()?;
//! # Ok(()) }
//! ```
//!
//! # Attributes
//! The first endpoint to open a service creates it with the attributes of its [`ServiceSpec`]
//! (`occ.header`, `occ.dtype`, `occ.shape`, `occ.graph_hash`, `occ.max_payload_bytes`); every
//! later endpoint requires the same values. A stage built for another grid therefore fails at
//! start with [`TransportError::AttributeMismatch`], naming the key, the expected and the found
//! value. iceoryx2 also checks the header type by its versioned name (for example
//! `occ.transport.Envelope.v1<occ.TensorHeader.v1>`), size and alignment.
//!
//! # Events
//! Every publish-subscribe service is paired with an event service of the same name. Sending
//! notifies it; [`Subscriber::receive_timeout`] blocks on it (`Listener::timed_wait`), so an
//! idle consumer uses no CPU.
//!
//! # Shared memory per service (QoS)
//! [`QosSpec`] holds the numbers the graph implies: publishers `P`, subscribers `S`, queue depth
//! `B`, history `H`, publisher loans `L`, subscriber borrows `R`. iceoryx2 0.10 gives every
//! publisher its own data segment of
//! `samples = S * (B + R) + H + L` samples
//! (`StaticConfig::required_amount_of_samples_per_data_segment`), each of
//! `sample_bytes = round64(round64(round_align(size(iceoryx2 Header)) + size(envelope)) + 64 * ceil(payload / 64))`
//! (`MessageTypeDetails::chunk_layout`; the envelope is the header plus a `u64` length). So
//!
//! `shm per service ≈ P * (S * (B + R) + H + L) * sample_bytes`
//!
//! plus a few kilobytes of allocator bookkeeping, connection queues and service configuration.
//! [`ServiceSpec::shm_bytes`] computes it. The payload is carried as 64-byte lines rather than
//! `u8` with a 64-byte alignment override, because iceoryx2 strides slice elements by
//! `align(size, alignment)`: a `u8` aligned to 64 would cost 64 times the memory.
//!
//! # Isolation and cleanup
//! The iceoryx2 configuration is built here, never read from a file in the working directory:
//! [`TransportConfig`] sets iceoryx2's global `prefix` (and optionally its root path), so two
//! graphs, or two tests, never see each other's services. [`cleanup_dead_nodes`] removes the
//! stale resources of nodes whose process died (for the supervisor), and
//! [`remove_graph_remnants`] the last per-prefix segment after a clean stop.

mod bench;
mod error;
mod header;
mod node;
mod pubsub;
mod spec;

pub use bench::{HandoffBreakdown, HandoffResult, bench_handoff};
pub use error::TransportError;
pub use header::{PAYLOAD_ALIGN, WireHeader};
pub use node::{
    CleanupReport, Transport, TransportConfig, cleanup_dead_nodes, remove_graph_remnants,
    secure_global_mgmt,
};
pub use pubsub::{Loan, Publisher, Received, Subscriber};
pub use spec::{
    ATTR_DTYPE, ATTR_GRAPH_HASH, ATTR_HEADER, ATTR_MAX_PAYLOAD_BYTES, ATTR_SHAPE, Overflow,
    QosSpec, ServiceSpec,
};
