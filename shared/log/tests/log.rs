//! Round trips, decoding of foreign layouts, bad input, determinism and seeking.

// Test helpers outside #[test] functions unwrap too; a failure is a test failure.
#![allow(clippy::unwrap_used)]

use std::collections::BTreeMap;
use std::io::Cursor;
use std::path::{Path, PathBuf};

use foxglove::Encode;
use foxglove::messages as fg;
use foxglove::messages::packed_element_field::NumericType;
use nalgebra::{Point3, Vector3};
use occ_geom::{ObjectBox, Pose, pose_from_xyz_yaw, yaw_of};
use occ_log::{LogError, LogReader, LogTopics, LogWriter, Sweep, inspect};

const MS: i64 = 1_000_000;

/// world -> base_link at 50 Hz, starting at 3 ms (not aligned with sweeps).
fn tf_time(k: i64) -> i64 {
    3 * MS + 20 * MS * k
}
const TF_SAMPLES: i64 = 61; // 3 ms .. 1203 ms

fn base_sample(k: i64) -> (f64, f64, f64, f64) {
    let t = tf_time(k) as f64 * 1e-9;
    (2.0 * t, 0.5 * t * t, 0.1 * t, 0.3 * t - 0.2)
}

fn base_link_from_lidar() -> Pose {
    pose_from_xyz_yaw(0.5, 1.0, 1.8, 0.1)
}

/// The analytic interpolation of the 50 Hz samples, chained with the static edge.
fn expected_world_from_lidar(t_ns: i64) -> Pose {
    let k = (t_ns - 3 * MS).div_euclid(20 * MS);
    let alpha = (t_ns - tf_time(k)) as f64 / (20 * MS) as f64;
    let (a, b) = (base_sample(k), base_sample(k + 1));
    let lerp = |x: f64, y: f64| x + (y - x) * alpha;
    let world_from_base = pose_from_xyz_yaw(
        lerp(a.0, b.0),
        lerp(a.1, b.1),
        lerp(a.2, b.2),
        lerp(a.3, b.3),
    );
    world_from_base * base_link_from_lidar()
}

fn sweep_time(j: i64) -> i64 {
    100 * MS * (j + 1) + 7 * MS
}

fn cloud(j: i64, n: usize) -> Vec<[f32; 3]> {
    (0..n)
        .map(|i| {
            let a = (i as f32) * 0.37 + j as f32;
            [a.sin() * 20.0, a.cos() * 30.0, (i % 7) as f32 * 0.3 - 1.0]
        })
        .collect()
}

fn boxes(j: i64) -> Vec<ObjectBox> {
    vec![
        ObjectBox {
            id: "car-1".into(),
            label: "car".into(),
            frame_from_box: pose_from_xyz_yaw(10.0 + j as f64, 5.0, 0.8, 0.4),
            size_m: Vector3::new(1.9, 4.5, 1.6),
        },
        ObjectBox {
            id: format!("ped-{}", j % 2),
            label: "pedestrian".into(),
            frame_from_box: pose_from_xyz_yaw(-3.0, 2.0 * j as f64, 0.9, -1.0),
            size_m: Vector3::new(0.6, 0.6, 1.8),
        },
    ]
}

/// A complete log: tf (dynamic + static), `sweeps` clouds of `n` points (intensity on
/// even sweeps), boxes at each sweep, metadata.
fn write_standard<W: std::io::Write + std::io::Seek>(w: W, sweeps: i64, n: usize) -> W {
    let mut log = LogWriter::new(w, &LogTopics::default()).unwrap();
    fill_standard(&mut log, sweeps, n);
    log.finish().unwrap()
}

