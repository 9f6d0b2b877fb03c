//! MCAP I/O with Foxglove protobuf schemas (DESIGN.md, "Data at the edges").
//!
//! [`LogWriter`] writes occ logs (`foxglove.PointCloud` sweeps, `foxglove.FrameTransform`
//! poses, `foxglove.SceneUpdate` boxes, any other Foxglove message through
//! [`LogWriter::write_message`]). [`LogReader`] reads them back as [`Sweep`]s with
//! interpolated, chained poses and world-frame boxes, seeks by time through the MCAP
//! index, and counts bad input as it skips it ([`SkipCounts`]); [`inspect`] summarises
//! a log in a [`LogReport`].

mod cloud;
mod convert;
mod error;
mod inspect;
mod reader;
pub mod ros2;
pub mod scan;
mod tf;
mod writer;

use occ_geom::{ObjectBox, Pose};

pub use error::LogError;
pub use inspect::{LogReport, PointsStats, inspect};
pub use reader::{LogReader, MetadataRecord, ReadOptions, SkipCounts, Sweeps, TopicInfo};
pub use writer::{LogFormat, LogWriter};

/// Decodes one `foxglove.PointCloud` as the reader decodes a sweep: its finite points in
/// the cloud's `frame_id`, or why it cannot be read (the fuzz target `ros2_messages` of
/// `fuzz/` decodes every PointCloud2 it accepts through this).
pub fn decode_points(cloud: &foxglove::messages::PointCloud) -> Result<Vec<[f32; 3]>, String> {
    cloud::decode_cloud(cloud)
        .map(|d| d.points)
        .map_err(|fault| format!("{fault:?}"))
}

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
