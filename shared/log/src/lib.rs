//! MCAP I/O with Foxglove protobuf schemas (DESIGN.md, "Data at the edges").
//!
//! SKELETON: the API below is the contract between the reader/writer and their users
//! (simulator, CLI, ingest). Implementations are being filled in.

use occ_geom::{ObjectBox, Pose};

/// Topic and frame names. The defaults are occ's conventions.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LogTopics {
    /// `foxglove.PointCloud` sweeps.
    pub points: String,
    /// `foxglove.FrameTransform` poses.
    pub tf: String,
    /// `foxglove.SceneUpdate` object boxes.
    pub boxes: String,
    /// The fixed world frame.
    pub world_frame: String,
    /// The LiDAR sensor frame.
    pub sensor_frame: String,
}

impl Default for LogTopics {
    fn default() -> Self {
        Self {
            points: "/lidar/points".into(),
            tf: "/tf".into(),
            boxes: "/annotations/cuboids".into(),
            world_frame: "world".into(),
            sensor_frame: "lidar".into(),
        }
    }
}

/// One LiDAR sweep as the reader yields it.
#[derive(Debug, Clone)]
pub struct Sweep {
    /// Index of this point-cloud message on its topic, from 0.
    pub index: u64,
    /// Sensor time of the sweep, nanoseconds (the PointCloud's timestamp).
    pub time_ns: i64,
    /// Finite points in the sensor frame, metres.
    pub points_sensor: Vec<[f32; 3]>,
    /// Per-point intensity when the cloud has an intensity field.
    pub intensity: Option<Vec<f32>>,
    /// Sensor pose at `time_ns`, interpolated and chained as needed.
    pub world_from_sensor: Pose,
    /// Object boxes in the world frame at (or nearest before) `time_ns`.
    pub boxes: Vec<ObjectBox>,
}