fn fill_standard<W: std::io::Write + std::io::Seek>(log: &mut LogWriter<W>, sweeps: i64, n: usize) {
    log.write_transform(0, "base_link", "lidar", &base_link_from_lidar())
        .unwrap();
    let mut meta = BTreeMap::new();
    meta.insert("scene".to_string(), "test".to_string());
    log.write_metadata("occ", &meta).unwrap();
    let mut k = 0;
    for j in 0..sweeps {
        let t = sweep_time(j);
        while k < TF_SAMPLES && tf_time(k) <= t + 30 * MS {
            let (x, y, z, yaw) = base_sample(k);
            log.write_transform(
                tf_time(k),
                "world",
                "base_link",
                &pose_from_xyz_yaw(x, y, z, yaw),
            )
            .unwrap();
            k += 1;
        }
        let pts = cloud(j, n);
        let inten: Vec<f32> = (0..n).map(|i| i as f32 * 0.5).collect();
        let intensity = (j % 2 == 0).then_some(inten.as_slice());
        log.write_points(t, "lidar", &pts, intensity).unwrap();
        log.write_boxes(t, "world", &boxes(j)).unwrap();
    }
    while k < TF_SAMPLES {
        let (x, y, z, yaw) = base_sample(k);
        log.write_transform(
            tf_time(k),
            "world",
            "base_link",
            &pose_from_xyz_yaw(x, y, z, yaw),
        )
        .unwrap();
        k += 1;
    }
}

fn write_file(dir: &Path, name: &str, bytes: &[u8]) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, bytes).unwrap();
    p
}

fn standard_bytes(sweeps: i64, n: usize) -> Vec<u8> {
    write_standard(Cursor::new(Vec::new()), sweeps, n).into_inner()
}

fn assert_pose_near(a: &Pose, b: &Pose, tol: f64) {
    assert!(
        (a.translation.vector - b.translation.vector).norm() < tol,
        "translation {} vs {}",
        a.translation.vector,
        b.translation.vector
    );
    assert!(a.rotation.angle_to(&b.rotation) < tol, "rotation differs");
}

fn all_sweeps(r: &LogReader) -> Vec<Sweep> {
    r.sweeps().collect::<Result<Vec<_>, _>>().unwrap()
}

#[test]
fn round_trip_points_poses_boxes() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("log.mcap");
    let mut log = LogWriter::create(&path, &LogTopics::default()).unwrap();
    fill_standard(&mut log, 10, 500);
    log.finish().unwrap();
    assert_eq!(std::fs::read(&path).unwrap(), standard_bytes(10, 500));

    let r = LogReader::open(&path, &LogTopics::default()).unwrap();
    let sweeps = all_sweeps(&r);
    assert_eq!(sweeps.len(), 10);
    for (j, s) in sweeps.iter().enumerate() {
        let j = j as i64;
        assert_eq!(s.index, j as u64);
        assert_eq!(s.time_ns, sweep_time(j));
        assert_eq!(s.points_sensor, cloud(j, 500));
        match &s.intensity {
            Some(i) => {
                assert_eq!(j % 2, 0);
                assert_eq!(i.len(), 500);
                assert_eq!(i[3], 1.5);
            }
            None => assert_eq!(j % 2, 1),
        }
        assert_pose_near(
            &s.world_from_sensor,
            &expected_world_from_lidar(s.time_ns),
            1e-9,
        );
        let want = boxes(j);
        assert_eq!(s.boxes.len(), want.len());
        for (got, want) in s.boxes.iter().zip(&want) {
            assert_eq!(got.id, want.id);
            assert_eq!(got.label, want.label);
            assert_eq!(got.size_m, want.size_m);
            assert_pose_near(&got.frame_from_box, &want.frame_from_box, 1e-12);
        }
    }
    assert_eq!(r.skips(), Default::default());
    let meta = r.metadata().unwrap();
    assert_eq!(meta.len(), 1);
    assert_eq!(meta[0].0, "occ");
    assert_eq!(meta[0].1.get("scene").map(String::as_str), Some("test"));
    // Poses are also available directly; a time outside coverage (+50 ms clamp) is none.
    assert!(r.world_from_sensor(1203 * MS + 49 * MS).is_some());
    assert!(r.world_from_sensor(1203 * MS + 51 * MS).is_none());
    let yaw = yaw_of(&r.world_from_sensor(3 * MS).unwrap());
    assert!((yaw - (0.3 * 0.003 - 0.2 + 0.1)).abs() < 1e-9);
}

