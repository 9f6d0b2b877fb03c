//! The status message every stage publishes on `<node>/status`: ready, heartbeats, statistics.

use core::mem::{align_of, offset_of, size_of};

use occ_msg::{DType, FrameHeader};
use occ_transport::{Overflow, QosSpec, ServiceSpec, WireHeader};

/// Versioned type name of [`StageStatus`]; bump the suffix on any layout change.
pub const STAGE_STATUS_TYPE: &str = "occ.StageStatus.v1";

/// Bytes of the node name carried in [`StageStatus::node_name`] (longer names are truncated).
pub const NODE_NAME_BYTES: usize = 32;

/// Lifecycle state of a stage, as carried in [`StageStatus::state`].
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum StageState {
    /// The process is up and its `init` is running (ports being opened).
    Init = 1,
    /// `init` succeeded: the stage is ready for input. Published once, right after `init`.
    Ready = 2,
    /// The stage is looping over `process`; every heartbeat after `Ready` carries this.
    Running = 3,
    /// A stop was requested (signal or `Step::Done`); `stop` is running.
    Stopping = 4,
    /// `stop` returned; the process exits with code 0. The last message of a clean run.
    Stopped = 5,
    /// `init`, `process` or `stop` failed; the process exits with code 1 or 78.
    Failed = 6,
}

impl StageState {
    /// The state with the given raw tag, if any.
    pub const fn from_raw(raw: u32) -> Option<Self> {
        match raw {
            1 => Some(Self::Init),
            2 => Some(Self::Ready),
            3 => Some(Self::Running),
            4 => Some(Self::Stopping),
            5 => Some(Self::Stopped),
            6 => Some(Self::Failed),
            _ => None,
        }
    }

    /// Whether the stage has left its loop for good (no more heartbeats will come).
    pub const fn is_final(self) -> bool {
        matches!(self, Self::Stopped | Self::Failed)
    }
}

/// Status and heartbeat of one stage, `#[repr(C)]` plain data published as the header of an
/// empty sample on `<node>/status` (see [`status_spec`]).
///
/// The frame carries the heartbeat: `frame.sequence` counts status messages from 0 (one per
/// heartbeat period and one per state change), `frame.publish_mono_ns` equals `mono_ns`, and
/// `frame.sensor_time_ns` equals `clock_ns`. Statistics cover the whole run (counts) or the
/// last [`crate::STATS_WINDOW`] samples (percentiles); durations are host-monotonic
/// nanoseconds, 0 when nothing was measured yet.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StageStatus {
    /// Heartbeat frame: sequence, and the publish time in host-monotonic nanoseconds.
    pub frame: FrameHeader,
    /// FNV-1a 64-bit hash of the node name ([`node_id_hash`]).
    pub node_id_hash: u64,
    /// Process id of the stage.
    pub pid: u32,
    /// Raw [`StageState`] tag.
    pub state: u32,
    /// The heartbeat period the stage runs with, nanoseconds.
    pub heartbeat_period_ns: i64,
    /// Units of work done (`process` steps that returned `Step::Continue`).
    pub processed: u64,
    /// `process` steps that returned `Step::Idle` (timeouts, nothing to do).
    pub idle_steps: u64,
    /// Input samples recorded (`StageContext::record_input`).
    pub inputs: u64,
    /// Input samples lost upstream: the sum of sequence gaps over all inputs.
    pub drops: u64,
    /// Processing time of the last unit of work, nanoseconds.
    pub last_processing_ns: i64,
    /// Median processing time over the window, nanoseconds.
    pub processing_p50_ns: i64,
    /// 99th-percentile processing time over the window, nanoseconds.
    pub processing_p99_ns: i64,
    /// Largest processing time of the run, nanoseconds.
    pub processing_max_ns: i64,
    /// Median queue wait (input's `publish_mono_ns` to the start of its processing), ns.
    pub queue_wait_p50_ns: i64,
    /// 99th-percentile queue wait over the window, nanoseconds.
    pub queue_wait_p99_ns: i64,
    /// Largest queue wait of the run, nanoseconds.
    pub queue_wait_max_ns: i64,
    /// Host-monotonic time (`CLOCK_MONOTONIC`) at publish, nanoseconds.
    pub mono_ns: i64,
    /// The stage's injected clock at publish (log time in replay), nanoseconds.
    pub clock_ns: i64,
    /// Node name, UTF-8, NUL-padded (truncated to [`NODE_NAME_BYTES`]).
    pub node_name: [u8; NODE_NAME_BYTES],
    /// Items of input the stage dropped itself and counted (ingest: points beyond a
    /// sweep's `max_points`).
    pub discarded: u64,
}

