//! End to end: `occ check` accepts the shipped graph files and reports every mistake of
//! a bad one with its file, line, node and field.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::Path;

use occ_tests::{assert_clean_failure, occ, text};

#[test]
fn the_shipped_graph_files_validate() {
    let deploy = Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy");
    let mut checked = 0;
    for entry in std::fs::read_dir(&deploy).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().is_some_and(|e| e == "toml") {
            let out = occ(&["check", path.to_str().unwrap()]);
            let (stdout, stderr) = text(&out);
            assert!(
                out.status.success(),
                "{}:\n{stdout}\n{stderr}",
                path.display()
            );
            assert!(stdout.contains(": ok: graph"), "{stdout}");
            checked += 1;
        }
    }
    assert!(checked >= 4, "only {checked} graph files in deploy/");
}

#[test]
fn a_bad_graph_file_gets_every_error_with_its_place() {
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("bad.toml");
    std::fs::write(
        &bad,
        r#"[graph]
name = "bad"
mode = "replay"

[[node]]
name = "ingest"
kind = "ingest"
outputs = [{ service = "sweep", message = "sweep" }]
heartbeat_ms = 0
[node.ingest]
source = "log"
pace = "realtime"

[[node]]
name = "voxelizer"
kind = "voxeliser"
inputs = [{ service = "sweep", message = "sweep" }]
"#,
    )
    .unwrap();
    let out = occ(&["check", bad.to_str().unwrap()]);
    let (stdout, _) = text(&out);
    assert_clean_failure(&out, "error(s) in the graph file");
    // sysexits' EX_CONFIG, as the stages exit on a configuration error
    assert_eq!(out.status.code(), Some(78), "{stdout}");
    // the same file given to a command that runs it
    let run = occ(&["replay", bad.to_str().unwrap(), "--log", "any.mcap"]);
    assert_clean_failure(&run, "error(s) in the graph file");
    assert_eq!(run.status.code(), Some(78));
    assert!(stdout.contains("bad.toml:"), "{stdout}");
    assert!(
        stdout.contains("node 'ingest': field 'heartbeat_ms'"),
        "{stdout}"
    );
    assert!(
        stdout.contains("node 'voxelizer': field 'kind'"),
        "{stdout}"
    );
}

#[test]
fn a_missing_graph_file_is_a_clear_error() {
    assert_clean_failure(&occ(&["check", "/nonexistent/graph.toml"]), "graph.toml");
}