#[test]
fn writing_is_deterministic() {
    assert_eq!(standard_bytes(5, 300), standard_bytes(5, 300));
}

#[test]
fn negative_times_are_refused() {
    let mut log = LogWriter::new(Cursor::new(Vec::new()), &LogTopics::default()).unwrap();
    let e = log
        .write_points(-1, "lidar", &[[0.0; 3]], None)
        .unwrap_err();
    assert!(
        matches!(e, LogError::NegativeTime { time_ns: -1, .. }),
        "{e}"
    );
    let e = log
        .write_transform(-5, "world", "lidar", &Pose::identity())
        .unwrap_err();
    assert!(matches!(e, LogError::NegativeTime { .. }));
    let e = log
        .write_points(0, "lidar", &[[0.0; 3]], Some(&[1.0, 2.0]))
        .unwrap_err();
    assert!(matches!(e, LogError::InvalidInput { .. }), "{e}");
}

/// A log with the standard tf and hand-made clouds.
fn log_with_clouds(
    dir: &Path,
    name: &str,
    f: impl FnOnce(&mut LogWriter<Cursor<Vec<u8>>>),
) -> PathBuf {
    let mut log = LogWriter::new(Cursor::new(Vec::new()), &LogTopics::default()).unwrap();
    log.write_transform(0, "base_link", "lidar", &base_link_from_lidar())
        .unwrap();
    for k in 0..TF_SAMPLES {
        let (x, y, z, yaw) = base_sample(k);
        log.write_transform(
            tf_time(k),
            "world",
            "base_link",
            &pose_from_xyz_yaw(x, y, z, yaw),
        )
        .unwrap();
    }
    f(&mut log);
    let bytes = log.finish().unwrap().into_inner();
    write_file(dir, name, &bytes)
}

fn field(name: &str, offset: u32, kind: NumericType) -> fg::PackedElementField {
    fg::PackedElementField {
        name: name.into(),
        offset,
        r#type: kind as i32,
    }
}

fn raw_cloud(
    t_ns: i64,
    frame: &str,
    stride: u32,
    fields: Vec<fg::PackedElementField>,
    data: Vec<u8>,
    pose: Option<Pose>,
) -> fg::PointCloud {
    fg::PointCloud {
        timestamp: Some(fg::Timestamp::new(
            (t_ns / 1_000_000_000) as u32,
            (t_ns % 1_000_000_000) as u32,
        )),
        frame_id: frame.into(),
        pose: pose.map(|p| {
            let q = p.rotation.quaternion();
            fg::Pose {
                position: Some(fg::Vector3 {
                    x: p.translation.x,
                    y: p.translation.y,
                    z: p.translation.z,
                }),
                orientation: Some(fg::Quaternion {
                    x: q.i,
                    y: q.j,
                    z: q.k,
                    w: q.w,
                }),
            }
        }),
        point_stride: stride,
        fields,
        data: data.into(),
    }
}