// The status message is part of the wire contract between stage and supervisor.
const _: () = {
    assert!(size_of::<StageStatus>() == 216);
    assert!(align_of::<StageStatus>() == 8);
    assert!(offset_of!(StageStatus, frame) == 0);
    assert!(offset_of!(StageStatus, node_id_hash) == 48);
    assert!(offset_of!(StageStatus, pid) == 56);
    assert!(offset_of!(StageStatus, state) == 60);
    assert!(offset_of!(StageStatus, heartbeat_period_ns) == 64);
    assert!(offset_of!(StageStatus, processed) == 72);
    assert!(offset_of!(StageStatus, idle_steps) == 80);
    assert!(offset_of!(StageStatus, inputs) == 88);
    assert!(offset_of!(StageStatus, drops) == 96);
    assert!(offset_of!(StageStatus, last_processing_ns) == 104);
    assert!(offset_of!(StageStatus, processing_p50_ns) == 112);
    assert!(offset_of!(StageStatus, processing_p99_ns) == 120);
    assert!(offset_of!(StageStatus, processing_max_ns) == 128);
    assert!(offset_of!(StageStatus, queue_wait_p50_ns) == 136);
    assert!(offset_of!(StageStatus, queue_wait_p99_ns) == 144);
    assert!(offset_of!(StageStatus, queue_wait_max_ns) == 152);
    assert!(offset_of!(StageStatus, mono_ns) == 160);
    assert!(offset_of!(StageStatus, clock_ns) == 168);
    assert!(offset_of!(StageStatus, node_name) == 176);
    assert!(offset_of!(StageStatus, discarded) == 208);
};

impl StageStatus {
    /// An all-zero status for `node` (state unset).
    pub fn for_node(node: &str) -> Self {
        let mut status = Self::empty();
        status.node_id_hash = node_id_hash(node);
        status.pid = std::process::id();
        let bytes = truncate_utf8(node, NODE_NAME_BYTES).as_bytes();
        status.node_name[..bytes.len()].copy_from_slice(bytes);
        status
    }

    /// The lifecycle state, or `None` for an unknown tag.
    pub fn state(&self) -> Option<StageState> {
        StageState::from_raw(self.state)
    }

    /// The heartbeat sequence number.
    pub fn sequence(&self) -> u64 {
        self.frame.sequence
    }

    /// The node name (up to the first NUL; lossy for invalid UTF-8).
    pub fn node_name(&self) -> String {
        let end = self
            .node_name
            .iter()
            .position(|&b| b == 0)
            .unwrap_or(NODE_NAME_BYTES);
        String::from_utf8_lossy(&self.node_name[..end]).into_owned()
    }
}

fn truncate_utf8(s: &str, max_bytes: usize) -> &str {
    let mut end = s.len().min(max_bytes);
    while !s.is_char_boundary(end) {
        end -= 1;
    }
    &s[..end]
}

/// FNV-1a, 64 bits, of the node name: a stable id for the status message.
pub fn node_id_hash(node: &str) -> u64 {
    node.bytes().fold(0xcbf2_9ce4_8422_2325_u64, |h, b| {
        (h ^ u64::from(b)).wrapping_mul(0x0000_0100_0000_01b3)
    })
}

