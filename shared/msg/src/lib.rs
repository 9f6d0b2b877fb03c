//! Message and tensor headers: the bottom of occ's dependency graph.
//!
//! Every sample that crosses a process boundary starts with a [`FrameHeader`];
//! tensor samples add a [`TensorHeader`]. Both are plain `#[repr(C)]` values with
//! fixed arrays only (no pointers, no `String`, no `Vec`), so they can live in
//! shared memory and be read in place by another process. Their layouts are
//! asserted at compile time below; a layout change must bump [`FRAME_HEADER_TYPE`]
//! or [`TENSOR_HEADER_TYPE`], which are the type names that transport services
//! advertise.

use core::mem::{align_of, offset_of, size_of};

/// Versioned type name of [`FrameHeader`]; bump the suffix on any layout change.
pub const FRAME_HEADER_TYPE: &str = "occ.FrameHeader.v1";
/// Versioned type name of [`TensorHeader`]; bump the suffix on any layout change.
pub const TENSOR_HEADER_TYPE: &str = "occ.TensorHeader.v1";
/// Versioned type name of [`SweepHeader`]; bump the suffix on any layout change.
pub const SWEEP_HEADER_TYPE: &str = "occ.SweepHeader.v1";
/// Versioned type name of [`PoseHeader`]; bump the suffix on any layout change.
pub const POSE_HEADER_TYPE: &str = "occ.PoseHeader.v1";

/// Values per point of a sweep payload: x, y, z (sensor frame, metres), intensity.
pub const SWEEP_POINT_VALUES: usize = 4;

/// Maximum tensor rank carried by a [`TensorHeader`].
pub const MAX_RANK: usize = 4;

/// Tensor payloads are aligned to this many bytes (a cache line, and enough for SIMD loads).
pub const TENSOR_ALIGN_BYTES: usize = 64;

/// Header carried by every sample.
///
/// Times are integer nanoseconds. `sensor_time_ns` is the log (or sensor) time of
/// the sweep this sample derives from; the two monotonic stamps are read from the
/// stage's injected clock and let the supervisor rebuild latency chains.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct FrameHeader {
    /// Per-publisher sequence number, starting at 0 and increasing by one per sample.
    pub sequence: u64,
    /// Lineage: the id of the sweep this sample derives from (ingest assigns it).
    pub sweep_id: u64,
    /// Sensor (log) time of that sweep, nanoseconds since the log's epoch.
    pub sensor_time_ns: i64,
    /// Monotonic time at which ingest published the sweep, nanoseconds.
    pub ingest_mono_ns: i64,
    /// Monotonic time at which this sample was published, nanoseconds.
    pub publish_mono_ns: i64,
    /// Bit flags, see [`FrameFlags`].
    pub flags: u32,
    /// Reserved, zero.
    pub reserved: u32,
}

impl FrameHeader {
    /// Carry `loss` in `reserved` (as `f32` bits) and set [`FrameFlags::HAS_LOSS`]; for the
    /// gradient messages of training.
    pub fn set_loss(&mut self, loss: f32) {
        self.reserved = loss.to_bits();
        self.flags = (self.flags | FrameFlags::HAS_LOSS) & !FrameFlags::HAS_SENSOR_HEIGHT;
    }

    /// Carry the sensor's height above the ground (metres) in `reserved` (as `f32` bits)
    /// and set [`FrameFlags::HAS_SENSOR_HEIGHT`]; for the `bev_input` frames, so that
    /// persistence knows where the road is. Not finite or not positive: nothing is set.
    pub fn set_sensor_height_m(&mut self, height_m: f32) {
        if height_m.is_finite() && height_m > 0.0 {
            self.reserved = height_m.to_bits();
            self.flags = (self.flags | FrameFlags::HAS_SENSOR_HEIGHT) & !FrameFlags::HAS_LOSS;
        }
    }

    /// The height [`Self::set_sensor_height_m`] stored, if any.
    pub fn sensor_height_m(&self) -> Option<f32> {
        (self.flags & FrameFlags::HAS_SENSOR_HEIGHT != 0).then(|| f32::from_bits(self.reserved))
    }

    /// The loss [`Self::set_loss`] stored, if any.
    pub fn loss(&self) -> Option<f32> {
        (self.flags & FrameFlags::HAS_LOSS != 0).then(|| f32::from_bits(self.reserved))
    }
}

/// Flags of a [`FrameHeader`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FrameFlags;

