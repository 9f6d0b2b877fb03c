//! Lineage stamps: one per unit of work, on `<node>/stamps`, from which the supervisor rebuilds
//! latency chains and from which lock-step ingest takes its credits.
//!
//! After every `process` step that returned `Step::Continue` and recorded its *primary* input
//! (the first input the stage registered with [`crate::StageContext::input`]), the runtime
//! publishes a [`LineageStamp`]: that input's frame header (so its `sweep_id`, `sensor_time_ns`
//! and `ingest_mono_ns`), when the stage received it and when it finished. A source stage
//! without inputs (ingest) names its lineage itself with
//! [`crate::StageContext::set_lineage`].

use core::mem::{align_of, offset_of, size_of};

use occ_msg::{DType, FrameHeader};
use occ_transport::{Overflow, QosSpec, ServiceSpec, WireHeader};

/// Versioned type name of [`LineageStamp`]; bump the suffix on any layout change.
pub const LINEAGE_STAMP_TYPE: &str = "occ.LineageStamp.v1";

/// Subscribers a stamps service admits: the supervisor, lock-step ingest, the recorder and one tool.
pub const STAMP_SUBSCRIBERS: usize = 4;

/// Stamps a subscriber's queue holds: 6.4 s of a 10 Hz stage, so a supervisor that reads
/// every 50 ms never loses one.
pub const STAMP_BUFFER: usize = 64;

/// One unit of work of one stage, `#[repr(C)]` plain data published as the header of an empty
/// sample on `<node>/stamps`.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct LineageStamp {
    /// The primary input's frame as received (`sequence` is the upstream publisher's); for a
    /// source, the frame it published.
    pub frame: FrameHeader,
    /// Host-monotonic time the stage received the input (started on it), ns.
    pub received_mono_ns: i64,
    /// Host-monotonic time the stage finished the unit of work, ns.
    pub done_mono_ns: i64,
    /// Stamps published by this process, from 0 (a restart starts again at 0).
    pub stamp_sequence: u64,
}

const _: () = {
    assert!(size_of::<LineageStamp>() == 72);
    assert!(align_of::<LineageStamp>() == 8);
    assert!(offset_of!(LineageStamp, frame) == 0);
    assert!(offset_of!(LineageStamp, received_mono_ns) == 48);
    assert!(offset_of!(LineageStamp, done_mono_ns) == 56);
    assert!(offset_of!(LineageStamp, stamp_sequence) == 64);
};

// SAFETY: LineageStamp is #[repr(C)] plain data of integers (layout asserted above, no
// padding), every bit pattern is a valid value; the wire name carries LINEAGE_STAMP_TYPE.
unsafe impl WireHeader for LineageStamp {
    const WIRE_TYPE_NAME: &'static str = "occ.transport.Envelope.v1<occ.LineageStamp.v1>";
    const HEADER_TYPE_NAME: &'static str = LINEAGE_STAMP_TYPE;

    fn empty() -> Self {
        Self::default()
    }

    fn frame(&self) -> &FrameHeader {
        &self.frame
    }

    fn frame_mut(&mut self) -> &mut FrameHeader {
        &mut self.frame
    }
}

/// Name of a node's stamps service: `<node>/stamps`.
pub fn stamps_service_name(node: &str) -> String {
    format!("{node}/stamps")
}

/// The stamps service of `node`: header-only samples, one publisher (the stage),
/// [`STAMP_SUBSCRIBERS`] subscribers, a [`STAMP_BUFFER`]-deep queue that overwrites the oldest
/// (a stage never waits for its readers), no history.
pub fn stamps_spec(node: &str, graph_hash: &str) -> ServiceSpec {
    ServiceSpec::tensor(
        stamps_service_name(node),
        DType::U8,
        &[0],
        graph_hash,
        QosSpec {
            publishers: 1,
            subscribers: STAMP_SUBSCRIBERS,
            buffer: STAMP_BUFFER,
            history: 0,
            loans: 1,
            borrows: 1,
            overflow: Overflow::DropOldest,
        },
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stamps_service_is_named_after_the_node_and_carries_no_payload() {
        let spec = stamps_spec("scorer", "g");
        assert_eq!(spec.name, "scorer/stamps");
        assert_eq!(spec.max_payload_bytes, 0);
        assert_eq!(spec.qos.buffer, STAMP_BUFFER);
    }
}
