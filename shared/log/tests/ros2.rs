//! ROS 2 bags (rosbag2 MCAP, CDR) written here with the mcap crate and the real message
//! definitions: `PointCloud2` in any layout (float32 or float64 xyz, an intensity or not,
//! little- or big-endian, padding), `TFMessage` on `/tf` and `/tf_static`, ROS frames (x
//! forward, y left) turned into occ's (x right, y forward) once; and clouds the reader
//! cannot read, with an error naming the field.

#![allow(clippy::unwrap_used, clippy::expect_used)] // test helpers outside #[test] functions

use std::collections::BTreeMap;
use std::io::Cursor;

use occ_log::ros2::{
    Header, PointCloud2, PointField, Quat, TfMessage, Time, Transform, TransformStamped, Vec3,
    to_cdr,
};
use occ_log::{LogReader, LogTopics};

fn stamp(t_ns: u64) -> Time {
    Time {
        sec: (t_ns / 1_000_000_000) as i32,
        nanosec: (t_ns % 1_000_000_000) as u32,
    }
}

fn transform(
    parent: &str,
    child: &str,
    t_ns: u64,
    xyz: [f64; 3],
    yaw_rad: f64,
) -> TransformStamped {
    let (s, c) = (yaw_rad / 2.0).sin_cos();
    TransformStamped {
        header: Header {
            stamp: stamp(t_ns),
            frame_id: parent.into(),
        },
        child_frame_id: child.into(),
        transform: Transform {
            translation: Vec3 {
                x: xyz[0],
                y: xyz[1],
                z: xyz[2],
            },
            rotation: Quat {
                x: 0.0,
                y: 0.0,
                z: s,
                w: c,
            },
        },
    }
}

/// How the test cloud lays its points out.
#[derive(Clone, Copy)]
struct Layout {
    float64: bool,
    intensity: bool,
    big_endian: bool,
}

/// float32 xyz, no intensity, little-endian.
const PLAIN: Layout = Layout {
    float64: false,
    intensity: false,
    big_endian: false,
};

/// Points (ROS frame: x forward, y left) as a PointCloud2 with `layout`, 4 bytes of padding
/// after each point.
fn cloud(t_ns: u64, points: &[[f64; 3]], layout: Layout) -> PointCloud2 {
    let size = if layout.float64 { 8 } else { 4 };
    let datatype = if layout.float64 { 8 } else { 7 };
    let mut fields: Vec<PointField> = ["x", "y", "z"]
        .iter()
        .enumerate()
        .map(|(k, n)| PointField {
            name: (*n).into(),
            offset: (k * size) as u32,
            datatype,
            count: 1,
        })
        .collect();
    if layout.intensity {
        fields.push(PointField {
            name: "intensity".into(),
            offset: (3 * size) as u32,
            datatype: 4, // UINT16
            count: 1,
        });
    }
    let point_step = 3 * size + 2 + 4;
    let mut data = Vec::new();
    for (k, p) in points.iter().enumerate() {
        for v in p {
            let bytes = if layout.float64 {
                if layout.big_endian {
                    v.to_be_bytes().to_vec()
                } else {
                    v.to_le_bytes().to_vec()
                }
            } else {
                let v = *v as f32;
                if layout.big_endian {
                    v.to_be_bytes().to_vec()
                } else {
                    v.to_le_bytes().to_vec()
                }
            };
            data.extend(bytes);
        }
        let i = 100 + k as u16;
        data.extend(if layout.big_endian {
            i.to_be_bytes()
        } else {
            i.to_le_bytes()
        });
        data.extend([0u8; 4]);
    }
    PointCloud2 {
        header: Header {
            stamp: stamp(t_ns),
            frame_id: "velodyne".into(),
        },
        height: 1,
        width: points.len() as u32,
        fields,
        is_bigendian: layout.big_endian,
        point_step: point_step as u32,
        row_step: (point_step * points.len()) as u32,
        data,
        is_dense: true,
    }
}

