//! Ouster LiDAR packets to sweeps.
//!
//! - [`SensorMetadata`]: the sensor's metadata JSON (packet profile, beam calibration, port).
//! - [`PcapReader`]: UDP datagrams out of a classic pcap capture.
//! - [`SweepAssembler`]: lidar datagrams (from a capture or a socket) into [`Sweep`]s, one per
//!   rotation, with [`Counters`] of lost, malformed, foreign, duplicated, reordered packets and
//!   partial sweeps. No input makes it panic: bad datagrams are counted and skipped.
//!
//! Points are in the vendor's sensor frame (x forward, y left, z up, metres), not yet in
//! occ's sensor frame (x right, y forward): the caller rotates them.
//!
//! ```no_run
//! use occ_lidar::{SensorMetadata, decode_capture};
//! let meta = SensorMetadata::from_json(&std::fs::read_to_string("sensor.json")?)?;
//! let capture = decode_capture(std::fs::File::open("drive.pcap")?, meta)?;
//! for sweep in &capture.sweeps {
//!     println!("frame {}: {} points", sweep.frame_id, sweep.points.len());
//! }
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

mod assembler;
mod error;
mod metadata;
mod packet;
mod pcap;

use std::io::Read;

pub use assembler::{Counters, Point, Sweep, SweepAssembler};
pub use error::{MetadataError, PcapError};
pub use metadata::{SensorMetadata, UdpProfile};
pub use pcap::{PcapReader, PcapStats, UdpDatagram};

/// Everything decoded from one capture.
#[derive(Debug)]
pub struct DecodedCapture {
    /// Sweeps in the order they closed, the last one flushed at the end of the capture.
    pub sweeps: Vec<Sweep>,
    /// The assembler's counters, with the reader's non-IP and non-UDP records in `foreign` and
    /// its malformed records in `malformed`.
    pub counters: Counters,
    /// The reader's own counts.
    pub pcap: PcapStats,
    /// Why reading stopped before the end of the file (a cut file), if it did.
    pub error: Option<PcapError>,
}

/// Why [`decode_capture`] could not start.
#[derive(Debug, thiserror::Error)]
pub enum CaptureError {
    /// The metadata does not describe a layout the decoder can use.
    #[error(transparent)]
    Metadata(#[from] MetadataError),
    /// The capture's global header is unreadable.
    #[error(transparent)]
    Pcap(#[from] PcapError),
}

/// Decodes every lidar packet of a classic pcap capture into sweeps. Fails only where the
/// metadata is unusable or the global header unreadable; a file cut later keeps what came
/// before (see [`DecodedCapture::error`]).
pub fn decode_capture<R: Read>(
    reader: R,
    meta: SensorMetadata,
) -> Result<DecodedCapture, CaptureError> {
    let mut assembler = SweepAssembler::new(meta)?;
    let mut pcap = PcapReader::new(reader)?;
    let mut sweeps = Vec::new();
    let mut error = None;
    for item in pcap.by_ref() {
        match item {
            Ok(d) => {
                if let Some(sweep) = assembler.push_udp(d.dst_port, &d.payload, d.timestamp_ns) {
                    sweeps.push(sweep);
                }
            }
            Err(e) => error = Some(e),
        }
    }
    sweeps.extend(assembler.flush());
    let stats = *pcap.stats();
    assembler.count_foreign(stats.non_ip + stats.non_udp);
    assembler.count_malformed(stats.malformed);
    Ok(DecodedCapture {
        sweeps,
        counters: *assembler.counters(),
        pcap: stats,
        error,
    })
}
