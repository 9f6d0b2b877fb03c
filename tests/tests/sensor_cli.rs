//! End to end: the onboard daemon with a real LiDAR's packets. `occ sensor replay` sends a
//! real Ouster capture (occ-lidar's test data, from the vendor's SDK tests) over loopback
//! UDP at the capture's own timing, and `occ run deploy/onboard_ouster.toml` plans from it.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::net::UdpSocket;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use occ_tests::{assert_clean_failure, bin, occ, require_stage_binaries, shm_files, text};

fn repo(path: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..").join(path)
}

const CAPTURE: &str = "shared/lidar/tests/data/OS-1-128_v2.3.0_1024x10_lb_n3.pcap";
const METADATA: &str = "shared/lidar/tests/data/OS-1-128_v2.3.0_1024x10.json";

/// A free loopback UDP port (bound and released; the ingest binds it next).
fn free_port() -> u16 {
    UdpSocket::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

#[test]
fn the_daemon_plans_from_a_real_capture_sent_over_udp() {
    require_stage_binaries();
    let dir = tempfile::tempdir().unwrap();
    let prefix = format!("occt_ouster_{}_", std::process::id());
    let port = free_port();
    let metadata = repo(METADATA);
    let graph = std::fs::read_to_string(repo("deploy/onboard_ouster.toml"))
        .unwrap()
        .replace(
            "prefix = \"occ_ouster_\"",
            &format!("prefix = \"{prefix}\""),
        )
        .replace(
            "udp_bind = \"0.0.0.0:7502\"",
            &format!("udp_bind = \"127.0.0.1:{port}\""),
        )
        .replace(
            "sensor_metadata = \"sensor.json\"",
            &format!("sensor_metadata = {:?}", metadata.to_str().unwrap()),
        );
    assert!(graph.contains(&prefix) && graph.contains(&format!("127.0.0.1:{port}")));
    let graph_path = dir.path().join("onboard_ouster.toml");
    std::fs::write(&graph_path, graph).unwrap();
    std::fs::create_dir_all(dir.path().join("models")).unwrap();
    std::fs::copy(
        repo("deploy/models/cpu_cal.onnx"),
        dir.path().join("models/cpu_cal.onnx"),
    )
    .unwrap();
    let json = dir.path().join("run.json");
    let daemon = Command::new(bin("occ"))
        .args(["run", graph_path.to_str().unwrap(), "--duration", "14"])
        .arg("--json")
        .arg(&json)
        .env("OCC_LOG", "warn")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // the capture is 0.3 s (three rotations): 40 times in a row at its own timing, 12 s;
    // what goes out before the stages are up is lost, as from a sensor
    let replay = occ(&[
        "sensor",
        "replay",
        repo(CAPTURE).to_str().unwrap(),
        "--to",
        &format!("127.0.0.1:{port}"),
        "--repeat",
        "40",
    ]);
    let (replay_out, replay_err) = text(&replay);
    assert!(replay.status.success(), "{replay_out}\n{replay_err}");
    // 192 lidar packets a pass; the 30 IMU packets (port 7503) are left out
    assert!(
        replay_out.contains("sent 7680 datagrams") && replay_out.contains("30 to other ports"),
        "{replay_out}"
    );
    let out = daemon.wait_with_output().unwrap();
    let (stdout, stderr) = text(&out);
    assert!(out.status.success(), "{stdout}\n{stderr}");
    assert!(!stderr.contains("panicked"), "{stderr}");
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let chain = report["chains"]
        .as_array()
        .unwrap()
        .iter()
        .find(|c| c["name"] == "sweep_to_plan")
        .unwrap_or_else(|| panic!("no sweep_to_plan chain in {report}"));
    // Each pass starts again at frame 1795 after 1797: the assembler takes the older frame
    // ids for stragglers until more than a rotation of them came, then for a restarted
    // sensor, so each pass gives two sweeps (1797 and 1796), 80 in 12 s, less the start-up.
    let samples = chain["samples"].as_u64().unwrap();
    assert!(samples >= 10, "{samples} plans from the capture: {chain}");
    assert!(shm_files(&prefix).is_empty(), "{:?}", shm_files(&prefix));
}

#[test]
fn a_capture_that_is_not_one_is_a_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("notes.pcap");
    std::fs::write(&bad, b"this is not a capture").unwrap();
    let out = occ(&["sensor", "replay", bad.to_str().unwrap(), "--rate", "max"]);
    assert_clean_failure(&out, "not a pcap capture");
    // a capture cut in the middle of a record: what came before goes out, then an error
    let whole = std::fs::read(repo(CAPTURE)).unwrap();
    let cut = dir.path().join("cut.pcap");
    std::fs::write(&cut, &whole[..whole.len() / 2]).unwrap();
    let port = free_port();
    let out = occ(&[
        "sensor",
        "replay",
        cut.to_str().unwrap(),
        "--to",
        &format!("127.0.0.1:{port}"),
        "--rate",
        "max",
    ]);
    assert_clean_failure(&out, "the capture is cut");
    let (stdout, _) = text(&out);
    assert!(stdout.contains("sent "), "{stdout}");
    let out = occ(&["sensor", "replay", cut.to_str().unwrap(), "--rate", "fast"]);
    assert_clean_failure(&out, "is not a rate");
}