#[test]
fn foreign_field_order_stride_and_pose() {
    let dir = tempfile::tempdir().unwrap();
    let pts = cloud(0, 50);
    // Layout (stride 20): intensity u16 @0, pad, z f32 @4, x f32 @8, y f32 @12, pad 4.
    let mut data = Vec::new();
    for (i, p) in pts.iter().enumerate() {
        data.extend_from_slice(&(i as u16 * 3).to_le_bytes());
        data.extend_from_slice(&[0xAB, 0xCD]);
        data.extend_from_slice(&p[2].to_le_bytes());
        data.extend_from_slice(&p[0].to_le_bytes());
        data.extend_from_slice(&p[1].to_le_bytes());
        data.extend_from_slice(&[0xEE; 4]);
    }
    let fields = vec![
        field("intensity", 0, NumericType::Uint16),
        field("z", 4, NumericType::Float32),
        field("x", 8, NumericType::Float32),
        field("y", 12, NumericType::Float32),
    ];
    let cloud_pose = pose_from_xyz_yaw(1.0, 2.0, 3.0, 0.5);
    let path = log_with_clouds(dir.path(), "foreign.mcap", |log| {
        let c = raw_cloud(
            sweep_time(0),
            "lidar",
            20,
            fields.clone(),
            data.clone(),
            None,
        );
        log.write_message("/lidar/points", sweep_time(0), &c)
            .unwrap();
        let c = raw_cloud(
            sweep_time(1),
            "lidar",
            20,
            fields.clone(),
            data.clone(),
            Some(cloud_pose),
        );
        log.write_message("/lidar/points", sweep_time(1), &c)
            .unwrap();
    });
    let r = LogReader::open(&path, &LogTopics::default()).unwrap();
    let sweeps = all_sweeps(&r);
    assert_eq!(sweeps.len(), 2);
    assert_eq!(sweeps[0].points_sensor, pts);
    let inten = sweeps[0].intensity.as_ref().unwrap();
    assert_eq!(inten[7], 21.0);
    // The cloud pose brings points into frame_id.
    for (got, p) in sweeps[1].points_sensor.iter().zip(&pts) {
        let want = cloud_pose * Point3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
        assert!((f64::from(got[0]) - want.x).abs() < 1e-4);
        assert!((f64::from(got[1]) - want.y).abs() < 1e-4);
        assert!((f64::from(got[2]) - want.z).abs() < 1e-4);
    }
}

#[test]
fn cloud_in_another_frame_is_brought_into_the_sensor_frame() {
    let dir = tempfile::tempdir().unwrap();
    let path = log_with_clouds(dir.path(), "frame.mcap", |log| {
        log.write_points(sweep_time(0), "base_link", &[[1.0, 2.0, 3.0]], None)
            .unwrap();
    });
    let r = LogReader::open(&path, &LogTopics::default()).unwrap();
    let s = all_sweeps(&r).remove(0);
    let want = base_link_from_lidar().inverse() * Point3::new(1.0, 2.0, 3.0);
    let got = s.points_sensor[0];
    assert!((f64::from(got[0]) - want.x).abs() < 1e-5);
    assert!((f64::from(got[1]) - want.y).abs() < 1e-5);
    assert!((f64::from(got[2]) - want.z).abs() < 1e-5);
    assert_pose_near(
        &s.world_from_sensor,
        &expected_world_from_lidar(s.time_ns),
        1e-9,
    );
}

#[test]
fn truncated_file_is_one_corrupt_error() {
    let dir = tempfile::tempdir().unwrap();
    let bytes = standard_bytes(5, 200);
    let path = write_file(dir.path(), "cut.mcap", &bytes[..bytes.len() / 2]);
    let e = LogReader::open(&path, &LogTopics::default()).unwrap_err();
    assert!(matches!(e, LogError::Corrupt { .. }), "{e}");
    assert!(e.to_string().contains("cut.mcap"), "{e}");
    let e = inspect(&path, &LogTopics::default()).unwrap_err();
    assert!(matches!(e, LogError::Corrupt { .. }), "{e}");
}

#[test]
fn corrupt_chunk_stops_iteration_with_one_error() {
    let dir = tempfile::tempdir().unwrap();
    // Large sweeps so there are several chunks; damage the middle of the data section.
    let mut bytes = standard_bytes(12, 20_000);
    let mid = bytes.len() / 2;
    for b in &mut bytes[mid..mid + 64] {
        *b ^= 0x5A;
    }
    let path = write_file(dir.path(), "damaged.mcap", &bytes);
    match LogReader::open(&path, &LogTopics::default()) {
        Err(e) => assert!(matches!(e, LogError::Corrupt { .. }), "{e}"),
        Ok(r) => {
            let items: Vec<_> = r.sweeps().collect();
            let errors = items.iter().filter(|i| i.is_err()).count();
            assert_eq!(errors, 1, "exactly one error");
            assert!(
                items.last().unwrap().is_err(),
                "the error ends the iteration"
            );
        }
    }
}

