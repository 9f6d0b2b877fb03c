//! Any bytes as one CDR message: a `sensor_msgs/msg/PointCloud2` turned into a Foxglove
//! cloud and decoded into points, and a `tf2_msgs/msg/TFMessage` turned into transforms.
//! Every outcome must be a value or an error, never a panic or an abort.

#![no_main]

use libfuzzer_sys::fuzz_target;
use occ_log::ros2::{self, PointCloud2, TfMessage};

fuzz_target!(|data: &[u8]| {
    if let Ok(cloud) = ros2::from_cdr::<PointCloud2>(data)
        && let Ok(fg) = ros2::point_cloud(&cloud)
    {
        let _ = occ_log::decode_points(&fg);
    }
    if let Ok(message) = ros2::from_cdr::<TfMessage>(data) {
        let _ = ros2::frame_transforms(&message, "world");
    }
});