impl FrameFlags {
    /// The sample is the last one of a replayed log.
    pub const END_OF_LOG: u32 = 1 << 0;
    /// The history that produced this sample was incomplete (start of a log, or a gap).
    pub const PARTIAL_HISTORY: u32 = 1 << 1;
    /// A gradient message (training) that carries no gradient for its frame: the loss could
    /// not be computed (the frame's future sweeps never came). The trainer skips the frame.
    pub const NO_GRADIENT: u32 = 1 << 2;
    /// A gradient message whose `reserved` field carries the loss of its frame as `f32` bits
    /// ([`FrameHeader::set_loss`], [`FrameHeader::loss`]).
    pub const HAS_LOSS: u32 = 1 << 3;
    /// A frame whose `reserved` field carries the sensor's height above the ground as `f32`
    /// bits ([`FrameHeader::set_sensor_height_m`]); never together with `HAS_LOSS`.
    pub const HAS_SENSOR_HEIGHT: u32 = 1 << 4;
    /// A critic output (freespace, metrics) evaluated on a thinned set of rays: the
    /// real-time critic was behind (`occ_critic::THIN_BEHIND_SWEEPS`).
    pub const THINNED_RAYS: u32 = 1 << 5;
    /// A gradient message that a restarted stage sends before any other, with
    /// `NO_GRADIENT` and a zero payload: its `sweep_id` is the last input the previous
    /// process finished, and that process's gradients not yet sent, of every frame up to
    /// and including it, are lost. The trainer skips those frames instead of waiting for
    /// them ([`lost_gradients_marker`]).
    pub const LOST_THROUGH: u32 = 1 << 6;
    /// A gradient message flagged `NO_GRADIENT` because its frame's future lies past the
    /// end of the log (the sweep flagged `END_OF_LOG` came first): no later frame of the
    /// log has one either. The trainer then stops forwarding ([`FrameFlags::NOT_FORECAST`]).
    pub const PAST_END: u32 = 1 << 7;
    /// A forecast that the trainer did not compute (zeros): its frame's future lies past
    /// the end of the log, so it cannot be trained ([`FrameFlags::PAST_END`]). The scorer
    /// does not plan on it.
    pub const NOT_FORECAST: u32 = 1 << 8;
}

/// The frame of the [`FrameFlags::LOST_THROUGH`] message a restarted stage sends first on
/// its gradient edge: the previous process finished inputs up to sweep `after_sweep_id`.
pub fn lost_gradients_marker(after_sweep_id: u64, sequence: u64) -> FrameHeader {
    FrameHeader {
        sequence,
        sweep_id: after_sweep_id,
        sensor_time_ns: 0,
        ingest_mono_ns: 0,
        publish_mono_ns: 0,
        flags: FrameFlags::NO_GRADIENT | FrameFlags::LOST_THROUGH,
        reserved: 0,
    }
}

/// Element type of a tensor payload.
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum DType {
    /// Unsigned 8-bit integer (binary occupancy).
    U8 = 1,
    /// Signed 8-bit integer (three-valued freespace: -1 free, 0 unknown, 1 occupied).
    I8 = 2,
    /// 32-bit IEEE float.
    F32 = 3,
}

impl DType {
    /// Size of one element in bytes.
    pub const fn size_bytes(self) -> usize {
        match self {
            DType::U8 | DType::I8 => 1,
            DType::F32 => 4,
        }
    }

    /// Short lowercase name, as used in graph files and service attributes.
    pub const fn name(self) -> &'static str {
        match self {
            DType::U8 => "u8",
            DType::I8 => "i8",
            DType::F32 => "f32",
        }
    }

    /// The dtype with the given raw tag, if any.
    pub const fn from_raw(raw: u32) -> Option<DType> {
        match raw {
            1 => Some(DType::U8),
            2 => Some(DType::I8),
            3 => Some(DType::F32),
            _ => None,
        }
    }
}

/// Header of a tensor sample; the payload follows at a [`TENSOR_ALIGN_BYTES`] boundary.
///
/// `grid_from_sensor` maps a point in the sensor frame (metres) to continuous grid
/// coordinates (cells): column = x, row = y, and the third row gives the height bin.
/// It is a row-major 3x4 affine matrix, so `cell = M * [p; 1]`.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TensorHeader {
    /// Frame metadata.
    pub frame: FrameHeader,
    /// Raw [`DType`] tag.
    pub dtype: u32,
    /// Number of used entries in `shape`.
    pub rank: u32,
    /// Shape, outermost first; unused entries are 1.
    pub shape: [u64; MAX_RANK],
    /// Affine map from sensor-frame metres to grid cells, row-major 3x4.
    pub grid_from_sensor: [f32; 12],
}