#[test]
fn garbage_is_not_mcap() {
    let dir = tempfile::tempdir().unwrap();
    let path = write_file(
        dir.path(),
        "junk.mcap",
        b"this is not an mcap file at all, just text",
    );
    let e = LogReader::open(&path, &LogTopics::default()).unwrap_err();
    assert!(matches!(e, LogError::NotMcap { .. }), "{e}");
    let empty = write_file(dir.path(), "empty.mcap", b"");
    let e = LogReader::open(&empty, &LogTopics::default()).unwrap_err();
    assert!(matches!(e, LogError::NotMcap { .. }), "{e}");
    let e = LogReader::open(&dir.path().join("missing.mcap"), &LogTopics::default()).unwrap_err();
    assert!(matches!(e, LogError::Io { .. }), "{e}");
}

#[test]
fn log_without_clouds() {
    let dir = tempfile::tempdir().unwrap();
    let path = log_with_clouds(dir.path(), "noclouds.mcap", |_| {});
    let e = LogReader::open(&path, &LogTopics::default()).unwrap_err();
    assert!(matches!(e, LogError::NoPointClouds { .. }), "{e}");
    let msg = e.to_string();
    assert!(
        msg.contains("has no foxglove.PointCloud messages on /lidar/points"),
        "{msg}"
    );
    assert!(msg.contains("/tf (foxglove.FrameTransform, 62)"), "{msg}");
    let report = inspect(&path, &LogTopics::default()).unwrap();
    assert!(matches!(
        report.check_usable(),
        Err(LogError::NoPointClouds { .. })
    ));
}

#[test]
fn log_without_poses() {
    let dir = tempfile::tempdir().unwrap();
    let mut log = LogWriter::new(Cursor::new(Vec::new()), &LogTopics::default()).unwrap();
    log.write_points(sweep_time(0), "lidar", &cloud(0, 10), None)
        .unwrap();
    // An unrelated edge: no chain world -> lidar.
    log.write_transform(0, "map", "odom", &Pose::identity())
        .unwrap();
    let path = write_file(
        dir.path(),
        "noposes.mcap",
        &log.finish().unwrap().into_inner(),
    );
    let e = LogReader::open(&path, &LogTopics::default()).unwrap_err();
    assert!(matches!(e, LogError::NoPoses { .. }), "{e}");
    assert!(e.to_string().contains("map -> odom (1)"), "{e}");
    let report = inspect(&path, &LogTopics::default()).unwrap();
    assert!(matches!(
        report.check_usable(),
        Err(LogError::NoPoses { .. })
    ));
    assert_eq!(report.pose_coverage, 0.0);
}

#[test]
fn wrong_schema_on_points_topic() {
    let dir = tempfile::tempdir().unwrap();
    let path = log_with_clouds(dir.path(), "schema.mcap", |log| {
        let tf = fg::FrameTransform::default();
        log.write_message("/lidar/points", 5, &tf).unwrap();
    });
    let e = LogReader::open(&path, &LogTopics::default()).unwrap_err();
    match &e {
        LogError::WrongSchema { topic, found, .. } => {
            assert_eq!(topic, "/lidar/points");
            assert_eq!(found, "foxglove.FrameTransform");
        }
        other => panic!("expected WrongSchema, got {other}"),
    }
}

/// Bytes that claim to be a PointCloud but are not valid protobuf.
#[derive(Debug)]
struct Garbage;

