//! Any bytes as an MCAP log: open it (summary, framing, chunk indexes, transforms, boxes),
//! check it, read its metadata and iterate its sweeps (each decoded: Foxglove PointCloud or
//! ROS 2 PointCloud2). Every outcome must be a value or an error, never a panic or an abort.

#![no_main]

use std::path::Path;

use libfuzzer_sys::fuzz_target;
use occ_log::{LogReader, LogTopics, ReadOptions};

fuzz_target!(|data: &[u8]| {
    let topics = LogTopics::default();
    let name = Path::new("fuzz.mcap");
    if let Ok(reader) =
        LogReader::open_bytes_unchecked(name, data.to_vec(), &topics, ReadOptions::default())
    {
        let _ = reader.check_usable();
        let _ = reader.metadata();
        let _ = reader.tf_edges();
        let _ = reader.world_from_sensor(0);
        for item in reader.sweeps().take(64) {
            if let Ok(sweep) = item {
                let _ = sweep.points_sensor.len();
            }
        }
    }
});
