//! One Ouster lidar packet, checked against the metadata's layout, and the projection of its
//! pixels to Cartesian points.
//!
//! Layout (Ouster firmware user manual, "Lidar Data Format"; the same facts are in the SDK's
//! profile tables): non-legacy packets are a 32-byte header (packet type u16 = 1, frame id u16,
//! initialization id u24, serial number u40, ...), `columns_per_packet` columns of a 12-byte
//! header (timestamp u64 ns, measurement id u16, status u16 with bit 0 = valid) and
//! `pixels_per_column` pixels, then a 32-byte footer. Legacy packets have no header or footer;
//! a column is a 16-byte header (timestamp u64, measurement id u16, frame id u16, encoder count
//! u32), the pixels, and a status u32. All fields are little-endian.

use crate::metadata::{SensorMetadata, UdpProfile};

/// Why a datagram was not decoded.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Reject {
    /// Wrong size, wrong packet type, impossible measurement ids.
    Malformed,
    /// Another sensor or another session of it (serial number, initialization id).
    Foreign,
}

/// A packet whose layout matches the metadata.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Packet<'a> {
    meta: &'a SensorMetadata,
    buf: &'a [u8],
    /// The rotation this packet belongs to.
    pub frame_id: u16,
    /// Measurement id of its first column.
    pub first_column: usize,
}

/// One pixel's measurements.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) struct Pixel {
    pub range_mm: u32,
    pub reflectivity: u8,
    /// Signal photons where the profile has them, else the reflectivity.
    pub intensity: u16,
}

/// One column's header.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) struct Column {
    pub timestamp_ns: u64,
    pub measurement_id: usize,
    pub valid: bool,
    /// Byte offset of the column in the packet.
    offset: usize,
}

fn le_u16(b: &[u8], at: usize) -> Option<u16> {
    let s = b.get(at..at.checked_add(2)?)?;
    Some(u16::from_le_bytes(<[u8; 2]>::try_from(s).ok()?))
}

fn le_u32(b: &[u8], at: usize) -> Option<u32> {
    let s = b.get(at..at.checked_add(4)?)?;
    Some(u32::from_le_bytes(<[u8; 4]>::try_from(s).ok()?))
}

fn le_u64(b: &[u8], at: usize) -> Option<u64> {
    let s = b.get(at..at.checked_add(8)?)?;
    Some(u64::from_le_bytes(<[u8; 8]>::try_from(s).ok()?))
}

/// `n` bytes at `at`, little-endian, as an integer (n <= 8).
fn le_uint(b: &[u8], at: usize, n: usize) -> Option<u64> {
    let s = b.get(at..at.checked_add(n)?)?;
    Some(
        s.iter()
            .rev()
            .fold(0u64, |acc, &byte| (acc << 8) | u64::from(byte)),
    )
}

impl<'a> Packet<'a> {
    /// Checks `buf` against the layout of `meta`.
    pub fn parse(meta: &'a SensorMetadata, buf: &'a [u8]) -> Result<Self, Reject> {
        if buf.len() != meta.lidar_packet_bytes() {
            return Err(Reject::Malformed);
        }
        let profile = meta.profile;
        let frame_id = if profile == UdpProfile::Legacy {
            le_u16(buf, 10).ok_or(Reject::Malformed)?
        } else {
            let packet_type = le_u16(buf, 0).ok_or(Reject::Malformed)?;
            if packet_type != 1 {
                return Err(Reject::Malformed);
            }
            let init_id = le_uint(buf, 4, 3).ok_or(Reject::Malformed)?;
            let prod_sn = le_uint(buf, 7, 5).ok_or(Reject::Malformed)?;
            if meta
                .initialization_id
                .is_some_and(|id| u64::from(id) != init_id)
                || meta.prod_sn.is_some_and(|sn| sn != prod_sn)
            {
                return Err(Reject::Foreign);
            }
            le_u16(buf, 2).ok_or(Reject::Malformed)?
        };
        let packet = Self {
            meta,
            buf,
            frame_id,
            first_column: 0,
        };
        let first = packet.column(0).ok_or(Reject::Malformed)?;
        // Measurement ids run on by one within a packet and stay inside the rotation.
        for i in 0..meta.columns_per_packet {
            let c = packet.column(i).ok_or(Reject::Malformed)?;
            if c.measurement_id != first.measurement_id + i
                || c.measurement_id >= meta.columns_per_frame
            {
                return Err(Reject::Malformed);
            }
        }
        Ok(Self {
            first_column: first.measurement_id,
            ..packet
        })
    }

    /// Column `i` of the packet (0-based), `None` past the end.
    pub fn column(&self, i: usize) -> Option<Column> {
        if i >= self.meta.columns_per_packet {
            return None;
        }
        let profile = self.meta.profile;
        let offset = profile.packet_header_bytes() + i * self.meta.column_bytes();
        let timestamp_ns = le_u64(self.buf, offset)?;
        let measurement_id = usize::from(le_u16(self.buf, offset + 8)?);
        let valid = if profile == UdpProfile::Legacy {
            let status_at = offset + self.meta.column_bytes() - 4;
            le_u32(self.buf, status_at)? & 1 == 1
        } else {
            le_u16(self.buf, offset + 10)? & 1 == 1
        };
        Some(Column {
            timestamp_ns,
            measurement_id,
            valid,
            offset,
        })
    }

