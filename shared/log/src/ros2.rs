//! ROS 2 bags (rosbag2 MCAP, CDR): `sensor_msgs/msg/PointCloud2` and
//! `tf2_msgs/msg/TFMessage`, decoded with `cdr-encoding` and turned into the Foxglove
//! messages the rest of the reader understands.
//!
//! **Frames.** ROS body frames follow REP 103 (x forward, y left, z up); occ's are x right,
//! y forward, z up. One rotation turns one into the other, once, here: `occ_from_ros` =
//! +90 degrees about z, so `(x, y, z)_occ = (-y, x, z)_ros`. Points are rotated with it; a
//! transform from a body frame to a body frame becomes `R T R^-1`, one from the world frame
//! to a body frame `T R^-1` (the world frame keeps its axes). Heights (z) do not change.

use byteorder::{BigEndian, LittleEndian};
use foxglove::messages as fg;
use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use crate::convert::{fg_pose, timestamp_from_ns};

/// The schema names of a rosbag2 MCAP.
pub const POINT_CLOUD2: &str = "sensor_msgs/msg/PointCloud2";
/// The transform schema.
pub const TF_MESSAGE: &str = "tf2_msgs/msg/TFMessage";
/// The message definition of [`POINT_CLOUD2`] (`ros2msg`, with its dependencies), as a
/// rosbag2 writer stores it in the schema record.
pub const POINT_CLOUD2_DEFINITION: &str = "std_msgs/Header header\nuint32 height\nuint32 width\nPointField[] fields\nbool is_bigendian\nuint32 point_step\nuint32 row_step\nuint8[] data\nbool is_dense\n================================================================================\nMSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n================================================================================\nMSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n================================================================================\nMSG: sensor_msgs/PointField\nuint8 INT8    = 1\nuint8 UINT8   = 2\nuint8 INT16   = 3\nuint8 UINT16  = 4\nuint8 INT32   = 5\nuint8 UINT32  = 6\nuint8 FLOAT32 = 7\nuint8 FLOAT64 = 8\nstring name\nuint32 offset\nuint8  datatype\nuint32 count\n";

/// The message definition of [`TF_MESSAGE`].
pub const TF_MESSAGE_DEFINITION: &str = "geometry_msgs/TransformStamped[] transforms\n================================================================================\nMSG: geometry_msgs/TransformStamped\nstd_msgs/Header header\nstring child_frame_id\nTransform transform\n================================================================================\nMSG: geometry_msgs/Transform\nVector3 translation\nQuaternion rotation\n================================================================================\nMSG: geometry_msgs/Vector3\nfloat64 x\nfloat64 y\nfloat64 z\n================================================================================\nMSG: geometry_msgs/Quaternion\nfloat64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n================================================================================\nMSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n";

/// The static transform topic of ROS 2, read beside the transform topic.
pub const TF_STATIC_TOPIC: &str = "/tf_static";

/// `builtin_interfaces/msg/Time`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Time {
    /// Seconds.
    pub sec: i32,
    /// Nanoseconds within the second.
    pub nanosec: u32,
}

/// `std_msgs/msg/Header`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Header {
    /// Acquisition time.
    pub stamp: Time,
    /// The frame of the data.
    pub frame_id: String,
}

/// `sensor_msgs/msg/PointField`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct PointField {
    /// Field name (`x`, `y`, `z`, `intensity`, ...).
    pub name: String,
    /// Byte offset in a point.
    pub offset: u32,
    /// 1 INT8, 2 UINT8, 3 INT16, 4 UINT16, 5 INT32, 6 UINT32, 7 FLOAT32, 8 FLOAT64.
    pub datatype: u8,
    /// Elements (1 for a scalar).
    pub count: u32,
}

