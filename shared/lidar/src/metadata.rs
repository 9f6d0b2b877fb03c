//! The sensor's metadata JSON (what the sensor serves at `/api/v1/sensor/metadata`, and what the
//! vendor's tools write beside a capture): the packet layout and the beam calibration.
//!
//! Both layouts are read: the flat one of firmware 2.x (`beam_altitude_angles`, `data_format`,
//! `lidar_origin_to_beam_origin_mm`, ... at the top level) and the nested one of firmware 2.4
//! and later (`beam_intrinsics`, `lidar_intrinsics`, `lidar_data_format`, `config_params`,
//! `sensor_info`).

use serde_json::Value;

use crate::error::MetadataError;

/// The UDP lidar packet profile (`udp_profile_lidar`): how each pixel is laid out.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum UdpProfile {
    /// Firmware before 2.2: no packet header, 16-byte column header, 12-byte pixels, a column
    /// status word after each column.
    Legacy,
    /// `RNG19_RFL8_SIG16_NIR16`: single return, 12-byte pixels.
    Single,
    /// `RNG19_RFL8_SIG16_NIR16_DUAL`: two returns, 16-byte pixels (the first return is decoded).
    Dual,
    /// `RNG15_RFL8_NIR8`: low bandwidth, 4-byte pixels, range in units of 8 mm.
    LowBandwidth,
}

impl UdpProfile {
    /// The profile named `name` as the metadata spells it.
    pub fn from_name(name: &str) -> Result<Self, MetadataError> {
        match name {
            "LEGACY" => Ok(Self::Legacy),
            "RNG19_RFL8_SIG16_NIR16" => Ok(Self::Single),
            "RNG19_RFL8_SIG16_NIR16_DUAL" => Ok(Self::Dual),
            "RNG15_RFL8_NIR8" => Ok(Self::LowBandwidth),
            other => Err(MetadataError::UnsupportedProfile {
                profile: other.to_owned(),
            }),
        }
    }

    /// Bytes of one pixel (one beam of one column).
    pub fn pixel_bytes(self) -> usize {
        match self {
            Self::Legacy | Self::Single => 12,
            Self::Dual => 16,
            Self::LowBandwidth => 4,
        }
    }

    /// Bytes before the first column (the packet header).
    pub fn packet_header_bytes(self) -> usize {
        if self == Self::Legacy { 0 } else { 32 }
    }

    /// Bytes after the last column (the packet footer).
    pub fn packet_footer_bytes(self) -> usize {
        self.packet_header_bytes()
    }

    /// Bytes of a column header (timestamp, measurement id, ...).
    pub fn column_header_bytes(self) -> usize {
        if self == Self::Legacy { 16 } else { 12 }
    }

    /// Bytes of a column footer (the legacy status word).
    pub fn column_footer_bytes(self) -> usize {
        if self == Self::Legacy { 4 } else { 0 }
    }
}

/// What the decoder needs from the sensor's metadata JSON.
#[derive(Clone, Debug, PartialEq)]
pub struct SensorMetadata {
    /// Product line, e.g. `OS-1-128` (empty where the JSON has none).
    pub prod_line: String,
    /// Serial number; packets of another sensor are foreign (non-legacy profiles only).
    pub prod_sn: Option<u64>,
    /// Initialization id of the sensor's session; packets of another session are foreign
    /// (non-legacy profiles only).
    pub initialization_id: Option<u32>,
    /// UDP destination port of lidar packets (7502 where the JSON does not say).
    pub udp_port_lidar: u16,
    /// The pixel layout.
    pub profile: UdpProfile,
    /// Beams (rows) per column.
    pub pixels_per_column: usize,
    /// Columns per packet.
    pub columns_per_packet: usize,
    /// Columns per rotation (512, 1024, 2048).
    pub columns_per_frame: usize,
    /// The first and last measurement id the sensor sends (inclusive; may wrap).
    pub column_window: (usize, usize),
    /// Elevation of each beam, degrees, beam 0 first.
    pub beam_altitude_angles_deg: Vec<f64>,
    /// Azimuth offset of each beam from the encoder angle, degrees.
    pub beam_azimuth_angles_deg: Vec<f64>,
    /// Beam origin to lidar origin, row-major 4x4, translation in millimetres.
    pub beam_to_lidar_mm: [f64; 16],
    /// Lidar frame to sensor frame, row-major 4x4, translation in millimetres.
    pub sensor_from_lidar_mm: [f64; 16],
}

/// Largest UDP payload the decoder accepts as a layout.
const MAX_PACKET_BYTES: usize = 65_507;