/// A bag: `/tf_static` base_link -> velodyne (1.7 m up, 0.5 m ahead), `/tf` map ->
/// base_link at 0 and 1 s (driving 2 m along ROS x with a yaw of 0.3 rad), and two
/// clouds at 0.5 s.
fn bag(clouds: &[PointCloud2]) -> Vec<u8> {
    let mut w = mcap::WriteOptions::new()
        .create(Cursor::new(Vec::new()))
        .unwrap();
    let pc_schema = w
        .add_schema(
            "sensor_msgs/msg/PointCloud2",
            "ros2msg",
            occ_log::ros2::POINT_CLOUD2_DEFINITION.as_bytes(),
        )
        .unwrap();
    let tf_schema = w
        .add_schema(
            "tf2_msgs/msg/TFMessage",
            "ros2msg",
            occ_log::ros2::TF_MESSAGE_DEFINITION.as_bytes(),
        )
        .unwrap();
    let no_meta = BTreeMap::new();
    let pc = w
        .add_channel(pc_schema, "/points", "cdr", &no_meta)
        .unwrap();
    let tf = w.add_channel(tf_schema, "/tf", "cdr", &no_meta).unwrap();
    let tf_static = w
        .add_channel(tf_schema, "/tf_static", "cdr", &no_meta)
        .unwrap();
    let header = |channel_id, t: u64| mcap::records::MessageHeader {
        channel_id,
        sequence: 0,
        log_time: t,
        publish_time: t,
    };
    let t0 = 1_700_000_000_000_000_000u64;
    let static_tf = TfMessage {
        transforms: vec![transform("base_link", "velodyne", t0, [0.5, 0.0, 1.7], 0.0)],
    };
    w.write_to_known_channel(&header(tf_static, t0), &to_cdr(&static_tf).unwrap())
        .unwrap();
    for (k, x) in [(0u64, 0.0), (1, 2.0)] {
        let t = t0 + k * 1_000_000_000;
        let m = TfMessage {
            transforms: vec![transform("map", "base_link", t, [x, 0.0, 0.0], 0.3)],
        };
        w.write_to_known_channel(&header(tf, t), &to_cdr(&m).unwrap())
            .unwrap();
    }
    for (k, c) in clouds.iter().enumerate() {
        let t = t0 + 500_000_000 + k as u64 * 100_000_000;
        let mut c = c.clone();
        c.header.stamp = stamp(t);
        w.write_to_known_channel(&header(pc, t), &to_cdr(&c).unwrap())
            .unwrap();
    }
    w.finish().unwrap();
    w.into_inner().into_inner()
}

fn topics() -> LogTopics {
    LogTopics {
        points: "/points".into(),
        world_frame: "map".into(),
        sensor_frame: "velodyne".into(),
        ..LogTopics::default()
    }
}

fn open(bytes: &[u8]) -> (tempfile::TempDir, LogReader) {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("bag.mcap");
    std::fs::write(&path, bytes).unwrap();
    let reader = LogReader::open(&path, &topics()).unwrap();
    (dir, reader)
}

/// 10 m ahead, 2 m to the left, 1 m up, in ROS's sensor frame.
const AHEAD_LEFT: [f64; 3] = [10.0, 2.0, 1.0];

#[test]
fn every_layout_reads_the_same_points_in_occs_frame() {
    let mut seen = Vec::new();
    for float64 in [false, true] {
        for intensity in [false, true] {
            for big_endian in [false, true] {
                let layout = Layout {
                    float64,
                    intensity,
                    big_endian,
                };
                let c = cloud(0, &[AHEAD_LEFT, [-3.0, -4.0, -1.7]], layout);
                let (_dir, r) = open(&bag(&[c]));
                let sweeps: Vec<_> = r.sweeps().map(Result::unwrap).collect();
                assert_eq!(sweeps.len(), 1);
                let s = &sweeps[0];
                // occ: x right (= -y_ros), y forward (= x_ros), z up
                let p = s.points_sensor[0];
                assert!(
                    (p[0] + 2.0).abs() < 1e-5
                        && (p[1] - 10.0).abs() < 1e-5
                        && (p[2] - 1.0).abs() < 1e-5,
                    "{p:?}"
                );
                let q = s.points_sensor[1];
                assert!(
                    (q[0] - 4.0).abs() < 1e-5 && (q[1] + 3.0).abs() < 1e-5,
                    "{q:?}"
                );
                match &s.intensity {
                    Some(i) if intensity => assert_eq!(i, &vec![100.0, 101.0]),
                    Some(i) => assert_eq!(i, &vec![0.0, 0.0]),
                    None => {}
                }
                seen.push(p);
            }
        }
    }
    assert_eq!(seen.len(), 8);
}

