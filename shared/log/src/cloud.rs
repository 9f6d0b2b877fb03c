//! Generic decoding of `foxglove.PointCloud` data.

use foxglove::messages as fg;
use foxglove::messages::packed_element_field::NumericType;
use nalgebra::Point3;

use crate::convert::pose_from_fg;

/// Why a cloud could not be decoded (each is a counted skip).
#[derive(Debug, Clone, PartialEq)]
pub(crate) enum CloudFault {
    /// x, y or z is missing, not FLOAT32, or does not fit the stride.
    XyzField(String),
    /// The data length is not a whole number of strides, or the stride is zero.
    Stride(String),
    /// The cloud's pose is not finite.
    Pose,
}

/// A decoded cloud, in the cloud's `frame_id` (its `pose` applied).
#[derive(Debug, Clone)]
pub(crate) struct DecodedCloud {
    pub points: Vec<[f32; 3]>,
    pub intensity: Option<Vec<f32>>,
    /// Points dropped because a coordinate was not finite.
    pub non_finite: u64,
}

#[derive(Debug, Clone, Copy)]
struct Field {
    offset: usize,
    kind: NumericType,
}

impl Field {
    fn size(self) -> usize {
        match self.kind {
            NumericType::Uint8 | NumericType::Int8 => 1,
            NumericType::Uint16 | NumericType::Int16 => 2,
            NumericType::Uint32 | NumericType::Int32 | NumericType::Float32 => 4,
            NumericType::Float64 => 8,
            NumericType::Unknown => 0,
        }
    }

    /// Reads the field of the element starting at `elem`; `elem` holds a whole stride,
    /// checked against the field's extent before decoding.
    fn read(self, elem: &[u8]) -> f32 {
        let b = |n: usize| elem.get(self.offset..self.offset + n);
        let v = match self.kind {
            NumericType::Uint8 => b(1).map(|s| f32::from(s[0])),
            NumericType::Int8 => b(1).map(|s| f32::from(s[0] as i8)),
            NumericType::Uint16 => b(2)
                .and_then(|s| s.try_into().ok())
                .map(|a| f32::from(u16::from_le_bytes(a))),
            NumericType::Int16 => b(2)
                .and_then(|s| s.try_into().ok())
                .map(|a| f32::from(i16::from_le_bytes(a))),
            NumericType::Uint32 => b(4)
                .and_then(|s| s.try_into().ok())
                .map(|a| u32::from_le_bytes(a) as f32),
            NumericType::Int32 => b(4)
                .and_then(|s| s.try_into().ok())
                .map(|a| i32::from_le_bytes(a) as f32),
            NumericType::Float32 => b(4).and_then(|s| s.try_into().ok()).map(f32::from_le_bytes),
            NumericType::Float64 => b(8)
                .and_then(|s| s.try_into().ok())
                .map(|a| f64::from_le_bytes(a) as f32),
            NumericType::Unknown => None,
        };
        v.unwrap_or(f32::NAN)
    }
}

fn find_field(cloud: &fg::PointCloud, names: &[&str]) -> Option<(String, Option<Field>)> {
    cloud
        .fields
        .iter()
        .find(|f| names.contains(&f.name.as_str()))
        .map(|f| {
            let kind = NumericType::try_from(f.r#type).ok();
            (
                f.name.clone(),
                kind.map(|kind| Field {
                    offset: f.offset as usize,
                    kind,
                }),
            )
        })
}

/// Decodes a cloud: x, y, z must be FLOAT32; `intensity` (or `i`) may be any numeric
/// type. Points with a non-finite coordinate are dropped and counted (their intensity
/// with them). A non-identity `pose` is applied, so points come out in `frame_id`.
pub(crate) fn decode_cloud(cloud: &fg::PointCloud) -> Result<DecodedCloud, CloudFault> {
    let stride = cloud.point_stride as usize;
    let mut xyz = [Field {
        offset: 0,
        kind: NumericType::Float32,
    }; 3];
    for (slot, name) in xyz.iter_mut().zip(["x", "y", "z"]) {
        match find_field(cloud, &[name]) {
            None => return Err(CloudFault::XyzField(format!("no field {name:?}"))),
            Some((_, Some(f))) if f.kind == NumericType::Float32 => {
                if f.offset + 4 > stride {
                    return Err(CloudFault::XyzField(format!(
                        "field {name:?} at offset {} does not fit stride {stride}",
                        f.offset
                    )));
                }
                *slot = f;
            }
            Some((_, f)) => {
                let kind = f.map_or("unknown", |f| f.kind.as_str_name());
                return Err(CloudFault::XyzField(format!(
                    "field {name:?} is {kind}, expected FLOAT32"
                )));
            }
        }
    }
    // An intensity field of an unknown type or outside the stride is ignored.
    let intensity_field = find_field(cloud, &["intensity", "i"])
        .and_then(|(_, f)| f)
        .filter(|f| f.size() > 0 && f.offset + f.size() <= stride);
    if stride == 0 {
        return Err(CloudFault::Stride("point_stride is 0".into()));
    }
    if !cloud.data.len().is_multiple_of(stride) {
        return Err(CloudFault::Stride(format!(
            "data length {} is not a multiple of point_stride {stride}",
            cloud.data.len()
        )));
    }
    let pose = pose_from_fg(cloud.pose.as_ref()).ok_or(CloudFault::Pose)?;
    let apply_pose = pose != occ_geom::Pose::identity();
    let n = cloud.data.len() / stride;
    let mut points = Vec::with_capacity(n);
    let mut intensity = intensity_field.map(|_| Vec::with_capacity(n));
    let mut non_finite = 0u64;
    for elem in cloud.data.chunks_exact(stride) {
        let p = [xyz[0].read(elem), xyz[1].read(elem), xyz[2].read(elem)];
        if !p.iter().all(|v| v.is_finite()) {
            non_finite += 1;
            continue;
        }
        let p = if apply_pose {
            let q = pose * Point3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
            [q.x as f32, q.y as f32, q.z as f32]
        } else {
            p
        };
        points.push(p);
        if let (Some(out), Some(f)) = (intensity.as_mut(), intensity_field) {
            out.push(f.read(elem));
        }
    }
    Ok(DecodedCloud {
        points,
        intensity,
        non_finite,
    })
}
