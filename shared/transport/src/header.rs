//! The header types that may ride in front of a payload, and the envelope that carries them.

use core::fmt::Debug;

use iceoryx2::prelude::ZeroCopySend;
use occ_msg::{FrameHeader, PoseHeader, SweepHeader, TensorHeader};

/// Payload alignment in bytes: every payload starts at a multiple of this in shared memory.
pub const PAYLOAD_ALIGN: usize = occ_msg::TENSOR_ALIGN_BYTES;

/// The payload element iceoryx2 sees: one 64-byte line. Using a 64-byte element (instead of
/// `u8` with a 64-byte alignment override) matters: iceoryx2 strides slice elements by
/// `align(size, alignment)`, so a `u8` aligned to 64 would cost 64 bytes per byte.
pub(crate) type Line = [u8; PAYLOAD_ALIGN];

/// A `#[repr(C)]` header that can precede a payload in shared memory.
///
/// # Safety
///
/// Implementors must be `#[repr(C)]` plain data: no pointers, references, `String`, `Vec` or
/// `Box`, every bit pattern that a peer of the same type can write must be a valid value, and
/// [`WireHeader::WIRE_TYPE_NAME`] must change whenever the layout changes, because iceoryx2
/// compares that name (with size and alignment) when a peer opens the service.
pub unsafe trait WireHeader: Copy + Debug + Send + Sync + 'static {
    /// The versioned name iceoryx2 advertises for the envelope around this header, for example
    /// `occ.transport.Envelope.v1<occ.TensorHeader.v1>`.
    const WIRE_TYPE_NAME: &'static str;

    /// The header's own versioned type name, from `occ_msg`.
    const HEADER_TYPE_NAME: &'static str;

    /// A neutral value written when a sample is loaned (before the caller fills it in).
    fn empty() -> Self;

    /// The frame metadata every header carries.
    fn frame(&self) -> &FrameHeader;

    /// The frame metadata, writable.
    fn frame_mut(&mut self) -> &mut FrameHeader;

    /// The raw dtype tag the header itself declares, if it declares one.
    fn dtype_tag(&self) -> Option<u32> {
        None
    }
}

// SAFETY: FrameHeader is #[repr(C)] plain data of integers (layout asserted in occ_msg), every
// bit pattern is a valid value, and the name carries occ_msg's versioned type name.
unsafe impl WireHeader for FrameHeader {
    const WIRE_TYPE_NAME: &'static str = "occ.transport.Envelope.v1<occ.FrameHeader.v1>";
    const HEADER_TYPE_NAME: &'static str = occ_msg::FRAME_HEADER_TYPE;

    fn empty() -> Self {
        FrameHeader::default()
    }

    fn frame(&self) -> &FrameHeader {
        self
    }

    fn frame_mut(&mut self) -> &mut FrameHeader {
        self
    }
}

// SAFETY: TensorHeader is #[repr(C)] plain data of integers and f32s (layout asserted in
// occ_msg); the dtype is a raw u32 tag, not an enum, so every bit pattern is a valid value.
unsafe impl WireHeader for TensorHeader {
    const WIRE_TYPE_NAME: &'static str = "occ.transport.Envelope.v1<occ.TensorHeader.v1>";
    const HEADER_TYPE_NAME: &'static str = occ_msg::TENSOR_HEADER_TYPE;

    fn empty() -> Self {
        TensorHeader {
            frame: FrameHeader::default(),
            dtype: 0,
            rank: 0,
            shape: [1; occ_msg::MAX_RANK],
            grid_from_sensor: [0.0; 12],
        }
    }

    fn frame(&self) -> &FrameHeader {
        &self.frame
    }

    fn frame_mut(&mut self) -> &mut FrameHeader {
        &mut self.frame
    }

    fn dtype_tag(&self) -> Option<u32> {
        Some(self.dtype)
    }
}

// SAFETY: SweepHeader is #[repr(C)] plain data of integers and f64s (layout asserted in
// occ_msg, no implicit padding), so every bit pattern is a valid value; the name carries
// occ_msg's versioned type name.
unsafe impl WireHeader for SweepHeader {
    const WIRE_TYPE_NAME: &'static str = "occ.transport.Envelope.v1<occ.SweepHeader.v1>";
    const HEADER_TYPE_NAME: &'static str = occ_msg::SWEEP_HEADER_TYPE;

    fn empty() -> Self {
        SweepHeader::default()
    }

    fn frame(&self) -> &FrameHeader {
        &self.frame
    }

    fn frame_mut(&mut self) -> &mut FrameHeader {
        &mut self.frame
    }
}

// SAFETY: PoseHeader is #[repr(C)] plain data of integers and f64s (layout asserted in
// occ_msg, no implicit padding), so every bit pattern is a valid value; the name carries
// occ_msg's versioned type name.
unsafe impl WireHeader for PoseHeader {
    const WIRE_TYPE_NAME: &'static str = "occ.transport.Envelope.v1<occ.PoseHeader.v1>";
    const HEADER_TYPE_NAME: &'static str = occ_msg::POSE_HEADER_TYPE;

    fn empty() -> Self {
        PoseHeader::default()
    }

    fn frame(&self) -> &FrameHeader {
        &self.frame
    }

    fn frame_mut(&mut self) -> &mut FrameHeader {
        &mut self.frame
    }
}

/// What iceoryx2 carries as the user header: the caller's header plus the exact payload length
/// in bytes (the payload itself is a whole number of 64-byte lines).
#[repr(C)]
#[derive(Debug, Clone, Copy)]
pub(crate) struct Envelope<H> {
    pub(crate) header: H,
    pub(crate) payload_bytes: u64,
}

impl<H: WireHeader> Default for Envelope<H> {
    fn default() -> Self {
        Self {
            header: H::empty(),
            payload_bytes: 0,
        }
    }
}

// SAFETY: Envelope is #[repr(C)] over a WireHeader (plain data by that trait's contract) and a
// u64; the advertised name is the versioned WIRE_TYPE_NAME, which changes with the layout.
unsafe impl<H: WireHeader> ZeroCopySend for Envelope<H> {
    unsafe fn type_name() -> &'static str {
        H::WIRE_TYPE_NAME
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wire_names_embed_the_versioned_header_names() {
        assert!(FrameHeader::WIRE_TYPE_NAME.contains(occ_msg::FRAME_HEADER_TYPE));
        assert!(TensorHeader::WIRE_TYPE_NAME.contains(occ_msg::TENSOR_HEADER_TYPE));
        assert!(SweepHeader::WIRE_TYPE_NAME.contains(occ_msg::SWEEP_HEADER_TYPE));
        assert!(PoseHeader::WIRE_TYPE_NAME.contains(occ_msg::POSE_HEADER_TYPE));
        assert_eq!(core::mem::size_of::<Line>(), PAYLOAD_ALIGN);
    }
}