#[test]
fn poses_chain_tf_static_and_tf_and_keep_heights() {
    let c = cloud(0, &[AHEAD_LEFT], PLAIN);
    let (_dir, r) = open(&bag(&[c]));
    let s = r.sweeps().next().unwrap().unwrap();
    let world_from_sensor = s.world_from_sensor;
    // at 0.5 s base_link is 1 m along map x, yawed 0.3 rad; the sensor 0.5 m ahead of it
    let t = world_from_sensor.translation.vector;
    assert!((t.x - (1.0 + 0.5 * 0.3f64.cos())).abs() < 1e-6, "{t:?}");
    assert!((t.y - 0.5 * 0.3f64.sin()).abs() < 1e-6, "{t:?}");
    assert!((t.z - 1.7).abs() < 1e-9, "{t:?}");
    // occ's forward axis (y) is the vehicle's heading in the map (0.3 rad)
    let forward = world_from_sensor.rotation * nalgebra::Vector3::y();
    assert!(
        (forward.y.atan2(forward.x) - 0.3).abs() < 1e-9,
        "{forward:?}"
    );
    // the point 10 m ahead and 2 m left of the sensor lands where ROS puts it in the map
    let p = s.points_sensor[0];
    let world = world_from_sensor
        * nalgebra::Point3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
    let (sn, cs) = 0.3f64.sin_cos();
    let (ax, ay) = (10.0 + 0.5, 2.0);
    let want = [1.0 + cs * ax - sn * ay, sn * ax + cs * ay, 1.7 + 1.0];
    assert!(
        (world.x - want[0]).abs() < 1e-4
            && (world.y - want[1]).abs() < 1e-4
            && (world.z - want[2]).abs() < 1e-4,
        "{world:?} vs {want:?}"
    );
    // the sensor's height above base_link survives the rotation
    let base = r.world_from_frame("base_link", s.time_ns).unwrap();
    assert!(((base.inverse() * world_from_sensor).translation.vector.z - 1.7).abs() < 1e-9);
}

#[test]
fn a_cloud_without_z_or_with_an_integer_x_is_skipped_and_counted() {
    let good = cloud(0, &[AHEAD_LEFT], PLAIN);
    let mut no_z = good.clone();
    no_z.fields.retain(|f| f.name != "z");
    let mut int_x = good.clone();
    int_x.fields[0].datatype = 5;
    let mut short = good.clone();
    short.data.truncate(5);
    let (_dir, r) = open(&bag(&[no_z, int_x, short, good]));
    let sweeps: Vec<_> = r.sweeps().map(Result::unwrap).collect();
    assert_eq!(sweeps.len(), 1, "only the good cloud is a sweep");
    let skips = r.skips();
    assert_eq!(skips.clouds_malformed, 3, "{skips:?}");
}

#[test]
fn empty_and_oversized_layouts_are_harmless() {
    let good = cloud(0, &[AHEAD_LEFT], PLAIN);
    // no rows: no points, however wide, and no loop over four billion rows either
    let mut flat = good.clone();
    flat.height = 0;
    assert!(occ_log::ros2::point_cloud(&flat).unwrap().data.is_empty());
    let mut tall = good.clone();
    tall.width = 0;
    tall.height = u32::MAX;
    assert!(occ_log::ros2::point_cloud(&tall).unwrap().data.is_empty());
    // more points than the data holds
    let mut wide = good;
    wide.width = u32::MAX;
    wide.row_step = u32::MAX;
    assert!(occ_log::ros2::point_cloud(&wide).is_err());
}

#[test]
fn the_field_at_fault_is_named() {
    let good = cloud(0, &[AHEAD_LEFT], PLAIN);
    let mut no_z = good.clone();
    no_z.fields.retain(|f| f.name != "z");
    let err = occ_log::ros2::point_cloud(&no_z).unwrap_err();
    assert!(err.contains("no field \"z\""), "{err}");
    let mut int_x = good.clone();
    int_x.fields[0].datatype = 5;
    let err = occ_log::ros2::point_cloud(&int_x).unwrap_err();
    assert!(err.contains("field \"x\" has datatype 5"), "{err}");
    let mut short = good;
    short.data.truncate(5);
    let err = occ_log::ros2::point_cloud(&short).unwrap_err();
    assert!(err.contains("does not fit"), "{err}");
}