impl SensorMetadata {
    /// Parses the metadata JSON text.
    pub fn from_json(text: &str) -> Result<Self, MetadataError> {
        let root: Value = serde_json::from_str(text).map_err(|e| MetadataError::Json {
            message: e.to_string(),
        })?;
        if !root.is_object() {
            return Err(MetadataError::Json {
                message: "the top level is not an object".to_owned(),
            });
        }
        // Nested layout (firmware 2.4+) or flat layout (2.x): look in the section first, then at
        // the top level.
        let format = root
            .get("lidar_data_format")
            .or_else(|| root.get("data_format"))
            .ok_or(MetadataError::Missing {
                field: "lidar_data_format",
            })?;
        let beams = root.get("beam_intrinsics").unwrap_or(&root);
        let intrinsics = root.get("lidar_intrinsics").unwrap_or(&root);
        let config = root.get("config_params").unwrap_or(&root);
        let info = root.get("sensor_info").unwrap_or(&root);

        if format.get("header_type").and_then(Value::as_str) == Some("FUSA") {
            return Err(MetadataError::UnsupportedProfile {
                profile: "FUSA header".to_owned(),
            });
        }
        let profile = match format
            .get("udp_profile_lidar")
            .or_else(|| config.get("udp_profile_lidar"))
        {
            None | Some(Value::Null) => UdpProfile::Legacy,
            Some(v) => UdpProfile::from_name(v.as_str().ok_or(MetadataError::Invalid {
                field: "udp_profile_lidar",
                reason: "not a string".to_owned(),
            })?)?,
        };
        let pixels_per_column = usize_field(format, "pixels_per_column")?;
        let columns_per_packet = usize_field(format, "columns_per_packet")?;
        let columns_per_frame = usize_field(format, "columns_per_frame")?;
        let column_window = match format.get("column_window") {
            None => (0, columns_per_frame.saturating_sub(1)),
            Some(v) => {
                let w = f64_array(v, "column_window")?;
                match w.as_slice() {
                    [a, b] => (
                        to_usize(*a, "column_window")?,
                        to_usize(*b, "column_window")?,
                    ),
                    _ => {
                        return Err(MetadataError::Invalid {
                            field: "column_window",
                            reason: format!("{} values, expected 2", w.len()),
                        });
                    }
                }
            }
        };
        let beam_altitude_angles_deg = f64_array(
            beams
                .get("beam_altitude_angles")
                .ok_or(MetadataError::Missing {
                    field: "beam_altitude_angles",
                })?,
            "beam_altitude_angles",
        )?;
        let beam_azimuth_angles_deg = f64_array(
            beams
                .get("beam_azimuth_angles")
                .ok_or(MetadataError::Missing {
                    field: "beam_azimuth_angles",
                })?,
            "beam_azimuth_angles",
        )?;
        let beam_to_lidar_mm = match beams.get("beam_to_lidar_transform") {
            Some(v) => mat4(v, "beam_to_lidar_transform")?,
            None => {
                let n = beams
                    .get("lidar_origin_to_beam_origin_mm")
                    .and_then(Value::as_f64)
                    .ok_or(MetadataError::Missing {
                        field: "lidar_origin_to_beam_origin_mm",
                    })?;
                let mut m = IDENTITY;
                m[3] = n;
                m
            }
        };
        let sensor_from_lidar_mm = match intrinsics.get("lidar_to_sensor_transform") {
            Some(v) => mat4(v, "lidar_to_sensor_transform")?,
            None => IDENTITY,
        };
        let udp_port_lidar = match config.get("udp_port_lidar").and_then(Value::as_u64) {
            None => 7502,
            Some(p) => u16::try_from(p).map_err(|_| MetadataError::Invalid {
                field: "udp_port_lidar",
                reason: format!("{p} is not a port"),
            })?,
        };
        let prod_sn = match info.get("prod_sn") {
            Some(Value::String(s)) => s.trim().parse::<u64>().ok(),
            Some(Value::Number(n)) => n.as_u64(),
            _ => None,
        };
        let initialization_id = info
            .get("initialization_id")
            .and_then(Value::as_u64)
            .and_then(|v| u32::try_from(v).ok());
        let prod_line = info
            .get("prod_line")
            .and_then(Value::as_str)
            .unwrap_or_default()
            .to_owned();

        let meta = Self {
            prod_line,
            prod_sn,
            initialization_id,
            udp_port_lidar,
            profile,
            pixels_per_column,
            columns_per_packet,
            columns_per_frame,
            column_window,
            beam_altitude_angles_deg,
            beam_azimuth_angles_deg,
            beam_to_lidar_mm,
            sensor_from_lidar_mm,
        };
        meta.validate()?;
        Ok(meta)
    }

