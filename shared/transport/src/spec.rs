//! What a service is: its name, tensor contract (dtype, shape, graph hash) and QoS.

use occ_msg::DType;

use crate::header::{Envelope, Line, PAYLOAD_ALIGN, WireHeader};

/// Attribute key: element type (`u8`, `i8`, `f32`).
pub const ATTR_DTYPE: &str = "occ.dtype";
/// Attribute key: the (maximum) shape, outermost first, for example `[7, 704, 400]`.
pub const ATTR_SHAPE: &str = "occ.shape";
/// Attribute key: the hash of the graph file that sized this service.
pub const ATTR_GRAPH_HASH: &str = "occ.graph_hash";
/// Attribute key: the maximum payload in bytes.
pub const ATTR_MAX_PAYLOAD_BYTES: &str = "occ.max_payload_bytes";
/// Attribute key: the versioned header type name.
pub const ATTR_HEADER: &str = "occ.header";

/// What a publisher does when a subscriber's buffer is full.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Overflow {
    /// Overwrite the oldest unread sample (real time: the newest data wins). iceoryx2's
    /// "safe overflow".
    #[default]
    DropOldest,
    /// Keep the buffer and discard the new sample.
    DropNewest,
    /// Retry until the sample is delivered. The publisher spins while it waits, so use this only
    /// where the pace is bounded by credits (lock-step replay) and a full buffer is rare.
    Block,
}

/// Quality of service of one publish-subscribe service, sized from the graph.
///
/// Shared memory per service is derived from these numbers, see [`ServiceSpec::shm_bytes`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct QosSpec {
    /// Maximum number of publishers (each owns a data segment).
    pub publishers: usize,
    /// Maximum number of subscribers.
    pub subscribers: usize,
    /// Samples each subscriber's queue holds before [`Overflow`] applies.
    pub buffer: usize,
    /// Samples a late-joining subscriber receives from the publisher's history.
    pub history: usize,
    /// Samples a publisher may hold loaned (written, not yet sent) at once.
    pub loans: usize,
    /// Samples a subscriber may hold received (not yet dropped) at once.
    pub borrows: usize,
    /// Behaviour when a subscriber's buffer is full.
    pub overflow: Overflow,
}

impl Default for QosSpec {
    /// One publisher, one subscriber, a two-deep queue, no history, one loan, one borrow.
    fn default() -> Self {
        Self {
            publishers: 1,
            subscribers: 1,
            buffer: 2,
            history: 0,
            loans: 1,
            borrows: 1,
            overflow: Overflow::DropOldest,
        }
    }
}

impl QosSpec {
    /// Samples in each publisher's data segment, exactly as iceoryx2 0.10 sizes it
    /// (`StaticConfig::required_amount_of_samples_per_data_segment`):
    /// `subscribers * (buffer + borrows) + history + loans`.
    pub fn samples_per_publisher(&self) -> usize {
        self.subscribers.max(1) * (self.buffer.max(1) + self.borrows.max(1))
            + self.history
            + self.loans.max(1)
    }
}

/// A publish-subscribe service: name, tensor contract and QoS. Both sides build the same spec
/// from the graph file; the first to open creates the service with these attributes and every
/// later opener requires them.
#[derive(Debug, Clone, PartialEq)]
pub struct ServiceSpec {
    /// Service name, for example `bev_input`.
    pub name: String,
    /// Element type of the payload.
    pub dtype: DType,
    /// Shape of the payload, outermost first (for variable payloads such as sweeps: the maximum).
    pub shape: Vec<u64>,
    /// Hash of the graph file, so stages of different graphs never agree.
    pub graph_hash: String,
    /// Maximum payload in bytes; a sample may carry fewer.
    pub max_payload_bytes: usize,
    /// Quality of service.
    pub qos: QosSpec,
}

