//! `occ-ingest` as a process: the simulator as a live source, read back through the transport;
//! and a configuration error's exit code.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::process::{Child, Command};
use std::time::Duration;

use occ_ingest::{DEFAULT_EDGE_SUBSCRIBERS, pose_spec, sweep_spec};
use occ_msg::{FrameFlags, PoseHeader, SweepHeader};
use occ_transport::{Transport, TransportConfig};

const INGEST: &str = env!("CARGO_BIN_EXE_occ-ingest");

#[test]
fn simulated_sweeps_arrive_in_order_until_end_of_log() {
    let prefix = format!("oing_sim_{}_", std::process::id());
    let (transport, sub, mut child) = spawn_simulated(&prefix, &[]);
    let mut ids = Vec::new();
    let mut last = false;
    for _ in 0..300 {
        let Some(s) = sub
            .receive_timeout(Duration::from_millis(100))
            .expect("receive")
        else {
            continue;
        };
        let h = *s.header();
        assert_eq!(h.frame.sweep_id, h.frame.sequence);
        assert_eq!(h.points as usize, MAX_POINTS);
        assert!(h.dropped_points > 0, "{h:?}");
        assert_eq!(s.payload().len(), h.payload_bytes());
        let rows = s.payload_f32().expect("f32");
        assert!(rows.iter().all(|v| v.is_finite()));
        let q = h.world_from_sensor_rotation_xyzw;
        let norm = q.iter().map(|v| v * v).sum::<f64>().sqrt();
        assert!((norm - 1.0).abs() < 1e-9, "{q:?}");
        ids.push(h.frame.sweep_id);
        if h.frame.flags & FrameFlags::END_OF_LOG != 0 {
            last = true;
            break;
        }
    }
    let status = child.wait().expect("wait");
    assert!(last, "no END_OF_LOG; ids {ids:?}");
    assert_eq!(status.code(), Some(0));
    // a two-deep drop-oldest queue: a loaded machine may skip one, never reorder
    assert!(ids.windows(2).all(|w| w[0] < w[1]), "{ids:?}");
    assert!(ids.len() >= 5, "{ids:?}");
    assert_eq!(ids.last().copied(), Some(9));
    drop(sub);
    drop(transport);
    assert_no_remnants(&prefix);
}

/// Removes the per-prefix segment (as the supervisor does after a stop) and checks that
/// nothing under the prefix stays in `/dev/shm`.
fn assert_no_remnants(prefix: &str) {
    occ_transport::remove_graph_remnants(&TransportConfig::new(prefix)).expect("cleanup");
    let left: Vec<String> = std::fs::read_dir("/dev/shm")
        .map(|d| {
            d.filter_map(|e| e.ok())
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .filter(|n| n.contains(prefix))
                .collect()
        })
        .unwrap_or_default();
    assert_eq!(left, Vec::<String>::new());
}

#[test]
fn a_missing_log_is_a_configuration_error() {
    let prefix = format!("oing_cfg_{}_", std::process::id());
    let status = Command::new(INGEST)
        .args(["--prefix", &prefix, "--node", "ingest", "--source", "log"])
        .status()
        .expect("run occ-ingest");
    assert_eq!(status.code(), Some(i32::from(occ_stage::EXIT_CONFIG)));
    assert_no_remnants(&prefix);
}

/// Points a sweep keeps: below a simulated sweep's size, so truncation is exercised.
const MAX_POINTS: usize = 4096;

/// Subscribes to the sweep service under `prefix`, then starts `occ-ingest` on the 1 s
/// simulated drive at 4x with `extra` flags.
fn spawn_simulated(
    prefix: &str,
    extra: &[&str],
) -> (Transport, occ_transport::Subscriber<SweepHeader>, Child) {
    let transport = Transport::new(&TransportConfig::new(prefix), "test").expect("node");
    let spec = sweep_spec("sweep", MAX_POINTS, "h1", DEFAULT_EDGE_SUBSCRIBERS);
    let sub = transport
        .subscriber::<SweepHeader>(&spec)
        .expect("subscriber");
    let child = Command::new(INGEST)
        .args(["--prefix", prefix, "--node", "ingest", "--graph-hash", "h1"])
        .args(["--source", "sim", "--duration", "1s", "--pace", "x4.0"])
        .args(["--max-points", &MAX_POINTS.to_string()])
        .args(extra)
        .spawn()
        .expect("spawn occ-ingest");
    (transport, sub, child)
}