    /// Checks that the layout is one a packet can have and that the calibration fits it.
    pub fn validate(&self) -> Result<(), MetadataError> {
        let invalid =
            |field: &'static str, reason: String| MetadataError::Invalid { field, reason };
        if self.pixels_per_column == 0 || self.pixels_per_column > 512 {
            return Err(invalid(
                "pixels_per_column",
                format!("{} is not in 1..=512", self.pixels_per_column),
            ));
        }
        if self.columns_per_frame == 0 || self.columns_per_frame > 8192 {
            return Err(invalid(
                "columns_per_frame",
                format!("{} is not in 1..=8192", self.columns_per_frame),
            ));
        }
        if self.columns_per_packet == 0 || self.columns_per_packet > self.columns_per_frame {
            return Err(invalid(
                "columns_per_packet",
                format!(
                    "{} is not in 1..=columns_per_frame ({})",
                    self.columns_per_packet, self.columns_per_frame
                ),
            ));
        }
        let (a, b) = self.column_window;
        if a >= self.columns_per_frame || b >= self.columns_per_frame {
            return Err(invalid(
                "column_window",
                format!("[{a}, {b}] is outside 0..{}", self.columns_per_frame),
            ));
        }
        for (field, angles) in [
            ("beam_altitude_angles", &self.beam_altitude_angles_deg),
            ("beam_azimuth_angles", &self.beam_azimuth_angles_deg),
        ] {
            if angles.len() != self.pixels_per_column {
                return Err(invalid(
                    field,
                    format!(
                        "{} angles for {} beams (per-pixel calibrations are not supported)",
                        angles.len(),
                        self.pixels_per_column
                    ),
                ));
            }
        }
        if self.lidar_packet_bytes() > MAX_PACKET_BYTES {
            return Err(invalid(
                "columns_per_packet",
                format!(
                    "a packet of {} bytes does not fit a UDP datagram",
                    self.lidar_packet_bytes()
                ),
            ));
        }
        Ok(())
    }

    /// Bytes of one column in a packet.
    pub fn column_bytes(&self) -> usize {
        self.profile.column_header_bytes()
            + self.pixels_per_column * self.profile.pixel_bytes()
            + self.profile.column_footer_bytes()
    }

    /// Bytes of one lidar packet (the UDP payload).
    pub fn lidar_packet_bytes(&self) -> usize {
        self.profile.packet_header_bytes()
            + self.columns_per_packet * self.column_bytes()
            + self.profile.packet_footer_bytes()
    }

    /// Packet slots in a rotation: packet `k` carries measurement ids
    /// `k * columns_per_packet ..`.
    pub fn packets_per_frame(&self) -> usize {
        self.columns_per_frame.div_ceil(self.columns_per_packet)
    }

    /// Whether measurement id `column` is inside the column window.
    pub fn in_window(&self, column: usize) -> bool {
        let (a, b) = self.column_window;
        if a <= b {
            (a..=b).contains(&column)
        } else {
            column >= a || column <= b
        }
    }
}

const IDENTITY: [f64; 16] = [
    1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0,
];

fn usize_field(section: &Value, field: &'static str) -> Result<usize, MetadataError> {
    let v = section
        .get(field)
        .ok_or(MetadataError::Missing { field })?
        .as_u64()
        .ok_or(MetadataError::Invalid {
            field,
            reason: "not a non-negative integer".to_owned(),
        })?;
    usize::try_from(v).map_err(|_| MetadataError::Invalid {
        field,
        reason: format!("{v} is too large"),
    })
}

fn f64_array(v: &Value, field: &'static str) -> Result<Vec<f64>, MetadataError> {
    let items = v.as_array().ok_or(MetadataError::Invalid {
        field,
        reason: "not an array".to_owned(),
    })?;
    items
        .iter()
        .map(|x| {
            x.as_f64()
                .filter(|f| f.is_finite())
                .ok_or(MetadataError::Invalid {
                    field,
                    reason: format!("{x} is not a finite number"),
                })
        })
        .collect()
}

fn to_usize(x: f64, field: &'static str) -> Result<usize, MetadataError> {
    if x >= 0.0 && x.fract() == 0.0 && x < 1.0e9 {
        // Checked above: a non-negative integer below 1e9, exact in both types.
        #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
        Ok(x as usize)
    } else {
        Err(MetadataError::Invalid {
            field,
            reason: format!("{x} is not a column index"),
        })
    }
}

fn mat4(v: &Value, field: &'static str) -> Result<[f64; 16], MetadataError> {
    let values = f64_array(v, field)?;
    <[f64; 16]>::try_from(values.as_slice()).map_err(|_| MetadataError::Invalid {
        field,
        reason: format!("{} values, expected 16", values.len()),
    })
}