impl TensorHeader {
    /// A header for a tensor of `dtype` with the given shape (at most [`MAX_RANK`] dims).
    ///
    /// Returns `None` when the rank exceeds [`MAX_RANK`].
    pub fn new(
        frame: FrameHeader,
        dtype: DType,
        shape: &[usize],
        grid_from_sensor: [f32; 12],
    ) -> Option<Self> {
        if shape.len() > MAX_RANK {
            return None;
        }
        let mut dims = [1u64; MAX_RANK];
        for (dst, &src) in dims.iter_mut().zip(shape) {
            *dst = src as u64;
        }
        Some(Self {
            frame,
            dtype: dtype as u32,
            rank: shape.len() as u32,
            shape: dims,
            grid_from_sensor,
        })
    }

    /// The element type, or `None` for an unknown tag (a peer built from other code).
    pub fn dtype(&self) -> Option<DType> {
        DType::from_raw(self.dtype)
    }

    /// The used part of the shape.
    pub fn dims(&self) -> &[u64] {
        let rank = (self.rank as usize).min(MAX_RANK);
        &self.shape[..rank]
    }

    /// Number of elements (product of the used dimensions).
    pub fn numel(&self) -> u64 {
        self.dims().iter().product()
    }

    /// Payload size in bytes, or `None` for an unknown dtype or an overflowing shape.
    pub fn payload_bytes(&self) -> Option<u64> {
        let elem = self.dtype()?.size_bytes() as u64;
        self.dims()
            .iter()
            .try_fold(elem, |acc, &d| acc.checked_mul(d))
    }
}

/// Header of a sweep sample (the `sweep` edge). The payload is an `f32` tensor of shape
/// `[max_points, 4]` whose first [`SweepHeader::points`] rows are valid: x, y, z in the
/// sensor frame (metres) and intensity (0 to 255, or 0 when the source has none).
///
/// The sensor pose in the world frame at `frame.sensor_time_ns` is carried as a translation
/// (metres) and a unit quaternion `[x, y, z, w]`, both `f64`.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SweepHeader {
    /// Frame metadata; `frame.sweep_id` is this sweep's id.
    pub frame: FrameHeader,
    /// Translation of `world_from_sensor`, metres.
    pub world_from_sensor_translation_m: [f64; 3],
    /// Rotation of `world_from_sensor`, unit quaternion `[x, y, z, w]`.
    pub world_from_sensor_rotation_xyzw: [f64; 4],
    /// Valid rows of the `[max_points, 4]` payload.
    pub points: u32,
    /// Points of the source sweep beyond `max_points`, not carried.
    pub dropped_points: u32,
    /// The sensor's height above the ground, metres, as ingest resolved it (a setting, the
    /// log's transforms, or the sweep's own estimate: `occ_ground::resolve_sensor_height_m`);
    /// 0 when the publisher did not say (a reader then resolves it from the points).
    pub sensor_height_m: f32,
    /// Reserved, zero.
    pub reserved: [u32; 3],
}

impl Default for SweepHeader {
    /// An empty sweep at the identity pose.
    fn default() -> Self {
        Self {
            frame: FrameHeader::default(),
            world_from_sensor_translation_m: [0.0; 3],
            world_from_sensor_rotation_xyzw: [0.0, 0.0, 0.0, 1.0],
            points: 0,
            dropped_points: 0,
            sensor_height_m: 0.0,
            reserved: [0; 3],
        }
    }
}

impl SweepHeader {
    /// Payload bytes of the valid rows: `points * 4 * size_of::<f32>()`.
    pub fn payload_bytes(&self) -> usize {
        (self.points as usize).saturating_mul(SWEEP_POINT_VALUES * size_of::<f32>())
    }
}

/// A sample header as plain bytes and back, for a stage that keeps what it received
/// in a file (the critic's state in lock-step). Every implementor is `#[repr(C)]` of
/// integers and floats with no implicit padding (the layouts are asserted below), so its
/// bytes are fully initialised and every byte pattern of its size is a value.
pub trait PlainHeader: Copy + sealed::Sealed {
    /// The header's bytes, in this machine's byte order.
    fn to_bytes(&self) -> Vec<u8> {
        let n = size_of::<Self>();
        let mut out = vec![0u8; n];
        // SAFETY: `Self` has no padding (asserted below), so all `n` bytes of `*self` are
        // initialised; `out` holds `n` bytes and does not overlap `self`.
        unsafe {
            std::ptr::copy_nonoverlapping((self as *const Self).cast::<u8>(), out.as_mut_ptr(), n)
        };
        out
    }