/// Runs [`spawn_simulated`] under `prefix` until it exits; `take` maps every sweep header
/// received, and `between` runs on this thread between receives. The mapped sweeps and the
/// exit code.
fn collect_run<T>(
    prefix: &str,
    extra: &[&str],
    mut between: impl FnMut(),
    mut take: impl FnMut(&SweepHeader) -> T,
) -> (Vec<T>, Option<i32>) {
    let (transport, sub, mut child) = spawn_simulated(prefix, extra);
    let mut seen = Vec::new();
    let mut status = None;
    for _ in 0..300 {
        between();
        if let Some(s) = sub
            .receive_timeout(Duration::from_millis(20))
            .expect("receive")
        {
            seen.push(take(s.header()));
        } else if let Some(exit) = child.try_wait().expect("try_wait") {
            status = Some(exit);
            break;
        }
    }
    let status = match status {
        Some(s) => s,
        None => child.wait().expect("wait"),
    };
    drop(sub);
    drop(transport);
    (seen, status.code())
}

/// Runs [`spawn_simulated`]; every frame it published as `(sweep_id, sensor_time_ns)`,
/// and its exit code.
fn simulated_run(tag: &str, extra: &[&str]) -> (Vec<(u64, i64)>, Option<i32>) {
    let prefix = format!("oing_{tag}_{}_", std::process::id());
    let run = collect_run(
        &prefix,
        extra,
        || {},
        |h| {
            assert_eq!(h.frame.sweep_id, h.frame.sequence);
            (h.frame.sweep_id, h.frame.sensor_time_ns)
        },
    );
    assert_no_remnants(&prefix);
    run
}

#[test]
fn a_resumed_ingest_starts_after_the_sweep_it_is_given() {
    let (all, code) = simulated_run("full", &[]);
    assert_eq!(code, Some(0));
    assert!(all.len() >= 8, "{all:?}");
    let (id, time) = all[4];
    let resume = [
        "--resume-after-ns".to_string(),
        time.to_string(),
        "--resume-sweep-id".to_string(),
        (id + 1).to_string(),
    ];
    let resume: Vec<&str> = resume.iter().map(String::as_str).collect();
    let (rest, code) = simulated_run("resumed", &resume);
    assert_eq!(code, Some(0));
    // the same sweeps under the same ids, from the one after the given sweep
    let expected: Vec<(u64, i64)> = all.iter().copied().filter(|&(i, _)| i > id).collect();
    assert_eq!(rest.first(), expected.first(), "{rest:?}");
    assert!(
        rest.iter().all(|f| expected.contains(f)),
        "{rest:?} against {expected:?}"
    );
    // resumed after the last sweep: nothing is left, and that is a clean end
    let (last_id, last_time) = *all.last().unwrap();
    let (nothing, code) = simulated_run(
        "done",
        &[
            "--resume-after-ns",
            &last_time.to_string(),
            "--resume-sweep-id",
            &(last_id + 1).to_string(),
        ],
    );
    assert_eq!((nothing.len(), code), (0, Some(0)), "{nothing:?}");
    // the two flags come together: one alone is a configuration error
    let status = Command::new(INGEST)
        .args([
            "--prefix",
            "oing_half_",
            "--node",
            "ingest",
            "--source",
            "sim",
        ])
        .args(["--resume-after-ns", "5"])
        .status()
        .expect("run occ-ingest");
    assert_eq!(status.code(), Some(i32::from(occ_stage::EXIT_CONFIG)));
}

/// A received sweep's sensor time, translation and rotation (`[x, y, z, w]`).
type SweepPose = (i64, [f64; 3], [f64; 4]);