impl Encode for Garbage {
    type Error = std::io::Error;
    fn get_schema() -> Option<foxglove::Schema> {
        fg::PointCloud::get_schema()
    }
    fn get_message_encoding() -> String {
        "protobuf".into()
    }
    fn encode(&self, buf: &mut impl bytes::BufMut) -> Result<(), Self::Error> {
        buf.put_slice(&[0x0A, 0xFF, 0xFF, 0xFF, 0x0F, 0x01]);
        Ok(())
    }
}

#[test]
fn bad_clouds_are_skipped_and_counted() {
    let dir = tempfile::tempdir().unwrap();
    let xyz = |p: &[f32; 3]| p.iter().flat_map(|v| v.to_le_bytes()).collect::<Vec<u8>>();
    let path = log_with_clouds(dir.path(), "bad.mcap", |log| {
        let topic = "/lidar/points";
        let f32s = |names: &[&str]| {
            names
                .iter()
                .enumerate()
                .map(|(i, n)| field(n, 4 * i as u32, NumericType::Float32))
                .collect::<Vec<_>>()
        };
        let data: Vec<u8> = cloud(0, 4).iter().flat_map(xyz).collect();
        // 0: good.
        log.write_points(sweep_time(0), "lidar", &cloud(0, 4), None)
            .unwrap();
        // 1: missing z.
        log.write_message(
            topic,
            sweep_time(1),
            &raw_cloud(
                sweep_time(1),
                "lidar",
                12,
                f32s(&["x", "y"]),
                data.clone(),
                None,
            ),
        )
        .unwrap();
        // 2: x is UINT8.
        let mut fields = f32s(&["x", "y", "z"]);
        fields[0].r#type = NumericType::Uint8 as i32;
        log.write_message(
            topic,
            sweep_time(2),
            &raw_cloud(sweep_time(2), "lidar", 12, fields, data.clone(), None),
        )
        .unwrap();
        // 3: NaN and inf points dropped, the sweep kept.
        let pts = [
            [1.0, 2.0, 3.0],
            [f32::NAN, 0.0, 0.0],
            [0.0, f32::INFINITY, 0.0],
            [4.0, 5.0, 6.0],
        ];
        log.write_points(sweep_time(3), "lidar", &pts, None)
            .unwrap();
        // 4: empty.
        log.write_points(sweep_time(4), "lidar", &[], None).unwrap();
        // 5: only non-finite points: empty after dropping.
        log.write_points(sweep_time(5), "lidar", &[[f32::NAN; 3]], None)
            .unwrap();
        // 6: outside pose coverage (tf ends at 1203 ms, +50 ms tolerance).
        log.write_points(2_000 * MS, "lidar", &cloud(0, 4), None)
            .unwrap();
        // 7: data length not a multiple of the stride.
        let mut short = data.clone();
        short.pop();
        log.write_message(
            topic,
            2_100 * MS,
            &raw_cloud(
                sweep_time(6),
                "lidar",
                12,
                f32s(&["x", "y", "z"]),
                short,
                None,
            ),
        )
        .unwrap();
        // 8: malformed protobuf.
        log.write_message(topic, 2_200 * MS, &Garbage).unwrap();
        // 9: good again, then unreadable boxes and a box in an unknown frame.
        log.write_points(sweep_time(7), "lidar", &cloud(7, 4), None)
            .unwrap();
        log.write_message("/annotations/cuboids", 5, &Garbage).ok();
    });
    // Garbage on the boxes topic would register it with the PointCloud schema; that
    // write is allowed, so the boxes topic has the wrong schema: open refuses it.
    let e = LogReader::open(&path, &LogTopics::default()).unwrap_err();
    assert!(matches!(e, LogError::WrongSchema { .. }), "{e}");
    let topics = LogTopics {
        boxes: "/none".into(),
        ..LogTopics::default()
    };
    let r = LogReader::open(&path, &topics).unwrap();
    let sweeps = all_sweeps(&r);
    let idx: Vec<u64> = sweeps.iter().map(|s| s.index).collect();
    // Log-time order: the last good cloud (807 ms) comes before the late ones.
    assert_eq!(idx, vec![0, 3, 6]);
    assert_eq!(
        sweeps[1].points_sensor,
        vec![[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]
    );
    let s = r.skips();
    assert_eq!(s.clouds_bad_xyz, 2);
    assert_eq!(s.points_non_finite, 3);
    assert_eq!(s.sweeps_empty, 2);
    assert_eq!(s.sweeps_without_pose, 1);
    assert_eq!(s.clouds_bad_stride, 1);
    assert_eq!(s.clouds_malformed, 1);
    let report = inspect(&path, &topics).unwrap();
    assert_eq!(report.skips, s);
    assert_eq!(report.sweep_count, 3);
    assert_eq!(report.cloud_messages, 10);
    report.check_usable().unwrap();
}

#[test]
fn unreadable_boxes_are_skipped_and_counted() {
    let dir = tempfile::tempdir().unwrap();
    let path = log_with_clouds(dir.path(), "boxes.mcap", |log| {
        log.write_points(sweep_time(0), "lidar", &cloud(0, 4), None)
            .unwrap();
        log.write_boxes(sweep_time(0) - MS, "nowhere", &boxes(0))
            .unwrap();
        log.write_points(sweep_time(1), "lidar", &cloud(1, 4), None)
            .unwrap();
        // In base_link: resolved through the tf chain into world.
        log.write_boxes(sweep_time(1), "base_link", &boxes(1)[..1])
            .unwrap();
    });
    let r = LogReader::open(&path, &LogTopics::default()).unwrap();
    assert_eq!(r.skips().boxes_unreadable, 2);
    let sweeps = all_sweeps(&r);
    assert!(sweeps[0].boxes.is_empty());
    assert_eq!(sweeps[1].boxes.len(), 1);
    let t = sweep_time(1);
    let want = expected_world_from_lidar(t)
        * base_link_from_lidar().inverse()
        * boxes(1)[0].frame_from_box;
    assert_pose_near(&sweeps[1].boxes[0].frame_from_box, &want, 1e-9);
}

#[test]
fn seeking_matches_filtered_iteration() {
    let dir = tempfile::tempdir().unwrap();
    // ~320 kB per sweep: the 1 MiB chunks hold a few sweeps each.
    let path = write_file(dir.path(), "seek.mcap", &standard_bytes(11, 20_000));
    let r = LogReader::open(&path, &LogTopics::default()).unwrap();
    let all = all_sweeps(&r);
    assert_eq!(all.len(), 11);
    for start in [
        0,
        sweep_time(3),
        sweep_time(3) + 1,
        sweep_time(7) - 1,
        sweep_time(10),
        sweep_time(10) + 1,
    ] {
        let want: Vec<&Sweep> = all.iter().filter(|s| s.time_ns >= start).collect();
        let got: Vec<Sweep> = r.sweeps_from(start).collect::<Result<_, _>>().unwrap();
        assert_eq!(got.len(), want.len(), "start {start}");
        for (g, w) in got.iter().zip(want) {
            assert_eq!(g.index, w.index);
            assert_eq!(g.time_ns, w.time_ns);
            assert_eq!(g.points_sensor, w.points_sensor);
            assert_eq!(g.world_from_sensor, w.world_from_sensor);
        }
    }
}

#[test]
fn inspect_reports_a_good_log() {
    let dir = tempfile::tempdir().unwrap();
    let path = write_file(dir.path(), "good.mcap", &standard_bytes(10, 100));
    let rep = inspect(&path, &LogTopics::default()).unwrap();
    rep.check_usable().unwrap();
    assert_eq!(rep.sweep_count, 10);
    assert!((rep.sweep_rate_hz - 10.0).abs() < 1e-9);
    assert_eq!(
        rep.points_per_sweep.map(|p| (p.min, p.median, p.max)),
        Some((100, 100, 100))
    );
    assert_eq!(rep.pose_coverage, 1.0);
    assert_eq!(rep.tf_time_range_ns, Some((3 * MS, 1203 * MS)));
    assert_eq!(rep.scene_updates, 10);
    assert_eq!(rep.boxes_total, 20);
    assert_eq!(rep.box_ids_unique, 3);
    assert_eq!(rep.boxes_per_sweep_max, 2);
    let counts: Vec<(&str, &str, u64)> = rep
        .topics
        .iter()
        .map(|t| (t.name.as_str(), t.schema_name.as_str(), t.message_count))
        .collect();
    assert!(counts.contains(&("/tf", "foxglove.FrameTransform", 62)));
    assert!(counts.contains(&("/lidar/points", "foxglove.PointCloud", 10)));
    assert!(counts.contains(&("/annotations/cuboids", "foxglove.SceneUpdate", 10)));
    assert_eq!(rep.start_time_ns, Some(0));
    assert!((rep.duration_s - 1.203).abs() < 1e-9);
    let text = rep.to_string();
    assert!(text.contains("usable      yes"), "{text}");
    assert!(text.contains("10.00 Hz"), "{text}");
}

/// Writes `tests/python`'s fixture when asked, for the Python cross-check.
#[test]
fn python_fixture() {
    if let Some(out) = std::env::var_os("OCC_LOG_FIXTURE") {
        std::fs::write(out, standard_bytes(10, 1000)).unwrap();
    }
}

/// A log written by another MCAP writer without chunks (so without a chunk index) is
/// read linearly.
#[test]
fn unchunked_foreign_log_is_read_linearly() {
    use prost::Message as _;
    let dir = tempfile::tempdir().unwrap();
    let mut w = mcap::WriteOptions::new()
        .use_chunks(false)
        .create(Cursor::new(Vec::new()))
        .unwrap();
    let add = |w: &mut mcap::Writer<Cursor<Vec<u8>>>, topic: &str, s: foxglove::Schema| {
        let sid = w.add_schema(&s.name, &s.encoding, &s.data).unwrap();
        w.add_channel(sid, topic, "protobuf", &BTreeMap::new())
            .unwrap()
    };
    let tf_ch = add(&mut w, "/tf", fg::FrameTransform::get_schema().unwrap());
    let pc_ch = add(
        &mut w,
        "/lidar/points",
        fg::PointCloud::get_schema().unwrap(),
    );
    let tf = fg::FrameTransform {
        parent_frame_id: "world".into(),
        child_frame_id: "lidar".into(),
        translation: Some(fg::Vector3 {
            x: 1.0,
            y: 2.0,
            z: 3.0,
        }),
        ..Default::default()
    };
    let header = |channel_id, t| mcap::records::MessageHeader {
        channel_id,
        sequence: 0,
        log_time: t,
        publish_time: t,
    };
    w.write_to_known_channel(&header(tf_ch, 0), &tf.encode_to_vec())
        .unwrap();
    let fields = ["x", "y", "z"]
        .iter()
        .enumerate()
        .map(|(i, n)| field(n, 4 * i as u32, NumericType::Float32))
        .collect();
    let data = [1.0f32, 0.0, 0.0]
        .iter()
        .flat_map(|v| v.to_le_bytes())
        .collect();
    let c = raw_cloud(5, "lidar", 12, fields, data, None);
    w.write_to_known_channel(&header(pc_ch, 5), &c.encode_to_vec())
        .unwrap();
    w.finish().unwrap();
    let bytes = w.into_inner().into_inner();
    let path = write_file(dir.path(), "linear.mcap", &bytes);
    let r = LogReader::open(&path, &LogTopics::default()).unwrap();
    let s = all_sweeps(&r);
    assert_eq!(s.len(), 1);
    assert_eq!(s[0].points_sensor, vec![[1.0, 0.0, 0.0]]);
    assert_eq!(
        s[0].world_from_sensor.translation.vector,
        Vector3::new(1.0, 2.0, 3.0)
    );
    assert_eq!(r.sweeps_from(6).count(), 0);
}