    /// The header written by [`Self::to_bytes`] on this machine; `None` unless `bytes`
    /// has exactly the header's size.
    fn from_bytes(bytes: &[u8]) -> Option<Self> {
        if bytes.len() != size_of::<Self>() {
            return None;
        }
        // SAFETY: `bytes` holds `size_of::<Self>()` bytes (checked above), the read is
        // unaligned, and every field of `Self` is an integer or float array, for which
        // every bit pattern is a value.
        Some(unsafe { std::ptr::read_unaligned(bytes.as_ptr().cast::<Self>()) })
    }
}

mod sealed {
    pub trait Sealed {}
    impl Sealed for super::FrameHeader {}
    impl Sealed for super::TensorHeader {}
    impl Sealed for super::SweepHeader {}
}

impl PlainHeader for FrameHeader {}
impl PlainHeader for TensorHeader {}
impl PlainHeader for SweepHeader {}

// Layouts are part of the wire contract between processes: assert them here.
/// One ego pose from outside the graph (a localization process), published on ingest's
/// pose service (`[node.ingest] pose_service`) with no payload: the header is the message.
///
/// - `frame.sensor_time_ns`: the time the pose is valid at, on the **sensor's clock**, the
///   clock of the sweeps' `sensor_time_ns` (a LiDAR driver stamps sweeps with its packet
///   time; the localization must stamp on the same clock, as PTP or gPTP give both).
/// - `frame.sequence`: the publisher's own count, from 0; `frame.publish_mono_ns`: when it
///   was sent (host-monotonic; informational). The other frame fields are zero.
/// - `world_from_sensor_*`: the LiDAR's pose in the fixed world frame, metres and a unit
///   quaternion `[x, y, z, w]` (compose the vehicle's pose with the LiDAR's mounting
///   before publishing). A pose with a non-finite value or a rotation whose norm is not
///   within 1e-3 of 1 is skipped and counted by ingest.
///
/// `#[repr(C)]`, 128 bytes, no implicit padding (asserted below), so a C or C++ publisher
/// can write it with the same layout.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoseHeader {
    /// Time and sequence, see above.
    pub frame: FrameHeader,
    /// Translation of `world_from_sensor`, metres.
    pub world_from_sensor_translation_m: [f64; 3],
    /// Rotation of `world_from_sensor`, unit quaternion `[x, y, z, w]`.
    pub world_from_sensor_rotation_xyzw: [f64; 4],
    /// Reserved, zero.
    pub reserved: [u64; 3],
}

impl Default for PoseHeader {
    /// The identity pose at time 0.
    fn default() -> Self {
        Self {
            frame: FrameHeader::default(),
            world_from_sensor_translation_m: [0.0; 3],
            world_from_sensor_rotation_xyzw: [0.0, 0.0, 0.0, 1.0],
            reserved: [0; 3],
        }
    }
}