    /// The pixel of `beam` in `column`, `None` past the end.
    pub fn pixel(&self, column: &Column, beam: usize) -> Option<Pixel> {
        if beam >= self.meta.pixels_per_column {
            return None;
        }
        let profile = self.meta.profile;
        let at = column.offset + profile.column_header_bytes() + beam * profile.pixel_bytes();
        let b = self.buf;
        let byte = |k: usize| b.get(at + k).copied();
        Some(match profile {
            UdpProfile::Legacy => {
                let reflectivity = byte(4)?;
                Pixel {
                    range_mm: le_u32(b, at)? & 0x000f_ffff,
                    reflectivity,
                    intensity: le_u16(b, at + 6)?,
                }
            }
            UdpProfile::Single => Pixel {
                range_mm: le_u32(b, at)? & 0x0007_ffff,
                reflectivity: byte(4)?,
                intensity: le_u16(b, at + 6)?,
            },
            UdpProfile::Dual => Pixel {
                range_mm: le_u32(b, at)? & 0x0007_ffff,
                reflectivity: byte(3)?,
                intensity: le_u16(b, at + 8)?,
            },
            UdpProfile::LowBandwidth => {
                let reflectivity = byte(2)?;
                Pixel {
                    range_mm: u32::from(le_u16(b, at)? & 0x7fff) << 3,
                    reflectivity,
                    intensity: u16::from(reflectivity),
                }
            }
        })
    }
}

/// Per-pixel unit direction and offset, so that a point is `range * direction + offset`
/// (metres, sensor frame), for pixel `column * pixels_per_column + beam`.
///
/// The projection of the firmware user manual ("Lidar Range to XYZ"): with encoder angle
/// `theta_e = 2 pi (1 - column / columns_per_frame)`, beam azimuth `theta_a = -2 pi az / 360`,
/// altitude `phi = 2 pi alt / 360`, beam offset `n` (the beam-to-lidar translation's length in
/// x and z):
/// `x = (r - n) cos(theta_e + theta_a) cos(phi) + bx cos(theta_e)`,
/// `y = (r - n) sin(theta_e + theta_a) cos(phi) + bx sin(theta_e)`,
/// `z = (r - n) sin(phi) + bz`, in the lidar frame, then `lidar_to_sensor_transform`.
#[derive(Clone, Debug)]
pub(crate) struct XyzLut {
    direction: Vec<[f64; 3]>,
    offset_m: Vec<[f64; 3]>,
    pixels_per_column: usize,
}

impl XyzLut {
    pub fn new(meta: &SensorMetadata) -> Self {
        let w = meta.columns_per_frame;
        let h = meta.pixels_per_column;
        let b = &meta.beam_to_lidar_mm;
        let (bx, bz) = (b[3], b[11]);
        let n = if bz == 0.0 { bx } else { bx.hypot(bz) };
        let t = &meta.sensor_from_lidar_mm;
        let rotate = |v: [f64; 3]| {
            [
                t[0] * v[0] + t[1] * v[1] + t[2] * v[2],
                t[4] * v[0] + t[5] * v[1] + t[6] * v[2],
                t[8] * v[0] + t[9] * v[1] + t[10] * v[2],
            ]
        };
        let mut direction = Vec::with_capacity(w * h);
        let mut offset_m = Vec::with_capacity(w * h);
        for col in 0..w {
            #[allow(clippy::cast_precision_loss)] // columns < 2^13
            let theta_e = std::f64::consts::TAU * (1.0 - col as f64 / w as f64);
            for (alt, az) in meta
                .beam_altitude_angles_deg
                .iter()
                .zip(&meta.beam_azimuth_angles_deg)
            {
                let theta = theta_e - az.to_radians();
                let phi = alt.to_radians();
                let d = [theta.cos() * phi.cos(), theta.sin() * phi.cos(), phi.sin()];
                let o = [
                    bx * theta_e.cos() - n * d[0],
                    bx * theta_e.sin() - n * d[1],
                    bz - n * d[2],
                ];
                let dr = rotate(d);
                let or = rotate(o);
                direction.push(dr);
                offset_m.push([
                    (or[0] + t[3]) * 1e-3,
                    (or[1] + t[7]) * 1e-3,
                    (or[2] + t[11]) * 1e-3,
                ]);
            }
        }
        Self {
            direction,
            offset_m,
            pixels_per_column: h,
        }
    }

    /// The point of `beam` in `column` at `range_mm`, metres; `None` outside the table.
    pub fn point_m(&self, column: usize, beam: usize, range_mm: u32) -> Option<[f64; 3]> {
        let i = column
            .checked_mul(self.pixels_per_column)?
            .checked_add(beam)?;
        let d = self.direction.get(i)?;
        let o = self.offset_m.get(i)?;
        let r_m = f64::from(range_mm) * 1e-3;
        Some([r_m * d[0] + o[0], r_m * d[1] + o[1], r_m * d[2] + o[2]])
    }
}