impl ServiceSpec {
    /// A service whose payload is a tensor of `dtype` and `shape` (`max_payload_bytes` is the
    /// tensor's size).
    pub fn tensor(
        name: impl Into<String>,
        dtype: DType,
        shape: &[u64],
        graph_hash: impl Into<String>,
        qos: QosSpec,
    ) -> Self {
        let numel: u64 = shape.iter().product();
        let bytes = usize::try_from(numel)
            .unwrap_or(usize::MAX)
            .saturating_mul(dtype.size_bytes());
        Self {
            name: name.into(),
            dtype,
            shape: shape.to_vec(),
            graph_hash: graph_hash.into(),
            max_payload_bytes: bytes,
            qos,
        }
    }

    /// The same service with a history of `history` samples for late-joining subscribers;
    /// each queue is then at least that deep (iceoryx2 hands a new subscriber no more history
    /// than its queue holds). `history` 0 leaves the spec as it is.
    #[must_use]
    pub fn with_history(mut self, history: usize) -> Self {
        if history > 0 {
            self.qos.history = history;
            self.qos.buffer = self.qos.buffer.max(history);
        }
        self
    }

    /// The attributes (key, value) the creator sets and every opener requires.
    pub fn attributes<H: WireHeader>(&self) -> Vec<(&'static str, String)> {
        vec![
            (ATTR_HEADER, H::HEADER_TYPE_NAME.to_string()),
            (ATTR_DTYPE, self.dtype.name().to_string()),
            (ATTR_SHAPE, format!("{:?}", self.shape)),
            (ATTR_GRAPH_HASH, self.graph_hash.clone()),
            (ATTR_MAX_PAYLOAD_BYTES, self.max_payload_bytes.to_string()),
        ]
    }

    /// Number of 64-byte payload lines a maximal sample takes (at least one).
    pub fn max_lines(&self) -> usize {
        self.max_payload_bytes.div_ceil(PAYLOAD_ALIGN).max(1)
    }

    /// Bytes of one sample in the data segment, as iceoryx2 0.10 lays it out
    /// (`MessageTypeDetails::chunk_layout`): the iceoryx2 header, then the envelope (the header
    /// `H` plus a `u64` length) at its alignment, padded to 64, then the payload lines; the whole
    /// rounded up to 64.
    pub fn sample_bytes<H: WireHeader>(&self) -> usize {
        let ice = core::mem::size_of::<iceoryx2::service::header::publish_subscribe::Header>();
        let env_align = core::mem::align_of::<Envelope<H>>();
        let env = core::mem::size_of::<Envelope<H>>();
        let headers = (ice.next_multiple_of(env_align) + env).next_multiple_of(PAYLOAD_ALIGN);
        (headers + core::mem::size_of::<Line>() * self.max_lines()).next_multiple_of(PAYLOAD_ALIGN)
    }

    /// Estimated shared memory of the service's data segments in bytes:
    /// `publishers * samples_per_publisher * sample_bytes`, i.e.
    /// `P * (S * (B + R) + H + L) * sample_bytes`. The pool allocator's bookkeeping, the
    /// per-connection queues and the service's static and dynamic configuration add a few
    /// kilobytes on top, which this leaves out.
    pub fn shm_bytes<H: WireHeader>(&self) -> usize {
        self.qos.publishers.max(1) * self.qos.samples_per_publisher() * self.sample_bytes::<H>()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use occ_msg::TensorHeader;

    #[test]
    fn sizing_follows_the_iceoryx2_formula() {
        let qos = QosSpec {
            publishers: 1,
            subscribers: 2,
            buffer: 3,
            history: 1,
            loans: 2,
            borrows: 1,
            overflow: Overflow::DropOldest,
        };
        assert_eq!(qos.samples_per_publisher(), 2 * (3 + 1) + 1 + 2);
        let spec = ServiceSpec::tensor("x", DType::F32, &[7, 704, 400], "g", qos);
        assert_eq!(spec.max_payload_bytes, 4 * 7 * 704 * 400);
        let sample = spec.sample_bytes::<TensorHeader>();
        assert!(sample >= spec.max_payload_bytes + 136);
        assert_eq!(sample % 64, 0);
        assert_eq!(spec.shm_bytes::<TensorHeader>(), 11 * sample);
    }
}