/// `sensor_msgs/msg/PointCloud2`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct PointCloud2 {
    /// Stamp and frame.
    pub header: Header,
    /// Rows (1 for an unordered cloud).
    pub height: u32,
    /// Points per row.
    pub width: u32,
    /// The layout of a point.
    pub fields: Vec<PointField>,
    /// Whether `data` is big-endian.
    pub is_bigendian: bool,
    /// Bytes per point.
    pub point_step: u32,
    /// Bytes per row.
    pub row_step: u32,
    /// The points.
    #[serde(with = "serde_bytes")]
    pub data: Vec<u8>,
    /// No invalid (NaN) points.
    pub is_dense: bool,
}

/// `geometry_msgs/msg/Vector3`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Vec3 {
    /// x.
    pub x: f64,
    /// y.
    pub y: f64,
    /// z.
    pub z: f64,
}

/// `geometry_msgs/msg/Quaternion`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Quat {
    /// x.
    pub x: f64,
    /// y.
    pub y: f64,
    /// z.
    pub z: f64,
    /// w.
    pub w: f64,
}

/// `geometry_msgs/msg/Transform`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Transform {
    /// The child's origin in the parent.
    pub translation: Vec3,
    /// The child's orientation in the parent.
    pub rotation: Quat,
}

/// `geometry_msgs/msg/TransformStamped`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct TransformStamped {
    /// Stamp and the parent frame.
    pub header: Header,
    /// The child frame.
    pub child_frame_id: String,
    /// The child's pose in the parent.
    pub transform: Transform,
}

/// `tf2_msgs/msg/TFMessage`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct TfMessage {
    /// The transforms.
    pub transforms: Vec<TransformStamped>,
}

/// Decodes a CDR message with its 4-byte encapsulation header (`00 01`: little-endian
/// CDR, `00 00`: big-endian).
pub fn from_cdr<T: for<'de> Deserialize<'de>>(data: &[u8]) -> Result<T, String> {
    let (header, body) = data
        .split_at_checked(4)
        .ok_or_else(|| format!("{} bytes: shorter than the CDR header", data.len()))?;
    let decoded = match header[..2] {
        [0, 1] => cdr_encoding::from_bytes::<T, LittleEndian>(body),
        [0, 0] => cdr_encoding::from_bytes::<T, BigEndian>(body),
        _ => return Err(format!("encapsulation {header:02x?} is not plain CDR")),
    };
    decoded.map(|(t, _)| t).map_err(|e| e.to_string())
}

/// Encodes a message as little-endian CDR with its encapsulation header (for tests and
/// tools that write bags).
pub fn to_cdr<T: Serialize>(message: &T) -> Result<Vec<u8>, String> {
    let body = cdr_encoding::to_vec::<T, LittleEndian>(message).map_err(|e| e.to_string())?;
    let mut out = vec![0, 1, 0, 0];
    out.extend(body);
    Ok(out)
}

/// `occ_from_ros`: +90 degrees about z.
pub fn occ_from_ros() -> UnitQuaternion<f64> {
    UnitQuaternion::from_axis_angle(&Vector3::z_axis(), std::f64::consts::FRAC_PI_2)
}

/// Reads field `f` of the point at `p` (its bytes), as f64; `None` out of bounds.
fn read(p: &[u8], f: &PointField, big_endian: bool) -> Option<f64> {
    let at = f.offset as usize;
    let bytes = |n: usize| -> Option<Vec<u8>> {
        let mut b = p.get(at..at.checked_add(n)?)?.to_vec();
        if big_endian {
            b.reverse();
        }
        Some(b)
    };
    Some(match f.datatype {
        1 => f64::from(i8::from_le_bytes(bytes(1)?.try_into().ok()?)),
        2 => f64::from(bytes(1)?[0]),
        3 => f64::from(i16::from_le_bytes(bytes(2)?.try_into().ok()?)),
        4 => f64::from(u16::from_le_bytes(bytes(2)?.try_into().ok()?)),
        5 => f64::from(i32::from_le_bytes(bytes(4)?.try_into().ok()?)),
        6 => f64::from(u32::from_le_bytes(bytes(4)?.try_into().ok()?)),
        7 => f64::from(f32::from_le_bytes(bytes(4)?.try_into().ok()?)),
        8 => f64::from_le_bytes(bytes(8)?.try_into().ok()?),
        _ => return None,
    })
}