const _: () = {
    assert!(size_of::<FrameHeader>() == 48);
    assert!(align_of::<FrameHeader>() == 8);
    assert!(offset_of!(FrameHeader, sequence) == 0);
    assert!(offset_of!(FrameHeader, sweep_id) == 8);
    assert!(offset_of!(FrameHeader, sensor_time_ns) == 16);
    assert!(offset_of!(FrameHeader, ingest_mono_ns) == 24);
    assert!(offset_of!(FrameHeader, publish_mono_ns) == 32);
    assert!(offset_of!(FrameHeader, flags) == 40);
    assert!(offset_of!(FrameHeader, reserved) == 44);

    assert!(size_of::<TensorHeader>() == 136);
    assert!(align_of::<TensorHeader>() == 8);
    assert!(offset_of!(TensorHeader, frame) == 0);
    assert!(offset_of!(TensorHeader, dtype) == 48);
    assert!(offset_of!(TensorHeader, rank) == 52);
    assert!(offset_of!(TensorHeader, shape) == 56);
    assert!(offset_of!(TensorHeader, grid_from_sensor) == 88);
    assert!(size_of::<DType>() == 4);

    assert!(size_of::<SweepHeader>() == 128);
    assert!(align_of::<SweepHeader>() == 8);
    assert!(offset_of!(SweepHeader, frame) == 0);
    assert!(offset_of!(SweepHeader, world_from_sensor_translation_m) == 48);
    assert!(offset_of!(SweepHeader, world_from_sensor_rotation_xyzw) == 72);
    assert!(offset_of!(SweepHeader, points) == 104);
    assert!(offset_of!(SweepHeader, dropped_points) == 108);
    assert!(offset_of!(SweepHeader, sensor_height_m) == 112);
    assert!(offset_of!(SweepHeader, reserved) == 116);

    assert!(size_of::<PoseHeader>() == 128);
    assert!(align_of::<PoseHeader>() == 8);
    assert!(offset_of!(PoseHeader, frame) == 0);
    assert!(offset_of!(PoseHeader, world_from_sensor_translation_m) == 48);
    assert!(offset_of!(PoseHeader, world_from_sensor_rotation_xyzw) == 72);
    assert!(offset_of!(PoseHeader, reserved) == 104);
};

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_loss_round_trips_through_reserved() {
        let mut f = FrameHeader::default();
        assert_eq!(f.loss(), None);
        f.set_loss(0.625);
        assert_eq!(f.loss(), Some(0.625));
        assert_ne!(f.flags & FrameFlags::HAS_LOSS, 0);
    }

    #[test]
    fn a_sensor_height_round_trips_and_never_reads_as_a_loss() {
        let mut f = FrameHeader::default();
        assert_eq!(f.sensor_height_m(), None);
        f.set_sensor_height_m(0.0);
        f.set_sensor_height_m(f32::NAN);
        assert_eq!(
            f.sensor_height_m(),
            None,
            "nothing set for a height that is not one"
        );
        f.set_sensor_height_m(1.84);
        assert_eq!((f.sensor_height_m(), f.loss()), (Some(1.84), None));
        // a gradient message made from this frame carries its loss, not the height
        f.set_loss(0.5);
        assert_eq!((f.sensor_height_m(), f.loss()), (None, Some(0.5)));
        f.set_sensor_height_m(0.4);
        assert_eq!((f.sensor_height_m(), f.loss()), (Some(0.4), None));
    }

    #[test]
    fn tensor_header_reports_shape_and_bytes() {
        let h = TensorHeader::new(
            FrameHeader::default(),
            DType::F32,
            &[7, 704, 400],
            [0.0; 12],
        )
        .unwrap();
        assert_eq!(h.dims(), &[7, 704, 400]);
        assert_eq!(h.numel(), 7 * 704 * 400);
        assert_eq!(h.payload_bytes(), Some(4 * 7 * 704 * 400));
        assert_eq!(h.dtype(), Some(DType::F32));
    }

    #[test]
    fn sweep_header_payload_is_the_valid_rows() {
        let h = SweepHeader {
            points: 10,
            ..SweepHeader::default()
        };
        assert_eq!(h.payload_bytes(), 160);
        assert_eq!(h.world_from_sensor_rotation_xyzw, [0.0, 0.0, 0.0, 1.0]);
    }

    #[test]
    fn headers_round_trip_through_their_bytes() {
        let mut sweep = SweepHeader {
            points: 7,
            sensor_height_m: 1.73,
            ..SweepHeader::default()
        };
        sweep.frame.sweep_id = 42;
        sweep.frame.sensor_time_ns = -5;
        sweep.world_from_sensor_translation_m = [1.0, f64::NAN, 3.0];
        let bytes = sweep.to_bytes();
        assert_eq!(bytes.len(), 128);
        let back = SweepHeader::from_bytes(&bytes).unwrap();
        assert_eq!(back.to_bytes(), bytes);
        assert_eq!(back.frame.sweep_id, 42);
        let tensor = TensorHeader::new(sweep.frame, DType::F32, &[2, 7, 3], [0.5; 12]).unwrap();
        assert_eq!(TensorHeader::from_bytes(&tensor.to_bytes()), Some(tensor));
        assert_eq!(
            TensorHeader::from_bytes(&bytes),
            None,
            "a sweep header's size"
        );
        assert_eq!(SweepHeader::from_bytes(&bytes[..127]), None);
    }

    #[test]
    fn rank_above_max_is_refused() {
        assert!(TensorHeader::new(FrameHeader::default(), DType::U8, &[1; 5], [0.0; 12]).is_none());
    }

    #[test]
    fn unknown_dtype_tag_is_none() {
        let mut h =
            TensorHeader::new(FrameHeader::default(), DType::U8, &[2, 3], [0.0; 12]).unwrap();
        h.dtype = 99;
        assert_eq!(h.dtype(), None);
        assert_eq!(h.payload_bytes(), None);
    }
}