// SAFETY: StageStatus is #[repr(C)] plain data of integers and a byte array (layout asserted
// above); the state is a raw u32 tag, not an enum, so every bit pattern is a valid value; the
// wire name carries the versioned STAGE_STATUS_TYPE.
unsafe impl WireHeader for StageStatus {
    const WIRE_TYPE_NAME: &'static str = "occ.transport.Envelope.v1<occ.StageStatus.v1>";
    const HEADER_TYPE_NAME: &'static str = STAGE_STATUS_TYPE;

    fn empty() -> Self {
        Self {
            frame: FrameHeader::default(),
            node_id_hash: 0,
            pid: 0,
            state: 0,
            heartbeat_period_ns: 0,
            processed: 0,
            idle_steps: 0,
            inputs: 0,
            drops: 0,
            last_processing_ns: 0,
            processing_p50_ns: 0,
            processing_p99_ns: 0,
            processing_max_ns: 0,
            queue_wait_p50_ns: 0,
            queue_wait_p99_ns: 0,
            queue_wait_max_ns: 0,
            mono_ns: 0,
            clock_ns: 0,
            node_name: [0; NODE_NAME_BYTES],
            discarded: 0,
        }
    }

    fn frame(&self) -> &FrameHeader {
        &self.frame
    }

    fn frame_mut(&mut self) -> &mut FrameHeader {
        &mut self.frame
    }
}

/// Name of a node's status service: `<node>/status`.
pub fn status_service_name(node: &str) -> String {
    format!("{node}/status")
}

/// Subscribers a status service admits: the supervisor and one tool (`occ` inspection, tests).
pub const STATUS_SUBSCRIBERS: usize = 2;

/// The status service of `node`: header-only samples (empty `u8` payload), one publisher (the
/// stage), [`STATUS_SUBSCRIBERS`] subscribers, a two-deep queue that overwrites the oldest, and
/// a history of one so that a watcher that connects late still gets the latest status. Stage and
/// watcher build it from the same graph hash.
pub fn status_spec(node: &str, graph_hash: &str) -> ServiceSpec {
    ServiceSpec::tensor(
        status_service_name(node),
        DType::U8,
        &[0],
        graph_hash,
        QosSpec {
            publishers: 1,
            subscribers: STATUS_SUBSCRIBERS,
            buffer: 2,
            history: 1,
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
    fn node_name_round_trips_and_truncates_on_a_char_boundary() {
        let s = StageStatus::for_node("voxelizer");
        assert_eq!(s.node_name(), "voxelizer");
        assert_eq!(s.node_id_hash, node_id_hash("voxelizer"));
        assert_ne!(node_id_hash("voxelizer"), node_id_hash("critic"));
        let long = "é".repeat(20); // 40 bytes
        let s = StageStatus::for_node(&long);
        assert_eq!(s.node_name(), "é".repeat(16));
    }

    #[test]
    fn fnv1a_matches_the_reference_vectors() {
        assert_eq!(node_id_hash(""), 0xcbf2_9ce4_8422_2325);
        assert_eq!(node_id_hash("a"), 0xaf63_dc4c_8601_ec8c);
    }

    #[test]
    fn states_round_trip_and_unknown_tags_are_none() {
        for s in [
            StageState::Init,
            StageState::Ready,
            StageState::Running,
            StageState::Stopping,
            StageState::Stopped,
            StageState::Failed,
        ] {
            assert_eq!(StageState::from_raw(s as u32), Some(s));
        }
        assert_eq!(StageState::from_raw(0), None);
        assert!(StageState::Stopped.is_final() && !StageState::Running.is_final());
    }

    #[test]
    fn status_service_carries_no_payload() {
        let spec = status_spec("critic", "g");
        assert_eq!(spec.name, "critic/status");
        assert_eq!(spec.max_payload_bytes, 0);
        assert!(spec.qos.history <= spec.qos.buffer);
    }
}