fn stamp_ns(t: Time) -> i64 {
    i64::from(t.sec) * 1_000_000_000 + i64::from(t.nanosec)
}

/// A PointCloud2 as a `foxglove.PointCloud` in occ's frame convention: x, y, z (and
/// intensity when there is one) as little-endian f32, 16 bytes a point. `Err` names what is
/// wrong: a missing or unreadable x, y or z, or a layout that does not fit the data.
pub fn point_cloud(cloud: &PointCloud2) -> Result<fg::PointCloud, String> {
    let field = |name: &str| cloud.fields.iter().find(|f| f.name == name);
    let mut xyz = Vec::with_capacity(3);
    for name in ["x", "y", "z"] {
        let f = field(name).ok_or_else(|| format!("PointCloud2 has no field {name:?}"))?;
        if !matches!(f.datatype, 7 | 8) {
            return Err(format!(
                "PointCloud2 field {name:?} has datatype {} (x, y and z must be FLOAT32 = 7 or FLOAT64 = 8)",
                f.datatype
            ));
        }
        let size = if f.datatype == 7 { 4 } else { 8 };
        if f.offset as usize + size > cloud.point_step as usize {
            return Err(format!(
                "PointCloud2 field {name:?} at offset {} does not fit point_step {}",
                f.offset, cloud.point_step
            ));
        }
        xyz.push(f.clone());
    }
    let intensity = field("intensity")
        .or_else(|| field("i"))
        .filter(|f| (1..=8).contains(&f.datatype));
    let step = cloud.point_step as usize;
    let n = (cloud.width as usize).saturating_mul(cloud.height as usize);
    let needed = step.checked_mul(n).filter(|&b| b <= cloud.data.len());
    if step == 0 || needed.is_none() {
        return Err(format!(
            "PointCloud2 of {} x {} points of {step} bytes does not fit its {} bytes of data",
            cloud.height,
            cloud.width,
            cloud.data.len()
        ));
    }
    // n points fit the data, so rows and columns are bounded by its length
    let (rows, cols) = if n == 0 {
        (0, 0)
    } else {
        (cloud.height as usize, cloud.width as usize)
    };
    let row_step = (cloud.row_step as usize).max(step.saturating_mul(cols));
    let r = occ_from_ros();
    let mut data = Vec::with_capacity(n.saturating_mul(16));
    for row in 0..rows {
        for col in 0..cols {
            let start = row
                .saturating_mul(row_step)
                .saturating_add(col.saturating_mul(step));
            let Some(p) = cloud.data.get(start..start.saturating_add(step)) else {
                continue;
            };
            let v = |f: &PointField| read(p, f, cloud.is_bigendian).unwrap_or(f64::NAN);
            let q = r * nalgebra::Point3::new(v(&xyz[0]), v(&xyz[1]), v(&xyz[2]));
            let i = intensity.map_or(0.0, v);
            for value in [q.x, q.y, q.z, i] {
                data.extend_from_slice(&(value as f32).to_le_bytes());
            }
        }
    }
    let float = |name: &str, offset: u32| fg::PackedElementField {
        name: name.to_string(),
        offset,
        r#type: fg::packed_element_field::NumericType::Float32 as i32,
    };
    Ok(fg::PointCloud {
        timestamp: timestamp_from_ns(stamp_ns(cloud.header.stamp)),
        frame_id: cloud.header.frame_id.clone(),
        pose: None,
        point_stride: 16,
        fields: vec![
            float("x", 0),
            float("y", 4),
            float("z", 8),
            float("intensity", 12),
        ],
        data: data.into(),
    })
}

