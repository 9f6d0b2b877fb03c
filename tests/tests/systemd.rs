//! The onboard daemon as systemd runs it: `deploy/occ-onboard.service` is a `Type=notify`
//! unit with a watchdog, and `occ run` speaks sd_notify through a real `NOTIFY_SOCKET`.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::os::unix::net::UnixDatagram;
use std::path::Path;
use std::process::Command;
use std::time::Duration;

use occ_tests::{bin, text};

fn deploy(file: &str) -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../deploy")
        .join(file)
}

#[test]
fn the_unit_is_type_notify_with_a_watchdog_and_runs_the_onboard_graph() {
    let unit = std::fs::read_to_string(deploy("occ-onboard.service")).unwrap();
    let keys: Vec<(&str, &str)> = unit
        .lines()
        .filter(|l| !l.trim_start().starts_with('#'))
        .filter_map(|l| l.split_once('='))
        .collect();
    let get = |k: &str| keys.iter().find(|(key, _)| *key == k).map(|(_, v)| *v);
    assert_eq!(get("Type"), Some("notify"));
    let watchdog = get("WatchdogSec").expect("WatchdogSec");
    let seconds: f64 = watchdog.trim_end_matches('s').parse().unwrap();
    assert!(seconds >= 1.0, "WatchdogSec={watchdog}");
    let exec = get("ExecStart").expect("ExecStart");
    assert!(
        exec.contains("occ run") && exec.ends_with("onboard.toml"),
        "{exec}"
    );
    assert!(deploy("onboard.toml").exists());
}

#[test]
fn occ_run_sends_ready_watchdog_and_stopping() {
    let dir = tempfile::tempdir().unwrap();
    let prefix = format!("occt_notify_{}_", std::process::id());
    let graph = std::fs::read_to_string(deploy("onboard.toml"))
        .unwrap()
        .replace(
            "prefix = \"occ_onboard_\"",
            &format!("prefix = \"{prefix}\""),
        );
    assert!(
        graph.contains(&prefix),
        "onboard.toml has no [transport] prefix to replace"
    );
    let graph_path = dir.path().join("onboard.toml");
    std::fs::write(&graph_path, graph).unwrap();
    // the graph's model path is relative to the graph file: ship the model beside it
    std::fs::create_dir_all(dir.path().join("models")).unwrap();
    std::fs::copy(
        deploy("models/cpu_cal.onnx"),
        dir.path().join("models/cpu_cal.onnx"),
    )
    .unwrap();
    let socket_path = dir.path().join("notify.sock");
    let socket = UnixDatagram::bind(&socket_path).unwrap();
    socket
        .set_read_timeout(Some(Duration::from_millis(200)))
        .unwrap();

    let mut child = Command::new(bin("occ"))
        .args(["run", graph_path.to_str().unwrap(), "--duration", "3"])
        .env("NOTIFY_SOCKET", &socket_path)
        .env("OCC_LOG", "warn")
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let mut messages = Vec::new();
    let mut buf = [0u8; 512];
    // the run lasts 3 s after start; read until the process exits
    loop {
        if let Ok(n) = socket.recv(&mut buf) {
            messages.push(String::from_utf8_lossy(&buf[..n]).into_owned());
        }
        if child.try_wait().unwrap().is_some() {
            while let Ok(n) = socket.recv(&mut buf) {
                messages.push(String::from_utf8_lossy(&buf[..n]).into_owned());
            }
            break;
        }
    }
    let out = child.wait_with_output().unwrap();
    let (stdout, stderr) = text(&out);
    assert!(out.status.success(), "{stdout}\n{stderr}");
    let has = |m: &str| messages.iter().any(|x| x.lines().any(|l| l == m));
    assert!(has("READY=1"), "{messages:?}");
    assert!(has("WATCHDOG=1"), "{messages:?}");
    assert!(has("STOPPING=1"), "{messages:?}");
    let ready = messages.iter().position(|x| x.contains("READY=1")).unwrap();
    let stopping = messages
        .iter()
        .position(|x| x.contains("STOPPING=1"))
        .unwrap();
    assert!(ready < stopping, "{messages:?}");
    // the latency table came out, with the onboard graph's chain
    assert!(stdout.contains("sweep_to_plan"), "{stdout}");
    let left: Vec<String> = std::fs::read_dir("/dev/shm")
        .unwrap()
        .filter_map(|e| e.ok())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.contains(&prefix))
        .collect();
    assert!(left.is_empty(), "left in /dev/shm: {left:?}");
}
