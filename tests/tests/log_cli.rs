//! End to end: `occ sim` writes a deterministic log that `occ inspect` reads, that the
//! MCAP ecosystem's Python reader decodes, and bad logs fail with clear errors.

#![allow(clippy::unwrap_used, clippy::expect_used)]
use std::path::{Path, PathBuf};
use std::process::Command;

use occ_geom::pose_from_xyz_yaw;
use occ_log::{LogTopics, LogWriter};
use occ_tests::{assert_clean_failure, occ, text};

fn sim(dir: &Path, name: &str, seed: u64, scenario: &str) -> PathBuf {
    let path = dir.join(name);
    let out = occ(&[
        "sim",
        "--scenario",
        scenario,
        "--seed",
        &seed.to_string(),
        "--duration",
        "1.5s",
        "--out",
        path.to_str().unwrap(),
    ]);
    let (stdout, stderr) = text(&out);
    assert!(out.status.success(), "occ sim failed:\n{stdout}\n{stderr}");
    path
}

#[test]
fn the_same_seed_gives_a_byte_identical_log() {
    let dir = tempfile::tempdir().unwrap();
    let a = std::fs::read(sim(dir.path(), "a.mcap", 7, "urban")).unwrap();
    let b = std::fs::read(sim(dir.path(), "b.mcap", 7, "urban")).unwrap();
    let c = std::fs::read(sim(dir.path(), "c.mcap", 8, "urban")).unwrap();
    assert!(
        a.len() > 10_000,
        "log is suspiciously small: {} bytes",
        a.len()
    );
    assert!(a == b, "same seed, different bytes");
    assert!(a != c, "different seeds, same bytes");
}

#[test]
fn inspect_reports_what_the_simulator_wrote() {
    let dir = tempfile::tempdir().unwrap();
    for scenario in ["highway", "urban", "parking"] {
        let log = sim(dir.path(), &format!("{scenario}.mcap"), 1, scenario);
        let out = occ(&["inspect", log.to_str().unwrap()]);
        let (stdout, stderr) = text(&out);
        assert!(out.status.success(), "inspect failed:\n{stdout}\n{stderr}");
        for needle in [
            "/lidar/points",
            "/tf",
            "/annotations/cuboids",
            "foxglove.PointCloud",
        ] {
            assert!(
                stdout.contains(needle),
                "inspect output lacks {needle}:\n{stdout}"
            );
        }
    }
}

#[test]
fn inspect_refuses_garbage_and_truncated_files_clearly() {
    let dir = tempfile::tempdir().unwrap();
    let garbage = dir.path().join("garbage.mcap");
    std::fs::write(&garbage, b"this is not an mcap file at all").unwrap();
    assert_clean_failure(
        &occ(&["inspect", garbage.to_str().unwrap()]),
        "garbage.mcap",
    );

    let log = sim(dir.path(), "full.mcap", 2, "urban");
    let bytes = std::fs::read(&log).unwrap();
    let cut = dir.path().join("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let out = occ(&["inspect", cut.to_str().unwrap()]);
    let (_, stderr) = text(&out);
    assert!(!stderr.contains("panicked"), "{stderr}");
    assert!(
        !out.status.success(),
        "a truncated log must not pass inspection"
    );

    let missing = dir.path().join("missing.mcap");
    assert_clean_failure(
        &occ(&["inspect", missing.to_str().unwrap()]),
        "missing.mcap",
    );
}

#[test]
fn inspect_says_what_a_log_lacks() {
    let dir = tempfile::tempdir().unwrap();
    let topics = LogTopics::default();
    // Poses but no point clouds.
    let no_clouds = dir.path().join("no-clouds.mcap");
    let mut w = LogWriter::create(&no_clouds, &topics).unwrap();
    for k in 0..5 {
        let pose = pose_from_xyz_yaw(k as f64, 0.0, 0.0, 0.0);
        w.write_transform(k * 100_000_000, "world", "lidar", &pose)
            .unwrap();
    }
    w.finish().unwrap();
    assert_clean_failure(
        &occ(&["inspect", no_clouds.to_str().unwrap()]),
        "/lidar/points",
    );

    // Point clouds but no poses.
    let no_poses = dir.path().join("no-poses.mcap");
    let mut w = LogWriter::create(&no_poses, &topics).unwrap();
    for k in 0..5 {
        w.write_points(k * 100_000_000, "lidar", &[[1.0, 2.0, 0.0]], None)
            .unwrap();
    }
    w.finish().unwrap();
    assert_clean_failure(&occ(&["inspect", no_poses.to_str().unwrap()]), "pose");
}

/// The official Python `mcap` reader with protobuf decoding reads every message.
/// Skips (and says so) when no Python with the `mcap` packages is available;
/// `.ci/run` installs them into `.venv` and `scripts/test` points OCC_PYTHON there.
#[test]
fn the_python_mcap_reader_decodes_every_message() {
    let python = std::env::var("OCC_PYTHON").unwrap_or_else(|_| "python3".into());
    let probe = Command::new(&python)
        .args(["-c", "import mcap, mcap_protobuf"])
        .output();
    if !probe.map(|o| o.status.success()).unwrap_or(false) {
        eprintln!(
            "SKIP: {python} lacks the mcap and mcap-protobuf-support packages \
             (pip install -r tests/python/requirements.txt, then set OCC_PYTHON)"
        );
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let log = sim(dir.path(), "py.mcap", 3, "urban");
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("python/check_log.py");
    let out = Command::new(&python)
        .arg(script)
        .arg(&log)
        .output()
        .unwrap();
    let (stdout, stderr) = text(&out);
    assert!(
        out.status.success(),
        "python check failed:\n{stdout}\n{stderr}"
    );
    assert!(stdout.contains("foxglove.PointCloud"), "{stdout}");
}

#[test]
fn bench_voxelize_prints_the_contract_keys() {
    let out = occ(&[
        "bench",
        "voxelize",
        "--profile",
        "cpu",
        "--points",
        "2000",
        "--iters",
        "3",
    ]);
    let (stdout, stderr) = text(&out);
    assert!(out.status.success(), "{stdout}\n{stderr}");
    let line: serde_json::Value = serde_json::from_str(stdout.trim()).unwrap();
    assert_eq!(line["bench"], "voxelize");
    assert_eq!(line["threads"], 1);
    assert!(line["sweeps_per_s"].as_f64().unwrap() > 0.0);
    assert!(line["ms_p50"].as_f64().unwrap() > 0.0);
}
