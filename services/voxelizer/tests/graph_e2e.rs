//! End to end: a two-node graph (occ-ingest replaying a short simulated log, then
//! occ-voxelizer) under the supervisor, read from this test through the transport.
//!
//! `occ-ingest` is looked for next to `occ-voxelizer` in the target directory: run
//! `cargo test -p occ-ingest -p occ-voxelizer` (or `--workspace`) so that both are built.

#![allow(clippy::unwrap_used, clippy::expect_used)] // test helpers outside #[test] functions

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use occ_clock::{Clock, SystemMonotonicClock};
use occ_geom::{Grid, Profile};
use occ_msg::{DType, FrameFlags, TensorHeader};
use occ_stage::edges::DEFAULT_EDGE_SUBSCRIBERS;
use occ_supervise::{BinaryResolver, ExitInfo, StageRunState, Supervisor};
use occ_transport::{Transport, TransportConfig};
use occ_voxelizer::stage::bev_input_spec;

const VOXELIZER: &str = env!("CARGO_BIN_EXE_occ-voxelizer");

fn ingest_binary() -> PathBuf {
    let path = Path::new(VOXELIZER).with_file_name("occ-ingest");
    assert!(
        path.exists(),
        "{} is not built: run `cargo test -p occ-ingest -p occ-voxelizer` or `cargo build -p occ-ingest`",
        path.display()
    );
    path
}

fn shm_files(prefix: &str) -> Vec<String> {
    std::fs::read_dir("/dev/shm")
        .map(|d| {
            d.filter_map(|e| e.ok())
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .filter(|n| n.contains(prefix))
                .collect()
        })
        .unwrap_or_default()
}

fn graph(prefix: &str, log: &Path) -> occ_graph::Graph {
    let text = format!(
        r#"[graph]
name = "vox_e2e"
mode = "replay"
grid = "cpu"
[transport]
prefix = "{prefix}"
[[node]]
name = "ingest"
kind = "ingest"
outputs = [{{ service = "sweep", message = "sweep" }}]
args = ["--source", "log", "--log", {log:?}, "--pace", "realtime"]
heartbeat_ms = 50
[node.ingest]
source = "log"
pace = "realtime"
[[node]]
name = "voxelizer"
kind = "voxelizer"
inputs = [{{ service = "sweep", message = "sweep" }}]
outputs = [{{ service = "bev_input", message = "bev_input" }}]
args = ["--profile", "cpu"]
heartbeat_ms = 50
"#,
        log = log.to_str().expect("utf-8 path"),
    );
    occ_graph::parse(Path::new("vox_e2e.toml"), &text).unwrap_or_else(|e| panic!("{e}"))
}

#[test]
fn ingest_to_voxelizer_through_shared_memory() {
    let dir = tempfile::tempdir().expect("tempdir");
    let log = dir.path().join("drive.mcap");
    let sim = occ_sim::SimConfig::new(occ_sim::Scenario::Urban, 7, 3.0);
    let summary = occ_sim::write_log(&sim, &log, &mut |_, _| {}).expect("simulate");
    assert!(summary.sweeps >= 20, "{summary:?}");

    let prefix = format!("ove2e_{}_", std::process::id());
    let g = graph(&prefix, &log);
    let resolver = BinaryResolver::in_dir(Path::new(VOXELIZER).parent().expect("target dir"))
        .with_binary("occ-ingest", ingest_binary())
        .with_binary("occ-voxelizer", VOXELIZER);
    let clock = Arc::new(SystemMonotonicClock);
    let mut sup = Supervisor::new(&g, resolver, clock.clone()).expect("supervisor");
    sup.start().expect("start the graph");

    let grid = Grid::profile(Profile::Cpu);
    let shape: Vec<u64> = grid.input_shape().iter().map(|&d| d as u64).collect();
    let input_len = grid.input_channels() * grid.cells();
    let transport =
        Transport::new(&TransportConfig::new(prefix.clone()), "e2e_test").expect("node");
    let spec = bev_input_spec(
        "bev_input",
        &grid,
        &g.graph_hash_hex(),
        DEFAULT_EDGE_SUBSCRIBERS,
    );
    let subscriber = transport
        .subscriber::<TensorHeader>(&spec)
        .expect("subscribe to bev_input");

    let deadline = clock.now_ns() + 30_000_000_000;
    let mut sweep_ids: Vec<u64> = Vec::new();
    let mut occupied_max = 0usize;
    let mut end_of_log = false;
    while clock.now_ns() < deadline && !end_of_log {
        sup.poll().expect("graph healthy");
        let Some(sample) = subscriber
            .receive_timeout(Duration::from_millis(100))
            .expect("receive")
        else {
            continue;
        };
        let h = *sample.header();
        assert_eq!(h.dtype(), Some(DType::U8));
        assert_eq!(h.dims(), shape.as_slice());
        assert_eq!(h.grid_from_sensor, grid.grid_from_sensor());
        assert_eq!(sample.payload().len(), input_len);
        assert!(h.frame.ingest_mono_ns > 0 && h.frame.publish_mono_ns >= h.frame.ingest_mono_ns);
        assert!(h.frame.sensor_time_ns >= occ_sim::START_TIME_NS);
        if let Some(&last) = sweep_ids.last() {
            assert!(
                h.frame.sweep_id > last,
                "sweep ids {last} then {}",
                h.frame.sweep_id
            );
        }
        sweep_ids.push(h.frame.sweep_id);
        occupied_max = occupied_max.max(sample.payload().iter().filter(|&&b| b != 0).count());
        end_of_log = h.frame.flags & FrameFlags::END_OF_LOG != 0;
    }
    assert!(end_of_log, "no END_OF_LOG frame; got sweeps {sweep_ids:?}");
    assert!(sweep_ids.len() >= 10, "too few frames: {sweep_ids:?}");
    assert_eq!(sweep_ids.last().copied(), Some(summary.sweeps - 1));
    assert!(occupied_max > 100, "occupancy {occupied_max}");

    // both finish by themselves (exit 0) after the END_OF_LOG sweep
    sup.watch_until(Duration::from_secs(10), |s| {
        s.stages()
            .iter()
            .all(|r| r.last_exit == Some(ExitInfo::Code(0)))
    })
    .expect("watch");
    drop(subscriber);
    drop(transport);
    sup.stop().expect("stop");
    for s in sup.stages() {
        assert_eq!(s.state, StageRunState::Finished, "{s:?}");
        assert_eq!(s.last_exit, Some(ExitInfo::Code(0)), "{s:?}");
    }
    assert_eq!(shm_files(&prefix), Vec::<String>::new());
}