/// The poses of the sweeps received from a run of [`spawn_simulated`] with `extra` flags,
/// and the exit code; `publish` runs on this thread between receives (a localization that
/// keeps its connections up).
fn poses_of_run(
    prefix: &str,
    extra: &[&str],
    publish: impl FnMut(),
) -> (Vec<SweepPose>, Option<i32>) {
    collect_run(prefix, extra, publish, |h| {
        (
            h.frame.sensor_time_ns,
            h.world_from_sensor_translation_m,
            h.world_from_sensor_rotation_xyzw,
        )
    })
}

#[test]
fn sweeps_take_the_pose_at_their_time_from_the_pose_service() {
    let prefix = format!("oing_pose_{}_", std::process::id());
    // the localization: x = 10 m/s * t, yaw 0.1 rad/s, every 50 ms over the 1 s drive,
    // published before ingest starts (the service hands a late subscriber its history)
    let transport = Transport::new(&TransportConfig::new(&prefix), "loc").expect("node");
    let publisher = transport
        .publisher::<PoseHeader>(&pose_spec("loc/pose"))
        .expect("pose publisher");
    // the simulator's clock starts at START_TIME_NS
    let at = |t_ns: i64| {
        let t = (t_ns - occ_sim::START_TIME_NS) as f64 * 1e-9;
        let (s, c) = (0.05 * t).sin_cos();
        ([10.0 * t, 1.0, 2.0], [0.0, 0.0, s, c])
    };
    // a malformed pose and a repeated stamp among them are skipped, not fatal
    for k in 0..=21i64 {
        let t_ns = occ_sim::START_TIME_NS + k.min(20) * 50_000_000;
        let (xyz, q) = at(t_ns);
        publisher
            .publish_with(0, |h, _| {
                h.frame.sequence = k as u64;
                h.frame.sensor_time_ns = t_ns;
                h.world_from_sensor_translation_m = xyz;
                h.world_from_sensor_rotation_xyzw = if k == 7 { [0.0; 4] } else { q };
            })
            .expect("publish a pose");
    }
    let (seen, code) = poses_of_run(&prefix, &["--pose-service", "loc/pose"], || {
        publisher.update_connections().expect("connections");
    });
    assert_eq!(code, Some(0));
    // The history reaches the new subscriber when the publisher next updates its
    // connections (here every 20 ms): a sweep that goes out before that is stationary,
    // at the identity. After the first pose every sweep matches.
    let identity = ([0.0; 3], [0.0, 0.0, 0.0, 1.0]);
    let stationary = seen
        .iter()
        .take_while(|(_, xyz, q)| (*xyz, *q) == identity)
        .count();
    assert!(stationary <= 5, "{stationary} stationary sweeps: {seen:?}");
    let matched = &seen[stationary..];
    assert!(matched.len() >= 5, "{seen:?}");
    for (t_ns, xyz, q) in matched {
        let (want_xyz, want_q) = at(*t_ns);
        for (got, want) in xyz.iter().zip(&want_xyz).chain(q.iter().zip(&want_q)) {
            assert!((got - want).abs() < 1e-9, "t {t_ns}: {xyz:?} {q:?}");
        }
    }
    drop(publisher);
    drop(transport);
    assert_no_remnants(&prefix);
}

#[test]
fn without_poses_the_sensor_is_stationary_at_the_identity() {
    let prefix = format!("oing_nopose_{}_", std::process::id());
    let (seen, code) = poses_of_run(&prefix, &["--pose-service", "pose"], || {});
    assert_eq!(code, Some(0));
    assert!(seen.len() >= 5, "{seen:?}");
    for (t_ns, xyz, q) in &seen {
        assert_eq!((xyz, q), (&[0.0; 3], &[0.0, 0.0, 0.0, 1.0]), "t {t_ns}");
    }
    // the simulator's own poses move: the pose service replaced them
    let plain = format!("oing_simpose_{}_", std::process::id());
    let (own, code) = poses_of_run(&plain, &[], || {});
    assert_eq!(code, Some(0));
    assert!(own.iter().any(|(_, xyz, _)| xyz[0].abs() > 0.5), "{own:?}");
    assert_no_remnants(&prefix);
    assert_no_remnants(&plain);
}
