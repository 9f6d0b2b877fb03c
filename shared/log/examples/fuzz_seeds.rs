//! Writes the seed inputs of the coverage-guided fuzz targets in `fuzz/` (fuzz/README.md):
//! a small occ log (Foxglove schemas, poses, boxes, metadata) and the same sweeps as a ROS 2
//! bag, each zstd-compressed and plain (uncompressed, no CRCs), into `DIR/log_reader/`, and single CDR messages (a PointCloud2 in
//! two layouts, a TFMessage) into `DIR/ros2_messages/`.
//!
//! `cargo run -p occ-log --example fuzz_seeds -- fuzz/seeds`

use std::collections::BTreeMap;
use std::io::Cursor;
use std::path::PathBuf;

use anyhow::Context;
use nalgebra::Vector3;
use occ_geom::{ObjectBox, pose_from_xyz_yaw};
use occ_log::ros2::{
    Header, PointCloud2, PointField, Quat, TfMessage, Time, Transform, TransformStamped, Vec3,
    to_cdr,
};
use occ_log::{LogFormat, LogTopics, LogWriter};

const MS: i64 = 1_000_000;

fn log(format: LogFormat, plain: bool) -> anyhow::Result<Vec<u8>> {
    let out = Cursor::new(Vec::new());
    let topics = LogTopics::default();
    let log = if plain {
        LogWriter::new_plain(out, &topics)?
    } else {
        LogWriter::new(out, &topics)?
    };
    let mut log = log.with_format(format);
    let entries = BTreeMap::from([("purpose".to_string(), "fuzz seed".to_string())]);
    log.write_metadata("occ.seed", &entries)?;
    for j in 0..4i64 {
        let t = 100 * MS * j;
        log.write_transform(
            t,
            "world",
            "lidar",
            &pose_from_xyz_yaw(j as f64, 0.0, 1.8, 0.1),
        )?;
        let pts: Vec<[f32; 3]> = (0..64)
            .map(|i| [i as f32 * 0.1, (j + i) as f32 * 0.05, 0.5 - 0.01 * i as f32])
            .collect();
        let intensity: Vec<f32> = (0..64).map(|i| i as f32).collect();
        log.write_points(t, "lidar", &pts, Some(&intensity))?;
        let car = ObjectBox {
            id: "car-7".into(),
            label: "car".into(),
            frame_from_box: pose_from_xyz_yaw(5.0 + j as f64, 2.0, 0.8, 0.2),
            size_m: Vector3::new(4.0, 1.9, 1.6),
        };
        log.write_boxes(t, "world", &[car])?;
    }
    Ok(log.finish()?.into_inner())
}

fn field(name: &str, offset: u32, datatype: u8) -> PointField {
    PointField {
        name: name.into(),
        offset,
        datatype,
        count: 1,
    }
}

fn cloud(float64: bool, big_endian: bool) -> anyhow::Result<Vec<u8>> {
    let (size, datatype) = if float64 { (8, 8) } else { (4, 7) };
    let step = 3 * size + 4;
    let mut data = Vec::new();
    for i in 0..8u32 {
        for v in [i as f64, 0.5 * i as f64, -1.0] {
            let bytes = match (float64, big_endian) {
                (true, true) => v.to_be_bytes().to_vec(),
                (true, false) => v.to_le_bytes().to_vec(),
                (false, true) => (v as f32).to_be_bytes().to_vec(),
                (false, false) => (v as f32).to_le_bytes().to_vec(),
            };
            data.extend(bytes);
        }
        data.extend(if big_endian {
            i.to_be_bytes()
        } else {
            i.to_le_bytes()
        });
    }
    let message = PointCloud2 {
        header: Header {
            stamp: Time { sec: 1, nanosec: 5 },
            frame_id: "lidar".into(),
        },
        height: 1,
        width: 8,
        fields: vec![
            field("x", 0, datatype),
            field("y", size, datatype),
            field("z", 2 * size, datatype),
            field("intensity", 3 * size, 6),
        ],
        is_bigendian: big_endian,
        point_step: step,
        row_step: 8 * step,
        data,
        is_dense: true,
    };
    to_cdr(&message).map_err(anyhow::Error::msg)
}

fn tf() -> anyhow::Result<Vec<u8>> {
    let message = TfMessage {
        transforms: vec![TransformStamped {
            header: Header {
                stamp: Time { sec: 2, nanosec: 0 },
                frame_id: "world".into(),
            },
            child_frame_id: "lidar".into(),
            transform: Transform {
                translation: Vec3 {
                    x: 1.0,
                    y: 2.0,
                    z: 1.8,
                },
                rotation: Quat {
                    x: 0.0,
                    y: 0.0,
                    z: 0.0,
                    w: 1.0,
                },
            },
        }],
    };
    to_cdr(&message).map_err(anyhow::Error::msg)
}

fn main() -> anyhow::Result<()> {
    let dir = PathBuf::from(
        std::env::args()
            .nth(1)
            .context("usage: fuzz_seeds DIR (for example fuzz/seeds)")?,
    );
    let write = |sub: &str, name: &str, bytes: Vec<u8>| -> anyhow::Result<()> {
        let d = dir.join(sub);
        std::fs::create_dir_all(&d).with_context(|| format!("creating {}", d.display()))?;
        let path = d.join(name);
        std::fs::write(&path, bytes).with_context(|| format!("writing {}", path.display()))
    };
    write(
        "log_reader",
        "foxglove.mcap",
        log(LogFormat::Foxglove, false)?,
    )?;
    write("log_reader", "ros2.mcap", log(LogFormat::Ros2, false)?)?;
    write(
        "log_reader",
        "foxglove_plain.mcap",
        log(LogFormat::Foxglove, true)?,
    )?;
    write("log_reader", "ros2_plain.mcap", log(LogFormat::Ros2, true)?)?;
    write("ros2_messages", "cloud_f32_le.cdr", cloud(false, false)?)?;
    write("ros2_messages", "cloud_f64_be.cdr", cloud(true, true)?)?;
    write("ros2_messages", "tf.cdr", tf()?)?;
    Ok(())
}