/// A TFMessage as `foxglove.FrameTransform`s in occ's frame convention; `world_frame`
/// keeps its axes, every other frame is a ROS body frame.
pub fn frame_transforms(message: &TfMessage, world_frame: &str) -> Vec<fg::FrameTransform> {
    let r = occ_from_ros();
    let rot = Isometry3::from_parts(Translation3::identity(), r);
    message
        .transforms
        .iter()
        .map(|t| {
            let tr = t.transform;
            let q = UnitQuaternion::from_quaternion(Quaternion::new(
                tr.rotation.w,
                tr.rotation.x,
                tr.rotation.y,
                tr.rotation.z,
            ));
            let ros = Isometry3::from_parts(
                Translation3::new(tr.translation.x, tr.translation.y, tr.translation.z),
                q,
            );
            let occ = if t.header.frame_id == world_frame {
                ros * rot.inverse()
            } else {
                rot * ros * rot.inverse()
            };
            let pose = fg_pose(&occ);
            fg::FrameTransform {
                timestamp: timestamp_from_ns(stamp_ns(t.header.stamp)),
                parent_frame_id: t.header.frame_id.clone(),
                child_frame_id: t.child_frame_id.clone(),
                translation: pose.position,
                rotation: pose.orientation,
            }
        })
        .collect()
}

fn time_of(time_ns: i64) -> Time {
    Time {
        sec: i32::try_from(time_ns.div_euclid(1_000_000_000)).unwrap_or(i32::MAX),
        nanosec: u32::try_from(time_ns.rem_euclid(1_000_000_000)).unwrap_or(0),
    }
}

/// Points in occ's frame as a PointCloud2 in ROS's (the inverse of [`point_cloud`]):
/// float32 x, y, z and intensity, 16 bytes a point, little-endian, one row.
pub fn ros_point_cloud(
    time_ns: i64,
    frame_id: &str,
    points_occ: &[[f32; 3]],
    intensity: Option<&[f32]>,
) -> PointCloud2 {
    let ros_from_occ = occ_from_ros().inverse();
    let mut data = Vec::with_capacity(points_occ.len() * 16);
    for (k, p) in points_occ.iter().enumerate() {
        let q =
            ros_from_occ * nalgebra::Point3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
        let i = intensity.and_then(|i| i.get(k)).copied().unwrap_or(0.0);
        for v in [q.x as f32, q.y as f32, q.z as f32, i] {
            data.extend_from_slice(&v.to_le_bytes());
        }
    }
    let field = |name: &str, offset: u32| PointField {
        name: name.to_string(),
        offset,
        datatype: 7,
        count: 1,
    };
    let n = u32::try_from(points_occ.len()).unwrap_or(u32::MAX);
    PointCloud2 {
        header: Header {
            stamp: time_of(time_ns),
            frame_id: frame_id.to_string(),
        },
        height: 1,
        width: n,
        fields: vec![
            field("x", 0),
            field("y", 4),
            field("z", 8),
            field("intensity", 12),
        ],
        is_bigendian: false,
        point_step: 16,
        row_step: n.saturating_mul(16),
        data,
        is_dense: false,
    }
}

/// An occ transform (`parent_from_child`, occ's frames) as ROS's (the inverse of
/// [`frame_transforms`]).
pub fn ros_transform(
    time_ns: i64,
    parent: &str,
    child: &str,
    parent_from_child: &Isometry3<f64>,
    world_frame: &str,
) -> TransformStamped {
    let rot = Isometry3::from_parts(Translation3::identity(), occ_from_ros());
    let ros = if parent == world_frame {
        parent_from_child * rot
    } else {
        rot.inverse() * parent_from_child * rot
    };
    let (v, q) = (ros.translation.vector, ros.rotation.coords);
    TransformStamped {
        header: Header {
            stamp: time_of(time_ns),
            frame_id: parent.to_string(),
        },
        child_frame_id: child.to_string(),
        transform: Transform {
            translation: Vec3 {
                x: v.x,
                y: v.y,
                z: v.z,
            },
            rotation: Quat {
                x: q.x,
                y: q.y,
                z: q.z,
                w: q.w,
            },
        },
    }
}
